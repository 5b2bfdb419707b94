"""Batched CARE solves per second for the paper's 9-state system (Eq. (16), Eq. (21)).

`jax.jit(jax.vmap(solve_care_result))` over B problems `Q_b = Sigma_b^{-1}` (random SPD
covariances, condition numbers log-uniform in [1, cond_max]), `R = 0.01 I_6`, in float32 and
float64 on the default JAX device, beside scipy's `solve_continuous_are` looped on the CPU in
the same run (single-threaded BLAS, see below). Accuracy: the max relative (Frobenius) error
against float64 scipy over the first `--check` problems, of S and of the gain
`K = R^{-1} B^T S` (6 x 9, what the controller uses). With `--chunk`, B is solved as
ceil(B / chunk) device calls of `chunk` problems each (one compiled shape).

Mixed precision (row "float32+f64 step"): the float32 solve, then one Newton-Kleinman step in
float64 (`S <- S + E`, `A_c^T E + E A_c = -F(S)` with F and the Lyapunov solve, Smith's
doubling `care_path.solve_lyapunov_smith`, in float64, on the float64 Q); timed as both
together, with Q also sent in float64 (its residual, failed and iteration columns are the
float32 solve's).

Trajectories (`--path-batch`): the CARE of the gains stage, B GMR trajectories of T = 200
steps (bench_gains' model and new frames; Q_t as `impedance_gains` builds it: the shipped
floor, passive coupling), solved by the per-step solver (B T independent solves, vmapped:
the baseline) and by the warm-started path solver with its fallback (`care_path`, the
default of `impedance_gains`); solves/s = B T / time; K's error against scipy float64 on
rollout 0's T steps (unbounded rows); "fallbacks": steps the path solved again from
scratch.

Usage:
  python benchmarks/bench_care.py                      # CPU defaults: B = 1e3, 1e4
  python benchmarks/bench_care.py --batch 1e4,1e5,1e6  # GPU
  python benchmarks/bench_care.py --chunk 250000       # bound device memory at large B
  python benchmarks/bench_care.py --batch 0 --path-batch 64,1024   # trajectories only
Every row is printed as soon as it is measured.
"""

import argparse
import functools
import os
import time

# scipy's loop runs one 9x9 problem at a time: multi-threaded BLAS only adds overhead (10x
# slower on a loaded 2-core machine). Set before numpy loads; XLA does not read these.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
  os.environ.setdefault(_var, "1")

from tpgmm_jax import runtime  # noqa: E402

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sl  # noqa: E402

from problems import DURATION, FLOOR, precisions, random_precisions, trajectories  # noqa: E402
from timing import Table, device_line, say, timed  # noqa: E402
from tpgmm_jax import care, care_fused, care_path  # noqa: E402
from tpgmm_jax.system import force_augmented_system  # noqa: E402


def rel_err(s, ref):
  s = np.asarray(s, np.float64)
  return float(np.max(np.linalg.norm(s - ref, axis=(1, 2)) / np.linalg.norm(ref, axis=(1, 2))))


def newton_step_f64(s32, a, b, q, r):
  """One Newton-Kleinman step on Eq. (21) in float64 from a float32 solution: (n, n)."""
  s = s32.astype(jnp.float64)
  g = b @ jnp.linalg.solve(r, b.T)
  e, _, _ = care_path.solve_lyapunov_smith(a - care.mm(g, s), care.care_residual(s, a, b, q, r))
  return care.sym(s + e)


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--batch", default="1e3,1e4", help="comma-separated batch sizes B")
  p.add_argument("--dtypes", default="float32,float64")
  p.add_argument("--cond-max", type=float, default=1e8, help="max cond(Sigma)")
  p.add_argument("--check", type=int, default=200, help="problems checked against scipy")
  p.add_argument("--scipy-count", type=int, default=200, help="scipy solves timed")
  p.add_argument("--chunk", type=int, default=0, help="max problems per device call (0: all)")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--mixed", action="store_true",
                 help="also the float32 solve plus one float64 Newton step")
  p.add_argument("--path-batch", default="",
                 help="comma-separated B of T-step trajectories: per-step vs path (empty: off)")
  p.add_argument("--path-dtypes", default="float32")
  p.add_argument("--max-newton", default="24",
                 help="comma-separated path variants: CAP[:dN][:e] (care_path: Newton cap, "
                      "N written-out Smith doublings, e: elementwise products) or "
                      "fused[:bBLOCK][:wWARPS][:xla][:cCAP] (care_fused, path_solver)")
  p.add_argument("--per-step-max", type=float, default=4e6,
                 help="the per-step baseline on at most this many of the B T solves (its rate "
                      "scaled to all of them; 0: no baseline)")
  args = p.parse_args()
  jax.config.update("jax_enable_x64", True)
  batches = [int(float(b)) for b in args.batch.split(",") if int(float(b)) > 0]
  if batches:
    independent(args, batches)
  if args.path_batch:
    trajectory_rows(args, [int(float(b)) for b in args.path_batch.split(",")])


def trajectory_rows(args, batches):
  """Per-step against path CARE on GMR trajectories (module docstring)."""
  a64, b64 = (np.asarray(x) for x in force_augmented_system(3, jnp.float64))
  r64 = 0.01 * np.eye(6)
  say(device_line(f"trajectories of T = 200 steps over {DURATION:g} s, floor {FLOOR}, "
                  "passive coupling"))
  table = Table(["dtype", "B x T, variant", "per-step: s / solves/s", "path: s / solves/s",
                 "speedup", "max rel err K vs scipy f64: per-step / path",
                 "K path vs per-step", "failed (per-step / path)", "fallbacks",
                 "Newton updates mean / max", "first call s"])
  for dtype_name in args.path_dtypes.split(","):
    dtype = jnp.dtype(dtype_name)
    a_d, b_d, r_d = (jnp.asarray(x, dtype) for x in (a64, b64, r64))
    per_step = jax.jit(jax.vmap(care.solve_care_result, (None, None, 0, None)))
    for batch in batches:
      _, cov, _ = trajectories(batch, 200, dtype)
      q = jnp.concatenate([precisions(cov[i:i + 8192], FLOOR, "passive", dtype)
                           for i in range(0, batch, 8192)])  # chunks: bounded memory
      t_steps = q.shape[1]
      q_flat = q.reshape((-1,) + q.shape[2:])
      n = batch * t_steps
      ps = None
      if args.per_step_max > 0:  # the baseline, on the first per_step_max solves at most
        n_ps = min(n, int(args.per_step_max) // t_steps * t_steps)
        ps = timed(per_step, a_d, b_d, q_flat[:n_ps], r_d, repeats=args.repeats)
        ps = ps._replace(median_s=ps.median_s * n / n_ps)  # scaled to all B x T solves
        say(f"  per-step on {n_ps:,} of the B x T = {n:,} solves: {n / ps.median_s:,.0f} "
            "solves/s")
      q0 = np.asarray(precisions(jnp.asarray(cov[0], jnp.float64), FLOOR, "passive", dtype))
      s_ref = np.stack([sl.solve_continuous_are(a64, b64, qt, r64) for qt in q0])
      for spec in args.max_newton.split(","):
        say(f"  variant {spec}: compiling and timing ...")
        try:
          path = path_solver(spec, a64, b64, r64, dtype)
          pt = timed(path, q, repeats=args.repeats)
        except Exception as e:  # a variant that does not compile here: say so, go on
          say(f"  variant {spec}: {type(e).__name__}: {str(e)[:300]}")
          continue
        row(table, dtype_name, batch, t_steps, n, ps, spec, pt, s_ref)


def path_solver(spec: str, a64, b64, r64, dtype):
  """`--max-newton` entry: "CAP[:dN][:e]" (`care_path` vmapped: Newton cap, N written-out
  Smith doublings, e elementwise products) or "fused[:bBLOCK][:wWARPS][:xla][:cCAP]"
  (`care_fused.solve_care_paths` over the batch: lanes per program, warps, the XLA backend,
  Newton cap). A, B, R are closed over (concrete: the fused kernel skips their zeros)."""
  a_, b_, r_ = (np.asarray(x, dtype) for x in (a64, b64, r64))
  name, *opts = spec.split(":")
  if name == "fused":
    kw = {}
    for o in opts:
      if o == "xla":
        kw["backend"] = "xla"
      elif o[0] in "bwc":
        kw[{"b": "block", "w": "num_warps", "c": "max_newton"}[o[0]]] = int(o[1:])
    return jax.jit(lambda q: care_fused.solve_care_paths(a_, b_, q, r_, **kw))
  kw = dict(max_newton=int(name))
  for o in opts:
    if o.startswith("d"):
      kw["smith_doublings"] = int(o[1:])
    elif o == "e":
      kw["elementwise"] = True
  solve = functools.partial(care_path.solve_care_path, **kw)
  return jax.jit(jax.vmap(lambda q: solve(a_, b_, q, r_)))


def _gain(s):
  return np.asarray(s, np.float64)[..., 3:, :] / 0.01  # K = R^{-1} B^T S, R = 0.01 I


def row(table, dtype_name, batch, t_steps, n, ps, spec, pt, s_ref):
  """One path row: time, accuracy, fallbacks (printed at once)."""
  out_p, sec_p = pt.out, pt.median_s
  err_p = rel_err(_gain(out_p.S[0]), _gain(s_ref))
  it = np.asarray(out_p.iterations)[:, 1:][~np.asarray(out_p.fallback)[:, 1:]]
  if ps is not None:
    sec_ps = ps.median_s
    err_ps = rel_err(_gain(ps.out.S[:t_steps]), _gain(s_ref))
    s_p = out_p.S.reshape((-1,) + out_p.S.shape[2:])[:ps.out.S.shape[0]]
    err_pp = rel_err(_gain(s_p), _gain(ps.out.S))
    cells = (f"{sec_ps:.4f} / {n / sec_ps:,.0f}", f"{sec_ps / sec_p:.1f}x", f"{err_ps:.1e}",
             f"{err_pp:.1e}", str(int(care.count_failed(ps.out))))
  else:
    cells = ("- (not run)", "-", "-", "-", "-")
  table.row(dtype_name, f"{batch:,} x {t_steps}, path {spec}", cells[0],
            f"{sec_p:.4f} / {n / sec_p:,.0f}", cells[1], f"{cells[2]} / {err_p:.1e}", cells[3],
            f"{cells[4]} / {int(care.count_failed(out_p))}", int(jnp.sum(out_p.fallback)),
            f"{it.mean():.2f} / {it.max()}", f"{pt.first_s:.1f}")


def independent(args, batches):
  """Independent random problems (module docstring)."""
  a, b = (np.asarray(x) for x in force_augmented_system(3))
  r = 0.01 * np.eye(6)

  q_all = random_precisions(max(batches), args.cond_max)
  n_ref = max(args.check, args.scipy_count)
  t0 = time.perf_counter()
  s_ref = np.stack([sl.solve_continuous_are(a, b, q, r) for q in q_all[:n_ref]])
  scipy_time = (time.perf_counter() - t0) / n_ref
  scipy_rate = 1.0 / scipy_time
  g = b @ np.linalg.solve(r, b.T)
  res_scipy = np.array([np.linalg.norm(a.T @ s + s @ a - s @ g @ s + q) / (
      np.linalg.norm(q) + 2 * np.linalg.norm(a.T @ s) + np.linalg.norm(s @ g @ s))
      for s, q in zip(s_ref, q_all[:n_ref])])

  say(device_line(f"cond(Sigma) log-uniform in [1, {args.cond_max:.0e}]; R = 0.01 I"))
  say(f"scipy solve_continuous_are (CPU, float64, looped): {scipy_rate:,.0f} solves/s; "
      f"max relative residual {res_scipy.max():.1e}")
  table = Table(["dtype", "B", "time (s)", "solves/s", "vs scipy", "max rel err S vs scipy f64",
                 "max rel err K", "max residual", "failed", "max iters"])
  gain = lambda s: np.asarray(s, np.float64)[:, 3:, :] / 0.01  # K = R^{-1} B^T S, R = 0.01 I
  for dtype_name in args.dtypes.split(",") + (["float32+f64 step"] if args.mixed else []):
    mixed = dtype_name == "float32+f64 step"
    dtype = jnp.dtype("float32" if mixed else dtype_name)
    solve = jax.vmap(care.solve_care_result, (None, None, 0, None))
    a_d, b_d, r_d = (jnp.asarray(x, dtype) for x in (a, b, r))
    if mixed:
      a64, b64, r64 = (jnp.asarray(x, jnp.float64) for x in (a, b, r))
      step = jax.vmap(newton_step_f64, (0, None, None, 0, None))
      # the float64 step sees the float64 Q (rounding Q to float32 alone moves S by up to
      # cond(Q) eps32 at cond 1e8)
      solve_fn = jax.jit(lambda a_, b_, q_, r_, q64: (lambda out: out._replace(S=step(
          out.S, a64, b64, q64, r64)))(solve(a_, b_, q_, r_)))
    else:
      solve_fn = jax.jit(lambda a_, b_, q_, r_, q64: solve(a_, b_, q_, r_))
    for batch in batches:
      chunk = args.chunk if 0 < args.chunk < batch else batch
      n_chunks = -(-batch // chunk)  # B rounded up to whole chunks
      q_np = [np.take(q_all, np.arange(i * chunk, (i + 1) * chunk), axis=0, mode="wrap")
              for i in range(n_chunks)]
      q_devs = [jnp.asarray(q, dtype) for q in q_np]
      q_64 = [jnp.asarray(q, jnp.float64) if mixed else None for q in q_np]

      def run(q_devs=q_devs, q_64=q_64):
        return [solve_fn(a_d, b_d, q_dev, r_d, q64) for q_dev, q64 in zip(q_devs, q_64)]

      t_run = timed(run, repeats=args.repeats)
      outs, seconds = t_run.out, t_run.median_s
      out = outs[0]
      n_chk = min(args.check, chunk)
      err = rel_err(out.S[:n_chk], s_ref[:n_chk])
      err_k = rel_err(gain(out.S[:n_chk]), gain(s_ref[:n_chk]))
      failed = sum(int(care.count_failed(o)) for o in outs)
      rate = n_chunks * chunk / seconds
      table.row(dtype_name, f"{batch:,}", f"{seconds:.4f}", f"{rate:,.0f}",
                f"{rate / scipy_rate:,.1f}x", f"{err:.1e}", f"{err_k:.1e}",
                f"{float(jnp.max(out.residual)):.1e}", failed, int(jnp.max(out.iterations)))


if __name__ == "__main__":
  main()
