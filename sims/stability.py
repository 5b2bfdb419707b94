"""Per-step stability margins of learned gains on the simulated loop (host-side, numpy).

For each control step the gains `K^P, K^V, K^F` are held (zero-order hold) while the
impedance law runs at the physics step h on the latest state and the previous step's wrist
sample. Linearized about the reference, with the inertia-shaped plant of Eq. (16)
(`xdd = u + f`, `sims.control`) and the partner as the impedance of model (a) about their
plan (`f = -k_h e - d_h ed`, `sims.human`), the error `z = [e; ed; f_prev]` evolves by the
semi-implicit Euler step MuJoCo uses (velocity first, then position with the new velocity):

    u      = -K^P e - K^V ed - K^F f_prev
    ed'    = ed + h (u + f_prev)
    e'     = e + h ed'
    f_prev' = -k_h e - d_h ed

Two margins per step:
  * the coupled stiffness `lambda_min(sym(K^P + k_h (I - K^F)))` (1/s^2): the static
    stiffness of robot and partner together; negative means the pair is statically unstable
    (the force feedback pushes the robot into a compliant partner);
  * the spectral radius of the step matrix above, with the partner (k_h, d_h) and without
    (f = 0: before the grasp and after the release); above 1 the sampled loop diverges.
"""

import numpy as np


def step_matrix(kp, kv, kf, h: float, k_h: float, d_h: float) -> np.ndarray:
  """(..., 3 d, 3 d) the physics-step matrix of `z = [e; ed; f_prev]` (module docstring).

  Args:
    kp, kv, kf: (..., d, d) the stiffness, damping and force gain of one control step.
    h: s, the physics step. k_h: N/m, d_h: N s/m, the partner's impedance (0: none).
  """
  kp, kv, kf = (np.asarray(a, np.float64) for a in (kp, kv, kf))
  d = kp.shape[-1]
  eye = np.broadcast_to(np.eye(d), kp.shape)
  vel_e = -h * kp                 # ed' = ed + h (u + f_prev)
  vel_v = eye - h * kv
  vel_f = h * (eye - kf)
  pos_e = eye + h * vel_e         # e' = e + h ed'
  pos_v = h * vel_v
  pos_f = h * vel_f
  zeros = np.zeros_like(kp)
  f_e, f_v = -k_h * eye, -d_h * eye
  rows = [np.concatenate(r, axis=-1) for r in (
      (pos_e, pos_v, pos_f), (vel_e, vel_v, vel_f), (f_e, f_v, zeros))]
  return np.concatenate(rows, axis=-2)


def coupled_stiffness(kp, kf, k_h: float) -> np.ndarray:
  """(...,) 1/s^2, `lambda_min(sym(K^P + k_h (I - K^F)))` per step."""
  kp, kf = np.asarray(kp, np.float64), np.asarray(kf, np.float64)
  k = kp + k_h * (np.eye(kp.shape[-1]) - kf)
  return np.linalg.eigvalsh(0.5 * (k + np.swapaxes(k, -1, -2)))[..., 0]


def spectral_radius(kp, kv, kf, h: float, k_h: float, d_h: float) -> np.ndarray:
  """(...,) the spectral radius of `step_matrix` per step."""
  return np.abs(np.linalg.eigvals(step_matrix(kp, kv, kf, h, k_h, d_h))).max(axis=-1)


def report(kp, kv, kf, h: float, k_h: float, d_h: float) -> dict:
  """Both margins over every step (leading axes any, e.g. (B, T)).

  Returns:
    dict: `min_coupled_stiffness` (1/s^2) and `steps_coupled_stiffness_negative`;
    `max_spectral_radius` (with or without the partner, whichever is larger) and
    `steps_spectral_radius_over_1`; `margins_positive` (bool, both hold at every step);
    `partner_stiffness`, `partner_damping`, `physics_dt` (the model's constants).
  """
  stiff = coupled_stiffness(kp, kf, k_h)
  rho = np.maximum(spectral_radius(kp, kv, kf, h, k_h, d_h),
                   spectral_radius(kp, kv, kf, h, 0.0, 0.0))
  return {"min_coupled_stiffness": float(stiff.min()),
          "steps_coupled_stiffness_negative": int(np.sum(stiff <= 0)),
          "max_spectral_radius": float(rho.max()),
          "steps_spectral_radius_over_1": int(np.sum(rho >= 1.0)),
          "margins_positive": bool(stiff.min() > 0 and rho.max() < 1.0),
          "partner_stiffness": float(k_h), "partner_damping": float(d_h),
          "physics_dt": float(h)}
