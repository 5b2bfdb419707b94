"""experiments.demo_cache: one computation per config, key and code version; off disables it."""

import dataclasses

import jax
import numpy as np

from experiments import demo_cache
from sims.demos import Demos


@dataclasses.dataclass(frozen=True)
class _Section:
  n_demos: int = 5
  robot: str = "wam"


@dataclasses.dataclass(frozen=True)
class _Experiment:
  dtype: str = "float32"
  fast_compile: bool = True


@dataclasses.dataclass(frozen=True)
class _Config:
  demos: _Section = _Section()
  rollout: _Section = _Section()
  experiment: _Experiment = _Experiment()


def _demos(value):
  data = np.full((2, 5, 10), value)
  return Demos(data=jax.numpy.asarray(data), A=np.eye(10)[None, None].repeat(2, 0),
               b=np.zeros((2, 1, 10)), n_dropped=1)


def test_cached_once_per_config_and_key(tmp_path, monkeypatch):
  monkeypatch.setenv("TPGMM_DEMO_CACHE", str(tmp_path))
  calls = []

  def compute(value=1.0):
    calls.append(value)
    return _demos(value)

  config, key = _Config(), jax.random.PRNGKey(0)
  first = demo_cache.cached(config, key, compute)
  again = demo_cache.cached(config, key, compute)
  assert calls == [1.0]
  assert isinstance(first.data, np.ndarray) and isinstance(again.data, np.ndarray)
  np.testing.assert_array_equal(first.data, again.data)
  assert again.n_dropped == 1
  # another key, another config: computed again
  demo_cache.cached(config, jax.random.PRNGKey(1), lambda: compute(2.0))
  demo_cache.cached(dataclasses.replace(config, demos=_Section(n_demos=4)), key,
                    lambda: compute(3.0))
  assert calls == [1.0, 2.0, 3.0]
  # a truncated entry is recomputed and rewritten
  entry = tmp_path / f"{demo_cache.entry_key(config, key)}.pkl"
  entry.write_bytes(b"\x80")
  demo_cache.cached(config, key, lambda: compute(4.0))
  assert calls[-1] == 4.0
  np.testing.assert_array_equal(demo_cache.cached(config, key, compute).data, 4.0)


def test_off_disables(tmp_path, monkeypatch):
  monkeypatch.setenv("TPGMM_DEMO_CACHE", "off")
  calls = []
  for _ in range(2):
    demo_cache.cached(_Config(), jax.random.PRNGKey(0), lambda: calls.append(1) or _demos(0.0))
  assert calls == [1, 1] and not any(tmp_path.iterdir())
