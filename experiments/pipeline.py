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

import jax
import jax.numpy as jnp
import numpy as np

import sims
import tpgmm_jax as tg
from sims import ik as sims_ik
from sims import tasks as tasks_lib
from tpgmm_jax.frames import task_frames
from experiments import data as data_lib
from experiments import objective
from experiments.config import Config, ConfigError

KEY_NAMES = ("demos", "init", "frames", "rollouts")
# Metrics per rollout, in the sweep csv's column order (objective first; then `sims.Metrics`).
METRICS = ("objective", "placement_error", "tracking_error", "robot_effort", "human_effort",
           "peak_force", "saturation", "ik_error")


def keys(seed: int) -> dict[str, jax.Array]:
  """Independent PRNG keys of the experiment's random draws (`KEY_NAMES`), all from one seed."""
  root = jax.random.PRNGKey(seed)
  return {n: jax.random.fold_in(root, i) for i, n in enumerate(KEY_NAMES)}


def make_env(config: Config) -> sims.Env:
  """The simulated robot and loop rates of the config (`rollout.*`, `experiment.dtype`);
  `rollout.robot = "planar"` gives a `sims.planar.PlanarEnv`."""
  ro = config.rollout
  if ro.robot != "wam" and (ro.object_mass or ro.payload_error):
    raise ConfigError(f"rollout.object_mass / rollout.payload_error: the carried object and "
                      f"its payload model are the WAM's; robot {ro.robot!r} has none")
  if ro.robot == "planar":
    from sims import planar
    try:
      return planar.make_env(physics_dt=ro.physics_dt, control_dt=ro.control_dt,
                             noise_std=ro.force_noise, shape_inertia=ro.inertia_shaping,
                             dtype=jnp.dtype(config.experiment.dtype))
    except ValueError as e:
      raise ConfigError(f"rollout: {e}") from None
  try:
    return sims.make_env(ro.robot, physics_dt=ro.physics_dt, control_dt=ro.control_dt,
                         osc=sims.OSCConfig(shape_inertia=ro.inertia_shaping),
                         noise_std=ro.force_noise, checkpoint=False,
                         force_feedback=ro.force_feedback,
                         object_mass=ro.object_mass or None, payload_error=ro.payload_error,
                         dtype=jnp.dtype(config.experiment.dtype))
  except ValueError as e:
    raise ConfigError(f"rollout: {e}") from None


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


def compiler_options(fast_compile: bool):
  """XLA options of `experiment.fast_compile` (cheap optimization: tiny runs, tests)."""
  import experiments
  return dict(experiments.FAST_COMPILE_OPTIONS) if fast_compile else None


# ----------------------------------------------------------------------------------------------
# Checks (ConfigError, before anything is traced).


def spatial_dim(env) -> int:
  """d of the robot's task space: 2 for `sims.planar`, 3 for the arms."""
  return int(getattr(env, "spatial_dim", 3))


def check_demos(demos: data_lib.Demos, env=None) -> data_lib.Demos:
  """The arms need D = 10 (`[t; x; xd; f]` in 3-D), the planar robot D = 7 (2-D)."""
  d = spatial_dim(env)
  if demos.spatial_dim != d:
    robot = "the planar robot (rollout.robot = planar)" if d == 2 else "the arms"
    raise ConfigError(f"demos.path: {robot} need D = {1 + 3 * d} ([t; x; xd; f] in {d}-D), "
                      f"got D = {demos.data.shape[-1]}")
  return demos


def check_components(k: int, demos: data_lib.Demos, key: str = "model.n_components") -> None:
  """K <= N T: EM needs at least one datapoint per component."""
  n, t, _ = demos.data.shape
  if k > n * t:
    raise ConfigError(f"{key}: expected K <= N T = {n * t} datapoints, got {k}")


def check_devices(n_devices: int, key: str) -> int:
  """The number of devices `n_devices` (0: all) means; ConfigError naming `key` if too many."""
  from experiments import sharding
  try:
    return len(sharding.devices(n_devices))
  except ValueError as e:
    raise ConfigError(f"{key}: {e}") from None


def tasks(origins: np.ndarray, rotations: np.ndarray, dtype) -> sims.Task:
  """Start/target frames (B, 2, 3), (B, 2, 3, 3) -> a batched `sims.Task`."""
  f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
  return sims.Task(f(origins[:, 0]), f(rotations[:, 0]), f(origins[:, 1]), f(rotations[:, 1]))


def check_reach(env: sims.Env, origins, rotations) -> None:
  """Every start/target frame (B, 2, 3) within the robot's reach (`sims.check_task`)."""
  try:
    sims.check_task(env.sm, tasks(np.asarray(origins), np.asarray(rotations),
                                  env.sm.mx.opt.timestep.dtype))
  except ValueError as e:
    raise ConfigError(f"rollout.frame_jitter: new frames out of the robot's reach ({e})") from None


# ----------------------------------------------------------------------------------------------
# Demonstrations and learning.


def demonstrations(ctx: Context) -> data_lib.Demos:
  """The config's demonstrations (those saved with the model when `model.path` is set)."""
  if ctx.config.model.path:
    from experiments import saved
    return check_demos(saved.load(ctx.config.model.path).demos, ctx.env)
  return check_demos(data_lib.load_demos(ctx.config, ctx.keys["demos"], ctx.env), ctx.env)


def init_model(key, X, n_components: int, *, reg, method: str, n_active=None) -> tg.TPGMM:
  """The EM's initial TP-GMM (`model.init`): K equal time bins, or k-means in the frames.

  Time bins are the default: for a time-driven reproduction (GMR on t) EM from k-means
  settled, for some seeds, on components that mix phases of the task in time, and the
  reference missed the target by up to 13 cm at the release (README, "EM initialization").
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


def learn(config: Config, demos: data_lib.Demos, key: jax.Array):
  """TP-GMM from the demonstrations, or the one saved at `model.path` (no EM then).

  Returns:
    (X (N, T, P, D), model, info (`tg.FitInfo`), bic ()).
  """
  X = frames_data(config, demos)
  if config.model.path:
    from experiments import saved
    s = saved.load(config.model.path)
    dtype = jnp.dtype(config.experiment.dtype)
    return X, jax.tree.map(lambda a: jnp.asarray(a, dtype), s.model), s.info, s.bic
  k = config.model.n_components
  check_components(k, demos)
  learn_fn = _jit(_learn, config, ("n_components", "max_iter", "init"))
  model, info, bic = learn_fn(key, X, config.model.reg, config.model.tol, n_components=k,
                              max_iter=config.model.max_iter, init=config.model.init)
  return X, model, info, bic


def _jit(fn, config: Config, static_argnames=()):
  import experiments
  return experiments.jit(fn, fast_compile=config.experiment.fast_compile,
                         static_argnames=tuple(static_argnames))


def control_times(demos: data_lib.Demos, control_dt: float) -> np.ndarray:
  """(T,) times of the control steps, every `control_dt` over the demonstrations' span."""
  t0, t1 = demos.data[:, 0, 0].mean(), demos.data[:, -1, 0].mean()
  return t0 + control_dt * np.arange(int(np.floor((t1 - t0) / control_dt + 1e-9)) + 1)


def cost_matrix(r: float, ratio: float, shape) -> np.ndarray:
  """(6, 6) float64 `R = blockdiag(R^u, R^v)`, `R^u = r diag(shape)`, `R^v = ratio R^u`
  (Eq. (18)); callers cast it to their dtype."""
  diag = r * np.asarray(shape, np.float64)
  return np.diag(np.concatenate([diag, ratio * diag]))


def new_frames(key: jax.Array, origins: np.ndarray, rotations: np.ndarray, n: int,
               jitter: float, angle: float, sm=None) -> tuple[np.ndarray, np.ndarray]:
  """Nominal frames and n randomized ones around them.

  The nominal frame j has the demonstrations' mean origin and the first demonstration's
  rotation; a new frame is offset uniformly in [-jitter, jitter] per axis and turned by a
  uniform yaw in [-angle, angle] about the world's vertical. With `sm` (a `sims.SimModel`)
  only frame sets whose origins the arm can reach are kept (`sims.tasks.reachable`): draws
  are repeated until n are found.

  Args:
    origins: (N, P, 3), rotations: (N, P, 3, 3) of the demonstrations' frames.

  Returns:
    origins (1 + n, P, 3) and rotations (1 + n, P, 3, 3); index 0 is the nominal set.

  Raises:
    ConfigError: fewer than n reachable sets in 20 rounds of draws.
  """
  p = origins.shape[1]
  nominal_o, nominal_r = origins.mean(0), rotations[0]
  kept_o, kept_r = [], []
  for i in range(20):
    k1, k2 = jax.random.split(jax.random.fold_in(key, i) if i else key)
    offset = np.asarray(jax.random.uniform(k1, (n, p, 3), minval=-jitter, maxval=jitter))
    yaw = np.asarray(jax.random.uniform(k2, (n, p), minval=-angle, maxval=angle))
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.zeros((n, p, 3, 3))
    rz[..., 0, 0], rz[..., 0, 1], rz[..., 1, 0], rz[..., 1, 1], rz[..., 2, 2] = c, -s, s, c, 1.0
    o, r = nominal_o[None] + offset, rz @ nominal_r[None]
    ok = np.all(tasks_lib.reachable(sm, o), axis=-1) if sm is not None else np.ones(n, bool)
    kept_o.append(o[ok])
    kept_r.append(r[ok])
    if sum(len(a) for a in kept_o) >= n:
      break
  o, r = np.concatenate(kept_o)[:n], np.concatenate(kept_r)[:n]
  if len(o) < n:
    raise ConfigError(f"rollout.frame_jitter: only {len(o)} of {n} new frame sets within the "
                      f"robot's reach after 20 rounds of draws; reduce the jitter")
  return np.concatenate([nominal_o[None], o]), np.concatenate([nominal_r[None], r])


def sample_partners(config: Config, key: jax.Array, n: int, duration: float, dtype):
  """n sampled partners (`sims.sample_humans`, `rollout.human`) and n noise keys (n, 2)."""
  k_h, k_noise = jax.random.split(key)
  humans = sims.sample_humans(k_h, n, float(duration),
                              optimal=1.0 if config.rollout.human == "optimal" else 0.0,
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

  def controller(self, model, origins, rotations, cost):
    """Frames (P, 3), (P, 3, 3) and R (6, 6) -> (product GMM (Eqs. 6-8), GMR covariances
    (T, 9, 9) (Eqs. 10-15), ImpedanceGains (T leading) (Eqs. 18-22))."""
    dtype = model.means.dtype
    a, b = task_frames(origins, rotations)
    rep = tg.reproduce(model, a, b, jnp.asarray(self.times, dtype), cost,
                       dt=jnp.asarray(self.env.control_dt, dtype), reference=self.reference,
                       mode=self.mode, feedforward=self.feedforward, cov_floor=self.cov_floor,
                       coupling=self.coupling, force_gain_bound=self.force_gain_bound)
    return rep.gmm, rep.reference.covariance, rep.gains

  def gains(self, model, origins, rotations, cost):
    """Frames (P, 3), (P, 3, 3) and R (6, 6) -> ImpedanceGains (T leading)."""
    return self.controller(model, origins, rotations, cost)[2]

  def initial_pose(self, model, origins, rotations):
    """(nv,) joints at the reference's start (the rollout's IK: the same reference as the
    gains', `tg.time_reference`), independent of R."""
    dtype = model.means.dtype
    a, b = task_frames(origins, rotations)
    ref = tg.time_reference(tg.product(model, a, b), jnp.asarray(self.times, dtype),
                            self.env.control_dt, self.reference,
                            tg.reproduction.reference_floor(self.cov_floor))
    q0, _ = sims_ik.solve_ik(self.env.sm, ref.state[0, :3], iters=self.env.ik_iters)
    return q0

  def rollout(self, model, origins, rotations, cost, human, key, q0=None):
    """One rollout: (sims.RolloutResult, all Riccati solves converged ()). `q0` (nv,):
    initial joints (default: the rollout's own IK, as `initial_pose`)."""
    return self.rollout_gains(self.gains(model, origins, rotations, cost), origins,
                              rotations, human, key, q0)

  def rollout_gains(self, g, origins, rotations, human, key, q0=None):
    """`rollout` for gains already computed (ImpedanceGains, T leading)."""
    task = sims.Task(origins[0], rotations[0], origins[1], rotations[1])
    res = sims.rollout(self.env, g._replace(riccati=None, converged=None), task, human, key,
                       q0)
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


def _controllers(ev: Evaluator, model, origins, rotations, cost):
  return jax.vmap(ev.controller, in_axes=(None, 0, 0, None))(model, origins, rotations, cost)


def controllers(config: Config, ev: Evaluator, model: tg.TPGMM, origins, rotations,
                cost=None):
  """`ev.controller` for every set of frames (B, P, 3), (B, P, 3, 3), one compiled program.

  Args:
    cost: (6, 6) R; default the config's `control` R.

  Returns:
    product GMMs (B leading), GMR covariances (B, T, 9, 9), gains (B, T leading).
  """
  dtype = jnp.dtype(config.experiment.dtype)
  if cost is None:
    c = config.control
    cost = cost_matrix(c.r, c.ratio, c.shape)
  return _jit(_controllers, config)(ev, model, jnp.asarray(origins, dtype),
                                    jnp.asarray(rotations, dtype), jnp.asarray(cost, dtype))
