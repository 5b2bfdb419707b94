"""Where a tuning step's time goes: forward vs gradient, gains vs rollout, checkpointing.

At the `tune` config's size (or `--frames`), on the device at hand, each figure beside its
baseline measured in the same run:
  forward      `Tuner.evaluate` (GMR -> CARE gains -> MJX rollouts -> metrics), no gradient
  grad         `Tuner.value_and_grad`: the tuning step's cost (goal: 2-3x forward)
  gains fwd/grad   only theta -> R -> impedance_gains for the B frames (sum of the gains)
  rollout fwd/grad only the rollouts with those gains fixed (d J / d gain scale)
  grad, checkpoint off   the same gradient without `jax.checkpoint` per control step
  tune steps   `tune.optimize` for `--steps` steps (s/step, one gradient evaluation each)
Each time is the median of `--reps` calls after the compile (compile times are listed apart).

Run: `python benchmarks/bench_tune.py [--frames 64] [--steps 5] [--set key=value ...]`
(on a GPU: `bash benchmarks/gpu_run.sh tune`).
"""

import argparse
import dataclasses
import statistics
import time

from tpgmm_jax import runtime  # noqa: E402

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import jax
import jax.numpy as jnp

import sims
from experiments import config as config_lib, pipeline, progress, tune


def say(*parts) -> None:
  """A progress line, printed at once (a stage cut off by its time limit keeps its rows)."""
  print(*parts, flush=True)


def timed(fn, *args, reps: int):
  """(compile + first call s, median of `reps` later calls s, last output)."""
  t0 = time.perf_counter()
  out = jax.block_until_ready(fn(*args))
  first = time.perf_counter() - t0
  runs = []
  for _ in range(reps):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    runs.append(time.perf_counter() - t0)
  return first, statistics.median(runs), out


def main():
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--frames", type=int, default=0, help="training rollouts (0: the config's)")
  p.add_argument("--steps", type=int, default=5, help="tuning steps timed at the end")
  p.add_argument("--reps", type=int, default=3)
  p.add_argument("--set", dest="overrides", action="append", default=[])
  p.add_argument("--parts", action="store_true",
                 help="also time the gains and the rollouts alone, and the other checkpointing")
  a = p.parse_args()
  sets = ["tune.n_heldout_frames=1", "record.enabled=false"] + a.overrides
  if a.frames:
    sets.append(f"tune.n_train_frames={a.frames}")
  config = config_lib.load("tune", tuple(sets))[0]
  ctx = pipeline.resolve(config)
  t0 = time.perf_counter()
  st = tune.setup(ctx, progress.Progress(quiet=True))
  setup_s = time.perf_counter() - t0
  say(f"device {jax.devices()[0].device_kind}; setup (demos, EM, IK) {setup_s:.1f} s")
  _, theta = tune.initial_params(config)
  cost = st.tuner.cost(theta)
  model, train, ev = st.model, st.train, st.evaluator
  b = int(train.origins.shape[0])
  n_phys = len(st.times) * ev.env.n_sub
  rows = []

  c_fwd, fwd, _ = timed(st.tuner.evaluate, cost, model, train, reps=a.reps)
  rows.append(("forward (evaluate)", fwd, c_fwd, 1.0))
  say("row", rows[-1])
  c_grad, grad, _ = timed(st.tuner.value_and_grad, theta, model, train, reps=a.reps)
  rows.append(("grad (value_and_grad)", grad, c_grad, grad / fwd))
  say("row", rows[-1])

  if a.parts:
    rows += parts(ev, model, train, ctx, config, st, theta, cost, fwd, a.reps)
  first = tune.evaluate_at(st.tuner, theta, st.tuner.optimizer.init(theta), model, train)

  class Guard:
    def kick(self):
      pass

  t0 = time.perf_counter()
  rec = tune.optimize(st.tuner, first, model, train, a.steps, guard=Guard())
  per_step = (time.perf_counter() - t0) / max(a.steps, 1)
  rows.append((f"tune step (mean of {a.steps})", per_step, float("nan"), per_step / fwd))
  say("row", rows[-1])

  dev = jax.devices()[0]
  print(f"device: {dev.platform} {dev.device_kind}; jax {jax.__version__}; "
        f"dtype {config.experiment.dtype}; B = {b} rollouts x {len(st.times)} control steps x "
        f"{ev.env.n_sub} physics steps ({n_phys} sequential); checkpoint "
        f"{'on' if ev.env.checkpoint else 'off'}; setup {setup_s:.1f} s")
  print("| what | s per call | compile + first call, s | / forward |")
  print("|---|---|---|---|")
  for name, t, c, ratio in rows:
    print(f"| {name} | {t:.3f} | {c:.1f} | {ratio:.2f} |")
  print(f"per physics step: forward {fwd / n_phys * 1e3:.3f} ms, grad {grad / n_phys * 1e3:.3f} "
        f"ms; objective {rec['history'][0]:.4g} -> {rec['history'][-1]:.4g} over {a.steps} "
        f"steps, {len(rec['rejected'])} rejected")


def parts(ev, model, train, ctx, config, st, theta, cost, fwd, reps):
  """Rows: the gains alone, the rollouts alone (gains fixed), the other checkpointing."""
  rows = []

  def forward_and_grad(name, fn, x):
    for what, f in (("forward", fn), ("grad", jax.grad(fn))):
      c, t, _ = timed(jax.jit(f), x, reps=reps)
      rows.append((f"{name}, {what}", t, c, t / fwd))
      say("row", rows[-1])

  def gains_sum(cost):
    g = jax.vmap(ev.gains, in_axes=(None, 0, 0, None))(model, train.origins, train.rotations,
                                                       cost)
    return jnp.sum(g.stiffness) + jnp.sum(g.damping) + jnp.sum(g.force_gain)

  forward_and_grad("gains only", gains_sum, cost)

  gains = jax.jit(jax.vmap(ev.gains, in_axes=(None, 0, 0, None)))(model, train.origins,
                                                                   train.rotations, cost)
  gains = gains.controller()
  tasks = pipeline.tasks(train.origins, train.rotations, ctx.dtype)
  one = lambda g, task, h, k, q0: sims.rollout(ev.env, g, task, h, k, q0).metrics  # noqa: E731

  def rollout_loss(scale):
    g = gains._replace(stiffness=scale * gains.stiffness, damping=scale * gains.damping)
    m = jax.vmap(one)(g, tasks, train.humans, train.keys, train.q0)
    return jnp.mean(m.tracking_error)

  forward_and_grad("rollout only", rollout_loss, jnp.asarray(1.0, ctx.dtype))

  flip = dataclasses.replace(ev.env, checkpoint=not ev.env.checkpoint)
  ev2 = dataclasses.replace(ev, env=flip)
  tuner2 = tune.make_tuner(ev2, parameterization=config.tune.parameterization,
                           optimizer=config.tune.optimizer,
                           learning_rate=config.tune.learning_rate, n_devices=st.n_devices,
                           n_basis=config.tune.n_basis)
  try:
    c, t, _ = timed(tuner2.value_and_grad, theta, model, train, reps=reps)
    rows.append((f"grad, checkpoint {'on' if flip.checkpoint else 'off'}", t, c, t / fwd))
  except Exception as e:  # noqa: BLE001  (out of memory without checkpointing: say so)
    rows.append((f"grad, checkpoint {'on' if flip.checkpoint else 'off'}: "
                 f"{type(e).__name__}", float("nan"), float("nan"), float("nan")))

  return rows


if __name__ == "__main__":
  main()
