"""Problems shared by several benchmark scripts (the scripts import this, never each other).

- `paper_sized_data`: demonstrations of the paper's size along noisy bell-shaped paths, with
  their frames (bench_em, and through `trajectories` bench_gains and bench_care).
- `trajectories`, `precisions`: B GMR trajectories of a TP-GMM fitted on them, for new frames
  (through the library: `to_frames`, `fit`, `task_frames`, `product`, `gmr_trajectory`), and
  `Q_t` as `impedance_gains` builds it from their covariances.
- `random_precisions`: independent `Q = Sigma^{-1}` of the 9-state system (bench_care).
"""

import jax
import jax.numpy as jnp
import numpy as np

import tpgmm_jax as tg
from tpgmm_jax import gains
from tpgmm_jax.frames import task_frames


def paper_sized_data(rng, n=5, t=1000, d_space=3, p=2):
  """Demonstrations `[t; x; xd; f]` (D = 1 + 3 d) along noisy bell-shaped paths, and frames."""
  time_ = np.linspace(0.0, 1.0, t)
  bell = np.exp(-0.5 * ((time_ - 0.5) / 0.15) ** 2)
  start = rng.normal(size=(n, d_space))
  target = start + np.array([1.0, 0.0, 0.0]) + 0.1 * rng.normal(size=(n, d_space))
  x = (start[:, None] + (target - start)[:, None] * time_[None, :, None]
       + 0.3 * bell[None, :, None] * np.array([0.0, 0.0, 1.0]))
  x = x + 0.01 * rng.normal(size=x.shape)
  xd = np.gradient(x, time_, axis=1)
  f = 0.5 * bell[None, :, None] * rng.normal(size=(n, 1, d_space)) + 0.01 * rng.normal(size=x.shape)
  data = np.concatenate([np.broadcast_to(time_[None, :, None], (n, t, 1)), x, xd, f], axis=-1)
  origins = np.stack([start, target], axis=1)[:, :p]  # (N, P, d)
  angles = rng.uniform(-np.pi, np.pi, (n, p))
  rot = np.zeros((n, p, d_space, d_space))
  rot[..., 0, 0] = rot[..., 1, 1] = np.cos(angles)
  rot[..., 0, 1], rot[..., 1, 0] = -np.sin(angles), np.sin(angles)
  rot[..., 2, 2] = 1.0
  A, b = jax.vmap(task_frames)(jnp.asarray(origins), jnp.asarray(rot))
  return data, np.asarray(A), np.asarray(b)


DURATION = 10.0  # s, the paper's task
FLOOR = (1e-4, 1e-3, 0.25)  # the shipped control.cov_floor


def trajectories(batch: int, steps: int, dtype, seed: int = 0):
  """(B, T, 9) GMR means, (B, T, 9, 9) covariances and dt from a fitted model, new frames."""
  rng = np.random.default_rng(seed)
  data, A, b = paper_sized_data(rng, n=5, t=200)
  data = data.copy()
  data[..., 0] *= DURATION
  data[..., 4:7] /= DURATION  # velocities of the rescaled time
  X = tg.to_frames(jnp.asarray(data, dtype), jnp.asarray(A, dtype), jnp.asarray(b, dtype))
  model, _ = jax.jit(tg.fit, static_argnames="max_iter")(
      X, tg.init_time_slices(X, 7, reg=1e-4), reg=1e-4, tol=1e-6, max_iter=100)
  origins = np.asarray(b[0, :, 1:4])[None] + rng.uniform(-0.05, 0.05, (batch, 2, 3))
  yaw = rng.uniform(-0.2, 0.2, (batch, 2))
  rot = np.zeros((batch, 2, 3, 3))
  rot[..., 0, 0] = rot[..., 1, 1] = np.cos(yaw)
  rot[..., 0, 1], rot[..., 1, 0] = -np.sin(yaw), np.sin(yaw)
  rot[..., 2, 2] = 1.0
  rot = np.asarray(A[0, :, 1:4, 1:4])[None] @ rot
  times = jnp.linspace(0.0, DURATION, steps, dtype=dtype)

  def one(o, r):
    a_new, b_new = tg.task_frames(o, r)
    return tg.gmr_trajectory(tg.product(model, a_new, b_new), times)

  mean, cov = jax.jit(jax.vmap(one))(jnp.asarray(origins, dtype), jnp.asarray(rot, dtype))
  return mean, cov, DURATION / (steps - 1)


def precisions(cov, floor, coupling, dtype):
  """(..., T, 9, 9) `Q_t` as `impedance_gains` builds it (floor, coupling, Eq. (18))."""
  if floor is not None:
    cov = gains.floor_covariance(cov, floor)
  if coupling == "passive":
    cov = gains.decouple_force(cov)
  prec = lambda c: gains.precision_from_covariance(c, gains.default_cov_reg(dtype))
  return jax.vmap(prec)(cov.reshape((-1,) + cov.shape[-2:])).reshape(cov.shape)


def random_precisions(count: int, cond_max: float, seed: int = 0) -> np.ndarray:
  """(count, 9, 9) precision matrices `Q = Sigma^{-1}`, `Sigma = 1e-3 U diag(l) U^T`."""
  rng = np.random.default_rng(seed)
  u, _ = np.linalg.qr(rng.normal(size=(count, 9, 9)))
  log_cond = rng.uniform(0.0, np.log10(cond_max), size=(count, 1))
  eig = 10.0 ** (np.linspace(0.0, 1.0, 9)[None, :] * log_cond)  # 1 .. cond
  q = np.einsum("bij,bj,bkj->bik", u, 1e3 / eig, u)
  return 0.5 * (q + np.swapaxes(q, 1, 2))
