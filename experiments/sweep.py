"""The `sweep` experiment: what R and K do to precision, effort and compliance.

Grid: every combination of `sweep.n_components` (K), `sweep.r_scales` (r), `sweep.ratios`
(R^v : R^u) and `sweep.shapes` (the relative diagonal along x1, x2, x3), with
`R = blockdiag(r diag(shape), ratio r diag(shape))` (Eq. (18), `tg.r_blockdiag`). Each of
the G points is evaluated on `sweep.n_rollouts` = B closed-loop rollouts for randomized new
start/target frames, with the partners of the `paper` run (they follow the learned
reference, `evaluation.following_partners`), and on `perturbation.n_frames` of them pushed
as in Fig. 7 along each `perturbation.axes`. The same frames, partners and noise serve
every point (common random numbers).

Per point (`sweep.csv`, one row each; means over the valid rollouts with percentile-bootstrap
intervals, `experiments.stats`): J (`experiments.objective`), tracking precision, the
robot's effort (RMS command u), the person's effort (RMS active force), the felt mass along
each axis while carrying, the deviation under the push (mm per 10 N, signed along it),
placement, the reference's own miss (no R changes it; beside J, not in it), saturation and
peak force. A point is ranked (eligible as `best`, and for the Pareto front) only when it
stays within the physical bounds `sweep.max_*` (unstable count, placement, saturation,
peak force) with at least `sweep.min_finite_fraction` of its rollouts valid; otherwise its
row's `fails` says which bound and by how much. `pareto` marks the ranked points that no
other ranked point beats on precision, the robot's and the person's effort at once (the
trade-off of Section V).

Programs: the TP-GMMs for every K by EM at once (static K_max, traced active count,
vmapped), the references for every K and frame set, and the rollouts: one program for the
G x B (point, rollout) pairs and the pushed pairs, sharded over the devices
(`experiments.sharding`) and chunked per device (`sweep.chunk_size`; a call that would not
fit the device's memory is refused before it runs, `check_memory`). `setup` builds them and
their inputs; while the teacher simulates, `experiments.ahead` runs it on the planned
demonstrations and compiles the rollouts' program (`experiment.compile_ahead`).
"""

import collections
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
from experiments import ahead as ahead_lib
from experiments import compiling, evaluation, memo, objective, pipeline, sharding, stats
from experiments.config import Config, ConfigError
from experiments.pipeline import Evaluator
from experiments.sweep_table import (  # noqa: F401  (the table's names, as the sweep's)
    AXES, METRICS, PARETO, SUMMARY, best, failures, markdown, per_rollout_columns, table,
    valid, write_csv)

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
  cost = np.stack([tg.r_blockdiag(r, q, s) for _, r, q, s in points])
  return Grid(n_components=np.array([k_values[p[0]] for p in points]),
              k_index=np.array([p[0] for p in points]), k_values=np.array(k_values),
              r=np.array([p[1] for p in points], np.float64),
              ratio=np.array([p[2] for p in points], np.float64),
              shape=np.array([p[3] for p in points], np.float64), cost=cost)


def fit_all(key, X, k_values, reg, tol, *, k_max: int, max_iter: int,
            init: str = "time_slices"):
  """TP-GMMs for every K in one program: static K_max, traced active count (vmapped).

  Args:
    key: PRNG key of the k-means init (the same for every K). X: (N, T, P, D).
    k_values: (nK,) int active counts, each in [1, k_max]. init: `model.init`.

  Returns:
    models: TPGMM with a leading nK axis (K_max components each, the inactive ones weight 0);
    info: FitInfo with a leading nK axis; bic: (nK,).
  """
  def one(k):
    model0 = pipeline.init_model(key, X, k_max, reg=reg, method=init, n_active=k)
    model, info = tg.fit(X, model0, reg=reg, tol=tol, max_iter=max_iter)
    return model, info, tg.bic(model, X)
  return jax.vmap(one)(k_values)


class Push(NamedTuple):
  """The pushed lanes of a sweep (Fig. 7's pulse, `[perturbation]`): `axes` (A,) 1-based,
  `n` frame sets pushed per axis and point, the pulse over [start, end] s of `magnitude` N,
  and the control steps [first, last) over which the deviation is read."""

  axes: tuple
  n: int
  start: float
  end: float
  magnitude: float
  first: int
  last: int


def push_of(config: Config, times: np.ndarray, n_rollouts: int) -> Push:
  """The config's push: at `perturbation.time` of the duration, the deviation read from
  the pulse's start to 1 s after its end (the robot's response has settled by then)."""
  pt = config.perturbation
  centre, half = pt.time * float(times[-1]), 0.5 * pt.width
  n = min(pt.n_frames, n_rollouts) if pt.enabled else 0
  first = int(np.searchsorted(times, centre - half))
  last = max(int(np.searchsorted(times, centre + half + 1.0)), first + 1)
  return Push(tuple(pt.axes) if n else (), n, centre - half, centre + half, pt.magnitude,
              first, last)


class Inputs(NamedTuple):
  """The sweep program's argument: the points of one call and what every point shares.

  Attributes:
    models: the TP-GMMs, nK leading (one per distinct K). k_index: (G,) each point's index
    into them. cost: (G, 6, 6) each point's R. origins, rotations: (B, 2, 3), (B, 2, 3, 3)
    the frame sets. humans: partners, (nK, B) leading (each K's follow its own reference).
    keys: (B, 2) the rollouts' noise keys.
  """

  models: tg.TPGMM
  k_index: jax.Array
  cost: jax.Array
  origins: jax.Array
  rotations: jax.Array
  humans: object
  keys: jax.Array


def make_program(ev: Evaluator, push: Push, *, n_devices: int, chunk_size: int | None,
                 fast_compile: bool = False):
  """The rollouts of a sweep as one jitted function over one batch of lanes.

  `program(inputs: Inputs)`. The lanes are the G x B (point, rollout) pairs, then per point
  and pushed axis the first `push.n` rollouts again with the pulse (same frames, partner and
  key). Returns (figures dict of (G, B) arrays (felt_mass (G, B, 3)), deviations (G, A, n) m:
  the largest of pushed minus unpushed position along the push over the read window; NaN
  where either went unstable).
  """
  mesh = sharding.batch_mesh(n_devices)

  def element(g, i, axis, inp: Inputs):
    TRACES["element"] += 1
    pick = lambda tree: jax.tree.map(lambda a: a[inp.k_index[g]], tree)  # noqa: E731
    human = jax.tree.map(lambda a: a[i], pick(inp.humans))
    human = evaluation.pushed(human, jnp.maximum(axis, 1), push.start, push.end,
                              jnp.where(axis > 0, push.magnitude, 0.0))
    return evaluation.rollout_figures(ev, pick(inp.models), inp.origins[i], inp.rotations[i],
                                      inp.cost[g], human, inp.keys[i],
                                      window=(push.first, push.last))

  batched = sharding.shard_vmap(element, mesh, (0, 0, 0, None), chunk_size=chunk_size)

  @functools.partial(jax.jit, compiler_options=compiling.compiler_options(fast_compile))
  def program(inputs: Inputs):
    TRACES["program"] += 1
    cost = inputs.cost
    n_grid, n_roll, n_axes = cost.shape[0], inputs.origins.shape[0], len(push.axes)
    lanes = [(i, 0) for i in range(n_roll)]
    lanes += [(j, a) for a in push.axes for j in range(push.n)]
    lanes = np.array(lanes, int)
    n_lanes = len(lanes)
    g = jnp.repeat(jnp.arange(n_grid), n_lanes)
    i = jnp.tile(jnp.asarray(lanes[:, 0]), n_grid)
    axis = jnp.tile(jnp.asarray(lanes[:, 1]), n_grid)
    out = batched(g, i, axis, inputs)
    out = jax.tree.map(lambda a: a.reshape((n_grid, n_lanes) + a.shape[1:]), out)
    window = out.pop("window")  # (G, lanes, W, 3)
    main = jax.tree.map(lambda a: a[:, :n_roll], out)
    if not n_axes:
      return main, jnp.zeros((n_grid, 0, 0), cost.dtype)
    free = window[:, None, :push.n]  # (G, 1, n, W, 3)
    pushed = window[:, n_roll:].reshape(n_grid, n_axes, push.n, *window.shape[2:])
    axes = jnp.asarray(push.axes) - 1
    along = jnp.take_along_axis(pushed - free, axes[None, :, None, None, None], axis=-1)
    ok = main["finite"][:, None, :push.n] & out["finite"][:, n_roll:].reshape(
        n_grid, n_axes, push.n)
    return main, jnp.where(ok, jnp.max(along[..., 0], axis=-1), jnp.nan)

  return program


_PROGRAMS = memo.Memo(4)
_COMPILED = memo.Memo(4)


def programs_for(config: Config, ev: Evaluator, push: Push, n_devices: int):
  """(fit, references, rollouts) jitted programs of a config and its Evaluator, memoized
  per (config, control times, devices) in a bounded memo (`experiments.memo`)."""
  def make():
    sw, md = config.sweep, config.model
    options = compiling.compiler_options(config.experiment.fast_compile)
    fit = jax.jit(functools.partial(fit_all, k_max=int(max(sw.n_components)),
                                    max_iter=md.max_iter, init=md.init),
                  compiler_options=options)
    refs = jax.jit(jax.vmap(jax.vmap(ev.reference_state,
                                     in_axes=(None, 0, 0)), in_axes=(0, None, None)),
                   compiler_options=options)
    return fit, refs, make_program(ev, push, n_devices=n_devices,
                                   fast_compile=config.experiment.fast_compile,
                                   chunk_size=config.sweep.chunk_size or None)
  return _PROGRAMS.get((config, ev.times, n_devices), make)


def clear_programs() -> None:
  """Drops the memoized programs and their compiled executables."""
  _PROGRAMS.clear()
  _COMPILED.clear()


def compile_once(program, inputs: Inputs):
  """`program.lower(inputs).compile()`, memoized per program and argument shapes/dtypes (the
  compile time is measured apart from the run, and paid once per process)."""
  sig = str(jax.tree.map(lambda a: jax.ShapeDtypeStruct(np.shape(a), a.dtype), inputs))
  return _COMPILED.get((program, sig), lambda: program.lower(inputs).compile())


def points_per_call(n_points: int, lanes_per_point: int, chunk_size: int,
                    n_devices: int) -> int:
  """Grid points per call of the compiled program: as many as fill `chunk_size` lanes per
  device (0: all of them), at least 1, spread evenly over the calls."""
  if not chunk_size:
    return n_points
  target = max(1, (chunk_size * n_devices) // lanes_per_point)
  n_calls = -(-n_points // target)
  return -(-n_points // n_calls)


def prepare(ctx: pipeline.Context, demos: data_lib.Demos):
  """Host-side inputs: grid, control times, B randomized frames and noise keys."""
  config = ctx.config
  ro, sw = config.rollout, config.sweep
  grid = make_grid(config)
  pipeline.check_components(int(grid.k_values.max()), demos, "sweep.n_components")
  times = pipeline.control_times(demos, ro.control_dt)
  origins, rotations = pipeline.new_frames(ctx.keys["frames"], *demos.frame_poses(),
                                           sw.n_rollouts, ro.frame_jitter, ro.angle_jitter,
                                           env=ctx.env)
  origins, rotations = origins[1:], rotations[1:]  # randomized frames only
  pipeline.check_reach(ctx.env, origins, rotations)
  keys = jax.random.split(jax.random.fold_in(ctx.keys["rollouts"], 1), sw.n_rollouts)
  return grid, times, origins, rotations, keys


def partners(ctx: pipeline.Context, refs, origins, duration: float):
  """(nK, B leading) partners: those of each K follow its references (nK, B, T, n)."""
  per_k = [evaluation.following_partners(ctx.config, ctx.keys["rollouts"], r, origins,
                                         duration, ctx.env.sm.reach, ctx.dtype)
           for r in np.asarray(refs)]
  return jax.tree.map(lambda *xs: jnp.stack(xs), *per_k)


class Setup(NamedTuple):
  """What a sweep's rollouts need, built by `setup`: the grid, the control times, the
  Evaluator, the push, the compiled-once program and its inputs padded to `n_calls` calls
  of `size` points (the last padded with copies of the last point), the EM results and the
  set-up's wall time (EM, references, partners)."""

  demos: object
  grid: Grid
  times: np.ndarray
  ev: Evaluator
  push: Push
  program: object
  inputs: Inputs
  size: int
  n_calls: int
  info: object
  bic: object
  setup_s: float

  def chunk(self, lo: int) -> Inputs:
    """The inputs of the call starting at padded point `lo` (`size` points)."""
    return self.inputs._replace(k_index=self.inputs.k_index[lo:lo + self.size],
                                cost=self.inputs.cost[lo:lo + self.size])


def setup(ctx: pipeline.Context, demos, progress, n_devices: int) -> Setup:
  """EM for every K, references and partners, the program (module docstring)."""
  config, dtype = ctx.config, ctx.dtype
  sw, md = config.sweep, config.model
  with progress.stage(f"new frames ({sw.n_rollouts})"):
    grid, times, origins, rotations, keys = prepare(ctx, demos)
    ev = Evaluator.from_config(config, times, ctx.env)
  duration = float(times[-1])
  push = push_of(config, times, sw.n_rollouts)
  fit, refs_of, program = programs_for(config, ev, push, n_devices)
  f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
  t_setup = time.perf_counter()
  with progress.stage(f"learning (EM for K = {', '.join(map(str, grid.k_values))})"):
    models, info, bic = jax.block_until_ready(fit(
        ctx.keys["init"], pipeline.frames_data(config, demos), jnp.asarray(grid.k_values),
        f(md.reg), f(md.tol)))
  with progress.stage(f"references and partners ({len(grid.k_values)} x {sw.n_rollouts})"):
    refs = jax.block_until_ready(refs_of(models, f(origins), f(rotations)))
    humans = partners(ctx, refs, origins, duration)
  setup_s = time.perf_counter() - t_setup
  # The points go through one compiled program in calls of equal size: a progress line
  # with an ETA per call, and Ctrl-C stops between calls.
  size = points_per_call(len(grid.r), lanes_per_point(sw.n_rollouts, push), sw.chunk_size,
                         n_devices)
  n_calls = -(-len(grid.r) // size)
  index = np.minimum(np.arange(n_calls * size), len(grid.r) - 1)
  inputs = Inputs(models=models, k_index=jnp.asarray(grid.k_index[index]),
                  cost=f(grid.cost[index]), origins=f(origins), rotations=f(rotations),
                  humans=humans, keys=keys)
  return Setup(demos, grid, times, ev, push, program, inputs, size, n_calls, info, bic,
               setup_s)


def lanes_per_point(n_rollouts: int, push: Push) -> int:
  """The program's lanes per grid point: its rollouts, then the pushed ones per axis."""
  return n_rollouts + len(push.axes) * push.n


def _compile(st: Setup):
  """The program compiled for the set-up's calls (`compile_once`)."""
  return compile_once(st.program, st.chunk(0))


def check_memory(compiled, n_lanes: int, chunk_size: int, device=None) -> None:
  """A ConfigError naming `sweep.chunk_size` when one call of the compiled program needs
  more memory than the device has (XLA's own out-of-memory error comes only after the
  compile, mid-run); no check where the device reports no limit (the CPU)."""
  stats = (device or jax.devices()[0]).memory_stats() or {}
  limit = stats.get("bytes_limit")
  mem = compiled.memory_analysis()
  if not limit or mem is None:
    return
  need = max(int(getattr(mem, "peak_memory_in_bytes", 0) or 0),
             mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)
  if need > limit:
    per_lane = need / n_lanes
    fits = int(0.9 * limit / per_lane)
    raise ConfigError(f"sweep.chunk_size = {chunk_size}: one call of {n_lanes} rollouts needs "
                      f"{need / 2**30:.1f} GiB (about {per_lane / 2**20:.1f} MiB a rollout), "
                      f"the device has {limit / 2**30:.1f} GiB: use sweep.chunk_size <= "
                      f"{fits} (per device)")


def run(ctx: pipeline.Context, out_dir, recorder, progress) -> dict:
  """Runs the sweep; writes `sweep.csv` in `out_dir`; returns the metrics (module docstring)."""
  sw = ctx.config.sweep
  n_devices = pipeline.check_devices(sw.n_devices, "sweep.n_devices")
  t_start = time.perf_counter()
  # The program compiles on the teacher's planned demonstrations while the teacher
  # simulates (`experiments.ahead`).
  ahead = ahead_lib.start(ctx, lambda planned, quiet: _compile(setup(ctx, planned, quiet,
                                                                     n_devices)))
  with progress.stage("demonstrations"):
    demos = pipeline.demonstrations(ctx)
  ahead.wait(progress)
  st = setup(ctx, demos, progress, n_devices)
  demos, grid, times, ev, push, size, n_calls = (st.demos, st.grid, st.times, st.ev, st.push,
                                                 st.size, st.n_calls)
  info, bic, setup_s = st.info, st.bic, st.setup_s
  n_total = len(grid.r) * sw.n_rollouts
  n_pushed = len(grid.r) * len(push.axes) * push.n
  with progress.stage(f"compile ({n_total} rollouts, {n_pushed} pushed; {size} points a call)"):
    t0 = time.perf_counter()
    compiled = _compile(st)
    compile_s = time.perf_counter() - t0
  check_memory(compiled, size * lanes_per_point(sw.n_rollouts, push) // n_devices,
               sw.chunk_size)
  t0 = time.perf_counter()
  ready_s = t0 - t_start
  parts = []
  for lo, _ in progress.chunks(f"sweep on {n_devices} device(s) (grid points)",
                                n_calls * size, size):
    parts.append(jax.device_get(compiled(st.chunk(lo))))
  run_s = time.perf_counter() - t0
  out = jax.tree.map(lambda *xs: np.concatenate(xs)[:len(grid.r)], *[p[0] for p in parts])
  dev = np.concatenate([p[1] for p in parts])[:len(grid.r)]
  with progress.stage("statistics (intervals per point)"):
    cols = per_rollout_columns(out, ev.scoring.duration)
    bic = np.asarray(bic, np.float64)
    rows = table(grid, cols, bic, sw.confidence, sw, np.asarray(dev), push)
  write_csv(rows, Path(out_dir) / "sweep.csv")
  ranked = [r for r in rows if r["ranked"]]
  top = best(rows)
  metrics = {
      "n_grid_points": len(rows), "n_rollouts_per_point": sw.n_rollouts,
      "n_rollouts_total": n_total, "n_pushed_rollouts": n_pushed, "n_devices": n_devices,
      "rollouts_not_finite": int(np.sum(~cols["finite"])),
      "riccati_failed_rollouts": int(np.sum(~cols["riccati_ok"])),
      "setup_s": setup_s, "compile_s": compile_s, "sweep_s": run_s, "ready_s": ready_s,
      "compile_ahead": ahead.report(),
      "rollouts_per_s": (n_total + n_pushed) / run_s,
      "objective": {"definition": objective.describe(ev.scoring), **ev.scoring._asdict()},
      "confidence": sw.confidence, "ci_method": stats.METHOD,
      "bounds": {k: getattr(sw, k) for k in ("max_unstable", "min_finite_fraction",
                                             "max_placement", "max_saturation",
                                             "max_peak_force")},
      "push": push._asdict(),
      "n_ranked": len(ranked), "n_not_ranked": len(rows) - len(ranked),
      "pareto_front": [r["grid_index"] for r in rows if r["pareto"]],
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
      _log(recorder, demos, times, cols, rows, top)
  return metrics


def _log(recorder, demos, times, cols, rows, top) -> None:
  """Demonstrations, the best point's metric histograms, the trade-off and the table."""
  origins, rotations = demos.frame_poses()
  recorder.demos(demos.data, origins, rotations)
  if top is not None:
    gi = top["grid_index"]
    ok = valid(cols)[gi]
    recorder.rollouts(f"sweep/best_g{gi}", np.asarray(times), np.zeros((0, len(times), 3)),
                      {k: cols[k][gi][ok] for k in METRICS}, {}, 0)
  recorder.tradeoff(evaluation.tradeoff_points(rows))
  recorder.text("sweep/table", markdown(rows))
