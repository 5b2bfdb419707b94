"""to_frames against a per-sample numpy solve, for fixed and time-varying frames."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tpgmm_jax as tj
from tpgmm_jax.frames import task_frames

to_frames_jit = jax.jit(tj.to_frames)


def ref_to_frames(data, A, b):
  n, t, d = data.shape
  p = A.shape[-3]
  A = A if A.ndim == 5 else np.broadcast_to(A[:, None], (n, t, p, d, d))
  b = b if b.ndim == 4 else np.broadcast_to(b[:, None], (n, t, p, d))
  out = np.zeros((n, t, p, d))
  for i in range(n):
    for s in range(t):
      for j in range(p):
        out[i, s, j] = np.linalg.solve(A[i, s, j], data[i, s] - b[i, s, j])
  return out


def random_frames(rng, shape, d):
  """Well-conditioned, deliberately non-orthonormal bases: I + 0.4 * noise."""
  return np.eye(d) + 0.4 * rng.normal(size=shape + (d, d))


@pytest.mark.parametrize("p, d", [(2, 10), (3, 3)])
@pytest.mark.parametrize("varying", [(False, False), (True, False), (False, True), (True, True)],
                         ids=["fixed", "A_t", "b_t", "A_t_b_t"])
def test_matches_numpy(p, d, varying):
  rng = np.random.default_rng(p + d)
  n, t = 2, 7
  data = rng.normal(size=(n, t, d))
  A = random_frames(rng, (n, t, p) if varying[0] else (n, p), d)
  b = rng.normal(size=(n, t, p, d) if varying[1] else (n, p, d))
  got = tj.to_frames(data, A, b)
  assert got.shape == (n, t, p, d)
  np.testing.assert_allclose(got, ref_to_frames(data, A, b), rtol=1e-10, atol=1e-12)
  # Round trip: A X + b gives the data back in every frame.
  A5 = A if varying[0] else A[:, None]
  b4 = b if varying[1] else b[:, None]
  back = np.einsum("ntpde,ntpe->ntpd", np.broadcast_to(A5, (n, t, p, d, d)), got) + b4
  np.testing.assert_allclose(back, np.broadcast_to(data[:, :, None], back.shape), atol=1e-12)


def test_paper_frames_keep_time_and_float32():
  rng = np.random.default_rng(0)
  n, t = 3, 5
  angles = rng.uniform(0, np.pi, (n, 2))
  rot = np.zeros((n, 2, 3, 3))
  rot[..., 0, 0] = rot[..., 1, 1] = np.cos(angles)
  rot[..., 0, 1], rot[..., 1, 0] = -np.sin(angles), np.sin(angles)
  rot[..., 2, 2] = 1
  A, b = jax.vmap(task_frames)(jnp.asarray(rng.normal(size=(n, 2, 3))), jnp.asarray(rot))
  data = rng.normal(size=(n, t, 10))
  got = to_frames_jit(data.astype(np.float32), A.astype(jnp.float32), b.astype(jnp.float32))
  assert got.dtype == jnp.float32
  np.testing.assert_array_equal(got[..., 0], np.broadcast_to(data[:, :, None, 0], (n, t, 2))
                                .astype(np.float32))
  np.testing.assert_allclose(got, ref_to_frames(data, np.asarray(A), np.asarray(b)), atol=2e-5)


@pytest.mark.parametrize("case, match", [
    ("data_rank", r"data: expected rank 3 \(\(N, T, D\)\)"),
    ("A_rank", "A: expected rank 4 or 5"),
    ("A_shape", r"A: expected shape \(2, 2, 3, 3\)"),
    ("A_t_shape", r"A: expected shape \(2, 4, 2, 3, 3\)"),
    ("b_shape", r"b: expected shape \(2, 2, 3\)"),
    ("b_rank", "b: expected rank 3 or 4"),
    ("nan_data", "data: expected finite"),
    ("inf_b", "b: expected finite"),
    ("singular", "A: expected invertible"),
])
def test_bad_input(case, match):
  rng = np.random.default_rng(1)
  data, A, b = rng.normal(size=(2, 4, 3)), random_frames(rng, (2, 2), 3), rng.normal(size=(2, 2, 3))
  if case == "data_rank":
    data = data[0]
  elif case == "A_rank":
    A = A[0]
  elif case == "A_shape":
    A = A[:, :, :2, :2]
  elif case == "A_t_shape":
    A = random_frames(rng, (2, 5, 2), 3)
  elif case == "b_shape":
    b = b[:, :1]
  elif case == "b_rank":
    b = b[0]
  elif case == "nan_data":
    data[1, 2, 0] = np.nan
  elif case == "inf_b":
    b[0, 1, 2] = np.inf
  elif case == "singular":
    A[1, 0, 2] = A[1, 0, 1]
  with pytest.raises(ValueError, match=match):
    tj.to_frames(data, A, b)
