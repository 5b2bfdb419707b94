"""What a tuning run reports: batches' objectives and figures, paired improvements, tables.

Every comparison of two R is paired: the same held-out frames, partners and noise, the
rollouts resampled jointly by the bootstrap, so the spread the draws share cancels out.
"""

import numpy as np

from experiments import objective, stats
from experiments.config_check import gradient_on

# Per-rollout figures reported for a batch (means over the rollouts that count).
FIGURES = ("placement_error", "reference_miss", "release_tracking", "tracking_error",
           "robot_effort", "human_effort", "peak_force", "saturation", "ik_error")
AXES = ("x1", "x2", "x3")


def paired_improvement(j: np.ndarray, j_ref: np.ndarray, confidence: float = 0.95, *,
                       n_boot: int = stats.N_BOOTSTRAP, seed: int = 0) -> dict:
  """`1 - mean(j) / mean(j_ref)` over the same B rollouts (B,) each (`value`), with a paired
  percentile-bootstrap interval (`ci_lo`, `ci_hi`) (the rollouts resampled jointly, so the
  shared frames, partners and noise cancel out of the spread)."""
  j, j_ref = np.asarray(j, np.float64), np.asarray(j_ref, np.float64)
  value = float(1.0 - j.mean() / j_ref.mean())
  idx = np.random.default_rng(seed).integers(0, j.size, size=(n_boot, j.size))
  boot = 1.0 - j[idx].mean(1) / j_ref[idx].mean(1)
  lo, hi = np.quantile(boot, [(1 - confidence) / 2, (1 + confidence) / 2])
  return {"value": value, "ci_lo": float(lo), "ci_hi": float(hi), "n": int(j.size)}


def batch_report(m: dict, scoring: objective.Objective, confidence: float = 0.95) -> dict:
  """A batch's objective (mean over every rollout, with a bootstrap interval), its terms and
  figures (means over the rollouts that count; the efforts also as RMS values, N and
  m/s^2; the felt mass per axis), and the failure count."""
  m = {k: np.asarray(v) for k, v in m.items()}
  ok = np.asarray(objective.counts(m))
  everyone = np.ones(ok.shape, bool)
  mean, lo, hi, n = stats.bootstrap_interval(m["objective"], everyone, confidence)
  avg = lambda v: float(np.mean(np.asarray(v, np.float64)[ok])) if ok.any() else float("nan")  # noqa: E731
  out = {"objective": mean, "objective_ci": [lo, hi], "n_rollouts": n,
         "n_failed": int(np.sum(~ok)),
         "terms": {k: avg(v) for k, v in objective.terms(m, scoring).items()}}
  out.update({name: avg(m[name]) for name in FIGURES})
  out["human_rms_force"] = float(np.sqrt(out["human_effort"] / scoring.duration))
  out["robot_rms_command"] = float(np.sqrt(out["robot_effort"] / scoring.duration))
  felt = np.asarray(m["felt_mass"], np.float64)
  out["felt_mass"] = {a: avg(felt[:, j]) for j, a in enumerate(AXES)}
  return out


def term_gradients(jacobian, parameterization: str) -> dict:
  """dJ_term / dlog R_ii at the initial R, per term (rows of `jacobian`) and diagonal entry.

  Args:
    jacobian: dict term -> d(mean term)/dtheta; theta (6,) (log_diag), (6, 6) (cholesky:
      the diagonal of theta is log sqrt(R_ii) at a diagonal R) or (J, 6) (time_basis: the
      sum over the basis is the derivative for a constant change of log R_ii).
  """
  out = {}
  for name, g in jacobian.items():
    g = np.asarray(g, np.float64)
    if parameterization == "cholesky":
      g = 0.5 * np.diagonal(g)
    elif g.ndim == 2:
      g = g.sum(0)
    out[name] = g.tolist()
  return out


def training_objective(entry: dict) -> float:
  """A candidate's mean J over every training frame, the validation split pooled in (`entry`:
  name -> {"train", "validation" (optional), "heldout"} `batch_report`s): what the grid's
  best point is chosen by, the data the tuner saw."""
  parts = [entry[k] for k in ("train", "validation") if k in entry]
  n = sum(p["n_rollouts"] for p in parts)
  return float(sum(p["objective"] * p["n_rollouts"] for p in parts) / n)


def _diagonal(cost: np.ndarray) -> np.ndarray:
  """(6,) of R, or (11, 6) of R_t at 11 evenly spaced control steps."""
  diag = np.diagonal(cost, axis1=-2, axis2=-1)
  return diag[np.linspace(0, len(diag) - 1, 11).astype(int)] if diag.ndim == 2 else diag


def summary(config, st, scoring, rec: dict, report: dict, heldout_j: dict, gradients: dict,
            cost_tuned: np.ndarray, **timings) -> dict:
  """A tuning run's metrics (`experiments.tune`'s module docstring) from its record `rec`
  (`tune.optimize`), the candidates' `report` (name -> {train, validation (with a validation
  split), heldout} `batch_report`),
  their held-out J per rollout, dJ/dlog R per term at the start (`term_gradients`), the
  tuned R (6, 6) or R_t (T, 6, 6) and the timings (s) by name."""
  tu = config.tune
  grid = [k for k in report if k.startswith("grid_")]
  # The grid's best R is chosen on the training frames (the validation split included), as
  # the tuned one is.
  grid_best = min(grid, key=lambda k: training_objective(report[k])) if grid else None
  val = rec.get("validation_history") or []
  seconds = rec["seconds"]
  metrics = {
      "n_components": config.model.n_components, "em_converged": st.em_converged,
      "n_devices": st.n_devices, "steps": tu.steps, "optimizer": tu.optimizer,
      "parameterization": tu.parameterization, "n_basis": tu.n_basis,
      "gradient": gradient_on(config), "arm_runs": rec["arm_runs"],
      "stopped_at_step": rec["stopped_at"],
      "n_rejected_by_plant": sum(r.get("reason") == "plant" for r in rec["rejected"]),
      "objective": {"definition": objective.describe(scoring), **scoring._asdict()},
      "objective_history": rec["history"], "n_failed_history": rec["n_failed"],
      "rejected_steps": rec["rejected"], "n_rejected": len(rec["rejected"]),
      "n_validation_frames": tu.n_validation_frames, "validation_history": val,
      "validation_objective_before": val[0] if val else float("nan"),
      "validation_objective_after": val[-1] if val else float("nan"),
      "n_rejected_by_validation": sum(r.get("reason") == "validation"
                                      for r in rec["rejected"]),
      **timings,
      "s_per_step": float(np.mean(seconds)) if seconds else float("nan"),
      "tune_s": float(np.sum(seconds)),
      "term_gradients_at_start": gradients,
      "train_objective_before": report["initial"]["train"]["objective"],
      "train_objective_after": report["tuned"]["train"]["objective"],
      "train_terms_before": report["initial"]["train"]["terms"],
      "train_terms_after": report["tuned"]["train"]["terms"],
      "reference_miss": report["initial"]["heldout"]["reference_miss"],
      "heldout_objective_tuned": report["tuned"]["heldout"]["objective"],
      "heldout_objective_paper_r": report["paper"]["heldout"]["objective"],
      "heldout_objective_initial": report["initial"]["heldout"]["objective"],
      "grid_best": grid_best,
      "heldout_objective_grid_best": (report[grid_best]["heldout"]["objective"]
                                      if grid_best else float("nan")),
      "heldout_improvement_over_paper_r": paired_improvement(heldout_j["tuned"],
                                                             heldout_j["paper"]),
      "heldout_improvement_over_grid_best": (
          paired_improvement(heldout_j["tuned"], heldout_j[grid_best]) if grid_best else {}),
      "heldout_improvement_of_grid_best_over_paper_r": (
          paired_improvement(heldout_j[grid_best], heldout_j["paper"]) if grid_best else {}),
      "grid_best_train_objective": (training_objective(report[grid_best]) if grid_best
                                    else float("nan")),
      "heldout_failed": {k: v["heldout"]["n_failed"] for k, v in report.items()},
      "heldout_objective_per_rollout": {k: heldout_j[k].tolist() for k in
                                        ("tuned", "paper", grid_best) if k in heldout_j},
      "tuned_r_diagonal": _diagonal(cost_tuned).tolist(),
      "evaluation": report,
  }
  return metrics


def markdown(metrics: dict) -> str:
  """The held-out comparison as a markdown table (J unitless, errors in m)."""
  rows = ["| R | held-out J (95 % CI) | failed | tracking (m) | person RMS force (N) | "
          "robot RMS u (m/s²) | felt mass x1 / x3 | placement (m) |",
          "|---|---|---|---|---|---|---|---|"]
  names = ["tuned", "paper", "initial"] + ([metrics["grid_best"]] if metrics["grid_best"]
                                            else [])
  for name in names:
    h = metrics["evaluation"][name]["heldout"]
    lo, hi = h["objective_ci"]
    rows.append(f"| {name} | {h['objective']:.4g} ({lo:.4g}-{hi:.4g}) | {h['n_failed']} | "
                f"{h['tracking_error']:.4g} | {h['human_rms_force']:.4g} | "
                f"{h['robot_rms_command']:.4g} | {h['felt_mass']['x1']:.3g} / "
                f"{h['felt_mass']['x3']:.3g} | {h['placement_error']:.4g} |")
  return "\n".join(rows)
