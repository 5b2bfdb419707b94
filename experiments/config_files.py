"""Config files and overrides: shipped names or paths to TOML, `--set section.key=value`,
and the resolved config written back as TOML with every key's comment, so that a run's
`config.toml` reproduces it exactly."""

import dataclasses
import json
import tempfile
import tomllib
from pathlib import Path

from experiments.config_check import article, from_dict, section_types, type_name
from experiments.config_kinds import KINDS
from experiments.config_schema import Config, ConfigError

CONFIG_DIR = Path(__file__).parent / "configs"


def resolve_path(name_or_path: str) -> Path:
  """A shipped config's name (`quickstart`) or a path to a TOML file."""
  path = Path(name_or_path)
  if path.suffix != ".toml" and (CONFIG_DIR / f"{name_or_path}.toml").is_file():
    return CONFIG_DIR / f"{name_or_path}.toml"
  if not path.is_file():
    shipped = ", ".join(sorted(p.stem for p in CONFIG_DIR.glob("*.toml")))
    raise ConfigError(f"config: no such file or shipped config {name_or_path!r} "
                      f"(shipped: {shipped})")
  return path


def parse_override(text: str) -> tuple[str, str, str]:
  """`section.key=value` -> (section, key, value text); raises ConfigError on bad syntax."""
  lhs, sep, value = text.partition("=")
  parts = lhs.strip().split(".")
  if not sep or len(parts) != 2 or not all(parts):
    raise ConfigError(f"--set {text!r}: expected section.key=value (e.g. model.n_components=5)")
  return parts[0], parts[1], value.strip()


def _coerce(key: str, text: str, tp):
  """Parses the text of an override as a TOML value; a bare word is a string."""
  if tp is str and not text.startswith(('"', "'")):
    return text
  try:
    return tomllib.loads(f"v = {text}")["v"]
  except tomllib.TOMLDecodeError:
    raise ConfigError(f"{key}: cannot read {text!r} as {article(type_name(tp))}") from None


PATH_KEYS = ("demos", "model", "frames")  # sections whose `path` key names a file


def load(name_or_path: str, overrides: tuple[str, ...] = ()) -> tuple[Config, str]:
  """Reads, overrides and validates a config. Returns (config, config name).

  Relative `demos.path` / `model.path` in a file are resolved against the file's folder; in
  an override, against the working directory.
  """
  path = resolve_path(name_or_path)
  try:
    raw = tomllib.loads(path.read_bytes().decode("utf-8"))
  except UnicodeDecodeError as e:
    raise ConfigError(f"config {str(path)!r}: not a UTF-8 text file (byte {e.start}: "
                      f"{e.reason}); TOML files are UTF-8") from None
  except OSError as e:
    raise ConfigError(f"config {str(path)!r}: cannot be read ({e.strerror})") from None
  except tomllib.TOMLDecodeError as e:
    raise ConfigError(f"config {path}: invalid TOML: {e}") from None
  for section in PATH_KEYS:
    table = raw.get(section)
    if isinstance(table, dict) and isinstance(table.get("path"), str) and table["path"]:
      table["path"] = str((path.parent / table["path"]).resolve())
  types = section_types(Config)
  for text in overrides:
    section, key, value = parse_override(text)
    if section not in types:
      raise ConfigError(f"{section}: unknown section (known: {', '.join(types)})")
    hints = section_types(types[section])
    if key not in hints:
      raise ConfigError(f"{section}.{key}: unknown key (known: {', '.join(hints)})")
    table = raw.setdefault(section, {})
    if not isinstance(table, dict):
      raise ConfigError(f"{section}: expected a table [{section}]")
    table[key] = _coerce(f"{section}.{key}", value, hints[key])
    if section in PATH_KEYS and key == "path" and table[key]:
      table[key] = str(Path(table[key]).resolve())
  return from_dict(raw), path.stem


def override(config: Config, overrides: tuple[str, ...] = ()) -> Config:
  """A Config with `--set`-style overrides applied (validated as `load` does)."""
  if not overrides:
    return config
  with tempfile.TemporaryDirectory() as tmp:
    path = Path(tmp) / "config.toml"
    write_toml(config, path)
    return load(str(path), tuple(overrides))[0]


def toml_value(value) -> str:
  """A config value as TOML text."""
  if isinstance(value, bool):
    return "true" if value else "false"
  if isinstance(value, (int, float)):
    return repr(value)
  if isinstance(value, str):
    return json.dumps(value)
  return "[" + ", ".join(toml_value(v) for v in value) + "]"


def to_toml(config: Config) -> str:
  """The resolved config as TOML, the sections its kind reads, each key with its comment."""
  used = KINDS[config.experiment.kind].sections
  lines = ["# Resolved experiment config (every key, defaults included); runs as it is."]
  for name in (f.name for f in dataclasses.fields(Config) if f.name in used):
    section = getattr(config, name)
    lines += ["", f"[{name}]"]
    for f in dataclasses.fields(section):
      lines += [f"# {f.metadata['doc']}", f"{f.name} = {toml_value(getattr(section, f.name))}"]
  return "\n".join(lines) + "\n"


def write_toml(config: Config, path: Path) -> None:
  """Writes `to_toml(config)` to `path`."""
  Path(path).write_text(to_toml(config))
