"""One physics step of the cooperative transport, shared by the demonstrations and the rollouts.

Both run the same world: the shared load (`sims.payload`), the partner at the handle
(`sims.human`), MJX physics (`sims.physics`) and the wrist sensor (`sims.sensing`); they
differ only in who chooses the joint torques (the learned controller, or the gravity-
compensated arm guided by the teacher's hand). The stages of a step:

  `sense(env, human, t, d)`      the loaded model at t, kinematics and the end-effector;
  `partner(state, human, ...)`   the partner's force at the handle (models (a), (b));
  `handle_wrench(state, f_h, push)`  it, their support, and a push at the grip (model (c));
  `advance(state, tau, ...)`     physics with that force, the wrist reading (noise added),
                                 and the stability check.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from sims import control, human as human_lib, payload, physics, sensing
from sims.env import Env
from sims.model import SimModel


class StepState(NamedTuple):
  """The world at the start of a physics step.

  Attributes:
    sm: the model loaded with the lifted share of the object (`payload.loaded`).
    d: mjx.Data after `physics.sense_state` with it.
    ee: the end-effector's `control.EEState`.
    lift: () the lifted fraction of the object.
    support: (3,) N, the partner's share of the weight at the handle.
  """

  sm: SimModel
  d: mjx.Data
  ee: control.EEState
  lift: jax.Array
  support: jax.Array


def sense(env: Env, human: human_lib.HumanParams, t: jax.Array, d: mjx.Data) -> StepState:
  """Loads the object's lifted share at time t and runs the position and velocity stages."""
  lift = payload.lift(human, t)
  sm = payload.loaded(env.sm, lift)
  d = physics.sense_state(sm, d)
  return StepState(sm, d, control.ee_state(sm, d), lift, payload.support_force(env.sm, lift))


def gravity_torque(state: StepState) -> jax.Array:
  """(nv,) tau_g of the shared load (`payload.shared_gravity_torque`)."""
  return payload.shared_gravity_torque(state.sm, state.d, state.support)


def partner(state: StepState, human: human_lib.HumanParams, t: jax.Array, grip, target_pos,
            f_b: jax.Array, reference: jax.Array | None = None):
  """The partner's active force at the handle (beyond holding their share).

  Args:
    grip: `human.update_grip`'s pair so far. target_pos: (3,) x^T. f_b: (3,) the
      integrated optimal input of model (b). reference: (9,) the control step's reference,
      for a partner who follows it (`human.carry_force`; None: own plan only).

  Returns:
    (f_h (3,) N, the updated grip).
  """
  sm, d, ee = state.sm, state.d, state.ee
  p_h = d.site_xpos[sm.handle_site]
  v_h = ee.xd + jnp.cross(ee.omega, p_h - ee.x)
  return human_lib.handle_force(human, t, grip, p_h, v_h, ee.x, target_pos, f_b, reference,
                                keep_orientation=sm.hold_orientation)


def handle_wrench(state: StepState, f_h: jax.Array, push: jax.Array | None = None
                  ) -> jax.Array:
  """(nbody, 6) xfrc_applied on the object: the partner's force plus their support at the
  handle, and a push (3,) N at the grip (`ee`, the perturbation of Fig. 7; None: none)."""
  sm, d = state.sm, state.d
  p_h = d.site_xpos[sm.handle_site]
  row = physics.point_wrench(d, sm.object_body, p_h, f_h + state.support)
  if push is not None:
    row = row + physics.point_wrench(d, sm.object_body, state.ee.x, push)
  return jnp.zeros((sm.mx.nbody, 6), d.qpos.dtype).at[sm.object_body].set(row.astype(d.qpos.dtype))


class Outcome(NamedTuple):
  """After a physics step: d (next mjx.Data, kinematics still of the step's start), reading
  (the wrist sample, noise on its compensated force), good (() bool: finite and within the
  joint-speed limit)."""

  d: mjx.Data
  reading: sensing.WristReading
  good: jax.Array


def advance(env: Env, state: StepState, tau: jax.Array, xfrc: jax.Array,
            key: jax.Array) -> Outcome:
  """Physics, the wrist reading (with `env.noise_std` on the compensated force) and the check."""
  d_new, reading = physics.advance(state.sm, state.d, tau, xfrc, state.support)
  if env.noise_std > 0:
    reading = reading._replace(force=sensing.add_noise(reading.force, key, env.noise_std),
                               tared_force=sensing.add_noise(reading.tared_force, key,
                                                             env.noise_std))
  good = (jnp.all(jnp.isfinite(d_new.qpos)) & jnp.all(jnp.isfinite(d_new.qvel))
          & jnp.all(jnp.isfinite(reading.force)) & jnp.all(jnp.isfinite(reading.torque))
          & (jnp.max(jnp.abs(d_new.qvel)) < env.vel_limit))
  return Outcome(d_new, reading, good)


def freeze(good: jax.Array, new: mjx.Data, old: mjx.Data) -> mjx.Data:
  """`new` where good, else the joint state of `old` (an unstable lane stops moving)."""
  keep = lambda n, o: jnp.where(good, n, o)  # noqa: E731
  return new.replace(qpos=keep(new.qpos, old.qpos), qvel=keep(new.qvel, old.qvel))
