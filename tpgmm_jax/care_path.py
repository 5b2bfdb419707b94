"""Eq. (21) along a trajectory: one CARE per control step, each warm-started from the last.

Newton's method on Eq. (21), `F_t(S) = A^T S + S A - S G S + Q_t = 0`, `G = B R^{-1} B^T`
(Kleinman 1968):

  `(A - G S_k)^T E + E (A - G S_k) = -F_t(S_k)`,  `S_{k+1} = S_k + E`,

each Lyapunov equation by Smith's doubling (`solve_lyapunov_smith`). Along a GMR trajectory
Q_t varies smoothly, so S_{t-1} is a close start; with R constant in t, `A - G S_{t-1}` is
the previous step's closed loop, Hurwitz, and from a stabilizing start Kleinman's iteration
converges to the stabilizing solution (monotonically after its first update), however far Q_t
is from Q_{t-1}. One `lax.scan` forward in t; step 0 is a full `care.solve_care_result`.

Start of each step: `2 S_{t-1} - S_{t-2}` where its residual is the smaller, else S_{t-1};
one restart from S_{t-1} if the extrapolation's first update diverges. Stopping: the update
below `newton_tol` relative (1e-11 float64, 1e-5 float32), or the next one predicted below
it from the quadratic rate, or rounding stalling the decrease; at most `max_newton` updates.

Checks (`converged`): Newton stopped by its tolerance, S_t finite, the relative residual
below `rtol`, S_t positive definite (with Q_t > 0: `A - G S` Hurwitz). A failed step does not
spread (the next starts from the last good one); after the scan each is solved again from
scratch by `care.solve_care_result` (`fallback[t]`; `converged[t]` is then that solve's).

Gradients: `jax.custom_vjp` per step by the implicit function theorem, as in `care` (the warm
start changes how S_t is found, not what it is): `Lambda_t` solves
`A_c Lambda + Lambda A_c^T + Sbar_t = 0`; the cotangents are the vjp of `F_t` at Lambda_t.
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpgmm_jax import care
from tpgmm_jax.care import mm, sym


def default_newton_tol(dtype) -> float:
  """The Newton stopping threshold on `|E|_F / |S|_F`: 1e-11 (float64), 1e-5 (float32)."""
  return 1e-11 if jnp.finfo(dtype).bits >= 64 else 1e-5


def _mm_elementwise(a, b):
  """`a @ b` as a broadcast product summed over the shared axis (a fusible reduction, no
  BLAS call): for the 9 x 9 products of long sequential loops on a GPU."""
  return jnp.sum(a[..., :, :, None] * b[..., None, :, :], axis=-2)


def solve_lyapunov_smith(a, c, max_iter: int = 60, *, doublings: int = 0,
                         elementwise: bool = False):
  """Solves `A^T X + X A + C = 0` for a Hurwitz A by Smith's doubling on its Cayley transform.

  With `N = (A - p I)^{-1}` and `U = I + 2 p N` (eigenvalues `(lambda + p) / (lambda - p)`,
  inside the unit circle exactly when A is Hurwitz), X solves the Stein equation
  `X = U^T X U + 2 p N^T C N`, summed by doubling: `X <- X + U^T X U`, `U <- U U`, until
  `|U|_1 <= eps` (Smith 1968). The shift p is the geometric mean of A's eigenvalue moduli,
  `|det A|^{1/n}` (the sign function's determinant scaling). One inverse, then three matrix
  products per doubling: far cheaper than a factorization per step of the sign iteration
  (`care.solve_lyapunov`) where, as on the CPU and GPU, small products are cheap and small
  factorizations are not.

  Args:
    a: (n, n) Hurwitz matrix.
    c: (n, n) symmetric right-hand side.
    max_iter: static budget of doubling steps (each doubles the horizon summed).
    doublings: static; > 0 runs exactly this many doublings, written out (no while loop:
      no per-iteration synchronization on a GPU; enough where `|U|_1^(2^doublings)` is
      below eps), and `stable` is read from the last U.
    elementwise: static; the products as fusible broadcast-and-sum reductions.

  Returns:
    X: (n, n) symmetric; stable: () bool, `|U|_1` reached sqrt(eps) (A is Hurwitz);
    iterations: () int32 doubling steps.
  """
  n = a.shape[-1]
  mul = _mm_elementwise if elementwise else mm
  eye = jnp.eye(n, dtype=a.dtype)
  _, logdet = jnp.linalg.slogdet(a)
  p = jnp.exp(logdet / n)
  nm = jnp.linalg.inv(a - p * eye)
  u = eye + 2 * p * nm
  x = sym(2 * p * mul(mul(nm.T, c), nm))
  tol = float(jnp.finfo(a.dtype).eps)
  if doublings > 0:
    for _ in range(doublings):
      x, u = sym(x + mul(mul(u.T, x), u)), mul(u, u)
    return x, care._norm1(u) <= float(np.sqrt(tol)), jnp.int32(doublings)

  def cond(state):
    _, u, k = state
    return (k < max_iter) & (care._norm1(u) > tol)

  def body(state):
    x, u, k = state
    return sym(x + mul(mul(u.T, x), u)), mul(u, u), k + 1

  x, u, k = jax.lax.while_loop(cond, body, (x, u, jnp.int32(0)))
  return x, care._norm1(u) <= float(np.sqrt(tol)), k


def _rel_residual(f, s, a, q, sgs):
  scale = jnp.linalg.norm(q) + 2 * jnp.linalg.norm(mm(a.T, s)) + jnp.linalg.norm(sgs)
  return jnp.linalg.norm(f) / jnp.maximum(scale, jnp.finfo(s.dtype).tiny)


def _positive_definite(s):
  dg = jnp.sqrt(jnp.abs(jnp.diagonal(s)))
  scaled = s / (dg[:, None] * dg[None, :])
  return jnp.all(jnp.isfinite(jnp.linalg.cholesky(scaled))) & jnp.all(jnp.diagonal(s) > 0)


class _NewtonState(NamedTuple):
  s: jax.Array  # (n, n) iterate
  f: jax.Array  # (n, n) its residual F_t(s)
  k: jax.Array  # () int32 updates done
  delta: jax.Array  # () |E|_F / |S|_F of the last update
  done: jax.Array  # () bool, stopped by the tolerance or by rounding
  from_pred: jax.Array  # () bool, started from the extrapolation (restart allowed)


class _StepCarry(NamedTuple):
  s1: jax.Array  # (n, n) S of the last step that passed
  s2: jax.Array  # (n, n) S of the one before (= s1 when there is none)


def _solve_path(a, b, q, r, max_newton, newton_tol, rtol, max_iter, refine, doublings=0,
                elementwise=False):
  g = care._gain_matrix(b, sym(r))
  stall_tol = float(np.sqrt(newton_tol))
  first = care._solve(a, b, q[0], r, max_iter, refine, rtol)

  mul = _mm_elementwise if elementwise else mm

  def residual(s, q_t):
    sgs = mul(mul(s, g), s)
    sa = mul(s, a)
    return sa.T + sa - sgs + q_t, sgs

  def newton(s, f):
    e, _, _ = solve_lyapunov_smith(a - mul(g, s), f, doublings=doublings,
                                   elementwise=elementwise)
    return sym(s + e)

  def step(carry: _StepCarry, q_t):
    pred = 2 * carry.s1 - carry.s2
    f1, _ = residual(carry.s1, q_t)
    fp, _ = residual(pred, q_t)
    use_pred = jnp.linalg.norm(fp) < jnp.linalg.norm(f1)
    s0 = jnp.where(use_pred, pred, carry.s1)
    f0 = jnp.where(use_pred, fp, f1)
    # A first update 3x larger than the extrapolation's own step means the extrapolation was
    # the worse start (a smaller residual, yet outside Newton's fast region).
    jump = jnp.linalg.norm(carry.s1 - carry.s2) / jnp.linalg.norm(carry.s1)

    def cond(st):
      return (st.k < max_newton) & ~st.done

    def body(st: _NewtonState):
      s_new = newton(st.s, st.f)
      delta = jnp.linalg.norm(s_new - st.s) / jnp.linalg.norm(s_new)
      f_new, _ = residual(s_new, q_t)
      # Done at the tolerance, or where rounding stops the quadratic decrease (a small
      # update no smaller than half the last one). A non-finite update from the
      # extrapolated start (not stabilizing: Smith's sum diverges), or one larger than the
      # 3x the extrapolation step, restarts once from S_{t-1}, which is stabilizing.
      stalled = (delta < stall_tol) & (delta > 0.5 * st.delta)
      # Quadratic convergence, delta_{k+1} ~ C delta_k^2 with C = delta_k / delta_{k-1}^2:
      # stop when the next update (about the error left now) is predicted below tol / 10.
      next_update = jnp.where(jnp.isfinite(st.delta), delta * jnp.square(delta / st.delta),
                              jnp.inf)
      restart = st.from_pred & (~jnp.isfinite(delta) | (delta > 3 * jump))
      done = (~(delta > newton_tol) | (next_update < 0.1 * newton_tol) | stalled) & ~restart
      return _NewtonState(s=jnp.where(restart, carry.s1, s_new),
                          f=jnp.where(restart, f1, f_new), k=st.k + 1,
                          delta=jnp.where(restart, jnp.inf, delta), done=done,
                          from_pred=st.from_pred & ~restart)

    inf = jnp.asarray(jnp.inf, a.dtype)
    st = jax.lax.while_loop(cond, body, _NewtonState(s0, f0, jnp.int32(0), inf,
                                                     jnp.asarray(False), use_pred))
    s, f, k = st.s, st.f, st.k
    _, sgs = residual(s, q_t)
    res = _rel_residual(f, s, a, q_t, sgs)
    ok = (st.done & jnp.all(jnp.isfinite(s)) & (res < rtol) & _positive_definite(s))
    # A step stopped by the cap with a finite, positive definite iterate still starts the
    # next step (Kleinman's iterates from a stabilizing start stay stabilizing and approach
    # S_t; without extrapolation); any other failure keeps the last step that passed.
    usable = ~ok & jnp.all(jnp.isfinite(s)) & _positive_definite(s)
    nxt = _StepCarry(s1=jnp.where(ok | usable, s, carry.s1),
                     s2=jnp.where(ok, carry.s1, jnp.where(usable, s, carry.s2)))
    return nxt, (s, res, ok, k)

  s0 = first.S
  start = _StepCarry(s1=s0, s2=s0)
  _, (s, res, ok, k) = jax.lax.scan(step, start, q[1:])
  out = care.CareResult(
      S=jnp.concatenate([s0[None], s], axis=0),
      residual=jnp.concatenate([first.residual[None], res]),
      converged=jnp.concatenate([first.converged[None], ok]),
      iterations=jnp.concatenate([first.iterations[None], k]),
      fallback=jnp.zeros(q.shape[:1], bool))
  return _fall_back(out, a, b, q, r, max_iter, refine, rtol)


def _fall_back(out: care.CareResult, a, b, q, r, max_iter, refine, rtol) -> care.CareResult:
  """Solves again, from scratch (`care._solve`), every step t >= 1 whose Newton did not
  converge, one step per loop iteration (under vmap: as many as the batch's worst lane)."""
  pending = (~out.converged).at[0].set(False)

  def cond(st):
    return jnp.any(st[1])

  def body(st):
    out, pending = st
    t = jnp.argmax(pending)
    new = care._solve(a, b, q[t], r, max_iter, refine, rtol)
    out = care.CareResult(S=out.S.at[t].set(new.S), residual=out.residual.at[t].set(new.residual),
                          converged=out.converged.at[t].set(new.converged),
                          iterations=out.iterations.at[t].set(new.iterations),
                          fallback=out.fallback.at[t].set(True))
    return out, pending.at[t].set(False)

  return jax.lax.while_loop(cond, body, (out, pending))[0]


def _primal(a, b, q, r, static):
  """The forward solve: `_solve_path`, or under vmap on the fused path, `care_fused`."""
  *path_static, fused = static
  if fused is not None:
    return _fused_vmappable(tuple(path_static), fused)(a, b, q, r)
  return _solve_path(a, b, q, r, *path_static)


@functools.lru_cache(maxsize=64)
def _fused_vmappable(path_static, consts):
  """`_solve_path` whose vmap over trajectories (Q batched; A, B, R shared) is one
  `care_fused` program for the batch (`jax.custom_batching.custom_vmap`); any other
  batching vmaps `_solve_path` itself."""
  from tpgmm_jax import care_fused  # lazy: care_fused imports this module

  max_newton, newton_tol, rtol, max_iter, refine = path_static[:5]
  single = lambda a, b, q, r: _solve_path(a, b, q, r, *path_static)  # noqa: E731
  f = jax.custom_batching.custom_vmap(single)

  @f.def_vmap
  def rule(axis_size, in_batched, a, b, q, r):
    del axis_size
    if list(in_batched) == [False, False, True, False]:
      out = care_fused.solve_batched(a, b, q, r, consts=consts, max_newton=max_newton,
                                     newton_tol=newton_tol, rtol=rtol, max_iter=max_iter,
                                     refine=refine)
    else:
      axes = [0 if x else None for x in in_batched]
      out = jax.vmap(single, axes)(a, b, q, r)
    return out, jax.tree.map(lambda _: True, out)

  return f


def with_implicit_vjp(solve, vjp):
  """`solve(a, b, q, r, static) -> care.CareResult` (`static` hashable, not differentiated)
  with the implicit-function-theorem gradient `vjp(S, a, b, q, r, Sbar) -> (Abar, Bbar,
  Qbar, Rbar)` at its solution S (`path_vjp`, or its batched form in `care_fused`)."""
  f = jax.custom_vjp(solve, nondiff_argnums=(4,))

  def fwd(a, b, q, r, static):
    out = solve(a, b, q, r, static)
    return out, (out.S, a, b, q, r)

  def bwd(static, res, cot):
    del static
    return vjp(*res, cot.S)

  f.defvjp(fwd, bwd)
  return f


def path_vjp(s, a, b, q, r, sbar):
  """Cotangents (A, B, Q, R) of a path solve from S's cotangent `sbar` (T, n, n), by the
  implicit function theorem at every step (module docstring)."""
  g = care._gain_matrix(b, sym(r))
  ac = a[None] - mm(g[None], s)
  lam = jax.vmap(lambda ac_t, sbar_t: solve_lyapunov_smith(ac_t.T, sym(sbar_t))[0])(ac, sbar)

  def residuals(a_, b_, q_, r_):
    return jax.vmap(lambda s_t, q_t: care.care_residual(s_t, a_, b_, q_t, r_))(s, q_)

  _, vjp = jax.vjp(residuals, a, b, q, r)
  return vjp(sym(lam))


_care_path = with_implicit_vjp(_primal, path_vjp)


def solve_care_path(a, b, q, r, *, max_newton: int = 24, newton_tol: float | None = None,
                    rtol: float | None = None, max_iter: int = 40, refine: int = 1,
                    smith_doublings: int = 0, elementwise: bool = False,
                    fused: bool = False) -> care.CareResult:
  """Solves Eq. (21) at every step of a trajectory, warm-starting Newton from the last step.

  Args:
    a: (n, n) system matrix.
    b: (n, m) input matrix.
    q: (T, n, n) symmetric positive definite state weights `Q_t` (Eq. (18)).
    r: (m, m) SPD input weight, the same at every step.
    max_newton: static cap on Newton updates per step (t >= 1).
    newton_tol: stop a step once `|E|_F / |S|_F` is below it; default
      `default_newton_tol(dtype)`.
    rtol: relative-residual tolerance of `converged`; default `care.default_rtol(dtype)`.
    max_iter, refine: budgets of the full solve at t = 0 (`care.solve_care_result`).
    smith_doublings, elementwise: static, how each Newton step's Lyapunov equation is solved
      (`solve_lyapunov_smith`'s `doublings` and `elementwise`; 0 / False: a while loop to
      convergence with BLAS products, the CPU's fastest).
    fused: static; under vmap over trajectories (Q batched; A, B, R shared), solve the
      batch as one `care_fused` program (on a GPU one Pallas kernel; the same method and
      budgets, Smith's doublings to eps within 24, failed steps falling back as here)
      instead of vmapping the scan. Opt-in: the kernel's GPU compile is long
      (benchmarks/RESULTS.md). Unbatched calls and other batchings run the scan as
      without it.

  Returns:
    `care.CareResult` with a T axis, as the vmapped per-step solves return: S (T, n, n),
    residual (T,), converged (T,) (module docstring), iterations (T,) int32 Newton updates
    per step (sign steps of the full solve at t = 0 and at fallback steps), fallback (T,)
    bool: the steps solved again from scratch because Newton did not converge
    (`jnp.sum(result.fallback)` counts them).

  Raises:
    ValueError: bad shapes, non-finite (concrete) values, asymmetric Q, non-SPD R, bad
      budgets.

  Example:
    >>> a, b = force_augmented_system(3)
    >>> q = jnp.tile(1e2 * jnp.eye(9), (200, 1, 1))
    >>> solve_care_path(a, b, q, 0.01 * jnp.eye(6)).S.shape
    (200, 9, 9)
  """
  if np.ndim(q) != 3:
    raise ValueError(f"q: expected shape (T, n, n), got {np.shape(q)}")
  a, b, q0, r = care.check_riccati_inputs(a, b, q[0], r)
  care.check_riccati_inputs(a, b, q[-1], r)
  q = jnp.asarray(q, a.dtype)
  for name, v in (("max_newton", max_newton), ("max_iter", max_iter)):
    if not isinstance(v, int) or v < 1:
      raise ValueError(f"{name}: expected a positive int, got {v!r}")
  if not isinstance(refine, int) or refine < 0:
    raise ValueError(f"refine: expected a non-negative int, got {refine!r}")
  newton_tol = default_newton_tol(a.dtype) if newton_tol is None else float(newton_tol)
  rtol = care.default_rtol(a.dtype) if rtol is None else float(rtol)
  if not isinstance(smith_doublings, int) or smith_doublings < 0:
    raise ValueError(f"smith_doublings: expected a non-negative int, got {smith_doublings!r}")
  consts = None
  if fused:
    from tpgmm_jax import care_fused  # lazy: care_fused imports this module
    consts = care_fused.constants(a, b, r)
  static = (max_newton, newton_tol, rtol, max_iter, refine, smith_doublings, bool(elementwise),
            consts)
  return _care_path(a, b, q, r, static)
