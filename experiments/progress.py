"""Progress lines and bars for long runs, with the standard library only.

On a terminal a stage shows as a live line (`fit ........ 1.2 s`, its clock ticking every
second) and a counted task as a bar (`rollouts [#####-----] 5/10  2.1 s  ETA 2 s`). When
stderr is not a terminal (a log file, CI), every stage prints a line when it starts, one when
it ends and, while it runs, a `still running` line every `HEARTBEAT_S` s (every 5 min after
the first 5 min); a bar prints a line per tenth of its work. A long compile is never silent.
With `--quiet` nothing is drawn. `log` (a file, `--log`) gets every plain line as it is
drawn, timestamped, quiet or not. Stage wall times are kept either way (`timings`), for the metrics.

`chunks` walks a batched stage chunk by chunk with a bar of units done and its ETA (the
sweep's and the tune's rollouts: `for lo, hi in progress.chunks("rollouts", n, size): ...`).
`cancel()` (Ctrl-C in `experiments.run`) makes the run's thread raise `Cancelled` at its next
stage boundary, bar update or chunk.
"""

import contextlib
import sys
import threading
import time

HEARTBEAT_S = 30.0


class Cancelled(KeyboardInterrupt):
  """Raised in a run's thread at its next stage boundary, bar update or chunk once the run
  was cancelled (`Progress.cancel`: Ctrl-C)."""


def _clock(seconds: float) -> str:
  seconds = int(round(seconds))
  return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 \
      else f"{seconds // 60}:{seconds % 60:02d}" if seconds >= 60 else f"{seconds} s"


class Progress:
  """Draws progress on stderr when `quiet` is false, live when it is a terminal.

  Attributes:
    timings: stage name -> wall time in seconds, of every `stage` run so far.
  """

  def __init__(self, quiet: bool = False, stream=None, log=None, heartbeat_s=HEARTBEAT_S):
    self.stream = stream if stream is not None else sys.stderr
    self.enabled = not quiet
    self.live = hasattr(self.stream, "isatty") and self.stream.isatty()
    self.timings: dict[str, float] = {}
    self.heartbeat_s = heartbeat_s
    self._log = open(log, "a", encoding="utf-8") if log is not None else None
    self._lock = threading.RLock()
    self._cancelled = threading.Event()

  def cancel(self) -> None:
    """Asks the run to stop: `check` raises `Cancelled` from now on."""
    self._cancelled.set()

  def check(self) -> None:
    """Raises `Cancelled` when the run was cancelled."""
    if self._cancelled.is_set():
      raise Cancelled()

  def _draw(self, text: str, end: bool = False, line: bool = True) -> None:
    """A live line on a terminal; elsewhere a plain line when `line` (or `end`)."""
    with self._lock:
      if self._log is not None and (line or end):
        self._log.write(f"{time.strftime('%Y-%m-%d %H:%M:%S')}  {text.rstrip()}\n")
        self._log.flush()
      if not self.enabled:
        return
      if self.live:
        self.stream.write("\r\033[K" + text + ("\n" if end else ""))
      elif line or end:
        self.stream.write(text + "\n")
      else:
        return
      self.stream.flush()

  def _beat(self, name: str, start: float, done: threading.Event) -> None:
    """While a stage runs: its clock on a terminal (each second), a line each heartbeat."""
    next_line = self.heartbeat_s
    while not done.wait(1.0 if self.live and self.enabled else
                        max(0.0, next_line - (time.perf_counter() - start))):
      elapsed = time.perf_counter() - start
      plain = elapsed >= next_line
      if plain:
        next_line += self.heartbeat_s if next_line < 300 else 300.0
      if self.live or plain:
        self._draw(f"{name} ... still running, {_clock(elapsed)}", line=plain)

  @contextlib.contextmanager
  def stage(self, name: str):
    """Times a block; shows `name ...` while it runs and its wall time when it ends."""
    self.check()
    start = time.perf_counter()
    self._draw(f"{name} ...")
    done = threading.Event()
    beat = None
    if self.enabled or self._log is not None:
      beat = threading.Thread(target=self._beat, args=(name, start, done), daemon=True,
                              name="progress")
      beat.start()
    try:
      yield
    finally:
      done.set()
      if beat is not None:
        beat.join(timeout=2.0)
      elapsed = time.perf_counter() - start
      self.timings[name] = self.timings.get(name, 0.0) + elapsed
      self._draw(f"{name:<24} {elapsed:7.2f} s", end=True)
    self.check()

  def bar(self, name: str, total: int) -> "Bar":
    """A counted task of `total` units; call `update` as units finish, `close` at the end."""
    return Bar(self, name, total)

  def chunks(self, name: str, total: int, size: int):
    """Yields (start, stop) of consecutive chunks of `total` units, `size` each (0: one
    chunk), drawing a bar of the units done with its ETA as each chunk ends (on a terminal
    live, elsewhere a line per tenth); stops with `Cancelled` between chunks once cancelled.

    Example:
      >>> for lo, hi in progress.chunks("rollouts", n, chunk_size):
      ...   out.append(jax.block_until_ready(program(*(a[lo:hi] for a in batch))))
    """
    size = size or total
    with self.bar(name, total) as bar:
      for start in range(0, total, size):
        stop = min(start + size, total)
        yield start, stop
        bar.update(stop - start)

  def message(self, text: str) -> None:
    """A line of information, shown only when progress is drawn (and logged)."""
    self._draw(text, end=True)

  def close(self) -> None:
    """Closes the log file."""
    with self._lock:
      if self._log is not None:
        self._log.close()
        self._log = None


class Bar:
  """A progress bar of `total` units (see `Progress.bar`); usable as a context manager."""

  WIDTH = 24

  def __init__(self, progress: Progress, name: str, total: int):
    self.progress, self.name, self.total = progress, name, max(int(total), 1)
    self.done = 0
    self.start = time.perf_counter()
    self.update(0)

  def update(self, n: int = 1, info: str = "") -> None:
    """`n` more units done (`info`: a note after the bar); `Cancelled` once cancelled."""
    self.progress.check()
    before = 10 * self.done // self.total
    self.done = min(self.done + n, self.total)
    filled = self.WIDTH * self.done // self.total
    elapsed = time.perf_counter() - self.start
    tenth = self.done == 0 or 10 * self.done // self.total > before
    eta = (f"  ETA {_clock(elapsed * (self.total - self.done) / self.done)}"
           if 0 < self.done < self.total else "")
    self.progress._draw(f"{self.name:<12} [{'#' * filled}{'-' * (self.WIDTH - filled)}] "
                        f"{self.done}/{self.total}  {elapsed:6.1f} s{eta}  {info}".rstrip(),
                        line=tenth)

  def close(self) -> None:
    elapsed = time.perf_counter() - self.start
    self.progress.timings[self.name] = self.progress.timings.get(self.name, 0.0) + elapsed
    self.progress._draw(f"{self.name:<24} {elapsed:7.2f} s", end=True)

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()
