"""The phase-driven controller in the closed loop: `tpgmm_jax.online.phase_step`
as the loop's online controller, and batches of such rollouts.

`Online` is a pytree (the `PhaseModel`'s arrays are leaves; d_max, the observed dims and the
gain options static): `sims.robots.loop.rollout(..., online=Online(...))` calls `init()` once
and `step(state, zeta, t)` at every control step, on the sensed `[x; xd; f]` of the previous
physics step; the gains it returns are held for that control step as the time-driven ones are.
"""

import dataclasses
import functools

import jax

from sims import robots
from sims.robots import loop
from tpgmm_jax import online as online_lib


@functools.partial(jax.tree_util.register_dataclass, data_fields=["model", "t0"],
                   meta_fields=["d_max", "obs_dims", "gain_options"])
@dataclasses.dataclass(frozen=True)
class Online:
  """A phase-driven controller for one rollout (batch: leading B axes on the leaves).

  Attributes:
    model: `tpgmm_jax.online.PhaseModel`. t0: () s, the first control time (the phase's start).
    d_max: static longest state duration, control steps. obs_dims: static observed dims of
    `[t; x; xd; f]` (1..3d). gain_options: static `(name, value)` pairs for
    `tpgmm_jax.impedance_gains` (cov_floor as a tuple, coupling, force_gain_bound, feedforward).
  """

  model: online_lib.PhaseModel
  t0: jax.Array
  d_max: int
  obs_dims: tuple
  gain_options: tuple

  def init(self):
    return online_lib.init_phase(self.model, self.d_max, self.t0)

  def step(self, state, zeta, t):
    return online_lib.phase_step(self.model, state, zeta, t, self.obs_dims,
                                 **dict(self.gain_options))


@functools.lru_cache(maxsize=8)
def _batched(robot, options: tuple):
  fn = jax.vmap(lambda env, g, task, h, k, o: loop.rollout(robot, env, g, task, h, k,
                                                          online=o),
                in_axes=(None, 0, 0, 0, 0, 0))
  return jax.jit(fn, compiler_options=dict(options) or None)


def rollout_batch(env, gains, tasks, humans, keys, online: Online, *,
                  compiler_options: dict | None = None,
                  compile_only: bool = False) -> loop.RolloutResult | None:
  """B phase-driven rollouts (`jit(vmap(loop.rollout(..., online=...)))`), after the batch
  checks of `sims.rollout_batch`.

  Args:
    gains: ImpedanceGains (B, T, ...): T and the start (`reference[:, 0]`) only.
    tasks, humans, keys, compile_only: as `sims.rollout_batch`. online: `Online` with
    B-leading leaves.

  Returns:
    RolloutResult (B leading) with its `online` record (`loop.OnlineRecord`, (B, T) leading);
    None with `compile_only`.
  """
  robot = robots.of(env)
  loop.check_batch(env, gains, tasks, humans, keys, finite_gains=False)
  robot.check_tasks(env, tasks)
  options = tuple(sorted((compiler_options or {}).items()))
  fn = _batched(robot, options)
  if compile_only:
    fn.lower(env, gains, tasks, humans, keys, online).compile()
    return None
  return fn(env, gains, tasks, humans, keys, online)
