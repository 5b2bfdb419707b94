"""The `tune` experiment: gradient descent on the cost weights R through the whole pipeline.

  theta -> R -> impedance_gains (Eqs. 18-22) -> MJX rollouts -> J (`experiments.objective`)

The TP-GMM is learned once (EM, `model.n_components`). `R = blockdiag(R^u, R^v)` is
parameterized without constraints (`tune.parameterization`):
  "log_diag": theta (6,), `R = diag(exp(theta))`;
  "cholesky": theta (6, 6), `R = L L^T`, `L = tril(theta, -1) + diag(exp(diag(theta)))`
(`tpgmm_jax.gains.r_from_log_diag` / `r_from_cholesky`), initialized at the config's
`R = blockdiag(r diag(shape), ratio r diag(shape))`. The training objective is the mean of J
over `tune.n_train_frames` rollouts with fixed frames, partners and noise, so it is a
deterministic function of theta; a rollout that goes unstable scores `objective.
failure_penalty` (it is never dropped from the mean). The gradient runs through GMR, the
CARE (implicit-function adjoint) and the MJX rollouts (`jax.checkpoint`ed per control step
when `tune.checkpoint`).

Steps (a trust region on the optimizer's step): optax (`tune.optimizer`,
`tune.learning_rate`) proposes `theta' = theta + s * update(grad)` with a trust factor s
(initially 1). theta' is accepted when its objective is finite and not above theta's and no
more of its rollouts fail; otherwise it is rejected, s is halved, and a new step is proposed
from theta and the optimizer state there. After an accepted step s doubles, up to 1. Each
step costs one value-and-gradient evaluation (the candidate's, whose gradient is the next
step's). The run reports every rejection.

Reported: the objective after each step (`objective_history[0]` is the initial R's), each
term of J before and after, and, on `tune.n_heldout_frames` held-out frames (never seen in
training), the objective with a bootstrap interval for the tuned R, the initial R, the
paper's hand-set `R = 0.01 I` and a small grid `R = r I` (`tune.grid_r`; its best point is
chosen on the training frames, as the tuned R is), all on the same frames, partners and
noise.

A watchdog ends a run whose device call does not return within `tune.step_timeout` s with a
clear message (a CPU deadlock in jaxlib's batched triangular solves once hung a run; README,
"Known issues").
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
from tpgmm_jax.gains import r_from_cholesky, r_from_log_diag
from experiments import objective, pipeline, sharding, stats, watchdog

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
  frames, partners (sims.HumanParams, B leading), noise keys (B, 2), initial joints (B, nv).

  The initial joints (IK to the reference's start, which does not depend on R) are solved
  once before tuning, so no IK loop is differentiated.
  """

  origins: jax.Array
  rotations: jax.Array
  humans: sims.HumanParams
  keys: jax.Array
  q0: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class Tuner:
  """The compiled pieces of a tuning run (`make_tuner` builds them).

  Attributes:
    value_and_grad: jitted `(theta, model, batch) -> ((J (), metrics dict of (B,)), grad)`,
      J the mean over the batch of the per-rollout objective.
    propose: jitted `(theta, opt_state, grad, value, scale, model, batch) -> (theta',
      opt_state')`: the optimizer's step from theta, scaled by `scale`.
    evaluate: jitted `(cost (6, 6), model, batch) -> metrics dict of (B,)` (forward only).
    initial_poses: jitted `(model, batch) -> (B, nv)` initial joints (IK, forward only).
    optimizer: the optax transformation.
    params_sharding: where theta lives (replicated over the rollouts' mesh), or None.
  """

  value_and_grad: object
  propose: object
  evaluate: object
  initial_poses: object
  optimizer: object
  params_sharding: object = None


def _optimizer(name: str, learning_rate: float):
  return {"adam": optax.adam, "sgd": optax.sgd, "adamw": optax.adamw,
          "lbfgs": lambda lr: optax.lbfgs(learning_rate=lr)}[name](learning_rate)


def make_tuner(ev: pipeline.Evaluator, *, parameterization: str, optimizer: str,
               learning_rate: float, n_devices: int, chunk_size: int | None = None,
               fast_compile: bool = False) -> Tuner:
  """Builds the jitted pieces of a tuning run (see `Tuner`); `chunk_size`: rollouts vmapped
  at once per device (None: all; `benchmarks/bench_scaling.py` sets it)."""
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
    return jnp.mean(m["objective"]), m

  options = pipeline.compiler_options(fast_compile)
  jit = functools.partial(jax.jit, compiler_options=options)

  @jit
  def value_and_grad(theta, model, batch):
    return jax.value_and_grad(loss, has_aux=True)(theta, model, batch)

  @jit
  def propose(theta, opt_state, grad, value, scale, model, batch):
    if optimizer == "lbfgs":
      value_fn = lambda t: loss(t, model, batch)[0]  # noqa: E731
      updates, new_state = opt.update(grad, opt_state, theta, value=value, grad=grad,
                                      value_fn=value_fn)
    else:
      updates, new_state = opt.update(grad, opt_state, theta)
    return optax.apply_updates(theta, jax.tree.map(lambda u: scale * u, updates)), new_state

  def poses(model, batch):
    return jax.vmap(ev.initial_pose, in_axes=(None, 0, 0))(model, batch.origins,
                                                           batch.rotations)

  return Tuner(value_and_grad=value_and_grad, propose=propose, evaluate=jit(metrics),
               initial_poses=jit(poses), optimizer=opt,
               params_sharding=jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))


_TUNERS: dict = {}


def tuner_for(ctx: pipeline.Context, times) -> tuple[pipeline.Evaluator, Tuner]:
  """The Evaluator (with `tune.checkpoint`) and the Tuner of a resolved config, memoized per
  config and control times (a config's env is the same whichever Context built it), so
  repeated runs of one config in a process reuse the compiled functions (tests share them)."""
  config, tu = ctx.config, ctx.config.tune
  key = (config, tuple(float(t) for t in times))
  if key not in _TUNERS:
    env = dataclasses.replace(ctx.env, checkpoint=tu.checkpoint)
    ev = pipeline.Evaluator.from_config(config, times, env)
    n_devices = pipeline.check_devices(tu.n_devices, "tune.n_devices")
    _TUNERS[key] = ev, make_tuner(ev, parameterization=tu.parameterization,
                                  optimizer=tu.optimizer, learning_rate=tu.learning_rate,
                                  n_devices=n_devices,
                                  fast_compile=config.experiment.fast_compile)
  return _TUNERS[key]


class Setup(NamedTuple):
  """Everything a tuning run computes before its first step (see `setup`)."""

  demos: object
  model: object
  em_converged: bool
  times: np.ndarray
  train: Batch
  heldout: Batch
  n_devices: int
  evaluator: pipeline.Evaluator
  tuner: Tuner


def setup(ctx: pipeline.Context, progress) -> Setup:
  """Demonstrations, EM, frames, partners, initial joints and the tuner."""
  config, dtype, tu, ro = ctx.config, ctx.dtype, ctx.config.tune, ctx.config.rollout
  n_devices = pipeline.check_devices(tu.n_devices, "tune.n_devices")
  with progress.stage("demonstrations"):
    demos = pipeline.demonstrations(ctx)
  with progress.stage("model (loaded)" if config.model.path else "learning (EM)"):
    _, model, info, _ = pipeline.learn(config, demos, ctx.keys["init"])
    jax.block_until_ready(model)
  times = pipeline.control_times(demos, ro.control_dt)
  n = tu.n_train_frames + tu.n_heldout_frames
  origins, rotations = pipeline.new_frames(ctx.keys["frames"], *demos.frame_poses(), n,
                                           ro.frame_jitter, ro.angle_jitter, sm=ctx.env.sm)
  origins, rotations = origins[1:], rotations[1:]  # randomized frames only
  pipeline.check_reach(ctx.env, origins, rotations)
  humans, keys = pipeline.sample_partners(config, ctx.keys["rollouts"], n,
                                          float(times[-1]), dtype)
  ev, tuner = tuner_for(ctx, times)
  both = Batch(jnp.asarray(origins, dtype), jnp.asarray(rotations, dtype), humans, keys)
  with progress.stage(f"initial poses (IK, {n} frames; compile and run)"):
    both = both._replace(q0=jax.block_until_ready(tuner.initial_poses(model, both)))
  part = lambda lo, hi: jax.tree.map(lambda a: a[lo:hi], both)  # noqa: E731
  return Setup(demos, model, bool(info.converged), times, part(0, tu.n_train_frames),
               part(tu.n_train_frames, n), n_devices, ev, tuner)


def initial_params(config) -> tuple[np.ndarray, jax.Array]:
  """The diagonal (6,) of the config's R and its parameters theta."""
  c = config.control
  diag0 = np.diag(pipeline.cost_matrix(c.r, c.ratio, c.shape))
  return diag0, params_from_diagonal(diag0, config.tune.parameterization,
                                     jnp.dtype(config.experiment.dtype))


def paired_improvement(j: np.ndarray, j_ref: np.ndarray, confidence: float = 0.95, *,
                       n_boot: int = stats.N_BOOTSTRAP, seed: int = 0) -> dict:
  """`1 - mean(j) / mean(j_ref)` over the same B rollouts (B,) each (`value`), with a paired
  percentile-bootstrap interval (`ci_lo`, `ci_hi`) (the rollouts resampled jointly, so the shared frames,
  partners and noise cancel out of the spread)."""
  j, j_ref = np.asarray(j, np.float64), np.asarray(j_ref, np.float64)
  value = float(1.0 - j.mean() / j_ref.mean())
  idx = np.random.default_rng(seed).integers(0, j.size, size=(n_boot, j.size))
  boot = 1.0 - j[idx].mean(1) / j_ref[idx].mean(1)
  lo, hi = np.quantile(boot, [(1 - confidence) / 2, (1 + confidence) / 2])
  return {"value": value, "ci_lo": float(lo), "ci_hi": float(hi), "n": int(j.size)}


def batch_report(m: dict, scoring: objective.Objective, confidence: float = 0.95) -> dict:
  """A batch's objective (mean over every rollout, with a bootstrap interval), its terms
  (means over the rollouts that count), the failure count, and the metrics' means."""
  m = {k: np.asarray(v) for k, v in m.items()}
  ok = np.asarray(objective.counts(m))
  everyone = np.ones(ok.shape, bool)
  mean, lo, hi, n = stats.bootstrap_interval(m["objective"], everyone, confidence)
  terms = {k: float(np.mean(np.asarray(v, np.float64)[ok])) if ok.any() else float("nan")
           for k, v in objective.terms(m, scoring).items()}
  out = {"objective": mean, "objective_ci": [lo, hi], "n_rollouts": n,
         "n_failed": int(np.sum(~ok)), "terms": terms}
  for name in pipeline.METRICS[1:]:
    v = np.asarray(m[name], np.float64)[ok]
    out[name] = float(v.mean()) if v.size else float("nan")
  return out


class Step(NamedTuple):
  """The host's view of one evaluated theta."""

  theta: jax.Array
  opt_state: object
  value: float
  grad: jax.Array
  n_failed: int
  metrics: dict


def evaluate_at(tuner: Tuner, theta, opt_state, model, batch) -> Step:
  """The objective, its gradient and the rollouts' metrics at theta (blocks until done)."""
  if tuner.params_sharding is not None:
    # theta where the optimizer's steps leave it (replicated on the rollouts' mesh): a
    # host-made theta is another cache key of the gradient program, which then compiled
    # twice (on an H200 the first step took 53 s more than the next; `jax_explain_cache_misses`)
    theta = jax.device_put(theta, tuner.params_sharding)
  (value, m), grad = tuner.value_and_grad(theta, model, batch)
  value, grad, m = jax.block_until_ready((value, grad, m))
  n_failed = int(np.sum(~np.asarray(objective.counts(m))))
  return Step(theta, opt_state, float(value), grad, n_failed, m)


def _acceptable(cand: Step, cur: Step) -> bool:
  return (np.isfinite(cand.value) and bool(np.all(np.isfinite(np.asarray(cand.grad))))
          and cand.value <= cur.value and cand.n_failed <= cur.n_failed)


def optimize(tuner: Tuner, cur: Step, model, train: Batch, steps: int, *, guard, bar=None
             ) -> dict:
  """`steps` trust-region steps from the evaluated `cur` (module docstring); returns the
  run's record: the last accepted Step, objective and failure histories (steps + 1 entries,
  [0] = cur's), the rejected steps and the seconds per step."""
  history, n_failed, seconds = [cur.value], [cur.n_failed], []
  rejected, scale = [], 1.0
  for k in range(steps):
    t0 = time.perf_counter()
    theta_c, state_c = tuner.propose(cur.theta, cur.opt_state, cur.grad, cur.value,
                                     jnp.asarray(scale, cur.theta.dtype), model, train)
    cand = evaluate_at(tuner, theta_c, state_c, model, train)
    guard.kick()
    seconds.append(time.perf_counter() - t0)
    if _acceptable(cand, cur):
      cur, scale, note = cand, min(1.0, 2.0 * scale), ""
    else:
      rejected.append({"step": k + 1, "objective": cand.value, "n_failed": cand.n_failed,
                       "scale": scale})
      scale *= 0.5
      note = f" (rejected: J {cand.value:.4g}, {cand.n_failed} failed; trust {scale:g})"
    history.append(cur.value)
    n_failed.append(cur.n_failed)
    if bar is not None:
      bar.update(1, info=f"J {cur.value:.4g}{note}")
  return {"last": cur, "history": history, "n_failed": n_failed,
          "rejected": rejected, "seconds": seconds}


def run(ctx: pipeline.Context, out_dir, recorder, progress) -> dict:
  """Runs the tuning; returns the metrics (see the module docstring)."""
  del out_dir
  config, dtype, tu = ctx.config, ctx.dtype, ctx.config.tune
  st = setup(ctx, progress)
  scoring = st.evaluator.scoring
  _, theta = initial_params(config)
  theta = jax.device_put(theta, st.tuner.params_sharding)  # (the optimizer state's too)
  with watchdog.Watchdog(tu.step_timeout, "tune") as guard:
    with progress.stage("gradient at the initial R (compile and run)"):
      t0 = time.perf_counter()
      first = evaluate_at(st.tuner, theta, st.tuner.optimizer.init(theta), st.model, st.train)
      first_s = time.perf_counter() - t0
      guard.kick()
    with progress.bar("tune", tu.steps) as bar:
      rec = optimize(st.tuner, first, st.model, st.train, tu.steps, guard=guard, bar=bar)
    cost_tuned = cost_from_params(rec["last"].theta, tu.parameterization)
    candidates = {"tuned": cost_tuned,
                  "initial": cost_from_params(theta, tu.parameterization),
                  "paper": PAPER_R * jnp.eye(6, dtype=dtype)}
    candidates.update({f"grid_r={r:g}": r * jnp.eye(6, dtype=dtype) for r in tu.grid_r})
    report, heldout_j = {}, {}
    with progress.bar("evaluate R (train + held-out)", len(candidates)) as bar:
      for name, cost in candidates.items():
        report[name] = {}
        for part, b in (("train", st.train), ("heldout", st.heldout)):
          m = st.tuner.evaluate(cost, st.model, b)
          report[name][part] = batch_report(m, scoring)
          if part == "heldout":
            heldout_j[name] = np.asarray(m["objective"], np.float64)
        guard.kick()
        bar.update(1, info=name)
  grid = {k: v for k, v in report.items() if k.startswith("grid_")}
  # The grid's best R is chosen on the training frames, as the tuned one is.
  grid_best = min(grid, key=lambda k: grid[k]["train"]["objective"]) if grid else None
  seconds = rec["seconds"]
  tuned_diag = np.diag(np.asarray(cost_tuned, np.float64))
  n_heldout_failed = {k: v["heldout"]["n_failed"] for k, v in report.items()}
  metrics = {
      "n_components": config.model.n_components, "em_converged": st.em_converged,
      "n_devices": st.n_devices, "steps": tu.steps, "optimizer": tu.optimizer,
      "parameterization": tu.parameterization,
      "objective": {"definition": objective.describe(scoring), **scoring._asdict()},
      "objective_history": rec["history"], "n_failed_history": rec["n_failed"],
      "rejected_steps": rec["rejected"], "n_rejected": len(rec["rejected"]),
      "first_evaluation_s": first_s,
      "s_per_step": float(np.mean(seconds)) if seconds else float("nan"),
      "train_objective_before": report["initial"]["train"]["objective"],
      "train_objective_after": report["tuned"]["train"]["objective"],
      "train_terms_before": report["initial"]["train"]["terms"],
      "train_terms_after": report["tuned"]["train"]["terms"],
      "heldout_objective_tuned": report["tuned"]["heldout"]["objective"],
      "heldout_objective_paper_r": report["paper"]["heldout"]["objective"],
      "heldout_objective_initial": report["initial"]["heldout"]["objective"],
      "grid_best": grid_best,
      "heldout_objective_grid_best": (report[grid_best]["heldout"]["objective"]
                                      if grid_best else float("nan")),
      "heldout_improvement_over_paper_r": paired_improvement(heldout_j["tuned"],
                                                             heldout_j["paper"]),
      "heldout_improvement_of_grid_best_over_paper_r": (
          paired_improvement(heldout_j[grid_best], heldout_j["paper"]) if grid_best else {}),
      "heldout_failed": n_heldout_failed,
      "tuned_r_diagonal": tuned_diag.tolist(),
      "tuned_r": np.asarray(cost_tuned, np.float64).tolist(),
      "evaluation": report,
  }
  if recorder.active:
    with progress.stage("logging"):
      recorder.demos(st.demos.data, *st.demos.frame_poses())
      recorder.text("tune/summary", markdown(metrics))
  return metrics


def markdown(metrics: dict) -> str:
  """The held-out comparison as a markdown table (J unitless, errors in m)."""
  rows = ["| R | held-out J (95 % CI) | failed | placement (m) | tracking (m) | "
          "human effort (N² s) | robot effort (m²/s³) |", "|---|---|---|---|---|---|---|"]
  names = ["tuned", "paper", "initial"] + ([metrics["grid_best"]] if metrics["grid_best"]
                                            else [])
  for name in names:
    h = metrics["evaluation"][name]["heldout"]
    lo, hi = h["objective_ci"]
    rows.append(f"| {name} | {h['objective']:.4g} ({lo:.4g}-{hi:.4g}) | {h['n_failed']} | "
                f"{h['placement_error']:.4g} | {h['tracking_error']:.4g} | "
                f"{h['human_effort']:.4g} | {h['robot_effort']:.4g} |")
  return "\n".join(rows)
