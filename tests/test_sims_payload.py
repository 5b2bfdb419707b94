"""The shared load and the wrist sensor's payload compensation, against MuJoCo C (float64).

- the raw reading equals MuJoCo C's force sensor (untared), loaded or not;
- the compensated reading equals the partner's force, recovered independently from MuJoCo
  C's own body acceleration (`mj_rnePostConstraint` + `mj_objectAcceleration`), in motion;
- the partner's share puts no moment on the grip; the shared gravity compensation holds a
  pose still; the inertia-shaped WAM accelerates by u + f under a force step (Eq. (16)).
"""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sims
from sims import control, model, payload, physics, sensing

import test_sims_fixtures as fx

N_STEPS = 25


def _runner(sm):
  """jit: (q0, qd0, taus (N, nv), handle force (3,), lift ()) -> qpos, qvel, readings."""

  def run(q0, qd0, taus, force, lift):
    smt = payload.loaded(sm, lift)
    support = payload.support_force(sm, lift)

    def body(d, tau):
      d = physics.sense_state(smt, d)
      p = d.site_xpos[sm.handle_site]
      xfrc = jnp.zeros((sm.mx.nbody, 6), q0.dtype).at[sm.object_body].set(
          physics.point_wrench(d, sm.object_body, p, force + support))
      d, reading = physics.advance(smt, d, tau, xfrc, support)
      return d, (d.qpos, d.qvel, reading)

    _, out = jax.lax.scan(body, model.make_data(sm, q0, qd0), taus)
    return out

  return jax.jit(run, compiler_options=fx.FAST)


@pytest.fixture(scope="module")
def wam():
  sm = model.build_model("wam", jnp.float64)
  return sm, _runner(sm)


def _c_model(lift):
  m = model.load_mj_model("wam")
  obj = m.body("object").id
  m.body_mass[obj] *= lift
  m.body_inertia[obj] *= lift
  return m, obj


@pytest.mark.parametrize("lift", [1.0, 0.4])
def test_reading_matches_mujoco_c_in_motion(wam, lift):
  """Raw = C's `ft_force` (world, untared); compensated = the partner's force, which C's
  own object acceleration gives back: f_h = f_raw + m (a_c - g) - support."""
  sm, run = wam
  rng = np.random.default_rng(0)
  home = np.asarray(sm.home_qpos)
  q0, qd0 = home + rng.uniform(-0.2, 0.2, 7), rng.uniform(-0.4, 0.4, 7)
  taus = rng.uniform(-1, 1, (N_STEPS, 7)) * np.asarray(sm.torque_limits) * 0.3
  force = np.array([4.0, 2.0, -3.0])
  qpos, qvel, rd = run(q0, qd0, taus, force, lift)
  m, obj = _c_model(lift)
  d = mujoco.MjData(m)
  d.qpos[:], d.qvel[:] = q0, qd0
  support = -lift * sm.partner_share * sm.object_mass * m.opt.gravity
  adr = m.sensor("ft_force").adr[0]
  acc = np.zeros(6)
  inertia = 0.0
  for k in range(N_STEPS):
    mujoco.mj_forward(m, d)
    p = d.site_xpos[m.site("handle").id]
    d.xfrc_applied[:] = 0
    d.xfrc_applied[obj, :3] = force + support
    d.xfrc_applied[obj, 3:] = np.cross(p - d.xipos[obj], force + support)
    d.ctrl[:] = taus[k]
    mujoco.mj_forward(m, d)
    raw = -d.site_xmat[m.site("wrist_ft").id].reshape(3, 3) @ d.sensordata[adr:adr + 3]
    np.testing.assert_allclose(rd.raw_force[k], raw, atol=1e-8)
    mujoco.mj_rnePostConstraint(m, d)
    mujoco.mj_objectAcceleration(m, d, mujoco.mjtObj.mjOBJ_BODY, obj, acc, 0)  # a_c - g
    f_h = raw + m.body_mass[obj] * acc[3:] - support
    np.testing.assert_allclose(rd.force[k], f_h, atol=1e-8)
    np.testing.assert_allclose(rd.force[k], force, atol=1e-8)
    # tared: zeroed at the lift (the lifted weight and the support), the inertia still in it
    np.testing.assert_allclose(
        rd.tared_force[k], raw - (m.body_mass[obj] * m.opt.gravity + support), atol=1e-8)
    inertia = max(inertia, float(np.linalg.norm(rd.tared_force[k] - force)))
    # the compensated moment about the grip is the partner's force at the handle
    lever = p - d.site_xpos[m.site("ee").id]
    np.testing.assert_allclose(rd.torque[k], np.cross(lever, force), atol=1e-8)
    mujoco.mj_step(m, d)
    np.testing.assert_allclose(qpos[k], d.qpos, atol=1e-9)
  assert inertia > 0.1 * lift  # the motion's inertia is in the tared reading


def test_empty_handed_reading_is_zero(wam):
  """lift = 0 (before the grasp, after the release): no load at all, in motion."""
  sm, run = wam
  rng = np.random.default_rng(1)
  q0 = np.asarray(sm.home_qpos) + rng.uniform(-0.2, 0.2, 7)
  taus = rng.uniform(-1, 1, (N_STEPS, 7)) * np.asarray(sm.torque_limits) * 0.3
  _, qvel, rd = run(q0, rng.uniform(-0.5, 0.5, 7), taus, np.zeros(3), 0.0)
  assert np.max(np.abs(qvel)) > 0.1
  for field in rd:
    np.testing.assert_allclose(field, 0.0, atol=1e-10)


def test_partner_share_balances_the_moment_and_gravity_holds(wam):
  """With the partner's share at the handle the object puts a pure force of (1 - share) m g
  on the grip (no moment), and the shared gravity compensation holds the pose."""
  sm, _ = wam
  assert 0.4 < sm.partner_share < 0.5  # 0.45 / 0.95 for the plank
  smt = payload.loaded(sm, 1.0)
  support = payload.support_force(sm, 1.0)

  @jax.jit
  def hold(q):
    d = physics.sense_state(smt, model.make_data(sm, q))
    tau = payload.shared_gravity_torque(smt, d, support)
    p = d.site_xpos[sm.handle_site]
    xfrc = jnp.zeros((sm.mx.nbody, 6), q.dtype).at[sm.object_body].set(
        physics.point_wrench(d, sm.object_body, p, support))
    d2, reading = physics.advance(smt, d, tau, xfrc, support)
    return d2.qacc, reading

  qacc, rd = hold(jnp.asarray(sm.home_qpos))
  np.testing.assert_allclose(qacc, 0.0, atol=1e-9)
  g = np.asarray(sm.mx.opt.gravity)
  np.testing.assert_allclose(rd.raw_force, (1 - sm.partner_share) * sm.object_mass * g,
                             atol=1e-9)
  np.testing.assert_allclose(rd.raw_torque[:2], 0.0, atol=2e-3)  # about the horizontal axes
  np.testing.assert_allclose(rd.force, 0.0, atol=1e-9)


def _step_response(sm, shape: bool):
  """jit: a force step at the grip of the lifted WAM, u = 0: mean ee acceleration (3,) over
  20 physics steps, fed back with the previous step's compensated reading, and whether a
  joint saturated."""
  osc = sims.OSCConfig(shape_inertia=shape)
  smt = payload.loaded(sm, 1.0)
  support = payload.support_force(sm, 1.0)
  rot = jnp.eye(3)

  def run(q0, f):
    def body(carry, _):
      d, reading = carry
      d = physics.sense_state(smt, d)
      ee = control.ee_state(smt, d)
      tau = control.osc_torque(smt, osc, d, ee, jnp.zeros(3), reading.force, rot,
                               torque=reading.torque, hold=0.0,
                               gravity=payload.shared_gravity_torque(smt, d, support))
      p = d.site_xpos[sm.handle_site]
      xfrc = jnp.zeros((sm.mx.nbody, 6), q0.dtype).at[sm.object_body].set(
          physics.point_wrench(d, sm.object_body, p, support))
      xfrc = xfrc.at[sm.object_body].add(physics.point_wrench(d, sm.object_body, ee.x, f))
      d, reading = physics.advance(smt, d, tau.tau, xfrc, support)
      return (d, reading), (ee.xd, tau.saturated)

    zero = jnp.zeros(3, q0.dtype)
    init = (model.make_data(sm, q0), sensing.WristReading(zero, zero, zero, zero, zero))
    _, (xd, sat) = jax.lax.scan(body, init, None, length=21)
    return (xd[-1] - xd[0]) / (20 * sm.physics_dt), jnp.any(sat)

  return jax.jit(run, compiler_options=fx.FAST)


def test_force_step_on_the_shaped_arm_follows_eq16(wam):
  """xdd = u + f (Eq. (16)) within 3 % when shaped: a partner's 2 N push at the grip of the
  lifted WAM (the reading lags one physics step, 1 of the 20 steps averaged); without shaping
  the arm's own inertia answers, xdd = Lambda^{-1} f, far from it. (A larger lateral push
  asks J7 for more than its 1.36 N m to keep the plank from turning.)"""
  sm, _ = wam
  f = jnp.array([1.5, -1.0, 0.8])
  q0 = jnp.asarray(sm.home_qpos)
  shaped, sat = _step_response(sm, True)(q0, f)
  assert not bool(sat)
  np.testing.assert_allclose(np.asarray(shaped), np.asarray(f), rtol=0.03,
                             atol=0.03 * float(jnp.linalg.norm(f)))
  plain, _ = _step_response(sm, False)(q0, f)
  assert np.linalg.norm(np.asarray(plain) - np.asarray(f)) > 0.2 * np.linalg.norm(f)
