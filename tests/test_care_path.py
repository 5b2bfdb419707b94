"""care_path (Eq. (21) warm-started along a trajectory) against the per-step solver, scipy,
finite differences, and failures inside a vmapped batch."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from riccati_helpers import rel, spd
from tpgmm_jax import care, care_path
from tpgmm_jax.system import force_augmented_system

T = 30
R = 0.01 * np.eye(6)
_path = jax.jit(care_path.solve_care_path)
_per_step = jax.jit(jax.vmap(care.solve_care_result, (None, None, 0, None)))


def smooth_precisions(rng, t=T, n=9, cond=1e6):
  """(t, n, n) `Q_t = Sigma_t^{-1}` along a smooth path between three random covariances
  (cond up to `cond`), as a GMR trajectory passes from one component to the next."""
  covs = [1e-3 * spd(rng, n, cond) for _ in range(3)]
  s = np.linspace(0.0, 2.0, t)
  w = np.stack([np.exp(-((s - c) / 0.5) ** 2) for c in (0.0, 1.0, 2.0)], 1)
  w = w / w.sum(1, keepdims=True)
  sig = np.einsum("tk,kij->tij", w, np.stack(covs))
  q = np.linalg.inv(sig)
  return 0.5 * (q + np.swapaxes(q, 1, 2))


def _scipy(q, r=R):
  a, b = (np.asarray(x) for x in force_augmented_system(3, jnp.float64))
  return np.stack([sl.solve_continuous_are(a, b, qt, r) for qt in q])


def test_smith_lyapunov_matches_scipy_and_flags_unstable():
  rng = np.random.default_rng(0)
  a = rng.normal(size=(9, 9))
  a = a - (np.max(np.linalg.eigvals(a).real) + 0.5) * np.eye(9)  # Hurwitz
  c = spd(rng, 9, 1e3)
  x, stable, _ = jax.jit(care_path.solve_lyapunov_smith)(a, c)
  want = sl.solve_continuous_lyapunov(a.T, -c)
  assert bool(stable)
  assert rel(x, want) < 1e-11
  _, stable, _ = jax.jit(care_path.solve_lyapunov_smith)(-a, c)
  assert not bool(stable)


@pytest.mark.parametrize("dtype, tol_ref, tol_scipy", [
    (jnp.float64, 1e-10, 1e-10),
    (jnp.float32, 2e-5, 2e-5),
])
def test_path_matches_per_step_reference_and_scipy(dtype, tol_ref, tol_scipy):
  """A smooth trajectory, cond(Q) up to 1e6. The per-step solver (the paper's, the reference)
  and the warm-started path agree to tol_ref (relative Frobenius, every step), and both
  are within tol_scipy of scipy in float64; Newton needs few updates per step."""
  rng = np.random.default_rng(1)
  q = smooth_precisions(rng)
  s_ref = _scipy(q)
  a, b = force_augmented_system(3, dtype)
  args = (a, b, jnp.asarray(q, dtype), jnp.asarray(R, dtype))
  fast = _path(*args)
  slow = _per_step(*args)
  assert bool(jnp.all(fast.converged)) and bool(jnp.all(slow.converged))
  for t in range(T):
    assert rel(fast.S[t], np.asarray(slow.S[t], np.float64)) < tol_ref, t
    assert rel(fast.S[t], s_ref[t]) < tol_scipy, t
    assert rel(slow.S[t], s_ref[t]) < tol_scipy, t
  assert int(jnp.max(fast.iterations[1:])) <= 5


def test_unrelated_steps_still_converge():
  """Independent random Q at every step: Kleinman's iteration from the last step's
  (stabilizing) solution converges, slowly, to each step's stabilizing solution."""
  rng = np.random.default_rng(2)
  q = np.stack([spd(rng, 9, 1e3) for _ in range(6)])
  a, b = force_augmented_system(3, jnp.float64)
  out = _path(a, b, q, R)
  assert bool(jnp.all(out.converged))
  s_ref = _scipy(q)
  assert max(rel(out.S[t], s_ref[t]) for t in range(6)) < 1e-10


def test_failed_step_is_flagged_and_does_not_spread():
  """A NaN weight at one step of one trajectory in a vmapped batch: that step is flagged, the
  trajectory recovers after it (restarting from its last good step), the other trajectory
  is as solved alone (to rounding: a different compiled program)."""
  rng = np.random.default_rng(3)
  q = np.stack([smooth_precisions(rng, t=12), smooth_precisions(rng, t=12)])
  bad = q.copy()
  bad[1, 5] = np.nan
  a, b = force_augmented_system(3, jnp.float64)
  batch = jax.jit(jax.vmap(care_path.solve_care_path, (None, None, 0, None)))(a, b, bad, R)
  alone = _path(a, b, q[0], R)
  np.testing.assert_allclose(batch.S[0], alone.S, rtol=1e-12, atol=1e-12 * np.abs(alone.S).max())
  assert bool(jnp.all(batch.converged[0]))
  flags = np.asarray(batch.converged[1])
  assert not flags[5] and flags[:5].all() and flags[6:].all()
  s_ref = _scipy(q[1])
  assert max(rel(batch.S[1, t], s_ref[t]) for t in range(6, 12)) < 1e-10
  assert int(care.count_failed(batch)) == 1


def test_gradient_matches_central_differences():
  """d/d(Q_t, R) of a weighted sum of S_t (float64): the implicit-function vjp per step
  against central differences, with Q_t and R kept symmetric."""
  rng = np.random.default_rng(4)
  a, b = force_augmented_system(1, jnp.float64)  # n = 3, m = 2: a small check
  q = smooth_precisions(rng, t=4, n=3, cond=1e2)
  r = 0.1 * spd(rng, 2, 3.0)
  w = rng.normal(size=(4, 3, 3))

  def loss(q_, r_):
    return jnp.sum(w * care_path.solve_care_path(a, b, q_, r_).S)

  f = jax.jit(loss)
  g_q, g_r = jax.jit(jax.grad(loss, argnums=(0, 1)))(q, r)
  h = 1e-6
  for t, i, j in [(0, 0, 0), (1, 0, 2), (2, 1, 1), (3, 1, 2)]:
    e = np.zeros_like(q)
    e[t, i, j] += h / 2
    e[t, j, i] += h / 2
    fd = (f(q + e, r) - f(q - e, r)) / (2 * h)
    np.testing.assert_allclose(0.5 * (g_q[t, i, j] + g_q[t, j, i]), fd, rtol=1e-6,
                               atol=1e-8)
  for i, j in [(0, 0), (0, 1), (1, 1)]:
    e = np.zeros_like(r)
    e[i, j] += h / 2
    e[j, i] += h / 2
    fd = (f(q, r + e) - f(q, r - e)) / (2 * h)
    np.testing.assert_allclose(0.5 * (g_r[i, j] + g_r[j, i]), fd, rtol=1e-6, atol=1e-8)


def test_bad_input_raises():
  a, b = force_augmented_system(3, jnp.float64)
  with pytest.raises(ValueError, match="q"):
    care_path.solve_care_path(a, b, np.eye(9), R)
  with pytest.raises(ValueError, match="R"):
    care_path.solve_care_path(a, b, np.stack([np.eye(9)] * 3), -R)
  with pytest.raises(ValueError, match="max_newton"):
    care_path.solve_care_path(a, b, np.stack([np.eye(9)] * 3), R, max_newton=0)


def test_steps_that_do_not_converge_fall_back_to_the_per_step_solve():
  """One step's Q_t replaced by an unrelated one (a spike): with 8 Newton updates allowed
  (the smooth steps need 5-7, the spike 11) the spike stops at the cap and is solved again
  from scratch (`fallback`); its capped iterate starts the next step, which needs more than
  8 updates back to the smooth path and falls back too; from t = 8 on the warm start holds
  again. Every step converges and matches scipy."""
  rng = np.random.default_rng(6)
  a, b = force_augmented_system(3, jnp.float64)
  q = smooth_precisions(rng, t=12)
  q[6] = smooth_precisions(np.random.default_rng(7), t=12, cond=1e8)[0]
  out = jax.jit(functools.partial(care_path.solve_care_path, max_newton=8))(a, b, q, R)
  np.testing.assert_array_equal(np.nonzero(np.asarray(out.fallback))[0], [6, 7])
  assert bool(jnp.all(out.converged))
  s_ref = _scipy(q)
  assert max(rel(out.S[t], s_ref[t]) for t in range(12)) < 1e-9
  assert np.all(np.asarray(out.iterations)[[1, 2, 3, 4, 5, 8, 9, 10, 11]] <= 8)


def test_written_out_smith_and_elementwise_products_give_the_same_solution():
  """`smith_doublings` (a fixed, unrolled doubling count) and `elementwise` (fusible
  products): the accelerator variants solve the same equations (float64 against scipy)."""
  rng = np.random.default_rng(8)
  a, b = force_augmented_system(3, jnp.float64)
  q = smooth_precisions(rng, t=8)
  out = jax.jit(functools.partial(care_path.solve_care_path, smith_doublings=20,
                                  elementwise=True))(a, b, q, R)
  assert bool(jnp.all(out.converged))
  s_ref = _scipy(q)
  assert max(rel(out.S[t], s_ref[t]) for t in range(8)) < 1e-10
  x, stable, k = care_path.solve_lyapunov_smith(jnp.eye(3), jnp.eye(3), doublings=8)
  assert not bool(stable) and int(k) == 8  # A = I is not Hurwitz: flagged
  with pytest.raises(ValueError, match="smith_doublings"):
    care_path.solve_care_path(a, b, q, R, smith_doublings=-1)


def test_fallback_flags_reach_the_gains(monkeypatch):
  """The path solver's per-step fallback flags come out of `infinite_horizon_gains` (and so
  `ImpedanceGains.fallback`, counted as a run's `riccati_fallbacks`): the spike of the test
  above at a Newton cap of 8 falls back at t = 6, 7; the per-step solver never does, and
  both give the same S."""
  from tpgmm_jax import gains as gains_lib
  rng = np.random.default_rng(6)
  a, b = force_augmented_system(3, jnp.float64)
  q = smooth_precisions(rng, t=12)
  q[6] = smooth_precisions(np.random.default_rng(7), t=12, cond=1e8)[0]
  c = jnp.zeros((12, 9))
  monkeypatch.setattr(care_path, "solve_care_path",
                      functools.partial(care_path.solve_care_path, max_newton=8))
  path = gains_lib.infinite_horizon_gains(a, b, q, R, c, care_solver="path")
  per_step = gains_lib.infinite_horizon_gains(a, b, q, R, c, care_solver="per_step")
  np.testing.assert_array_equal(np.nonzero(np.asarray(path.fallback))[0], [6, 7])
  assert not np.any(np.asarray(per_step.fallback))
  assert max(rel(path.riccati[t], per_step.riccati[t]) for t in range(12)) < 1e-8
  g = gains_lib.split_gains(jnp.zeros((12, 9)), path.gain, path.feedforward, path.riccati,
                            path.converged, path.fallback)
  np.testing.assert_array_equal(np.asarray(g.fallback), np.asarray(path.fallback))
