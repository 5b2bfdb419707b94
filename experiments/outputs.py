"""A run's output folder: checked before anything runs, written whole or not at all.

A run writes into a staging folder beside (or inside) its `--out` and moves it into place
only when it finished: an error after setup leaves no half-written folder. A reused `--out`
is cleaned of the files this tool writes (`OUTPUT_PATTERNS`: stale figures of an earlier
seed do not sit beside new metrics); other files in it are left alone.
"""

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from experiments.config import ConfigError

# What a run may write into its folder (and so what a reused folder is cleaned of).
OUTPUT_PATTERNS = ("config.toml", "metrics.json", "recording.rrd", "demos.npz", "model.npz",
                   "sweep.csv", "fig*.png")
_STAGING_PREFIX = ".tpgmm-staging-"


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
    os.rmdir(tempfile.mkdtemp(prefix=_STAGING_PREFIX, dir=base))
  except OSError as e:
    raise ConfigError(f"--out: {str(out)!r} is not writable ({e.strerror} in "
                      f"{str(base)!r})") from None
  return out


def stale(out: Path) -> list[Path]:
  """The files of an earlier run in `out` (those matching `OUTPUT_PATTERNS`)."""
  if not out.is_dir():
    return []
  return sorted({p for pattern in OUTPUT_PATTERNS for p in out.glob(pattern) if p.is_file()})


@contextlib.contextmanager
def staged(out: Path | None):
  """Yields a staging folder; on success its files replace the run's files in `out`.

  `out` None: a temporary folder, removed afterwards (nothing is kept). On an exception the
  staging folder is removed and `out` is left as it was.
  """
  if out is None:
    with tempfile.TemporaryDirectory(prefix="tpgmm-run-") as tmp:
      yield Path(tmp)
    return
  out = check(out)
  base = out if out.is_dir() else _existing_ancestor(out)
  stage = Path(tempfile.mkdtemp(prefix=_STAGING_PREFIX, dir=base))
  try:
    yield stage
  except BaseException:
    shutil.rmtree(stage, ignore_errors=True)
    raise
  _commit(stage, out)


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
