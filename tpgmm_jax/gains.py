"""The paper's optimal impedance gains along a trajectory (Section V, Eqs. (17)-(22)).

From the reference `zetabar_t`, GMR's covariance `Sigmahat_t` (Eqs. (14)-(15)) and `R_t`:
`Q_t = Sigmahat_t^{-1}` (Eq. (18), `tpgmm_jax.cost.state_weight`), the Riccati solution
`S_t`, the gain `K_t = R_t^{-1} B^T S_t` split into the robot's `[K^P, K^V, K^F]` (first d
rows, Eqs. (5), (20)) and the simulated human's (last d rows, Eq. (19)), and the
feedforward of a moving reference (Eq. (22)).

Eq. (22) (its signs are garbled in the paper): with `e = zeta - zetabar`,
`e' = A e + B nu + c`, `c = A zetabar - zetabar'` and the value `e^T S e - 2 d^T e`,
stationarity gives `(A - G S)^T d = S c`, `G = B R^{-1} B^T`, and
`nu = R^{-1} B^T (-S e + d)` (`feedforward_term`; tests/test_gains.py checks the sign on
the closed loop). For a consistent reference (`xdbar = xbar'`, `tg.time_reference`)
`c = [0; fbar - xdbar'; -fbar']`: the robot supplies the reference acceleration minus the
expected force.

Force coupling (`coupling`, docs/compliance.md): "passive" (default) drops the (x, xd)-f
cross-covariance before Q and bounds `lambda_max(sym K^F)` by `force_gain_bound`, so the
force port never pushes back harder than it is pushed; "full" is Eq. (18) as the paper has it.

Modes, one function each (`impedance_gains` validates, builds the cost, dispatches):
  "infinite" (`infinite_horizon_gains`): Eq. (21) at every step, as the paper; the CARE by
    the warm-started path solver (`care_path`, one R) or per step (`care`, vmapped over T).
  "finite" (`finite_horizon_gains`): the discrete-time tracking recursion on the exact
    discretization, the cost sampled as `Q_t dt`, `R_t dt` (`lqr.tracking_recursion`).
  "finite_ode" (`finite_ode_gains`): the continuous Riccati ODE backwards by RK4
    (`lqr.riccati_ode`); raise `substeps` for stiff costs.
  Both finite modes end with the infinite-horizon solution of the last step.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpgmm_jax import _validate, care, care_path, dare, lqr
from tpgmm_jax.cost import (  # noqa: F401  (Eq. (18)'s pieces, re-exported)
    decouple_force, default_cov_reg, floor_covariance, precision_from_covariance,
    r_from_cholesky, r_from_log_diag, state_weight)
from tpgmm_jax.linalg import mm, spd_solve, sym
from tpgmm_jax.system import discretize, force_augmented_system
from tpgmm_jax.types import ImpedanceGains

_MODES = ("infinite", "finite", "finite_ode")
COUPLINGS = ("passive", "full")
CARE_SOLVERS = ("auto", "path", "per_step")










def bound_force_gain(force_gain, bound):
  """(..., d, d) K^F scaled so that the symmetric part's largest eigenvalue is <= bound.

  `K^F <- K^F * bound / max(lambda_max(sym K^F), bound)`: unchanged where it already is
  within the bound (and then with the gradient of K^F alone).
  """
  lam = max_eigenvalue_sym(sym(force_gain))
  scale = bound / jnp.maximum(lam, bound)
  return force_gain * scale[..., None, None]


def _safe_sqrt(x, eps):
  """sqrt(x) for x >= 0 with a zero (not NaN) gradient where x <= eps."""
  pos = x > eps
  return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def max_eigenvalue_sym(s):
  """(...,) the largest eigenvalue of symmetric matrices (..., d, d), in closed form for
  d <= 3 (the trigonometric solution of the characteristic cubic), `eigvalsh` above.

  The closed form keeps every batch size on an accelerator (cuSolver's batched eigensolver
  refuses millions of 3 x 3 matrices: a sweep's lanes x control steps) and has finite
  gradients at repeated eigenvalues (guarded square roots and arccos).
  """
  d = s.shape[-1]
  if d == 1:
    return s[..., 0, 0]
  tiny = jnp.finfo(s.dtype).eps * (1.0 + jnp.max(jnp.abs(s), axis=(-1, -2)))
  if d == 2:
    m = 0.5 * (s[..., 0, 0] + s[..., 1, 1])
    q = 0.5 * (s[..., 0, 0] - s[..., 1, 1])
    return m + _safe_sqrt(q * q + s[..., 0, 1] ** 2, tiny ** 2)
  if d > 3:
    return jnp.linalg.eigvalsh(s)[..., -1]
  q = jnp.trace(s, axis1=-2, axis2=-1) / 3.0
  eye = jnp.eye(3, dtype=s.dtype)
  c = s - q[..., None, None] * eye
  p = _safe_sqrt(jnp.sum(c * c, axis=(-1, -2)) / 6.0, tiny ** 2)
  b = c / jnp.where(p > 0, p, 1.0)[..., None, None]
  r = 0.5 * jnp.linalg.det(b)
  phi = jnp.arccos(jnp.clip(r, -1.0 + 1e-6, 1.0 - 1e-6)) / 3.0
  return q + 2.0 * p * jnp.cos(phi)






def _check(reference, covariance, r, dt, mode):
  _validate.check_ndim("reference", reference, (2,), "(T, n)")
  t, n = np.shape(reference)
  if n % 3 != 0:
    raise ValueError(f"reference: expected (T, n) with n = 3 d, got n = {n}")
  d = n // 3
  _validate.check_shape("covariance", covariance, (t, n, n), "(T, n, n)")
  nd = _validate.check_ndim("R", r, (2, 3), "(2d, 2d) or (T, 2d, 2d)")
  _validate.check_shape("R", r, (t, 2 * d, 2 * d) if nd == 3 else (2 * d, 2 * d),
                        "(2d, 2d) or (T, 2d, 2d)")
  for name, x in (("reference", reference), ("covariance", covariance), ("R", r)):
    _validate.check_finite(name, x)
  _validate.check_spd("R", r)
  _check_psd("covariance", covariance)
  if mode not in _MODES:
    raise ValueError(f"mode: expected one of {_MODES}, got {mode!r}")
  if _validate.is_concrete(covariance):
    tr = np.trace(np.asarray(covariance, np.float64), axis1=-2, axis2=-1)
    if np.any(tr <= 0):
      raise ValueError(f"covariance: expected a non-zero covariance at every step, got "
                       f"{int(np.sum(tr <= 0))} all-zero step(s) (Q = Sigmahat^-1 is "
                       f"undefined there; pass cov_floor to bound it)")
  if np.ndim(dt) != 0 or (_validate.is_concrete(dt) and not float(dt) > 0):
    raise ValueError(f"dt: expected a positive scalar time step, got {dt!r}")
  return t, d


class RiccatiGains(NamedTuple):
  """One mode's solution along the trajectory, `nu_t = -gain_t e_t + feedforward_t`.

  Attributes:
    riccati: (T, n, n) `S_t`.
    gain: (T, 2d, n) the full gain (robot rows first, then the simulated human's).
    feedforward: (T, 2d) the feedforward input.
    converged: (T,) bool, the solver's flag per step.
    fallback: (T,) bool, the steps the path solver solved again per step (`care_path`).
  """

  riccati: jax.Array
  gain: jax.Array
  feedforward: jax.Array
  converged: jax.Array
  fallback: jax.Array


def feedforward_term(a, b, s, r, c):
  """Eq. (22) for one step: the gain `K = R^{-1} B^T S` (Eqs. (19)-(20)) and the
  feedforward vector `d = (A - B K)^{-T} S c` (n,), whose input is `R^{-1} B^T d`."""
  k = spd_solve(r, mm(b.T, s))
  return k, jnp.linalg.solve((a - mm(b, k)).T, mm(s, c[:, None]))[:, 0]


def infinite_horizon_gains(a, b, q, r, c, *, care_solver: str = "auto", max_iter: int = 40,
                           refine: int = 1) -> RiccatiGains:
  """The paper's controller: the infinite-horizon solution at every step, Eqs. (19)-(22).

  Eq. (21) `A^T S_t + S_t A - S_t G_t S_t + Q_t = 0` per step, the gain
  `K_t = R_t^{-1} B^T S_t` (Eqs. (19)-(20)) and the feedforward `R_t^{-1} B^T d_t`,
  `d_t = (A - G_t S_t)^{-T} S_t c_t` (Eq. (22), derived in the module docstring).

  Args:
    a: (n, n), b: (n, 2d) the system of Eq. (16).
    q: (T, n, n) SPD `Q_t` (Eq. (18)).
    r: (2d, 2d) one SPD R for every step, or (T, 2d, 2d) per step.
    c: (T, n) `c_t = A zetabar_t - zetabar'_t` (zeros: no feedforward).
    care_solver: "path" (Newton warm-started along t, with a per-step fallback for a step
      that does not converge, `care_path.solve_care_path`; needs one R), "per_step"
      (independent solves, `care.solve_care_result`) or "auto" (the default: path for one
      R on the CPU; per_step for a per-step R, and on an accelerator, where it is faster).
    max_iter, refine: budgets of the full CARE solves (`care.solve_care_result`).

  Returns:
    RiccatiGains with T rows.
  """
  if care_solver not in CARE_SOLVERS:
    raise ValueError(f"care_solver: expected one of {CARE_SOLVERS}, got {care_solver!r}")
  one_r = np.ndim(r) == 2
  if care_solver == "path" and not one_r:
    raise ValueError("care_solver: 'path' needs one R for every step, got R of shape "
                     f"{np.shape(r)}; use 'per_step'")
  # "auto": the path on the CPU (1.4-3.1x faster per rollout there), the per-step solves on
  # an accelerator, where the path's sequential small-matrix steps run at 0.2-0.8x their speed
  # (H100, B = 1,024-32,768 trajectories; benchmarks/RESULTS.md, "Library speed").
  use_path = one_r and (care_solver == "path" or (
      care_solver == "auto" and jax.default_backend() == "cpu"))
  rs = jnp.broadcast_to(r, q.shape[:1] + np.shape(r)[-2:])
  if use_path:
    res = care_path.solve_care_path(a, b, q, r, max_iter=max_iter, refine=refine)
  else:
    res = jax.vmap(lambda q_, r_: care.solve_care_result(
        a, b, q_, r_, max_iter=max_iter, refine=refine))(q, rs)
  k, dvec = jax.vmap(lambda s_, r_, c_: feedforward_term(a, b, s_, r_, c_))(res.S, rs, c)
  ff = jax.vmap(lambda r_, d_: spd_solve(r_, mm(b.T, d_[:, None]))[:, 0])(rs, dvec)
  return RiccatiGains(riccati=res.S, gain=k, feedforward=ff, converged=res.converged,
                      fallback=res.fallback)


def finite_ode_gains(a, b, q, r, c, dt, *, substeps: int = 4, max_iter: int = 40,
                     refine: int = 1) -> RiccatiGains:
  """Finite horizon in continuous time: the Riccati ODE backwards from Eq. (21) at t = T-1.

  `-S' = A^T S + S A - S G S + Q_t` and `-d' = (A - G S)^T d - S c_t` (the time-varying
  Eqs. (21)-(22), docs/notation.md, "Finite horizon"), RK4 with `substeps` per interval
  (`lqr.riccati_ode`), from the stationary solution of the last step; the gain and
  feedforward of Eqs. (19)-(20).

  Args:
    a, b, q, c: as `infinite_horizon_gains`. r: (T, 2d, 2d) SPD `R_t`.
    dt: time step between rows, s.
    substeps: RK4 steps per interval.
    max_iter, refine: budgets of the terminal CARE solve.

  Returns:
    RiccatiGains; `converged` is the terminal solve's flag and the finiteness of S_t.
  """
  s_end = care.solve_care_result(a, b, q[-1], r[-1], max_iter=max_iter, refine=refine)
  _, d_end = feedforward_term(a, b, s_end.S, r[-1], c[-1])
  sol = lqr.riccati_ode(a, b, q, r, c, dt, s_end.S, d_end, substeps=substeps)
  ok = s_end.converged & jnp.all(jnp.isfinite(sol.S), axis=(-1, -2))
  return RiccatiGains(riccati=sol.S, gain=sol.K, feedforward=sol.feedforward, converged=ok,
                      fallback=jnp.zeros(ok.shape, bool))


def finite_horizon_gains(a, b, q, r, reference, c, dt, *, max_iter: int = 40) -> RiccatiGains:
  """Finite horizon in discrete time: the tracking recursion on the sampled Eq. (16).

  The cost of Eq. (17) over the trajectory, sampled as `Q_t dt`, `R_t dt` on the exact
  discretization `(A_d, B_d)` (`system.discretize`), solved by the backward recursion of
  `lqr.tracking_recursion` from the DARE of the last step (its stationary tail: the
  reference continued with c held at its last value). Gains are the discrete-time optimal
  `nu_t = -K_t e_t + k_t`.

  Args:
    a, b, q, c: as `infinite_horizon_gains`. r: (T, 2d, 2d) SPD `R_t`.
    reference: (T, n) `zetabar_t` (zeros: no feedforward, with c zero too).
    dt: sampling period, s.
    max_iter: doubling budget of the terminal DARE.

  Returns:
    RiccatiGains; `converged` is the terminal solve's flag and the finiteness of S_t.
  """
  n = a.shape[-1]
  dt = jnp.asarray(dt, a.dtype)
  ad, bd = discretize(a, b, dt)
  qd, rd = q * dt, r * dt
  s_end = dare.solve_dare_result(ad, bd, qd[-1], rd[-1], max_iter=max_iter)
  # The tail after T holds c (the continuous c_{T-1}) constant; sampled exactly it is
  # c_d = int_0^dt expm(A s) ds c, and zetabar_T = A_d zetabar_{T-1} - c_d.
  eye = jnp.eye(n, dtype=a.dtype)
  c_end = mm(discretize(a, eye, dt)[1], c[-1][:, None])[:, 0]
  ref_next = mm(ad, reference[-1][:, None])[:, 0] - c_end
  ref_ext = jnp.concatenate([reference, ref_next[None]])
  # Stationary tail: d = (A_d - B_d K)^T (d - S c_d).
  acl = ad - mm(bd, dare._dare_gain(s_end.S, ad, bd, rd[-1]))
  d_end = jnp.linalg.solve(eye - acl.T, -mm(acl.T, mm(s_end.S, c_end[:, None])))
  sol = lqr.tracking_recursion(ad, bd, qd, rd, ref_ext, s_end.S, d_end[:, 0])
  ok = s_end.converged & jnp.all(jnp.isfinite(sol.S), axis=(-1, -2))
  return RiccatiGains(riccati=sol.S, gain=sol.K, feedforward=sol.feedforward, converged=ok,
                      fallback=jnp.zeros(ok.shape, bool))


def impedance_gains(reference, covariance, r, *, dt, mode: str = "infinite",
                    reference_rate=None, feedforward: bool = True, cov_reg=None,
                    cov_floor=None, coupling: str = "passive", force_gain_bound: float = 1.0,
                    substeps: int = 4, max_iter: int = 40, refine: int = 1,
                    care_solver: str = "auto") -> ImpedanceGains:
  """The paper's controller for a whole trajectory, Eqs. (5), (18)-(22).

  Validates, builds the cost (`Q_t = Sigmahat_t^{-1}` of Eq. (18) after the floor and the
  coupling, `c_t` of Eq. (22)), calls the mode's function (`infinite_horizon_gains`,
  `finite_horizon_gains`, `finite_ode_gains`) and splits its gain into ImpedanceGains.

  Args:
    reference: (T, n) desired state `zetabar_t = [xbar; xdbar; fbar]` (n = 3 d).
    covariance: (T, n, n) GMR covariance `Sigmahat_t` (SPD).
    r: (2d, 2d) or (T, 2d, 2d) SPD input weight `R_t` (`blockdiag(R^u, R^v)` in the paper,
      `0.01 I`), full matrices allowed.
    dt: time step between reference rows, seconds.
    mode: "infinite" (per-step CARE, the paper), "finite" (discrete recursion) or
      "finite_ode" (continuous Riccati ODE, RK4); see the module docstring.
    reference_rate: (T, n) `zetabar'`; default central differences of `reference` over dt.
    feedforward: False drops d (the slow-motion approximation of the paper).
    cov_reg: relative covariance regularizer, see `precision_from_covariance`.
    cov_floor: None, or (3,) / (n,) variances added to the covariance's diagonal before
      `Q = Sigmahat^{-1}` (Eq. (18)), see `floor_covariance`; bounds Q by `diag(1 / floor)`.
    coupling: "passive" (default) or "full" (the paper), see the module docstring.
    force_gain_bound: the bound on `lambda_max(sym K^F)` of "passive" coupling (> 0).
    substeps: RK4 substeps per interval ("finite_ode").
    max_iter, refine: Riccati solver budgets (care.solve_care_result).
    care_solver: "infinite" mode's CARE solver, "auto" (default) / "path" / "per_step"
      (see `infinite_horizon_gains`).

  Returns:
    ImpedanceGains, every field with a leading T. `converged[t]` is the CARE flag of step t
    ("infinite"), or the terminal solve's flag and the finiteness of S_t (finite modes);
    `care.count_failed(gains)` counts the False entries (also over a vmapped batch). In
    "finite" mode `feedforward` / `human_feedforward` are the discrete-time optimal `k_t`
    rows (u, v) and the gains are the discrete-time `K_t` rows.

  Raises:
    ValueError: bad shapes, non-finite values, non-SPD R or covariance (or an all-zero
      one), unknown mode, coupling or care_solver.
  """
  t, d = _check(reference, covariance, r, dt, mode)
  if coupling not in COUPLINGS:
    raise ValueError(f"coupling: expected one of {COUPLINGS}, got {coupling!r}")
  if care_solver not in CARE_SOLVERS:
    raise ValueError(f"care_solver: expected one of {CARE_SOLVERS}, got {care_solver!r}")
  if not (np.ndim(force_gain_bound) == 0 and float(force_gain_bound) > 0):
    raise ValueError(f"force_gain_bound: expected a positive scalar, got {force_gain_bound!r}")
  dtype = jnp.result_type(reference, covariance, r)
  reference = jnp.asarray(reference, dtype)
  covariance = jnp.asarray(covariance, dtype)
  r = sym(jnp.asarray(r, dtype))
  a, b = force_augmented_system(d, dtype)
  q = state_weight(covariance, cov_floor=cov_floor, coupling=coupling, cov_reg=cov_reg)
  if reference_rate is None:
    rate = (jnp.gradient(reference, jnp.asarray(dt, dtype), axis=0) if t > 1
            else jnp.zeros_like(reference))
  else:
    _validate.check_shape("reference_rate", reference_rate, (t, 3 * d), "(T, n)")
    rate = jnp.asarray(reference_rate, dtype)
  c = mm(reference, a.T) - rate  # c = A zetabar - zetabar'
  if not feedforward:
    c = jnp.zeros_like(c)

  if mode == "infinite":
    sol = infinite_horizon_gains(a, b, q, r, c, care_solver=care_solver, max_iter=max_iter,
                                 refine=refine)
  else:
    rs = jnp.broadcast_to(r, (t, 2 * d, 2 * d))
    if mode == "finite_ode":
      sol = finite_ode_gains(a, b, q, rs, c, dt, substeps=substeps, max_iter=max_iter,
                             refine=refine)
    else:
      ref_src = reference if feedforward else jnp.zeros_like(reference)
      sol = finite_horizon_gains(a, b, q, rs, ref_src, c, dt, max_iter=max_iter)

  g = split_gains(reference, sol.gain, sol.feedforward, sol.riccati, sol.converged,
                  sol.fallback)
  if coupling == "passive":
    g = g._replace(force_gain=bound_force_gain(g.force_gain, jnp.asarray(force_gain_bound,
                                                                         dtype)))
  # A non-finite gain is a failed step, whatever the solver said (a NaN never goes unflagged).
  finite = (jnp.all(jnp.isfinite(sol.gain), axis=(-1, -2))
            & jnp.all(jnp.isfinite(sol.feedforward), axis=-1)
            & jnp.all(jnp.isfinite(g.force_gain), axis=(-1, -2)))
  return g._replace(converged=g.converged & finite)


def split_gains(reference, gain, feedforward, riccati, converged,
                fallback=None) -> ImpedanceGains:
  """Eqs. (19)-(20): the full gain `K_t = R_t^{-1} B^T S_t` (T, 2d, 3d) and feedforward
  (T, 2d) split into the robot's rows, `[K^P, K^V, K^F]` and `u_ff` of Eq. (5) (first d),
  and the simulated human's (last d rows, Eq. (19)'s second block)."""
  d = gain.shape[-2] // 2
  return ImpedanceGains(
      reference=reference, stiffness=gain[:, :d, :d], damping=gain[:, :d, d:2 * d],
      force_gain=gain[:, :d, 2 * d:], feedforward=feedforward[:, :d],
      human_gain=gain[:, d:, :], human_feedforward=feedforward[:, d:], riccati=riccati,
      converged=converged, fallback=fallback)


def _check_psd(name, x):
  """Raises when a concrete x (..., n, n) is asymmetric or has a negative eigenvalue."""
  if not _validate.is_concrete(x):
    return
  arr = np.asarray(x, np.float64)
  scale = max(float(np.max(np.abs(arr))), 1e-300)
  if not np.allclose(arr, np.swapaxes(arr, -1, -2), rtol=0.0, atol=1e-6 * scale):
    raise ValueError(f"{name}: expected symmetric matrices, got an asymmetric one")
  eig_min = float(np.min(np.linalg.eigvalsh(arr)))
  if eig_min < -1e-9 * scale:
    raise ValueError(f"{name}: expected positive semi-definite matrices, smallest "
                     f"eigenvalue {eig_min:.3g}")
