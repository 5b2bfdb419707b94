"""impedance_gains (Eqs. (5), (18)-(22)) against scipy, the optimal steady state, closed-loop
simulation, finite differences and bad input."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate as si
import scipy.linalg as sl

from tpgmm_jax import gains
from tpgmm_jax.system import discretize, force_augmented_system

T, DT = 40, 0.025
# The paper's Eq. (18) on the whole covariance ("full" coupling), checked against scipy;
# the default "passive" coupling has tests of its own below.
_gains = jax.jit(functools.partial(gains.impedance_gains, coupling="full"),
                 static_argnames=("mode", "feedforward", "substeps"))


def _call(ref, cov, r, mode="infinite", rate=None, cov_reg=1e-12):
  """One compiled variant per mode: per-step R, explicit rate and regularizer."""
  r = np.broadcast_to(r, (T,) + np.shape(r)[-2:])
  rate = np.zeros_like(ref) if rate is None else rate
  return _gains(ref, cov, r, dt=DT, mode=mode, reference_rate=rate, cov_reg=cov_reg)


def _spd(rng, n, cond=10.0):
  u, _ = np.linalg.qr(rng.normal(size=(n, n)))
  return u @ np.diag(np.logspace(0, np.log10(cond), n)) @ u.T


def _paper(dim=3):
  return tuple(np.asarray(x) for x in force_augmented_system(dim))


def _split(k_full, d):
  return k_full[:d, :d], k_full[:d, d:2 * d], k_full[:d, 2 * d:], k_full[d:]


def test_infinite_mode_matches_scipy_per_step():
  """Per-step full SPD R_t, covariances with cond up to 1e8 (regularizer off)."""
  rng = np.random.default_rng(0)
  a, b = _paper()
  conds = np.logspace(0, 8, T)
  cov = np.stack([1e-3 * _spd(rng, 9, c) for c in conds])
  r = np.stack([0.01 * _spd(rng, 6, 3.0) for _ in range(T)])
  ref = rng.normal(size=(T, 9))
  out = _call(ref, cov, r, cov_reg=0.0)
  assert bool(jnp.all(out.converged))
  q = np.asarray(jax.vmap(lambda c: gains.precision_from_covariance(c, 0.0))(cov))
  for t in range(0, T, 3):
    s_ref = sl.solve_continuous_are(a, b, q[t], r[t])
    np.testing.assert_allclose(out.riccati[t], s_ref, rtol=1e-9,
                               atol=1e-9 * np.abs(s_ref).max())
    kp, kv, kf, kh = _split(np.linalg.solve(r[t], b.T @ s_ref), 3)
    for got, want in ((out.stiffness, kp), (out.damping, kv), (out.force_gain, kf),
                      (out.human_gain, kh)):
      np.testing.assert_allclose(got[t], want, rtol=1e-8, atol=1e-9 * np.abs(want).max())


def test_precision_from_covariance():
  rng = np.random.default_rng(1)
  cov = _spd(rng, 9, 1e4)
  np.testing.assert_allclose(gains.precision_from_covariance(cov, 0.0), np.linalg.inv(cov),
                             rtol=1e-11, atol=1e-11 * 1e4)
  q = np.asarray(gains.precision_from_covariance(_spd(rng, 9, 1e16) * 1e-3, 1e-8))
  assert np.linalg.cond(q) < 1 + 9 / 1e-8  # the documented bound
  np.testing.assert_allclose(q, q.T, rtol=0, atol=0)


def _kkt_steady_state(a, b, q, r, c):
  """min e^T Q e + nu^T R nu subject to A e + B nu + c = 0."""
  n, m = b.shape
  kkt = np.block([[2 * q, np.zeros((n, m)), a.T], [np.zeros((m, n)), 2 * r, b.T],
                  [a, b, np.zeros((n, n))]])
  sol = np.linalg.solve(kkt, np.concatenate([np.zeros(n + m), -c]))
  return sol[:n], sol[n:n + m]


def _acceleration_reference(acc):
  t = np.arange(T)[:, None] * DT
  ref = np.concatenate([0.5 * acc * t**2, acc * t, np.zeros_like(t * acc)], axis=1)
  rate = np.concatenate([acc * t, np.broadcast_to(acc, t.shape[:1] + acc.shape),
                         np.zeros_like(t * acc)], axis=1)
  return ref, rate


@pytest.mark.parametrize("diagonal", [True, False])
def test_feedforward_reaches_optimal_steady_state(diagonal):
  """A constant-acceleration reference (c = A zbar - zbar' = [0; -a; 0] constant).

  The closed loop under Eq. (19) with d = (A - G S)^{-T} S c settles on the optimal steady
  state (the equality-constrained minimizer of the stage cost); with a block-diagonal Q the
  position and velocity errors vanish (no lag), while feedback alone lags.
  """
  rng = np.random.default_rng(2)
  a, b = _paper()
  acc = np.array([1.0, -2.0, 0.5])
  ref, rate = _acceleration_reference(acc)
  sigma = (np.diag([1e-4] * 3 + [1e-2] * 3 + [1.0] * 3) if diagonal
           else 1e-3 * _spd(rng, 9, 1e3))
  r = 0.01 * np.eye(6)
  out = _call(ref, np.broadcast_to(sigma, (T, 9, 9)), r, rate=rate)
  k = np.concatenate([np.concatenate([out.stiffness[5], out.damping[5], out.force_gain[5]], 1),
                      out.human_gain[5]], 0)
  ff = np.concatenate([out.feedforward[5], out.human_feedforward[5]])
  c = np.concatenate([np.zeros(3), -acc, np.zeros(3)])
  acl = a - b @ k
  e_ss = -np.linalg.solve(acl, b @ ff + c)
  q = np.asarray(gains.precision_from_covariance(sigma))
  e_opt, nu_opt = _kkt_steady_state(a, b, q, r, c)
  np.testing.assert_allclose(e_ss, e_opt, rtol=1e-7, atol=1e-9)
  np.testing.assert_allclose(-k @ e_ss + ff, nu_opt, rtol=1e-7, atol=1e-9)
  lag = -np.linalg.solve(acl, c)  # feedback only
  if diagonal:
    assert np.max(np.abs(e_ss[:6])) < 1e-10
    assert np.max(np.abs(lag[:3])) > 1e-3

  else:
    return

  # simulate the force-augmented system, robot and simulated human both on Eq. (19)
  def rhs(t, z):
    zbar = np.concatenate([0.5 * acc * t**2, acc * t, np.zeros(3)])
    return a @ z + b @ (-k @ (z - zbar) + ff)

  settle = 25.0 / np.min(np.abs(np.linalg.eigvals(acl).real))  # e^-25 of the slowest mode
  assert settle < 60.0
  sim = si.solve_ivp(rhs, (0.0, settle), ref[0], rtol=1e-11, atol=1e-12, method="DOP853")
  tf = sim.t[-1]
  err = sim.y[:, -1] - np.concatenate([0.5 * acc * tf**2, acc * tf, np.zeros(3)])
  np.testing.assert_allclose(err, e_opt, rtol=1e-5, atol=1e-6)


def _sinusoid():
  t = np.arange(T)[:, None] * DT
  w = np.array([4.0, 3.0, 2.0])
  ref = np.concatenate([np.sin(w * t), w * np.cos(w * t), np.zeros((T, 3))], axis=1)
  rate = np.concatenate([w * np.cos(w * t), -w**2 * np.sin(w * t), np.zeros((T, 3))], axis=1)
  return ref, rate


def _sinusoid_at(t):
  w = np.array([4.0, 3.0, 2.0])
  return np.concatenate([np.sin(w * t), w * np.cos(w * t), np.zeros(3)])


def _rollout(out, ref, use_ff, mode):
  """Eq. (16) under Eq. (19) (robot and simulated human), gains held over each step.

  "finite" gains are discrete-time optimal: the exactly sampled system with a zero-order hold.
  The continuous modes act continuously on the state (an ODE solve per step).
  """
  a, b = force_augmented_system(3)
  a, b = np.asarray(a), np.asarray(b)
  ad, bd = (np.asarray(x) for x in discretize(a, b, DT))
  z = np.array(ref[0])
  errs = []
  for t in range(T - 1):
    k = np.concatenate([np.concatenate([out.stiffness[t], out.damping[t], out.force_gain[t]],
                                       1), out.human_gain[t]], 0)
    ff = np.concatenate([out.feedforward[t], out.human_feedforward[t]]) * use_ff
    if mode == "finite":
      z = ad @ z + bd @ (-k @ (z - ref[t]) + ff)
    else:
      def rhs(tau, y, k=k, ff=ff):
        return a @ y + b @ (-k @ (y - _sinusoid_at(tau)) + ff)
      z = si.solve_ivp(rhs, (t * DT, (t + 1) * DT), z, rtol=1e-9, atol=1e-12).y[:, -1]
    errs.append(z - ref[t + 1])
  return np.array(errs)


@pytest.mark.parametrize("mode", ["infinite", "finite", "finite_ode"])
def test_moving_reference_tracked(mode):
  """A sinusoidal reference on the exactly sampled Eq. (16): the feedforward removes the lag."""
  ref, rate = _sinusoid()
  sigma = np.diag([1e-4] * 3 + [1e-2] * 3 + [1.0] * 3)
  out = _call(ref, np.broadcast_to(sigma, (T, 9, 9)), 0.01 * np.eye(6), mode, rate)
  assert bool(jnp.all(out.converged))
  with_ff = np.max(np.abs(_rollout(out, ref, 1.0, mode)[:, :3]))
  without = np.max(np.abs(_rollout(out, ref, 0.0, mode)[:, :3]))
  assert without > 1e-3
  assert with_ff < 0.1 * without, (with_ff, without)


def test_finite_modes_equal_stationary_solutions_for_constant_cost():
  rng = np.random.default_rng(3)
  a, b = _paper()
  sigma = 1e-3 * _spd(rng, 9, 1e2)
  r = 0.01 * np.eye(6)
  cov = np.broadcast_to(sigma, (T, 9, 9))
  ref = np.zeros((T, 9))
  q = np.asarray(gains.precision_from_covariance(sigma))
  fin = _call(ref, cov, r, "finite")
  ad, bd = (np.asarray(x) for x in discretize(a, b, DT))
  s_d = sl.solve_discrete_are(ad, bd, q * DT, r * DT)
  k_d = np.linalg.solve(r * DT + bd.T @ s_d @ bd, bd.T @ s_d @ ad)
  np.testing.assert_allclose(fin.riccati[0], s_d, rtol=1e-8, atol=1e-9 * np.abs(s_d).max())
  np.testing.assert_allclose(fin.stiffness[0], k_d[:3, :3], rtol=1e-8, atol=1e-8)
  ode = _call(ref, cov, r, "finite_ode")
  s_c = sl.solve_continuous_are(a, b, q, r)
  np.testing.assert_allclose(ode.riccati[0], s_c, rtol=1e-8, atol=1e-9 * np.abs(s_c).max())


def test_vmap_over_trajectories_and_r_and_float32():
  rng = np.random.default_rng(4)
  refs = rng.normal(size=(2, T, 9))
  covs = np.stack([np.stack([1e-3 * _spd(rng, 9, 1e3) for _ in range(T)]) for _ in range(2)])
  rs = np.stack([gains.r_from_log_diag(rng.normal(size=6) + np.log(0.01)) for _ in range(2)])
  f = jax.jit(jax.vmap(functools.partial(gains.impedance_gains, dt=DT, coupling="full")))
  batch = f(refs, covs, rs)
  for i in range(2):
    one = _call(refs[i], covs[i], rs[i], rate=np.gradient(refs[i], DT, axis=0))
    np.testing.assert_allclose(batch.stiffness[i], one.stiffness, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(batch.feedforward[i], one.feedforward, rtol=1e-9, atol=1e-9)
  b32 = f(*(jnp.asarray(x, jnp.float32) for x in (refs, covs, rs)))
  assert b32.stiffness.dtype == jnp.float32 and bool(jnp.all(b32.converged))
  # float32 against float64 at the same covariance regularizer, so that only rounding is
  # measured. Each dtype's default (gains.default_cov_reg: 1e-6 float32, 1e-12 float64) adds
  # reg tr(Sigma)/n I to Sigma: at 1e-6 that raises Sigma's smallest eigenvalue (1e-3) by
  # 1.9e-4 relative. Against `batch` (float64's own default) the stiffness moved by 1.0e-4 of
  # its largest entry from that bias alone (Eq. (18) with the full covariance), the former
  # bound: the CPU passed at 9.96e-5, an H200 (jax 0.11.2) failed at 1.007e-4, the two
  # differing by rounding of ~1e-6.
  # Bound: Q = Sigma^{-1} by a backward-stable Cholesky solve has relative error up to about
  # eps32 cond(Sigma) (1.2e-4 here; cond(Sigma) = 1e3 bounds that of any block-diagonal part
  # of Sigma too), and S (the CARE solution, monotone in Q) and K = R^{-1} B^T S inherit it.
  # Measured on the CPU (jax 0.10.2, full covariance): Q 2.4e-5, stiffness 1.0e-5.
  # Not TF32: every matmul is Precision.HIGHEST; emulating TF32 in them gave 4e-4 and CARE
  # steps that did not converge, which the `converged` assert above catches.
  f64_reg32 = jax.jit(jax.vmap(functools.partial(
      gains.impedance_gains, dt=DT, cov_reg=gains.default_cov_reg(jnp.float32),
      coupling="full")))
  ref32 = f64_reg32(refs, covs, rs)
  rel = np.abs(np.asarray(b32.stiffness, np.float64) - ref32.stiffness) / np.max(
      np.abs(ref32.stiffness))
  assert np.max(rel) < np.finfo(np.float32).eps * np.max(np.linalg.cond(covs))


def test_r_parameterizations():
  rng = np.random.default_rng(5)
  r = 0.01 * _spd(rng, 6, 30.0)
  low = np.linalg.cholesky(r)
  params = np.tril(low, -1) + np.diag(np.log(np.diag(low)))
  np.testing.assert_allclose(gains.r_from_cholesky(params), r, rtol=1e-12, atol=1e-16)
  any_r = np.asarray(gains.r_from_cholesky(rng.normal(size=(6, 6))))
  assert np.min(np.linalg.eigvalsh(any_r)) > 0
  np.testing.assert_allclose(gains.r_from_log_diag(np.log([1.0, 2.0])), np.diag([1.0, 2.0]))


def _tuning_loss(params, cov, ref):
  out = gains.impedance_gains(ref, cov, gains.r_from_cholesky(params), dt=DT)
  return (jnp.sum(out.stiffness[:, 0, :]) + jnp.sum(out.damping ** 2)
          + jnp.sum(out.feedforward) + 0.1 * jnp.sum(out.human_gain))


def test_gradients_wrt_r_and_covariance():
  rng = np.random.default_rng(6)
  tg = 3
  ref = rng.normal(size=(tg, 3)) * 0.1
  cov = np.stack([0.1 * _spd(rng, 3, 10.0) for _ in range(tg)])
  params = np.tril(rng.normal(size=(2, 2)) * 0.3) + np.diag(np.log([0.05, 0.02]))
  loss = jax.jit(_tuning_loss)
  g_p, g_c = jax.jit(jax.grad(_tuning_loss, argnums=(0, 1)))(params, cov, ref)
  h = 1e-6
  for idx in [(0, 0), (1, 0), (1, 1)]:
    e = np.zeros_like(params)
    e[idx] = h
    fd = (loss(params + e, cov, ref) - loss(params - e, cov, ref)) / (2 * h)
    np.testing.assert_allclose(g_p[idx], fd, rtol=1e-6, atol=1e-8)
  for t, i, j in [(0, 0, 0), (1, 0, 2), (2, 1, 2), (2, 2, 2)]:
    e = np.zeros_like(cov)
    e[t, i, j] += h / 2
    e[t, j, i] += h / 2
    fd = (loss(params, cov + e, ref) - loss(params, cov - e, ref)) / (2 * h)
    np.testing.assert_allclose(0.5 * (g_c[t, i, j] + g_c[t, j, i]), fd, rtol=1e-6, atol=1e-6)


def test_bad_input_raises():
  ref = np.zeros((5, 9))
  cov = np.broadcast_to(np.eye(9), (5, 9, 9))
  r = 0.01 * np.eye(6)
  with pytest.raises(ValueError, match="reference"):
    gains.impedance_gains(np.zeros((5, 8)), cov, r, dt=DT)
  with pytest.raises(ValueError, match="covariance"):
    gains.impedance_gains(ref, cov[:4], r, dt=DT)
  with pytest.raises(ValueError, match="covariance"):
    gains.impedance_gains(ref, -cov, r, dt=DT)
  with pytest.raises(ValueError, match="R"):
    gains.impedance_gains(ref, cov, np.eye(4), dt=DT)
  with pytest.raises(ValueError, match="R"):
    gains.impedance_gains(ref, cov, -r, dt=DT)
  with pytest.raises(ValueError, match="R"):
    gains.impedance_gains(ref, cov, np.broadcast_to(r, (4, 6, 6)), dt=DT)
  with pytest.raises(ValueError, match="mode"):
    gains.impedance_gains(ref, cov, r, dt=DT, mode="lqr")
  with pytest.raises(ValueError, match="dt"):
    gains.impedance_gains(ref, cov, r, dt=0.0)
  with pytest.raises(ValueError, match="reference"):
    gains.impedance_gains(np.full((5, 9), np.nan), cov, r, dt=DT)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["finite", "finite_ode"])
def test_finite_mode_gradients_wrt_r(mode):
  """Through the DARE/CARE custom_vjp terminal and the backward scan (slow: two compiles)."""
  rng = np.random.default_rng(7)
  tg = 4
  ref = rng.normal(size=(tg, 3)) * 0.1
  cov = np.stack([0.1 * _spd(rng, 3, 10.0) for _ in range(tg)])

  def loss(log_diag):
    out = gains.impedance_gains(ref, cov, gains.r_from_log_diag(log_diag), dt=0.05, mode=mode)
    return jnp.sum(out.stiffness) + jnp.sum(out.damping) + jnp.sum(out.feedforward)

  x = np.log([0.05, 0.02])
  g = jax.jit(jax.grad(loss))(x)
  f = jax.jit(loss)
  h = 1e-6
  fd = [(f(x + h * e) - f(x - h * e)) / (2 * h) for e in np.eye(2)]
  np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)


def test_floor_covariance_blocks_and_dims():
  rng = np.random.default_rng(3)
  cov = np.stack([_spd(rng, 9, 1e3) for _ in range(2)])
  got = np.asarray(gains.floor_covariance(cov, [1e-4, 1e-3, 0.25]))
  want = cov + np.diag(np.repeat([1e-4, 1e-3, 0.25], 3))[None]
  np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)
  per_dim = np.arange(1, 10) * 1e-3
  np.testing.assert_allclose(np.asarray(gains.floor_covariance(cov[0], per_dim)),
                             cov[0] + np.diag(per_dim), rtol=0, atol=1e-15)
  with pytest.raises(ValueError, match="floor"):
    gains.floor_covariance(cov, [1e-4, 1e-3])
  with pytest.raises(ValueError, match="floor"):
    gains.floor_covariance(cov, [1e-4, -1e-3, 0.25])
  with pytest.raises(ValueError, match="covariance"):
    gains.floor_covariance(np.eye(8), [1.0, 1.0, 1.0])


def test_cov_floor_bounds_gains_of_a_degenerate_covariance():
  """Eq. (18) with a floor: a reg-sized covariance (1e-8) gives huge gains; with the floor
  F the gains equal scipy's CARE on Q = (Sigma + F)^{-1} and the Riccati solution is bounded
  by the one for Q = F^{-1} (the CARE solution is monotone in Q)."""
  rng = np.random.default_rng(4)
  a, b = _paper()
  t = 4
  floor = np.array([1e-4, 1e-3, 0.25])
  fdiag = np.repeat(floor, 3)
  cov = np.stack([1e-8 * _spd(rng, 9, 10.0) for _ in range(t)])
  cov[1] = cov[1] + np.diag(np.repeat([1e-2, 1e-8, 4.0], 3))  # position/force spread, not xd
  r = 0.01 * np.eye(6)
  ref = np.zeros((t, 9))
  fn = jax.jit(functools.partial(gains.impedance_gains, coupling="full"),
               static_argnames=("mode", "feedforward"))
  raw = fn(ref, cov, r, dt=DT, reference_rate=ref, cov_reg=0.0)
  out = fn(ref, cov, r, dt=DT, reference_rate=ref, cov_reg=0.0, cov_floor=floor)
  assert bool(jnp.all(out.converged))
  s_bound = sl.solve_continuous_are(a, b, np.diag(1.0 / fdiag), r)
  for i in range(t):
    s_ref = sl.solve_continuous_are(a, b, np.linalg.inv(cov[i] + np.diag(fdiag)), r)
    np.testing.assert_allclose(out.riccati[i], s_ref, rtol=1e-7,
                               atol=1e-9 * np.abs(s_ref).max())
    assert np.linalg.eigvalsh(s_bound - np.asarray(out.riccati[i])).min() > -1e-8 * np.abs(
        s_bound).max()
    kv = np.abs(np.linalg.eigvals(np.asarray(out.damping[i]))).max()
    kv_raw = np.abs(np.linalg.eigvals(np.asarray(raw.damping[i]))).max()
    assert kv <= 1.0001 * np.abs(np.linalg.eigvals(
        np.linalg.solve(r, b.T @ s_bound)[:3, 3:6])).max()
    assert kv_raw > 10 * kv


def _correlated_cov(rng, n=9, rho=0.85):
  """An SPD covariance whose force block is strongly correlated with the kinematics (as the
  GMR gives from a few demonstrations): f = rho-weighted copies of x and xd plus noise."""
  base = _spd(rng, n, 10.0) * 1e-3
  mix = np.eye(n)
  mix[6:, 0:3] = rho * 30.0 * rng.normal(size=(3, 3))
  mix[6:, 3:6] = rho * 10.0 * rng.normal(size=(3, 3))
  return mix @ base @ mix.T


def test_passive_coupling_is_scipy_on_the_decoupled_cost_and_bounds_kf():
  """"passive": the gains are scipy's CARE for Q = inverse of the covariance without its
  (x, xd)-f blocks, with sym(K^F) scaled to <= force_gain_bound where it exceeds it; the
  paper's full coupling on the same covariances gives K^F well above 1."""
  rng = np.random.default_rng(11)
  a, b = _paper()
  t = 6
  cov = np.stack([_correlated_cov(rng) for _ in range(t)])
  r = 0.01 * np.eye(6)
  ref = np.zeros((t, 9))
  fn = jax.jit(gains.impedance_gains, static_argnames=("coupling", "force_gain_bound"))
  out = fn(ref, cov, r, dt=DT, reference_rate=ref, cov_reg=0.0)
  full = fn(ref, cov, r, dt=DT, reference_rate=ref, cov_reg=0.0, coupling="full")
  assert bool(jnp.all(out.converged)) and bool(jnp.all(full.converged))
  sym_max = lambda k: np.linalg.eigvalsh(0.5 * (k + np.swapaxes(k, -1, -2)))[..., -1]  # noqa
  assert np.all(sym_max(np.asarray(out.force_gain)) <= 1.0 + 1e-9)
  assert np.max(sym_max(np.asarray(full.force_gain))) > 1.5
  for i in range(t):
    c = cov[i].copy()
    c[:6, 6:] = c[6:, :6] = 0.0
    s_ref = sl.solve_continuous_are(a, b, np.linalg.inv(c), r)
    k_ref = np.linalg.solve(r, b.T @ s_ref)[:3]
    np.testing.assert_allclose(out.stiffness[i], k_ref[:, :3], rtol=1e-7,
                               atol=1e-9 * np.abs(k_ref).max())
    np.testing.assert_allclose(out.damping[i], k_ref[:, 3:6], rtol=1e-7,
                               atol=1e-9 * np.abs(k_ref).max())
    kf = k_ref[:, 6:]
    scale = 1.0 / max(1.0, sym_max(kf))
    np.testing.assert_allclose(out.force_gain[i], scale * kf, rtol=1e-7, atol=1e-10)


def test_decoupled_force_gain_has_eigenvalues_in_the_unit_interval():
  """Without the cross terms K^F's eigenvalues lie in (0, 1) (random costs, scipy): the
  robot may cancel the partner's push, never reverse it; the bound only trims the few
  percent by which a non-symmetric K^F's symmetric part can exceed 1."""
  rng = np.random.default_rng(12)
  a, b = _paper()
  worst = 0.0
  for _ in range(200):
    m = rng.normal(size=(9, 9)) * np.exp(rng.uniform(-3, 3, 9))[:, None]
    c = m @ m.T + 1e-3 * np.eye(9)
    c[:6, 6:] = c[6:, :6] = 0.0
    rr = np.diag(np.repeat(10 ** rng.uniform(-3, 1, 2), 3))
    q = np.linalg.inv(c)
    s_ref = sl.solve_continuous_are(a, b, 0.5 * (q + q.T), rr)
    ev = np.linalg.eigvals(np.linalg.solve(rr, b.T @ s_ref)[:3, 6:])
    assert np.all(ev.real > 0)
    worst = max(worst, float(np.abs(ev).max()))
  assert worst < 1.0


def test_all_zero_covariance_is_rejected():
  r = 0.01 * np.eye(6)
  cov = np.tile(np.eye(9), (3, 1, 1))
  cov[1] = 0.0
  with pytest.raises(ValueError, match="all-zero"):
    gains.impedance_gains(np.zeros((3, 9)), cov, r, dt=DT)
  with pytest.raises(ValueError, match="coupling"):
    gains.impedance_gains(np.zeros((3, 9)), np.tile(np.eye(9), (3, 1, 1)), r, dt=DT,
                          coupling="none")


@pytest.mark.parametrize("dtype, tol", [(jnp.float64, 1e-9), (jnp.float32, 3e-5)])
def test_infinite_path_solver_equals_per_step_reference(dtype, tol):
  """The fast "infinite" solver for one R (Newton warm-started along t, care_path) against
  the paper's per-step solves (`care_solver="per_step"`) on a smooth trajectory with the
  default passive coupling and a floor: every gain and feedforward agrees to `tol` relative
  to its largest entry."""
  rng = np.random.default_rng(12)
  s = np.linspace(0.0, 1.0, T)[:, None, None]
  c0, c1 = 1e-3 * _spd(rng, 9, 1e4), 1e-3 * _spd(rng, 9, 1e4)
  cov = (1 - s) * c0 + s * c1 + 0.5 * np.sin(6 * s) ** 2 * 1e-3 * np.eye(9)
  ref = np.cumsum(rng.normal(size=(T, 9)) * 0.01, axis=0)
  args = [jnp.asarray(x, dtype) for x in (ref, cov, 0.01 * np.eye(6))]
  fn = jax.jit(gains.impedance_gains, static_argnames=("care_solver",))
  fast = fn(*args, dt=DT, cov_floor=(1e-4, 1e-3, 0.25), care_solver="path")
  slow = fn(*args, dt=DT, cov_floor=(1e-4, 1e-3, 0.25), care_solver="per_step")
  assert bool(jnp.all(fast.converged)) and bool(jnp.all(slow.converged))
  for name in ("stiffness", "damping", "force_gain", "human_gain", "feedforward", "riccati"):
    got, want = (np.asarray(getattr(o, name), np.float64) for o in (fast, slow))
    assert np.max(np.abs(got - want)) < tol * np.max(np.abs(want)), name
  with pytest.raises(ValueError, match="care_solver"):
    gains.impedance_gains(*args, dt=DT, care_solver="newton")
  with pytest.raises(ValueError, match="per_step"):
    gains.impedance_gains(args[0], args[1], jnp.broadcast_to(args[2], (T, 6, 6)), dt=DT,
                          care_solver="path")
