"""The planar robot (`sims.robots.planar`) against MuJoCo C, its OSC against Eq. (16), and planar
demonstrations end to end: synthetic demos from known frames (P = 2 and 3) -> EM -> product ->
GMR -> gains (D = 7) -> closed-loop MJX rollouts land where the new frames put them."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import sims
import tpgmm_jax as tg
from sims import human as human_lib, planar_demos
from sims.robots import planar
from tpgmm_jax.frames import task_frames

DURATION, N_SAMPLES, CONTROL_DT = 4.0, 100, 0.01


def test_step_matches_mujoco_c():
  env = planar.make_env(dtype=jnp.float64)
  m = planar.mj_model()
  d_c = mujoco.MjData(m)
  d_c.qpos[:] = [0.1, -0.2]
  d_c.qvel[:] = [0.3, 0.05]
  tau, f_h = np.array([4.0, 30.0]), np.array([-2.0, 1.5])
  d_c.ctrl[:] = tau
  d_c.xfrc_applied[1, [0, 2]] = f_h
  mujoco.mj_step(m, d_c)
  d = mjx_data = planar.mjx.make_data(env.mx)
  d = mjx_data.replace(qpos=jnp.array([0.1, -0.2]), qvel=jnp.array([0.3, 0.05]))
  d = planar.mjx.fwd_velocity(env.mx, planar.mjx.fwd_position(env.mx, d))
  out = planar.step(env, d, jnp.asarray(tau), jnp.asarray(f_h))
  np.testing.assert_allclose(out.qpos, d_c.qpos, atol=1e-12)
  np.testing.assert_allclose(out.qvel, d_c.qvel, atol=1e-12)


@pytest.mark.parametrize("shape", [True, False])
def test_osc_gives_eq16_with_inertia_shaping(shape):
  env = planar.make_env(dtype=jnp.float64, shape_inertia=shape, mass=2.5)
  d = planar.mjx.make_data(env.mx).replace(qpos=jnp.array([0.2, 0.1]))
  d = planar.mjx.fwd_velocity(env.mx, planar.mjx.fwd_position(env.mx, d))
  u, f = jnp.array([0.5, -1.0]), jnp.array([3.0, 2.0])
  out = planar.step(env, d, planar.osc_force(env, d, u, f), f)
  xdd = np.asarray(out.qvel) / env.physics_dt
  want = u + f if shape else u + f / 2.5  # Eq. (16) | Eq. (2) alone: Lambda^-1 f
  np.testing.assert_allclose(xdd, want, atol=1e-9)


def test_synthetic_demos_follow_their_frames():
  demos = planar_demos.generate(jax.random.PRNGKey(0), 4, n_samples=N_SAMPLES,
                                duration=DURATION, noise=(0.0, 0.0, 0.0), dtype=jnp.float64)
  assert demos.data.shape == (4, N_SAMPLES, 7) and demos.A.shape == (4, 2, 7, 7)
  t = np.asarray(demos.data[0, :, 0])
  for i in range(4):
    g = np.argmin(np.abs(t - 0.27 * DURATION))  # grasped, before the carry
    np.testing.assert_allclose(demos.data[i, g, 1:3], demos.origins[i, 0], atol=1e-3)
    r = np.argmin(np.abs(t - 0.80 * DURATION))
    np.testing.assert_allclose(demos.data[i, r, 1:3], demos.origins[i, 1], atol=1e-3)
  f = np.abs(np.asarray(demos.data[..., 5:7]))
  assert np.all(f[:, t < 0.2 * DURATION] == 0.0) and np.all(f[:, t > 0.85 * DURATION] == 0.0)
  assert np.max(f) > 0.5


def _reproduce(n_frames, k, n_demos):
  dtype = jnp.float64
  demos = planar_demos.generate(jax.random.PRNGKey(1), n_demos, n_samples=N_SAMPLES,
                                duration=DURATION, n_frames=n_frames, dtype=dtype)
  X = tg.to_frames(demos.data, demos.A, demos.b)
  # EM reports convergence after two successive updates below tol (tpgmm_jax.em.fit): 102
  # updates for the 2-frame case here.
  model, info = tg.fit(X, tg.init_time_slices(X, k, reg=1e-4), reg=1e-4, tol=1e-7,
                       max_iter=200)
  origins, rotations = planar_demos.sample_frames(jax.random.PRNGKey(7), 3, n_frames,
                                                  dtype=dtype)
  last = float(demos.data[0, -1, 0])
  times = CONTROL_DT * jnp.arange(int(np.floor(last / CONTROL_DT + 1e-9)) + 1, dtype=dtype)

  def one(o, rot):
    a, b = task_frames(o, rot)
    mean, cov = tg.gmr_trajectory(tg.product(model, a, b), times)
    return tg.impedance_gains(mean, cov, 0.01 * jnp.eye(4, dtype=dtype), dt=CONTROL_DT,
                              cov_floor=jnp.asarray([1e-4, 1e-3, 0.25], dtype))

  gains = jax.vmap(one)(origins, rotations)
  env = planar.make_env(control_dt=CONTROL_DT, dtype=dtype)
  duration = float(times[-1])
  heights = human_lib.reference_height(gains.reference, origins[:, 0], origins[:, 1])
  humans = [sims.make_human(DURATION, dim=2, peak_height=float(h), dtype=dtype)
            for h in heights]
  humans = jax.tree.map(lambda *x: jnp.stack(x), *humans)
  tasks = sims.Task(origins[:, 0], rotations[:, 0], origins[:, 1], rotations[:, 1])
  res = sims.rollout_batch(env, gains._replace(riccati=None, converged=None), tasks, humans,
                             jax.random.split(jax.random.PRNGKey(2), 3),
                             compiler_options=sims.FAST_COMPILE)
  del duration
  return np.asarray(times), origins, gains, res, info


# A third frame needs more demonstrations: with 6, frames T and V (whose positions vary by
# +-5 cm across demos) are estimated too tight at the grasp and pull the reference ~1 cm.
@pytest.mark.parametrize("n_frames,k,n_demos", [(2, 8, 6), (3, 10, 12)])
def test_planar_reproduction_lands_where_the_new_frames_put_it(n_frames, k, n_demos):
  times, origins, gains, res, info = _reproduce(n_frames, k, n_demos)
  assert bool(info.converged)
  assert bool(np.all(np.asarray(gains.converged)))
  ref = np.asarray(gains.reference[..., :2])
  at = lambda frac: np.argmin(np.abs(times - frac * DURATION))  # noqa: E731
  o = np.asarray(origins)
  err = lambda i, j: np.linalg.norm(ref[:, at(i)] - o[:, j], axis=-1)  # noqa: E731
  print("reference miss at grasp / release (m):", err(0.27, 0), err(0.80, 1))
  # the learned reference: at the new start when grasping, at the new target when releasing
  np.testing.assert_array_less(np.linalg.norm(ref[:, at(0.27)] - o[:, 0], axis=-1), 0.01)
  np.testing.assert_array_less(np.linalg.norm(ref[:, at(0.80)] - o[:, 1], axis=-1), 0.01)
  if n_frames == 3:  # through the new via point at mid-carry
    np.testing.assert_array_less(np.linalg.norm(ref[:, at(0.50)] - o[:, 2], axis=-1), 0.015)
  # the robot with the partner: stable, places the object at the new target
  m = res.metrics
  assert bool(np.all(np.asarray(m.finite)))
  np.testing.assert_array_less(np.asarray(m.placement_error), 0.02)
  np.testing.assert_array_less(np.asarray(m.tracking_error), 0.02)
  x = np.asarray(res.traj.x)
  np.testing.assert_array_less(np.linalg.norm(x[:, at(0.27)] - o[:, 0], axis=-1), 0.015)


def test_planar_to_world_keeps_the_action():
  rng = np.random.default_rng(0)
  r = np.asarray(sims.tasks.rot2(jnp.asarray(rng.uniform(-1, 1, 5))), np.float64)
  v = rng.normal(size=(5, 2))
  lhs = planar.to_world(np.einsum("nij,nj->ni", r, v))
  rhs = np.einsum("nij,nj->ni", planar.to_world_rotation(r), planar.to_world(v))
  np.testing.assert_allclose(lhs, rhs, atol=1e-12)
  w = planar.to_world_rotation(r)
  np.testing.assert_allclose(w @ np.swapaxes(w, -1, -2), np.broadcast_to(np.eye(3), w.shape),
                             atol=1e-12)
  np.testing.assert_allclose(np.linalg.det(w), 1.0, atol=1e-12)


def test_planar_npz_runs_the_paper_experiment_from_the_cli(tmp_path, capsys, monkeypatch):
  """`python -m experiments run paper --figures` on a slow D = 7, P = 3 .npz (0.4 m in 4 s)
  with `rollout.robot = planar`, two demonstrations held out and reproduced on their own
  frames: physical bounds, the held-out report against the known trajectories, the
  recording read back, the figures written; keys another robot's are refused by name."""
  import json
  from experiments.__main__ import main
  from tests.test_experiments_record import read_entities
  monkeypatch.setenv("TPGMM_JAX_CACHE", "off")
  planar_demos.to_npz(planar_demos.generate(jax.random.PRNGKey(4), 12, n_samples=N_SAMPLES,
                                            duration=10.0, n_frames=3), tmp_path / "d.npz")
  sets = ["experiment.fast_compile=true", "demos.source=npz", f"demos.path={tmp_path / 'd.npz'}",
          "rollout.robot=planar", "model.n_components=8", "control.shape=[1, 1]",
          "perturbation.axes=[1, 2]", "perturbation.n_frames=1", "demos.heldout=[0, 1]",
          "record.n_sample=2"]
  argv = ["run", "paper", "--out", str(tmp_path / "out"), "--quiet", "--figures"]
  for s in sets:
    argv += ["--set", s]
  assert main(argv) == 0, capsys.readouterr().err
  out = capsys.readouterr().out
  assert "the paper's claims over the run's reproductions" in out
  m = json.loads((tmp_path / "out" / "metrics.json").read_text())
  assert m["rollouts_not_finite"] == 0 and m["riccati_failed"] == 0 and m["frames"] == "heldout"
  assert m["n_rollouts"] == 2 and m["n_demos"] == 10  # two held out of twelve
  assert m["tracking_error"]["max"] < 0.01 and m["saturation"]["max"] < 0.01
  assert m["peak_force"]["max"] < 30.0 and m["placement_error"]["max"] < 0.02
  # the robot's size from the data: the generator's 2 kg felt through the engagement ramps
  assert 1.4 < m["robot"]["mass_kg"] < 2.2 and m["robot"]["force_limit_n"] < 60.0
  h = m["heldout"]
  assert h["indices"] == [0, 1] and [r["index"] for r in h["per_demo"]] == [0, 1]
  for which in ("reference", "executed"):  # the known trajectories: 1 mm, 5 mm/s, 0.05 N noise
    assert h["max"][which]["position_rmse"] < 0.02
    assert h["max"][which]["final_position_error"] < 0.03
    assert h["max"][which]["force_rmse"] < 0.6
  run_dir = next((tmp_path / "out").rglob("recording.rrd")).parent
  entities = read_entities(run_dir / "recording.rrd")
  for e in ("/world/demos/demo_0", "/world/nominal/reference", "/world/heldout/demo_1/executed",
            "/plots/perturbation/push_x3/deviation", "/world/robot/links/carriage",
            "/plots/gains/stiffness"):
    assert e in entities, e
  for png in ("fig3_frames", "fig5_reproductions", "fig6_gains", "fig7_perturbations",
              "heldout"):
    assert (run_dir / f"{png}.png").stat().st_size > 1000
  # keys of the arms' (or counting their axes) are refused, naming the key and the robot
  for bad in ("demos.source=sim", "rollout.force_feedback=tared", "control.shape=[1, 1, 1]",
              "rollout.object_mass=2", "perturbation.axes=[1, 3]"):
    assert main(argv + ["--set", bad]) != 0
    err = capsys.readouterr().err
    assert bad.split("=")[0] in err and "planar" in err, err
