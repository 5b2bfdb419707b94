"""What a run reports: metrics to JSON, the printed summary (with units).

Whether a run failed is the verdict's (`experiments.verdict`: the `[verdict]` bounds, stored
in `metrics["verdict"]`); the summary's first line says so when it did.
"""

import math

import numpy as np

from experiments import paper_checks

# Units of the reported figures, by metric name (a per-rollout metric or a summary key).
UNITS = {
    "placement_error": "m", "reference_miss": "m", "release_tracking": "m",
    "tracking_error": "m", "robot_effort": "m^2/s^3", "human_effort": "N^2 s",
    "peak_force": "N", "saturation": "fraction of physics steps", "ik_error": "m + rad",
    "objective": "unitless", "wall_s": "s", "compile_s": "s", "sweep_s": "s",
    "rollouts_per_s": "rollouts/s", "first_evaluation_s": "s", "s_per_step": "s",
    "max_damping_dt": "unitless (physics_dt |eig K^V|)", "max_stiffness": "1/s^2",
    "max_force_gain": "unitless", "max_force_gain_sym": "unitless", "confidence": "fraction",
    "min_finite_fraction": "fraction", "log_likelihood": "nats per datapoint",
    "r": "unitless", "ratio": "unitless",
    "min_coupled_stiffness": "1/s^2", "max_spectral_radius": "unitless (< 1: stable)",
    "partner_stiffness": "N/m", "partner_damping": "N s/m", "physics_dt": "s",
    "memory_gb": "GB",
}
_SKIP = ("paper_checks", "paper_claims", "kind", "seed", "timings_s", "grid", "evaluation")


def jsonable(value):
  """Metrics to JSON: numpy and jax scalars and arrays to Python, non-finite to null."""
  if isinstance(value, dict):
    return {str(k): jsonable(v) for k, v in value.items()}
  if isinstance(value, (list, tuple)):
    return [jsonable(v) for v in value]
  if hasattr(value, "tolist"):
    return jsonable(value.tolist())
  if isinstance(value, float) and not math.isfinite(value):
    return None
  return value


def _fmt(value) -> str:
  if isinstance(value, float):
    return f"{value:.4g}"
  return "n/a" if value is None else str(value)


def _label(key: str) -> str:
  unit = UNITS.get(key)
  return f"{key} ({unit})" if unit else key


def failed(metrics: dict) -> str | None:
  """One line when the run's verdict (`metrics["verdict"]`, `experiments.verdict.judge`)
  failed: how many bounds it breaches and the first; None when it passed or has none."""
  verdict = metrics.get("verdict")
  if not isinstance(verdict, dict) or verdict.get("passed", True):
    return None
  lines = verdict.get("failed") or []
  if "points" in verdict:
    return (f"every one of the {verdict['points']} grid points is outside the physical "
            f"bounds ([verdict]), e.g. {lines[0] if lines else '?'}")
  more = f" (and {len(lines) - 1} more bound(s))" if len(lines) > 1 else ""
  return f"outside the physical bounds ([verdict]): {lines[0] if lines else '?'}{more}"


def compliance_lines(metrics: dict) -> list[str]:
  """What the person feels and how far the robot yields to a push, in words."""
  c, f7 = metrics.get("compliance"), metrics.get("fig7")
  lines = []
  if c and c.get("felt_mass_kg"):
    felt = ", ".join(f"{a} {v['median']:.3g} kg (max {v['max']:.3g})"
                     for a, v in c["felt_mass_kg"].items())
    lines.append(f"  felt mass while carrying, 1 / (1 - K^F_ii), median over reproductions "
                 f"and steps: {felt}")
    lines.append(f"  gains: max eigenvalue of sym(K^F) {_fmt(c['max_force_gain_sym'])}, max "
                 f"damping ratio {_fmt(c['max_damping_ratio'])}, min coupled stiffness for "
                 f"partners of 0-1000 N/m {_fmt(c['min_coupled_stiffness_0_1000'])} 1/s^2; "
                 f"max |u_ff| {_fmt(c['max_feedforward'])} m/s^2, max |u(0)| "
                 f"{_fmt(c['max_command_t0'])} m/s^2")
  if f7:
    parts = []
    for a in ("x1", "x2", "x3"):
      if a in f7:
        r = f7[a]
        sensed = (f", sensed {100 * min(r['sensed_over_applied']):.0f}-"
                  f"{100 * max(r['sensed_over_applied']):.0f} % of it"
                  if r.get("sensed_over_applied") else "")
        per_10n = float(np.median(r["deviation_mm_per_10N"]))
        parts.append(f"along {a} it yields {per_10n:.3g} mm per 10 N (median of "
                     f"{len(r['deviation_mm'])}){sensed}")
    lines.append(f"  Fig. 7, pushed at the grip by {_fmt(f7['magnitude_N'])} N mid-task: "
                 + "; ".join(parts))
  return lines


def summary(name: str, out_dir, metrics: dict) -> str:
  """The text printed at the end of a run: every scalar and group with its unit."""
  where = out_dir if out_dir is not None else "(not kept)"
  lines = [f"== {name}: {metrics.get('kind', '')} (seed {metrics.get('seed')}) -> {where}"]
  verdict = failed(metrics)
  if verdict:
    lines.append(f"  !! FAILED: {verdict}")
  for key, value in metrics.items():
    if key in _SKIP or isinstance(value, (dict, list)):
      continue
    lines.append(f"  {_label(key):<40} {_fmt(value)}")
  for group, values in metrics.items():
    if not isinstance(values, dict) or group in _SKIP:
      continue
    if not all(isinstance(v, (int, float, bool)) or v is None for v in values.values()):
      continue
    unit = UNITS.get(group)
    inner = ", ".join(f"{k} {_fmt(v)}" + ("" if unit else
                                          (f" {UNITS[k]}" if k in UNITS else ""))
                      for k, v in values.items())
    lines.append(f"  {_label(group)}: {inner}")
  checks = metrics.get("paper_checks")
  if checks:
    lines.append("  the paper's claims on the nominal reproduction (each ratio > 1 where the "
                 "claim holds):")
    for key, c in checks.items():
      figure, claim, _ = paper_checks.CLAIMS.get(key, ("", key, ""))
      word = "holds" if c["pass"] else "does not hold"
      lines.append(f"    {figure}: {claim}: {word} here ({_fmt(c['value'])}) [{key}]")
  lines += compliance_lines(metrics)
  claims = metrics.get("paper_claims")
  if claims:
    lines.append("  the paper's claims over the run's reproductions (median, interval, fraction):")
    lines += [f"    {line}" for line in paper_checks.describe(claims)]
  return "\n".join(lines)
