"""Rerun logging: the only module that imports `rerun`, and only when a `Recorder` is made.

Experiments compute first and log after (a separate stage), with numpy arrays. Entities:

  world/demos/demo_<i>               demonstrations (Fig. 3, world view), LineStrips3D
  world/demos/frames                 their start/target frames, Arrows3D
  frames/<start|target>/demos, gaussians  demonstrations and TP-GMM ellipsoids seen from
                                     the start / target frame (Fig. 3)
  world/<name>/gaussians, reference  product of Gaussians and GMR path for new frames (Fig. 5)
  world/<name>/executed              the robot's executed paths (sample of rollouts)
  world/heldout/demo_<h>/...         a held-out demonstration, its reference and executed path
  plots/heldout/demo_<h>/force       its force norm beside the reference's
  world/robot/links/<body>, skeleton robot links from the simulation (MJX xpos / xquat)
  plots/reference/<block>/<axis>     GMR mean and +-2 sigma band over time (Fig. 4)
  plots/gains/<gain>                 diagonals of K^P, K^V, K^F over time (Fig. 6)
  plots/perturbation/<push>/...      deviation under a perturbation pulse, and the pulse (N)
                                     (Fig. 7)
  plots/rollouts/<quantity>          mean and 5-95 % band over all rollouts
  stats/<metric>                     histogram of a per-rollout metric over all rollouts
  tradeoff/{precision,effort}/...    a sweep's points and Pareto front (person's RMS force
                                     against tracking, mm, and against the robot's RMS u)

A d-D robot's arrays are logged in the world's 3-D (`World`: the planar robot's plane is
the x-z plane). Time series go in bulk with `send_columns` on the `time` timeline (seconds); static geometry
with one `log` each. MuJoCo quaternions (wxyz) are converted to Rerun's (xyzw).
"""

import socket
import urllib.parse
from pathlib import Path

import numpy as np

from experiments.world import (World, ellipsoids, rotation_matrix,  # noqa: F401
                               rotation_to_quat_xyzw, wxyz_to_xyzw)

CONNECT_SCHEMES = ("rerun", "rerun+http", "rerun+https")
CONNECT_TIMEOUT_S = 3.0  # the wait for a --connect viewer before the run goes on without it
FLUSH_TIMEOUT_S = 10.0  # the most `close` waits for a stream to drain

AXES = ("x1", "x2", "x3")
BLOCKS = ("position", "velocity", "force")
_PALETTE = np.array([[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40],
                     [148, 103, 189], [140, 86, 75], [227, 119, 194], [127, 127, 127],
                     [188, 189, 34], [23, 190, 207]], np.uint8)


FRAME_NAMES = ("start", "target")  # the task frames j = 0, 1 (Section VI-A)


def frame_name(j: int) -> str:
  """The name of task frame j: start, target (then frame_<j>)."""
  return FRAME_NAMES[j] if j < len(FRAME_NAMES) else f"frame_{j}"


def colors(n: int) -> np.ndarray:
  """(n, 3) uint8 colors, cycling a qualitative palette."""
  return _PALETTE[np.arange(n) % len(_PALETTE)]


def parse_url(url: str) -> tuple[str, int]:
  """(host, port) of a Rerun viewer's URL (`rerun+http://127.0.0.1:9876/proxy`).

  Raises:
    ValueError: not such a URL (one line, naming what is wrong).
  """
  u = urllib.parse.urlsplit(url)
  if u.scheme not in CONNECT_SCHEMES:
    raise ValueError(f"expected a URL like rerun+http://127.0.0.1:9876/proxy (scheme "
                     f"{' | '.join(CONNECT_SCHEMES)}), got {url!r}")
  try:
    port = u.port
  except ValueError:
    port = None
  if not u.hostname or port is None:
    raise ValueError(f"expected a host and a port, as in rerun+http://127.0.0.1:9876/proxy, "
                     f"got {url!r}")
  return u.hostname, port


def reachable(host: str, port: int, timeout: float = CONNECT_TIMEOUT_S) -> bool:
  """Whether something accepts a TCP connection at host:port within `timeout` s."""
  try:
    with socket.create_connection((host, port), timeout=timeout):
      return True
  except OSError:
    return False


class Tee:
  """Fans each logging call out to several sinks (the Rerun `Recorder`, the figure writer).

  A sink lacking a method is skipped for it; with no sinks every call does nothing, so an
  experiment logs unconditionally and checks `active` only to skip preparing costly data.
  """

  def __init__(self, sinks=()):
    self.sinks = list(sinks)

  @property
  def active(self) -> bool:
    return bool(self.sinks)

  def __getattr__(self, name):
    if name.startswith("__"):
      raise AttributeError(name)
    methods = [getattr(s, name) for s in self.sinks if hasattr(s, name)]

    def call(*args, **kwargs):
      for method in methods:
        method(*args, **kwargs)
    return call


class Recorder:
  """Logs an experiment to a Rerun recording stream (file, spawned viewer or gRPC URL).

  Args:
    app_id: Rerun application id.
    recording_id: stable id (derived from the config) so reruns of a seed line up.
    path: `.rrd` file to save to (used when neither `spawn` nor `connect` is set).
    spawn: start a viewer and stream to it.
    connect: gRPC URL of a running viewer to stream to.
  """

  def __init__(self, app_id: str, recording_id: str, path: Path | None = None,
               spawn: bool = False, connect: str | None = None):
    import rerun as rr  # lazy: an optional dependency, only for recordings (conftest)
    import rerun.blueprint as rrb

    self.rr, self.rrb = rr, rrb
    self.rec = rr.RecordingStream(app_id, recording_id=recording_id)
    self.path = None
    if spawn:
      self.rec.spawn()
    elif connect:
      self.rec.connect_grpc(connect)
    else:
      self.path = Path(path)
      self.rec.save(self.path)
    self.n_frames = 0
    self.views: set[str] = set()

  # -- helpers ---------------------------------------------------------------------------------

  def _series(self, entity: str, times: np.ndarray, values: np.ndarray, names) -> None:
    """Values (T, S): S named series on one entity, in bulk."""
    rr = self.rr
    values = np.asarray(values, np.float64).reshape(len(times), -1)
    self.rec.log(entity, rr.SeriesLines(names=list(names)), static=True)
    self.rec.send_columns(
        entity, indexes=[rr.TimeColumn("time", duration=np.asarray(times, np.float64))],
        columns=rr.Scalars.columns(scalars=values.reshape(-1)).partition(
            [values.shape[1]] * len(times)))

  def _strips(self, entity: str, strips, color=None, radius: float = 0.003) -> None:
    self.rec.log(entity, self.rr.LineStrips3D([np.asarray(s, np.float64) for s in strips],
                                              colors=color, radii=radius), static=True)

  def _ellipsoids(self, entity: str, means: np.ndarray, covs: np.ndarray) -> None:
    """Gaussians (K, 3), (K, 3, 3) as their 2-sigma ellipsoids, one color per component."""
    c, h, q = ellipsoids(means, covs)
    self.rec.log(entity, self.rr.Ellipsoids3D(
        centers=c, half_sizes=h, quaternions=q, colors=colors(len(c)),
        fill_mode=self.rr.components.FillMode.TransparentFillMajorWireframe), static=True)

  # -- what experiments log --------------------------------------------------------------------

  def demos(self, data: np.ndarray, origins: np.ndarray, rotations: np.ndarray) -> None:
    """Demonstrations (N, T, D) in the world and their frames: origins (N, P, 3), (N, P, 3, 3)."""
    pos = data[..., 1:4]
    for i, c in enumerate(colors(len(data))):
      self._strips(f"world/demos/demo_{i}", [pos[i]], color=c)
    o = np.repeat(origins.reshape(-1, 3), 3, axis=0)
    v = 0.05 * np.swapaxes(rotations.reshape(-1, 3, 3), 1, 2).reshape(-1, 3)
    self.rec.log("world/demos/frames", self.rr.Arrows3D(
        origins=o, vectors=v, colors=np.tile(np.eye(3, dtype=np.uint8) * 255, (len(o) // 3, 1))),
        static=True)
    self.views.add("world")

  def tpgmm(self, local: np.ndarray, means: np.ndarray, covs: np.ndarray) -> None:
    """Demos seen from each frame, local (N, T, P, D), and TP-GMM means (K, P, D), covs."""
    self.n_frames = local.shape[2]
    for j in range(self.n_frames):
      name = frame_name(j)
      self._strips(f"frames/{name}/demos", local[:, :, j, 1:4], radius=0.002)
      self._ellipsoids(f"frames/{name}/gaussians", means[:, j, 1:4], covs[:, j, 1:4, 1:4])

  def reproduction(self, name: str, means: np.ndarray, covs: np.ndarray,
                   reference: np.ndarray) -> None:
    """Product Gaussians for new frames, means (K, D), covs (K, D, D), GMR path (T, n)."""
    self._ellipsoids(f"world/{name}/gaussians", means[:, 1:4], covs[:, 1:4, 1:4])
    self._strips(f"world/{name}/reference", [reference[:, :3]], color=[0, 0, 0], radius=0.004)

  def reference(self, times: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> None:
    """GMR mean (T, n) and covariance (T, n, n) as curves with a +-2 sigma band (Fig. 4)."""
    sd = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
    for k, block in enumerate(BLOCKS):
      for a, axis in enumerate(AXES):
        i = 3 * k + a
        vals = np.stack([mean[:, i], mean[:, i] - 2 * sd[:, i], mean[:, i] + 2 * sd[:, i]], 1)
        self._series(f"plots/reference/{block}/{axis}", times, vals,
                     ["mean", "-2 sigma", "+2 sigma"])
    self.views.add("reference")

  def gains(self, times: np.ndarray, stiffness, damping, force_gain, batch=None) -> None:
    """Diagonals of K^P, K^V, K^F, each (T, 3, 3), over time (Fig. 6); with `batch` (the
    three gains of every reproduction, (B, T, 3, 3)) also their min-max envelope per axis."""
    for name, g in (("stiffness", stiffness), ("damping", damping), ("force_gain", force_gain)):
      self._series(f"plots/gains/{name}", times, np.diagonal(g, axis1=1, axis2=2), AXES)
    if batch is not None:
      for name, g in zip(("stiffness", "damping", "force_gain"), batch):
        diag = np.diagonal(np.asarray(g, np.float64), axis1=-2, axis2=-1)
        for a, axis in enumerate(AXES):
          self._series(f"plots/gains/{name}_envelope/{axis}", times,
                       np.stack([diag[..., a].min(0), diag[..., a].max(0)], 1), ["min", "max"])
    self.views.add("gains")

  def rollouts(self, name: str, times: np.ndarray, positions: np.ndarray,
               metrics: dict[str, np.ndarray], per_step: dict[str, np.ndarray],
               n_sample: int) -> None:
    """B rollouts: executed positions (B, T, 3) of the first `n_sample`; per-step quantities
    (B, T) as a mean and 5-95 % band; per-rollout metrics (B,) as histograms."""
    if n_sample:
      self._strips(f"world/{name}/executed", positions[:n_sample], color=[214, 39, 40])
    for key, value in per_step.items():
      v = np.asarray(value, np.float64)
      stats = np.stack([v.mean(0), np.percentile(v, 5, 0), np.percentile(v, 95, 0)], 1)
      self._series(f"plots/rollouts/{key}", times, stats, ["mean", "p05", "p95"])
    for key, value in metrics.items():
      v = np.asarray(value, np.float64).reshape(-1)
      v = v[np.isfinite(v)]
      if v.size:
        counts, edges = np.histogram(v, bins=min(30, max(v.size // 2, 1)))
        self.rec.log(f"stats/{name}/{key}", self.rr.BarChart(
            counts.astype(np.float64), abscissa=0.5 * (edges[1:] + edges[:-1])), static=True)
        self.views.add("stats")
    self.views.add("rollouts")

  def perturbation(self, name: str, times: np.ndarray, deviation: np.ndarray,
                   force: np.ndarray, positions: np.ndarray | None = None) -> None:
    """A perturbed run: deviation from the unperturbed run (T, 3), the pulse applied (T, 3)."""
    self._series(f"plots/perturbation/{name}/deviation", times, deviation, AXES)
    self._series(f"plots/perturbation/{name}/force", times, force, AXES)
    if positions is not None:
      self._strips(f"world/perturbation/{name}", [positions], color=[148, 103, 189])
    self.views.add("perturbation")

  def pushes(self, times: np.ndarray, deviations: dict, sensed: dict, pulses: dict) -> None:
    """Fig. 7 over reproductions: per pushed axis a, the deviation along the push (R, T, d)
    [..., a - 1] in mm as a median with its min-max band, the sensed force along it (N)."""
    for a, dev in deviations.items():
      along = 1e3 * np.asarray(dev, np.float64)[..., a - 1]
      band = np.stack([np.median(along, 0), along.min(0), along.max(0)], 1)
      self._series(f"plots/perturbation/push_x{a}/along_push_mm", times, band,
                   ["median", "min", "max"])
      if sensed and a in sensed:
        f = np.asarray(sensed[a], np.float64)[..., a - 1]
        self._series(f"plots/perturbation/push_x{a}/sensed_along_push", times,
                     np.stack([np.median(f, 0), np.asarray(pulses[a])[:, a - 1]], 1),
                     ["sensed (median)", "applied"])
    self.views.add("perturbation")

  def compliance(self, times: np.ndarray, positions: np.ndarray, stiffness: np.ndarray,
                 felt_mass: np.ndarray, sensed: np.ndarray, partner: np.ndarray,
                 every: float = 0.25) -> None:
    """The nominal reproduction's compliance: stiffness ellipsoids along the executed path
    (T, 3) every `every` s (semi-axes along K^P's eigenvectors, 3 cm at the run's largest
    eigenvalue, so a compliant direction is a short axis), the felt mass 1 / (1 - K^F_ii)
    (T, 3) and the sensed wrist force beside the partner's (T, 3) over time."""
    t = np.asarray(times, np.float64)
    step = max(1, int(round(every / max(t[1] - t[0], 1e-9)))) if len(t) > 1 else 1
    k = np.asarray(stiffness, np.float64)[::step]
    vals, vecs = np.linalg.eigh(0.5 * (k + np.swapaxes(k, -1, -2)))
    scale = 0.03 / max(float(vals.max()), 1e-12)
    quats = rotation_to_quat_xyzw(vecs * np.sign(np.linalg.det(vecs))[:, None, None])
    self.rec.log("world/nominal/stiffness", self.rr.Ellipsoids3D(
        centers=np.asarray(positions, np.float64)[::step], half_sizes=scale * np.clip(vals, 0, None),
        quaternions=quats, colors=[31, 119, 180],
        fill_mode=self.rr.components.FillMode.MajorWireframe), static=True)
    self._series("plots/compliance/felt_mass", times, np.minimum(felt_mass, 1e3), AXES)
    for a, axis in enumerate(AXES):
      self._series(f"plots/compliance/force/{axis}", times,
                   np.stack([sensed[:, a], partner[:, a]], 1), ["sensed (wrist)", "partner"])
    self.views.add("compliance")

  def _geoms(self, entity: str, geoms: list[dict]) -> None:
    """Static link geometry in the body frame (MuJoCo sizes, positions, wxyz quaternions)."""
    rr = self.rr
    for i, g in enumerate(geoms):
      quat = wxyz_to_xyzw(g["quat"])
      color = (np.clip(g["rgba"][:3], 0, 1) * 255).astype(np.uint8)
      path = f"{entity}/geom_{i}"
      if g["type"] in ("capsule", "cylinder"):  # MuJoCo: centred, half-length size[1] on z
        rot = rotation_matrix(quat)
        start = g["pos"] - rot[:, 2] * g["size"][1]
        self.rec.log(path, rr.Capsules3D(lengths=[2 * g["size"][1]], radii=[g["size"][0]],
                                         translations=[start], quaternions=[quat],
                                         colors=[color]), static=True)
      elif g["type"] == "sphere":
        self.rec.log(path, rr.Ellipsoids3D(centers=[g["pos"]], half_sizes=[[g["size"][0]] * 3],
                                           colors=[color]), static=True)
      elif g["type"] == "box":
        self.rec.log(path, rr.Boxes3D(centers=[g["pos"]], half_sizes=[g["size"]],
                                      quaternions=[quat], colors=[color]), static=True)

  def robot(self, times: np.ndarray, names, xpos: np.ndarray, xquat_wxyz: np.ndarray,
            geoms: dict | None = None) -> None:
    """Body poses from the simulation: positions (T, NB, 3), MuJoCo quaternions (T, NB, 4);
    `geoms`: body name -> its geoms (see `experiments.simulate.link_geoms`)."""
    rr = self.rr
    index = [rr.TimeColumn("time", duration=np.asarray(times, np.float64))]
    quat = wxyz_to_xyzw(xquat_wxyz)
    for b, body in enumerate(names):
      entity = f"world/robot/links/{body}"
      self.rec.log(entity, rr.TransformAxes3D(0.05), static=True)
      self._geoms(entity, (geoms or {}).get(body, []))
      self.rec.send_columns(entity, indexes=index, columns=rr.Transform3D.columns(
          translation=xpos[:, b], quaternion=quat[:, b]))
    self.rec.send_columns("world/robot/skeleton", indexes=index, columns=rr.LineStrips3D.columns(
        strips=[p for p in np.asarray(xpos, np.float64)]))
    self.rec.log("world/robot/skeleton", rr.LineStrips3D([], radii=0.02, colors=[90, 90, 90]),
                 static=True)

  def heldout(self, times: np.ndarray, demos: np.ndarray, reference: np.ndarray,
              executed: np.ndarray) -> None:
    """Held-out demonstrations (H, T_demo, 10) in the world beside their references (H, T,
    9) and executed paths (H, T, 3); the force norms over time."""
    for h, c in enumerate(colors(len(demos))):
      self._strips(f"world/heldout/demo_{h}/demo", [demos[h, :, 1:4]], color=c)
      self._strips(f"world/heldout/demo_{h}/reference", [reference[h, :, :3]], color=[0, 0, 0])
      self._strips(f"world/heldout/demo_{h}/executed", [executed[h]], color=[214, 39, 40])
      f = np.interp(times, demos[h, :, 0], np.linalg.norm(demos[h, :, 7:10], axis=-1))
      self._series(f"plots/heldout/demo_{h}/force", times,
                   np.stack([f, np.linalg.norm(reference[h, :, 6:9], axis=-1)], 1),
                   ["demo |f|", "reference |f|"])
    self.views.add("heldout")

  def tradeoff(self, points: dict) -> None:
    """A sweep's trade-off (`evaluation.tradeoff_points`): each grid point against the
    person's RMS force, once with the tracking error (mm) and once with the robot's RMS
    command; the Pareto front red and joined, other ranked points blue, failing ones grey."""
    rr = self.rr
    color = np.where(points["pareto"][:, None], [[214, 39, 40]],
                     np.where(points["ranked"][:, None], [[31, 119, 180]], [[160, 160, 160]]))
    order = np.argsort(points["person"])
    front = order[points["pareto"][order]]
    for view, y in (("precision", points["tracking"]), ("effort", points["robot"])):
      xy = np.stack([points["person"], y], axis=1)
      self.rec.log(f"tradeoff/{view}/points", rr.Points2D(
          xy, colors=color, radii=0.01, labels=points["label"]), static=True)
      self.rec.log(f"tradeoff/{view}/front", rr.LineStrips2D(
          [xy[front]], colors=[214, 39, 40], radii=0.003), static=True)
    self.views.add("tradeoff")

  def text(self, entity: str, body: str) -> None:
    """A markdown document (e.g. the metrics summary)."""
    self.rec.log(entity, self.rr.TextDocument(body, media_type="text/markdown"), static=True)

  # -- finish ----------------------------------------------------------------------------------

  def blueprint(self):
    """Views for what was logged: the world, each frame, the plots of Figs. 4, 6, 7."""
    rrb = self.rrb
    spatial = [rrb.Spatial3DView(origin="world", name="Task (Figs. 3, 5)")]
    frames = [rrb.Spatial3DView(origin=f"frames/{frame_name(j)}",
                                name=f"{frame_name(j).capitalize()} frame (Fig. 3)")
              for j in range(self.n_frames)]
    plots = [rrb.TimeSeriesView(origin=f"plots/{key}", name=title) for key, title in (
        ("reference", "GMR reference (Fig. 4)"), ("gains", "Gain diagonals (Fig. 6)"),
        ("perturbation", "Perturbations (Fig. 7)"),
        ("compliance", "Compliance: felt mass, forces"), ("rollouts", "Rollouts"),
        ("heldout", "Held-out demonstrations"))
        if key in self.views]
    if "stats" in self.views:
      plots.append(rrb.BarChartView(origin="stats", name="Metric histograms"))
    if "tradeoff" in self.views:
      plots += [rrb.Spatial2DView(origin="tradeoff/precision",
                                  name="Trade-off: person's RMS force (N) vs tracking (mm)"),
                rrb.Spatial2DView(origin="tradeoff/effort",
                                  name="Trade-off: person's vs robot's RMS effort")]
    left = rrb.Vertical(spatial[0], rrb.Horizontal(*frames)) if frames else spatial[0]
    return rrb.Blueprint(rrb.Horizontal(left, rrb.Tabs(*plots) if plots else rrb.Vertical(),
                                        column_shares=[3, 2]), collapse_panels=False)

  def close(self) -> None:
    """Sends the blueprint and flushes the stream (the file is complete afterwards); waits
    at most `FLUSH_TIMEOUT_S` for a streamed viewer."""
    self.rec.send_blueprint(self.blueprint())
    self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
    self.rec.disconnect()
