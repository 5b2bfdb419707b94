"""Small-matrix algebra written out per lane, for kernels that keep a batch in registers.

A matrix n x n is a list of n^2 entries, each a lane array (B,) or a Python float where the
entry is a constant known at trace time (its zero and unit entries then cost nothing):
products, transposes, packing, an LU log-determinant, a Gauss-Jordan inverse with partial
pivoting and a Cholesky-based positive-definiteness check, all as elementwise operations
(`tpgmm_jax.care_fused` builds Eq. (21)'s Newton-Kleinman step from them).
"""

import functools

import jax.numpy as jnp

def is_const(x):
  return isinstance(x, float)


def prod(x, y):
  if is_const(x):
    return 0.0 if x == 0.0 else (y if x == 1.0 else (x * y if not is_const(y) else x * y))
  if is_const(y):
    return 0.0 if y == 0.0 else (x if y == 1.0 else x * y)
  return x * y


def add(x, y):
  if is_const(x) and x == 0.0:
    return y
  if is_const(y) and y == 0.0:
    return x
  return x + y


def mul(x, y, n, sym_out=False):
  """x @ y; with sym_out, only the upper triangle is computed (the product is symmetric)."""
  out = [0.0] * (n * n)
  for i in range(n):
    for j in range(i if sym_out else 0, n):
      acc = 0.0
      for k in range(n):
        acc = add(acc, prod(x[i * n + k], y[k * n + j]))
      out[i * n + j] = acc
      if sym_out:
        out[j * n + i] = acc
  return out


def t(x, n):
  return [x[j * n + i] for i in range(n) for j in range(n)]


def pairwise(fn, x, y):
  """fn over entry pairs, computed once per distinct pair (a symmetric matrix holds each
  off-diagonal entry twice as one object, so its result does too)."""
  memo = {}
  out = []
  for a, b in zip(x, y):
    key = (id(a), id(b))
    if key not in memo:
      memo[key] = fn(a, b)
    out.append(memo[key])
  return out


def lin(cx, x, cy, y):
  return pairwise(lambda a, b: add(prod(cx, a), prod(cy, b)), x, y)


def pack(x, n):
  """The upper triangle (n (n + 1) / 2 entries) of a symmetric matrix."""
  return [x[i * n + j] for i in range(n) for j in range(i, n)]


def unpack(p, n):
  out = [None] * (n * n)
  it = iter(p)
  for i in range(n):
    for j in range(i, n):
      out[i * n + j] = out[j * n + i] = next(it)
  return out


def eye(n, c=1.0):
  return [c if i == j else 0.0 for i in range(n) for j in range(n)]


def fro(x):
  acc = 0.0
  for v in x:
    acc = add(acc, prod(v, v))
  return jnp.sqrt(acc)


def norm1(x, n):
  cols = [functools.reduce(add, [jnp.abs(x[i * n + j]) for i in range(n)], 0.0)
          for j in range(n)]
  return functools.reduce(jnp.maximum, cols)


def select(c, a, b):
  if a is b or (is_const(a) and is_const(b) and a == b):
    return a
  return jnp.where(c, a, b)


def where(c, x, y):
  return pairwise(lambda a, b: select(c, a, b), x, y)


def symmetrize(x, n):
  out = list(x)
  for i in range(n):
    for j in range(i + 1, n):
      a, b = x[i * n + j], x[j * n + i]
      out[i * n + j] = out[j * n + i] = a if a is b else 0.5 * (a + b)
  return out


def lanes(m):
  """Constant entries as lane arrays (pivoting acts on lanes)."""
  like = next(v for v in m if not is_const(v))
  return [jnp.full_like(like, v) if is_const(v) else v for v in m]


def logabsdet(m, n):
  """log |det m| by Gaussian elimination with partial pivoting (row swaps as selects)."""
  m = lanes(m)
  rows = [list(m[i * n:(i + 1) * n]) for i in range(n)]
  logdet = 0.0
  for j in range(n):
    for i in range(j + 1, n):
      swap = jnp.abs(rows[i][j]) > jnp.abs(rows[j][j])
      rows[i], rows[j] = ([select(swap, a, b) for a, b in zip(rows[j], rows[i])],
                          [select(swap, a, b) for a, b in zip(rows[i], rows[j])])
    piv = rows[j][j]
    logdet = add(logdet, jnp.log(jnp.abs(piv)))
    for i in range(j + 1, n):
      f = rows[i][j] / piv
      rows[i] = [rows[i][c] - f * rows[j][c] if c > j else 0.0 for c in range(n)]
  return logdet


def inverse(m, n):
  """m^{-1} by Gauss-Jordan elimination with partial pivoting (row swaps as selects)."""
  m = lanes(m)
  one, zero = jnp.ones_like(m[0]), jnp.zeros_like(m[0])
  rows = [list(m[i * n:(i + 1) * n]) + [one if c == i else zero for c in range(n)]
          for i in range(n)]
  for j in range(n):
    for i in range(j + 1, n):
      swap = jnp.abs(rows[i][j]) > jnp.abs(rows[j][j])
      rows[i], rows[j] = ([select(swap, a, b) for a, b in zip(rows[j], rows[i])],
                          [select(swap, a, b) for a, b in zip(rows[i], rows[j])])
    inv_piv = 1.0 / rows[j][j]
    rows[j] = [prod(v, inv_piv) if c > j else (1.0 if c == j else 0.0)
               for c, v in enumerate(rows[j])]
    for i in range(n):
      if i != j:
        f = rows[i][j]
        rows[i] = [add(v, -prod(f, rows[j][c])) if c > j else (0.0 if c == j else v)
                   for c, v in enumerate(rows[i])]
  return [rows[i][n + j] for i in range(n) for j in range(n)]


def positive_definite(s, n):
  """Cholesky pivots of S all positive and finite (`care_path._positive_definite`)."""
  low = [[None] * n for _ in range(n)]
  ok = True
  for j in range(n):
    d2 = s[j * n + j] - functools.reduce(add, [low[j][k] * low[j][k] for k in range(j)], 0.0)
    ok = ok & (d2 > 0)
    d = jnp.sqrt(jnp.maximum(d2, 1e-30))
    low[j][j] = d
    for i in range(j + 1, n):
      low[i][j] = (s[i * n + j] - functools.reduce(
          add, [low[i][k] * low[j][k] for k in range(j)], 0.0)) / d
  return ok


def all_finite(x):
  return functools.reduce(lambda acc, v: acc & jnp.isfinite(v), x[1:], jnp.isfinite(x[0]))


# --- One time step for a vector of lanes.

def any_lane(x):
  """Any lane of the program's block true (Triton has no boolean reduction)."""
  return jnp.max(x.astype(jnp.int32)) > 0
