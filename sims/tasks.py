"""Tasks: the start and target frames of the transport, and the checks that they are reachable.

A task is the pose of the robot's end-effector (`ee`) where the object is picked up (frame S)
and released (frame T) (Section VI-A: `{b^S, A^S}`, `{b^T, A^T}`). The transport runs along
the world x axis (x1 of the paper's Fig. 6); the frames are also rotated about z. The
end-effector's own orientation is held fixed by the controller whatever the frames' rotation:
the rotations enter through the task frames of the TP-GMM (`tpgmm_jax.frames.task_frames`) and the
approach and retreat directions of the demonstrations.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sims.model import SimModel
from tpgmm_jax import _validate


class Task(NamedTuple):
  """Start and target frames (batched: a leading B axis on every field); d the task's
  spatial dimension (3 for the arms, 2 for the planar robot).

  Attributes:
    start_pos: (d,) m, position of the end-effector at pickup (x^S).
    start_rot: (d, d) orientation of frame S (the arms: a rotation about z).
    target_pos: (d,) m, position at release (x^T).
    target_rot: (d, d) orientation of frame T.
  """

  start_pos: jax.Array
  start_rot: jax.Array
  target_pos: jax.Array
  target_rot: jax.Array


def rot_z(angle: jax.Array) -> jax.Array:
  """(..., 3, 3) rotations about z by `angle` (...,) rad."""
  c, s = jnp.cos(angle), jnp.sin(angle)
  z, o = jnp.zeros_like(angle), jnp.ones_like(angle)
  return jnp.stack([jnp.stack([c, -s, z], -1), jnp.stack([s, c, z], -1),
                    jnp.stack([z, z, o], -1)], -2)


def rot2(angle) -> jax.Array:
  """(..., 2, 2) planar rotations by `angle` (...,) rad."""
  c, s = jnp.cos(angle), jnp.sin(angle)
  return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def turn(angle, d: int) -> np.ndarray:
  """(..., d, d) the task's turns by `angle` (...,) rad (numpy): in the plane (d = 2), about
  the vertical z (d = 3)."""
  angle = np.asarray(angle, np.float64)
  c, s = np.cos(angle), np.sin(angle)
  r = np.zeros(angle.shape + (d, d)) + np.eye(d)
  r[..., 0, 0], r[..., 0, 1], r[..., 1, 0], r[..., 1, 1] = c, -s, s, c
  return r


def nominal_start(sm: SimModel) -> np.ndarray:
  """(3,) the nominal pickup position: ahead of and below the shoulder, scaled by the reach."""
  return np.asarray(sm.shoulder) + sm.reach * np.array([0.42, -0.05, -0.30])


def sample_tasks(key: jax.Array, n: int, sm: SimModel, *, distance: float = 0.35,
                 spread: float = 0.05, yaw: float = 0.4, dtype=jnp.float32) -> Task:
  """Random tasks: start near `nominal_start`, target `distance * reach` further along x.

  Args:
    key: PRNG key. n: number B of tasks. sm: the model.
    distance: transport length along world x, as a fraction of the arm's reach.
    spread: half-width of the uniform jitter of each position, fraction of the reach.
    yaw: half-width (rad) of the uniform rotation about z of each frame.

  Returns:
    Task with fields (B, 3) and (B, 3, 3).
  """
  k1, k2, k3, k4 = jax.random.split(key, 4)
  start0 = jnp.asarray(nominal_start(sm), dtype)
  jit = lambda k: sm.reach * spread * jax.random.uniform(k, (n, 3), dtype, -1.0, 1.0)
  start = start0 + jit(k1)
  target = start0 + jnp.asarray([distance * sm.reach, 0.0, 0.0], dtype) + jit(k2)
  angles = lambda k: jax.random.uniform(k, (n,), dtype, -yaw, yaw)
  return Task(start, rot_z(angles(k3)), target, rot_z(angles(k4)))


REACH_MARGIN, REACH_INNER = 0.95, 0.15


def reachable(sm: SimModel, points, *, margin: float = REACH_MARGIN,
              inner: float = REACH_INNER) -> np.ndarray:
  """(...,) bool: points (..., 3) within the reachable shell of `check_task` (numpy)."""
  r = np.linalg.norm(np.asarray(points, np.float64) - np.asarray(sm.shoulder), axis=-1)
  return (r <= margin * sm.reach) & (r >= inner * sm.reach)


def check_task(sm: SimModel, task: Task, *, extra_points=(), margin: float = REACH_MARGIN,
               inner: float = REACH_INNER) -> None:
  """Conservative workspace check, before tracing: every point within the reachable shell.

  A point p is accepted when `inner * reach <= |p - shoulder| <= margin * reach` (reach: the
  sum of the link lengths up to `ee`). Necessary, not sufficient: the rollout's IK error is
  reported in the metrics.

  Args:
    task: fields (3,)/(3, 3) or batched (B, 3)/(B, 3, 3).
    extra_points: more (..., 3) arrays to check (e.g. waypoints, the path's apex).

  Raises:
    ValueError: wrong shapes, non-finite values, non-rotations or unreachable points.
  """
  nd = _validate.check_ndim("task.start_pos", task.start_pos, (1, 2), "(3,) or (B, 3)")
  lead = tuple(np.shape(task.start_pos)[:-1])
  for name in ("start_pos", "target_pos"):
    _validate.check_shape(f"task.{name}", getattr(task, name), lead + (3,), "(B, 3)"[3 - nd:])
  for name in ("start_rot", "target_rot"):
    _validate.check_shape(f"task.{name}", getattr(task, name), lead + (3, 3))
  for name, value in task._asdict().items():
    _validate.check_finite(f"task.{name}", value)
  if not all(_validate.is_concrete(v) for v in task):
    return
  for name in ("start_rot", "target_rot"):
    r = np.asarray(getattr(task, name), np.float64)
    err = np.max(np.abs(r @ np.swapaxes(r, -1, -2) - np.eye(3))) if r.size else 0.0
    if err > 1e-4 or np.any(np.linalg.det(r) < 0):
      raise ValueError(f"task.{name}: expected rotation matrices (R R^T = I, det 1)")
  shoulder = np.asarray(sm.shoulder)
  points = [("task.start_pos", task.start_pos), ("task.target_pos", task.target_pos)]
  points += [(f"extra_points[{i}]", p) for i, p in enumerate(extra_points)]
  for name, p in points:
    if not _validate.is_concrete(p):
      continue
    r = np.linalg.norm(np.asarray(p, np.float64) - shoulder, axis=-1)
    bad = (r > margin * sm.reach) | (r < inner * sm.reach)
    if np.any(bad):
      raise ValueError(
          f"{name}: out of reach: {int(np.sum(bad))} point(s) at distance "
          f"{float(np.max(np.where(bad, r, 0))):.3f} m from the shoulder; expected between "
          f"{inner * sm.reach:.3f} and {margin * sm.reach:.3f} m ({sm.name})")
