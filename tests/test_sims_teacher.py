"""The simulated teacher's sources of variability (`sims.demos.Variability`, arm3): each source,
switched on alone, moves the demonstrations where its definition says, and nothing else."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sims
from sims import demos as demos_lib

N, T, DURATION = 4, 40, 2.0


def _demos(**variability):
  env = sims.make_env("arm3", dtype=jnp.float64)
  return sims.generate_demos(env, jax.random.PRNGKey(3), N, n_samples=T, duration=DURATION,
                             variability=demos_lib.Variability(**variability),
                             compiler_options=sims.FAST_COMPILE)


@pytest.fixture(scope="module")
def base():
  return _demos()


def _in_start(demos, x):
  t = demos.tasks
  return np.einsum("nji,ntj->nti", np.asarray(t.start_rot), x - np.asarray(t.start_pos)[:, None])


def test_defaults_resolve_to_the_relative_rules(base):
  env = sims.make_env("arm3", dtype=jnp.float64)
  v = base.variability
  assert v.approach_timing == pytest.approx(0.02 * DURATION)
  assert v.height == pytest.approx((0.08 * env.sm.reach, 0.17 * env.sm.reach))
  assert v.partner_lag == pytest.approx((-0.01 * DURATION, 0.04 * DURATION))
  assert v.approach_elevation == pytest.approx(np.pi / 4)
  assert v.lateral == 0.0 and v.grasp_offset == 0.0 and v.approach_distance == 0.0
  # today's pre-grasp offset (-0.1, 0, 0.1) reach, the same point for every demonstration
  np.testing.assert_allclose(base.teacher.o_app,
                             np.tile([-0.1, 0.0, 0.1], (N, 1)) * env.sm.reach, atol=1e-12)


def test_approach_distance_spreads_the_first_sample_along_the_approach(base):
  far = _demos(approach_distance=0.03)
  x0 = lambda d: _in_start(d, np.asarray(d.data[..., 1:4]))[:, 0]  # noqa: E731
  spread_base, spread = np.ptp(x0(base), axis=0), np.ptp(x0(far), axis=0)
  assert np.max(spread_base) < 2e-3
  assert spread[0] > 0.01 and spread[2] > 0.01 and spread[1] < 2e-3  # along (-1, 0, 1)
  delta = (np.linalg.norm(np.asarray(far.teacher.o_app), axis=1)
           - np.linalg.norm(np.asarray(base.teacher.o_app), axis=1))
  assert np.all(np.abs(delta) <= 0.03) and np.ptp(delta) > 0.01


def test_horizontal_approach_starts_level_with_the_grasp():
  flat = _demos(approach_elevation=0.0)
  x0 = _in_start(flat, np.asarray(flat.data[..., 1:4]))[:, 0]
  assert np.all(np.abs(x0[:, 2]) < 3e-3) and np.all(x0[:, 0] < -0.05)


def test_lateral_preference_moves_the_carry_sideways(base):
  side = _demos(lateral=0.03)
  t = np.asarray(base.data[0, :, 0])
  mid = np.argmin(np.abs(t - 0.5 * DURATION))
  y = lambda d: np.asarray(d.plan[:, mid, 1] - 0.5 * (d.tasks.start_pos[:, 1]  # noqa: E731
                                                       + d.tasks.target_pos[:, 1]))
  np.testing.assert_allclose(y(side) - y(base), np.asarray(side.teacher.lateral), atol=2e-3)
  assert np.std(np.asarray(side.teacher.lateral)) > 0.005
  # the ends are untouched
  np.testing.assert_allclose(side.plan[:, 0], base.plan[:, 0], atol=1e-9)
  np.testing.assert_allclose(side.plan[:, -1], base.plan[:, -1], atol=1e-9)


def test_grasp_offset_shifts_the_grasp_and_the_placement_alike(base):
  off = _demos(grasp_offset=0.01)
  g = np.asarray(off.teacher.grasp)
  assert g.shape == (N, 3) and np.std(g) > 0.003
  t = np.asarray(base.data[0, :, 0])
  i = np.argmin(np.abs(t - 0.27 * DURATION))  # after the approach, before the carry
  shift = _in_start(off, np.asarray(off.plan)) - _in_start(base, np.asarray(base.plan))
  np.testing.assert_allclose(shift[:, i], g, atol=1e-9)


def test_bad_variability_is_rejected_before_tracing():
  env = sims.make_env("arm3", dtype=jnp.float64)
  with pytest.raises(ValueError, match="variability.lateral"):
    sims.generate_demos(env, jax.random.PRNGKey(0), 2, n_samples=T, duration=DURATION,
                        variability=demos_lib.Variability(lateral=-0.01))
  with pytest.raises(ValueError, match="variability.height"):
    sims.generate_demos(env, jax.random.PRNGKey(0), 2, n_samples=T, duration=DURATION,
                        variability=demos_lib.Variability(height=(0.2, 0.1)))
  with pytest.raises(ValueError, match="unknown"):
    demos_lib.Variability.from_keys({"lateral": 0.01, "heigth": (0.1, 0.2)})
  v = demos_lib.Variability.from_keys({"lateral": 0.01, "height": [], "partner_lag": [0, 0.2],
                                       "approach_timing": [0.3], "carry_timing": []})
  assert v.height is None and v.partner_lag == (0, 0.2) and v.lateral == 0.01
  assert v.approach_timing == 0.3 and v.carry_timing is None
  with pytest.raises(ValueError, match="approach_timing"):
    demos_lib.Variability.from_keys({"approach_timing": [0.1, 0.2]})


def test_reference_height_is_the_carrys_not_the_retreats():
  from sims import human as human_lib
  t = np.linspace(0.0, 1.0, 201)
  s = np.clip((t - 0.2) / 0.5, 0.0, 1.0)
  start, target = np.array([0.0, 0.0, 0.0]), np.array([0.4, 0.0, 0.05])
  path = start + np.outer(s, target - start)
  path[:, 2] += 0.08 * np.sin(np.pi * s) ** 2  # the carry's bump: 8 cm
  back = t > 0.8  # the retreat: back over the line and 12 cm up
  u = (t[back] - 0.8) / 0.2
  path[back] = target + np.outer(u, [-0.06, 0.0, 0.12])
  h = human_lib.reference_height(path[None], start[None], target[None])
  assert h == pytest.approx([0.08], abs=2e-3)
  planar = human_lib.reference_height(path[None][..., [0, 2]], start[None, [0, 2]],
                                      target[None, [0, 2]])
  assert planar == pytest.approx([0.08], abs=2e-3)
