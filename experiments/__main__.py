"""The command line, a thin wrapper around `experiments.run` (console script
`tpgmm-experiments`):

  python -m experiments run CONFIG [--out DIR] [--set KEY=VALUE ...] [--figures] [--quiet]
                                   [--log FILE] [--allow-unstable]
  python -m experiments list         the shipped configs, one line each
  python -m experiments keys         every config key: meaning, unit, default
  python -m experiments show RUN     a saved run's summary (its metrics.json)

CONFIG is a path to a TOML file or the name of a shipped config (`quickstart`, `paper`,
`sweep`, `tune`). The run writes into `--out` (default `runs/<config name>`): `config.toml`
(resolved), `metrics.json`, `model.npz` (learned model, reference and gains; reuse with
`--set model.path=DIR/model.npz`), `recording.rrd` (unless streamed), the kind's own files
(`sweep.csv`) and, with `--figures`, PNG plots. Exit codes: 0 done; 2 a config, input or
output error, or another run writing into the same `--out` (one line on stderr naming the
key, nothing written); 3 the run finished outside the physical bounds of its `[verdict]`
section (a banner names the bound and by how much; `--allow-unstable`: 0, the banner stays;
a sweep fails only when every grid point does); 4 the tune watchdog ended a stuck run; 130
interrupted (the first Ctrl-C ends the run within seconds, its `--out` left as it was).
Progress goes to stderr and, with `--log FILE`, timestamped to FILE as it happens.

`list`, `keys`, `show` and `--help` import neither jax nor the simulation.
"""

import argparse
import dataclasses
import json
import os
import re
import sys
from pathlib import Path

from experiments import config as config_lib
from experiments import report, verdict as verdict_lib
from experiments.api import PROG, run as run_experiment
from experiments.config import ConfigError


class _Parser(argparse.ArgumentParser):
  def error(self, message):  # one line, exit 2, like config errors
    sys.stderr.write(f"{PROG}: error: {message}\n")
    sys.exit(2)


def _parser() -> argparse.ArgumentParser:
  p = _Parser(prog=PROG, description="Run tpgmm-jax experiments from TOML configs.")
  sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
  r = sub.add_parser("run", help="run an experiment config")
  r.add_argument("config", help="path to a .toml file or a shipped config's name "
                 f"({', '.join(sorted(c.stem for c in config_lib.CONFIG_DIR.glob('*.toml')))})")
  r.add_argument("--out", type=Path, help="output folder (default: runs/<config name>); an "
                 "earlier run's files in it are replaced")
  r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                 help="override a config key, e.g. --set model.n_components=5 (repeatable); "
                 "`python -m experiments keys` lists them")
  live = r.add_mutually_exclusive_group()
  live.add_argument("--spawn", action="store_true", help="stream to a new Rerun viewer")
  live.add_argument("--connect", metavar="URL", help="stream to a running Rerun viewer "
                    "(e.g. rerun+http://127.0.0.1:9876/proxy)")
  r.add_argument("--figures", action="store_true", help="also write PNGs of Figs. 3-7 "
                 "(needs matplotlib: pip install -e '.[figures]')")
  r.add_argument("--quiet", action="store_true", help="no progress output")
  r.add_argument("--log", type=Path, metavar="FILE", help="also write the progress lines, "
                 "timestamped, to FILE as they happen (appended; with --quiet too)")
  r.add_argument("--allow-unstable", action="store_true", help="exit 0 even when the run is "
                 "outside the physical bounds of [verdict] (the banner is shown either way)")
  sub.add_parser("list", help="list the shipped configs, one line each")
  sub.add_parser("keys", help="every config key with its meaning, unit and default")
  s = sub.add_parser("show", help="print a saved run's summary")
  s.add_argument("run", type=Path, help="a run folder (or its metrics.json)")
  return p


def describe_configs() -> list[str]:
  """One line per shipped config: its name and the first sentence of its leading comment."""
  lines = []
  for path in sorted(config_lib.CONFIG_DIR.glob("*.toml")):
    words = []
    for line in path.read_text().splitlines():
      if not line.startswith("#"):
        break
      words += line.lstrip("#").split()
      if line.rstrip().endswith("."):
        break
    text = " ".join(words)
    if text.startswith(f"{path.stem}:"):
      text = text[len(path.stem) + 1:].strip()
    lines.append(f"{path.stem:<12} {re.split(r'[.] +(?=[A-Z])', text)[0].rstrip('.')}")
  return lines


def describe_keys() -> list[str]:
  """Every key of the schema: `section.key = default  # type; meaning (unit)`."""
  lines = []
  for section in dataclasses.fields(config_lib.Config):
    cls = section.default.__class__
    hints = config_lib.section_types(cls)
    lines.append(f"[{section.name}]")
    for f in dataclasses.fields(cls):
      default = config_lib.toml_value(f.default)
      kind = config_lib.type_name(hints[f.name])
      lines.append(f"  {section.name}.{f.name} = {default}  ({kind}) {f.metadata['doc']}")
  return lines


def show(path: Path) -> str:
  """The summary of a saved run (its metrics.json)."""
  file = path / "metrics.json" if path.is_dir() else path
  if not file.is_file():
    raise ConfigError(f"show: no metrics.json at {str(file)!r} (not a run folder)")
  try:
    metrics = json.loads(file.read_bytes().decode("utf-8"))
  except (UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ConfigError(f"show: {str(file)!r} is not a metrics file ({e})") from None
  except OSError as e:
    raise ConfigError(f"show: {str(file)!r} cannot be read ({e.strerror})") from None
  if not isinstance(metrics, dict):
    raise ConfigError(f"show: {str(file)!r} is not a metrics file (a JSON "
                      f"{type(metrics).__name__}, expected an object)")
  text = report.summary(file.parent.name, file.parent, metrics)
  lines = (metrics.get("verdict") or {}).get("failed") if isinstance(
      metrics.get("verdict"), dict) else None
  if lines:
    text += "\n  outside the physical bounds ([verdict]):\n" + "\n".join(
        f"    - {line}" for line in lines)
  return text


def _interruptible(fn):
  """`fn()`, an `experiments.run` (which runs in a worker thread, so that Ctrl-C comes back
  here at once with the run's staging folder and lock removed); the first Ctrl-C then ends
  the process (130) at once: XLA, mid-computation, cannot be interrupted, and a normal exit
  would wait for it."""
  try:
    return fn()
  except KeyboardInterrupt:
    sys.stderr.write(f"\n{PROG}: interrupted; the output folder is left as it was\n")
    sys.stderr.flush()
    sys.stdout.flush()
    os._exit(130)


def main(argv: list[str] | None = None) -> int:
  """Entry point; returns the exit code (2 for config / input errors, 3 for a failed run)."""
  args = _parser().parse_args(argv)
  if args.command == "run":
    from tpgmm_jax import runtime  # lazy: list, keys, show and --help stay jax-free
    runtime.setup()
  try:
    if args.command == "list":
      print("\n".join(describe_configs()))
      return 0
    if args.command == "keys":
      print("\n".join(describe_keys()))
      return 0
    if args.command == "show":
      print(show(args.run))
      return 0
    name = Path(args.config).stem
    out = args.out if args.out is not None else Path("runs") / name
    metrics = _interruptible(lambda: run_experiment(
        args.config, args.overrides, out, figures=args.figures, spawn=args.spawn,
        connect=args.connect, quiet=args.quiet, log=args.log))
  except ConfigError as e:
    message = " ".join(str(e).split())  # one line, whatever a wrapped message held
    sys.stderr.write(f"{PROG}: error: {message}\n")
    return 2
  except KeyboardInterrupt:
    sys.stderr.write(f"{PROG}: interrupted\n")
    return 130
  print(report.summary(name, out, metrics))
  verdict = metrics.get("verdict")
  if not isinstance(verdict, dict):
    verdict = verdict_lib.judge(metrics, config_lib.VerdictConfig())
  sys.stderr.write(verdict_lib.banner(verdict, PROG))
  if not verdict["passed"]:
    if args.allow_unstable:
      sys.stderr.write(f"{PROG}: --allow-unstable: exit 0 although the run failed\n")
      return 0
    return verdict_lib.EXIT_FAILED
  return 0


if __name__ == "__main__":
  sys.exit(main())
