"""The process's jax runtime set-up, done once and explicitly by every entry point.

Importing `tpgmm_jax`, `sims` or `experiments` changes no environment variable and no jax
setting. Entry points (the command line, `experiments.run`, the test conftest, benchmarks)
call `setup()` before their first computation. It sets, only where the user chose no value:

1. `--xla_cpu_use_fusion_emitters=false` in `XLA_FLAGS`, for jaxlib 0.10.x only: with it on,
   vmapped MJX (and other wide vmapped programs) run about 50-500x slower on the CPU
   (docs/runtime.md). jaxlib 0.11 does not know the flag and aborts on it.
2. `PJRT_NPROC`, the CPU client's intra-op pool size, to `INTRA_OP_THREADS_MIN` at least
   (4 per core): jaxlib's batched LAPACK kernels split their batch over that pool and wait for
   the pieces on it, so as many concurrent LAPACK calls as the pool has threads hang the run
   (every thread in `ParallelBatchMap -> BlockingCounter::Wait`).

3. `jax_default_matmul_precision = "highest"`: on GPUs JAX's default runs float32 matrix
   products in TF32 (a 10-bit mantissa). `tpgmm_jax`'s own products ask for HIGHEST, but
   MJX's physics and the online phase model do not: on an H100 the phase study's placement
   error doubled (0.81 -> 1.64 cm) and its moved-target worst case went from 1.8 to 8.7 cm
   in TF32, and matched the CPU's figures to the digit at "highest" (benchmarks/RESULTS.md,
   2026-12-22). No effect on the CPU.

XLA and the CPU client read the first two when jax's first backend starts (not when jax is
imported); the third is a jax setting, read when a function is traced.
When a backend already runs without the flag on a jaxlib that needs it, `setup` says so once
on stderr: the run goes on, slowly, never silently.
"""

import importlib.metadata
import os
import sys

import jax
from jax._src import xla_bridge

FLAG = "--xla_cpu_use_fusion_emitters"
INTRA_OP_THREADS_MIN = 8

_warned = False


def needs_flag() -> bool:
  """Whether the installed jaxlib is a 0.10.x that needs `FLAG=false` on the CPU."""
  try:
    return importlib.metadata.version("jaxlib").startswith("0.10.")
  except importlib.metadata.PackageNotFoundError:
    return False


def setup(stream=None) -> bool:
  """Sets `PJRT_NPROC` and, for jaxlib 0.10.x, the CPU fusion-emitter flag (module docstring)
  if no jax backend has started yet, and float32 matrix products at full precision (unless
  `JAX_DEFAULT_MATMUL_PRECISION` is set); idempotent.

  Returns:
    True when the process runs with the settings it needs (set now, earlier, or not needed);
    False when a CPU backend already started without the flag (said once on `stream`,
    default stderr).
  """
  global _warned
  if "JAX_DEFAULT_MATMUL_PRECISION" not in os.environ:
    jax.config.update("jax_default_matmul_precision", "highest")
  flags = os.environ.get("XLA_FLAGS", "")
  if not xla_bridge.backends_are_initialized():
    if "PJRT_NPROC" not in os.environ and "NPROC" not in os.environ:
      os.environ["PJRT_NPROC"] = str(max(INTRA_OP_THREADS_MIN, 4 * (os.cpu_count() or 1)))
    if needs_flag() and FLAG not in flags:
      os.environ["XLA_FLAGS"] = f"{flags} {FLAG}=false".strip()
    return True
  if not needs_flag() or FLAG in flags or jax.default_backend() != "cpu":
    return True
  if not _warned:
    _warned = True
    (stream or sys.stderr).write(
        f"tpgmm_jax: warning: jax's CPU backend started before tpgmm_jax.runtime.setup(), "
        f"without XLA_FLAGS={FLAG}=false: on this jaxlib "
        f"{importlib.metadata.version('jaxlib')} vmapped MJX runs about 50x slower; call "
        "tpgmm_jax.runtime.setup() (or experiments.run) before the first jax computation\n")
    (stream or sys.stderr).flush()
  return False
