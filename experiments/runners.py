"""The function each experiment kind runs: `RUNNERS[kind](ctx, out_dir, recorder, progress)
-> metrics dict`, ctx the resolved `experiments.pipeline.Context`. The kinds' names and the
sections each reads are `experiments.config_kinds.KINDS` (same names, jax-free); this module
imports jax and the simulation, so only `experiments.api.run` imports it."""

from experiments import reproduce, sweep, tune

RUNNERS = {
    "quickstart": reproduce.run,
    "paper": reproduce.run,
    "sweep": sweep.run,
    "tune": tune.run,
}
