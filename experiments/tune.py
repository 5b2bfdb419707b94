"""The `tune` experiment: gradient descent on the cost weights R through the whole pipeline.

The TP-GMM is learned once (EM, `model.n_components`). The cost weights
`R = blockdiag(R^u, R^v)` are parameterized without constraints (`tune.parameterization`):
  "log_diag": theta (6,), `R = diag(exp(theta))`;
  "cholesky": theta (6, 6), `R = L L^T`, `L = tril(theta, -1) + diag(exp(diag(theta)))`
(`tpgmm_jax.gains.r_from_log_diag` / `r_from_cholesky`), initialized at the config's
`R = blockdiag(r diag(shape), ratio r diag(shape))`. An optax optimizer (`tune.optimizer`,
`tune.learning_rate`, `tune.steps`) minimizes the mean over `tune.n_train_frames` training
rollouts (randomized start/target frames, sampled partners) of the objective of
`experiments.objective`:
  `J = w_placement e_place^2 + w_human_effort E_human + w_robot_effort E_robot`,
differentiating through GMR -> Riccati (implicit-function gradients) -> MJX rollouts
(`jax.checkpoint`ed per control step when `tune.checkpoint`). Unstable rollouts are left out
of the mean (and counted); a step whose gradient is not finite is skipped (and counted).

Reported: the training objective per step, and on `tune.n_heldout_frames` held-out frames
(never seen in training) the objective and metrics of the tuned R beside the paper's
hand-set `R = 0.01 I` and the initial R. The rollouts of a step are sharded over
`tune.n_devices` devices (0: all of the machine).
"""

import dataclasses
import functools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

import sims
import tpgmm_jax as tg
from tpgmm_jax.gains import r_from_cholesky, r_from_log_diag
from experiments import data as data_lib
from experiments import objective, pipeline, sharding
from experiments.config import Config, ConfigError

PAPER_R = 0.01  # the paper's hand-set R = 0.01 I (Section VI)


def cost_from_params(theta: jax.Array, parameterization: str) -> jax.Array:
  """R (6, 6) from the unconstrained parameters theta ((6,) or (6, 6))."""
  if parameterization == "log_diag":
    return r_from_log_diag(theta)
  if parameterization == "cholesky":
    return r_from_cholesky(theta)
  raise ValueError(f"parameterization: expected log_diag | cholesky, got {parameterization!r}")


def params_from_diagonal(diag: np.ndarray, parameterization: str, dtype) -> jax.Array:
  """The parameters whose R is `diag(diag)` (positive (6,))."""
  diag = np.asarray(diag, np.float64)
  if parameterization == "log_diag":
    return jnp.asarray(np.log(diag), dtype)
  return jnp.asarray(np.diag(0.5 * np.log(diag)), dtype)


class Batch(NamedTuple):
  """B rollouts' inputs: origins (B, 2, 3) and rotations (B, 2, 3, 3) of the start/target
  frames, partners (sims.HumanParams, B leading), noise keys (B,), initial joints (B, nv).

  The initial joints (IK to the reference's start, which does not depend on R) are solved
  once before tuning (`with_initial_poses`), so no IK loop is differentiated.
  """

  origins: jax.Array
  rotations: jax.Array
  humans: sims.HumanParams
  keys: jax.Array
  q0: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class Tuner:
  """The compiled pieces of a tuning run (static settings; `make_tuner` builds it).

  Attributes:
    step: jitted `(theta, opt_state, model, batch) -> (theta, opt_state, J, grad, n_finite,
      ok)`: one optimizer step at theta; J and grad at theta (before the step); ok: the
      gradient was finite and the step applied.
    evaluate: jitted `(cost (6, 6), model, batch) -> metrics dict of (B,)` (forward only).
    optimizer: the optax transformation.
    initial_poses: jitted `(model, batch) -> (B, nv)` initial joints (IK, forward only).
  """

  step: object
  evaluate: object
  optimizer: object
  initial_poses: object


def _optimizer(name: str, learning_rate: float):
  return {"adam": optax.adam, "sgd": optax.sgd, "adamw": optax.adamw,
          "lbfgs": lambda lr: optax.lbfgs(learning_rate=lr)}[name](learning_rate)


def make_tuner(ev: pipeline.Evaluator, *, parameterization: str, optimizer: str,
               learning_rate: float, n_devices: int, chunk_size: int | None = None,
               fast_compile: bool = False) -> Tuner:
  """Builds the jitted step and evaluation of a tuning run (see `Tuner`)."""
  mesh = sharding.batch_mesh(n_devices)
  opt = _optimizer(optimizer, learning_rate)

  def element(i, cost, model, batch):
    b = jax.tree.map(lambda a: a[i], batch)
    return ev.metrics(model, b.origins, b.rotations, cost, b.humans, b.keys, b.q0)

  batched = sharding.shard_vmap(element, mesh, (0, None, None, None), chunk_size=chunk_size)

  def metrics(cost, model, batch):
    return batched(jnp.arange(batch.origins.shape[0]), cost, model, batch)

  def loss(theta, model, batch):
    m = metrics(cost_from_params(theta, parameterization), model, batch)
    value, n_finite = objective.finite_mean(m["objective"], m["finite"])
    return value, n_finite

  options = pipeline.compiler_options(fast_compile)

  @functools.partial(jax.jit, compiler_options=options)
  def step(theta, opt_state, model, batch):
    (value, n_finite), grad = jax.value_and_grad(loss, has_aux=True)(theta, model, batch)
    if optimizer == "lbfgs":
      value_fn = lambda t: loss(t, model, batch)[0]  # noqa: E731
      updates, new_state = opt.update(grad, opt_state, theta, value=value, grad=grad,
                                      value_fn=value_fn)
    else:
      updates, new_state = opt.update(grad, opt_state, theta)
    ok = jnp.all(jnp.isfinite(grad)) & jnp.isfinite(value)
    keep = lambda new, old: jnp.where(ok, new, old)  # noqa: E731
    new_theta = keep(optax.apply_updates(theta, updates), theta)
    new_state = jax.tree.map(keep, new_state, opt_state)
    return new_theta, new_state, value, grad, n_finite, ok

  def poses(model, batch):
    return jax.vmap(ev.initial_pose, in_axes=(None, 0, 0))(model, batch.origins,
                                                           batch.rotations)

  return Tuner(step=step, evaluate=jax.jit(metrics, compiler_options=options), optimizer=opt,
               initial_poses=jax.jit(poses, compiler_options=options))


@functools.lru_cache(maxsize=4)
def cached_tuner(config: Config, times: tuple, n_devices: int) -> tuple[pipeline.Evaluator, Tuner]:
  """The Evaluator and Tuner of a config, memoized (repeated runs reuse the compiled step)."""
  tu = config.tune
  env = dataclasses.replace(pipeline.make_env(config), checkpoint=tu.checkpoint)
  ev = pipeline.Evaluator.from_config(config, times, env)
  tuner = make_tuner(ev, parameterization=tu.parameterization, optimizer=tu.optimizer,
                     learning_rate=tu.learning_rate, n_devices=n_devices,
                     chunk_size=getattr(tu, "chunk_size", None) or None,
                     fast_compile=config.experiment.fast_compile)
  return ev, tuner


def prepare(config: Config, demos: data_lib.Demos):
  """Control times and the training / held-out batches (frames, partners, noise keys)."""
  dtype = jnp.dtype(config.experiment.dtype)
  ro, tu = config.rollout, config.tune
  times = pipeline.control_times(demos, ro.control_dt)
  n = tu.n_train_frames + tu.n_heldout_frames
  d_origins, d_rotations = demos.frame_poses()
  origins, rotations = pipeline.new_frames(pipeline.keys(config.experiment.seed)["frames"],
                                            d_origins, d_rotations, n, ro.frame_jitter,
                                            ro.angle_jitter, sm=pipeline.make_env(config).sm)
  origins, rotations = jnp.asarray(origins[1:], dtype), jnp.asarray(rotations[1:], dtype)
  k_h, k_noise = jax.random.split(pipeline.keys(config.experiment.seed)["rollouts"])
  humans = sims.sample_humans(k_h, n, float(times[-1]),
                              optimal=1.0 if ro.human == "optimal" else 0.0, dtype=dtype)
  keys = jax.random.split(k_noise, n)
  split = lambda lo, hi: Batch(origins[lo:hi], rotations[lo:hi],  # noqa: E731
                               jax.tree.map(lambda a: a[lo:hi], humans), keys[lo:hi])
  return times, split(0, tu.n_train_frames), split(tu.n_train_frames, n), origins, rotations


def _summary(m: dict) -> dict:
  """Means over the finite rollouts of a metrics dict of (B,) arrays, and counts."""
  ok = np.asarray(m["finite"], bool)
  out = {"n_rollouts": int(ok.size), "n_not_finite": int(np.sum(~ok))}
  for name in pipeline.METRICS:
    v = np.asarray(m[name], np.float64)[ok]
    out[name] = float(v.mean()) if v.size else float("nan")
  return out


class Setup(NamedTuple):
  """Everything a tuning run computes before its first step (see `setup`)."""

  demos: data_lib.Demos
  model: tg.TPGMM
  em_converged: bool
  times: np.ndarray
  train: Batch
  both: Batch  # the training then the held-out rollouts, with initial joints
  n_devices: int
  tuner: Tuner


def setup(config: Config, progress) -> Setup:
  """Demonstrations, EM, frames, partners, initial joints and the compiled tuner."""
  dtype = jnp.dtype(config.experiment.dtype)
  tu = config.tune
  try:
    n_devices = len(sharding.devices(tu.n_devices))
  except ValueError as e:
    raise ConfigError(f"tune.n_devices: {e}") from None
  ks = pipeline.keys(config.experiment.seed)
  with progress.stage("demonstrations"):
    demos = data_lib.load_demos(config, ks["demos"])
  if demos.spatial_dim != 3:
    raise ConfigError(f"demos.path: tuning needs D = 10 ([t; x; xd; f] in 3-D), got D = "
                      f"{demos.data.shape[-1]}")
  with progress.stage("learning (EM)"):
    _, model, info, _ = pipeline.learn(config, demos, ks["init"])
    jax.block_until_ready(model)
  times, train, heldout, origins, rotations = prepare(config, demos)
  env = pipeline.make_env(config)
  try:
    sims.check_task(env.sm, pipeline.tasks(np.asarray(origins), np.asarray(rotations), dtype))
  except ValueError as e:
    raise ConfigError(f"rollout.frame_jitter: new frames out of the robot's reach ({e})") from None
  _, tuner = cached_tuner(config, tuple(float(x) for x in times), n_devices)
  with progress.stage("initial poses (IK)"):
    both = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), train, heldout)
    both = both._replace(q0=jax.block_until_ready(tuner.initial_poses(model, both)))
  train = jax.tree.map(lambda a: a[:tu.n_train_frames], both)
  return Setup(demos, model, bool(info.converged), times, train, both, n_devices, tuner)


def initial_params(config: Config) -> tuple[np.ndarray, jax.Array]:
  """The diagonal (6,) of the config's R and its parameters theta."""
  c = config.control
  diag0 = np.diag(pipeline.cost_matrix(c.r, c.ratio, c.shape))
  return diag0, params_from_diagonal(diag0, config.tune.parameterization,
                                     jnp.dtype(config.experiment.dtype))


def run(config: Config, out_dir, recorder, progress) -> dict:
  """Runs the tuning; returns the metrics (see the module docstring)."""
  del out_dir
  dtype = jnp.dtype(config.experiment.dtype)
  tu = config.tune
  st = setup(config, progress)
  model, train, both, tuner, n_devices = st.model, st.train, st.both, st.tuner, st.n_devices
  n_train = tu.n_train_frames
  diag0, theta = initial_params(config)
  opt_state = tuner.optimizer.init(theta)
  history, n_finite, skipped, seconds = [], [], 0, []
  with progress.bar("tune", tu.steps) as bar:
    for _ in range(tu.steps):
      t0 = time.perf_counter()
      theta, opt_state, value, _, nf, ok = jax.block_until_ready(
          tuner.step(theta, opt_state, model, train))
      seconds.append(time.perf_counter() - t0)
      history.append(float(value))
      n_finite.append(int(nf))
      skipped += int(not bool(ok))
      bar.update(1, info=f"J {float(value):.4g}")

  cost_tuned = cost_from_params(theta, tu.parameterization)
  candidates = {"tuned": cost_tuned, "initial": jnp.diag(jnp.asarray(diag0, dtype)),
                "paper": PAPER_R * jnp.eye(6, dtype=dtype)}
  report = {}
  with progress.stage("evaluate (train + held-out)"):
    for name, cost in candidates.items():
      m = {k: np.asarray(v) for k, v in tuner.evaluate(cost, model, both).items()}
      report[name] = {"train": _summary({k: v[:n_train] for k, v in m.items()}),
                      "heldout": _summary({k: v[n_train:] for k, v in m.items()})}
  tuned_diag = np.diag(np.asarray(cost_tuned, np.float64))
  metrics = {
      "n_components": config.model.n_components, "em_converged": st.em_converged,
      "n_devices": n_devices, "steps": tu.steps, "optimizer": tu.optimizer,
      "parameterization": tu.parameterization,
      "objective_history": history, "n_finite_history": n_finite, "skipped_steps": skipped,
      "first_step_s": seconds[0],
      "s_per_step": float(np.mean(seconds[1:])) if len(seconds) > 1 else seconds[0],
      "train_objective_before": report["initial"]["train"]["objective"],
      "train_objective_after": report["tuned"]["train"]["objective"],
      "heldout_objective_tuned": report["tuned"]["heldout"]["objective"],
      "heldout_objective_paper_r": report["paper"]["heldout"]["objective"],
      "heldout_objective_initial": report["initial"]["heldout"]["objective"],
      "tuned_r_diagonal": tuned_diag.tolist(),
      "tuned_r": np.asarray(cost_tuned, np.float64).tolist(),
      "evaluation": report,
  }
  if recorder.active:
    with progress.stage("logging"):
      recorder.demos(st.demos.data, *st.demos.frame_poses())
      recorder.text("tune/summary", _markdown(metrics))
  return metrics


def _markdown(metrics: dict) -> str:
  """The held-out comparison as a markdown table."""
  rows = ["| R | held-out objective | placement error (m) | human effort | robot effort |",
          "|---|---|---|---|---|"]
  for name in ("tuned", "paper", "initial"):
    h = metrics["evaluation"][name]["heldout"]
    rows.append(f"| {name} | {h['objective']:.4g} | {h['placement_error']:.4g} | "
                f"{h['human_effort']:.4g} | {h['robot_effort']:.4g} |")
  return "\n".join(rows)
