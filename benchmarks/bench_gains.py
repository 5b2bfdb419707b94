"""The gains stage per rollout: `impedance_gains` "infinite", per-step CARE vs warm-started path.

A TP-GMM (K = 7, EM) fitted on N = 5 bell-shaped carrying demonstrations of 10 s (bench_em's
generator, time scaled to 10 s), B new start/target frames (jittered), GMR at T control
times over the 10 s (Eqs. (10)-(15)), then `jax.jit(jax.vmap(impedance_gains))` over the B
trajectories with the shipped control settings (R = 0.01 I, passive coupling, the covariance
floor), once with `care_solver="per_step"` (the paper's one independent CARE per step: the
baseline) and once with the default path solver (Newton warm-started from the previous
step, `tpgmm_jax.care_path`). Timed after compilation (median of repeats, the two interleaved), per rollout.

Accuracy of the gains: for every step of every rollout, the relative Frobenius error of the
full gain `K_t = R^{-1} B^T S_t` (6 x 9: K^P, K^V, K^F and the human's rows) of the path
solver against the per-step solver, max over B and T; and both against scipy's
`solve_continuous_are` in float64 on the first rollout's T steps (same Q_t, computed in
float64). "failed": steps whose `converged` flag is False.

Usage:
  python benchmarks/bench_gains.py                          # CPU: B = 16, 64
  python benchmarks/bench_gains.py --batch 1024,4096        # GPU
  python benchmarks/bench_gains.py --coupling full --no-floor   # the paper's Eq. (18) as is
"""

import argparse

from tpgmm_jax import runtime

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sl  # noqa: E402

import tpgmm_jax as tg  # noqa: E402
from problems import DURATION, FLOOR, precisions, trajectories  # noqa: E402
from timing import Table, device_line, interleaved, say  # noqa: E402
from tpgmm_jax import care_path, gains  # noqa: E402


def full_gain(g):
  """(..., T, 6, 9) `[[K^P, K^V, K^F], human_gain]`."""
  robot = jnp.concatenate([g.stiffness, g.damping, g.force_gain], axis=-1)
  return np.asarray(jnp.concatenate([robot, g.human_gain], axis=-2), np.float64)


def rel_err(k, ref):
  return float(np.max(np.linalg.norm(k - ref, axis=(-2, -1)) / np.linalg.norm(ref, axis=(-2, -1))))


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--batch", default="16,64", help="comma-separated B (rollouts)")
  p.add_argument("--steps", type=int, default=200, help="T control times over the 10 s")
  p.add_argument("--dtypes", default="float32,float64")
  p.add_argument("--coupling", default="passive", choices=gains.COUPLINGS)
  p.add_argument("--no-floor", action="store_true", help="no covariance floor")
  p.add_argument("--repeats", type=int, default=5)
  args = p.parse_args()
  jax.config.update("jax_enable_x64", True)
  floor = None if args.no_floor else FLOOR
  batches = [int(float(x)) for x in args.batch.split(",")]
  say(device_line(f"T = {args.steps} control times over {DURATION:g} s; R = 0.01 I; "
                  f"coupling {args.coupling}; floor {floor}"))
  table = Table(["dtype", "B", "per-step CARE, ms/rollout", "path, ms/rollout", "speedup",
                 "max rel err K path vs per-step", "vs scipy f64: per-step / path",
                 "failed (per-step / path)", "Newton updates per step, mean / max"])
  for dtype_name in args.dtypes.split(","):
    dtype = jnp.dtype(dtype_name)
    r = 0.01 * jnp.eye(6, dtype=dtype)
    for batch in batches:
      mean, cov, dt = trajectories(batch, args.steps, dtype)
      fns = {solver: jax.jit(jax.vmap(lambda m, c, solver=solver: gains.impedance_gains(
          m, c, r, dt=dt, cov_floor=floor, coupling=args.coupling, care_solver=solver)))
             for solver in ("per_step", "path")}
      timings = interleaved(fns, mean, cov, repeats=args.repeats)
      outs = {k: t.out for k, t in timings.items()}
      secs = {k: t.median_s for k, t in timings.items()}
      k_ref, k_new = full_gain(outs["per_step"]), full_gain(outs["path"])
      # scipy float64 on rollout 0, from Q_t as impedance_gains builds it (in float64)
      q0 = np.asarray(precisions(jnp.asarray(cov[0], jnp.float64), floor, args.coupling,
                                 dtype))
      a, b = (np.asarray(x) for x in tg.force_augmented_system(3, jnp.float64))
      r64 = 0.01 * np.eye(6)
      k_sp = np.stack([np.linalg.solve(r64, b.T @ sl.solve_continuous_are(a, b, qt, r64))
                       for qt in q0])
      # the force gain of passive coupling is bounded after the solve: compare unbounded rows
      cols = slice(0, 6) if args.coupling == "passive" else slice(None)
      err_sp = [rel_err(k[0][..., cols], k_sp[..., cols]) for k in (k_ref, k_new)]
      failed = [int(tg.count_failed(outs[s])) for s in ("per_step", "path")]
      a_d, b_d = tg.force_augmented_system(3, dtype)
      q_all = precisions(cov, floor, args.coupling, dtype)
      iters = np.asarray(jax.jit(jax.vmap(lambda q: care_path.solve_care_path(
          a_d, b_d, q, r).iterations))(q_all)[:, 1:])
      ms = {s: 1e3 * secs[s] / batch for s in secs}
      table.row(dtype_name, f"{batch:,}", f"{ms['per_step']:.3f}", f"{ms['path']:.3f}",
                f"{ms['per_step'] / ms['path']:.1f}x", f"{rel_err(k_new, k_ref):.1e}",
                f"{err_sp[0]:.1e} / {err_sp[1]:.1e}", f"{failed[0]} / {failed[1]}",
                f"{iters.mean():.2f} / {iters.max()}")


if __name__ == "__main__":
  main()
