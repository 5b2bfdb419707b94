"""The arm's task-space plant (`sims.robots.shaped`): its constants against MuJoCo C and its
closed loop against the closed form of a held push."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sims
from sims import human as human_lib, model as model_lib
from sims.robots import loop, shaped
from tpgmm_jax import ImpedanceGains


def test_handle_offset_is_mujocos_at_the_home_pose():
  sm = model_lib.build_model("wam", jnp.float64)
  m = model_lib.load_mj_model("wam")
  d = mujoco.MjData(m)
  d.qpos[:] = np.asarray(sm.home_qpos)
  mujoco.mj_forward(m, d)
  want = d.site_xpos[sm.handle_site] - d.site_xpos[sm.ee_site]
  np.testing.assert_allclose(shaped.handle_offset(sm), want, rtol=0, atol=1e-12)


def _env(offset=(0.95, 0.0, -0.01)):
  return shaped.ShapedEnv(physics_dt=0.002, n_sub=5, control_dt=0.01, noise_std=0.0,
                          vel_limit=10.0, checkpoint=False, offset=offset,
                          keep_orientation=True, reach=1.4, dtype_name="float64")


def _constant_gains(n_steps, xbar, fbar, k, dmp, kf):
  f64 = lambda a: jnp.asarray(a, jnp.float64)  # noqa: E731
  tile = lambda a: jnp.broadcast_to(f64(a), (n_steps,) + np.shape(a))  # noqa: E731
  ref = np.concatenate([xbar, np.zeros(3), fbar])
  return ImpedanceGains(tile(ref), tile(k), tile(dmp), tile(kf), tile(np.zeros(3)),
                        tile(np.zeros((3, 9))), tile(np.zeros(3)), None, None)


@pytest.mark.parametrize("push, fbar", [((6.0, -4.0, 10.0), (0.0, 0.0, 0.0)),
                                        ((0.0, 0.0, 0.0), (3.0, 4.0, -2.0))])
def test_a_held_force_displaces_the_plant_by_the_closed_form(push, fbar):
  """With the partner's impedance off, the force at the end-effector is the push at the grip
  plus the partner's reference force along the plank, f = p + n n^T fbar (n = o / |o|). At
  rest under it, xdd = u + f = 0 with u = -K e - K^F (f - fbar): e = K^-1 (f - K^F (f - fbar))
  (the robot's yield to a push; felt mass 1 / (1 - K^F))."""
  env = _env()
  rng = np.random.default_rng(0)
  a = rng.normal(size=(3, 3))
  k = 400.0 * np.eye(3) + 20.0 * (a + a.T)
  kf = np.diag([0.6, 0.3, 0.2]) + 0.05 * (a - np.diag(np.diag(a)))
  dmp = 2.0 * np.sqrt(400.0) * np.eye(3)
  xbar = np.array([0.5, 0.1, 0.3])
  n_steps = 1000
  gains = _constant_gains(n_steps, xbar, np.asarray(fbar), k, dmp, kf)
  human = human_lib.make_human(10.0, stiffness=0.0, damping=0.0, follow=1.0,
                               pulses=[(2.0, 10.0, push)], dtype=jnp.float64)
  task = sims.Task(jnp.asarray(xbar), jnp.eye(3), jnp.asarray(xbar), jnp.eye(3))
  res = loop.rollout(shaped, env, gains, task, human, jax.random.PRNGKey(0))
  assert bool(res.metrics.finite)
  t = np.asarray(res.traj.time)
  i = int(np.argmin(np.abs(t - 7.0)))  # engaged since 3.1 s, settled (time constant 0.05 s)
  n = np.asarray(env.offset) / np.linalg.norm(env.offset)
  f = np.asarray(push) + n * (n @ np.asarray(fbar))
  e = np.linalg.solve(k, f - kf @ (f - np.asarray(fbar)))
  np.testing.assert_allclose(np.asarray(res.traj.x[i]) - xbar, e, rtol=1e-6, atol=1e-12)
  np.testing.assert_allclose(np.asarray(res.traj.f[i]), f, rtol=1e-9, atol=1e-12)
  np.testing.assert_allclose(np.asarray(res.traj.f_human[i]), f, rtol=1e-9, atol=1e-12)
  assert float(res.metrics.saturation) == 0.0
