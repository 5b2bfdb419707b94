"""Forward kinematics of an arm's hinge chain in a few traced operations (pure, jittable).

`site_pose` is MuJoCo's `mj_kinematics` + `mj_jacSite` restricted to what the initial
poses need (one site's position, orientation and Jacobians), written for the models `sims`
accepts (hinge joints, at most one per body; `sims.model.validate_mj_model`): per body
`R_i = R_p R(body_quat_i) R(axis_i, q_i - qpos0_i)` and
`x_i = x_p + R_p body_pos_i + R_p R(body_quat_i) jnt_pos_i - R_i jnt_pos_i` (the hinge turns
about its anchor). MJX's `kinematics` computes every body, geom and site under `vmap` and
costs about a second of tracing and compiling per use on a CPU; the inverse kinematics
(`sims.ik`) and the rollout's start use this instead, so that a compiled rollout holds MJX's
kinematics once, in its physics step (tests compare with MuJoCo C).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sims.model import SimModel


class SitePose(NamedTuple):
  """A site's world pose: x (3,), rot (3, 3), and the Jacobians jacp, jacr (3, nv) of its
  position and orientation (world frame; `mj_jacSite`'s)."""

  x: jax.Array
  rot: jax.Array
  jacp: jax.Array
  jacr: jax.Array


def _quat_mat(q: jax.Array) -> jax.Array:
  """(3, 3) rotation of the unit quaternion q = (w, x, y, z)."""
  w, x, y, z = q[0], q[1], q[2], q[3]
  return jnp.stack([
      jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
      jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
      jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])])


def _axis_angle_mat(axis: jax.Array, angle: jax.Array) -> jax.Array:
  """(3, 3) rotation by `angle` about the unit `axis` (Rodrigues)."""
  zero = jnp.zeros_like(axis[0])
  k = jnp.stack([jnp.stack([zero, -axis[2], axis[1]]), jnp.stack([axis[2], zero, -axis[0]]),
                 jnp.stack([-axis[1], axis[0], zero])])
  return jnp.eye(3, dtype=axis.dtype) + jnp.sin(angle) * k + (1 - jnp.cos(angle)) * (k @ k)


def site_pose(sm: SimModel, q: jax.Array, site: int) -> SitePose:
  """The world pose and Jacobians of `site` at joint angles q (nv,) (module docstring)."""
  mx = sm.mx
  dtype = q.dtype
  parent, jnt_adr = np.asarray(mx.body_parentid), np.asarray(mx.body_jntadr)
  body = int(mx.site_bodyid[site])
  xs, rots, anchors, axes = [jnp.zeros(3, dtype)], [jnp.eye(3, dtype=dtype)], {}, {}
  for i in range(1, body + 1):
    x_p, r_p = xs[parent[i]], rots[parent[i]]
    x = x_p + r_p @ mx.body_pos[i].astype(dtype)
    rot = r_p @ _quat_mat(mx.body_quat[i].astype(dtype))
    j = int(jnt_adr[i])
    if j >= 0:
      pos, axis = mx.jnt_pos[j].astype(dtype), mx.jnt_axis[j].astype(dtype)
      anchors[j], axes[j] = x + rot @ pos, rot @ axis
      adr = int(mx.jnt_qposadr[j])
      rot = rot @ _axis_angle_mat(axis, q[adr] - mx.qpos0[adr].astype(dtype))
      x = anchors[j] - rot @ pos
    xs.append(x)
    rots.append(rot)
  x = xs[body] + rots[body] @ mx.site_pos[site].astype(dtype)
  rot = rots[body] @ _quat_mat(mx.site_quat[site].astype(dtype))
  jacp, jacr = jnp.zeros((3, sm.nv), dtype), jnp.zeros((3, sm.nv), dtype)
  b = body
  while b > 0:  # the joints between the site's body and the world
    j = int(jnt_adr[b])
    if j >= 0:
      dof = int(mx.jnt_dofadr[j])
      jacp = jacp.at[:, dof].set(jnp.cross(axes[j], x - anchors[j]))
      jacr = jacr.at[:, dof].set(axes[j])
    b = int(parent[b])
  return SitePose(x, rot, jacp, jacr)
