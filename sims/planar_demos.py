"""Synthetic planar demonstrations whose generating frames are known (D = 7, P = 2 or 3).

A stand-in for recorded planar datasets (`[t; x; xd; f]` in 2-D): the path of each
demonstration is a function of its frames only, plus timing jitter, a height preference and
sensor noise, so a test knows where a new set of frames must put the reproduction:

  1. approach (0 -> 0.22 of the duration): from `x^S + R^S o_app` to `x^S` (minimum jerk);
  2. grasp at 0.25, carry (0.30 -> 0.70): `x^S` to `x^T`, a bell-shaped bump of the
     demonstration's height along x2; with a third frame V (a via point) the carry runs
     `x^S -> x^V` (0.30 -> 0.50) and `x^V -> x^T` (0.50 -> 0.70), passing through x^V at
     mid-carry, no bump;
  3. release at 0.78, retreat (0.85 -> 0.98): `x^T` to `x^T + R^T o_ret`.
The force is the partner's pull on the shared object while it is held, `f = e(t) (m a +
c v)` (e: `sims.human.engagement`, 0 before the grasp and after the release; a, v the plan's
acceleration and velocity), so it is 0 while approaching and retreating, as Fig. 4's.
Frames `{b_j, A_j}` as Section VI-A's, in 2-D (`tpgmm_jax.frames.task_frames`).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from sims import human as human_lib
from sims.tasks import rot2
from tpgmm_jax.frames import task_frames

PHASES = dict(approach_end=0.22, grasp=0.25, carry_start=0.30, carry_mid=0.50,
              carry_end=0.70, release=0.78, retreat_start=0.85, retreat_end=0.98)
O_APP = (-0.10, 0.08)  # m, the pre-grasp point in frame S
O_RET = (-0.05, 0.10)  # m, the retreat's end in frame T


class PlanarDemos(NamedTuple):
  """N planar demonstrations of T samples with P frames.

  Attributes:
    data: (N, T, 7) `[t, x, xd, f]`. A: (N, P, 7, 7), b: (N, P, 7) the frames.
    origins: (N, P, 2) m, rotations: (N, P, 2, 2): frame poses (S, T[, V]).
    height: (N,) m, the carry's bump. shift: (N,) s, the timing jitter.
  """

  data: jax.Array
  A: jax.Array
  b: jax.Array
  origins: jax.Array
  rotations: jax.Array
  height: jax.Array
  shift: jax.Array


def sample_frames(key: jax.Array, n: int, n_frames: int = 2, *, spread: float = 0.05,
                  angle: float = 0.3, scale: float = 1.0, dtype=jnp.float32):
  """n frame sets: S near (0, 0), T near (0.4, 0.05), V near (0.2, 0.15) m, times `scale`,
  each offset uniformly by +-spread * scale m per axis and turned by a uniform +-angle rad.

  Returns:
    origins (n, P, 2), rotations (n, P, 2, 2).
  """
  if n_frames not in (2, 3):
    raise ValueError(f"n_frames: expected 2 (S, T) or 3 (S, T, V), got {n_frames}")
  k1, k2 = jax.random.split(key)
  nominal = scale * jnp.asarray([[0.0, 0.0], [0.4, 0.05], [0.2, 0.15]][:n_frames], dtype)
  origins = nominal + scale * jax.random.uniform(k1, (n, n_frames, 2), dtype, -spread, spread)
  return origins, rot2(jax.random.uniform(k2, (n, n_frames), dtype, -angle, angle))


def plan(t, origins, rotations, duration, height, shift, scale=1.0):
  """Position (2,) and velocity (2,) of the plan at time t (s) for one demonstration's
  frames (P, 2), (P, 2, 2); `height` m, `shift` s (every phase time moved by it); the
  approach and retreat offsets (O_APP, O_RET) times `scale`."""
  f = {k: v * duration + shift for k, v in PHASES.items()}
  zero = jnp.zeros((), origins.dtype)
  x_s, x_t = origins[0], origins[1]
  pre = x_s + rotations[0] @ (scale * jnp.asarray(O_APP, origins.dtype))
  post = x_t + rotations[1] @ (scale * jnp.asarray(O_RET, origins.dtype))
  p1, v1 = human_lib.bell_path(t, zero, f["approach_end"], pre, x_s, zero)
  if origins.shape[0] >= 3:
    pa, va = human_lib.bell_path(t, f["carry_start"], f["carry_mid"], x_s, origins[2], zero)
    pb, vb = human_lib.bell_path(t, f["carry_mid"], f["carry_end"], origins[2], x_t, zero)
    second = t >= f["carry_mid"]
    p2, v2 = jnp.where(second, pb, pa), jnp.where(second, vb, va)
  else:
    p2, v2 = human_lib.bell_path(t, f["carry_start"], f["carry_end"], x_s, x_t, height)
  p3, v3 = human_lib.bell_path(t, f["retreat_start"], f["retreat_end"], x_t, post, zero)
  carry, retreat = t >= f["carry_start"], t >= f["retreat_start"]
  return (jnp.where(retreat, p3, jnp.where(carry, p2, p1)),
          jnp.where(retreat, v3, jnp.where(carry, v2, v1)))


def _one(origins, rotations, height, shift, key, times, duration, mass, drag, noise, scale):
  def at(t):
    p, v = plan(t, origins, rotations, duration, height, shift, scale)
    a = jax.jacfwd(lambda s: plan(s, origins, rotations, duration, height, shift, scale)[1])(t)
    human = human_lib.make_human(duration, dim=2, dtype=origins.dtype)
    human = human._replace(grasp_time=human.grasp_time + shift,
                           release_time=human.release_time + shift)
    return p, v, human_lib.engagement(human, t) * (mass * a + drag * v)

  p, v, f = jax.vmap(at)(times)
  clean = jnp.concatenate([p, v, f], axis=-1)
  scale = jnp.repeat(jnp.asarray(noise, origins.dtype), 2)
  noisy = clean + scale * jax.random.normal(key, clean.shape, origins.dtype)
  return jnp.concatenate([times[:, None], noisy], axis=-1)


def generate(key: jax.Array, n: int = 5, *, n_samples: int = 100, duration: float = 4.0,
             n_frames: int = 2, frames=None, height=(0.06, 0.12), timing: float = 0.05,
             mass: float = 2.0, drag: float = 10.0, noise=(1e-3, 5e-3, 0.05),
             scale: float = 1.0, dtype=jnp.float32) -> PlanarDemos:
  """N synthetic planar demonstrations (module docstring).

  Args:
    key: PRNG key. n: N. n_samples: T. duration: s (the carry takes 0.4 of it).
    n_frames: P (2: S, T; 3: S, T, V).
    frames: (origins (N, P, 2), rotations (N, P, 2, 2)); default `sample_frames(...,
      scale=scale)`.
    height: (lo, hi) m, the carry's bump (uniform; P = 2 only), times `scale`. timing: s,
      half-width of the uniform shift of every phase time. mass: kg, drag: N s/m of the
      force model. noise: std of the recorded position (m), velocity (m/s) and force (N).
    scale: the task's size relative to the nominal one (the frames S -> T: 0.4 m apart).
  """
  if n < 1 or n_samples < 2 or not duration > 0:
    raise ValueError(f"n >= 1, n_samples >= 2, duration > 0 expected; got {n}, {n_samples}, "
                     f"{duration}")
  k_f, k_h, k_s, k_n = jax.random.split(key, 4)
  origins, rotations = frames if frames is not None else sample_frames(
      k_f, n, n_frames, scale=scale, dtype=dtype)
  origins, rotations = jnp.asarray(origins, dtype), jnp.asarray(rotations, dtype)
  heights = scale * jax.random.uniform(k_h, (n,), dtype, height[0], height[1])
  shifts = jax.random.uniform(k_s, (n,), dtype, -timing, timing)
  times = jnp.arange(n_samples, dtype=dtype) * (duration / n_samples)
  data = jax.vmap(_one, in_axes=(0, 0, 0, 0, 0) + (None,) * 6)(
      origins, rotations, heights, shifts, jax.random.split(k_n, n), times, duration, mass,
      drag, noise, scale)
  a, b = jax.vmap(task_frames)(origins, rotations)
  return PlanarDemos(data, a, b, origins, rotations, heights, shifts)


def to_npz(demos: PlanarDemos, path) -> None:
  """Writes `data`, `A`, `b` (the `experiments` .npz format, D = 7)."""
  np.savez(path, data=np.asarray(demos.data), A=np.asarray(demos.A), b=np.asarray(demos.b))
