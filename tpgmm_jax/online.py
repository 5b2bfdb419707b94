"""Online reproduction: the reference and the gains of one control step from the frames as
they are at that step and, in the phase-driven mode, from the partner's lead and the HSMM.

Per control step t (`phase_step`, one pure function of one instance; scan it, vmap it):

  b_t            = frames_at(t)                          the frames as they are now
  v              = m * path_chord(tau)                   the path's velocity over tau +-
                   window, horizontal (m = lead_mask: vertically the force is weight and height)
  delta          = (f - fbar(tau)) . v / (k_h (|v|^2 + v_0^2))
                   the partner's lead (s): a plan delta ahead pulls with k_h v delta beyond the
                   reference's force (least squares; v_0: no lead is read where the path rests)
  advance, rho   = `phase_filter`: an alpha-beta filter of delta (bandwidth omega); the rate
                   learns while the path moves and holds where it rests;
                   tau = min(tau + advance, t_end), run at r = advance / dt (never backwards)
  forward        = `hsmm.warped_forward_step` on the demonstrations' clock advanced as tau is
                   (durations stretch with the tempo); with beta > 0 it weighs beta log N_i(zeta)
                   and its phase (`forward_phase`) minus tau adds to the next lead
  zetabar, Sigma = `phase_reference`: the time-driven paths of the frames before and after
                   their move read at tau (`path_at`) and blended by the part of the move done,
                   GMR's force (horizontally times rho) and covariance at tau (Eqs.
                   (10)-(15)); velocity and rates the total derivatives along (tau + r s,
                   t + s), so c of Eq. (22) has no position row
  gains          = impedance_gains(zetabar, Sigma, R) for that step (Eqs. (18)-(22), one CARE)

At tau = t with the frames at rest the reference is the time-driven one. With moving frames
and `phase` off, `moving_time_reference` is the time-driven reference with the product taken
per control step (vmapped over t). Design and measurements: docs/hsmm.md.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from tpgmm_jax import gains as gains_lib
from tpgmm_jax import hsmm as hsmm_lib
from tpgmm_jax.gmr import gmr_trajectory
from tpgmm_jax.product import product
from tpgmm_jax.reproduction import TimeReference, smooth_positions
from tpgmm_jax.types import GMM, TPGMM, ImpedanceGains


def min_jerk(s):
  s = jnp.clip(s, 0.0, 1.0)
  return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def shift_fraction(t, time, duration):
  """() in [0, 1]: the part of a frame's move (from `time` over `duration` s, minimum jerk;
  a step at `time` when duration is 0) done at t."""
  step = (t >= time).astype(jnp.result_type(t, float))
  return jnp.where(duration > 0, min_jerk((t - time) / jnp.maximum(duration, 1e-6)), step)


def frames_at(b, b_shift, t, time, duration):
  """(P, D) the frames' offsets at t: `b + shift_fraction(t) b_shift` (b, b_shift (P, D))."""
  return b + shift_fraction(t, time, duration) * b_shift


def moving_time_reference(model: TPGMM, a, b_t, times, dt, floor=(4e-6, 1e-2)) -> TimeReference:
  """The time-driven ("smooth") reference for frames that move: the product per control step.

  Args:
    model: TP-GMM in D = 1 + 3 d dims. a: (P, D, D). b_t: (T, P, D) the frames at each step.
    times: (T,) s. dt: s. floor: as `reproduction.time_reference`.

  Returns:
    TimeReference (T leading): GMR at t of `product(model, a, b_t[t])` (Eqs. (6)-(15)), the
    positions smoothed as `smooth_positions` (the reference of a fixed-frame run when b_t is
    constant).
  """
  def one(bt, t):
    m, c = gmr_trajectory(product(model, a, bt), t[None])
    return m[0], c[0]

  mean, cov = jax.vmap(one)(b_t, times)
  d = mean.shape[-1] // 3
  step = jnp.asarray(dt, mean.dtype)
  diff = lambda v: jnp.gradient(v, step, axis=0)  # noqa: E731
  x = smooth_positions(mean, cov, step, floor)
  xd = diff(x)
  f = mean[:, 2 * d:]
  return TimeReference(jnp.concatenate([x, xd, f], -1),
                       jnp.concatenate([xd, diff(xd), diff(f)], -1), cov)


class PhaseModel(NamedTuple):
  """The constants of a phase-driven reproduction (one instance; D = 1 + 3 d).

  Attributes:
    hsmm: `hsmm.TPHSMM`, durations in control steps of the demonstrations' clock.
    a: (P, D, D), b: (P, D) the frames at the start; b_shift: (P, D) their move;
    shift_time, shift_duration: () s (`shift_fraction`).
    onset: (K,) s, when each state begins in the demonstrations' time.
    window: () s, half-width of the path's chord the lead is read along (`path_chord`).
    lead_mask: (d,) 1 on the dims the lead is read along, 0 on the vertical one: there the
      partner's force carries their share of the weight and their height, not their timing.
    r: (2d, 2d) R (Eq. (18)). beta: () in [0, 1], the observation's temper (0: none).
    dt: () s, the control period. omega: () 1/s, the phase filter's bandwidth
      (`phase_filter`). rho_max: () the largest phase rate.
    stiffness: () N/m, k_h, the partner's stiffness the lead is read with.
    v0: () m/s, the speed below which a force implies little lead.
    t_end: () s, the demonstrations' end: the phase stops there.
    path: (T, 3, d) the time-driven reference's positions and their first and second time
      derivatives `[x; x'; x'']` for the frames at the start, on the control times ending at
      t_end (`reproduction.time_reference`; `path_from_reference`): the phase reads it at tau.
    path_moved: (T, 3, d) the same for the frames at the end of their move, `b + b_shift`
      (`path` when they do not move).
  """

  hsmm: hsmm_lib.TPHSMM
  a: jax.Array
  b: jax.Array
  b_shift: jax.Array
  shift_time: jax.Array
  shift_duration: jax.Array
  onset: jax.Array
  window: jax.Array
  lead_mask: jax.Array
  r: jax.Array
  beta: jax.Array
  dt: jax.Array
  omega: jax.Array
  rho_max: jax.Array
  stiffness: jax.Array
  v0: jax.Array
  t_end: jax.Array
  path: jax.Array
  path_moved: jax.Array


class PhaseState(NamedTuple):
  """The carry of `phase_step`: forward (`hsmm.ForwardState`), clock (d_max,) the
  demonstrations' steps each segment age has lasted, tau () s, rho () 1, and at tau the
  direction the lead is read along v (d,) m/s (`lead_mask` times `path_chord`) and the
  reference force fbar (d,) N."""

  forward: hsmm_lib.ForwardState
  clock: jax.Array
  tau: jax.Array
  rho: jax.Array
  v: jax.Array
  fbar: jax.Array


class PhaseInfo(NamedTuple):
  """What a step reports: tau_hat () the partner's phase the force implies (tau + delta, s),
  tau () the phase, rho () its rate, h (K,) the occupancy, u () the force excess along the
  carrying direction (N)."""

  tau_hat: jax.Array
  tau: jax.Array
  rho: jax.Array
  h: jax.Array
  u: jax.Array


def state_onsets(hsmm: hsmm_lib.TPHSMM, dt) -> jax.Array:
  """(K,) s: each state's start in the demonstrations' time, its time mean (frame 0's: the
  frames do not move time) minus half its mean duration."""
  return hsmm.gmm.means[:, 0, 0] - 0.5 * hsmm.duration_mean * dt


def init_phase(pm: PhaseModel, d_max: int, t0) -> PhaseState:
  """The state before the first step: the chain entered from `initial`, tau = t0, rho = 1, the
  reference's rate and force along the carrying direction at t0."""
  dtype = pm.a.dtype
  tau = jnp.asarray(t0, dtype)
  d = pm.path.shape[-1]
  v = pm.lead_mask * path_chord(pm, tau)
  fbar = _gmr_at(product(pm.hsmm.gmm, pm.a, pm.b), tau)[0][2 * d:]
  return PhaseState(hsmm_lib.init_forward(pm.hsmm, d_max), jnp.zeros((d_max,), dtype), tau,
                    jnp.ones((), dtype), v, fbar)


def forward_phase(pm: PhaseModel, fwd: hsmm_lib.ForwardState, clock):
  """(mean () s, variance () s^2): the demonstrations' time of the forward variable (module
  docstring): the expected `onset_i + min(clock_d, L_i) dt` over states and segment ages, L_i
  the state's mean duration (a segment older than it holds the phase at the state's end)."""
  d_max = fwd.log_elapsed.shape[1]
  logp = hsmm_lib._duration_log_probs(pm.hsmm, d_max, None)
  surv = hsmm_lib.survival_at(jax.lax.cumlogsumexp(logp, axis=1, reverse=True), clock)
  w = jax.nn.softmax((fwd.log_elapsed + hsmm_lib._safe_log(surv)).reshape(-1)).reshape(
      logp.shape)
  length = jnp.maximum(pm.hsmm.duration_mean, 1.0)
  when = pm.onset[:, None] + jnp.minimum(clock[None, :], length[:, None]) * pm.dt
  mean = jnp.sum(w * when)
  return mean, jnp.sum(w * (when - mean) ** 2)


def partner_lead(pm: PhaseModel, ps: PhaseState, f):
  """(u () N, delta () s): the sensed force f (d,)'s excess over the reference's along the
  path at the phase tracked so far, and the partner's lead it implies (module docstring):
  the least-squares delta of `f - fbar = k_h v delta`, v the path's chord velocity, with
  v_0 regularizing it where the path rests."""
  excess = f - ps.fbar
  vv = jnp.dot(ps.v, ps.v)
  u = jnp.dot(excess, ps.v) * jax.lax.rsqrt(vv + 1e-12)
  return u, jnp.dot(excess, ps.v) / (pm.stiffness * (vv + pm.v0 * pm.v0))


def phase_filter(pm: PhaseModel, ps: PhaseState, delta):
  """Alpha-beta filter of the lead delta (critically damped, bandwidth omega 1/s): returns the
  phase's increment this step, `rho dt + 2 omega dt delta` clipped to [0, rho_max dt] (s),
  and the new rate `rho + w omega^2 dt delta` clipped to [0, rho_max]. `w = |v|^2 / (|v|^2 +
  v_0^2)` is how much of a lead the force shows at the path's speed |v|: while the path moves
  the rate settles on the partner's tempo with no steady lead; where it rests the rate holds
  the tempo read while it moved."""
  wdt = pm.omega * pm.dt
  vv = jnp.dot(ps.v, ps.v)
  w = vv / (vv + pm.v0 * pm.v0)
  advance = jnp.clip(ps.rho * pm.dt + 2.0 * wdt * delta, 0.0, pm.rho_max * pm.dt)
  return advance, jnp.clip(ps.rho + w * wdt * wdt * delta / pm.dt, 0.0, pm.rho_max)


def path_from_reference(ref: TimeReference) -> jax.Array:
  """(T, 3, d) `[x; x'; x'']` of a time-driven reference (T leading, n = 3 d)."""
  d = ref.state.shape[-1] // 3
  return jnp.stack([ref.state[:, :d], ref.state[:, d:2 * d], ref.rate[:, d:2 * d]], axis=1)


def path_chord(pm: PhaseModel, tau) -> jax.Array:
  """(d,) m/s: the path's mean velocity over `[tau - window, tau + window]` (clipped to the
  demonstrations' times), the direction a partner ahead or behind pulls along, also where
  the path rests for a moment (the hold before the carry)."""
  n = pm.path.shape[0]
  lo = jnp.maximum(tau - pm.window, pm.t_end - (n - 1) * pm.dt)
  hi = jnp.minimum(tau + pm.window, pm.t_end)
  return (path_at(pm, hi)[0] - path_at(pm, lo)[0]) / jnp.maximum(hi - lo, pm.dt)


def path_at(pm: PhaseModel, tau, path=None) -> jax.Array:
  """(3, d) `path` (default `pm.path`) at the phase tau, linear between control times (held
  beyond them)."""
  path = pm.path if path is None else path
  n = path.shape[0]
  s = jnp.clip((tau - pm.t_end) / pm.dt + (n - 1), 0.0, n - 1.0)
  i = jnp.minimum(jnp.floor(s), n - 2).astype(jnp.int32)
  w = s - i
  return (1.0 - w) * path[i] + w * path[i + 1]


def _gmr_at(gmm: GMM, tau):
  m, c = gmr_trajectory(gmm, jnp.reshape(tau, (1,)))
  return m[0], c[0]


def phase_reference(pm: PhaseModel, tau, rate, t, tempo=1.0):
  """The reference of a control step at the phase tau, run at `rate` (demonstrations' s per
  s), with the frames as they are at t, for a partner at `tempo` (module docstring).

  The position blends the time-driven paths of the frames at the start and at the end of
  their move by the part of the move done, `x = x_0(tau) + s(t) (x_1(tau) - x_0(tau))`
  (`path_at`, `shift_fraction`): both are smooth paths, so the blend is (GMR's raw position
  is not: its difference between two frame sets jumps where components hand over). Velocity
  and acceleration are its total derivatives along `(tau + rate s, t + s)`, so c of Eq. (22)
  has no position row. The force and the covariance are GMR's at tau for the frames at t,
  the force's horizontal components (`lead_mask`) times the tempo: the demonstrated partners
  trailed the teacher, and a trailing partner's force grows with the carry's speed.

  Returns:
    (state (3 d,) `[x; xd; f]`, rate (3 d,) `[xd; xdd; fd]`, covariance (3 d, 3 d)).
  """
  d = pm.path.shape[-1]
  one = jnp.ones_like(t)

  def part(s):
    return shift_fraction(t + s, pm.shift_time, pm.shift_duration)

  (f0, f1), (_, f2) = jax.jvp(lambda s: jax.jvp(part, (s,), (one,)), (0.0 * t,), (one,))
  p0 = path_at(pm, tau)
  dp = path_at(pm, tau, pm.path_moved) - p0
  x = p0[0] + f0 * dp[0]
  vel = rate * (p0[1] + f0 * dp[1]) + f1 * dp[0]
  acc = rate * rate * (p0[2] + f0 * dp[2]) + 2.0 * rate * f1 * dp[1] + f2 * dp[0]

  def gmr(s):  # GMR's mean and covariance at tau + rate s for the frames b_{t + s}
    b_s = frames_at(pm.b, pm.b_shift, t + s, pm.shift_time, pm.shift_duration)
    return _gmr_at(product(pm.hsmm.gmm, pm.a, b_s), tau + rate * s)

  (mean, cov), (mean_rate, _) = jax.jvp(gmr, (0.0 * t,), (one,))  # cov's tangent: unused
  scale = 1.0 + pm.lead_mask * (tempo - 1.0)
  state = jnp.concatenate([x, vel, scale * mean[2 * d:]])
  ref_rate = jnp.concatenate([vel, acc, scale * mean_rate[2 * d:]])
  return state, ref_rate, cov


def step_gains(state, rate, cov, r, **gain_options) -> ImpedanceGains:
  """The gains of one control step (Eqs. (18)-(22), Eq. (21) solved for this step alone)."""
  g = gains_lib.impedance_gains(state[None], cov[None], r, dt=1.0, reference_rate=rate[None],
                                mode="infinite", care_solver="per_step", **gain_options)
  return jax.tree.map(lambda v: v[0], g)


def phase_step(pm: PhaseModel, ps: PhaseState, zeta, t, obs_dims, **gain_options):
  """One control step of the phase-driven reproduction (module docstring).

  Args:
    pm: PhaseModel. ps: PhaseState. zeta: (n,) the sensed `[x; xd; f]` at the step's start.
    t: () s, the time of the step. obs_dims: static dims of `[t; zeta]` observed (1..n).
    gain_options: `gains.impedance_gains` options (cov_floor, coupling, force_gain_bound,
      feedforward).

  Returns:
    (PhaseState, ImpedanceGains of the step (no T axis), PhaseInfo).
  """
  d = pm.path.shape[-1]
  t = jnp.asarray(t, pm.a.dtype)  # the loop's clock may be wider than the model
  b_t = frames_at(pm.b, pm.b_shift, t, pm.shift_time, pm.shift_duration)
  gmm = product(pm.hsmm.gmm, pm.a, b_t)
  xi = jnp.concatenate([jnp.reshape(t, (1,)).astype(zeta.dtype), zeta])
  idx = tuple(obs_dims)
  log_obs = pm.beta * hsmm_lib.observation_loglik(gmm, xi[jnp.asarray(idx)], idx)
  u, delta = partner_lead(pm, ps, zeta[2 * d:3 * d])
  # with observations, the forward variable's phase (of the steps so far) corrects the lead
  lead = delta + jnp.where(pm.beta > 0, forward_phase(pm, ps.forward, ps.clock)[0] - ps.tau,
                           0.0)
  advance, rho = phase_filter(pm, ps, lead)
  tau = jnp.minimum(ps.tau + advance, pm.t_end)
  rate = jnp.where(tau < pm.t_end, advance / pm.dt, 0.0)
  steps = advance / pm.dt  # demonstrations' steps this control step
  clock = jnp.concatenate([steps[None], ps.clock[:-1] + steps])
  fwd = hsmm_lib.warped_forward_step(pm.hsmm, ps.forward, clock, steps, log_obs)
  state, ref_rate, cov = phase_reference(pm, tau, rate, t, rho)
  g = step_gains(state, ref_rate, cov, pm.r, **gain_options)
  v, fbar = pm.lead_mask * path_chord(pm, tau), state[2 * d:]
  return (PhaseState(fwd, clock, tau, rho, v, fbar), g,
          PhaseInfo(ps.tau + delta, tau, rate, fwd.h, u))
