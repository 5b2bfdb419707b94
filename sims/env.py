"""The environment: a model plus the loop's static settings (rates, controller, sensor)."""

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp

from sims import model as model_lib
from sims.control import OSCConfig


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["sm"],
    meta_fields=["osc", "n_sub", "control_dt", "noise_std", "checkpoint", "vel_limit",
                 "ik_iters", "ik_tol", "force_feedback"])
@dataclasses.dataclass(frozen=True)
class Env:
  """Static description of the simulated cooperative transport.

  Attributes:
    sm: the SimModel (MJX model and metadata).
    osc: the operational-space controller settings (Eq. (2)).
    n_sub: physics steps per control step (control_dt = n_sub * physics_dt).
    control_dt: s, period at which references and gains are updated (zero-order hold).
    noise_std: N, standard deviation of the wrist sensor noise (0: none).
    checkpoint: rematerialize each control step in reverse mode (`jax.checkpoint`).
    vel_limit: rad/s, joint speed beyond which a rollout is declared unstable (frozen, flagged).
    ik_iters: iterations of the initial-pose IK.
    ik_tol: m + rad, the largest initial-pose IK residual of a valid rollout (larger:
      flagged `ik_ok = False` and left out of the statistics).
    force_feedback: which wrist force is the f of the state, for the demonstrations'
      record and the controller alike: "compensated" (payload-compensated, the partner's
      force; `sims.sensing`) or "tared" (zeroed at the lift only, the object's inertia in it:
      the plant is then not Eq. (16); kept to measure what the compensation does).
  """

  sm: model_lib.SimModel
  osc: OSCConfig
  n_sub: int
  control_dt: float
  noise_std: float
  checkpoint: bool
  vel_limit: float
  ik_iters: int
  ik_tol: float = 5e-3
  force_feedback: str = "compensated"

  def wrist_force(self, reading) -> jax.Array:
    """(3,) the f of the state from a `sensing.WristReading` (see `force_feedback`)."""
    return reading.force if self.force_feedback == "compensated" else reading.tared_force

  @property
  def physics_dt(self) -> float:
    return self.sm.physics_dt

  @property
  def reach(self) -> float:
    """m, the arm's reach (`SimModel.reach`)."""
    return self.sm.reach

  @property
  def dim(self) -> int:
    """d of the task space (3)."""
    return 3

  @property
  def dtype(self):
    """The float dtype of the model and state."""
    return self.sm.mx.opt.timestep.dtype


def make_env(model_name: str = "arm3", *, physics_dt: float | None = None,
             control_dt: float = 0.04, osc: OSCConfig | None = None, noise_std: float = 0.0,
             checkpoint: bool = True, vel_limit: float = 50.0, ik_iters: int = 60,
             ik_tol: float = 5e-3, force_feedback: str = "compensated",
             object_mass: float | None = None, payload_error: float = 0.0,
             dtype=jnp.float32) -> Env:
  """Builds an Env.

  Args:
    model_name: "arm3" (3-joint test arm) or "wam" (7-DOF Barrett WAM).
    physics_dt: s, physics timestep (default: the MJCF's, 0.002).
    control_dt: s, control period; must be a whole multiple of physics_dt (>= 1 step).
    osc: controller settings (default OSCConfig()).
    noise_std: N, wrist force noise.
    checkpoint: `jax.checkpoint` the per-control-step body (long horizons under grad).
    ik_tol: m + rad, see `Env.ik_tol`.
    force_feedback: "compensated" (default) or "tared", see `Env.force_feedback`.
    object_mass: kg, the carried plank's mass (WAM; None: the MJCF's 1 kg).
    payload_error: relative error of the sensor's payload model (`SimModel.payload_error`).
    dtype: float dtype of the model and state (jnp.float32 or jnp.float64).

  Raises:
    ValueError: unknown model, non-positive or incompatible rates, bad settings.
  """
  if not (math.isfinite(payload_error) and abs(payload_error) < 1):
    raise ValueError(f"payload_error: expected a relative error in (-1, 1), got {payload_error}")
  sm = dataclasses.replace(model_lib.build_model(model_name, dtype, object_mass),
                           payload_error=float(payload_error))
  if physics_dt is not None:
    if not (math.isfinite(physics_dt) and physics_dt > 0):
      raise ValueError(f"physics_dt: expected a positive time step, got {physics_dt}")
    sm = dataclasses.replace(
        sm, physics_dt=float(physics_dt),
        mx=sm.mx.replace(opt=sm.mx.opt.replace(timestep=jnp.asarray(physics_dt, dtype))))
  if not (math.isfinite(control_dt) and control_dt > 0):
    raise ValueError(f"control_dt: expected a positive period, got {control_dt}")
  ratio = control_dt / sm.physics_dt
  n_sub = int(round(ratio))
  if n_sub < 1 or abs(ratio - n_sub) > 1e-6:
    raise ValueError(
        f"control_dt: expected a whole multiple (>= 1) of physics_dt={sm.physics_dt}, "
        f"got {control_dt}")
  if not (noise_std >= 0 and math.isfinite(noise_std)):
    raise ValueError(f"noise_std: expected >= 0, got {noise_std}")
  if force_feedback not in ("compensated", "tared"):
    raise ValueError(f"force_feedback: expected 'compensated' or 'tared', got {force_feedback!r}")
  if not (math.isfinite(ik_tol) and ik_tol > 0):
    raise ValueError(f"ik_tol: expected a positive residual, got {ik_tol}")
  if not vel_limit > 0:
    raise ValueError(f"vel_limit: expected > 0, got {vel_limit}")
  return Env(sm=sm, osc=osc or OSCConfig(), n_sub=n_sub, control_dt=n_sub * sm.physics_dt,
             noise_std=float(noise_std), checkpoint=bool(checkpoint),
             vel_limit=float(vel_limit), ik_iters=int(ik_iters), ik_tol=float(ik_tol),
             force_feedback=force_feedback)
