"""TP-HSMM: fitting, the forward variable and state-driven GMR against tests/hsmm_reference.py
(plain numpy float64), finite differences, and pbdlib-python's figures on its own data."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import multivariate_normal

import hsmm_reference as ref
import tpgmm_jax as tj
from tpgmm_jax import hsmm, hsmm_fit
from tpgmm_jax.types import GMM, TPGMM

fit_jit = jax.jit(hsmm_fit.fit_hsmm, static_argnames="max_iter")
filter_jit = jax.jit(hsmm.forward_filter, static_argnames="n_steps")
step_jit = jax.jit(hsmm.forward_step)
gmr_jit = jax.jit(hsmm.state_gmr, static_argnames=("out_dims", "in_dims"))


def semi_markov_model(rng, k, *, left_right=False, slope=None):
  """A TP-HSMM with random transitions (zero diagonal) and durations; dummy emissions."""
  if left_right:
    a = np.eye(k, k=1)
    a[-1, -1] = 1.0  # absorbing last state
    pi = np.eye(k)[0]
  else:
    a = rng.uniform(size=(k, k))
    np.fill_diagonal(a, 0.0)
    a /= a.sum(axis=1, keepdims=True)
    pi = rng.uniform(size=k)
    pi /= pi.sum()
  gmm = TPGMM(jnp.full(k, 1.0 / k), jnp.zeros((k, 1, 1)), jnp.ones((k, 1, 1, 1)))
  return hsmm.TPHSMM(gmm=gmm, initial=jnp.asarray(pi), transition=jnp.asarray(a),
                   duration_mean=jnp.asarray(rng.uniform(4.0, 12.0, k)),
                   duration_slope=jnp.asarray(np.zeros(k) if slope is None else slope),
                   duration_std=jnp.asarray(rng.uniform(1.0, 3.0, k)))


def np_fields(m):
  return [np.asarray(x) for x in (m.initial, m.transition, m.duration_mean,
                                  m.duration_slope, m.duration_std)]


# ---------------------------------------------------------------- fitting
def demos(rng, n=4, t=36):
  """N demos of T steps through 3 waypoints, segment durations growing with u_n; 2 frames.

  Datapoint [t/T, x1, x2]; two frames, the same for every demo (the data move with neither),
  keeping time fixed (A[0, 0] = 1, b[0] = 0).
  """
  u = np.linspace(-1.0, 1.0, n)
  way = np.array([[0.0, 0.0], [3.0, 1.0], [6.0, -1.0]])
  data = np.zeros((n, t, 3))
  for i in range(n):
    d1, d2 = int(round(8 + 3 * u[i])), int(round(12 + 5 * u[i]))
    labels = np.repeat([0, 1, 2], [d1, d2, t - d1 - d2])
    data[i, :, 0] = np.arange(t) / t
    data[i, :, 1:] = way[labels] + 0.1 * rng.normal(size=(t, 2))
  A = np.tile(np.eye(3), (n, 2, 1, 1))
  A[:, :, 1:, 1:] += 0.2 * rng.normal(size=(2, 2, 2))
  b = np.zeros((n, 2, 3))
  b[:, :, 1:] = rng.normal(size=(2, 2))
  return tj.to_frames(jnp.asarray(data), jnp.asarray(A), jnp.asarray(b)), np.repeat(
      u[:, None], t, axis=1)


@pytest.fixture(scope="module")
def fitted():
  X, u = demos(np.random.default_rng(0))
  init = tj.init_time_slices(X, 3, reg=1e-3)
  model, info = fit_jit(X, init, u=jnp.asarray(u), reg=1e-3, tol=-jnp.inf, max_iter=40,
                        duration_reg=0.5, slope_reg=1e-6)
  return X, u, init, model, info


def test_fit_matches_numpy(fitted):
  X, u, init, model, info = fitted
  n, t, p, d = X.shape
  Xm = np.asarray(X).reshape(-1, p, d)
  w, mu, sigma, h = ref.em(Xm, *map(np.asarray, init), reg=1e-3, n_iter=40)
  for a, b in zip(model.gmm, (w, mu, sigma)):
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-9)
  states = np.argmax(h, axis=1).reshape(n, t)
  np.testing.assert_array_equal(hsmm_fit.state_sequences(model.gmm, X), states)
  want = ref.semi_markov(states, 3, u, duration_reg=0.5, slope_reg=1e-6)
  for a, b in zip(np_fields(model), want):
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
  assert int(info.n_iter) == 40 and bool(info.finite)


def test_fit_recovers_the_demonstrated_durations(fitted):
  """Segments of 8 + 3 u and 12 + 5 u steps: the fitted linear durations are those lines."""
  _, _, _, model, _ = fitted
  pi, a, mean, slope, std = np_fields(model)
  np.testing.assert_allclose(pi, [1, 0, 0])
  np.testing.assert_allclose(a, [[0, 1, 0], [0, 0, 1], [0, 0, 1]])  # last state absorbing
  np.testing.assert_allclose(mean[:2], [8, 12], atol=0.5)
  np.testing.assert_allclose(slope[:2], [3, 5], atol=0.5)
  assert np.all(std >= np.sqrt(0.5) - 1e-12)


def test_semi_markov_without_u_and_unseen_states():
  rng = np.random.default_rng(1)
  states = rng.integers(0, 3, size=(3, 25))  # state 3 never seen
  got = jax.jit(hsmm_fit.estimate_semi_markov, static_argnums=1)(jnp.asarray(states), 4)
  want = ref.semi_markov(states, 4)
  for a, b in zip(got, want):
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
  assert np.all(np.diag(np.asarray(got[1]))[:3] == 0)  # states that are left: zero diagonal
  np.testing.assert_allclose(got[1][3], [0, 0, 0, 1])


# ---------------------------------------------------------------- forward variable
@pytest.fixture(scope="module")
def random_run():
  rng = np.random.default_rng(2)
  k, d_max, t = 4, 20, 35
  model = semi_markov_model(rng, k, slope=np.array([1.0, -0.5, 2.0, 0.3]))
  log_obs = 2.0 * rng.normal(size=(t, k))
  u = rng.uniform(-1.0, 1.0, t)
  return model, log_obs, u, d_max


def test_alpha_matches_explicit_sum_with_adaptive_durations(random_run):
  """Rozo et al. 2016's forward variable summed over d explicitly, Pd recomputed from u_t."""
  model, log_obs, u, d_max = random_run
  res = filter_jit(model, hsmm.init_forward(model, d_max), jnp.asarray(log_obs), jnp.asarray(u))
  pi, a, mean, slope, std = np_fields(model)
  want = ref.explicit_alpha(pi, a, mean, slope, std, np.exp(log_obs), u, d_max)
  np.testing.assert_allclose(res.alpha, want, rtol=0, atol=1e-10)


def test_occupancy_matches_yu_kobayashi(random_run):
  """h = P(s_t = i | xi_1..t) against the remaining-duration recursion (constant u)."""
  model, log_obs, _, d_max = random_run
  res = filter_jit(model, hsmm.init_forward(model, d_max), jnp.asarray(log_obs), None)
  pi, a, mean, _, std = np_fields(model)
  want = ref.yu_kobayashi_occupancy(pi, a, mean, std, np.exp(log_obs), d_max)
  np.testing.assert_allclose(res.h, want, rtol=0, atol=1e-10)
  np.testing.assert_allclose(res.h.sum(axis=1), 1.0, atol=1e-12)
  np.testing.assert_allclose(res.alpha.sum(axis=1), 1.0, atol=1e-12)
  # log p(xi_1..T) from the normalizers: the expanded-state forward's likelihood.
  b = np.exp(log_obs)
  pd = ref.duration_probs(mean, std, d_max)
  ll, alpha = 0.0, pi[:, None] * pd
  for s in range(len(b)):
    if s:
      alpha = np.concatenate([e[:, None] * pd[:, :-1] + bm[:, None] * alpha[:, 1:],
                              e[:, None] * pd[:, -1:]], axis=1)
    r = b[s] @ alpha.sum(axis=1)
    ll += np.log(r)
    bm = b[s] / r
    e = a.T @ (bm * alpha[:, 0])
  np.testing.assert_allclose(res.state.log_likelihood, ll, rtol=1e-10)


def test_no_underflow_and_shift_invariance(random_run):
  """Observation densities of exp(-800) (0 in float64): same h as the shifted ones."""
  model, log_obs, u, d_max = random_run
  s0 = hsmm.init_forward(model, d_max)
  low = filter_jit(model, s0, jnp.asarray(log_obs - 800.0), jnp.asarray(u))
  assert np.exp(-800.0) == 0.0
  base = filter_jit(model, s0, jnp.asarray(log_obs), jnp.asarray(u))
  np.testing.assert_allclose(low.h, base.h, atol=1e-10)
  np.testing.assert_allclose(low.alpha, base.alpha, atol=1e-10)
  np.testing.assert_allclose(low.state.log_likelihood,
                             base.state.log_likelihood - 800.0 * len(u), rtol=1e-12)


def test_online_steps_equal_the_scan_and_vmap(random_run):
  model, log_obs, u, d_max = random_run
  res = filter_jit(model, hsmm.init_forward(model, d_max), jnp.asarray(log_obs), jnp.asarray(u))
  s = hsmm.init_forward(model, d_max)
  for t in range(5):
    s = step_jit(model, s, jnp.asarray(log_obs[t]), jnp.asarray(u[t]))
    np.testing.assert_allclose(s.h, res.h[t], atol=1e-13)
    np.testing.assert_allclose(s.alpha, res.alpha[t], atol=1e-13)
  # vmap over instances (three observation/input sequences) equals one call each.
  lo = np.stack([log_obs, -log_obs, 0.5 * log_obs])
  us = np.stack([u, -u, 0 * u])
  batched = jax.jit(jax.vmap(hsmm.forward_filter, in_axes=(None, None, 0, 0)))(
      model, hsmm.init_forward(model, d_max), jnp.asarray(lo), jnp.asarray(us))
  for i in range(3):
    one = filter_jit(model, hsmm.init_forward(model, d_max), jnp.asarray(lo[i]), jnp.asarray(us[i]))
    np.testing.assert_allclose(batched.h[i], one.h, atol=1e-13)


def test_gradient_matches_finite_differences(random_run):
  """d/d(a, b, sigma) of a weighted sum of h and alpha over 12 observed steps."""
  model, log_obs, u, d_max = random_run
  t = 12
  w = np.random.default_rng(3).normal(size=(2, t, 4))

  def loss(theta):
    m = model._replace(duration_mean=theta[0], duration_slope=theta[1], duration_std=theta[2])
    r = hsmm.forward_filter(m, hsmm.init_forward(m, d_max), jnp.asarray(log_obs[:t]),
                          jnp.asarray(u[:t]))
    return jnp.sum(w[0] * r.h) + jnp.sum(w[1] * r.alpha) + 0.1 * r.state.log_likelihood

  theta = jnp.stack([model.duration_mean, model.duration_slope, model.duration_std])
  val_grad = jax.jit(jax.value_and_grad(loss))
  _, g = val_grad(theta)
  f = jax.jit(loss)
  eps = 1e-6
  fd = np.zeros(theta.shape)
  for idx in np.ndindex(theta.shape):
    e = jnp.zeros(theta.shape).at[idx].set(eps)
    fd[idx] = (f(theta + e) - f(theta - e)) / (2 * eps)
  assert np.all(np.isfinite(g)) and np.abs(fd).max() > 1e-3
  np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-8)


def _warped_run(model, log_obs, advances, d_max):
  def body(carry, x):
    s, clock = carry
    obs, a = x
    clock = jnp.concatenate([a[None], clock[:-1] + a])
    s = hsmm.warped_forward_step(model, s, clock, a, obs)
    return (s, clock), (s.h, s.alpha)

  init = (hsmm.init_forward(model, d_max), jnp.zeros(d_max, advances.dtype))
  return jax.lax.scan(body, init, (log_obs, advances))


def test_warped_step_at_unit_rate_is_the_forward_step(random_run):
  """A clock advancing one demonstration step per step is the plain forward variable."""
  model, log_obs, _, d_max = random_run
  model = model._replace(duration_slope=jnp.zeros_like(model.duration_slope))
  want = filter_jit(model, hsmm.init_forward(model, d_max), jnp.asarray(log_obs), None)
  (final, _), (h, alpha) = _warped_run(model, jnp.asarray(log_obs),
                                       jnp.ones(log_obs.shape[0]), d_max)
  np.testing.assert_allclose(h, want.h, rtol=0, atol=1e-12)
  np.testing.assert_allclose(alpha, want.alpha, rtol=0, atol=1e-12)
  np.testing.assert_allclose(final.log_likelihood, want.state.log_likelihood, atol=1e-10)


def test_warped_step_gradient_in_the_clock_matches_finite_differences(random_run):
  """d/d(advance_t) of a weighted sum of h and alpha over 12 observed steps at rates 0.4-1.6."""
  model, log_obs, _, d_max = random_run
  t = 12
  rng = np.random.default_rng(4)
  w = rng.normal(size=(2, t, 4))
  adv0 = jnp.asarray(rng.uniform(0.4, 1.6, t))

  def loss(adv):
    (final, _), (h, alpha) = _warped_run(model, jnp.asarray(log_obs[:t]), adv, d_max)
    return jnp.sum(w[0] * h) + jnp.sum(w[1] * alpha) + 0.1 * final.log_likelihood

  _, g = jax.jit(jax.value_and_grad(loss))(adv0)
  f = jax.jit(loss)
  eps = 1e-6
  fd = np.array([(f(adv0.at[i].add(eps)) - f(adv0.at[i].add(-eps))) / (2 * eps)
                 for i in range(t)])
  assert np.all(np.isfinite(g)) and np.abs(fd).max() > 1e-3
  np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)


def test_float32_long_run_is_finite_and_close_to_float64():
  """K = 7, d_max = 300, 2,000 observed steps: float32 stays normalized and near the numpy
  float64 recursion."""
  rng = np.random.default_rng(8)
  m64 = semi_markov_model(rng, 7)
  m64 = m64._replace(duration_mean=m64.duration_mean * 20, duration_std=m64.duration_std * 5)
  log_obs = 3.0 * rng.normal(size=(2000, 7)) - 50.0
  m32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), m64)
  r32 = filter_jit(m32, hsmm.init_forward(m32, 300), jnp.asarray(log_obs, jnp.float32), None)
  pi, a, mean, _, std = np_fields(m64)
  want = ref.yu_kobayashi_occupancy(pi, a, mean, std, np.exp(log_obs), 300)
  assert r32.h.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(r32.h)))
  np.testing.assert_allclose(r32.h.sum(axis=1), 1.0, atol=1e-5)
  np.testing.assert_allclose(r32.h, want, atol=2e-3)


def test_reproduction_reaches_last_state_after_sum_of_durations():
  """Prediction only: the argmax state changes at the cumulative expected durations, and
  u = 1 with b_i = a_i / 2 stretches the whole task by 1.5."""
  mean = np.array([10.0, 15.0, 20.0, 12.0])
  base = semi_markov_model(np.random.default_rng(4), 4, left_right=True, slope=mean / 2)
  model = base._replace(duration_mean=jnp.asarray(mean), duration_std=jnp.full(4, 1.5))
  s0 = hsmm.init_forward(model, 40)
  for u_val, scale in ((0.0, 1.0), (1.0, 1.5)):
    res = filter_jit(model, s0, None, jnp.full(100, u_val))
    np.testing.assert_allclose(res.h.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(res.state.log_likelihood, 0.0, atol=1e-10)
    q = np.argmax(np.asarray(res.h), axis=1)
    changes = np.flatnonzero(np.diff(q)) + 1  # 0-based first step of each new state
    np.testing.assert_array_equal(q[changes], [1, 2, 3])
    np.testing.assert_allclose(changes, scale * np.cumsum(mean)[:3], atol=1.0)
    assert np.all(q[changes[-1]:] == 3)


# ---------------------------------------------------------------- pbdlib-python's figures
# pbdlib-python (github itohdak/pbdlib-python, HEAD d246284), run under Python 2.7 on its own
# data, letter C of pbdlib/data/2Dletters (14 demos x 200 steps): HSMM(nb_states=5),
# init_hmm_kbins, em(demos, reg=1e-8), then its Viterbi state sequences (run-length encoded
# below), its duration estimates Mu_Pd / Sigma_Pd (compute_duration, dur_reg = 2), Trans_Pd =
# the left-right chain with an absorbing last state, init_priors = [1, 0, 0, 0, 0], and
# forward_variable_ts(200) (its duration-only forward variable, nbD = round(4 * 200 / 5)).
PBD_RUNS = [[56, 29, 35, 33, 47], [38, 37, 36, 37, 52], [31, 31, 34, 49, 55], [45, 41, 29, 42, 43],
            [44, 41, 31, 44, 40], [32, 42, 44, 42, 40], [41, 37, 35, 51, 36], [34, 39, 31, 41, 55],
            [36, 28, 37, 55, 44], [31, 32, 47, 53, 37], [35, 33, 47, 45, 40], [40, 37, 44, 38, 41],
            [36, 23, 51, 45, 45], [31, 27, 48, 36, 58]]  # states 0..4 in order in every demo
PBD_MU_PD = [37.92857142857143, 34.07142857142857, 39.214285714285715, 43.642857142857146,
             45.142857142857146]
PBD_SIGMA_PD = [8.943283349645856, 7.725435550671928, 9.072871425671588, 8.342680177711525,
                8.749149606295838]
PBD_H_TS = {  # step (0-based): forward_variable_ts h[:, step]
    10: [1.0, 6.639762101407726e-22, 4.2337768764325426e-55, 1.2400523350673185e-93,
         2.2106299789449567e-144],
    36: [0.7927228530146729, 0.20727714698532712, 1.673986344865763e-20, 2.04895780736788e-53,
         4.774905536802323e-98],
    38: [0.5572433326947597, 0.4427566673052404, 1.4382581967023789e-18, 8.292267453982043e-51,
         6.134084877895606e-95],
    39: [0.42387961594702367, 0.5761203840529763, 1.2193043899390088e-17, 1.5739479952867505e-49,
         2.1017255759209e-93],
    41: [0.1938215703300506, 0.8061784296699488, 7.331785061520721e-16, 5.048086222417269e-47,
         2.256424931546492e-90],
    72: [8.872366222629394e-30, 0.6436841805990756, 0.3563158194009244, 8.987379100678625e-17,
         6.40210382114003e-50],
    75: [5.79776544377798e-35, 0.3563158194009243, 0.6436841805990651, 1.0637752165555252e-14,
         1.1815760114921356e-46],
    112: [8.10095625395748e-135, 1.6516328849136984e-21, 0.632480837773446, 0.36751916222655306,
          9.33048742724366e-16],
    116: [1.3554717931455133e-149, 8.622529710458394e-26, 0.32590776037812036,
          0.6740922396216917, 1.87926726704077e-13],
    157: [0.0, 1.1818415424270377e-93, 6.4229424533214786e-18, 0.5920203186849216,
          0.40797968131507845],
    160: [0.0, 2.449842088335308e-100, 3.202852297298906e-20, 0.38906989125361224,
          0.6109301087463879],
    199: [0.0, 1.4786640405977691e-208, 6.783493922729619e-64, 1.5846730549399835e-12,
          0.9999999999984153],
}

# With observations (same run): forward_variable(demo=demos[0]) with its HMM emissions mu /
# sigma, after one fix to its _fwd_step, S_t = Trans_Pd^T E_t with E_t = bmx_t * ALPHA_t[:, 0]
# (Yu & Kobayashi's Eq. (6), as pbdlib-matlab's hsmm_fwd_step_hsum has it; as shipped it
# multiplies ALPHA_t[:, 0] without bmx_t and differs from the filter by up to 0.34 in h).
# Its demo 0, the first 60 of 200 steps.
PBD_DEMO0 = np.array([7.832422586520945, 8.484320557491287, 7.832422209026858, 8.484320557491431,
    7.832419160893845, 8.484320557492584, 7.832431613093706, 8.484320557487873, 7.832417154841507,
    8.484320557493342, 7.83252390468085, 8.48432055745295, 7.832249655130693, 8.48432055755672,
    7.832168946281959, 8.484320557587255, 7.833705596773073, 8.484320557005837, 7.830880796668265,
    8.484320557998982, 7.816852666869774, 8.484320559351149, 7.79537420449048, 8.484320551808654,
    7.770493897205169, 8.484320559157757, 7.742882738704013, 8.484320585748808, 7.713492505672676,
    8.484320496872328, 7.681110377903482, 8.484320517815329, 7.64074497102229, 8.484320935424284,
    7.592067998663371, 8.484319999066285, 7.542957809442962, 8.484319423511671, 7.497401936144001,
    8.484325205330988, 7.45243687214821, 8.48431684990453, 7.4062648638636235, 8.484300853278672,
    7.354067073776857, 8.484373397473856, 7.292827498323601, 8.4843210622719, 7.227024618453089,
    8.484036349310767, 7.162582258147101, 8.485044282519217, 7.092490064665036, 8.488892019955202,
    7.002141842080611, 8.495590327607871, 6.894792392126782, 8.503608087948853, 6.777488495633705,
    8.511418061312877, 6.650041755116681, 8.5191024306362, 6.5149143609980475, 8.526789237891695,
    6.372290665638987, 8.534596328255445, 6.220878839533618, 8.54260709240751, 6.0563833095382575,
    8.549347310586098, 5.877862776787655, 8.553292265467421, 5.701997804493021, 8.554216249847995,
    5.5234297197485285, 8.553895048007798, 5.309788717810735, 8.55452142223901, 5.067445860108344,
    8.553361957973175, 4.818960819124284, 8.546796446848143, 4.554161542817282, 8.53589940880481,
    4.285478543239787, 8.524617103831671, 4.043203315320484, 8.514539178306737,
    3.7885714098116745, 8.496641667465267, 3.502617485811453, 8.469525188597533,
    3.247035912337062, 8.443731019893669, 3.0228364959833205, 8.410481152683394,
    2.781280927006317, 8.362787868953092, 2.533582842373046, 8.314519098715168,
    2.2890355926512855, 8.264018413348381, 2.0046544271012743, 8.198085782902716,
    1.6740035763948524, 8.119694530316394, 1.3637196154878668, 8.044043126024764,
    1.0852576623087247, 7.973292582065722, 0.7745015966178964, 7.894113915240142,
    0.4573117725544258, 7.814485501157397, 0.18499843548635425, 7.7465662730357625,
    -0.09450615210165278, 7.668890493973032, -0.399901709519487, 7.571588171245864]).reshape(60, 2)
PBD_MU = np.array([5.667526537237771, 8.231148735995292, -3.799903374946079, 6.0277771009712255,
    -7.122565032715337, -1.1835674126364712, -0.2025582634752026, -6.05060173273082,
    7.206666009013226, -6.560090333753637]).reshape(5, 2)
PBD_SIGMA = np.array([4.735246846070897, 0.37372045316715835, 0.3737204531671584,
    0.18521181739328904, 5.953737500230967, 3.0382236754937626, 3.038223675493762,
    1.9396251043371369, 1.2037414270765856, -1.0771924198545417, -1.077192419854542,
    5.8569891662231495, 11.102160772540222, -1.3231141559215358, -1.3231141559215358,
    0.4784151266837701, 0.4956031695996113, -0.031303143270782444, -0.031303143270782444,
    0.1804735739472449]).reshape(5, 2, 2)
PBD_H_OBS = {  # step: forward_variable(demo=demos[0]) h[:, step], Eq. (6) with E
    40: [0.9999914728850912, 8.527114908891702e-06, 3.984587845432508e-84, 9.19717375460339e-281,
        0.0],
    44: [0.999072783538521, 0.0009272164614789217, 1.1200502505154576e-75,
        4.1254686531234095e-268, 0.0],
    46: [0.9932424446990848, 0.00675755530091515, 1.5395452017479705e-71, 2.6159210135707896e-261,
        0.0],
    48: [0.9711959859675017, 0.028804014032498406, 7.1351682958236255e-68,
        1.3723891893705083e-254, 0.0],
    50: [0.8873792951484043, 0.11262070485159567, 9.217019968538067e-64, 2.2544189792081127e-247,
        0.0],
    52: [0.572222550167451, 0.42777744983254895, 2.1927972071651757e-58, 2.627222704684862e-238,
        0.0],
    53: [0.3051912072612064, 0.6948087927387937, 1.745203241233597e-55, 3.2362142985562595e-233,
        0.0],
    55: [0.016749546519111272, 0.9832504534808887, 7.700046028797018e-50, 1.7927681104961924e-223,
        0.0],
    59: [8.85392911202346e-09, 0.999999991146071, 2.1439788575845122e-39, 1.717310032600406e-204,
        0.0],
}


def test_durations_match_pbdlib_python_on_its_letters():
  """Its Mu_Pd: equal for states 1-3; its counting loop over the concatenated sequences
  starts at cnt = 2 for the very first run and stops one short on the very last, hence
  -+1/N on states 0 and 4. Its Sigma_Pd is the biased std + dur_reg (2)."""
  states = np.stack([np.repeat(np.arange(5), r) for r in PBD_RUNS])
  n = len(PBD_RUNS)
  pi, a, mean, _, std = jax.jit(hsmm_fit.estimate_semi_markov, static_argnums=1)(
      jnp.asarray(states), 5, duration_reg=0.0)
  want = np.array(PBD_MU_PD) + np.array([-1, 0, 0, 0, 1]) / n
  np.testing.assert_allclose(mean, want, rtol=1e-13)
  biased = np.asarray(std) * np.sqrt((n - 1) / n)
  np.testing.assert_allclose(biased[1:4], np.array(PBD_SIGMA_PD[1:4]) - 2.0, rtol=1e-12)
  np.testing.assert_allclose(pi, np.eye(5)[0])
  np.testing.assert_allclose(a, np.eye(5, k=1) + np.diag([0, 0, 0, 0, 1.0]))


def test_prediction_matches_pbdlib_python_forward_variable_ts():
  """Its duration-only forward variable on its fitted letter-C model, to 1e-12. Its Pd is
  N(d - 1 | Mu_Pd, Sigma_Pd) for duration d (Pd[:, 0] is duration 1) with Sigma_Pd used as
  the variance: the same distribution is mean Mu_Pd + 1, std sqrt(Sigma_Pd) here."""
  k = 5
  gmm = TPGMM(jnp.full(k, 1.0 / k), jnp.zeros((k, 1, 1)), jnp.ones((k, 1, 1, 1)))
  model = hsmm.TPHSMM(gmm=gmm, initial=jnp.asarray(np.eye(k)[0]),
                      transition=jnp.asarray(np.eye(k, k=1) + np.diag([0, 0, 0, 0, 1.0])),
                      duration_mean=jnp.asarray(PBD_MU_PD) + 1.0, duration_slope=jnp.zeros(k),
                      duration_std=jnp.sqrt(jnp.asarray(PBD_SIGMA_PD)))
  res = filter_jit(model, hsmm.init_forward(model, 160), None, None, n_steps=200)
  steps = sorted(PBD_H_TS)
  np.testing.assert_allclose(np.asarray(res.h)[steps], [PBD_H_TS[t] for t in steps],
                             rtol=0, atol=1e-12)

def test_filter_matches_pbdlib_forward_variable_with_observations():
  """Its emissions on its demo 0 (first 60 steps, the 0 -> 1 switch at 53), to 1e-10."""
  k = 5
  gmm = GMM(jnp.full(k, 1.0 / k), jnp.asarray(PBD_MU), jnp.asarray(PBD_SIGMA))
  log_obs = jax.jit(jax.vmap(hsmm.observation_loglik, in_axes=(None, 0, None)),
                    static_argnums=2)(gmm, jnp.asarray(PBD_DEMO0), (0, 1))
  model = hsmm.TPHSMM(gmm=TPGMM(gmm.weights, gmm.means[:, None], gmm.covs[:, None]),
                      initial=jnp.asarray(np.eye(k)[0]),
                      transition=jnp.asarray(np.eye(k, k=1) + np.diag([0, 0, 0, 0, 1.0])),
                      duration_mean=jnp.asarray(PBD_MU_PD) + 1.0, duration_slope=jnp.zeros(k),
                      duration_std=jnp.sqrt(jnp.asarray(PBD_SIGMA_PD)))
  res = filter_jit(model, hsmm.init_forward(model, 160), log_obs, None)
  steps = sorted(PBD_H_OBS)
  np.testing.assert_allclose(np.asarray(res.h)[steps], [PBD_H_OBS[t] for t in steps],
                             rtol=0, atol=1e-10)



# ---------------------------------------------------------------- emissions and GMR
def test_observation_loglik_matches_scipy():
  rng = np.random.default_rng(5)
  a = rng.normal(size=(3, 4, 4))
  gmm = GMM(jnp.full(3, 1 / 3), jnp.asarray(rng.normal(size=(3, 4))),
            jnp.asarray(a @ np.swapaxes(a, 1, 2) + 0.5 * np.eye(4)))
  x = rng.normal(size=2)
  got = jax.jit(hsmm.observation_loglik, static_argnums=2)(gmm, jnp.asarray(x), (1, 3))
  want = [multivariate_normal(np.asarray(gmm.means)[i, [1, 3]],
                              np.asarray(gmm.covs)[i][np.ix_([1, 3], [1, 3])]).logpdf(x)
          for i in range(3)]
  np.testing.assert_allclose(got, want, rtol=1e-12)


@pytest.mark.parametrize("in_dims", [(), (0,), (0, 2)])
def test_state_gmr_on_product_for_new_frames(in_dims):
  rng = np.random.default_rng(6)
  k, p, d = 3, 2, 4
  a = rng.normal(size=(k, p, d, d))
  tp = TPGMM(jnp.full(k, 1 / k), jnp.asarray(rng.normal(size=(k, p, d))),
             jnp.asarray(a @ np.swapaxes(a, -1, -2) / d + 0.3 * np.eye(d)))
  A = np.eye(d) + 0.4 * rng.normal(size=(p, d, d))
  b = rng.normal(size=(p, d))
  gmm = tj.product(tp, jnp.asarray(A), jnp.asarray(b))
  h = rng.dirichlet(np.ones(k))
  out = tuple(i for i in range(d) if i not in in_dims)
  x_in = rng.normal(size=len(in_dims)) if in_dims else None
  mean, cov = gmr_jit(gmm, jnp.asarray(h), out, in_dims,
                      None if x_in is None else jnp.asarray(x_in))
  means, covs = ref.product(np.asarray(tp.means), np.asarray(tp.covs), A, b)
  want_mean, want_cov = ref.state_gmr(means, covs, h, out, in_dims, x_in)
  np.testing.assert_allclose(mean, want_mean, rtol=1e-9, atol=1e-10)
  np.testing.assert_allclose(cov, want_cov, rtol=1e-9, atol=1e-10)


def test_state_gmr_with_time_gamma_is_time_gmr():
  """h = gamma(t) of Eq. (13) gives back the paper's time-driven GMR, Eqs. (14)-(15)."""
  rng = np.random.default_rng(7)
  a = rng.normal(size=(3, 3, 3))
  gmm = GMM(jnp.asarray([0.2, 0.5, 0.3]), jnp.asarray(rng.normal(size=(3, 3))),
            jnp.asarray(a @ np.swapaxes(a, 1, 2) + 0.3 * np.eye(3)))
  t = 0.3
  w, mu, sigma = map(np.asarray, gmm)
  logp = [np.log(w[i]) + multivariate_normal(mu[i, 0], sigma[i, 0, 0]).logpdf(t) for i in range(3)]
  gamma = np.exp(np.array(logp) - np.logaddexp.reduce(logp))
  mean, cov = gmr_jit(gmm, jnp.asarray(gamma), (1, 2), (0,), jnp.asarray([t]))
  want_mean, want_cov = jax.jit(tj.gmr, static_argnums=(2, 3))(gmm, jnp.asarray([t]), (0,), (1, 2))
  np.testing.assert_allclose(mean, want_mean, rtol=1e-12)
  np.testing.assert_allclose(cov, want_cov, rtol=1e-12)


# ---------------------------------------------------------------- bad input
def test_bad_inputs_raise(random_run):
  model, log_obs, u, d_max = random_run
  s0 = hsmm.init_forward(model, d_max)
  g2 = GMM(jnp.ones(2) / 2, jnp.zeros((2, 3)), jnp.tile(jnp.eye(3), (2, 1, 1)))
  cases = [
      (lambda: hsmm.init_forward(model, 0), "d_max"),
      (lambda: hsmm.init_forward(model, 5.0), "d_max"),
      (lambda: hsmm.forward_step(model, s0, jnp.zeros(3)), "log_obs"),
      (lambda: hsmm.forward_step(model, s0, None, jnp.zeros(2)), "u"),
      (lambda: hsmm.forward_step(model._replace(transition=model.transition * 2), s0),
       "model.transition"),
      (lambda: hsmm.forward_step(model._replace(duration_std=-model.duration_std), s0),
       "model.duration_std"),
      (lambda: hsmm.forward_step(model._replace(initial=jnp.ones(3) / 3), s0), "model.transition"),
      (lambda: hsmm.forward_filter(model, s0), "n_steps"),
      (lambda: hsmm.forward_filter(model, s0, jnp.asarray(log_obs), jnp.zeros(3)), "log_obs/u"),
      (lambda: hsmm.forward_filter(model, s0, jnp.asarray(log_obs)[0]), "log_obs"),
      (lambda: hsmm_fit.estimate_semi_markov(jnp.asarray([[0, 4]]), 3), "states"),
      (lambda: hsmm_fit.estimate_semi_markov(jnp.asarray([[0, 1]]), 3, jnp.zeros(2)), "u"),
      (lambda: hsmm_fit.estimate_semi_markov(jnp.asarray([[0, 1]]), 3, duration_reg=-1.0),
       "duration_reg"),
      (lambda: hsmm_fit.fit_hsmm(jnp.zeros((5, 2, 3)), model.gmm), "X"),
      (lambda: hsmm.state_gmr(g2, jnp.ones(3) / 3, (1,)), "h"),
      (lambda: hsmm.state_gmr(g2, jnp.asarray([0.7, 0.7]), (1,)), "h"),
      (lambda: hsmm.state_gmr(g2, jnp.ones(2) / 2, (1,), (0,)), "x_in"),
      (lambda: hsmm.state_gmr(g2, jnp.ones(2) / 2, (1,), (), jnp.zeros(1)), "x_in"),
      (lambda: hsmm.observation_loglik(g2, jnp.zeros(2), (0,)), "x"),
  ]
  for fn, field in cases:
    with pytest.raises(ValueError, match=field):
      fn()
