"""care_fused (Eq. (21) along B trajectories, lanes written out) against numpy and scipy.

The lane algebra runs eagerly (jax.disable_jit: a compiled step is a large program, minutes to
compile on the CPU); one eager time step (~35 s) and the whole batched solve are slow tests. The Pallas
kernel runs the same `_step` (checked on a GPU by benchmarks/bench_care.py against scipy).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

from riccati_helpers import rel, spd
from test_care_path import _scipy, smooth_precisions
from tpgmm_jax import care_fused as cf, care_path
from tpgmm_jax import lane_ops as lo
from tpgmm_jax.system import force_augmented_system

N = 9
LANES = 3


def _lanes(mats):
  """(L, n, n) -> list of n*n lane arrays (L,)."""
  m = jnp.asarray(mats)
  return [m[:, i, j] for i in range(N) for j in range(N)]


def _mats(lanes):
  return np.stack([np.broadcast_to(np.asarray(v), (LANES,)) for v in lanes]).reshape(N, N, -1).transpose(2, 0, 1)


def _system():
  a, b = (np.asarray(x) for x in force_augmented_system(3, jnp.float64))
  r = 0.01 * np.eye(6)
  return a, b, r


def test_lane_products_inverse_and_determinant_match_numpy():
  rng = np.random.default_rng(0)
  x = rng.normal(size=(LANES, N, N))
  y = rng.normal(size=(LANES, N, N))
  s = np.stack([spd(rng, N, 1e4) for _ in range(LANES)])
  assert rel(_mats(lo.mul(_lanes(x), _lanes(y), N)), x @ y) < 1e-14
  sym = s @ s  # a symmetric product: the triangle computed once
  assert rel(_mats(lo.mul(_lanes(s), _lanes(s), N, sym_out=True)), sym) < 1e-14
  assert rel(_mats(lo.inverse(_lanes(x), N)), np.linalg.inv(x)) < 1e-11
  want = np.linalg.slogdet(x)[1]
  np.testing.assert_allclose(np.asarray(lo.logabsdet(_lanes(x), N)), want, rtol=1e-12)
  # pivoting: a matrix whose leading entry is zero
  p = np.roll(np.eye(N), 1, axis=0)[None] + 1e-3 * x[:1]
  p[0, 0, 0] = 0.0
  assert rel(_mats(lo.inverse(_lanes(p), N)), np.linalg.inv(p)) < 1e-10
  pd = np.asarray(lo.positive_definite(_lanes(np.stack([s[0], -s[1], s[2]])), N))
  assert pd.tolist() == [True, False, True]


def test_lane_constants_skip_zeros():
  a, b, r = _system()
  a_c, g_c = cf.constants(a, b, r)
  assert sum(v != 0.0 for v in a_c) == 6 and sum(v != 0.0 for v in g_c) == 6
  rng = np.random.default_rng(1)
  s = np.stack([spd(rng, N, 1e3) for _ in range(LANES)])
  g = b @ np.linalg.solve(r, b.T)
  assert rel(_mats(lo.mul(list(g_c), _lanes(s), N)), g[None] @ s) < 1e-14


def test_lane_smith_solves_lyapunov_and_flags_unstable():
  rng = np.random.default_rng(2)
  ac = []
  for _ in range(LANES):
    m = rng.normal(size=(N, N))
    ac.append(m - (np.max(np.linalg.eigvals(m).real) + 0.5) * np.eye(N))
  ac = np.stack(ac)
  c = np.stack([spd(rng, N, 1e3) for _ in range(LANES)])
  with jax.disable_jit():
    x, stable = cf._smith(_lanes(ac), _lanes(c), N, 40, jnp.any)
  want = np.stack([sl.solve_continuous_lyapunov(a_.T, -c_) for a_, c_ in zip(ac, c)])
  assert bool(np.all(stable))
  assert rel(_mats(x), want) < 1e-10
  with jax.disable_jit():  # unstable: U grows, whatever the budget
    _, stable = cf._smith(_lanes(-ac), _lanes(c), N, 4, jnp.any)
  assert not bool(np.any(stable))


@pytest.mark.slow
def test_one_lane_step_matches_scipy():
  """A step from S_{t-1} (and S_{t-2}) of scipy converges to scipy's S_t in float64."""
  a, b, r = _system()
  a_c, g_c = cf.constants(a, b, r)
  rng = np.random.default_rng(3)
  q = np.stack([smooth_precisions(rng, t=200)[60:63] for _ in range(LANES)])  # (L, 3, n, n)
  s_ref = np.stack([_scipy(q_) for q_ in q])
  opts = (24, 1e-11, 1e-9, 60)
  with jax.disable_jit():
    _, _, s, res, ok, k = cf._step(_lanes(s_ref[:, 1]), _lanes(s_ref[:, 0]),
                                   _lanes(q[:, 2]), list(a_c), list(g_c), N, opts, jnp.any)
  assert bool(np.all(ok)) and np.all(np.asarray(res) < 1e-12)
  assert rel(_mats(s), s_ref[:, 2]) < 1e-10
  assert 1 <= int(np.max(k)) <= 4  # warm-started: a few Newton updates


def test_argument_errors():
  a, b, r = _system()
  q = np.tile(np.eye(9), (2, 3, 1, 1))
  with pytest.raises(ValueError, match="B, T, n, n"):
    cf.solve_care_paths(a, b, q[0], r)
  with pytest.raises(ValueError, match="backend"):
    cf.solve_care_paths(a, b, q, r, backend="cuda")
  if jax.default_backend() != "gpu":
    with pytest.raises(ValueError, match="GPU"):
      cf.solve_care_paths(a, b, q, r, backend="pallas")
  with pytest.raises(ValueError, match="max_doublings"):
    cf.solve_care_paths(a, b, q, r, max_doublings=0)


@pytest.mark.slow
@pytest.mark.parametrize("dtype, tol", [(jnp.float32, 2e-5)])
def test_batched_paths_match_scipy_with_fallbacks(dtype, tol):
  """The whole solve (XLA backend, minutes of compile on the CPU): every step within tol of
  scipy; a Newton cap of 1 makes steps fall back, and they converge."""
  a, b, r = _system()
  rng = np.random.default_rng(4)
  q = np.stack([smooth_precisions(rng, t=16) for _ in range(2)])
  ref = np.stack([_scipy(q_) for q_ in q])
  solve = jax.jit(lambda q_, cap: cf.solve_care_paths(
      a.astype(dtype), b.astype(dtype), q_, r.astype(dtype), backend="xla", max_newton=cap),
      static_argnums=1)
  for cap in (6, 1):
    out = solve(jnp.asarray(q, dtype), cap)
    assert bool(jnp.all(out.converged))
    assert rel(out.S, ref) < tol
  assert int(jnp.sum(out.fallback)) > 0  # cap 1: Newton stops short, the steps fall back
  # care_path's vmap over trajectories routed to the batched program (fused=True)
  path = jax.jit(jax.vmap(lambda q_: care_path.solve_care_path(
      a.astype(dtype), b.astype(dtype), q_, r.astype(dtype), fused=True)))
  assert rel(path(jnp.asarray(q, dtype)).S, ref) < tol
