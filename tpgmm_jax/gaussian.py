"""Multivariate normal log-densities by Cholesky factors, and small shared helpers.

Quadratic forms use triangular solves against the Cholesky factor, never a general inverse.
Inactive mixture components (weight exactly zero) get a log-weight of `-inf` through
`log_weights`, which is safe to differentiate. `check_mixture` validates a GMM / TP-GMM
argument before tracing.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import solve_triangular

from tpgmm_jax import _validate

# Full float32 accuracy in every matmul: on GPUs JAX's default lets float32 dots run in TF32
# (10-bit mantissa), too coarse for covariances (docs/runtime.md, "Matmul precision on GPUs").
HIGHEST = jax.lax.Precision.HIGHEST


def symmetrize(m: jax.Array) -> jax.Array:
  """(..., D, D) -> (..., D, D): `(m + m^T) / 2`."""
  return 0.5 * (m + jnp.swapaxes(m, -1, -2))


def log_normal_chol(x: jax.Array, mean: jax.Array, chol: jax.Array) -> jax.Array:
  """Log-density of `N(mean, L L^T)` at M points, by a triangular solve.

  Args:
    x: (M, D) points.
    mean: (D,) mean.
    chol: (D, D) lower Cholesky factor `L` of the covariance.

  Returns:
    (M,) log-densities.
  """
  d = mean.shape[-1]
  z = solve_triangular(chol, (x - mean).T, lower=True)  # (D, M)
  half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol)))
  return -0.5 * jnp.sum(z * z, axis=0) - half_logdet - 0.5 * d * math.log(2.0 * math.pi)


def log_weights(weights: jax.Array) -> jax.Array:
  """(K,) -> (K,): `log(weights)`, `-inf` where a weight is zero (gradient-safe)."""
  active = weights > 0
  safe = jnp.where(active, weights, jnp.ones_like(weights))
  return jnp.where(active, jnp.log(safe), -jnp.inf)


def as_float(x) -> jax.Array:
  """`jnp.asarray(x)`, cast to the default float dtype when not already floating."""
  x = jnp.asarray(x)
  if not jnp.issubdtype(x.dtype, jnp.floating):
    x = x.astype(jnp.result_type(float))
  return x


def check_mixture(name: str, model, shape: tuple) -> None:
  """Validates a `GMM` or `TPGMM` before tracing.

  Args:
    name: argument name used in messages.
    model: a `GMM` (shape `(K, D)`) or a `TPGMM` (shape `(K, P, D)`).
    shape: expected `means` shape, None for any size, e.g. `(None, P, D)`.

  Raises:
    ValueError: on shapes, non-finite values, negative weights, no active component or
      covariances that are not SPD (values only when concrete).
  """
  _validate.check_ndim(f"{name}.means", model.means, (len(shape),), _validate.shape_str(shape))
  _validate.check_shape(f"{name}.means", model.means, shape)
  k = model.means.shape[0]
  _validate.check_shape(f"{name}.weights", model.weights, (k,), "(K,)")
  d = model.means.shape[-1]
  _validate.check_shape(f"{name}.covs", model.covs, tuple(model.means.shape) + (d,))
  for field in ("weights", "means", "covs"):
    _validate.check_finite(f"{name}.{field}", getattr(model, field))
  if _validate.is_concrete(model.weights):
    w = np.asarray(model.weights)  # numpy: a concrete array closed over by a jit trace
    if bool(np.any(w < 0)) or not bool(np.any(w > 0)):
      raise ValueError(
          f"{name}.weights: expected non-negative weights with at least one positive, got {w}")
  _validate.check_spd(f"{name}.covs", model.covs)
