"""The simulation stage of an experiment: closed-loop MJX rollouts of learned controllers.

One compiled, vmapped program runs, for the same learned model:
  - B rollouts for the randomized new frames (Fig. 5), with sampled partners;
  - the nominal frames without perturbation, and once per `perturbation.axes`, pushed by a
    pulse along that axis at `perturbation.time` (Fig. 7);
  - the first `perturbation.n_frames` new frame sets pushed the same way, each with its own
    partner and noise key, for the Fig. 7 claim over reproductions (`push_deviations`).
Every lane has the same pytree shapes (one pulse slot, zero force where unperturbed).
The rollouts run as one `sims.rollout_batch` (its input checks included) on any robot, in its
dimension d. Robot link poses for the recording are recomputed from the simulated joint
angles by the robot's `body_poses` (the arms: `sims.links`, MuJoCo C).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

import sims
from sims import lanes, robots
from sims import phase as sims_phase
from experiments import compiling, phase, pipeline
from experiments.config import Config, ConfigError


@dataclasses.dataclass(frozen=True)
class SimResult:
  """What the rollouts gave (numpy). B new-frame rollouts, T control steps.

  Attributes:
    times: (T,) s.
    positions: (B, T, d) executed end-effector paths for the new frames (d: the robot's).
    metrics: `sims.Metrics` (numpy, B leading) of the new-frame rollouts.
    per_step: name -> (B, T) quantities over time (tracking error |x - xbar|, m; the
      command |u|, m/s^2).
    nominal: `sims.Trajectory` (numpy, T leading) of the unperturbed nominal run.
    deviations: pushed axis -> (T, d) x_pushed - x_nominal, m.
    pulses: pushed axis -> (T, d) the perturbation pulse applied in the pushed run, N.
    push_forces: pushed axis -> (T, d) the partner's whole force in the pushed run, N.
    push_positions: pushed axis -> (T, d) the pushed run's path.
    joints: (S, T, nv) joint angles of the logged sample of new-frame rollouts.
    humans: the partners of the B new-frame rollouts (`sims.HumanParams`, B leading).
    push_deviations: pushed axis -> (1 + n, T, d): the nominal run's deviation, then those of
      the n pushed new frame sets from their unpushed runs (`perturbation.n_frames`), m.
    command_t0: (B, d) the commanded acceleration u at t = 0 of the new-frame rollouts.
    forces: (B, T, d) the sensed (fed-back) force of the new-frame rollouts, N.
    push_sensed: pushed axis -> (1 + n, T, d): the same for the sensed (compensated) wrist
      force, N: what the controller sees of the push.
  """

  times: np.ndarray
  positions: np.ndarray
  metrics: sims.Metrics
  per_step: dict
  nominal: object
  deviations: dict
  pulses: dict
  push_forces: dict
  push_positions: dict
  joints: np.ndarray
  humans: object = None
  push_deviations: dict | None = None
  push_sensed: dict | None = None
  command_t0: np.ndarray | None = None
  forces: np.ndarray | None = None

def humans(config: Config, env, key: jax.Array, n_new: int, duration: float, heights=None):
  """Partners of `env`'s dimension d: n_new sampled ones, then the nominal one unpushed and
  pushed per axis.

  The sampled partners follow the learned reference as the demonstrations' partners did:
  with their own plan (`rollout.partner = plan`, `sims.human.partners_following`), whose
  peak height is the reference's own (`heights`, (n_new + 1,) m, index 0 the nominal
  frames'; default `sims.make_human`'s) give or take 1 % of the reach, with the
  demonstrations' timing lag; or carrying along the reference with its force (`reference`).
  """
  pt, d, dtype = config.perturbation, env.dim, env.dtype
  optimal = 1.0 if config.rollout.human == "optimal" else 0.0
  follow = pipeline.partner_follow(config, env)
  base = sims.make_human(duration, dim=d, dtype=dtype)
  if heights is None:
    heights = np.full(n_new + 1, float(base.peak_height))
  lag = config.rollout.partner_lag
  lag = {"lag": (lag[0] / duration, lag[1] / duration)} if lag else {}
  sampled = sims.human.partners_following(
      key, jnp.full(n_new, base.path_start), jnp.full(n_new, base.path_end),
      jnp.asarray(heights[1:], dtype), duration, reach=env.reach, optimal=optimal, dim=d,
      follow=follow, dtype=dtype, **lag)
  zero = lambda shape: jnp.zeros((n_new,) + shape, dtype)  # noqa: E731
  sampled = sampled._replace(pulse_start=zero((1,)), pulse_end=zero((1,)),
                             pulse_force=zero((1, d)))
  centre, half = pt.time * duration, 0.5 * pt.width
  axes = pt.axes if pt.enabled else ()
  h0 = float(heights[0])
  forces = [(0.0,) * d] + [tuple(pt.magnitude if i == a - 1 else 0.0 for i in range(d))
                           for a in axes]
  nominal = [sims.make_human(duration, optimal=optimal, dtype=dtype, peak_height=h0, dim=d,
                             follow=follow, pulses=[(centre - half, centre + half, force)])
             for force in forces]
  stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *nominal)
  return jax.tree.map(lambda a, b: jnp.concatenate([a, b]), sampled, stacked), axes


def run(config: Config, env, origins, rotations, times, gains, key, online=None, *,
        compile_only: bool = False) -> SimResult | None:
  """Rollouts on `env` for frames (1 + B, P, d) / (1 + B, P, d, d) (index 0: nominal; frames
  0 and 1 the start and target) and gains with the same leading axis; see the module
  docstring. The partners carry at `rollout.partner_tempo`, pause and see the target move
  (`experiments.phase.partners`); the rollouts last until the slowest lets go (the metrics
  cover the whole rollout, the views the demonstrations' T steps). `online`: the
  phase-driven controllers (`sims.phase.Online`, 1 + B leading) of `control.phase = hsmm`.
  `compile_only`: compile the rollouts' program for these inputs and return None
  (`experiments.ahead`)."""
  n_new = len(origins) - 1
  duration = float(times[-1])
  heights = sims.human.reference_height(np.asarray(gains.reference), origins[:, 0],
                                        origins[:, 1])
  human, axes = humans(config, env, key, n_new, duration, heights)
  # Lanes: the B new frames, then the nominal frames once per nominal partner, then the
  # first n_push new frames once per pushed axis (their own partner, pulse added, and key).
  n_base = n_new + 1 + len(axes)
  n_push = min(config.perturbation.n_frames, n_new) if axes else 0
  human = jax.tree.map(lambda *xs: jnp.concatenate(xs), human,
                       *[_pushed(config, human, n_push, a, duration) for a in axes])
  base = human
  human = phase.partners(config, human, jax.random.fold_in(key, 11))
  lane = np.concatenate([np.arange(1, n_new + 1), np.zeros(1 + len(axes), int)]
                        + [np.arange(1, n_push + 1)] * len(axes))
  task = pipeline.tasks(origins[lane], rotations[lane], env.dtype)
  g = jax.tree.map(lambda a: np.asarray(a)[lane], gains.controller())
  g = phase.hold_last(g, phase.horizon(times, base, human, config.rollout.control_dt))
  keys = jax.random.split(jax.random.fold_in(key, 1), n_base)
  keys = jnp.concatenate([keys] + [keys[:n_push]] * len(axes))
  options = compiling.compiler_options(config.experiment.fast_compile)
  try:  # the frames were checked (pipeline.check_reach); this is any other input problem
    if online is None:
      res = sims.rollout_batch(env, g, task, human, keys, compiler_options=options,
                               finite_gains=False, compile_only=compile_only)
    else:
      on = dataclasses.replace(online, model=jax.tree.map(lambda a: a[lane], online.model),
                               t0=online.t0[lane])
      res = sims_phase.rollout_batch(env, g, task, human, keys, on, compiler_options=options,
                                     compile_only=compile_only)
  except ValueError as e:
    raise ConfigError(f"rollout: {e}") from None
  if compile_only:
    return None
  # the views over the demonstrations' T steps (the metrics: the whole, longer rollout)
  n_t = len(times)
  traj = jax.tree.map(lambda a: np.asarray(a)[:, :n_t], res.traj)
  ref = (g.reference if online is None else res.online.gains.reference)[:, :n_t]
  return SimResult(**lanes.views(traj, res.metrics, ref, human, n_new=n_new,
                                 axes=axes, n_push=n_push, n_sample=config.record.n_sample))


def _pushed(config: Config, human, n: int, axis: int, duration: float):
  """The first n sampled partners of `human` with the perturbation pulse along `axis` added."""
  pt = config.perturbation
  d, dtype = human.pulse_force.shape[-1], human.pulse_force.dtype
  centre, half = pt.time * duration, 0.5 * pt.width
  force = jnp.zeros(d, dtype).at[axis - 1].set(pt.magnitude)
  h = jax.tree.map(lambda v: v[:n], human)
  return h._replace(pulse_start=jnp.full((n, 1), centre - half, dtype),
                    pulse_end=jnp.full((n, 1), centre + half, dtype),
                    pulse_force=jnp.broadcast_to(force, (n, 1, d)))


def log(config: Config, env, recorder, sim: SimResult, world) -> None:
  """Rollouts (sample in full, all as statistics), perturbations and the robot's links, in
  the world's 3-D (`world`: an `experiments.record.World`)."""
  robot = robots.of(env)
  s = config.record.stride
  t = sim.times[::s]
  metrics = {k: v for k, v in sim.metrics._asdict().items() if k not in ("finite", "ik_ok")}
  recorder.rollouts("rollouts", t, world.vec(sim.positions[:, ::s]), metrics,
                    {k: v[:, ::s] for k, v in sim.per_step.items()}, config.record.n_sample)
  for a in sim.deviations:
    recorder.perturbation(f"push_x{world.axis(a)}", t, world.vec(sim.deviations[a][::s]),
                          world.vec(sim.pulses[a][::s]), world.vec(sim.push_positions[a][::s]))
  if config.record.robot:
    names, xpos, xquat = robot.body_poses(env, sim.nominal.q[::s])
    recorder.robot(t, names, xpos, xquat, robot.link_geoms(env))
