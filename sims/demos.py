"""Kinesthetic demonstrations of the cooperative transport (Section VI-A), simulated.

What a demonstration is: the arm runs in teaching mode -- gravity compensation of the arm
and of its share of the object (`tau_g` of Eq. (2), `sims.payload`), a little joint friction
`-c qd`, and, for arms with the DOF, the end-effector's orientation held by the controller
(Section VI-A: the orientation is fixed, until the object is lifted, `sims.control`; Eq. (2) with u = 0) -- and a simulated TEACHER
guides it by hand: a force on the last link at the end-effector point,
`F_t = K_t (x_plan - x) + D_t (xd_plan - xd)`.
Meanwhile the PARTNER (`sims.human`, model (a)) carries the object's other end. The
teacher's plan has five phases, times as fractions of the duration:
  1. approach (0 -> ~0.22): from a pre-grasp point 10 % of the reach behind and above the
     start, expressed in the START frame (`x^S + R^S o_approach`), to `x^S` (minimum jerk);
  2. grasp (~0.25): the partner takes the handle (the force ramps in);
  3. carry (~0.30 -> ~0.70): a bell-shaped path from `x^S` to `x^T` raised in z by a
     per-demonstration height (uniform in `height`, fraction of the reach);
  4. release (~0.78): the partner lets go (the force ramps out);
  5. retreat (~0.85 -> ~0.98): away from `x^T` along a direction in the TARGET frame, once
     the object is released (the robot lets go, then moves away: the retreat never starts
     before the release, whatever the jitter).
Phase times are jittered per demonstration; the partner's own plan has its own timing lead
or lag and height error, which is what the sensed force records. The object is lifted at the
grasp and set down at the release (`sims.payload`): the arm approaches and retreats
empty-handed, and while carrying the partner holds their share of the weight. The recorded
force is the payload-compensated wrist force (`sims.sensing`), the same signal the learned
controller feeds back: exactly 0 before the grasp and after the release (with
`noise_std = 0`), the partner's guidance while carrying. So the demonstrations are
consistent in frame S while approaching, in frame T at release and retreat, and vary in
height along the carry, as in the paper's Fig. 3. Nothing is tuned to the paper's
conclusions; the frames come from `sims.sample_tasks`.

Recorded at `n_samples` instants: `xi = [t, x, xd, f]` (D = 10), x the `ee` position, f the
payload-compensated wrist force (world frame, `sims.sensing`).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sims import control, human as human_lib, ik, interaction, physics, tasks as tasks_lib
from sims.env import Env
from sims.model import make_data
from tpgmm_jax.task_frames import task_frames as make_frames


# The arm's controller while the teacher guides it (`_demo`): Eq. (2) with u = 0.
_TEACHING = control.OSCConfig(shape_inertia=False)


class Demos(NamedTuple):
  """N demonstrations of T samples.

  Attributes:
    data: (N, T, 10) `[t, x, xd, f]`.
    A: (N, P, 10, 10), b: (N, P, 10): task frames (P = 2: start, target), Section VI-A.
    tasks: Task with (N, 3) / (N, 3, 3) fields.
    humans: HumanParams of the partners (N leading axis).
    plan: (N, T, 3) the teacher's intended path at the samples.
    height: (N,) m, the carry's peak height.
    finite: (N,) bool, False when a demonstration went unstable.
  """

  data: jax.Array
  A: jax.Array
  b: jax.Array
  tasks: tasks_lib.Task
  humans: human_lib.HumanParams
  plan: jax.Array
  height: jax.Array
  finite: jax.Array


class TeacherParams(NamedTuple):
  """One demonstration's plan (times in s). All fields ()."""

  approach_end: jax.Array
  carry_start: jax.Array
  carry_end: jax.Array
  retreat_start: jax.Array
  retreat_end: jax.Array
  height: jax.Array


def _teacher_plan(tp: TeacherParams, t, task: tasks_lib.Task, o_app, o_ret):
  """Teacher's intended position and velocity (3,) at time t."""
  a_s = task.start_pos + task.start_rot @ o_app
  r_t = task.target_pos + task.target_rot @ o_ret
  zero = jnp.zeros((), t.dtype)
  p1, v1 = human_lib.bell_path(t, zero, tp.approach_end, a_s, task.start_pos, zero)
  p2, v2 = human_lib.bell_path(t, tp.carry_start, tp.carry_end, task.start_pos,
                               task.target_pos, tp.height)
  p3, v3 = human_lib.bell_path(t, tp.retreat_start, tp.retreat_end, task.target_pos, r_t, zero)
  phase2, phase3 = t >= tp.carry_start, t >= tp.retreat_start
  p = jnp.where(phase3, p3, jnp.where(phase2, p2, p1))
  v = jnp.where(phase3, v3, jnp.where(phase2, v2, v1))
  return p, v


def _demo(env: Env, task, tp: TeacherParams, hp: human_lib.HumanParams, key, *, n_samples,
          rec_sub, o_app, o_ret, k_t, d_t, friction):
  sm = env.sm
  dtype = sm.mx.opt.timestep.dtype
  dt = jnp.asarray(sm.physics_dt, dtype)
  a_s = task.start_pos + task.start_rot @ o_app
  q0, _ = ik.solve_ik(sm, a_s, iters=env.ik_iters)
  rot_des = ik.home_orientation(sm, dtype)
  zeros3 = jnp.zeros(3, dtype)
  d0 = make_data(sm, q0)

  def step(carry, k):
    d, f_meas, grip, ok = carry
    t = k * dt
    st = interaction.sense(env, hp, t, d)
    ee = st.ee
    p, v = _teacher_plan(tp, t, task, o_app, o_ret)
    f_teach = k_t * (p - ee.x) + d_t * (v - ee.xd)
    wrench = physics.point_wrench(st.d, sm.link_body, ee.x, f_teach)
    f_h, grip = interaction.partner(st, hp, t, grip, task.target_pos, 0.0)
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
    return physics.like((d_new, f_new, grip, ok_new), carry), (sample, p)

  def record(carry, i):
    carry, (samples, plans) = jax.lax.scan(step, carry, i * rec_sub + jnp.arange(rec_sub))
    return carry, (samples[0], plans[0])

  zeros3 = jnp.zeros(3, dtype)
  grip0 = (zeros3, zeros3)
  (_, _, _, ok), (data, plan) = jax.lax.scan(record, (d0, zeros3, grip0, jnp.asarray(True)),
                                             jnp.arange(n_samples))
  return data, plan, ok


def generate_demos(env: Env, key: jax.Array, n_demos: int = 5, *, n_samples: int = 200,
                   duration: float = 8.0, tasks: tasks_lib.Task | None = None,
                   height=(0.08, 0.17), timing: float = 0.02, partner_lag=(-0.01, 0.04),
                   teacher_stiffness: float = 400.0, teacher_damping: float = 60.0,
                   friction: float = 0.2, compiler_options: dict | None = None) -> Demos:
  """Simulates N kinesthetic demonstrations (see the module docstring). Runs jit(vmap).

  Args:
    env: the Env (its noise_std applies to the recorded force).
    key: PRNG key. n_demos: N (the paper: 5). n_samples: T. duration: s.
    tasks: N start/target frames; default `sims.sample_tasks(key, N, env.sm)`.
    height: range of the carry's peak height, fraction of the arm's reach (uniform).
    timing: half-width of the jitter of every phase time, fraction of the duration.
    partner_lag: range of the partner's timing lag behind the teacher, fraction of duration.
    teacher_stiffness, teacher_damping: K_t (N/m), D_t (N s/m) of the teacher's hand.
    friction: N m s/rad, joint viscous friction of the gravity-compensated arm.
    compiler_options: XLA options of the compile (e.g. `sims.FAST_COMPILE` in tests).

  Returns:
    Demos (N demonstrations, T samples, D = 10).

  Raises:
    ValueError: bad sizes, a recording period that is not a whole number of physics
      steps, or frames out of reach.
  """
  sm = env.sm
  if n_demos < 1 or n_samples < 2 or not duration > 0:
    raise ValueError(f"n_demos >= 1, n_samples >= 2, duration > 0 expected; got {n_demos}, "
                     f"{n_samples}, {duration}")
  ratio = duration / n_samples / sm.physics_dt
  rec_sub = int(round(ratio))
  if rec_sub < 1 or abs(ratio - rec_sub) > 1e-6:
    raise ValueError(f"duration / n_samples: expected a whole multiple of physics_dt="
                     f"{sm.physics_dt}, got {duration / n_samples}")
  dtype = sm.mx.opt.timestep.dtype
  k_task, k_h, k_t, k_p, k_n = jax.random.split(key, 5)
  if tasks is None:
    tasks = tasks_lib.sample_tasks(k_task, n_demos, sm, dtype=dtype)
  o_app = np.array([-0.10, 0.0, 0.10]) * sm.reach
  o_ret = np.array([-0.06, 0.0, 0.12]) * sm.reach
  apex = np.asarray(tasks.start_pos) + np.array([0, 0, height[1] * sm.reach])
  pre = np.asarray(tasks.start_pos) + np.einsum("nij,j->ni", np.asarray(tasks.start_rot), o_app)
  post = (np.asarray(tasks.target_pos)
          + np.einsum("nij,j->ni", np.asarray(tasks.target_rot), o_ret))
  tasks_lib.check_task(sm, tasks, extra_points=(apex, pre, post))
  if np.shape(tasks.start_pos)[0] != n_demos:
    raise ValueError(f"tasks: expected {n_demos} tasks, got {np.shape(tasks.start_pos)[0]}")
  u = lambda k, lo, hi, n=n_demos: jax.random.uniform(k, (n,), dtype, lo, hi)
  jit = lambda k: u(k, -timing, timing) * duration
  kt = jax.random.split(k_t, 5)
  heights = u(k_h, height[0], height[1]) * sm.reach
  tp = TeacherParams(0.22 * duration + jit(kt[0]), 0.30 * duration + jit(kt[1]),
                     0.70 * duration + jit(kt[2]), 0.85 * duration + jit(kt[3]),
                     0.98 * duration + jit(kt[4]), heights)
  humans = human_lib.partners_following(k_p, tp.carry_start, tp.carry_end, heights, duration,
                                        reach=sm.reach, lag=partner_lag, dtype=dtype)
  run = lambda task, tp_i, hp, k: _demo(
      env, task, tp_i, hp, k, n_samples=n_samples, rec_sub=rec_sub,
      o_app=jnp.asarray(o_app, dtype), o_ret=jnp.asarray(o_ret, dtype), k_t=teacher_stiffness,
      d_t=teacher_damping, friction=friction)
  data, plan, ok = jax.jit(jax.vmap(run), compiler_options=compiler_options)(tasks, tp, humans, jax.random.split(k_n, n_demos))
  origins = jnp.stack([tasks.start_pos, tasks.target_pos], axis=1)
  rots = jnp.stack([tasks.start_rot, tasks.target_rot], axis=1)
  a, b = jax.vmap(make_frames)(origins, rots)
  return Demos(data, a, b, tasks, humans, plan, heights, ok)
