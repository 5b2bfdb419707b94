"""The robot's links for display, by MuJoCo C: poses along a joint trajectory and geometry.

Used by the logging stage (experiments record the links of the simulated arm); MuJoCo C's
`mj_kinematics` on the same MJCF gives the xpos / xquat MJX has.
"""

import functools

import mujoco
import numpy as np

from sims import model as model_lib

_KINDS = {int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
          int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
          int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere", int(mujoco.mjtGeom.mjGEOM_BOX): "box"}


@functools.lru_cache(maxsize=2)
def _mj_model(name: str) -> mujoco.MjModel:
  return model_lib.load_mj_model(name)


def _body_name(m, i: int) -> str:
  return mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) or f"body_{i}"


def body_poses(robot: str, joints: np.ndarray):
  """Link poses along a trajectory of joint angles (T, nv), by MuJoCo C forward kinematics.

  Returns:
    names (NB,), positions (T, NB, 3), quaternions (T, NB, 4) wxyz, world body excluded.
  """
  m = _mj_model(robot)
  d = mujoco.MjData(m)
  nb = m.nbody - 1
  xpos, xquat = np.zeros((len(joints), nb, 3)), np.zeros((len(joints), nb, 4))
  for t, q in enumerate(np.asarray(joints, np.float64)):
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    xpos[t], xquat[t] = d.xpos[1:], d.xquat[1:]
  return [_body_name(m, i) for i in range(1, m.nbody)], xpos, xquat


def link_geoms(robot: str) -> dict[str, list[dict]]:
  """The model's geoms per body name: type (capsule / cylinder / sphere / box), MuJoCo size,
  position and wxyz quaternion in the body frame, rgba. Bodies without geoms are left out."""
  m = _mj_model(robot)
  out: dict[str, list[dict]] = {}
  for g in range(m.ngeom):
    kind, body = _KINDS.get(int(m.geom_type[g])), int(m.geom_bodyid[g])
    if kind is None or body == 0:
      continue
    out.setdefault(_body_name(m, body), []).append(dict(
        type=kind, size=np.array(m.geom_size[g]), pos=np.array(m.geom_pos[g]),
        quat=np.array(m.geom_quat[g]), rgba=np.array(m.geom_rgba[g])))
  return out
