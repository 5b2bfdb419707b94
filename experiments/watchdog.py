"""A watchdog for long device calls: a run that stops making progress ends, loudly.

`with Watchdog(timeout_s, what) as guard:` starts a daemon thread; the run calls
`guard.kick()` after every device call that returned. If `timeout_s` seconds pass without a
kick, the watchdog writes one line to stderr naming the stage and the limit, and ends the
process with exit code 4 (`os._exit`: a thread stuck inside XLA cannot be interrupted, and
Python's normal exit would wait for it). `timeout_s = 0` disables it.

It guards against the CPU deadlock of jaxlib's batched LAPACK kernels, which stops a run with
no CPU use and no message (docs/closed_loop.md, "Known issues"); a last resort, not a fix.
"""

import os
import sys
import threading
import time

EXIT_CODE = 4  # (3: a run whose rollouts mostly went unstable, experiments.api)


class Watchdog:
  """Ends the process when `kick` is not called for `timeout_s` seconds (see module)."""

  def __init__(self, timeout_s: float, what: str, *, exit=os._exit, stream=None):
    self.timeout_s = float(timeout_s)
    self.what = what
    self._exit = exit
    self._stream = stream
    self._last = time.monotonic()
    self._done = threading.Event()
    self._thread = None

  def kick(self) -> None:
    """Progress was made: restart the countdown."""
    self._last = time.monotonic()

  def _watch(self) -> None:
    period = min(1.0, self.timeout_s / 10)
    while not self._done.wait(period):
      idle = time.monotonic() - self._last
      if idle > self.timeout_s:
        stream = self._stream or sys.stderr
        stream.write(f"error: {self.what}: no progress for {idle:.0f} s (limit "
                     f"{self.timeout_s:g} s, tune.step_timeout); the device call is stuck "
                     "(see docs/closed_loop.md, 'Known issues'); ending the run\n")
        stream.flush()
        self._exit(EXIT_CODE)
        return

  def __enter__(self) -> "Watchdog":
    self.kick()
    if self.timeout_s > 0:
      self._thread = threading.Thread(target=self._watch, name="watchdog", daemon=True)
      self._thread.start()
    return self

  def __exit__(self, *exc) -> None:
    self._done.set()
    if self._thread is not None:
      self._thread.join(timeout=2.0)
