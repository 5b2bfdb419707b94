"""Shipped reproduce configs end to end at a tiny size, through the CLI's `main()`.

One compile serves every run here: the runs share sizes (so jitted functions are reused), and
later runs read the demonstrations the first one saved (no second simulated teacher).
"""

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from experiments import config as config_lib
from experiments.__main__ import main

TINY = ("experiment.fast_compile=true", "demos.n_demos=2", "demos.n_steps=50",
        "demos.duration=2.0", "model.n_components=3", "model.max_iter=30", "model.tol=1e-5",
        "rollout.robot=arm3", "rollout.n_rollouts=2", "rollout.physics_dt=0.004",
        "rollout.control_dt=0.04", "rollout.frame_jitter=0.02", "record.n_sample=1")


@pytest.fixture(scope="module", autouse=True)
def no_disk_cache():
  mp = pytest.MonkeyPatch()
  mp.setenv("TPGMM_JAX_CACHE", "off")  # measure honestly; never write to ~/.cache in tests
  yield
  mp.undo()


def run_cli(argv, capsys):
  code = main(argv)
  out, err = capsys.readouterr()
  assert code == 0, err
  return out


def tiny_args(name, out_dir, *extra):
  args = ["run", name, "--out", str(out_dir), "--quiet"]
  for override in TINY + extra:
    args += ["--set", override]
  return args


def read_entities(path):
  import rerun as rr
  return {chunk.entity_path for chunk in rr.chunk.RrdReader(str(path)).stream()}


@pytest.fixture(scope="module")
def quickstart_run(tmp_path_factory):
  """The tiny quickstart, its later programs compiled ahead (`experiments.ahead`) while the
  teacher simulates: `test_paper_config_from_saved_demos_reproduces_the_run` compares it
  with a run that cannot compile ahead (demonstrations from a file)."""
  out = tmp_path_factory.mktemp("quickstart")
  with pytest.MonkeyPatch.context() as mp:
    mp.setenv("TPGMM_DEMO_CACHE", "off")  # a cached teacher would leave nothing to overlap
    assert main(tiny_args("quickstart", out, "experiment.compile_ahead=on")) == 0
  return out


def test_quickstart_writes_its_outputs(quickstart_run):
  out = quickstart_run
  for name in ("config.toml", "metrics.json", "recording.rrd", "demos.npz", "model.npz"):
    assert (out / name).is_file(), name
  assert sorted(p.name for p in out.iterdir()) == sorted(
      ("config.toml", "metrics.json", "recording.rrd", "demos.npz", "model.npz"))  # no staging
  config, _ = config_lib.load(str(out / "config.toml"))
  assert config.rollout.robot == "arm3" and config.model.n_components == 3
  metrics = json.loads((out / "metrics.json").read_text())
  assert metrics["kind"] == "quickstart" and metrics["n_rollouts"] == 2
  assert metrics["n_demos"] == 2 and metrics["n_steps"] == 50
  assert metrics["em"]["n_iter"] >= 1 and np.isfinite(metrics["em"]["log_likelihood"])
  for key in ("placement_error", "tracking_error", "robot_effort", "human_effort",
              "peak_force"):
    assert set(metrics[key]) == {"mean", "std", "max"}, key
  checks = metrics["paper_checks"]
  assert set(checks) == {"fig6_begin_x2x3_over_x1", "fig6_end_x2x3_over_x1",
                         "fig6_carry_x1_over_x2x3", "fig7_mid_deviation_x3_over_x1"}
  for c in checks.values():
    assert isinstance(c["pass"], bool) and (c["value"] is None or c["pass"] == (c["value"] > 1))


def test_quickstart_recording_holds_the_views(quickstart_run):
  entities = read_entities(quickstart_run / "recording.rrd")
  expected = [
      "/world/demos/demo_0", "/world/demos/demo_1", "/world/demos/frames",
      "/frames/start/gaussians", "/frames/target/gaussians", "/frames/start/demos",
      "/world/nominal/gaussians", "/world/nominal/reference", "/world/reproduction_1/reference",
      "/plots/reference/position/x1", "/plots/reference/force/x3", "/plots/gains/stiffness",
      "/plots/gains/damping", "/plots/gains/force_gain", "/world/rollouts/executed",
      "/plots/rollouts/tracking_error", "/stats/rollouts/placement_error",
      "/plots/perturbation/push_x1/deviation", "/plots/perturbation/push_x3/force",
      "/world/robot/skeleton", "/world/nominal/stiffness", "/plots/compliance/felt_mass",
      "/plots/compliance/force/x1", "/plots/perturbation/push_x3/along_push_mm",
      "/plots/perturbation/push_x1/sensed_along_push", "/plots/gains/stiffness_envelope/x1"]
  missing = [e for e in expected if e not in entities]
  assert not missing, (missing, sorted(entities))
  assert any(e.startswith("/world/robot/links/") and "/geom_" in e for e in entities)


def test_quickstart_recording_opens_on_a_blueprint(quickstart_run):
  import rerun as rr
  reader = rr.chunk.RrdReader(str(quickstart_run / "recording.rrd"))
  blueprints = reader.blueprints()
  assert len(blueprints) == 1
  views = {c.entity_path for c in reader.stream(store=blueprints[0])
           if c.entity_path.startswith("/view/") and c.entity_path.count("/") == 2}
  # The world, one view per frame (2), GMR reference, gains, perturbations, compliance,
  # rollouts, stats.
  assert len(views) == 9, sorted(views)


def test_paper_config_from_saved_demos_reproduces_the_run(quickstart_run, tmp_path, capsys):
  """The paper config at the same tiny size on the demos.npz the quickstart run saved: the
  same seed gives the same fit, gains, rollouts and checks (and, with matplotlib, the PNGs)."""
  import importlib.util
  first = json.loads((quickstart_run / "metrics.json").read_text())
  figures = importlib.util.find_spec("matplotlib") is not None
  args = tiny_args("paper", tmp_path, "record.enabled=false", "demos.source=npz",
                   f"demos.path={quickstart_run / 'demos.npz'}")
  out = run_cli(args + (["--figures"] if figures else []), capsys)
  assert "the paper's claims on the nominal reproduction" in out
  assert "holds here" in out or "does not hold here" in out
  assert "FAIL" not in out  # measurements are reported in words, not as failure banners
  paper = json.loads((tmp_path / "metrics.json").read_text())
  assert paper["kind"] == "paper" and not (tmp_path / "recording.rrd").exists()
  assert first["compile_ahead"]["ran"] and first["compile_ahead"]["error"] is None
  assert not paper["compile_ahead"]["ran"]
  assert paper["em"] == first["em"] and paper["paper_checks"] == first["paper_checks"]
  assert paper["placement_error"] == first["placement_error"]
  if figures:
    for name in ("fig3_frames", "fig4_reference", "fig5_reproductions", "fig6_gains",
                 "fig7_perturbations"):
      assert (tmp_path / f"{name}.png").stat().st_size > 10_000, name


def test_module_entry_point_reports_config_errors_in_one_line(tmp_path):
  bad = tmp_path / "bad.toml"
  bad.write_text("[model]\nn_components = -1\n")
  proc = subprocess.run([sys.executable, "-m", "experiments", "run", str(bad)],
                        capture_output=True, text=True, timeout=120)
  assert proc.returncode == 2
  lines = [l for l in proc.stderr.splitlines() if l.strip()]
  assert lines == ["tpgmm-experiments: error: model.n_components: expected a value >= 1, got -1"]


def test_gain_limits_flags_explicit_step_and_force_gain():
  """`reproduce.gain_limits` against hand-computed eigenvalues and spectral norms."""
  from experiments import reproduce
  from tpgmm_jax import ImpedanceGains
  z = np.zeros((1, 2, 3, 3))
  damping = z.copy()
  damping[0, 0] = np.diag([100.0, 600.0, 3.0])  # 0.002 * 600 = 1.2 > 1
  damping[0, 1] = [[0.0, 200.0, 0.0], [200.0, 0.0, 0.0], [0.0, 0.0, 1.0]]  # |eig| 200
  force = z.copy()
  force[0, 1] = [[0.0, 3.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.5]]  # spectral norm 3
  stiff = z + 5.0 * np.eye(3)
  g = ImpedanceGains(reference=np.zeros((1, 2, 9)), stiffness=stiff, damping=damping,
                     force_gain=force, feedforward=np.zeros((1, 2, 3)),
                     human_gain=np.zeros((1, 2, 3, 9)), human_feedforward=np.zeros((1, 2, 3)),
                     riccati=np.zeros((1, 2, 9, 9)), converged=np.ones((1, 2), bool))
  out = reproduce.gain_limits(g, 0.002)
  np.testing.assert_allclose(out["max_damping_dt"], 1.2, rtol=1e-12)
  assert out["steps_damping_dt_over_1"] == 1
  np.testing.assert_allclose(out["max_stiffness"], 5.0, rtol=1e-12)
  np.testing.assert_allclose(out["max_force_gain"], 3.0, rtol=1e-12)
  # sym([[0, 3, 0], [0, 0, 0], [0, 0, .5]]) has eigenvalues +-1.5 and 0.5
  np.testing.assert_allclose(out["max_force_gain_sym"], 1.5, rtol=1e-12)


def test_failed_gains_are_counted_not_a_traceback():
  """A step whose Riccati solve failed (NaN gains) is left out of the gain reports."""
  from experiments import reproduce
  from tpgmm_jax import ImpedanceGains
  b, t = 2, 3
  eye = np.broadcast_to(np.eye(3), (b, t, 3, 3)).copy()
  stiff, force = 100.0 * eye, 0.5 * eye
  stiff[1, 2] = np.nan
  g = ImpedanceGains(reference=np.zeros((b, t, 9)), stiffness=stiff, damping=20.0 * eye,
                     force_gain=force, feedforward=np.zeros((b, t, 3)),
                     human_gain=np.zeros((b, t, 3, 9)), human_feedforward=np.zeros((b, t, 3)),
                     riccati=np.zeros((b, t, 9, 9)), converged=np.ones((b, t), bool))
  good = reproduce.good_gains(g)
  assert good.sum() == 5 and not good[1, 2]
  steps = jax.tree.map(lambda a: np.asarray(a)[good], g._replace(riccati=None))
  out = reproduce.gain_limits(steps, 0.002)
  np.testing.assert_allclose(out["max_stiffness"], 100.0)
  np.testing.assert_allclose(out["max_force_gain_sym"], 0.5)


def test_shipped_quickstart_carries_the_object_on_the_wam(tmp_path):
  """The README's first command, as shipped (WAM, 5 demonstrations, K = 10), at 2 new frame
  pairs and the nominal frames pushed: the bounds of the compliance issue (18) where they
  apply. No unstable rollout, tracking under 1 mm (mean), placement under 1.5 cm, torque
  saturation under 0.05 %, |u_ff| <= 15 and |u(0)| <= 5 m/s^2, sym(K^F) <= 0.9, both
  stability margins positive and the coupled stiffness positive for partners of 0-1000 N/m;
  pushed at the grip mid-task, the robot yields >= 2 mm per 10 N along x3 and at least 2.5
  times less along x1, and the wrist sensor sees the push (x3 within 2 %; x1 within 6 %:
  the partner's damping takes the rest, `docs/compliance.md`)."""
  argv = ["run", "quickstart", "--out", str(tmp_path), "--quiet", "--set", "record.enabled=false",
          "--set", "rollout.n_rollouts=2", "--set", "perturbation.n_frames=0"]
  assert main(argv) == 0
  m = json.loads((tmp_path / "metrics.json").read_text())
  assert m["rollouts_not_finite"] == 0 and m["rollouts_ik_failed"] == 0
  assert m["tracking_error"]["mean"] < 1e-3
  assert m["placement_error"]["mean"] < 0.015
  assert m["saturation"]["max"] < 5e-4
  assert m["peak_force"]["max"] < 30.0
  assert m["stability"]["margins_positive"]
  c = m["compliance"]
  assert c["max_force_gain_sym"] <= 0.9 + 1e-5 and c["min_coupled_stiffness_0_1000"] > 0
  assert c["max_feedforward"] <= 15.0 and c["max_command_t0"] <= 5.0
  assert c["max_damping_ratio"] <= 3.0
  assert len(c["felt_mass"]) == len(c["times"]) == len(c["no_shaping_margin"])
  assert 1.0 <= c["felt_mass_kg"]["x3"]["median"] < c["felt_mass_kg"]["x1"]["median"] <= 10.0
  f7 = m["fig7"]
  (dev1,), (dev3,) = f7["x1"]["deviation_mm_per_10N"], f7["x3"]["deviation_mm_per_10N"]
  assert dev3 >= 2.0 and dev3 >= 2.5 * dev1 > 0.0
  assert abs(f7["x3"]["sensed_over_applied"][0] - 1.0) < 0.02
  assert abs(f7["x1"]["sensed_over_applied"][0] - 1.0) < 0.06


# -- the shared pipeline, saved models, outputs (issue 11) ---------------------------------------


def _npz_args(run_dir):
  return ("record.enabled=false", "demos.source=npz", f"demos.path={run_dir / 'demos.npz'}")


def test_saved_model_holds_the_fit_reference_and_gains(quickstart_run):
  from experiments import saved
  s = saved.load(quickstart_run / "model.npz")
  m = json.loads((quickstart_run / "metrics.json").read_text())
  assert s.model.means.shape == (3, 2, 10) and s.model.covs.shape == (3, 2, 10, 10)
  assert int(s.info.n_iter) == m["em"]["n_iter"] and s.bic == pytest.approx(m["em"]["bic"])
  t = len(s.times)
  assert s.gains.stiffness.shape == (t, 3, 3) and s.gains.reference.shape == (t, 9)
  with np.load(quickstart_run / "demos.npz") as z:
    np.testing.assert_array_equal(s.demos.data, z["data"])


def test_model_path_skips_learning_resolves_once_and_cleans_a_reused_out(
    quickstart_run, tmp_path, capsys, monkeypatch):
  """`--set model.path=RUN/model.npz`: no demonstrations simulated, no EM, the same results;
  the env and the keys are built once; a reused --out loses the stale files of this tool
  (not the user's); an unreachable --connect viewer is a warning and the run completes."""
  import socket
  from experiments import pipeline
  from sims import robots
  first = json.loads((quickstart_run / "metrics.json").read_text())
  out = tmp_path / "reused"
  out.mkdir()
  for stale in ("fig3_frames.png", "sweep.csv", "metrics.json"):
    (out / stale).write_text("from an earlier run")
  (out / "notes.txt").write_text("mine")
  calls = {"make_env": 0, "keys": 0}

  def count(name, fn):
    def wrapped(*a, **k):
      calls[name] += 1
      return fn(*a, **k)
    return wrapped
  monkeypatch.setattr(robots, "make_env", count("make_env", robots.make_env))  # pipeline's
  monkeypatch.setattr(pipeline, "keys", count("keys", pipeline.keys))
  monkeypatch.setattr(pipeline, "_learn", lambda *a, **k: pytest.fail("EM ran"))
  with socket.socket() as s:  # a port nothing listens on
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  args = tiny_args("quickstart", out, f"model.path={quickstart_run / 'model.npz'}")
  code = main(args + ["--connect", f"rerun+http://127.0.0.1:{port}/proxy"])
  _, err = capsys.readouterr()
  assert code == 0, err
  assert "warning: --connect" in err and str(port) in err
  assert calls == {"make_env": 1, "keys": 1}
  m = json.loads((out / "metrics.json").read_text())
  assert m["em"] == first["em"] and m["placement_error"] == first["placement_error"]
  assert "model (loaded)" in m["timings_s"] and "learning (EM)" not in m["timings_s"]
  assert m["model_path"] == str(quickstart_run / "model.npz")
  names = sorted(p.name for p in out.iterdir())
  assert names == sorted(("config.toml", "metrics.json", "recording.rrd", "demos.npz",
                          "model.npz", "notes.txt")), names
  assert (out / "notes.txt").read_text() == "mine"


def test_python_api_returns_the_metrics_and_keeps_nothing(quickstart_run, tmp_path,
                                                           monkeypatch):
  import experiments
  monkeypatch.chdir(tmp_path)
  m = experiments.run("quickstart", overrides=TINY + _npz_args(quickstart_run), out=None)
  first = json.loads((quickstart_run / "metrics.json").read_text())
  assert m["kind"] == "quickstart" and m["em"] == first["em"]
  assert m["placement_error"]["mean"] == pytest.approx(first["placement_error"]["mean"])
  assert list(tmp_path.iterdir()) == []  # no folder, no staging left behind


def test_error_after_setup_leaves_no_folder(quickstart_run, tmp_path, capsys):
  """K > N T is found once the demonstrations are loaded: nothing stays in --out."""
  out = tmp_path / "out"
  code = main(tiny_args("quickstart", out, *_npz_args(quickstart_run),
                        "model.n_components=1000"))
  _, err = capsys.readouterr()
  assert code == 2 and err.count("\n") == 1 and "model.n_components: expected K <= N T" in err
  assert list(tmp_path.iterdir()) == []


def test_perturbation_plot_holds_the_pulse_not_the_partner(quickstart_run):
  """Fig. 7's lower panel: the 10 N pulse along the pushed axis, zero elsewhere."""
  import rerun as rr
  rows = []
  for chunk in rr.chunk.RrdReader(str(quickstart_run / "recording.rrd")).stream():
    if chunk.entity_path == "/plots/perturbation/push_x1/force":
      batch = chunk.to_record_batch()
      if "Scalars:scalars" in batch.schema.names:
        rows += batch.column("Scalars:scalars").to_pylist()
  f = np.array(rows)
  assert f.shape[1] == 3 and np.max(f[:, 0]) == pytest.approx(10.0)
  assert set(np.unique(f[:, 0])) == {0.0, 10.0} and np.all(f[:, 1:] == 0.0)


def test_show_prints_a_saved_runs_summary_with_units(quickstart_run, capsys):
  assert main(["show", str(quickstart_run)]) == 0
  out, _ = capsys.readouterr()
  assert "placement_error (m): mean" in out and "peak_force (N)" in out
  assert "wall_s (s)" in out and "human_effort (N^2 s)" in out
