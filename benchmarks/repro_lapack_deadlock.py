"""Reproduces the CPU deadlock of jaxlib's batched LAPACK kernels, and its workaround.

What hangs: a jitted, vmapped gradient through the WAM rollout (88 `lapack_*_ffi` custom
calls: LU, Cholesky, triangular solves) on a 2-core machine. Each batched LAPACK kernel
splits its batch over XLA's intra-op pool (`jax::ParallelBatchMap`) and waits on a
`BlockingCounter`; XLA runs independent thunks concurrently on that same pool, so when both
of the pool's 2 threads (one per core) are inside such a wait, no thread is left to run the
pieces. gdb then shows every `tf_XLAEigen` thread in `ParallelBatchMap ->
BlockingCounter::Wait` under `lapack_dgetrf_ffi`, the main thread in `BlockUntilReady`, and
the process at 0 % CPU. Seen with jax/jaxlib 0.10.2 on CPython 3.11.7, 2 cores (this
project's CI machine); it hung the tuning test on its second call, 3 vmapped lanes.

The workaround (`tpgmm_jax/runtime.py`): a larger pool, `PJRT_NPROC` (the CPU client's
thread count) set to max(8, 4 x cores) before jax starts, leaves threads free to run the
pieces. A tuning run also has a watchdog (`tune.step_timeout`).

Run: `python benchmarks/repro_lapack_deadlock.py --threads 2` (the 2-thread pool: a hung
child is stopped after `--timeout` s and reported) and without `--threads` (the
workaround). The hang is intermittent: it hung the test once (the trace above) and two other
benchmarks, while one run of this script with `--threads 2` finished its 4 calls.
Each run is a child process (the pool size is fixed when jax starts); it evaluates the value
and gradient of tests/test_tune.py's tiny WAM problem `--calls` times.
"""

import argparse
import os
import subprocess
import sys
from pathlib import Path

from timing import Stopwatch, device_line, say

ROOT = Path(__file__).resolve().parents[1]

CHILD = """
import time
from tpgmm_jax import runtime  # noqa: E402

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool
import jax
jax.config.update("jax_enable_x64", True)
import test_tune
st, theta, batch = test_tune.wam_problem()
for i in range({calls}):
  t0 = time.perf_counter()
  (v, _), g = st.tuner.value_and_grad(theta + 1e-4 * i, st.model, batch)
  jax.block_until_ready(g)
  print(f"call {{i}}: J = {{float(v):.6g}} in {{time.perf_counter() - t0:.1f}} s", flush=True)
"""


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--threads", type=int, default=0,
                 help="intra-op pool size (PJRT_NPROC); 0: the project's default")
  p.add_argument("--calls", type=int, default=4)
  p.add_argument("--timeout", type=float, default=900.0, help="s before the child is hung")
  a = p.parse_args()
  # the child imports test_tune: the repository and its tests folder on the child's path
  env = dict(os.environ, PYTHONPATH=os.pathsep.join(
      [str(ROOT), str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")]))
  if a.threads:
    env["PJRT_NPROC"] = str(a.threads)
  code = CHILD.format(calls=a.calls)
  with Stopwatch() as watch:
    try:
      out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, timeout=a.timeout)
      lines = [ln for ln in out.stdout.splitlines() if ln.startswith("call")]
      status = "finished" if out.returncode == 0 else f"failed (exit {out.returncode})"
    except subprocess.TimeoutExpired as e:
      lines = [ln for ln in (e.stdout or b"").decode().splitlines() if ln.startswith("call")]
      status = f"HUNG (no result after {a.timeout:.0f} s)"
  say(device_line(f"pool {a.threads or 'default (tpgmm_jax.runtime)'}: {status} after "
                  f"{watch.s:.0f} s; {len(lines)} of {a.calls} calls returned"))
  for ln in lines:
    say("  " + ln)


if __name__ == "__main__":
  main()
