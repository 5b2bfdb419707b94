"""The carried object as a shared load (Section VI-A): lifted at the grasp, set down at the
release, its weight shared between the robot's grip and the partner's hand.

The task as the paper runs it: the robot approaches empty-handed, robot and partner lift the
object together, carry it, set it down, and the robot retreats empty-handed. The MJCF welds
the object to the last link (no constraint rows, so reverse-mode gradients never enter MJX's
constraint solver); what changes over the task is how much of it the arm carries:

  * `lift(h, t)` in [0, 1] is the partner's engagement (`sims.human.engagement`): 0 before
    the grasp and after the release, cosine ramps to 1 while both lift and set down.
  * `loaded(sm, lift)` is the model with the object's mass and rotational inertia scaled by
    the lift (the table under it carries the rest while it is being lifted or set down). The
    mass matrix, the bias forces and the wrist sensor all see the loaded model.
  * The partner carries `sm.partner_share` of the weight at the handle, the share that puts
    no moment on the robot's grip (`support_force`). So while carrying, the grip holds the
    rest of the weight, `(1 - share) m g`, as a pure force: the wrist is not asked to hold a
    cantilevered plank (which takes most of the WAM's J6 rating from gravity alone).
  * The robot's gravity compensation (`shared_gravity_torque`, Eq. (2)'s `tau_g`) cancels
    the arm's and the loaded object's weight less the partner's support: the static load it
    was tared to at the lift, as a real F/T-based payload compensation does.

What the partner does beyond holding their share (guiding, pushing) is the force f of the
state (Eq. (1)); `sims.sensing` recovers it from the wrist reading.
"""

import dataclasses

import jax
import jax.numpy as jnp
from mujoco import mjx

from sims import control, human as human_lib
from sims.model import SimModel


def lift(h: human_lib.HumanParams, t: jax.Array) -> jax.Array:
  """() in [0, 1], the fraction of the object lifted off its support at time t (s)."""
  return human_lib.engagement(h, t)


def loaded(sm: SimModel, lift_: jax.Array) -> SimModel:
  """The model with the object's mass and inertia scaled by `lift_` () in [0, 1].

  MJX reads `body_mass` and `body_inertia` at every step (composite inertia, bias forces,
  the sensor), so the scaled copy is exact for everything `sims` computes.
  """
  mx, obj = sm.mx, sm.object_body
  lift_ = jnp.asarray(lift_, mx.body_mass.dtype)
  mass = mx.body_mass.at[obj].set(lift_ * sm.object_mass)
  inertia = mx.body_inertia.at[obj].multiply(lift_)
  return dataclasses.replace(sm, mx=mx.replace(body_mass=mass, body_inertia=inertia))


def support_force(sm: SimModel, lift_: jax.Array) -> jax.Array:
  """(3,) N, world: the partner's share of the weight, held up at the handle while lifted."""
  g = sm.mx.opt.gravity
  return -jnp.asarray(lift_, g.dtype) * sm.partner_share * sm.object_mass * g


def support_torque(sm: SimModel, d: mjx.Data, support: jax.Array) -> jax.Array:
  """(nv,) joint torques the partner's support at the handle exerts, `J_handle^T support`."""
  p = d.site_xpos[sm.handle_site]
  jacp, _ = mjx.jac(sm.mx, d, p, sm.object_body)
  return jacp @ support


def shared_gravity_torque(sm: SimModel, d: mjx.Data, support: jax.Array) -> jax.Array:
  """(nv,) Eq. (2)'s tau_g for the shared load: the loaded model's gravity torques less the
  partner's support. `sm` is `loaded(...)`, `d` after `physics.sense_state` with it."""
  return control.gravity_torque(sm, d) - support_torque(sm, d, support)
