"""The command line and its outputs without a compile: --out and --connect checks, exit codes
of failed runs, list / keys, progress without a terminal, units, stdout, import structure."""

import ast
import io
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import config as config_lib
from experiments import report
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


def test_mostly_unstable_run_says_so_and_exits_nonzero(tmp_path, capsys, monkeypatch):
  import experiments.__main__ as cli
  monkeypatch.setattr(cli, "run_experiment", _fake_run(3, 4))
  code, out, err = run_cli(["run", "quickstart", "--out", str(tmp_path)], capsys)
  assert code == report.EXIT_UNSTABLE == 3
  assert "FAILED RUN: 3 of 4 rollouts went unstable" in err and "!! FAILED" in out
  code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path), "--allow-unstable"],
                         capsys)
  assert code == 0 and "FAILED RUN" in err
  monkeypatch.setattr(cli, "run_experiment", _fake_run(1, 4))
  code, out, err = run_cli(["run", "quickstart", "--out", str(tmp_path)], capsys)
  assert code == 0 and "FAILED" not in out + err


def test_failed_verdict_for_reproductions_and_sweeps():
  assert report.failed({"rollouts_not_finite": 1, "n_rollouts": 2}).startswith("1 of 2")
  assert report.failed({"rollouts_not_finite": 15, "n_rollouts_total": 32}) is None
  assert report.failed({"rollouts_not_finite": 16, "n_rollouts_total": 32}).startswith("16 of 32")
  assert report.failed({"objective_history": [1.0]}) is None  # no rollout counts: no verdict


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
