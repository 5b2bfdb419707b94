"""The cost of Eq. (18): the state weight Q_t from GMR's covariance, the input weight R_t.

  Q_t = Sigmahat_t^{-1}                   (`state_weight`: floor, coupling, inverse)
  R_t = blockdiag(R^u_t, R^v_t)           (R^u weighs the robot's input u, R^v the human's v)

R is built from unconstrained parameters, so that a gradient step on them always gives an
SPD R: `r_from_log_diag` (diagonal), `r_from_cholesky` (full), and R shaped over time,
`r_from_time_basis`: `log diag R_t = Phi(t) theta`, with `Phi` a Bernstein basis of the
normalized time (`bernstein_basis`), as the paper suggests ("R^u can be shaped over time
according to the safety level demanded by the task"). The Bernstein polynomials sum to 1
at every t, so equal rows of theta give a constant R exactly.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np

from tpgmm_jax import _validate
from tpgmm_jax.linalg import mm, spd_solve, sym


def default_cov_reg(dtype) -> float:
  """Relative covariance regularizer: 1e-12 (float64), 1e-6 (float32)."""
  return 1e-12 if jnp.finfo(dtype).bits >= 64 else 1e-6


def precision_from_covariance(covariance, reg=None):
  """`Q = Sigmahat^{-1}` (Eq. (18)) by a Cholesky solve, guarded against ill conditioning.

  The covariance is symmetrized and regularized, `Sigma + reg * (tr(Sigma) / n) I`, which
  bounds cond(Q) by `1 + n / reg` (about 1e13 in float64, 1e7 in float32 by default) and
  keeps the map smooth (an eigenvalue clip would give NaN gradients at repeated
  eigenvalues). The result is symmetrized.

  Args:
    covariance: (n, n) SPD covariance.
    reg: relative regularizer (>= 0); default `default_cov_reg(dtype)`.

  Returns:
    Q: (n, n).
  """
  cov = sym(jnp.asarray(covariance))
  n = cov.shape[-1]
  reg = default_cov_reg(cov.dtype) if reg is None else reg
  eye = jnp.eye(n, dtype=cov.dtype)
  cov = cov + (reg * jnp.trace(cov) / n) * eye
  return sym(spd_solve(cov, eye))


def floor_covariance(covariance, floor):
  """`Sigmahat + diag(floor)`: a measurement-resolution floor before `Q = Sigmahat^{-1}` (Eq. (18)).

  Eq. (18) weighs each tracking error by the inverse GMR covariance. Where the demonstrations
  are (nearly) noise-free -- the velocity while the arm is still, the tared wrist force before
  the grasp -- that covariance is only the EM regularizer, and Q (hence the gains) grows
  without a physical bound. Adding the variance of what the sensors can resolve (e.g. 1 cm,
  3 cm/s, 0.5 N: `floor = [1e-4, 1e-3, 0.25]`) bounds Q by `diag(1 / floor)` on every block
  (for SPD Sigmahat, `(Sigmahat + F)^{-1} < F^{-1}`). It is the covariance of the
  demonstrations as measured by sensors with independent noise of that variance, so it keeps
  Sigmahat's structure (an addition, not a clip: smooth, with finite gradients).

  Args:
    covariance: (..., n, n) covariance, n = 3 d (blocks x, xd, f).
    floor: (3,) variances per block [position m^2, velocity (m/s)^2, force N^2], or (n,) per
      dimension; every entry >= 0.

  Returns:
    (..., n, n) `covariance + diag(floor per dimension)`.

  Raises:
    ValueError: n not a multiple of 3, floor of the wrong length, or a negative (concrete)
      entry.
  """
  covariance = jnp.asarray(covariance)
  if covariance.ndim < 2 or covariance.shape[-1] != covariance.shape[-2]:
    raise ValueError(f"covariance: expected (..., n, n), got shape {covariance.shape}")
  n = covariance.shape[-1]
  if n % 3 != 0:
    raise ValueError(f"covariance: expected n = 3 d (blocks x, xd, f), got n = {n}")
  floor = jnp.asarray(floor, covariance.dtype)
  if floor.shape not in ((3,), (n,)):
    raise ValueError(f"floor: expected (3,) per block or ({n},) per dimension, got shape "
                     f"{floor.shape}")
  if _validate.is_concrete(floor) and not bool(np.all(np.asarray(floor) >= 0)):
    raise ValueError(f"floor: expected variances >= 0, got {np.asarray(floor)}")
  diag = jnp.repeat(floor, n // 3) if floor.shape == (3,) else floor
  return covariance + jnp.diag(diag)


def decouple_force(covariance):
  """(..., n, n) the covariance without its (x, xd)-f cross blocks ("passive" coupling).

  The kinematic block (x, xd) and the force block f keep their learned values; the
  correlations between them are set to 0, so `Q = Sigmahat^{-1}` has no force-motion terms.
  """
  covariance = jnp.asarray(covariance)
  n = covariance.shape[-1]
  if n % 3 != 0:
    raise ValueError(f"covariance: expected n = 3 d (blocks x, xd, f), got n = {n}")
  k = 2 * (n // 3)
  mask = np.ones((n, n), bool)
  mask[:k, k:] = mask[k:, :k] = False
  return jnp.where(mask, covariance, 0.0)


def r_from_log_diag(log_diag):
  """A diagonal SPD R from its log-diagonal: (m,) -> (m, m) `diag(exp(log_diag))`."""
  log_diag = jnp.asarray(log_diag)
  _validate.check_ndim("log_diag", log_diag, (1,), "(m,)")
  return jnp.diag(jnp.exp(log_diag))


def r_from_cholesky(params):
  """A full SPD R from unconstrained parameters: (m, m) -> (m, m) `L L^T`.

  `L = tril(params, -1) + diag(exp(diag(params)))`; the upper triangle of `params` is unused.
  Every real `params` gives an SPD R, and every SPD R has exactly one such `params`.
  """
  params = jnp.asarray(params)
  _validate.check_ndim("params", params, (2,), "(m, m)")
  _validate.check_square("params", params)
  low = jnp.tril(params, -1) + jnp.diag(jnp.exp(jnp.diagonal(params)))
  return mm(low, low.T)


def state_weight(covariance, *, cov_floor=None, coupling: str = "passive", cov_reg=None):
  """(T, n, n) `Q_t = Sigmahat_t^{-1}` (Eq. (18)) after the measurement floor
  (`floor_covariance`, None: none) and, for `coupling = "passive"`, without the
  (x, xd)-f cross-covariance (`decouple_force`; "full": the paper's Eq. (18) as it is).

  Args:
    covariance: (T, n, n) GMR covariance (n = 3 d). cov_reg: `precision_from_covariance`'s.
  """
  if cov_floor is not None:
    covariance = floor_covariance(covariance, cov_floor)
  if coupling == "passive":
    covariance = decouple_force(covariance)
  return jax.vmap(lambda c: precision_from_covariance(c, cov_reg))(covariance)


def r_blockdiag(r: float, ratio: float, shape) -> np.ndarray:
  """(2d, 2d) float64 `R = blockdiag(R^u, R^v)`, `R^u = r diag(shape)`, `R^v = ratio R^u`
  (Eq. (18); the paper's `R = 0.01 I` is r = 0.01, ratio = 1, shape = ones). numpy: a
  config's constant; callers cast it to their dtype."""
  diag = float(r) * np.asarray(shape, np.float64)
  if diag.ndim != 1 or not np.all(diag > 0) or not float(ratio) > 0:
    raise ValueError(f"r, ratio, shape: expected r > 0, ratio > 0 and a positive (d,) shape, "
                     f"got {r}, {ratio}, {np.asarray(shape).tolist()}")
  return np.diag(np.concatenate([diag, float(ratio) * diag]))


def bernstein_basis(times, n_basis: int) -> jax.Array:
  """(T, J) the Bernstein polynomials of degree J - 1 of the normalized time.

  `Phi[t, j] = C(J-1, j) s^j (1 - s)^(J-1-j)`, `s = (t - t_0) / (t_{T-1} - t_0)`: smooth,
  non-negative, summing to 1 at every t; J = 1 is the constant 1.

  Args:
    times: (T,) increasing times, s. n_basis: J >= 1.
  """
  if int(n_basis) < 1:
    raise ValueError(f"n_basis: expected J >= 1, got {n_basis}")
  times = jnp.asarray(times)
  _validate.check_ndim("times", times, (1,), "(T,)")
  span = times[-1] - times[0]
  s = jnp.clip((times - times[0]) / jnp.where(span > 0, span, 1.0), 0.0, 1.0)
  deg = int(n_basis) - 1
  j = np.arange(deg + 1)
  binom = jnp.asarray([math.comb(deg, int(k)) for k in j], times.dtype)
  return binom * s[:, None] ** j * (1.0 - s[:, None]) ** (deg - j)


def r_from_time_basis(theta, basis) -> jax.Array:
  """(T, m, m) diagonal `R_t = diag(exp(basis_t @ theta))`: R shaped over time.

  Args:
    theta: (J, m) log-weights per basis function. basis: (T, J), e.g. `bernstein_basis`.
      With a partition-of-unity basis, `theta = ones((J, 1)) * log_diag` gives the constant
      `diag(exp(log_diag))` at every step.
  """
  theta, basis = jnp.asarray(theta), jnp.asarray(basis)
  _validate.check_ndim("theta", theta, (2,), "(J, m)")
  _validate.check_shape("basis", basis, (basis.shape[0], theta.shape[0]), "(T, J)")
  log_diag = mm(basis, theta)
  return jax.vmap(jnp.diag)(jnp.exp(log_diag))
