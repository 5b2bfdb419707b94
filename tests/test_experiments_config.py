"""Experiment configs and the CLI's error handling: one line on stderr naming the key, exit 2."""

import dataclasses
import tomllib

import numpy as np
import pytest

from experiments import config as config_lib
from experiments.__main__ import main
from experiments.config import ConfigError

SHIPPED = ("quickstart", "paper", "sweep", "tune")


def run_cli(argv, capsys):
  """main(argv) -> (exit code, stdout, stderr), whether it returns or raises SystemExit."""
  try:
    code = main(argv)
  except SystemExit as e:
    code = e.code
  out, err = capsys.readouterr()
  return code, out, err


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_configs_load_and_round_trip(name):
  config, stem = config_lib.load(name)
  assert stem == name and config.experiment.kind == name
  text = config_lib.to_toml(config)
  assert config_lib.from_dict(tomllib.loads(text)) == config
  # Every key of the shipped file carries a comment (meaning and unit).
  path = config_lib.resolve_path(name)
  for line in path.read_text().splitlines():
    if "=" in line and not line.lstrip().startswith("#"):
      assert "#" in line, f"{path.name}: key without a comment: {line!r}"


def test_paper_config_is_the_papers_experiment():
  config, _ = config_lib.load("paper")
  # K = 10, not the paper's 7: see the README ("K"); 7 is `--set model.n_components=7`
  assert config.demos.n_demos == 5 and config.model.n_components == 10
  # R^u = 0.01 I as the paper; R^v : R^u = 0.1 sets the felt mass (docs/compliance.md)
  assert config.control.r == 0.01 and config.control.ratio == 0.1
  assert config.perturbation.n_frames == 15 and config.control.reference == "smooth"
  assert config.control.shape == (1.0, 1.0, 1.0) and config.perturbation.enabled


def test_overrides_are_coerced_to_the_keys_type():
  config, _ = config_lib.load("quickstart", (
      "model.n_components=5", "control.r=1", "control.shape=[1, 2.5, 3]",
      "record.enabled=false", "rollout.human=optimal", 'rollout.human="bell"',
      "perturbation.axes=[2]"))
  assert config.model.n_components == 5
  assert config.control.r == 1.0 and isinstance(config.control.r, float)
  assert config.control.shape == (1.0, 2.5, 3.0)
  assert config.record.enabled is False and config.rollout.human == "bell"
  assert config.perturbation.axes == (2,)


def test_sweep_grid_schema():
  config, _ = config_lib.load("sweep", ("sweep.shapes=[[1, 1, 1], [1, 2, 2]]",
                                        "sweep.n_components=[2, 3]"))
  assert config.sweep.shapes == ((1.0, 1.0, 1.0), (1.0, 2.0, 2.0))
  assert config.sweep.n_components == (2, 3)


def test_written_config_reruns_identically(tmp_path):
  config, _ = config_lib.load("quickstart", ("experiment.seed=7", "model.reg=0.001"))
  config_lib.write_toml(config, tmp_path / "config.toml")
  again, stem = config_lib.load(str(tmp_path / "config.toml"))
  assert again == config and stem == "config"


def test_frozen():
  config, _ = config_lib.load("quickstart")
  with pytest.raises(dataclasses.FrozenInstanceError):
    config.model.n_components = 3


@pytest.mark.parametrize("text, key", [
    ("[model]\nn_compnents = 3\n", "model.n_compnents: unknown key"),
    ("[modle]\n", "modle: unknown section"),
    ("[model]\nn_components = 2.5\n", "model.n_components: expected an integer"),
    ("[model]\nn_components = true\n", "model.n_components: expected an integer"),
    ("[model]\nn_components = 0\n", "model.n_components: expected a value >= 1"),
    ("[control]\nr = -1.0\n", "control.r: expected a value > 0.0"),
    ("[control]\nshape = [1.0, 2.0]\n", "control.shape: robot 'wam' has 3 axes"),
    ("[control]\nshape = [1.0, 2.0, 3.0, 4.0]\n", "control.shape: expected d values"),
    ("[control]\nhorizon = \"forever\"\n", "control.horizon: expected one of"),
    ("[perturbation]\naxes = [4]\n", "perturbation.axes[0]: expected a value <= 3"),
    ("[experiment]\nkind = \"quickstart\"\n[sweep]\nn_rollouts = 3\n",
     "sweep: section not used by experiment.kind = 'quickstart'"),
    ("[demos]\nsource = \"npz\"\n", "demos.path: required"),
    ("[experiment]\nkind = \"sweep\"\n[model]\npath = \"run/model.npz\"\n",
     "model.path: not used by sweeps"),
    ("[rollout]\nphysics_dt = 0.01\ncontrol_dt = 0.001\n", "rollout.control_dt: expected >="),
    ("[model\n", "invalid TOML"),
])
def test_bad_config_files_are_one_line_errors(tmp_path, capsys, text, key):
  path = tmp_path / "bad.toml"
  path.write_text(text)
  code, out, err = run_cli(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"], capsys)
  assert code == 2
  assert err.count("\n") == 1 and key in err, err
  assert "Traceback" not in err and not (tmp_path / "out").exists()


@pytest.mark.parametrize("override, key", [
    ("model.n_components", "expected section.key=value"),
    ("n_components=3", "expected section.key=value"),
    ("model.n_components=three", "model.n_components: cannot read 'three' as an integer"),
    ("model.k=3", "model.k: unknown key"),
    ("control.shape=[1, 2,", "control.shape: cannot read"),
    ("rollout.n_rollouts=0", "rollout.n_rollouts: expected a value >= 1"),
    ("sweep.n_rollouts=10", "sweep: section not used"),
])
def test_bad_overrides_are_one_line_errors(tmp_path, capsys, override, key):
  code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path), "--set", override], capsys)
  assert code == 2 and err.count("\n") == 1 and key in err, err


def test_missing_config_and_bad_arguments(tmp_path, capsys):
  code, _, err = run_cli(["run", str(tmp_path / "nope.toml")], capsys)
  assert code == 2 and err.count("\n") == 1 and "no such file or shipped config" in err
  code, _, err = run_cli(["run", "quickstart", "--spawn", "--connect", "x"], capsys)
  assert code == 2 and err.count("\n") == 1
  code, _, err = run_cli(["frobnicate"], capsys)
  assert code == 2 and err.count("\n") == 1


def _good_npz():
  rng = np.random.default_rng(0)
  n, t, p, d = 2, 20, 2, 10
  data = rng.normal(size=(n, t, d))
  data[..., 0] = np.linspace(0.0, 1.0, t)
  a = np.tile(np.eye(d), (n, p, 1, 1))
  b = rng.normal(size=(n, p, d))
  return dict(data=data, A=a, b=b)


@pytest.mark.parametrize("change, message", [
    (lambda z: z.pop("b"), "lacks b"),
    (lambda z: z.update(data=z["data"][0]), "'data' must be (N, T, D)"),
    (lambda z: z.update(data=z["data"][..., :9]), "D must be 1 + 3 d"),
    (lambda z: z.update(A=z["A"][:, :, :3]), "'A' must be (N, P, D, D)"),
    (lambda z: z.update(b=z["b"][:, :1]), "'b' must be (2, 2, 10)"),
    (lambda z: z["data"].__setitem__((0, 3, 4), np.nan), "'data' has 1 non-finite"),
    (lambda z: z["data"].__setitem__((0, 3, 0), -1.0), "(time) must be non-decreasing"),
    (lambda z: z["A"].__setitem__((0, 0, 1, 1), 0.0), "singular frames"),
    (lambda z: z["data"].__setitem__((1, slice(None), 0), 0.5), "(time) is constant in "
     "demonstration 1"),
    (lambda z: z.update(data=z["data"][:, :4]), "T >= 5 steps"),
])
def test_bad_npz_is_a_one_line_error(tmp_path, capsys, change, message):
  arrays = _good_npz()
  change(arrays)
  np.savez(tmp_path / "demos.npz", **arrays)
  code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path / "out"), "--set",
                          "demos.source=npz", "--set", f"demos.path={tmp_path / 'demos.npz'}"],
                         capsys)
  assert code == 2 and err.count("\n") == 1 and "demos.path" in err and message in err, err


def test_npz_that_is_not_an_npz(tmp_path, capsys):
  (tmp_path / "demos.npz").write_text("not a zip")
  code, _, err = run_cli(["run", "quickstart", "--set", "demos.source=npz", "--set",
                          f"demos.path={tmp_path / 'demos.npz'}"], capsys)
  assert code == 2 and err.count("\n") == 1 and "cannot read" in err
  code, _, err = run_cli(["run", "quickstart", "--set", "demos.source=npz", "--set",
                          f"demos.path={tmp_path / 'missing.npz'}"], capsys)
  assert code == 2 and "no such file" in err


def test_good_npz_validates_with_time_varying_frames():
  from experiments import data
  z = _good_npz()
  a = np.repeat(z["A"][:, None], 20, axis=1)
  b = np.repeat(z["b"][:, None], 20, axis=1)
  demos = data.validate(z["data"], a, b)
  assert demos.spatial_dim == 3
  origins, rotations = demos.frame_poses()
  assert origins.shape == (2, 2, 3) and rotations.shape == (2, 2, 3, 3)
  with pytest.raises(ConfigError, match="'b' must be"):
    data.validate(z["data"], a, z["b"])


def test_one_demos_type_for_recorded_and_simulated_demonstrations():
  import sims
  from experiments import data
  z = _good_npz()
  demos = data.validate(z["data"], z["A"], z["b"])
  assert data.Demos is sims.Demos and isinstance(demos, sims.Demos)
  assert demos.tasks is None and demos.n_dropped == 0
  kept = demos.select([False, True])
  assert kept.data.shape == (1, 20, 10) and kept.A.shape == (1, 2, 10, 10)
  np.testing.assert_array_equal(kept.data[0], z["data"][1])
  assert kept.n_dropped == 1 and kept.select([True]).n_dropped == 1


def test_robustness_keys_reach_the_simulated_robot_or_are_refused():
  """rollout.object_mass and rollout.payload_error act on the WAM's model; other robots
  refuse them in one line; rollout.partner_lag must be a [lo, hi] pair."""
  import sims
  from experiments import pipeline
  config, _ = config_lib.load("quickstart", ("rollout.object_mass=2.5",
                                             "rollout.payload_error=0.05"))
  env = pipeline.make_env(config)
  assert env.sm.object_mass == pytest.approx(2.5) and env.sm.payload_error == 0.05
  assert sims.make_env("wam").sm.payload_error == 0.0
  with pytest.raises(ValueError, match="payload_error"):
    sims.make_env("wam", payload_error=1.5)
  config, _ = config_lib.load("quickstart", ("rollout.robot=arm3", "rollout.object_mass=2"))
  with pytest.raises(config_lib.ConfigError, match="rollout.object_mass"):
    pipeline.make_env(config)
  with pytest.raises(config_lib.ConfigError, match="rollout.partner_lag"):
    config_lib.load("quickstart", ("rollout.partner_lag=[0.3, -0.3]",))
  config, _ = config_lib.load("quickstart", ("rollout.partner_lag=[-0.3, 0.3]",))
  assert config.rollout.partner_lag == (-0.3, 0.3)
