"""Online reproduction: the reference and the gains of one control step from the
frames as they are at that step and, in the phase-driven mode, from the HSMM forward variable.

Per control step t (`phase_step`, one pure function of one instance; scan it, vmap it):

  A_t, b_t        = frames_at(...)                       the frames as they are now
  gmm_t           = product(hsmm.gmm, A_t, b_t)           Eqs. (6)-(8)
  state           = forward_step(hsmm, state, beta log N_i(zeta_t), u_t)   (hsmm.py)
  tau_hat         = forward_phase(...)                     the demonstrations' time the
                    forward variable puts the task at: sum over states i and segment ages d
                    of P(s_t = i, age d | zeta_1..t) (onset_i + min(d, L_i) dt)
  tau, rho        = phase_filter(tau_hat)                 phase and its rate (dtau/dt)
  zetabar, Sigma  = GMR on time at tau (Eqs. (10)-(15)) with the velocity scaled by rho:
                    [x(tau); rho xd(tau); f(tau)]; its rate [xdbar; rho^2 xd'(tau);
                    rho f'(tau)] (exact derivatives in tau, `jax.jvp`), so that c of Eq. (22)
                    has no position row (the reference moves at its own velocity)
  gains           = impedance_gains(zetabar, Sigma, R) for that one step: Eq. (21)'s CARE
                    (a solve per control step, `care.solve_care_result`), Eqs. (18)-(22)

The forward variable's own state-driven GMR (`hsmm.state_gmr`) holds each state's mean (a
staircase of K points); here it gives the phase, and GMR on time at that phase gives a
reference that moves within a state as the time-driven one does (at tau = t they are the
same GMR). With moving frames and `phase` off, `moving_time_reference` is the time-driven
reference with the product taken per control step (vmapped over t).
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
    hsmm: `hsmm.TPHSMM`, durations in control steps.
    a: (P, D, D), b: (P, D) the frames at the start; b_shift: (P, D) their move;
    shift_time, shift_duration: () s (`shift_fraction`).
    onset: (K,) s, when each state begins in the demonstrations' time.
    axis: (d,) unit vector of the carrying direction (start -> target): u = f . axis.
    r: (2d, 2d) R (Eq. (18)). beta: () in (0, 1], the observation's temper.
    dt: () s, the control period. omega: () 1/s, the phase filter's bandwidth
      (`phase_filter`).
    rho_max: () the largest phase rate.
  """

  hsmm: hsmm_lib.TPHSMM
  a: jax.Array
  b: jax.Array
  b_shift: jax.Array
  shift_time: jax.Array
  shift_duration: jax.Array
  onset: jax.Array
  axis: jax.Array
  r: jax.Array
  beta: jax.Array
  dt: jax.Array
  omega: jax.Array
  rho_max: jax.Array


class PhaseState(NamedTuple):
  """The carry of `phase_step`: forward (`hsmm.ForwardState`), tau () s, rho () 1."""

  forward: hsmm_lib.ForwardState
  tau: jax.Array
  rho: jax.Array


class PhaseInfo(NamedTuple):
  """What a step reports: tau_hat () the forward variable's raw phase (s), tau () the filtered
  one, rho () its rate, h (K,) the occupancy, u () the adaptive-duration input (N)."""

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
  """The state before the first step: the chain entered from `initial`, tau = t0, rho = 1."""
  dtype = pm.a.dtype
  return PhaseState(hsmm_lib.init_forward(pm.hsmm, d_max), jnp.asarray(t0, dtype),
                    jnp.ones((), dtype))


def forward_phase(pm: PhaseModel, fwd: hsmm_lib.ForwardState, u):
  """(mean () s, variance () s^2): the demonstrations' time of the forward variable (module docstring): the expected
  `onset_i + min(d, L_i) dt` over states and segment ages, `L_i = a_i + b_i u` the state's
  expected length (an age beyond it holds the phase at the state's end)."""
  d_max = fwd.log_elapsed.shape[1]
  u = jnp.zeros((), pm.dt.dtype if hasattr(pm.dt, "dtype") else float) if u is None else u
  logp = hsmm_lib._duration_log_probs(pm.hsmm, d_max, u)
  log_surv = jax.lax.cumlogsumexp(logp, axis=1, reverse=True)
  w = jax.nn.softmax((fwd.log_elapsed + log_surv).reshape(-1)).reshape(logp.shape)
  ages = jnp.arange(1, d_max + 1, dtype=logp.dtype)
  length = jnp.maximum(pm.hsmm.duration_mean + pm.hsmm.duration_slope * u, 1.0)
  when = pm.onset[:, None] + jnp.minimum(ages[None, :], length[:, None]) * pm.dt
  mean = jnp.sum(w * when)
  return mean, jnp.sum(w * (when - mean) ** 2)


def phase_filter(pm: PhaseModel, ps: PhaseState, tau_hat):
  """Alpha-beta filter of the phase (critically damped, bandwidth omega 1/s): tau follows
  tau_hat with no steady lag at a constant rate; rho, its rate, is clipped to [0, rho_max].
  Returns (tau, rho)."""
  wdt = pm.omega * pm.dt
  pred = ps.tau + ps.rho * pm.dt
  resid = tau_hat - pred
  return pred + 2.0 * wdt * resid, jnp.clip(ps.rho + wdt * wdt * resid / pm.dt, 0.0,
                                            pm.rho_max)


def phase_reference(gmm: GMM, tau, rho):
  """GMR on time at the phase tau, velocity scaled by the phase rate rho: (state (n,), rate
  (n,), covariance (n, n)) (module docstring)."""
  def at(s):
    m, c = gmr_trajectory(gmm, s[None])
    return m[0], c[0]

  (mean, cov), (dmean, _) = jax.jvp(at, (tau,), (jnp.ones_like(tau),))
  d = mean.shape[-1] // 3
  x, xd, f = mean[:d], rho * mean[d:2 * d], mean[2 * d:]
  state = jnp.concatenate([x, xd, f])
  rate = jnp.concatenate([xd, rho * rho * dmean[d:2 * d], rho * dmean[2 * d:]])
  return state, rate, cov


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
  d = pm.axis.shape[0]
  b_t = frames_at(pm.b, pm.b_shift, t, pm.shift_time, pm.shift_duration)
  gmm = product(pm.hsmm.gmm, pm.a, b_t)
  xi = jnp.concatenate([jnp.reshape(t, (1,)).astype(zeta.dtype), zeta])
  idx = tuple(obs_dims)
  log_obs = pm.beta * hsmm_lib.observation_loglik(gmm, xi[jnp.asarray(idx)], idx)
  u = jnp.dot(zeta[2 * d:3 * d], pm.axis)
  fwd = hsmm_lib._forward_step(pm.hsmm, ps.forward, log_obs, u)
  tau_hat, _ = forward_phase(pm, fwd, u)
  tau, rho = phase_filter(pm, ps, tau_hat)
  state, rate, cov = phase_reference(gmm, tau, rho)
  g = step_gains(state, rate, cov, pm.r, **gain_options)
  return PhaseState(fwd, tau, rho), g, PhaseInfo(tau_hat, tau, rho, fwd.h, u)
