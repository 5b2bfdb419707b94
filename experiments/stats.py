"""Statistics over a batch of rollouts: a mean and its bootstrap confidence interval.

The interval of a mean is the percentile bootstrap: the mean of `n` values drawn with
replacement from the valid ones, `N_BOOTSTRAP` times, and the `(1 -+ confidence) / 2`
quantiles of those means. Every resampled mean lies within [min, max] of the values, so the
interval of a non-negative metric (an error, an effort, a force) is never negative, as a
normal approximation `mean +- z s / sqrt(n)` can be for skewed values near zero. The draws
are seeded: the same values give the same interval.
"""

import functools

import numpy as np

N_BOOTSTRAP = 2000
METHOD = f"percentile bootstrap of the mean, {N_BOOTSTRAP} resamples (seeded)"


def valid_values(values, ok) -> np.ndarray:
  """values (B,) at `ok` (B,) bool and where finite, float64."""
  v = np.asarray(values, np.float64)
  return v[np.asarray(ok, bool) & np.isfinite(v)]


def bootstrap_interval(values, ok, confidence: float, *, n_boot: int = N_BOOTSTRAP,
                       seed: int = 0) -> tuple[float, float, float, int]:
  """(mean, lo, hi, n) over the valid values (`valid_values`); lo, hi NaN when n < 2."""
  return bootstrap_intervals(np.asarray(values)[None], np.asarray(ok)[None], confidence,
                             n_boot=n_boot, seed=seed)[0]


def bootstrap_intervals(values, ok, confidence: float, *, n_boot: int = N_BOOTSTRAP,
                        seed: int = 0) -> list[tuple[float, float, float, int]]:
  """`bootstrap_interval` of each row of values (M, B) with its ok (M, B), the same figures
  as one call per row: the rows with the same valid set share one matrix product."""
  v = np.asarray(values, np.float64)
  mask = np.asarray(ok, bool) & np.isfinite(v)
  groups: dict[bytes, list[int]] = {}
  for m in range(len(v)):
    groups.setdefault(mask[m].tobytes(), []).append(m)
  out: list = [None] * len(v)
  q = [(1 - confidence) / 2, (1 + confidence) / 2]
  for rows in groups.values():
    vals = v[rows][:, mask[rows[0]]]  # (r, n)
    n = vals.shape[1]
    means = vals.mean(axis=1) if n else np.full(len(rows), np.nan)
    if n < 2:
      for m, mean in zip(rows, means):
        out[m] = float(mean), float("nan"), float("nan"), n
      continue
    lo, hi = np.quantile(_resample_counts(n, n_boot, seed) @ vals.T / n, q, axis=0)
    for j, m in enumerate(rows):
      out[m] = (float(means[j]), float(min(lo[j], means[j])), float(max(hi[j], means[j])), n)
  return out


@functools.lru_cache(maxsize=4)
def _resample_counts(n: int, n_boot: int, seed: int) -> np.ndarray:
  """(n_boot, n) float64: how often each of n values is drawn in each resample (seeded).
  The same for every metric of the same n (a sweep's table asks for it hundreds of times):
  the means of the resamples are then one matrix product, not n_boot gathers."""
  idx = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
  counts = np.bincount((idx + n * np.arange(n_boot)[:, None]).ravel(),
                       minlength=n_boot * n).reshape(n_boot, n).astype(np.float64)
  counts.flags.writeable = False
  return counts
