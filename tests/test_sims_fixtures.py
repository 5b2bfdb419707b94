"""Shared settings of the sims tests (imported by test_sims_*.py; holds no tests).

MJX compiles slowly on a 2-core CPU, so the control and rollout tests run through ONE
compiled program: `sims.rollout_batch` on the same arm3 Env (float64), batch B, horizon T
and pulse count -- jit's cache serves every call after the first.
"""

import functools

import jax.numpy as jnp
import mujoco
import numpy as np

import sims
from sims import model
from tpgmm_jax import ImpedanceGains

B, T = 4, 30
CONTROL_DT = 0.01
FAST = sims.FAST_COMPILE  # XLA options: about half the compile time, slower code


def rollout_batch(env, gains, tasks, humans, keys):
  return sims.rollout_batch(env, gains, tasks, humans, keys, compiler_options=FAST)


@functools.lru_cache(maxsize=None)
def arm3_env():
  """arm3 with sensor noise; inertia shaping off, so that the rollout tests' hand-set gains
  see the arm's own dynamics (shaping feeds the noisy reading forward; it is tested on the
  WAM in test_sims_payload)."""
  return sims.make_env("arm3", control_dt=CONTROL_DT, noise_std=0.2, dtype=jnp.float64,
                       osc=sims.OSCConfig(shape_inertia=False))


def pd_gains(ref, kp, kd, ff=None) -> ImpedanceGains:
  """Diagonal PD gains with references ref (B, T, 9), per-lane kp, kd (B,), ff (B, T, 3)."""
  b, t = ref.shape[:2]
  eye = np.broadcast_to(np.eye(3), (b, t, 3, 3))
  kp = np.asarray(kp, float)[:, None, None, None]
  kd = np.asarray(kd, float)[:, None, None, None]
  ff = np.zeros((b, t, 3)) if ff is None else ff
  return ImpedanceGains(jnp.asarray(ref), jnp.asarray(kp * eye), jnp.asarray(kd * eye),
                        jnp.zeros((b, t, 3, 3)), jnp.asarray(ff), jnp.zeros((b, t, 3, 9)),
                        jnp.zeros((b, t, 3)), jnp.zeros((b, t, 9, 9)), jnp.ones((b, t), bool))


def humans(duration, n=B, **kwargs):
  """B partners with one perturbation pulse each (the shared program's pulse count)."""
  kwargs.setdefault("pulses", [(0.12, 0.18, (5.0, 0.0, -3.0))])
  import jax  # pylint: disable=g-import-not-at-top
  return sims.sample_humans(jax.random.PRNGKey(4), n, duration, dtype=jnp.float64, **kwargs)


def ee_position(q) -> np.ndarray:
  """MuJoCo C forward kinematics of arm3's `ee` site."""
  m = model.load_mj_model("arm3")
  d = mujoco.MjData(m)
  d.qpos[:] = q
  mujoco.mj_kinematics(m, d)
  return d.site_xpos[m.site("ee").id].copy()
