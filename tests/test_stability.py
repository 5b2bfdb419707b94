"""sims.stability: the per-step margins against closed forms and a direct simulation."""

import numpy as np

from sims import stability


def test_step_matrix_is_the_loop_it_describes():
  """One step of the matrix equals one step of the loop written out (semi-implicit Euler,
  delayed force reading, spring-damper partner); the spectral radius predicts growth."""
  rng = np.random.default_rng(0)
  kp = np.diag(rng.uniform(100, 400, 3))
  kv = np.diag(rng.uniform(10, 40, 3))
  kf = 0.3 * np.eye(3)
  h, k_h, d_h = 0.002, 300.0, 40.0
  m = stability.step_matrix(kp, kv, kf, h, k_h, d_h)
  e, ed, fp = rng.normal(size=(3, 3))
  u = -kp @ e - kv @ ed - kf @ fp
  ed1 = ed + h * (u + fp)
  e1 = e + h * ed1
  fp1 = -k_h * e - d_h * ed
  np.testing.assert_allclose(m @ np.concatenate([e, ed, fp]), np.concatenate([e1, ed1, fp1]),
                             rtol=1e-12, atol=1e-12)
  rho = stability.spectral_radius(kp, kv, kf, h, k_h, d_h)
  z = rng.normal(size=9)
  for _ in range(4000):
    z = m @ z
  assert rho < 1 and np.linalg.norm(z) < 1e-3
  # a damping past the explicit step's limit (h K^V > 2) diverges, and is reported so
  bad = stability.report(kp, 1.1 * (2 / h) * np.eye(3), kf, h, k_h, d_h)
  assert bad["max_spectral_radius"] > 1 and not bad["margins_positive"]


def test_coupled_stiffness_closed_form_and_report():
  """lambda_min(sym(K^P + k_h (I - K^F))): negative once K^F pushes back harder than I."""
  kp = np.diag([200.0, 300.0, 400.0])
  k_h = 300.0
  ok = stability.coupled_stiffness(kp, 0.9 * np.eye(3), k_h)
  np.testing.assert_allclose(ok, 200.0 + 0.1 * k_h, rtol=1e-12)
  bad = stability.coupled_stiffness(kp, 2.0 * np.eye(3), k_h)
  np.testing.assert_allclose(bad, 200.0 - k_h, rtol=1e-12)
  rep = stability.report(np.stack([kp, kp]), np.stack([20 * np.eye(3)] * 2),
                         np.stack([0.9 * np.eye(3), 2.0 * np.eye(3)]), 0.002, k_h, 40.0)
  assert rep["steps_coupled_stiffness_negative"] == 1 and not rep["margins_positive"]
  assert rep["min_coupled_stiffness"] == bad
