"""How the experiments compile: XLA's fast-compile options and one bounded `jit` cache.

`experiment.fast_compile` trades run time for compile time (tiny runs, tests) with
`FAST_COMPILE_OPTIONS`; every compiled program of the experiments takes its options from
`compiler_options` here, the one place they are defined. Importing this module imports no
jax (the CLI's `list`, `keys` and `--help` stay light).
"""

import functools

# XLA CPU/GPU options that trade run time for compile time.
FAST_COMPILE_OPTIONS = (("xla_backend_optimization_level", 0),
                        ("xla_llvm_disable_expensive_passes", True))
# Every program: no GPU autotuning (the CPU ignores it). The products here are small batched
# ones (3 x 3 to 10 x 10); trying kernels for each took 10 of the shipped sweep program's
# 28 s compile on an H100 for a 5 % faster call (benchmarks/RESULTS.md, bench_compile.py).
COMPILE_OPTIONS = (("xla_gpu_autotune_level", 0),)


def compiler_options(fast_compile: bool) -> dict:
  """`jax.jit`'s `compiler_options`: `COMPILE_OPTIONS`, and `FAST_COMPILE_OPTIONS` for
  `experiment.fast_compile`."""
  return dict(COMPILE_OPTIONS + (FAST_COMPILE_OPTIONS if fast_compile else ()))


def xla_flags() -> str:
  """The same options as `XLA_FLAGS` (for the programs jax compiles outside a `jax.jit` of
  ours, e.g. MJX's own)."""
  return " ".join(f"--{k}={str(v).lower()}" for k, v in FAST_COMPILE_OPTIONS)


@functools.lru_cache(maxsize=64)
def jit(fn, *, fast_compile: bool = False, static_argnames: tuple[str, ...] = ()):
  """`jax.jit(fn)` with `compiler_options(fast_compile)`; cached per arguments (the 64 most
  recent: a long-lived process does not keep every program it ever compiled)."""
  import jax  # lazy: `import experiments` stays jax-free
  return jax.jit(fn, static_argnames=static_argnames,
                 compiler_options=compiler_options(fast_compile))
