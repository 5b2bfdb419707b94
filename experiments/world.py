"""Geometry for the recording and figures: a robot's task space in the world's 3-D
(`World`), rotations as quaternions, Gaussians as ellipsoids (numpy)."""

import numpy as np


def rotation_to_quat_xyzw(rot: np.ndarray) -> np.ndarray:
  """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (x, y, z, w)."""
  rot = np.asarray(rot, np.float64)
  m = rot.reshape(-1, 3, 3)
  q = np.empty((len(m), 4))
  for i, r in enumerate(m):  # Shepperd's method, branch on the largest diagonal term
    tr = np.trace(r)
    if tr > 0:
      s = 2.0 * np.sqrt(1.0 + tr)
      q[i] = [(r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s, s / 4]
    else:
      k = int(np.argmax(np.diag(r)))
      a, b = (k + 1) % 3, (k + 2) % 3
      s = 2.0 * np.sqrt(1.0 + r[k, k] - r[a, a] - r[b, b])
      v = np.empty(4)
      v[k], v[a], v[b] = s / 4, (r[a, k] + r[k, a]) / s, (r[b, k] + r[k, b]) / s
      v[3] = (r[b, a] - r[a, b]) / s
      q[i] = v
  return (q / np.linalg.norm(q, axis=1, keepdims=True)).reshape(rot.shape[:-2] + (4,))


def rotation_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
  """(4,) unit quaternion (x, y, z, w) -> (3, 3) rotation matrix."""
  x, y, z, w = np.asarray(quat_xyzw, np.float64) / np.linalg.norm(quat_xyzw)
  return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def wxyz_to_xyzw(quat: np.ndarray) -> np.ndarray:
  """MuJoCo's (..., 4) w, x, y, z quaternions -> Rerun's x, y, z, w."""
  return np.roll(np.asarray(quat), -1, axis=-1)


def ellipsoids(means: np.ndarray, covs: np.ndarray, n_sigma: float = 2.0):
  """(K, 3) means and (K, 3, 3) covariances -> centers, half sizes, quaternions (xyzw)."""
  vals, vecs = np.linalg.eigh(np.asarray(covs, np.float64))
  flip = np.linalg.det(vecs) < 0
  vecs[flip, :, 0] *= -1.0
  half = n_sigma * np.sqrt(np.clip(vals, 0.0, None))
  return np.asarray(means, np.float64), half, rotation_to_quat_xyzw(vecs)


class World:
  """A d-D robot's task-space arrays in the world's 3-D, for the recording and figures
  (`to_world`, `to_world_rotation`: the robot's; the arms': the identity). The planar
  robot's plane is the world's x-z plane: its x2 (vertical) is the recording's x3, so the
  blueprint is the WAM's (pushes along x1 and x3, ellipsoids, links).

  Shapes: vec (..., d) -> (..., 3); state (..., 3d) -> (..., 9) and its covariance;
  data (..., 1 + 3d) -> (..., 10) and its covariance; mat (..., d, d) -> (..., 3, 3).
  """

  def __init__(self, to_world, to_world_rotation, d: int):
    self.d, self.rotation = d, to_world_rotation
    self.e = np.asarray(to_world(np.eye(d)), np.float64).T  # (3, d): the axes' images
    self.e_state = np.kron(np.eye(3), self.e)  # (9, 3d)
    self.e_data = np.zeros((10, 1 + 3 * d))
    self.e_data[0, 0], self.e_data[1:, 1:] = 1.0, self.e_state

  def vec(self, x):
    return np.asarray(x, np.float64) @ self.e.T

  def state(self, z):
    return np.asarray(z, np.float64) @ self.e_state.T

  def state_cov(self, c):
    return self.e_state @ np.asarray(c, np.float64) @ self.e_state.T

  def data(self, z):
    return np.asarray(z, np.float64) @ self.e_data.T

  def data_cov(self, c):
    return self.e_data @ np.asarray(c, np.float64) @ self.e_data.T

  def mat(self, k):
    return self.e @ np.asarray(k, np.float64) @ self.e.T

  def axis(self, a: int) -> int:
    """The world axis (1-based) of task axis a (1-based)."""
    return int(np.argmax(np.abs(self.e[:, a - 1]))) + 1

  def axes(self, by_axis: dict) -> dict:
    """{task axis: (..., d)} -> {world axis: (..., 3)}."""
    return {self.axis(a): self.vec(v) for a, v in by_axis.items()}
