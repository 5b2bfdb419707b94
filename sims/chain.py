"""Forward kinematics of an arm's hinge chain in a few traced operations (pure, jittable).

`site_pose` is MuJoCo's `mj_kinematics` + `mj_jacSite` restricted to what the initial
poses need (one site's position, orientation and Jacobians), for the models `sims` accepts
(hinge joints, at most one per body; `sims.model.validate_mj_model`). Per body i with parent
p, fixed offset o_i and rotation C_i, and hinge (anchor a_i, unit axis k_i) at angle
q_i - qpos0_i:
    R_i = R_p C_i Rot(k_i, q_i - qpos0_i),    x_i = x_p + R_p o_i + R_p C_i a_i - R_i a_i
(the hinge turns about its anchor). The constants are the MuJoCo C model's, in numpy
(`SimModel.chain`), so only the hinges' rotations are traced. MJX's `kinematics` computes
every body, geom and site under `vmap` and costs about a second of tracing and compiling
per use on a CPU; the inverse kinematics (`sims.ik`) and the rollout's start use this, so
that a compiled rollout holds MJX's kinematics once, in its physics step.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np


class Link(NamedTuple):
  """One body of the chain (numpy constants, hashable as tuples): parent body index;
  offset (3,) and rotation (9,, row-major) from the parent's frame; its hinge's dof index
  (-1: none), anchor (3,) and unit axis (3,) in the body's frame, and qpos0."""

  parent: int
  offset: tuple
  rotation: tuple
  dof: int
  anchor: tuple
  axis: tuple
  qpos0: float


class Site(NamedTuple):
  """A site: its body, offset (3,) and rotation (9,) in that body's frame."""

  body: int
  offset: tuple
  rotation: tuple


class SitePose(NamedTuple):
  """A site's world pose: x (3,), rot (3, 3), and the Jacobians jacp, jacr (3, nv) of its
  position and orientation (world frame; `mj_jacSite`'s)."""

  x: jax.Array
  rot: jax.Array
  jacp: jax.Array
  jacr: jax.Array


def _hinge(axis: np.ndarray, angle: jax.Array) -> jax.Array:
  """(3, 3) rotation by `angle` about the unit `axis` (Rodrigues: I + sin K + (1 - cos) K^2)."""
  k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
  return np.eye(3) + jnp.sin(angle) * k + (1.0 - jnp.cos(angle)) * (k @ k)


def site_pose(sm, q: jax.Array, site: int) -> SitePose:
  """The world pose and Jacobians of `site` (an id) of `sm` (a `SimModel`: its `chain` and
  `sites` constants) at joint angles q (nv,) (module docstring)."""
  links, site = sm.chain, sm.sites[site]
  dtype = q.dtype
  c = lambda a, shape=(3,): np.asarray(a, np.float64).reshape(shape)  # noqa: E731
  xs, rots, anchors, axes = [jnp.zeros(3, dtype)], [jnp.eye(3, dtype=dtype)], {}, {}
  for i, link in enumerate(links[:site.body], start=1):
    x_p, r_p = xs[link.parent], rots[link.parent]
    x, rot = x_p + r_p @ c(link.offset), r_p @ c(link.rotation, (3, 3))
    if link.dof >= 0:
      anchor = x + rot @ c(link.anchor)
      anchors[i], axes[i] = anchor, rot @ c(link.axis)
      rot = rot @ _hinge(c(link.axis), q[link.dof] - link.qpos0).astype(dtype)
      x = anchor - rot @ c(link.anchor)
    xs.append(x.astype(dtype))
    rots.append(rot.astype(dtype))
  x = xs[site.body] + rots[site.body] @ c(site.offset)
  rot = rots[site.body] @ c(site.rotation, (3, 3))
  bodies, b = [], site.body
  while b > 0:  # the hinged bodies between the site's body and the world
    if links[b - 1].dof >= 0:
      bodies.append(b)
    b = links[b - 1].parent
  dofs = np.array([links[b - 1].dof for b in bodies], int)
  axis = jnp.stack([axes[b] for b in bodies])  # (J, 3) world axes of those hinges
  lever = x - jnp.stack([anchors[b] for b in bodies])  # (J, 3) anchor -> site
  jacp = jnp.zeros((3, sm.nv), dtype).at[:, dofs].set(jnp.cross(axis, lever).T)
  jacr = jnp.zeros((3, sm.nv), dtype).at[:, dofs].set(axis.T)
  return SitePose(x.astype(dtype), rot.astype(dtype), jacp, jacr.astype(dtype))


def constants(m) -> tuple[tuple, tuple]:
  """(links, sites) of the MuJoCo C model m (`Link`s of bodies 1.., `Site`s in id order)."""
  def t(a):
    return tuple(map(float, np.asarray(a, np.float64).ravel()))

  def rot(quat):
    r = np.zeros(9)
    mujoco.mju_quat2Mat(r, np.asarray(quat, np.float64))
    return t(r)

  links = []
  for i in range(1, m.nbody):
    j = int(m.body_jntadr[i]) if m.body_jntnum[i] else -1
    links.append(Link(int(m.body_parentid[i]), t(m.body_pos[i]), rot(m.body_quat[i]),
                      int(m.jnt_dofadr[j]) if j >= 0 else -1,
                      t(m.jnt_pos[j]) if j >= 0 else (0.0, 0.0, 0.0),
                      t(m.jnt_axis[j]) if j >= 0 else (0.0, 0.0, 1.0),
                      float(m.qpos0[m.jnt_qposadr[j]]) if j >= 0 else 0.0))
  sites = tuple(Site(int(m.site_bodyid[s]), t(m.site_pos[s]), rot(m.site_quat[s]))
                for s in range(m.nsite))
  return tuple(links), sites
