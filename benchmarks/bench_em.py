"""EM for the TP-GMM at the paper's size, JAX against a plain numpy EM in the same run.

Size (Section VI): N = 5 demonstrations, T = 1000 steps, D = 10 dims, P = 2 frames, K = 7
components, a fixed count of 100 EM iterations (tol = -inf), timed after compilation.

  python benchmarks/bench_em.py                      # single fit, jax vs numpy
  python benchmarks/bench_em.py --batch 1000         # also jit(vmap(fit)) over 1000 datasets

The device is whatever JAX picks (CPU here, the GPU on a GPU machine).
"""

import argparse
import time

import tpgmm_jax as tj  # first: sets the jaxlib 0.10 CPU flag before jax starts

import jax
import jax.numpy as jnp
import numpy as np

from tpgmm_jax.frames import task_frames


# ---------------------------------------------------------------- data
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


# ---------------------------------------------------------------- timing
def best_of(fn, repeats):
  times = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    out = fn()
    jax.block_until_ready(out)
    times.append(time.perf_counter() - t0)
  return min(times), out


def main():
  parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  parser.add_argument("--iters", type=int, default=100, help="EM iterations (fixed count)")
  parser.add_argument("--k", type=int, default=7, help="components K")
  parser.add_argument("--reg", type=float, default=1e-5, help="ridge added to covariances")
  parser.add_argument("--dtype", choices=["float32", "float64"], default="float32")
  parser.add_argument("--repeats", type=int, default=5, help="timed repeats (best is kept)")
  parser.add_argument("--batch", type=int, default=0,
                      help="also time jit(vmap(fit)) over B datasets (0: off)")
  args = parser.parse_args()
  if args.dtype == "float64":
    jax.config.update("jax_enable_x64", True)
  dtype = np.dtype(args.dtype)

  rng = np.random.default_rng(0)
  data, A, b = paper_sized_data(rng)
  X = tj.to_frames(data.astype(dtype), A.astype(dtype), b.astype(dtype))  # (N, T, P, D)
  init = tj.init_kmeans(jax.random.key(0), X, args.k, reg=args.reg)
  n, t, p, d = X.shape

  fit = jax.jit(tj.fit, static_argnames="max_iter")
  run = lambda: fit(X, init, reg=args.reg, tol=-jnp.inf, max_iter=args.iters)
  t0 = time.perf_counter()
  jax.block_until_ready(run())
  compile_s = time.perf_counter() - t0
  jax_s, (model, info) = best_of(run, args.repeats)

  Xn = np.asarray(X).reshape(-1, p, d)
  np_args = (Xn, *(np.asarray(a) for a in init), dtype.type(args.reg), args.iters)
  np_s, (_, np_hist) = best_of(lambda: numpy_em(*np_args), max(1, min(args.repeats, 3)))
  gap = float(np.abs(np.asarray(info.log_likelihood) - np_hist).max())

  dev = jax.devices()[0]
  rows = [("EM, jax jit (one fit)", f"{1e3 * jax_s:.1f} ms", "1.00"),
          ("EM, numpy (one fit)", f"{1e3 * np_s:.1f} ms", f"{np_s / jax_s:.2f} (numpy / jax)")]
  if args.batch:
    keys = jax.random.split(jax.random.key(1), args.batch)
    noise = jax.vmap(lambda k: 0.01 * jax.random.normal(k, X.shape, X.dtype))(keys)
    Xb = X[None] + noise  # B perturbed copies of the dataset, on the device
    inits = jax.jit(jax.vmap(lambda k, x: tj.init_kmeans(k, x, args.k, reg=args.reg)))(keys, Xb)
    batched = jax.jit(jax.vmap(
        lambda x, i: tj.fit(x, i, reg=args.reg, tol=-jnp.inf, max_iter=args.iters)))
    t0 = time.perf_counter()
    jax.block_until_ready(batched(Xb, inits))
    batch_compile_s = time.perf_counter() - t0
    batch_s, (bmodels, binfo) = best_of(lambda: batched(Xb, inits), max(1, args.repeats // 2))
    ok = int(jnp.sum(binfo.finite))
    rows.append((f"EM, jax jit(vmap) B={args.batch}", f"{args.batch / batch_s:.1f} fits/s",
                 f"{jax_s * args.batch / batch_s:.2f} (vs one-at-a-time jax)"))

  print(f"device: {dev.platform} / {dev.device_kind}   jax {jax.__version__}   dtype {args.dtype}")
  print(f"size: N={n} T={t} D={d} P={p} K={args.k}, {args.iters} EM iterations (tol=-inf), "
        f"reg={args.reg}")
  print(f"compile (one fit): {compile_s:.2f} s;  max |loglik jax - numpy| over iterations: "
        f"{gap:.2e};  final mean loglik {float(info.log_likelihood[-1]):.4f}")
  if args.batch:
    print(f"compile (batch): {batch_compile_s:.2f} s;  batch wall {batch_s:.3f} s;  "
          f"finite fits {ok}/{args.batch}")
  width = max(len(r[0]) for r in rows)
  print(f"| {'what':<{width}} | figure | ratio |")
  print(f"|{'-' * (width + 2)}|---|---|")
  for r in rows:
    print(f"| {r[0]:<{width}} | {r[1]} | {r[2]} |")


if __name__ == "__main__":
  main()
