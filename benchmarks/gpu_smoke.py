"""Smoke check of the stack on an accelerator: versions, MJX on the device, CARE accuracy.

Run: `python benchmarks/gpu_smoke.py` (on the GPU machine, with the mujoco wheels installed).
"""

from tpgmm_jax import runtime  # noqa: E402

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import scipy.linalg
from mujoco import mjx

from timing import device_line, say
from tpgmm_jax import force_augmented_system, solve_care_result


def main():
  say(device_line(f"mujoco {mujoco.__version__}; devices {jax.devices()}"))
  m = mujoco.MjModel.from_xml_string(
      '<mujoco><worldbody><body><joint type="hinge"/>'
      '<geom size=".1" contype="0" conaffinity="0"/></body></worldbody></mujoco>')
  mx = mjx.put_model(m)
  d = jax.jit(mjx.step)(mx, mjx.make_data(mx))
  say("mjx step ok, qvel", np.asarray(d.qvel))

  a, b = force_augmented_system(3)
  rng = np.random.default_rng(0)
  n = a.shape[0]
  qs = []
  for _ in range(64):
    u, _ = np.linalg.qr(rng.normal(size=(n, n)))
    qs.append(u @ np.diag(np.logspace(0, 4, n)) @ u.T)
  qs = np.stack(qs)
  r = 0.01 * np.eye(b.shape[1])
  ref = np.stack([scipy.linalg.solve_continuous_are(np.asarray(a), np.asarray(b), q, r) for q in qs])
  for dtype in (jnp.float32,):
    f = jax.jit(jax.vmap(lambda q: solve_care_result(a.astype(dtype), b.astype(dtype), q,
                                                     r.astype(dtype))))
    res = f(jnp.asarray(qs, dtype))
    err = np.max(np.abs(np.asarray(res.S, np.float64) - ref) / np.max(np.abs(ref), axis=(1, 2),
                                                                       keepdims=True))
    say(f"CARE {jnp.dtype(dtype).name} on {jax.devices()[0].platform}: max rel err {err:.2e}, "
          f"converged {int(np.sum(np.asarray(res.converged)))}/{len(qs)}")


if __name__ == "__main__":
  main()
