"""The README's library snippet runs as written (its names all defined), with sane shapes."""

import re
from pathlib import Path

import numpy as np

README = Path(__file__).resolve().parent.parent / "README.md"


def library_snippet() -> str:
  text = README.read_text()
  section = text[text.index("## The library"):]
  return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_library_snippet_runs_as_written():
  scope: dict = {}
  exec(compile(library_snippet(), str(README), "exec"), scope)
  gains, times = scope["gains"], scope["times"]
  t = len(times)
  for g in (gains.stiffness, gains.damping, gains.force_gain):
    assert g.shape == (t, 3, 3) and np.all(np.isfinite(np.asarray(g)))
  assert bool(np.all(np.asarray(gains.converged)))
  # the reference starts near the new start frame and ends near the new target
  ref = np.asarray(gains.reference)
  np.testing.assert_allclose(ref[0, :3], scope["origins"][0], atol=0.05)
  np.testing.assert_allclose(ref[-1, :3], scope["origins"][1], atol=0.05)
  # a person can move it: the felt mass 1 / (1 - K^F) is bounded (lambda_max(sym K^F) <= 0.9)
  kf = np.asarray(gains.force_gain, np.float64)
  assert np.linalg.eigvalsh(0.5 * (kf + np.swapaxes(kf, 1, 2))).max() <= 0.9 + 1e-5
