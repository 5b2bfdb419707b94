"""Task frames and the demonstrations seen from them (Section IV, Section VI-A).

`task_frames` builds the frames `{b_j, A_j}` of the paper's datapoint `xi = [t; x; xd; f]`;
`to_frames` observes the demonstrations from them: `X_t^(j) = A_{t,j}^{-1} (xi_t - b_{t,j})`.
"""

import jax
import jax.numpy as jnp

from tpgmm_jax import _validate


def to_frames(data: jax.Array, A: jax.Array, b: jax.Array) -> jax.Array:
  """Observes every demonstration from each of its P frames (Section IV, docs/notation.md).

  `X_t^(j) = A_j^{-1} (xi_t - b_j)`, computed by a linear solve: `A` need not be orthonormal,
  only invertible. Frames may be fixed per demonstration or vary with time.

  Args:
    data: (N, T, D) demonstrations `xi`.
    A: (N, P, D, D) frame bases per demonstration, or (N, T, P, D, D) per time step.
    b: (N, P, D) frame origins per demonstration, or (N, T, P, D) per time step.

  Returns:
    (N, T, P, D) local observations `X`, in the dtype of `data` (float).

  Raises:
    ValueError: on wrong ranks or shapes, non-finite values, or a singular `A` (concrete
      inputs only for the value checks).
  """
  _validate.check_ndim("data", data, (3,), "(N, T, D)")
  n, t, d = data.shape
  rank_a = _validate.check_ndim("A", A, (4, 5), "(N, P, D, D) or (N, T, P, D, D)")
  p = A.shape[-3]
  if rank_a == 4:
    _validate.check_shape("A", A, (n, p, d, d), "(N, P, D, D)")
  else:
    _validate.check_shape("A", A, (n, t, p, d, d), "(N, T, P, D, D)")
  rank_b = _validate.check_ndim("b", b, (3, 4), "(N, P, D) or (N, T, P, D)")
  if rank_b == 3:
    _validate.check_shape("b", b, (n, p, d), "(N, P, D)")
  else:
    _validate.check_shape("b", b, (n, t, p, d), "(N, T, P, D)")
  _validate.check_finite("data", data)
  _validate.check_finite("A", A)
  _validate.check_finite("b", b)
  _validate.check_invertible("A", A)

  data = jnp.asarray(data)
  if not jnp.issubdtype(data.dtype, jnp.floating):
    data = data.astype(jnp.result_type(float))
  A = jnp.asarray(A, data.dtype)
  b = jnp.asarray(b, data.dtype)
  if rank_b == 3:
    b = b[:, None]  # (N, 1, P, D), broadcast over time
  rhs = data[:, :, None, :] - b  # (N, T, P, D)
  if rank_a == 4:
    # One factorization per frame, T right-hand sides: (N, P, D, D) \ (N, P, D, T).
    out = jnp.linalg.solve(A, jnp.transpose(rhs, (0, 2, 3, 1)))
    return jnp.transpose(out, (0, 3, 1, 2))
  return jnp.linalg.solve(A, rhs[..., None])[..., 0]


def task_frames(origins: jax.Array, rotations: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Builds the frames of Section VI-A for P objects located at `origins` with `rotations`.

  `b_j = [0; x_j; 0_{2d}]` and `A_j = blockdiag(1, R_j, R_j, R_j)`: time is not moved;
  position is rotated and translated; velocity and force are rotated only.

  Args:
    origins: (P, d) frame origins `x_j` (d = 3 for the paper, 2 for planar data).
    rotations: (P, d, d) frame orientations `R_j`.

  Returns:
    A: (P, D, D) and b: (P, D), with D = 1 + 3 d. Vmap for time-varying or batched frames.
  """
  _validate.check_ndim("origins", origins, (2,), "(P, d)")
  p, d = origins.shape
  _validate.check_shape("rotations", rotations, (p, d, d), "(P, d, d)")
  _validate.check_finite("origins", origins)
  _validate.check_finite("rotations", rotations)
  origins = jnp.asarray(origins)
  rotations = jnp.asarray(rotations, dtype=origins.dtype)
  dim = 1 + 3 * d
  a = jnp.zeros((p, dim, dim), origins.dtype).at[:, 0, 0].set(1.0)
  for k in range(3):
    s = slice(1 + k * d, 1 + (k + 1) * d)
    a = a.at[:, s, s].set(rotations)
  b = jnp.zeros((p, dim), origins.dtype).at[:, 1:1 + d].set(origins)
  return a, b
