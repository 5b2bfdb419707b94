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

Statistics (on the host): per grid point and metric, the mean over the finite rollouts and a
confidence interval `mean +- z s / sqrt(n)` (normal approximation, z the two-sided quantile
of `sweep.confidence`, s the sample standard deviation with ddof = 1, n the finite count).
Rollouts that went unstable are counted (`n_not_finite`) and left out of every mean; Riccati
solves that did not converge are counted per grid point (`n_riccati_failed`, rollouts with
any failed step). `sweep.csv` holds one row per grid point; BIC per K goes to metrics.json.
"""

import collections
import csv
import dataclasses
import functools
import itertools
import statistics
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import sims
import tpgmm_jax as tg
from sims import ik as sims_ik
from tpgmm_jax.task_frames import task_frames
from experiments import data as data_lib
from experiments import objective, reproduce, sharding, simulate
from experiments.config import Config, ConfigError

# Metrics per rollout, in the csv's column order (objective first; then `sims.Metrics`).
METRICS = ("objective", "placement_error", "tracking_error", "robot_effort", "human_effort",
           "peak_force", "saturation", "ik_error")
DEFAULT_CHUNK = 4096  # rollouts vmapped at once per device when `sweep.chunk_size` is absent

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


def cost_matrix(r: float, ratio: float, shape) -> np.ndarray:
  """(6, 6) `R = blockdiag(r diag(shape), ratio r diag(shape))` in float64 (as
  `reproduce.cost_matrix`, on the host)."""
  diag = r * np.asarray(shape, np.float64)
  return np.diag(np.concatenate([diag, ratio * diag]))


def make_grid(config: Config) -> Grid:
  """The grid of `config.sweep`, K outermost, then r, ratio, shape."""
  sw = config.sweep
  k_values = list(dict.fromkeys(sw.n_components))
  points = list(itertools.product(range(len(k_values)), sw.r_scales, sw.ratios, sw.shapes))
  cost = np.stack([cost_matrix(r, q, s) for _, r, q, s in points])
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
    init: `model.init`, see `reproduce.init_model`.
    k_values: (nK,) int active counts, each in [1, k_max].

  Returns:
    models: TPGMM with a leading nK axis (K_max components each, the inactive ones weight 0);
    info: FitInfo with a leading nK axis; bic: (nK,).
  """
  def one(k):
    model0 = reproduce.init_model(key, X, k_max, reg=reg, method=init, n_active=k)
    model, info = tg.fit(X, model0, reg=reg, tol=tol, max_iter=max_iter)
    return model, info, tg.bic(model, X)
  return jax.vmap(one)(k_values)


@dataclasses.dataclass(frozen=True)
class Evaluator:
  """The per-rollout pipeline from a TP-GMM and R to the rollout's metrics (static settings).

  Attributes:
    env: the simulated robot. times: (T,) control times, s (a tuple, static).
    mode, feedforward: `impedance_gains` settings (config.control.horizon / feedforward).
    weights: the objective's weights.
  """

  env: sims.Env
  times: tuple
  mode: str
  feedforward: bool
  weights: objective.Weights
  cov_floor: tuple | None = None
  coupling: str = "passive"
  force_gain_bound: float = 1.0

  @classmethod
  def from_config(cls, config: Config, times, env: sims.Env | None = None) -> "Evaluator":
    """The Evaluator of a config (env: default `simulate.make_env(config)`)."""
    c = config.control
    return cls(env=simulate.make_env(config) if env is None else env,
               times=tuple(float(x) for x in times), mode=c.horizon,
               feedforward=c.feedforward, weights=objective.weights_from_config(config),
               cov_floor=tuple(c.cov_floor), coupling=c.coupling,
               force_gain_bound=float(c.force_gain_bound))

  def gains(self, model, origins, rotations, cost):
    """Frames (P, 3), (P, 3, 3) and R (6, 6) -> ImpedanceGains (T leading)."""
    dtype = model.means.dtype
    a, b = task_frames(origins, rotations)
    mean, cov = tg.gmr_trajectory(tg.product(model, a, b), jnp.asarray(self.times, dtype))
    dt = jnp.asarray(self.env.control_dt, dtype)
    return tg.impedance_gains(mean, cov, cost, dt=dt, mode=self.mode,
                              feedforward=self.feedforward, cov_floor=self.cov_floor,
                              coupling=self.coupling, force_gain_bound=self.force_gain_bound)

  def initial_pose(self, model, origins, rotations):
    """(nv,) joints at the GMR reference's start (the rollout's IK), independent of R."""
    dtype = model.means.dtype
    a, b = task_frames(origins, rotations)
    t0 = jnp.asarray(self.times[:1], dtype)
    mean, _ = tg.gmr_trajectory(tg.product(model, a, b), t0)
    q0, _ = sims_ik.solve_ik(self.env.sm, mean[0, :3], iters=self.env.ik_iters)
    return q0

  def rollout(self, model, origins, rotations, cost, human, key, q0=None):
    """One rollout: (sims.RolloutResult, all Riccati solves converged ()). `q0` (nv,):
    initial joints (default: the rollout's own IK, as `initial_pose`)."""
    g = self.gains(model, origins, rotations, cost)
    task = sims.Task(origins[0], rotations[0], origins[1], rotations[1])
    res = sims.rollout(self.env, g._replace(riccati=None, converged=None), task, human, key,
                       q0)
    return res, jnp.all(jax.lax.stop_gradient(g.converged))

  def metrics(self, model, origins, rotations, cost, human, key, q0=None) -> dict:
    """One rollout's metrics by name (METRICS, finite, riccati_ok), each ()."""
    res, ok = self.rollout(model, origins, rotations, cost, human, key, q0)
    m = res.metrics
    out = {name: getattr(m, name) for name in METRICS if name != "objective"}
    out["objective"] = objective.per_rollout(m, self.weights)
    out["finite"] = m.finite
    out["riccati_ok"] = ok
    return out


def compiler_options(fast_compile: bool):
  """XLA options of `experiment.fast_compile` (cheap optimization: tiny runs, tests)."""
  import experiments
  return dict(experiments.FAST_COMPILE_OPTIONS) if fast_compile else None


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

  @functools.partial(jax.jit, compiler_options=compiler_options(fast_compile))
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


@functools.lru_cache(maxsize=4)
def cached_program(config: Config, times: tuple, n_devices: int):
  """`make_program` for a config (hashable: frozen dataclasses), memoized so that repeated
  runs of one config in a process reuse the compiled program (tests share it)."""
  sw, md = config.sweep, config.model
  ev = Evaluator.from_config(config, times)
  return make_program(ev, n_devices=n_devices, k_max=int(max(sw.n_components)),
                      max_iter=md.max_iter, fast_compile=config.experiment.fast_compile,
                      init=md.init,
                      chunk_size=getattr(sw, "chunk_size", DEFAULT_CHUNK) or None)


_COMPILED: dict = {}


def compile_once(program, args):
  """`program.lower(*args).compile()`, memoized per program and argument shapes/dtypes (so
  the compile time is measured apart from the run and paid once per process)."""
  sig = str(jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), args))
  key = (program, sig)  # the program itself (not its id): kept alive, never confused
  if key not in _COMPILED:
    _COMPILED[key] = program.lower(*args).compile()
  return _COMPILED[key]


def interval(values: np.ndarray, ok: np.ndarray, confidence: float) -> tuple[float, ...]:
  """(mean, lo, hi, n) over `values[ok]`: mean +- z s / sqrt(n) (normal approximation)."""
  v = np.asarray(values, np.float64)[np.asarray(ok) & np.isfinite(values)]
  n = v.size
  if n == 0:
    return float("nan"), float("nan"), float("nan"), 0
  mean = float(v.mean())
  if n == 1:
    return mean, float("nan"), float("nan"), 1
  z = statistics.NormalDist().inv_cdf(0.5 + confidence / 2)
  half = z * float(v.std(ddof=1)) / np.sqrt(n)
  return mean, mean - half, mean + half, n


def table(grid: Grid, metrics: dict, bic: np.ndarray, confidence: float) -> list[dict]:
  """One row per grid point: the grid values, counts, BIC of its K, mean and CI per metric."""
  rows = []
  for gi in range(len(grid.r)):
    ok = np.asarray(metrics["finite"][gi], bool)
    row = {"grid_index": gi, "n_components": int(grid.n_components[gi]),
           "r": float(grid.r[gi]), "ratio": float(grid.ratio[gi])}
    row.update({f"shape_x{a + 1}": float(grid.shape[gi, a]) for a in range(3)})
    row.update(n_rollouts=int(ok.size), n_not_finite=int(np.sum(~ok)),
               n_riccati_failed=int(np.sum(~np.asarray(metrics["riccati_ok"][gi], bool))),
               bic=float(bic[grid.k_index[gi]]))
    for name in METRICS:
      mean, lo, hi, _ = interval(metrics[name][gi], ok, confidence)
      row.update({f"{name}_mean": mean, f"{name}_ci_lo": lo, f"{name}_ci_hi": hi})
    rows.append(row)
  return rows


def write_csv(rows: list[dict], path: Path) -> None:
  """Writes the rows (same keys each) as a csv with a header."""
  with open(path, "w", newline="") as f:
    writer = csv.DictWriter(f, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)


def _key(config: Config, name: str):
  return reproduce.keys(config.experiment.seed)[name]


def prepare(config: Config, demos: data_lib.Demos):
  """Host-side inputs: grid, control times, B randomized frames, partners and noise keys."""
  dtype = jnp.dtype(config.experiment.dtype)
  ro, sw = config.rollout, config.sweep
  grid = make_grid(config)
  n, t, _ = demos.data.shape
  if int(grid.k_values.max()) > n * t:
    raise ConfigError(f"sweep.n_components: expected K <= N T = {n * t} datapoints, "
                      f"got {int(grid.k_values.max())}")
  times = reproduce.control_times(demos, ro.control_dt)
  d_origins, d_rotations = demos.frame_poses()
  origins, rotations = reproduce.new_frames(_key(config, "frames"), d_origins, d_rotations,
                                            sw.n_rollouts, ro.frame_jitter, ro.angle_jitter,
                                            sm=simulate.make_env(config).sm)
  origins, rotations = origins[1:], rotations[1:]  # randomized frames only
  k_h, k_noise = jax.random.split(_key(config, "rollouts"))
  humans = sims.sample_humans(k_h, sw.n_rollouts, float(times[-1]),
                              optimal=1.0 if ro.human == "optimal" else 0.0, dtype=dtype)
  keys = jax.random.split(k_noise, sw.n_rollouts)
  return grid, times, jnp.asarray(origins, dtype), jnp.asarray(rotations, dtype), humans, keys


def run(config: Config, out_dir, recorder, progress) -> dict:
  """Runs the sweep; writes `sweep.csv` in `out_dir`; returns the metrics (module docstring)."""
  dtype = jnp.dtype(config.experiment.dtype)
  sw, md = config.sweep, config.model
  try:
    n_devices = len(sharding.devices(sw.n_devices))
  except ValueError as e:
    raise ConfigError(f"sweep.n_devices: {e}") from None
  with progress.stage("demonstrations"):
    demos = data_lib.load_demos(config, _key(config, "demos"))
  if demos.spatial_dim != 3:
    raise ConfigError(f"demos.path: sweeps need D = 10 ([t; x; xd; f] in 3-D), got D = "
                      f"{demos.data.shape[-1]}")
  grid, times, origins, rotations, humans, keys = prepare(config, demos)
  env = simulate.make_env(config)
  try:
    sims.check_task(env.sm, simulate.tasks(np.asarray(origins), np.asarray(rotations), dtype))
  except ValueError as e:
    raise ConfigError(f"rollout.frame_jitter: new frames out of the robot's reach ({e})") from None
  program = cached_program(config, tuple(float(x) for x in times), n_devices)
  X = tg.to_frames(*(jnp.asarray(a, dtype) for a in (demos.data, demos.A, demos.b)))
  args = (_key(config, "init"), X, jnp.asarray(md.reg, dtype), jnp.asarray(md.tol, dtype),
          jnp.asarray(grid.k_values), jnp.asarray(grid.k_index), jnp.asarray(grid.cost, dtype),
          origins, rotations, humans, keys)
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
  rows = table(grid, out, bic, sw.confidence)
  write_csv(rows, Path(out_dir) / "sweep.csv")
  valid = [r for r in rows if np.isfinite(r["objective_mean"])]
  best = min(valid, key=lambda r: r["objective_mean"]) if valid else None
  metrics = {
      "n_grid_points": len(rows), "n_rollouts_per_point": sw.n_rollouts,
      "n_rollouts_total": n_total, "n_devices": n_devices,
      "rollouts_not_finite": int(np.sum(~out["finite"])),
      "riccati_failed_rollouts": int(np.sum(~out["riccati_ok"])),
      "compile_s": compile_s, "sweep_s": run_s, "rollouts_per_s": n_total / run_s,
      "confidence": sw.confidence, "ci_method": "normal: mean +- z s / sqrt(n), s with ddof 1",
      "bic": {str(int(k)): float(v) for k, v in zip(grid.k_values, bic)},
      "em": {str(int(k)): {"n_iter": int(info.n_iter[j]), "converged": bool(info.converged[j])}
             for j, k in enumerate(grid.k_values)},
      "best_grid_index": -1 if best is None else best["grid_index"],
      "best": {} if best is None else {k: best[k] for k in (
          "n_components", "r", "ratio", "shape_x1", "shape_x2", "shape_x3", "objective_mean",
          "objective_ci_lo", "objective_ci_hi")},
      "grid": rows,
  }
  if recorder.active:
    with progress.stage("logging"):
      _log(config, recorder, demos, times, grid, out, rows, best)
  return metrics


def _log(config, recorder, demos, times, grid, out, rows, best) -> None:
  """Demonstrations, per-metric histograms of the best grid point and the table as text."""
  origins, rotations = demos.frame_poses()
  recorder.demos(demos.data, origins, rotations)
  if best is not None:
    gi = best["grid_index"]
    ok = out["finite"][gi]
    recorder.rollouts(f"sweep/best_g{gi}", np.asarray(times), np.zeros((0, len(times), 3)),
                      {k: out[k][gi][ok] for k in METRICS}, {}, 0)
  cols = ["grid_index", "n_components", "r", "ratio", "shape_x1", "shape_x2", "shape_x3",
          "n_not_finite", "objective_mean", "objective_ci_lo", "objective_ci_hi"]
  lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
  lines += ["| " + " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k])
                              for k in cols) + " |" for r in rows]
  recorder.text("sweep/table", "\n".join(lines))
