"""The cost of Eq. (18): R shaped over time reduces to constant R; its gradient matches
finite differences through the gains (float64)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tpgmm_jax import cost, gains

T, DT = 12, 0.05


def _problem(seed=0):
  """A smooth reference and SPD covariances (T, 9, 9), float64."""
  rng = np.random.default_rng(seed)
  t = np.arange(T) * DT
  ref = np.zeros((T, 9))
  ref[:, 0] = 0.3 * np.sin(t)
  ref[:, 3] = 0.3 * np.cos(t)
  ref[:, 6] = 2.0 + np.sin(2 * t)
  a = rng.normal(size=(T, 9, 9))
  cov = 1e-3 * (np.einsum("tij,tkj->tik", a, a) / 9 + 0.1 * np.eye(9))
  return t, ref, cov


def test_bernstein_basis_against_closed_form():
  times = np.linspace(2.0, 7.0, 11)
  phi = np.asarray(cost.bernstein_basis(jnp.asarray(times), 4))
  s = (times - 2.0) / 5.0
  want = np.stack([math.comb(3, j) * s ** j * (1 - s) ** (3 - j) for j in range(4)], -1)
  np.testing.assert_allclose(phi, want, rtol=1e-12, atol=1e-15)
  np.testing.assert_allclose(phi.sum(-1), 1.0, rtol=1e-12)
  np.testing.assert_allclose(np.asarray(cost.bernstein_basis(jnp.asarray(times), 1)), 1.0)
  with pytest.raises(ValueError, match="n_basis"):
    cost.bernstein_basis(jnp.asarray(times), 0)


def test_time_basis_with_equal_rows_is_constant_r():
  t, ref, cov = _problem()
  log_diag = np.log([0.01, 0.02, 0.03, 0.001, 0.002, 0.003])
  theta = np.tile(log_diag, (5, 1))
  r_t = np.asarray(cost.r_from_time_basis(theta, cost.bernstein_basis(jnp.asarray(t), 5)))
  np.testing.assert_allclose(r_t, np.broadcast_to(np.diag(np.exp(log_diag)), (T, 6, 6)),
                             rtol=1e-12)
  solve = jax.jit(lambda r: gains.impedance_gains(ref, cov, r, dt=DT, care_solver="per_step"))
  g_t, g_c = solve(jnp.asarray(r_t)), solve(jnp.asarray(np.diag(np.exp(log_diag))))
  for name in ("stiffness", "damping", "force_gain", "feedforward"):
    np.testing.assert_allclose(getattr(g_t, name), getattr(g_c, name), rtol=1e-9, atol=1e-9)


def test_r_blockdiag_and_its_errors():
  np.testing.assert_allclose(cost.r_blockdiag(0.01, 0.1, [1.0, 2.0, 3.0]),
                             np.diag([0.01, 0.02, 0.03, 0.001, 0.002, 0.003]))
  with pytest.raises(ValueError, match="ratio"):
    cost.r_blockdiag(0.01, 0.0, [1.0, 1.0, 1.0])


def test_time_shaped_gradient_matches_finite_differences():
  t, ref, cov = _problem(1)
  basis = cost.bernstein_basis(jnp.asarray(t), 3)
  rng = np.random.default_rng(2)
  theta0 = np.log(0.01) + 0.3 * rng.normal(size=(3, 6))

  @jax.jit
  def scalar(theta):
    g = gains.impedance_gains(jnp.asarray(ref), jnp.asarray(cov),
                              cost.r_from_time_basis(theta, basis), dt=DT,
                              cov_floor=(1e-6, 1e-4, 1e-2), care_solver="per_step")
    return (jnp.sum(g.stiffness ** 2) * 1e-4 + jnp.sum(g.force_gain)
            + jnp.sum(g.feedforward ** 2) * 1e-2)

  grad = np.asarray(jax.jit(jax.grad(scalar))(jnp.asarray(theta0)))
  eps = 1e-5
  fd = np.zeros_like(theta0)
  for idx in np.ndindex(theta0.shape):
    e = np.zeros_like(theta0)
    e[idx] = eps
    fd[idx] = (float(scalar(jnp.asarray(theta0 + e)))
               - float(scalar(jnp.asarray(theta0 - e)))) / (2 * eps)
  np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())


def test_max_eigenvalue_of_small_symmetric_matrices_against_numpy():
  rng = np.random.default_rng(5)
  for d in (1, 2, 3):
    a = rng.normal(size=(200, d, d))
    s = 0.5 * (a + np.swapaxes(a, -1, -2))
    s[:20] = np.eye(d) * rng.normal(size=(20, 1, 1))  # isotropic: all eigenvalues repeated
    s[20:40] = np.diag(np.r_[1.0, np.ones(d - 1) * 0.3])  # a repeated smallest pair
    got = np.asarray(gains.max_eigenvalue_sym(jnp.asarray(s)))
    np.testing.assert_allclose(got, np.linalg.eigvalsh(s)[:, -1], rtol=1e-6, atol=1e-6)
    g = np.asarray(jax.grad(lambda x: jnp.sum(gains.max_eigenvalue_sym(x)))(jnp.asarray(s)))
    assert np.all(np.isfinite(g))
    # away from repeated eigenvalues the gradient along symmetric directions is v v^T of
    # the top eigenvector (the function reads the input as symmetric)
    w, v = np.linalg.eigh(s[50])
    np.testing.assert_allclose(0.5 * (g[50] + g[50].T), np.outer(v[:, -1], v[:, -1]),
                               atol=1e-5)
