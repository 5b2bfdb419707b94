"""Gradient tuning: the pipeline gradient against finite differences, the trust region, the
objective's penalty, the watchdog.

The gradient check runs the real pipeline on the WAM in float64 (theta -> R -> product ->
GMR -> impedance_gains (CARE, implicit adjoint) -> MJX rollouts -> J), at a working operating
point: stable rollouts carrying the object, plus one lane that a 2 kN push makes unstable, so
the check also shows that a failed rollout (scored by the constant penalty) leaves the
batch's gradient finite and right. One compiled value-and-gradient program serves the
gradient and the finite differences (its value output).
"""

import io
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

# A tiny WAM tuning problem: 2 demonstrations of a 6 s carry, K = 4, gains at 50 Hz.
WAM_TINY = ("experiment.dtype=float64", "experiment.fast_compile=true", "demos.n_demos=2",
            "demos.n_steps=60", "demos.duration=6.0", "model.n_components=4",
            "model.max_iter=30", "rollout.control_dt=0.02", "tune.n_train_frames=2",
            "tune.n_heldout_frames=1", "tune.n_devices=1", "tune.checkpoint=false",
            "record.enabled=false", "tune.parameterization=log_diag",
            "tune.gradient=arm",  # the MJX pipeline's own gradient (the plant's: its own test)
            "tune.chance_constraints=false",  # J = the mean of the per-rollout objective
            # 2 demonstrations of a 6 s carry do not resolve the paper's 2 mm / 10 cm/s
            # floors (5.7 % of the steps saturated): the 1 cm / 3 cm/s / 0.5 N ones
            "control.cov_floor=[1e-4, 1e-3, 0.25]")

_CACHE: dict = {}


def wam_problem():
  """(setup, theta0, a batch of a stable and an unstable lane), built once per session."""
  if "wam" not in _CACHE:
    from experiments import config as config_lib, pipeline, progress, tune
    config = config_lib.load("tune", WAM_TINY)[0]
    st = tune.setup(pipeline.resolve(config), progress.Progress(quiet=True))
    _, theta = tune.initial_params(config)
    # Two lanes of the first training frames: one as is, one with a 2 kN push mid-carry (the
    # arm cannot hold it). Both get one pulse slot; the first pushes with 0 N.
    batch = jax.tree.map(lambda a: jnp.concatenate([a[:1], a[:1]]), st.train)
    t_mid = 0.5 * float(st.times[-1])
    n, dtype = batch.origins.shape[0], batch.origins.dtype
    push = jnp.zeros((n, 1, 3), dtype).at[-1, 0, 0].set(2000.0)
    batch = batch._replace(humans=batch.humans._replace(
        pulse_start=jnp.full((n, 1), t_mid, dtype),
        pulse_end=jnp.full((n, 1), t_mid + 0.3, dtype), pulse_force=push))
    _CACHE["wam"] = (st, theta, batch)
  return _CACHE["wam"]


def test_pipeline_gradient_matches_central_differences_on_the_wam():
  st, theta, batch = wam_problem()

  def value_grad(t):
    (value, m), grad = st.tuner.value_and_grad(t, st.model, batch)
    return float(value), np.asarray(grad), {k: np.asarray(v) for k, v in m.items()}

  value, grad, m = value_grad(theta)
  # The operating point works: the carry is stable, placed within 3 cm (a 6 s carry learned
  # from 2 demonstrations with K = 4) and rarely saturated ...
  assert m["finite"].tolist() == [True, False]
  assert m["placement_error"][0] < 0.03 and m["saturation"][0] < 0.03
  # ... and the failed lane scores the penalty, counted in the mean (never dropped).
  penalty = st.evaluator.scoring.failure_penalty
  assert m["objective"][1] == penalty
  assert value == pytest.approx(np.mean(m["objective"]), rel=1e-12)
  assert np.all(np.isfinite(grad)) and np.max(np.abs(grad)) > 0
  # Central differences per parameter (theta = log diag R), h = 1e-4, on forward passes
  # only (the Tuner's evaluate: the same figures, no adjoint), J = the mean of objective.
  def value(t):
    return float(np.mean(np.asarray(
        st.tuner.evaluate(st.tuner.cost(t), st.model, batch)["objective"], np.float64)))

  assert value(theta) == pytest.approx(float(np.mean(m["objective"])), rel=1e-12)
  h = 1e-4
  for i in range(theta.shape[0]):
    e = np.zeros(theta.shape[0])
    e[i] = h
    fd = (value(theta + e) - value(theta - e)) / (2 * h)
    assert grad[i] == pytest.approx(fd, rel=2e-3, abs=1e-4 * np.max(np.abs(grad))), i


# ------------------------------------------------------------------------------------------
# The trust region, on a toy problem with the Tuner's interface (no simulation).


def _toy_tuner(fail_beyond: float, learning_rate: float, validation_center: float = 1.0):
  """A Tuner whose 'rollouts' are J = |theta - 1|^2, failing where theta[0] > fail_beyond;
  its forward pass (`evaluate`, the validation frames') scores |theta - validation_center|^2
  (a training optimum that does not generalize where validation_center != 1)."""
  import optax
  from experiments import tune

  opt = optax.sgd(learning_rate)

  @jax.jit
  def value_and_grad(theta, model, batch):
    def loss(t):
      fail = t[0] > fail_beyond
      j = jnp.where(fail, 100.0, jnp.sum((t - 1.0) ** 2))
      ones = jnp.ones(2, bool)
      return j, {"objective": jnp.full(2, j), "finite": ones & ~fail, "ik_ok": ones}
    return jax.value_and_grad(loss, has_aux=True)(theta)

  @jax.jit
  def propose(theta, state, grad, value, scale, model, batch):
    updates, state = opt.update(grad, state, theta)
    return optax.apply_updates(theta, jax.tree.map(lambda u: scale * u, updates)), state

  @jax.jit
  def evaluate(cost, model, batch):
    j = jnp.sum((cost - validation_center) ** 2)
    return {"objective": jnp.full(2, j), "finite": jnp.ones(2, bool), "ik_ok": jnp.ones(2, bool)}

  return tune.Tuner(value_and_grad=value_and_grad, propose=propose, evaluate=evaluate,
                    cost=lambda theta: theta, optimizer=opt)


def test_trust_region_rejects_steps_that_fail_rollouts_and_recovers():
  from experiments import tune
  # SGD with lr 0.9 from 0 would step to 1.8 (> 1.2: the rollouts fail there).
  tuner = _toy_tuner(fail_beyond=1.2, learning_rate=0.9)
  theta = jnp.zeros(2)
  first = tune.evaluate_at(tuner, theta, tuner.optimizer.init(theta), None, None)
  rec = tune.optimize(tuner, first, None, None, 6, guard=_NoGuard())
  h = rec["history"]
  assert len(h) == 7 and h[0] == pytest.approx(2.0)
  assert all(b <= a for a, b in zip(h, h[1:]))  # accepted values never rise
  assert rec["rejected"] and rec["rejected"][0]["step"] == 1
  assert rec["rejected"][0]["n_failed"] == 2
  assert max(rec["n_failed"]) == 0  # no accepted point has a failed rollout
  assert h[-1] < 0.05 * h[0]


def test_validation_frames_stop_the_steps_that_do_not_generalize():
  from experiments import tune
  # Training optimum theta = 1, validation optimum 0.4. SGD (lr 0.5) from 0 steps to 1:
  # training J falls (2 -> 0) but validation J rises (0.32 -> 0.72): rejected, trust halved;
  # 0.5 lowers both (0.5, 0.02): accepted; every later step towards 1 raises validation J.
  tuner = _toy_tuner(fail_beyond=10.0, learning_rate=0.5, validation_center=0.4)
  theta = jnp.zeros(2)
  first = tune.evaluate_at(tuner, theta, tuner.optimizer.init(theta), None, None)
  rec = tune.optimize(tuner, first, None, None, 4, guard=_NoGuard(), validation=jnp.zeros(2))
  v = rec["validation_history"]
  np.testing.assert_allclose(v, [0.32, 0.32, 0.02, 0.02, 0.02], rtol=1e-5)
  np.testing.assert_allclose(rec["last"].theta, [0.5, 0.5], rtol=1e-6)
  assert rec["history"][-1] == pytest.approx(0.5)
  assert [(r["step"], r["reason"]) for r in rec["rejected"]] == [
      (1, "validation"), (3, "validation"), (4, "validation")]
  assert rec["rejected"][0]["validation_objective"] == pytest.approx(0.72, rel=1e-5)
  # Without the split the same steps go on to the training optimum.
  rec = tune.optimize(tuner, first, None, None, 4, guard=_NoGuard())
  assert rec["validation_history"] == [] and not rec["rejected"]
  np.testing.assert_allclose(rec["last"].theta, [1.0, 1.0], rtol=1e-6)


def test_the_validation_split_is_part_of_the_training_frames():
  from experiments import config as config_lib, pipeline, progress, tune
  from experiments.config import ConfigError
  config = config_lib.load("tune", WAM_TINY + ("tune.n_validation_frames=2",))[0]
  with pytest.raises(ConfigError, match="tune.n_validation_frames"):
    tune.setup(pipeline.resolve(config), progress.Progress(quiet=True))
  report = {"train": {"objective": 1.0, "n_rollouts": 3},
            "validation": {"objective": 2.0, "n_rollouts": 1},
            "heldout": {"objective": 9.0, "n_rollouts": 5}}
  assert tune.training_objective(report) == pytest.approx(1.25)  # never the held-out frames


def test_objective_scores_failures_with_the_penalty_and_states_units():
  import sims
  from experiments import objective
  obj = objective.Objective(placement_scale=0.01, tracking_scale=0.02, force_scale=5.0,
                            accel_scale=5.0, duration=10.0, failure_penalty=100.0)
  z = jnp.zeros(3)
  m = sims.Metrics(placement_error=z, reference_miss=z,
                   release_tracking=jnp.array([0.01, 0.02, jnp.nan]),
                   tracking_error=jnp.array([0.02, 0.0, 0.0]),
                   robot_effort=jnp.array([250.0, 0.0, 0.0]),
                   human_effort=jnp.array([0.0, 500.0, 0.0]), peak_force=z, saturation=z,
                   ik_error=z, ik_ok=jnp.array([True, True, True]),
                   finite=jnp.array([True, True, False]))
  j = np.asarray(objective.per_rollout(m, obj))
  # 1 (placement = scale) + 1 (tracking = scale) + 1 (RMS u = 5 m/s^2); 4 + 2 (RMS f = 7.07 N).
  np.testing.assert_allclose(j, [3.0, 6.0, 100.0], rtol=1e-6)
  # The failed rollout's gradient is 0, not NaN, even where its own metrics are NaN.
  g = jax.grad(lambda p: jnp.sum(objective.per_rollout(m._replace(release_tracking=p), obj)))(
      m.release_tracking)
  assert np.all(np.isfinite(np.asarray(g))) and float(g[2]) == 0.0
  text = objective.describe(obj)
  assert "0.01 m" in text and "5 N" in text and "5 m/s^2" in text and "100" in text


def test_constrained_objective_is_the_effort_plus_squared_hinges():
  from experiments import objective
  obj = objective.Objective(kind="constrained", force_scale=5.0, duration=10.0,
                            tracking_budget=0.005, felt_mass_max=4.0, penalty=10.0)
  z, ones = jnp.zeros(3), jnp.ones(3, bool)
  m = {"human_effort": jnp.array([250.0, 250.0, 0.0]),   # RMS 5 N: 1
       "tracking_error": jnp.array([0.004, 0.0075, 0.0]),  # 1.5x the budget: 10 * 0.25
       "felt_mass": jnp.array([[2.0, 3.0, 4.0], [1.0, 1.0, 6.0], [1.0, 1.0, 1.0]]),
       "finite": jnp.array([True, True, False]), "ik_ok": ones, "release_tracking": z}
  np.testing.assert_allclose(objective.per_rollout(m, obj), [1.0, 1.0 + 2.5 + 2.5, 100.0],
                             rtol=1e-6)
  assert "felt mass / 4" in objective.describe(obj) and "0.005 m" in objective.describe(obj)
  with pytest.raises(ValueError, match="felt"):
    objective.per_rollout({k: v for k, v in m.items() if k != "felt_mass"}, obj)


def test_smoothed_hinge_is_the_kernel_estimate_and_the_plain_hinge_in_the_limit():
  from experiments import objective
  x = jnp.array([-0.3, -0.1, 0.0, 0.05, 9.0])
  ok = jnp.array([True, True, True, True, False])  # the failed lane sets no bandwidth
  got = np.asarray(objective.smoothed_hinge(x, ok))
  h = objective.SILVERMAN * np.std(np.asarray(x[:4]), ddof=1) * 4 ** -0.2
  eps = np.linspace(-8.0, 8.0, 200001)  # E[max(0, x + h eps)^2] by quadrature
  pdf = np.exp(-0.5 * eps ** 2) / np.sqrt(2 * np.pi)
  want = [np.trapezoid(np.maximum(xi + h * eps, 0.0) ** 2 * pdf, eps) for xi in np.asarray(x)]
  np.testing.assert_allclose(got, want, rtol=1e-4)
  assert got[0] > 0.0  # a frame inside the budget still tells how close the batch comes
  # One rollout (no spread) or equal figures: the plain squared hinge, finite gradients.
  one = objective.smoothed_hinge(jnp.array([0.2]), jnp.array([True]))
  assert float(one[0]) == pytest.approx(0.04)
  same = lambda v: jnp.sum(objective.smoothed_hinge(v, jnp.ones(3, bool)))  # noqa: E731
  g = np.asarray(jax.grad(same)(jnp.full(3, -0.1)))
  assert np.all(np.isfinite(g)) and float(same(jnp.full(3, -0.1))) == 0.0


def test_prediction_bound_is_students_and_the_chance_constrained_j_uses_it():
  """`objective.prediction_bound`: mean + t_{0.95, n-1} s sqrt(1 + 1/n) over the rollouts
  that count (scipy's t quantile), finite gradients at zero spread; `batch_value(bound=True)`
  is the partner's mean plus each squared hinge once, on the bound."""
  from scipy import stats

  from experiments import objective
  rng = np.random.default_rng(4)
  x = jnp.asarray(np.concatenate([rng.normal(0.8, 0.1, 8), [50.0]]))
  ok = jnp.asarray([True] * 8 + [False])
  x8 = np.asarray(x[:8])
  want = x8.mean() + stats.t.ppf(0.95, 8) * x8.std(ddof=1) * np.sqrt(1 + 1 / 8)
  # n - 1 = 8 degrees of freedom: B = 9 rollouts, one failed
  assert float(objective.prediction_bound(x, ok)) == pytest.approx(want, rel=2e-3)
  g = jax.grad(lambda v: objective.prediction_bound(v, jnp.ones(3, bool)))(jnp.full(3, 0.5))
  assert np.all(np.isfinite(np.asarray(g)))
  obj = objective.Objective(kind="constrained", tracking_budget=1.0, placement_budget=1.0,
                            felt_mass_max=2.0, penalty=10.0, duration=1.0, force_scale=1.0)
  n = 6
  m = {"tracking_error": jnp.asarray(rng.uniform(0.7, 1.0, n)),
       "release_tracking": jnp.full(n, 0.1), "human_effort": jnp.asarray(rng.uniform(1, 2, n)),
       "felt_mass": jnp.ones((n, 3)), "finite": jnp.ones(n, bool), "ik_ok": jnp.ones(n, bool)}
  e = np.asarray(m["tracking_error"])
  bound = e.mean() + stats.t.ppf(0.95, n - 1) * e.std(ddof=1) * np.sqrt(1 + 1 / n)
  want = np.mean(np.asarray(m["human_effort"])) + 10.0 * max(bound - 1.0, 0.0) ** 2
  assert bound > 1.0 > e.max()  # no training rollout over the budget, the bound over it
  assert float(objective.batch_value(m, obj, bound=True)) == pytest.approx(want, rel=1e-3)
  assert float(objective.batch_value(m, obj)) == pytest.approx(
      np.mean(np.asarray(m["human_effort"])), rel=1e-12)


def test_felt_mass_is_averaged_over_the_carry():
  import sims
  from experiments import objective
  times = jnp.linspace(0.0, 10.0, 101)
  human = sims.make_human(10.0, dtype=jnp.float64)  # holds fully over [3.1, 7.2] s
  kf = jnp.zeros((101, 3, 3)).at[:, 0, 0].set(0.5).at[:, 2, 2].set(
      jnp.where((times > 5.0), 0.75, 0.0))
  felt = np.asarray(objective.felt_mass_carrying(kf, times, human))
  inside = (np.asarray(times) >= 3.1 - 1e-9) & (np.asarray(times) <= 7.2 + 1e-9)
  want_x3 = np.mean(np.where(np.asarray(times)[inside] > 5.0, 4.0, 1.0))
  np.testing.assert_allclose(felt, [2.0, 1.0, want_x3], rtol=1e-9)


def test_paired_improvement_and_its_interval():
  from experiments import tune
  rng = np.random.default_rng(0)
  ref = rng.uniform(1.0, 3.0, 64)  # rollouts differ a lot; the pairing removes that spread
  out = tune.paired_improvement(0.9 * ref + rng.normal(0.0, 0.01, 64), ref)
  assert out["value"] == pytest.approx(0.1, abs=3e-3) and out["n"] == 64
  lo, hi = out["ci_lo"], out["ci_hi"]
  assert lo < out["value"] < hi and hi - lo < 0.01
  same = tune.paired_improvement(ref, ref)
  assert same["value"] == same["ci_lo"] == same["ci_hi"] == 0.0


def test_safe_norm_has_a_zero_gradient_at_zero():
  from sims.rollout import safe_norm
  assert np.isnan(np.asarray(jax.grad(jnp.linalg.norm)(jnp.zeros(3)))).all()  # the pitfall
  g = jax.grad(lambda x: jnp.maximum(1.0, safe_norm(x)))(jnp.zeros(3))
  assert np.all(np.asarray(g) == 0.0)
  x = jnp.array([3.0, 4.0, 0.0])
  assert float(safe_norm(x)) == 5.0
  np.testing.assert_allclose(jax.grad(safe_norm)(x), x / 5.0)


def test_watchdog_ends_a_stuck_run_with_a_message():
  import threading
  import time
  from experiments import watchdog
  stream, ended = io.StringIO(), threading.Event()
  codes = []

  def fake_exit(code):
    codes.append(code)
    ended.set()

  with watchdog.Watchdog(0.2, "tune step 3", exit=fake_exit, stream=stream) as guard:
    for _ in range(3):  # kicked in time: nothing happens
      time.sleep(0.05)
      guard.kick()
    assert not ended.is_set()
    assert ended.wait(5.0)  # then stuck: it fires
  assert codes == [watchdog.EXIT_CODE]
  msg = stream.getvalue()
  assert "tune step 3" in msg and "tune.step_timeout" in msg and msg.count("\n") == 1


def test_parameterizations_round_trip():
  from experiments import tune
  diag = np.array([0.01, 0.02, 0.03, 0.5, 1.0, 2.0])
  for p in ("log_diag", "cholesky"):
    theta = tune.params_from_diagonal(diag, p, jnp.float64)
    np.testing.assert_allclose(tune.cost_from_params(theta, p), np.diag(diag), rtol=1e-12)
  # R_t on a time basis: the constant start is diag(diag) at every step.
  import tpgmm_jax as tg
  basis = tg.bernstein_basis(jnp.linspace(0.0, 2.0, 7), 3)
  theta = tune.params_from_diagonal(diag, "time_basis", jnp.float64, 3)
  np.testing.assert_allclose(tune.cost_from_params(theta, "time_basis", basis),
                             np.broadcast_to(np.diag(diag), (7, 6, 6)), rtol=1e-12)
  # Every Cholesky parameter gives an SPD R, off-diagonal terms included.
  theta = jnp.asarray(np.random.default_rng(1).normal(size=(6, 6)))
  r = np.asarray(tune.cost_from_params(theta, "cholesky"))
  assert np.allclose(r, r.T) and np.min(np.linalg.eigvalsh(r)) > 0
  with pytest.raises(ValueError, match="parameterization"):
    tune.cost_from_params(theta, "eig")


def test_too_many_devices_is_a_config_error():
  from experiments import config as config_lib, pipeline, progress, record, tune
  from experiments.config import ConfigError
  config = config_lib.load("tune", WAM_TINY + ("tune.n_devices=64",))[0]
  with pytest.raises(ConfigError, match="tune.n_devices"):
    tune.run(pipeline.resolve(config), None, record.Tee([]), progress.Progress(quiet=True))


@pytest.mark.slow
def test_a_tiny_wam_tuning_run_lowers_the_objective_and_reports_it():
  """The whole run (3 steps, held-out report): `python -m pytest -m slow tests/test_tune.py`."""
  from experiments import config as config_lib, pipeline, progress, record, tune
  config = config_lib.load("tune", WAM_TINY + ("tune.steps=3",))[0]
  m = tune.run(pipeline.resolve(config), None, record.Tee([]), progress.Progress(quiet=True))
  h = m["objective_history"]
  assert len(h) == 4 and all(math.isfinite(v) for v in h)
  assert all(b <= a for a, b in zip(h, h[1:])) and h[-1] < h[0]
  assert m["train_objective_before"] == pytest.approx(h[0], rel=1e-9)
  assert m["train_objective_after"] == pytest.approx(h[-1], rel=1e-9)
  for name in ("tuned", "paper", "initial"):
    ev = m["evaluation"][name]["heldout"]
    assert ev["n_rollouts"] == 1 and math.isfinite(ev["objective"])
  # the terms of tune.toml's objective ("constrained": the person's effort and the hinges)
  assert config.objective.kind == "constrained"
  assert set(m["train_terms_before"]) == {"partner_force", "tracking_excess",
                                          "placement_excess", "felt_mass_excess"}


def test_candidates_are_the_paper_r_and_the_constant_grid():
  from experiments import config as config_lib, tune
  config = config_lib.load("tune", WAM_TINY + ("tune.grid_r=[0.01, 0.03]",
                                                "tune.grid_ratios=[0.01, 0.1]"))[0]
  cands = tune.candidates(config, None, None, None, jnp.float64)
  assert list(cands) == ["paper", "grid_r=0.01,ratio=0.01", "grid_r=0.01,ratio=0.1",
                         "grid_r=0.03,ratio=0.01", "grid_r=0.03,ratio=0.1"]
  np.testing.assert_allclose(np.diag(cands["grid_r=0.03,ratio=0.1"]),
                             [0.03] * 3 + [0.003] * 3, rtol=1e-12)
  np.testing.assert_allclose(cands["paper"], 0.01 * np.eye(6))


def test_the_task_space_plant_gives_the_arms_gradient_and_its_corrected_value():
  """`tune.gradient = "shaped"`: the gradient of the plant of Eq. (16) (`sims.robots.shaped`)
  points where the arm's (MJX) does, and with the offsets of `plant_offsets` the plant's J
  is the arm's at that theta (zeroth-order consistency), the failed lane included."""
  import dataclasses

  from experiments import tune
  from sims.robots import shaped

  st, theta, batch = wam_problem()
  ev = st.evaluator
  plant = dataclasses.replace(ev, env=shaped.from_arm(ev.env))
  tuner = tune.make_tuner(ev, parameterization="log_diag", optimizer="adam",
                          learning_rate=0.1, n_devices=1, fast_compile=True, plant=plant)
  (_, m_arm), g_arm = st.tuner.value_and_grad(theta, st.model, batch)
  arm = {k: np.asarray(v) for k, v in m_arm.items()}
  _, m_plant = tuner.plant_value(theta, st.model, batch, None)
  plant_m = {k: np.asarray(v) for k, v in m_plant.items()}
  # the 2 kN push fails the arm (its torques saturate), not the plant (it has no limits)
  assert arm["finite"].tolist() == [True, False] and bool(plant_m["finite"][0])
  # The stable lane's figures: the plant leaves out the arm's own dynamics, not the carry.
  for k, rel in (("human_effort", 0.25), ("tracking_error", 0.35)):
    assert plant_m[k][0] == pytest.approx(arm[k][0], rel=rel), k
  offsets = tune.plant_offsets(arm, plant_m)
  (j_corrected, _), g_plant = tuner.value_and_grad(theta, st.model, batch, None, offsets)
  assert float(j_corrected) == pytest.approx(float(tuner.score(m_arm)), rel=1e-9)
  g_arm, g_plant = np.asarray(g_arm), np.asarray(g_plant)
  cosine = g_arm @ g_plant / (np.linalg.norm(g_arm) * np.linalg.norm(g_plant))
  assert cosine > 0.99, (cosine, g_arm, g_plant)


def test_steps_on_a_plant_are_judged_on_the_arm():
  """A toy arm J = |theta - 1|^2 and a plant that is off, |theta - 0.8|^2 (both scored as the
  tracking figure): each accepted step's J is the arm's, never rising; a proposal the
  corrected plant rejects never runs the arm; at every accepted theta the corrected plant's
  J is the arm's."""
  import optax

  from experiments import tune

  opt = optax.sgd(1.2)  # overshoots: the plant rejects the full step
  ones = jnp.ones(2, bool)

  def figures(track):
    zero = jnp.zeros(2)
    return {"tracking_error": jnp.full(2, track), "release_tracking": zero,
            "human_effort": zero, "robot_effort": zero, "finite": ones, "ik_ok": ones}

  def score(m):
    return jnp.mean(jnp.where(m["finite"], m["tracking_error"], 100.0))

  def plant_loss(theta, offsets):
    m = figures(jnp.sum((theta - 0.8) ** 2))
    if offsets is not None:
      m = {**m, **{k: m[k] + offsets[k] for k in tune.CORRECTED},
           "finite": m["finite"] & offsets["arm_counts"]}
    return score(m), figures(jnp.sum((theta - 0.8) ** 2))

  grad_fn = jax.jit(jax.value_and_grad(plant_loss, has_aux=True))
  arm_calls = []

  def evaluate(cost, model, batch):
    arm_calls.append(np.asarray(cost))
    return figures(jnp.sum((cost - 1.0) ** 2))

  @jax.jit
  def propose(theta, state, grad, value, scale, model, batch):
    updates, state = opt.update(grad, state, theta)
    return optax.apply_updates(theta, jax.tree.map(lambda u: scale * u, updates)), state

  tuner = tune.Tuner(
      value_and_grad=lambda theta, model, batch, weights=None, offsets=None: grad_fn(
          theta, offsets),
      propose=propose, evaluate=evaluate, cost=lambda theta: theta, optimizer=opt,
      plant_value=lambda theta, model, batch, offsets: plant_loss(theta, offsets),
      score=score)
  theta0 = jnp.array([3.0, -1.0])
  first = tune.evaluate_at(tuner, theta0, opt.init(theta0), None, None)
  assert first.value == pytest.approx(8.0) and first.plant_value == pytest.approx(8.0)
  arm_calls.clear()
  rec = tune.optimize(tuner, first, None, None, 12, guard=_NoGuard())
  history = np.asarray(rec["history"])
  assert np.all(np.diff(history) <= 0) and history[-1] < 0.2
  by_plant = sum(r["reason"] == "plant" for r in rec["rejected"])
  assert by_plant >= 1 and rec["arm_runs"] == len(arm_calls) == 12 - by_plant
  last = rec["last"]
  assert last.value == pytest.approx(float(np.sum((np.asarray(last.theta) - 1.0) ** 2)))
  assert last.plant_value == pytest.approx(last.value, rel=1e-6)


class _NoGuard:
  def kick(self):
    pass
