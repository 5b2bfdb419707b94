"""EM for the TP-GMM against an independent float64 numpy/scipy EM, and its properties."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

import tpgmm_jax as tj
from tpgmm_jax.frames import task_frames
from tpgmm_jax.types import TPGMM

# Module-scope jitted programs: each shape compiles once for the whole file.
fit_jit = jax.jit(tj.fit, static_argnames="max_iter")
e_step_jit = jax.jit(tj.e_step)
m_step_jit = jax.jit(tj.m_step)
init_kmeans_jit = jax.jit(tj.init_kmeans, static_argnames="n_components")
init_slices_jit = jax.jit(tj.init_time_slices, static_argnames="n_components")


# ---------------------------------------------------------------- numpy reference
def ref_log_joint(w, mu, sigma, X):
  """(M, K) log pi_i + sum_j log N(X^(j) | mu_i^(j), Sigma_i^(j)) by scipy."""
  m, p, _ = X.shape
  out = np.zeros((m, len(w)))
  for i in range(len(w)):
    out[:, i] = np.log(w[i])
    for j in range(p):
      out[:, i] += multivariate_normal(mu[i, j], sigma[i, j]).logpdf(X[:, j])
  return out


def ref_e_step(w, mu, sigma, X):
  lj = ref_log_joint(w, mu, sigma, X)
  lse = logsumexp(lj, axis=1)
  return np.exp(lj - lse[:, None]), lse.mean()


def ref_m_step(X, h, reg):
  m, p, d = X.shape
  k = h.shape[1]
  w, mu, sigma = np.zeros(k), np.zeros((k, p, d)), np.zeros((k, p, d, d))
  for i in range(k):
    nk = h[:, i].sum()
    w[i] = nk / m
    for j in range(p):
      mu[i, j] = (h[:, i, None] * X[:, j]).sum(0) / nk
      diff = X[:, j] - mu[i, j]
      sigma[i, j] = (h[:, i, None] * diff).T @ diff / nk + reg * np.eye(d)
  return w, mu, sigma


# ---------------------------------------------------------------- data
def random_model(rng, k, p, d, spread=3.0):
  w = rng.uniform(0.5, 1.5, k)
  mu = spread * rng.normal(size=(k, p, d))
  a = rng.normal(size=(k, p, d, d))
  sigma = 0.3 * a @ np.swapaxes(a, -1, -2) + 0.2 * np.eye(d)
  return w / w.sum(), mu, sigma


def sample_tpgmm(rng, w, mu, sigma, m):
  """M datapoints of the TP-GMM's generative model: one component, independent frames."""
  labels = rng.choice(len(w), size=m, p=w)
  k, p, d = mu.shape
  chol = np.linalg.cholesky(sigma)
  z = rng.normal(size=(m, p, d))
  return mu[labels] + np.einsum("mpde,mpe->mpd", chol[labels], z), labels


def _make_problem(p, d):
  """240 datapoints of a random 3-component TP-GMM, and a perturbed model to start from."""
  rng = np.random.default_rng(p * 100 + d)
  w, mu, sigma = random_model(rng, 3, p, d)
  X, _ = sample_tpgmm(rng, w, mu, sigma, 240)
  mu0 = mu + 0.5 * rng.normal(size=mu.shape)
  return X, TPGMM(jnp.full(3, 1 / 3), jnp.asarray(mu0), jnp.asarray(sigma * 1.5))


@pytest.fixture(scope="module", params=[(2, 10), (3, 3)], ids=["P2D10", "P3D3"])
def problem(request):
  """The paper's sizes (P = 2, D = 10) and planar ones (P = 3, D = 3)."""
  return _make_problem(*request.param)


@pytest.fixture(scope="module")
def small():
  """The planar problem alone, for properties checked at one size (shares compiled shapes)."""
  return _make_problem(3, 3)


# ---------------------------------------------------------------- E and M steps
def test_e_step_matches_numpy(problem):
  X, model = problem
  resp, ll = e_step_jit(model, jnp.asarray(X))
  ref_resp, ref_ll = ref_e_step(*map(np.asarray, model), X)
  np.testing.assert_allclose(resp, ref_resp, rtol=1e-8, atol=1e-12)
  np.testing.assert_allclose(ll, ref_ll, rtol=1e-10)
  np.testing.assert_allclose(tj.mean_log_likelihood(model, X), ref_ll, rtol=1e-10)


def test_m_step_matches_numpy(problem):
  X, model = problem
  h, _ = ref_e_step(*map(np.asarray, model), X)
  got = m_step_jit(jnp.asarray(X), jnp.asarray(h), reg=1e-3)
  for a, b in zip(got, ref_m_step(X, h, 1e-3)):
    np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-12)


def test_fit_matches_numpy_em(problem):
  X, model = problem
  got, info = fit_jit(jnp.asarray(X), model, reg=1e-3, tol=-jnp.inf, max_iter=8)
  w, mu, sigma = map(np.asarray, model)
  history = []
  for _ in range(8):
    h, _ = ref_e_step(w, mu, sigma, X)
    w, mu, sigma = ref_m_step(X, h, 1e-3)
    history.append(ref_e_step(w, mu, sigma, X)[1])
  np.testing.assert_allclose(info.log_likelihood, history, rtol=1e-9)
  for a, b in zip(got, (w, mu, sigma)):
    np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-10)
  assert int(info.n_iter) == 8 and not bool(info.converged) and bool(info.finite)


# ---------------------------------------------------------------- properties
@functools.partial(jax.jit, static_argnames="k")
def _seeded_fits(keys, Xs, k):
  def one(key, X):
    return tj.fit(X, tj.init_kmeans(key, X, k, reg=0.0), reg=0.0, tol=-jnp.inf, max_iter=25)
  return jax.vmap(one)(keys, Xs)


def test_log_likelihood_non_decreasing_20_seeds():
  """Without the ridge (reg = 0) EM never decreases the likelihood (docs/notation.md, "The
  likelihood property")."""
  rng = np.random.default_rng(7)
  Xs = []
  for _ in range(20):
    w, mu, sigma = random_model(rng, 3, 2, 3, spread=1.5)  # overlapping components
    Xs.append(sample_tpgmm(rng, w, mu, sigma, 300)[0])
  keys = jax.random.split(jax.random.key(0), 20)
  models, info = _seeded_fits(keys, jnp.asarray(np.stack(Xs)), 3)
  assert bool(jnp.all(info.finite))
  hist = np.asarray(info.log_likelihood)
  gains = np.diff(hist, axis=1)
  assert gains.min() >= -1e-10 * np.abs(hist).max(), gains.min()
  assert np.all(hist[:, -1] > hist[:, 0])  # it did something


def test_recovers_known_mixture():
  rng = np.random.default_rng(3)
  w = np.array([0.2, 0.3, 0.5])
  mu = np.array([[[0, 0, 0], [5, 0, 0]], [[5, 5, 0], [0, -5, 0]], [[0, 5, 5], [-5, 0, 5]]],
                float)
  a = rng.normal(size=(3, 2, 3, 3))
  sigma = 0.05 * a @ np.swapaxes(a, -1, -2) + 0.05 * np.eye(3)
  X, _ = sample_tpgmm(rng, w, mu, sigma, 6000)
  X = jnp.asarray(X.reshape(3, 2000, 2, 3))  # (N, T, P, D) form
  model, info = fit_jit(X, init_kmeans_jit(jax.random.key(1), X, n_components=3, reg=1e-6),
                        reg=1e-6, tol=1e-9, max_iter=200)
  assert bool(info.converged)
  model = TPGMM(*map(np.asarray, model))
  order = [int(np.argmin(np.linalg.norm(model.means - mu[i], axis=(1, 2)))) for i in range(3)]
  assert sorted(order) == [0, 1, 2]
  # Five standard errors of the sample estimates (Gaussian sampling theory, n_i points each).
  n_i = (w * 6000)[:, None, None]
  var = np.diagonal(sigma, axis1=-2, axis2=-1)  # (K, P, D)
  assert np.all(np.abs(model.weights[order] - w) < 5 * np.sqrt(w * (1 - w) / 6000))
  assert np.all(np.abs(model.means[order] - mu) < 5 * np.sqrt(var / n_i))
  cov_se = np.sqrt((var[..., :, None] * var[..., None, :] + sigma ** 2) / n_i[..., None])
  assert np.all(np.abs(model.covs[order] - sigma) < 5 * cov_se)


def test_convergence_stops_and_pads_history(small):
  X, model = small
  got, info = fit_jit(jnp.asarray(X), model, reg=1e-3, tol=1e-7, max_iter=200)
  n = int(info.n_iter)
  assert bool(info.converged) and 1 < n < 200
  hist = np.asarray(info.log_likelihood)
  assert hist[n - 1] - hist[n - 2] < 1e-7
  np.testing.assert_array_equal(hist[n:], hist[n - 1])
  # The returned model is the one whose likelihood is reported last.
  np.testing.assert_allclose(tj.mean_log_likelihood(got, X), hist[n - 1], rtol=1e-12)


def _sweep(X, key, k_max, init):
  def one(k):
    start = (tj.init_kmeans(key, X, k_max, reg=1e-4, n_active=k) if init == "kmeans"
             else tj.init_time_slices(X, k_max, reg=1e-4, n_active=k))
    return tj.fit(X, start, reg=1e-4, tol=-jnp.inf, max_iter=8)
  return jax.jit(jax.vmap(one))(jnp.arange(1, k_max + 1))


@pytest.mark.parametrize("init", ["kmeans", "slices"])
def test_vmap_over_k_equals_separate_fits(small, init):
  X, _ = small
  X = jnp.asarray(X)
  _, p, d = X.shape
  key = jax.random.key(5)
  models, infos = _sweep(X, key, 3, init)
  for k in range(1, 4):
    start = (init_kmeans_jit(key, X, n_components=k, reg=1e-4) if init == "kmeans"
             else init_slices_jit(X, n_components=k, reg=1e-4))
    ref, ref_info = fit_jit(X, start, reg=1e-4, tol=-jnp.inf, max_iter=8)
    np.testing.assert_allclose(models.weights[k - 1, :k], ref.weights, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(models.means[k - 1, :k], ref.means, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(models.covs[k - 1, :k], ref.covs, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(infos.log_likelihood[k - 1], ref_info.log_likelihood, rtol=1e-10)
    # Inactive components: zero weight, untouched parameters.
    np.testing.assert_array_equal(models.weights[k - 1, k:], 0.0)
    np.testing.assert_array_equal(models.means[k - 1, k:], 0.0)
    np.testing.assert_array_equal(models.covs[k - 1, k:],
                                  np.broadcast_to(np.eye(d), (3 - k, p, d, d)))


def test_empty_component_dies_without_nan(small):
  X, model = small
  far = TPGMM(jnp.append(model.weights * 0.9, 0.1),
              jnp.concatenate([model.means, model.means[:1] + 1e3]),
              jnp.concatenate([model.covs, model.covs[:1]]))
  got, info = fit_jit(jnp.asarray(X), far, reg=1e-3, tol=-jnp.inf, max_iter=8)
  ref, _ = fit_jit(jnp.asarray(X), model, reg=1e-3, tol=-jnp.inf, max_iter=8)
  assert bool(info.finite) and float(got.weights[-1]) == 0.0
  np.testing.assert_allclose(got.means[:3], ref.means, rtol=1e-6, atol=1e-8)
  assert np.all(np.isfinite(np.asarray(got.covs)))


def test_non_finite_update_is_flagged_and_rejected():
  """A component collapsing onto repeated points with reg = 0: a flag, not NaN parameters."""
  rng = np.random.default_rng(4)
  X = np.concatenate([3.0 * rng.normal(size=(40, 1, 3)), np.full((5, 1, 3), 0.5)])
  init = TPGMM(jnp.array([0.9, 0.1]), jnp.array([[[0.0, 0.0, 0.0]], [[0.5, 0.5, 0.5]]]),
               jnp.stack([9.0 * jnp.eye(3)[None], 1e-6 * jnp.eye(3)[None]]))
  model, info = fit_jit(jnp.asarray(X), init, reg=0.0, tol=-jnp.inf, max_iter=8)
  assert not bool(info.finite) and int(info.n_iter) == 0
  for a, b in zip(model, init):  # the rejected update left the model as it was
    np.testing.assert_array_equal(a, b)
  assert np.all(np.isfinite(np.asarray(info.log_likelihood)))


# ---------------------------------------------------------------- initializations
def test_init_kmeans_is_a_lloyd_fixed_point(small):
  X, _ = small
  model = init_kmeans_jit(jax.random.key(2), jnp.asarray(X), n_components=3, reg=1e-3)
  y = X.reshape(len(X), -1)
  c = np.asarray(model.means).reshape(3, -1)
  labels = np.argmin(((y[:, None] - c[None]) ** 2).sum(-1), axis=1)
  onehot = np.eye(3)[labels]
  for a, b in zip(model, ref_m_step(X, onehot, 1e-3)):
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_init_time_slices_equal_bins_last_sample_included():
  t = np.linspace(0.0, 2.0, 31)
  X = np.stack([t, np.sin(t), t ** 2], -1)[:, None, :].repeat(2, axis=1)  # (M, P=2, D=3)
  model = init_slices_jit(jnp.asarray(X), n_components=4, reg=1e-3, n_active=3)
  labels = np.minimum((t / 2.0 * 3).astype(int), 2)
  assert labels[-1] == 2
  onehot = np.zeros((31, 4))
  onehot[np.arange(31), labels] = 1
  ref = ref_m_step(X, onehot[:, :3], 1e-3)
  np.testing.assert_allclose(model.weights[:3], ref[0], rtol=1e-12)
  np.testing.assert_allclose(model.means[:3], ref[1], rtol=1e-10, atol=1e-12)
  np.testing.assert_allclose(model.covs[:3], ref[2], rtol=1e-10, atol=1e-12)
  assert float(model.weights[3]) == 0.0


# ---------------------------------------------------------------- float32, paper size
def test_float32_paper_size_no_nan():
  """N = 5, T = 1000, D = 10, P = 2, K = 7 in float32, the paper's frames: finite, improving."""
  rng = np.random.default_rng(0)
  n, t, d, p, k = 5, 1000, 10, 2, 7
  time = np.linspace(0, 1, t)
  start = rng.normal(size=(n, 3))
  target = start + [1.0, 0.0, 0.0] + 0.1 * rng.normal(size=(n, 3))
  bell = np.exp(-0.5 * ((time - 0.5) / 0.15) ** 2)[None, :, None]
  x = start[:, None] + (target - start)[:, None] * time[None, :, None] + 0.3 * bell * [0, 0, 1]
  x += 0.01 * rng.normal(size=x.shape)
  force = 0.5 * bell * rng.normal(size=(n, 1, 3)) + 0.01 * rng.normal(size=x.shape)
  data = np.concatenate([np.broadcast_to(time[None, :, None], (n, t, 1)), x,
                         np.gradient(x, time, axis=1), force], -1)
  q, _ = np.linalg.qr(rng.normal(size=(n * p, 3, 3)))
  A, b = jax.vmap(task_frames)(jnp.asarray(np.stack([start, target], 1)),
                                  jnp.asarray(q.reshape(n, p, 3, 3)))
  X = tj.to_frames(data.astype(np.float32), A.astype(jnp.float32), b.astype(jnp.float32))
  assert X.dtype == jnp.float32
  init = init_kmeans_jit(jax.random.key(0), X, n_components=k, reg=1e-4)
  model, info = fit_jit(X, init, reg=1e-4, tol=-jnp.inf, max_iter=30)  # ~ the data's noise
  assert model.means.dtype == jnp.float32 and info.log_likelihood.dtype == jnp.float32
  for leaf in (*model, info.log_likelihood):
    assert np.all(np.isfinite(np.asarray(leaf)))
  assert bool(info.finite) and int(info.n_iter) == 30
  assert info.log_likelihood[-1] > info.log_likelihood[0]
  np.testing.assert_allclose(float(model.weights.sum()), 1.0, rtol=1e-5)


# ---------------------------------------------------------------- bad input
def _good():
  rng = np.random.default_rng(0)
  X = rng.normal(size=(2, 10, 2, 3))
  return X, TPGMM(jnp.full(2, 0.5), jnp.asarray(rng.normal(size=(2, 2, 3))),
                  jnp.broadcast_to(jnp.eye(3), (2, 2, 3, 3)))


@pytest.mark.parametrize("case, match", [
    ("rank", "X: expected rank"),
    ("nan", "X: expected finite"),
    ("frames", r"init.means: expected shape \(\?, 1, 3\)"),
    ("k_gt_m", "exceed the M = 3 datapoints"),
    ("weights", "init.weights: expected non-negative"),
    ("spd", "init.covs: expected positive definite"),
    ("max_iter", "max_iter: expected a static int"),
    ("reg", "reg: expected a non-negative"),
])
def test_fit_bad_input(case, match):
  X, init = _good()
  kw = dict(reg=1e-3, tol=1e-6, max_iter=5)
  if case == "rank":
    X = X[0, 0]
  elif case == "nan":
    X[0, 3, 1, 2] = np.nan
  elif case == "frames":
    X = X[:, :, :1]
  elif case == "k_gt_m":
    X = X[0, :3]
    init = TPGMM(jnp.full(4, 0.25), jnp.zeros((4, 2, 3)),
                 jnp.broadcast_to(jnp.eye(3), (4, 2, 3, 3)))
  elif case == "weights":
    init = init._replace(weights=jnp.array([1.5, -0.5]))
  elif case == "spd":
    init = init._replace(covs=init.covs.at[1, 0].set(-jnp.eye(3)))
  elif case == "max_iter":
    kw["max_iter"] = 0
  elif case == "reg":
    kw["reg"] = -1.0
  with pytest.raises(ValueError, match=match):
    tj.fit(X, init, **kw)


@pytest.mark.parametrize("fn", ["kmeans", "slices"])
@pytest.mark.parametrize("case, match", [
    ("k_gt_m", "exceeds the M = 20 datapoints"),
    ("n_active", r"n_active: expected an int in \[1, 3\]"),
    ("n_components", "n_components: expected a static int"),
    ("nan", "X: expected finite"),
    ("rank", "X: expected rank"),
])
def test_init_bad_input(fn, case, match):
  X, _ = _good()
  k, kw = 3, {}
  if case == "k_gt_m":
    k = 21
  elif case == "n_active":
    kw["n_active"] = 4
  elif case == "n_components":
    k = 2.5
  elif case == "nan":
    X[1, 1, 1, 1] = np.inf
  elif case == "rank":
    X = X[0, 0]
  with pytest.raises(ValueError, match=match):
    if fn == "kmeans":
      tj.init_kmeans(jax.random.key(0), X, k, reg=1e-3, **kw)
    else:
      tj.init_time_slices(X, k, reg=1e-3, **kw)


def _readme_example():
  """The README's library example: N = 4 carries of T = 50 steps, P = 2, D = 10 (float32)."""
  rng = np.random.default_rng(0)
  t = np.linspace(0.0, 2.0, 50)
  s = (t / 2.0) ** 3 * (10 - 15 * (t / 2.0) + 6 * (t / 2.0) ** 2)
  start = rng.uniform(-0.05, 0.05, (4, 3))
  target = start + np.array([0.4, 0.0, 0.0])
  x = start[:, None] + (target - start)[:, None] * s[:, None]
  data = np.concatenate([np.broadcast_to(t[:, None], (4, 50, 1)), x,
                         np.gradient(x, t, axis=1), rng.normal(0.0, 0.5, x.shape)], -1)
  A, b = jax.vmap(task_frames)(np.stack([start, target], 1),
                               np.broadcast_to(np.eye(3), (4, 2, 3, 3)))
  return tj.to_frames(data, A, b)


def test_no_convergence_after_a_decrease_and_below_init_is_reported():
  """The README example's first update lowers the likelihood (39.0724 -> 39.0699, the
  ridge's inexact M-step, a decrease far above tol): EM goes on instead of reporting
  convergence, and says that it ends below its initialization, as an independent scipy
  evaluation of both models finds."""
  X = _readme_example()
  init = init_slices_jit(X, n_components=5, reg=1e-4)
  model, info = fit_jit(X, init, reg=1e-4, tol=1e-6, max_iter=100)
  n = int(info.n_iter)
  hist = np.asarray(info.log_likelihood, np.float64)
  ll0 = float(info.initial_log_likelihood)
  assert hist[0] < ll0  # the first update is a decrease
  assert n > 1
  assert bool(info.converged)  # the last two updates each moved it by less than tol
  assert abs(hist[n - 1] - hist[n - 2]) < 1e-6 and abs(hist[n - 2] - hist[n - 3]) < 1e-6
  Xs = np.asarray(X, np.float64).reshape(-1, 2, 10)
  ref = lambda m: ref_e_step(*(np.asarray(v, np.float64) for v in m), Xs)[1]  # noqa: E731
  ll_init, ll_end = ref(init), ref(model)
  np.testing.assert_allclose([ll0, hist[n - 1]], [ll_init, ll_end], atol=2e-4)
  assert bool(info.below_init) == (ll_end < ll_init) and bool(info.below_init)


def test_fit_refuses_more_components_than_datapoints():
  X = _readme_example()  # M = N T = 200 datapoints
  m = 200
  k = m + 1
  model = TPGMM(jnp.full((k,), 1.0 / k), jnp.zeros((k, 2, 10)),
                jnp.broadcast_to(jnp.eye(10), (k, 2, 10, 10)))
  with pytest.raises(ValueError, match="K = 201 components exceed the M = 200") as err:
    tj.fit(X, model)
  assert "\n" not in str(err.value)
  with pytest.raises(ValueError, match="n_components"):
    tj.init_time_slices(X, k)


def test_moments_method_matches_direct_and_the_reference():
  """`method="moments"` (E- and M-steps from the fixed second-order features) makes the same
  updates as the direct EM: float64 log-likelihood histories and models against the scipy
  reference EM, and the float32-features variant within its documented accuracy."""
  rng = np.random.default_rng(12)
  w, mu, sigma = random_model(rng, 3, 2, 3)
  X, _ = sample_tpgmm(rng, w, mu, sigma, 300)
  X = jnp.asarray(X)
  init = init_slices_jit(X, n_components=3, reg=1e-3)
  fit = jax.jit(tj.fit, static_argnames=("max_iter", "method", "moments_dtype"))
  direct, di = fit(X, init, reg=1e-3, tol=-jnp.inf, max_iter=6)
  mom, mi = fit(X, init, reg=1e-3, tol=-jnp.inf, max_iter=6, method="moments")
  # the reference: scipy E-steps and numpy M-steps, 6 updates
  model = tuple(np.asarray(a) for a in init)
  hist = []
  h, _ = ref_e_step(*model, np.asarray(X))
  for _ in range(6):
    model = ref_m_step(np.asarray(X), h, 1e-3)
    h, ll = ref_e_step(*model, np.asarray(X))
    hist.append(ll)
  np.testing.assert_allclose(mi.log_likelihood, hist, rtol=1e-11)
  np.testing.assert_allclose(mi.log_likelihood, di.log_likelihood, rtol=1e-11)
  for got, ref in zip(mom, model):
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-10)
  X32 = X.astype(jnp.float32)
  m32, i32 = fit(X32, init, reg=1e-3, tol=-jnp.inf, max_iter=6, method="moments",
                 moments_dtype=jnp.float32)
  assert m32.covs.dtype == jnp.float32
  np.testing.assert_allclose(i32.log_likelihood, hist, atol=2e-4 * max(1, abs(hist[-1])))
  np.testing.assert_allclose(m32.covs, model[2], rtol=1e-3, atol=1e-4)
  with pytest.raises(ValueError, match="method"):
    tj.fit(X, init, method="fast")


# ---------------------------------------------------------------- moments_frames
fit_methods_jit = jax.jit(tj.fit, static_argnames=("max_iter", "method", "moments_dtype"))


def _frames_problem(kind, n=3, t=50, p=3, d_space=2, seed=21):
  """N demonstrations `[t; x; xd; f]` (D = 1 + 3 d) of random smooth paths, their P frames
  (task_frames: random rotations and origins; "general": times a random invertible matrix,
  not orthonormal, and a random origin in every coordinate) and X = to_frames(data, A, b)."""
  rng = np.random.default_rng(seed)
  time = np.linspace(0.0, 1.0, t)
  x = np.cumsum(rng.normal(size=(n, t, d_space)), axis=1) * 0.2 + rng.normal(size=(n, 1, d_space))
  data = np.concatenate([np.broadcast_to(time[None, :, None], (n, t, 1)), x,
                         np.gradient(x, time, axis=1) * 0.1,
                         0.3 * rng.normal(size=(n, t, d_space))], -1)
  q, _ = np.linalg.qr(rng.normal(size=(n * p, d_space, d_space)))
  A, b = jax.vmap(task_frames)(jnp.asarray(2.0 * rng.normal(size=(n, p, d_space))),
                               jnp.asarray(q.reshape(n, p, d_space, d_space)))
  A, b = np.asarray(A), np.asarray(b)
  if kind == "general":
    dim = A.shape[-1]
    A = A @ (np.eye(dim) + 0.3 * rng.normal(size=(n, p, dim, dim)))
    b = b + rng.normal(size=b.shape)
  X = tj.to_frames(jnp.asarray(data), jnp.asarray(A), jnp.asarray(b))
  return X, (jnp.asarray(A), jnp.asarray(b))


def _far_init(X, k):
  """init_time_slices' K components and one more, far from the data (it empties at once)."""
  init = init_slices_jit(X, n_components=k, reg=1e-3)
  return TPGMM(jnp.append(init.weights * 0.9, 0.1),
               jnp.concatenate([init.means, init.means[:1] + 1e3]),
               jnp.concatenate([init.covs, init.covs[:1]]))


@pytest.mark.parametrize("kind", ["rotations", "general"])
def test_moments_frames_matches_moments_and_direct(kind):
  """`method="moments_frames"` (frame 1's features, the frames' affine maps) makes the same
  updates as "moments" and "direct" in float64: log-likelihood histories and models after 8
  updates (tol = -inf), an emptied component included; float32 features within 1e-4
  (relative) of the float64 log-likelihood (and, with rotations, within 3x the error of
  "moments" in float32: frames far from orthonormal cancel more, `fit`'s moments_dtype)."""
  X, frames = _frames_problem(kind)
  init = _far_init(X, 3)
  kw = dict(reg=1e-3, tol=-jnp.inf, max_iter=8)
  direct, di = fit_methods_jit(X, init, **kw)
  mom, mi = fit_methods_jit(X, init, method="moments", **kw)
  got, gi = fit_methods_jit(X, init, method="moments_frames", frames=frames, **kw)
  assert int(gi.n_iter) == 8 and bool(gi.finite)
  np.testing.assert_allclose(gi.log_likelihood, mi.log_likelihood, rtol=1e-11)
  np.testing.assert_allclose(gi.log_likelihood, di.log_likelihood, rtol=1e-10)
  np.testing.assert_allclose(gi.initial_log_likelihood, mi.initial_log_likelihood, rtol=1e-11)
  for ref in (mom, direct):
    for a, b in zip(got, ref):
      np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)
  assert float(got.weights[-1]) == 0.0  # emptied: weight zero, parameters kept
  np.testing.assert_array_equal(got.means[-1], init.means[-1])
  np.testing.assert_array_equal(got.covs[-1], init.covs[-1])
  # float32 data, frames and features against the float64 EM: as close as "moments" is.
  X32, f32 = X.astype(jnp.float32), tuple(a.astype(jnp.float32) for a in frames)
  m32, i32 = fit_methods_jit(X32, init, method="moments_frames", frames=f32,
                             moments_dtype=jnp.float32, **kw)
  r32, ri32 = fit_methods_jit(X32, init, method="moments", moments_dtype=jnp.float32, **kw)
  assert m32.covs.dtype == jnp.float32 and i32.log_likelihood.dtype == jnp.float32
  hist = np.asarray(mi.log_likelihood)
  err32 = np.abs(np.asarray(i32.log_likelihood, np.float64) - hist).max()
  ref_err32 = np.abs(np.asarray(ri32.log_likelihood, np.float64) - hist).max()
  assert err32 < 1e-4 * max(1.0, abs(hist[-1])), (err32, ref_err32)
  if kind == "rotations":  # orthonormal C_j: as accurate as "moments" in float32
    assert err32 <= 3 * ref_err32 + 1e-5, (err32, ref_err32)
  np.testing.assert_allclose(m32.means, mom.means, rtol=1e-3, atol=1e-4)
  np.testing.assert_allclose(m32.covs, mom.covs, rtol=1e-3, atol=1e-4)
  np.testing.assert_allclose(m32.weights, mom.weights, atol=1e-5)


def test_moments_frames_vmaps_over_datasets_and_frames():
  """jit(vmap(fit)) over two datasets with their own frames equals the separate fits."""
  problems = [_frames_problem("rotations", seed=s) for s in (21, 22)]
  Xs = jnp.stack([x for x, _ in problems])
  As, bs = (jnp.stack([f[i] for _, f in problems]) for i in range(2))
  init = _far_init(problems[0][0], 3)
  kw = dict(reg=1e-3, tol=-jnp.inf, max_iter=8, method="moments_frames")
  models, infos = jax.jit(jax.vmap(lambda x, a, b: tj.fit(x, init, frames=(a, b), **kw)))(
      Xs, As, bs)
  for i, (x, f) in enumerate(problems):
    ref, ref_info = fit_methods_jit(x, init, frames=f, **kw)
    np.testing.assert_allclose(infos.log_likelihood[i], ref_info.log_likelihood, rtol=1e-12)
    for a, b in zip(models, ref):
      np.testing.assert_allclose(a[i], b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("case, match", [
    ("missing", "frames: method='moments_frames' needs frames=\\(A, b\\)"),
    ("stacked", r"X: method='moments_frames' needs the \(N, T, P, D\)"),
    ("not_pair", "frames: expected a pair"),
    ("A_shape", r"frames: A: expected shape \(2, 2, 3, 3\)"),
    ("time_varying", r"frames: b: expected shape \(2, 2, 3\).*time-varying"),
    ("singular", "frames: A: expected invertible"),
    ("nan", "frames: b: expected finite"),
    ("mismatch", "frames: X is not the frames' image"),
    ("other_method", "frames: only used by method='moments_frames'"),
])
def test_moments_frames_bad_frames(case, match):
  rng = np.random.default_rng(0)
  data = rng.normal(size=(2, 10, 3))
  A = np.eye(3) + 0.3 * rng.normal(size=(2, 2, 3, 3))
  b = rng.normal(size=(2, 2, 3))
  X = np.asarray(tj.to_frames(data, A, b))
  _, init = _good()
  kw = dict(reg=1e-3, tol=1e-6, max_iter=5, method="moments_frames", frames=(A, b))
  if case == "missing":
    kw["frames"] = None
  elif case == "stacked":
    X = X.reshape(20, 2, 3)
  elif case == "not_pair":
    kw["frames"] = (A, b, b)
  elif case == "A_shape":
    kw["frames"] = (A[:, :, :2], b)
  elif case == "time_varying":
    kw["frames"] = (A, np.broadcast_to(b[:, None], (2, 10, 2, 3)))
  elif case == "singular":
    A[1, 0, 2] = A[1, 0, 1]
    kw["frames"] = (A, b)
  elif case == "nan":
    b[0, 1, 1] = np.nan
  elif case == "mismatch":
    kw["frames"] = (A[::-1], b[::-1])
  elif case == "other_method":
    kw["method"] = "moments"
  with pytest.raises(ValueError, match=match):
    tj.fit(X, init, **kw)


def test_moments_frames_float32_single_point_component():
  """A component on one datapoint (k-means can leave one) of data far from the reference in
  float32: the features' rounding (~eps |y|^2, above reg here) would leave its covariance
  indefinite and stop EM at once; the M-step's rounding repair keeps every update finite
  and every covariance positive definite."""
  X, frames = _frames_problem("rotations")
  X, frames = 30.0 * X, (frames[0], 30.0 * frames[1])  # |y|^2 ~ 1e3: eps |y|^2 >> reg
  init = init_slices_jit(X, n_components=3, reg=1e-3)
  point = X[1, 17]  # (P, D)
  init = TPGMM(jnp.append(init.weights * 0.9, 0.1), jnp.concatenate([init.means, point[None]]),
               jnp.concatenate([init.covs, 1e-4 * jnp.broadcast_to(jnp.eye(7), (1, 3, 7, 7))]))
  X32, f32 = X.astype(jnp.float32), tuple(a.astype(jnp.float32) for a in frames)
  model, info = fit_methods_jit(X32, init, reg=1e-6, tol=-jnp.inf, max_iter=8,
                                method="moments_frames", frames=f32, moments_dtype=jnp.float32)
  assert bool(info.finite) and int(info.n_iter) == 8
  assert np.all(np.isfinite(np.asarray(info.log_likelihood)))
  np.testing.assert_allclose(float(model.weights[-1]), 1 / 150, rtol=1e-5)  # still one point
  eig = np.linalg.eigvalsh(np.asarray(model.covs, np.float64))
  assert eig.min() > 0.5e-6, eig.min()
