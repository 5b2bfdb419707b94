"""Compiling a run's later programs while the simulated teacher demonstrates.

A cold run traces and compiles each program the first time it calls it, one after the
other: the teacher's MJX program, then EM, the controllers and the rollouts' MJX program,
each waiting for the one before, on one core. Only the teacher's program needs the
demonstrations' values; the others need only their shapes. `start` runs the run's later
stages in a background thread on the teacher's *planned* demonstrations
(`sims.demos.planned_demos`: the same frames, partners and sample times, the intended path
for the simulated one; the same shapes and dtypes) with the rollouts in compile-only mode.
jax keeps what that thread compiles in the process's caches; the real stages, called with
arrays of the same shapes, find their programs compiled. The values the thread computes
are thrown away: the run's results are those of the real stages alone.

Not started where there is nothing to overlap: demonstrations from a file or a saved model,
or from the demonstrations cache (`experiments.demo_cache`); nor, with `compile_ahead =
"auto"`, on a CPU of fewer than `MIN_CORES` cores: the two threads' tracing holds Python's
one interpreter lock, and on the 2-core VM the teacher then ran up to 2x slower, so that the
cold quickstart took as long or longer (benchmarks/RESULTS.md). If the teacher drops an
unstable demonstration (other shapes) or the thread fails, the real stages compile as they
would have without it; a failure is said on the progress log, never raised.
"""

import os
import threading
import time

import jax

from experiments import data as data_lib, demo_cache, progress as progress_lib


MIN_CORES = 4  # `compile_ahead = "auto"` on a CPU: at least this many cores


def enabled(config) -> bool:
  """Whether `experiment.compile_ahead` asks for the background compile on this machine."""
  mode = config.experiment.compile_ahead
  if mode != "auto":
    return mode == "on"
  return jax.default_backend() != "cpu" or (os.cpu_count() or 1) >= MIN_CORES


class Ahead:
  """The background compile of a run's later stages (`start`); `wait` joins it."""

  def __init__(self, stages=None, make_demos=None):
    self.error: Exception | None = None
    self.seconds = 0.0
    self._thread = None
    if stages is not None:
      self._thread = threading.Thread(target=self._run, args=(stages, make_demos), daemon=True,
                                      name="tpgmm-compile-ahead")
      self._thread.start()

  def _run(self, stages, make_demos) -> None:
    t0 = time.perf_counter()
    try:
      stages(make_demos(), progress_lib.Progress(quiet=True))
    except Exception as e:  # noqa: BLE001 -- reported by `wait`, the real stages go on
      self.error = e
    self.seconds = time.perf_counter() - t0

  @property
  def active(self) -> bool:
    return self._thread is not None

  def report(self) -> dict:
    """For the metrics: whether it ran, for how long (s), and its error (None: none)."""
    error = None if self.error is None else f"{type(self.error).__name__}: {self.error}"
    return {"ran": self.active, "seconds": self.seconds, "error": error}

  def wait(self, progress) -> None:
    """Waits for the background compile (a progress stage of its own, when it ran)."""
    if self._thread is None:
      return
    with progress.stage("compile ahead (the later stages)"):
      self._thread.join()
    if self.error is not None:
      progress.message(f"compile ahead failed ({type(self.error).__name__}: {self.error}); "
                       "the stages compile as they run")


def start(ctx, stages) -> Ahead:
  """Runs `stages(demos, progress)` (compile-only, silent) on the planned demonstrations of
  `ctx`'s config in a background thread, when the teacher will simulate (module docstring)."""
  config = ctx.config
  if (config.demos.source != "sim" or config.model.path or not enabled(config)
      or demo_cache.has(config, ctx.keys["demos"])):
    return Ahead()
  return Ahead(stages, lambda: data_lib.planned(config, ctx.keys["demos"], ctx.env))
