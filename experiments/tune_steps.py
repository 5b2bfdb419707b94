"""The tune experiment's steps: a trust region on the optimizer's step (`experiments.tune`).

  evaluate_at(tuner, theta, ...)   the objective, its gradient and the figures at theta
  validate(tuner, theta, ...)      the objective on validation frames: a forward pass
  optimize(tuner, cur, ...)        `steps` trust-region steps: optax proposes
                                   `theta + s update(grad)`; accepted when J is finite, not
                                   above the current one and no more rollouts fail (and, with
                                   validation frames, neither rises there); s halves on a
                                   rejection and doubles, up to 1, on an acceptance

With a plant (`Tuner.plant_value`, `tune.gradient = "shaped"`) J and the failures are always
the arm's (MJX) and the gradient is the task-space plant's, corrected at each accepted theta
to the arm's figures there (`plant_offsets`: the corrected plant's J equals the arm's at
that theta, its gradient is the plant's). A proposal whose corrected plant J rises is
rejected without running the arm; one whose plant J does not rise is run on the arm and
accepted as above.

`tuner` is an `experiments.tune.Tuner`, the batches `experiments.tune.Batch`.
"""

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments import objective


# The steps stop once the trust factor falls below this (14 rejections in a row): a step of
# 1e-4 x the optimizer's moves J by less than float32 resolves, so the run has converged.
MIN_TRUST = 1e-4

# The figures of the task-space plant shifted to the arm's at the current point (`offsets`,
# zeroth-order model management): the tracking errors and both efforts. The felt mass is
# the gains' and exact on both.
CORRECTED = ("tracking_error", "release_tracking", "human_effort", "robot_effort")


def plant_offsets(arm: dict, plant: dict) -> dict:
  """The corrections of the plant's figures at one theta: (B,) per `CORRECTED` figure, the
  arm's minus the plant's (0 on rollouts that do not count on the arm), and `arm_counts`
  (B,) bool, the rollouts that count on the arm: one that fails there scores the failure
  penalty on the corrected plant too (the plant has no joint or torque limits)."""
  ok = np.asarray(objective.counts(arm), bool)
  out = {k: jnp.asarray(np.where(ok, np.asarray(arm[k], np.float64)
                                 - np.asarray(plant[k], np.float64), 0.0),
                        jnp.asarray(plant[k]).dtype) for k in CORRECTED}
  out["arm_counts"] = jnp.asarray(ok)
  return out


class Step(NamedTuple):
  """The host's view of one evaluated theta: J, failures and figures are the arm's; with a
  plant, `plant_value` is the corrected plant's J at theta and `offsets` its corrections."""

  theta: jax.Array
  opt_state: object
  value: float
  grad: jax.Array
  n_failed: int
  metrics: dict
  plant_value: float = float("nan")
  offsets: dict | None = None


def _failed(m) -> int:
  return int(np.sum(~np.asarray(objective.counts(m))))


def evaluate_at(tuner, theta, opt_state, model, batch, plant_figures=None) -> Step:
  """The objective, its gradient and the rollouts' figures at theta (blocks until done).
  With a plant: the arm's rollouts (a forward pass), the plant's at theta (`plant_figures`,
  or a forward pass) for the corrections, then the corrected plant's gradient."""
  if tuner.params_sharding is not None:
    # theta where the optimizer's steps leave it (replicated on the rollouts' mesh): a
    # host-made theta is another cache key of the gradient program, which then compiles twice
    theta = jax.device_put(theta, tuner.params_sharding)
  if tuner.plant_value is None:
    (value, m), grad = tuner.value_and_grad(theta, model, batch)
    value, grad, m = jax.block_until_ready((value, grad, m))
    return Step(theta, opt_state, float(value), grad, _failed(m), m)
  m = jax.block_until_ready(tuner.evaluate(tuner.cost(theta), model, batch))
  value = float(tuner.score(m))
  if plant_figures is None:  # zero offsets, the proposals' program (only its figures count)
    plant_figures = tuner.plant_value(theta, model, batch, plant_offsets(m, m))[1]
  offsets = plant_offsets(m, plant_figures)
  (plant_value, _), grad = jax.block_until_ready(
      tuner.value_and_grad(theta, model, batch, None, offsets))
  return Step(theta, opt_state, value, grad, _failed(m), m, float(plant_value), offsets)


def _acceptable(cand: Step, cur: Step) -> bool:
  return (np.isfinite(cand.value) and bool(np.all(np.isfinite(np.asarray(cand.grad))))
          and cand.value <= cur.value and cand.n_failed <= cur.n_failed)


def validate(tuner, theta, model, batch) -> tuple[float, int]:
  """The objective (mean of J) on the validation frames at theta and their failed
  rollouts: a forward pass (`Tuner.evaluate`), no gradient."""
  m = tuner.evaluate(tuner.cost(theta), model, batch)
  j = np.asarray(m["objective"], np.float64)
  return float(np.mean(j)), _failed(m)


def optimize(tuner, cur: Step, model, train, steps: int, *, guard, bar=None,
             validation=None) -> dict:
  """`steps` trust-region steps from the evaluated `cur` (module docstring); with
  `validation` frames a step is accepted only if their objective does not rise either (and
  no more of them fail). Returns the run's record: the last accepted Step, the objective,
  failure and validation histories (steps + 1 entries, [0] = cur's; validation [] without
  it), the rejected steps (with the reason: "train", "plant", "arm" or "validation"), the
  seconds per step, the number of proposals run on the arm (`arm_runs`) and `stopped_at`
  (the step after which the trust factor fell below `MIN_TRUST`, None if it never did)."""
  history, n_failed, seconds, arm_runs = [cur.value], [cur.n_failed], [], 0
  val = None if validation is None else validate(tuner, cur.theta, model, validation)
  val_history = [] if val is None else [val[0]]
  rejected, scale, stopped_at = [], 1.0, None
  for k in range(steps):
    t0 = time.perf_counter()
    theta_c, state_c = tuner.propose(cur.theta, cur.opt_state, cur.grad, cur.value,
                                     jnp.asarray(scale, cur.theta.dtype), model, train)
    cand_val = None
    if tuner.plant_value is None:
      cand = evaluate_at(tuner, theta_c, state_c, model, train)
      arm_runs += 1
      ok, reason = _acceptable(cand, cur), "train"
    else:
      plant_j, plant_m = tuner.plant_value(theta_c, model, train, cur.offsets)
      plant_j = float(plant_j)
      ok, reason = bool(np.isfinite(plant_j) and plant_j <= cur.plant_value), "plant"
      cand = Step(theta_c, state_c, float("nan"), None, cur.n_failed, {}, plant_j)
      if ok:
        cand = evaluate_at(tuner, theta_c, state_c, model, train, plant_m)
        arm_runs += 1
        ok, reason = _acceptable(cand, cur), "arm"
    if ok and val is not None:  # the forward pass only where the training frames accept
      cand_val = validate(tuner, cand.theta, model, validation)
      ok = bool(np.isfinite(cand_val[0]) and cand_val[0] <= val[0] and cand_val[1] <= val[1])
      reason = "validation"
    guard.kick()
    seconds.append(time.perf_counter() - t0)
    if ok:
      cur, val, scale, note = cand, cand_val, min(1.0, 2.0 * scale), ""
    else:
      rejected.append({"step": k + 1, "objective": cand.value, "n_failed": cand.n_failed,
                       "plant_objective": cand.plant_value, "scale": scale, "reason": reason,
                       "validation_objective": None if cand_val is None else cand_val[0]})
      scale *= 0.5
      why = "" if cand_val is None else f", validation J {cand_val[0]:.4g}"
      j = (f"plant J {cand.plant_value:.4g}" if reason == "plant"
           else f"J {cand.value:.4g}, {cand.n_failed} failed")
      note = f" (rejected: {j}{why}; trust {scale:g})"
    history.append(cur.value)
    n_failed.append(cur.n_failed)
    if val is not None:
      val_history.append(val[0])
    if bar is not None:
      extra = "" if val is None else f", validation J {val[0]:.4g}"
      bar.update(1, info=f"J {cur.value:.4g}{extra}{note}")
    if scale < MIN_TRUST:
      stopped_at = k + 1
      if bar is not None:
        bar.update(steps - stopped_at, info=f"J {cur.value:.4g}: converged (trust {scale:g})")
      break
  return {"last": cur, "history": history, "n_failed": n_failed,
          "validation_history": val_history, "rejected": rejected, "seconds": seconds,
          "arm_runs": arm_runs, "stopped_at": stopped_at}
