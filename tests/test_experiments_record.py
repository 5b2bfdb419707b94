"""The Rerun logging stage on synthetic arrays: entities written, read back, geometry right."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from experiments import record


def read_entities(path):
  """entity path -> list of component column names, over every chunk of an .rrd file."""
  import rerun as rr
  entities = {}
  for chunk in rr.chunk.RrdReader(str(path)).stream():
    names = [n for n in chunk.to_record_batch().schema.names if ":" in n]
    entities.setdefault(chunk.entity_path, set()).update(names)
  return entities


def test_quaternions_match_scipy():
  rots = Rotation.random(50, random_state=1).as_matrix()
  q = record.rotation_to_quat_xyzw(rots)
  ref = Rotation.from_matrix(rots).as_quat()  # xyzw
  np.testing.assert_allclose(np.abs(np.sum(q * ref, axis=1)), 1.0, atol=1e-12)
  np.testing.assert_allclose(record.wxyz_to_xyzw(np.array([1.0, 2, 3, 4])), [2.0, 3, 4, 1])


def test_rotation_matrix_matches_scipy():
  q = Rotation.random(5, random_state=4).as_quat()
  for qi in q:
    np.testing.assert_allclose(record.rotation_matrix(qi), Rotation.from_quat(qi).as_matrix(),
                               atol=1e-12)


def test_ellipsoids_reconstruct_the_covariance():
  rng = np.random.default_rng(0)
  m = rng.normal(size=(6, 3, 3))
  covs = m @ np.swapaxes(m, 1, 2) + 0.1 * np.eye(3)
  centers, half, quat = record.ellipsoids(np.zeros((6, 3)), covs, n_sigma=2.0)
  rot = Rotation.from_quat(quat).as_matrix()
  rebuilt = rot @ (np.eye(3) * (half[:, None, :] / 2.0) ** 2) @ np.swapaxes(rot, 1, 2)
  np.testing.assert_allclose(rebuilt, covs, rtol=1e-9, atol=1e-12)


def test_tee_fans_out_and_skips_missing_methods():
  calls = []

  class Sink:
    def demos(self, *args):
      calls.append(args)

  tee = record.Tee([Sink(), object()])
  tee.demos(1, 2)
  tee.gains(3)  # no sink has it: nothing happens
  assert calls == [(1, 2)] and tee.active and not record.Tee().active


@pytest.fixture(scope="module")
def synthetic_recording(tmp_path_factory):
  rng = np.random.default_rng(0)
  n, t, k, p, b = 3, 40, 4, 2, 10
  times = np.linspace(0.0, 2.0, t)
  data = rng.normal(size=(n, t, 10))
  data[..., 0] = times
  origins = rng.normal(size=(n, p, 3))
  rots = Rotation.random(n * p, random_state=2).as_matrix().reshape(n, p, 3, 3)
  m = rng.normal(size=(k, p, 10, 10))
  covs = m @ np.swapaxes(m, -1, -2) + np.eye(10)
  cov_t = np.tile(np.eye(9), (t, 1, 1))
  gains = rng.normal(size=(3, t, 3, 3))
  path = tmp_path_factory.mktemp("rec") / "recording.rrd"
  rec = record.Recorder("test", recording_id="synthetic", path=path)
  rec.demos(data, origins, rots)
  rec.tpgmm(rng.normal(size=(n, t, p, 10)), rng.normal(size=(k, p, 10)), covs)
  rec.reproduction("reproduction_0", rng.normal(size=(k, 10)), covs[:, 0],
                   rng.normal(size=(t, 9)))
  rec.reference(times, rng.normal(size=(t, 9)), cov_t)
  rec.gains(times, *gains)
  rec.rollouts("reproductions", times, rng.normal(size=(b, t, 3)),
               {"placement_error": rng.random(b)}, {"tracking_error": rng.random((b, t))},
               n_sample=2)
  rec.perturbation("push_x1", times, rng.normal(size=(t, 3)), rng.normal(size=(t, 3)),
                   rng.normal(size=(t, 3)))
  quat = Rotation.random(t * 2, random_state=3).as_quat(scalar_first=True).reshape(t, 2, 4)
  geoms = {"link_1": [dict(type="capsule", size=np.array([0.05, 0.2, 0.0]), pos=np.zeros(3),
                           quat=np.array([1.0, 0, 0, 0]), rgba=np.array([0.5, 0.5, 0.5, 1]))],
           "link_2": [dict(type="box", size=np.array([0.1, 0.1, 0.1]), pos=np.zeros(3),
                           quat=np.array([1.0, 0, 0, 0]), rgba=np.array([0.5, 0.5, 0.5, 1]))]}
  rec.robot(times, ["link_1", "link_2"], rng.normal(size=(t, 2, 3)), quat, geoms)
  rec.close()
  return path, read_entities(path), times


def test_recording_holds_the_expected_entities(synthetic_recording):
  _, entities, _ = synthetic_recording
  expected = {
      "/world/demos/demo_0": "LineStrips3D:strips",
      "/world/demos/frames": "Arrows3D:vectors",
      "/frames/start/gaussians": "Ellipsoids3D:half_sizes",
      "/frames/target/demos": "LineStrips3D:strips",
      "/world/reproduction_0/gaussians": "Ellipsoids3D:centers",
      "/world/reproduction_0/reference": "LineStrips3D:strips",
      "/plots/reference/position/x1": "Scalars:scalars",
      "/plots/reference/force/x3": "Scalars:scalars",
      "/plots/gains/stiffness": "Scalars:scalars",
      "/plots/gains/force_gain": "Scalars:scalars",
      "/plots/rollouts/tracking_error": "Scalars:scalars",
      "/stats/reproductions/placement_error": "BarChart:values",
      "/world/reproductions/executed": "LineStrips3D:strips",
      "/plots/perturbation/push_x1/deviation": "Scalars:scalars",
      "/world/robot/links/link_2": "Transform3D:quaternion",
      "/world/robot/skeleton": "LineStrips3D:strips",
      "/world/robot/links/link_1/geom_0": "Capsules3D:lengths",
      "/world/robot/links/link_2/geom_0": "Boxes3D:half_sizes",
  }
  for entity, component in expected.items():
    assert component in entities.get(entity, ()), (entity, sorted(entities))


def test_series_are_sent_in_bulk_with_the_values(synthetic_recording):
  import rerun as rr
  path, _, times = synthetic_recording
  rows = []
  for chunk in rr.chunk.RrdReader(str(path)).stream():
    if chunk.entity_path == "/plots/gains/stiffness":
      batch = chunk.to_record_batch()
      if "Scalars:scalars" in batch.schema.names:
        rows += batch.column("Scalars:scalars").to_pylist()
  assert len(rows) == len(times) and all(len(r) == 3 for r in rows)
