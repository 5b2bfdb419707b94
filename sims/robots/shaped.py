"""An arm's task-space plant, Eq. (16) `xdd = u + f`: the closed loop that inertia shaping
makes of the arm's operational-space controller, without the arm (no MJX).

The arm's OSC with inertia shaping (`sims.control.osc_torque`) gives its end-effector
`xdd = u + f` with the orientation held (within about 3 % on the WAM, docs/closed_loop.md).
This robot is that equation with the arm's partner (`sims.human.handle_force`, at the handle
held at the arm's fixed offset from the end-effector) and the arm's force timing (the
controller sees the force of the previous physics step, `sims.robots.loop`). Integrated by
semi-implicit Euler at the arm's physics step:

    f_t = n n^T partner(t, x_t + o, xd_t) + push(t),   u_t = Eq. (5)([x_t; xd_t; f_{t-1} + noise]),
    xd_{t+1} = xd_t + dt (u_t + f_t),                  x_{t+1} = x_t + dt xd_{t+1},

with n = o / |o| the plank's axis. While the partner carries, the arm's orientation hold is
faded out (`sims.control`: the WAM's wrist cannot hold a 1 m lever): the plank pivots at the
grip, a two-force member, so only the partner's force along it reaches the end-effector;
across it the partner turns the plank (the WAM's wrist reads 0.06-0.08 N RMS across, 2.6 N
along, on the `tune` task). The partner's effort is that transmitted force.

What it leaves out: the arm's joint limits and torque saturation, the residual of the
shaping (the wrist's mass between sensor and grip, the OSC's orientation coupling), the
payload compensation's error, the plank's own rotation and the orientation hold's share
while it fades in and out (the grasp's and the release's ramps). It is a few hundred times cheaper per step than the MJX arm
and its rollouts have the same metrics, so `experiments.tune` can take the gradient on it
and check each step on the arm (`tune.gradient = "shaped"`).
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from sims import control, human as human_lib
from sims.robots.loop import Sample, State, Step

NAMES = ()  # not a robot of the configs: built from an arm's env (`from_arm`)
TEACHER = False
PARTNER = "plan"


class PlantData:
  """The plant's state in the place of `mjx.Data`: qpos = x (3,), qvel = xd (3,) (the loop
  reads `qpos`, `qvel` and calls `replace`)."""

  def __init__(self, qpos, qvel):
    self.qpos, self.qvel = qpos, qvel

  def replace(self, **kw) -> "PlantData":
    return PlantData(kw.get("qpos", self.qpos), kw.get("qvel", self.qvel))


jax.tree_util.register_pytree_node(PlantData, lambda p: ((p.qpos, p.qvel), None),
                                   lambda _, c: PlantData(*c))


@functools.partial(jax.tree_util.register_dataclass, data_fields=[],
                   meta_fields=["physics_dt", "n_sub", "control_dt", "noise_std", "vel_limit",
                                "checkpoint", "offset", "keep_orientation", "reach",
                                "dtype_name"])
@dataclasses.dataclass(frozen=True)
class ShapedEnv:
  """The plant of an arm (`from_arm`).

  Attributes:
    physics_dt, control_dt: s (control_dt = n_sub physics_dt), the arm's. noise_std: N, the
    wrist sensor's noise. vel_limit: m/s, end-effector speed beyond which a rollout counts
    as unstable. checkpoint: rematerialize each control step in reverse mode. offset: (3,)
    m, the handle's offset from the end-effector (world frame, orientation held).
    keep_orientation: the arm holds its orientation (`human.partner_goal`). reach: m, the
    arm's (the partner's height error scales with it). dtype_name: the float type.
  """

  physics_dt: float
  n_sub: int
  control_dt: float
  noise_std: float
  vel_limit: float
  checkpoint: bool
  offset: tuple
  keep_orientation: bool
  reach: float
  dtype_name: str

  dim = 3
  ik_tol = 0.0  # no initial-pose IK: the plant starts at the reference

  @property
  def dtype(self):
    return jnp.dtype(self.dtype_name)


def handle_offset(sm) -> np.ndarray:
  """(3,) m, the handle's offset from the end-effector in the world with the end-effector at
  the home orientation (`SimModel.home_rot`), from the MuJoCo C model's site constants."""
  ee, handle = sm.sites[sm.ee_site], sm.sites[sm.handle_site]
  if ee.body != handle.body:
    raise ValueError("model: expected the sites 'ee' and 'handle' on one body")
  body_rot = np.reshape(sm.home_rot, (3, 3)) @ np.reshape(ee.rotation, (3, 3)).T
  return body_rot @ (np.asarray(handle.offset) - np.asarray(ee.offset))


def from_arm(env, *, vel_limit: float = 10.0, checkpoint: bool | None = None) -> ShapedEnv:
  """The task-space plant of an arm's env (`sims.env.Env`): its rates, sensor noise, handle
  offset and reach; `checkpoint` None keeps the arm's.

  Raises:
    ValueError: an arm without inertia shaping (its closed loop is not Eq. (16)), or one
      that feeds back the tared force (the object's inertia in f).
  """
  if not env.osc.shape_inertia:
    raise ValueError("rollout.inertia_shaping: the task-space plant is Eq. (16), which only "
                     "the shaped OSC realizes; expected true")
  if env.force_feedback != "compensated":
    raise ValueError("rollout.force_feedback: the task-space plant feeds back the partner's "
                     "force alone; expected 'compensated'")
  return ShapedEnv(float(env.physics_dt), int(env.n_sub), float(env.control_dt),
                   float(env.noise_std), float(vel_limit),
                   env.checkpoint if checkpoint is None else bool(checkpoint),
                   tuple(float(v) for v in handle_offset(env.sm)),
                   bool(env.sm.hold_orientation), float(env.reach), jnp.dtype(env.dtype).name)


def initial_pose(env: ShapedEnv, x) -> jax.Array:
  """(3,) the plant's 'joints' at x (3,): x itself."""
  return jnp.asarray(x)


def start(env: ShapedEnv, gains, task, human, q0=None):
  """(the initial `State`: at rest at q0 (3,), default `gains.reference[0, :3]`, the grip at
  its handle; IK residual 0; no constant)."""
  dtype = env.dtype
  x0 = jnp.asarray(gains.reference[0, :3] if q0 is None else q0, dtype)
  zeros = jnp.zeros(3, dtype)
  offset = jnp.asarray(env.offset, dtype)
  return (State(PlantData(x0, zeros), zeros, (x0 + offset, offset)), jnp.zeros((), dtype),
          None)


def physics_step(env: ShapedEnv, s: State, const, g, t, task, human, f_b, key) -> Step:
  """One physics step (module docstring): Eq. (5) on the state and the last force sample,
  the partner at the handle, the push at the grip, `xdd = u + f`."""
  dt = jnp.asarray(env.physics_dt, env.dtype)
  x, xd = s.d.qpos, s.d.qvel
  zeta = jnp.concatenate([x, xd, s.reading])
  u = control.impedance_command(g, zeta)
  p_h = x + jnp.asarray(env.offset, x.dtype)
  f_h, grip = human_lib.handle_force(human, t, s.grip, p_h, xd, x, task.target_pos, f_b,
                                     g.reference, keep_orientation=env.keep_orientation)
  n = np.asarray(env.offset) / np.linalg.norm(env.offset)  # the plank's axis (a constant)
  f = n * jnp.dot(n, f_h) + human_lib.push_force(human, t)
  xd_new = xd + dt * (u + f)
  d_new = PlantData(x + dt * xd_new, xd_new)
  reading = f
  if env.noise_std > 0:
    reading = f + env.noise_std * jax.random.normal(key, (3,), env.dtype)
  good = (jnp.all(jnp.isfinite(d_new.qpos)) & jnp.all(jnp.isfinite(d_new.qvel))
          & (jnp.sqrt(jnp.sum(xd_new * xd_new)) < env.vel_limit))
  sample = Sample(x, xd, s.reading, s.reading, x, u, u, f)
  return Step(State(d_new, reading, grip), sample, zeta, jnp.asarray(False), good)


def check_tasks(env: ShapedEnv, tasks) -> None:
  """No reach limit (the arm's frames are checked on the arm)."""


def reachable(env: ShapedEnv, points) -> np.ndarray:
  """(...,) bool: every point (..., 3)."""
  return np.ones(np.shape(points)[:-1], bool)


def to_world(x) -> np.ndarray:
  """(..., 3) task space is the world's."""
  return np.asarray(x)


def to_world_rotation(r) -> np.ndarray:
  """(..., 3, 3) the same."""
  return np.asarray(r)


def mobility(env: ShapedEnv, q, lift) -> np.ndarray:
  """(T, 3, 3) 1/kg: the shaped unit mass, `I`."""
  return np.broadcast_to(np.eye(3), (len(q), 3, 3)).copy()


def body_poses(env: ShapedEnv, q):
  """The end-effector point's pose over 'joints' (T, 3): names, xpos (T, 1, 3), xquat."""
  q = np.asarray(q, np.float64)
  return ["ee"], q[..., None, :], np.broadcast_to(np.array([1.0, 0, 0, 0]),
                                                  q.shape[:-1] + (1, 4))


def link_geoms(env: ShapedEnv) -> dict:
  """A sphere at the end-effector (`sims.links.link_geoms`' format)."""
  return {"ee": [dict(type="sphere", size=np.array([0.03, 0.0, 0.0]), pos=np.zeros(3),
                      quat=np.array([1.0, 0.0, 0.0, 0.0]), rgba=np.array([0.3, 0.5, 0.8, 1.0]))]}


def sizes(env: ShapedEnv) -> dict:
  """The sizes a run reports: none."""
  return {}


def adapt(env: ShapedEnv, data, **kwargs) -> ShapedEnv:
  """Not sized by demonstrations: built from an arm (`from_arm`)."""
  raise ValueError("robot: the task-space plant is built from an arm's env (from_arm)")
