"""The paper's claims about its results (Section VI-B), measured as robust figures.

Each claim is a ratio whose value above 1 means the claim holds on one reproduction:

- Fig. 6 (r = 0.01), "at the beginning and end the robot is less stiff along x1 and stiffer
  along x2, x3; while carrying, stiff along x1 and compliant in the (x2, x3) plane", on the
  diagonal of the stiffness `K^P_t` averaged over a `phase` of the task (first, last, or
  centred at half time):
    fig6_begin_x2x3_over_x1 / fig6_end_x2x3_over_x1 = min(K^P_22, K^P_33) / K^P_11;
    fig6_carry_x1_over_x2x3 = K^P_11 / max(K^P_22, K^P_33).
- Fig. 7, "under perturbation forces the robot resists deviations along x1 and lets x3
  deviate in the middle of the task": two runs pushed at the grip by the same mid-task pulse,
  along x1 and along x3; dev_k is the largest signed deviation from the unpushed run along
  the push (positive: the robot yields):
    fig7_mid_deviation_x3_over_x1 = dev_3 / dev_1, and 0 when either run moved against its
    push by more than the resolution (a robot that pushes back is not compliant).
Planar tasks (d = 2): x2, the vertical, takes the place of "x2, x3" and of x3.

Every numerator and denominator is floored at its resolution (`DEVIATION_RESOLUTION` = 0.05
mm, `STIFFNESS_RESOLUTION` = 1 s^-2 on the unit mass of Eq. (16)) before the ratio is taken.
Over a batch (`claims`, `summarize`): per claim the median with a bootstrap interval (seeds,
then reproductions within a seed), the fraction holding with its Wilson interval, and a
verdict: "holds" when the median's interval lies above 1, "fails" below, "undecided"
otherwise ("too few" under `MIN_REPRODUCTIONS`).
"""

import math

import numpy as np

DEVIATION_RESOLUTION = 5e-5  # m: deviations below count as this
MIN_REPRODUCTIONS = 3        # fewer: no interval, verdict "too few"
STIFFNESS_RESOLUTION = 1.0   # 1/s^2: K^P diagonals below count as this

# name -> (figure, the claim in words, how the figure is measured)
CLAIMS = {
    "fig6_begin_x2x3_over_x1": (
        "Fig. 6", "at the beginning the robot is stiffer along x2 and x3 than along x1",
        "min(K^P_22, K^P_33) / K^P_11 over the first 15 % of the task"),
    "fig6_end_x2x3_over_x1": (
        "Fig. 6", "at the end the robot is stiffer along x2 and x3 than along x1",
        "min(K^P_22, K^P_33) / K^P_11 over the last 15 % of the task"),
    "fig6_carry_x1_over_x2x3": (
        "Fig. 6", "while carrying the robot is stiff along x1 and compliant in (x2, x3)",
        "K^P_11 / max(K^P_22, K^P_33) over the middle 15 % of the task"),
    "fig7_mid_deviation_x3_over_x1": (
        "Fig. 7", "pushed mid-task, the robot resists along x1 and lets x3 deviate",
        "deviation along the push at its peak, x3 (pushed along x3) / x1 (pushed along x1); "
        "0 if either moved against its push"),
}


def _window(times: np.ndarray, start: float, stop: float) -> np.ndarray:
  """Boolean mask of the times in [start, stop] as fractions of the task's span."""
  times = np.asarray(times, np.float64)
  span = times[-1] - times[0]
  u = (times - times[0]) / span if span > 0 else np.zeros_like(times)
  mask = (u >= start) & (u <= stop)
  if not mask.any():  # very short trajectories: the nearest sample
    mask[np.argmin(np.abs(u - 0.5 * (start + stop)))] = True
  return mask


def floored_ratio(num, den, resolution: float):
  """`max(num, res) / max(den, res)` elementwise (NaN stays NaN)."""
  num, den = np.asarray(num, np.float64), np.asarray(den, np.float64)
  with np.errstate(invalid="ignore"):
    return np.fmax(num, resolution) / np.fmax(den, resolution) + 0.0 * (num + den)


def _check(value) -> dict:
  value = float(value)
  return {"value": value, "pass": bool(value > 1.0)}


def stiffness_figures(times: np.ndarray, stiffness: np.ndarray, phase: float = 0.15,
                      resolution: float = STIFFNESS_RESOLUTION) -> dict[str, np.ndarray]:
  """Fig. 6 figures of a batch of reproductions.

  Args:
    times: (T,) time of each step.
    stiffness: (..., T, d, d) `K^P_t` (any leading batch shape; d = 3, or 2: x2 for x2, x3).
    phase: length of the beginning / end / carrying windows, fraction of the duration.
    resolution: 1/s^2, floor of each phase-averaged diagonal.

  Returns:
    name -> (...) ratios.
  """
  kp = np.diagonal(np.asarray(stiffness, np.float64), axis1=-2, axis2=-1)  # (..., T, 3)
  mean = lambda a, b: kp[..., _window(times, a, b), :].mean(-2)  # noqa: E731
  begin, end = mean(0.0, phase), mean(1.0 - phase, 1.0)
  carry = mean(0.5 - phase / 2, 0.5 + phase / 2)
  lo = lambda k: np.min(k[..., 1:], axis=-1)  # noqa: E731
  hi = lambda k: np.max(k[..., 1:], axis=-1)  # noqa: E731
  return {
      "fig6_begin_x2x3_over_x1": floored_ratio(lo(begin), begin[..., 0], resolution),
      "fig6_end_x2x3_over_x1": floored_ratio(lo(end), end[..., 0], resolution),
      "fig6_carry_x1_over_x2x3": floored_ratio(carry[..., 0], hi(carry), resolution),
  }


def deviation_figures(deviations: dict[int, np.ndarray],
                      resolution: float = DEVIATION_RESOLUTION) -> dict[str, np.ndarray]:
  """Fig. 7 figure of a batch of pushed reproductions (pushes along +axis).

  Args:
    deviations: pushed axis (1-based) -> (..., T, d) deviation of that run from the
      unperturbed one, m. Without both axes 1 and d (the vertical: 3, or 2 for a planar
      task) there is nothing to measure ({}).
    resolution: m, floor of each deviation.

  Returns:
    {"fig7_mid_deviation_x3_over_x1": (...) ratios, 0 where a run moved against its push}
    or {}.
  """
  if 1 not in deviations:
    return {}
  up = np.shape(deviations[1])[-1]
  if up not in deviations:
    return {}
  s_up, s_1 = signed_deviation(deviations[up], up), signed_deviation(deviations[1], 1)
  ratio = floored_ratio(s_up, s_1, resolution)
  against = (s_up < -resolution) | (s_1 < -resolution)
  return {"fig7_mid_deviation_x3_over_x1": np.where(against, 0.0, ratio)}


def signed_deviation(deviation: np.ndarray, axis: int) -> np.ndarray:
  """(...) the deviation (..., T, d) along a 1-based axis where its magnitude peaks, signed
  (positive: along +axis, the direction of the push)."""
  dev = np.asarray(deviation, np.float64)[..., axis - 1]
  i = np.argmax(np.abs(dev), axis=-1)
  return np.take_along_axis(dev, i[..., None], axis=-1)[..., 0]


def push_report(deviations: dict, sensed: dict | None, times: np.ndarray, magnitude: float,
                start: float, stop: float) -> dict:
  """Fig. 7 per reproduction, in the units a reader checks (mm, N).

  Args:
    deviations: pushed axis -> (R, T, d) deviations of R pushed reproductions, m.
    sensed: pushed axis -> (R, T, d) sensed wrist force less the unpushed run's, N (None:
      not reported).
    times: (T,) s. magnitude: N, the applied push along +axis. start, stop: s, the pulse.

  Returns:
    pushed axis -> {"deviation_mm" (R,) signed, along the push, at its peak;
    "deviation_mm_per_10N" (R,); "sensed_push_N" (R,), the largest sensed force along the
    push while it acts; "sensed_over_applied" (R,)}, plus "magnitude_N".
  """
  t = np.asarray(times, np.float64)
  during = (t >= start) & (t < stop)
  out = {"magnitude_N": float(magnitude)}
  for a, dev in deviations.items():
    dev = np.asarray(dev, np.float64)
    dev = dev[None] if dev.ndim == 2 else dev
    mm = 1e3 * signed_deviation(dev, a)
    row = {"deviation_mm": mm.tolist(),
           "deviation_mm_per_10N": (mm * 10.0 / abs(magnitude)).tolist()}
    if sensed is not None and a in sensed:
      f = np.asarray(sensed[a], np.float64)[..., a - 1]
      f = f[None] if f.ndim == 1 else f
      peak = np.max(np.sign(magnitude) * f[:, during], axis=-1) if during.any() else np.full(
          len(f), np.nan)
      row["sensed_push_N"] = peak.tolist()
      row["sensed_over_applied"] = (peak / abs(magnitude)).tolist()
    out[f"x{a}"] = row
  return out


def stiffness_checks(times: np.ndarray, stiffness: np.ndarray, phase: float = 0.15,
                     resolution: float = STIFFNESS_RESOLUTION) -> dict:
  """Fig. 6 checks of one reproduction: name -> {"value", "pass"}; stiffness (T, 3, 3)."""
  return {k: _check(v) for k, v in
          stiffness_figures(times, stiffness, phase, resolution).items()}


def perturbation_checks(deviations: dict[int, np.ndarray],
                        resolution: float = DEVIATION_RESOLUTION) -> dict:
  """Fig. 7 check of one reproduction (deviations (T, d) per pushed axis); {} without both."""
  return {k: _check(v) for k, v in deviation_figures(deviations, resolution).items()}


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
  """Wilson score interval of a binomial proportion k / n ((nan, nan) when n = 0)."""
  if n == 0:
    return (math.nan, math.nan)
  z = _normal_quantile(0.5 + confidence / 2)
  p = k / n
  centre = (p + z * z / (2 * n)) / (1 + z * z / n)
  half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
  return (max(0.0, centre - half), min(1.0, centre + half))


def _normal_quantile(q: float) -> float:
  """Inverse standard normal CDF (bisection on erf; the stdlib has no scipy)."""
  lo, hi = -10.0, 10.0
  for _ in range(100):
    mid = 0.5 * (lo + hi)
    lo, hi = (mid, hi) if 0.5 * (1 + math.erf(mid / math.sqrt(2))) < q else (lo, mid)
  return 0.5 * (lo + hi)


def bootstrap_median(values: np.ndarray, groups: np.ndarray | None = None, *,
                     confidence: float = 0.95, n_boot: int = 2000, seed: int = 0
                     ) -> tuple[float, float, float]:
  """Median of `values` (n,) with a percentile bootstrap interval.

  With `groups` (n,) (e.g. the seed of each reproduction) the bootstrap is clustered: it
  resamples groups with replacement, then values within each drawn group.

  Returns:
    (median, low, high); NaN when there are no values.
  """
  v = np.asarray(values, np.float64)
  g = np.zeros(len(v), int) if groups is None else np.asarray(groups)
  if not v.size:
    return (math.nan, math.nan, math.nan)
  rng = np.random.default_rng(seed)
  labels = np.unique(g)
  members = [v[g == lab] for lab in labels]
  stats = np.empty(n_boot)
  for i in range(n_boot):
    drawn = rng.integers(len(labels), size=len(labels)) if len(labels) > 1 else [0]
    sample = np.concatenate([rng.choice(members[j], size=len(members[j])) for j in drawn])
    stats[i] = np.median(sample)
  alpha = (1 - confidence) / 2
  lo, hi = np.quantile(stats, [alpha, 1 - alpha])
  return (float(np.median(v)), float(lo), float(hi))


def summarize(figures: dict[str, np.ndarray], groups: np.ndarray | None = None, *,
              confidence: float = 0.95, n_boot: int = 2000, seed: int = 0) -> dict:
  """Per claim, the spread of its figure over n reproductions.

  Args:
    figures: name -> (n,) ratios (`stiffness_figures`, `deviation_figures`, flattened).
      Non-finite entries (a failed reproduction) are left out and counted.
    groups: (n,) cluster label of each reproduction (its seed), for the bootstrap.

  Returns:
    name -> {"figure", "claim", "measure", "n", "n_invalid", "median", "ci" [lo, hi],
    "holds" (count of ratios > 1), "fraction", "fraction_ci" [lo, hi], "verdict"
    ("holds" | "fails" | "undecided" | "too few"), "confidence", "value" (the median), "pass"
    (verdict == "holds")}.
  """
  out = {}
  for name, values in figures.items():
    v = np.asarray(values, np.float64).reshape(-1)
    g = None if groups is None else np.asarray(groups).reshape(-1)
    ok = np.isfinite(v)
    med, lo, hi = bootstrap_median(v[ok], None if g is None else g[ok],
                                   confidence=confidence, n_boot=n_boot, seed=seed)
    k, n = int(np.sum(v[ok] > 1.0)), int(ok.sum())
    if n < MIN_REPRODUCTIONS:  # no spread to speak of
      lo = hi = math.nan
    verdict = ("too few" if n < MIN_REPRODUCTIONS else "holds" if lo > 1.0
               else "fails" if hi < 1.0 else "undecided")
    figure, claim, measure = CLAIMS.get(name, ("", name, ""))
    out[name] = {"figure": figure, "claim": claim, "measure": measure, "n": n,
                 "n_invalid": int((~ok).sum()), "median": med, "ci": [lo, hi], "holds": k,
                 "fraction": k / n if n else math.nan,
                 "fraction_ci": list(wilson_interval(k, n, confidence)), "verdict": verdict,
                 "confidence": confidence, "value": med, "pass": verdict == "holds"}
  return out


def claims(times: np.ndarray, stiffness: np.ndarray, deviations: dict | None = None,
           groups: np.ndarray | None = None, **kwargs) -> dict:
  """`summarize` of every claim over a batch of reproductions.

  Args:
    times: (T,). stiffness: (B, T, d, d) `K^P` of B reproductions (e.g. the nominal and
      the new frame sets of one run). deviations: pushed axis -> (B', T, d) or (T, d)
      deviations of pushed reproductions (`deviation_figures`); None: no Fig. 7.
    groups: (B,) seed of each stiffness reproduction (clustered bootstrap); the deviations
      are taken as one group per reproduction.
    kwargs: `summarize`'s (confidence, n_boot, seed).
  """
  out = summarize({k: v.reshape(-1) for k, v in stiffness_figures(times, stiffness).items()},
                  groups, **kwargs)
  if deviations:
    figs = {k: np.atleast_1d(v) for k, v in deviation_figures(deviations).items()}
    out |= summarize(figs, **kwargs)
  return out


VERDICT_WORDS = {"holds": "holds", "fails": "does not hold",
                 "undecided": "undecided (the interval contains 1)",
                 "too few": "too few reproductions to say"}


def describe(summary: dict) -> list[str]:
  """One sentence per claim of a `summarize` result: the measurement and its verdict in
  words."""
  def num(v, scale=1.0, fmt=".3g"):  # NaN, or None after JSON: "n/a"
    ok = v is not None and math.isfinite(v)
    return format(scale * v, fmt) if ok else "n/a"

  lines = []
  for name, s in summary.items():
    pct = int(round(100 * s["confidence"]))
    lo, hi = s["ci"]
    flo, fhi = s["fraction_ci"]
    lines.append(
        f"{s['figure']}: {s['claim']}: {VERDICT_WORDS.get(s['verdict'], s['verdict'])}. "
        f"{s['measure']}: median {num(s['median'])} ({pct} % CI {num(lo)} to {num(hi)}); "
        f"> 1 in {s['holds']} of {s['n']} reproductions ({num(s['fraction'], 100, '.0f')} %, "
        f"{pct} % CI {num(flo, 100, '.0f')} to {num(fhi, 100, '.0f')} %) [{name}]")
  return lines
