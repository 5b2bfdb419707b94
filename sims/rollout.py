"""Closed-loop rollouts of the cooperative transport on any robot (`sims.robots`): learned
impedance (Eq. (5)) -> the robot's OSC (Eq. (2)) -> MJX physics, with the simulated partner.

`rollout` is one pure function of one rollout (`sims.robots.loop.rollout` on the env's
robot); `rollout_batch` checks a batch's inputs (before tracing) and runs `jit(vmap(rollout))`.
"""

import functools

import jax

from sims import robots
from sims.robots import loop
from sims.robots.loop import (FAST_COMPILE, Metrics, RolloutResult, Sample,  # noqa: F401
                              Trajectory, check_gains, safe_norm, summarize, valid)


def rollout(env, gains, task, human, key, q0=None) -> RolloutResult:
  """One closed-loop rollout on `env`'s robot (`sims.robots.loop.rollout`).

  Args:
    env: a robot's env. gains: ImpedanceGains (d = env.dim) with a T axis. task: one
    `sims.Task` ((d,), (d, d) fields). human: one HumanParams ((M, d) pulses). key: PRNG key.
    q0: (nv,) initial joints (default: the robot's start at `gains.reference[0, :d]`).

  Returns:
    RolloutResult with Trajectory (T, ...) and Metrics ().
  """
  return loop.rollout(robots.of(env), env, gains, task, human, key, q0)


@functools.lru_cache(maxsize=16)
def _batched(robot, gains_axis, options: tuple):
  fn = jax.vmap(lambda env, g, task, h, k: loop.rollout(robot, env, g, task, h, k),
                in_axes=(None, gains_axis, 0, 0, 0))
  return jax.jit(fn, compiler_options=dict(options) or None)


def rollout_batch(env, gains, tasks, humans, keys, *, compiler_options: dict | None = None,
                  finite_gains: bool = True, compile_only: bool = False) -> RolloutResult | None:
  """B rollouts at once: `jit(vmap(rollout))`, after checking every input's values.

  Args:
    gains: shared (T, ...) fields, or one controller per rollout (B, T, ...).
    tasks: `sims.Task` with (B, d) / (B, d, d) fields (e.g. `sims.sample_tasks`).
    humans: HumanParams with a leading B axis, (B, M, d) pulses.
    keys: (B, 2) PRNG keys (`jax.random.split(key, B)`).
    compiler_options: XLA options for the compile (e.g. `sims.FAST_COMPILE` for tests).
    finite_gains: require finite gains. False lets a controller whose Riccati solve failed
      (NaN gains, `tg.impedance_gains`) run: its rollout goes unstable and is flagged.
    compile_only: compile the program for these inputs' shapes (into jax's caches, where a
      later call with the same shapes finds it) and return None, without running it.

  Returns:
    RolloutResult with a leading B axis (None with `compile_only`).

  Raises:
    ValueError: wrong shapes, non-finite values or frames out of reach, before tracing.
  """
  robot = robots.of(env)
  _, axis = loop.check_batch(env, gains, tasks, humans, keys, finite_gains)
  robot.check_tasks(env, tasks)
  options = tuple(sorted((compiler_options or {}).items()))
  fn = _batched(robot, axis, options)
  if compile_only:
    fn.lower(env, gains, tasks, humans, keys).compile()
    return None
  return fn(env, gains, tasks, humans, keys)
