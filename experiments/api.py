"""The Python entry point: `experiments.run(config_or_path, overrides=..., out=None)`.

Usable from a notebook; the command line (`experiments.__main__`) is a thin wrapper around it.
Order of a run:
  1. the config is loaded and every input checked (config keys, `--out`, the `--connect`
     URL, a demonstrations .npz, a saved model): ConfigError, nothing written yet;
  2. `tpgmm_jax.runtime.setup()` (the jaxlib CPU flags), then the run's float64,
     compilation-cache and fast-compile settings, restored when it returns or raises;
  3. the config is resolved once into a `pipeline.Context` (env, keys), passed down;
  4. the kind runs, writing into a staging folder that replaces the run's files in `out`
     only when the run finished (`experiments.outputs`; one run at a time per `out`);
     `out=None` keeps nothing;
  5. the metrics are judged against `[verdict]` (`experiments.verdict`): `metrics["verdict"]`.

Example:
  >>> import experiments
  >>> m = experiments.run("quickstart", overrides=["rollout.n_rollouts=2"])
  >>> m["placement_error"]["mean"], m["verdict"]["passed"]   # m; within [verdict]
"""

import contextlib
import dataclasses
import json
import os
import sys
import threading
import time
from pathlib import Path

from experiments import config as config_lib
from experiments import compiling, estimate, outputs, plausibility, record, report, verdict
from experiments.config import Config, ConfigError
from experiments.progress import Progress

PROG = "tpgmm-experiments"


def warn(message: str) -> None:
  """A one-line warning on stderr."""
  sys.stderr.write(f"{PROG}: warning: {message}\n")


def resolve_runner(kind: str):
  """The `run(ctx, out_dir, recorder, progress) -> metrics` function of a kind."""
  from experiments import runners  # lazy: `import experiments` stays jax-free
  return runners.RUNNERS[kind]


@contextlib.contextmanager
def _fast_compile_flags(config: Config):
  """XLA's fast-compile flags in `XLA_FLAGS` for the run, when no jax backend has started
  (XLA reads them when it starts; a fresh process): every compile gets them. `XLA_FLAGS` is
  restored afterwards. experiments' own jitted functions get them as compiler options
  either way (`experiments.compiling`)."""
  from jax._src import xla_bridge  # lazy: `import experiments` stays jax-free
  before = os.environ.get("XLA_FLAGS")
  if config.experiment.fast_compile and not xla_bridge.backends_are_initialized():
    extra = compiling.xla_flags()
    if extra not in (before or ""):
      os.environ["XLA_FLAGS"] = f"{before or ''} {extra}".strip()
  try:
    yield
  finally:
    if before is None:
      os.environ.pop("XLA_FLAGS", None)
    else:
      os.environ["XLA_FLAGS"] = before


@contextlib.contextmanager
def jax_settings(config: Config):
  """The run's dtype and persistent compilation cache, restored afterwards.

  float64 configs switch `jax_enable_x64` on for the run only. The compilation cache
  (`TPGMM_JAX_CACHE`, default ~/.cache/tpgmm-jax/xla; `off` disables) makes reruns start
  fast; a cache directory the caller set already is kept as it is.
  """
  import jax  # lazy: `import experiments` stays jax-free
  from jax._src import compilation_cache
  x64 = bool(jax.config.jax_enable_x64)
  cache = os.environ.get("TPGMM_JAX_CACHE", str(Path.home() / ".cache" / "tpgmm-jax" / "xla"))
  own_cache = cache.lower() not in ("off", "0", "") and not jax.config.jax_compilation_cache_dir
  min_time = jax.config.jax_persistent_cache_min_compile_time_secs
  if config.experiment.dtype == "float64":
    jax.config.update("jax_enable_x64", True)
  if own_cache:
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    compilation_cache.reset_cache()  # read the directory afresh, whatever was compiled before
  try:
    yield
  finally:
    jax.config.update("jax_enable_x64", x64)
    if own_cache:
      jax.config.update("jax_compilation_cache_dir", None)
      jax.config.update("jax_persistent_cache_min_compile_time_secs", min_time)
      compilation_cache.reset_cache()


def load_config(config_or_path, overrides=()) -> tuple[Config, str]:
  """(Config, name) from a Config, a shipped config's name or a TOML path, with overrides."""
  if isinstance(config_or_path, Config):
    return config_lib.override(config_or_path, tuple(overrides)), config_or_path.experiment.kind
  return config_lib.load(str(config_or_path), tuple(overrides))


SEED_LIMIT = 2 ** 63  # jax's PRNG seeds are signed 64-bit integers


def check_inputs(config: Config, *, connect: str | None = None, figures: bool = False,
                 spawn: bool = False) -> float:
  """Every input problem found before anything runs, as a ConfigError (the demonstrations'
  plausibility included, `experiments.plausibility`). Returns their duration, s."""
  if config.experiment.seed >= SEED_LIMIT:
    raise ConfigError(f"experiment.seed: expected a value < 2^63 (a 64-bit seed), got "
                      f"{config.experiment.seed}")
  if connect:
    try:
      record.parse_url(connect)
    except ValueError as e:
      raise ConfigError(f"--connect: {e}") from None
  duration = config.demos.duration
  planar = config.rollout.robot == "planar"  # quickstart/paper record any robot (world.World)
  kind = config.experiment.kind
  for key, on in (("--figures", figures), ("--spawn", spawn), ("--connect", connect),
                  ("record.enabled", config.record.enabled)):
    if on and planar and kind in ("sweep", "tune"):  # the key that asks for it is named
      fix = "set it to false" if key == "record.enabled" else "run without it"
      raise ConfigError(f"{key}: the {kind} recording shows the arms in 3-D; {fix} for the "
                        "planar robot (rollout.robot = planar)")
  if config.rollout.human == "optimal" and config.rollout.robot in ("wam", "arm3"):
    raise ConfigError(
        "rollout.human: 'optimal' (Eq. (19)'s partner) is not supported on the arms: on the "
        "shipped quickstart 5 of its 13 rollouts diverged (joints at their torque limits) "
        "with the end-effector within 1 cm of the reference while the wrist joints turned "
        "at several rad/s, a motion Eq. (16)'s task-space model, and so its stability "
        "margins (positive with this partner too), cannot see; use rollout.human = bell, "
        "or the planar robot")
  if config.demos.source == "npz" and not config.model.path:
    from experiments import data  # lazy: `import experiments` stays jax-free
    demos = data.from_npz(config.demos.path)
    plausibility.check(demos, config.rollout.robot, "demos.path")
    duration = _duration(demos)
  if config.model.path:
    from experiments import saved  # lazy: `import experiments` stays jax-free
    loaded = saved.load(config.model.path)
    check_saved_robot(config, loaded.demos, config.model.path)
    plausibility.check(loaded.demos, config.rollout.robot, "model.path")
    duration = _duration(loaded.demos)
  if figures:
    try:
      import experiments.figures  # noqa: F401  (lazy: matplotlib, optional)
    except ImportError as e:
      raise ConfigError(f"--figures: needs matplotlib (pip install -e '.[figures]'): {e}") from None
  return duration


def _duration(demos) -> float:
  """s, the longest demonstration's time span."""
  t = demos.data[..., 0]
  return float((t[:, -1] - t[:, 0]).max())


def check_size(config: Config, duration: float, progress: Progress) -> estimate.Estimate:
  """Refuses (ConfigError) a run that cannot fit in memory; shows the estimate's line."""
  import jax  # lazy: `import experiments` stays jax-free
  kind = config.experiment.kind
  wanted = config.sweep.n_devices if kind == "sweep" else config.tune.n_devices
  n_devices = (wanted or len(jax.devices())) if kind in ("sweep", "tune") else 1
  est = estimate.estimate(config, duration, n_devices)
  available, where = estimate.available_bytes()
  estimate.check(est, available, where)
  progress.message(estimate.describe(est, where))
  return est


def check_saved_robot(config: Config, demos, path) -> None:
  """A saved model's demonstrations are for this run's robot: D = 7 for the planar robot,
  10 for the arms; the robot its run used (the `config.toml` beside it) is named."""
  want = 7 if config.rollout.robot == "planar" else 10
  got = demos.data.shape[-1]
  if got == want:
    return
  beside = Path(path) if Path(path).is_dir() else Path(path).parent
  saved_for = "'planar'" if got == 7 else "'wam' or 'arm3'"
  try:
    saved_for = repr(config_lib.load(str(beside / "config.toml"))[0].rollout.robot)
  except ConfigError:
    pass
  raise ConfigError(f"model.path: {str(path)!r} was saved for robot {saved_for} (D = {got}); "
                    f"rollout.robot = {config.rollout.robot!r} needs D = {want}: set "
                    f"rollout.robot to the model's robot or learn a new model")


def _sinks(config: Config, name: str, stage: Path, spawn: bool, connect: str | None,
           figures: bool) -> list:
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
    from experiments import figures as figures_lib  # lazy: matplotlib, optional
    sinks.append(figures_lib.FigureRecorder(stage))
  return sinks


def relative_paths(config: Config, run_dir: Path | None) -> Config:
  """The config with `demos.path` / `model.path` relative to the run folder where the file
  lies in the run folder's parent tree (a moved `runs/` folder still reproduces); absolute
  otherwise. `config.load` reads relative paths against the config file's folder."""
  if run_dir is None:
    return config
  run_dir = Path(run_dir).absolute()
  changes = {}
  for section in config_lib.PATH_KEYS:
    table = getattr(config, section)
    if not table.path:
      continue
    path = Path(table.path).absolute()
    if path.is_relative_to(run_dir.parent):
      changes[section] = dataclasses.replace(table, path=os.path.relpath(path, run_dir))
  return dataclasses.replace(config, **changes) if changes else config


def run(config_or_path, overrides=(), out=None, *, figures: bool = False, spawn: bool = False,
        connect: str | None = None, quiet: bool = True, name: str | None = None,
        log=None) -> dict:
  """Runs an experiment; returns its metrics (also written as `metrics.json` in `out`).

  Args:
    config_or_path: a `Config`, a shipped config's name (`quickstart`) or a TOML path.
    overrides: `section.key=value` strings, as `--set`.
    out: the run folder (created, or its earlier run's files replaced); None keeps nothing.
    figures: also write the PNGs of Figs. 3-7 (matplotlib). spawn / connect: stream to a
      Rerun viewer. quiet: no progress on stderr. name: the run's name (default: the
      config's). log: a file that gets every progress line, timestamped, as it happens
      (appended; quiet or not).

  Returns:
    dict: the kind's metrics, `wall_s`, `timings_s` and `verdict` (`experiments.verdict.judge`:
    `passed` and one line per `[verdict]` bound breached).

  Raises:
    ConfigError: a config or input problem (before anything is computed or written), one
      found later (then nothing is left in `out`), or another run writing into `out`.
    KeyboardInterrupt: Ctrl-C, raised within a fraction of a second (`interruptible`).
  """
  from tpgmm_jax import runtime  # lazy: `import experiments` stays jax-free
  config, config_name = load_config(config_or_path, overrides)
  name = name or config_name
  duration = check_inputs(config, connect=connect, figures=figures, spawn=spawn)
  out_dir = outputs.check(out) if out is not None else None
  if log is not None:
    try:
      open(log, "a", encoding="utf-8").close()
    except OSError as e:
      raise ConfigError(f"--log: {str(log)!r} cannot be written ({e.strerror})") from None
  runtime.setup()
  progress = Progress(quiet=quiet, log=log)

  def work():
    with _fast_compile_flags(config), jax_settings(config), outputs.staged(out_dir) as stage:
      try:
        est = check_size(config, duration, progress)
        return _run(config, name, stage, out_dir, progress, spawn, connect, figures, est)
      finally:
        progress.close()

  return interruptible(work, progress)


def interruptible(fn, progress: Progress):
  """`fn()`, in a worker thread when called from the main thread, so that Ctrl-C returns at
  once: the run's staging folder and lock are removed (`out` left as it was), the run is
  cancelled (its thread stops at its next stage boundary or chunk, `progress.Cancelled`;
  XLA cannot be interrupted mid-computation) and KeyboardInterrupt is raised here."""
  if threading.current_thread() is not threading.main_thread():
    return fn()
  result = {}

  def target():
    try:
      result["value"] = fn()
    except BaseException as e:  # re-raised in the caller's thread
      result["error"] = e

  worker = threading.Thread(target=target, name="tpgmm-run", daemon=True)
  worker.start()
  try:
    while worker.is_alive():
      worker.join(0.1)
  except KeyboardInterrupt:
    progress.cancel()
    outputs.abandon()
    raise
  if "error" in result:
    raise result.pop("error")
  return result["value"]


def _run(config, name, stage, out_dir, progress, spawn, connect, figures, est) -> dict:
  config_lib.write_toml(relative_paths(config, out_dir), stage / "config.toml")
  from experiments import pipeline  # lazy: `import experiments` stays jax-free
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
             "wall_s": time.perf_counter() - start, "timings_s": dict(progress.timings),
             "estimate": {"memory_gb": est.bytes / 1e9, "wall_s": est.seconds}}
  metrics["verdict"] = verdict.judge(metrics, config.verdict)
  (stage / "metrics.json").write_text(json.dumps(report.jsonable(metrics), indent=2) + "\n")
  return metrics
