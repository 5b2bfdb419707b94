"""Checks before compiling, through the real CLI: demonstrations' plausibility and units,
the run's size against the machine's memory, the key each error names. Every refusal here
happens before jax compiles anything (each test takes about a second)."""

import time

import jax
import numpy as np
import pytest

from experiments import config as config_lib, estimate, plausibility
from test_experiments_config import run_cli


def carries(n=3, t=60, duration=6.0, d=3, seed=0):
  """N minimum-jerk carries [t; x; xd; f] of 0.4 m in `duration` s with P = 2 frames at the
  start and the target (rotations about the vertical), world units s, m, m/s, N."""
  rng = np.random.default_rng(seed)
  time_ = np.linspace(0.0, duration, t)
  s = time_ / duration
  mj, dmj = s ** 3 * (10 - 15 * s + 6 * s ** 2), 30 * s ** 2 * (1 - s) ** 2 / duration
  dim = 1 + 3 * d
  data, A, b = np.zeros((n, t, dim)), np.zeros((n, 2, dim, dim)), np.zeros((n, 2, dim))
  for i in range(n):
    start = np.r_[0.5, -0.2, 0.3][:d] + rng.uniform(-0.02, 0.02, d)
    goal = start + np.r_[0.0, 0.4, 0.0][:d]
    data[i, :, 0] = time_
    data[i, :, 1:1 + d] = start + (goal - start) * mj[:, None]
    data[i, :, 1 + d:1 + 2 * d] = (goal - start) * dmj[:, None]
    data[i, :, 1 + 2 * d:] = rng.normal(0.0, 0.3, (t, d))
    for p, origin in enumerate((start, goal)):
      yaw = rng.uniform(-0.1, 0.1)
      rot = np.eye(d)
      rot[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
      A[i, p] = np.eye(dim)
      for k in range(3):
        A[i, p, 1 + k * d:1 + (k + 1) * d, 1 + k * d:1 + (k + 1) * d] = rot
      b[i, p, 1:1 + d] = origin
  return data, A, b


def refused(tmp_path, capsys, arrays, *extra, robot="arm3"):
  """The CLI on an npz of `arrays`: (exit code, stderr); asserts nothing was written."""
  np.savez(tmp_path / "demos.npz", **arrays)
  args = ["run", "quickstart", "--out", str(tmp_path / "out"), "--quiet", "--set",
          "demos.source=npz", "--set", f"demos.path={tmp_path / 'demos.npz'}", "--set",
          f"rollout.robot={robot}"]
  for e in extra:
    args += ["--set", e]
  start = time.perf_counter()
  code, _, err = run_cli(args, capsys)
  assert time.perf_counter() - start < 20.0
  assert not (tmp_path / "out").exists()
  return code, err


def test_plausible_carries_pass_and_units_mistakes_are_named():
  data, A, _ = carries()
  assert plausibility.problems(data, A, "wam") == []
  ms_mm = data.copy()
  ms_mm[..., 0] *= 1e3
  ms_mm[..., 1:4] *= 1e3
  found = plausibility.problems(ms_mm, A, "wam")
  assert any("(time) spans 6000: looks like ms, not s" in p for p in found), found
  assert any("looks like mm, not m" in p for p in found), found
  mm_s = data.copy()
  mm_s[..., 4:7] *= 1e3
  assert any("looks like mm/s" in p for p in plausibility.problems(mm_s, A, "wam"))
  fast = data.copy()
  fast[..., 0] *= 0.05  # the 0.4 m carry in 0.3 s: 2.5 m/s peak, 50 m/s^2
  found = plausibility.problems(fast, A, "wam")
  assert any("spans 0.3 s, expected >= 0.5" in p for p in found), found


def test_ms_and_mm_npz_is_refused_in_one_line_naming_both(tmp_path, capsys):
  data, A, b = carries()
  data[..., 0] *= 1e3
  data[..., 1:4] *= 1e3
  b[..., 1:4] *= 1e3
  code, err = refused(tmp_path, capsys, dict(data=data, A=A, b=b))
  assert code == 2 and err.count("\n") == 1, err
  assert "demos.path:" in err and "looks like ms, not s" in err and "looks like mm, not m" in err


def test_demonstrations_faster_than_the_robot_are_refused(tmp_path, capsys):
  data, A, b = carries(duration=0.6)  # 0.4 m in 0.6 s: 1.25 m/s peak, 6.4 m/s^2
  data[..., 1:4] *= 3.0  # 1.2 m in 0.6 s: 3.75 m/s
  data[..., 4:7] *= 3.0
  code, err = refused(tmp_path, capsys, dict(data=data, A=A, b=b))
  assert code == 2 and err.count("\n") == 1, err
  assert "demos.path:" in err and "m/s" in err and "arm3" in err, err


def test_non_rotation_frames_name_the_npz_field_not_frame_jitter(tmp_path, capsys):
  data, A, b = carries()
  A[:, 0, 1:4, 1:4] *= 2.0  # a scaled frame: invertible, not a rotation
  code, err = refused(tmp_path, capsys, dict(data=data, A=A, b=b))
  assert code == 2 and err.count("\n") == 1, err
  assert "demos.path: 'A'" in err and "not a rotation" in err and "frame_jitter" not in err


def test_model_saved_for_another_robot_names_model_path_and_the_robot(tmp_path, capsys):
  import tpgmm_jax as tg
  from experiments import saved
  data, A, b = carries(d=2)  # planar demonstrations, D = 7
  demos = saved.data_lib.validate(data, A, b)
  k, p, dim = 2, 2, 7
  model = tg.TPGMM(np.full(k, 0.5), np.zeros((k, p, dim)), np.tile(np.eye(dim), (k, p, 1, 1)))
  info = tg.FitInfo(np.zeros(3), np.asarray(3), np.asarray(True), np.asarray(True))
  run = tmp_path / "planar_run"
  run.mkdir()
  saved.save(run / "model.npz", demos, model, info, 0.0, data[0, :, 0])
  planar = config_lib.override(config_lib.load("quickstart")[0],
                               ("rollout.robot=planar", "record.enabled=false"))
  config_lib.write_toml(planar, run / "config.toml")
  code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path / "out"), "--set",
                          f"model.path={run / 'model.npz'}"], capsys)
  assert code == 2 and err.count("\n") == 1, err
  assert "model.path:" in err and "saved for robot 'planar'" in err, err
  assert "rollout.robot = 'wam'" in err and "demos.path" not in err, err


@pytest.mark.parametrize("kind, extra, key", [
    ("sweep", ["--figures", "--set", "record.enabled=false"], "--figures"),
    ("tune", ["--set", "record.enabled=true"], "record.enabled")])
def test_planar_sweep_and_tune_recordings_are_refused_naming_the_key(tmp_path, capsys, kind,
                                                                     extra, key):
  """A planar sweep or tune records nothing (quickstart and paper do, issue 19; their
  figures: tests/test_sims_planar.py): the key that asks for a recording is refused by name,
  --figures even with record.enabled already false."""
  data, A, b = carries(d=2)
  np.savez(tmp_path / "demos.npz", data=data, A=A, b=b)
  code, _, err = run_cli(["run", kind, "--out", str(tmp_path / "out"), "--set",
                          "demos.source=npz", "--set", f"demos.path={tmp_path / 'demos.npz'}",
                          "--set", "rollout.robot=planar"] + extra, capsys)
  assert code == 2 and err.count("\n") == 1, err
  assert f"{key}:" in err and "planar" in err and f"the {kind} recording" in err, err
  if key == "--figures":
    assert "record.enabled" not in err, err
  assert not (tmp_path / "out").exists()


def test_fast_planar_npz_passes_the_plausibility_check(tmp_path, capsys):
  """The issue-19 fast carry (2 m in 1 s: 5.8 m/s, about 35 m/s^2, beyond the WAM's 3 m/s and
  20 m/s^2) is within the planar robot's limits, which are sized from the demonstrations:
  through the CLI it gets past the input checks to the size check (an oversize
  rollout.n_rollouts stops it there, before anything compiles); the arms refuse it."""
  from sims import planar_demos
  from test_robots_scale import FAST
  demos = planar_demos.generate(jax.random.PRNGKey(4), 12, **FAST)
  arrays = {k: np.asarray(getattr(demos, k)) for k in ("data", "A", "b")}
  assert np.linalg.norm(arrays["data"][..., 3:5], axis=-1).max() > 5.0
  code, err = refused(tmp_path, capsys, arrays, "control.shape=[1, 1]",
                      "rollout.n_rollouts=200000", robot="planar")
  assert code == 2 and err.count("\n") == 1, err
  assert "rollout.n_rollouts:" in err and "GB of memory" in err and "demos.path" not in err, err
  found = plausibility.problems(arrays["data"].astype(np.float64),
                                arrays["A"].astype(np.float64), "wam")
  assert any("expected <= 3" in p and "m/s" in p for p in found), found
  mm_s = arrays["data"].astype(np.float64)
  mm_s[..., 3:5] *= 1e3  # velocities in mm/s still stand out against the positions' speed
  found = plausibility.problems(mm_s, arrays["A"].astype(np.float64), "planar")
  assert any("looks like mm/s" in p for p in found), found


def test_oversize_run_is_refused_before_compiling(tmp_path, capsys):
  start = time.perf_counter()
  code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path / "out"), "--set",
                          "rollout.n_rollouts=200000"], capsys)
  assert time.perf_counter() - start < 10.0  # no demonstrations simulated, nothing compiled
  assert code == 2 and err.count("\n") == 1, err
  assert "rollout.n_rollouts:" in err and "GB of memory" in err and "fit" in err, err
  assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name, lo, hi", [("quickstart", 30, 600), ("sweep", 3600, 1e6),
                                          ("tune", 3600, 1e6)])
def test_estimate_of_the_shipped_configs_on_the_cpu(name, lo, hi):
  """The shipped quickstart in a minute or so; the shipped sweep and tune hours (the issue
  measured about 13 h and 5 h on a 2-core CPU; the tune, with the plant's gradient, is
  mostly its evaluation of 9 R on 320 frames now); each within a few GB."""
  config, _ = config_lib.load(name)
  est = estimate.estimate(config, config.demos.duration)
  assert lo <= est.seconds <= hi, estimate.clock(est.seconds)
  assert est.bytes < 16e9
  assert "estimate: about" in estimate.describe(est, "here")


def test_optimal_partner_on_the_arms_is_refused_with_the_reason(tmp_path, capsys):
  """Eq. (19)'s partner diverged on the shipped quickstart with positive margins: refused
  on the arms, before anything runs, saying why."""
  code, _, err = run_cli(["run", "quickstart", "--out", str(tmp_path / "out"), "--set",
                          "rollout.human=optimal"], capsys)
  assert code == 2 and err.count("\n") == 1, err
  assert "rollout.human: 'optimal'" in err and "diverged" in err and "bell" in err, err
  assert not (tmp_path / "out").exists()
