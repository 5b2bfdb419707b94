"""Planar recordings at their own scale: the robot sized from the demonstrations
(`sims.robots.planar.adapt`) and a partner carrying along the learned reference reproduce a
fast carry (2 m in 1 s, three frames) on new frames physically (issue 19's bounds)."""

import jax
import numpy as np

from experiments import config as config_lib, pipeline, record, reproduce
from experiments.progress import Progress
from sims import planar_demos
from sims.robots import planar

FAST = dict(scale=5.0, duration=2.5, mass=0.1, drag=0.5, n_samples=125, n_frames=3)


def test_demo_sizes_recover_the_generators_mass_and_drag():
  """Noise-free demonstrations of f = e(t) (m a + c v): the fit is the generator's m, c
  (the engagement ramps weigh the held samples; 10 % of the peak force selects them)."""
  demos = planar_demos.generate(jax.random.PRNGKey(0), 6, noise=(0.0, 0.0, 0.0),
                                dtype=np.float64, **FAST)
  s = planar.demo_sizes(np.asarray(demos.data))
  np.testing.assert_allclose([s["mass"], s["drag"]], [0.1, 0.5], rtol=0.25)
  d = np.asarray(demos.data)
  assert np.isclose(s["peak_speed"], np.linalg.norm(d[..., 3:5], axis=-1).max())
  assert 1.8 < np.linalg.norm(demos.origins[:, 1] - demos.origins[:, 0], axis=-1).mean() < 2.2
  env = planar.adapt(planar.make_env(), d)
  assert env.mass == s["mass"] and np.isclose(env.force_limit, 2 * s["peak_effort"])
  assert np.isclose(env.vel_limit, 3 * s["peak_speed"])
  # a key given is kept: the actuators are then sized for that mass
  heavy = planar.adapt(planar.make_env(), d, mass=2.0)
  assert heavy.mass == 2.0 and heavy.force_limit > 2 * 2.0 * 9.81


def test_fast_carry_reproduces_on_new_frames(tmp_path):
  """2 m in 1 s (peak 5.8 m/s, about 5 N): 0 unstable, tracking < 1 cm, saturation < 1 %,
  peak partner force < 30 N on 8 new frame sets. The control period is the physics step
  (2 ms): held for 10 ms the reference moves 5.8 cm a step (docs/robots.md).

  Run through the experiment stage (`reproduce.run`); that the CLI's input check
  (`experiments.plausibility`) lets this dataset through is tests/test_experiments_checks."""
  planar_demos.to_npz(planar_demos.generate(jax.random.PRNGKey(4), 12, **FAST),
                      tmp_path / "fast.npz")
  sets = ("experiment.fast_compile=true", "demos.source=npz",
          f"demos.path={tmp_path / 'fast.npz'}", "rollout.robot=planar",
          "control.shape=[1, 1]", "perturbation.enabled=false", "model.n_components=8",
          "rollout.n_rollouts=8", "rollout.control_dt=0.002")
  config, _ = config_lib.load("paper", sets)
  m = reproduce.run(pipeline.resolve(config), tmp_path, record.Tee(), Progress(quiet=True))
  assert m["rollouts_not_finite"] == 0 and m["riccati_failed"] == 0
  assert m["tracking_error"]["max"] < 0.01
  assert m["saturation"]["max"] < 0.01
  assert m["peak_force"]["max"] < 30.0
  assert m["placement_error"]["max"] < 0.01
  assert 0.07 < m["robot"]["mass_kg"] < 0.13
