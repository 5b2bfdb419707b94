"""sims physics against MuJoCo C: the split step (sense_state + advance) and the wrist sensor."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

import sims
from sims import chain, model, physics

N_STEPS = 40


def _make_runner(sm):
  """jit: (q0, qd0, taus (N, nv), handle force (3,)) -> qpos (N, nv), qvel, the tared wrist
  force (N, 3) (`sims.sensing`; its payload compensation is tested in test_sims_payload)."""

  def run(q0, qd0, taus, force):
    def body(d, tau):
      d = physics.sense_state(sm, d)
      p = d.site_xpos[sm.handle_site]
      xfrc = jnp.zeros((sm.mx.nbody, 6), q0.dtype).at[sm.object_body].set(
          physics.point_wrench(d, sm.object_body, p, force))
      d, reading = physics.advance(sm, d, tau, xfrc)
      # the object fully loaded, no partner share: tared = raw - m g (inertia included)
      return d, (d.qpos, d.qvel, reading.tared_force)
    _, out = jax.lax.scan(body, model.make_data(sm, q0, qd0), taus)
    return out

  return jax.jit(run, compiler_options=sims.FAST_COMPILE)


@pytest.fixture(scope="module")
def arm3():
  sm = model.build_model("arm3", jnp.float64)
  return sm, model.load_mj_model("arm3"), _make_runner(sm)


def _c_handle_xfrc(m, d, force):
  """MuJoCo C xfrc_applied for `force` at the handle site (same convention as sims)."""
  obj = m.body("object").id
  p = d.site_xpos[m.site("handle").id]
  xfrc = np.zeros((m.nbody, 6))
  xfrc[obj, :3] = force
  xfrc[obj, 3:] = np.cross(p - d.xipos[obj], force)
  return xfrc


def test_split_step_matches_mj_step(arm3):
  sm, m, run = arm3
  rng = np.random.default_rng(0)
  q0, qd0 = rng.uniform(-1, 1, 3), rng.uniform(-0.5, 0.5, 3)
  taus = rng.uniform(-5, 5, (N_STEPS, 3))
  force = np.array([2.0, -1.0, 3.0])
  qpos, qvel, _ = run(q0, qd0, taus, force)
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = q0, qd0
  ref_q, ref_qd = [], []
  for tau in taus:
    mujoco.mj_forward(m, d)
    d.ctrl[:] = tau
    d.xfrc_applied[:] = _c_handle_xfrc(m, d, force)
    mujoco.mj_step(m, d)
    ref_q.append(d.qpos.copy())
    ref_qd.append(d.qvel.copy())
  np.testing.assert_allclose(qpos, np.array(ref_q), atol=1e-10)
  np.testing.assert_allclose(qvel, np.array(ref_qd), atol=1e-9)
  assert np.max(np.abs(np.array(ref_q)[-1] - q0)) > 1e-3  # it moved


def test_wrist_force_static_load_and_c_sensor(arm3):
  """Holding a static pose against a load at the handle, the tared wrist force is the load."""
  sm, m, run = arm3
  q0 = np.array([0.4, -0.6, 1.1])
  force = np.array([3.0, -2.0, 5.0])
  d = mujoco.MjData(m)
  d.qpos[:] = q0
  mujoco.mj_forward(m, d)
  jac = np.zeros((3, m.nv))
  mujoco.mj_jacSite(m, d, jac, None, m.site("handle").id)
  tau = d.qfrc_bias - jac.T @ force  # gravity (qvel = 0) and the load's torques cancelled
  qpos, _, f = run(q0, np.zeros(3), np.tile(tau, (N_STEPS, 1)), force)
  np.testing.assert_allclose(qpos[-1], q0, atol=1e-10)  # static indeed
  np.testing.assert_allclose(f[0], force, atol=1e-9)
  np.testing.assert_allclose(f[-1], force, atol=1e-9)
  # MuJoCo C's force sensor on a site of the object (site frame -> world, untared)
  d.ctrl[:] = tau
  d.xfrc_applied[:] = _c_handle_xfrc(m, d, force)
  mujoco.mj_forward(m, d)
  rot = d.site_xmat[m.site("ft_ref").id].reshape(3, 3)
  parent_on_object = rot @ d.sensordata[:3]
  weight = m.body_mass[m.body("object").id] * m.opt.gravity
  np.testing.assert_allclose(-parent_on_object - weight, force, atol=1e-9)


def test_wrist_force_in_motion_matches_c_sensor(arm3):
  """Not static: the sensed force includes the object's inertia, as MuJoCo C's sensor does."""
  sm, m, run = arm3
  rng = np.random.default_rng(1)
  q0, qd0 = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
  taus = rng.uniform(-5, 5, (N_STEPS, 3))
  force = np.array([-1.0, 4.0, 2.0])
  _, _, f = run(q0, qd0, taus, force)
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = q0, qd0
  weight = m.body_mass[m.body("object").id] * m.opt.gravity
  for k in (0, N_STEPS // 2):
    d.qpos[:], d.qvel[:] = q0, qd0
    for j in range(k + 1):
      mujoco.mj_forward(m, d)
      d.ctrl[:] = taus[j]
      d.xfrc_applied[:] = _c_handle_xfrc(m, d, force)
      mujoco.mj_forward(m, d)
      ref = -d.site_xmat[m.site("ft_ref").id].reshape(3, 3) @ d.sensordata[:3] - weight
      if j < k:
        mujoco.mj_step(m, d)
    np.testing.assert_allclose(f[k], ref, atol=1e-8)
    assert np.linalg.norm(ref - force) > 0.1  # inertia matters here


def test_build_model_rejects_contacts_and_unknown():
  with pytest.raises(ValueError, match="model_name"):
    model.build_model("ur5")
  m = model.load_mj_model("arm3")
  m.geom_contype[:] = 1
  m.geom_conaffinity[:] = 1
  with pytest.raises(ValueError, match="colliding"):
    model.validate_mj_model(m)
  m = model.load_mj_model("arm3")
  m.jnt_limited[0] = 1
  with pytest.raises(ValueError, match="joint-limit"):
    model.validate_mj_model(m)


def test_reach_bounds_every_pose():
  sm = model.build_model("arm3", jnp.float64)
  m = model.load_mj_model("arm3")
  d = mujoco.MjData(m)
  rng = np.random.default_rng(2)
  dist = []
  for _ in range(200):
    d.qpos[:] = rng.uniform(-3, 3, 3)
    mujoco.mj_kinematics(m, d)
    dist.append(np.linalg.norm(d.site_xpos[m.site("ee").id] - np.asarray(sm.shoulder)))
  assert max(dist) <= sm.reach + 1e-12
  assert max(dist) > 0.9 * sm.reach


def test_wam_split_step_and_sensor_match_mujoco_c():
  """The WAM (the benchmark's model): 20 steps against mj_step; the tared wrist force
  against the MJCF's own `ft_force` sensor at `wrist_ft` (on the object, frame 7 axes)."""
  sm = model.build_model("wam", jnp.float64)
  m = model.load_mj_model("wam")
  run = _make_runner(sm)
  rng = np.random.default_rng(3)
  home = np.asarray(sm.home_qpos)
  q0, qd0 = home + rng.uniform(-0.2, 0.2, 7), rng.uniform(-0.3, 0.3, 7)
  n = 20
  taus = rng.uniform(-1, 1, (N_STEPS, 7)) * np.asarray(sm.torque_limits) * 0.3
  force = np.array([4.0, 2.0, -3.0])
  qpos, qvel, f = run(q0, qd0, taus, force)
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = q0, qd0
  weight = m.body_mass[m.body("object").id] * m.opt.gravity
  sensor = m.sensor("ft_force")
  adr = sensor.adr[0]
  for k in range(n):
    mujoco.mj_forward(m, d)
    d.ctrl[:] = taus[k]
    d.xfrc_applied[:] = _c_handle_xfrc(m, d, force)
    mujoco.mj_forward(m, d)
    rot = d.site_xmat[m.site("wrist_ft").id].reshape(3, 3)
    np.testing.assert_allclose(f[k], -rot @ d.sensordata[adr:adr + 3] - weight, atol=1e-8)
    mujoco.mj_step(m, d)
    np.testing.assert_allclose(qpos[k], d.qpos, atol=1e-9)
    np.testing.assert_allclose(qvel[k], d.qvel, atol=1e-8)


@pytest.mark.parametrize("name", ["arm3", "wam"])
def test_chain_site_pose_matches_mujoco_c(name):
  """`sims.chain.site_pose` (the IK's and the rollout start's kinematics) against MuJoCo C's
  mj_kinematics + mj_jacSite, float64, random joint angles, every site of the model."""
  sm = model.build_model(name, jnp.float64)
  m = model.load_mj_model(name)
  d = mujoco.MjData(m)
  pose = jax.jit(chain.site_pose, static_argnums=2)
  rng = np.random.default_rng(3)
  for _ in range(4):
    q = rng.uniform(-2.0, 2.0, m.nv)
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    for site in range(m.nsite):
      jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
      mujoco.mj_jacSite(m, d, jacp, jacr, site)
      p = pose(sm, jnp.asarray(q), site)
      np.testing.assert_allclose(p.x, d.site_xpos[site], atol=1e-12)
      np.testing.assert_allclose(p.rot, d.site_xmat[site].reshape(3, 3), atol=1e-12)
      np.testing.assert_allclose(p.jacp, jacp, atol=1e-12)
      np.testing.assert_allclose(p.jacr, jacr, atol=1e-12)
  # the home orientation (a MuJoCo C constant of the model) against MJX's kinematics
  d_home = mjx.kinematics(sm.mx, model.make_data(sm, jnp.asarray(sm.home_qpos)))
  np.testing.assert_allclose(np.asarray(sims.ik.home_orientation(sm)),
                             np.asarray(d_home.site_xmat[sm.ee_site]), atol=1e-12)
