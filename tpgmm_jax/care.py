"""The continuous algebraic Riccati equation (CARE) of Eq. (21), in pure JAX.

Solves `A^T S + S A - S G S + Q = 0`, `G = B R^{-1} B^T`, for the stabilizing S (`A - G S`
Hurwitz), from products, LU and QR solves only: batched on a GPU, implicit gradients.

Method:
  1. Matrix sign function of the Hamiltonian `H = [[A, -G], [-Q, -A^T]]` by Newton's
     iteration `Z <- (c Z + (c Z)^{-1}) / 2`, determinant scaling `c = |det Z|^{-1/(2n)}`
     (Byers 1987): one LU per step, globally and quadratically convergent (6-10 steps for
     Eq. (16) with Q up to 1e8); after each step the Hamiltonian structure is restored (`J Z`
     symmetrized). S is read off the stable invariant subspace,
     `[W12; W22 + I] S = -[W11 + I; W21]`, by a QR least-squares solve.
  2. `refine` Newton-Kleinman steps (Kleinman 1968): each solves the Lyapunov equation
     `A_c^T E + E A_c = -F(S)`, `A_c = A - G S`, by the sign function of `A_c` (Roberts 1971),
     which converges to `-I` exactly when `A_c` is Hurwitz: the stabilizing-solution check.
  No eigenvectors (Schur / Laub): JAX has no gradients for non-symmetric eigenvectors and
  the GPU `eig` is inaccurate in float32. Every matmul is `Precision.HIGHEST`; iteration
  counts are static budgets (a vmapped batch runs until its slowest element converged).
  Accuracy against scipy's `solve_continuous_are`: tests/test_care.py.

Gradients (`jax.custom_vjp`, reverse mode only, under `vmap` too): at the solution `dS`
solves `A_c^T dS + dS A_c = -dF_theta`, so the inputs' cotangent is the vjp of `F(S, theta)`
in theta at the adjoint `Lambda` of `A_c Lambda + Lambda A_c^T + Sbar = 0` (the same sign
iteration). Iterations are not unrolled; gradients flow through S only (not the residual or
flags of the result variant); forward mode (`jax.jvp`, `jacfwd`) is not defined.
"""

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpgmm_jax import _validate
from tpgmm_jax.linalg import mm, spd_solve, sym  # noqa: F401  (mm, sym: re-exported)


class CareResult(NamedTuple):
  """The solve of Eq. (21) with its diagnostics (batched under vmap: add a leading B).

  Attributes:
    S: (n, n) the stabilizing solution (symmetric).
    residual: () the relative residual
      `|F(S)|_F / (|Q|_F + 2 |A^T S|_F + |S G S|_F)`.
    converged: () bool: S is finite, `A - G S` is Hurwitz and the residual is below `rtol`.
    iterations: () int32 sign-function iterations used (Hamiltonian plus Lyapunov steps).
    fallback: () bool, the solve is a fallback: a warm-started step of `care_path` that did
      not converge, solved again from scratch (always False for a one-off solve).
  """

  S: jax.Array
  residual: jax.Array
  converged: jax.Array
  iterations: jax.Array
  fallback: jax.Array


def default_rtol(dtype) -> float:
  """The residual tolerance of the convergence flag: 1e-9 (float64), 1e-4 (float32)."""
  return 1e-9 if jnp.finfo(dtype).bits >= 64 else 1e-4


def _norm1(x):
  return jnp.max(jnp.sum(jnp.abs(x), axis=-2))


def _sign_step(z, scaled):
  """One Newton step of the sign function: returns the scale c and `Z^{-1}`.

  `c = |det Z|^{-1/n}` (determinant scaling) where the traced bool `scaled` holds, else 1.
  """
  lu, piv = jax.scipy.linalg.lu_factor(z)
  n = z.shape[-1]
  logdet = jnp.sum(jnp.log(jnp.abs(jnp.diagonal(lu))))
  c = jnp.where(scaled, jnp.exp(-logdet / n), jnp.ones((), z.dtype))
  zinv = jax.scipy.linalg.lu_solve((lu, piv), jnp.eye(n, dtype=z.dtype))
  return c, zinv


def _newton_sign(step, z0, extra0, max_iter: int):
  """Generic scaled Newton sign loop: `step(z, extra, scaled) -> (z, extra)`.

  Scaled steps until the relative change of Z is below sqrt(eps), then one unscaled step
  (the convergence is quadratic), all within `max_iter` steps. One loop body (the unscaled
  step is a phase of the same loop) keeps the compiled program small.
  """
  tol = float(np.sqrt(jnp.finfo(z0.dtype).eps))

  def cond(state):
    _, _, k, phase = state
    return (k < max_iter) & (phase < 2)

  def body(state):
    z, extra, k, phase = state
    z1, extra1 = step(z, extra, phase == 0)
    delta = _norm1(z1 - z) / _norm1(z1)
    small = ~(delta > tol)  # NaN counts as done: the caller's checks flag it
    phase = jnp.where(phase == 1, 2, jnp.where(small, 1, 0)).astype(jnp.int32)
    return z1, extra1, k + 1, phase

  z, extra, k, _ = jax.lax.while_loop(cond, body, (z0, extra0, jnp.int32(0), jnp.int32(0)))
  return z, extra, k


def solve_lyapunov(a, c, max_iter: int = 60):
  """Solves `A^T X + X A + C = 0` for a Hurwitz A by the matrix sign function.

  The sign of `[[A^T, C], [0, -A]]` is `[[-I, 2 X], [0, I]]` (Roberts 1971); its Newton
  iteration acts on the blocks: `A <- (c A + A^{-1} / c) / 2`,
  `C <- (c C + A^{-T} C A^{-1} / c) / 2`.

  Args:
    a: (n, n) Hurwitz matrix.
    c: (n, n) right-hand side.
    max_iter: static budget of scaled Newton steps.

  Returns:
    X: (n, n); stable: () bool, the iterate of A reached `-I` (A is Hurwitz);
    iterations: () int32.
  """
  n = a.shape[-1]

  def step(ak, ck, scaled):
    s, ainv = _sign_step(ak, scaled)
    a1 = 0.5 * (s * ak + ainv / s)
    c1 = 0.5 * (s * ck + mm(mm(ainv.T, ck), ainv) / s)
    return a1, c1

  a_inf, c_inf, k = _newton_sign(step, a, c, max_iter)
  eye = jnp.eye(n, dtype=a.dtype)
  stable = jnp.max(jnp.abs(a_inf + eye)) < 0.1
  return 0.5 * c_inf, stable, k


def _gain_matrix(b, r):
  """`G = B R^{-1} B^T` by a Cholesky solve (R SPD)."""
  return mm(b, spd_solve(r, b.T))


def care_residual(s, a, b, q, r):
  """`F(S) = A^T S + S A - S G S + Q` of Eq. (21): (n, n)."""
  g = _gain_matrix(b, sym(r))
  sa = mm(s, a)
  return sa.T + sa - mm(mm(s, g), s) + sym(q)


def _relative_residual(s, a, b, q, r):
  g = _gain_matrix(b, sym(r))
  f = care_residual(s, a, b, q, r)
  scale = (jnp.linalg.norm(q) + 2 * jnp.linalg.norm(mm(a.T, s))
           + jnp.linalg.norm(mm(mm(s, g), s)))
  return jnp.linalg.norm(f) / jnp.maximum(scale, jnp.finfo(s.dtype).tiny)


def _hamiltonian_sign(h, max_iter):
  """Sign of a Hamiltonian matrix (2n, 2n), keeping `J Z` symmetric at every step."""
  n = h.shape[-1] // 2

  def restore(z):  # Z <- J^{-1} sym(J Z), J = [[0, I], [-I, 0]]
    jz = jnp.concatenate([z[n:], -z[:n]], axis=0)
    w = sym(jz)
    return jnp.concatenate([-w[n:], w[:n]], axis=0)

  def step(z, extra, scaled):
    c, zinv = _sign_step(z, scaled)
    return restore(0.5 * (c * z + zinv / c)), extra

  w, _, k = _newton_sign(step, h, jnp.zeros((), h.dtype), max_iter)
  return w, k


def _solve(a, b, q, r, max_iter, refine, rtol):
  n = a.shape[-1]
  q = sym(q)
  r = sym(r)
  g = _gain_matrix(b, r)
  h = jnp.block([[a, -g], [-q, -a.T]])
  w, k_sign = _hamiltonian_sign(h, max_iter)
  eye = jnp.eye(n, dtype=a.dtype)
  lhs = jnp.concatenate([w[:n, n:], w[n:, n:] + eye], axis=0)
  rhs = -jnp.concatenate([w[:n, :n] + eye, w[n:, :n]], axis=0)
  qm, rm = jnp.linalg.qr(lhs)
  s = sym(jax.scipy.linalg.solve_triangular(rm, mm(qm.T, rhs), lower=False))
  iters = k_sign
  stable = jnp.array(False)
  for _ in range(max(refine, 1)):
    ac = a - mm(g, s)
    e, stable, k_l = solve_lyapunov(ac, care_residual(s, a, b, q, r), max_iter)
    iters = iters + k_l
    if refine > 0:
      s = sym(s + e)
  res = _relative_residual(s, a, b, q, r)
  ok = jnp.all(jnp.isfinite(s)) & stable & (res < rtol)
  return CareResult(s, res, ok, iters, jnp.asarray(False))


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5, 6))
def _care(a, b, q, r, max_iter, refine, rtol):
  return _solve(a, b, q, r, max_iter, refine, rtol)


def _care_fwd(a, b, q, r, max_iter, refine, rtol):
  out = _solve(a, b, q, r, max_iter, refine, rtol)
  return out, (out.S, a, b, q, r)


def _care_bwd(max_iter, refine, rtol, res, cot):
  s, a, b, q, r = res
  sbar = sym(cot.S)
  ac = a - mm(_gain_matrix(b, sym(r)), s)
  lam, _, _ = solve_lyapunov(ac.T, sbar, max_iter)
  _, vjp = jax.vjp(lambda a_, b_, q_, r_: care_residual(s, a_, b_, q_, r_), a, b, q, r)
  return vjp(sym(lam))


_care.defvjp(_care_fwd, _care_bwd)


def check_budget(name: str, value, minimum: int = 1) -> None:
  """A solver's iteration budget: an int >= `minimum`, or a ValueError naming it."""
  if not isinstance(value, int) or value < minimum:
    raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")


def check_riccati_inputs(a, b, q, r):
  """Validates `(A, B, Q, R)` before tracing; returns them as arrays of one float dtype.

  Raises:
    ValueError: non-square A/Q/R, mismatched shapes, non-finite values, an asymmetric or
      indefinite Q or a non-SPD R (values checked only when concrete).
  """
  n = _validate.check_square("A", a)
  _validate.check_ndim("A", a, (2,), "(n, n)")
  _validate.check_ndim("B", b, (2,), "(n, m)")
  _validate.check_shape("B", b, (n, None), f"(n, m) with n = {n} from A")
  m = int(np.shape(b)[1])
  _validate.check_shape("Q", q, (n, n), "(n, n)")
  _validate.check_shape("R", r, (m, m), f"(m, m) with m = {m} from B")
  for name, x in (("A", a), ("B", b), ("Q", q), ("R", r)):
    _validate.check_finite(name, x)
  if _validate.is_concrete(q):
    qa = np.asarray(q, np.float64)
    if not np.allclose(qa, qa.T, rtol=0, atol=1e-6 * max(np.max(np.abs(qa)), 1e-300)):
      raise ValueError("Q: expected a symmetric matrix")
    eig = np.linalg.eigvalsh(0.5 * (qa + qa.T))
    if eig[0] < -1e-6 * max(np.max(np.abs(eig)), 1e-300):
      raise ValueError(f"Q: expected a positive semidefinite matrix, got smallest eigenvalue "
                       f"{eig[0]:.3g}")
  _validate.check_spd("R", r)
  dtype = jnp.result_type(a, b, q, r)
  if not jnp.issubdtype(dtype, jnp.floating):
    dtype = jnp.result_type(float)
  return tuple(jnp.asarray(x, dtype) for x in (a, b, q, r))


def solve_care_result(a, b, q, r, *, max_iter: int = 40, refine: int = 1,
                      rtol: float | None = None) -> CareResult:
  """Solves Eq. (21) `A^T S + S A - S B R^{-1} B^T S + Q = 0`, with diagnostics.

  Args:
    a: (n, n) system matrix.
    b: (n, m) input matrix.
    q: (n, n) symmetric PSD state weight ((A, Q) detectable).
    r: (m, m) SPD input weight.
    max_iter: static budget of sign-function steps for each of the Hamiltonian and the
      Lyapunov iterations.
    refine: Newton-Kleinman refinement steps after the sign function (0 disables them, the
      Lyapunov stability check still runs).
    rtol: relative-residual tolerance of `converged`; default `default_rtol(dtype)`.

  Returns:
    CareResult (S (n, n), residual (), converged () bool, iterations () int32). A system that
    is not stabilizable (or a budget too small) gives `converged = False`, never an error.

  Raises:
    ValueError: bad shapes or (when concrete) non-finite inputs, asymmetric or indefinite Q,
      non-SPD R.
  """
  a, b, q, r = check_riccati_inputs(a, b, q, r)
  check_budget("max_iter", max_iter)
  check_budget("refine", refine, 0)
  rtol = default_rtol(a.dtype) if rtol is None else float(rtol)
  return _care(a, b, q, r, max_iter, refine, rtol)


def not_stabilizable_reason(a, b, *, discrete: bool) -> str | None:
  """Why (A, B) has no stabilizing feedback, from concrete values (PBH test), or None.

  An eigenvalue lambda of A with `Re lambda >= 0` (continuous) or `|lambda| >= 1` (discrete)
  whose left eigenvector w has `w^H B = 0` cannot be moved by any feedback.
  """
  a = np.asarray(a, np.float64)
  b = np.asarray(b, np.float64)
  lam, w = np.linalg.eig(a.T)  # left eigenvectors of A
  scale = max(np.linalg.norm(b), 1e-300)
  for i, l in enumerate(lam):
    unstable = (abs(l) >= 1 - 1e-9) if discrete else (l.real >= -1e-9 * max(1.0, abs(l)))
    if unstable and np.linalg.norm(w[:, i].conj() @ b) <= 1e-9 * scale:
      return f"(A, B) is not stabilizable: A's eigenvalue {complex(l):.4g} is not reachable from B"
  return None


def warn_if_failed(name: str, res: CareResult, a, b, *, discrete: bool) -> None:
  """In eager mode (concrete results), warns once when a solve did not converge, with why."""
  if not _validate.is_concrete(res.converged):
    return
  ok = np.asarray(res.converged)
  if ok.all():
    return
  reason = (not_stabilizable_reason(a, b, discrete=discrete) if ok.ndim == 0 else None)
  if reason is None:
    reason = (f"residual {float(np.max(np.asarray(res.residual))):.2g} above tolerance, or no "
              "stabilizing solution within the iteration budget")
  n_bad = int(ok.size - ok.sum())
  warnings.warn(f"{name}: {n_bad} of {ok.size} solve(s) did not converge ({reason}); "
                "their S is NaN", RuntimeWarning, stacklevel=3)


def solve_care(a, b, q, r, **kwargs) -> jax.Array:
  """The stabilizing solution S (n, n) of Eq. (21); see `solve_care_result` for arguments.

  Without the diagnostics, a failed solve (not stabilizable, budget spent) is all NaN, so
  it cannot pass for a solution; `solve_care_result` gives S with its `converged` flag. In
  eager mode (concrete inputs, no jit / vmap) a failed solve also warns (RuntimeWarning) and
  says why when (A, B) is not stabilizable.
  """
  res = solve_care_result(a, b, q, r, **kwargs)
  warn_if_failed("solve_care", res, a, b, discrete=False)
  return jnp.where(res.converged, res.S, jnp.nan)


def count_failed(result) -> jax.Array:
  """Number of False entries in `result.converged`: () int32.

  Works on a CareResult (a vmapped batch: how many solves failed) and on ImpedanceGains
  (how many steps, over all trajectories of a vmapped batch, failed).
  """
  return jnp.sum(~jnp.asarray(result.converged)).astype(jnp.int32)
