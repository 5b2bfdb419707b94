"""Rollouts per second on 1, 2, 4 (and 8) devices of one host, in one run: strong scaling.

The per-rollout pipeline of the sweeps and tuning (product -> GMR -> CARE gains -> MJX
rollout, `experiments.pipeline.Evaluator.metrics`) on a fixed batch of B rollouts with
randomized frames, sharded with `experiments.sharding.sharded_vmap` over the first n devices,
for every n in 1, 2, 4, 8 that the machine has. Each n is compiled once and timed after (the
median of `--repeats` runs). Scaling efficiency = rate(n) / (n rate(1)), rate(1) being the
baseline measured in the same run.

Usage:
  python benchmarks/bench_scaling.py                     # all GPUs of the host, WAM, B = 8192
  python benchmarks/bench_scaling.py --emulate 4 --batch 16 --set rollout.robot=arm3 \\
      --set demos.n_steps=50 --set demos.duration=2.0    # CPU smoke check (4 emulated devices)

On the CPU, `--emulate N` splits the host into N XLA devices
(`--xla_force_host_platform_device_count`); they share the same cores, so the figures check
the code path, not the scaling.
"""

import argparse
import os


def _args():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--batch", type=int, default=8192, help="B, rollouts per timed call")
  p.add_argument("--devices", default="1,2,4,8", help="device counts to try (those present)")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--emulate", type=int, default=0, help="CPU: split the host into N devices")
  p.add_argument("--config", default="tune", help="config whose demos/model/rollout are used")
  p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
  p.add_argument("--chunk", type=int, default=0, help="per-device chunk size (0: none)")
  return p.parse_args()


ARGS = _args()
if ARGS.emulate:  # before jax starts; tpgmm_jax then appends its jaxlib 0.10 flag
  os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                             f" --xla_force_host_platform_device_count={ARGS.emulate}").strip()

from tpgmm_jax import runtime  # noqa: E402

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from experiments import config as config_lib, pipeline, progress, tune  # noqa: E402
from timing import Table, device_line, say, timed  # noqa: E402


def main() -> None:
  overrides = (f"tune.n_train_frames={ARGS.batch}", "tune.n_heldout_frames=1",
               "record.enabled=false") + tuple(ARGS.overrides)
  config, _ = config_lib.load(ARGS.config, overrides)
  if config.experiment.dtype == "float64":
    jax.config.update("jax_enable_x64", True)
  dtype = jnp.dtype(config.experiment.dtype)
  ctx = pipeline.resolve(config)
  st = tune.setup(ctx, progress.Progress(quiet=True))
  model, batch, times, ev = st.model, st.train, st.times, st.evaluator
  cost = tune.PAPER_R * jnp.eye(6, dtype=dtype)

  available = jax.device_count()
  counts = [n for n in (int(c) for c in ARGS.devices.split(",")) if n <= available]
  rows = []
  for n in counts:
    f = tune.make_tuner(ev, parameterization="log_diag", optimizer="adam", learning_rate=0.1,
                        n_devices=n, chunk_size=ARGS.chunk or None).evaluate
    t = timed(lambda: f(cost, model, batch), repeats=ARGS.repeats)
    rate = ARGS.batch / t.median_s
    rows.append((n, t.first_s, t.median_s, rate, int(np.sum(~np.asarray(t.out["finite"])))))
    say(f"  n={n}: first call {t.first_s:.1f} s, run {t.median_s:.3f} s, {rate:.1f} rollouts/s")

  steps = len(times) * ev.env.n_sub
  say(device_line(f"robot {config.rollout.robot}; B = {ARGS.batch} rollouts of {len(times)} "
                  f"control / {steps} physics steps; {config.experiment.dtype}"))
  table = Table(["devices", "first call (compile+run) s", "run s", "rollouts/s",
                 "physics steps/s", "speed-up vs 1", "efficiency", "not finite"])
  base = rows[0][3]
  for n, first, run_s, rate, bad in rows:
    table.row(n, f"{first:.1f}", f"{run_s:.3f}", f"{rate:.1f}", f"{rate * steps:.3g}",
              f"{rate / base:.2f}", f"{rate / (n * base):.2f}", bad)


if __name__ == "__main__":
  main()
