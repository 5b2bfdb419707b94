"""Demonstrations: from the simulated teacher (`sims`) or from an `.npz` the user recorded.

An `.npz` holds `data` (N, T, D): datapoints `xi_t = [t; x; xd; f]` (D = 1 + 3 d, time first,
non-decreasing), and the task frames as `tpgmm_jax.to_frames` takes them: `A` (N, P, D, D) or
(N, T, P, D, D) and `b` (N, P, D) or (N, T, P, D). Every problem is a `ConfigError` naming
`demos.path` and what was expected, before anything is computed.
"""

from pathlib import Path

import numpy as np

from experiments import compiling, demo_cache, plausibility
from experiments.config import Config, ConfigError
from sims import demos as sims_demos, robots

MIN_STEPS = 5  # a demonstration of fewer samples is rejected (no trajectory to learn)


Demos = sims_demos.Demos  # the one type of demonstrations (`sims.Demos`)


def _fail(key: str, what: str):
  raise ConfigError(f"{key}: {what}")


def validate(data, A, b, key: str = "demos.path") -> Demos:
  """Checks shapes, finiteness, time and invertibility; returns float64 `Demos`."""
  arrays = {}
  for name, value in (("data", data), ("A", A), ("b", b)):
    arr = np.asarray(value)
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
      _fail(key, f"'{name}' must hold real numbers, got dtype {arr.dtype}")
    arrays[name] = arr.astype(np.float64)
  data, A, b = arrays["data"], arrays["A"], arrays["b"]
  if data.ndim != 3:
    _fail(key, f"'data' must be (N, T, D), got shape {data.shape}")
  n, t, dim = data.shape
  if n < 1 or t < MIN_STEPS:
    _fail(key, f"'data' needs N >= 1 demos of T >= {MIN_STEPS} steps, got shape {data.shape}")
  if dim < 4 or (dim - 1) % 3:
    _fail(key, f"'data' last dimension D must be 1 + 3 d ([t; x; xd; f]), got D = {dim}")
  if A.ndim not in (4, 5) or A.shape[:1] != (n,) or A.shape[-2:] != (dim, dim) or (
      A.ndim == 5 and A.shape[1] != t):
    _fail(key, f"'A' must be (N, P, D, D) or (N, T, P, D, D) = ({n}, P, {dim}, {dim}) or "
          f"({n}, {t}, P, {dim}, {dim}), got shape {A.shape}")
  p = A.shape[-3]
  want_b = (n, p, dim) if A.ndim == 4 else (n, t, p, dim)
  if b.shape != want_b:
    _fail(key, f"'b' must be {want_b} to match 'A' {A.shape}, got shape {b.shape}")
  for name, arr in (("data", data), ("A", A), ("b", b)):
    if not np.all(np.isfinite(arr)):
      _fail(key, f"'{name}' has {np.size(arr) - np.isfinite(arr).sum()} non-finite values")
  if np.any(np.diff(data[..., 0], axis=1) < 0):
    _fail(key, "'data[..., 0]' (time) must be non-decreasing along T")
  span = data[:, -1, 0] - data[:, 0, 0]
  if np.any(span <= 0):
    _fail(key, f"'data[..., 0]' (time) is constant in demonstration {int(np.argmax(span <= 0))} "
          f"(the first column must be the time, s)")
  cond = np.linalg.cond(A.reshape(-1, dim, dim))
  if not np.all(cond < 1e12):
    _fail(key, f"'A' has singular frames (condition number {np.max(cond):.3g})")
  return Demos(data=data, A=A, b=b)


def from_npz(path: str) -> Demos:
  """Loads and validates an `.npz` with `data`, `A`, `b`."""
  file = Path(path)
  if not file.is_file():
    _fail("demos.path", f"no such file {str(file)!r}")
  try:
    with np.load(file, allow_pickle=False) as npz:
      missing = [k for k in ("data", "A", "b") if k not in npz.files]
      if missing:
        _fail("demos.path", f"{str(file)!r} lacks {', '.join(missing)} (has "
              f"{', '.join(npz.files) or 'nothing'})")
      demos = validate(npz["data"], npz["A"], npz["b"])
  except ConfigError:
    raise
  except Exception as e:  # zip / pickle / format errors of a file that is not an npz
    _fail("demos.path", f"cannot read {str(file)!r} as .npz ({type(e).__name__}: {e})")
  return demos


def from_sim(config: Config, key, env) -> Demos:
  """Runs the simulated teacher (`sims.demos.generate_demos`) on `env` (a `sims.Env`) with
  the config's sizes.

  Demonstrations that went unstable in the simulation are dropped (counted in
  `Demos.n_dropped`); none left is an error.
  """
  if not robots.of(env).TEACHER:
    raise ConfigError(f"demos.source: the simulated teacher drives the arms; robot "
                      f"{config.rollout.robot!r} takes recorded demonstrations (demos.source = npz)")
  c = config.demos
  options = compiling.compiler_options(config.experiment.fast_compile)
  try:
    out = sims_demos.generate_demos(env, key, c.n_demos, n_samples=c.n_steps,
                                   duration=c.duration, variability=_variability(c),
                                   compiler_options=options)
  except ValueError as e:
    raise ConfigError(f"demos: {e}") from None
  ok = np.asarray(out.finite, bool)
  if not ok.any():
    raise ConfigError(f"demos: all {len(ok)} simulated demonstrations went unstable")
  kept = out.select(ok)  # numpy; n_dropped counts the unstable ones
  validate(kept.data, kept.A, kept.b, key="demos")
  plausibility.check(kept, config.rollout.robot, key="demos")
  return kept._replace(data=_f64(kept.data), A=_f64(kept.A), b=_f64(kept.b))


def planned(config: Config, key, env) -> Demos:
  """The simulated teacher's planned demonstrations (`sims.demos.planned_demos`) for the
  config's sizes: what `from_sim` returns the shapes of (float64 data), not a measurement."""
  c = config.demos
  out = sims_demos.planned_demos(env, key, c.n_demos, n_samples=c.n_steps, duration=c.duration,
                                 variability=_variability(c)).select(np.ones(c.n_demos, bool))
  return out._replace(data=_f64(out.data), A=_f64(out.A), b=_f64(out.b))


def _variability(c) -> sims_demos.Variability:
  """The teacher's sources of variability (`sims.demos.Variability`), from the [demos] keys
  of the same names where the config has them."""
  return sims_demos.Variability.from_keys(
      {k: getattr(c, k) for k in sims_demos.Variability._fields if hasattr(c, k)})


def _f64(a) -> np.ndarray:
  return np.asarray(a, np.float64)


def load_demos(config: Config, key, env) -> Demos:
  """The demonstrations the config asks for; `key` (a PRNG key) seeds the simulated teacher
  on `env` (the run's `sims.Env`, `pipeline.Context.env`)."""
  if config.demos.source == "npz":
    return from_npz(config.demos.path)
  return demo_cache.cached(config, key, lambda: from_sim(config, key, env))
