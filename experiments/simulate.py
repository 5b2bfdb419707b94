"""The simulation stage of an experiment: closed-loop MJX rollouts of learned controllers.

One compiled, vmapped program runs, for the same learned model:
  - B rollouts for the randomized new frames (Fig. 5), with sampled partners;
  - the nominal frames without perturbation, and once per `perturbation.axes`, pushed by a
    pulse along that axis at `perturbation.time` (Fig. 7).
Every lane has the same pytree shapes (one pulse slot, zero force where unperturbed).
Robot link poses for the recording are recomputed from the simulated joint angles with
MuJoCo C (`mj_kinematics` on the same model; the same xpos / xquat MJX has).
"""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import experiments
import sims
from sims import model as sim_model
from experiments.config import Config, ConfigError


@dataclasses.dataclass(frozen=True)
class SimResult:
  """What the rollouts gave (numpy). B new-frame rollouts, T control steps.

  Attributes:
    times: (T,) s.
    positions: (B, T, 3) executed end-effector paths for the new frames.
    metrics: name -> (B,) per-rollout metrics of `sims.Metrics` (finite: bool).
    per_step: name -> (B, T) quantities over time (tracking error |x - xbar|, m).
    nominal: `sims.Trajectory` (numpy, T leading) of the unperturbed nominal run.
    deviations: pushed axis -> (T, 3) x_pushed - x_nominal, m.
    push_forces: pushed axis -> (T, 3) the partner's force in the pushed run, N.
    push_positions: pushed axis -> (T, 3) the pushed run's path.
    joints: (S, T, nv) joint angles of the logged sample of new-frame rollouts.
    humans: the partners of the B new-frame rollouts (`sims.HumanParams`, B leading).
  """

  times: np.ndarray
  positions: np.ndarray
  metrics: dict
  per_step: dict
  nominal: object
  deviations: dict
  push_forces: dict
  push_positions: dict
  joints: np.ndarray
  humans: object = None


def make_env(config: Config) -> sims.Env:
  """The simulated robot and loop rates of the config."""
  ro = config.rollout
  try:
    return sims.make_env(ro.robot, physics_dt=ro.physics_dt, control_dt=ro.control_dt,
                         osc=sims.OSCConfig(shape_inertia=ro.inertia_shaping),
                         noise_std=ro.force_noise, checkpoint=False,
                         force_feedback=ro.force_feedback,
                         dtype=jnp.dtype(config.experiment.dtype))
  except ValueError as e:
    raise ConfigError(f"rollout: {e}") from None


def tasks(origins: np.ndarray, rotations: np.ndarray, dtype) -> sims.Task:
  """Start/target frames (B, 2, 3), (B, 2, 3, 3) -> a batched `sims.Task`."""
  f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
  return sims.Task(f(origins[:, 0]), f(rotations[:, 0]), f(origins[:, 1]), f(rotations[:, 1]))


def humans(config: Config, key: jax.Array, n_new: int, duration: float, dtype, heights=None,
           reach: float = 1.0):
  """Partners: n_new sampled ones, then the nominal one unpushed and pushed per axis.

  The sampled partners follow the learned reference as the demonstrations' partners
  followed the teacher (`sims.human.partners_following`): their plan's peak height is the
  reference's own (`heights`, (n_new + 1,) m, index 0 the nominal frames'; default
  `sims.make_human`'s) give or take 1 % of the reach, with the demonstrations' timing lag.
  """
  pt = config.perturbation
  optimal = 1.0 if config.rollout.human == "optimal" else 0.0
  base = sims.make_human(duration, dtype=dtype)
  if heights is None:
    heights = np.full(n_new + 1, float(base.peak_height))
  sampled = sims.human.partners_following(
      key, jnp.full(n_new, base.path_start), jnp.full(n_new, base.path_end),
      jnp.asarray(heights[1:], dtype), duration, reach=reach, optimal=optimal, dtype=dtype)
  zero = lambda a, shape: jnp.zeros((n_new,) + shape, dtype)  # noqa: E731
  sampled = sampled._replace(pulse_start=zero(0, (1,)), pulse_end=zero(0, (1,)),
                             pulse_force=zero(0, (1, 3)))
  centre, half = pt.time * duration, 0.5 * pt.width
  axes = pt.axes if pt.enabled else ()
  h0 = float(heights[0])
  nominal = [sims.make_human(duration, optimal=optimal, dtype=dtype, peak_height=h0,
                             pulses=[(centre - half, centre + half, (0.0, 0.0, 0.0))])]
  for a in axes:
    force = tuple(pt.magnitude if i == a - 1 else 0.0 for i in range(3))
    nominal.append(sims.make_human(duration, optimal=optimal, dtype=dtype, peak_height=h0,
                                   pulses=[(centre - half, centre + half, force)]))
  stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *nominal)
  return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), sampled, stacked), axes


def _rollouts(env, gains, task, human, keys):
  return jax.vmap(sims.rollout, in_axes=(None, 0, 0, 0, 0))(env, gains, task, human, keys)


def run(config: Config, demos, origins, rotations, times, gains, key, progress) -> SimResult:
  """Rollouts for frames (1 + B, 2, 3) / (1 + B, 2, 3, 3) (index 0: nominal) and gains with
  the same leading axis; see the module docstring."""
  del demos, progress
  env = make_env(config)
  dtype = jnp.dtype(config.experiment.dtype)
  n_new = len(origins) - 1
  duration = float(times[-1])
  heights = sims.human.reference_height(np.asarray(gains.reference), origins[:, 0],
                                       origins[:, 1])
  human, axes = humans(config, key, n_new, duration, dtype, heights, env.sm.reach)
  # Lanes: the B new frames, then the nominal frames once per nominal partner.
  lane = np.concatenate([np.arange(1, n_new + 1), np.zeros(1 + len(axes), int)])
  task = tasks(origins[lane], rotations[lane], dtype)
  try:
    sims.check_task(env.sm, task)
  except ValueError as e:
    raise ConfigError(f"rollout.frame_jitter: new frames out of the robot's reach ({e})") from None
  g = jax.tree.map(lambda a: a[lane], gains)
  g = g._replace(riccati=None, converged=None)
  keys = jax.random.split(jax.random.fold_in(key, 1), len(lane))
  res = experiments.jit(_rollouts, fast_compile=config.experiment.fast_compile)(
      env, g, task, human, keys)
  traj = jax.tree.map(np.asarray, res.traj)
  metrics = {k: np.asarray(v)[:n_new] for k, v in res.metrics._asdict().items()}
  ref = np.asarray(g.reference)
  track = np.linalg.norm(traj.x - ref[..., :3], axis=-1)
  nominal = jax.tree.map(lambda a: a[n_new], traj)
  dev, force, pos = {}, {}, {}
  for i, a in enumerate(axes):
    pushed = jax.tree.map(lambda arr: arr[n_new + 1 + i], traj)
    dev[a], force[a], pos[a] = pushed.x - nominal.x, pushed.f_human, pushed.x
  n_sample = min(config.record.n_sample, n_new)
  return SimResult(times=np.asarray(traj.time[0]), positions=traj.x[:n_new], metrics=metrics,
                   per_step={"tracking_error": track[:n_new]}, nominal=nominal,
                   deviations=dev, push_forces=force, push_positions=pos,
                   joints=traj.q[:n_sample],
                   humans=jax.tree.map(lambda a: np.asarray(a)[:n_new], human))


@functools.lru_cache(maxsize=2)
def _mj_model(name: str) -> mujoco.MjModel:
  return sim_model.load_mj_model(name)


def body_poses(robot: str, joints: np.ndarray):
  """Link poses along a trajectory of joint angles (T, nv), by MuJoCo C forward kinematics.

  Returns:
    names (NB,), positions (T, NB, 3), quaternions (T, NB, 4) wxyz, world body excluded.
  """
  m = _mj_model(robot)
  d = mujoco.MjData(m)
  nb = m.nbody - 1
  xpos, xquat = np.zeros((len(joints), nb, 3)), np.zeros((len(joints), nb, 4))
  for t, q in enumerate(np.asarray(joints, np.float64)):
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    xpos[t], xquat[t] = d.xpos[1:], d.xquat[1:]
  names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, i) or f"body_{i}"
           for i in range(1, m.nbody)]
  return names, xpos, xquat


def link_geoms(robot: str) -> dict[str, list[dict]]:
  """The model's geoms per body name: type (capsule / cylinder / sphere / box), MuJoCo size,
  position and wxyz quaternion in the body frame, rgba. Bodies without geoms are left out."""
  m = _mj_model(robot)
  kinds = {int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
           int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
           int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere", int(mujoco.mjtGeom.mjGEOM_BOX): "box"}
  out: dict[str, list[dict]] = {}
  for g in range(m.ngeom):
    kind, body = kinds.get(int(m.geom_type[g])), int(m.geom_bodyid[g])
    if kind is None or body == 0:
      continue
    name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, body) or f"body_{body}"
    out.setdefault(name, []).append(dict(
        type=kind, size=np.array(m.geom_size[g]), pos=np.array(m.geom_pos[g]),
        quat=np.array(m.geom_quat[g]), rgba=np.array(m.geom_rgba[g])))
  return out


def log(config: Config, recorder, sim: SimResult) -> None:
  """Rollouts (sample in full, all as statistics), perturbations and the robot's links."""
  s = config.record.stride
  t = sim.times[::s]
  metrics = {k: v for k, v in sim.metrics.items() if k != "finite"}
  recorder.rollouts("rollouts", t, sim.positions[:, ::s], metrics,
                    {k: v[:, ::s] for k, v in sim.per_step.items()}, config.record.n_sample)
  for a in sim.deviations:
    recorder.perturbation(f"push_x{a}", t, sim.deviations[a][::s], sim.push_forces[a][::s],
                          sim.push_positions[a][::s])
  if config.record.robot:
    names, xpos, xquat = body_poses(config.rollout.robot, sim.nominal.q[::s])
    recorder.robot(t, names, xpos, xquat, link_geoms(config.rollout.robot))
