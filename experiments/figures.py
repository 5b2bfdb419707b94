"""PNG plots of the paper's Figs. 3-7 (`--figures`), with matplotlib (the extra "figures").

`FigureRecorder` takes the same logging calls as `experiments.record.Recorder`, keeps the
arrays, and draws the figures when closed: fig3_frames.png, fig4_reference.png,
fig5_reproductions.png, fig6_gains.png, fig7_perturbations.png (those with data).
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

  def gains(self, times, stiffness, damping, force_gain):
    self.store["gains"] = (np.asarray(times), np.asarray(stiffness), np.asarray(damping),
                           np.asarray(force_gain))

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
    times, *gains = self.store["gains"]
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ax, g, title in zip(axes, gains, ("stiffness K^P (1/s^2)", "damping K^V (1/s)",
                                          "force gain K^F (1/kg)")):
      for a in range(3):
        ax.plot(times, g[:, a, a], label=AXES[a])
      ax.set_title(title)
      ax.set_xlabel("t (s)")
      ax.legend()
    fig.suptitle("Fig. 6: diagonals of the gain matrices")
    self._save(fig, "fig6_gains.png")

  def _fig7(self):
    perts = self.store["perturbations"]
    fig, axes = plt.subplots(2, len(perts), figsize=(5 * len(perts), 6), squeeze=False)
    for c, (name, times, dev, force) in enumerate(perts):
      for a in range(3):
        axes[0, c].plot(times, dev[:, a], label=AXES[a])
        axes[1, c].plot(times, force[:, a], label=AXES[a])
      axes[0, c].set_title(f"Fig. 7: {name}")
      axes[0, c].set_ylabel("deviation (m)")
      axes[1, c].set_ylabel("perturbation pulse (N)")
      axes[1, c].set_xlabel("t (s)")
      axes[0, c].legend()
    self._save(fig, "fig7_perturbations.png")

  def close(self):
    """Draws every figure that has data."""
    self.out_dir.mkdir(parents=True, exist_ok=True)
    for needed, draw in (("tpgmm", self._fig3), ("reference", self._fig4),
                         ("reproductions", self._fig5), ("gains", self._fig6),
                         ("perturbations", self._fig7)):
      if self.store.get(needed):
        draw()
