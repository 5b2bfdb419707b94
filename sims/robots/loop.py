"""The closed loop every robot shares: learned impedance (Eq. (5)) -> the robot's own
operational-space step (Eq. (2)) and physics, with the simulated partner.

`rollout` is one pure function of one rollout (`lax.scan` over the T control steps, a nested
scan over the `n_sub` physics steps of each); callers `jax.vmap` it over tasks, partners,
keys and controller parameters, and `jax.grad` through it (the per-control-step body is
`jax.checkpoint`ed when `env.checkpoint`). Gains and references are held for a control step
(zero-order hold); the impedance law and the robot's controller run at the physics rate on
the latest state and the latest force reading (the sample of the previous physics step).

What is the robot's and what is the loop's: a robot module (`sims.robots.arm`,
`sims.robots.planar`) gives `start` (the initial `State`, the IK residual and a constant of
the rollout) and `physics_step` (sense, Eq. (5), its controller, the partner, physics: a
`Step`); the loop integrates model (b)'s partner
force, freezes an unstable lane, sums the efforts, records the `Trajectory` and computes the
`Metrics` the same way for every robot and any spatial dimension d.

A rollout that goes unstable (non-finite state, or a speed above `env.vel_limit`) is frozen
at its last good state and flagged (`metrics.finite = False`): it neither poisons the other
lanes of a batch nor produces NaN metrics; `summarize` counts such rollouts.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sims import human as human_lib
from tpgmm_jax import ImpedanceGains, _validate

# XLA options that roughly halve MJX compile times on the CPU (slower code): for tests.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


class Sample(NamedTuple):
  """One recorded row (the state at the start of a control step); d the spatial dimension.

  Attributes:
    x, xd: (d,) end-effector position, velocity. f: (d,) the force the controller feeds
    back (the arms: the payload-compensated wrist force, `sims.sensing`). f_raw: (d,) the raw
    reading (object on arm, untared; the planar robot: f). q: (nv,) joints. tau: (nv,)
    applied (clipped) actuator efforts. u: (d,) commanded acceleration (Eq. (5)). f_human:
    (d,) the person's active force (at the handle beyond holding their share of the weight,
    plus a push at the grip, `sims.human.push_force`).
  """

  x: jax.Array
  xd: jax.Array
  f: jax.Array
  f_raw: jax.Array
  q: jax.Array
  tau: jax.Array
  u: jax.Array
  f_human: jax.Array


Trajectory = NamedTuple("Trajectory", [("time", jax.Array)] + list(
    Sample.__annotations__.items()))
Trajectory.__doc__ = """Recorded at the start of each control step: time (T,) s, then `Sample`'s
fields with a leading T axis."""


class Metrics(NamedTuple):
  """Per-rollout figures (integrals over the physics steps).

  Attributes:
    placement_error: () m, |x - x^T| at the control step nearest the partner's release.
    reference_miss: () m, |xbar - x^T| there: how far the learned reference itself misses.
    release_tracking: () m, |x - xbar| there: the controller's part of the placement error.
    tracking_error: () m, RMS over the T steps of |x_t - xbar_t|.
    robot_effort: () integral of |u|^2 dt (m^2/s^3).
    human_effort: () integral of |f_h|^2 dt (N^2 s), the partner's active force.
    peak_force: () N, max |f| of the fed-back force (the partner's, sensed).
    saturation: () fraction of physics steps with an actuator at its limit.
    ik_error: () residual of the initial-pose IK (m + rad; 0 where the robot needs none).
    ik_ok: () bool, `ik_error <= env.ik_tol` (a rollout that did not start where it should
      is left out of the statistics, like an unstable one).
    finite: () bool, False when the rollout went unstable (then frozen at its last state).
  """

  placement_error: jax.Array
  reference_miss: jax.Array
  release_tracking: jax.Array
  tracking_error: jax.Array
  robot_effort: jax.Array
  human_effort: jax.Array
  peak_force: jax.Array
  saturation: jax.Array
  ik_error: jax.Array
  ik_ok: jax.Array
  finite: jax.Array


class RolloutResult(NamedTuple):
  """traj: Trajectory (T leading); metrics: Metrics; online: None (time-driven gains), or
  the phase-driven run's per-step record (`OnlineRecord`, T leading)."""

  traj: Trajectory
  metrics: Metrics
  online: object = None


class OnlineRecord(NamedTuple):
  """The per-control-step output of an online controller (T leading): gains (ImpedanceGains
  without riccati), info (the controller's report, e.g. `tpgmm_jax.online.PhaseInfo`)."""

  gains: ImpedanceGains
  info: object


class State(NamedTuple):
  """A robot's state between physics steps (the fields every robot has).

  Attributes:
    d: mjx.Data. reading: the latest force sample (the arms: a `sensing.WristReading`; the
    planar robot: (2,) N). grip: where the partner took the handle (`human.update_grip`).
  """

  d: object
  reading: object
  grip: object


class Step(NamedTuple):
  """A robot's physics step: the next `State` (kinematics still of the step's start), the
  recorded `Sample`, zeta (3d,) the state `[x; xd; f]` the gains saw, saturated () bool
  (an actuator at its limit), good () bool (finite, within the speed limit)."""

  state: State
  sample: Sample
  zeta: jax.Array
  saturated: jax.Array
  good: jax.Array


class Sums(NamedTuple):
  """Running integrals and maxima over the physics steps of a rollout (all ())."""

  robot_effort: jax.Array
  human_effort: jax.Array
  saturated_steps: jax.Array
  peak_force: jax.Array


class Carry(NamedTuple):
  """The loop's state: the robot's `State`, f_b (d,) model (b)'s integrated force, ok ()
  bool (still stable), the `Sums` and the `Sample` recorded at the control step's start."""

  state: State
  f_b: jax.Array
  ok: jax.Array
  sums: Sums
  rec: Sample


class OnlineCarry(NamedTuple):
  """The loop's state with an online controller: the inner `Carry`, the controller's
  state and zeta (3d,) the last sensed `[x; xd; f]` (the previous physics step's)."""

  inner: Carry
  control: object
  zeta: jax.Array


def check_gains(gains: ImpedanceGains, d: int = 3, batch: tuple = (), finite: bool = True
                ) -> int:
  """Shape (and, with `finite`, finiteness) checks, before tracing, of gains (spatial
  dimension d) with leading `batch` dims; returns T."""
  nb = len(batch)
  _validate.check_ndim("gains.reference", gains.reference, (2 + nb,),
                       "(B, T, n)" if nb else "(T, n)")
  t = int(np.shape(gains.reference)[nb])
  n = 3 * d
  want = dict(reference=(t, n), stiffness=(t, d, d), damping=(t, d, d), force_gain=(t, d, d),
              feedforward=(t, d), human_gain=(t, d, n), human_feedforward=(t, d))
  for name, shape in want.items():
    _validate.check_shape(f"gains.{name}", getattr(gains, name), tuple(batch) + shape)
    if finite:
      _validate.check_finite(f"gains.{name}", getattr(gains, name))
  if t < 1:
    raise ValueError("gains.reference: expected at least one control step (T >= 1)")
  return t


def safe_norm(x: jax.Array) -> jax.Array:
  """|x| (x: (..., n)) whose gradient is 0, not NaN, at x = 0 (the fed-back force is
  exactly 0 before the grasp; `jnp.linalg.norm`'s gradient there is 0/0)."""
  sq = jnp.sum(x * x, axis=-1)
  pos = sq > 0
  return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _detach(ok: jax.Array, tree):
  """`tree`'s float leaves, detached from the gradient once the lane is frozen.

  A frozen lane keeps stepping its last good state and its outputs are discarded
  (`jnp.where(ok, new, old)`), so they receive a zero cotangent; but zero times the NaN or
  infinite partials of a blown-up step is NaN. Routing a dead lane's inputs through
  `stop_gradient` drops those partials exactly: one unstable rollout cannot poison the
  gradient of a batch (its own gradient is that of its last good step).
  """
  def detach(a):
    if not jnp.issubdtype(jnp.result_type(a), jnp.floating):
      return a
    return jnp.where(ok, a, jax.lax.stop_gradient(a))
  return jax.tree.map(detach, tree)


def _detach_state(ok, s: State) -> State:
  d = s.d.replace(qpos=_detach(ok, s.d.qpos), qvel=_detach(ok, s.d.qvel))
  return State(d, _detach(ok, s.reading), _detach(ok, s.grip))


def _freeze(ok, new: State, old: State) -> State:
  """`new` where ok; else the joint state and reading of `old` (an unstable lane stops)."""
  keep = lambda n, o: jnp.where(ok, n, o)  # noqa: E731
  d = new.d.replace(qpos=keep(new.d.qpos, old.d.qpos), qvel=keep(new.d.qvel, old.d.qvel))
  return State(d, jax.tree.map(keep, new.reading, old.reading), new.grip)


def _cast(tree, dtype):
  return jax.tree.map(lambda a: jnp.asarray(a, dtype) if jnp.issubdtype(jnp.result_type(a),
                                                                          jnp.floating)
                      else a, tree)


def _like(new, old):
  """`new` cast to the dtypes of `old`, leaf by leaf (a scan carry keeps its types even when
  `jax_enable_x64` lets MJX's static float64 constants promote a float32 model)."""
  return jax.tree.map(lambda n, o: jnp.asarray(n, o.dtype), new, old)


def metrics(env, traj: Trajectory, reference, target_pos, release_time, sums: Sums, ik_err,
            ok) -> Metrics:
  """The Metrics of one rollout from its trajectory (T leading), the reference (T, 3d), x^T
  (d,), the partner's release time (s), the sums and the initial pose's IK residual."""
  n_steps, d = traj.x.shape
  i_rel = jnp.clip(jnp.round(release_time / env.control_dt), 0, n_steps - 1).astype(jnp.int32)
  ref = reference[:, :d]
  x = traj.x
  return Metrics(
      placement_error=jnp.linalg.norm(x[i_rel] - target_pos),
      reference_miss=jnp.linalg.norm(ref[i_rel] - target_pos),
      release_tracking=jnp.linalg.norm(x[i_rel] - ref[i_rel]),
      tracking_error=jnp.sqrt(jnp.mean(jnp.sum((x - ref) ** 2, axis=-1))),
      robot_effort=sums.robot_effort, human_effort=sums.human_effort,
      peak_force=sums.peak_force, saturation=sums.saturated_steps / (n_steps * env.n_sub),
      ik_error=ik_err, ik_ok=ik_err <= env.ik_tol, finite=ok)


def rollout(robot, env, gains: ImpedanceGains, task, human: human_lib.HumanParams,
            key: jax.Array, q0: jax.Array | None = None, online=None) -> RolloutResult:
  """One closed-loop rollout of T control steps (T = len(gains.reference)) of `robot` (its
  module: `start`, `physics_step`) on `env`.

  Args:
    gains: ImpedanceGains (spatial dimension d = env.dim) with a T axis (riccati/converged
      unused).
    task: one `sims.Task` ((d,), (d, d) fields); the partner carries the handle to
      `target_pos` (plus the handle's offset from the end-effector).
    human: one HumanParams ((M, d) pulse forces); its grasp/release times are also when the
      object is lifted and set down.
    key: PRNG key (sensor noise).
    q0: (nv,) initial joints (the arms; default: IK to `gains.reference[0, :d]`).
    online: None (the gains as given, held per control step), or a controller computing each
      step's gains from what the robot senses (`sims.phase.Online`: `init()`, `step(state,
      zeta, t) -> (state, ImpedanceGains row, info)`); `gains` then gives T and the start
      (`reference[0]`) only. The metrics' reference is then the online one.

  Returns:
    RolloutResult with Trajectory (T, ...), Metrics () and, with `online`, its OnlineRecord.
  """
  n_steps = check_gains(gains, env.dim)
  human_lib.check_human(human)
  dtype = env.dtype
  gains, task, human = _cast(gains, dtype), _cast(task, dtype), _cast(human, dtype)
  state0, ik_err, const = robot.start(env, gains, task, human, q0)
  dt = jnp.asarray(env.physics_dt, dtype)
  zeros = jnp.zeros(env.dim, dtype)

  def physics_step(c: Carry, sub, g, t0, key_t):
    g = _detach(c.ok, g)
    t = t0 + sub * dt
    st = robot.physics_step(env, _detach_state(c.ok, c.state), const, g, t, task, human,
                            _detach(c.ok, c.f_b), jax.random.fold_in(key_t, sub))
    held = (t >= human.grasp_time) & (t <= human.release_time)
    v = human_lib.optimal_rate(g.human_gain, g.human_feedforward, st.zeta, g.reference)
    f_b = jnp.where(held, c.f_b + dt * v, zeros)
    ok = c.ok & st.good & jnp.all(jnp.isfinite(f_b))
    live = ok.astype(dtype)
    s = st.sample
    sums = Sums(c.sums.robot_effort + live * jnp.sum(s.u * s.u) * dt,
                c.sums.human_effort + live * jnp.sum(s.f_human * s.f_human) * dt,
                c.sums.saturated_steps + live * st.saturated.astype(dtype),
                jnp.maximum(c.sums.peak_force, live * safe_norm(s.f)))
    rec = jax.tree.map(lambda r, n: jnp.where(sub == 0, n, r), c.rec, s)
    new = Carry(_freeze(ok, st.state, c.state), jnp.where(ok, f_b, c.f_b), ok, sums, rec)
    return _like(new, c), s

  def control_step(carry, xs):
    g, step, key_t = xs
    t0 = step * env.control_dt
    body = lambda c, sub: (physics_step(c, sub, g, t0, key_t)[0], None)  # noqa: E731
    carry, _ = jax.lax.scan(body, carry, jnp.arange(env.n_sub))
    return carry, carry.rec

  def online_step(oc: OnlineCarry, xs):
    step, key_t = xs
    t0 = step * env.control_dt
    ctrl, g, info = online.step(oc.control, _detach(oc.inner.ok, oc.zeta), t0)
    g = _cast(g._replace(riccati=None), dtype)
    body = lambda c, sub: physics_step(c, sub, g, t0, key_t)  # noqa: E731
    carry, s = jax.lax.scan(body, oc.inner, jnp.arange(env.n_sub))
    zeta = jnp.concatenate([s.x[-1], s.xd[-1], s.f[-1]]).astype(oc.zeta.dtype)
    zeta = jnp.where(carry.ok, zeta, oc.zeta)
    return OnlineCarry(carry, ctrl, zeta), (carry.rec, OnlineRecord(g, info))

  if env.checkpoint:
    control_step = jax.checkpoint(control_step)
  nv = int(state0.d.qpos.shape[-1])
  rec0 = Sample(zeros, zeros, zeros, zeros, jnp.zeros(nv, dtype), jnp.zeros(nv, dtype), zeros,
                zeros)
  zero = jnp.zeros((), dtype)
  carry0 = Carry(state0, zeros, jnp.asarray(True), Sums(zero, zero, zero, zero), rec0)
  if online is not None:
    if env.checkpoint:
      online_step = jax.checkpoint(online_step)
    zeta0 = jnp.concatenate([gains.reference[0, :env.dim], zeros, zeros])
    xs = (jnp.arange(n_steps), jax.random.split(key, n_steps))
    last, (rec, orec) = jax.lax.scan(online_step, OnlineCarry(carry0, online.init(), zeta0),
                                     xs)
    last = last.inner
    traj = Trajectory(jnp.arange(n_steps, dtype=dtype) * env.control_dt, **rec._asdict())
    target = human_lib.moved_target(human, task.target_pos, human.release_time)
    return RolloutResult(traj, metrics(env, traj, orec.gains.reference, target,
                                       human.release_time, last.sums, ik_err, last.ok), orec)
  xs = (gains, jnp.arange(n_steps), jax.random.split(key, n_steps))
  last, rec = jax.lax.scan(control_step, carry0, xs)
  traj = Trajectory(jnp.arange(n_steps, dtype=dtype) * env.control_dt, **rec._asdict())
  target = human_lib.moved_target(human, task.target_pos, human.release_time)
  return RolloutResult(traj, metrics(env, traj, gains.reference, target,
                                     human.release_time, last.sums, ik_err, last.ok))


def check_batch(env, gains: ImpedanceGains, tasks, humans: human_lib.HumanParams,
                keys: jax.Array, finite_gains: bool = True):
  """The checks of a batch (before tracing): returns (B, the gains' batch axis or None)."""
  d = env.dim
  nd = _validate.check_ndim("gains.reference", gains.reference, (2, 3), "(T, n) or (B, T, n)")
  _validate.check_ndim("tasks.start_pos", tasks.start_pos, (2,), f"(B, {d})")
  b = int(np.shape(tasks.start_pos)[0])
  for name in ("start_pos", "target_pos"):
    _validate.check_shape(f"tasks.{name}", getattr(tasks, name), (b, d))
  for name in ("start_rot", "target_rot"):
    _validate.check_shape(f"tasks.{name}", getattr(tasks, name), (b, d, d))
  axis = 0 if nd == 3 else None
  check_gains(gains, d, batch=(b,) if axis == 0 else (), finite=finite_gains)
  _validate.check_shape("humans.grasp_time", humans.grasp_time, (b,), "(B,)")
  human_lib.check_human(humans)
  _validate.check_shape("humans.pulse_force", humans.pulse_force, (b, None, d),
                        f"(B, M, {d})")
  _validate.check_shape("keys", keys, (b, None), "(B, 2)")
  return b, axis


def valid(metrics: Metrics) -> np.ndarray:
  """(B,) bool: the rollouts that count in statistics (stable, and started where asked)."""
  return np.asarray(metrics.finite, bool) & np.asarray(metrics.ik_ok, bool)


def summarize(metrics: Metrics) -> dict:
  """Batch summary: counts, and statistics over the valid rollouts only (NaN-safe).

  Args:
    metrics: Metrics with a leading B axis.

  Returns:
    dict with `n`, `n_not_finite` (unstable), `n_ik_failed` (initial pose not reached),
    `n_valid`, and `mean_<field>`, `std_<field>` (ddof 0), `max_<field>` for every float
    metric over the valid rollouts (NaN when none is valid).
  """
  ok = valid(metrics)
  out = {"n": int(ok.size), "n_not_finite": int(np.sum(~np.asarray(metrics.finite, bool))),
         "n_ik_failed": int(np.sum(~np.asarray(metrics.ik_ok, bool))), "n_valid": int(ok.sum())}
  for name, value in metrics._asdict().items():
    if name in ("finite", "ik_ok"):
      continue
    v = np.asarray(value, np.float64)[ok]
    for stat, fn in (("mean", np.mean), ("std", np.std), ("max", np.max)):
      out[f"{stat}_{name}"] = float(fn(v)) if v.size else float("nan")
  return out
