"""Gaussian mixture regression, Eqs. (9)-(15): the output dims given the input dims.

With the blocks `mu_i = [mu_i^I; mu_i^O]`, `Sigma_i = [[Sigma_i^I, Sigma_i^IO],
[Sigma_i^OI, Sigma_i^O]]`:
  Eq. (13) `gamma_i = pi_i N(x | mu_i^I, Sigma_i^I) / sum_k pi_k N(x | mu_k^I, Sigma_k^I)`,
  Eq. (11) `muhat_i = mu_i^O + Sigma_i^OI (Sigma_i^I)^{-1} (x - mu_i^I)`,
  Eq. (12) `Sigmahat_i = Sigma_i^O - Sigma_i^OI (Sigma_i^I)^{-1} Sigma_i^IO`,
  Eq. (14) `muhat = sum_i gamma_i muhat_i`,
  Eq. (15) `Sigmahat = sum_i gamma_i (Sigmahat_i + muhat_i muhat_i^T) - muhat muhat^T`
(the full covariance of the mixture, not only its within-component part). `gamma` is computed
in log space; `(Sigma_i^I)^{-1}` is never formed (Cholesky solves).
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_solve

from tpgmm_jax import _validate
from tpgmm_jax.gaussian import (HIGHEST, as_float, check_mixture, log_normal_chol, log_weights,
                                symmetrize)
from tpgmm_jax.types import GMM


def _as_dims(name: str, dims, d: int) -> tuple[int, ...]:
  try:
    dims = tuple(int(i) for i in dims)
  except (TypeError, ValueError):
    raise ValueError(f"{name}: expected a sequence of ints in [0, {d}), got {dims!r}") from None
  if not dims or any(not 0 <= i < d for i in dims) or len(set(dims)) != len(dims):
    raise ValueError(f"{name}: expected distinct ints in [0, {d}), got {dims!r}")
  return dims


def _check_dims(in_dims, out_dims, d: int) -> tuple[tuple[int, ...], tuple[int, ...]]:
  in_dims, out_dims = _as_dims("in_dims", in_dims, d), _as_dims("out_dims", out_dims, d)
  if set(in_dims) & set(out_dims):
    raise ValueError(f"out_dims: expected dims disjoint from in_dims {in_dims}, got {out_dims}")
  return in_dims, out_dims


def _conditional(mean, cov, x_in, in_dims, out_dims):
  """One component: Eqs. (11), (12) and its input log-density for Eq. (13)."""
  ii, oo = np.asarray(in_dims), np.asarray(out_dims)
  s_ii = cov[np.ix_(ii, ii)]
  s_oi = cov[np.ix_(oo, ii)]
  s_oo = cov[np.ix_(oo, oo)]
  chol = jnp.linalg.cholesky(s_ii)
  diff = x_in - mean[ii]
  mu = mean[oo] + jnp.matmul(s_oi, cho_solve((chol, True), diff), precision=HIGHEST)  # Eq. (11)
  sigma = symmetrize(
      s_oo - jnp.matmul(s_oi, cho_solve((chol, True), s_oi.T), precision=HIGHEST))  # Eq. (12)
  return mu, sigma, log_normal_chol(x_in[None], mean[ii], chol)[0]


def gmr(gmm: GMM, x_in: jax.Array, in_dims: Sequence[int],
        out_dims: Sequence[int]) -> tuple[jax.Array, jax.Array]:
  """Conditional mean and full covariance of the output dims at one input, Eqs. (10)-(15).

  Differentiable in the GMM parameters (hence in the frames A, b through `product`). Vmap
  over inputs, or use `gmr_trajectory`.

  Args:
    gmm: GMM with K components in D dims.
    x_in: (I,) input values, I = len(in_dims).
    in_dims: static input dims I (e.g. (0,) for time).
    out_dims: static output dims O, disjoint from in_dims.

  Returns:
    mean: (O,) `muhat`, Eq. (14).
    cov: (O, O) `Sigmahat`, Eq. (15).

  Raises:
    ValueError: on dims out of range or overlapping, shapes, or an invalid GMM.
  """
  _validate.check_ndim("gmm.means", gmm.means, (2,), "(K, D)")
  d = gmm.means.shape[1]
  check_mixture("gmm", gmm, (None, d))
  in_dims, out_dims = _check_dims(in_dims, out_dims, d)
  _validate.check_shape("x_in", x_in, (len(in_dims),), "(I,) with I = len(in_dims)")
  _validate.check_finite("x_in", x_in)
  return _gmr(gmm, x_in, in_dims, out_dims)


def responsibilities(weights, input_log_densities):
  """Eq. (13): `gamma_i = pi_i N(x | mu_i^I, Sigma_i^I) / sum_k pi_k N(x | mu_k^I, Sigma_k^I)`
  from the weights (K,) and the components' input log-densities (K,), in the log domain."""
  return jax.nn.softmax(log_weights(weights) + input_log_densities)


def _gmr(gmm, x_in, in_dims, out_dims):
  dtype = gmm.means.dtype
  x_in = jnp.asarray(x_in, dtype)
  conditional = lambda mean, cov: _conditional(mean, cov, x_in, in_dims, out_dims)
  mus, sigmas, logp = jax.vmap(conditional)(gmm.means, gmm.covs)
  gamma = responsibilities(gmm.weights, logp)  # Eq. (13)
  mean = jnp.matmul(gamma, mus, precision=HIGHEST)  # Eq. (14)
  second = jnp.einsum("k,kij->ij", gamma, sigmas + mus[:, :, None] * mus[:, None, :],
                      precision=HIGHEST)
  return mean, symmetrize(second - jnp.outer(mean, mean))  # Eq. (15)


def _check_trajectory(gmm: GMM, in_dims, out_dims):
  """The GMM checked and the dims resolved (out_dims None: every dim not in in_dims)."""
  _validate.check_ndim("gmm.means", gmm.means, (2,), "(K, D)")
  d = gmm.means.shape[1]
  check_mixture("gmm", gmm, (None, d))
  if out_dims is None:
    out_dims = tuple(i for i in range(d) if i not in _as_dims("in_dims", in_dims, d))
  return _check_dims(in_dims, out_dims, d)


def gmr_trajectory(gmm: GMM, times: jax.Array, in_dims: Sequence[int] = (0,),
                   out_dims: Sequence[int] | None = None) -> tuple[jax.Array, jax.Array]:
  """GMR along a sequence of inputs (the paper's time-driven reproduction, Eqs. (10)-(15)).

  Args:
    gmm: GMM with K components in D dims (e.g. from `product`).
    times: (T,) inputs when len(in_dims) == 1, or (T, I).
    in_dims: static input dims, default (0,) (time).
    out_dims: static output dims, default all dims not in in_dims.

  Returns:
    means: (T, O) and covs: (T, O, O).

  Raises:
    ValueError: as `gmr`, and on a `times` shape other than (T,) / (T, I).
  """
  in_dims, out_dims = _check_trajectory(gmm, in_dims, out_dims)
  times = as_float(times)
  if times.ndim == 1 and len(in_dims) == 1:
    times = times[:, None]
  _validate.check_ndim("times", times, (2,), "(T,) or (T, I)")
  _validate.check_shape("times", times, (None, len(in_dims)), "(T, I) with I = len(in_dims)")
  _validate.check_finite("times", times)
  return jax.vmap(lambda x: _gmr(gmm, x, in_dims, out_dims))(times)


def gmr_rates(gmm: GMM, times: jax.Array, order: int = 2, in_dims: Sequence[int] = (0,),
              out_dims: Sequence[int] | None = None) -> jax.Array:
  """Time derivatives of the GMR mean, `d^k muhat / dt^k` (Eq. (14) differentiated), k = 1..order.

  Exact derivatives of the regression function (nested forward-mode `jax.jvp` through
  Eqs. (11), (13), (14)), not finite differences: a reference built from them is consistent
  (its velocity is its position's derivative) at every sampling rate.

  Args:
    gmm: GMM with K components in D dims; one input dim (time).
    times: (T,) inputs.
    order: highest derivative (>= 1).
    in_dims, out_dims: as `gmr_trajectory` (one input dim).

  Returns:
    (order, T, O): row k-1 is the k-th derivative.
  """
  in_dims, out_dims = _check_trajectory(gmm, in_dims, out_dims)
  if len(in_dims) != 1:
    raise ValueError(f"in_dims: expected one input dim (time), got {in_dims}")
  if int(order) < 1:
    raise ValueError(f"order: expected an int >= 1, got {order!r}")
  times = as_float(times)
  _validate.check_ndim("times", times, (1,), "(T,)")
  _validate.check_finite("times", times)
  dtype = gmm.means.dtype

  def mean(t):
    return _gmr(gmm, t[None], in_dims, out_dims)[0]

  def rates(t):
    fn, out = mean, []
    for _ in range(int(order)):
      fn = (lambda f: lambda s: jax.jvp(f, (s,), (jnp.ones_like(s),))[1])(fn)
      out.append(fn(t))
    return jnp.stack(out)

  return jnp.swapaxes(jax.vmap(rates)(jnp.asarray(times, dtype)), 0, 1)
