"""Memory and time of a run from its sizes, before anything compiles.

A run's cost grows with its lanes (rollouts simulated at once), its control steps T (the
demonstrations' duration over `rollout.control_dt`) and its physics sub-steps per control
step; the controllers (GMR and a CARE per step, Eq. (18)-(22)) grow with the frame sets
times T. The constants are measured on the tuned CPU (2 cores, quickstart on the WAM, float32,
the fast-compile flags: 1.37 GB peak at 9 lanes, 1.48 GB at 41, T = 1000; simulation 22.6 s
and 32.7 s, controllers 2.2 s and 12.1 s): an estimate within a factor of about 2-3, to
refuse what cannot fit and to say how long a run takes, not to plan a cluster.

`estimate(config, duration)` gives the figures; `check` refuses a run whose memory exceeds
what the machine has (one `ConfigError` line naming the key that sets the size).
"""

import math
import os
from typing import NamedTuple

from experiments.config import Config, ConfigError
from experiments.config_check import gradient_on

BASE_BYTES = 1.4e9  # the process with jax, MuJoCo and the compiled programs
BYTES_PER_LANE_STEP = 3.3e3  # float32; a lane's trajectory, gains and temporaries per step
# A sweep's or tune's lane keeps no trajectory: its gains (about 150 numbers a step, the
# Riccati solution included) and the rollout's carry; from the arrays' sizes, not measured.
BATCH_BYTES_PER_LANE_STEP = 0.8e3
S_PER_PHYSICS_STEP = 63e-6  # one lane's physics step (MJX on the CPU), s
S_PER_CONTROLLER_STEP = 0.33e-3  # one frame set's GMR and CARE at one control step, s
COMPILE_S = 25.0  # the teacher's, the controllers' and the rollouts' traces and compiles
GRADIENT_COST = 15.0  # a tune step's rollout with its gradient (checkpointed), in rollouts
# a tune step with the plant's gradient (`tune.gradient = "shaped"`): the arm's forward pass
# where the plant accepts, plus the plant's passes (the small CPU case: 3.9 s a step for 8
# rollouts, 1.5 x their forward pass)
PLANT_STEP_COST = 1.5


class Estimate(NamedTuple):
  """What a run needs: `bytes` of memory at its peak, `seconds` of wall time, the `lanes`
  simulated at once, the `rollouts` simulated in all, the `steps` T, and `key`: the config
  key that sets the lanes."""
  bytes: float
  seconds: float
  lanes: int
  rollouts: int
  steps: int
  key: str


def estimate(config: Config, duration: float, n_devices: int = 1) -> Estimate:
  """The estimate of `config` for demonstrations of `duration` s on `n_devices` devices."""
  ro = config.rollout
  steps = max(1, math.ceil(duration / ro.control_dt - 1e-9))
  n_sub = max(1, round(ro.control_dt / ro.physics_dt))
  kind = config.experiment.kind
  if kind == "sweep":
    sw = config.sweep
    points = len(sw.r_scales) * len(sw.ratios) * len(sw.shapes) * len(sw.n_components)
    per_device = math.ceil(sw.n_rollouts * points / n_devices)
    lanes = min(sw.chunk_size or per_device, per_device)
    rollouts = points * sw.n_rollouts
    frame_sets, key = rollouts, "sweep.chunk_size"
  elif kind == "tune":
    tu = config.tune
    lanes = math.ceil(tu.n_train_frames / n_devices) * (1 if tu.checkpoint else 4)
    evaluated = (tu.n_train_frames + tu.n_heldout_frames) * (2 + len(tu.grid_r))
    cost = GRADIENT_COST if gradient_on(config) == "arm" else PLANT_STEP_COST
    rollouts = round(tu.steps * tu.n_train_frames * cost) + evaluated
    frame_sets, key = rollouts, "tune.n_train_frames"
  else:
    pt = config.perturbation
    axes = len(pt.axes) if pt.enabled else 0
    n_push = min(pt.n_frames, ro.n_rollouts) if axes else 0
    lanes = ro.n_rollouts + 1 + axes + n_push * axes
    rollouts, frame_sets, key = lanes, ro.n_rollouts + 1, "rollout.n_rollouts"
  width = 2 if config.experiment.dtype == "float64" else 1
  per_step = BATCH_BYTES_PER_LANE_STEP if kind in ("sweep", "tune") else BYTES_PER_LANE_STEP
  memory = BASE_BYTES + width * per_step * lanes * steps
  seconds = COMPILE_S + (rollouts * steps * n_sub * S_PER_PHYSICS_STEP
                         + frame_sets * steps * S_PER_CONTROLLER_STEP) / n_devices
  return Estimate(memory, seconds, lanes, rollouts, steps, key)


def available_bytes() -> tuple[float, str]:
  """(bytes, where): the memory a run may use: the first device's limit on an accelerator,
  else the host's available memory (`MemAvailable`)."""
  import jax  # lazy: `import experiments` stays jax-free
  device = jax.devices()[0]
  stats = device.memory_stats() if device.platform != "cpu" else None
  if stats and stats.get("bytes_limit"):
    return float(stats["bytes_limit"]), f"one {device.device_kind}"
  try:
    with open("/proc/meminfo") as f:
      for line in f:
        if line.startswith("MemAvailable:"):
          return float(line.split()[1]) * 1024.0, "this machine (available)"
  except OSError:
    pass
  return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")), "this machine"


def _size(n: float) -> str:
  return f"{n / 1e9:.3g} GB" if n >= 1e8 else f"{n / 1e6:.3g} MB"


def clock(seconds: float) -> str:
  """A duration in words: `45 s`, `12 min`, `3.2 h`."""
  return (f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} min"
          if seconds < 5400 else f"{seconds / 3600:.1f} h")


def check(est: Estimate, available: float, where: str) -> None:
  """Raises one `ConfigError` line, naming `est.key`, when the run cannot fit `available`."""
  if est.bytes <= available:
    return
  fit = max(0, int((available - BASE_BYTES) / (est.bytes - BASE_BYTES) * est.lanes))
  raise ConfigError(f"{est.key}: {est.lanes} rollouts at once over {est.steps} control steps "
                    f"need about {_size(est.bytes)} of memory; {where} has "
                    f"{_size(available)}: lower {est.key} (about {fit} fit) or the "
                    f"demonstrations' duration")


def describe(est: Estimate, where: str) -> str:
  """The line shown before a run starts."""
  return (f"estimate: about {_size(est.bytes)} of memory ({where}) and {clock(est.seconds)} "
          f"on this CPU's timings ({est.rollouts} rollouts of {est.steps} steps; rough)")
