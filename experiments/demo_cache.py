"""The simulated teacher's demonstrations, cached on disk per config and code version.

Simulating the teacher compiles and runs an MJX program (about 13-25 s on a 2-core CPU for
the quickstart); the same config, seed and code give the same demonstrations, so they are
kept in `TPGMM_DEMO_CACHE` (default `~/.cache/tpgmm-jax/demos`; `off` disables) under a
content hash of:
  - the config's sections the teacher reads: `[demos]`, `[rollout]` (the robot and its
    simulation), `experiment.dtype` and `experiment.fast_compile`;
  - the PRNG key's data;
  - the source of `sims/`, `tpgmm_jax/`, `experiments/data.py` and
    `experiments/plausibility.py`, and the jax, jaxlib and mujoco versions (any edit there is
    a new entry).
An entry is one pickle of `Demos` with numpy leaves, written atomically; an unreadable entry
is recomputed and rewritten.
"""

import dataclasses
import hashlib
import importlib.metadata
import os
import pickle
import tempfile
from pathlib import Path

import jax
import numpy as np

_ROOT = Path(__file__).resolve().parents[1]
_SOURCES = ("sims", "tpgmm_jax", "experiments/data.py", "experiments/plausibility.py")
_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx")
_code_hash = None


def cache_dir() -> Path | None:
  """The cache folder, or None when `TPGMM_DEMO_CACHE` is `off` (or `0`, or empty)."""
  value = os.environ.get("TPGMM_DEMO_CACHE",
                         str(Path.home() / ".cache" / "tpgmm-jax" / "demos"))
  return None if value.strip().lower() in ("off", "0", "") else Path(value)


def code_version() -> str:
  """Hash of the teacher's source files and the versions of the packages it runs on."""
  global _code_hash
  if _code_hash is None:
    h = hashlib.sha256()
    for name in _SOURCES:
      path = _ROOT / name
      files = (sorted(path.rglob("*.py")) + sorted(path.rglob("*.xml")) if path.is_dir()
               else [path])
      for f in files:
        h.update(str(f.relative_to(_ROOT)).encode())
        h.update(f.read_bytes())
    for pkg in _PACKAGES:
      try:
        h.update(f"{pkg}={importlib.metadata.version(pkg)}".encode())
      except importlib.metadata.PackageNotFoundError:
        h.update(f"{pkg}=none".encode())
    _code_hash = h.hexdigest()
  return _code_hash


def entry_key(config, key) -> str:
  """The content hash naming a config's (and key's) demonstrations."""
  h = hashlib.sha256()
  sections = {"demos": dataclasses.asdict(config.demos),
              "rollout": dataclasses.asdict(config.rollout),
              "dtype": config.experiment.dtype, "fast_compile": config.experiment.fast_compile}
  h.update(repr(sorted(sections.items())).encode())
  h.update(np.asarray(jax.random.key_data(key)).tobytes())
  h.update(code_version().encode())
  return h.hexdigest()[:32]


def has(config, key) -> bool:
  """Whether the cache holds this config's (and key's) demonstrations."""
  folder = cache_dir()
  return folder is not None and (folder / f"{entry_key(config, key)}.pkl").is_file()


def cached(config, key, compute):
  """`compute()`'s Demos for this config and key, from the cache when there (module
  docstring); computed and stored otherwise."""
  folder = cache_dir()
  if folder is None:
    return compute()
  path = folder / f"{entry_key(config, key)}.pkl"
  if path.is_file():
    try:
      with open(path, "rb") as f:
        return pickle.load(f)
    except Exception:  # a truncated or stale entry: recompute it
      pass
  # jax arrays as numpy (pickled without a device); other leaves as they are. The same object
  # is returned on a miss as is later loaded on a hit.
  demos = jax.tree.map(lambda x: np.asarray(x) if isinstance(x, jax.Array) else x, compute())
  folder.mkdir(parents=True, exist_ok=True)
  fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
  with os.fdopen(fd, "wb") as f:
    pickle.dump(demos, f, protocol=pickle.HIGHEST_PROTOCOL)
  os.replace(tmp, path)
  return demos
