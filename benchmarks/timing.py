"""What the benchmark scripts share: warm-up and timing, the device line, tables and figures
printed as soon as they are measured.

Scripts run as `python benchmarks/NAME.py` from the repository root with the package
installed (`pip install -e .`) or `PYTHONPATH=.`; this folder is then the first entry of
sys.path, so `import timing` needs no path edit. Scripts import nothing from each other;
problem generators shared by several scripts live in `problems.py` beside this file.

  from timing import Table, device_line, figure, time_call, timed
  print(device_line("B = 1,024"))               # device: gpu (NVIDIA H100 ...) x 1; jax ...
  t = timed(jax.jit(f), x, repeats=5)           # Timing(out, first_s, median_s, min_s)
  figure("solves/s", n / t.median_s, baseline=("scipy", scipy_rate))
  table = Table(["B", "s", "solves/s"])         # prints the header now
  table.row(f"{b:,}", f"{t.median_s:.4f}", f"{n / t.median_s:,.0f}")  # each row at once
"""

import os
import sys
import time
from typing import Any, Callable, NamedTuple

import jax
import numpy as np


class Timing(NamedTuple):
  """One timed function: its last output, the first call (compile + run), and the repeats."""

  out: Any
  first_s: float  # the first call, compilation included
  median_s: float  # median of the timed repeats
  min_s: float  # fastest repeat


def timed(fn: Callable, *args, repeats: int = 3) -> Timing:
  """`fn(*args)` once to compile and warm up, then `repeats` timed calls, each blocking on
  its result (`jax.block_until_ready`)."""
  t0 = time.perf_counter()
  out = jax.block_until_ready(fn(*args))
  first = time.perf_counter() - t0
  times = []
  for _ in range(max(repeats, 1)):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    times.append(time.perf_counter() - t0)
  return Timing(out, first, float(np.median(times)), float(np.min(times)))


def time_call(fn: Callable, *args, repeats: int):
  """`timed` as a tuple (output, median s, min s)."""
  t = timed(fn, *args, repeats=repeats)
  return t.out, t.median_s, t.min_s


def interleaved(fns: dict, *args, repeats: int) -> dict:
  """`timed` for several functions of the same arguments, their repeats interleaved (load
  from other jobs on a shared machine then falls on each alike): {name: Timing}."""
  first, outs = {}, {}
  for name, fn in fns.items():
    t0 = time.perf_counter()
    outs[name] = jax.block_until_ready(fn(*args))
    first[name] = time.perf_counter() - t0
  times = {name: [] for name in fns}
  for _ in range(max(repeats, 1)):
    for name, fn in fns.items():
      t0 = time.perf_counter()
      outs[name] = jax.block_until_ready(fn(*args))
      times[name].append(time.perf_counter() - t0)
  return {name: Timing(outs[name], first[name], float(np.median(times[name])),
                       float(np.min(times[name]))) for name in fns}


class Stopwatch:
  """`with Stopwatch() as sw: ...` then `sw.s`: seconds the block took."""

  def __enter__(self):
    self._t0 = time.perf_counter()
    self.s = 0.0
    return self

  def __exit__(self, *exc):
    self.s = time.perf_counter() - self._t0
    return False


def device_line(extra: str = "") -> str:
  """One line naming the device JAX runs on, its count, jax's version and the host's cores."""
  dev = jax.devices()[0]
  line = (f"device: {dev.platform} ({dev.device_kind}) x {jax.device_count()}; jax "
          f"{jax.__version__}; {os.cpu_count()} CPU cores; python "
          f"{sys.version.split()[0]}")
  return f"{line}; {extra}" if extra else line


def say(*parts) -> None:
  """print, flushed at once (a stage cut off by its time limit keeps what it printed)."""
  print(*parts, flush=True)


def figure(name: str, value: float, unit: str = "", *, baseline: tuple | None = None,
           fmt: str = ",.4g", note: str = "") -> None:
  """Prints one measured figure at once: `name: value unit [(label: b, ratio x)] [note]`;
  `baseline` = (label, value) measured in the same run, ratio = value / baseline."""
  text = f"{name}: {value:{fmt}}{' ' + unit if unit else ''}"
  if baseline is not None:
    label, b = baseline
    text += f" ({label}: {b:{fmt}}{' ' + unit if unit else ''}, {value / b:.2f}x)"
  say(text + (f"; {note}" if note else ""))


class Table:
  """A markdown table printed row by row: the header when made, each `row` when called."""

  def __init__(self, columns):
    self.n = len(columns)
    say("| " + " | ".join(columns) + " |")
    say("|" + "---|" * self.n)

  def row(self, *cells) -> None:
    if len(cells) != self.n:
      raise ValueError(f"expected {self.n} cells, got {len(cells)}")
    say("| " + " | ".join(str(c) for c in cells) + " |")
