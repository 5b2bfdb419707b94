"""Sharding a leading batch axis over the devices of one host, with JAX's own sharding.

Sweeps and tuning evaluate one function on a batch of independent elements (rollouts; a sweep
grid flattened with its rollouts). This module spreads that batch axis over a 1-D device mesh
(`jax.sharding.Mesh` with one axis, `BATCH`) with `shard_map`: every device runs `vmap(fn)` on
its contiguous slice of the batch, with no communication between devices. Arguments that are
not batched (model parameters, cost weights) are replicated. The batch is padded to a multiple
of the device count with copies of its last element (copies, not zeros, so the padding cannot
produce NaN or slow paths), and the padding is dropped from the outputs.

Works on any number of devices including one, under `jit` and `grad` (gradients with respect
to replicated arguments are summed over devices by `shard_map`'s transpose). The APIs used
(`Mesh`, `NamedSharding`, `PartitionSpec`, `jax.shard_map`) exist in jax 0.10 and 0.11.

Example:
  >>> f = sharded_vmap(lambda x, w: jnp.sum(x * w), in_axes=(0, None))
  >>> f(jnp.ones((10, 3)), jnp.arange(3.0)).shape   # any batch size, any device count
  (10,)
"""

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

try:  # jax >= 0.7 exports shard_map at the top level; older releases had it in experimental.
  _shard_map = jax.shard_map
except AttributeError:  # pragma: no cover
  from jax.experimental.shard_map import shard_map as _shard_map

BATCH = "batch"  # the name of the mesh axis that carries the batch


def devices(n_devices: int = 0) -> list[jax.Device]:
  """The first `n_devices` devices of the default backend; 0 means all of them.

  Raises:
    ValueError: `n_devices` negative or more than the machine has.
  """
  available = jax.devices()
  if not isinstance(n_devices, (int, np.integer)) or isinstance(n_devices, bool) or n_devices < 0:
    raise ValueError(f"n_devices: expected an integer >= 0 (0 = all), got {n_devices!r}")
  if n_devices > len(available):
    raise ValueError(f"n_devices: expected at most the {len(available)} "
                     f"{available[0].platform} device(s) of this machine, got {n_devices}")
  return available[:n_devices] if n_devices else available


def batch_mesh(n_devices: int = 0) -> Mesh:
  """A 1-D mesh named `BATCH` over `devices(n_devices)`."""
  return Mesh(np.array(devices(n_devices)), (BATCH,))


def padded_size(batch: int, n_shards: int) -> int:
  """The smallest multiple of `n_shards` that is >= `batch`."""
  return -(-batch // n_shards) * n_shards


def pad_batch(tree: Any, size: int) -> Any:
  """Pads the leading axis of every leaf to `size` with copies of its last element.

  Traceable (static shapes). Leaves: (B, ...) -> (size, ...), `size >= B`.
  """
  def pad(x):
    b = x.shape[0]
    if size == b:
      return x
    return x[jnp.minimum(jnp.arange(size), b - 1)]
  return jax.tree.map(pad, tree)


def _batch_size(args, in_axes) -> int:
  sizes = set()
  for i, (arg, axis) in enumerate(zip(args, in_axes)):
    if axis is None:
      continue
    for leaf in jax.tree.leaves(arg):
      if np.ndim(leaf) == 0:
        raise ValueError(f"args[{i}]: batched argument (in_axes 0) has a scalar leaf; "
                         f"expected a leading batch axis B")
      sizes.add(int(np.shape(leaf)[0]))
  if not sizes:
    raise ValueError("in_axes: expected at least one batched argument (0), got none")
  if len(sizes) > 1:
    raise ValueError(f"args: batched arguments disagree on the batch size B: {sorted(sizes)}")
  (b,) = sizes
  if b == 0:
    raise ValueError("args: expected a batch of at least one element, got B = 0")
  return b


def shard_vmap(fn: Callable, mesh: Mesh, in_axes: Sequence[int | None] | int = 0,
               check_vma: bool = False, chunk_size: int | None = None) -> Callable:
  """`vmap(fn)` with its batch axis split over `mesh`'s `BATCH` axis; callable inside `jit`.

  Args:
    fn: a function of one batch element; returns a pytree of arrays.
    mesh: a mesh with a `BATCH` axis (see `batch_mesh`).
    in_axes: per positional argument, 0 (batched along the leading axis, B) or None
      (replicated); an int applies to all arguments.
    check_vma: passed to `shard_map` (its replication checker). Off by default: library
      code with `while_loop`s whose initial carry is a constant (the Riccati and EM solvers)
      fails that check although every device computes independently; gradients with respect
      to replicated arguments are summed over devices either way (tested).
    chunk_size: at most this many elements are vmapped at once on a device; a device's slice
      is processed as a `lax.map` over chunks of this size (bounded memory for very large
      batches, still one compiled program). None: the whole slice at once.

  Returns:
    `g(*args)` -> `vmap(fn, in_axes)(*args)`: every output leaf (B, ...). The batch is padded
    (copies of its last element) to a multiple of the mesh size, and of the chunk size when
    a device's slice is chunked; the padding is dropped.
  """
  n_shards = mesh.shape[BATCH]
  if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
    raise ValueError(f"chunk_size: expected None or an int >= 1, got {chunk_size!r}")

  def g(*args):
    axes = (in_axes,) * len(args) if isinstance(in_axes, int) or in_axes is None else tuple(
        in_axes)
    if len(axes) != len(args):
      raise ValueError(f"in_axes: expected one entry per argument ({len(args)}), got {axes}")
    if any(a not in (0, None) for a in axes):
      raise ValueError(f"in_axes: expected entries 0 (batched) or None (replicated), got {axes}")
    b = _batch_size(args, axes)
    per_device, chunk = _layout(b, n_shards, chunk_size)
    args = tuple(pad_batch(a, per_device * n_shards) if ax == 0 else a
                 for a, ax in zip(args, axes))
    specs = tuple(PartitionSpec(BATCH) if ax == 0 else PartitionSpec() for ax in axes)
    local = jax.vmap(fn, in_axes=axes)
    if chunk < per_device:
      local = _chunked(local, axes, per_device // chunk, chunk)
    body = _shard_map(local, mesh=mesh, in_specs=specs, out_specs=PartitionSpec(BATCH),
                      check_vma=check_vma)
    out = body(*args)
    return jax.tree.map(lambda x: x[:b], out)

  return g


def _layout(batch: int, n_shards: int, chunk_size: int | None) -> tuple[int, int]:
  """(elements per device, elements per chunk) for a batch of `batch` on `n_shards`."""
  per_device = -(-batch // n_shards)
  if chunk_size is None or per_device <= chunk_size:
    return per_device, per_device
  return padded_size(per_device, chunk_size), chunk_size


def _chunked(local: Callable, axes, n_chunks: int, chunk: int) -> Callable:
  """`local` (a vmapped function) applied by `lax.map` over `n_chunks` chunks of `chunk`."""
  def run(*args):
    split = lambda x: x.reshape((n_chunks, chunk) + x.shape[1:])
    batched = tuple(jax.tree.map(split, a) if ax == 0 else None for a, ax in zip(args, axes))

    def one(chunk_args):
      full = tuple(c if ax == 0 else a for c, a, ax in zip(chunk_args, args, axes))
      return local(*full)

    out = jax.lax.map(one, batched)
    return jax.tree.map(lambda x: x.reshape((n_chunks * chunk,) + x.shape[2:]), out)
  return run


def sharded_vmap(fn: Callable, *, n_devices: int = 0,
                 in_axes: Sequence[int | None] | int = 0, check_vma: bool = False,
                 chunk_size: int | None = None) -> Callable:
  """`jit(shard_vmap(fn, batch_mesh(n_devices), in_axes))`: a ready-to-call sharded batch map.

  Args:
    fn: a function of one batch element.
    n_devices: devices to use; 0 = all devices of the machine.
    in_axes: per positional argument, 0 (batched, leading axis B) or None (replicated).
    check_vma: passed to `shard_map`.
    chunk_size: see `shard_vmap`.

  Returns:
    A jitted function of the batched arguments; outputs (B, ...) sharded over the devices.
  """
  return jax.jit(shard_vmap(fn, batch_mesh(n_devices), in_axes, check_vma, chunk_size))
