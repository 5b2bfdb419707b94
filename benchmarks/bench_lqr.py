"""DiffMPC's batched LQ benchmark solved by `tpgmm_jax.lqr.tracking_recursion`.

The problem (DiffMPC, Adabag et al. 2025, arXiv 2510.06179; its repository's
`benchmarking/reinforcement-learning`): a random discrete-time linear system with 8 states
and 4 inputs, `x_{k+1} = A x_k + B u_k + b` (A with eigenvalues pulled inside the unit
circle, b small), cost `sum x^T Q x + u^T R u` with Q = I, R = I, an MPC horizon of 40 knots
(39 inputs, no extra terminal weight), a batch of 64 initial states (standard deviation 5),
closed loop over 50 simulation steps: at every step each of the 64 problems solves its LQ
problem from its current state and applies the first input. One "solve" is one of those
64 x 50 = 3,200 LQ problems. DiffMPC reports about 39 us a solve on a GPU, 4-7x faster than
mpc.pytorch, trajax and Theseus (float64).

Here each solve is the Riccati recursion of `tracking_recursion` (one `lax.scan` backward
over the 39 stages, Cholesky solves) on the state augmented with a constant 1 (n = 9, the
drift b as a column of A; Q's block for it zero), `u_0 = -K_0 [x; 1] + k_0`; nothing is
shared between the 3,200 solves (every step solves its own recursion, as the baselines do),
although A, B, Q, R are the same for all of them. Timed: the closed loop (forward) and its
gradient with respect to Q's diagonal (reverse mode through the recursions), as DiffMPC's
forward / backward. Checked: u_0 against a dense KKT solve of the same QP in numpy float64.

  python benchmarks/bench_lqr.py                       # float64 and float32, CPU or GPU
  python benchmarks/bench_lqr.py --dtypes float64 --repeats 10

Each row is printed as soon as it is measured.
"""

import argparse

from tpgmm_jax import runtime  # noqa: E402

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from timing import Stopwatch, Table, device_line, say, timed  # noqa: E402
from tpgmm_jax import lqr  # noqa: E402

N_STATE, N_CTRL = 8, 4
PUBLISHED_US = 39.0  # DiffMPC's published figure, per solve, on a GPU


def problem_data(batch: int, seed: int):
  """The benchmark's system (as DiffMPC's `generate_problem_data`): A, B, b, x0 (batch, 8)."""
  rng = np.random.RandomState(seed)
  a = np.eye(N_STATE) + 0.1 * rng.randn(N_STATE, N_STATE)
  lam, v = np.linalg.eig(a)
  lam = np.where(np.abs(lam) < 1 - 1e-2, lam, lam / (np.abs(lam) + 1e-2))
  a = (v @ np.diag(lam) @ np.linalg.inv(v)).real
  b = rng.randn(N_STATE, N_CTRL)
  drift = 0.01 * rng.randn(N_STATE)
  x0 = 5.0 * rng.randn(batch, N_STATE)
  return a, b, drift, x0


def augmented(a, b, drift):
  """`[x; 1]`: A_aug (9, 9) with the drift as its last column, B_aug (9, 4)."""
  n = a.shape[0]
  a_aug = np.zeros((n + 1, n + 1))
  a_aug[:n, :n], a_aug[:n, n], a_aug[n, n] = a, drift, 1.0
  b_aug = np.zeros((n + 1, b.shape[1]))
  b_aug[:n] = b
  return a_aug, b_aug


def first_input(a_aug, b_aug, q_diag, r_diag, x, horizon, unroll=1):
  """u_0 of the horizon-knot LQ problem from state x (8,): `tracking_recursion`."""
  n1, m = b_aug.shape
  dtype = a_aug.dtype
  q = jnp.zeros((n1, n1), dtype).at[:-1, :-1].set(jnp.diag(q_diag))
  stages = horizon - 1
  sol = lqr.tracking_recursion(
      a_aug, b_aug, jnp.broadcast_to(q, (stages, n1, n1)),
      jnp.broadcast_to(jnp.diag(r_diag), (stages, m, m)), jnp.zeros((stages + 1, n1), dtype),
      q, jnp.zeros((n1,), dtype), unroll=unroll)
  xa = jnp.concatenate([x, jnp.ones((1,), dtype)])
  return -sol.K[0] @ xa + sol.feedforward[0]


def closed_loop_cost(a_aug, b_aug, q_diag, r_diag, x0, horizon, n_steps, independent=True,
                     unroll=1):
  """One problem's closed loop: n_steps MPC solves; the summed `|x|^2 + |u|^2` (DiffMPC's).

  `independent`: the weights pass an optimization barrier with the state at every step, so
  that XLA cannot hoist the recursion (which does not depend on x) out of the loop: each
  step solves its own. Without it the program computes the recursion once.
  """
  n = x0.shape[0]

  def step(carry, _):
    x, cost = carry
    qd, rd = q_diag, r_diag
    if independent:
      x, qd, rd = jax.lax.optimization_barrier((x, qd, rd))
    u = first_input(a_aug, b_aug, qd, rd, x, horizon, unroll)
    xa = jnp.concatenate([x, jnp.ones((1,), x.dtype)])
    x_new = (a_aug @ xa + b_aug @ u)[:n]
    return (x_new, cost + jnp.sum(x_new ** 2) + jnp.sum(u ** 2)), None

  (_, cost), _ = jax.lax.scan(step, (x0, jnp.zeros((), x0.dtype)), None, length=n_steps)
  return cost


def dense_first_input(a, b, drift, q_diag, r_diag, x0, horizon):
  """u_0 of the same QP by one dense KKT solve (numpy float64): the reference."""
  n, m = b.shape
  nk, nu = horizon, horizon - 1  # state knots x_0..x_{H-1}, inputs u_0..u_{H-2}
  nz = nk * n + nu * m
  hess = np.zeros((nz, nz))
  for k in range(nk):
    hess[k * n:(k + 1) * n, k * n:(k + 1) * n] = 2 * np.diag(q_diag)
  for k in range(nu):
    i = nk * n + k * m
    hess[i:i + m, i:i + m] = 2 * np.diag(r_diag)
  rows = []
  rhs = []
  e0 = np.zeros((n, nz))
  e0[:, :n] = np.eye(n)
  rows.append(e0)
  rhs.append(x0)
  for k in range(nu):  # x_{k+1} - A x_k - B u_k = b
    row = np.zeros((n, nz))
    row[:, (k + 1) * n:(k + 2) * n] = np.eye(n)
    row[:, k * n:(k + 1) * n] = -a
    row[:, nk * n + k * m:nk * n + (k + 1) * m] = -b
    rows.append(row)
    rhs.append(drift)
  c = np.vstack(rows)
  kkt = np.block([[hess, c.T], [c, np.zeros((c.shape[0], c.shape[0]))]])
  z = np.linalg.solve(kkt, np.concatenate([np.zeros(nz), np.concatenate(rhs)]))
  return z[nk * n:nk * n + m]


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--batch", type=int, default=64)
  p.add_argument("--horizon", type=int, default=40, help="MPC knots")
  p.add_argument("--steps", type=int, default=50, help="closed-loop simulation steps")
  p.add_argument("--dtypes", default="float64,float32")
  p.add_argument("--repeats", type=int, default=10)
  p.add_argument("--no-grad", action="store_true")
  p.add_argument("--unroll", default="1,full",
                 help="backward scan unroll factors to time (full: the whole horizon)")
  p.add_argument("--modes", default="independent,posed")
  args = p.parse_args()
  jax.config.update("jax_enable_x64", True)
  a, b, drift, x0 = problem_data(args.batch, seed=0)
  a_aug, b_aug = augmented(a, b, drift)
  q_diag, r_diag = np.ones(N_STATE), np.ones(N_CTRL)
  n_solves = args.batch * args.steps
  say(device_line(f"DiffMPC LQ: {N_STATE} states, {N_CTRL} inputs, horizon {args.horizon}, "
                  f"batch {args.batch} x {args.steps} steps = {n_solves:,} solves; published "
                  f"DiffMPC ~{PUBLISHED_US:.0f} us a solve (GPU, float64)"))
  u_ref = dense_first_input(a, b, drift, q_diag, r_diag, x0[0], args.horizon)
  table = Table(["dtype", "what", "ms per call (median / min)", "us per solve (median)",
                 "vs published 39 us", "check"])
  for name in args.dtypes.split(","):
    dtype = jnp.dtype(name)
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    aa, bb, qd, rd, xs = map(cast, (a_aug, b_aug, q_diag, r_diag, x0))
    u0 = jax.jit(first_input, static_argnums=5)(aa, bb, qd, rd, xs[0], args.horizon)
    err = float(np.max(np.abs(np.asarray(u0, np.float64) - u_ref)) / np.max(np.abs(u_ref)))
    for mode in args.modes.split(","):
      for unroll_name in args.unroll.split(","):
        independent = mode == "independent"
        unroll = True if unroll_name == "full" else int(unroll_name)
        what = (("independent solves" if independent else
                 "as posed (XLA hoists the x-independent recursion)") + f", unroll {unroll_name}")

        def total(qd_, xs_, independent=independent, unroll=unroll):
          # every problem its own copy of the weights (batched), as the baselines solve them
          qb = jnp.broadcast_to(qd_, xs_.shape[:1] + qd_.shape) if independent else qd_
          return jnp.sum(jax.vmap(lambda q1, x: closed_loop_cost(
              aa, bb, q1, rd, x, args.horizon, args.steps, independent, unroll),
              (0 if independent else None, 0))(qb, xs_))

        with Stopwatch() as sw:
          t = timed(jax.jit(total), qd, xs, repeats=args.repeats)
        med = t.median_s
        table.row(name, f"forward, {what}", f"{1e3 * med:.2f} / {1e3 * t.min_s:.2f}",
                  f"{1e6 * med / n_solves:.2f}", f"{PUBLISHED_US / (1e6 * med / n_solves):.1f}x",
                  f"u_0 rel err vs dense KKT {err:.1e}; cost {float(t.out):.6g}; with compile "
                  f"{sw.s:.0f} s")
        if not args.no_grad:
          tg_ = timed(jax.jit(jax.grad(total)), qd, xs, repeats=args.repeats)
          table.row(name, f"gradient wrt diag Q, {what}",
                    f"{1e3 * tg_.median_s:.2f} / {1e3 * tg_.min_s:.2f}",
                    f"{1e6 * tg_.median_s / n_solves:.2f}", "-",
                    f"finite {bool(np.all(np.isfinite(np.asarray(tg_.out))))}")


if __name__ == "__main__":
  main()
