"""Kinesthetic demonstrations (arm3): shapes, frames, and the paper's pattern of variability --
consistent in frame S while approaching, in frame T after the release, varying height in the
carry; no partner force before the grasp."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sims
from tpgmm_jax.frames import task_frames as make_frames

N, T, DURATION = 3, 40, 2.0


@pytest.fixture(scope="module")
def demos():
  env = sims.make_env("arm3", dtype=jnp.float64)
  return sims.generate_demos(env, jax.random.PRNGKey(0), N, n_samples=T, duration=DURATION,
                             compiler_options=sims.FAST_COMPILE)


def _in_frame(x, pos, rot):
  return np.einsum("nji,ntj->nti", np.asarray(rot), x - np.asarray(pos)[:, None])


def test_shapes_frames_and_time(demos):
  assert demos.data.shape == (N, T, 10)
  assert demos.A.shape == (N, 2, 10, 10) and demos.b.shape == (N, 2, 10)
  assert demos.plan.shape == (N, T, 3) and demos.height.shape == (N,)
  assert bool(np.all(demos.finite))
  np.testing.assert_allclose(demos.data[0, :, 0], np.arange(T) * DURATION / T, atol=1e-12)
  a, b = make_frames(
      jnp.stack([demos.tasks.start_pos[1], demos.tasks.target_pos[1]]),
      jnp.stack([demos.tasks.start_rot[1], demos.tasks.target_rot[1]]))
  np.testing.assert_allclose(demos.A[1], a)
  np.testing.assert_allclose(demos.b[1], b)


def test_planned_demos_are_the_plan_with_the_demos_shapes(demos):
  """`planned_demos` (what `experiments.ahead` compiles on): the same frames, partners,
  times, shapes and dtypes as the simulated demonstrations; the path and velocity are the
  teacher's plan (the simulated run's `plan` at the samples), the force 0."""
  env = sims.make_env("arm3", dtype=jnp.float64)
  planned = sims.demos.planned_demos(env, jax.random.PRNGKey(0), N, n_samples=T,
                                     duration=DURATION)
  for name in ("data", "A", "b", "plan", "height", "finite"):
    got, want = getattr(planned, name), getattr(demos, name)
    assert got.shape == want.shape and got.dtype == want.dtype, name
  for name in ("A", "b", "height"):
    np.testing.assert_array_equal(getattr(planned, name), getattr(demos, name))
  jax.tree.map(np.testing.assert_array_equal, planned.humans, demos.humans)
  np.testing.assert_allclose(planned.data[..., 0], demos.data[..., 0], atol=1e-12)
  np.testing.assert_allclose(planned.data[..., 1:4], demos.plan, atol=1e-12)
  np.testing.assert_array_equal(planned.data[..., 7:], 0.0)
  # the velocity is the plan's own: its finite difference agrees inside each phase
  dt = DURATION / T
  fd = np.gradient(np.asarray(planned.data[..., 1:4]), dt, axis=1)
  assert np.median(np.abs(fd - planned.data[..., 4:7])) < 0.05 * np.abs(fd).max()


def test_variability_pattern(demos):
  x = np.asarray(demos.data[..., 1:4])
  t = np.asarray(demos.data[0, :, 0])
  tasks = demos.tasks
  in_s = _in_frame(x, tasks.start_pos, tasks.start_rot)
  in_t = _in_frame(x, tasks.target_pos, tasks.target_rot)
  spread = lambda a: float(np.max(np.ptp(a, axis=0)))
  first, last = 0, T - 1
  # the approach starts at the same pre-grasp point of frame S; the end is the same retreat
  # point of frame T; in the world frame these points differ by centimetres
  assert spread(in_s[:, first]) < 2e-3
  assert spread(x[:, first]) > 5 * spread(in_s[:, first])
  assert spread(in_t[:, last]) < 0.25 * spread(x[:, last])
  # the carry's height varies: peak height above the start-target line
  carry = (t > 0.3 * DURATION) & (t < 0.7 * DURATION)
  line_z = np.maximum(np.asarray(tasks.start_pos)[:, 2], np.asarray(tasks.target_pos)[:, 2])
  peak = np.max(x[:, carry, 2], axis=1) - line_z
  assert np.ptp(peak) > 0.01
  assert np.all(peak > 0.02)


def test_force_only_from_the_partner_while_grasped(demos):
  f = np.linalg.norm(np.asarray(demos.data[..., 7:10]), axis=-1)
  t = np.asarray(demos.data[0, :, 0])
  grasp = np.asarray(demos.humans.grasp_time)[:, None]
  before = t[None] < grasp
  # before the grasp only the object's (tared) inertia (0.5 kg accelerated at a few m/s^2)
  f_before = np.max(np.where(before, f, 0.0), axis=1)
  f_held = np.max(np.where(before, 0.0, f), axis=1)
  assert np.all(f_before < 3.0)
  assert np.all(f_held > 3.0 * f_before)


def test_bad_arguments():
  env = sims.make_env("arm3", dtype=jnp.float64)
  with pytest.raises(ValueError, match="physics_dt"):
    sims.generate_demos(env, jax.random.PRNGKey(0), 2, n_samples=7, duration=1.0)
  far = sims.sample_tasks(jax.random.PRNGKey(0), 2, env.sm, distance=2.0, dtype=jnp.float64)
  with pytest.raises(ValueError, match="out of reach"):
    sims.generate_demos(env, jax.random.PRNGKey(0), 2, tasks=far)
