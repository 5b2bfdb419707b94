"""Operational-space control of the arm, Eq. (2), and the learned impedance command, Eq. (5).

Eq. (2): `tau = J^T Lambda u + tau_g` with `Lambda = (J H^{-1} J^T)^{-1}`, computed by solves
(never an explicit inverse) and damped, `Lambda = (J H^{-1} J^T + lambda_d I)^{-1}`, so that it
stays bounded near singular poses. When the arm has the DOF (nv >= 6), J is the 6-row
Jacobian of the `ee` site and the rotational rows get a stiff PD term holding the orientation
the arm had at its home pose (Section VI-A: "the orientation of the end-effector is fixed").
While the object is carried the hold fades out (`hold = 1 - lift`, `sims.payload`): the
partner holds the far end of a 1 m object, and the WAM's wrist (J5/J6 rated 6.9 N m, J7
1.36 N m) cannot hold its pitch or yaw against more than about 7 N (1.4 N for yaw) at the
other end, which a partner's own preference of height or heading easily exceeds; so the
object pivots at the grip and the partner steers its orientation, while the robot's grip
carries its share of the load as a force (`sims.payload`: the share puts no moment on the
grip). Empty-handed (approach, retreat) the orientation is held.
The remaining null space (the WAM's redundant joint) is damped through the dynamically
consistent projector `N^T = I - J^T Lambda J H^{-1}`. Torques are clipped to the limits; the
clip is reported.

Inertia shaping (option `shape_inertia`, on by default): with Eq. (2) alone an external
force f at the end-effector accelerates it by `Lambda^{-1} f`, not by f as Eq. (16) assumes.
Adding `J^T (Lambda [f; 0] - [f; hold m_f])` makes it `xdd = u + f` (and, as far as the
orientation is held, cancels the partner's moment m_f), the unit-mass model of Eq. (16)
(docs/notation.md, Section III). f and m_f are the payload-compensated wrist force and moment
(`sims.sensing`): the partner's wrench, not the raw reading with the object's own inertia in
it. Without shaping the plant is `xdd = u + Lambda^{-1} f` (the option stays, to measure).

Gravity compensation: `tau_g` is given by the caller (the shared load's, `sims.payload`), or
computed from the model.
"""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from sims.model import SimModel
from tpgmm_jax import ImpedanceGains


@dataclasses.dataclass(frozen=True)
class OSCConfig:
  """Operational-space controller settings (static).

  Attributes:
    singular_damping: 1/kg, `lambda_d` added to `J H^{-1} J^T` before the solve.
    orient_stiffness: 1/s^2, rotational stiffness of the orientation hold (acceleration per rad).
    orient_damping: 1/s, rotational damping of the orientation hold.
    null_damping: 1/s, damping rate of the null-space motion (redundant arms): the torque
      `-null_damping H qd` projected into the null space, so that it damps every joint at the
      same rate whatever its inertia (the explicit step needs `physics_dt * rate < 2`; the
      empty-handed WAM's J7 has about 4e-4 kg m^2, which a fixed 1 N m s/rad would overdrive).
    hold_yaw: also hold the rotation about the vertical (else roll and pitch only). Off by
      default: with the tool plate level, the WAM's J6 = pi - J2 - J4 crosses 0 (J5 and J7
      aligned, both vertical) on carries between the start and target frames, where the yaw
      row of the task is singular; holding it there saturated J7 (rated 1.36 N m) and made 1
      of 48 `paper` rollouts diverge. Left free, the yaw is set by the partner at the far end
      and by the null-space damping.
    shape_inertia: add `J^T (Lambda [f; 0] - [f; m_f])` so that `xdd = u + f` (Eq. (16)).
    compensate: "gravity" (Eq. (2)'s tau_g) or "bias" (gravity plus Coriolis/centrifugal).
  """

  singular_damping: float = 1e-3
  orient_stiffness: float = 400.0
  orient_damping: float = 40.0
  null_damping: float = 10.0
  hold_yaw: bool = False
  shape_inertia: bool = True
  compensate: str = "gravity"

  def __post_init__(self):
    if self.compensate not in ("gravity", "bias"):
      raise ValueError(f"compensate: expected 'gravity' or 'bias', got {self.compensate!r}")
    for f in ("singular_damping", "orient_stiffness", "orient_damping", "null_damping"):
      if not getattr(self, f) >= 0.0:
        raise ValueError(f"{f}: expected a finite value >= 0, got {getattr(self, f)}")


class EEState(NamedTuple):
  """End-effector kinematics at one instant.

  Attributes:
    x: (3,) `ee` position; xd: (3,) its velocity; rot: (3, 3) its orientation;
    omega: (3,) angular velocity; jacp, jacr: (3, nv) translational / rotational Jacobians.
  """

  x: jax.Array
  xd: jax.Array
  rot: jax.Array
  omega: jax.Array
  jacp: jax.Array
  jacr: jax.Array


def ee_state(sm: SimModel, d: mjx.Data) -> EEState:
  """Reads the `ee` site after `mjx.fwd_position` (and `com_pos`) on `d`."""
  x = d.site_xpos[sm.ee_site]
  jacp, jacr = mjx.jac(sm.mx, d, x, int(sm.mx.site_bodyid[sm.ee_site]))
  return EEState(x=x, xd=jacp.T @ d.qvel, rot=d.site_xmat[sm.ee_site], omega=jacr.T @ d.qvel,
                 jacp=jacp.T, jacr=jacr.T)


def gravity_torque(sm: SimModel, d: mjx.Data) -> jax.Array:
  """tau_g (nv,): joint torques cancelling gravity (RNE at zero velocity)."""
  zero = jnp.zeros_like(d.qvel)
  return mjx.rne(sm.mx, d.replace(qvel=zero, cvel=jnp.zeros_like(d.cvel))).qfrc_bias


def orientation_error(rot: jax.Array, rot_des: jax.Array) -> jax.Array:
  """(3,) rotation vector (small-angle) that turns `rot` into `rot_des`, world frame."""
  return 0.5 * jnp.sum(jnp.cross(rot.T, rot_des.T), axis=0)


def impedance_command(gains: ImpedanceGains, zeta: jax.Array) -> jax.Array:
  """Eq. (5) plus feedforward for ONE control step: u = -[K^P K^V K^F](zeta - zetabar) + u_ff.

  Args:
    gains: ImpedanceGains of one step (fields without the T axis: reference (n,),
      stiffness/damping/force_gain (d, d), feedforward (d,)).
    zeta: (n,) the state [x; xd; f].

  Returns:
    u: (d,) the desired end-effector acceleration.
  """
  gain = jnp.concatenate([gains.stiffness, gains.damping, gains.force_gain], axis=-1)
  return -gain @ (zeta - gains.reference) + gains.feedforward


class Torque(NamedTuple):
  """Joint torques of one physics step: tau (nv,) after the clip; saturated () bool."""

  tau: jax.Array
  saturated: jax.Array


def osc_torque(sm: SimModel, cfg: OSCConfig, d: mjx.Data, ee: EEState, u: jax.Array,
               f: jax.Array, rot_des: jax.Array, *, torque: jax.Array | None = None,
               gravity: jax.Array | None = None, hold: jax.Array | float = 1.0) -> Torque:
  """Eq. (2) with the orientation hold, null-space damping and the inertia shaping.

  Args:
    sm, cfg: the model and controller settings.
    d: mjx.Data after `fwd_position` and `fwd_velocity`.
    ee: `ee_state(sm, d)`.
    u: (3,) desired end-effector acceleration (m/s^2).
    f: (3,) payload-compensated wrist force (N), used only when `cfg.shape_inertia`.
    rot_des: (3, 3) orientation to hold (ignored when the arm lacks the DOF).
    torque: (3,) compensated wrist moment about `ee` (N m), for the shaping of arms that hold
      their orientation; default 0.
    gravity: (nv,) Eq. (2)'s tau_g; default `gravity_torque(sm, d)`.
    hold: () in [0, 1], the strength of the orientation hold: its PD command and the
      cancellation of the measured moment are scaled by it (`1 - lift` while carrying, see
      the module docstring).

  Returns:
    Torque: the clipped torques and whether any joint hit its limit.
  """
  h = mjx.full_m(sm.mx, d)
  zeros = jnp.zeros(3, f.dtype)
  if sm.hold_orientation:
    rows = 3 if cfg.hold_yaw else 2  # world x, y (roll, pitch), and z (yaw) if held
    a_rot = hold * (cfg.orient_stiffness * orientation_error(ee.rot, rot_des)
                    - cfg.orient_damping * ee.omega)[:rows]
    jac = jnp.concatenate([ee.jacp, ee.jacr[:rows]], axis=0)
    acc = jnp.concatenate([u, a_rot])
    f_unit = jnp.concatenate([f, zeros[:rows]])  # the force Eq. (16) lets through
    m_f = zeros if torque is None else hold * torque
    f_meas = jnp.concatenate([f, m_f[:rows]])  # the measured wrench on the held rows
  else:
    jac, acc, f_unit, f_meas = ee.jacp, u, f, f
  m = jac.shape[0]
  null = sm.nv > m
  v_null = -cfg.null_damping * (h @ d.qvel)
  rhs = jnp.concatenate([jac.T, v_null[:, None]], axis=1) if null else jac.T
  hinv = jnp.linalg.solve(h, rhs)
  a_mat = jac @ hinv[:, :m] + cfg.singular_damping * jnp.eye(m, dtype=h.dtype)
  cmd = acc + (f_unit if cfg.shape_inertia else 0.0)
  force = jnp.linalg.solve(a_mat, cmd)  # Lambda (acc + [f; 0])
  if cfg.shape_inertia:
    force = force - f_meas  # J^T (Lambda [f; 0] - [f; m_f]) in all
  tau = jac.T @ force
  if null:
    # N^T v = v - J^T Lambda J H^{-1} v
    tau = tau + v_null - jac.T @ jnp.linalg.solve(a_mat, jac @ hinv[:, m])
  tau_g = gravity_torque(sm, d) if gravity is None else gravity
  tau = tau + tau_g
  if cfg.compensate == "bias":
    tau = tau + d.qfrc_bias - gravity_torque(sm, d)  # Coriolis and centrifugal terms
  limits = jnp.asarray(sm.torque_limits, tau.dtype)
  clipped = jnp.clip(tau, -limits, limits)
  return Torque(tau=clipped, saturated=jnp.any(jnp.abs(tau) > limits))
