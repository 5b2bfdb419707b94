"""The test suite on the accelerator: `benchmarks/gpu_run.sh tests`.

Runs `python -m pytest` (the suite's own selection: `-m 'not slow'`) on the default jax
backend, streams pytest's per-test lines, then prints the device, the versions and the
counts (passed / failed / errors / skipped), and writes:
  OUT/tests.xml           pytest's junit XML (only when pytest finishes)
  OUT/tests_summary.json  device, versions, counts, failed and skipped tests with reasons
Tests that need rerun-sdk (not on the GPU image) skip by themselves (tests/conftest.py).

Usage: python benchmarks/gpu_tests.py [--out DIR] [--timeout S] [--allow-cpu] [PYTEST ARGS...]
  e.g. python benchmarks/gpu_tests.py --out runs/gpu tests/test_gains.py -k float32
It refuses to run (exit 2) when jax's default backend is the CPU, unless --allow-cpu: CPU
results are not GPU results. Exit code: pytest's, or 124 when it ran past --timeout (the
counts printed are then those of the tests finished so far).
"""

import argparse
import collections
import importlib.metadata
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

PACKAGES = ("jax", "jaxlib", "jax-cuda13-plugin", "jax-cuda12-plugin", "numpy", "scipy",
            "mujoco", "mujoco-mjx", "optax", "pytest", "rerun-sdk")
# `-v` lines: "tests/test_x.py::test_y[param] PASSED  [ 10%]"
_LINE = re.compile(r"^(\S+::\S+) (PASSED|FAILED|ERROR|SKIPPED|XFAIL|XPASS)\b")
_KEYS = {"PASSED": "passed", "FAILED": "failed", "ERROR": "errors", "SKIPPED": "skipped",
         "XFAIL": "xfailed", "XPASS": "xpassed"}


def versions() -> dict:
  out = {"python": sys.version.split()[0]}
  for name in PACKAGES:
    try:
      out[name] = importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
      out[name] = None
  return out


def device(env) -> dict:
  """jax's default backend and devices, from a short subprocess (this one holds no GPU)."""
  code = ("import tpgmm_jax, jax, json; d = jax.devices(); print(json.dumps({'backend': "
          "jax.default_backend(), 'devices': [x.device_kind for x in d]}))")
  proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                        timeout=300)
  if proc.returncode != 0:
    return {"backend": None, "devices": [], "error": proc.stderr[-2000:]}
  return json.loads(proc.stdout.strip().splitlines()[-1])


def junit(path: Path) -> dict | None:
  """Counts, failed ids and skip reasons from pytest's junit XML (None if absent)."""
  import xml.etree.ElementTree as ET
  if not path.is_file():
    return None
  root = ET.parse(path).getroot()
  suite = root if root.tag == "testsuite" else root.find("testsuite")
  failed, skipped = [], collections.Counter()
  for case in suite.iter("testcase"):
    name = f"{case.get('classname')}::{case.get('name')}"
    for tag in ("failure", "error"):
      if case.find(tag) is not None:
        failed.append(f"{name} ({tag}: {(case.find(tag).get('message') or '')[:200]})")
    skip = case.find("skipped")
    if skip is not None:
      skipped[(skip.get("message") or "")[:160]] += 1
  n = {k: int(suite.get(k, 0)) for k in ("tests", "failures", "errors", "skipped")}
  n["passed"] = n["tests"] - n["failures"] - n["errors"] - n["skipped"]
  return {"counts": n, "failed": failed, "skip_reasons": dict(skipped),
          "time_s": float(suite.get("time", 0.0))}


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--out", type=Path, default=Path(os.environ.get("OUT", "runs/gpu")))
  parser.add_argument("--timeout", type=float, default=550.0,
                      help="seconds for pytest; then it is stopped and the partial counts kept")
  parser.add_argument("--allow-cpu", action="store_true",
                      help="run also where jax's default backend is the CPU (checks this script)")
  args, pytest_args = parser.parse_known_args()
  if pytest_args[:1] == ["--"]:
    pytest_args = pytest_args[1:]
  args.out.mkdir(parents=True, exist_ok=True)
  env = dict(os.environ)
  # The suite starts second jax processes (tests/test_sharding.py's worker, the CLI's entry
  # point): with preallocation each would claim 75 % of the GPU's memory.
  env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
  env["PYTHONUNBUFFERED"] = "1"

  summary = {"versions": versions(), **device(env)}
  print("device:", json.dumps({k: summary.get(k) for k in ("backend", "devices", "error")}))
  print("versions:", json.dumps(summary["versions"]))
  if summary["backend"] in (None, "cpu") and not args.allow_cpu:
    print("jax's default backend is not an accelerator: not running (--allow-cpu overrides)")
    return 2

  xml = args.out / "tests.xml"
  xml.unlink(missing_ok=True)
  cmd = [sys.executable, "-m", "pytest", "-v", "-rfEs", "-p", "no:cacheprovider",
         f"--junitxml={xml}", *pytest_args]
  print("$", " ".join(cmd), flush=True)
  counts, last, seen = collections.Counter(), None, {}
  start = time.monotonic()
  # Its own process group (not session), so that a stop ends pytest's children too.
  proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, bufsize=1, process_group=0)
  timed_out = False

  def stop(*_):  # --timeout, or gpu_run.sh's `timeout` (SIGTERM)
    nonlocal timed_out
    timed_out = True
    try:
      os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
      pass

  signal.signal(signal.SIGALRM, stop)
  signal.signal(signal.SIGTERM, stop)
  signal.setitimer(signal.ITIMER_REAL, args.timeout)
  for line in proc.stdout:
    sys.stdout.write(line)
    m = _LINE.match(line)
    if m:
      last = m.group(1)
      seen[m.group(1)] = m.group(2)  # a test's teardown ERROR follows its PASSED line
  proc.wait()
  signal.setitimer(signal.ITIMER_REAL, 0)
  wall = time.monotonic() - start
  for outcome in seen.values():
    counts[_KEYS[outcome]] += 1

  report = junit(xml) if not timed_out else None
  summary.update(pytest_args=pytest_args, wall_s=round(wall, 1), returncode=proc.returncode,
                 timed_out=timed_out)
  if report is not None:
    summary.update(report)
  else:
    summary.update(counts=dict(counts), last_finished=last,
                   failed=[k for k, v in seen.items() if v in ("FAILED", "ERROR")])
  (args.out / "tests_summary.json").write_text(json.dumps(summary, indent=2) + "\n")

  n = summary["counts"]
  print(f"=== tests on {summary['backend']} ({', '.join(summary['devices'])}): "
        f"{n.get('passed', 0)} passed, {n.get('failures', n.get('failed', 0))} failed, "
        f"{n.get('errors', 0)} errors, {n.get('skipped', 0)} skipped in {wall:.0f} s"
        + (f" -- STOPPED at {args.timeout:.0f} s after {last}" if timed_out else ""))
  for name in summary["failed"]:
    print("  FAILED", name)
  for reason, k in summary.get("skip_reasons", {}).items():
    print(f"  skipped {k}: {reason}")
  return 124 if timed_out else proc.returncode


if __name__ == "__main__":
  sys.exit(main())
