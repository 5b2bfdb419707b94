"""What a sweep point or a tuning step is judged by: the figures of one rollout and its push.

As the `paper` run does, the partners follow the learned reference (`following_partners`:
their plan's peak height is the reference's own, give or take 1 % of the reach, with the
demonstrations' timing lag), so that R is judged against the partner the demonstrations
had, not against a random one.

Per rollout (`rollout_figures`): every `sims.Metrics` field, the felt mass along each axis
while the partner holds the object (`objective.felt_mass_carrying`, from the rollout's own
K^F), the Riccati flag and J (`experiments.objective`); with the paper's Fig. 7 pulse on
the partner (`pushed`) the path over a window tells how far the robot yields (`sweep`).
`pareto_front` marks the points no other point beats on every figure at once.
"""

import jax.numpy as jnp
import numpy as np

import sims
from experiments import objective


def following_partners(config, key, references, origins, duration: float, reach: float,
                       dtype) -> sims.HumanParams:
  """B partners following the references (B, T, n) of the frame sets (B, 2, 3) (numpy), as
  in the `paper` run (`sims.human.partners_following`, `rollout.partner_lag`), each with one
  empty pulse slot (so that a pushed copy has the same shapes)."""
  n = len(origins)
  base = sims.make_human(duration, dtype=dtype)
  heights = sims.human.reference_height(np.asarray(references), origins[:, 0], origins[:, 1])
  lag = config.rollout.partner_lag
  lag = {"lag": (lag[0] / duration, lag[1] / duration)} if lag else {}
  humans = sims.human.partners_following(
      key, jnp.full(n, base.path_start), jnp.full(n, base.path_end),
      jnp.asarray(heights, dtype), duration, reach=reach, dtype=dtype,
      optimal=1.0 if config.rollout.human == "optimal" else 0.0, **lag)
  return humans._replace(pulse_start=jnp.zeros((n, 1), dtype),
                         pulse_end=jnp.zeros((n, 1), dtype),
                         pulse_force=jnp.zeros((n, 1, 3), dtype))


def rollout_figures(ev, model, origins, rotations, cost, human, key, q0=None, *,
                    window=None) -> dict:
  """One rollout's figures by name, each () except `felt_mass` (d,) (module docstring).

  Args:
    ev: `pipeline.Evaluator`. cost: (6, 6) R, or (T, 6, 6) R_t.
    window: (first, last) control steps: also return `window`, the end-effector positions
      x[first:last] (W, d), for a push's deviation (`sweep`).
  """
  g = ev.gains(model, origins, rotations, cost)
  res, riccati_ok = ev.rollout_gains(g, origins, rotations, human, key, q0)
  out = res.metrics._asdict()
  out["felt_mass"] = objective.felt_mass_carrying(g.force_gain, ev.times, human)
  out["riccati_ok"] = riccati_ok
  out["objective"] = objective.per_rollout(out, ev.scoring)
  if window is not None:
    out["window"] = res.traj.x[window[0]:window[1]]
  return out


def pushed(human: sims.HumanParams, axis, start: float, end: float,
           magnitude) -> sims.HumanParams:
  """The partner with its one pulse slot set to `magnitude` N along `axis` (1-based; may be
  traced) over [start, end] s (Fig. 7's push at the grip, `sims.human.push_force`)."""
  dtype = human.grasp_time.dtype
  force = jnp.zeros(3, dtype).at[axis - 1].set(magnitude)
  return human._replace(pulse_start=jnp.full((1,), start, dtype),
                        pulse_end=jnp.full((1,), end, dtype), pulse_force=force[None])


def pareto_front(values: np.ndarray, ok: np.ndarray) -> np.ndarray:
  """(G,) bool: the points of `ok` that no other point of `ok` dominates (at most as large
  on every column of `values` (G, M), smaller on one: lower is better everywhere)."""
  values = np.asarray(values, np.float64)
  ok = np.asarray(ok, bool) & np.all(np.isfinite(values), axis=1)
  front = np.zeros(len(values), bool)
  for i in np.flatnonzero(ok):
    others = values[ok]
    dominated = np.any(np.all(others <= values[i], axis=1) & np.any(others < values[i], axis=1))
    front[i] = not dominated
  return front


def tradeoff_points(rows: list[dict]) -> dict:
  """The sweep's trade-off for the recording and the figures, from its csv rows: per point
  `person` (RMS active force, N), `robot` (RMS command u, m/s^2), `tracking` (RMS, mm),
  `ranked` and `pareto` (bool) and a `label` (K, r, ratio)."""
  get = lambda key: np.array([r[key] for r in rows], np.float64)  # noqa: E731
  return {"person": get("human_rms_force_mean"), "robot": get("robot_rms_command_mean"),
          "tracking": 1e3 * get("tracking_error_mean"),
          "ranked": np.array([r["ranked"] for r in rows], bool),
          "pareto": np.array([r["pareto"] for r in rows], bool),
          "label": [f"K={r['n_components']} r={r['r']:g} ratio={r['ratio']:g}" for r in rows]}
