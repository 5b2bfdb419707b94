"""The robot's model for control: the force-augmented double integrator of Eq. (16).

`zeta = [x; xd; f]` (n = 3 d), `nu = [u; v]` (2 d): `x' = xd`, `xd' = u + f`, `f' = v`
(a unit mass after gravity compensation, driven by the robot's command u and the sensed
force f, which the human changes at the rate v).
"""

import jax
import jax.numpy as jnp
import numpy as np

from tpgmm_jax import _validate

_HI = jax.lax.Precision.HIGHEST


def force_augmented_system(dim: int = 3, dtype=None) -> tuple[jax.Array, jax.Array]:
  """The continuous-time system `zeta' = A zeta + B nu` of Eq. (16).

  ```
  A = [[0, I, 0],      B = [[0, 0],
       [0, 0, I],           [I, 0],
       [0, 0, 0]]           [0, I]]
  ```
  `B1 = B[:, :d]` (u enters the acceleration), `B2 = B[:, d:]` (v drives the force).

  Args:
    dim: the spatial dimension d (3 in the paper, 2 for planar data, 1 for a line).
    dtype: the floating dtype of the result; default JAX's default float (float64 with
      `jax_enable_x64`, else float32).

  Returns:
    A: (n, n) and B: (n, 2 d), with n = 3 d.
  """
  if not isinstance(dim, (int, np.integer)) or isinstance(dim, bool) or dim < 1:
    raise ValueError(f"dim: expected a positive integer, got {dim!r}")
  d = int(dim)
  eye = np.eye(d)
  a = np.zeros((3 * d, 3 * d))
  a[:d, d:2 * d] = eye
  a[d:2 * d, 2 * d:] = eye
  b = np.zeros((3 * d, 2 * d))
  b[d:2 * d, :d] = eye
  b[2 * d:, d:] = eye
  dtype = jnp.asarray(0.0).dtype if dtype is None else dtype
  return jnp.asarray(a, dtype), jnp.asarray(b, dtype)


def discretize(a: jax.Array, b: jax.Array, dt) -> tuple[jax.Array, jax.Array]:
  """Exact zero-order-hold discretization of a system with a nilpotent A (`A^n = 0`).

  `A_d = expm(A dt) = sum_{k<n} (A dt)^k / k!` and
  `B_d = int_0^dt expm(A s) ds B = sum_{k<n} A^k dt^(k+1) / (k+1)! B`: both series end
  because A is nilpotent, so they are exact (for Eq. (16), `A^3 = 0`:
  `A_d = I + A dt + A^2 dt^2 / 2`, `B_d = (I dt + A dt^2 / 2 + A^2 dt^3 / 6) B`).
  Used by the finite-horizon recursion (docs/notation.md, "Finite horizon").

  Args:
    a: (n, n) nilpotent system matrix (checked when concrete).
    b: (n, m) input matrix.
    dt: scalar time step, seconds (> 0 when concrete).

  Returns:
    A_d: (n, n) and B_d: (n, m).
  """
  n = _validate.check_square("a", a)
  _validate.check_ndim("b", b, (2,), "(n, m)")
  _validate.check_shape("b", b, (n, None), "(n, m)")
  if np.ndim(dt) != 0:
    raise ValueError(f"dt: expected a scalar, got shape {np.shape(dt)}")
  if _validate.is_concrete(dt) and not float(dt) > 0:
    raise ValueError(f"dt: expected a positive time step, got {float(dt)}")
  if _validate.is_concrete(a):
    arr = np.asarray(a, np.float64)
    scale = max(1.0, float(np.max(np.abs(arr)))) ** n
    if np.max(np.abs(np.linalg.matrix_power(arr, n))) > 1e-8 * scale:
      raise ValueError("a: expected a nilpotent matrix (A^n = 0) for the exact series")
  a = jnp.asarray(a)
  dtype = jnp.result_type(a, b, dt)
  a = a.astype(dtype)
  b = jnp.asarray(b, dtype)
  dt = jnp.asarray(dt, dtype)
  eye = jnp.eye(n, dtype=dtype)
  ad = jnp.zeros_like(a)
  phi = jnp.zeros_like(a)  # int_0^dt expm(A s) ds
  power = eye  # (A dt)^k / k!
  for k in range(n):
    ad = ad + power
    phi = phi + power * dt / (k + 1)
    power = jnp.matmul(power, a, precision=_HI) * dt / (k + 1)
  return ad, jnp.matmul(phi, b, precision=_HI)
