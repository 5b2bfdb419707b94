"""Initial TP-GMMs: k-means on the frame-stacked datapoints, or equal time slices (Section IV).

Both give hard assignments shared by all frames, turned into a model by the M-step (weights
from the counts, local means and covariances per frame, plus `reg * I`).

K sweeps: `n_components` is the static number of components K (array sizes); `n_active <= K`
(an int or a traced scalar) is how many are used. Components `i >= n_active` get weight zero,
mean zero and identity covariance, and EM keeps them that way. The first `n_active`
components equal those of a call with `n_components = n_active`, so
`jax.vmap(lambda k: init_kmeans(key, X, K, reg=r, n_active=k))(ks)` followed by a vmapped
`fit` reproduces separate fits for every K in one compiled program.
"""

import jax
import jax.numpy as jnp

from tpgmm_jax import _validate
from tpgmm_jax.em import m_step, stack_observations
from tpgmm_jax.gaussian import HIGHEST
from tpgmm_jax.types import TPGMM


def _check_init_args(X, n_components, n_active, reg) -> jax.Array:
  m = X.shape[0]
  if not isinstance(n_components, int) or isinstance(n_components, bool) or n_components < 1:
    raise ValueError(f"n_components: expected a static int >= 1, got {n_components!r}")
  if n_components > m:
    raise ValueError(
        f"n_components: K = {n_components} exceeds the M = {m} datapoints of X")
  _validate.check_finite("X", X)
  if _validate.is_concrete(reg) and not float(reg) >= 0:
    raise ValueError(f"reg: expected a non-negative number, got {reg!r}")
  if n_active is None:
    return jnp.asarray(n_components)
  _validate.check_shape("n_active", n_active, (), "a scalar")
  if _validate.is_concrete(n_active) and not 1 <= int(n_active) <= n_components:
    raise ValueError(f"n_active: expected an int in [1, {n_components}], got {n_active!r}")
  return jnp.asarray(n_active)


def _kmeans_pp(key: jax.Array, Y: jax.Array, k: int) -> jax.Array:
  """k-means++ seeding: (M, F) points -> (K, F) centroids.

  Draw i uses the uniform number of `fold_in(key, i)` (inverse-CDF sampling with probability
  proportional to the squared distance to the nearest centroid so far), so the first k
  centroids do not depend on K.
  """
  m = Y.shape[0]
  u = jax.vmap(lambda i: jax.random.uniform(jax.random.fold_in(key, i), dtype=Y.dtype))(
      jnp.arange(k))
  first = Y[jnp.minimum((u[0] * m).astype(jnp.int32), m - 1)]
  centroids = jnp.zeros((k,) + Y.shape[1:], Y.dtype).at[0].set(first)
  min_d2 = jnp.sum((Y - first) ** 2, axis=1)

  def pick(i, carry):
    centroids, min_d2 = carry
    cdf = jnp.cumsum(min_d2)
    # All points on a centroid already (cdf[-1] == 0): fall back to a uniform pick.
    idx = jnp.where(cdf[-1] > 0, jnp.searchsorted(cdf, u[i] * cdf[-1], side="right"),
                    (u[i] * m).astype(jnp.int32))
    c = Y[jnp.minimum(idx, m - 1)]
    return centroids.at[i].set(c), jnp.minimum(min_d2, jnp.sum((Y - c) ** 2, axis=1))

  centroids, _ = jax.lax.fori_loop(1, k, pick, (centroids, min_d2))
  return centroids


def _lloyd(Y: jax.Array, centroids: jax.Array, active: jax.Array, max_iter: int) -> jax.Array:
  """Lloyd iterations over the active centroids until assignments settle: (M,) labels."""
  k = centroids.shape[0]

  def assign(c):
    d2 = jnp.sum((Y[:, None, :] - c[None]) ** 2, axis=-1)  # (M, K)
    return jnp.argmin(jnp.where(active, d2, jnp.inf), axis=1)

  def body(state):
    it, c, labels, _ = state
    onehot = jax.nn.one_hot(labels, k, dtype=Y.dtype)
    counts = onehot.sum(axis=0)
    sums = jnp.matmul(onehot.T, Y, precision=HIGHEST)
    c = jnp.where((counts > 0)[:, None], sums / jnp.maximum(counts, 1)[:, None], c)
    new = assign(c)
    return it + 1, c, new, jnp.any(new != labels)

  def cond(state):
    it, _, _, changed = state
    return changed & (it < max_iter)

  labels = assign(centroids)
  _, _, labels, _ = jax.lax.while_loop(cond, body, (0, centroids, labels, jnp.asarray(True)))
  return labels


def init_kmeans(key: jax.Array, X: jax.Array, n_components: int, *, reg=1e-6, n_active=None,
                max_iter: int = 100) -> TPGMM:
  """k-means initialization on the stacked P*D vector, one assignment for all frames.

  k-means++ seeding then Lloyd iterations (at most `max_iter`, stopping once the assignments
  no longer change), then one M-step on the hard assignments.

  Args:
    key: PRNG key.
    X: (N, T, P, D) local observations, or (M, P, D) datapoints.
    n_components: static K (<= M), the model's number of components.
    reg: () non-negative ridge added to every covariance.
    n_active: () int in [1, K], the number of components used (default K); may be traced.
    max_iter: static bound on Lloyd iterations.

  Returns:
    TP-GMM with weights (K,), means (K, P, D), covs (K, P, D, D), zero weight for
    components `>= n_active`.

  Raises:
    ValueError: bad rank, K > M, non-finite X, n_active outside [1, K], reg < 0.
  """
  X = stack_observations(X)
  n_active = _check_init_args(X, n_components, n_active, reg)
  Y = X.reshape(X.shape[0], -1)
  active = jnp.arange(n_components) < n_active
  labels = _lloyd(Y, _kmeans_pp(key, Y, n_components), active, max_iter)
  return m_step(X, jax.nn.one_hot(labels, n_components, dtype=X.dtype), reg=reg)


def init_time_slices(X: jax.Array, n_components: int, *, reg=1e-6, n_active=None) -> TPGMM:
  """Initialization by `n_active` equal bins of dim 0 (time) as seen from frame 0.

  Bins span `[min t, max t]`; the last sample falls in the last bin. With the paper's frames
  time is not moved, so frame 0's dim 0 is the time itself.

  Args:
    X: (N, T, P, D) local observations, or (M, P, D) datapoints.
    n_components: static K (<= M).
    reg: () non-negative ridge added to every covariance.
    n_active: () int in [1, K], the number of bins (default K); may be traced.

  Returns:
    TP-GMM with weights (K,), means (K, P, D), covs (K, P, D, D); zero weight for
    components `>= n_active` (and for bins that hold no sample).

  Raises:
    ValueError: bad rank, K > M, non-finite X, n_active outside [1, K], reg < 0.
  """
  X = stack_observations(X)
  n_active = _check_init_args(X, n_components, n_active, reg)
  t = X[:, 0, 0]
  t0, t1 = jnp.min(t), jnp.max(t)
  span = jnp.where(t1 > t0, t1 - t0, jnp.ones_like(t1))
  k = n_active.astype(X.dtype)
  labels = jnp.clip(jnp.floor((t - t0) / span * k).astype(jnp.int32), 0, n_active - 1)
  return m_step(X, jax.nn.one_hot(labels, n_components, dtype=X.dtype), reg=reg)
