"""Benchmark of the `sweep` and `tune` experiments, end to end through the CLI's runner.

  python benchmarks/bench_experiments.py                 # the shipped configs at full size
  python benchmarks/bench_experiments.py --small         # a CPU-sized version (minutes)
  python benchmarks/bench_experiments.py --set sweep.n_rollouts=1024 --only sweep

Figures (one table, device named):
  sweep: wall time of the whole run including compile; compile time; rollouts per second of
    the compiled sweep (GMR -> Riccati -> MJX rollout per element); beside it, the baseline
    measured in the same process: rollouts per second of the bare vmapped MJX rollout
    (`experiments.simulate`, fixed gains, no GMR/Riccati) at the same batch per grid point.
  tune: seconds per gradient step (after the first, which compiles) and the objective before
    and after on the training frames, and held-out against the paper's R = 0.01 I; beside the
    step time, the forward rollout time of the same batch from the baseline above (the
    gradient's cost over a forward pass).
"""

from tpgmm_jax import runtime  # noqa: E402

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import argparse
import json
import tempfile
from pathlib import Path

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from timing import Stopwatch, Table, device_line, say, timed  # noqa: E402

SMALL = {
    "sweep": ("sweep.n_rollouts=64", "sweep.r_scales=[0.01, 0.1]", "sweep.ratios=[1.0]",
              "sweep.shapes=[[1.0, 1.0, 1.0]]", "sweep.n_components=[3, 5]",
              "demos.n_demos=3", "demos.n_steps=100", "rollout.control_dt=0.04"),
    "tune": ("tune.steps=4", "tune.n_train_frames=8", "tune.n_heldout_frames=16",
             "demos.n_demos=3", "demos.n_steps=100", "rollout.control_dt=0.04"),
}


def run_config(name: str, overrides: tuple[str, ...], out: Path) -> tuple[dict, float]:
  """Runs a config through `experiments.run`; returns (metrics, wall seconds incl. compile)."""
  import experiments
  with Stopwatch() as sw:
    metrics = experiments.run(name, overrides + ("record.enabled=false",), out)
  return metrics, sw.s


def rollout_baseline(name: str, overrides: tuple[str, ...], batch: int, repeats: int = 3):
  """Rollouts/s of the bare vmapped MJX rollout (fixed nominal gains) at `batch`."""
  import sims
  from experiments import config as config_lib, pipeline, simulate

  config, _ = config_lib.load(name, overrides)
  ctx = pipeline.resolve(config)
  demos = pipeline.demonstrations(ctx)
  _, model, _, _ = pipeline.learn(config, demos, ctx.keys["init"])
  origins, rotations = pipeline.new_frames(ctx.keys["frames"], *demos.frame_poses(), batch,
                                           config.rollout.frame_jitter,
                                           config.rollout.angle_jitter, sm=ctx.env.sm)
  times = pipeline.control_times(demos, config.rollout.control_dt)
  ev = pipeline.Evaluator.from_config(config, times, ctx.env)
  _, _, gains = pipeline.controllers(config, ev, model, origins[:1], rotations[:1])
  dtype = ctx.dtype
  g = jax.tree.map(lambda a: jnp.repeat(a, batch, axis=0), gains.controller())
  env = ctx.env
  task = pipeline.tasks(origins[1:], rotations[1:], dtype)
  human, _ = simulate.humans(config, ctx.keys["rollouts"], batch, float(times[-1]), dtype)
  human = jax.tree.map(lambda a: a[:batch], human)
  keys = jax.random.split(ctx.keys["rollouts"], batch)
  fn = lambda *args: sims.rollout_batch(*args)  # noqa: E731  (jit(vmap), checked inputs)
  best = timed(fn, env, g, task, human, keys, repeats=repeats).min_s
  return batch / best, best


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--small", action="store_true", help="CPU-sized overrides (see SMALL)")
  p.add_argument("--only", choices=("sweep", "tune"), help="run one of the two")
  p.add_argument("--set", dest="overrides", action="append", default=[],
                 help="extra config overrides for both runs (section.key=value)")
  args = p.parse_args()
  say(device_line())
  table = Table(["figure", "value", "baseline", "ratio"])
  rows = []

  def add(new_rows):  # each figure printed as soon as it is measured
    for r in new_rows:
      rows.append(r)
      table.row(*r)

  with tempfile.TemporaryDirectory() as tmp:
    for name in ("sweep", "tune"):
      if args.only and args.only != name:
        continue
      overrides = (SMALL[name] if args.small else ()) + tuple(args.overrides)
      metrics, wall = run_config(name, overrides, Path(tmp) / name)
      if name == "sweep":
        batch = int(metrics["n_rollouts_per_point"])
        base_rate, _ = rollout_baseline(name, overrides, batch)
        rate = float(metrics["rollouts_per_s"])
        add([
            ("sweep: grid points x rollouts", f"{metrics['n_grid_points']} x {batch}", "", ""),
            ("sweep: wall incl. compile (s)", f"{wall:.1f}", "", ""),
            ("sweep: compile (s)", f"{metrics['compile_s']:.1f}", "", ""),
            ("sweep: rollouts/s", f"{rate:.4g}", f"bare rollout {base_rate:.4g}",
             f"{rate / base_rate:.3f}"),
        ])
      else:
        n_train = int(metrics["evaluation"]["tuned"]["train"]["n_rollouts"])
        base_rate, _ = rollout_baseline(name, overrides, n_train)
        forward = n_train / base_rate
        add([
            ("tune: steps x train frames", f"{metrics['steps']} x {n_train}", "", ""),
            ("tune: wall incl. compile (s)", f"{wall:.1f}", "", ""),
            ("tune: first gradient, compiles (s)", f"{metrics['first_evaluation_s']:.2f}", "", ""),
            ("tune: s per gradient step", f"{metrics['s_per_step']:.4g}",
             f"forward {forward:.4g}", f"{metrics['s_per_step'] / forward:.2f}"),
            ("tune: train objective before -> after",
             f"{metrics['train_objective_before']:.4g} -> "
             f"{metrics['train_objective_after']:.4g}", "", ""),
            ("tune: held-out objective tuned / paper R",
             f"{metrics['heldout_objective_tuned']:.4g}",
             f"paper {metrics['heldout_objective_paper_r']:.4g}",
             f"{metrics['heldout_objective_tuned'] / metrics['heldout_objective_paper_r']:.3f}"),
        ])
  say(json.dumps({"rows": rows}))


if __name__ == "__main__":
  main()
