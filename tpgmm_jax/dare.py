"""The discrete algebraic Riccati equation (DARE), in pure JAX.

Solves `S = A^T S A - A^T S B (R + B^T S B)^{-1} B^T S A + Q` for the stabilizing S (the one
that makes `A - B K`, `K = (R + B^T S B)^{-1} B^T S A`, Schur stable): the discrete-time
counterpart of Eq. (21), used for the exact discretization of Eq. (16) and as the terminal
cost of the finite-horizon recursion.

Method: the structured doubling algorithm (SDA-1; Chu, Fan, Lin 2005). With `A_0 = A`,
`G_0 = B R^{-1} B^T`, `H_0 = Q` and `W_k = I + G_k H_k`:
  `A_{k+1} = A_k W_k^{-1} A_k`, `G_{k+1} = G_k + A_k W_k^{-1} G_k A_k^T`,
  `H_{k+1} = H_k + A_k^T H_k W_k^{-1} A_k`.
`H_k -> S` and `A_k -> 0` quadratically, at the rate `rho(A - B K)^(2^k)`: k steps cover a
horizon of 2^k sampling periods, so even slow closed loops (poles near 1 with a small dt)
converge in 15-25 steps. One LU per step, products at `Precision.HIGHEST`; `A_k -> 0` doubles
as the check that the solution is stabilizing.

Accuracy (measured on CPU, tests/test_dare.py): float64 within ~5e-14 relative of scipy's
`solve_discrete_are` on random stabilizable systems and ~3e-13 on Eq. (16) sampled at
dt = 0.01 (cost `Q dt`, `R dt`) with cond(Q) up to 1e8; float32 ~1e-5 to 2e-5 relative
there (the tests assert 1e-4).

Gradients: `jax.custom_vjp` by implicit differentiation. At the solution the tangent solves
the Stein equation `dS = A_c^T dS A_c + dF_theta`, `A_c = A - B K`; the adjoint
`Lambda = A_c Lambda A_c^T + Sbar` is solved by Smith doubling and the input cotangents are
the vjp of the residual `F(S, theta)` at `Lambda`. Iterations are not unrolled.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from tpgmm_jax.care import (
    CareResult, check_budget, check_riccati_inputs, default_rtol, warn_if_failed)
from tpgmm_jax.linalg import mm, spd_solve, sym

DareResult = CareResult  # the same fields (S, residual, converged, iterations, fallback)


def _norm1(x):
  return jnp.max(jnp.sum(jnp.abs(x), axis=-2))


def solve_stein(a, c, max_iter: int = 60):
  """Solves the Stein equation `X = A^T X A + C` for a Schur-stable A by Smith doubling.

  `X = sum_k (A^T)^k C A^k`, doubled: `X <- X + M^T X M`, `M <- M M`.

  Args:
    a: (n, n) with spectral radius < 1.
    c: (n, n).
    max_iter: static budget of doubling steps.

  Returns:
    X: (n, n); stable: () bool (`M` reached 0); iterations: () int32.
  """
  tol = float(jnp.finfo(a.dtype).eps)

  def cond(state):
    _, m, k = state
    return (k < max_iter) & (_norm1(m) > tol)

  def body(state):
    x, m, k = state
    return x + mm(mm(m.T, x), m), mm(m, m), k + 1

  x, m, k = jax.lax.while_loop(cond, body, (c, a, jnp.int32(0)))
  return x, jnp.isfinite(_norm1(m)) & (_norm1(m) <= np.sqrt(tol)), k


def dare_residual(s, a, b, q, r):
  """`F(S) = A^T S A - A^T S B (R + B^T S B)^{-1} B^T S A + Q - S`: (n, n)."""
  sb = mm(s, b)
  m = sym(r) + mm(b.T, sb)
  bsa = mm(sb.T, a)
  k = spd_solve(m, bsa)
  return sym(mm(a.T, mm(s, a)) - mm(bsa.T, k) + sym(q) - s)


def _dare_gain(s, a, b, r):
  sb = mm(s, b)
  return spd_solve(sym(r) + mm(b.T, sb), mm(sb.T, a))


def _solve(a, b, q, r, max_iter, rtol):
  n = a.shape[-1]
  eye = jnp.eye(n, dtype=a.dtype)
  q = sym(q)
  r = sym(r)
  g = sym(mm(b, spd_solve(r, b.T)))
  tol = float(np.sqrt(jnp.finfo(a.dtype).eps))

  def step(ak, gk, hk):
    lu = jax.scipy.linalg.lu_factor(eye + mm(gk, hk))
    x = jax.scipy.linalg.lu_solve(lu, ak)
    y = jax.scipy.linalg.lu_solve(lu, gk)
    return mm(ak, x), sym(gk + mm(mm(ak, y), ak.T)), sym(hk + mm(mm(ak.T, hk), x))

  a_scale = jnp.maximum(1.0, _norm1(a))

  def cond(state):  # until H has converged and A_k has vanished (the stability check)
    ak, _, _, k, delta = state
    return (k < max_iter) & ((delta > tol) | ~(_norm1(ak) <= tol * a_scale))

  def body(state):
    ak, gk, hk, k, _ = state
    a1, g1, h1 = step(ak, gk, hk)
    delta = _norm1(h1 - hk) / _norm1(h1)
    return a1, g1, h1, k + 1, jnp.where(jnp.isnan(delta), 0.0, delta)

  inf = jnp.asarray(jnp.inf, a.dtype)
  ak, gk, s, k, _ = jax.lax.while_loop(cond, body, (a, g, q, jnp.int32(0), inf))
  ak, _, s = step(ak, gk, s)
  f = dare_residual(s, a, b, q, r)
  scale = jnp.linalg.norm(q) + jnp.linalg.norm(s) + jnp.linalg.norm(mm(a.T, mm(s, a)))
  res = jnp.linalg.norm(f) / jnp.maximum(scale, jnp.finfo(a.dtype).tiny)
  stable = _norm1(ak) <= tol * a_scale
  ok = jnp.all(jnp.isfinite(s)) & stable & (res < rtol)
  return CareResult(s, res, ok, k + 1, jnp.asarray(False))


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _dare(a, b, q, r, max_iter, rtol):
  return _solve(a, b, q, r, max_iter, rtol)


def _dare_fwd(a, b, q, r, max_iter, rtol):
  out = _solve(a, b, q, r, max_iter, rtol)
  return out, (out.S, a, b, q, r)


def _dare_bwd(max_iter, rtol, res, cot):
  s, a, b, q, r = res
  ac = a - mm(b, _dare_gain(s, a, b, r))
  lam, _, _ = solve_stein(ac.T, sym(cot.S), max_iter)
  _, vjp = jax.vjp(lambda a_, b_, q_, r_: dare_residual(s, a_, b_, q_, r_), a, b, q, r)
  return vjp(sym(lam))


_dare.defvjp(_dare_fwd, _dare_bwd)


def solve_dare_result(a, b, q, r, *, max_iter: int = 60, rtol: float | None = None):
  """Solves the DARE with diagnostics.

  Args:
    a: (n, n) discrete-time system matrix.
    b: (n, m) input matrix.
    q: (n, n) symmetric PSD state weight.
    r: (m, m) SPD input weight.
    max_iter: static budget of doubling steps.
    rtol: relative-residual tolerance of `converged`; default `care.default_rtol(dtype)`.

  Returns:
    CareResult (S (n, n), residual (), converged () bool, iterations () int32); a system that
    is not stabilizable gives `converged = False`.

  Raises:
    ValueError: bad shapes or (when concrete) non-finite inputs, asymmetric or indefinite Q,
      non-SPD R.
  """
  a, b, q, r = check_riccati_inputs(a, b, q, r)
  check_budget("max_iter", max_iter)
  rtol = default_rtol(a.dtype) if rtol is None else float(rtol)
  return _dare(a, b, q, r, max_iter, rtol)


def solve_dare(a, b, q, r, **kwargs) -> jax.Array:
  """The stabilizing DARE solution S (n, n); see `solve_dare_result` for arguments.

  A failed solve is all NaN (it cannot pass for a solution); `solve_dare_result` gives S
  with its `converged` flag. In eager mode (concrete inputs) a failed solve also warns
  (RuntimeWarning), saying why when (A, B) is not stabilizable.
  """
  res = solve_dare_result(a, b, q, r, **kwargs)
  warn_if_failed("solve_dare", res, a, b, discrete=True)
  return jnp.where(res.converged, res.S, jnp.nan)
