"""The `tune` experiment: gradient descent on the cost weights R through the whole pipeline.

  theta -> R_t -> impedance_gains (Eqs. 18-22) -> MJX rollouts -> J (`experiments.objective`)

with the gradient through the MJX rollouts (`tune.gradient = "arm"`) or through the arm's
task-space plant of Eq. (16) (`sims.robots.shaped`, "shaped"; "auto": where the arm's loop
is Eq. (16)), corrected at each accepted theta to the arm's figures (`tune_steps`).

The TP-GMM is learned once (EM). R is parameterized without constraints
(`tune.parameterization`, `tpgmm_jax.cost`): "log_diag" `R = diag(exp(theta))`, theta (6,);
"cholesky" `R = L L^T`, `L = tril(theta, -1) + diag(exp(diag(theta)))`, theta (6, 6);
"time_basis" `R_t = diag(exp(Phi(t) theta))`, theta (J, 6), `Phi` J Bernstein polynomials
of time (`tune.n_basis`), the paper's "R^u shaped over time" (equal rows: a constant R).
theta starts at the config's R (`tune.init = "config"`) or at the constant grid's best point
on the training frames ("grid_best"). J is the mean over fixed frames, partners (they follow
the learned reference, as in `paper`) and noise: deterministic in theta; a failed rollout
scores `objective.failure_penalty`; `tune.smooth_constraints`: its squared hinges smoothed
by a Gaussian kernel over the rollouts (`objective.smoothed_hinge`), `tune.chance_constraints`:
each taken on the figure's 95 % prediction bound for a new frame (the report's J is plain).

Steps (a trust region): optax proposes `theta' = theta + s * update(grad)`, trust factor s
(initially 1). theta' is accepted when its J is finite and not above theta's and no more of
its rollouts fail; with a validation split (the last `tune.n_validation_frames` of the
`tune.n_train_frames`; the gradient sees the others) also only when the validation frames' J
(a forward pass) does not rise and no more of them fail: early stopping. Otherwise s halves
and a new step is proposed from theta; after an accepted step s doubles, up to 1. The run
stops once s < `tune_steps.MIN_TRUST` (converged).

Reported: J and the validation J after each step, the rejected steps and why, each term of J
before and after, dJ_term/dlog R_ii at the start, and on `tune.n_heldout_frames` held-out
frames J and figures of the tuned R, the initial R, `R = 0.01 I` and the constant grid
`tune.grid_r` x `tune.grid_ratios` (its best point chosen on every training frame, as the
tuned R is), with paired intervals of the tuned R's improvement over `R = 0.01 I` and over
the grid's best (`experiments.tune_report`). A watchdog ends a run whose device call does
not return within `tune.step_timeout` s.
"""

import dataclasses
import functools
import itertools
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

import sims
import tpgmm_jax as tg
from experiments import compiling, evaluation, memo, objective, pipeline, sharding, watchdog
from experiments.config import ConfigError
from experiments.config_check import gradient_on
from experiments.tune_report import (  # noqa: F401  (paired_improvement: the tests')
    batch_report, markdown, paired_improvement, summary, term_gradients, training_objective)
from experiments.tune_steps import (  # noqa: F401
    CORRECTED, Step, evaluate_at, optimize, plant_offsets, validate)

PAPER_R = 0.01  # the paper's hand-set R = 0.01 I (Section VI)
PARAMETERIZATIONS = ("log_diag", "cholesky", "time_basis")


def cost_from_params(theta: jax.Array, parameterization: str, basis=None) -> jax.Array:
  """R (6, 6), or R_t (T, 6, 6) for "time_basis" (`basis` (T, J)), from theta."""
  if parameterization == "log_diag":
    return tg.r_from_log_diag(theta)
  if parameterization == "cholesky":
    return tg.r_from_cholesky(theta)
  if parameterization == "time_basis":
    if basis is None:
      raise ValueError("basis: 'time_basis' needs the (T, J) basis of the control times")
    return tg.r_from_time_basis(theta, basis)
  raise ValueError(f"parameterization: expected one of {PARAMETERIZATIONS}, got "
                   f"{parameterization!r}")


def params_from_diagonal(diag: np.ndarray, parameterization: str, dtype,
                         n_basis: int = 1) -> jax.Array:
  """The parameters whose R is the constant `diag(diag)` (positive (6,))."""
  log = np.log(np.asarray(diag, np.float64))
  if parameterization == "log_diag":
    return jnp.asarray(log, dtype)
  if parameterization == "time_basis":
    return jnp.asarray(np.tile(log, (n_basis, 1)), dtype)
  return jnp.asarray(np.diag(0.5 * log), dtype)


class Batch(NamedTuple):
  """B rollouts' inputs: origins (B, 2, 3) and rotations (B, 2, 3, 3) of the start/target
  frames, partners (sims.HumanParams, B leading), noise keys (B, 2), initial joints (B, nv)
  (IK to the reference's start, independent of R: solved once, never differentiated)."""

  origins: jax.Array
  rotations: jax.Array
  humans: sims.HumanParams
  keys: jax.Array
  q0: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class Tuner:
  """The compiled pieces of a tuning run (`make_tuner` builds them).

  Attributes:
    value_and_grad: `(theta, model, batch, weights=None, offsets=None) -> ((J (), figures
      dict of (B,)), grad)`, one jitted program on the gradient's plant: J the batch's mean,
      its terms' means weighted by `weights` (`objective.batch_value`; None: ones), the
      figures `CORRECTED` shifted by `offsets` (`plant_offsets`; None: none) and the
      rollouts that fail on the arm failed, before scoring; the figures returned are the
      plant's own.
    plant_value: jitted `(theta, model, batch, offsets) -> (J (), figures)`: the same J, a
      forward pass (None when the gradient runs on the arm itself).
    propose: jitted `(theta, opt_state, grad, value, scale, model, batch) -> (theta',
      opt_state')`: the optimizer's step from theta, scaled by `scale`.
    evaluate: jitted `(cost (6, 6) or (T, 6, 6), model, batch) -> figures dict of (B,)`:
      the rollouts on the arm (MJX).
    score: jitted `figures -> J ()`, the tuner's J of the arm's figures.
    cost: `theta -> R` of the parameterization. optimizer: the optax transformation.
    params_sharding: where theta lives (replicated over the rollouts' mesh), or None.
  """

  value_and_grad: object
  propose: object
  evaluate: object
  cost: object
  optimizer: object
  params_sharding: object = None
  plant_value: object = None
  score: object = None


def _optimizer(name: str, learning_rate: float):
  return {"adam": optax.adam, "sgd": optax.sgd, "adamw": optax.adamw,
          "lbfgs": lambda lr: optax.lbfgs(learning_rate=lr)}[name](learning_rate)


def make_tuner(ev: pipeline.Evaluator, *, parameterization: str, optimizer: str,
               learning_rate: float, n_devices: int, chunk_size: int | None = None,
               fast_compile: bool = False, n_basis: int = 1, smooth: bool = False,
               bound: bool = False, plant: pipeline.Evaluator | None = None) -> Tuner:
  """Builds the jitted pieces of a tuning run (see `Tuner`); `chunk_size`: rollouts vmapped
  at once per device (None: all); `n_basis`: J of "time_basis"; `smooth`: the training J's
  hinges kernel-smoothed over the batch, `bound`: on the figures' prediction bounds
  (`objective.batch_value`); `plant`: the Evaluator
  whose rollouts the gradient runs on (`sims.robots.shaped`, `tune.gradient = "shaped"`;
  None: the arm's, `ev`)."""
  mesh = sharding.batch_mesh(n_devices)
  opt = _optimizer(optimizer, learning_rate)
  basis = (tg.bernstein_basis(jnp.asarray(ev.times), n_basis)
           if parameterization == "time_basis" else None)
  cost = lambda theta: cost_from_params(theta, parameterization,  # noqa: E731
                                        None if basis is None else basis.astype(theta.dtype))

  def batched_figures(e, use_q0):
    def element(i, r, model, batch):
      b = jax.tree.map(lambda a: a[i], batch)
      return evaluation.rollout_figures(e, model, b.origins, b.rotations, r, b.humans, b.keys,
                                        b.q0 if use_q0 else None)
    fn = sharding.shard_vmap(element, mesh, (0, None, None, None), chunk_size=chunk_size)
    return lambda r, model, batch: fn(jnp.arange(batch.origins.shape[0]), r, model, batch)

  figures = batched_figures(ev, True)
  # the plant starts at the reference (no joints, no IK): the batch's q0 are the arm's
  grad_figures = figures if plant is None else batched_figures(plant, False)
  n_terms = len(objective.TERMS[ev.scoring.kind])

  def scored(m, weights, offsets):
    if offsets is not None:
      m = {**m, **{k: m[k] + offsets[k] for k in CORRECTED},
           "finite": m["finite"] & offsets["arm_counts"]}
    return objective.batch_value(m, ev.scoring, weights, smooth, bound)

  def loss(theta, model, batch, weights, offsets):
    m = grad_figures(cost(theta), model, batch)
    return scored(m, weights, offsets), m

  jit = functools.partial(jax.jit, compiler_options=compiling.compiler_options(fast_compile))
  grad_fn = jit(jax.value_and_grad(loss, has_aux=True))

  def value_and_grad(theta, model, batch, weights=None, offsets=None):
    w = jnp.ones(n_terms, theta.dtype) if weights is None else weights
    return grad_fn(theta, model, batch, w, offsets)

  @jit
  def propose(theta, opt_state, grad, value, scale, model, batch):
    if optimizer == "lbfgs":
      ones = jnp.ones(n_terms, theta.dtype)
      value_fn = lambda t: loss(t, model, batch, ones, None)[0]  # noqa: E731
      updates, new_state = opt.update(grad, opt_state, theta, value=value, grad=grad,
                                      value_fn=value_fn)
    else:
      updates, new_state = opt.update(grad, opt_state, theta)
    return optax.apply_updates(theta, jax.tree.map(lambda u: scale * u, updates)), new_state

  plant_value = None
  if plant is not None:
    plant_value = jit(lambda theta, model, batch, offsets: loss(
        theta, model, batch, jnp.ones(n_terms, theta.dtype), offsets))
  return Tuner(value_and_grad=value_and_grad, propose=propose, evaluate=jit(figures),
               cost=cost, optimizer=opt,
               params_sharding=jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()),
               plant_value=plant_value, score=jit(lambda m: scored(m, None, None)))


_TUNERS = memo.Memo(4)


def tuner_for(ctx: pipeline.Context, times) -> tuple[pipeline.Evaluator, Tuner]:
  """The Evaluator (with `tune.checkpoint`) and the Tuner of a resolved config, memoized per
  config and control times in a bounded memo (`experiments.memo`): repeated runs of one
  config in a process reuse the compiled functions; `clear_tuners` releases them."""
  config, tu = ctx.config, ctx.config.tune

  def make():
    env = dataclasses.replace(ctx.env, checkpoint=tu.checkpoint)
    ev = pipeline.Evaluator.from_config(config, times, env)
    plant = None
    if gradient_on(config) == "shaped":
      plant = dataclasses.replace(ev, env=sims.robots.shaped.from_arm(
          env, checkpoint=tu.checkpoint))
    n_devices = pipeline.check_devices(tu.n_devices, "tune.n_devices")
    return ev, make_tuner(ev, parameterization=tu.parameterization, optimizer=tu.optimizer,
                          learning_rate=tu.learning_rate, n_devices=n_devices,
                          n_basis=tu.n_basis, fast_compile=config.experiment.fast_compile,
                          smooth=tu.smooth_constraints, bound=tu.chance_constraints,
                          plant=plant)
  return _TUNERS.get((config, tuple(float(t) for t in times)), make)


def clear_tuners() -> None:
  """Drops the memoized tuners (and their compiled executables)."""
  _TUNERS.clear()


class Setup(NamedTuple):
  """Everything a tuning run computes before its first step (see `setup`): the training
  frames split into those the gradient sees (`train`) and the validation split (`validation`,
  None when `tune.n_validation_frames` = 0), and the held-out test frames."""

  demos: object
  model: object
  em_converged: bool
  times: np.ndarray
  train: Batch
  heldout: Batch
  n_devices: int
  evaluator: pipeline.Evaluator
  tuner: Tuner
  validation: Batch | None = None


def setup(ctx: pipeline.Context, progress) -> Setup:
  """Demonstrations, EM, frames, the partners following each frame set's reference, initial
  joints and the tuner."""
  config, dtype, tu, ro = ctx.config, ctx.dtype, ctx.config.tune, ctx.config.rollout
  n_devices = pipeline.check_devices(tu.n_devices, "tune.n_devices")
  n_fit = tu.n_train_frames - tu.n_validation_frames
  if n_fit < 1:
    raise ConfigError(f"tune.n_validation_frames: expected fewer than tune.n_train_frames = "
                      f"{tu.n_train_frames} (the validation split is part of the training "
                      f"frames), got {tu.n_validation_frames}")
  with progress.stage("demonstrations"):
    demos = pipeline.demonstrations(ctx)
  with progress.stage("model (loaded)" if config.model.path else "learning (EM)"):
    learned = pipeline.learn(config, demos, ctx.keys["init"])
    model, info = learned.model, learned.info
    jax.block_until_ready(model)
  times = pipeline.control_times(demos, ro.control_dt)
  n = tu.n_train_frames + tu.n_heldout_frames
  origins, rotations = pipeline.new_frames(ctx.keys["frames"], *demos.frame_poses(), n,
                                           ro.frame_jitter, ro.angle_jitter, env=ctx.env)
  origins, rotations = origins[1:], rotations[1:]  # randomized frames only
  pipeline.check_reach(ctx.env, origins, rotations)
  ev, tuner = tuner_for(ctx, times)
  o, r = jnp.asarray(origins, dtype), jnp.asarray(rotations, dtype)
  with progress.stage(f"references, partners and initial poses ({n} frames)"):
    refs, q0 = jax.block_until_ready(_starts(ev, model, o, r))
    humans = evaluation.following_partners(config, ctx.keys["rollouts"], refs, origins,
                                           float(times[-1]), ctx.env.sm.reach, dtype)
  keys = jax.random.split(jax.random.fold_in(ctx.keys["rollouts"], 1), n)
  both = Batch(o, r, humans, keys, q0)
  part = lambda lo, hi: jax.tree.map(lambda a: a[lo:hi], both)  # noqa: E731
  # The validation split: the last n_validation_frames of the training frames (drawn as they
  # are; the held-out test frames come after them and are never seen before the report).
  validation = part(n_fit, tu.n_train_frames) if tu.n_validation_frames else None
  return Setup(demos, model, bool(info.converged), times, part(0, n_fit),
               part(tu.n_train_frames, n), n_devices, ev, tuner, validation)


@jax.jit
def _starts(ev, model, origins, rotations):
  """References (B, T, n) and initial joints (B, nv) of B frame sets (IK, forward only)."""
  refs = jax.vmap(ev.reference_state, in_axes=(None, 0, 0))(model, origins, rotations)
  q0 = jax.vmap(ev.initial_pose, in_axes=(None, 0, 0))(model, origins, rotations)
  return refs, q0


def initial_params(config) -> tuple[np.ndarray, jax.Array]:
  """The diagonal (6,) of the config's R and its parameters theta."""
  c, tu = config.control, config.tune
  diag0 = np.diag(tg.r_blockdiag(c.r, c.ratio, c.shape))
  return diag0, params_from_diagonal(diag0, tu.parameterization,
                                     jnp.dtype(config.experiment.dtype), tu.n_basis)


def candidates(config, tuner: Tuner, theta0, theta, dtype) -> dict:
  """name -> R evaluated on the training and held-out frames: the tuned and initial R (none
  when theta is None), the paper's 0.01 I and the constant grid (`grid_r=<r>,ratio=<q>`)."""
  tu = config.tune
  out = {} if theta is None else {"tuned": tuner.cost(theta), "initial": tuner.cost(theta0)}
  out["paper"] = PAPER_R * jnp.eye(6, dtype=dtype)
  for r, q in itertools.product(tu.grid_r, tu.grid_ratios):
    out[f"grid_r={r:g},ratio={q:g}"] = jnp.asarray(tg.r_blockdiag(r, q, (1.0,) * 3), dtype)
  return out


def grid_start(config, st: Setup, dtype) -> jax.Array:
  """The parameters of the constant grid's best R on the training frames, the validation
  split included (`tune.init = "grid_best"`: a grid search, then the gradient from its best
  point)."""
  tu = config.tune
  grid = {k: v for k, v in candidates(config, st.tuner, None, None, dtype).items()
          if k.startswith("grid_")}
  if not grid:
    raise ValueError("tune.init: 'grid_best' needs a constant grid (tune.grid_r)")
  parts = [b for b in (st.train, st.validation) if b is not None]  # every training frame
  value = {k: float(np.mean(np.concatenate([np.asarray(
      st.tuner.evaluate(r, st.model, b)["objective"], np.float64) for b in parts])))
           for k, r in grid.items()}
  best = min(value, key=value.get)
  return params_from_diagonal(np.diag(np.asarray(grid[best], np.float64)), tu.parameterization,
                              dtype, tu.n_basis)


def run(ctx: pipeline.Context, out_dir, recorder, progress) -> dict:
  """Runs the tuning; returns the metrics (see the module docstring)."""
  del out_dir
  config, dtype, tu = ctx.config, ctx.dtype, ctx.config.tune
  st = setup(ctx, progress)
  scoring = st.evaluator.scoring
  _, theta0 = initial_params(config)
  with watchdog.Watchdog(tu.step_timeout, "tune") as guard:
    if tu.init == "grid_best":
      with progress.stage("start: the constant grid's best point on the training frames"):
        theta0 = grid_start(config, st, dtype)
        guard.kick()
    theta0 = jax.device_put(theta0, st.tuner.params_sharding)  # (the optimizer state's too)
    with progress.stage("gradient at the initial R (compile and run)"):
      t0 = time.perf_counter()
      first = evaluate_at(st.tuner, theta0, st.tuner.optimizer.init(theta0), st.model,
                          st.train)
      first_s = time.perf_counter() - t0
      guard.kick()
    terms = objective.TERMS[scoring.kind]
    with progress.bar("dJ/dlog R per term at the initial R", len(terms)) as bar:
      t0 = time.perf_counter()
      jac = {}
      for k, name in enumerate(terms):
        w = jnp.zeros(len(terms), theta0.dtype).at[k].set(1.0)
        jac[name] = np.asarray(st.tuner.value_and_grad(theta0, st.model, st.train, w,
                                                         first.offsets)[1])
        bar.update(1, info=name)
      jacobian_s = time.perf_counter() - t0
      guard.kick()
    with progress.bar("tune", tu.steps) as bar:
      rec = optimize(st.tuner, first, st.model, st.train, tu.steps, guard=guard, bar=bar,
                     validation=st.validation)
    cands = candidates(config, st.tuner, theta0, rec["last"].theta, dtype)
    report, heldout_j = {}, {}
    parts = (("train", st.train), ("validation", st.validation), ("heldout", st.heldout))
    with progress.bar("evaluate R (train + held-out)", len(cands)) as bar:
      for name, cost in cands.items():
        report[name] = {}
        for part, b in parts:
          if b is None:
            continue
          m = st.tuner.evaluate(cost, st.model, b)
          report[name][part] = batch_report(m, scoring)
          if part == "heldout":
            heldout_j[name] = np.asarray(m["objective"], np.float64)
        guard.kick()
        bar.update(1, info=name)
  metrics = summary(config, st, scoring, rec, report, heldout_j,
                    term_gradients(jac, tu.parameterization), np.asarray(cands["tuned"]),
                    first_evaluation_s=first_s, term_gradients_s=jacobian_s)
  if recorder.active:
    with progress.stage("logging"):
      recorder.demos(st.demos.data, *st.demos.frame_poses())
      recorder.text("tune/summary", markdown(metrics))
  return metrics
