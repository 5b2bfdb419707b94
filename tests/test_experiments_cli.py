"""The command line and its outputs: --out and --connect checks, exit codes and the run
verdict (with fake runs, and two tiny real ones that share test_experiments_run's compiled
programs), Ctrl-C, the --out lock and leftover staging folders, list / keys / show, one-line
errors, progress without a terminal, units, stdout, import structure."""

import ast
import dataclasses
import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments import config as config_lib
from experiments import outputs, report, verdict
from experiments.progress import Progress
from test_experiments_config import run_cli  # main(argv) -> (code, stdout, stderr)


def test_out_that_is_a_file_or_unwritable_is_refused_before_anything(tmp_path, capsys):
  a_file = tmp_path / "taken"
  a_file.write_text("x")
  for out, message in ((a_file, "is a file"), (a_file / "sub", "is a file"),
                       (Path("/proc/tpgmm-nope/run"), "is not writable")):
    code, stdout, err = run_cli(["run", "quickstart", "--out", str(out), "--quiet"], capsys)
    assert code == 2 and err.count("\n") == 1 and f"--out: " in err and message in err, err
    assert "Traceback" not in err and stdout == ""
  assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]


@pytest.mark.parametrize("url", ["localhost:9876", "http://127.0.0.1:9876/proxy",
                                 "rerun+http://127.0.0.1/proxy", "rerun+http://:9876",
                                 "rerun+http://127.0.0.1:port/proxy"])
def test_malformed_connect_url_is_a_one_line_error(tmp_path, capsys, url):
  code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path / "o"), "--connect", url],
                         capsys)
  assert code == 2 and err.count("\n") == 1 and "--connect:" in err, err
  assert not (tmp_path / "o").exists()


def _fake_run(bad, total):
  def run(*args, **kwargs):
    return {"kind": "quickstart", "seed": 0, "n_rollouts": total, "rollouts_not_finite": bad,
            "placement_error": {"mean": 0.01, "std": 0.0, "max": 0.01}}
  return run


def test_run_outside_the_bounds_says_so_and_exits_3(tmp_path, capsys, monkeypatch):
  """The banner names the bound and by how much; --allow-unstable keeps it and exits 0."""
  import experiments.__main__ as cli
  monkeypatch.setattr(cli, "run_experiment", _fake_run(3, 4))
  code, out, err = run_cli(["run", "quickstart", "--out", str(tmp_path)], capsys)
  assert code == verdict.EXIT_FAILED == 3
  assert "FAILED RUN: outside the physical bounds" in err
  assert "3 of 4 rollouts went unstable (fraction 0.75), above verdict.max_unstable_fraction " \
         "= 0.05 (15x the bound)" in err
  code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path), "--allow-unstable"],
                         capsys)
  assert code == 0 and "FAILED RUN" in err and "--allow-unstable: exit 0" in err
  monkeypatch.setattr(cli, "run_experiment", _fake_run(0, 4))
  code, out, err = run_cli(["run", "quickstart", "--out", str(tmp_path)], capsys)
  assert code == 0 and "FAILED" not in out + err


def test_verdict_names_every_bound_it_breaches():
  bounds = config_lib.VerdictConfig()
  good = {"n_rollouts": 20, "rollouts_not_finite": 1, "rollouts_ik_failed": 1,
          "riccati_failed": 0, "saturation": {"mean": 0.05, "max": 0.5},
          "peak_force": {"mean": 100.0}, "placement_error": {"mean": 0.05, "max": 0.3},
          "stability": {"max_spectral_radius": 0.999, "min_coupled_stiffness": 1e-3}}
  assert verdict.judge(good, bounds) == {"bounds": dataclasses.asdict(bounds), "passed": True,
                                         "failed": []}
  bad = {"n_rollouts": 20, "rollouts_not_finite": 2, "rollouts_ik_failed": 3,
         "riccati_failed": 7, "saturation": {"mean": 0.98}, "peak_force": {"mean": 163.0},
         "placement_error": {"mean": 0.137},
         "stability": {"max_spectral_radius": 1.83, "min_coupled_stiffness": -5.0}}
  v = verdict.judge(bad, bounds)
  assert not v["passed"] and len(v["failed"]) == 8, v["failed"]
  expected = ["2 of 20 rollouts went unstable (fraction 0.1), above "
              "verdict.max_unstable_fraction = 0.05 (2x the bound)",
              "3 of 20 rollouts did not reach their start (IK) (fraction 0.15), above "
              "verdict.max_ik_failed_fraction = 0.05 (3x the bound)",
              "Riccati solves that failed 7 steps exceeds verdict.max_riccati_failed = 0 steps "
              "(by 7)",
              "mean torque saturation 0.98 of physics steps exceeds verdict.max_saturation = "
              "0.05 of physics steps (19.6x the bound)",
              "mean peak partner force 163 N exceeds verdict.max_peak_force = 100 N (1.63x the "
              "bound)",
              "mean placement error 0.137 m exceeds verdict.max_placement_error = 0.05 m "
              "(2.74x the bound)",
              "spectral radius of the loop with the partner 1.83 exceeds "
              "verdict.max_spectral_radius = 1 (1.83x the bound)",
              "coupled stiffness of robot and partner -5 1/s^2 is not above "
              "verdict.min_coupled_stiffness = 0 1/s^2 (by 5)"]
  assert v["failed"] == expected
  # the bound at exactly 1: a spectral radius of 1 does not decay
  edge = verdict.judge({"stability": {"max_spectral_radius": 1.0}}, bounds)
  assert not edge["passed"] and "spectral radius" in edge["failed"][0]
  # unreported or non-finite figures are not judged (all rollouts unstable: means are NaN)
  assert verdict.judge({"placement_error": {"mean": float("nan")}}, bounds)["passed"]
  loose = dataclasses.replace(bounds, max_placement_error=0.2, max_peak_force=200.0)
  assert len(verdict.judge(bad, loose)["failed"]) == 6


def test_sweep_verdict_is_per_point_and_fails_only_when_every_point_does(tmp_path, capsys,
                                                                          monkeypatch):
  import experiments.__main__ as cli
  row = {"n_rollouts": 10, "n_not_finite": 0, "n_valid": 10, "n_riccati_failed": 0,
         "saturation_mean": 0.0, "peak_force_mean": 10.0, "placement_error_mean": 0.01}
  rows = [dict(row, grid_index=0), dict(row, grid_index=1, n_not_finite=5, n_valid=3),
          dict(row, grid_index=2, placement_error_mean=0.2)]
  v = verdict.judge({"grid": rows}, config_lib.VerdictConfig())
  assert v["passed"] and (v["points"], v["points_failed"]) == (3, 2)
  assert v["failed"][0].startswith("grid point 1: 5 of 10 rollouts went unstable")
  assert v["failed"][1].startswith("grid point 1: 2 of 10 rollouts did not reach")
  assert v["failed"][2].startswith("grid point 2: mean placement error 0.2 m")
  sweep = lambda grid: lambda *a, **k: {"kind": "sweep", "seed": 0, "grid": grid}  # noqa: E731
  monkeypatch.setattr(cli, "run_experiment", sweep(rows))
  code, _, err = run_cli(["run", "sweep", "--out", str(tmp_path)], capsys)
  assert code == 0 and "warning: 2 of 3 grid points are outside" in err
  monkeypatch.setattr(cli, "run_experiment", sweep(rows[1:]))
  code, _, err = run_cli(["run", "sweep", "--out", str(tmp_path)], capsys)
  assert code == 3 and "FAILED RUN: 2 of 2 grid points" in err
  tuned = {"evaluation": {"tuned": {"heldout": {"n_rollouts": 8, "n_failed": 4,
                                                "placement_error": 0.01}}}}
  assert verdict.judge(tuned, config_lib.VerdictConfig())["failed"] == [
      "4 of 8 rollouts failed (unstable or not started) (fraction 0.5), above "
      "verdict.max_unstable_fraction = 0.05 (10x the bound)"]


def test_summary_says_failed_from_the_verdict_not_half_non_finite():
  """The summary's `!! FAILED` line is the verdict's: 1 unstable rollout of 8 fails the 5 %
  bound (the old rule, half non-finite, passed it); a sweep fails only when every point
  does."""
  bounds = config_lib.VerdictConfig()
  m = {"kind": "quickstart", "n_rollouts": 8, "rollouts_not_finite": 1}
  m["verdict"] = verdict.judge(m, bounds)
  assert report.failed(m).startswith("outside the physical bounds ([verdict]): 1 of 8")
  assert "!! FAILED: outside the physical bounds" in report.summary("x", None, m)
  ok = {"kind": "quickstart", "n_rollouts": 8, "rollouts_not_finite": 0}
  ok["verdict"] = verdict.judge(ok, bounds)
  assert report.failed(ok) is None and "FAILED" not in report.summary("x", None, ok)
  assert report.failed({"rollouts_not_finite": 16, "n_rollouts": 32}) is None  # no verdict
  rows = [{"grid_index": i, "n_rollouts": 4, "n_not_finite": n, "n_valid": 4 - n}
          for i, n in enumerate((4, 0))]
  sweep = {"grid": rows, "verdict": verdict.judge({"grid": rows}, bounds)}
  assert report.failed(sweep) is None  # one point of two passes
  rows[1]["n_not_finite"], rows[1]["n_valid"] = 4, 0
  sweep["verdict"] = verdict.judge({"grid": rows}, bounds)
  assert report.failed(sweep).startswith("every one of the 2 grid points")


def test_summary_gives_units():
  text = report.summary("x", "runs/x", {
      "kind": "paper", "seed": 1, "wall_s": 3.0, "n_rollouts": 4,
      "placement_error": {"mean": 0.01, "std": 0.002, "max": 0.02},
      "robot_effort": {"mean": 1.0, "std": 0.0, "max": 1.0},
      "gain_limits": {"max_stiffness": 50.0}})
  assert "placement_error (m): mean 0.01, std 0.002, max 0.02" in text
  assert "robot_effort (m^2/s^3)" in text and "wall_s (s)" in text
  assert "max_stiffness 50 1/s^2" in text


def test_list_gives_one_line_per_shipped_config(capsys):
  code, out, _ = run_cli(["list"], capsys)
  lines = out.strip().splitlines()
  shipped = sorted(p.stem for p in config_lib.CONFIG_DIR.glob("*.toml"))
  assert code == 0 and [l.split()[0] for l in lines] == shipped
  assert all(len(l.split(None, 1)) == 2 and len(l.split(None, 1)[1]) > 20 for l in lines)


def test_keys_lists_every_key_with_default_and_doc(capsys):
  import dataclasses
  code, out, _ = run_cli(["keys"], capsys)
  assert code == 0
  for section in dataclasses.fields(config_lib.Config):
    for f in dataclasses.fields(section.default.__class__):
      line = next(l for l in out.splitlines() if l.strip().startswith(
          f"{section.name}.{f.name} = "))
      assert f.metadata["doc"] in line
  assert "rollout.physics_dt = 0.002  (number) MuJoCo time step, s" in out


def test_show_of_a_folder_without_a_run(tmp_path, capsys):
  code, _, err = run_cli(["show", str(tmp_path)], capsys)
  assert code == 2 and err.count("\n") == 1 and "no metrics.json" in err


def test_progress_draws_stage_lines_without_a_terminal():
  stream = io.StringIO()  # not a tty: plain lines, one per stage start / end, bar per tenth
  p = Progress(stream=stream)
  with p.stage("compile"):
    pass
  with p.bar("tune", 20) as bar:
    for _ in range(20):
      bar.update(1)
  lines = stream.getvalue().splitlines()
  assert lines[0] == "compile ..." and lines[1].startswith("compile") and lines[1].endswith(" s")
  assert sum(l.startswith("tune") and "/20" in l for l in lines) == 11  # 0, 2, 4, ..., 20
  assert "\r" not in stream.getvalue()
  quiet = io.StringIO()
  with Progress(quiet=True, stream=quiet).stage("x"):
    pass
  assert quiet.getvalue() == ""


def test_importing_the_simulation_prints_nothing_on_stdout():
  proc = subprocess.run([sys.executable, "-c", "import sims, experiments.pipeline"],
                        capture_output=True, text=True, timeout=300,
                        cwd=Path(__file__).resolve().parent.parent)
  assert proc.returncode == 0, proc.stderr
  assert proc.stdout == ""


KINDS = ("reproduce", "sweep", "tune")


@pytest.mark.parametrize("kind", KINDS)
def test_no_experiment_kind_imports_another(kind):
  """Kinds are peers over `experiments.pipeline` (STYLE.md 10)."""
  path = Path(config_lib.__file__).parent / f"{kind}.py"
  imported = set()
  for node in ast.walk(ast.parse(path.read_text())):
    if isinstance(node, ast.ImportFrom) and node.module == "experiments":
      imported |= {a.name for a in node.names}
    elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("experiments."):
      imported.add(node.module.split(".")[1])
    elif isinstance(node, ast.Import):
      imported |= {a.name.split(".")[1] for a in node.names if a.name.startswith("experiments.")}
  assert not imported & (set(KINDS) - {kind}), imported


def test_the_runners_registry_and_the_jax_free_kinds_name_the_same_kinds():
  """`experiments.runners.RUNNERS` (the callables, imported by `run` only) and
  `config.KINDS` (the sections each reads, read by the jax-free commands) agree."""
  from experiments import reproduce, runners, sweep, tune
  assert set(runners.RUNNERS) == set(config_lib.KINDS)
  assert runners.RUNNERS["quickstart"] is runners.RUNNERS["paper"] is reproduce.run
  assert (runners.RUNNERS["sweep"], runners.RUNNERS["tune"]) == (sweep.run, tune.run)


def test_rollout_statistics_come_from_sims_summarize():
  """reproduce's per-metric {mean, std, max} and counts are `sims.summarize`'s, over the
  valid rollouts only (an unstable one and one that missed its start are left out)."""
  import numpy as np
  import sims
  from experiments import reproduce
  v = np.array([1.0, 2.0, 4.0, 100.0])
  fields = {f: v.copy() for f in sims.Metrics._fields}
  fields.update(finite=np.array([True, True, True, False]),
                ik_ok=np.array([True, True, False, True]))
  out = reproduce.rollout_statistics(sims.Metrics(**fields))
  assert (out["n_rollouts"], out["rollouts_not_finite"], out["rollouts_ik_failed"]) == (4, 1, 1)
  assert out["placement_error"] == {"mean": 1.5, "std": 0.5, "max": 2.0}
  assert "finite" not in out and "ik_ok" not in out


def test_evaluator_from_config_carries_every_control_key():
  """One way to build the Evaluator (sweep, tune and bench_sweep all use it): every
  `impedance_gains` setting of [control] reaches it (a hand-built copy once missed
  cov_floor), and the env passed in is the one used (not rebuilt)."""
  from experiments import pipeline
  config, _ = config_lib.load("quickstart", (
      "rollout.robot=arm3", "control.cov_floor=[1e-3, 2e-3, 0.5]", "control.coupling=full",
      "control.force_gain_bound=0.5", "control.horizon=finite", "control.feedforward=false"))
  env = pipeline.make_env(config)
  ev = pipeline.Evaluator.from_config(config, [0.0, 0.01, 0.02], env)
  assert ev.env is env and ev.times == (0.0, 0.01, 0.02)
  assert ev.cov_floor == (1e-3, 2e-3, 0.5) and ev.coupling == "full"
  assert ev.force_gain_bound == 0.5 and ev.mode == "finite" and ev.feedforward is False


def test_bad_saved_model_is_a_one_line_error(tmp_path, capsys):
  import numpy as np
  np.savez(tmp_path / "model.npz", means=np.zeros((2, 2, 10)))
  for path, message in ((tmp_path / "nope.npz", "no such file"),
                        (tmp_path / "model.npz", "is not a saved model (lacks demos_data")):
    code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path / "o"), "--set",
                            f"model.path={path}"], capsys)
    assert code == 2 and err.count("\n") == 1 and f"model.path: " in err and message in err, err
  assert not (tmp_path / "o").exists()


def test_staged_output_is_all_or_nothing(tmp_path):
  """`outputs.staged`: an interrupted run leaves a reused folder as it was (no staging
  folder either); a finished one replaces this tool's files only, with the usual mode."""
  import os
  from experiments import outputs
  out = tmp_path / "run"
  out.mkdir()
  (out / "metrics.json").write_text("old")
  (out / "fig7_perturbations.png").write_text("old")
  (out / "notes.txt").write_text("mine")
  with pytest.raises(KeyboardInterrupt):
    with outputs.staged(out) as stage:
      (stage / "metrics.json").write_text("half")
      raise KeyboardInterrupt
  assert sorted(p.name for p in out.iterdir()) == ["fig7_perturbations.png", "metrics.json",
                                                   "notes.txt"]
  assert (out / "metrics.json").read_text() == "old"
  with outputs.staged(out) as stage:
    (stage / "metrics.json").write_text("new")
  assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "notes.txt"]
  assert (out / "metrics.json").read_text() == "new"
  fresh = tmp_path / "a" / "b"
  with outputs.staged(fresh) as stage:
    (stage / "config.toml").write_text("x")
  umask = os.umask(0)
  os.umask(umask)
  assert (fresh.stat().st_mode & 0o777) == 0o777 & ~umask
  assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "run"]


# ----------------------------------------------------------------------------------------------
# Real runs: the verdict on two physically bad configs, Ctrl-C.


def _tiny_cli(out, *extra):
  """The CLI's arguments for test_experiments_run's tiny quickstart (the same sizes: its
  compiled programs serve both files in one pytest process), its rollouts 2 cm from the
  demonstrations' frames unless overridden."""
  from test_experiments_run import TINY
  args = ["run", "quickstart", "--out", str(out), "--quiet"]
  for override in TINY + extra:
    args += ["--set", override]
  return args


_SIMULATED = ("verdict.max_unstable_fraction", "verdict.max_ik_failed_fraction",
              "verdict.max_saturation", "verdict.max_peak_force", "verdict.max_placement_error")


@pytest.mark.parametrize("override, named", [
    ("control.cov_floor=[0,0,0]", ("verdict.max_spectral_radius",)),
    ("rollout.frame_jitter=0.3", _SIMULATED)])
def test_physically_bad_runs_exit_3_with_a_banner(tmp_path, capsys, monkeypatch, override,
                                                  named):
  """No floor on the GMR covariance (gains beyond the physics step: the loop's spectral
  radius 3.6, 76 % of the steps torque-saturated, measured with every rollout finite) and
  new frames 30 cm from the taught ones (placement errors of 17 cm, 10 % of the steps
  saturated): both exit 3, the banner naming the bound (for the second, one of those the
  simulation measures)."""
  monkeypatch.setenv("TPGMM_JAX_CACHE", "off")
  code, out, err = run_cli(_tiny_cli(tmp_path / "out", override), capsys)
  assert code == 3, err
  assert "FAILED RUN: outside the physical bounds" in err
  assert any(bound in err for bound in named), err
  m = json.loads((tmp_path / "out" / "metrics.json").read_text())
  assert not m["verdict"]["passed"]
  assert m["verdict"]["failed"] == [l[4:] for l in err.splitlines() if l.startswith("  - ")]
  code, _, err = run_cli(["show", str(tmp_path / "out")], capsys)
  assert code == 0


def test_first_ctrl_c_ends_the_run_within_seconds_and_leaves_out_as_it_was(tmp_path):
  out = tmp_path / "out"
  out.mkdir()
  (out / "metrics.json").write_text("old")
  (out / "notes.txt").write_text("mine")
  env = dict(os.environ, TPGMM_JAX_CACHE="off")
  # `python -m experiments run ...`, with Ctrl-C's handler as on a terminal (a background
  # job of a shell, as CI may be, inherits SIGINT ignored)
  cli = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
         "sys.argv[0] = 'experiments'; runpy.run_module('experiments', run_name='__main__')")
  proc = subprocess.Popen([sys.executable, "-c", cli, "run", "quickstart", "--out", str(out),
                           "--set", "perturbation.enabled=false"],
                          cwd=Path(__file__).resolve().parent.parent, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
  lines = []
  try:
    for line in proc.stderr:  # XLA compiles the teacher's rollout when this stage starts
      lines.append(line)
      if line.startswith("demonstrations ..."):
        break
    time.sleep(2.0)
    assert proc.poll() is None, "".join(lines)
    start = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    code = proc.wait(timeout=30)
    elapsed = time.perf_counter() - start
  finally:
    if proc.poll() is None:
      proc.kill()
  err = "".join(lines) + proc.stderr.read()
  assert code == 130, err
  assert elapsed < 10.0, elapsed
  assert "interrupted" in err and "Traceback" not in err
  assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
  assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "notes.txt"]
  assert (out / "metrics.json").read_text() == "old"


# ----------------------------------------------------------------------------------------------
# Output folders.


def test_a_second_run_into_the_same_out_is_refused(tmp_path, capsys):
  out = tmp_path / "out"
  with outputs.staged(out) as stage:  # a run in progress
    (stage / "metrics.json").write_text("first")
    code, stdout, err = run_cli(["run", "quickstart", "--out", str(out), "--quiet"], capsys)
    assert code == 2 and err.count("\n") == 1 and "--out: another run (process " in err, err
    assert f"process {os.getpid()})" in err
  assert (out / "metrics.json").read_text() == "first"
  assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # lock and staging gone
  with outputs.staged(out) as stage:  # the lock is released after a run
    (stage / "metrics.json").write_text("second")
  assert (out / "metrics.json").read_text() == "second"


def test_leftover_staging_folders_are_cleaned_by_the_next_run(tmp_path):
  """Unlocked ones (their run was killed) go; a locked one (a live run's) and a fresh one
  without a process id (an older version's, maybe alive) stay."""
  import fcntl
  out = tmp_path / "out"
  out.mkdir()
  dead = out / ".tpgmm-staging-p999999-x"
  live = out / ".tpgmm-staging-p1-y"
  old_style_fresh = tmp_path / ".tpgmm-staging-abc"
  old_style_aged = tmp_path / ".tpgmm-staging-def"
  for d in (dead, live, old_style_fresh, old_style_aged):
    d.mkdir()
    (d / "metrics.json").write_text("half")
  aged = time.time() - outputs.UNLOCKED_AGE_S - 60
  os.utime(old_style_aged, (aged, aged))
  fd = os.open(live, os.O_RDONLY)
  try:
    fcntl.flock(fd, fcntl.LOCK_EX)
    with outputs.staged(out) as stage:
      (stage / "metrics.json").write_text("new")
  finally:
    os.close(fd)
  assert sorted(p.name for p in out.iterdir()) == [live.name, "metrics.json"]
  assert sorted(p.name for p in tmp_path.iterdir()) == [old_style_fresh.name, "out"]


def test_clean_up_deletes_only_this_tools_figures(tmp_path):
  """The names `outputs.FIGURES` cleans are exactly those `experiments.figures` writes."""
  import re
  source = (Path(config_lib.__file__).parent / "figures.py").read_text()
  assert sorted(set(re.findall(r'"(\w+\.png)"', source))) == sorted(outputs.FIGURES)
  out = tmp_path / "out"
  out.mkdir()
  for name in ("fig6_gains.png", "fig8_mine.png", "figure.png", "fig3_frames.png.bak"):
    (out / name).write_text("x")
  with outputs.staged(out) as stage:
    (stage / "metrics.json").write_text("new")
  assert sorted(p.name for p in out.iterdir()) == ["fig3_frames.png.bak", "fig8_mine.png",
                                                   "figure.png", "metrics.json"]


def test_config_toml_paths_are_relative_to_the_run_folder(tmp_path):
  """A file in the run folder's parent tree is written relative to the run folder (a moved
  `runs/` folder reproduces), and reads back to the same file; others stay absolute."""
  from experiments import api
  runs = tmp_path / "runs"
  (runs / "a").mkdir(parents=True)
  np_path = runs / "a" / "demos.npz"
  config = dataclasses.replace(
      config_lib.Config(), demos=dataclasses.replace(config_lib.DemosConfig(), source="npz",
                                                     path=str(np_path)),
      model=dataclasses.replace(config_lib.ModelConfig(), path="/elsewhere/model.npz"))
  rel = api.relative_paths(config, runs / "b")
  assert rel.demos.path == "../a/demos.npz" and rel.model.path == "/elsewhere/model.npz"
  (runs / "b").mkdir()
  config_lib.write_toml(rel, runs / "b" / "config.toml")
  moved = tmp_path / "moved"
  runs.rename(moved)
  loaded, _ = config_lib.load(str(moved / "b" / "config.toml"))
  assert loaded.demos.path == str(moved / "a" / "demos.npz")


# ----------------------------------------------------------------------------------------------
# One-line errors.


def test_seed_utf8_and_show_errors_are_one_line_naming_the_key(tmp_path, capsys):
  code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path / "o"), "--set",
                          f"experiment.seed={2 ** 63}"], capsys)
  assert code == 2 and err.count("\n") == 1 and "experiment.seed: expected a value < 2^63" in err
  bad = tmp_path / "latin1.toml"
  bad.write_bytes('[experiment]\nkind = "quickstart"  # caf\xe9\n'.encode("latin-1"))
  code, _, err = run_cli(["run", str(bad), "--out", str(tmp_path / "o")], capsys)
  assert code == 2 and err.count("\n") == 1 and "not a UTF-8 text file" in err, err
  for text, message in (("[1, 2]", "a JSON list, expected an object"),
                        ("\"x\"", "a JSON str, expected an object"),
                        ("\xff", "is not a metrics file")):
    (tmp_path / "m.json").write_bytes(text.encode("latin-1"))
    code, _, err = run_cli(["show", str(tmp_path / "m.json")], capsys)
    assert code == 2 and err.count("\n") == 1 and message in err, err
  code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path / "o"), "--log",
                          "/proc/nope/run.log"], capsys)
  assert code == 2 and err.count("\n") == 1 and "--log: " in err, err
  assert sorted(p.name for p in tmp_path.iterdir()) == ["latin1.toml", "m.json"]


# ----------------------------------------------------------------------------------------------
# Progress.


def test_progress_beats_during_a_long_stage_and_logs_every_line(tmp_path):
  log = tmp_path / "run.log"
  stream = io.StringIO()  # not a terminal
  p = Progress(stream=stream, log=log, heartbeat_s=0.3)
  with p.stage("simulation (compile and run)"):
    time.sleep(1.1)
  with p.bar("rollouts", 4) as bar:
    for _ in range(4):
      bar.update(1)
  p.close()
  lines = stream.getvalue().splitlines()
  beats = [l for l in lines if l.startswith("simulation (compile and run) ... still running")]
  assert len(beats) == 3, lines  # at 0.3, 0.6 and 0.9 s
  assert "ETA" in lines[-3] and "ETA" not in lines[-2]  # 3/4 has an ETA, 4/4 none
  logged = log.read_text().splitlines()
  assert len(logged) == len(lines) and all(l[19:21] == "  " for l in logged)
  assert [l[21:] for l in logged] == [l.rstrip() for l in lines]
  quiet_log = tmp_path / "quiet.log"
  quiet = io.StringIO()
  q = Progress(quiet=True, stream=quiet, log=quiet_log)
  with q.stage("x"):
    pass
  q.close()
  assert quiet.getvalue() == "" and len(quiet_log.read_text().splitlines()) == 2


def test_progress_ticks_a_live_stage_on_a_terminal():
  class Terminal(io.StringIO):
    def isatty(self):
      return True
  stream = Terminal()
  p = Progress(stream=stream)
  with p.stage("compile"):
    time.sleep(1.2)
  text = stream.getvalue()
  assert text.startswith("\r\033[Kcompile ...\r\033[Kcompile ... still running, 1 s")
  import re
  assert re.search(r"\r\033\[Kcompile +1\.[2-9]\d s\n$", text), repr(text)
  assert text.count("\n") == 1


def test_progress_chunks_draw_units_done_with_an_eta_and_stop_when_cancelled():
  """`Progress.chunks` (the sweep's and the tune's batched stages): a line per tenth off a
  terminal with the units done and an ETA; cancelled, the next chunk raises `Cancelled`
  (a KeyboardInterrupt) and no later chunk runs."""
  import io
  from experiments.progress import Cancelled, Progress
  stream = io.StringIO()
  p = Progress(stream=stream)
  done = [hi - lo for lo, hi in p.chunks("rollouts", 10, 4)]
  assert done == [4, 4, 2]
  text = stream.getvalue()
  assert "rollouts     [#########---------------] 4/10" in text and "ETA" in text
  assert "10/10" in text and "rollouts" in p.timings
  seen = []
  with pytest.raises(Cancelled):
    for lo, hi in p.chunks("rollouts", 10, 2):
      seen.append(lo)
      if lo == 2:
        p.cancel()
  assert seen == [0, 2] and issubclass(Cancelled, KeyboardInterrupt)
  with pytest.raises(Cancelled):
    with p.stage("after"):
      pass
