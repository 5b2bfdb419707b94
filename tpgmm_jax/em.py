"""Expectation-maximization for the task-parameterized GMM, in log space (Section IV).

A datapoint is one time step seen from all P frames, `X_t = {X_t^(j)}_j`, and its likelihood
under component i is the product over frames (docs/notation.md, "TP-GMM and its EM"):

  E-step: `h_{t,i} = pi_i prod_j N(X_t^(j) | mu_i^(j), Sigma_i^(j)) / sum_k (same for k)`,
  M-step: `pi_i = sum_t h_{t,i} / M`, `mu_i^(j) = sum_t h_{t,i} X_t^(j) / sum_t h_{t,i}`,
          `Sigma_i^(j) = sum_t h_{t,i} (X_t^(j) - mu_i^(j))(...)^T / sum_t h_{t,i} + reg I`,

with M = N T datapoints. The E-step works with log-densities (Cholesky) and log-sum-exp, so
10-D data seen from two frames does not underflow.

Active components: the model has a static number K of components; those with weight exactly
zero are inactive. They get `h = 0`, keep their parameters and weight zero forever, and change
no result, so one compiled program can fit every K up to its maximum (vmap over the active
count given to `init_kmeans` / `init_time_slices`). A component whose responsibilities vanish
during EM (`sum_t h_{t,i} <= M eps`) becomes inactive the same way instead of producing NaN.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import solve_triangular

from tpgmm_jax import _validate
from tpgmm_jax.gaussian import HIGHEST, as_float, check_mixture, log_weights, symmetrize
from tpgmm_jax.linalg import spd_solve_unrolled
from tpgmm_jax.types import TPGMM


class FitInfo(NamedTuple):
  """Diagnostics of one EM fit.

  Attributes:
    log_likelihood: (max_iter,) mean per-datapoint log-likelihood after each EM update;
      entries after the last update repeat the final value.
    n_iter: () int, number of EM updates applied to the returned model.
    converged: () bool, the last two updates each changed the log-likelihood by less than
      `tol` in magnitude; never True after an update that lowered it by `tol` or more.
    finite: () bool, False when an update gave a non-finite log-likelihood (that update was
      rejected and EM stopped).
    initial_log_likelihood: () mean log-likelihood of `init` (None where not recorded).
    below_init: () bool, the returned model's log-likelihood is below the initialization's
      (the ridge's inexact M-steps can end there; None where not recorded).
  """

  log_likelihood: jax.Array
  n_iter: jax.Array
  converged: jax.Array
  finite: jax.Array
  initial_log_likelihood: jax.Array | None = None
  below_init: jax.Array | None = None


class _EMState(NamedTuple):
  """The while-loop carry of `fit`."""

  i: jax.Array  # () updates attempted
  model: TPGMM  # current model
  resp: jax.Array  # (M, K) responsibilities under `model`
  ll: jax.Array  # () mean log-likelihood of `model`
  history: jax.Array  # (max_iter,) log-likelihood after each update
  done: jax.Array  # () bool, stop
  converged: jax.Array  # () bool, gain below tol
  finite: jax.Array  # () bool, last update finite
  gain: jax.Array  # () log-likelihood change of the last update (0 before the first)


def stack_observations(X: jax.Array) -> jax.Array:
  """(N, T, P, D) or (M, P, D) local observations -> (M, P, D) float datapoints."""
  rank = _validate.check_ndim("X", X, (3, 4), "(N, T, P, D) or (M, P, D)")
  X = as_float(X)
  if rank == 4:
    X = X.reshape((-1,) + X.shape[2:])
  return X


def log_joint(model: TPGMM, X: jax.Array) -> jax.Array:
  """`log pi_i + sum_j log N(X_t^(j) | mu_i^(j), Sigma_i^(j))`, `-inf` for inactive i.

  Args:
    model: TP-GMM with K components, P frames, D dims.
    X: (M, P, D) datapoints.

  Returns:
    (M, K) log joint densities.
  """
  d = X.shape[-1]
  chol = jnp.linalg.cholesky(model.covs)  # (K, P, D, D), Sigma = L L^T
  # L^{-1} by one triangular solve per (i, j); then z = L^{-1} x for all K components at once
  # as one product per frame, (M, D) x (D, K D), laid out (P, M, K, D) as the product gives
  # it, so that subtracting L^{-1} mu, squaring and summing over (P, D) fuse into one pass:
  # log N = -|z|^2 / 2 - log|L| - D log(2 pi) / 2.
  inv_chol = solve_triangular(chol, jnp.broadcast_to(jnp.eye(d, dtype=chol.dtype), chol.shape),
                              lower=True)
  zx = jnp.einsum("mpe,kpde->pmkd", X, inv_chol, precision=HIGHEST)  # (P, M, K, D)
  zmu = jnp.einsum("kpde,kpe->pkd", inv_chol, model.means, precision=HIGHEST)  # (P, K, D)
  sq = jnp.sum(jnp.square(zx - zmu[:, None]), axis=(0, 3))  # (M, K)
  half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=(-1, -2))  # (K,)
  p = X.shape[1]
  logdens = -0.5 * sq - half_logdet - 0.5 * p * d * math.log(2.0 * math.pi)  # (M, K)
  return logdens + log_weights(model.weights)


def e_step(model: TPGMM, X: jax.Array) -> tuple[jax.Array, jax.Array]:
  """E-step: responsibilities `h_{t,i}` by log-sum-exp, and the mean log-likelihood.

  Args:
    model: TP-GMM with K components.
    X: (M, P, D) datapoints.

  Returns:
    resp: (M, K) responsibilities (rows sum to one; zero for inactive components).
    mean_log_likelihood: () `mean_t log sum_i pi_i prod_j N(X_t^(j) | ...)`.
  """
  lj = log_joint(model, X)
  lse = jax.nn.logsumexp(lj, axis=1, keepdims=True)
  return jnp.exp(lj - lse), jnp.mean(lse)


def m_step(X: jax.Array, resp: jax.Array, *, reg, previous: TPGMM | None = None) -> TPGMM:
  """M-step: weights, local means and covariances from responsibilities, plus `reg * I`.

  A component with `sum_t h_{t,i} <= M eps` (empty or inactive) gets weight zero and keeps
  its `previous` mean and covariance (zeros and the identity when `previous` is None).

  Args:
    X: (M, P, D) datapoints.
    resp: (M, K) responsibilities (or hard assignments as one-hot rows).
    reg: () non-negative ridge added to every covariance.
    previous: TP-GMM with K components used for empty components, or None.

  Returns:
    The updated TP-GMM: weights (K,), means (K, P, D), covs (K, P, D, D).
  """
  m, p, d = X.shape
  k = resp.shape[1]
  dtype = X.dtype
  resp = resp.astype(dtype)
  nk = resp.sum(axis=0)  # (K,)
  empty = nk <= m * jnp.finfo(dtype).eps
  safe = jnp.where(empty, jnp.ones_like(nk), nk)
  # Means about the data's mean per frame g, by one product; covariances about the previous
  # means c (close to the new ones, so float32's cancellation in `second - dm dm^T` stays
  # small) as the Gram matrix of `sqrt(h) (x - c)`: one (K, P, M, D) tensor, used twice.
  center = jnp.mean(X, axis=0)  # (P, D)
  sums = jnp.matmul(resp.T, (X - center).reshape(m, p * d), precision=HIGHEST)
  means = sums.reshape(k, p, d) / safe[:, None, None] + center  # (K, P, D)
  ref = (jnp.broadcast_to(center, (k, p, d)) if previous is None
         else previous.means.astype(dtype))
  pos = resp > 0
  root = jnp.where(pos, jnp.sqrt(jnp.where(pos, resp, 1.0)), 0.0)  # finite gradient at 0
  w = root.T[:, None, :, None] * (jnp.swapaxes(X, 0, 1)[None] - ref[:, :, None, :])
  second = jnp.einsum("kpmd,kpme->kpde", w, w, precision=HIGHEST)  # (K, P, D, D)
  dm = means - ref
  covs = second / safe[:, None, None, None] - dm[..., :, None] * dm[..., None, :]
  covs = symmetrize(covs) + jnp.asarray(reg, dtype) * jnp.eye(d, dtype=dtype)
  if previous is None:
    prev_means = jnp.zeros((k, p, d), dtype)
    prev_covs = jnp.broadcast_to(jnp.eye(d, dtype=dtype), (k, p, d, d))
  else:
    prev_means, prev_covs = previous.means.astype(dtype), previous.covs.astype(dtype)
  means = jnp.where(empty[:, None, None], prev_means, means)
  covs = jnp.where(empty[:, None, None, None], prev_covs, covs)
  weights = jnp.where(empty, jnp.zeros_like(nk), nk / m)
  return TPGMM(weights=weights, means=means, covs=covs)


def mean_log_likelihood(model: TPGMM, X: jax.Array) -> jax.Array:
  """Mean per-datapoint log-likelihood of X (N, T, P, D) or (M, P, D) under the model: ()."""
  X = stack_observations(X)
  return jax.nn.logsumexp(log_joint(model, X), axis=1).mean()


def moment_features(X: jax.Array, dtype=None) -> tuple[jax.Array, jax.Array]:
  """The datapoints' second-order features, for EM from sufficient statistics.

  With `y = x - c` (c: the data's mean per frame), each datapoint and frame gives
  `phi = [y_i y_j (i <= j), y, 1]` (F = D (D + 1) / 2 + D + 1 entries). The E-step's
  log-densities are linear in phi (`y^T L y - 2 m^T L y + m^T L m`, `L = Sigma^{-1}`,
  `m = mu - c`) and the M-step's sums are `resp^T phi`: both one matrix product with the
  fixed (M, P F) feature matrix, with no (M, K, P, D) tensor. The expansion cancels where
  a covariance is small against the data's spread (`|y|^2 / lambda_min(Sigma)` up to 1e4-1e5
  here), so the features and their products are best in float64 (`fit`'s `moments_dtype`).

  Args:
    X: (M, P, D) datapoints.
    dtype: the features' dtype (default X's).

  Returns:
    phi: (M, P, F); center: (P, D) c.
  """
  dtype = X.dtype if dtype is None else dtype
  center = jnp.mean(X.astype(dtype), axis=0)
  y = X.astype(dtype) - center
  d = X.shape[-1]
  iu, ju = np.triu_indices(d)
  quad = y[..., iu] * y[..., ju]  # (M, P, D (D + 1) / 2)
  return jnp.concatenate([quad, y, jnp.ones(y.shape[:-1] + (1,), dtype)], axis=-1), center


def _moments_e_step(model: TPGMM, phi, center):
  """E-step from the features: responsibilities (M, K) and mean log-likelihood ()."""
  m, p, f = phi.shape
  d = model.means.shape[-1]
  dtype = phi.dtype
  covs = model.covs.astype(dtype)
  # Sigma^{-1} and log det Sigma per (i, j): a D x D Cholesky written out (elementwise over
  # the K P matrices, no LAPACK / cuSOLVER call), D <= 16; else the library's.
  eye = jnp.eye(d, dtype=dtype)
  if d <= 16:
    prec, logdet = jax.vmap(jax.vmap(
        lambda c: spd_solve_unrolled(c, eye, with_logdet=True)))(covs)
    half_logdet = 0.5 * logdet  # (K, P)
  else:
    chol = jnp.linalg.cholesky(covs)  # (K, P, D, D)
    inv_chol = solve_triangular(chol, jnp.broadcast_to(eye, chol.shape), lower=True)
    prec = jnp.einsum("kpji,kpjl->kpil", inv_chol, inv_chol, precision=HIGHEST)
    half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
  prec = symmetrize(prec)
  mc = model.means.astype(dtype) - center  # (K, P, D)
  lm = jnp.einsum("kpij,kpj->kpi", prec, mc, precision=HIGHEST)
  iu, ju = np.triu_indices(d)
  twice = jnp.asarray(np.where(iu == ju, 1.0, 2.0), dtype)
  const = (-0.5 * jnp.sum(mc * lm, axis=-1) - half_logdet
           - 0.5 * d * math.log(2.0 * math.pi))  # (K, P)
  w = jnp.concatenate([-0.5 * twice * prec[..., iu, ju], lm, const[..., None]], axis=-1)
  lj = jnp.matmul(phi.reshape(m, p * f), w.reshape(-1, p * f).T, precision=HIGHEST)
  lj = lj + log_weights(model.weights).astype(dtype)
  lse = jax.nn.logsumexp(lj, axis=1, keepdims=True)
  return jnp.exp(lj - lse), jnp.mean(lse)


def _moments_m_step(phi, center, resp, reg, previous: TPGMM, out_dtype) -> TPGMM:
  """M-step from `resp^T phi`: the same update as `m_step` (weights, means, covariances
  plus `reg I`; empty components keep `previous`)."""
  m, p, f = phi.shape
  d = center.shape[-1]
  k = resp.shape[1]
  dtype = phi.dtype
  stats = jnp.matmul(resp.T.astype(dtype), phi.reshape(m, p * f),
                     precision=HIGHEST).reshape(k, p, f)
  nk = jnp.sum(resp.astype(dtype), axis=0)
  empty = nk <= m * jnp.finfo(out_dtype).eps
  safe = jnp.where(empty, jnp.ones_like(nk), nk)
  nq = d * (d + 1) // 2
  mean_y = stats[..., nq:nq + d] / safe[:, None, None]  # (K, P, D)
  iu, ju = np.triu_indices(d)
  second = jnp.zeros((k, p, d, d), dtype).at[..., iu, ju].set(stats[..., :nq])
  second = second + jnp.swapaxes(jnp.triu(second, 1), -1, -2)
  covs = second / safe[:, None, None, None] - mean_y[..., :, None] * mean_y[..., None, :]
  covs = symmetrize(covs) + jnp.asarray(reg, dtype) * jnp.eye(d, dtype=dtype)
  means = jnp.where(empty[:, None, None], previous.means.astype(dtype), mean_y + center)
  covs = jnp.where(empty[:, None, None, None], previous.covs.astype(dtype), covs)
  weights = jnp.where(empty, jnp.zeros_like(nk), nk / m)
  return TPGMM(weights=weights.astype(out_dtype), means=means.astype(out_dtype),
               covs=covs.astype(out_dtype))


METHODS = ("direct", "moments")


def _check_fit_args(X, init, reg, tol, max_iter) -> None:
  m, p, d = X.shape
  check_mixture("init", init, (None, p, d))
  k = init.means.shape[0]
  if k > m:
    raise ValueError(f"init: K = {k} components exceed the M = {m} datapoints of X")
  _validate.check_finite("X", X)
  if not isinstance(max_iter, int) or isinstance(max_iter, bool) or max_iter < 1:
    raise ValueError(f"max_iter: expected a static int >= 1, got {max_iter!r}")
  if _validate.is_concrete(reg) and not float(reg) >= 0:
    raise ValueError(f"reg: expected a non-negative number, got {reg!r}")
  if _validate.is_concrete(tol) and math.isnan(float(tol)):
    raise ValueError("tol: expected a number, got NaN")


def fit(X: jax.Array, init: TPGMM, *, reg=1e-6, tol=1e-6, max_iter: int = 100,
        method: str = "direct", moments_dtype=None) -> tuple[TPGMM, FitInfo]:
  """Fits a TP-GMM by EM (Section IV) from an initial model, in log space.

  Each iteration applies one M-step then one E-step; EM stops when the mean per-datapoint
  log-likelihood has changed by less than `tol` in magnitude over each of the last two
  updates (converged; `tol = -inf` runs exactly `max_iter` updates) or after `max_iter`
  updates. A decrease of `tol` or more is not convergence: EM goes on from it. Under
  `jax.jit`, mark `max_iter` (and `method`, `moments_dtype`) static; `reg` and `tol` may be
  traced. Vmap over datasets, seeds or the active count of `init`.

  With `reg = 0` the log-likelihood never decreases (EM); the ridge `reg * I` makes the
  M-step inexact, so the likelihood may dip by O(reg), and EM may even end below its
  initialization (`info.below_init`). An update whose likelihood is not finite (e.g. a
  covariance that is singular in float32) is rejected: EM stops with `info.finite = False`
  and returns the last finite model.

  Args:
    X: (N, T, P, D) local observations from `to_frames`, or (M, P, D) stacked datapoints.
    init: TP-GMM with K components (K <= M), e.g. from `init_kmeans`; weight-zero components
      stay inactive.
    reg: () non-negative ridge added to every covariance after each M-step.
    tol: () stopping threshold on the log-likelihood gain per iteration.
    max_iter: static maximum number of EM updates (>= 1).
    method: static; "direct" (the E-step per datapoint and component, `e_step` / `m_step`)
      or "moments" (both steps as one product each with the fixed second-order features of
      the data, `moment_features`; the model returned is in X's dtype). Same updates;
      "moments" reads an (M, P F) matrix twice per iteration instead of writing and reading
      (M, K, P, D) tensors.
    moments_dtype: static; the features' dtype for "moments": default float64 where
      `jax_enable_x64` is on (more accurate than "direct" in float32), else X's dtype (in
      float32 the expansion cancels: at the paper's size, bench_em's data, the
      log-likelihood is within 2e-4 of a float64 EM and the covariances within 2e-5
      relative, against 4e-5 and 1e-6 for "direct").

  Returns:
    model: the fitted TP-GMM, dtype of X.
    info: `FitInfo` with the log-likelihood history (max_iter,), n_iter, converged, finite,
      initial_log_likelihood and below_init.

  Raises:
    ValueError: bad shapes, K > M, non-finite X, invalid init, reg < 0, max_iter < 1, an
      unknown method.

  Example:
    >>> X = to_frames(data, A, b)
    >>> model, info = jax.jit(fit, static_argnames="max_iter")(
    ...     X, init_kmeans(key, X, 7, reg=1e-4), reg=1e-4, tol=1e-6, max_iter=200)
  """
  X = stack_observations(X)
  _check_fit_args(X, init, reg, tol, max_iter)
  if method not in METHODS:
    raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
  dtype = X.dtype
  init = TPGMM(*(jnp.asarray(a, dtype) for a in init))
  tol = jnp.asarray(tol, dtype)
  if method == "moments":
    if moments_dtype is None:
      moments_dtype = jnp.float64 if jax.config.jax_enable_x64 else dtype
    phi, center = moment_features(X, moments_dtype)
    estep = lambda model: (lambda h, ll: (h, ll.astype(dtype)))(  # noqa: E731
        *_moments_e_step(model, phi, center))
    mstep = lambda resp, prev: _moments_m_step(phi, center, resp, reg, prev, dtype)  # noqa: E731
  else:
    estep = lambda model: e_step(model, X)  # noqa: E731
    mstep = lambda resp, prev: m_step(X, resp, reg=reg, previous=prev)  # noqa: E731
  resp0, ll0 = estep(init)

  def cond(s: _EMState):
    return (s.i < max_iter) & ~s.done

  def body(s: _EMState) -> _EMState:
    new_model = mstep(s.resp, s.model)
    new_resp, new_ll = estep(new_model)
    ok = jnp.isfinite(new_ll)
    keep = lambda new, old: jnp.where(ok, new, old)
    gain = new_ll - s.ll
    # Converged: the last two updates each moved the likelihood by less than tol (either
    # way: with the ridge, EM can approach its fixed point from above, every gain negative).
    # A larger decrease is never convergence, nor is the small change at the turning point
    # of a dip (the update before it lost more than tol).
    converged = ok & (jnp.abs(gain) < tol) & (jnp.abs(s.gain) < tol)
    return _EMState(i=s.i + 1, model=jax.tree.map(keep, new_model, s.model),
                    resp=keep(new_resp, s.resp), ll=keep(new_ll, s.ll),
                    history=s.history.at[s.i].set(keep(new_ll, s.ll)), done=converged | ~ok,
                    converged=converged, finite=ok, gain=keep(gain, s.gain))

  false = jnp.asarray(False)
  start = _EMState(i=jnp.asarray(0), model=init, resp=resp0, ll=ll0,
                   history=jnp.full((max_iter,), ll0, dtype), done=false, converged=false,
                   finite=jnp.asarray(True), gain=jnp.zeros((), dtype))
  s = jax.lax.while_loop(cond, body, start)
  n_iter = s.i - (~s.finite).astype(s.i.dtype)
  history = jnp.where(jnp.arange(max_iter) < n_iter, s.history, s.ll)
  return s.model, FitInfo(log_likelihood=history, n_iter=n_iter, converged=s.converged,
                          finite=s.finite, initial_log_likelihood=ll0, below_init=s.ll < ll0)
