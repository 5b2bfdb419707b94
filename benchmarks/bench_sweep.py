"""The shipped `sweep` and `tune` runs, timed: wall time with compile, the split, the figures.

Sweep (`--stage sweep`): `experiments.sweep.run` on `experiments/configs/sweep.toml` (or
`--set` overrides): set-up (demonstrations, EM for every K, references and partners),
compile and run times, rollouts/s, then the per-point table (tracking, the robot's and the
person's RMS effort, felt mass, yield to the push, ranked / Pareto, and why a point fails).

Tune (`--stage tune`): `experiments.tune.run` on `tune.toml`: first gradient (compile
included), s per step beside one forward pass of the same batch (the ratio gradient /
forward), the tune's own wall time, and the held-out comparison of the tuned R_t with
R = 0.01 I and the best constant grid point (paired intervals).

Every stage prints its progress and each figure as soon as it is measured.

Usage:
  python benchmarks/bench_sweep.py --stage sweep [--set sweep.n_rollouts=256 ...]
  python benchmarks/bench_sweep.py --stage tune [--set tune.steps=20 ...]
"""

import argparse
import tempfile
import time

from tpgmm_jax import runtime

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import jax  # noqa: E402
import numpy as np  # noqa: E402

from experiments import config as config_lib, pipeline, progress, record  # noqa: E402
from experiments import sweep, tune  # noqa: E402


def _row(name, value, baseline="", ratio=""):
  print(f"| {name} | {value} | {baseline} | {ratio} |", flush=True)


def _device() -> str:
  dev = jax.devices()[0]
  return f"{dev.device_kind} ({dev.platform}) x {jax.device_count()}; jax {jax.__version__}"


def bench_sweep(sets) -> None:
  config, _ = config_lib.load("sweep", ("record.enabled=false",) + tuple(sets))
  t0 = time.perf_counter()
  m = sweep.run(pipeline.resolve(config), tempfile.mkdtemp(prefix="bench-sweep-"),
                record.Tee([]), progress.Progress(quiet=False))
  wall = time.perf_counter() - t0
  print(f"\nsweep on {_device()}\n| figure | value | baseline | ratio |\n|---|---|---|---|")
  _row("grid points x rollouts (+ pushed)", f"{m['n_grid_points']} x "
       f"{m['n_rollouts_per_point']} (+ {m['n_pushed_rollouts']})")
  _row("wall time incl. demonstrations, EM, compile (s)", f"{wall:.1f}")
  _row("to the first rollout call: demonstrations, set-up, compile (s)", f"{m['ready_s']:.1f}")
  _row("compiled ahead, while the teacher simulated (s)", f"{m['compile_ahead']['seconds']:.1f}")
  _row("set-up after the demonstrations: EM for every K, references, partners (s)",
       f"{m['setup_s']:.1f}")
  _row("compile after the set-up (s)", f"{m['compile_s']:.1f}")
  _row("run (s)", f"{m['sweep_s']:.2f}")
  _row("rollouts/s", f"{m['rollouts_per_s']:.0f}")
  _row("rollouts not finite / ranked points", f"{m['rollouts_not_finite']} / "
       f"{m['n_ranked']} of {m['n_grid_points']}")
  print()
  cols = sweep.SUMMARY + ("push_x3_mm_per_10N_mean", "placement_error_mean",
                          "reference_miss_mean", "saturation_mean", "peak_force_mean", "fails")
  print(sweep.markdown(m["grid"], cols), flush=True)


def bench_tune(sets) -> None:
  config, _ = config_lib.load("tune", ("record.enabled=false",) + tuple(sets))
  ctx = pipeline.resolve(config)
  t0 = time.perf_counter()
  m = tune.run(ctx, None, record.Tee([]), progress.Progress(quiet=False))
  wall = time.perf_counter() - t0
  # Baseline: one forward pass of the same training batch with the same compiled parts.
  st = tune.setup(ctx, progress.Progress(quiet=True))
  cost = np.asarray(tune.PAPER_R * np.eye(6), st.train.origins.dtype)
  jax.block_until_ready(st.tuner.evaluate(cost, st.model, st.train))  # compile
  runs = []
  for _ in range(3):
    t1 = time.perf_counter()
    jax.block_until_ready(st.tuner.evaluate(cost, st.model, st.train))
    runs.append(time.perf_counter() - t1)
  fwd = float(np.median(runs))
  print(f"\ntune on {_device()}\n| figure | value | baseline | ratio |\n|---|---|---|---|")
  _row("steps x training rollouts", f"{m['steps']} x {config.tune.n_train_frames}")
  _row("wall time incl. demos, EM, compile, term gradients, evaluation (s)", f"{wall:.1f}")
  _row("first gradient incl. compile (s)", f"{m['first_evaluation_s']:.1f}")
  _row("dJ/dlog R per term, all terms (s)", f"{m['term_gradients_s']:.1f}")
  _row("the steps alone (s)", f"{m['tune_s']:.1f}")
  _row(f"the {m['steps']}-step tune incl. its compile: first gradient + steps (s)",
       f"{m['first_evaluation_s'] + m['tune_s']:.1f}")
  _row("gradient on / proposals run on the arm / rejected by the plant",
       f"{m['gradient']} / {m['arm_runs']} / {m['n_rejected_by_plant']}")
  _row("s per gradient step vs s per forward pass", f"{m['s_per_step']:.3f}", f"{fwd:.3f}",
       f"{m['s_per_step'] / fwd:.2f}")
  _row("training J after vs before", f"{m['train_objective_after']:.4g}",
       f"{m['train_objective_before']:.4g}",
       f"{m['train_objective_after'] / m['train_objective_before']:.3f}")
  for key, ref in (("heldout_improvement_over_paper_r", "R = 0.01 I"),
                   ("heldout_improvement_over_grid_best", m["grid_best"])):
    imp = m[key]
    if imp:
      _row(f"held-out improvement over {ref} (95 % CI)",
           f"{100 * imp['value']:.1f} % ({100 * imp['ci_lo']:.1f} to {100 * imp['ci_hi']:.1f})")
  _row("rejected steps / held-out failed (tuned)", f"{m['n_rejected']} / "
       f"{m['heldout_failed']['tuned']}")
  print()
  print(tune.markdown(m), flush=True)
  print("dJ/dlog R_ii per term at the start:", m["term_gradients_at_start"], flush=True)


def main() -> None:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--stage", choices=("sweep", "tune"), required=True)
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
  a = p.parse_args()
  (bench_sweep if a.stage == "sweep" else bench_tune)(a.set)


if __name__ == "__main__":
  main()
