"""The frames a reproduction is for: random draws around the demonstrations' frames, task
parameters from a file (`frames.path`), or held-out demonstrations (`demos.heldout`); and,
for held-out demonstrations, how far the reproduction is from what the person did.

Every source gives task parameters `A (1 + B, P, D, D)`, `b (1 + B, P, D)` as
`tpgmm_jax.to_frames` takes them, index 0 the nominal set (the demonstrations' mean frames,
for the Fig. 6-7 claims), then the B reproductions'. Frames 0 and 1 are the start and target.
"""

from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import sims
from experiments import data as data_lib
from experiments.config import Config, ConfigError
from sims import robots
from sims import tasks as tasks_lib
from tpgmm_jax.frames import task_frames


def tasks(origins: np.ndarray, rotations: np.ndarray, dtype) -> sims.Task:
  """Start/target frames (B, >= 2, d), (B, >= 2, d, d) -> a batched `sims.Task`."""
  f = lambda a: jnp.asarray(a, dtype)  # noqa: E731
  return sims.Task(f(origins[:, 0]), f(rotations[:, 0]), f(origins[:, 1]), f(rotations[:, 1]))


def check_reach(env, origins, rotations, key: str = "rollout.frame_jitter") -> None:
  """Every start/target frame (B, >= 2, d) within the robot's reach (its `check_tasks`)."""
  try:
    robots.of(env).check_tasks(env, tasks(np.asarray(origins), np.asarray(rotations),
                                          env.dtype))
  except ValueError as e:
    raise ConfigError(f"{key}: new frames out of the robot's reach ({e})") from None


def new_frames(key: jax.Array, origins: np.ndarray, rotations: np.ndarray, n: int,
               jitter: float, angle: float, env=None, sm=None) -> tuple[np.ndarray, np.ndarray]:
  """Nominal frames and n randomized ones around them.

  The nominal frame j has the demonstrations' mean origin and the first demonstration's
  rotation; a new frame is offset uniformly in [-jitter, jitter] per axis and turned by a
  uniform angle in [-angle, angle] (`sims.tasks.turn`: about the vertical in 3-D, in the
  plane in 2-D). With `env` only frame sets whose origins the robot can reach are kept (its
  `reachable`; `sm`, an arm's `sims.SimModel`, for callers that pass the model): draws are
  repeated until n are found.

  Args:
    origins: (N, P, d), rotations: (N, P, d, d) of the demonstrations' frames.

  Returns:
    origins (1 + n, P, d) and rotations (1 + n, P, d, d); index 0 is the nominal set.

  Raises:
    ConfigError: fewer than n reachable sets in 20 rounds of draws.
  """
  _, p, d = origins.shape
  nominal_o, nominal_r = origins.mean(0), rotations[0]
  kept_o, kept_r = [], []
  for i in range(20):
    k1, k2 = jax.random.split(jax.random.fold_in(key, i) if i else key)
    offset = np.asarray(jax.random.uniform(k1, (n, p, d), minval=-jitter, maxval=jitter))
    turn = tasks_lib.turn(np.asarray(jax.random.uniform(k2, (n, p), minval=-angle,
                                                        maxval=angle)), d)
    o, r = nominal_o[None] + offset, turn @ nominal_r[None]
    if env is not None:
      ok = np.all(robots.of(env).reachable(env, o), axis=-1)
    else:
      ok = np.all(tasks_lib.reachable(sm, o), axis=-1) if sm is not None else np.ones(n, bool)
    kept_o.append(o[ok])
    kept_r.append(r[ok])
    if sum(len(a) for a in kept_o) >= n:
      break
  o, r = np.concatenate(kept_o)[:n], np.concatenate(kept_r)[:n]
  if len(o) < n:
    raise ConfigError(f"rollout.frame_jitter: only {len(o)} of {n} new frame sets within the "
                      f"robot's reach after 20 rounds of draws; reduce the jitter")
  return np.concatenate([nominal_o[None], o]), np.concatenate([nominal_r[None], r])


def frame_poses(a, b, d: int) -> tuple[np.ndarray, np.ndarray]:
  """Frame origins (..., P, d) and rotations (..., P, d, d) of task parameters A (..., P, D,
  D), b (..., P, D): the position block (`tg.task_frames`' layout), numpy."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return b[..., 1:1 + d], a[..., 1:1 + d, 1:1 + d]


class Frames(NamedTuple):
  """Task parameters of a run: A (1 + B, P, D, D), b (1 + B, P, D) (index 0 nominal);
  source: "draws" | "file" | "heldout"; key: the config key they came from."""

  A: np.ndarray
  b: np.ndarray
  source: str
  key: str


def split(config: Config, demos: data_lib.Demos):
  """(the demonstrations to learn from, the held-out ones (or None)) by `demos.heldout`."""
  idx = tuple(config.demos.heldout)
  if not idx:
    return demos, None
  n = demos.data.shape[0]
  if config.model.path:
    raise ConfigError("demos.heldout: a saved model (model.path) learned from all of its "
                      "demonstrations; hold out when learning")
  if config.frames.path:
    raise ConfigError("demos.heldout: reproduces for the held-out demonstrations' frames; "
                      "frames.path names others (set one of the two)")
  bad = [i for i in idx if i >= n]
  if bad or len(set(idx)) != len(idx) or len(idx) >= n:
    raise ConfigError(f"demos.heldout: expected distinct indices < N = {n} leaving at least "
                      f"one demonstration to learn from, got {list(idx)}")
  keep = np.setdiff1d(np.arange(n), idx)
  pick = lambda d, i: d._replace(data=d.data[i], A=d.A[i], b=d.b[i])  # noqa: E731
  return pick(demos, keep), pick(demos, np.asarray(idx))


def _constant(a, b, key):
  """Time-invariant task parameters (N, P, D, D), (N, P, D) of (N, T, P, ...) ones."""
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  if a.ndim == 5:
    if not (np.allclose(a, a[:, :1]) and np.allclose(b, b[:, :1])):
      raise ConfigError(f"{key}: time-varying task parameters (N, T, P, D, D) cannot set the "
                        f"frames of a reproduction; expected (N, P, D, D)")
    a, b = a[:, 0], b[:, 0]
  return a, b


def load(path: str, dim: int, n_frames: int) -> tuple[np.ndarray, np.ndarray]:
  """A (B, P, D, D), b (B, P, D) from an .npz (`frames.path`); ConfigError on any problem."""
  file = Path(path)
  if not file.is_file():
    raise ConfigError(f"frames.path: no such file {str(file)!r}")
  try:
    with np.load(file, allow_pickle=False) as npz:
      missing = [k for k in ("A", "b") if k not in npz.files]
      if missing:
        raise ConfigError(f"frames.path: {str(file)!r} lacks {', '.join(missing)}")
      a, b = np.asarray(npz["A"], np.float64), np.asarray(npz["b"], np.float64)
  except ConfigError:
    raise
  except Exception as e:  # not an npz
    raise ConfigError(f"frames.path: cannot read {str(file)!r} as .npz "
                      f"({type(e).__name__}: {e})") from None
  want = f"(B, {n_frames}, {dim}, {dim}) and (B, {n_frames}, {dim})"
  if a.ndim != 4 or a.shape[1:] != (n_frames, dim, dim) or b.shape != a.shape[:3]:
    raise ConfigError(f"frames.path: expected A, b of shapes {want} (the demonstrations' P "
                      f"and D), got {a.shape} and {b.shape}")
  if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
    raise ConfigError("frames.path: A and b must be finite")
  if not np.all(np.linalg.cond(a.reshape(-1, dim, dim)) < 1e12):
    raise ConfigError("frames.path: A has singular frames")
  return a, b


def frames(config: Config, ctx_key, demos: data_lib.Demos, heldout, env) -> Frames:
  """The run's task parameters (module docstring): nominal, then the held-out
  demonstrations' own, the file's, or `rollout.n_rollouts` draws (`pipeline.new_frames`)."""
  ro = config.rollout
  d = env.dim
  o_demo, r_demo = demos.frame_poses()
  o, r = new_frames(ctx_key, o_demo, r_demo, 0 if (heldout or config.frames.path)
                             else ro.n_rollouts, ro.frame_jitter, ro.angle_jitter, env=env)
  a0, b0 = (np.asarray(x, np.float64) for x in _task_frames(o, r))
  if heldout is not None:
    a, b = _constant(heldout.A, heldout.b, "demos.heldout")
    out = Frames(np.concatenate([a0[:1], a]), np.concatenate([b0[:1], b]), "heldout",
                 "demos.heldout")
  elif config.frames.path:
    a, b = load(config.frames.path, demos.data.shape[-1], o_demo.shape[1])
    out = Frames(np.concatenate([a0[:1], a]), np.concatenate([b0[:1], b]), "file",
                 "frames.path")
  else:
    out = Frames(a0, b0, "draws", "rollout.frame_jitter")
  origins, rotations = frame_poses(out.A, out.b, d)
  check_reach(env, origins, rotations, out.key)
  return out


def _task_frames(origins, rotations):
  return jax.vmap(task_frames)(np.asarray(origins), np.asarray(rotations))


def _on(times, t_demo, values):
  """values (T_demo, k) sampled at t_demo, linearly interpolated at `times` (T,)."""
  return np.stack([np.interp(times, t_demo, values[:, k]) for k in range(values.shape[1])], -1)


def distances(times, path, force, demo) -> dict:
  """How far a path (T, d) and its force (T, d) at `times` (T,) are from a demonstration
  (T_demo, 1 + 3d) `[t; x; xd; f]` (interpolated at the same times, within its span).

  Returns:
    dict: `position_rmse` (m, RMS over the times of |x - x_demo|), `final_position_error`
    (m, |x - x_demo| at the last time), `force_rmse` (N, RMS of |f - f_demo|).
  """
  d = path.shape[-1]
  demo = np.asarray(demo, np.float64)
  t = np.asarray(times, np.float64)
  x = _on(t, demo[:, 0], demo[:, 1:1 + d])
  f = _on(t, demo[:, 0], demo[:, 1 + 2 * d:1 + 3 * d])
  err = np.linalg.norm(np.asarray(path) - x, axis=-1)
  return {"position_rmse": float(np.sqrt(np.mean(err ** 2))),
          "final_position_error": float(err[-1]),
          "force_rmse": float(np.sqrt(np.mean(np.sum((np.asarray(force) - f) ** 2, -1))))}


def heldout_report(config: Config, heldout, times, reference, positions, forces) -> dict:
  """Per held-out demonstration, the distance of the reference (B, T, 3d) and of the
  executed path (B, T, d) with its sensed force (B, T, d) from what the person did.

  Returns:
    dict: `indices` (the demonstrations' indices in the dataset), `per_demo` [{`index`,
    `reference`: `distances`, `executed`: `distances`}], and `max` {`reference`,
    `executed`: each distance's largest over the held-out demonstrations}.
  """
  d = positions.shape[-1]
  reference = np.asarray(reference, np.float64)
  rows = []
  for i, idx in enumerate(config.demos.heldout):
    demo = heldout.data[i]
    rows.append({"index": int(idx),
                 "reference": distances(times, reference[i, :, :d],
                                        reference[i, :, 2 * d:3 * d], demo),
                 "executed": distances(times, positions[i], forces[i], demo)})
  worst = {w: {k: max(r[w][k] for r in rows) for k in rows[0][w]} for w in
           ("reference", "executed")}
  return {"indices": [int(i) for i in config.demos.heldout], "per_demo": rows, "max": worst}
