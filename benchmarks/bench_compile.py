"""Compile time of the sweep's rollout program under XLA's compile options, and what each
costs at run time.

Builds the `sweep` config's inputs once (`experiments.sweep.setup`: demonstrations, EM for
every K, references, partners), lowers the rollout program once for one call of its
points, then compiles the same lowered module under each variant of `--variants` (XLA
debug options passed as `compiler_options`) and runs one call of each compiled program:
the compile time and the run time of one call beside the first variant's (the baseline),
with the figures of one call (tracking, person's effort) to show the variants compute the
same rollouts. Variants run in the order given; put "default" after the variants that skip
autotuning (XLA's autotuning results are cached in the process, so a variant compiled after
it would reuse them), and a variant twice to see the order's effect.

Usage:
  python benchmarks/bench_compile.py [--variants autotune0,par,default] [--set k=v ...]
"""

import argparse
import time

from tpgmm_jax import runtime

runtime.setup()

import jax  # noqa: E402
import numpy as np  # noqa: E402

from experiments import config as config_lib, pipeline, progress, sweep  # noqa: E402

from timing import device_line, say  # noqa: E402

VARIANTS = {
    "default": {},
    "autotune0": {"xla_gpu_autotune_level": 0},
    "notriton": {"xla_gpu_autotune_level": 0, "xla_gpu_enable_triton_gemm": False},
    "fast": {"xla_gpu_autotune_level": 0, "xla_backend_optimization_level": 0,
             "xla_llvm_disable_expensive_passes": True},
    "par": {"xla_gpu_autotune_level": 0, "xla_gpu_enable_llvm_module_compilation_parallelism": True,
            "xla_gpu_force_compilation_parallelism": 16},
    "par_nocb": {"xla_gpu_autotune_level": 0,
                 "xla_gpu_enable_llvm_module_compilation_parallelism": True,
                 "xla_gpu_force_compilation_parallelism": 16,
                 "xla_gpu_enable_command_buffer": ""},
    "cpu_fast": {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True},
}


def main() -> None:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--variants", default="autotune0,fast,default")
  parser.add_argument("--set", action="append", default=[], dest="sets")
  args = parser.parse_args()
  say(device_line())
  config, _ = config_lib.load("sweep", ("record.enabled=false",) + tuple(args.sets))
  ctx = pipeline.resolve(config)
  t0 = time.perf_counter()
  prog = progress.Progress(quiet=False)
  with prog.stage("demonstrations"):
    demos = pipeline.demonstrations(ctx)
  st = sweep.setup(ctx, demos, prog, pipeline.check_devices(0, "n_devices"))
  say(f"set-up (demonstrations, EM, references, partners): {time.perf_counter() - t0:.1f} s")
  inputs = st.chunk(0)
  t0 = time.perf_counter()
  lowered = st.program.lower(inputs)
  say(f"trace + lower of the rollout program ({st.size} points a call, "
      f"{st.n_calls} calls): {time.perf_counter() - t0:.1f} s")
  base = {}
  first = args.variants.split(",")[0]
  print("| variant | options | compile (s) | vs first | one call (s) | vs first | "
        "tracking (mm) | person effort (N^2 s) |\n|---|---|---|---|---|---|---|---|", flush=True)
  rows = []
  for name in args.variants.split(","):
    opts = VARIANTS[name]
    try:
      t0 = time.perf_counter()
      compiled = lowered.compile(compiler_options=opts or None)
      compile_s = time.perf_counter() - t0
    except Exception as e:  # an option this jaxlib does not know
      say(f"| {name} | {opts} | failed: {type(e).__name__}: {str(e)[:200]} |")
      continue
    jax.block_until_ready(compiled(inputs))  # first call: transfers, allocation
    t0 = time.perf_counter()
    out, _ = jax.device_get(compiled(inputs))
    run_s = time.perf_counter() - t0
    ok = np.asarray(out["finite"])
    track = 1e3 * float(np.mean(np.asarray(out["tracking_error"])[ok]))
    force = float(np.mean(np.asarray(out["human_effort"])[ok]))
    rows.append((name, opts, compile_s, run_s, track, force))
    if name == first and not base:
      base = {"compile": compile_s, "run": run_s}
    ratio = lambda a, k: f"{a / base[k]:.2f}" if base else "-"  # noqa: E731
    print(f"| {name} | {opts} | {compile_s:.1f} | {ratio(compile_s, 'compile')} | "
          f"{run_s:.2f} | {ratio(run_s, 'run')} | {track:.4f} | {force:.4f} |", flush=True)
  if base:
    say(f"ratios against the first variant ({first}):")
    for name, opts, compile_s, run_s, _, _ in rows:
      say(f"  {name}: compile {compile_s / base['compile']:.2f}x, one call "
          f"{run_s / base['run']:.2f}x")


if __name__ == "__main__":
  main()
