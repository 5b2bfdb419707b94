"""Sharding a batch over devices: sharded results equal single-device ones.

The multi-device checks run in a subprocess with `--xla_force_host_platform_device_count=4`
(XLA reads it when jax starts, so it cannot be set in this process). This file is also that
subprocess's script: `python tests/test_sharding.py --worker` runs the checks and prints one
JSON line of results, which the test below asserts on.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

WORKER_DEVICES = 4


def _worker() -> dict:
  """Runs in a fresh process with 4 emulated CPU devices; returns named results."""
  import tpgmm_jax  # noqa: F401  (first: the jaxlib 0.10 flag)
  import jax
  import jax.numpy as jnp

  jax.config.update("jax_enable_x64", True)
  from experiments import sharding

  res = {"n_devices": jax.device_count(), "xla_flags": os.environ.get("XLA_FLAGS", "")}

  # A toy function with a scan, a while_loop started from a constant (as the library's
  # solvers), a replicated argument and a pytree output.
  def toy(x, w):
    c, ys = jax.lax.scan(lambda c, _: (jnp.tanh(c * w) + 0.1, c), x, None, length=4)
    total = jax.lax.stop_gradient(jnp.sum(c))  # a while_loop is forward-only
    _, m = jax.lax.while_loop(lambda s: s[0] < 3, lambda s: (s[0] + 1, s[1] + total),
                              (0, jnp.zeros(())))
    return {"c": c, "s": jnp.sum(ys) + m}

  w = jnp.array([0.5, -1.0, 2.0])
  toy_err, toy_grad_err, spread = 0.0, 0.0, {}
  # (batch, devices, grad, chunk): padding 1 -> 2, 5 -> 6 (three devices), none for 8 on 4;
  # 13 on 2 devices in chunks of 3: 7 per device -> 9, 3 chunks each.
  cases = ((1, 2, False, None), (5, 3, True, None), (8, 4, True, None), (8, 2, False, None),
           (8, 1, False, None), (13, 2, True, 3))
  for b, n, grad, chunk in cases:
    x = jnp.linspace(-1.0, 1.0, 3 * b).reshape(b, 3)
    ref = jax.vmap(toy, in_axes=(0, None))(x, w)
    f = sharding.sharded_vmap(toy, n_devices=n, in_axes=(0, None), chunk_size=chunk)
    out = f(x, w)
    toy_err = max(toy_err, *(float(jnp.max(jnp.abs(out[k] - ref[k]))) for k in ref))
    if grad:
      ref_grad = jax.grad(lambda w: jnp.mean(jax.vmap(toy, in_axes=(0, None))(x, w)["s"]))(w)
      g = jax.grad(lambda w: jnp.mean(f(x, w)["s"]))(w)
      toy_grad_err = max(toy_grad_err, float(jnp.max(jnp.abs(g - ref_grad))))
    spread[f"{b}/{n}"] = [len(out["c"].sharding.device_set),
                          out["c"].sharding.is_fully_replicated]
  res.update(toy_err=toy_err, toy_grad_err=toy_grad_err, spread=spread)

  # A library pipeline per batch element: product of a TP-GMM in new frames, then GMR.
  key = jax.random.key(0)
  k, p, d, b = 3, 2, 4, 6
  k1, k2, k3, k4 = jax.random.split(key, 4)
  means = jax.random.normal(k1, (k, p, d))
  root = jax.random.normal(k2, (k, p, d, d))
  model = tpgmm_jax.TPGMM(jnp.array([0.2, 0.5, 0.3]), means,
                          root @ jnp.swapaxes(root, -1, -2) + jnp.eye(d))
  A = jnp.eye(d) + 0.3 * jax.random.normal(k3, (b, p, d, d))
  bb = jax.random.normal(k4, (b, p, d))
  times = jnp.linspace(-1.0, 1.0, 5)

  def pipeline(A, bb, model):
    return tpgmm_jax.gmr_trajectory(tpgmm_jax.product(model, A, bb), times)

  # The control half too (CARE sign iterations: while_loops), on the planar system (d = 1).
  from tpgmm_jax.gains import impedance_gains

  def controller(A, bb, model):
    mean, cov = pipeline(A, bb, model)
    return impedance_gains(mean, cov + 1e-3 * jnp.eye(3), 0.1 * jnp.eye(2), dt=0.1).stiffness

  ref = jax.vmap(pipeline, in_axes=(0, 0, None))(A, bb, model)
  lib_err = 0.0
  out = sharding.sharded_vmap(pipeline, n_devices=4, in_axes=(0, 0, None))(A, bb, model)
  lib_err = max(lib_err, *(float(jnp.max(jnp.abs(o - r))) for o, r in zip(out, ref)))
  ref_k = jax.vmap(controller, in_axes=(0, 0, None))(A, bb, model)
  out_k = sharding.sharded_vmap(controller, n_devices=4, in_axes=(0, 0, None))(A, bb, model)
  res["gains_err"] = float(jnp.max(jnp.abs(out_k - ref_k)) / jnp.max(jnp.abs(ref_k)))
  res["lib_err"] = lib_err

  # PRNG key batches (typed keys) pad and shard like arrays.
  keys = jax.random.split(jax.random.key(1), 7)
  draw = lambda k: jax.random.normal(k, (2,))
  res["key_err"] = float(jnp.max(jnp.abs(
      sharding.sharded_vmap(draw)(keys) - jax.vmap(draw)(keys))))

  # Device limits.
  res["mesh_all"] = sharding.batch_mesh().size
  res["mesh_two"] = sharding.batch_mesh(2).size
  try:
    sharding.devices(WORKER_DEVICES + 1)
    res["too_many"] = "no error"
  except ValueError as e:
    res["too_many"] = str(e)
  return res


@pytest.fixture(scope="module")
def worker_results():
  env = dict(os.environ)
  env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                      f" --xla_force_host_platform_device_count={WORKER_DEVICES}").strip()
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in [env.get("PYTHONPATH")] if p])
  env["JAX_PLATFORMS"] = "cpu"  # the emulated devices are CPU ones, also on a GPU machine
  proc = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker"], env=env,
                        capture_output=True, text=True, timeout=600, cwd=root)
  assert proc.returncode == 0, proc.stderr[-3000:]
  return json.loads(proc.stdout.strip().splitlines()[-1])


def test_worker_sees_emulated_devices_and_keeps_both_flags(worker_results):
  import importlib.metadata
  assert worker_results["n_devices"] == WORKER_DEVICES
  flags = worker_results["xla_flags"]
  assert f"--xla_force_host_platform_device_count={WORKER_DEVICES}" in flags
  if importlib.metadata.version("jaxlib").startswith("0.10."):
    assert "--xla_cpu_use_fusion_emitters=false" in flags


def test_sharded_equals_single_device_toy_and_grad(worker_results):
  # Same XLA ops per element on every device: equal to float64 rounding.
  assert worker_results["toy_err"] < 1e-13
  assert worker_results["toy_grad_err"] < 1e-13
  # "B/n": the computation used n devices; without padding (B = 8 on 2 or 4) the output stays
  # split over them (where padding is sliced off, it may be gathered).
  spread = worker_results["spread"]
  assert {k: v[0] for k, v in spread.items()} == {"1/2": 2, "5/3": 3, "8/4": 4, "8/2": 2,
                                                   "8/1": 1, "13/2": 2}
  assert not spread["8/4"][1] and not spread["8/2"][1]


def test_sharded_equals_single_device_library_pipeline(worker_results):
  assert worker_results["lib_err"] < 1e-10
  assert worker_results["gains_err"] < 1e-10
  assert worker_results["key_err"] == 0.0


def test_device_limits(worker_results):
  assert worker_results["mesh_all"] == WORKER_DEVICES
  assert worker_results["mesh_two"] == 2
  assert "n_devices" in worker_results["too_many"]
  assert f"at most the {WORKER_DEVICES}" in worker_results["too_many"]


# --- single-process checks (this process has one CPU device) ---------------------------------


def test_pad_batch_copies_last_element_and_padded_size():
  import jax.numpy as jnp
  from experiments import sharding

  x = {"a": jnp.arange(6.0).reshape(3, 2), "b": jnp.array([1, 2, 3])}
  out = sharding.pad_batch(x, 5)
  np.testing.assert_array_equal(out["a"], [[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]])
  np.testing.assert_array_equal(out["b"], [1, 2, 3, 3, 3])
  assert sharding.pad_batch(x, 3)["a"] is x["a"]
  assert [sharding.padded_size(b, 4) for b in (1, 4, 5, 8, 9)] == [4, 4, 8, 8, 12]
  assert sharding.padded_size(7, 1) == 7


def test_chunked_layout():
  import jax
  import jax.numpy as jnp
  from experiments import sharding

  assert sharding._layout(13, 2, 3) == (9, 3)
  assert sharding._layout(13, 2, None) == (7, 7)
  assert sharding._layout(5, 1, 8) == (5, 5)
  x = jnp.arange(11.0)
  out = sharding.sharded_vmap(lambda v: v * v, chunk_size=4)(x)
  np.testing.assert_array_equal(out, x * x)
  with pytest.raises(ValueError, match="chunk_size"):
    sharding.sharded_vmap(lambda v: v, chunk_size=0)
  del jax


def test_bad_arguments_raise_value_errors():
  import jax.numpy as jnp
  from experiments import sharding

  with pytest.raises(ValueError, match="n_devices"):
    sharding.devices(-1)
  with pytest.raises(ValueError, match="n_devices"):
    sharding.devices(10_000)
  f = sharding.sharded_vmap(lambda x, y: x + y, in_axes=(0, 0))
  with pytest.raises(ValueError, match="batch size"):
    f(jnp.ones(3), jnp.ones(4))
  with pytest.raises(ValueError, match="B = 0"):
    f(jnp.ones(0), jnp.ones(0))
  with pytest.raises(ValueError, match="in_axes"):
    sharding.sharded_vmap(lambda x: x, in_axes=(1,))(jnp.ones((2, 2)))
  with pytest.raises(ValueError, match="in_axes"):
    sharding.sharded_vmap(lambda x: x, in_axes=(None,))(jnp.ones(2))


def test_one_device_equals_vmap():
  import jax
  import jax.numpy as jnp
  from experiments import sharding

  x = jnp.linspace(0.0, 1.0, 10, dtype=jnp.float32).reshape(5, 2)
  f = lambda v, s: jnp.sin(v) * s
  out = sharding.sharded_vmap(f, n_devices=1, in_axes=(0, None))(x, jnp.float32(2.0))
  assert out.dtype == jnp.float32
  np.testing.assert_array_equal(out, jax.vmap(f, in_axes=(0, None))(x, jnp.float32(2.0)))


if __name__ == "__main__" and "--worker" in sys.argv:
  print(json.dumps(_worker()))
