"""The learned controller on the robot: the closed-loop figures of the `paper` run, per fix.

Runs the `paper` pipeline (simulated demonstrations -> TP-GMM -> GMR -> Riccati gains ->
MJX rollouts for new frames) for several seeds and, for each fix of the closed loop, a
variant with that fix undone (everything else as shipped), and prints one table:
unstable and IK-failed rollouts, tracking error, placement error (and its two parts: the
reference's own miss and the controller's tracking at the release), torque saturation,
peak compensated force, and the stability report's margins. Every row runs the same seeds
and the same frames.

    python benchmarks/bench_closed_loop.py                    # 3 seeds x 32 frames, all rows
    python benchmarks/bench_closed_loop.py --seeds 0 --frames 8 --rows shipped
    python benchmarks/bench_closed_loop.py --config quickstart --rows shipped

The figures are means over the valid rollouts of all seeds (a rollout that went unstable
or whose initial pose the IK did not reach is counted, not averaged).
"""

from tpgmm_jax import runtime  # noqa: E402

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from experiments import config as config_lib, pipeline, record, reproduce  # noqa: E402
from experiments.progress import Progress  # noqa: E402
from timing import Stopwatch, Table, device_line, say  # noqa: E402

# Each fix of the closed loop, undone one at a time (config overrides).
ROWS = {
    "shipped": (),
    "coupling=full (paper Eq. 18)": ("control.coupling=full",),
    "no inertia shaping": ("rollout.inertia_shaping=false",),
    "tared force (no payload compensation)": ("rollout.force_feedback=tared",),
    "K = 7 (the paper's)": ("model.n_components=7",),
    "k-means EM init (the paper's)": ("model.init=kmeans",),
}


def run_one(name: str, overrides: tuple, seed: int, frames: int) -> dict:
  sets = overrides + (f"experiment.seed={seed}", f"rollout.n_rollouts={frames}",
                      "record.enabled=false", "perturbation.enabled=false")
  config, _ = config_lib.load(name, sets)
  with tempfile.TemporaryDirectory() as out:
    return reproduce.run(pipeline.resolve(config), Path(out), record.Tee([]),
                         Progress(quiet=True))


def _mean(runs, key):
  values = [r[key]["mean"] for r in runs if np.isfinite(r[key]["mean"])]
  return float(np.mean(values)) if values else float("nan")


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--config", default="paper")
  ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
  ap.add_argument("--frames", type=int, default=32, help="new frame pairs per seed")
  ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
  ap.add_argument("--fast-compile", action="store_true", help="XLA's cheap optimization level")
  args = ap.parse_args(argv)
  extra = ("experiment.fast_compile=true",) if args.fast_compile else ()
  say(device_line(f"config {args.config}, seeds {args.seeds}, {args.frames} frame pairs each"))
  table = Table(("variant", "unstable", "IK failed", "tracking cm", "placement cm",
                 "ref miss cm", "release trk cm", "saturation %", "peak force N",
                 "min k_coupled 1/s^2", "max rho", "wall s"))
  for row in args.rows:
    with Stopwatch() as sw:
      runs = [run_one(args.config, ROWS[row] + extra, s, args.frames) for s in args.seeds]
    n = sum(r["n_rollouts"] for r in runs)
    cells = [
        row, f"{sum(r['rollouts_not_finite'] for r in runs)}/{n}",
        f"{sum(r['rollouts_ik_failed'] for r in runs)}/{n}",
        f"{100 * _mean(runs, 'tracking_error'):.2f}",
        f"{100 * _mean(runs, 'placement_error'):.2f}",
        f"{100 * _mean(runs, 'reference_miss'):.2f}",
        f"{100 * _mean(runs, 'release_tracking'):.2f}",
        f"{100 * _mean(runs, 'saturation'):.2f}",
        f"{_mean(runs, 'peak_force'):.1f}",
        f"{min(r['stability']['min_coupled_stiffness'] for r in runs):.0f}",
        f"{max(r['stability']['max_spectral_radius'] for r in runs):.4f}",
        f"{sw.s:.0f}"]
    table.row(*cells)
  return 0


if __name__ == "__main__":
  os.environ.setdefault("TPGMM_JAX_CACHE", "off")
  sys.exit(main())
