"""The objective shared by sweeps (a metric column) and tuning (the loss): config `[objective]`.

Per rollout, four unitless terms, each 1 when its figure equals the scale the config names:

  J = (e_place / s_place)^2            placement error at the release, m     (s_place, m)
    + (e_track / s_track)^2            RMS tracking error of the reference, m (s_track, m)
    + E_human / (T_d s_force^2)        the partner's RMS active force, N      (s_force, N)
    + E_robot / (T_d s_accel^2)        the robot's RMS command u, m/s^2        (s_accel, m/s^2)

with `E_human = int |f_h|^2 dt` (N^2 s) and `E_robot = int |u|^2 dt` (m^2/s^3) as the rollout
metrics of `sims` report them, and `T_d` (s) the rollout's duration, so that the effort terms
are squared RMS values. A rollout that does not count (it went unstable, or its initial pose
was not reached: `sims.rollout.valid`) scores `failure_penalty` instead of J: the mean over a
batch is always over every rollout, never over a shrinking set of survivors. The penalty's
default (100) is what a 10 cm placement error would score.

The default scales are the task's own resolutions, chosen before any tuning: 1 cm for
placement and tracking (the position resolution of `control.cov_floor`), 5 N for the
partner's force (half the paper's 10 N perturbation pulse: a push a person notices) and
5 m/s^2 for the robot's command: in Eq. (16), `xdd = u + f`, u and f act on the same unit
mass, so a command that cancels a 5 N push is 5 m/s^2 (while carrying, u is mostly that:
on the WAM at the paper's operating point RMS u is 7.2 m/s^2 beside an RMS wrist force of
6.5 N and an RMS end-effector acceleration of 0.9 m/s^2).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

TERMS = ("placement", "tracking", "partner_force", "robot_command")


class Objective(NamedTuple):
  """The objective's settings (each a () float; `from_config` builds it).

  Attributes:
    placement_scale: m. tracking_scale: m. force_scale: N, on the partner's RMS active force.
    accel_scale: m/s^2, on the robot's RMS commanded acceleration.
    duration: s, the rollout's length T_d (turns the effort integrals into mean squares).
    failure_penalty: unitless, the score of a rollout that does not count.
  """

  placement_scale: float = 0.01
  tracking_scale: float = 0.01
  force_scale: float = 5.0
  accel_scale: float = 5.0
  duration: float = 10.0
  failure_penalty: float = 100.0


def from_config(config, duration: float) -> Objective:
  """The Objective of a config's `[objective]` section, for rollouts `duration` s long."""
  o = config.objective
  if not duration > 0:
    raise ValueError(f"duration: expected a positive rollout length in s, got {duration}")
  return Objective(float(o.placement_scale), float(o.tracking_scale), float(o.force_scale),
                   float(o.accel_scale), float(duration), float(o.failure_penalty))


def describe(obj: Objective) -> str:
  """J in one line, with the scales (for reports)."""
  return (f"J = (placement / {obj.placement_scale:g} m)^2 + (tracking / "
          f"{obj.tracking_scale:g} m)^2 + (partner RMS force / {obj.force_scale:g} N)^2 + "
          f"(robot RMS acceleration / {obj.accel_scale:g} m/s^2)^2 per rollout over "
          f"{obj.duration:g} s; {obj.failure_penalty:g} for a failed rollout; mean over all")


def _get(metrics, name: str):
  """A metric of `sims.Metrics` (attribute) or of a metrics dict (key)."""
  return metrics[name] if isinstance(metrics, dict) else getattr(metrics, name)


def terms(metrics, obj: Objective) -> dict:
  """The four terms of J (module docstring) by name (TERMS), each (B,) or ().

  Args:
    metrics: `sims.Metrics`, or a dict with at least its four fields used here.
  """
  return {
      "placement": jnp.square(_get(metrics, "placement_error") / obj.placement_scale),
      "tracking": jnp.square(_get(metrics, "tracking_error") / obj.tracking_scale),
      "partner_force": _get(metrics, "human_effort") / (obj.duration * obj.force_scale ** 2),
      "robot_command": _get(metrics, "robot_effort") / (obj.duration * obj.accel_scale ** 2),
  }


def counts(metrics) -> jax.Array:
  """Whether each rollout counts (stable and started where asked): (B,) or () bool."""
  return jnp.asarray(_get(metrics, "finite")) & jnp.asarray(_get(metrics, "ik_ok"))


def per_rollout(metrics, obj: Objective) -> jax.Array:
  """J of each rollout, `failure_penalty` where the rollout does not count.

  Args:
    metrics: `sims.Metrics` (fields (B,) or () for one rollout).
    obj: the Objective.

  Returns:
    (B,) (or ()) finite values. A failed rollout's gradient is exactly 0: the penalty is a
    constant, and neither its metrics' NaN partials (the select below) nor those of the
    frozen lane's physics (`sims.rollout`) reach the gradient.
  """
  used = ("placement_error", "tracking_error", "human_effort", "robot_effort")
  values = {name: jnp.asarray(_get(metrics, name)) for name in used}
  ok = counts(metrics)
  for v in values.values():
    ok = ok & jnp.isfinite(v)
  # The double select: a failed rollout's metrics are replaced before J is computed, so
  # their NaN or infinite partials never meet the zero cotangent (0 * NaN = NaN).
  safe = {name: jnp.where(ok, v, jnp.zeros_like(v)) for name, v in values.items()}
  j = sum(terms(safe, obj).values())
  return jnp.where(ok, j, jnp.asarray(obj.failure_penalty, j.dtype))
