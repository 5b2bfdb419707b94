"""Config validation: a parsed TOML document into a `Config`, each key checked against its
field's type, range and choices, then the cross-key rules; every error one `ConfigError` line
naming the key."""

import dataclasses
import math
import typing
from typing import Any

from experiments.config_kinds import KINDS
from experiments.config_schema import Config, ConfigError, ExperimentConfig


def type_name(tp) -> str:
  """A field type in words: `integer`, `list of number`, ..."""
  if typing.get_origin(tp) is tuple:
    return f"list of {type_name(typing.get_args(tp)[0])}"
  return {int: "integer", float: "number", bool: "boolean", str: "string"}[tp]


def article(name: str) -> str:
  """`name` with its indefinite article."""
  return ("an " if name[0] in "aeiou" else "a ") + name


def _check_value(key: str, value, tp, meta):
  """Returns `value` converted to `tp` (lists to tuples, ints to floats); raises ConfigError."""
  if typing.get_origin(tp) is tuple:
    if not isinstance(value, (list, tuple)):
      raise ConfigError(f"{key}: expected {article(type_name(tp))}, got {value!r}")
    if len(value) < meta["min_len"]:
      raise ConfigError(f"{key}: expected at least {meta['min_len']} element(s), got none")
    inner = typing.get_args(tp)[0]
    return tuple(_check_value(f"{key}[{i}]", v, inner, meta) for i, v in enumerate(value))
  ok = (isinstance(value, tp) and not (tp is int and isinstance(value, bool))) or (
      tp is float and isinstance(value, int) and not isinstance(value, bool))
  if not ok:
    raise ConfigError(f"{key}: expected {article(type_name(tp))}, got {value!r}")
  if tp is float:
    value = float(value)
    if not math.isfinite(value):
      raise ConfigError(f"{key}: expected a finite number, got {value!r}")
  if meta["choices"] is not None and value not in meta["choices"]:
    raise ConfigError(f"{key}: expected one of {' | '.join(meta['choices'])}, got {value!r}")
  lo, hi = meta["lo"], meta["hi"]
  if lo is not None and (value < lo or (meta["lo_open"] and value == lo)):
    raise ConfigError(f"{key}: expected a value {'>' if meta['lo_open'] else '>='} {lo}, "
                      f"got {value!r}")
  if hi is not None and value > hi:
    raise ConfigError(f"{key}: expected a value <= {hi}, got {value!r}")
  return value


def section_types(cls) -> dict[str, Any]:
  """Field name -> type of a section dataclass (or of `Config`: section name -> class)."""
  return typing.get_type_hints(cls)


def _build_section(name: str, cls, table) -> Any:
  if not isinstance(table, dict):
    raise ConfigError(f"{name}: expected a table [{name}], got {table!r}")
  fields = {f.name: f for f in dataclasses.fields(cls)}
  types = section_types(cls)
  for key in table:
    if key not in fields:
      raise ConfigError(f"{name}.{key}: unknown key (known: {', '.join(fields)})")
  values = {k: _check_value(f"{name}.{k}", v, types[k], fields[k].metadata)
            for k, v in table.items()}
  return cls(**values)


def from_dict(raw: dict) -> Config:
  """Validates a parsed TOML document into a `Config`; raises ConfigError (one line)."""
  sections = {f.name: f.type for f in dataclasses.fields(Config)}
  types = section_types(Config)
  for name in raw:
    if name not in sections:
      raise ConfigError(f"{name}: unknown section (known: {', '.join(sections)})")
  experiment = _build_section("experiment", ExperimentConfig, raw.get("experiment", {}))
  used = KINDS[experiment.kind].sections
  for name in raw:
    if name not in used:
      raise ConfigError(f"{name}: section not used by experiment.kind = "
                        f"{experiment.kind!r} (it reads {', '.join(used)})")
  built = {name: _build_section(name, types[name], raw.get(name, {})) for name in sections}
  return check_consistency(Config(**built))


def plant_is_exact(rollout) -> bool:
  """Whether the rollout's closed loop is Eq. (16), the task-space plant `sims.robots.shaped`
  stands for: an arm (not the planar robot) with inertia shaping, fed back the compensated
  force."""
  return (rollout.robot != "planar" and rollout.inertia_shaping
          and rollout.force_feedback == "compensated")


def gradient_on(config) -> str:
  """"shaped" or "arm": `tune.gradient`, with "auto" resolved (shaped where
  `plant_is_exact`)."""
  g = config.tune.gradient
  if g != "auto":
    return g
  return "shaped" if plant_is_exact(config.rollout) else "arm"


def check_consistency(config: Config) -> Config:
  """Cross-key checks, after each key was checked on its own."""
  if config.demos.source == "npz" and not config.demos.path:
    raise ConfigError("demos.path: required when demos.source = 'npz'")
  lag = config.rollout.partner_lag
  if lag and (len(lag) != 2 or lag[0] > lag[1]):
    raise ConfigError(f"rollout.partner_lag: expected [] or [lo, hi] with lo <= hi (s), got "
                      f"{list(lag)}")
  ro = config.rollout
  moving = {"control.phase": config.control.phase != "time", "rollout.partner_tempo":
            bool(ro.partner_tempo), "rollout.partner_pause": bool(ro.partner_pause),
            "rollout.target_shift": bool(ro.target_shift)}
  if config.experiment.kind in ("sweep", "tune"):
    for key, on in moving.items():
      if on:
        raise ConfigError(f"{key}: the {config.experiment.kind} kind runs time-driven partners "
                          "at the demonstrations' tempo and fixed frames; it is read by the "
                          "reproduce kind and `python -m experiments.phase_study`")
  for key, value, n in (("rollout.partner_tempo", ro.partner_tempo, (2,)),
                        ("rollout.partner_pause", ro.partner_pause, (2,)),
                        ("rollout.target_shift", ro.target_shift, (2, 3))):
    if value and len(value) not in n:
      raise ConfigError(f"{key}: expected [] or {' or '.join(map(str, n))} values, got "
                        f"{list(value)}")
  if ro.partner_tempo and not 0 < ro.partner_tempo[0] <= ro.partner_tempo[1]:
    raise ConfigError(f"rollout.partner_tempo: expected [lo, hi] with 0 < lo <= hi, got "
                      f"{list(ro.partner_tempo)}")
  if config.tune.smooth_constraints and config.tune.chance_constraints:
    raise ConfigError("tune.chance_constraints: one estimate of the budgets on new frames at a "
                      "time; tune.smooth_constraints is on too")
  if (config.experiment.kind == "tune" and config.tune.gradient == "shaped"
      and not plant_is_exact(ro)):
    raise ConfigError("tune.gradient: 'shaped' takes the gradient on an arm's Eq. (16) plant, "
                      "which needs rollout.robot an arm (wam, arm3), rollout.inertia_shaping = "
                      "true and rollout.force_feedback = 'compensated'; expected 'arm' or 'auto'")
  if config.model.path and config.experiment.kind == "sweep":
    raise ConfigError("model.path: not used by sweeps (they fit every K of sweep.n_components)")
  if config.rollout.control_dt < config.rollout.physics_dt:
    raise ConfigError(f"rollout.control_dt: expected >= rollout.physics_dt = "
                      f"{config.rollout.physics_dt}, got {config.rollout.control_dt}")
  if config.demos.source == "sim":
    ratio = config.demos.duration / config.demos.n_steps / config.rollout.physics_dt
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
      raise ConfigError(f"demos.n_steps: the sampling period demos.duration / demos.n_steps = "
                        f"{config.demos.duration / config.demos.n_steps:g} s must be a whole "
                        f"multiple of rollout.physics_dt = {config.rollout.physics_dt:g} s")
  ratio = config.rollout.control_dt / config.rollout.physics_dt
  if abs(ratio - round(ratio)) > 1e-6:
    raise ConfigError(f"rollout.control_dt: expected a whole multiple of rollout.physics_dt = "
                      f"{config.rollout.physics_dt:g}, got {config.rollout.control_dt:g}")
  for key, shape in [("control.shape", config.control.shape)] + [
      (f"sweep.shapes[{i}]", s) for i, s in enumerate(config.sweep.shapes)]:
    if len(shape) not in (2, 3):  # d of the robot's task space: `pipeline.make_env` checks it
      raise ConfigError(f"{key}: expected d values (x1, x2, x3; planar: x1, x2), got "
                        f"{len(shape)}")
  if len(config.control.cov_floor) != 3:
    raise ConfigError(f"control.cov_floor: expected 3 values (position, velocity, force), "
                      f"got {len(config.control.cov_floor)}")
  return config
