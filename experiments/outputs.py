"""A run's output folder: checked before anything runs, written whole or not at all.

A run writes into a staging folder beside (or inside) its `--out` and moves it into place
only when it finished: an error after setup leaves no half-written folder. A reused `--out`
is cleaned of the files this tool writes (`OUTPUT_FILES`, the figures by their names: stale
figures of an earlier seed do not sit beside new metrics); other files in it are left alone.

One run at a time per `--out`: a second one is refused (`ConfigError`) while the first holds
the folder's lock (`flock`, released by the kernel when its process ends, however it ends).
Each staging folder is itself locked by the run writing it, so a later run removes the
staging folders whose run is gone (killed, or ended by the tune watchdog) and no others.
`abandon()` removes this process's staging folders and locks (the command line's first
Ctrl-C, before it exits without waiting for XLA).
"""

import contextlib
import fcntl
import hashlib
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

from experiments.config import ConfigError

FIGURES = ("fig3_frames.png", "fig4_reference.png", "fig5_reproductions.png", "fig6_gains.png",
           "fig7_perturbations.png", "heldout.png",
           "tradeoff.png")  # experiments.figures writes these (and only these)
# What a run may write into its folder (and so what a reused folder is cleaned of).
OUTPUT_FILES = ("config.toml", "metrics.json", "recording.rrd", "demos.npz", "model.npz",
                "sweep.csv") + FIGURES
_STAGING_PREFIX = ".tpgmm-staging-"
UNLOCKED_AGE_S = 24 * 3600.0
_PROBE_PREFIX = ".tpgmm-probe-"
_LOCK_PREFIX = ".tpgmm-lock-"

_active: dict[Path, int] = {}  # this process's staging folders and lock files -> their fds
_commit_lock = threading.Lock()


def _existing_ancestor(path: Path) -> Path:
  p = path
  while not p.exists():
    p = p.parent
  return p


def check(out: Path) -> Path:
  """The absolute output folder; ConfigError (`--out: ...`) if it cannot be written."""
  out = Path(out).expanduser().absolute()
  if out.exists() and not out.is_dir():
    raise ConfigError(f"--out: {str(out)!r} is a file, expected a folder")
  base = _existing_ancestor(out)
  if not base.is_dir():
    raise ConfigError(f"--out: {str(base)!r} is a file, expected a folder above {str(out)!r}")
  try:  # a real probe (os.access says yes to root where the file system says no)
    os.rmdir(tempfile.mkdtemp(prefix=_PROBE_PREFIX, dir=base))
  except OSError as e:
    raise ConfigError(f"--out: {str(out)!r} is not writable ({e.strerror} in "
                      f"{str(base)!r})") from None
  return out


def stale(out: Path) -> list[Path]:
  """The files of an earlier run in `out` (those named in `OUTPUT_FILES`)."""
  if not out.is_dir():
    return []
  return sorted(p for p in (out / name for name in OUTPUT_FILES) if p.is_file())


def _try_lock(path: Path, flags: int) -> int | None:
  """An fd of `path` holding an exclusive flock, or None when another process holds it."""
  fd = os.open(path, flags)
  try:
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except BlockingIOError:
    os.close(fd)
    return None
  return fd


def _release(path: Path, remove) -> None:
  fd = _active.pop(path, None)
  with contextlib.suppress(OSError):
    remove(path)
  if fd is not None:
    with contextlib.suppress(OSError):
      os.close(fd)


def _lock_out(out: Path, base: Path) -> Path:
  """Takes `out`'s lock (a file in `base`: `out` itself or, before it exists, the folder
  that will hold it; named after `out`); ConfigError if another process holds it."""
  path = base / f"{_LOCK_PREFIX}{hashlib.sha1(str(out).encode()).hexdigest()[:16]}"
  for _ in range(5):  # the file may be removed by its holder between open and flock
    fd = _try_lock(path, os.O_RDWR | os.O_CREAT)
    if fd is None:
      try:
        pid = path.read_text().strip() or "?"
      except OSError:
        pid = "?"
      raise ConfigError(f"--out: another run (process {pid}) is writing into {str(out)!r}; "
                        "wait for it or choose another --out")
    try:
      same = os.path.samestat(os.fstat(fd), os.stat(path))
    except FileNotFoundError:
      same = False
    if same:
      os.ftruncate(fd, 0)
      os.write(fd, f"{os.getpid()}\n".encode())
      _active[path] = fd
      return path
    os.close(fd)
  raise ConfigError(f"--out: could not lock {str(out)!r} (its lock file kept changing)")


def clean_leftovers(folder: Path) -> list[Path]:
  """Removes the staging folders in `folder` whose run is gone (unlocked); returns them.

  A folder named without a process id (`.tpgmm-staging-<random>`, from a version that did
  not lock them) is removed only once unchanged for `UNLOCKED_AGE_S`: its run may be alive.
  """
  removed = []
  for stage in folder.glob(f"{_STAGING_PREFIX}*"):
    if not stage.is_dir() or stage in _active:
      continue
    if not stage.name.startswith(f"{_STAGING_PREFIX}p"):
      with contextlib.suppress(OSError):
        if time.time() - stage.stat().st_mtime < UNLOCKED_AGE_S:
          continue
    try:
      fd = _try_lock(stage, os.O_RDONLY)
    except OSError:
      continue
    if fd is None:  # a live run's
      continue
    shutil.rmtree(stage, ignore_errors=True)
    os.close(fd)
    removed.append(stage)
  return removed


def abandon() -> None:
  """Removes this process's staging folders and releases its locks (an interrupted run):
  `out` stays as it was, unless a commit was under way (it is let finish)."""
  with _commit_lock:
    for path in list(_active):
      _release(path, _remove_any)


def _remove_any(path: Path) -> None:
  if path.is_dir():
    shutil.rmtree(path, ignore_errors=True)
  else:
    path.unlink()


@contextlib.contextmanager
def staged(out: Path | None):
  """Yields a staging folder; on success its files replace the run's files in `out`.

  `out` None: a temporary folder, removed afterwards (nothing is kept). On an exception the
  staging folder is removed and `out` is left as it was. ConfigError when another run
  holds `out`.
  """
  if out is None:
    with tempfile.TemporaryDirectory(prefix="tpgmm-run-") as tmp:
      yield Path(tmp)
    return
  out = check(out)
  base = out if out.is_dir() else _existing_ancestor(out)
  lock = _lock_out(out, base)
  try:
    for folder in {base, _existing_ancestor(out.parent)}:
      clean_leftovers(folder)
    stage = Path(tempfile.mkdtemp(prefix=f"{_STAGING_PREFIX}p{os.getpid()}-", dir=base))
    _active[stage] = _try_lock(stage, os.O_RDONLY)
    try:
      yield stage
    except BaseException:
      _release(stage, lambda p: shutil.rmtree(p, ignore_errors=True))
      raise
    with _commit_lock:
      if stage in _active:  # not abandoned meanwhile
        _commit(stage, out)
        _release(stage, lambda p: None)
  finally:
    _release(lock, os.unlink)


def _commit(stage: Path, out: Path) -> None:
  umask = os.umask(0)
  os.umask(umask)
  os.chmod(stage, 0o777 & ~umask)  # mkdtemp's 0700 would make the run folder private
  if out.is_dir():
    for old in stale(out):
      old.unlink()
    for new in stage.iterdir():
      os.replace(new, out / new.name)
    stage.rmdir()
    return
  out.parent.mkdir(parents=True, exist_ok=True)
  try:
    os.replace(stage, out)
  except OSError:  # another file system
    shutil.move(str(stage), str(out))
