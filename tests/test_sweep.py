"""The sweep experiment at a tiny size: csv rows, bootstrap intervals, ranking, one compile.

Demonstrations come from a small synthetic `.npz` (bell-shaped carries for the 3-joint test
arm, made here with numpy) so that no teacher simulation is compiled; the sweep itself runs
the real pipeline (EM for every K, product, GMR, CARE gains, MJX rollouts) in one program.
`tiny_sweep()` is memoized for the session: tests/test_sharding.py compares its 4-device run
with this single-device one.
"""

import csv
import math
import os
import tempfile

import numpy as np
import pytest

_CACHE: dict = {}


def synthetic_demos(path, *, n_demos=4, n_steps=25, duration=1.0, seed=0) -> None:
  """Writes an npz of N carries [t; x; xd; f] (D = 10) with start/target frames (P = 2)
  within arm3's reach: minimum-jerk along x, a height bump, a force bump while carrying."""
  import sims
  from sims import tasks
  from tpgmm_jax.frames import task_frames

  sm = sims.build_model("arm3")
  rng = np.random.default_rng(seed)
  start0 = np.asarray(tasks.nominal_start(sm))
  t = np.linspace(0.0, duration, n_steps)
  data, As, bs = [], [], []
  for _ in range(n_demos):
    s = start0 + rng.uniform(-0.03, 0.03, 3)
    g = start0 + np.array([0.2 * sm.reach, 0.0, 0.0]) + rng.uniform(-0.03, 0.03, 3)
    ph = np.clip((t - 0.1 * duration) / (0.8 * duration), 0.0, 1.0)
    mj = ph ** 3 * (10 - 15 * ph + 6 * ph ** 2)
    x = s + (g - s) * mj[:, None]
    x[:, 2] += 0.03 * rng.uniform(0.5, 1.5) * np.sin(np.pi * mj)
    x += 0.002 * rng.standard_normal(x.shape)
    xd = np.gradient(x, t, axis=0)
    f = 0.3 * rng.standard_normal(x.shape)
    f[:, 0] += rng.uniform(1.0, 3.0) * np.sin(np.pi * ph)
    data.append(np.concatenate([t[:, None], x, xd, f], 1))
    yaw = rng.uniform(-0.1, 0.1, 2)
    c, sn = np.cos(yaw), np.sin(yaw)
    rot = np.zeros((2, 3, 3))
    rot[:, 0, 0], rot[:, 0, 1], rot[:, 1, 0], rot[:, 1, 1], rot[:, 2, 2] = c, -sn, sn, c, 1.0
    A, b = task_frames(np.stack([s, g]), rot)
    As.append(np.asarray(A))
    bs.append(np.asarray(b))
  np.savez(path, data=np.stack(data), A=np.stack(As), b=np.stack(bs))


def demos_path() -> str:
  """A session-wide synthetic npz (written once)."""
  if "npz" not in _CACHE:
    path = os.path.join(tempfile.mkdtemp(prefix="tpgmm-sweep-"), "demos.npz")
    synthetic_demos(path)
    _CACHE["npz"] = path
  return _CACHE["npz"]


TINY = ("experiment.dtype=float64", "experiment.fast_compile=true", "rollout.robot=arm3", "rollout.physics_dt=0.01", "rollout.control_dt=0.05",
        "rollout.frame_jitter=0.01", "rollout.angle_jitter=0.05", "model.max_iter=20",
        "sweep.r_scales=[0.05, 0.5]", "sweep.ratios=[1.0]", "sweep.shapes=[[1.0, 1.0, 1.0]]",
        "sweep.n_components=[2, 3]", "sweep.n_rollouts=5", "record.enabled=false",
        # the 3-joint test arm on a 1 s carry is not the paper's task: bounds it can meet, so
        # that the ranking is tested on the minimum fraction of valid rollouts
        "sweep.max_unstable=5", "sweep.max_placement=1.0", "sweep.max_saturation=1.0",
        "sweep.max_peak_force=1000.0", "perturbation.n_frames=2", "perturbation.axes=[3]")


def tiny_config(*extra: str):
  from experiments import config as config_lib
  sets = ("demos.source=npz", f"demos.path={demos_path()}") + TINY + tuple(extra)
  return config_lib.load("sweep", sets)[0]


def tiny_sweep():
  """(config, metrics, csv rows) of the tiny sweep on one device, run once per session."""
  if "sweep" not in _CACHE:
    from experiments import pipeline, progress, record, sweep
    config = tiny_config("sweep.n_devices=1")
    out = tempfile.mkdtemp(prefix="tpgmm-sweep-out-")
    before = dict(sweep.TRACES)
    metrics = sweep.run(pipeline.resolve(config), out, record.Tee([]),
                        progress.Progress(quiet=True))
    traces = {k: sweep.TRACES[k] - before.get(k, 0) for k in ("program", "element")}
    with open(os.path.join(out, "sweep.csv")) as f:
      rows = list(csv.DictReader(f))
    _CACHE["sweep"] = (config, metrics, rows, traces)
  return _CACHE["sweep"]


def test_csv_has_one_row_per_grid_point_with_finite_intervals():
  config, metrics, rows, _ = tiny_sweep()
  assert len(rows) == 4 == metrics["n_grid_points"]
  got = [(int(r["n_components"]), float(r["r"])) for r in rows]
  assert got == [(2, 0.05), (2, 0.5), (3, 0.05), (3, 0.5)]
  for r in rows:
    assert int(r["n_rollouts"]) == 5
    n_ok = int(r["n_valid"])
    assert 2 <= n_ok <= 5 - int(r["n_not_finite"]), r
    assert r["ranked"] == str(n_ok >= 0.9 * 5)
    assert (r["fails"] == "") == (r["ranked"] == "True")
    for m in ("objective", "placement_error", "robot_effort", "human_effort", "felt_mass_x1",
              "human_rms_force", "push_x3_mm_per_10N"):
      mean, lo, hi = (float(r[f"{m}_{s}"]) for s in ("mean", "ci_lo", "ci_hi"))
      assert all(math.isfinite(v) for v in (mean, lo, hi)), (m, r)
      assert 0 <= lo <= mean <= hi  # non-negative metrics: never a negative bound
    # J's mean is over every rollout, a failed one scoring the penalty; the mean over those
    # that count follows. There J is linear in the efforts and quadratic in the errors, so
    # its mean minus the effort terms is mean((e_p / s_p)^2) + mean((e_t / s_t)^2) >= the
    # same of the means (Jensen).
    o = metrics["objective"]
    n_fail = 5 - n_ok
    j_ok = (5 * float(r["objective_mean"]) - n_fail * o["failure_penalty"]) / n_ok
    wh = 1 / (o["duration"] * o["force_scale"] ** 2)
    wr = 1 / (o["duration"] * o["accel_scale"] ** 2)
    rest = j_ok - wh * float(r["human_effort_mean"]) - wr * float(r["robot_effort_mean"])
    jensen = ((float(r["release_tracking_mean"]) / o["placement_scale"]) ** 2
              + (float(r["tracking_error_mean"]) / o["tracking_scale"]) ** 2)
    assert rest >= jensen * (1 - 1e-4) - 1e-6 * abs(j_ok)
  # BIC per K, shared by the rows of that K.
  assert set(metrics["bic"]) == {"2", "3"}
  assert float(rows[0]["bic"]) == pytest.approx(metrics["bic"]["2"])
  assert float(rows[2]["bic"]) == pytest.approx(metrics["bic"]["3"])
  assert metrics["n_rollouts_total"] == 20 and metrics["rollouts_per_s"] > 0
  assert metrics["n_pushed_rollouts"] == 4 * 2  # points x frames pushed
  # Physical figures: RMS values are the integrals' roots; felt masses >= the unit mass
  # (0 <= K^F <= force_gain_bound); the reference's miss does not depend on R (same K).
  for r in rows:
    assert float(r["felt_mass_x1_mean"]) >= 1.0
  assert rows[0]["reference_miss_mean"] == rows[1]["reference_miss_mean"]
  front = [int(r["grid_index"]) for r in rows if r["pareto"] == "True"]
  assert front == metrics["pareto_front"] and front


def test_whole_sweep_is_traced_once():
  # Every K, every R and every rollout in one program: traced (hence compiled) once, and the
  # per-rollout pipeline traced once (vmapped), not once per grid point or per K.
  _, _, _, traces = tiny_sweep()
  assert traces == {"program": 1, "element": 1}


def test_bootstrap_interval_agrees_with_the_normal_one_on_normal_data():
  """On 390 normal values the bootstrap interval of the mean is the textbook one,
  mean +- z s / sqrt(n), to within the bootstrap's own noise (a few % of the width)."""
  from experiments import stats
  rng = np.random.default_rng(3)
  v = rng.normal(2.0, 0.5, 400)
  ok = np.ones(400, bool)
  ok[:10] = False
  v[:5] = np.nan  # non-finite values never enter (and are flagged)
  mean, lo, hi, n = stats.bootstrap_interval(v, ok, 0.95)
  good = v[10:]
  half = 1.959963984540054 * good.std(ddof=1) / math.sqrt(390)
  assert n == 390
  assert mean == pytest.approx(good.mean(), rel=1e-12)
  assert lo == pytest.approx(good.mean() - half, abs=0.08 * half)
  assert hi == pytest.approx(good.mean() + half, abs=0.08 * half)
  assert stats.bootstrap_interval(v, ok, 0.95) == (mean, lo, hi, n)  # seeded
  assert np.isnan(stats.bootstrap_interval(v, np.zeros(400, bool), 0.95)[0])
  assert np.isnan(stats.bootstrap_interval(v[10:11], ok[10:11], 0.95)[1])  # n = 1: no CI


def test_bootstrap_intervals_of_rows_are_the_intervals_of_each_row():
  """The batched intervals (a sweep's table: rows sharing a valid set share one product) are
  those of one call per row, whatever mix of valid sets, NaNs and tiny counts."""
  from experiments import stats
  rng = np.random.default_rng(4)
  v = rng.lognormal(size=(6, 50))
  ok = np.ones((6, 50), bool)
  ok[1, :7] = False
  v[2, 3] = np.nan
  ok[4, 1:] = False  # n = 1
  ok[5] = False      # n = 0
  rows = stats.bootstrap_intervals(v, ok, 0.9)
  for got, want in zip(rows, [stats.bootstrap_interval(v[i], ok[i], 0.9) for i in range(6)]):
    np.testing.assert_allclose(got, want, rtol=1e-12)  # NaN where want is NaN
  assert [r[3] for r in rows] == [50, 43, 49, 50, 1, 0]


def test_bootstrap_interval_of_a_skewed_non_negative_metric_is_not_negative():
  """Mostly zeros and one large value (a saturation fraction, say): the normal interval's
  lower end is negative, the bootstrap's is not."""
  from experiments import stats
  v = np.zeros(20)
  v[0] = 1.0
  mean, lo, hi, n = stats.bootstrap_interval(v, np.ones(20, bool), 0.95)
  assert mean - 1.96 * v.std(ddof=1) / math.sqrt(20) < 0
  assert 0.0 <= lo <= mean <= hi <= 1.0


def _table(config, vals, finite, ik_ok=None, riccati_ok=None):
  from experiments import sweep
  metrics = {name: vals.copy() for name in sweep.METRICS}
  metrics["finite"] = finite
  metrics["ik_ok"] = np.ones_like(finite) if ik_ok is None else ik_ok
  metrics["riccati_ok"] = np.ones_like(finite) if riccati_ok is None else riccati_ok
  return sweep.table(sweep.make_grid(config), metrics, np.array([7.0]), 0.95, config.sweep)


def test_table_counts_and_excludes_non_finite_rollouts():
  config = tiny_config("sweep.n_components=[3]", "sweep.r_scales=[0.1]",
                       "sweep.min_finite_fraction=0.75")
  vals = np.array([[0.1, 0.2, 0.3, 1e30]])
  finite = np.array([[True, True, True, False]])
  (row,) = _table(config, vals, finite, riccati_ok=np.array([[True, False, True, True]]))
  assert row["n_not_finite"] == 1 and row["n_riccati_failed"] == 1 and row["n_valid"] == 3
  assert row["placement_error_mean"] == pytest.approx(0.2)  # the unstable rollout left out
  assert row["bic"] == 7.0 and row["ranked"] and row["fails"] == ""
  # a missed start counts as invalid
  (row,) = _table(config, vals, finite, ik_ok=np.array([[False, True, True, True]]))
  assert row["n_valid"] == 2 and not row["ranked"]
  assert row["placement_error_mean"] == pytest.approx(0.25)
  assert row["fails"] == "2 of 4 valid < sweep.min_finite_fraction = 0.75"


def test_a_point_outside_the_physical_bounds_is_reported_as_failing_and_why():
  config = tiny_config("sweep.n_components=[3]", "sweep.r_scales=[0.1]",
                       "sweep.max_unstable=0", "sweep.max_placement=0.012",
                       "sweep.max_saturation=0.002", "sweep.max_peak_force=20",
                       "sweep.min_finite_fraction=0.5")
  vals = np.full((1, 4), 0.01)  # 1 cm placement, 1 % saturated, 0.01 N peak
  (row,) = _table(config, vals, np.array([[True, True, True, False]]))
  assert not row["ranked"] and not row["pareto"]
  assert row["fails"] == ("1 unstable > sweep.max_unstable = 0; saturation 0.01 > "
                          "sweep.max_saturation = 0.002 (5x)")


def test_pareto_front_keeps_the_points_no_other_point_beats_everywhere():
  from experiments import evaluation
  v = np.array([[1.0, 3.0], [2.0, 2.0], [3.0, 1.0], [2.5, 2.5], [0.5, 0.5], [1.5, 1.5]])
  ok = np.array([True, True, True, True, False, True])  # the best point is not ranked
  got = evaluation.pareto_front(v, ok)
  assert got.tolist() == [True, False, True, False, False, True]
  assert evaluation.pareto_front(np.array([[1.0, 1.0], [1.0, 1.0]]), [True, True]).all()


def test_a_point_resting_on_few_rollouts_is_not_ranked_best():
  """The best grid point is the lowest objective among the ranked ones: a lower mean over
  1 of 8 rollouts does not win (today's failure: "best" on 1 of 8, with a null interval)."""
  from experiments import sweep
  config = tiny_config("sweep.n_components=[3]", "sweep.r_scales=[0.1, 1.0]",
                       "sweep.min_finite_fraction=0.9")
  vals = np.array([[0.01] * 8, [0.1] * 8])
  rows = _table(config, vals, np.array([[True] + [False] * 7, [True] * 8]))
  assert [r["ranked"] for r in rows] == [False, True]
  assert rows[0]["objective_mean"] < rows[1]["objective_mean"]
  assert np.isnan(rows[0]["placement_error_ci_lo"])  # 1 valid rollout: no interval
  assert sweep.best(rows)["grid_index"] == 1


def test_grid_and_r_matrices():
  from experiments import sweep
  config = tiny_config("sweep.ratios=[1.0, 10.0]", "sweep.shapes=[[1, 1, 1], [1, 10, 10]]")
  grid = sweep.make_grid(config)
  assert len(grid.r) == 2 * 2 * 2 * 2
  i = next(j for j in range(len(grid.r)) if grid.n_components[j] == 3 and grid.r[j] == 0.5
           and grid.ratio[j] == 10.0 and grid.shape[j, 1] == 10.0)
  np.testing.assert_allclose(np.diag(grid.cost[i]), [0.5, 5, 5, 5, 50, 50])
  assert np.count_nonzero(grid.cost[i] - np.diag(np.diag(grid.cost[i]))) == 0
  assert list(grid.k_values) == [2, 3] and set(grid.k_index) == {0, 1}


def test_too_many_devices_is_a_config_error():
  from experiments import pipeline, progress, record, sweep
  from experiments.config import ConfigError
  with pytest.raises(ConfigError, match="sweep.n_devices"):
    sweep.run(pipeline.resolve(tiny_config("sweep.n_devices=64")), tempfile.mkdtemp(),
              record.Tee([]), progress.Progress(quiet=True))


def test_sweep_through_the_api_writes_its_folder(tmp_path):
  """`experiments.run` on the tiny sweep's Config (the same compiled program): the folder
  holds what a sweep writes, and the run reports the same best point."""
  import experiments
  config, metrics, _, _ = tiny_sweep()
  m = experiments.run(config, out=tmp_path / "sweep")
  assert {"config.toml", "metrics.json", "sweep.csv"} <= {
      p.name for p in (tmp_path / "sweep").iterdir()}
  assert m["n_ranked"] + m["n_not_ranked"] == 4
  assert m["best_grid_index"] == metrics["best_grid_index"]
  assert m["ci_method"].startswith("percentile bootstrap")


def test_the_tradeoff_is_drawn_and_recorded(tmp_path):
  """The sweep's trade-off from its rows: tradeoff.png written, the recording's points and
  front read back with one point per grid row and the front's points in person-force order."""
  pytest.importorskip("matplotlib")
  rr = pytest.importorskip("rerun")
  from experiments import evaluation, figures, record
  config = tiny_config("sweep.n_components=[3]", "sweep.r_scales=[0.1, 1.0]",
                       "sweep.ratios=[0.1, 1.0]")
  rows = _table(config, np.array([[0.01] * 4, [0.02] * 4, [0.03] * 4, [0.04] * 4]),
                np.ones((4, 4), bool))
  from experiments import sweep
  rows[1]["human_rms_force_mean"], rows[1]["tracking_error_mean"] = 0.001, 0.5  # a front
  front = evaluation.pareto_front(np.array([[r[f"{k}_mean"] for k in sweep.PARETO]
                                            for r in rows]), [r["ranked"] for r in rows])
  for r, p in zip(rows, front):
    r["pareto"] = bool(p)
  pts = evaluation.tradeoff_points(rows)
  assert pts["pareto"].tolist() == [True, True, False, False]
  np.testing.assert_allclose(pts["tracking"][:2], [10.0, 500.0])  # mm
  fig = figures.FigureRecorder(tmp_path)
  fig.tradeoff(pts)
  fig.close()
  assert (tmp_path / "tradeoff.png").stat().st_size > 10_000
  rec = record.Recorder("test", "tradeoff", tmp_path / "t.rrd")
  rec.tradeoff(pts)
  rec.close()
  n_points = {}
  for chunk in rr.chunk.RrdReader(str(tmp_path / "t.rrd")).stream():
    batch = chunk.to_record_batch()
    if "Points2D:positions" in batch.schema.names:
      n_points[chunk.entity_path] = len(batch.column("Points2D:positions").to_pylist()[0])
  assert n_points == {"/tradeoff/precision/points": 4, "/tradeoff/effort/points": 4}


def test_check_memory_names_the_chunk_size_before_the_run():
  """One call needing more than the device holds (the shipped sweep at chunk_size = 16,384:
  109 GiB on an 80 GB H100) is a ConfigError naming sweep.chunk_size and a size that fits;
  nothing where it fits or where the device reports no limit (the CPU)."""
  from types import SimpleNamespace as NS

  from experiments import sweep
  from experiments.config import ConfigError
  gib = 2**30
  mem = lambda need: NS(memory_analysis=lambda: NS(  # noqa: E731
      peak_memory_in_bytes=need, temp_size_in_bytes=need, argument_size_in_bytes=0,
      output_size_in_bytes=0))
  h100 = NS(memory_stats=lambda: {"bytes_limit": 79 * gib})
  with pytest.raises(ConfigError, match=r"sweep.chunk_size = 16384: one call of 15600 "
                                        r"rollouts needs 109.0 GiB .* <= 10175"):
    sweep.check_memory(mem(109 * gib), 15600, 16384, device=h100)
  sweep.check_memory(mem(50 * gib), 7280, 8192, device=h100)
  sweep.check_memory(mem(109 * gib), 15600, 16384, device=NS(memory_stats=lambda: None))
