"""The `sweep` experiment: a grid over the cost weights R and the number of components K.

Grid: every combination of `sweep.n_components` (K), `sweep.r_scales` (r), `sweep.ratios`
(R^v : R^u) and `sweep.shapes` (the relative diagonal along x1, x2, x3), with
`R = blockdiag(r diag(shape), ratio r diag(shape))` (Eq. (18)). Each of the G grid points is
evaluated on `sweep.n_rollouts` = B closed-loop rollouts with randomized new start/target
frames and sampled partners; the same B frames, partners and noise keys serve every grid point
(common random numbers: differences between grid points are not blurred by different draws).

One compiled program does it all: the TP-GMMs for every K are fitted at once by EM with a
static maximum K and a traced active count (`init_kmeans(..., n_active=k)`, vmapped), then the
G x B (grid point, rollout) pairs, flattened into one batch axis, run
`task_frames -> product (Eqs. 6-8) -> gmr_trajectory (Eqs. 10-15) -> impedance_gains
(Eqs. 18-22) -> sims.rollout`, sharded over the devices (`experiments.sharding`) and chunked on
each device (`sweep.chunk_size` elements vmapped at once) to bound memory.

Statistics (on the host): per grid point and metric, the mean over the valid rollouts
(stable, started where asked) and its percentile-bootstrap confidence interval at
`sweep.confidence` (`experiments.stats`: never negative for a non-negative metric).
Rollouts that went unstable are counted (`n_not_finite`) and left out of every mean; Riccati
solves that did not converge are counted per grid point (`n_riccati_failed`, rollouts with
any failed step). A grid point is ranked (`ranked`, eligible as `best`) only when at least
`sweep.min_finite_fraction` of its rollouts are valid. `sweep.csv` holds one row per grid
point; BIC per K goes to metrics.json.
"""

import collections
import csv
import functools
import itertools
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import tpgmm_jax as tg
from experiments import data as data_lib
from experiments import objective, pipeline, sharding, stats
from experiments.config import Config
from experiments.pipeline import METRICS, Evaluator

# Python-side trace counters: incremented while jax traces (never while compiled code runs),
# so tests can check that a sweep traces, hence compiles, its program exactly once.
TRACES = collections.Counter()


class Grid(NamedTuple):
  """The G grid points (numpy).

  Attributes:
    n_components: (G,) K of each point. k_index: (G,) its index into `k_values`.
    k_values: (nK,) the distinct K, as listed in the config.
    r: (G,) scale. ratio: (G,) R^v : R^u. shape: (G, 3) relative diagonal.
    cost: (G, 6, 6) the matrices R.
  """

  n_components: np.ndarray
  k_index: np.ndarray
  k_values: np.ndarray
  r: np.ndarray
  ratio: np.ndarray
  shape: np.ndarray
  cost: np.ndarray


def make_grid(config: Config) -> Grid:
  """The grid of `config.sweep`, K outermost, then r, ratio, shape."""
  sw = config.sweep
  k_values = list(dict.fromkeys(sw.n_components))
  points = list(itertools.product(range(len(k_values)), sw.r_scales, sw.ratios, sw.shapes))
  cost = np.stack([pipeline.cost_matrix(r, q, s) for _, r, q, s in points])
  return Grid(n_components=np.array([k_values[p[0]] for p in points]),
              k_index=np.array([p[0] for p in points]), k_values=np.array(k_values),
              r=np.array([p[1] for p in points], np.float64),
              ratio=np.array([p[2] for p in points], np.float64),
              shape=np.array([p[3] for p in points], np.float64), cost=cost)


def fit_all(key, X, k_values, *, k_max: int, reg, tol, max_iter: int,
            init: str = "time_slices"):
  """TP-GMMs for every K in one program: static K_max, traced active count (vmapped).

  Args:
    key: PRNG key of the k-means init (the same for every K). X: (N, T, P, D).
    init: `model.init`, see `pipeline.init_model`.
    k_values: (nK,) int active counts, each in [1, k_max].

  Returns:
    models: TPGMM with a leading nK axis (K_max components each, the inactive ones weight 0);
    info: FitInfo with a leading nK axis; bic: (nK,).
  """
  def one(k):
    model0 = pipeline.init_model(key, X, k_max, reg=reg, method=init, n_active=k)
    model, info = tg.fit(X, model0, reg=reg, tol=tol, max_iter=max_iter)
    return model, info, tg.bic(model, X)
  return jax.vmap(one)(k_values)


def make_program(ev: Evaluator, *, n_devices: int, chunk_size: int | None, k_max: int,
                 max_iter: int, fast_compile: bool = False, init: str = "time_slices"):
  """The sweep as one jitted function.

  `program(key, X, reg, tol, k_values, k_index, cost, origins, rotations, humans, keys)`:
  X (N, T, P, D); k_values (nK,); k_index (G,); cost (G, 6, 6); origins (B, 2, 3),
  rotations (B, 2, 3, 3); humans and keys with a leading B. Returns (metrics dict of
  (G, B) arrays, FitInfo (nK leading), bic (nK,)).
  """
  mesh = sharding.batch_mesh(n_devices)

  def element(g, i, models, k_index, cost, origins, rotations, humans, keys):
    TRACES["element"] += 1
    model = jax.tree.map(lambda a: a[k_index[g]], models)
    human = jax.tree.map(lambda a: a[i], humans)
    return ev.metrics(model, origins[i], rotations[i], cost[g], human, keys[i])

  batched = sharding.shard_vmap(element, mesh, (0, 0) + (None,) * 7, chunk_size=chunk_size)

  @functools.partial(jax.jit, compiler_options=pipeline.compiler_options(fast_compile))
  def program(key, X, reg, tol, k_values, k_index, cost, origins, rotations, humans, keys):
    TRACES["program"] += 1
    models, info, bic = fit_all(key, X, k_values, k_max=k_max, reg=reg, tol=tol, init=init,
                                max_iter=max_iter)
    n_grid, n_roll = cost.shape[0], origins.shape[0]
    g = jnp.repeat(jnp.arange(n_grid), n_roll)
    i = jnp.tile(jnp.arange(n_roll), n_grid)
    out = batched(g, i, models, k_index, cost, origins, rotations, humans, keys)
    return jax.tree.map(lambda a: a.reshape(n_grid, n_roll), out), info, bic

  return program


_PROGRAMS: dict = {}


def program_for(config: Config, ev: Evaluator, n_devices: int):
  """`make_program` of a config and its Evaluator, memoized per (config, control times,
  devices), which determine the Evaluator: repeated runs of one config in a process reuse
  the compiled program (tests share it)."""
  key = (config, ev.times, n_devices)
  if key not in _PROGRAMS:
    sw, md = config.sweep, config.model
    _PROGRAMS[key] = make_program(
        ev, n_devices=n_devices, k_max=int(max(sw.n_components)), max_iter=md.max_iter,
        fast_compile=config.experiment.fast_compile, init=md.init,
        chunk_size=sw.chunk_size or None)
  return _PROGRAMS[key]


_COMPILED: dict = {}


def compile_once(program, args):
  """`program.lower(*args).compile()`, memoized per program and argument shapes/dtypes (so
  the compile time is measured apart from the run and paid once per process)."""
  sig = str(jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), args))
  key = (program, sig)  # the program itself (not its id): kept alive, never confused
  if key not in _COMPILED:
    _COMPILED[key] = program.lower(*args).compile()
  return _COMPILED[key]


def valid(metrics: dict) -> np.ndarray:
  """(..., B) bool: the rollouts that count (stable, and started where asked)."""
  ok = np.asarray(metrics["finite"], bool)
  return ok & np.asarray(metrics.get("ik_ok", np.ones_like(ok)), bool)


def table(grid: Grid, metrics: dict, bic: np.ndarray, confidence: float,
          min_fraction: float = 0.0) -> list[dict]:
  """One row per grid point: the grid values, counts, whether it is ranked (at least
  `min_fraction` of its rollouts valid), BIC of its K, mean and CI per metric."""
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
               ranked=bool(ok.sum() >= min_fraction * ok.size and ok.sum() > 0),
               bic=float(bic[grid.k_index[gi]]))
    for name in METRICS:  # J over every rollout (a failed one scores the penalty)
      use = np.ones_like(ok) if name == "objective" else ok
      mean, lo, hi, _ = stats.bootstrap_interval(metrics[name][gi], use, confidence)
      row.update({f"{name}_mean": mean, f"{name}_ci_lo": lo, f"{name}_ci_hi": hi})
    rows.append(row)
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


def prepare(ctx: pipeline.Context, demos: data_lib.Demos):
  """Host-side inputs: grid, control times, B randomized frames, partners and noise keys."""
  config, dtype = ctx.config, ctx.dtype
  ro, sw = config.rollout, config.sweep
  grid = make_grid(config)
  pipeline.check_components(int(grid.k_values.max()), demos, "sweep.n_components")
  times = pipeline.control_times(demos, ro.control_dt)
  origins, rotations = pipeline.new_frames(ctx.keys["frames"], *demos.frame_poses(),
                                           sw.n_rollouts, ro.frame_jitter, ro.angle_jitter,
                                           sm=ctx.env.sm)
  origins, rotations = origins[1:], rotations[1:]  # randomized frames only
  pipeline.check_reach(ctx.env, origins, rotations)
  humans, keys = pipeline.sample_partners(config, ctx.keys["rollouts"], sw.n_rollouts,
                                          float(times[-1]), dtype)
  return grid, times, jnp.asarray(origins, dtype), jnp.asarray(rotations, dtype), humans, keys


def arguments(ctx: pipeline.Context, demos: data_lib.Demos, grid: Grid, origins, rotations,
              humans, keys) -> tuple:
  """The program's arguments (see `make_program`)."""
  md, dtype = ctx.config.model, ctx.dtype
  X = pipeline.frames_data(ctx.config, demos)
  return (ctx.keys["init"], X, jnp.asarray(md.reg, dtype), jnp.asarray(md.tol, dtype),
          jnp.asarray(grid.k_values), jnp.asarray(grid.k_index), jnp.asarray(grid.cost, dtype),
          origins, rotations, humans, keys)


def run(ctx: pipeline.Context, out_dir, recorder, progress) -> dict:
  """Runs the sweep; writes `sweep.csv` in `out_dir`; returns the metrics (module docstring)."""
  config = ctx.config
  sw = config.sweep
  n_devices = pipeline.check_devices(sw.n_devices, "sweep.n_devices")
  with progress.stage("demonstrations"):
    demos = pipeline.demonstrations(ctx)
  grid, times, origins, rotations, humans, keys = prepare(ctx, demos)
  ev = Evaluator.from_config(config, times, ctx.env)
  program = program_for(config, ev, n_devices)
  args = arguments(ctx, demos, grid, origins, rotations, humans, keys)
  n_total = len(grid.r) * sw.n_rollouts
  with progress.stage(f"compile ({n_total} rollouts)"):
    t0 = time.perf_counter()
    compiled = compile_once(program, args)
    compile_s = time.perf_counter() - t0
  with progress.stage(f"sweep on {n_devices} device(s)"):
    t0 = time.perf_counter()
    out, info, bic = jax.block_until_ready(compiled(*args))
    run_s = time.perf_counter() - t0
  out = {k: np.asarray(v) for k, v in out.items()}
  bic = np.asarray(bic, np.float64)
  rows = table(grid, out, bic, sw.confidence, sw.min_finite_fraction)
  write_csv(rows, Path(out_dir) / "sweep.csv")
  ranked = [r for r in rows if r["ranked"]]
  top = best(rows)
  metrics = {
      "n_grid_points": len(rows), "n_rollouts_per_point": sw.n_rollouts,
      "n_rollouts_total": n_total, "n_devices": n_devices,
      "rollouts_not_finite": int(np.sum(~out["finite"])),
      "riccati_failed_rollouts": int(np.sum(~out["riccati_ok"])),
      "compile_s": compile_s, "sweep_s": run_s, "rollouts_per_s": n_total / run_s,
      "objective": {"definition": objective.describe(ev.scoring), **ev.scoring._asdict()},
      "confidence": sw.confidence, "ci_method": stats.METHOD,
      "min_finite_fraction": sw.min_finite_fraction,
      "n_ranked": len(ranked), "n_not_ranked": len(rows) - len(ranked),
      "bic": {str(int(k)): float(v) for k, v in zip(grid.k_values, bic)},
      "em": {str(int(k)): {"n_iter": int(info.n_iter[j]), "converged": bool(info.converged[j])}
             for j, k in enumerate(grid.k_values)},
      "best_grid_index": -1 if top is None else top["grid_index"],
      "best": {} if top is None else {k: top[k] for k in (
          "n_components", "r", "ratio", "shape_x1", "shape_x2", "shape_x3", "n_valid",
          "n_rollouts", "objective_mean", "objective_ci_lo", "objective_ci_hi")},
      "grid": rows,
  }
  if recorder.active:
    with progress.stage("logging"):
      _log(config, recorder, demos, times, grid, out, rows, top)
  return metrics


def _log(config, recorder, demos, times, grid, out, rows, top) -> None:
  """Demonstrations, per-metric histograms of the best grid point and the table as text."""
  origins, rotations = demos.frame_poses()
  recorder.demos(demos.data, origins, rotations)
  if top is not None:
    gi = top["grid_index"]
    ok = valid(out)[gi]
    recorder.rollouts(f"sweep/best_g{gi}", np.asarray(times), np.zeros((0, len(times), 3)),
                      {k: out[k][gi][ok] for k in METRICS}, {}, 0)
  cols = ["grid_index", "n_components", "r", "ratio", "shape_x1", "shape_x2", "shape_x3",
          "n_valid", "ranked", "objective_mean", "objective_ci_lo", "objective_ci_hi"]
  lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
  lines += ["| " + " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k])
                              for k in cols) + " |" for r in rows]
  recorder.text("sweep/table", "\n".join(lines))
