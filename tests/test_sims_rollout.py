"""Vmapped rollouts (arm3, float64): shapes, determinism, the partner, instability flags and
bad input raised before tracing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sims
from sims import human as human_lib

import test_sims_fixtures as fx

B, T = fx.B, fx.T


@pytest.fixture(scope="module")
def env():
  return fx.arm3_env()


@pytest.fixture(scope="module")
def batch(env):
  """B random tasks; PD gains holding each start; partners with a pulse. Lane 3's partner is
  absurdly stiff (1e7 N/m): the explicit integration of that spring diverges."""
  tasks = sims.sample_tasks(jax.random.PRNGKey(3), B, env.sm, dtype=jnp.float64)
  ref = np.zeros((B, T, 9))
  ref[..., :3] = np.asarray(tasks.start_pos)[:, None]
  gains = fx.pd_gains(ref, [200.0] * B, [30.0] * B)
  humans = fx.humans(T * env.control_dt)
  humans = humans._replace(stiffness=humans.stiffness.at[3].set(1e7))
  keys = jax.random.split(jax.random.PRNGKey(5), B)
  return gains, tasks, humans, keys


@pytest.fixture(scope="module")
def result(env, batch):
  return fx.rollout_batch(env, *batch)


def test_shapes_and_dtypes(env, result):
  tr, m = result.traj, result.metrics
  for name in ("x", "xd", "f", "u", "f_human"):
    assert getattr(tr, name).shape == (B, T, 3), name
  assert tr.q.shape == tr.tau.shape == (B, T, env.sm.nv)
  assert tr.time.shape == (B, T)
  for value in m:
    assert value.shape == (B,)
  assert tr.x.dtype == jnp.float64


def test_deterministic_for_a_seed_and_noise_varies(env, batch, result):
  again = fx.rollout_batch(env, *batch)
  for a, b in zip(jax.tree.leaves(result), jax.tree.leaves(again)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  gains, tasks, humans, _ = batch
  other = fx.rollout_batch(env, gains, tasks, humans, jax.random.split(jax.random.PRNGKey(6), B))
  assert not np.allclose(np.asarray(other.traj.f[:3]), np.asarray(result.traj.f[:3]))


def test_partner_force_only_while_grasped(env, batch, result):
  _, _, humans, _ = batch
  t = np.asarray(result.traj.time[0])
  fh = np.linalg.norm(np.asarray(result.traj.f_human), axis=-1)
  outside = (t[None] < np.asarray(humans.grasp_time)[:, None]) | (
      t[None] > np.asarray(humans.release_time)[:, None])
  assert np.all(fh[outside] == 0.0)
  assert np.all(np.max(fh[:3], axis=1) > 1.0)


def test_unstable_rollout_is_flagged_not_poisoning(result):
  m = result.metrics
  assert np.asarray(m.finite).tolist() == [True, True, True, False]
  for value in jax.tree.leaves(result):
    assert np.all(np.isfinite(np.asarray(value, np.float64)))
  s = sims.summarize(m)
  assert s["n"] == B and s["n_not_finite"] == 1
  np.testing.assert_allclose(s["mean_peak_force"], np.mean(np.asarray(m.peak_force)[:3]),
                             rtol=1e-12)
  assert np.all(np.asarray(m.ik_error) < 1e-6)


def test_human_force_models():
  """(a) pulls toward the plan, (b) integrates v, (c) pulses; zero outside the grasp."""
  h = human_lib.make_human(4.0, dtype=jnp.float64, pulses=[(1.5, 1.7, (0.0, 0.0, 7.0))])
  p0, p1 = jnp.zeros(3), jnp.array([0.4, 0.0, 0.0])
  mid = 0.5 * (h.path_start + h.path_end)
  plan, vel = human_lib.bell_path(mid, h.path_start, h.path_end, p0, p1, h.peak_height)
  np.testing.assert_allclose(plan, [0.2, 0.0, float(h.peak_height)], atol=1e-12)
  # peak minimum-jerk speed 1.875 L / duration, no vertical speed at the apex
  np.testing.assert_allclose(vel, [1.875 * 0.4 / float(h.path_end - h.path_start), 0, 0],
                             atol=1e-12)
  f_a = human_lib.path_force(h, mid, p0, jnp.zeros(3), p0, p1)
  np.testing.assert_allclose(f_a, float(h.stiffness) * np.asarray(plan)
                             + float(h.damping) * np.asarray(vel), rtol=1e-12)
  np.testing.assert_allclose(human_lib.pulse_force(h, 1.6), [0, 0, 7.0])
  assert float(human_lib.engagement(h, 0.5)) == 0.0
  assert float(human_lib.engagement(h, 3.5)) == 0.0
  assert float(human_lib.engagement(h, 2.0)) == 1.0
  g = np.arange(27.0).reshape(3, 9)
  v = human_lib.optimal_rate(g, np.ones(3), np.ones(9), np.zeros(9))
  np.testing.assert_allclose(v, -g.sum(1) + 1.0)


def test_bad_inputs_raise_before_tracing(env, batch):
  gains, tasks, humans, keys = batch
  far = tasks._replace(target_pos=tasks.target_pos.at[0].set(jnp.array([5.0, 0.0, 0.0])))
  with pytest.raises(ValueError, match="out of reach"):
    fx.rollout_batch(env, gains, far, humans, keys)
  with pytest.raises(ValueError, match="gains.stiffness"):
    fx.rollout_batch(env, gains._replace(stiffness=gains.stiffness.at[0, 0, 0, 0].set(jnp.nan)),
                       tasks, humans, keys)
  with pytest.raises(ValueError, match="gains.damping"):
    fx.rollout_batch(env, gains._replace(damping=gains.damping[:, :, :2]), tasks, humans, keys)
  with pytest.raises(ValueError, match="task.start_rot"):
    fx.rollout_batch(env, gains, tasks._replace(start_rot=2.0 * tasks.start_rot), humans, keys)
  with pytest.raises(ValueError, match="humans.grasp_time"):
    fx.rollout_batch(env, gains, tasks, jax.tree.map(lambda a: a[:2], humans), keys)
  with pytest.raises(ValueError, match="control_dt"):
    sims.make_env("arm3", control_dt=0.003)
  with pytest.raises(ValueError, match="model_name"):
    sims.make_env("nao")


def test_compile_only_fills_the_cache_the_run_then_uses(env, batch):
  """`rollout_batch(compile_only=True)` (what `experiments.ahead` compiles with) returns
  None after compiling; the real call with the same shapes then compiles nothing and gives
  the rollouts of a plain call. Two lanes: a shape no other test compiles."""
  from jax import monitoring
  two = jax.tree.map(lambda a: a[:2], batch)
  compiles = []
  monitoring.register_event_duration_secs_listener(
      lambda name, secs, **kw: compiles.append(name) if name.endswith("backend_compile_duration")
      else None)
  n0 = len(compiles)
  assert sims.rollout_batch(env, *two, compiler_options=fx.FAST, compile_only=True) is None
  assert len(compiles) > n0
  n1 = len(compiles)
  res = fx.rollout_batch(env, *two)
  assert len(compiles) == n1  # neither the rollout program nor anything else compiled again
  full = fx.rollout_batch(env, *batch)
  np.testing.assert_allclose(res.traj.x, full.traj.x[:2], rtol=0, atol=1e-12)
