"""A sweep's table: per grid point, the figures' means with intervals, the physical bounds
it breaches (`fails`), whether it is ranked and on the Pareto front (`experiments.sweep`)."""

import csv
from pathlib import Path

import numpy as np

from experiments import evaluation, objective, stats

AXES = ("x1", "x2", "x3")
# Per-rollout figures in the csv's column order (objective first). The efforts are RMS
# values (N, m/s^2) beside their integrals; felt_mass_x* are kg per kg of the unit mass.
METRICS = ("objective", "tracking_error", "robot_rms_command", "human_rms_force",
           "felt_mass_x1", "felt_mass_x2", "felt_mass_x3", "placement_error",
           "release_tracking", "reference_miss", "robot_effort", "human_effort", "peak_force",
           "saturation", "ik_error")
# The Pareto front's figures (lower is better on each).
PARETO = ("tracking_error", "robot_rms_command", "human_rms_force")


def valid(metrics: dict) -> np.ndarray:
  """(..., B) bool: the rollouts that count (stable, and started where asked)."""
  return np.asarray(objective.counts(metrics), bool)


def per_rollout_columns(out: dict, duration: float) -> dict:
  """The METRICS columns (G, B) from the program's figures (RMS efforts, felt mass per axis)."""
  cols = {k: np.asarray(v) for k, v in out.items() if k != "felt_mass"}
  cols["robot_rms_command"] = np.sqrt(np.asarray(out["robot_effort"], np.float64) / duration)
  cols["human_rms_force"] = np.sqrt(np.asarray(out["human_effort"], np.float64) / duration)
  felt = np.asarray(out["felt_mass"], np.float64)
  cols.update({f"felt_mass_{a}": felt[..., j] for j, a in enumerate(AXES)})
  return cols


def failures(row: dict, sw) -> list[str]:
  """Why a row is outside the sweep's physical bounds (`sweep.max_*`), one line per bound."""
  out = []
  if row["n_not_finite"] > sw.max_unstable:
    out.append(f"{row['n_not_finite']} unstable > sweep.max_unstable = {sw.max_unstable}")
  if row["n_valid"] < sw.min_finite_fraction * row["n_rollouts"] or row["n_valid"] == 0:
    out.append(f"{row['n_valid']} of {row['n_rollouts']} valid < sweep.min_finite_fraction "
               f"= {sw.min_finite_fraction:g}")
  for key, col, unit in (("max_placement", "placement_error", " m"),
                         ("max_saturation", "saturation", ""),
                         ("max_peak_force", "peak_force", " N")):
    v, bound = row[f"{col}_mean"], getattr(sw, key)
    if np.isfinite(v) and v > bound:
      out.append(f"{col} {v:.4g}{unit} > sweep.{key} = {bound:g}{unit} ({v / bound:.3g}x)")
  return out


def table(grid, metrics: dict, bic: np.ndarray, confidence: float, sw,
          deviations: np.ndarray | None = None, push=None) -> list[dict]:
  """One row per grid point: the grid values, counts, BIC of its K, mean and CI per metric,
  the push deviation per axis (mm per 10 N), `fails` (`failures`), `ranked`, `pareto`.

  Args:
    metrics: METRICS and finite, ik_ok, riccati_ok, each (G, B). sw: the SweepConfig.
    deviations: (G, A, n) m, the pushed lanes (`make_program`); push: their Push.
  """
  rows = []
  ok_all = valid(metrics)
  for gi in range(len(grid.r)):
    ok = ok_all[gi]
    row = {"grid_index": gi, "n_components": int(grid.n_components[gi]),
           "r": float(grid.r[gi]), "ratio": float(grid.ratio[gi])}
    row.update({f"shape_x{a + 1}": float(grid.shape[gi, a]) for a in range(3)})
    row.update(n_rollouts=int(ok.size), n_valid=int(ok.sum()),
               n_not_finite=int(np.sum(~np.asarray(metrics["finite"][gi], bool))),
               n_riccati_failed=int(np.sum(~np.asarray(metrics["riccati_ok"][gi], bool))),
               bic=float(bic[grid.k_index[gi]]))
    # J over every rollout (a failed one scores the penalty); the others over the valid ones
    use = np.stack([np.ones_like(ok) if name == "objective" else ok for name in METRICS])
    values = np.stack([np.asarray(metrics[name][gi], np.float64) for name in METRICS])
    for name, (mean, lo, hi, _) in zip(METRICS, stats.bootstrap_intervals(values, use,
                                                                          confidence)):
      row.update({f"{name}_mean": mean, f"{name}_ci_lo": lo, f"{name}_ci_hi": hi})
    for a, axis in enumerate(push.axes if push else ()):
      per10 = 1e3 * 10.0 / push.magnitude * np.asarray(deviations[gi, a], np.float64)
      fin = np.isfinite(per10)
      mean, lo, hi, _ = stats.bootstrap_interval(np.where(fin, per10, 0.0), fin, confidence)
      row.update({f"push_x{axis}_mm_per_10N_mean": mean, f"push_x{axis}_mm_per_10N_ci_lo": lo,
                  f"push_x{axis}_mm_per_10N_ci_hi": hi})
    fails = failures(row, sw)
    row.update(ranked=not fails, fails="; ".join(fails))
    rows.append(row)
  front = evaluation.pareto_front(
      np.array([[r[f"{k}_mean"] for k in PARETO] for r in rows]), [r["ranked"] for r in rows])
  for r, p in zip(rows, front):
    r["pareto"] = bool(p)
  return rows


def best(rows: list[dict]) -> dict | None:
  """The ranked row of the lowest mean objective (None when no row is ranked)."""
  ranked = [r for r in rows if r["ranked"] and np.isfinite(r["objective_mean"])]
  return min(ranked, key=lambda r: r["objective_mean"]) if ranked else None


def write_csv(rows: list[dict], path: Path) -> None:
  """Writes the rows (same keys each) as a csv with a header."""
  with open(path, "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)


SUMMARY = ("grid_index", "n_components", "r", "ratio", "ranked", "pareto", "objective_mean",
           "tracking_error_mean", "robot_rms_command_mean", "human_rms_force_mean",
           "felt_mass_x1_mean", "felt_mass_x3_mean")


def markdown(rows: list[dict], cols=SUMMARY) -> str:
  """The rows as a markdown table (`cols` present in the rows)."""
  cols = [c for c in cols if c in rows[0]]
  fmt = lambda v: f"{v:.4g}" if isinstance(v, float) else str(v)  # noqa: E731
  lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
  return "\n".join(lines + ["| " + " | ".join(fmt(r[k]) for k in cols) + " |" for r in rows])
