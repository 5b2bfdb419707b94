"""Experiment configs: TOML files validated into typed, frozen dataclasses.

A config is a TOML file with one table per section (`[experiment]`, `[demos]`, ...). Every
key has a type, a default, a meaning and a unit and, where it makes sense, a range or a set
of choices. Loading checks all of it and raises `ConfigError` with a one-line message naming
the key; `--set section.key=value` overrides are coerced to the key's type and checked the
same way. `write_toml` writes the resolved config back, with every key's comment, so a run's
`config.toml` reproduces it exactly.

This module is the face of four, one job each:

  config_schema  the sections and their keys (`Config`, `opt`, `ConfigError`)
  config_kinds   `KINDS`: the sections each `experiment.kind` reads (its function:
                 `experiments.runners.RUNNERS`)
  config_check   validation (`from_dict`): each key, then the cross-key rules
  config_files   shipped names and paths, overrides, TOML in and out (`load`, `write_toml`)
"""

from experiments.config_check import check_consistency, from_dict, section_types, type_name
from experiments.config_files import (CONFIG_DIR, PATH_KEYS, load, override, parse_override,
                                      resolve_path, to_toml, toml_value, write_toml)
from experiments.config_kinds import COMMON_SECTIONS, KINDS, Kind
from experiments.config_schema import (Config, ConfigError, ControlConfig, DemosConfig,
                                       ExperimentConfig, ModelConfig, ObjectiveConfig,
                                       PerturbationConfig, RecordConfig, RolloutConfig,
                                       SweepConfig, TuneConfig, VerdictConfig, opt)

__all__ = [
    "CONFIG_DIR", "COMMON_SECTIONS", "Config", "ConfigError", "ControlConfig", "DemosConfig",
    "ExperimentConfig", "KINDS", "Kind", "ModelConfig", "ObjectiveConfig", "PATH_KEYS",
    "PerturbationConfig", "RecordConfig", "RolloutConfig", "SweepConfig", "TuneConfig",
    "VerdictConfig", "check_consistency", "from_dict", "load", "opt", "override",
    "parse_override", "resolve_path", "section_types", "to_toml", "toml_value", "type_name",
    "write_toml",
]
