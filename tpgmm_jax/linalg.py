"""Small dense linear algebra shared by the Riccati and gains modules.

Every product is at `Precision.HIGHEST` (on GPUs JAX's default runs float32 products in TF32,
which costs three digits: docs/runtime.md); SPD systems are solved through a Cholesky factor,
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


def spd_solve_unrolled(m, x, *, with_logdet: bool = False):
  """`M^{-1} x` for a small SPD M (n, n), x (n,) or (n, k), by a Cholesky factorization
  written out entry by entry (n static, a few at most: O(n^3) traced operations).

  The same factorization and triangular solves as `spd_solve`, as elementwise operations
  that XLA fuses (no LAPACK / cuSOLVER call): for tiny systems inside long sequential loops
  on a GPU, where each library call costs a kernel launch or more. A non-SPD M gives NaN.
  With `with_logdet`, also returns `log det M` (from the factor's diagonal).
  """
  n = m.shape[-1]
  m = sym(m)
  vec = x.ndim == 1
  xs = x[:, None] if vec else x
  low = [[None] * n for _ in range(n)]
  for j in range(n):
    d = jnp.sqrt(m[j, j] - sum((low[j][k] ** 2 for k in range(j)), jnp.zeros((), m.dtype)))
    low[j][j] = d
    for i in range(j + 1, n):
      low[i][j] = (m[i, j] - sum((low[i][k] * low[j][k] for k in range(j)),
                                 jnp.zeros((), m.dtype))) / d
  y = []
  for i in range(n):  # L y = x
    acc = xs[i]
    for k in range(i):
      acc = acc - low[i][k] * y[k]
    y.append(acc / low[i][i])
  z = [None] * n
  for i in reversed(range(n)):  # L^T z = y
    acc = y[i]
    for k in range(i + 1, n):
      acc = acc - low[k][i] * z[k]
    z[i] = acc / low[i][i]
  out = jnp.stack(z, axis=0)
  out = out[:, 0] if vec else out
  if with_logdet:
    return out, 2.0 * sum((jnp.log(low[i][i]) for i in range(n)), jnp.zeros((), m.dtype))
  return out
