"""The simulated robot as a frozen pytree: the MJX model plus the static metadata control needs.

`build_model` plays the role `mjx.put_model` plays for MuJoCo: it checks, once and before any
tracing, that the MJCF fits what the rest of `sims` assumes (hinge joints only, one motor per
joint with gear 1, no contacts, no equality or joint-limit constraint rows -- so reverse-mode
gradients never enter MJX's constraint solver --, the named sites and bodies present), and
raises `ValueError` otherwise. Array fields are leaves (the MJX model); ids, sizes and limits
are static metadata, so branching on them happens at trace time.
"""

import dataclasses
import functools
import os

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from sims import chain, wam

ASSETS = os.path.join(os.path.dirname(__file__), "assets")
MODEL_NAMES = ("arm3", "wam")

# arm3's joint ranges (rad) and home pose: a test arm, so chosen, not measured. The ranges are
# not constraint rows in the MJCF; the IK and the workspace check use them.
ARM3_JOINT_RANGES = ((-2.6, 2.6), (-2.0, 2.0), (-2.6, 2.6))
ARM3_HOME_QPOS = (0.0, -0.5, 1.0)

_SITES = ("wrist_ft", "ee", "handle")


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["mx"],
    meta_fields=[
        "name", "nv", "ee_site", "wrist_site", "handle_site", "object_body", "link_body",
        "object_mass", "torque_limits", "joint_ranges", "home_qpos", "home_rot", "shoulder",
        "reach", "hold_orientation", "physics_dt", "partner_share", "chain", "sites",
        "payload_error"])
@dataclasses.dataclass(frozen=True)
class SimModel:
  """An arm that carries an object, ready for MJX.

  Attributes:
    mx: the `mjx.Model`.
    name: "arm3" or "wam".
    nv: number of joints (= nq = nu).
    ee_site, wrist_site, handle_site: site ids of `ee` (control point), `wrist_ft` (F/T
      sensor) and `handle` (the human's grip).
    object_body: body id of the carried `object`; link_body: its parent (the last link).
    object_mass: kg, the tare of the wrist sensor.
    torque_limits: (nv,) N m, from the actuators' ctrlrange.
    joint_ranges: (nv, 2) rad.
    home_qpos: (nv,) rad; the end-effector orientation held fixed is the one at this pose.
    home_rot: (9,) that orientation, `ee`'s rotation matrix at home_qpos, row-major
      (MuJoCo C's `mj_kinematics`, float64): a constant, not traced.
    shoulder: (3,) world position of the second joint's anchor (the workspace centre).
    reach: m, an upper bound on |x_ee - shoulder| over all poses (sum of link lengths).
    hold_orientation: whether the arm has the DOF (nv >= 6) to hold the orientation.
    physics_dt: s, the MJCF timestep.
    payload_error: the relative error of the wrist sensor's payload model (0: exact; 0.05:
      it compensates 5 % more mass and inertia than the object has, `sims.sensing`).
    partner_share: the fraction of the object's weight the partner carries at `handle` so
      that its weight puts no moment on the robot's grip (`ee`): the projection of the
      object's centre of mass on the line from `ee` to `handle`, as a fraction of that line
      (0.47 for the WAM's plank, 0.5 for arm3's). See `sims.payload`.
    chain, sites: the kinematic constants of the bodies and sites (`sims.chain.Link`,
      `sims.chain.Site`), from the MuJoCo C model.
  """

  mx: mjx.Model
  name: str
  nv: int
  ee_site: int
  wrist_site: int
  handle_site: int
  object_body: int
  link_body: int
  object_mass: float
  torque_limits: tuple
  joint_ranges: tuple
  home_qpos: tuple
  home_rot: tuple
  shoulder: tuple
  reach: float
  hold_orientation: bool
  physics_dt: float
  partner_share: float
  chain: tuple = ()
  sites: tuple = ()
  payload_error: float = 0.0


def load_mj_model(name: str, object_mass: float | None = None) -> mujoco.MjModel:
  """Loads the MuJoCo C model `name` ("arm3" or "wam"); `object_mass` (kg, WAM only)
  rescales the carried plank (`sims.wam.load_model`)."""
  if name == "arm3":
    if object_mass is not None:
      raise ValueError("object_mass: only the WAM's object can be resized (robot 'wam')")
    return mujoco.MjModel.from_xml_path(os.path.join(ASSETS, "arm3.xml"))
  if name == "wam":
    return wam.load_model(object_mass)
  raise ValueError(f"model_name: expected one of {MODEL_NAMES}, got {name!r}")


def _constants(name: str, m: mujoco.MjModel):
  if name == "wam":
    return (np.asarray(wam.JOINT_RANGES, float), np.asarray(wam.HOME_QPOS, float),
            np.asarray(wam.TORQUE_LIMITS, float))
  limits = np.max(np.abs(m.actuator_ctrlrange), axis=1)
  return np.asarray(ARM3_JOINT_RANGES, float), np.asarray(ARM3_HOME_QPOS, float), limits


def validate_mj_model(m: mujoco.MjModel) -> None:
  """Raises ValueError unless `m` fits `sims`' assumptions (see the module docstring)."""
  if m.nq != m.nv or not np.all(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE):
    raise ValueError(f"model: expected hinge joints only (nq == nv), got nq={m.nq} nv={m.nv}")
  if np.any(m.body_jntnum > 1):
    raise ValueError("model: expected at most one joint per body (`sims.chain`)")
  if m.nu != m.nv or not np.all(m.actuator_trnid[:, 0] == np.arange(m.nv)):
    raise ValueError(f"model: expected one actuator per joint in order, got nu={m.nu}")
  if not (np.allclose(m.actuator_gear[:, 0], 1.0) and np.allclose(m.actuator_gear[:, 1:], 0.0)
          and np.allclose(m.actuator_gainprm[:, 0], 1.0)
          and np.allclose(m.actuator_biasprm, 0.0)):
    raise ValueError("model: expected motor actuators with gear 1 (ctrl = joint torque)")
  if m.neq or np.any(m.jnt_limited) or m.ntendon or m.npair:
    raise ValueError("model: expected no equality, joint-limit, tendon or contact-pair rows")
  if not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT:
    collide = (m.geom_contype[:, None] & m.geom_conaffinity[None, :]) != 0
    if np.any(collide | collide.T):
      raise ValueError("model: expected no colliding geoms (contype & conaffinity == 0)")
  if m.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
    raise ValueError("model: expected the Euler integrator")
  for s in _SITES:
    if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s) < 0:
      raise ValueError(f"model: expected a site named {s!r}")
  obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
  if obj < 0 or m.body_jntnum[obj] != 0:
    raise ValueError("model: expected a body 'object' with no joint (welded to the last link)")
  if np.any(m.body_parentid == obj):
    raise ValueError("model: expected the body 'object' to have no child bodies")


def _home_rot(m: mujoco.MjModel, ee_site: int, home: np.ndarray) -> tuple:
  """`ee`'s orientation (9,) at the home pose, row-major (MuJoCo C)."""
  d = mujoco.MjData(m)
  d.qpos[:] = home
  mujoco.mj_kinematics(m, d)
  return tuple(map(float, d.site_xmat[ee_site]))


def _reach(m: mujoco.MjModel, ee_site: int) -> tuple[np.ndarray, float]:
  """Shoulder position and the sum of joint-anchor-to-anchor lengths up to `ee` (any pose)."""
  d = mujoco.MjData(m)
  mujoco.mj_forward(m, d)
  anchors = [d.xanchor[j].copy() for j in range(1, m.njnt)] + [d.site_xpos[ee_site].copy()]
  lengths = [np.linalg.norm(b - a) for a, b in zip(anchors[:-1], anchors[1:])]
  return anchors[0], float(np.sum(lengths))


def _partner_share(m: mujoco.MjModel, obj: int, ee: int, handle: int) -> float:
  """Fraction of the object's weight that, held at `handle`, balances its moment about `ee`."""
  if m.site_bodyid[ee] != obj or m.site_bodyid[handle] != obj:
    raise ValueError("model: expected the sites 'ee' and 'handle' on the body 'object'")
  lever = m.site_pos[handle] - m.site_pos[ee]
  if not np.linalg.norm(lever) > 1e-6:
    raise ValueError("model: expected the site 'handle' away from the site 'ee'")
  share = float(np.dot(m.body_ipos[obj] - m.site_pos[ee], lever) / np.dot(lever, lever))
  if not 0.0 <= share < 1.0:
    raise ValueError(f"model: expected the object's centre of mass between 'ee' and 'handle', "
                     f"got a partner share of {share:.3f}")
  return share


def build_model(name: str, dtype=jnp.float32, object_mass: float | None = None) -> SimModel:
  """Loads, validates and converts model `name` ("arm3" | "wam") to MJX with `dtype` floats
  (`object_mass`: see `load_mj_model`).

  Raises:
    ValueError: unknown name, or a model that does not fit (see `validate_mj_model`).
  """
  m = load_mj_model(name, object_mass)
  validate_mj_model(m)
  ranges, home, limits = _constants(name, m)
  if ranges.shape != (m.nv, 2) or home.shape != (m.nv,) or limits.shape != (m.nv,):
    raise ValueError(f"model: constants do not match nv={m.nv}")
  m.actuator_ctrlrange[:] = np.stack([-limits, limits], axis=1)
  m.actuator_ctrllimited[:] = 0  # sims clips itself and reports saturation
  site = lambda s: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, s)
  obj = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
  shoulder, reach = _reach(m, site("ee"))
  links, sites = chain.constants(m)
  mx = mjx.put_model(m)
  mx = jax.tree.map(
      lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, mx)
  return SimModel(
      mx=mx, name=name, nv=int(m.nv), ee_site=site("ee"), wrist_site=site("wrist_ft"),
      handle_site=site("handle"), object_body=int(obj), link_body=int(m.body_parentid[obj]),
      object_mass=float(m.body_mass[obj]), torque_limits=tuple(map(float, limits)),
      joint_ranges=tuple(map(tuple, ranges.tolist())), home_qpos=tuple(map(float, home)),
      home_rot=_home_rot(m, site("ee"), home),
      shoulder=tuple(map(float, shoulder)), reach=reach, hold_orientation=m.nv >= 6,
      physics_dt=float(m.opt.timestep),
      partner_share=_partner_share(m, int(obj), site("ee"), site("handle")),
      chain=links, sites=sites)


def make_data(sm: SimModel, qpos: jax.Array, qvel: jax.Array | None = None) -> mjx.Data:
  """An `mjx.Data` at joint state (qpos, qvel), floats in the model's dtype. qpos: (nv,)."""
  dtype = sm.mx.opt.timestep.dtype
  d = mjx.make_data(sm.mx)
  d = jax.tree.map(
      lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, d)
  qvel = jnp.zeros(sm.nv, dtype) if qvel is None else qvel
  return d.replace(qpos=jnp.asarray(qpos, dtype), qvel=jnp.asarray(qvel, dtype))
