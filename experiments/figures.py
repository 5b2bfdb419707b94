"""PNG plots of the paper's Figs. 3-7 (`--figures`), with matplotlib (the extra "figures").

`FigureRecorder` takes the same logging calls as `experiments.record.Recorder`, keeps the
arrays, and draws the figures when closed: fig3_frames.png, fig4_reference.png,
fig5_reproductions.png, fig6_gains.png, fig7_perturbations.png, heldout.png (those with
data).
Positions are drawn in the (x1, x3) plane: along the carrying direction and the height.
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Ellipse  # noqa: E402

AXES = ("x1", "x2", "x3")
PLANE = (0, 2)  # (x1, x3)
FRAME_NAMES = ("start", "target")  # task frames j = 0, 1 (as `experiments.record`)


def _ellipse(ax, mean, cov, color, n_sigma=2.0):
  i, j = PLANE
  sub = np.asarray(cov)[np.ix_([i, j], [i, j])]
  vals, vecs = np.linalg.eigh(sub)
  angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
  w, h = 2 * n_sigma * np.sqrt(np.clip(vals[::-1], 0, None))
  ax.add_patch(Ellipse((mean[i], mean[j]), w, h, angle=angle, facecolor=color, alpha=0.25,
                       edgecolor=color))


def _plane(ax, title):
  ax.set_title(title)
  ax.set_xlabel("x1 (m)")
  ax.set_ylabel("x3 (m)")
  ax.set_aspect("equal", adjustable="datalim")


class FigureRecorder:
  """Collects what an experiment logs and writes PNGs into `out_dir` on `close`."""

  def __init__(self, out_dir: Path):
    self.out_dir = Path(out_dir)
    self.store: dict = {"reproductions": [], "rollouts": [], "perturbations": []}
    self.written: list[Path] = []

  def demos(self, data, origins, rotations):
    self.store["demos"] = np.asarray(data)

  def tpgmm(self, local, means, covs):
    self.store["tpgmm"] = (np.asarray(local), np.asarray(means), np.asarray(covs))

  def reproduction(self, name, means, covs, reference):
    self.store["reproductions"].append((name, np.asarray(means), np.asarray(covs),
                                        np.asarray(reference)))

  def reference(self, times, mean, cov):
    self.store["reference"] = (np.asarray(times), np.asarray(mean), np.asarray(cov))

  def gains(self, times, stiffness, damping, force_gain, batch=None):
    """Gains of the nominal reproduction (T, 3, 3) each; `batch`: (K^P, K^V, K^F) of every
    reproduction (B, T, 3, 3), drawn as the envelope around the nominal curve."""
    self.store["gains"] = (np.asarray(times), np.asarray(stiffness), np.asarray(damping),
                           np.asarray(force_gain))
    self.store["gains_batch"] = batch

  def pushes(self, times, deviations, sensed, pulses):
    self.store["pushes"] = (np.asarray(times), deviations, sensed, pulses)

  def rollouts(self, name, times, positions, metrics, per_step, n_sample):
    self.store["rollouts"].append((name, np.asarray(positions)[:n_sample]))

  def perturbation(self, name, times, deviation, force, positions=None):
    """`force` (T, 3): the perturbation pulse applied, N (drawn in the lower panel)."""
    self.store["perturbations"].append((name, np.asarray(times), np.asarray(deviation),
                                        np.asarray(force)))

  # -- drawing ---------------------------------------------------------------------------------

  def _save(self, fig, name):
    path = self.out_dir / name
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    self.written.append(path)

  def _fig3(self):
    local, means, covs = self.store["tpgmm"]
    p = local.shape[2]
    fig, axes = plt.subplots(1, p, figsize=(5 * p, 4), squeeze=False)
    colors = plt.cm.tab10(np.arange(len(means)) % 10)
    for j, ax in enumerate(axes[0]):
      for demo in local[:, :, j]:
        ax.plot(demo[:, 1 + PLANE[0]], demo[:, 1 + PLANE[1]], color="0.4", lw=0.8)
      for k in range(len(means)):
        _ellipse(ax, means[k, j, 1:4], covs[k, j, 1:4, 1:4], colors[k])
      name = FRAME_NAMES[j] if j < len(FRAME_NAMES) else f"frame {j + 1}"
      _plane(ax, f"Fig. 3: demonstrations and TP-GMM in the {name} frame")
    self._save(fig, "fig3_frames.png")

  def _fig4(self):
    times, mean, cov = self.store["reference"]
    sd = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0, None))
    fig, axes = plt.subplots(3, 3, figsize=(12, 8), sharex=True)
    for k, (block, unit) in enumerate((("x", "m"), ("xd", "m/s"), ("f", "N"))):
      for a in range(3):
        ax, i = axes[k, a], 3 * k + a
        ax.fill_between(times, mean[:, i] - 2 * sd[:, i], mean[:, i] + 2 * sd[:, i], alpha=0.3)
        ax.plot(times, mean[:, i])
        ax.set_ylabel(f"{block}{a + 1} ({unit})")
    for ax in axes[-1]:
      ax.set_xlabel("t (s)")
    fig.suptitle("Fig. 4: GMR reference with its +-2 sigma band")
    self._save(fig, "fig4_reference.png")

  def _fig5(self):
    fig, ax = plt.subplots(figsize=(7, 5))
    for n, (name, means, covs, ref) in enumerate(self.store["reproductions"]):
      color = plt.cm.tab10(n % 10)
      ax.plot(ref[:, PLANE[0]], ref[:, PLANE[1]], color=color, lw=2, label=name)
      for k in range(len(means)):
        _ellipse(ax, means[k, 1:4], covs[k, 1:4, 1:4], color)
    for name, positions in self.store["rollouts"]:
      for i, pos in enumerate(positions):
        ax.plot(pos[:, PLANE[0]], pos[:, PLANE[1]], color="k", lw=0.7, ls="--",
                label="executed (robot)" if i == 0 else None)
    if "demos" in self.store:
      for i, demo in enumerate(self.store["demos"]):
        ax.plot(demo[:, 1 + PLANE[0]], demo[:, 1 + PLANE[1]], color="0.7", lw=0.7,
                label="demonstrations" if i == 0 else None)
    _plane(ax, "Fig. 5: reproductions for new frames (dashed: executed)")
    ax.legend(fontsize=7)
    self._save(fig, "fig5_reproductions.png")

  def _fig6(self):
    """As the paper's Fig. 6: each gain's diagonal over time, one panel per axis, the
    nominal reproduction's curve inside the envelope (min-max) of every reproduction; axes
    from 0, so that a 10 % difference looks like one."""
    times, *gains = self.store["gains"]
    batch = self.store.get("gains_batch")
    fig, axes = plt.subplots(3, 3, figsize=(13, 8), sharex=True)
    titles = ("K^P (1/s^2)", "K^V (1/s)", "K^F (1/kg)")
    for r, (g, title) in enumerate(zip(gains, titles)):
      for a in range(3):
        ax = axes[r, a]
        if batch is not None:
          diag = np.asarray(batch[r])[..., a, a]
          ax.fill_between(times, diag.min(0), diag.max(0), color="C0", alpha=0.25,
                          label="envelope, all reproductions")
        ax.plot(times, g[:, a, a], color="C0", label="nominal")
        ax.set_ylim(0.0, 1.05 * max(float(np.max(g[:, a, a])), float(np.max(
            np.asarray(batch[r])[..., a, a])) if batch is not None else 0.0, 1e-9))
        ax.set_title(f"{title}, {AXES[a]}")
    axes[0, 0].legend(fontsize=7)
    for ax in axes[-1]:
      ax.set_xlabel("t (s)")
    fig.suptitle("Fig. 6: diagonals of the stiffness, damping and force-gain matrices")
    self._save(fig, "fig6_gains.png")

  def _fig7(self):
    """As the paper's Fig. 7: per pushed axis, the deviation from the unpushed run along
    the push in mm (every pushed reproduction, the nominal bold), the pulse shaded; below,
    the force the wrist sensor saw along the push beside the applied pulse."""
    if "pushes" in self.store:
      times, devs, sensed, pulses = self.store["pushes"]
    else:  # the nominal runs only
      times = self.store["perturbations"][0][1]
      devs = {int(n.split("x")[-1]): d[None] for n, _, d, _ in self.store["perturbations"]}
      pulses = {int(n.split("x")[-1]): f for n, _, _, f in self.store["perturbations"]}
      sensed = None
    axes_pushed = sorted(devs)
    fig, axes = plt.subplots(2, len(axes_pushed), figsize=(5 * len(axes_pushed), 6),
                             squeeze=False, sharey="row")
    for c, a in enumerate(axes_pushed):
      along = 1e3 * np.asarray(devs[a])[..., a - 1]
      pulse = np.asarray(pulses[a])[:, a - 1]
      on = times[np.abs(pulse) > 0]
      for row in (0, 1):
        if on.size:
          axes[row, c].axvspan(on[0], on[-1], color="0.85")
      for i, dev in enumerate(along):
        axes[0, c].plot(times, dev, color="C3", lw=2.0 if i == 0 else 0.6,
                        alpha=1.0 if i == 0 else 0.5, label="nominal" if i == 0 else None)
      axes[0, c].set_title(f"Fig. 7: pushed along x{a}")
      axes[0, c].set_ylabel(f"deviation along x{a} (mm)")
      axes[1, c].plot(times, pulse, color="k", label="applied")
      if sensed is not None and a in sensed:
        axes[1, c].plot(times, np.median(np.asarray(sensed[a])[..., a - 1], 0), color="C0",
                        label="sensed at the wrist (median)")
      axes[1, c].set_ylabel(f"force along x{a} (N)")
      axes[1, c].set_xlabel("t (s)")
      axes[0, c].legend(fontsize=7)
      axes[1, c].legend(fontsize=7)
    self._save(fig, "fig7_perturbations.png")

  def heldout(self, times, demos, reference, executed):
    """Held-out demonstrations (H, T_demo, 10) beside their reproductions: references (H, T,
    9), executed paths (H, T, 3), at `times` (T,)."""
    self.store["heldout"] = (np.asarray(times), np.asarray(demos), np.asarray(reference),
                             np.asarray(executed))

  def _heldout(self):
    """heldout.png: each held-out demonstration, its reference and the executed path in the
    (x1, x3) plane, and the force norms of the demonstration and the reference over time."""
    times, demos, reference, executed = self.store["heldout"]
    i, j = PLANE
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for h, c in zip(range(len(demos)), plt.cm.tab10.colors * 10):
      lab = lambda text: text if h == 0 else None  # noqa: E731
      axes[0].plot(demos[h, :, 1 + i], demos[h, :, 1 + j], "--", color=c, label=lab("demo"))
      axes[0].plot(reference[h, :, i], reference[h, :, j], color=c, lw=1,
                   label=lab("reference"))
      axes[0].plot(executed[h, :, i], executed[h, :, j], ":", color=c, lw=2,
                   label=lab("executed"))
      axes[1].plot(demos[h, :, 0], np.linalg.norm(demos[h, :, 7:10], axis=-1), "--", color=c,
                   label=lab("demo |f|"))
      axes[1].plot(times, np.linalg.norm(reference[h, :, 6:9], axis=-1), color=c,
                   label=lab("reference |f|"))
    _plane(axes[0], "Held-out demonstrations and their reproductions")
    axes[1].set_xlabel("t (s)")
    axes[1].set_ylabel("force (N)")
    for ax in axes:
      ax.legend(fontsize=7)
    self._save(fig, "heldout.png")

  def tradeoff(self, points):
    """A sweep's trade-off (`evaluation.tradeoff_points`), drawn as tradeoff.png."""
    self.store["tradeoff"] = points

  def _tradeoff(self):
    """tradeoff.png: every grid point against the person's RMS force, with the tracking
    error and with the robot's RMS command; the Pareto front joined, failing points grey."""
    pts = self.store["tradeoff"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    order = np.argsort(pts["person"])
    front = order[pts["pareto"][order]]
    for ax, key, ylabel in ((axes[0], "tracking", "RMS tracking error (mm)"),
                            (axes[1], "robot", "robot's RMS command u (m/s²)")):
      fail = ~pts["ranked"]
      ax.scatter(pts["person"][fail], pts[key][fail], c="0.7", s=14, label="outside bounds")
      ok = pts["ranked"] & ~pts["pareto"]
      ax.scatter(pts["person"][ok], pts[key][ok], c="tab:blue", s=14, label="ranked")
      ax.plot(pts["person"][front], pts[key][front], "o-", c="tab:red", ms=4,
              label="Pareto front")
      ax.set_xlabel("person's RMS active force (N)")
      ax.set_ylabel(ylabel)
      ax.legend(fontsize=7)
    fig.suptitle("What R and K trade: the person's effort against precision and the robot's")
    self._save(fig, "tradeoff.png")

  def close(self):
    """Draws every figure that has data."""
    self.out_dir.mkdir(parents=True, exist_ok=True)
    for needed, draw in (("tpgmm", self._fig3), ("reference", self._fig4),
                         ("reproductions", self._fig5), ("gains", self._fig6),
                         ("perturbations", self._fig7), ("heldout", self._heldout),
                         ("tradeoff", self._tradeoff)):
      if self.store.get(needed):
        draw()
