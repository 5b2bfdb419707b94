"""One physics step split around the controller: `mjx.step` = `sense_state` + `advance`.

MJX's `step` runs the position and velocity stages, then actuation, acceleration and the
Euler integrator. The controller needs the first two stages' outputs (kinematics, mass
matrix, bias forces) to choose the torques, so the step is split there; together the two
halves compute exactly what `mjx.step` computes for the same ctrl and xfrc_applied (the
tests compare with MuJoCo C's `mj_step`). `SimModel` guarantees no constraint rows, so the
constraint solver is skipped (qacc = qacc_smooth) and reverse-mode gradients work.
"""

import jax
import jax.numpy as jnp
from mujoco import mjx

from sims import sensing
from sims.model import SimModel


def sense_state(sm: SimModel, d: mjx.Data) -> mjx.Data:
  """Position and velocity stages (kinematics, inertia, bias forces) at (qpos, qvel)."""
  return mjx.fwd_velocity(sm.mx, mjx.fwd_position(sm.mx, d))


def like(new, old):
  """`new` cast to the dtypes of `old`, leaf by leaf (a scan carry keeps its types even when
  `jax_enable_x64` lets MJX's static float64 constants promote a float32 model)."""
  return jax.tree.map(lambda n, o: jnp.asarray(n, o.dtype), new, old)


def point_wrench(d: mjx.Data, body: int, point: jax.Array, force: jax.Array) -> jax.Array:
  """(6,) `xfrc_applied` row for `force` (3,) applied at world `point` (3,) of `body`."""
  return jnp.concatenate([force, jnp.cross(point - d.xipos[body], force)])


def advance(sm: SimModel, d: mjx.Data, tau: jax.Array, xfrc: jax.Array,
            support: jax.Array | None = None) -> tuple[mjx.Data, sensing.WristReading]:
  """Actuation, acceleration, wrist sensing and the Euler step.

  Args:
    sm: the (loaded, `sims.payload.loaded`) model. d: after `sense_state`.
    tau: (nv,) joint torques (ctrl, gear 1).
    xfrc: (nbody, 6) applied wrenches (world frame, at each body's centre of mass).
    support: (3,) the partner's share of the weight (the sensor's tare); default 0.

  Returns:
    The next data (kinematic fields still those of the step's start, as `mjx.step`) and the
    wrist reading (raw and payload-compensated) of this step.
  """
  d = d.replace(ctrl=tau, xfrc_applied=xfrc)
  d = mjx.fwd_acceleration(sm.mx, mjx.fwd_actuation(sm.mx, d))
  d = d.replace(qacc=d.qacc_smooth)
  if support is None:
    support = jnp.zeros(3, d.qpos.dtype)
  reading = sensing.wrist_reading(sm, d, support)
  return mjx.euler(sm.mx, d), reading
