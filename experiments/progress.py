"""Progress lines and bars for long runs, with the standard library only.

On a terminal a stage shows as a live line (`fit ........ 1.2 s`) and a counted task as a bar
(`rollouts [#####-----] 5/10  2.1 s`). When stderr is not a terminal (a log file, CI), every
stage still prints a line when it starts and one when it ends, and a bar a line per tenth
of its work: a long compile is never silent. With `--quiet` nothing is drawn. Stage wall
times are kept either way (`timings`), for the metrics.
"""

import contextlib
import sys
import time


class Progress:
  """Draws progress on stderr when it is a terminal and `quiet` is false.

  Attributes:
    timings: stage name -> wall time in seconds, of every `stage` run so far.
  """

  def __init__(self, quiet: bool = False, stream=None):
    self.stream = stream if stream is not None else sys.stderr
    self.enabled = not quiet
    self.live = hasattr(self.stream, "isatty") and self.stream.isatty()
    self.timings: dict[str, float] = {}

  def _draw(self, text: str, end: bool = False, line: bool = True) -> None:
    """A live line on a terminal; elsewhere a plain line when `line` (or `end`)."""
    if not self.enabled:
      return
    if self.live:
      self.stream.write("\r\033[K" + text + ("\n" if end else ""))
    elif line or end:
      self.stream.write(text + "\n")
    else:
      return
    self.stream.flush()

  @contextlib.contextmanager
  def stage(self, name: str):
    """Times a block; shows `name ...` while it runs and its wall time when it ends."""
    start = time.perf_counter()
    self._draw(f"{name} ...")
    try:
      yield
    finally:
      elapsed = time.perf_counter() - start
      self.timings[name] = self.timings.get(name, 0.0) + elapsed
      self._draw(f"{name:<24} {elapsed:7.2f} s", end=True)

  def bar(self, name: str, total: int) -> "Bar":
    """A counted task of `total` units; call `update` as units finish, `close` at the end."""
    return Bar(self, name, total)

  def message(self, text: str) -> None:
    """A line of information, shown only when progress is drawn."""
    self._draw(text, end=True)


class Bar:
  """A progress bar of `total` units (see `Progress.bar`); usable as a context manager."""

  WIDTH = 24

  def __init__(self, progress: Progress, name: str, total: int):
    self.progress, self.name, self.total = progress, name, max(int(total), 1)
    self.done = 0
    self.start = time.perf_counter()
    self.update(0)

  def update(self, n: int = 1, info: str = "") -> None:
    before = 10 * self.done // self.total
    self.done = min(self.done + n, self.total)
    filled = self.WIDTH * self.done // self.total
    elapsed = time.perf_counter() - self.start
    tenth = self.done == 0 or 10 * self.done // self.total > before
    self.progress._draw(f"{self.name:<12} [{'#' * filled}{'-' * (self.WIDTH - filled)}] "
                        f"{self.done}/{self.total}  {elapsed:6.1f} s  {info}", line=tenth)

  def close(self) -> None:
    elapsed = time.perf_counter() - self.start
    self.progress.timings[self.name] = self.progress.timings.get(self.name, 0.0) + elapsed
    self.progress._draw(f"{self.name:<24} {elapsed:7.2f} s", end=True)

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
