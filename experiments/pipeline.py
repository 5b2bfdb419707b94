"""The steps every experiment kind shares: one pipeline, the kinds are its peers.

As brax's `acting.py` serves every agent the same unroll and evaluator, this module serves
`reproduce`, `sweep` and `tune` the same steps, and no kind imports another:

  resolve(config) -> Context           the config turned into objects once: env, keys
  demonstrations(ctx)                  the simulated teacher or an .npz (`experiments.data`),
                                       checked (D = 10), or those saved with a model
  learn(config, demos, key)            TP-GMM by EM (Section IV), or the saved one (model.path)
  control_times(demos, control_dt)     (T,) control instants over the demonstrations' span
  new_frames(key, ...)                 nominal and B randomized start/target frames in reach
  cost_matrix(r, ratio, shape)         R = blockdiag(R^u, R^v), Eq. (18)
  Evaluator                            frames and R -> gains (Eqs. 6-8, 10-15, 18-22) ->
                                       one closed-loop rollout -> its metrics
  sample_partners(config, key, ...)    B sampled partners and noise keys
  check_components / check_reach / check_devices: the input checks, `ConfigError`s.

A kind's `run(ctx, out_dir, recorder, progress)` gets the `Context` built at the entry point
(`experiments.api.run`) and passes its objects down; nothing here rebuilds the env or the keys.
The Evaluator needs the control times, which the demonstrations give: each kind builds it
once, from the Context's env, right after loading them (`Evaluator.from_config(config,
times, ctx.env)`).
"""

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import sims
import tpgmm_jax as tg
from sims import robots
from tpgmm_jax.frames import task_frames
from experiments import data as data_lib
from experiments import compiling, objective, saved, sharding
from experiments.config import KINDS, Config, ConfigError
from experiments.frames import check_reach, frame_poses, new_frames, tasks  # noqa: F401

KEY_NAMES = ("demos", "init", "frames", "rollouts")
# Metrics per rollout, in the sweep csv's column order (objective first; then `sims.Metrics`).
METRICS = ("objective", "placement_error", "tracking_error", "robot_effort", "human_effort",
           "peak_force", "saturation", "ik_error")


def keys(seed: int) -> dict[str, jax.Array]:
  """Independent PRNG keys of the experiment's random draws (`KEY_NAMES`), all from one seed."""
  root = jax.random.PRNGKey(seed)
  return {n: jax.random.fold_in(root, i) for i, n in enumerate(KEY_NAMES)}


def make_env(config: Config):
  """The simulated robot and loop rates of the config (`rollout.*`, `experiment.dtype`): the
  only place a robot is named (`sims.robots.make_env`); a key the robot does not take is a
  one-line ConfigError naming the key and the robot."""
  ro = config.rollout
  try:
    env = robots.make_env(ro.robot, physics_dt=ro.physics_dt, control_dt=ro.control_dt,
                          shape_inertia=ro.inertia_shaping, noise_std=ro.force_noise,
                          checkpoint=False, force_feedback=ro.force_feedback,
                          object_mass=ro.object_mass or None, payload_error=ro.payload_error,
                          dtype=jnp.dtype(config.experiment.dtype))
  except ValueError as e:
    raise ConfigError(f"rollout.{e}") from None
  check_dims(config, env)
  return env


def check_dims(config: Config, env) -> None:
  """The keys that count axes against the robot's d: control.shape, sweep.shapes,
  perturbation.axes; and a partner lag only where the partner has a plan to lag."""
  d, robot = env.dim, config.rollout.robot
  names = ", ".join(f"x{i + 1}" for i in range(d))
  read = KINDS[config.experiment.kind].sections
  shapes = [("control.shape", config.control.shape)] + [
      (f"sweep.shapes[{i}]", sh) for i, sh in enumerate(config.sweep.shapes) if "sweep" in read]
  for key, shape in shapes:
    if len(shape) != d:
      raise ConfigError(f"{key}: robot {robot!r} has {d} axes ({names}): expected {d} values, "
                        f"got {len(shape)}")
  bad = [a for a in config.perturbation.axes if a > d]
  if config.perturbation.enabled and bad and "perturbation" in read:
    raise ConfigError(f"perturbation.axes: robot {robot!r} has axes 1..{d} ({names}; x{d} "
                      f"vertical), got {bad[0]}")
  if config.rollout.partner_lag and partner_follow(config, env):
    raise ConfigError("rollout.partner_lag: the partner carrying along the reference "
                      "(rollout.partner = reference) has no plan of their own to lag")


def partner_follow(config: Config, env) -> float:
  """`HumanParams.follow` of the config's partner: 1 carries along the reference, 0 its own
  plan (`rollout.partner`; auto: the robot's `PARTNER`)."""
  kind = config.rollout.partner
  if kind == "auto":
    kind = robots.of(env).PARTNER
  return 1.0 if kind == "reference" else 0.0


def adapt_env(config: Config, env, demos: data_lib.Demos):
  """The run's env sized for its demonstrations (`rollout.mass`, `force_limit`,
  `speed_limit`; 0 = derived from them, the robot's `adapt`)."""
  ro = config.rollout
  try:
    return robots.of(env).adapt(env, demos.data, mass=ro.mass, force_limit=ro.force_limit,
                                speed_limit=ro.speed_limit)
  except ValueError as e:
    raise ConfigError(str(e)) from None


@dataclasses.dataclass(frozen=True)
class Context:
  """A config resolved, once, into what a run uses.

  Attributes:
    config: the validated Config. env: its `sims.Env` (built once: `build_model` ->
    `mjx.put_model`). keys: name -> PRNG key (`KEY_NAMES`).
  """

  config: Config
  env: sims.Env
  keys: dict

  @property
  def dtype(self):
    return jnp.dtype(self.config.experiment.dtype)


def resolve(config: Config) -> Context:
  """The Context of a config: the env and the keys, built here and nowhere else."""
  return Context(config=config, env=make_env(config), keys=keys(config.experiment.seed))


# ----------------------------------------------------------------------------------------------
# Checks (ConfigError, before anything is traced).


def check_demos(demos: data_lib.Demos, env) -> data_lib.Demos:
  """Demonstrations of the robot's task space: D = 1 + 3 d (`[t; x; xd; f]` in d-D)."""
  d = env.dim
  if demos.data.shape[-1] != 1 + 3 * d:
    raise ConfigError(f"demos.path: robot {type(env).__name__} ({d}-D) needs D = {1 + 3 * d} "
                      f"([t; x; xd; f] in {d}-D), got D = {demos.data.shape[-1]}")
  return demos


def check_components(k: int, demos: data_lib.Demos, key: str = "model.n_components") -> None:
  """K <= N T: EM needs at least one datapoint per component."""
  n, t, _ = demos.data.shape
  if k > n * t:
    raise ConfigError(f"{key}: expected K <= N T = {n * t} datapoints, got {k}")


def check_devices(n_devices: int, key: str) -> int:
  """The number of devices `n_devices` (0: all) means; ConfigError naming `key` if too many."""
  try:
    return len(sharding.devices(n_devices))
  except ValueError as e:
    raise ConfigError(f"{key}: {e}") from None


# ----------------------------------------------------------------------------------------------
# Demonstrations and learning.


def demonstrations(ctx: Context) -> data_lib.Demos:
  """The config's demonstrations (those saved with the model when `model.path` is set)."""
  if ctx.config.model.path:
    return check_demos(saved.load(ctx.config.model.path).demos, ctx.env)
  return check_demos(data_lib.load_demos(ctx.config, ctx.keys["demos"], ctx.env), ctx.env)


def init_model(key, X, n_components: int, *, reg, method: str, n_active=None) -> tg.TPGMM:
  """The EM's initial TP-GMM (`model.init`): K equal time bins, or k-means in the frames.

  Time bins are the default: a time-driven reproduction (GMR on t) needs components
  localized in time, and EM from k-means can settle on components that mix phases of the
  task, so that the reference misses the target at the release (docs/closed_loop.md, "EM
  initialization").
  """
  if method == "time_slices":
    return tg.init_time_slices(X, n_components, reg=reg, n_active=n_active)
  return tg.init_kmeans(key, X, n_components, reg=reg, n_active=n_active)


def _learn(key, X, reg, tol, *, n_components, max_iter, init):
  model, info = tg.fit(X, init_model(key, X, n_components, reg=reg, method=init), reg=reg,
                       tol=tol, max_iter=max_iter)
  return model, info, tg.bic(model, X)


def frames_data(config: Config, demos: data_lib.Demos) -> jax.Array:
  """X (N, T, P, D): the demonstrations seen from each frame (`tg.to_frames`)."""
  dtype = jnp.dtype(config.experiment.dtype)
  return tg.to_frames(*(jnp.asarray(a, dtype) for a in (demos.data, demos.A, demos.b)))


class Learned(NamedTuple):
  """What learning gives: X (N, T, P, D) the demonstrations in the frames, the TP-GMM, its
  EM fit (`tg.FitInfo`) and its BIC ()."""

  X: jax.Array
  model: tg.TPGMM
  info: tg.FitInfo
  bic: jax.Array


def learn(config: Config, demos: data_lib.Demos, key: jax.Array) -> Learned:
  """TP-GMM from the demonstrations, or the one saved at `model.path` (no EM then)."""
  X = frames_data(config, demos)
  if config.model.path:
    s = saved.load(config.model.path)
    dtype = jnp.dtype(config.experiment.dtype)
    return Learned(X, jax.tree.map(lambda a: jnp.asarray(a, dtype), s.model), s.info, s.bic)
  k = config.model.n_components
  check_components(k, demos)
  learn_fn = _jit(_learn, config, ("n_components", "max_iter", "init"))
  model, info, bic = learn_fn(key, X, config.model.reg, config.model.tol, n_components=k,
                              max_iter=config.model.max_iter, init=config.model.init)
  return Learned(X, model, info, bic)


def _jit(fn, config: Config, static_argnames=()):
  return compiling.jit(fn, fast_compile=config.experiment.fast_compile,
                         static_argnames=tuple(static_argnames))


def control_times(demos: data_lib.Demos, control_dt: float) -> np.ndarray:
  """(T,) times of the control steps, every `control_dt` over the demonstrations' span."""
  t0, t1 = demos.data[:, 0, 0].mean(), demos.data[:, -1, 0].mean()
  return t0 + control_dt * np.arange(int(np.floor((t1 - t0) / control_dt + 1e-9)) + 1)


def cost_matrix(r: float, ratio: float, shape) -> np.ndarray:
  """(2d, 2d) float64 `R = blockdiag(R^u, R^v)`, `R^u = r diag(shape)`, `R^v = ratio R^u`
  (Eq. (18)); callers cast it to their dtype."""
  diag = r * np.asarray(shape, np.float64)
  return np.diag(np.concatenate([diag, ratio * diag]))


def sample_partners(config: Config, key: jax.Array, n: int, duration: float, dtype, env=None):
  """n sampled partners (`sims.sample_humans`, `rollout.human`, `rollout.partner`) of
  `env`'s dimension (default 3) and n noise keys (n, 2)."""
  k_h, k_noise = jax.random.split(key)
  humans = sims.sample_humans(k_h, n, float(duration),
                              optimal=1.0 if config.rollout.human == "optimal" else 0.0,
                              dim=env.dim if env is not None else 3,
                              follow=partner_follow(config, env) if env is not None else 0.0,
                              dtype=dtype)
  return humans, jax.random.split(k_noise, n)


# ----------------------------------------------------------------------------------------------
# The evaluator: frames and R -> gains -> one rollout -> its metrics.


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["env"],
    meta_fields=["times", "mode", "feedforward", "scoring", "cov_floor", "coupling",
                 "force_gain_bound", "reference"])
@dataclasses.dataclass(frozen=True)
class Evaluator:
  """The per-rollout pipeline from a TP-GMM and R to the rollout's metrics.

  A pytree (the env's arrays are leaves, the rest static), so it can be an argument of a
  jitted function.

  Attributes:
    env: the simulated robot. times: (T,) control times, s (a tuple, static).
    mode, feedforward, cov_floor, coupling, force_gain_bound: `tg.impedance_gains` settings
      (config.control). reference: `tg.time_reference`'s kind (config.control.reference).
    scoring: the objective's settings (`experiments.objective`, config `[objective]`).
  """

  env: sims.Env
  times: tuple
  mode: str
  feedforward: bool
  scoring: objective.Objective
  cov_floor: tuple | None = None
  coupling: str = "passive"
  force_gain_bound: float = 1.0
  reference: str = "smooth"

  @classmethod
  def from_config(cls, config: Config, times, env: sims.Env) -> "Evaluator":
    """The Evaluator of a config at `times` (T,) on the run's `env` (`Context.env`: the
    env is built once per run, never here)."""
    c = config.control
    scoring = objective.from_config(config, len(times) * env.control_dt)
    return cls(env=env, times=tuple(float(x) for x in times), mode=c.horizon,
               feedforward=c.feedforward, scoring=scoring,
               cov_floor=tuple(c.cov_floor), coupling=c.coupling,
               force_gain_bound=float(c.force_gain_bound), reference=c.reference)

  def controller(self, model, origins, rotations, cost) -> tg.Reproduction:
    """Frames (P, d), (P, d, d) and R (2d, 2d) -> `tg.Reproduction` (product GMM (Eqs.
    6-8), the reference and its GMR covariance (T, 3d, 3d) (Eqs. 10-15), ImpedanceGains (T
    leading) (Eqs. 18-22))."""
    return self.controller_for(model, *task_frames(origins, rotations), cost)

  def controller_for(self, model, a, b, cost) -> tg.Reproduction:
    """`controller` for task parameters A (P, D, D), b (P, D) as `tg.to_frames` takes them."""
    dtype = model.means.dtype
    rep = tg.reproduce(model, a, b, jnp.asarray(self.times, dtype), cost,
                       dt=jnp.asarray(self.env.control_dt, dtype), reference=self.reference,
                       mode=self.mode, feedforward=self.feedforward, cov_floor=self.cov_floor,
                       coupling=self.coupling, force_gain_bound=self.force_gain_bound)
    return rep

  def gains(self, model, origins, rotations, cost):
    """Frames (P, d), (P, d, d) and R (2d, 2d) -> ImpedanceGains (T leading)."""
    return self.controller(model, origins, rotations, cost).gains

  def reference_state(self, model, origins, rotations):
    """(T, n) the reference `zetabar_t` the gains track for frames (P, d), (P, d, d)
    (`tg.time_reference` of the configured kind), independent of R."""
    a, b = task_frames(origins, rotations)
    times = jnp.asarray(self.times, model.means.dtype)
    return tg.time_reference(tg.product(model, a, b), times, self.env.control_dt, self.reference,
                             tg.reproduction.reference_floor(self.cov_floor)).state

  def initial_pose(self, model, origins, rotations):
    """(nv,) joints at the reference's start (the robot's `initial_pose`), independent of R."""
    ref = self.reference_state(model, origins, rotations)
    return robots.of(self.env).initial_pose(self.env, ref[0, :self.env.dim])

  def rollout(self, model, origins, rotations, cost, human, key, q0=None):
    """One rollout: (sims.RolloutResult, all Riccati solves converged ()). `q0` (nv,):
    initial joints (default: the rollout's own IK, as `initial_pose`)."""
    return self.rollout_gains(self.gains(model, origins, rotations, cost), origins,
                              rotations, human, key, q0)

  def rollout_gains(self, g, origins, rotations, human, key, q0=None):
    """`rollout` for gains already computed (ImpedanceGains, T leading)."""
    task = sims.Task(origins[0], rotations[0], origins[1], rotations[1])
    res = sims.rollout(self.env, g.controller(), task, human, key, q0)
    return res, jnp.all(jax.lax.stop_gradient(g.converged))

  def metrics(self, model, origins, rotations, cost, human, key, q0=None) -> dict:
    """One rollout's metrics by name (METRICS, finite, ik_ok, riccati_ok), each ()."""
    res, ok = self.rollout(model, origins, rotations, cost, human, key, q0)
    m = res.metrics
    out = {name: getattr(m, name) for name in METRICS if name != "objective"}
    out["objective"] = objective.per_rollout(m, self.scoring)
    out["finite"] = m.finite
    out["ik_ok"] = m.ik_ok
    out["riccati_ok"] = ok
    return out


def _controllers(ev: Evaluator, model, a, b, cost):
  return jax.vmap(ev.controller_for, in_axes=(None, 0, 0, None))(model, a, b, cost)


def controllers(config: Config, ev: Evaluator, model: tg.TPGMM, origins=None, rotations=None,
                cost=None, *, frames=None) -> tg.Reproduction:
  """`ev.controller` for every set of frames, one compiled program.

  Args:
    origins, rotations: (B, P, d), (B, P, d, d) frame poses (`tg.task_frames`), or
    frames: (A (B, P, D, D), b (B, P, D)) the task parameters themselves.
    cost: (2d, 2d) R; default the config's `control` R.

  Returns:
    `tg.Reproduction` with a B axis: product GMMs, references (their GMR covariances (B, T,
    3d, 3d)), gains (B, T leading).
  """
  dtype = jnp.dtype(config.experiment.dtype)
  if cost is None:
    c = config.control
    cost = cost_matrix(c.r, c.ratio, c.shape)
  if frames is None:
    frames = jax.vmap(task_frames)(jnp.asarray(origins, dtype), jnp.asarray(rotations, dtype))
  a, b = (jnp.asarray(x, dtype) for x in frames)
  return _jit(_controllers, config)(ev, model, a, b, jnp.asarray(cost, dtype))
