"""Statistics over a batch of rollouts: a mean and its bootstrap confidence interval.

The interval of a mean is the percentile bootstrap: the mean of `n` values drawn with
replacement from the valid ones, `N_BOOTSTRAP` times, and the `(1 -+ confidence) / 2`
quantiles of those means. Every resampled mean lies within [min, max] of the values, so the
interval of a non-negative metric (an error, an effort, a force) is never negative, as a
normal approximation `mean +- z s / sqrt(n)` can be for skewed values near zero. The draws
are seeded: the same values give the same interval.
"""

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
  v = valid_values(values, ok)
  n = v.size
  if n == 0:
    return float("nan"), float("nan"), float("nan"), 0
  mean = float(v.mean())
  if n == 1:
    return mean, float("nan"), float("nan"), 1
  rng = np.random.default_rng(seed)
  idx = rng.integers(0, n, size=(n_boot, n))
  # counts per resample (n_boot, n) @ values: one matrix product, not n_boot gathers
  counts = np.bincount((idx + n * np.arange(n_boot)[:, None]).ravel(),
                       minlength=n_boot * n).reshape(n_boot, n)
  means = counts @ v / n
  lo, hi = np.quantile(means, [(1 - confidence) / 2, (1 + confidence) / 2])
  return mean, float(min(lo, mean)), float(max(hi, mean)), n
