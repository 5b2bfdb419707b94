"""The objective of sweeps (a metric column) and tuning (the loss): config `[objective]`.

Two problems (`objective.kind`), per rollout, each term unitless:

"weighted": a weighted sum, each term 1 when its figure equals the scale the config names,

  J = (e_release / s_place)^2          |x - xbar| at the release, m: the controller's share
                                        of the placement error
    + (e_track / s_track)^2            RMS tracking error of the reference, m
    + E_human / (T_d s_force^2)        the partner's RMS active force, N
    + E_robot / (T_d s_accel^2)        the robot's RMS command u, m/s^2

"constrained": the person's effort under a tracking budget and a felt-mass bound (the
paper's Section V trade-off, docs/tuning.md),

  J = E_human / (T_d s_force^2)
    + w [max(0, e_track / b_track - 1)^2 + max(0, e_release / b_place - 1)^2
         + max(0, m_felt / m_max - 1)^2]

with `m_felt` the largest, over the axes, of the mean felt mass `1 / (1 - K^F_ii)` while
the partner holds the object (`felt_mass_carrying`) and `e_release` the controller's share
of the placement error (|x - xbar| at the release). The squared hinges are the quadratic
penalty of the constraints (0 where they hold, smooth at the bound); the tuner may take their
kernel estimate over the batch instead (`smoothed_hinge`, `batch_value(smooth=True)`), or
each once on the figure's 95 % prediction bound for a new frame (`prediction_bound`,
`batch_value(bound=True)`: a chance constraint).

`E_human = int |f_h|^2 dt` (N^2 s) and `E_robot = int |u|^2 dt` (m^2/s^3) are the rollout
metrics of `sims`, `T_d` (s) the rollout's duration. The reference's own miss of the target
(`reference_miss`) does not depend on R and is reported beside J, never in it. A rollout
that does not count (unstable, or its initial pose not reached: `counts`) scores
`failure_penalty`: the mean over a batch is always over every rollout.
"""

import statistics
from typing import NamedTuple

import jax
import jax.numpy as jnp

KINDS = ("weighted", "constrained")
TERMS = {"weighted": ("placement", "tracking", "partner_force", "robot_command"),
         "constrained": ("partner_force", "tracking_excess", "placement_excess",
                         "felt_mass_excess")}


class Objective(NamedTuple):
  """The objective's settings (`from_config` builds it; static in jitted code).

  Attributes:
    kind: "weighted" | "constrained" (module docstring).
    placement_scale: m. tracking_scale: m. force_scale: N, on the partner's RMS active force.
    accel_scale: m/s^2, on the robot's RMS commanded acceleration.
    duration: s, the rollout's length T_d (turns the effort integrals into mean squares).
    failure_penalty: unitless, the score of a rollout that does not count.
    tracking_budget: m, b_track. placement_budget: m, b_place.
    felt_mass_max: kg per kg of the unit-mass model, m_max.
    penalty: w, the weight of the squared constraint violations.
  """

  kind: str = "weighted"
  placement_scale: float = 0.01
  tracking_scale: float = 0.01
  force_scale: float = 5.0
  accel_scale: float = 5.0
  duration: float = 10.0
  failure_penalty: float = 100.0
  tracking_budget: float = 0.005
  placement_budget: float = 0.005
  felt_mass_max: float = 4.0
  penalty: float = 10.0


def from_config(config, duration: float) -> Objective:
  """The Objective of a config's `[objective]` section, for rollouts `duration` s long."""
  o = config.objective
  if not duration > 0:
    raise ValueError(f"duration: expected a positive rollout length in s, got {duration}")
  return Objective(str(o.kind), float(o.placement_scale), float(o.tracking_scale),
                   float(o.force_scale), float(o.accel_scale), float(duration),
                   float(o.failure_penalty), float(o.tracking_budget),
                   float(o.placement_budget), float(o.felt_mass_max), float(o.penalty))


def describe(obj: Objective) -> str:
  """J in one line, with the scales (for reports)."""
  tail = (f" per rollout over {obj.duration:g} s; {obj.failure_penalty:g} for a failed "
          f"rollout; mean over all")
  if obj.kind == "constrained":
    return (f"J = (partner RMS force / {obj.force_scale:g} N)^2 + {obj.penalty:g} "
            f"[max(0, tracking / {obj.tracking_budget:g} m - 1)^2 + max(0, release tracking / "
            f"{obj.placement_budget:g} m - 1)^2 + max(0, felt mass / {obj.felt_mass_max:g} - "
            f"1)^2]" + tail)
  return (f"J = (release tracking / {obj.placement_scale:g} m)^2 + (tracking / "
          f"{obj.tracking_scale:g} m)^2 + (partner RMS force / {obj.force_scale:g} N)^2 + "
          f"(robot RMS acceleration / {obj.accel_scale:g} m/s^2)^2" + tail)


def _get(metrics, name: str):
  """A metric of `sims.Metrics` (attribute) or of a metrics dict (key)."""
  return metrics[name] if isinstance(metrics, dict) else getattr(metrics, name)


def felt_mass_carrying(force_gain, times, human) -> jax.Array:
  """(d,) the mean, over the control steps at which the partner fully holds the object,
  of the felt mass `1 / (1 - K^F_ii)` along each axis (`tpgmm_jax.felt_mass`, Eq. (16)).

  Args:
    force_gain: (T, d, d) K^F. times: (T,) s. human: `sims.HumanParams` of the rollout
      (the window is `[grasp + ramp, release - ramp]`).
  """
  kf = jnp.diagonal(force_gain, axis1=-2, axis2=-1)
  felt = 1.0 / jnp.maximum(1.0 - kf, 1e-3)
  times = jnp.asarray(times, felt.dtype)
  w = ((times >= human.grasp_time + human.ramp)
       & (times <= human.release_time - human.ramp)).astype(felt.dtype)
  return jnp.sum(w[:, None] * felt, axis=0) / jnp.maximum(jnp.sum(w), 1.0)


SILVERMAN = 1.06  # Silverman's rule: a Gaussian kernel's bandwidth is 1.06 sigma n^(-1/5)


def smoothed_hinge(x: jax.Array, ok: jax.Array) -> jax.Array:
  """(B,) `E[max(0, x_i + h eps)^2]`, eps ~ N(0, 1): the squared hinge of each rollout under
  a Gaussian kernel of Silverman's bandwidth `h = 1.06 std(x) n^(-1/5)` (std over the n
  rollouts that count, `ok` (B,) bool), in closed form `(x^2 + h^2) Phi(x/h) + x h phi(x/h)`.

  The mean over the rollouts is the kernel density estimate of the hinge's expectation on a
  new frame: unlike the empirical mean, it sees frames that come close to the bound, so a
  few training frames that all stay inside a budget do not read as a budget never crossed.
  As n grows, h -> 0 and it becomes the plain `max(0, x)^2` (also where h = 0: n <= 1).
  """
  w = ok.astype(x.dtype)
  n = jnp.sum(w)
  mean = jnp.sum(w * x) / jnp.maximum(n, 1.0)
  var = jnp.sum(w * jnp.square(x - mean)) / jnp.maximum(n - 1.0, 1.0)
  pos = var > 0  # the double select: sqrt's and the division's partials stay finite at 0
  h = jnp.where(pos, SILVERMAN * jnp.sqrt(jnp.where(pos, var, 1.0))
                * jnp.maximum(n, 1.0) ** -0.2, 1.0)
  z = x / h
  smooth = ((jnp.square(x) + jnp.square(h)) * jax.scipy.stats.norm.cdf(z)
            + x * h * jax.scipy.stats.norm.pdf(z))
  return jnp.where(pos, smooth, jnp.square(jnp.maximum(x, 0.0)))


def terms(metrics, obj: Objective, smooth_over=None) -> dict:
  """The terms of J (module docstring) by name (`TERMS[obj.kind]`), each (B,) or ().

  Args:
    metrics: `sims.Metrics`, or a dict with at least the fields used here ("constrained":
      also `felt_mass`, (B, d) or (d,), `felt_mass_carrying`).
    smooth_over: None (the plain squared hinges), or (B,) bool, the rollouts whose spread
      sets the bandwidth of the kernel-smoothed hinges (`smoothed_hinge`; "constrained").
  """
  partner = _get(metrics, "human_effort") / (obj.duration * obj.force_scale ** 2)
  if obj.kind == "constrained":
    felt = jnp.max(jnp.asarray(_get(metrics, "felt_mass")), axis=-1)
    if smooth_over is None:
      hinge = lambda x: jnp.square(jnp.maximum(x - 1.0, 0.0))  # noqa: E731
    else:
      hinge = lambda x: smoothed_hinge(x - 1.0, smooth_over)  # noqa: E731
    return {"partner_force": partner,
            "tracking_excess": obj.penalty * hinge(_get(metrics, "tracking_error")
                                                   / obj.tracking_budget),
            "placement_excess": obj.penalty * hinge(_get(metrics, "release_tracking")
                                                    / obj.placement_budget),
            "felt_mass_excess": obj.penalty * hinge(felt / obj.felt_mass_max)}
  return {
      "placement": jnp.square(_get(metrics, "release_tracking") / obj.placement_scale),
      "tracking": jnp.square(_get(metrics, "tracking_error") / obj.tracking_scale),
      "partner_force": partner,
      "robot_command": _get(metrics, "robot_effort") / (obj.duration * obj.accel_scale ** 2),
  }


def counts(metrics) -> jax.Array:
  """Whether each rollout counts (stable and started where asked): (B,) or () bool."""
  return jnp.asarray(_get(metrics, "finite")) & jnp.asarray(_get(metrics, "ik_ok"))


def _used(kind: str) -> tuple:
  if kind == "constrained":
    return ("tracking_error", "release_tracking", "human_effort", "felt_mass")
  return ("release_tracking", "tracking_error", "human_effort", "robot_effort")


def _safe_figures(metrics, obj: Objective) -> tuple[dict, jax.Array]:
  """The figures J uses (`_used`), each replaced by 1 where the rollout does not count, and
  which rollouts count (stable, started where asked, finite figures)."""
  if obj.kind not in KINDS:
    raise ValueError(f"objective.kind: expected one of {KINDS}, got {obj.kind!r}")
  if obj.kind == "constrained" and not (isinstance(metrics, dict) and "felt_mass" in metrics):
    raise ValueError("objective.kind: 'constrained' needs the felt mass of the rollout's "
                     "gains (metrics['felt_mass'], experiments.evaluation.rollout_figures)")
  values = {name: jnp.asarray(_get(metrics, name)) for name in _used(obj.kind)}
  ok = counts(metrics)
  for name, v in values.items():
    finite = jnp.isfinite(v)
    ok = ok & (jnp.all(finite, axis=-1) if name == "felt_mass" else finite)
  safe = {name: jnp.where(ok[..., None] if name == "felt_mass" else ok, v, jnp.ones_like(v))
          for name, v in values.items()}
  return safe, ok


def safe_terms(metrics, obj: Objective, smooth: bool = False) -> tuple[dict, jax.Array]:
  """The terms of J per rollout (`terms`; `smooth`: the kernel-smoothed hinges over the
  rollouts that count), 0 where the rollout does not count, and which rollouts count ((B,)
  or () bool: stable, started where asked, finite figures).

  The double select: a failed rollout's figures are replaced before the terms are computed,
  so their NaN or infinite partials never meet the zero cotangent (0 * NaN = NaN).

  Raises:
    ValueError: `kind` unknown, or "constrained" without `felt_mass` in the metrics.
  """
  safe, ok = _safe_figures(metrics, obj)
  parts = terms(safe, obj, ok if smooth else None)
  return {k: jnp.where(ok, v, 0.0) for k, v in parts.items()}, ok


def t_quantile(p: float, dof: int) -> float:
  """Student's t quantile (Cornish-Fisher expansion about the normal's, to 1/dof^3: within
  4e-3 of the exact value at dof >= 4 for p <= 0.975), numpy, for static sizes."""
  z = statistics.NormalDist().inv_cdf(p)
  v = float(max(dof, 1))
  return (z + (z ** 3 + z) / (4 * v) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * v ** 2)
          + (3 * z ** 7 + 19 * z ** 5 + 17 * z ** 3 - 15 * z) / (384 * v ** 3))


def prediction_bound(x: jax.Array, ok: jax.Array, confidence: float = 0.95) -> jax.Array:
  """() the one-sided `confidence` prediction bound of x on a new rollout from the n = B
  rollouts (x (B,), `ok` (B,) bool: the ones that count): `mean + t s sqrt(1 + 1/n)`, t
  Student's quantile with n - 1 degrees of freedom (a normal model of x over frames)."""
  n_static = x.shape[0]
  w = ok.astype(x.dtype)
  n = jnp.maximum(jnp.sum(w), 1.0)
  mean = jnp.sum(w * x) / n
  var = jnp.sum(w * jnp.square(x - mean)) / jnp.maximum(n - 1.0, 1.0)
  pos = var > 0  # sqrt's partial stays finite at 0
  sd = jnp.where(pos, jnp.sqrt(jnp.where(pos, var, 1.0)), 0.0)
  return mean + t_quantile(confidence, n_static - 1) * sd * jnp.sqrt(1.0 + 1.0 / n)


def _bound_terms(safe: dict, ok, obj: Objective) -> dict:
  """The constrained objective's hinge terms on the 95 % prediction bound of each figure over
  the batch (`prediction_bound`): () each."""
  felt = jnp.max(safe["felt_mass"], axis=-1)
  hinge = lambda x, budget: obj.penalty * jnp.square(jnp.maximum(  # noqa: E731
      prediction_bound(x / budget, ok) - 1.0, 0.0))
  return {"tracking_excess": hinge(safe["tracking_error"], obj.tracking_budget),
          "placement_excess": hinge(safe["release_tracking"], obj.placement_budget),
          "felt_mass_excess": hinge(felt, obj.felt_mass_max)}


def per_rollout(metrics, obj: Objective) -> jax.Array:
  """J of each rollout, `failure_penalty` where the rollout does not count.

  Args:
    metrics: `sims.Metrics` or a dict (fields (B,) or () for one rollout; see `terms`).
    obj: the Objective.

  Returns:
    (B,) (or ()) finite values. A failed rollout's gradient is exactly 0: the penalty is a
    constant, and neither its metrics' NaN partials (`safe_terms`) nor those of the frozen
    lane's physics (`sims.rollout`) reach the gradient.
  """
  parts, ok = safe_terms(metrics, obj)
  j = sum(parts.values())
  return jnp.where(ok, j, jnp.asarray(obj.failure_penalty, j.dtype))


def batch_value(metrics, obj: Objective, weights=None, smooth: bool = False,
                bound: bool = False) -> jax.Array:
  """() the mean of J over a batch, with each term's mean weighted by `weights` (n_terms,)
  in `TERMS[obj.kind]`'s order (None: ones, the mean of `per_rollout`). `weights` = a unit
  vector gives one term's mean, whose gradient is that term's: J = sum of the terms' means
  + failure_penalty x the failed fraction (a constant). `smooth` ("constrained"): the
  squared hinges kernel-smoothed over the batch (`smoothed_hinge`), an estimate of their
  mean on new frames; `bound` ("constrained"): each squared hinge taken once, on the
  figure's 95 % prediction bound for a new frame (`prediction_bound`: the budgets hold on
  19 new frames in 20); neither: the plain mean of `per_rollout`."""
  parts, ok = safe_terms(metrics, obj, smooth)
  means = {k: jnp.mean(parts[k]) for k in TERMS[obj.kind]}
  if bound and obj.kind == "constrained":
    safe, _ = _safe_figures(metrics, obj)
    means.update(_bound_terms(safe, ok, obj))
  means = jnp.stack([means[k] for k in TERMS[obj.kind]])
  w = jnp.ones_like(means) if weights is None else jnp.asarray(weights, means.dtype)
  return jnp.dot(w, means) + obj.failure_penalty * jnp.mean(1.0 - ok.astype(means.dtype))
