"""A run's verdict: its metrics against the physical bounds of the `[verdict]` config section.

Judged from the metrics a run already returns, never from new computation:

  bound (`verdict.` key)    metric judged                                       fails when
  max_unstable_fraction     rollouts_not_finite / n_rollouts                    >  bound
  max_ik_failed_fraction    rollouts_ik_failed / n_rollouts (frames not reached) >  bound
  max_riccati_failed        riccati_failed (control steps whose CARE failed)     >  bound
  max_saturation            saturation mean (fraction of torque-limited steps)   >  bound
  max_spectral_radius       stability.max_spectral_radius (loop with partner)    >= bound
  min_coupled_stiffness     stability.min_coupled_stiffness, 1/s^2               <= bound
  max_peak_force            peak_force mean, N (the partner's wrist force)       >  bound
  max_placement_error       placement_error mean, m                              >  bound

Means are over the valid rollouts (`sims.summarize`). A sweep is judged per grid point from
its `grid` rows (counts and `*_mean` columns; no stability report per point): it fails only
when every point fails. A tune is judged on the tuned R's held-out batch (`n_failed`, which
counts unstable and unreached rollouts together, against `max_unstable_fraction`, and the
means). A figure a run does not report is not judged.
"""

import dataclasses
import math

EXIT_FAILED = 3


def _num(value):
  return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) \
      else None


def _above(key, what, value, bound, unit, *, strict=True):
  """A breach line when `value` exceeds `bound` (`strict`: >, else >=), else None."""
  value = _num(value)
  if value is None or not math.isfinite(value):
    return None
  if value < bound or (strict and value == bound):
    return None
  by = f"{value / bound:.3g}x the bound" if bound > 0 else f"by {value - bound:.3g}"
  return f"{what} {value:.4g}{unit} exceeds verdict.{key} = {bound:g}{unit} ({by})"


def _fraction(key, what, count, total, bound):
  """A breach line when `count / total` exceeds `bound`, else None."""
  if not isinstance(count, int) or not isinstance(total, int) or total <= 0:
    return None
  fraction = count / total
  if fraction <= bound:
    return None
  by = f"{fraction / bound:.3g}x the bound" if bound > 0 else f"by {fraction:.3g}"
  return (f"{count} of {total} rollouts {what} (fraction {fraction:.3g}), above "
          f"verdict.{key} = {bound:g} ({by})")


def _means(get, bounds) -> list:
  return [
      _above("max_saturation", "mean torque saturation", get("saturation"),
             bounds.max_saturation, " of physics steps"),
      _above("max_peak_force", "mean peak partner force", get("peak_force"),
             bounds.max_peak_force, " N"),
      _above("max_placement_error", "mean placement error", get("placement_error"),
             bounds.max_placement_error, " m"),
  ]


def _reproduction(m: dict, bounds) -> list[str]:
  total = m.get("n_rollouts")
  stability = m.get("stability") if isinstance(m.get("stability"), dict) else {}
  stiffness = _num(stability.get("min_coupled_stiffness"))
  mean = lambda name: (m.get(name) or {}).get("mean") if isinstance(m.get(name), dict) \
      else None  # noqa: E731
  lines = [
      _fraction("max_unstable_fraction", "went unstable", m.get("rollouts_not_finite"), total,
                bounds.max_unstable_fraction),
      _fraction("max_ik_failed_fraction", "did not reach their start (IK)",
                m.get("rollouts_ik_failed"), total, bounds.max_ik_failed_fraction),
      _above("max_riccati_failed", "Riccati solves that failed", m.get("riccati_failed"),
             bounds.max_riccati_failed, " steps"),
      *_means(mean, bounds),
      _above("max_spectral_radius", "spectral radius of the loop with the partner",
             stability.get("max_spectral_radius"), bounds.max_spectral_radius, "",
             strict=False),
      None if stiffness is None or stiffness > bounds.min_coupled_stiffness else (
          f"coupled stiffness of robot and partner {stiffness:.4g} 1/s^2 is not above "
          f"verdict.min_coupled_stiffness = {bounds.min_coupled_stiffness:g} 1/s^2 (by "
          f"{bounds.min_coupled_stiffness - stiffness:.3g})"),
  ]
  return [line for line in lines if line]


def _grid_point(row: dict, bounds) -> list[str]:
  total = row.get("n_rollouts")
  not_finite = row.get("n_not_finite")
  valid = row.get("n_valid")
  ik = (total - not_finite - valid) if all(isinstance(v, int) for v in (total, not_finite,
                                                                          valid)) else None
  lines = [
      _fraction("max_unstable_fraction", "went unstable", not_finite, total,
                bounds.max_unstable_fraction),
      _fraction("max_ik_failed_fraction", "did not reach their start (IK)", ik, total,
                bounds.max_ik_failed_fraction),
      _above("max_riccati_failed", "rollouts with a failed Riccati solve",
             row.get("n_riccati_failed"), bounds.max_riccati_failed, ""),
      *_means(lambda name: row.get(f"{name}_mean"), bounds),
  ]
  return [line for line in lines if line]


def _tuned(m: dict, bounds) -> list[str]:
  held = ((m.get("evaluation") or {}).get("tuned") or {}).get("heldout") or {}
  lines = [_fraction("max_unstable_fraction", "failed (unstable or not started)",
                     held.get("n_failed"), held.get("n_rollouts"), bounds.max_unstable_fraction),
           *_means(held.get, bounds)]
  return [line for line in lines if line]


def judge(metrics: dict, bounds) -> dict:
  """The verdict of a run's metrics against `bounds` (a `VerdictConfig`).

  Returns:
    dict: `passed` (bool); `failed`, one line per bound breached (for a sweep, the lines of
    the grid points, each prefixed with its index); for a sweep also `points` (G) and
    `points_failed` (how many grid points breach a bound); `bounds` (the `[verdict]` used).
  """
  out = {"bounds": dataclasses.asdict(bounds)}
  grid = metrics.get("grid")
  if isinstance(grid, list) and grid:
    lines, n_failed = [], 0
    for row in grid:
      breaches = _grid_point(row, bounds)
      n_failed += bool(breaches)
      lines += [f"grid point {row.get('grid_index')}: {b}" for b in breaches]
    out.update(passed=n_failed < len(grid), failed=lines, points=len(grid),
               points_failed=n_failed)
    return out
  lines = _tuned(metrics, bounds) if "evaluation" in metrics else _reproduction(metrics, bounds)
  out.update(passed=not lines, failed=lines)
  return out


def banner(verdict: dict, prog: str) -> str:
  """The text shown on stderr for a verdict with breaches ('' when there is none)."""
  if not verdict.get("failed"):
    return ""
  rule = "!" * 78
  if "points" in verdict:
    head = (f"{prog}: {'FAILED RUN' if not verdict['passed'] else 'warning'}: "
            f"{verdict['points_failed']} of {verdict['points']} grid points are outside the "
            "physical bounds ([verdict]; the sweep fails only when every point does):")
    lines = verdict["failed"][:20]
    if len(verdict["failed"]) > 20:
      lines.append(f"... {len(verdict['failed']) - 20} more in metrics.json (verdict)")
  else:
    head = f"{prog}: FAILED RUN: outside the physical bounds ([verdict] config keys):"
    lines = verdict["failed"]
  return "\n".join([rule, head, *(f"  - {line}" for line in lines), rule]) + "\n"
