"""The planar robot, for planar demonstrations (D = 7: `[t; x; xd; f]` in 2-D), in MJX.

A point mass on two slide joints: `x1` horizontal (the carrying direction) and `x2`
vertical (MJCF `PLANAR_XML`, world x and z). Its end-effector IS the mass, so the
operational-space controller of Eq. (2) is exact: `J = I`, `Lambda = M` (diagonal), `tau =
Lambda u + g`; with inertia shaping the term `(Lambda - I) f` is added so that the closed
loop is Eq. (16)'s `xdd = u + f`. The force sensor is ideal: f is the partner's force of the
previous physics step (plus Gaussian noise of `noise_std` N), the arms' latest-sample timing.

Its size is the demonstrations' (`adapt`): the mass the demonstrated force moves, actuators
twice the effort the demonstrated motion needs, and a speed limit three times theirs.
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from sims import control, human as human_lib
from sims.robots.loop import Sample, State, Step

NAMES = ("planar",)
GRAVITY = 9.81  # m/s^2, along -x2
TEACHER = False  # no simulated teacher: recorded demonstrations (`sims.planar_demos`)
PARTNER = "reference"  # the default rollout partner: recordings come with no partner model,
# so the partner carries along the reference learned from them, with its force (`human`, (d))

PLANAR_XML = """
<mujoco model="planar">
  <option timestep="{dt}" gravity="0 0 -{g}" integrator="Euler"/>
  <worldbody>
    <body name="carriage">
      <joint name="x1" type="slide" axis="1 0 0"/>
      <joint name="x2" type="slide" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="{mass}" diaginertia="0.01 0.01 0.01"/>
      <geom type="sphere" size="0.03" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <actuator>
    <motor joint="x1" gear="1" ctrlrange="-{limit} {limit}"/>
    <motor joint="x2" gear="1" ctrlrange="-{limit} {limit}"/>
  </actuator>
</mujoco>
"""


@functools.partial(jax.tree_util.register_dataclass, data_fields=["mx"],
                   meta_fields=["physics_dt", "n_sub", "control_dt", "mass", "force_limit",
                                "noise_std", "shape_inertia", "vel_limit", "checkpoint"])
@dataclasses.dataclass(frozen=True)
class PlanarEnv:
  """The planar robot and its loop's settings.

  Attributes:
    mx: the mjx.Model of `PLANAR_XML`. physics_dt, control_dt: s (control_dt = n_sub
    physics_dt). mass: kg. force_limit: N, actuator limit per axis. noise_std: N, the
    sensor's noise. shape_inertia: add `(Lambda - I) f`. vel_limit: m/s, speed beyond which
    a rollout is declared unstable (frozen, flagged). checkpoint: rematerialize each control
    step in reverse mode.
  """

  mx: mjx.Model
  physics_dt: float
  n_sub: int
  control_dt: float
  mass: float
  force_limit: float
  noise_std: float
  shape_inertia: bool
  vel_limit: float
  checkpoint: bool = False

  dim = 2  # d of the task space
  ik_tol = 0.0  # no initial-pose IK: the rollout starts at the reference
  reach = 1.0  # m, the scale of a plan-following partner's height error (1 % of it)

  @property
  def dtype(self):
    return self.mx.opt.timestep.dtype


def mj_model(physics_dt: float = 0.002, mass: float = 2.5,
             force_limit: float = 200.0) -> mujoco.MjModel:
  """The MuJoCo C model of the planar robot."""
  return mujoco.MjModel.from_xml_string(PLANAR_XML.format(dt=physics_dt, mass=mass,
                                                          limit=force_limit, g=GRAVITY))


def make_env(*, physics_dt: float = 0.002, control_dt: float = 0.01, mass: float = 2.5,
             force_limit: float = 200.0, noise_std: float = 0.0, shape_inertia: bool = True,
             vel_limit: float = 20.0, checkpoint: bool = False, force_feedback="compensated",
             object_mass=None, payload_error: float = 0.0, dtype=jnp.float32) -> PlanarEnv:
  """Builds a PlanarEnv (mass kg, force_limit N per axis, vel_limit m/s).

  `force_feedback`, `object_mass`, `payload_error` are the arms' (their wrist sensor and
  plank); other than their defaults they are refused.

  Raises:
    ValueError: non-positive sizes, a control period not a whole multiple of physics_dt,
      or a setting of the arms'.
  """
  if force_feedback != "compensated":
    raise ValueError("force_feedback: robot 'planar' senses the partner's force alone (no "
                     "payload to compensate); only 'compensated' applies")
  if object_mass or payload_error:
    raise ValueError("object_mass / payload_error: robot 'planar' carries no plank and has "
                     "no payload model (the arms' keys)")
  for name, v in (("physics_dt", physics_dt), ("control_dt", control_dt), ("mass", mass),
                  ("force_limit", force_limit), ("vel_limit", vel_limit)):
    if not (np.isfinite(v) and v > 0):
      raise ValueError(f"{name}: expected > 0, got {v}")
  if not noise_std >= 0:
    raise ValueError(f"noise_std: expected >= 0, got {noise_std}")
  n_sub = int(round(control_dt / physics_dt))
  if n_sub < 1 or abs(control_dt / physics_dt - n_sub) > 1e-6:
    raise ValueError(f"control_dt: expected a whole multiple of physics_dt={physics_dt}, "
                     f"got {control_dt}")
  mx = mjx.put_model(mj_model(physics_dt, mass, force_limit))
  mx = jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating)
                    else a, mx)
  return PlanarEnv(mx, float(physics_dt), n_sub, n_sub * float(physics_dt), float(mass),
                   float(force_limit), float(noise_std), bool(shape_inertia), float(vel_limit),
                   bool(checkpoint))


def demo_sizes(data, mass: float | None = None) -> dict:
  """What demonstrations (N, T, 7) `[t; x; xd; f]` ask of a robot that carries them (numpy).

  The acceleration a is the recorded velocity's central difference. The samples with force
  (|f| above 10 % of its peak: the object held) give the mass the force moves, the least-
  squares m of `f ~ m a + c xd` (the object's inertia and drag as the person felt them).

  Args:
    mass: kg, the robot's mass for `peak_effort` (None: the fitted one, 1 kg without one).

  Returns:
    dict: `mass` (kg; None when the force moves no mass: m <= 0, or no force), `drag`
    (N s/m), `peak_accel` (m/s^2), `peak_speed` (m/s), `peak_force` (N), `peak_effort` (N:
    the largest per-axis `|m (a + g e2) - f|`, the actuator force the demonstrated motion
    needs with the robot's mass).
  """
  data = np.asarray(data, np.float64)
  t, xd, f = data[..., 0], data[..., 3:5], data[..., 5:7]
  a = np.gradient(xd, axis=1) / np.gradient(t, axis=1)[..., None]
  fn = np.linalg.norm(f, axis=-1)
  held = fn > 0.1 * fn.max()
  fit = drag = None
  if fn.max() > 0 and held.sum() >= 3:
    rows = np.stack([a[held].ravel(), xd[held].ravel()], axis=-1)
    (m, c), *_ = np.linalg.lstsq(rows, f[held].ravel(), rcond=None)
    fit, drag = (float(m), float(c)) if m > 0 else (None, None)
  m_robot = mass if mass is not None else (fit if fit is not None else 1.0)
  effort = np.abs(m_robot * (a + np.array([0.0, GRAVITY])) - f).max()
  return {"mass": fit, "drag": drag, "peak_accel": float(np.linalg.norm(a, axis=-1).max()),
          "peak_speed": float(np.linalg.norm(xd, axis=-1).max()), "peak_force": float(fn.max()),
          "peak_effort": float(effort)}


def sizes(env: PlanarEnv) -> dict:
  """The sizes a run reports: `mass_kg`, `force_limit_n` (per axis)."""
  return {"mass_kg": env.mass, "force_limit_n": env.force_limit}


def adapt(env: PlanarEnv, data, *, mass: float = 0.0, force_limit: float = 0.0,
          speed_limit: float = 0.0) -> PlanarEnv:
  """The planar robot sized for demonstrations `data` (N, T, 7); a key of 0 is derived
  (`demo_sizes`): `mass` (kg) the mass the demonstrated force moves (1 kg where it moves
  none), `force_limit` (N per axis) twice the actuator force the demonstrated motion needs
  with that mass (headroom for feedback as large as the feedforward), `speed_limit` (m/s)
  three times the demonstrated peak speed (faster: unstable)."""
  fit = demo_sizes(data)
  m = float(mass) or (fit["mass"] if fit["mass"] is not None else 1.0)
  s = demo_sizes(data, m)
  return make_env(physics_dt=env.physics_dt, control_dt=env.control_dt, mass=m,
                  force_limit=float(force_limit) or 2.0 * s["peak_effort"],
                  noise_std=env.noise_std, shape_inertia=env.shape_inertia,
                  vel_limit=float(speed_limit) or 3.0 * s["peak_speed"],
                  checkpoint=env.checkpoint, dtype=env.dtype)


def osc_force(env: PlanarEnv, d: mjx.Data, u: jax.Array, f_meas: jax.Array) -> jax.Array:
  """Eq. (2) for the point mass, after the position and velocity stages: (2,) actuator forces
  `Lambda u + g` (+ `(Lambda - I) f` with shaping), clipped to the force limit."""
  lam = mjx.full_m(env.mx, d)
  tau = lam @ u + d.qfrc_bias
  if env.shape_inertia:
    tau = tau + (lam - jnp.eye(2, dtype=u.dtype)) @ f_meas
  return jnp.clip(tau, -env.force_limit, env.force_limit)


def step(env: PlanarEnv, d: mjx.Data, tau: jax.Array, f_h: jax.Array) -> mjx.Data:
  """One physics step (after `mjx.fwd_position` / `fwd_velocity`) with actuator forces tau
  (2,) and the partner's force f_h (2,) on the mass; equals `mjx.step` / MuJoCo's mj_step."""
  xfrc = jnp.zeros((env.mx.nbody, 6), d.qpos.dtype).at[1, 0].set(f_h[0]).at[1, 2].set(f_h[1])
  d = d.replace(ctrl=tau, xfrc_applied=xfrc)
  d = mjx.fwd_acceleration(env.mx, mjx.fwd_actuation(env.mx, d))
  return mjx.euler(env.mx, d.replace(qacc=d.qacc_smooth))


def initial_pose(env: PlanarEnv, x) -> jax.Array:
  """(2,) the joints putting the mass at x (2,): x itself."""
  return jnp.asarray(x)


def start(env: PlanarEnv, gains, task, human, q0=None):
  """(the initial `State`: at rest at q0 (2,), default `gains.reference[0, :2]`; IK residual
  0; no constant)."""
  dtype = env.dtype
  q0 = gains.reference[0, :2] if q0 is None else q0
  d0 = mjx.make_data(env.mx)
  d0 = jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a,
                    d0.replace(qpos=jnp.asarray(q0, dtype)))
  zeros2 = jnp.zeros(2, dtype)
  return State(d0, zeros2, jnp.asarray(q0, dtype)), jnp.zeros((), dtype), None


def physics_step(env: PlanarEnv, s: State, const, g, t, task, human, f_b, key) -> Step:
  """One physics step: Eq. (5) on the latest state and force, Eq. (2), the partner (their
  handle is the mass), physics and the noisy sample of their force."""
  d = mjx.fwd_velocity(env.mx, mjx.fwd_position(env.mx, s.d))
  x, xd = d.qpos, d.qvel
  zeta = jnp.concatenate([x, xd, s.reading])
  u = control.impedance_command(g, zeta)
  tau = osc_force(env, d, u, s.reading)
  grip = jnp.where(t < human.grasp_time, x, s.grip)
  f_a = human_lib.carry_force(human, t, x, xd, grip, human_lib.moved_target(
      human, task.target_pos, t), g.reference,
                              jnp.zeros_like(x))
  f_h = human_lib.applied_force(human, t, f_a, f_b) + human_lib.push_force(human, t)
  d_new = step(env, d, tau, f_h)
  noise = env.noise_std * jax.random.normal(key, (2,), env.dtype)
  good = (jnp.all(jnp.isfinite(d_new.qpos)) & jnp.all(jnp.isfinite(d_new.qvel))
          & (jnp.max(jnp.abs(d_new.qvel)) < env.vel_limit))
  sample = Sample(x, xd, s.reading, s.reading, x, tau, u, f_h)
  return Step(State(d_new, f_h + noise, grip), sample, zeta,
              jnp.any(jnp.abs(tau) >= env.force_limit), good)


def check_tasks(env: PlanarEnv, tasks) -> None:
  """The plane has no reach limit (shapes are the loop's `check_batch`)."""


def reachable(env: PlanarEnv, points) -> np.ndarray:
  """(...,) bool: every point (..., 2) of the plane."""
  return np.ones(np.shape(points)[:-1], bool)


def to_world(x) -> np.ndarray:
  """(..., 2) planar positions (or velocities, forces) -> (..., 3) world (x1, 0, x2)."""
  x = np.asarray(x)
  return np.stack([x[..., 0], np.zeros_like(x[..., 0]), x[..., 1]], axis=-1)


def to_world_rotation(r) -> np.ndarray:
  """(..., 2, 2) in-plane rotations -> (..., 3, 3) world rotations about the y axis with the
  same action on (x, z): `to_world(r @ v) == to_world_rotation(r) @ to_world(v)`."""
  r = np.asarray(r)
  out = np.zeros(r.shape[:-2] + (3, 3), r.dtype)
  out[..., 0, 0], out[..., 0, 2] = r[..., 0, 0], r[..., 0, 1]
  out[..., 2, 0], out[..., 2, 2] = r[..., 1, 0], r[..., 1, 1]
  out[..., 1, 1] = 1.0
  return out


def mobility(env: PlanarEnv, q, lift) -> np.ndarray:
  """(T, 2, 2) 1/kg, the mass's mobility `Lambda^-1 = I / mass` (q (T, 2), lift unused)."""
  return np.broadcast_to(np.eye(2) / env.mass, (len(q), 2, 2)).copy()


def body_poses(env: PlanarEnv, q):
  """The carriage's pose over joints (T, 2): names, xpos (T, 1, 3), xquat wxyz (T, 1, 4)."""
  q = np.asarray(q, np.float64)
  quat = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), q.shape[:-1] + (1, 4))
  return ["carriage"], to_world(q)[..., None, :], quat


def link_geoms(env: PlanarEnv) -> dict:
  """The carriage's sphere (`sims.links.link_geoms`' format)."""
  return {"carriage": [dict(type="sphere", size=np.array([0.03, 0.0, 0.0]), pos=np.zeros(3),
                            quat=np.array([1.0, 0.0, 0.0, 0.0]),
                            rgba=np.array([0.3, 0.5, 0.8, 1.0]))]}
