"""EM for the TP-GMM at the paper's size, JAX against a plain numpy EM in the same run.

Size (Section VI): N = 5 demonstrations, T = 1000 steps, D = 10 dims, P = 2 frames, K = 7
components, a fixed count of 100 EM iterations (tol = -inf), timed after compilation.

  python benchmarks/bench_em.py                      # single fit, jax vs numpy
  python benchmarks/bench_em.py --batch 1000         # also jit(vmap(fit)) over 1000 datasets
  python benchmarks/bench_em.py --nproc-sweep 2,4,8  # CPU: PJRT_NPROC against the fit's time

Methods: "direct" (`fit`'s default), "moments" (the float64 sufficient statistics of
`em.moment_features`; X and the model stay float32), "moments32" (float32 features),
"frames" and "frames32" (`fit(method="moments_frames", frames=(A, b))`: the features of
frame 1 only, `em.frame_moment_features`, float64 / float32). Every row is printed when
measured. The batch perturbs the demonstrations (0.01 normal noise on `data`) and sees
them from the same frames, so every copy is its frames' image, as "frames" needs.

The device is whatever JAX picks (CPU here, the GPU on a GPU machine).
"""

import argparse
import os

from tpgmm_jax import runtime

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import tpgmm_jax as tj  # noqa: E402
from problems import paper_sized_data  # noqa: E402
from timing import Stopwatch, device_line, say, timed  # noqa: E402


# ---------------------------------------------------------------- the same EM in numpy
def numpy_em(X, weights, means, covs, reg, n_iter):
  """Plain numpy EM, vectorized over components and frames (BLAS matmuls). X (M, P, D)."""
  m, p, d = X.shape
  eye = np.eye(d, dtype=X.dtype)
  history = np.empty(n_iter, X.dtype)

  Xt = np.ascontiguousarray(np.swapaxes(X, 0, 1))  # (P, M, D)

  def e_step(weights, means, covs):
    chol = np.linalg.cholesky(covs)  # (K, P, D, D)
    inv_chol = np.linalg.solve(chol, np.broadcast_to(eye, chol.shape))  # L^{-1}
    z = Xt[None] @ np.swapaxes(inv_chol, -1, -2) - (inv_chol @ means[..., None])[..., 0][:, :, None]
    half_logdet = np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(axis=(-1, -2))
    with np.errstate(divide="ignore"):
      lj = (-0.5 * (z * z).sum(axis=(1, 3)).T - half_logdet - 0.5 * p * d * np.log(2 * np.pi)
            + np.log(weights))  # (M, K)
    top = lj.max(axis=1, keepdims=True)
    lse = top + np.log(np.exp(lj - top).sum(axis=1, keepdims=True))
    return np.exp(lj - lse), lse.mean()

  resp, _ = e_step(weights, means, covs)
  for it in range(n_iter):
    nk = resp.sum(axis=0)
    means = (resp.T @ X.reshape(m, p * d)).reshape(-1, p, d) / nk[:, None, None]
    diff = Xt[None] - means[:, :, None]  # (K, P, M, D)
    covs = (np.swapaxes(diff * resp.T[:, None, :, None], -1, -2) @ diff) / nk[:, None, None, None]
    covs = 0.5 * (covs + np.swapaxes(covs, -1, -2)) + reg * eye
    weights = nk / m
    resp, history[it] = e_step(weights, means, covs)
  return (weights, means, covs), history


def fit_method(name, frames):
  """`fit` keywords of a --methods entry; frames: the (A, b) of X."""
  if name == "moments32":
    return dict(method="moments", moments_dtype=jnp.float32)
  if name in ("frames", "frames32"):
    kw = dict(method="moments_frames", frames=frames)
    return kw if name == "frames" else dict(kw, moments_dtype=jnp.float32)
  return dict(method=name)


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--iters", type=int, default=100, help="EM iterations (fixed count)")
  parser.add_argument("--k", type=int, default=7, help="components K")
  parser.add_argument("--reg", type=float, default=1e-5, help="ridge added to covariances")
  parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
  parser.add_argument("--repeats", type=int, default=5, help="timed repeats (best is kept)")
  parser.add_argument("--batch", type=int, default=0,
                      help="also time jit(vmap(fit)) over B datasets (0: off)")
  parser.add_argument("--methods", default="direct,moments",
                      help="fit methods: direct, moments (float64 features, enables x64), "
                           "moments32 (float32 features), frames (frame 1's float64 "
                           "features, enables x64), frames32 (frame 1's float32 features)")
  parser.add_argument("--no-numpy", action="store_true", help="skip the numpy baseline")
  parser.add_argument("--nproc-sweep", default="",
                      help="CPU: rerun one fit per method in child processes with PJRT_NPROC "
                           "set to each of these values (e.g. 2,4,8)")
  args = parser.parse_args()
  if args.nproc_sweep:
    return nproc_sweep(args)
  methods = args.methods.split(",")
  if args.dtype == "float64" or "moments" in methods or "frames" in methods:
    jax.config.update("jax_enable_x64", True)  # X and the model stay in --dtype
  dtype = np.dtype(args.dtype)

  rng = np.random.default_rng(0)
  data, A, b = paper_sized_data(rng)
  frames = (jnp.asarray(A, dtype), jnp.asarray(b, dtype))
  X = tj.to_frames(jnp.asarray(data, dtype), *frames)
  init = tj.init_kmeans(jax.random.key(0), X, args.k, reg=args.reg)
  n, t, p, d = X.shape
  say(device_line(f"dtype {args.dtype}; PJRT_NPROC {os.environ.get('PJRT_NPROC', '-')}"))
  say(f"size: N={n} T={t} D={d} P={p} K={args.k}, {args.iters} EM iterations (tol=-inf), "
      f"reg={args.reg}")
  fit = jax.jit(tj.fit, static_argnames=("max_iter", "method", "moments_dtype"))
  Xn = np.asarray(X).reshape(-1, p, d)
  np_s = np_hist = None
  if not args.no_numpy:
    np_args = (Xn, *(np.asarray(a) for a in init), dtype.type(args.reg), args.iters)
    t_np = timed(lambda: numpy_em(*np_args), repeats=max(1, min(args.repeats, 3)))
    np_s, np_hist = t_np.min_s, t_np.out[1]
    say(f"| EM, numpy (one fit, {args.dtype}) | {1e3 * np_s:.1f} ms | 1.00 |")
  for method in methods:
    run = lambda method=method: fit(X, init, reg=args.reg, tol=-jnp.inf,  # noqa: E731
                                    max_iter=args.iters, **fit_method(method, frames))
    t_fit = timed(run, repeats=args.repeats)
    compile_s, jax_s, (model, info) = t_fit.first_s, t_fit.min_s, t_fit.out
    gap = ("-" if np_hist is None else
           f"{float(np.abs(np.asarray(info.log_likelihood) - np_hist).max()):.1e}")
    ratio = "-" if np_s is None else f"{np_s / jax_s:.2f}x faster than numpy"
    say(f"| EM, jax jit, method={method} (one fit) | {1e3 * jax_s:.1f} ms | {ratio}; "
        f"max |loglik - numpy| {gap}; compile {compile_s:.1f} s |")
  if args.batch:
    keys = jax.random.split(jax.random.key(1), args.batch)
    # B perturbed copies of the demonstrations seen from the same frames, on the device.
    Xb = jax.jit(jax.vmap(lambda k: tj.to_frames(
        jnp.asarray(data, dtype) + 0.01 * jax.random.normal(k, data.shape, dtype), *frames)))(keys)
    with Stopwatch() as sw:
      inits = jax.block_until_ready(jax.jit(jax.vmap(
          lambda k, x: tj.init_kmeans(k, x, args.k, reg=args.reg)))(keys, Xb))
    say(f"k-means inits of B={args.batch}: {sw.s:.2f} s (compile included)")
    ref_ll = None
    for method in methods:
      batched = jax.jit(jax.vmap(lambda x, i, method=method: tj.fit(
          x, i, reg=args.reg, tol=-jnp.inf, max_iter=args.iters, **fit_method(method, frames))))
      t_b = timed(batched, Xb, inits, repeats=max(1, args.repeats // 2))
      batch_compile_s, batch_s, (_, binfo) = t_b.first_s, t_b.min_s, t_b.out
      ll = np.asarray(binfo.log_likelihood[:, -1], np.float64)
      ref_ll = ll if ref_ll is None else ref_ll
      say(f"| EM, jax jit(vmap), method={method}, B={args.batch} | {batch_s:.3f} s "
          f"({args.batch / batch_s:.1f} fits/s) | finite {int(jnp.sum(binfo.finite))}/"
          f"{args.batch}; final loglik vs the first method: max |diff| "
          f"{np.abs(ll - ref_ll).max():.1e}; compile {batch_compile_s:.1f} s |")


def nproc_sweep(args):
  """One fit per method (and numpy once) in child processes, PJRT_NPROC set to each value."""
  import subprocess
  import sys
  say(f"CPU thread-pool sweep ({os.cpu_count()} cores): each row a fresh process")
  for i, nproc in enumerate(args.nproc_sweep.split(",")):
    env = dict(os.environ, PJRT_NPROC=nproc)
    cmd = [sys.executable, os.path.abspath(__file__), "--methods", args.methods, "--iters",
           str(args.iters), "--repeats", str(args.repeats), "--dtype", args.dtype]
    if i > 0 or args.no_numpy:
      cmd.append("--no-numpy")
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
    for line in out.stdout.splitlines():
      if line.startswith("| EM"):
        say(f"PJRT_NPROC={nproc} {line}")
    if out.returncode:
      say(f"PJRT_NPROC={nproc}: exit {out.returncode}: {out.stderr[-500:]}")


if __name__ == "__main__":
  main()
