"""Kinesthetic demonstrations of the cooperative transport (Section VI-A), simulated.

Teaching mode: the arm runs Eq. (2) with u = 0 -- gravity compensation of the arm and of its
share of the object (`tau_g`, `sims.payload`), a little joint friction `-c qd` and, for arms
with the DOF, the end-effector's orientation held (`sims.control`; the hold fades out while
the object is carried). A simulated TEACHER guides it by a force on the last link at the
end-effector point, `F_t = K_t (x_plan - x) + D_t (xd_plan - xd)`, while the PARTNER
(`sims.human`, model (a)) carries the object's other end.

The teacher's plan, times as fractions of the duration, jittered per demonstration:
  1. approach (0 -> ~0.22): minimum jerk to `x^S` from a pre-grasp point 10 % of the reach
     behind and above it, fixed in the START frame (`x^S + R^S o_approach`);
  2. grasp (~0.25): the partner takes the handle (the force ramps in); the object is lifted;
  3. carry (~0.30 -> ~0.70): a bell-shaped path `x^S -> x^T` raised in z by a
     per-demonstration height (uniform in `height`, a fraction of the reach);
  4. release (~0.78): the partner lets go (the force ramps out); the object is set down;
  5. retreat (~0.85 -> ~0.98): away from `x^T` along a direction fixed in the TARGET frame,
     never before the release.
The partner's plan has its own timing lag and height error, which the sensed force records;
the recorded force is the payload-compensated wrist force the learned controller feeds back
(`sims.sensing`: 0 before the grasp and after the release). So the demonstrations agree in
frame S while approaching, in frame T at release and retreat, and vary in height along the
carry (Fig. 3).

Recorded at `n_samples` instants: `xi = [t, x, xd, f]` (D = 10), x the `ee` position. The
sources of variability are `Variability`'s fields, in physical units (docs/teacher.md).
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sims import control, human as human_lib, ik, interaction, physics, tasks as tasks_lib
from sims.env import Env
from sims.model import make_data
from tpgmm_jax.frames import task_frames as make_frames


# The arm's controller while the teacher guides it (`_demo`): Eq. (2) with u = 0.
_TEACHING = control.OSCConfig(shape_inertia=False)


class Demos(NamedTuple):
  """N demonstrations of T samples: the one type of demonstrations, simulated (every field)
  or recorded (`experiments.data`: data, A, b only; the rest None).

  Attributes:
    data: (N, T, D) `[t, x, xd, f]` (D = 1 + 3 d; 10 for the WAM).
    A: (N, P, D, D) or (N, T, P, D, D), b: (N, P, D) or (N, T, P, D): task frames (P = 2:
      start, target), Section VI-A.
    tasks: Task with (N, 3) / (N, 3, 3) fields.
    humans: HumanParams of the partners (N leading axis).
    plan: (N, T, 3) the teacher's intended path at the samples.
    height: (N,) m, the carry's peak height.
    finite: (N,) bool, False when a demonstration went unstable.
    teacher: TeacherParams of the N plans (N leading axis).
    variability: the resolved `Variability` the demonstrations were drawn with.
    n_dropped: how many demonstrations `select` left out before these (unstable ones).
  """

  data: jax.Array
  A: jax.Array
  b: jax.Array
  tasks: tasks_lib.Task | None = None
  humans: human_lib.HumanParams | None = None
  plan: jax.Array | None = None
  height: jax.Array | None = None
  finite: jax.Array | None = None
  teacher: object = None
  variability: object = None
  n_dropped: int = 0

  @property
  def spatial_dim(self) -> int:
    """d, with D = 1 + 3 d."""
    return (self.data.shape[-1] - 1) // 3

  def frame_poses(self):
    """Origins (N, P, d) and rotations (N, P, d, d) of the frames at their first step."""
    d = self.spatial_dim
    a = self.A if self.A.ndim == 4 else self.A[:, 0]
    b = self.b if self.b.ndim == 3 else self.b[:, 0]
    return b[..., 1:1 + d], a[..., 1:1 + d, 1:1 + d]

  def select(self, keep) -> "Demos":
    """The demonstrations where `keep` (N,) bool holds (numpy); `n_dropped` counts the rest."""
    keep = np.asarray(keep, bool)
    take = lambda a: np.asarray(a)[keep]  # noqa: E731
    per_demo = {k: None if v is None else jax.tree.map(take, v) for k, v in self._asdict().items()
                if k not in ("variability", "n_dropped")}
    return Demos(**per_demo, variability=self.variability,
                 n_dropped=self.n_dropped + int((~keep).sum()))


class Variability(NamedTuple):
  """The teacher's sources of variability (docs/teacher.md); None: the default rule.

  Attributes:
    approach_timing, carry_timing, release_timing: s, half-widths (uniform) of the phase
      times' jitter (None: 2 % of the duration).
    approach_distance: m, half-width (uniform) of the reach's start along its direction.
    approach_elevation, retreat_elevation: rad (None: 45 deg, atan(2) = 63.4 deg).
    grasp_offset: m, std per axis (frame S) of the grasp point.
    height: (lo, hi) m, the carry's peak height (None: (0.08, 0.17) reach).
    lateral: m, std of the carry's sideways excursion.
    partner_lag: (lo, hi) s (None: (-0.01, 0.04) duration).
    partner_height: m, std (None: 0.01 reach). partner_lateral: m, std.
  """

  approach_timing: float | None = None
  carry_timing: float | None = None
  release_timing: float | None = None
  approach_distance: float = 0.0
  approach_elevation: float | None = None
  retreat_elevation: float | None = None
  grasp_offset: float = 0.0
  height: tuple | None = None
  lateral: float = 0.0
  partner_lag: tuple | None = None
  partner_height: float | None = None
  partner_lateral: float = 0.0

  def resolve(self, duration: float, reach: float) -> "Variability":
    """Every None replaced by its default for a task of `duration` s and an arm's `reach` m."""
    dflt = dict(approach_timing=0.02 * duration, carry_timing=0.02 * duration,
                release_timing=0.02 * duration, approach_elevation=np.pi / 4,
                retreat_elevation=float(np.arctan2(0.12, 0.06)),
                height=(0.08 * reach, 0.17 * reach),
                partner_lag=(-0.01 * duration, 0.04 * duration), partner_height=0.01 * reach)
    out = {k: (dflt[k] if v is None else v) for k, v in self._asdict().items()}
    out["height"], out["partner_lag"] = tuple(out["height"]), tuple(out["partner_lag"])
    for k, v in out.items():
      lo = v[0] if isinstance(v, tuple) else v
      if k not in ("approach_elevation", "retreat_elevation", "partner_lag") and lo < 0:
        raise ValueError(f"variability.{k}: expected >= 0, got {v}")
      if isinstance(v, tuple) and (len(v) != 2 or v[0] > v[1]):
        raise ValueError(f"variability.{k}: expected (lo, hi) with lo <= hi, got {v}")
    return Variability(**out)

  @classmethod
  def from_keys(cls, keys: dict) -> "Variability":
    """From a mapping of field -> value (for configs): an empty sequence means the default
    (None), a one-element sequence of a scalar field its value; (lo, hi) fields take pairs.

    Raises:
      ValueError: unknown names (listing the fields) or sequences of the wrong length.
    """
    bad = sorted(set(keys) - set(cls._fields))
    if bad:
      raise ValueError(f"variability: unknown {bad}; expected some of {list(cls._fields)}")
    out = {}
    for k, v in keys.items():
      if isinstance(v, (tuple, list)):
        pair = k in ("height", "partner_lag")
        if len(v) not in ((0, 2) if pair else (0, 1)):
          want = "[] or [lo, hi]" if pair else "[] or [value]"
          raise ValueError(f"variability.{k}: expected {want}, got {list(v)}")
        v = None if not v else tuple(map(float, v)) if pair else float(v[0])
      out[k] = v
    return cls(**out)


def _offsets(reach: float, v: Variability):
  """(3,) approach and retreat offsets (frames S and T) of today's lengths, v's angles."""
  app, ret = np.hypot(0.10, 0.10) * reach, np.hypot(0.06, 0.12) * reach
  e = lambda a: np.array([-np.cos(a), 0.0, np.sin(a)])  # noqa: E731
  return app * e(v.approach_elevation), ret * e(v.retreat_elevation)


class TeacherParams(NamedTuple):
  """One demonstration's plan (times in s, lengths in m). Fields () unless noted.

  Attributes:
    approach_end, carry_start, carry_end, retreat_start, retreat_end: phase times.
    height: the carry's peak height. lateral: its sideways excursion at mid-carry.
    o_app: (3,) the pre-grasp point from the grasp point, frame S. o_ret: (3,) the retreat's
      end from the release point, frame T. grasp: (3,) the grasp point from the object's
      origin (frame S; the same offset at the target in frame T).
  """

  approach_end: jax.Array
  carry_start: jax.Array
  carry_end: jax.Array
  retreat_start: jax.Array
  retreat_end: jax.Array
  height: jax.Array
  lateral: jax.Array
  o_app: jax.Array
  o_ret: jax.Array
  grasp: jax.Array


def _grasp_points(tp: TeacherParams, task: tasks_lib.Task):
  """(3,) where the hand holds the object at the start and at the target."""
  return task.start_pos + task.start_rot @ tp.grasp, task.target_pos + task.target_rot @ tp.grasp


def _teacher_plan(tp: TeacherParams, t, task: tasks_lib.Task):
  """Teacher's intended position and velocity (3,) at time t."""
  g_s, g_t = _grasp_points(tp, task)
  a_s = g_s + task.start_rot @ tp.o_app
  r_t = g_t + task.target_rot @ tp.o_ret
  zero = jnp.zeros((), t.dtype)
  p1, v1 = human_lib.bell_path(t, zero, tp.approach_end, a_s, g_s, zero)
  p2, v2 = human_lib.bell_path(t, tp.carry_start, tp.carry_end, g_s, g_t, tp.height,
                               tp.lateral)
  p3, v3 = human_lib.bell_path(t, tp.retreat_start, tp.retreat_end, g_t, r_t, zero)
  phase2, phase3 = t >= tp.carry_start, t >= tp.retreat_start
  p = jnp.where(phase3, p3, jnp.where(phase2, p2, p1))
  v = jnp.where(phase3, v3, jnp.where(phase2, v2, v1))
  return p, v


class TeachCarry(NamedTuple):
  """The teaching loop's state: MJX data, the wrist force measured at the last step (3,),
  the partner's grip (handle position, handle - ee offset), and whether it stayed finite."""

  d: object
  f_meas: jax.Array
  grip: tuple
  ok: jax.Array


def _demo(env: Env, task, tp: TeacherParams, hp: human_lib.HumanParams, key, k_t, d_t,
          friction, *, n_samples, rec_sub):
  sm = env.sm
  dtype = sm.mx.opt.timestep.dtype
  dt = jnp.asarray(sm.physics_dt, dtype)
  g_s, g_t = _grasp_points(tp, task)
  a_s = g_s + task.start_rot @ tp.o_app
  q0, _ = ik.solve_ik(sm, a_s, iters=env.ik_iters)
  rot_des = ik.home_orientation(sm, dtype)
  zeros3 = jnp.zeros(3, dtype)
  d0 = make_data(sm, q0)

  def step(carry: TeachCarry, k):
    d, f_meas, grip, ok = carry
    t = k * dt
    st = interaction.sense(env, hp, t, d)
    ee = st.ee
    p, v = _teacher_plan(tp, t, task)
    f_teach = k_t * (p - ee.x) + d_t * (v - ee.xd)
    wrench = physics.point_wrench(st.d, sm.link_body, ee.x, f_teach)
    f_h, grip = interaction.partner(st, hp, t, grip, g_t, 0.0)
    xfrc = interaction.handle_wrench(st, f_h).at[sm.link_body].add(wrench.astype(dtype))
    # The arm in teaching mode: the shared load's gravity compensation, and (arms with the
    # DOF) the orientation held, with no translational command (u = 0, no shaping): the
    # teacher's hand moves the end-effector against the arm's own inertia.
    held = control.osc_torque(st.sm, _TEACHING, st.d, ee, zeros3, zeros3, rot_des,
                              gravity=interaction.gravity_torque(st), hold=1.0 - st.lift)
    tau = held.tau - friction * st.d.qvel
    out = interaction.advance(env, st, tau, xfrc, jax.random.fold_in(key, k))
    ok_new = ok & out.good
    d_new = interaction.freeze(ok_new, out.d, d)
    sample = jnp.concatenate([t[None], ee.x, ee.xd, f_meas])
    f_new = jnp.where(ok_new, env.wrist_force(out.reading), f_meas)
    return physics.like(TeachCarry(d_new, f_new, grip, ok_new), carry), (sample, p)

  def record(carry, i):
    carry, (samples, plans) = jax.lax.scan(step, carry, i * rec_sub + jnp.arange(rec_sub))
    return carry, (samples[0], plans[0])

  zeros3 = jnp.zeros(3, dtype)
  carry0 = TeachCarry(d0, zeros3, (zeros3, zeros3), jnp.asarray(True))
  last, (data, plan) = jax.lax.scan(record, carry0, jnp.arange(n_samples))
  return data, plan, last.ok


@functools.lru_cache(maxsize=8)
def _batched(n_samples: int, rec_sub: int, options: tuple):
  run = functools.partial(_demo, n_samples=n_samples, rec_sub=rec_sub)
  fn = jax.vmap(run, in_axes=(None, 0, 0, 0, 0, None, None, None))
  return jax.jit(fn, compiler_options=dict(options) or None)


class _Teaching(NamedTuple):
  """What the teacher's N demonstrations are drawn with (`_teaching`): the frames, the
  plans, the partners, the sensor-noise keys (N, 2), the physics steps per sample and the
  resolved `Variability`."""

  tasks: tasks_lib.Task
  teacher: TeacherParams
  humans: human_lib.HumanParams
  keys: jax.Array
  rec_sub: int
  variability: Variability


def _teaching(env: Env, key, n_demos, n_samples, duration, tasks, variability) -> _Teaching:
  """The draws of `generate_demos` (its docstring), checked; no simulation."""
  sm = env.sm
  if n_demos < 1 or n_samples < 2 or not duration > 0:
    raise ValueError(f"n_demos >= 1, n_samples >= 2, duration > 0 expected; got {n_demos}, "
                     f"{n_samples}, {duration}")
  ratio = duration / n_samples / sm.physics_dt
  rec_sub = int(round(ratio))
  if rec_sub < 1 or abs(ratio - rec_sub) > 1e-6:
    raise ValueError(f"duration / n_samples: expected a whole multiple of physics_dt="
                     f"{sm.physics_dt}, got {duration / n_samples}")
  v = (variability or Variability()).resolve(duration, sm.reach)
  dtype = sm.mx.opt.timestep.dtype
  k_task, k_h, k_t, k_p, k_n = jax.random.split(key, 5)
  k_dist, k_grasp, k_lat = jax.random.split(jax.random.fold_in(key, 7), 3)
  if tasks is None:
    tasks = tasks_lib.sample_tasks(k_task, n_demos, sm, dtype=dtype)
  if np.shape(tasks.start_pos)[0] != n_demos:
    raise ValueError(f"tasks: expected {n_demos} tasks, got {np.shape(tasks.start_pos)[0]}")
  u = lambda k, lo, hi, n=n_demos: jax.random.uniform(k, (n,), dtype, lo, hi)  # noqa: E731
  normal = lambda k, shape: jax.random.normal(k, shape, dtype)  # noqa: E731
  o_app, o_ret = _offsets(sm.reach, v)
  scale = 1.0 + u(k_dist, -v.approach_distance, v.approach_distance) / np.linalg.norm(o_app)
  o_apps = scale[:, None] * jnp.asarray(o_app, dtype)
  grasp = v.grasp_offset * normal(k_grasp, (n_demos, 3))
  rot_s, rot_t = np.asarray(tasks.start_rot), np.asarray(tasks.target_rot)
  g_s = np.asarray(tasks.start_pos) + np.einsum("nij,nj->ni", rot_s, np.asarray(grasp))
  g_t = np.asarray(tasks.target_pos) + np.einsum("nij,nj->ni", rot_t, np.asarray(grasp))
  apex = g_s + np.array([0, 0, v.height[1]])
  pre = g_s + np.einsum("nij,nj->ni", rot_s, np.asarray(o_apps))
  post = g_t + np.einsum("nij,j->ni", rot_t, o_ret)
  tasks_lib.check_task(sm, tasks, extra_points=(apex, pre, post))
  kt = jax.random.split(k_t, 5)
  jit_a = lambda k: u(k, -v.approach_timing, v.approach_timing)  # noqa: E731
  jit_c = lambda k: u(k, -v.carry_timing, v.carry_timing)  # noqa: E731
  jit_r = lambda k: u(k, -v.release_timing, v.release_timing)  # noqa: E731
  heights = u(k_h, v.height[0], v.height[1])
  tp = TeacherParams(0.22 * duration + jit_a(kt[0]), 0.30 * duration + jit_c(kt[1]),
                     0.70 * duration + jit_c(kt[2]), 0.85 * duration + jit_r(kt[3]),
                     0.98 * duration + jit_r(kt[4]), heights,
                     v.lateral * normal(k_lat, (n_demos,)), o_apps,
                     jnp.broadcast_to(jnp.asarray(o_ret, dtype), (n_demos, 3)), grasp)
  humans = human_lib.partners_following(
      k_p, tp.carry_start, tp.carry_end, heights, duration, reach=sm.reach,
      lag=(v.partner_lag[0] / duration, v.partner_lag[1] / duration),
      height_noise=v.partner_height / sm.reach, lateral_noise=v.partner_lateral, dtype=dtype)
  return _Teaching(tasks, tp, humans, jax.random.split(k_n, n_demos), rec_sub, v)


def generate_demos(env: Env, key: jax.Array, n_demos: int = 5, *, n_samples: int = 200,
                   duration: float = 8.0, tasks: tasks_lib.Task | None = None,
                   variability: Variability | None = None,
                   teacher_stiffness: float = 400.0, teacher_damping: float = 60.0,
                   friction: float = 0.2, compiler_options: dict | None = None) -> Demos:
  """Simulates N kinesthetic demonstrations (see the module docstring). Runs jit(vmap).

  Args:
    env: the Env (its noise_std applies to the recorded force).
    key: PRNG key. n_demos: N (the paper: 5). n_samples: T. duration: s.
    tasks: N start/target frames; default `sims.sample_tasks(key, N, env.sm)`.
    variability: the teacher's sources of variability (`Variability`; default: all
      defaults). Its draws for one key do not depend on the other sources' values.
    teacher_stiffness, teacher_damping: K_t (N/m), D_t (N s/m) of the teacher's hand.
    friction: N m s/rad, joint viscous friction of the gravity-compensated arm.
    compiler_options: XLA options of the compile (e.g. `sims.FAST_COMPILE` in tests).

  Returns:
    Demos (N demonstrations, T samples, D = 10); `variability` the resolved one.

  Raises:
    ValueError: bad sizes or variabilities, a recording period that is not a whole number
      of physics steps, or frames out of reach.
  """
  dtype = env.sm.mx.opt.timestep.dtype
  tasks, tp, humans, keys, rec_sub, v = _teaching(env, key, n_demos, n_samples, duration, tasks,
                                                  variability)
  options = tuple(sorted((compiler_options or {}).items()))
  f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
  data, plan, ok = _batched(n_samples, rec_sub, options)(
      env, tasks, tp, humans, keys, f(teacher_stiffness), f(teacher_damping), f(friction))
  a, b = _frames(tasks)
  return Demos(data, a, b, tasks, humans, plan, tp.height, ok, tp, v)


def planned_demos(env: Env, key: jax.Array, n_demos: int = 5, *, n_samples: int = 200,
                  duration: float = 8.0, tasks: tasks_lib.Task | None = None,
                  variability: Variability | None = None) -> Demos:
  """The demonstrations the teacher means to give, without simulating them: the frames,
  partners and plans `generate_demos` draws for the same arguments, with the plan as the
  recorded path (`xi = [t, x_plan, xd_plan, 0]`) and every demonstration finite. Same
  shapes and dtypes as `generate_demos`'s; what a run compiles its later stages with while
  the teacher simulates (`experiments.ahead`).
  """
  tasks, tp, humans, _, rec_sub, v = _teaching(env, key, n_demos, n_samples, duration, tasks,
                                               variability)
  dtype = env.sm.mx.opt.timestep.dtype
  t = jnp.arange(n_samples, dtype=dtype) * (rec_sub * jnp.asarray(env.sm.physics_dt, dtype))
  plan = jax.vmap(lambda tp_n, task_n: jax.vmap(
      lambda s: _teacher_plan(tp_n, s, task_n))(t))(tp, tasks)  # (N, T, 3) twice
  data = jnp.concatenate([jnp.broadcast_to(t[None, :, None], (n_demos, n_samples, 1)),
                          plan[0], plan[1], jnp.zeros((n_demos, n_samples, 3), dtype)], -1)
  a, b = _frames(tasks)
  return Demos(data, a, b, tasks, humans, plan[0], tp.height, jnp.ones(n_demos, bool), tp, v)


def _frames(tasks: tasks_lib.Task):
  """The tasks' frames (N, 2, D, D), (N, 2, D): start and target (`tpgmm_jax.task_frames`)."""
  origins = jnp.stack([tasks.start_pos, tasks.target_pos], axis=1)
  rots = jnp.stack([tasks.start_rot, tasks.target_rot], axis=1)
  return jax.vmap(make_frames)(origins, rots)
