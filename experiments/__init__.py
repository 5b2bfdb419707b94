"""Experiments: TOML configs that put `tpgmm_jax` and `sims` together (Rozo et al., 2015).

Run one with `python -m experiments run CONFIG` (see `experiments.__main__`) or, from Python,
`experiments.run(config_or_path, overrides=..., out=None) -> metrics dict`
(`experiments.api`). The experiment kinds are peers over one shared pipeline
(`experiments.pipeline`: keys, demonstrations, learning, control times, new frames, the cost
matrix, the Evaluator, partners, the input checks); each is a function
`run(ctx, out_dir, recorder, progress) -> metrics dict`, registered in
`experiments.runners.RUNNERS` (the sections each reads: `experiments.config.KINDS`):
quickstart / paper -> `experiments.reproduce.run`, sweep -> `experiments.sweep.run`,
tune -> `experiments.tune.run`; no kind imports another.
Rerun is imported only by `experiments.record`, matplotlib only by `experiments.figures`.
Importing `experiments` imports neither jax nor the simulation; `experiments.run` calls
`tpgmm_jax.runtime.setup()` first, and judges its metrics (`experiments.verdict`).
"""

from experiments.api import run  # noqa: F401
# `experiments.jit` and `experiments.FAST_COMPILE_OPTIONS`, from `experiments.compiling`
from experiments.compiling import FAST_COMPILE_OPTIONS, jit  # noqa: F401
