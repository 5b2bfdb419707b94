"""The Python entry point: `experiments.run(config_or_path, overrides=..., out=None)`.

Usable from a notebook; the command line (`experiments.__main__`) is a thin wrapper around it.
Order of a run:
  1. the config is loaded and every input checked (config keys, `--out`, the `--connect`
     URL, a demonstrations .npz, a saved model): ConfigError, nothing written yet;
  2. the config is resolved once into a `pipeline.Context` (env, keys), passed down;
  3. the kind runs, writing into a staging folder that replaces the run's files in `out`
     only when the run finished (`experiments.outputs`); `out=None` keeps nothing.

Example:
  >>> import experiments
  >>> m = experiments.run("quickstart", overrides=["rollout.n_rollouts=2"])
  >>> m["placement_error"]["mean"]   # m
"""

import importlib
import json
import os
import sys
import time
from pathlib import Path

from experiments import config as config_lib
from experiments import outputs, report
from experiments.config import Config, ConfigError
from experiments.progress import Progress

PROG = "tpgmm-experiments"


def warn(message: str) -> None:
  """A one-line warning on stderr."""
  sys.stderr.write(f"{PROG}: warning: {message}\n")


def resolve_runner(kind: str):
  """The `run(ctx, out_dir, recorder, progress) -> metrics` function of a kind."""
  module, _, name = config_lib.KINDS[kind].run.partition(":")
  try:
    return getattr(importlib.import_module(module), name)
  except ModuleNotFoundError as e:
    if e.name != module:
      raise
    raise ConfigError(f"experiment.kind: {kind!r} needs {module}, which is not installed "
                      "in this checkout") from None


def configure_jax(config: Config) -> None:
  """dtype, fast-compile flags and the persistent compilation cache, before jax computes.

  The XLA flags reach every compile only when no jax backend exists yet (a fresh process);
  experiments' own jitted functions also get them as compiler options. The compilation cache
  (`TPGMM_JAX_CACHE`, default ~/.cache/tpgmm-jax/xla; `off` disables) makes reruns start fast.
  """
  if config.experiment.fast_compile:
    import experiments
    extra = " ".join(f"--{k}={str(v).lower()}" for k, v in experiments.FAST_COMPILE_OPTIONS)
    flags = os.environ.get("XLA_FLAGS", "")
    if extra not in flags:
      os.environ["XLA_FLAGS"] = f"{flags} {extra}".strip()
  import jax
  if config.experiment.dtype == "float64":
    jax.config.update("jax_enable_x64", True)
  cache = os.environ.get("TPGMM_JAX_CACHE", str(Path.home() / ".cache" / "tpgmm-jax" / "xla"))
  if cache.lower() not in ("off", "0", "") and not jax.config.jax_compilation_cache_dir:
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def load_config(config_or_path, overrides=()) -> tuple[Config, str]:
  """(Config, name) from a Config, a shipped config's name or a TOML path, with overrides."""
  if isinstance(config_or_path, Config):
    return config_lib.override(config_or_path, tuple(overrides)), config_or_path.experiment.kind
  return config_lib.load(str(config_or_path), tuple(overrides))


def check_inputs(config: Config, *, connect: str | None = None, figures: bool = False) -> None:
  """Every input problem found before anything runs, as a ConfigError."""
  if connect:
    from experiments import record
    try:
      record.parse_url(connect)
    except ValueError as e:
      raise ConfigError(f"--connect: {e}") from None
  if config.demos.source == "npz" and not config.model.path:
    from experiments import data
    data.from_npz(config.demos.path)
  if config.model.path:
    from experiments import saved
    saved.load(config.model.path)
  if figures:
    try:
      import experiments.figures  # noqa: F401
    except ImportError as e:
      raise ConfigError(f"--figures: needs matplotlib (pip install -e '.[figures]'): {e}") from None


def _sinks(config: Config, name: str, stage: Path, spawn: bool, connect: str | None,
           figures: bool) -> list:
  from experiments import record
  sinks = []
  if connect:
    host, port = record.parse_url(connect)
    if not record.reachable(host, port):
      instead = "writes recording.rrd instead" if config.record.enabled else "records nothing"
      warn(f"--connect: no Rerun viewer answered at {host}:{port} within "
           f"{record.CONNECT_TIMEOUT_S:g} s; the run goes on and {instead}")
      connect = None
  if config.record.enabled or spawn or connect:
    sinks.append(record.Recorder(
        f"tpgmm-{name}", recording_id=f"{name}-seed{config.experiment.seed}",
        path=stage / "recording.rrd", spawn=spawn, connect=connect))
  if figures:
    from experiments import figures as figures_lib
    sinks.append(figures_lib.FigureRecorder(stage))
  return sinks


def run(config_or_path, overrides=(), out=None, *, figures: bool = False, spawn: bool = False,
        connect: str | None = None, quiet: bool = True, name: str | None = None) -> dict:
  """Runs an experiment; returns its metrics (also written as `metrics.json` in `out`).

  Args:
    config_or_path: a `Config`, a shipped config's name (`quickstart`) or a TOML path.
    overrides: `section.key=value` strings, as `--set`.
    out: the run folder (created, or its earlier run's files replaced); None keeps nothing.
    figures: also write the PNGs of Figs. 3-7 (matplotlib). spawn / connect: stream to a
      Rerun viewer. quiet: no progress on stderr. name: the run's name (default: the
      config's).

  Raises:
    ConfigError: a config or input problem (before anything is computed or written), or
      one found later (then nothing is left in `out`).
  """
  config, config_name = load_config(config_or_path, overrides)
  name = name or config_name
  check_inputs(config, connect=connect, figures=figures)
  out_dir = outputs.check(out) if out is not None else None
  configure_jax(config)
  progress = Progress(quiet=quiet)
  with outputs.staged(out_dir) as stage:
    config_lib.write_toml(config, stage / "config.toml")
    from experiments import pipeline, record
    recorder = record.Tee(_sinks(config, name, stage, spawn, connect, figures))
    start = time.perf_counter()
    runner = resolve_runner(config.experiment.kind)
    with progress.stage("environment (model, MJX)"):
      ctx = pipeline.resolve(config)
    metrics = runner(ctx, stage, recorder, progress)
    with progress.stage("write outputs"):
      try:
        recorder.close()
      except Exception as e:  # a viewer that went away mid-run: the metrics still get written
        warn(f"recording: could not finish streaming ({type(e).__name__}: {e})")
    metrics = {"kind": config.experiment.kind, "seed": config.experiment.seed, **metrics,
               "wall_s": time.perf_counter() - start, "timings_s": dict(progress.timings)}
    (stage / "metrics.json").write_text(json.dumps(report.jsonable(metrics), indent=2) + "\n")
  return metrics
