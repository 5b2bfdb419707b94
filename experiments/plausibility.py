"""Are the demonstrations a task this robot can carry out? Checked before anything compiles.

A demonstration `xi_t = [t; x; xd; f]` (s, m, m/s, N) is held against a person carrying an
object with the robot and against the robot's limits (`LIMITS`):

  duration   t[-1] - t[0] in [MIN_DURATION_S, MAX_DURATION_S]
  position   |x| <= MAX_POSITION_M (no robot here reaches farther than about 1.5 m from its base)
  speed      |xd| and the speed of x over t <= the robot's end-effector speed
  accel      |d xd / dt| (finite differences of the recorded velocity) <= its acceleration
             (the arms: `LIMITS`; the planar robot is sized from the demonstrations, `SIZED`)
  force      |f| <= MAX_FORCE_N (what a person pushes with both arms, with room to spare)
  frames     each frame's A holds a rotation (R R^T = I, det 1) in its position block

A figure over ten times its bound (time: over its bound) that is in range once divided by
1000 is named as a units mistake (time in ms, positions in mm, ...). Every problem found goes into one
`ConfigError` line naming the key (`demos.path`, `model.path` or `demos`) and the field.
"""

from typing import NamedTuple

import numpy as np

from experiments.config import ConfigError

MIN_DURATION_S = 0.5  # shorter than any transport a person and a robot do together
MAX_DURATION_S = 600.0  # 10 min for one demonstration: a recording, not a carry
MAX_POSITION_M = 5.0  # |x| in the world frame
MAX_FORCE_N = 500.0  # |f| at the wrist


class Limits(NamedTuple):
  """A robot's end-effector limits: speed (m/s) and acceleration (m/s^2)."""
  speed: float
  accel: float


# Barrett's WAM data sheet gives about 3 m/s and 20 m/s^2 at the end effector; arm3, and any
# robot not in SIZED, is held to the same.
DEFAULT_LIMITS = Limits(3.0, 20.0)
LIMITS = {"wam": DEFAULT_LIMITS, "arm3": DEFAULT_LIMITS}
# Robots sized from the demonstrations they learn from, by the factor on their peak speed. The
# planar robot (`sims.robots.planar.adapt`, docs/robots.md): speed limit three times the
# demonstrated peak speed, actuators twice the force the demonstrated motion needs (so no
# demonstrated acceleration is beyond it). The peak here is the positions' speed over the
# time column, not the recorded velocities', so velocities in mm/s still stand out.
SIZED = {"planar": 3.0}

UNIT = 1000.0  # ms for s, mm for m, mm/s for m/s: the mistakes looked for


def _judge(what: str, value: float, limit: float, lo: float = 0.0, wrong_unit: str = "",
           right_unit: str = "", fix: str = "", factor: float = 10.0, of: str = "") -> str | None:
  """A problem line when `value` is outside [lo, limit]; a units mistake when it is above
  `factor` times the limit and value / 1000 is inside."""
  if lo <= value <= limit:
    return None
  if wrong_unit and value > factor * limit and lo <= value / UNIT <= limit:
    return (f"{what} {value:.4g}: looks like {wrong_unit}, not {right_unit} ({value / UNIT:.4g} "
            f"{right_unit} once {fix})")
  bound = f"<= {limit:g}" if value > limit else f">= {lo:g}"
  return f"{what} {value:.4g} {right_unit}, expected {bound}{of}"


def _rotation_error(A: np.ndarray, d: int) -> tuple[float, float]:
  """The largest |R R^T - I| and the smallest det R of the (..., d, d) position blocks."""
  r = A[..., 1:1 + d, 1:1 + d]
  err = np.abs(r @ np.swapaxes(r, -1, -2) - np.eye(d)).max()
  return float(err), float(np.linalg.det(r).min())


def robot_limits(robot: str, speed: np.ndarray | None) -> Limits:
  """`robot`'s limits (`LIMITS`), or for a robot in `SIZED` the limits it is sized to for
  demonstrations whose positions move at `speed` (m/s, any shape; None: time in wrong units,
  nothing to size from: no limit)."""
  if robot not in SIZED:
    return LIMITS.get(robot, DEFAULT_LIMITS)
  peak = float(speed.max()) if speed is not None and speed.size else float("inf")
  return Limits(SIZED[robot] * peak, float("inf"))


def problems(data: np.ndarray, A: np.ndarray, robot: str) -> list[str]:
  """What is implausible about demonstrations `data` (N, T, D = 1 + 3 d), frames `A`
  ((N, P, D, D) or (N, T, P, D, D)) for `robot`; [] when nothing is."""
  d = (data.shape[-1] - 1) // 3
  t, x, xd, f = (data[..., 0], data[..., 1:1 + d], data[..., 1 + d:1 + 2 * d],
                 data[..., 1 + 2 * d:])
  found = []
  span = float((t[:, -1] - t[:, 0]).max())
  short = float((t[:, -1] - t[:, 0]).min())
  dt = np.diff(t, axis=1)
  moving = dt > 0  # speed (m/s) of the positions and accel (m/s^2) of the recorded velocities
  speed = np.linalg.norm(np.diff(x, axis=1), axis=-1)[moving] / dt[moving]
  accel = np.linalg.norm(np.diff(xd, axis=1), axis=-1)[moving] / dt[moving]
  limits = robot_limits(robot, speed if MIN_DURATION_S <= span <= MAX_DURATION_S else None)
  whose = (f" (the {robot} robot's: {SIZED[robot]:g} x the positions' peak speed)"
           if robot in SIZED else f" (the {robot}'s end-effector speed)")
  found.append(_judge("'data[..., 0]' (time) spans", span, MAX_DURATION_S, MIN_DURATION_S,
                      "ms", "s", "divided by 1000", factor=1.0))
  if MIN_DURATION_S <= span <= MAX_DURATION_S and short < MIN_DURATION_S:
    found.append(f"'data[..., 0]' (time): a demonstration lasts {short:.3g} s, shorter than "
                 f"{MIN_DURATION_S:g} s (no carry is that quick)")
  found.append(_judge("'data' positions reach |x| =", float(np.linalg.norm(x, axis=-1).max()),
                      MAX_POSITION_M, 0.0, "mm", "m", "divided by 1000"))
  found.append(_judge("'data' velocities reach |xd| =",
                      float(np.linalg.norm(xd, axis=-1).max()), limits.speed, 0.0, "mm/s",
                      "m/s", "divided by 1000", of=whose))
  found.append(_judge("'data' forces reach |f| =", float(np.linalg.norm(f, axis=-1).max()),
                      MAX_FORCE_N, 0.0, "mN", "N", "divided by 1000"))
  if not any(found) and speed.size:  # units look right: now against the robot's own limits
    if speed.max() > limits.speed:
      found.append(f"'data' positions move at up to {speed.max():.3g} m/s over the time "
                   f"column, faster than the {robot}'s {limits.speed:g} m/s")
    if accel.max() > limits.accel:
      found.append(f"'data' velocities change at up to {accel.max():.3g} m/s^2, beyond the "
                   f"{robot}'s {limits.accel:g} m/s^2")
  err, det = _rotation_error(A, d)
  if err > 1e-4 or det < 0:
    found.append(f"'A': a frame's position block A[..., 1:{1 + d}, 1:{1 + d}] is not a rotation "
                 f"(max |R R^T - I| = {err:.3g}, min det {det:.3g}); the frames' orientations "
                 f"must be rotation matrices")
  return [p for p in found if p]


def check(demos, robot: str, key: str = "demos.path") -> None:
  """Raises one `ConfigError` line naming `key` when `problems` finds any in `demos`
  (`experiments.data.Demos`)."""
  found = problems(np.asarray(demos.data, np.float64), np.asarray(demos.A, np.float64), robot)
  if found:
    raise ConfigError(f"{key}: {'; '.join(found)}")
