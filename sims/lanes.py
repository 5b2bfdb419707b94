"""The lanes of a reproduction batch, split back into what a reproduction reports.

A reproduction runs, in one batch: the B new frame sets (lanes 0 .. B-1), the nominal frames
unpushed (lane B) and once per pushed axis (lanes B+1 .. B+A), then the first `n_push` new
frame sets once per pushed axis. `views` turns the batch's (numpy) rollouts into the fields
that `experiments.simulate.SimResult` holds, for any spatial dimension d (the WAM: 3, the
planar robot: 2).
"""

import jax
import numpy as np


def pulse_profile(human, times: np.ndarray) -> np.ndarray:
  """(T, d) the pulses of one partner (`sims.human.pulse_force`) at `times` (T,), N."""
  t = np.asarray(times, np.float64)[:, None]
  on = (t >= np.asarray(human.pulse_start)) & (t < np.asarray(human.pulse_end))
  return on.astype(np.float64) @ np.asarray(human.pulse_force, np.float64)


def views(traj, metrics, reference, human, *, n_new: int, axes, n_push: int,
          n_sample: int) -> dict:
  """The SimResult fields of a batch laid out as the module docstring says.

  Args:
    traj: Trajectory (numpy, batch leading); metrics: Metrics (numpy, batch leading);
    reference: (batch, T, >= d) the lanes' references; human: the lanes' HumanParams.
    n_new: B. axes: the pushed axes (1-based). n_push: new frame sets pushed per axis.
    n_sample: rollouts whose joints are kept.

  `push_deviations` / `push_sensed`: pushed axis -> (1 + n_push, T, d), the nominal's then the
  pushed new frame sets' position / sensed wrist force less their unpushed runs'.
  """
  d = traj.x.shape[-1]
  n_base = n_new + 1 + len(axes)
  track = np.linalg.norm(traj.x - np.asarray(reference)[..., :d], axis=-1)
  nominal = jax.tree.map(lambda a: a[n_new], traj)
  t = np.asarray(traj.time[0])
  dev, pulse, force, pos, push_dev, sensed = {}, {}, {}, {}, {}, {}
  for i, a in enumerate(axes):
    lane = n_new + 1 + i
    pushed = jax.tree.map(lambda arr: arr[lane], traj)
    dev[a], force[a], pos[a] = pushed.x - nominal.x, pushed.f_human, pushed.x
    pulse[a] = pulse_profile(jax.tree.map(lambda v: np.asarray(v)[lane], human), t)
    first = n_base + i * n_push
    frames = traj.x[first:first + n_push] - traj.x[:n_push]
    push_dev[a] = np.concatenate([dev[a][None], frames])
    sensed[a] = np.concatenate([(pushed.f - nominal.f)[None],
                                traj.f[first:first + n_push] - traj.f[:n_push]])
  return dict(times=t, positions=traj.x[:n_new], forces=traj.f[:n_new],
              metrics=jax.tree.map(lambda v: np.asarray(v)[:n_new], metrics),
              per_step={"tracking_error": track[:n_new],
                        "command": np.linalg.norm(traj.u[:n_new], axis=-1)},
              command_t0=traj.u[:n_new, 0], nominal=nominal, deviations=dev,
              pulses=pulse, push_forces=force, push_positions=pos,
              joints=traj.q[:min(n_sample, n_new)],
              humans=jax.tree.map(lambda a: np.asarray(a)[:n_new], human),
              push_deviations=push_dev, push_sensed=sensed)
