"""The tune experiment's steps: a trust region on the optimizer's step (`experiments.tune`).

  evaluate_at(tuner, theta, ...)   the objective, its gradient and the figures at theta
  validate(tuner, theta, ...)      the objective on validation frames: a forward pass
  optimize(tuner, cur, ...)        `steps` trust-region steps: optax proposes
                                   `theta + s update(grad)`; accepted when J is finite, not
                                   above the current one and no more rollouts fail (and, with
                                   validation frames, neither rises there); s halves on a
                                   rejection and doubles, up to 1, on an acceptance

`tuner` is an `experiments.tune.Tuner`, the batches `experiments.tune.Batch`.
"""

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments import objective


class Step(NamedTuple):
  """The host's view of one evaluated theta."""

  theta: jax.Array
  opt_state: object
  value: float
  grad: jax.Array
  n_failed: int
  metrics: dict


def evaluate_at(tuner, theta, opt_state, model, batch) -> Step:
  """The objective, its gradient and the rollouts' figures at theta (blocks until done)."""
  if tuner.params_sharding is not None:
    # theta where the optimizer's steps leave it (replicated on the rollouts' mesh): a
    # host-made theta is another cache key of the gradient program, which then compiles twice
    theta = jax.device_put(theta, tuner.params_sharding)
  (value, m), grad = tuner.value_and_grad(theta, model, batch)
  value, grad, m = jax.block_until_ready((value, grad, m))
  n_failed = int(np.sum(~np.asarray(objective.counts(m))))
  return Step(theta, opt_state, float(value), grad, n_failed, m)


def _acceptable(cand: Step, cur: Step) -> bool:
  return (np.isfinite(cand.value) and bool(np.all(np.isfinite(np.asarray(cand.grad))))
          and cand.value <= cur.value and cand.n_failed <= cur.n_failed)


def validate(tuner, theta, model, batch) -> tuple[float, int]:
  """The objective (mean of J) on the validation frames at theta and their failed
  rollouts: a forward pass (`Tuner.evaluate`), no gradient."""
  m = tuner.evaluate(tuner.cost(theta), model, batch)
  j = np.asarray(m["objective"], np.float64)
  return float(np.mean(j)), int(np.sum(~np.asarray(objective.counts(m))))


def optimize(tuner, cur: Step, model, train, steps: int, *, guard, bar=None,
             validation=None) -> dict:
  """`steps` trust-region steps from the evaluated `cur` (module docstring); with
  `validation` frames a step is accepted only if their objective does not rise either (and
  no more of them fail). Returns the run's record: the last accepted Step, the objective,
  failure and validation histories (steps + 1 entries, [0] = cur's; validation [] without
  it), the rejected steps (with the reason: "train" or "validation") and the seconds per
  step."""
  history, n_failed, seconds = [cur.value], [cur.n_failed], []
  val = None if validation is None else validate(tuner, cur.theta, model, validation)
  val_history = [] if val is None else [val[0]]
  rejected, scale = [], 1.0
  for k in range(steps):
    t0 = time.perf_counter()
    theta_c, state_c = tuner.propose(cur.theta, cur.opt_state, cur.grad, cur.value,
                                     jnp.asarray(scale, cur.theta.dtype), model, train)
    cand = evaluate_at(tuner, theta_c, state_c, model, train)
    ok, reason, cand_val = _acceptable(cand, cur), "train", None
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
                       "scale": scale, "reason": reason,
                       "validation_objective": None if cand_val is None else cand_val[0]})
      scale *= 0.5
      why = "" if cand_val is None else f", validation J {cand_val[0]:.4g}"
      note = f" (rejected: J {cand.value:.4g}, {cand.n_failed} failed{why}; trust {scale:g})"
    history.append(cur.value)
    n_failed.append(cur.n_failed)
    if val is not None:
      val_history.append(val[0])
    if bar is not None:
      extra = "" if val is None else f", validation J {val[0]:.4g}"
      bar.update(1, info=f"J {cur.value:.4g}{extra}{note}")
  return {"last": cur, "history": history, "n_failed": n_failed,
          "validation_history": val_history, "rejected": rejected, "seconds": seconds}
