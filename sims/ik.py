"""Inverse kinematics for initial poses: damped least squares from the home pose (pure, jittable).

Finds q with `ee` at a given position and, when the arm has the DOF, the home orientation
(the one the controller holds). The redundant joint is pulled toward the home pose in the
null space. A fixed iteration count keeps it vmappable; the residual is returned so that
callers flag poses the arm cannot reach. The kinematics is `sims.chain`'s (not MJX's: a
fraction of its tracing and compile time).
"""

import jax
import jax.numpy as jnp

from sims import chain, control
from sims.model import SimModel


def home_orientation(sm: SimModel, dtype=None) -> jax.Array:
  """(3, 3) orientation of `ee` at the home pose (`SimModel.home_rot`: a constant)."""
  return jnp.asarray(sm.home_rot, dtype or sm.mx.opt.timestep.dtype).reshape(3, 3)


def solve_ik(sm: SimModel, x_des: jax.Array, *, iters: int = 60, damping: float = 1e-3,
             step: float = 1.0) -> tuple[jax.Array, jax.Array]:
  """Joint angles (nv,) putting `ee` at `x_des` (3,); and the residual norm () (m + rad).

  Joint angles are clipped to the model's joint ranges after each iteration.
  """
  dtype = x_des.dtype
  q_home = jnp.asarray(sm.home_qpos, dtype)
  rot_des = home_orientation(sm, dtype)
  ranges = jnp.asarray(sm.joint_ranges, dtype)

  def residual(q):
    ee = chain.site_pose(sm, q, sm.ee_site)
    err = x_des - ee.x
    jac = ee.jacp
    if sm.hold_orientation:
      err = jnp.concatenate([err, control.orientation_error(ee.rot, rot_des)])
      jac = jnp.concatenate([ee.jacp, ee.jacr], axis=0)
    return err, jac

  def body(q):
    err, jac = residual(q)
    jjt = jac @ jac.T + damping * jnp.eye(jac.shape[0], dtype=dtype)
    dq = jac.T @ jnp.linalg.solve(jjt, err)
    if sm.nv > jac.shape[0]:
      pull = 0.1 * (q_home - q)
      dq = dq + pull - jac.T @ jnp.linalg.solve(jjt, jac @ pull)
    # cast: under jax_enable_x64, MJX's static float64 constants promote float32 models
    return jnp.clip(q + step * dq, ranges[:, 0], ranges[:, 1]).astype(dtype), err

  # iters updates, then the residual at the last iterate: one more pass whose update is
  # dropped (the loop body is traced and compiled once).
  def update(i, carry):
    q, _ = carry
    q_new, err = body(q)
    return jnp.where(i < iters, q_new, q), jnp.linalg.norm(err).astype(dtype)

  q, err = jax.lax.fori_loop(0, iters + 1, update, (q_home, jnp.zeros((), dtype)))
  return jax.lax.stop_gradient(q), jax.lax.stop_gradient(err)
