"""Experiments: TOML configs that put `tpgmm_jax` and `sims` together (Rozo et al., 2015).

Run one with `python -m experiments run CONFIG` (see `experiments.__main__`) or, from Python,
`experiments.run(config_or_path, overrides=..., out=None) -> metrics dict`
(`experiments.api`). The experiment kinds are peers over one shared pipeline
(`experiments.pipeline`: keys, demonstrations, learning, control times, new frames, the cost
matrix, the Evaluator, partners, the input checks); each is a function
`run(ctx, out_dir, recorder, progress) -> metrics dict`, registered in
`experiments.config.KINDS`: quickstart / paper -> `experiments.reproduce.run`,
sweep -> `experiments.sweep.run`, tune -> `experiments.tune.run`; no kind imports another.
Rerun is imported only by `experiments.record`, matplotlib only by `experiments.figures`.
Importing `experiments` imports neither jax nor the simulation; `experiments.run` calls
`tpgmm_jax.runtime.setup()` first, and judges its metrics (`experiments.verdict`).
"""

import functools

from experiments.api import run  # noqa: F401

# XLA CPU/GPU options that trade run time for compile time: for tiny runs (quickstart, tests)
# where compiling dominates. `experiment.fast_compile` in a config turns them on.
FAST_COMPILE_OPTIONS = (("xla_backend_optimization_level", 0),
                        ("xla_llvm_disable_expensive_passes", True))


@functools.lru_cache(maxsize=64)
def jit(fn, *, fast_compile: bool = False, static_argnames: tuple[str, ...] = ()):
  """`jax.jit(fn)`, with the fast-compile XLA options when asked; cached per arguments (the
  64 most recent: a long-lived process does not keep every program it ever compiled)."""
  import jax
  options = dict(FAST_COMPILE_OPTIONS) if fast_compile else None
  return jax.jit(fn, static_argnames=static_argnames, compiler_options=options)
