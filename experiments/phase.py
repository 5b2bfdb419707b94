"""Phase-driven reproduction in the experiments: `control.phase`, the partner's
tempo and pauses (`rollout.partner_tempo`, `rollout.partner_pause`) and a target that moves
during the carry (`rollout.target_shift`, `target_shift_time`, `target_shift_duration`).

  fit_hsmm(model, X, demos, control_dt)   the TP-HSMM of the learned TP-GMM: its states are
                                          the components; transitions and durations from
                                          the demonstrations' most responsible states
                                          (`tpgmm_jax.hsmm_fit.estimate_semi_markov`), the
                                          durations adapting to the force along the carrying
                                          direction, in control steps
  online(config, hsmm, A, b, b_shift, ...) the per-lane `sims.phase.Online` controllers
  moving_gains(...)                       time-driven gains for frames that move (the product
                                          per control step)
  partners(config, humans, key)           the partners at their drawn tempo, pause and with
                                          the target's move
  progress_error(times, tau, humans)      per rollout: the phase estimate against the
                                          partner's true progress
  run_controllers(config, env, ...)       what the reproduce kind simulates: the gains (moved
                                          frames) and, for hsmm, the controllers

`experiments.simulate.run` applies `partners` and extends the rollouts until the slowest
partner lets go (`horizon`, `hold_last`); `experiments.phase_study` compares the two modes on
one config's frames and partners.
"""

import jax
import jax.numpy as jnp
import numpy as np

import sims
import tpgmm_jax as tg
from sims import robots
from sims import phase as sims_phase
from tpgmm_jax import online as online_lib
from tpgmm_jax.hsmm import TPHSMM
from tpgmm_jax.hsmm_fit import estimate_semi_markov, state_sequences
from tpgmm_jax.reproduction import reference_floor

DURATION_REG = 1.0  # steps^2 of the demonstrations' sampling, added to each duration variance
SLOPE_REG = 1.0  # N^2 ridge on the duration slope's denominator


def carry_axis(b, d: int) -> np.ndarray:
  """(..., d) unit vectors start -> target of frames b (..., P, D) (positions dims 1..d)."""
  v = np.asarray(b)[..., 1, 1:1 + d] - np.asarray(b)[..., 0, 1:1 + d]
  return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def fit_hsmm(model: tg.TPGMM, X, demos, control_dt: float) -> TPHSMM:
  """The TP-HSMM of `model` (module docstring); durations in control steps.

  u, the adaptive durations' input, is the sensed force along the carrying direction (N).
  """
  data = np.asarray(demos.data)
  d = (data.shape[-1] - 1) // 3
  states = state_sequences(model, X)
  axis = carry_axis(np.asarray(demos.b), d)
  if axis.ndim == 3:  # frames over time: take the first step's
    axis = axis[:, 0]
  u = np.einsum("ntk,nk->nt", data[..., 1 + 2 * d:1 + 3 * d], axis)
  dtype = model.means.dtype
  init, trans, mean, slope, std = estimate_semi_markov(
      states, int(model.means.shape[0]), jnp.asarray(u, dtype), duration_reg=DURATION_REG,
      slope_reg=SLOPE_REG)
  ratio = float(np.mean(np.diff(data[:, :, 0], axis=1))) / control_dt
  return TPHSMM(model, init, trans, mean * ratio, slope * ratio, std * ratio)


def d_max(hsmm: TPHSMM, slowest: float) -> int:
  """Control steps a state may last: its mean at the slowest tempo plus 4 std, twice over
  (a pause), at least 10."""
  m = np.asarray(hsmm.duration_mean) / max(slowest, 0.1) + 4 * np.asarray(hsmm.duration_std)
  return int(max(10, np.ceil(2.0 * m.max())))


def lead_mask(d: int) -> np.ndarray:
  """(d,) the dims the partner's lead is read along: all but the last, the vertical of every
  robot (`PhaseModel.lead_mask`)."""
  return np.concatenate([np.ones(d - 1), np.zeros(1)])


def target_shift(config, b, d: int) -> np.ndarray:
  """(B, P, D) the frames' move: `rollout.target_shift` on the target frame's origin (frame
  1); zeros when none."""
  out = np.zeros(np.shape(b))
  shift = config.rollout.target_shift
  if shift:
    out[:, 1, 1:1 + d] = np.asarray(shift, np.float64)[:d]
  return out


def gain_options(config) -> tuple:
  c = config.control
  return (("cov_floor", tuple(float(x) for x in c.cov_floor)), ("coupling", c.coupling),
          ("force_gain_bound", float(c.force_gain_bound)), ("feedforward", bool(c.feedforward)))


def paths(config, model: tg.TPGMM, a, b, times, dtype) -> jax.Array:
  """(B, T, 3, d) the time-driven references' paths (`control.reference`) for frames
  A (B, P, D, D), b (B, P, D) (`online.path_from_reference`)."""
  c = config.control
  t = jnp.asarray(times, dtype)
  floor = reference_floor(tuple(c.cov_floor))

  def one(a1, b1):
    return online_lib.path_from_reference(tg.time_reference(
        tg.product(model, a1, b1), t, config.rollout.control_dt, c.reference, floor))

  return jax.jit(jax.vmap(one))(jnp.asarray(a, dtype), jnp.asarray(b, dtype))


def online(config, hsmm: TPHSMM, a, b, b_shift, cost, times, dtype) -> sims_phase.Online:
  """B phase-driven controllers for frames A (B, P, D, D), b (B, P, D) moving by b_shift."""
  ro, c = config.rollout, config.control
  n = a.shape[0]
  d = (a.shape[-1] - 1) // 3
  f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
  rep = lambda v: jnp.broadcast_to(f(v), (n,) + np.shape(v))  # noqa: E731
  hs = jax.tree.map(lambda v: rep(v), hsmm)
  dt = ro.control_dt
  pm = online_lib.PhaseModel(
      hsmm=hs, a=f(a), b=f(b), b_shift=f(b_shift),
      shift_time=rep(ro.target_shift_time), shift_duration=rep(ro.target_shift_duration),
      onset=rep(online_lib.state_onsets(hsmm, dt)), window=rep(c.hsmm_window),
      lead_mask=f(np.broadcast_to(lead_mask(d), (n, d))), r=rep(cost),
      beta=rep(c.hsmm_beta), dt=rep(dt), omega=rep(c.hsmm_bandwidth), rho_max=rep(2.0),
      stiffness=rep(c.hsmm_partner_stiffness), v0=rep(c.hsmm_v0), t_end=rep(float(times[-1])),
      path=paths(config, hsmm.gmm, a, b, times, dtype),
      path_moved=paths(config, hsmm.gmm, a, np.asarray(b) + np.asarray(b_shift), times, dtype))
  tempo = ro.partner_tempo or (1.0, 1.0)
  return sims_phase.Online(model=pm, t0=rep(float(times[0])),
                           d_max=d_max(hsmm, min(tempo)), obs_dims=tuple(range(1, 1 + 3 * d)),
                           gain_options=gain_options(config))


def moving_gains(config, model: tg.TPGMM, a, b, b_shift, cost, times, dtype):
  """Time-driven gains (B, T leading) for frames that move by b_shift (B, P, D) at
  `rollout.target_shift_time` (`tpgmm_jax.online.moving_time_reference`)."""
  ro, c = config.rollout, config.control
  t = jnp.asarray(times, dtype)
  dt = jnp.asarray(ro.control_dt, dtype)
  floor = reference_floor(tuple(c.cov_floor))

  def one(a1, b1, s1):
    b_t = jax.vmap(lambda tt: online_lib.frames_at(b1, s1, tt, ro.target_shift_time,
                                                   ro.target_shift_duration))(t)
    ref = online_lib.moving_time_reference(model, a1, b_t, t, dt, floor)
    return tg.impedance_gains(ref.state, ref.covariance, cost, dt=dt, reference_rate=ref.rate,
                              mode=c.horizon, **dict(gain_options(config)))

  return jax.jit(jax.vmap(one))(jnp.asarray(a, dtype), jnp.asarray(b, dtype),
                                jnp.asarray(b_shift, dtype))


def partners(config, humans: sims.HumanParams, key, carry_mid=None) -> sims.HumanParams:
  """`humans` (B leading) at tempos drawn uniformly in `rollout.partner_tempo` (per rollout),
  pausing `rollout.partner_pause` s (drawn likewise) at the middle of their carry, and seeing
  the target move (`rollout.target_shift*`)."""
  ro = config.rollout
  n = humans.tempo.shape[0]
  dtype = humans.tempo.dtype
  k1, k2 = jax.random.split(key)
  lo, hi = ro.partner_tempo or (1.0, 1.0)
  tempo = jax.random.uniform(k1, (n,), dtype, lo, hi)
  plo, phi = ro.partner_pause or (0.0, 0.0)
  pause = jax.random.uniform(k2, (n,), dtype, plo, phi)
  mid = 0.5 * (humans.path_start + humans.path_end) if carry_mid is None else carry_mid
  h = sims.human.with_tempo(humans, tempo, pause_start=humans.path_start + (mid - humans.path_start)
                            / tempo, pause_length=pause)
  if ro.target_shift:
    d = humans.goal_shift.shape[-1]
    h = sims.human.with_target_shift(h, np.asarray(ro.target_shift)[:d], ro.target_shift_time,
                                     ro.target_shift_duration)
  return h


def progress_error(times, tau, human: sims.HumanParams, window=None) -> dict:
  """Per rollout (B,): the phase estimate tau (B, T) against the partner's true progress
  (`sims.human.progress`) while the partner holds the object: RMS and largest |tau - p| (s),
  and the final lag (s, at the release)."""
  t = np.asarray(times)
  prog = np.asarray(jax.vmap(lambda h: jax.vmap(lambda s: sims.human.progress(h, s))(
      jnp.asarray(t, human.tempo.dtype)))(human))
  held = (t[None] >= np.asarray(human.grasp_time)[:, None]) & (
      t[None] <= np.asarray(human.release_time)[:, None])
  err = np.where(held, np.asarray(tau) - prog, 0.0)
  cnt = np.maximum(held.sum(-1), 1)
  i_rel = np.clip(np.round((np.asarray(human.release_time) - t[0]) / (t[1] - t[0])), 0,
                  len(t) - 1).astype(int)
  b = np.arange(len(i_rel))
  return {"rms_s": np.sqrt((err ** 2).sum(-1) / cnt), "max_s": np.abs(err).max(-1),
          "at_release_s": (np.asarray(tau) - prog)[b, i_rel], "progress": prog}


def check_reach(env, targets, moves, shift) -> None:
  """Raises ValueError (before tracing) when a moved target (B, d) + (B, d) is out of reach."""
  moved = np.asarray(targets, np.float64)[..., :env.dim] + np.asarray(moves, np.float64)
  if env.dim == 3:
    ok = robots.of(env).reachable(env, moved)
    if not np.all(ok):
      raise ValueError(f"rollout.target_shift: {list(shift)} m moves the target of frame sets "
                       f"{np.nonzero(~ok)[0].tolist()} out of the arm's reach (e.g. to "
                       f"{np.round(moved[~ok][0], 3).tolist()}); move it less or another way")


def horizon(times, base: sims.HumanParams, humans: sims.HumanParams, control_dt: float) -> int:
  """Control steps of a rollout that lets the slowest partner finish: the demonstrations'
  steps plus the longest delay of a release over the partner at the demonstrations' tempo
  (`base`, whose lanes `humans` repeats per condition)."""
  n = np.shape(base.release_time)[0]
  delay = np.asarray(humans.release_time).reshape(-1, n) - np.asarray(base.release_time)[None]
  return len(times) + int(np.ceil(max(float(delay.max()), 0.0) / control_dt))


def hold_last(gains, n_t: int):
  """Gains (B, T, ...) extended to n_t control steps by holding the last one (the reference
  at rest at the target, its gains)."""
  def pad(v):
    extra = n_t - v.shape[1]
    return jnp.concatenate([v, jnp.repeat(v[:, -1:], extra, axis=1)], axis=1) if extra else v
  return jax.tree.map(pad, gains)


def run_controllers(config, env, model: tg.TPGMM, X, demos, rep: tg.Reproduction, frames, cost,
                    times):
  """What the `reproduce` kind simulates for `control.phase` and `rollout.target_shift`.

  Args:
    rep: the time-driven reproduction of the 1 + B frame sets `frames` (A, b).
    cost: (2d, 2d) R.

  Returns:
    (gains (1 + B, T leading): `rep.gains`, or the product per control step when the target
    moves (`moving_gains`); online: None, or the phase-driven controllers
    (`sims.phase.Online`, 1 + B leading) when `control.phase = hsmm`).
  """
  a, b = (np.asarray(x) for x in frames)
  d, dtype = env.dim, env.dtype
  shift = target_shift(config, b, d)
  gains = rep.gains
  if config.rollout.target_shift:
    check_reach(env, b[:, 1, 1:1 + d], shift[:, 1, 1:1 + d], config.rollout.target_shift)
    gains = moving_gains(config, model, a, b, shift, jnp.asarray(cost, dtype), times, dtype)
  if config.control.phase != "hsmm":
    return gains, None
  hsmm = fit_hsmm(model, X, demos, config.rollout.control_dt)
  return gains, online(config, hsmm, a, b, shift, cost, times, dtype)
