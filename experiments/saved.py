"""A run's learned model on disk: `model.npz` in the run folder, and its loader.

What is saved (numpy, float64 where floating):
  demos_data (N, T, D), demos_A, demos_b: the demonstrations the model was learned from;
  weights (K,), means (K, P, D), covs (K, P, D, D): the TP-GMM (`tg.TPGMM`);
  fit_log_likelihood (max_iter,), fit_n_iter, fit_converged, fit_finite, bic: the EM fit;
  times (T,): the control times, s;
  gains_<field>: the nominal frames' reference and gains (`tg.ImpedanceGains`, T leading),
  when the run computed them.

Reuse: `--set model.path=RUN/model.npz` skips learning (the demonstrations, model and fit
come from the file). `load(path)` gives them back as a `Saved`; every problem with the file
is a `ConfigError` naming `model.path`.

Example:
  >>> s = load("runs/quickstart/model.npz")
  >>> s.model.means.shape, s.gains.stiffness.shape   # (K, P, D), (T, 3, 3)
"""

import dataclasses
from pathlib import Path

import numpy as np

import tpgmm_jax as tg
from experiments import data as data_lib
from experiments.config import ConfigError

FILENAME = "model.npz"


@dataclasses.dataclass(frozen=True)
class Saved:
  """What `model.npz` holds (numpy). gains: `tg.ImpedanceGains` (T leading) or None."""

  demos: data_lib.Demos
  model: tg.TPGMM
  info: tg.FitInfo
  bic: float
  times: np.ndarray
  gains: tg.ImpedanceGains | None = None


def save(path, demos: data_lib.Demos, model: tg.TPGMM, info: tg.FitInfo, bic, times,
         gains: tg.ImpedanceGains | None = None) -> Path:
  """Writes `model.npz` (see the module docstring); `gains` with a T leading axis."""
  f64 = lambda a: np.asarray(a, np.float64)  # noqa: E731
  arrays = dict(demos_data=demos.data, demos_A=demos.A, demos_b=demos.b,
                weights=f64(model.weights), means=f64(model.means), covs=f64(model.covs),
                fit_log_likelihood=f64(info.log_likelihood), fit_n_iter=np.asarray(info.n_iter),
                fit_converged=np.asarray(info.converged), fit_finite=np.asarray(info.finite),
                bic=f64(bic), times=f64(times))
  if gains is not None:
    arrays.update({f"gains_{k}": np.asarray(v) for k, v in gains._asdict().items()
                   if v is not None})
  path = Path(path)
  np.savez(path, **arrays)
  return path


def load(path) -> Saved:
  """Reads a `model.npz` (a file, or a run folder holding one)."""
  file = Path(path)
  if file.is_dir():
    file = file / FILENAME
  if not file.is_file():
    raise ConfigError(f"model.path: no such file {str(file)!r}")
  try:
    with np.load(file, allow_pickle=False) as z:
      arrays = {k: z[k] for k in z.files}
  except Exception as e:  # not an npz
    raise ConfigError(f"model.path: cannot read {str(file)!r} as .npz "
                      f"({type(e).__name__}: {e})") from None
  need = ("demos_data", "demos_A", "demos_b", "weights", "means", "covs", "fit_log_likelihood",
          "fit_n_iter", "fit_converged", "fit_finite", "bic", "times")
  missing = [k for k in need if k not in arrays]
  if missing:
    raise ConfigError(f"model.path: {str(file)!r} is not a saved model (lacks "
                      f"{', '.join(missing)})")
  try:
    demos = data_lib.validate(arrays["demos_data"], arrays["demos_A"], arrays["demos_b"],
                              key="model.path")
  except ConfigError:
    raise
  model = tg.TPGMM(arrays["weights"], arrays["means"], arrays["covs"])
  k, p, d = model.means.shape
  if model.weights.shape != (k,) or model.covs.shape != (k, p, d, d) or (
      d != demos.data.shape[-1] or p != demos.A.shape[-3]):
    raise ConfigError(f"model.path: {str(file)!r}: TP-GMM shapes {model.means.shape} do not "
                      f"match its demonstrations {demos.data.shape}")
  info = tg.FitInfo(arrays["fit_log_likelihood"], arrays["fit_n_iter"],
                    arrays["fit_converged"], arrays["fit_finite"])
  gains = None
  have = [f for f in tg.ImpedanceGains._fields if f"gains_{f}" in arrays]
  if set(tg.ImpedanceGains._fields) - set(tg.ImpedanceGains._field_defaults) <= set(have):
    gains = tg.ImpedanceGains(**{f: arrays[f"gains_{f}"] for f in have})
  return Saved(demos=demos, model=model, info=info,
               bic=float(arrays["bic"]), times=arrays["times"], gains=gains)
