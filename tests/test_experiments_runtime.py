"""The process state of the packages and of `experiments.run`, in fresh interpreters where it
matters: importing sets nothing; `tpgmm_jax.runtime.setup()` sets the jaxlib CPU flags (or
says, once, that it is too late); a float64 run is scoped; `list`, `keys`, `show` and
`--help` import no jax; the README's Python API snippet runs at the command line's speed."""

import ast
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments import config as config_lib

ROOT = Path(__file__).resolve().parent.parent


def _python(code: str, env=None, timeout=300) -> subprocess.CompletedProcess:
  """Runs `code` in a fresh interpreter (the repository as working directory)."""
  return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                        timeout=timeout, cwd=ROOT, env=env)


def _clean_env() -> dict:
  """This environment less what runtime.setup (conftest) set: a user's fresh shell."""
  env = dict(os.environ)
  env.pop("PJRT_NPROC", None)
  flags = env.get("XLA_FLAGS", "").replace("--xla_cpu_use_fusion_emitters=false", "").strip()
  if flags:
    env["XLA_FLAGS"] = flags
  else:
    env.pop("XLA_FLAGS", None)
  return env


_STATE = """
import json, os, sys
env0 = dict(os.environ)
{imports}
import jax
from jax._src import xla_bridge
env1 = dict(os.environ)
print(json.dumps({{"changed": sorted(k for k in set(env0) | set(env1) if env0.get(k) != env1.get(k)),
                  "config": {{k: repr(v) for k, v in jax.config.values.items()}},
                  "backend": xla_bridge.backends_are_initialized()}}))
"""


def test_importing_the_packages_changes_no_environment_variable_or_jax_setting():
  """What jax and MuJoCo set on their own import is the baseline (jax: TF_CPP_MIN_LOG_LEVEL,
  TPU_SKIP_MDS_QUERY); importing tpgmm_jax, sims and experiments adds nothing to it, changes
  no jax setting and starts no backend."""
  results = []
  for imports in ("import jax, mujoco\nfrom mujoco import mjx",
                  "import tpgmm_jax, sims, experiments, experiments.pipeline, "
                  "experiments.reproduce, experiments.sweep, experiments.tune"):
    proc = _python(_STATE.format(imports=imports), env=_clean_env())
    assert proc.returncode == 0, proc.stderr
    results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
  baseline, ours = results
  assert set(ours["changed"]) <= set(baseline["changed"]), ours["changed"]
  assert "XLA_FLAGS" not in ours["changed"] and "PJRT_NPROC" not in ours["changed"]
  assert ours["config"] == baseline["config"]
  assert not ours["backend"]


def test_setup_sets_the_flags_before_the_backend_and_warns_once_after():
  from tpgmm_jax import runtime
  code = ("import os, sys\nimport jax.numpy as jnp\nfrom tpgmm_jax import runtime\n"
          "before = runtime.setup()\n"
          "print(before, os.environ.get('PJRT_NPROC'))\n"
          "print(os.environ.get('XLA_FLAGS', ''))\n")
  proc = _python(code, env=_clean_env())
  assert proc.returncode == 0, proc.stderr
  flag = "--xla_cpu_use_fusion_emitters=false"
  threads = str(max(runtime.INTRA_OP_THREADS_MIN, 4 * (os.cpu_count() or 1)))
  first, flags = proc.stdout.splitlines()
  assert first.split() == ["True", threads]
  assert (flag in flags.split()) == runtime.needs_flag()
  assert proc.stderr == ""
  late = ("import jax.numpy as jnp\nfrom tpgmm_jax import runtime\njnp.ones(2).sum()\n"
          "print(runtime.setup(), runtime.setup())\n")
  proc = _python(late, env=_clean_env())
  assert proc.returncode == 0, proc.stderr
  if not runtime.needs_flag():
    pytest.skip("this jaxlib needs no CPU flag: nothing to warn about")
  assert proc.stdout.split() == ["False", "False"]
  warnings = [l for l in proc.stderr.splitlines() if "tpgmm_jax: warning:" in l]
  assert len(warnings) == 1 and "runtime.setup()" in warnings[0] and "slower" in warnings[0]


def test_list_keys_show_and_help_import_no_jax(tmp_path):
  (tmp_path / "metrics.json").write_text(json.dumps({"kind": "quickstart", "seed": 0}))
  code = f"""
import contextlib, io, sys
from experiments.__main__ import main
codes = []
with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
  for argv in (["list"], ["keys"], ["show", {str(tmp_path)!r}], ["--help"], ["run", "--help"]):
    try:
      codes.append(main(argv))
    except SystemExit as e:
      codes.append(e.code)
print(codes, sorted(m for m in ("jax", "jaxlib", "mujoco", "sims", "tpgmm_jax")
                    if m in sys.modules))
"""
  proc = _python(code)
  assert proc.returncode == 0, proc.stderr
  assert proc.stdout.strip() == "[0, 0, 0, 0, 0] []", proc.stdout


def _tiny_kind(seen):
  """A kind whose `run` records the jax settings inside the run (the dtype of a default
  array, x64, the compile-cache folder) and returns rollout counts."""
  def run(ctx, out_dir, recorder, progress):
    import jax
    import jax.numpy as jnp
    with progress.stage("tiny"):
      seen.append((str(jnp.ones(2).dtype), bool(jax.config.jax_enable_x64),
                   jax.config.jax_compilation_cache_dir))
    return {"n_rollouts": 2, "rollouts_not_finite": 0}
  return run


def test_a_float64_run_leaves_the_process_in_float32(tmp_path, monkeypatch):
  """`experiments.run` with dtype float64: x64 and the compile cache hold for the run only,
  whether it returns or raises (the conftest's own x64 is switched off for the test)."""
  import jax
  import experiments
  from experiments import api
  seen = []
  monkeypatch.setattr(api, "resolve_runner", lambda kind: _tiny_kind(seen))
  monkeypatch.setenv("TPGMM_JAX_CACHE", str(tmp_path / "cache"))
  flags = os.environ.get("XLA_FLAGS")
  jax.config.update("jax_enable_x64", False)
  try:
    m = experiments.run("quickstart", overrides=["experiment.dtype=float64",
                                                 "rollout.robot=arm3"])
    assert seen == [("float64", True, str(tmp_path / "cache"))]
    assert not jax.config.jax_enable_x64 and str(jax.numpy.ones(2).dtype) == "float32"
    assert jax.config.jax_compilation_cache_dir is None
    assert os.environ.get("XLA_FLAGS") == flags  # quickstart's fast-compile flags: run only
    assert m["verdict"]["passed"] and m["timings_s"]["tiny"] >= 0
    monkeypatch.setattr(api, "resolve_runner", lambda kind: _raising)
    with pytest.raises(config_lib.ConfigError, match="late"):
      experiments.run("quickstart", overrides=["experiment.dtype=float64",
                                               "rollout.robot=arm3"], out=tmp_path / "o")
    assert not jax.config.jax_enable_x64 and jax.config.jax_compilation_cache_dir is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache"]
  finally:
    jax.config.update("jax_enable_x64", True)


def _raising(ctx, out_dir, recorder, progress):
  raise config_lib.ConfigError("model.n_components: found late")


def _readme_api_snippet() -> str:
  text = (ROOT / "README.md").read_text()
  section = text[text.index("From Python (a notebook)"):]
  return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def _snippet_overrides(snippet: str) -> tuple[str, list[str]]:
  call = next(n for n in ast.walk(ast.parse(snippet)) if isinstance(n, ast.Call)
              and getattr(n.func, "attr", "") == "run")
  config = ast.literal_eval(call.args[0])
  overrides = next(ast.literal_eval(k.value) for k in call.keywords if k.arg == "overrides")
  return config, overrides


def test_readme_python_api_runs_at_the_command_lines_speed(tmp_path):
  """The README's snippet, as written, in a fresh interpreter (nothing imported before it)
  against `python -m experiments run` with the same config and overrides, both cold (no
  compile cache), run side by side so that both see the same machine load."""
  snippet = _readme_api_snippet()
  config, overrides = _snippet_overrides(snippet)
  env = dict(_clean_env(), TPGMM_JAX_CACHE="off")
  cli = [sys.executable, "-m", "experiments", "run", config, "--out", str(tmp_path / "cli"),
         "--quiet"] + [a for o in overrides for a in ("--set", o)]
  api = [sys.executable, "-c", snippet + "\nprint(repr(m['placement_error']['mean']))\n"]
  procs, starts, walls = {}, {}, {}
  for name, argv in (("cli", cli), ("api", api)):
    starts[name] = time.perf_counter()
    procs[name] = subprocess.Popen(argv, cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
  outs = {}
  deadline = time.perf_counter() + 600
  while len(walls) < 2:
    for name, p in procs.items():
      if name not in walls and p.poll() is not None:
        walls[name] = time.perf_counter() - starts[name]
        outs[name] = p.communicate()
    if "cli" in walls and "api" not in walls and (
        time.perf_counter() - starts["api"] > 1.5 * walls["cli"]):
      procs["api"].kill()
      pytest.fail(f"the README's Python API was still running at 1.5x the CLI's "
                  f"{walls['cli']:.0f} s")
    assert time.perf_counter() < deadline, "neither finished within 600 s"
    time.sleep(0.2)
  assert procs["cli"].returncode in (0, 3), outs["cli"][1]
  assert procs["api"].returncode == 0, outs["api"][1]
  cli_metrics = json.loads((tmp_path / "cli" / "metrics.json").read_text())
  assert float(outs["api"][0].split()[-1]) == pytest.approx(
      cli_metrics["placement_error"]["mean"], rel=1e-5)
  assert walls["api"] <= 1.5 * walls["cli"], walls


def test_ctrl_c_in_the_python_api_returns_within_seconds(tmp_path):
  """`experiments.run(...)` in a script: the first Ctrl-C raises KeyboardInterrupt in the
  caller within seconds (the run's thread is cancelled, its staging folder and lock removed,
  `out` never created), mid-compile of the teacher's rollout."""
  import signal
  import subprocess
  import time
  out, log = tmp_path / "out", tmp_path / "log.txt"
  script = ("import signal, sys, time, experiments\n"
            "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
            "try:\n"
            f"  experiments.run('quickstart', overrides=['perturbation.enabled=false'], "
            f"out={str(out)!r}, log={str(log)!r})\n"
            "except KeyboardInterrupt:\n"
            "  print('interrupted', flush=True)\n"
            "  sys.stdout.flush()\n")
  env = dict(os.environ, TPGMM_JAX_CACHE="off")
  proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  try:
    deadline = time.perf_counter() + 120
    while "demonstrations ..." not in (log.read_text() if log.exists() else ""):
      assert proc.poll() is None and time.perf_counter() < deadline, proc.stderr.read()
      time.sleep(0.2)
    time.sleep(2.0)
    start = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=30)
    elapsed = time.perf_counter() - start
  finally:
    if proc.poll() is None:
      proc.kill()
  assert "interrupted" in stdout, stderr
  assert elapsed < 10.0, elapsed
  assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["log.txt"]


def test_setup_asks_for_full_float32_matrix_products(monkeypatch):
  """`runtime.setup()` sets jax's default matmul precision to "highest" (TF32 on GPUs changed
  the phase study's placements 2x, docs/runtime.md), unless the user set the variable."""
  import jax

  from tpgmm_jax import runtime
  saved = jax.config.jax_default_matmul_precision
  try:
    monkeypatch.delenv("JAX_DEFAULT_MATMUL_PRECISION", raising=False)
    jax.config.update("jax_default_matmul_precision", "tensorfloat32")
    runtime.setup()
    assert jax.config.jax_default_matmul_precision == "highest"
    monkeypatch.setenv("JAX_DEFAULT_MATMUL_PRECISION", "tensorfloat32")
    jax.config.update("jax_default_matmul_precision", "tensorfloat32")
    runtime.setup()
    assert jax.config.jax_default_matmul_precision == "tensorfloat32"
  finally:
    jax.config.update("jax_default_matmul_precision", saved)


def test_compile_ahead_runs_where_asked_and_never_raises(monkeypatch):
  """`experiment.compile_ahead`: auto is on with >= 4 CPU cores (or an accelerator), off
  below; a failure in the background thread is said on the progress log, never raised."""
  import io

  from experiments import ahead, progress
  config, _ = config_lib.load("quickstart")
  assert config.experiment.compile_ahead == "auto"
  for cores, want in ((2, False), (4, True), (16, True)):
    monkeypatch.setattr(ahead.os, "cpu_count", lambda c=cores: c)
    assert ahead.enabled(config) is want
  for mode, want in (("on", True), ("off", False)):
    c, _ = config_lib.load("quickstart", (f"experiment.compile_ahead={mode}",))
    assert ahead.enabled(c) is want
  with pytest.raises(config_lib.ConfigError, match="compile_ahead"):
    config_lib.load("quickstart", ("experiment.compile_ahead=yes",))

  def stages(demos, quiet):
    raise RuntimeError(f"no {demos}")
  stream = io.StringIO()
  a = ahead.Ahead(stages, lambda: "planned demos")
  a.wait(progress.Progress(stream=stream))
  assert isinstance(a.error, RuntimeError)
  assert "compile ahead failed (RuntimeError: no planned demos)" in stream.getvalue()
  ahead.Ahead().wait(progress.Progress(stream=stream))  # not started: nothing to wait for
