"""The simulated human partner: a force at the object's handle (`xfrc_applied` on `object`).

Three models, combined in one vmappable parameter pytree:
  (a) a person carrying their end of the object along their own bell-shaped path from where
      they gripped the handle at the grasp to the target (`x^T` plus the handle's offset
      from the end-effector, `partner_goal`; minimum-jerk timing, a height bump), as an
      impedance pulling the handle toward that plan:
      `f_a = K_h (p_plan - p_handle) + D_h (pd_plan - pd_handle)`;
  (b) the paper's optimal human input, Eq. (19) second block:
      `v = -human_gain (zeta - zetabar) + human_feedforward` is the RATE of the human's force
      (`f' = v`, Eq. (16)), integrated into the applied force `f_b`;
  (d) a partner who carries along the learned reference instead of a plan of their own
      (`follow` = 1), with the reference's force as theirs and the same impedance:
      `f_d = fbar + K_h (xbar + o - p_handle) + D_h (xdbar - pd_handle)` (o the handle's
      offset from the end-effector): for recorded demonstrations, where the person's plan is
      known only through the reference learned from them (`reference_force`);
  (c) perturbation pulses: constant forces along chosen axes during chosen intervals (Fig. 7),
      a push on the end-effector (the grip), where the wrist sensor sees it, as the person
      pushes the robot in the paper's Fig. 7.
The partner's force at the handle is `engaged(t) [(1 - w) f_a + w f_b]` with the blend `w =
optimal`; `engaged` is 0 before the grasp and after the release (no interaction force then)
and ramps smoothly (cosine, `ramp` seconds) to 1 after the grasp and back before the release.
The pulses act at the grip, scaled by the same engagement (`push_force`).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpgmm_jax import _validate


class HumanParams(NamedTuple):
  """The partner of one rollout (batch: a leading B axis). Times in s from the rollout start.

  Attributes:
    grasp_time, release_time: () when the partner takes and lets go of the handle.
    ramp: () s, duration of the force ramps after the grasp and before the release.
    path_start, path_end: () s, when the partner's planned carry starts and ends.
    peak_height: () m, height of the bell-shaped bump of the plan above the straight line.
    lateral: () m, sideways (world y) excursion of the plan at mid-carry: the partner's
      lateral preference (0: the straight line's vertical plane).
    stiffness: () N/m, K_h of model (a); damping: () N s/m, D_h.
    optimal: () in [0, 1], blend between (a) (0) and the optimal input (b) (1).
    pulse_start, pulse_end: (M,) s, perturbation intervals; pulse_force: (M, 3) N, world.
    follow: () in [0, 1], model (a)'s plan: 0 its own bell-shaped path, 1 the learned
      reference and its force (model (d)).
    tempo: () the partner's speed relative to the demonstrations (1: as demonstrated); the
      carry [path_start, path_end] and the release are already stretched by it
      (`with_tempo`); kept to map the partner's clock back to the demonstrations' (`progress`).
    pause_start, pause_length: () s, model (a)'s plan halts for `pause_length` from
      `pause_start` (`plan_time`; 0: no pause).
    goal_shift: (d,) m, the target's move that the partner sees (`moved_target`);
      shift_time: () s, when it starts; shift_duration: () s, how long it takes (0: a jump).
  """

  grasp_time: jax.Array
  release_time: jax.Array
  ramp: jax.Array
  path_start: jax.Array
  path_end: jax.Array
  peak_height: jax.Array
  lateral: jax.Array
  stiffness: jax.Array
  damping: jax.Array
  optimal: jax.Array
  pulse_start: jax.Array
  pulse_end: jax.Array
  pulse_force: jax.Array
  follow: jax.Array
  tempo: jax.Array
  pause_start: jax.Array
  pause_length: jax.Array
  goal_shift: jax.Array
  shift_time: jax.Array
  shift_duration: jax.Array


def make_human(duration: float, *, peak_height: float = 0.12, stiffness: float = 300.0,
               damping: float = 40.0, optimal: float = 0.0, pulses=(), lateral: float = 0.0,
               dim: int = 3, follow: float = 0.0, dtype=jnp.float32) -> HumanParams:
  """A partner for a task of `duration` s with the demonstrations' default timing.

  Grasp at 25 % of the duration, carry from 30 % to 70 %, release at 78 %.

  Args:
    pulses: sequence of (start s, end s, (dim,) force N) perturbations (model (c)).
    dim: d, the task's spatial dimension (3; 2 for a planar task).
    lateral: m, the plan's sideways excursion at mid-carry (`HumanParams.lateral`).
    follow: 0 (own plan) to 1 (the learned reference, model (d)), `HumanParams.follow`.
  """
  f = lambda v: jnp.asarray(v, dtype)
  starts = f([p[0] for p in pulses]) if pulses else jnp.zeros((0,), dtype)
  ends = f([p[1] for p in pulses]) if pulses else jnp.zeros((0,), dtype)
  forces = f([p[2] for p in pulses]) if pulses else jnp.zeros((0, dim), dtype)
  return HumanParams(f(0.25 * duration), f(0.78 * duration), f(0.06 * duration),
                     f(0.30 * duration), f(0.70 * duration), f(peak_height), f(lateral),
                     f(stiffness), f(damping), f(optimal), starts, ends, forces, f(follow),
                     f(1.0), f(0.0), f(0.0), jnp.zeros(dim, dtype), f(0.0), f(0.0))


def with_tempo(h: HumanParams, tempo, pause_start=0.0, pause_length=0.0) -> HumanParams:
  """The partner `h` (any leading batch) carrying at `tempo` x the demonstrations' speed,
  with an optional halt of their plan.

  The carry still starts at `path_start`; it lasts `(path_end - path_start) / tempo`, and the
  release and the end of the plan move by the carry's extra time plus the pause (the person
  lets go as long after arriving as before). `tempo`, `pause_*`: () or (B,).
  """
  dt = h.path_end.dtype
  tempo = jnp.asarray(tempo, dt)
  pause_length = jnp.asarray(pause_length, dt)
  carry = h.path_end - h.path_start
  extra = carry / tempo - carry + pause_length
  return h._replace(path_end=h.path_end + extra - pause_length, release_time=h.release_time
                    + extra, tempo=h.tempo * tempo,
                    pause_start=jnp.broadcast_to(jnp.asarray(pause_start, dt), h.tempo.shape),
                    pause_length=jnp.broadcast_to(pause_length, h.tempo.shape))


def with_target_shift(h: HumanParams, shift, time, duration=0.0) -> HumanParams:
  """The partner `h` seeing the target move by `shift` (d,) m from `time` s over `duration` s
  (minimum-jerk; 0: a jump)."""
  dt = h.path_end.dtype
  lead = h.tempo.shape
  return h._replace(goal_shift=jnp.broadcast_to(jnp.asarray(shift, dt), h.goal_shift.shape),
                    shift_time=jnp.broadcast_to(jnp.asarray(time, dt), lead),
                    shift_duration=jnp.broadcast_to(jnp.asarray(duration, dt), lead))


def shift_fraction(t, time, duration) -> jax.Array:
  """() in [0, 1]: how much of a frame's move (from `time` s over `duration` s, minimum jerk;
  a step when duration is 0) has happened at t."""
  step = (t >= time).astype(jnp.result_type(t, float))
  ramp = min_jerk((t - time) / jnp.maximum(duration, 1e-6))
  return jnp.where(duration > 0, ramp, step)


def moved_target(h: HumanParams, target_pos, t) -> jax.Array:
  """(d,) the target as the partner sees it at t: `target_pos + shift_fraction(t) goal_shift`."""
  return target_pos + shift_fraction(t, h.shift_time, h.shift_duration) * h.goal_shift


def plan_time(h: HumanParams, t) -> jax.Array:
  """() the clock of model (a)'s plan: t, held during the pause."""
  return t - jnp.clip(t - h.pause_start, 0.0, h.pause_length)


def progress(h: HumanParams, t) -> jax.Array:
  """() s: the partner's true progress in the demonstrations' time at t: where along the
  demonstrated carry the partner's plan is (t before the carry; the carry's own clock times
  `tempo` inside it; after it, the demonstrated end plus the time since)."""
  tp = plan_time(h, t)
  demo_end = h.path_start + (h.path_end - h.path_start) * h.tempo
  inside = h.path_start + (tp - h.path_start) * h.tempo
  return jnp.where(tp < h.path_start, tp, jnp.where(tp <= h.path_end, inside,
                                                     demo_end + tp - h.path_end))


def sample_humans(key: jax.Array, n: int, duration: float, *, height=(0.08, 0.16),
                  timing: float = 0.03, **kwargs) -> HumanParams:
  """B = n partners: peak height uniform in `height`, path start/end jittered by
  +-`timing * duration` (uniform). Other fields as `make_human(duration, **kwargs)`."""
  base = make_human(duration, **kwargs)
  dtype = base.grasp_time.dtype
  k1, k2, k3 = jax.random.split(key, 3)
  jitter = lambda k: timing * duration * jax.random.uniform(k, (n,), dtype, -1.0, 1.0)
  tile = lambda a: jnp.broadcast_to(a, (n,) + a.shape)
  out = jax.tree.map(tile, base)
  return out._replace(
      peak_height=jax.random.uniform(k1, (n,), dtype, height[0], height[1]),
      path_start=out.path_start + jitter(k2), path_end=out.path_end + jitter(k3))


def partners_following(key: jax.Array, carry_start, carry_end, heights, duration: float, *,
                       reach: float, lag=(-0.01, 0.04), height_noise: float = 0.01,
                       lateral_noise: float = 0.0, **kwargs) -> HumanParams:
  """B partners who carry along with a given plan, as the demonstrations' partners do.

  Each partner's own plan follows the leader's carry (`carry_start`, `carry_end`, s; peak
  `heights`, m) with a timing lag uniform in `lag` (fraction of the duration, the same
  for start and end), a peak height off by `height_noise * reach` (m, Gaussian std) and a
  lateral excursion of `lateral_noise` m (Gaussian std, world y; 0 by default):
  the partners of the simulated demonstrations follow the teacher so (`sims.demos`), and
  in a reproduction they follow the learned reference (`reference_height`). Other fields
  as `sample_humans(key, B, duration, **kwargs)`.
  """
  heights = jnp.asarray(heights)
  n = heights.shape[0]
  base = sample_humans(key, n, duration, **kwargs)
  dtype = base.grasp_time.dtype
  k_lag, k_h = jax.random.split(jax.random.fold_in(key, 1))
  shift = duration * jax.random.uniform(k_lag, (n,), dtype, lag[0], lag[1])
  noise = height_noise * reach * jax.random.normal(k_h, (n,), dtype)
  side = lateral_noise * jax.random.normal(jax.random.fold_in(k_h, 1), (n,), dtype)
  return base._replace(path_start=jnp.asarray(carry_start, dtype) + shift,
                       path_end=jnp.asarray(carry_end, dtype) + shift,
                       peak_height=jnp.asarray(heights, dtype) + noise, lateral=side)


def reference_height(reference, start_pos, target_pos):
  """(B,) m: the peak height of paths (B, T, >= d) above the straight line start -> target
  (start_pos, target_pos (B, d); the height is along the last axis: z, or x2 of a planar task).

  Measured at the same progress along the line (the projection on it), over the part of
  the path between the two, up to where the path first reaches the target's progress
  (`s >= 0.98`): a retreat that moves back over the line after the release (away and up
  from the target) is not the carry; numpy (host side).
  """
  xs, xt = np.asarray(start_pos, np.float64), np.asarray(target_pos, np.float64)
  x = np.asarray(reference, np.float64)[..., :xs.shape[-1]]
  d = xt - xs
  s = np.einsum("btk,bk->bt", x - xs[:, None], d) / np.sum(d * d, axis=-1)[:, None]
  line_z = xs[:, None, -1] + s * d[:, None, -1]
  carry = np.cumsum(s >= 0.98, axis=-1) == 0  # before the path first reaches the target
  inside = (s > 0.0) & (s < 1.0) & carry
  return np.max(np.where(inside, x[..., -1] - line_z, 0.0), axis=-1)


def check_human(human: HumanParams) -> None:
  """Shapes and finiteness, before tracing (unbatched or with one leading B axis)."""
  nd = _validate.check_ndim("human.grasp_time", human.grasp_time, (0, 1), "() or (B,)")
  lead = tuple(human.grasp_time.shape) if nd else ()
  m = human.pulse_start.shape[-1] if human.pulse_start.ndim else -1
  d = human.pulse_force.shape[-1] if human.pulse_force.ndim >= 2 else 3
  for name, value in human._asdict().items():
    want = {"pulse_start": (m,), "pulse_end": (m,), "pulse_force": (m, d),
            "goal_shift": (d,)}.get(name, ())
    _validate.check_shape(f"human.{name}", value, lead + want)
    _validate.check_finite(f"human.{name}", value)


def min_jerk(s: jax.Array) -> jax.Array:
  """Minimum-jerk timing 10 s^3 - 15 s^4 + 6 s^5 of the phase s, clipped to [0, 1]."""
  s = jnp.clip(s, 0.0, 1.0)
  return s * s * s * (10.0 + s * (-15.0 + 6.0 * s))


def bell_path(t: jax.Array, t0: jax.Array, t1: jax.Array, p0: jax.Array, p1: jax.Array,
              height: jax.Array, lateral=0.0) -> tuple[jax.Array, jax.Array]:
  """Position and velocity (d,) at time t on the bell-shaped path p0 -> p1 over [t0, t1].

  `p(t) = p0 + (p1 - p0) s + (e_z height + e_y lateral) sin(pi s)^2` with
  `s = min_jerk((t - t0)/(t1 - t0))`; e_z is the last axis (the vertical: z in 3-D, x2 of a
  planar task), e_y the second of three (a planar task has no lateral axis: `lateral` unused).
  """
  dur = jnp.maximum(t1 - t0, 1e-6)
  tau = jnp.clip((t - t0) / dur, 0.0, 1.0)
  s = min_jerk(tau)
  sd = 30.0 * tau * tau * (1.0 - tau) ** 2 / dur
  d = p0.shape[-1]
  up = jnp.zeros(d, p0.dtype).at[d - 1].set(height)
  if d == 3:
    up = up.at[1].set(lateral)
  bump = jnp.sin(jnp.pi * s) ** 2
  dbump = 2.0 * jnp.pi * jnp.sin(jnp.pi * s) * jnp.cos(jnp.pi * s)
  return (p0 + (p1 - p0) * s + up * bump, ((p1 - p0) + up * dbump) * sd)


def engagement(h: HumanParams, t: jax.Array) -> jax.Array:
  """() in [0, 1]: 0 before the grasp and after the release, cosine ramps inside."""
  ramp = jnp.maximum(h.ramp, 1e-6)
  up = jnp.clip((t - h.grasp_time) / ramp, 0.0, 1.0)
  down = jnp.clip((h.release_time - t) / ramp, 0.0, 1.0)
  w = jnp.minimum(up, down)
  inside = (t >= h.grasp_time) & (t <= h.release_time)
  return jnp.where(inside, 0.5 - 0.5 * jnp.cos(jnp.pi * w), 0.0)


def update_grip(h: HumanParams, t, grip, p_handle, x_ee):
  """Where the partner took the handle: follows the handle until the grasp, frozen from then.

  Args:
    grip: (handle position (3,), handle - ee offset (3,)) at the grasp (or so far).

  Returns:
    The updated pair; the partner's plan runs from grip[0] to `partner_goal`.
  """
  before = t < h.grasp_time
  return (jnp.where(before, p_handle, grip[0]), jnp.where(before, p_handle - x_ee, grip[1]))


def partner_goal(target_pos, grip, p_handle, x_ee, *, keep_orientation: bool):
  """(3,) the handle's goal: where it is when the object is placed at the target.

  The partner carries their end to the target plus the handle's offset from the robot's
  grip, with the object oriented as they want it placed. With an arm that holds the
  end-effector's orientation (`keep_orientation`, the WAM) that is the orientation at the
  lift: the offset frozen at the grasp (`grip[1]`), so the partner's hand also steadies the
  object's orientation. An arm that cannot hold it (arm3) turns the object with its pose;
  a goal frozen at the grasp would ask for an orientation the arm does not take at the
  target and the partner would pull against the placement, so the goal uses the current
  offset.
  """
  offset = grip[1] if keep_orientation else p_handle - x_ee
  return target_pos + offset


def path_force(h: HumanParams, t, p_handle, v_handle, p0, p1) -> jax.Array:
  """Model (a): (d,) impedance force toward the plan from handle position p0 to p1."""
  p, v = bell_path(t, h.path_start, h.path_end, p0, p1, h.peak_height, h.lateral)
  return h.stiffness * (p - p_handle) + h.damping * (v - v_handle)


def reference_force(h: HumanParams, reference, p_handle, v_handle, offset) -> jax.Array:
  """Model (d): (d,) the partner carrying along the reference (3d,) `[xbar; xdbar; fbar]`
  of the control step: `fbar + K_h (xbar + offset - p_handle) + D_h (xdbar - v_handle)`."""
  d = p_handle.shape[-1]
  xbar, xdbar, fbar = reference[:d], reference[d:2 * d], reference[2 * d:3 * d]
  return fbar + h.stiffness * (xbar + offset - p_handle) + h.damping * (xdbar - v_handle)


def carry_force(h: HumanParams, t, p_handle, v_handle, p0, p1, reference=None, offset=0.0):
  """Model (a) (own plan from p0 to p1) blended with model (d) by `h.follow`: (d,) N.
  `reference` (3d,): the control step's `[xbar; xdbar; fbar]` (None: model (a) only)."""
  f_a = path_force(h, plan_time(h, t), p_handle, v_handle, p0, p1)
  if reference is None:
    return f_a
  f_d = reference_force(h, reference, p_handle, v_handle, offset)
  return (1.0 - h.follow) * f_a + h.follow * f_d


def handle_force(h: HumanParams, t, grip, p_handle, v_handle, x_ee, target_pos, f_b,
                 reference=None, *, keep_orientation: bool = True):
  """The partner's active force at the handle (beyond holding their share) of an arm whose
  handle is at p_handle (3,) moving at v_handle (3,), its end-effector at x_ee (3,).

  Args:
    grip: `update_grip`'s pair so far. target_pos: (3,) x^T (moved by `moved_target`).
    f_b: (3,) model (b)'s integrated optimal input. reference: (9,) the control step's
    reference for a partner who follows it (`carry_force`; None: own plan only).
    keep_orientation: `partner_goal`'s.

  Returns:
    (f_h (3,) N, the updated grip).
  """
  grip = update_grip(h, t, grip, p_handle, x_ee)
  target_pos = moved_target(h, target_pos, t)
  goal = partner_goal(target_pos, grip, p_handle, x_ee, keep_orientation=keep_orientation)
  f_a = carry_force(h, t, p_handle, v_handle, grip[0], goal, reference, goal - target_pos)
  return applied_force(h, t, f_a, f_b), grip


def optimal_rate(human_gain, human_feedforward, zeta, reference) -> jax.Array:
  """Model (b), Eq. (19) second block: v (3,) = -human_gain (zeta - zetabar) + ff."""
  return -human_gain @ (zeta - reference) + human_feedforward


def pulse_force(h: HumanParams, t) -> jax.Array:
  """Model (c): (d,) sum of the pulses active at t."""
  on = (t >= h.pulse_start) & (t < h.pulse_end)
  return jnp.sum(jnp.where(on[:, None], h.pulse_force, 0.0), axis=0)


def push_force(h: HumanParams, t) -> jax.Array:
  """(d,) the push at the grip: engaged(t) times the pulses active at t (model (c))."""
  return engagement(h, t) * pulse_force(h, t)


def applied_force(h: HumanParams, t, f_a, f_b) -> jax.Array:
  """(d,) the partner's force at the handle: engaged(t) ((1 - w) f_a + w f_b) (no pulses)."""
  return engagement(h, t) * ((1.0 - h.optimal) * f_a + h.optimal * f_b)
