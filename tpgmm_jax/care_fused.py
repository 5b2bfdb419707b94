"""Eq. (21) along B trajectories at once, as one fused GPU kernel (Pallas) or one XLA program.

The same warm-started Newton-Kleinman path as `care_path` (its module docstring states the
method, the start, the stopping rules and the checks), restated for a batch laid out across
lanes: every n x n matrix is a list of n^2 lane vectors (B,), and every product is written out
entry by entry, so that a whole time step (Newton updates, Smith doublings, an LU and a
Gauss-Jordan inverse with partial pivoting) runs in registers, one lane per GPU thread, with
no per-matrix kernel and no loop synchronization between the host and the device
(`care_path` under vmap launches ~55 kernels per Newton update, each reading and writing
whole (B, n, n) tensors). A and G = B R^{-1} B^T are shared by the batch; where they are
concrete (not traced), their zero and unit entries are skipped when the kernel is traced.

Differences from `care_path`: stable-ness is the Cholesky check of S (as there); the Newton
updates of a step and Smith's doublings run while any lane of a block needs them, within
`max_newton` / `max_doublings`; a step that fails falls back to the per-step solver
(`care._solve`), gathered across the whole batch (`fallback` marks them) instead of one
step per loop iteration per lane.

Backends: "pallas" (a Triton kernel, GPU only; lanes per program `block`), "xla" (the same
lane code as one `lax.fori_loop` over t of fused elementwise XLA ops; any device, the CPU
reference of the kernel), "auto" (pallas on a GPU, else xla).
Gradients: `jax.custom_vjp` per step by the implicit function theorem (`care_path`'s).
The Pallas kernel's GPU compile and speed: benchmarks/RESULTS.md.
"""

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from tpgmm_jax import _validate, care, care_path
from tpgmm_jax import lane_ops as lo
from tpgmm_jax.linalg import sym

BACKENDS = ("auto", "pallas", "xla")


def _residual(s, q, a, g, n):
  """F(S) = A^T S + S A - S G S + Q and S G S."""
  sa = lo.mul(s, a, n)
  sgs = lo.mul(lo.mul(s, g, n), s, n, sym_out=True)
  f = [lo.add(lo.add(lo.add(sa[j * n + i], sa[i * n + j]), -sgs[i * n + j]), q[i * n + j])
       for i in range(n) for j in range(n)]
  return f, sgs


def _smith(ac, f, n, max_doublings, while_any):
  """X with `A_c^T X + X A_c + F = 0` (`care_path.solve_lyapunov_smith`) and stable-ness.

  Iteration 0 forms `X = 2 p N^T F N`, `U = I + 2 p N`; the others double,
  `X <- X + U^T X U`, `U <- U U`: one loop body (one copy of the products in the program).
  """
  p = jnp.exp(lo.logabsdet(ac, n) / n)
  nm = lo.inverse(lo.lin(1.0, ac, -1.0, lo.lin(0.0, ac, p, lo.eye(n))), n)
  tol = float(jnp.finfo(f[0].dtype).eps)

  def cond(st):
    k, _, u_ = st
    return (k <= max_doublings) & ((k == 0) | while_any(lo.norm1(u_, n) > tol))

  def body(st):
    # Iteration 0's operands are formed inside the loop from N, p and F (already live),
    # so that only N is kept alive beside X and U (registers, in the kernel).
    k, x_, u_ = st
    x_ = lo.unpack(x_, n)
    first = k == 0
    v = lo.where(first, nm, u_)
    w = lo.where(first, lo.lin(0.0, f, 2.0 * p, f), x_)
    zero = jnp.zeros_like(x_[0])
    x_ = lo.lin(1.0, lo.where(first, [zero] * (n * n), x_), 1.0,
              lo.mul(lo.mul(lo.t(v, n), w, n), v, n, sym_out=True))
    u0 = lo.lin(1.0, lo.eye(n), 2.0, lo.lin(0.0, nm, p, nm))
    return k + 1, lo.pack(x_, n), lo.where(first, u0, lo.mul(u_, u_, n))

  zero = [jnp.zeros_like(e) for e in lo.pack(f, n)]
  u_init = [jnp.zeros_like(e) for e in nm]
  _, x, u = jax.lax.while_loop(cond, body, (jnp.int32(0), zero, u_init))
  return lo.unpack(x, n), lo.norm1(u, n) <= float(np.sqrt(tol))


def _step(s1, s2, q, a, g, n, opts, while_any):
  """One step t >= 1 (`care_path._solve_path`'s step) for lanes: returns (s1, s2) of the next
  step and this step's S, relative residual, ok flag and Newton updates."""
  max_newton, newton_tol, rtol, max_doublings = opts
  stall_tol = float(np.sqrt(newton_tol))
  pred = lo.lin(2.0, s1, -1.0, s2)
  f1, sgs1 = _residual(s1, q, a, g, n)
  fp, sgsp = _residual(pred, q, a, g, n)
  g1 = lo.fro(sgs1)
  use_pred = lo.fro(fp) < lo.fro(f1)
  jump = lo.fro(lo.lin(1.0, s1, -1.0, s2)) / lo.fro(s1)
  dt = f1[0].dtype
  inf = jnp.full_like(f1[0], jnp.inf)
  zero_i = jnp.zeros(f1[0].shape, jnp.int32)

  def cond(st):
    k, _, _, _, _, done, _, _ = st
    return (k < max_newton) & while_any(~done)

  def body(st):
    k, s, f, sgs_norm, delta_prev, done, from_pred, nk = st
    s, f = lo.unpack(s, n), lo.unpack(f, n)
    ac = lo.lin(1.0, a, -1.0, lo.mul(g, s, n))
    e, stable = _smith(ac, f, n, max_doublings, while_any)
    s_new = lo.symmetrize(lo.lin(1.0, s, 1.0, e), n)
    delta = lo.fro(e) / lo.fro(s_new)
    f_new, sgs_new = _residual(s_new, q, a, g, n)
    stalled = (delta < stall_tol) & (delta > 0.5 * delta_prev)
    next_update = jnp.where(jnp.isfinite(delta_prev),
                            delta * jnp.square(delta / delta_prev), inf)
    restart = from_pred & (~jnp.isfinite(delta) | (delta > 3 * jump))
    stop = (~(delta > newton_tol) | (next_update < 0.1 * newton_tol) | stalled) & ~restart
    active = ~done  # finished lanes keep their state
    s_out = lo.where(active, lo.where(restart, s1, s_new), s)
    f_out = lo.where(active, lo.where(restart, f1, f_new), f)
    g_out = jnp.where(active, jnp.where(restart, g1, lo.fro(sgs_new)), sgs_norm)
    return (k + 1, lo.pack(s_out, n), lo.pack(f_out, n), g_out,
            jnp.where(active, jnp.where(restart, inf, delta), delta_prev),
            done | (active & stop), from_pred & ~(active & restart),
            nk + active.astype(jnp.int32))

  s0 = lo.where(use_pred, pred, s1)
  f0 = lo.where(use_pred, fp, f1)
  sgs0 = jnp.where(use_pred, lo.fro(sgsp), g1)
  st = (jnp.int32(0), lo.pack(s0, n), lo.pack(f0, n), sgs0, inf, jnp.zeros(f1[0].shape, bool),
        use_pred, zero_i)
  _, s, f, sgs_norm, _, done, _, nk = jax.lax.while_loop(cond, body, st)
  s, f = lo.unpack(s, n), lo.unpack(f, n)
  scale = lo.fro(q) + 2 * lo.fro(lo.mul(lo.t(a, n), s, n)) + sgs_norm
  res = lo.fro(f) / jnp.maximum(scale, jnp.finfo(dt).tiny)
  finite = lo.all_finite(s)
  pd = lo.positive_definite(s, n)
  ok = done & finite & (res < rtol) & pd
  usable = ~ok & finite & pd
  s1_next = lo.where(ok | usable, s, s1)
  s2_next = lo.where(ok, s1, lo.where(usable, s, s2))
  return s1_next, s2_next, s, res, ok, nk


def constants(a, b, r):
  """Concrete A and G = B R^{-1} B^T as tuples of Python floats (their zero and unit entries
  are then skipped when the kernel is traced), else None each."""
  if not all(_validate.is_concrete(x) for x in (a, b, r)):
    return None, None
  a, b, r = (np.asarray(x, np.float64) for x in (a, b, r))
  g = b @ np.linalg.solve(0.5 * (r + r.T), b.T)
  return tuple(float(v) for v in a.reshape(-1)), tuple(float(v) for v in g.reshape(-1))


# --- Backends.

def _run_xla(q_t, s0, a_c, g_c, a, g, n, opts):
  """q_t: (T, P, B) upper triangles (P = n (n + 1) / 2); s0: (P, B). Returns S (T, P, B),
  residual, ok, Newton updates (T, B)."""
  a_l = a_c if a_c is not None else [a.reshape(-1)[i] for i in range(n * n)]
  g_l = g_c if g_c is not None else [g.reshape(-1)[i] for i in range(n * n)]
  t_len, npk, bsz = q_t.shape

  def body(t, st):
    s1, s2, s_all, r_all, ok_all, k_all = st
    q = lo.unpack([q_t[t, e] for e in range(npk)], n)
    s1n, s2n, s, res, ok, nk = _step(lo.unpack(list(s1), n), lo.unpack(list(s2), n), q, a_l, g_l,
                                     n, opts, jnp.any)
    return (jnp.stack(lo.pack(s1n, n)), jnp.stack(lo.pack(s2n, n)),
            s_all.at[t].set(jnp.stack(lo.pack(s, n))), r_all.at[t].set(res),
            ok_all.at[t].set(ok), k_all.at[t].set(nk))

  init = (s0, s0, jnp.zeros_like(q_t).at[0].set(s0), jnp.zeros((t_len, bsz), q_t.dtype),
          jnp.zeros((t_len, bsz), bool), jnp.zeros((t_len, bsz), jnp.int32))
  _, _, s_all, r_all, ok_all, k_all = jax.lax.fori_loop(1, t_len, body, init)
  return s_all, r_all, ok_all, k_all


def _run_pallas(q_t, s0, a_c, g_c, a, g, n, opts, block, num_warps):
  """`_run_xla` as one Triton kernel: `block` lanes per program, the T loop inside."""
  t_len, npk, bsz = q_t.shape
  nn = n * n

  def kernel(q_ref, s0_ref, ag_ref, s_ref, r_ref, ok_ref, k_ref):
    a_l = a_c if a_c is not None else [ag_ref[0, e] for e in range(nn)]
    g_l = g_c if g_c is not None else [ag_ref[1, e] for e in range(nn)]
    s_init = [s0_ref[e, :] for e in range(npk)]
    for e in range(npk):
      s_ref[0, e, :] = s_init[e]

    def body(t, st):
      s1, s2 = lo.unpack(list(st[:npk]), n), lo.unpack(list(st[npk:]), n)
      q = lo.unpack([q_ref[t, e, :] for e in range(npk)], n)
      s1n, s2n, s, res, ok, nk = _step(s1, s2, q, a_l, g_l, n, opts, lo.any_lane)
      for e, v in enumerate(lo.pack(s, n)):
        s_ref[t, e, :] = v
      r_ref[t, :] = res
      ok_ref[t, :] = ok.astype(jnp.int32)
      k_ref[t, :] = nk
      return tuple(lo.pack(s1n, n)) + tuple(lo.pack(s2n, n))

    jax.lax.fori_loop(1, t_len, body, tuple(s_init) + tuple(s_init))

  ag = jnp.stack([a.reshape(-1), g.reshape(-1)])
  spec3 = pl.BlockSpec((t_len, npk, block), lambda i: (0, 0, i))
  spec2 = pl.BlockSpec((t_len, block), lambda i: (0, i))
  s_all, r_all, ok_all, k_all = pl.pallas_call(
      kernel, grid=(bsz // block,),
      in_specs=[spec3, pl.BlockSpec((npk, block), lambda i: (0, i)),
                pl.BlockSpec((2, nn), lambda i: (0, 0))],
      out_specs=[spec3, spec2, spec2, spec2],
      out_shape=[jax.ShapeDtypeStruct(q_t.shape, q_t.dtype),
                 jax.ShapeDtypeStruct((t_len, bsz), q_t.dtype),
                 jax.ShapeDtypeStruct((t_len, bsz), jnp.int32),
                 jax.ShapeDtypeStruct((t_len, bsz), jnp.int32)],
      compiler_params=plgpu.CompilerParams(num_warps=num_warps, num_stages=1),
  )(q_t, s0, ag)
  return s_all, r_all, ok_all.astype(bool), k_all


def _fall_back(out: care.CareResult, a, b, q, r, max_iter, refine, rtol, chunk):
  """Solves again from scratch every failed step t >= 1, `chunk` at a time over the batch."""
  bsz, t_len = out.converged.shape
  pending = (~out.converged).at[:, 0].set(False).reshape(-1)
  q_flat = q.reshape((-1,) + q.shape[2:])
  solve = jax.vmap(lambda q_: care._solve(a, b, q_, r, max_iter, refine, rtol))

  def cond(st):
    return jnp.any(st[1])

  def body(st):
    flat, pending = st
    idx = jnp.nonzero(pending, size=chunk, fill_value=0)[0]
    valid = jnp.arange(chunk) < jnp.sum(pending)
    new = solve(q_flat[idx])
    flat = jax.tree.map(lambda old, nw: old.at[idx].set(jnp.where(
        valid.reshape((-1,) + (1,) * (nw.ndim - 1)), nw, old[idx])), flat,
        new._replace(fallback=jnp.ones(chunk, bool)))
    return flat, pending.at[idx].set(jnp.where(valid, False, pending[idx]))

  flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), out)
  flat, _ = jax.lax.while_loop(cond, body, (flat, pending))
  return jax.tree.map(lambda x: x.reshape((bsz, t_len) + x.shape[1:]), flat)


def _solve_paths(a, b, q, r, static):
  (consts, max_newton, newton_tol, rtol, max_iter, refine, max_doublings, backend, block,
   num_warps, fallback_chunk) = static
  bsz = q.shape[0]
  if backend == "pallas" and bsz % block:  # pad the batch with copies of its last lane
    pad = jnp.repeat(q[-1:], block - bsz % block, axis=0)
    out = _solve_paths(a, b, jnp.concatenate([q, pad]), r, static)
    return jax.tree.map(lambda x: x[:bsz], out)
  _, t_len, n, _ = q.shape
  a_c, g_c = consts
  g = care._gain_matrix(b, sym(r))
  first = jax.vmap(lambda q0: care._solve(a, b, q0, r, max_iter, refine, rtol))(q[:, 0])
  iu = np.triu_indices(n)
  q_t = jnp.transpose(q[:, :, iu[0], iu[1]], (1, 2, 0))  # (T, P, B)
  s0 = first.S[:, iu[0], iu[1]].T
  opts = (max_newton, newton_tol, rtol, max_doublings)
  if backend == "pallas":
    s_t, res, ok, k = _run_pallas(q_t, s0, a_c, g_c, a, g, n, opts, block, num_warps)
  else:
    s_t, res, ok, k = _run_xla(q_t, s0, a_c, g_c, a, g, n, opts)
  s_up = jnp.transpose(s_t, (2, 0, 1))  # (B, T, P)
  s = jnp.zeros((bsz, t_len, n, n), q.dtype).at[:, :, iu[0], iu[1]].set(s_up)
  s = s.at[:, :, iu[1], iu[0]].set(s_up)
  s = s.at[:, 0].set(first.S)
  out = care.CareResult(
      S=s, residual=res.T.at[:, 0].set(first.residual),
      converged=ok.T.at[:, 0].set(first.converged),
      iterations=k.T.at[:, 0].set(first.iterations), fallback=jnp.zeros((bsz, t_len), bool))
  return _fall_back(out, a, b, q, r, max_iter, refine, rtol, fallback_chunk)


def _paths_vjp(s, a, b, q, r, sbar):
  """`care_path.path_vjp` per trajectory; the shared A, B, R's cotangents summed over B."""
  da, db, dq, dr = jax.vmap(care_path.path_vjp, (0, None, None, 0, None, 0))(s, a, b, q, r, sbar)
  return da.sum(0), db.sum(0), dq, dr.sum(0)


_care_paths = care_path.with_implicit_vjp(_solve_paths, _paths_vjp)


def solve_care_paths(a, b, q, r, *, max_newton: int = 6, newton_tol: float | None = None,
                     rtol: float | None = None, max_iter: int = 40, refine: int = 1,
                     max_doublings: int = 24, backend: str = "auto", block: int = 32,
                     num_warps: int = 1, fallback_chunk: int | None = None) -> care.CareResult:
  """Solves Eq. (21) at every step of B trajectories, warm-starting Newton along t.

  Args:
    a: (n, n) system matrix, shared by the batch.
    b: (n, m) input matrix, shared.
    q: (B, T, n, n) symmetric positive definite state weights `Q_t` (Eq. (18)).
    r: (m, m) SPD input weight, shared by every step and trajectory.
    max_newton: static cap on Newton updates per step t >= 1 (steps over it fall back).
    newton_tol, rtol: as `care_path.solve_care_path`.
    max_iter, refine: budgets of the full solves at t = 0 and at fallback steps.
    max_doublings: static cap on Smith's doublings per Newton update.
    backend: "auto", "pallas" (GPU) or "xla" (module docstring). Either compiles one
      large program: minutes for "xla" on a CPU, where `care_path` is the faster choice.
    block, num_warps: static, the Pallas kernel's lanes per program and warps per program
      (B is padded to a multiple of block).
    fallback_chunk: static, fallback solves per loop iteration (default max(64, B T / 256)).

  Returns:
    `care.CareResult` with (B, T) leading axes: S (B, T, n, n), residual, converged,
    iterations (Newton updates; sign steps at t = 0 and at fallbacks), fallback (B, T).

  Raises:
    ValueError: bad shapes, non-finite (concrete) values, non-SPD R, bad budgets, unknown
      backend, "pallas" off a GPU.
  """
  if np.ndim(q) != 4:
    raise ValueError(f"q: expected shape (B, T, n, n), got {np.shape(q)}")
  a, b, _, r = care.check_riccati_inputs(a, b, q[0, 0], r)
  q = jnp.asarray(q, a.dtype)
  for name, v in (("max_newton", max_newton), ("max_iter", max_iter),
                  ("max_doublings", max_doublings), ("block", block),
                  ("num_warps", num_warps)):
    if not isinstance(v, int) or v < 1:
      raise ValueError(f"{name}: expected a positive int, got {v!r}")
  if backend not in BACKENDS:
    raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
  if backend == "auto":
    backend = "pallas" if jax.default_backend() == "gpu" else "xla"
  if backend == "pallas" and jax.default_backend() != "gpu":
    raise ValueError("backend: 'pallas' needs a GPU")
  bsz, t_len = q.shape[:2]
  newton_tol = (care_path.default_newton_tol(a.dtype) if newton_tol is None
                else float(newton_tol))
  rtol = care.default_rtol(a.dtype) if rtol is None else float(rtol)
  chunk = fallback_chunk or max(64, bsz * t_len // 256)
  static = (constants(a, b, r), max_newton, newton_tol, rtol, max_iter, refine, max_doublings,
            backend, block, num_warps, int(chunk))
  return _care_paths(a, b, q, r, static)


def solve_batched(a, b, q, r, *, consts, max_newton, newton_tol, rtol, max_iter, refine,
                  max_doublings: int = 24, backend: str = "auto", block: int = 32,
                  num_warps: int = 1) -> care.CareResult:
  """`solve_care_paths` on checked arrays, without its gradient rule (for a caller with its
  own: `care_path.solve_care_path`'s vmap); `consts` from `constants(a, b, r)`."""
  if backend == "auto":
    backend = "pallas" if jax.default_backend() == "gpu" else "xla"
  bsz, t_len = q.shape[:2]
  chunk = max(64, bsz * t_len // 256)
  return _solve_paths(a, b, q, r, (consts, max_newton, newton_tol, rtol, max_iter, refine,
                                   max_doublings, backend, block, num_warps, int(chunk)))
