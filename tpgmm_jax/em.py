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
  return _quadratic_features(X.astype(dtype) - center), center


def _quadratic_features(y):
  """(..., D) -> (..., F): `[y_i y_j (i <= j), y, 1]`, F = D (D + 1) / 2 + D + 1."""
  iu, ju = np.triu_indices(y.shape[-1])
  quad = y[..., iu] * y[..., ju]
  return jnp.concatenate([quad, y, jnp.ones(y.shape[:-1] + (1,), y.dtype)], axis=-1)


def _precisions(covs):
  """(K, P, D, D) covariances -> `Sigma^{-1}` (K, P, D, D) and `log det Sigma / 2` (K, P)."""
  d = covs.shape[-1]
  # A D x D Cholesky written out (elementwise over the K P matrices, no LAPACK / cuSOLVER
  # call), D <= 16; else the library's.
  eye = jnp.eye(d, dtype=covs.dtype)
  if d <= 16:
    prec, logdet = jax.vmap(jax.vmap(
        lambda c: spd_solve_unrolled(c, eye, with_logdet=True)))(covs)
    half_logdet = 0.5 * logdet  # (K, P)
  else:
    chol = jnp.linalg.cholesky(covs)  # (K, P, D, D)
    inv_chol = solve_triangular(chol, jnp.broadcast_to(eye, chol.shape), lower=True)
    prec = jnp.einsum("kpji,kpjl->kpil", inv_chol, inv_chol, precision=HIGHEST)
    half_logdet = jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
  return symmetrize(prec), half_logdet


def _is_positive_definite(m):
  """(..., D, D) symmetric -> (...) bool: its Cholesky factorization exists (finite)."""
  d = m.shape[-1]
  flat = m.reshape((-1, d, d))
  if d <= 16:
    zero = jnp.zeros((d,), m.dtype)
    logdet = jax.vmap(lambda c: spd_solve_unrolled(c, zero, with_logdet=True)[1])(flat)
    ok = jnp.isfinite(logdet)
  else:
    ok = jnp.all(jnp.isfinite(jnp.linalg.cholesky(flat)), axis=(-1, -2))
  return ok.reshape(m.shape[:-2])


def _moments_e_step(model: TPGMM, phi, center):
  """E-step from the features: responsibilities (M, K) and mean log-likelihood ()."""
  m, p, f = phi.shape
  d = model.means.shape[-1]
  dtype = phi.dtype
  prec, half_logdet = _precisions(model.covs.astype(dtype))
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


class _FrameMaps(NamedTuple):
  """Frame 1's centred coordinates mapped to every frame's, per demonstration.

  `X^(j) - r_j = C_j y + o_j` for demonstration n's steps, `y = X^(1) - g`.
  """

  C: jax.Array  # (N, P, D, D): `A_j^{-1} A_1` (the identity for j = 1)
  off: jax.Array  # (N, P, D): o_j, `C_j g + A_j^{-1} (b_1 - b_j) - r_j`
  ref: jax.Array  # (P, D): r_j, the data's mean in frame j
  quad: jax.Array  # (N, P, Q, Q), Q = D (D + 1) / 2: `packed(C_j S C_j^T) = quad packed(S)`


def _packed_congruence(C):
  """(Q, Q) matrix of `S -> C S C^T` on symmetric matrices packed as their upper entries
  (`S_cd`, c <= d, in `np.triu_indices` order, as the quadratic features' sums):
  `(C S C^T)_ab = sum_{c <= d} S_cd (C_ac C_bd + [c != d] C_ad C_bc)`."""
  iu, ju = np.triu_indices(C.shape[-1])
  kron = C[iu][:, iu] * C[ju][:, ju]  # (a, b), (c, d) -> C_ac C_bd
  swap = C[iu][:, ju] * C[ju][:, iu]  # C_ad C_bc
  return kron + jnp.asarray(iu != ju, C.dtype) * swap


def _frame_maps(A: jax.Array, b: jax.Array, g: jax.Array) -> _FrameMaps:
  """`_FrameMaps` of frames A (N, P, D, D), b (N, P, D) and frame-1 centres g (N, D).

  From `X^(j) = A_j^{-1} (xi - b_j)` (`to_frames`): `xi = A_1 X^(1) + b_1`, so
  `X^(j) = C_j X^(1) + c_j`, `C_j = A_j^{-1} A_1`, `c_j = A_j^{-1} (b_1 - b_j)`, and
  `X^(j) - r_j = C_j y + (C_j g + c_j - r_j)`. Needs invertible `A_j`.
  """
  d = A.shape[-1]
  C = jnp.linalg.solve(A, jnp.broadcast_to(A[:, :1], A.shape))
  c = jnp.linalg.solve(A, (b[:, :1] - b)[..., None])[..., 0]
  C = C.at[:, 0].set(jnp.eye(d, dtype=A.dtype))  # exact for frame 1
  c = c.at[:, 0].set(0.0)
  e = jnp.einsum("npij,nj->npi", C, g, precision=HIGHEST) + c  # (N, P, D)
  ref = jnp.mean(e, axis=0)  # each demonstration's mean in frame j is e_j: r_j their mean
  return _FrameMaps(C=C, off=e - ref, ref=ref,
                    quad=jax.vmap(jax.vmap(_packed_congruence))(C))


def frame_moment_features(X: jax.Array, A: jax.Array, b: jax.Array,
                          dtype=None) -> tuple[jax.Array, _FrameMaps]:
  """The second-order features of frame 1 only, and the maps to the other frames' features.

  In the TP-GMM every frame sees an affine image of the same demonstration:
  `X_t^(j) = C_j X_t^(1) + c_j` per demonstration (`_frame_maps`), and the second-order
  features of an affine image are a fixed linear map of the original's: with
  `phi(y) = [y_a y_b (a <= b), y, 1]` (F = D (D + 1) / 2 + D + 1 entries) of
  `y = X^(1) - g`, g demonstration n's mean in frame 1 (centred for float32, as
  `moment_features`), EM's sums in frame j follow from those of phi(y) through
  `C_j y + o_j` (`_frames_e_step`, `_frames_m_step`). So EM needs the (M, F) phi of frame 1
  alone instead of the (M, P F) of every frame.

  Args:
    X: (N, T, P, D) local observations (`to_frames(data, A, b)`; only frame 1 is read).
    A: (N, P, D, D) frame bases, invertible; b: (N, P, D) frame origins.
    dtype: the features' dtype (default X's).

  Returns:
    phi: (N, T, F); maps: `_FrameMaps` in that dtype.
  """
  dtype = X.dtype if dtype is None else dtype
  x1 = X[:, :, 0].astype(dtype)  # (N, T, D)
  g = jnp.mean(x1, axis=1)  # (N, D)
  maps = _frame_maps(jnp.asarray(A, dtype), jnp.asarray(b, dtype), g)
  return _quadratic_features(x1 - g[:, None]), maps


def _frames_e_step(model: TPGMM, phi, maps: _FrameMaps):
  """E-step from frame 1's features: responsibilities (M, K) and mean log-likelihood ().

  With `L = Sigma_i^(j)^{-1}` and `m_j = mu_i^(j) - r_j - o_j` (o_j = `maps.off`),
  `X^(j) - mu_i^(j) = C_j y - m_j`, so
  `sum_j log N(X^(j) | mu_i^(j), Sigma_i^(j)) = -y^T Q y / 2 + l^T y + k` with, per
  (demonstration, component), `Q = sum_j C_j^T L C_j`, `l = sum_j C_j^T L m_j` and
  `k = -sum_j (m_j^T L m_j / 2 + log det Sigma_i^(j) / 2) - P D log(2 pi) / 2`: linear in
  phi(y), one (T, F) x (F, K) product per demonstration. Q's packed weights are those of
  `_moments_e_step` (L's, about r_j) through the transposed `maps.quad`.
  """
  n, t, f = phi.shape
  dtype = phi.dtype
  p, d = model.means.shape[1:]
  prec, half_logdet = _precisions(model.covs.astype(dtype))  # (K, P, D, D), (K, P)
  iu, ju = np.triu_indices(d)
  twice = jnp.asarray(np.where(iu == ju, 1.0, 2.0), dtype)
  quad = jnp.einsum("npgh,kpg->nkh", maps.quad, -0.5 * twice * prec[..., iu, ju],
                    precision=HIGHEST)  # (N, K, Q)
  mc = (model.means.astype(dtype) - maps.ref)[None] - maps.off[:, None]  # (N, K, P, D)
  lm = jnp.einsum("kpij,nkpj->nkpi", prec, mc, precision=HIGHEST)
  lin = jnp.einsum("npji,nkpj->nki", maps.C, lm, precision=HIGHEST)  # (N, K, D)
  const = (-0.5 * jnp.sum(mc * lm, axis=(-1, -2)) - jnp.sum(half_logdet, axis=-1)
           - 0.5 * p * d * math.log(2.0 * math.pi))  # (N, K)
  w1 = jnp.concatenate([quad, lin, const[..., None]], axis=-1)  # (N, K, F)
  lj = jnp.einsum("ntf,nkf->ntk", phi, w1, precision=HIGHEST).reshape(n * t, -1)
  lj = lj + log_weights(model.weights).astype(dtype)
  lse = jax.nn.logsumexp(lj, axis=1, keepdims=True)
  return jnp.exp(lj - lse), jnp.mean(lse)


_ROUNDING_GAMMA = 16  # float eps per entry of the covariances' rounding bound (_frames_m_step)


def _frames_m_step(phi, maps: _FrameMaps, resp, reg, previous: TPGMM, out_dtype) -> TPGMM:
  """M-step from frame 1's per-demonstration sums: the same update as `_moments_m_step`.

  `S_ni = sum_t h_{t,i} phi(y_t)` over demonstration n's steps (one batched product) gives
  `s0 = sum h`, `s1 = sum h y`, `s2 = sum h y y^T`. In frame j, `X^(j) - r_j = C_j y + o_j`:
  the mean is `mu - r_j = sum_n u'_n / sum_n s0`, `u'_n = C_j s1 + s0 o_j`, and the
  scatter about it splits per demonstration (parallel axes) into the scatter about the
  demonstration's own mean, `C_j (s2 - s1 s1^T / s0) C_j^T` (`maps.quad` on the packed
  matrix), and `u u^T / s0`, `u = u'_n - s0 (mu - r_j)`: the sums of
  `_moments_m_step` rearranged, so that float32 cancels only within a demonstration.

  The first term cancels where a component is tight against the data's spread (a single
  point: k-means can leave one); the second, the Gram matrix `sum_n w w^T` of
  `w = u / sqrt(s0)`, rounds at `eps |w_a| |w_b|`. So `|error_ab| <= gamma G_ab`, with
  `G = sum_n q q^T`, `q_a = sum_c |C_ac| sqrt(s2_cc) + |w_a|` and gamma = 16 float eps.
  With `reg > 0`, a covariance that rounding left with an eigenvalue below `reg / 2` (never
  in exact arithmetic) gets the bound's row sums `gamma sum_b G_ab` on its diagonal (the
  error is then diagonally dominated: positive definite again) instead of failing the next
  E-step; in float32 `_moments_m_step` can fail there, as its single-point cancellation is
  exact or not according to how the compiler fuses it.
  """
  n, t, f = phi.shape
  p, d = maps.ref.shape
  k = resp.shape[1]
  nq = d * (d + 1) // 2
  dtype = phi.dtype
  resp = resp.astype(dtype)
  sums = jnp.einsum("ntk,ntf->nkf", resp.reshape(n, t, k), phi, precision=HIGHEST)
  nk = jnp.sum(resp, axis=0)
  m = n * t
  empty = nk <= m * jnp.finfo(out_dtype).eps
  safe = jnp.where(empty, jnp.ones_like(nk), nk)
  s0 = sums[..., -1]  # (N, K)
  # 1 / sqrt(s0) scales the Gram factors (no s1 s1^T underflow); 0 where a demonstration has
  # no weight on the component (then s1 = s2 = 0).
  pos = s0 > 0
  inv_root = jnp.where(pos, jax.lax.rsqrt(jnp.where(pos, s0, 1.0)), 0.0)  # (N, K)
  iu, ju = np.triu_indices(d)
  v = sums[..., nq:nq + d] * inv_root[..., None]  # (N, K, D)
  within = sums[..., :nq] - v[..., iu] * v[..., ju]  # (N, K, Q) packed, about demo means
  within = jnp.einsum("npgh,nkh->kpg", maps.quad, within,
                      precision=HIGHEST)  # (K, P, Q): sum_n C within C^T
  lin = (jnp.einsum("npac,nkc->nkpa", maps.C, sums[..., nq:nq + d], precision=HIGHEST)
         + s0[..., None, None] * maps.off[:, None])  # (N, K, P, D) u'_n = C s1 + s0 o
  mean_y = jnp.sum(lin, axis=0) / safe[:, None, None]  # (K, P, D) mu - r_j
  w = (lin - s0[..., None, None] * mean_y) * inv_root[..., None, None]  # u / sqrt(s0)
  scatter = jnp.zeros((k, p, d, d), dtype).at[..., iu, ju].set(within)
  scatter = (scatter + jnp.swapaxes(jnp.triu(scatter, 1), -1, -2)
             + jnp.einsum("nkpa,nkpb->kpab", w, w, precision=HIGHEST))  # (K, P, D, D)
  reg = jnp.asarray(reg, dtype)
  eye = jnp.eye(d, dtype=dtype)
  covs = symmetrize(scatter / safe[:, None, None, None]) + reg * eye
  # The rounding repair (docstring): only where the float rounding broke the ridge's margin.
  diag = sums[..., np.flatnonzero(iu == ju)]  # (N, K, D) the y_c^2 sums
  pos_diag = diag > 0
  root_diag = jnp.where(pos_diag, jnp.sqrt(jnp.where(pos_diag, diag, 1.0)), 0.0)
  q = jnp.einsum("npac,nkc->nkpa", jnp.abs(maps.C), root_diag,
                 precision=HIGHEST) + jnp.abs(w)  # (N, K, P, D)
  bound = _ROUNDING_GAMMA * jnp.finfo(dtype).eps * jnp.einsum(
      "nkpa,nkp->kpa", q, jnp.sum(q, axis=-1), precision=HIGHEST) / safe[:, None, None]
  broken = (reg > 0) & ~_is_positive_definite(covs - 0.5 * reg * eye)  # (K, P)
  covs = jnp.where(broken[..., None, None], covs + bound[..., None] * eye, covs)
  means = jnp.where(empty[:, None, None], previous.means.astype(dtype), mean_y + maps.ref)
  covs = jnp.where(empty[:, None, None, None], previous.covs.astype(dtype), covs)
  weights = jnp.where(empty, jnp.zeros_like(nk), nk / m)
  return TPGMM(weights=weights.astype(out_dtype), means=means.astype(out_dtype),
               covs=covs.astype(out_dtype))


METHODS = ("direct", "moments", "moments_frames")


def _check_frames(X, frames, method):
  """`frames` for "moments_frames": (A, b) fixed per demonstration of the (N, T, P, D) X.

  Returns A and b as arrays. Where X, A and b are concrete, also checks that X is the
  frames' image of its first frame (`X^(j) = A_j^{-1} A_1 X^(1) + A_j^{-1} (b_1 - b_j)`)
  within `1e-3` of X's largest magnitude: a gross mismatch (other frames, another order of
  the demonstrations), not rounding.
  """
  if method != "moments_frames":
    if frames is not None:
      raise ValueError(f"frames: only used by method='moments_frames', got method={method!r}")
    return None
  if frames is None:
    raise ValueError("frames: method='moments_frames' needs frames=(A, b), the frames of "
                     "to_frames(data, A, b), A (N, P, D, D) and b (N, P, D)")
  if np.ndim(X) != 4:
    raise ValueError("X: method='moments_frames' needs the (N, T, P, D) local observations "
                     "(demonstrations kept apart), got shape "
                     f"{_validate.shape_str(np.shape(X))}")
  if not isinstance(frames, (tuple, list)) or len(frames) != 2:
    raise ValueError(f"frames: expected a pair (A, b), got {type(frames).__name__}")
  n, t, p, d = np.shape(X)
  A, b = frames
  what = "frames fixed per demonstration; time-varying frames are not supported"
  _validate.check_shape("frames: A", A, (n, p, d, d), f"(N, P, D, D), {what}")
  _validate.check_shape("frames: b", b, (n, p, d), f"(N, P, D), {what}")
  _validate.check_finite("frames: A", A)
  _validate.check_finite("frames: b", b)
  _validate.check_invertible("frames: A", A)
  A, b = as_float(A), as_float(b)
  if all(map(_validate.is_concrete, (X, A, b))):
    x = np.asarray(X, np.float64)
    a, o = np.asarray(A, np.float64), np.asarray(b, np.float64)
    C = np.linalg.solve(a, np.broadcast_to(a[:, :1], a.shape))
    c = np.linalg.solve(a, (o[:, :1] - o)[..., None])[..., 0]
    err = np.max(np.abs(np.einsum("npij,ntj->ntpi", C, x[:, :, 0]) + c[:, None] - x))
    scale = max(1.0, float(np.max(np.abs(x))))
    if not err <= 1e-3 * scale:
      raise ValueError(f"frames: X is not the frames' image of its first frame (max error "
                       f"{err:.3g} against X's magnitude {scale:.3g}): pass the (A, b) that "
                       "gave X = to_frames(data, A, b)")
  return A, b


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
        method: str = "direct", moments_dtype=None, frames=None) -> tuple[TPGMM, FitInfo]:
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
      (M, K, P, D) tensors. "moments_frames" (needs `frames`): the same updates from the
      features of frame 1 alone, an (M, F) matrix (`frame_moment_features`): each frame's
      data is an affine image of frame 1's, `X^(j) = C_j X^(1) + c_j` per demonstration,
      so the E-step's quadratic forms are one quadratic form in frame 1's coordinates
      (`_frames_e_step`) and each frame's M-step sums the affine image of frame 1's
      per-demonstration sums (`_frames_m_step`); half the bytes of "moments" per iteration.
      One difference, where only rounding reaches: with `reg > 0`, a covariance that the
      features' rounding left with an eigenvalue below `reg / 2` (a component on a single
      point, float32) gets that rounding's bound on its diagonal instead of stopping EM.
    moments_dtype: static; the features' dtype for "moments" and "moments_frames": default
      float64 where `jax_enable_x64` is on (more accurate than "direct" in float32), else
      X's dtype (in float32 the expansion cancels: at the paper's size, bench_em's data, the
      log-likelihood is within 2e-4 of a float64 EM and the covariances within 2e-5
      relative, against 4e-5 and 1e-6 for "direct"; "moments_frames" 1e-4 and 5e-6,
      more with frames far from orthonormal: the image `C_j y` of frame 1 then cancels more).
    frames: for "moments_frames" only (else None): the pair (A, b), A (N, P, D, D)
      invertible and b (N, P, D), of `X = to_frames(data, A, b)`, frames fixed per
      demonstration (X must then be (N, T, P, D)). Frames 2..P of X are not read; where X
      and the frames are concrete, X is checked to be their image (`_check_frames`).

  Returns:
    model: the fitted TP-GMM, dtype of X.
    info: `FitInfo` with the log-likelihood history (max_iter,), n_iter, converged, finite,
      initial_log_likelihood and below_init.

  Raises:
    ValueError: bad shapes, K > M, non-finite X, invalid init, reg < 0, max_iter < 1, an
      unknown method; for "moments_frames", missing or bad `frames` (shapes, not finite,
      singular A, not those of X) or a stacked (M, P, D) X; `frames` with another method.

  Example:
    >>> X = to_frames(data, A, b)
    >>> model, info = jax.jit(fit, static_argnames="max_iter")(
    ...     X, init_kmeans(key, X, 7, reg=1e-4), reg=1e-4, tol=1e-6, max_iter=200)
  """
  X4 = X
  X = stack_observations(X)
  _check_fit_args(X, init, reg, tol, max_iter)
  if method not in METHODS:
    raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
  frames = _check_frames(X4, frames, method)
  dtype = X.dtype
  init = TPGMM(*(jnp.asarray(a, dtype) for a in init))
  tol = jnp.asarray(tol, dtype)
  if method != "direct" and moments_dtype is None:
    moments_dtype = jnp.float64 if jax.config.jax_enable_x64 else dtype
  if method == "moments":
    phi, center = moment_features(X, moments_dtype)
    features_estep = lambda model: _moments_e_step(model, phi, center)  # noqa: E731
    mstep = lambda resp, prev: _moments_m_step(phi, center, resp, reg, prev, dtype)  # noqa: E731
  elif method == "moments_frames":
    phi, maps = frame_moment_features(as_float(X4), *frames, dtype=moments_dtype)
    features_estep = lambda model: _frames_e_step(model, phi, maps)  # noqa: E731
    mstep = lambda resp, prev: _frames_m_step(phi, maps, resp, reg, prev, dtype)  # noqa: E731
  else:
    estep = lambda model: e_step(model, X)  # noqa: E731
    mstep = lambda resp, prev: m_step(X, resp, reg=reg, previous=prev)  # noqa: E731
  if method != "direct":  # the features' log-likelihood back in X's dtype
    estep = lambda model: (lambda h, ll: (h, ll.astype(dtype)))(  # noqa: E731
        *features_estep(model))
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
