"""The arms (the 7-DOF WAM, `assets/wam7.xml`, and the 3-joint test arm, `assets/arm3.xml`):
one robot, two MJCF models, behind the interface of `sims.robots`.

Its physics step: the loaded model at t (`sims.interaction.sense`: the lifted share of the
plank), the end-effector state and the compensated wrist force (`Env.wrist_force`),
Eq. (5), the OSC of Eq. (2) with the orientation hold and the shared load's gravity
(`sims.control.osc_torque`), the partner at the handle (`sims.interaction.partner`), a
push at the grip, and MJX physics with the wrist reading (`sims.interaction.advance`).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from sims import chain, control, human as human_lib, ik, interaction, links, sensing
from sims import tasks as tasks_lib
from sims import env as env_lib
from sims.control import OSCConfig
from sims.env import Env
from sims.model import make_data
from sims.robots.loop import Sample, State, Step

NAMES = ("wam", "arm3")
TEACHER = True  # the simulated teacher (`sims.demos`) demonstrates on it
PARTNER = "plan"  # the default rollout partner: carries along a plan of their own, as the
# simulated teacher's partner did (`sims.human.partners_following`)


def make_env(name: str = "arm3", *, shape_inertia: bool = True, **kwargs) -> Env:
  """`sims.env.make_env(name, osc=OSCConfig(shape_inertia=...), **kwargs)`: the arm's env."""
  return env_lib.make_env(name, osc=OSCConfig(shape_inertia=shape_inertia), **kwargs)


def initial_pose(env: Env, x) -> jax.Array:
  """(nv,) joints putting the end-effector at x (3,) (`sims.ik.solve_ik` from home)."""
  return ik.solve_ik(env.sm, x, iters=env.ik_iters)[0]


def start(env: Env, gains, task, human, q0=None):
  """(the initial `State` at rest at q0 (default: IK to `gains.reference[0, :3]` from the
  home pose), the IK residual (), the orientation held (3, 3): the step's constant)."""
  sm = env.sm
  dtype = env.dtype
  ik_err = jnp.zeros((), dtype)
  if q0 is None:
    q0, ik_err = ik.solve_ik(sm, gains.reference[0, :3], iters=env.ik_iters)
  # The grip needs the two sites' positions only (`sims.chain`); the first physics step
  # senses the state in full (its position and velocity stages set every derived field).
  d0 = make_data(sm, q0)
  handle, ee = (chain.site_pose(sm, d0.qpos, s).x for s in (sm.handle_site, sm.ee_site))
  zeros3 = jnp.zeros(3, dtype)
  grip0 = (handle, handle - ee)
  reading0 = sensing.WristReading(zeros3, zeros3, zeros3, zeros3, zeros3)
  return State(d0, reading0, grip0), ik_err, ik.home_orientation(sm, dtype)


def physics_step(env: Env, s: State, rot_des, g, t, task, human, f_b, key) -> Step:
  """One physics step of the arm under the gains g held for this control step (module
  docstring); rot_des (3, 3): the orientation held; f_b (3,): model (b)'s integrated force."""
  st = interaction.sense(env, human, t, s.d)
  ee = st.ee
  f_meas = env.wrist_force(s.reading)
  zeta = jnp.concatenate([ee.x, ee.xd, f_meas])
  u = control.impedance_command(g, zeta)
  trq = control.osc_torque(st.sm, env.osc, st.d, ee, u, f_meas,
                           rot_des, torque=s.reading.torque,
                           gravity=interaction.gravity_torque(st), hold=1.0 - st.lift)
  f_h, grip = interaction.partner(st, human, t, s.grip, task.target_pos, f_b, g.reference)
  push = human_lib.push_force(human, t)
  out = interaction.advance(env, st, trq.tau, interaction.handle_wrench(st, f_h, push), key)
  sample = Sample(ee.x, ee.xd, f_meas, s.reading.raw_force, st.d.qpos, trq.tau, u, f_h + push)
  return Step(State(out.d, out.reading, grip), sample, zeta, trq.saturated, out.good)


def check_tasks(env: Env, tasks) -> None:
  """Frames within the arm's reach (`sims.tasks.check_task`), before tracing."""
  tasks_lib.check_task(env.sm, tasks)


def reachable(env: Env, points) -> np.ndarray:
  """(...,) bool: points (..., 3) the arm can reach (`sims.tasks.reachable`)."""
  return tasks_lib.reachable(env.sm, points)


def to_world(x):
  """(..., 3) task-space vectors in the world (the arms' task space is the world's)."""
  return np.asarray(x)


def to_world_rotation(r):
  """(..., 3, 3) task-space rotations in the world (the same)."""
  return np.asarray(r)


def body_poses(env: Env, q):
  """`sims.links.body_poses` of joints (T, nv): names, xpos (T, nb, 3), xquat (T, nb, 4)."""
  return links.body_poses(env.sm.name, q)


def link_geoms(env: Env) -> dict:
  """`sims.links.link_geoms` of the arm."""
  return links.link_geoms(env.sm.name)


def mobility(env: Env, q, lift) -> np.ndarray:
  """(T, 3, 3) 1/kg, `sims.links.mobility` along joints q (T, nv) with the lift (T,)."""
  return links.mobility(env.sm.name, q, lift, env.sm.object_mass)


def sizes(env: Env) -> dict:
  """The sizes a run reports: none (the arm's are its MJCF's)."""
  return {}


def adapt(env: Env, data, *, mass: float = 0.0, force_limit: float = 0.0,
          speed_limit: float = 0.0) -> Env:
  """The arm for demonstrations `data` (N, T, 10): its mass and torque limits are its
  MJCF's (`mass`, `force_limit` other than 0 are refused); `speed_limit` (rad/s, 0: keep
  `env.vel_limit`) is the joint speed beyond which a rollout counts as unstable."""
  for name, value in (("mass", mass), ("force_limit", force_limit)):
    if value:
      raise ValueError(f"rollout.{name}: robot {env.sm.name!r} takes its {name} from its MJCF "
                       f"(the key sizes the planar robot)")
  return dataclasses.replace(env, vel_limit=float(speed_limit)) if speed_limit else env
