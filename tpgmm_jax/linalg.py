"""Small dense linear algebra shared by the Riccati and gains modules.

Every product is at `Precision.HIGHEST` (on GPUs JAX's default runs float32 products in TF32,
which costs three digits: shared/STACK.md); SPD systems are solved through a Cholesky factor,
never an inverse.
"""

import jax
import jax.numpy as jnp

HIGHEST = jax.lax.Precision.HIGHEST


def mm(a, b):
  """Matrix product at full precision (`Precision.HIGHEST`)."""
  return jnp.matmul(a, b, precision=HIGHEST)


def sym(x):
  """`(x + x^T) / 2` over the last two axes."""
  return 0.5 * (x + jnp.swapaxes(x, -1, -2))


def spd_solve(m, x):
  """`M^{-1} x` for a symmetric positive definite M (n, n), x (n,) or (n, k).

  One Cholesky factorization of `sym(M)` and two triangular solves
  (`jax.scipy.linalg.cho_solve`).
  """
  return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(sym(m), lower=True), x)
