"""Operational-space control (Eq. (2)): the commanded acceleration, inertia shaping, gravity
compensation holding a pose, and tracking a reference in free space (arm3, float64)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sims
from sims import control, model, physics

import test_sims_fixtures as fx

T, CONTROL_DT = fx.T, fx.CONTROL_DT


def _accel_fn(sm):
  """jit: (q, u, load at ee (3,), sensed f (3,)) -> ee accelerations (3,) at qvel = 0 under
  Eq. (2) alone and with inertia shaping (one compiled program for both)."""
  plain = sims.OSCConfig(singular_damping=0.0, shape_inertia=False)
  shaped = sims.OSCConfig(singular_damping=0.0, shape_inertia=True)

  def accel(q, u, load, f):
    d = physics.sense_state(sm, model.make_data(sm, q))
    ee = control.ee_state(sm, d)
    xfrc = jnp.zeros((sm.mx.nbody, 6), q.dtype).at[sm.object_body].set(
        physics.point_wrench(d, sm.object_body, ee.x, load))
    out = []
    for osc in (plain, shaped):
      trq = control.osc_torque(sm, osc, d, ee, u, f, jnp.eye(3, dtype=q.dtype))
      d_next, _ = physics.advance(sm, d, trq.tau, xfrc)
      out.append(ee.jacp @ d_next.qacc)
    return out

  return jax.jit(accel, compiler_options=fx.FAST)


@pytest.fixture(scope="module")
def env():
  return fx.arm3_env()


def _task(x0, x1):
  b = x0.shape[0]
  eye = jnp.broadcast_to(jnp.eye(3), (b, 3, 3))
  return sims.Task(jnp.asarray(x0), eye, jnp.asarray(x1), eye)


def test_commanded_acceleration_and_inertia_shaping(env):
  """xdd = u in free space; under a load f, xdd = u + Lambda^{-1} f, or u + f when shaped."""
  sm = env.sm
  q = np.array([0.3, -0.7, 1.2])
  accel = _accel_fn(sm)
  u = np.array([0.5, -1.0, 2.0])
  load = np.array([4.0, 1.0, -3.0])
  acc, acc_s = accel(q, u, np.zeros(3), np.zeros(3))
  np.testing.assert_allclose(acc, u, atol=1e-9)
  np.testing.assert_allclose(acc_s, u, atol=1e-9)
  # reference: the operational-space inverse inertia from MuJoCo C
  m = model.load_mj_model("arm3")
  d = mujoco.MjData(m)
  d.qpos[:] = q
  mujoco.mj_forward(m, d)
  jac = np.zeros((3, 3))
  mujoco.mj_jacSite(m, d, jac, None, m.site("ee").id)
  h = np.zeros((3, 3))
  mujoco.mj_fullM(m, d, h)  # mujoco 3.17: (m, d, dst)
  a_inv_mass = jac @ np.linalg.solve(h, jac.T)
  acc_plain, acc_shaped = accel(q, u, load, load)
  np.testing.assert_allclose(acc_plain, u + a_inv_mass @ load, atol=1e-9)
  np.testing.assert_allclose(acc_shaped, u + load, atol=1e-9)
  assert np.linalg.norm(acc_plain - acc_shaped) > 0.5  # the choice matters on this arm


@pytest.fixture(scope="module")
def lanes(env):
  """Lane 0: zero gains (gravity compensation only); 1: a 10 cm minimum-jerk move with PD +
  feedforward; 2: the same without feedforward; 3: the move with the partner engaged. The
  partners of lanes 0-2 grasp long after the horizon."""
  q_start = np.array([0.0, -0.6, 1.2])
  x0 = fx.ee_position(q_start)
  x1 = x0 + np.array([0.06, 0.05, 0.06])
  t = np.arange(T) * CONTROL_DT
  s = np.clip(t / t[-1], 0, 1)
  dur = t[-1]
  pos = x0 + np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, x1 - x0)
  vel = np.outer((30 * s**2 - 60 * s**3 + 30 * s**4) / dur, x1 - x0)
  acc = np.outer((60 * s - 180 * s**2 + 120 * s**3) / dur**2, x1 - x0)
  move = np.concatenate([pos, vel, np.zeros((T, 3))], axis=1)
  hold = np.zeros((T, 9))
  hold[:, :3] = x0
  ref = np.stack([hold, move, move, move])
  ff = np.stack([0 * acc, acc, 0 * acc, acc])
  gains = fx.pd_gains(ref, [0.0, 400.0, 400.0, 400.0], [0.0, 40.0, 40.0, 40.0], ff)
  humans = fx.humans(T * CONTROL_DT)
  late = jnp.array([100.0, 100.0, 100.0, 0.05])
  humans = humans._replace(grasp_time=late, release_time=late + 0.2)
  tasks = _task(np.stack([x0] * 4), np.stack([x0, x1, x1, x1]))
  res = fx.rollout_batch(env, gains, tasks, humans, jax.random.split(jax.random.PRNGKey(0), 4))
  return res, pos


def test_gravity_compensation_holds_pose(lanes):
  res, _ = lanes
  q = np.asarray(res.traj.q[0])
  np.testing.assert_allclose(q, np.broadcast_to(q[0], q.shape), atol=1e-9)
  np.testing.assert_allclose(res.traj.xd[0], 0.0, atol=1e-9)
  assert bool(res.metrics.finite[0])
  np.testing.assert_allclose(res.traj.f_human[0], 0.0, atol=0.0)
  assert float(res.metrics.ik_error[0]) < 1e-8


def test_osc_tracks_reference_in_free_space(lanes):
  """A 10 cm minimum-jerk move in 0.29 s with PD + feedforward: the error stays within the
  zero-order hold's lag (peak speed 0.64 m/s x half a control step ~ 3 mm); without the
  feedforward it is several times larger; the partner's pull (lane 3) deflects it."""
  res, pos = lanes
  err = np.linalg.norm(np.asarray(res.traj.x[1]) - pos, axis=1)
  assert bool(np.all(res.metrics.finite))
  assert np.max(err) < 4e-3, np.max(err)
  tracking = np.asarray(res.metrics.tracking_error)
  assert tracking[2] > 2.5 * tracking[1]  # 2.8x on the empty-handed arm (no object before the grasp)
  np.testing.assert_allclose(tracking[1], np.sqrt(np.mean(err**2)), rtol=1e-9)
  assert tracking[3] > 2 * tracking[1]
  assert float(res.metrics.human_effort[3]) > 0.0 == float(res.metrics.human_effort[1])
