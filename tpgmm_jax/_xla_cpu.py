"""Work around two jaxlib CPU pathologies before jax is first imported.

1. With jaxlib 0.10.2 on the CPU, vmapped MJX (and other wide vmapped programs) run about
   500x slower unless XLA's CPU fusion emitters are switched off (`../shared/STACK.md`). The
   flag does not exist in jaxlib 0.11 and aborts it, so it is set only for 0.10.x.
2. A deadlock: jaxlib's batched LAPACK kernels (`lapack_*_ffi`: LU, Cholesky, triangular
   solves) split their batch over XLA's intra-op thread pool (`jax::ParallelBatchMap`) and
   wait for the pieces on that same pool. XLA runs independent thunks concurrently on the
   pool, so when as many batched LAPACK calls run at once as the pool has threads (the pool
   has one per core: 2 on a 2-core machine), every thread waits and none is left to do the
   pieces: the run hangs with no CPU use (gdb: every `tf_XLAEigen` thread in
   `ParallelBatchMap -> BlockingCounter::Wait`). A vmapped gradient through the WAM
   rollout has 88 LAPACK calls and hung so on 3 lanes. Enlarging the pool
   (`PJRT_NPROC`, read by the CPU client) leaves threads free to run the pieces:
   `INTRA_OP_THREADS_MIN` threads at least (4 per core). Only the CPU client reads it.
Both are set only when jax has not been imported yet, and never when the user chose a value.
"""

import importlib.metadata
import os
import sys

_FLAG = "--xla_cpu_use_fusion_emitters"
INTRA_OP_THREADS_MIN = 8


def configure() -> bool:
  """Sets the CPU pool size (`PJRT_NPROC`) and, for jaxlib 0.10.x,
  `--xla_cpu_use_fusion_emitters=false`; returns whether it set the flag."""
  if "jax" in sys.modules:
    return False
  if "PJRT_NPROC" not in os.environ and "NPROC" not in os.environ:
    os.environ["PJRT_NPROC"] = str(max(INTRA_OP_THREADS_MIN, 4 * (os.cpu_count() or 1)))
  try:
    version = importlib.metadata.version("jaxlib")
  except importlib.metadata.PackageNotFoundError:
    return False
  flags = os.environ.get("XLA_FLAGS", "")
  if not version.startswith("0.10.") or _FLAG in flags:
    return False
  os.environ["XLA_FLAGS"] = f"{flags} {_FLAG}=false".strip()
  return True
