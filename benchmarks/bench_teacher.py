"""Which property of the demonstrations the paper's claims rest on: the paper checks per source
of the simulated teacher's variability (`sims.demos.Variability`), one source at a time.

For every (source, value) row, everything else at its default: S seeds, each with its own
N = 5 demonstrations of the paper's task (`sims.generate_demos`, WAM, 10 s) -> TP-GMM (EM,
`paper` config's K, reg, time-slice init) -> for M new start/target frame pairs (the
`paper` config's frame and yaw jitter around the demonstrations' mean frames): product, GMR,
Riccati gains (the `paper` config's control keys) -> the Fig. 6 figures on each pair; and, on
the first M7 pairs, closed-loop rollouts unpushed and pushed mid-task along x1 and along x3
(the `paper` config's perturbation) -> the Fig. 7 figure. Each cell is the median over the
S x M (Fig. 6) or S x M7 (Fig. 7) reproductions with its 95 % cluster-bootstrap interval
(seeds resampled) and the fraction of reproductions where the claim holds
(`experiments.paper_checks`, with its resolution floors).

    python benchmarks/bench_teacher.py                        # every row, 4 seeds
    python benchmarks/bench_teacher.py --rows default lateral=0.03 --seeds 0 1
    python benchmarks/bench_teacher.py --no-fig7              # Fig. 6 only (no rollouts)
    python benchmarks/bench_teacher.py --set control.coupling=full   # another controller

Every stage but the teacher's draws is the experiments' own (`experiments.pipeline`: the
env, EM, new frames, the Evaluator's gains through `tpgmm_jax.reproduce`), with the seed's
keys (`pipeline.keys`). Values were chosen from the task (Section VI-A; `sims.demos`
docstring), not tuned to the checks.
"""

from tpgmm_jax import runtime

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import argparse  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import sims  # noqa: E402
from experiments import config as config_lib, paper_checks as pc, pipeline  # noqa: E402
from sims import demos as demos_lib  # noqa: E402
from timing import Stopwatch, Table, device_line, say  # noqa: E402

# (row label, Variability fields); "default" is the shipped teacher.
ROWS = {
    "default": {},
    "approach_timing=0": {"approach_timing": 0.0},
    "approach_timing=0.5s": {"approach_timing": 0.5},
    "carry_timing=0": {"carry_timing": 0.0},
    "carry_timing=0.5s": {"carry_timing": 0.5},
    "release_timing=0": {"release_timing": 0.0},
    "release_timing=0.5s": {"release_timing": 0.5},
    "approach_distance=0.03m": {"approach_distance": 0.03},
    "approach_elevation=0 (level)": {"approach_elevation": 0.0},
    "retreat_elevation=0 (level)": {"retreat_elevation": 0.0},
    "both elevations=0 (level)": {"approach_elevation": 0.0, "retreat_elevation": 0.0},
    "grasp_offset=0.01m": {"grasp_offset": 0.01},
    "height=0.12m fixed": {"height": (0.12, 0.12)},
    "height=0.04-0.20m": {"height": (0.04, 0.20)},
    "lateral=0.01m": {"lateral": 0.01},
    "lateral=0.03m": {"lateral": 0.03},
    "partner_lag=0": {"partner_lag": (0.0, 0.0)},
    "partner_lag=-0.3-0.6s": {"partner_lag": (-0.3, 0.6)},
    "partner_height=0": {"partner_height": 0.0},
    "partner_height=0.03m": {"partner_height": 0.03},
    "partner_lateral=0.03m": {"partner_lateral": 0.03},
    # Not a single source: the two that moved the checks most, together (not tuned further).
    "level approach/retreat + lateral=0.01m": {"approach_elevation": 0.0,
                                               "retreat_elevation": 0.0, "lateral": 0.01},
}
N_DEMOS = 5


class Bench:
  """The experiment's pipeline stages (`experiments.pipeline`) for every row: the env, the EM
  fit, new frames, the Evaluator's gains chain (`tg.reproduce`); the rows differ only in the
  teacher's variability."""

  def __init__(self, config, seeds, frames, frames7, n_steps):
    self.config, self.seeds, self.m, self.m7 = config, seeds, frames, frames7
    self.env = pipeline.make_env(config)
    self.duration, self.n_steps = config.demos.duration, n_steps
    self.options = tuple(sorted(sims.FAST_COMPILE.items())) if (
        config.experiment.fast_compile) else ()

  def row(self, variability: dict, fig7: bool) -> dict:
    s, m, env, cfg = len(self.seeds), self.m, self.env, self.config
    v = demos_lib.Variability(**variability)
    gains, origins, rotations = [], [], []
    for seed in self.seeds:
      keys = pipeline.keys(seed)
      d = sims.generate_demos(env, keys["demos"], N_DEMOS, n_samples=self.n_steps,
                              duration=self.duration, variability=v,
                              compiler_options=dict(self.options) or None)
      if not bool(np.all(d.finite)):
        say(f"  seed {seed}: {int(np.sum(~np.asarray(d.finite)))} unstable demos")
      d = d.select(np.asarray(d.finite, bool))
      _, model, _, _ = pipeline.learn(cfg, d, keys["init"])
      fo, fr = pipeline.new_frames(keys["frames"], *d.frame_poses(), m,
                                   cfg.rollout.frame_jitter, cfg.rollout.angle_jitter,
                                   sm=env.sm)
      self.times = pipeline.control_times(d, cfg.rollout.control_dt)
      ev = pipeline.Evaluator.from_config(cfg, self.times, env)
      gains.append(pipeline.controllers(cfg, ev, model, fo[1:], fr[1:]).gains)
      origins.append(fo[1:]), rotations.append(fr[1:])
    g = jax.tree.map(lambda *x: jnp.stack(x), *gains)  # (S, M, ...)
    origins, rotations = np.stack(origins), np.stack(rotations)  # (S, M, 2, 3(, 3))
    figs = pc.stiffness_figures(self.times, np.asarray(g.stiffness))  # (S, M)
    groups = np.repeat(np.arange(s), m)
    out = pc.summarize({k: v.reshape(-1) for k, v in figs.items()}, groups)
    out["riccati_failed"] = int(np.sum(~np.asarray(g.converged)))
    if fig7:
      dev = self.pushes(g, origins, rotations)
      out |= pc.summarize({k: v.reshape(-1) for k, v in pc.deviation_figures(dev).items()},
                          np.repeat(np.arange(s), self.m7))
    return out

  def pushes(self, g, origins, rotations) -> dict:
    """Deviations (S, M7, T, 3) of the runs pushed along x1 and x3 from the unpushed run."""
    s, m7, pt, dur = len(self.seeds), self.m7, self.config.perturbation, self.duration
    sel = lambda a: a[:, :m7].reshape((s * m7,) + a.shape[2:])  # noqa: E731
    gs = jax.tree.map(lambda a: sel(np.asarray(a)), g.controller())
    o, rot = sel(origins), sel(rotations)
    heights = sims.human.reference_height(gs.reference, o[:, 0], o[:, 1])
    centre, half = pt.time * dur, 0.5 * pt.width
    lanes = []
    for force in ((0.0, 0.0, 0.0), (pt.magnitude, 0.0, 0.0), (0.0, 0.0, pt.magnitude)):
      lanes += [sims.make_human(dur, peak_height=float(h), pulses=[
          (centre - half, centre + half, force)]) for h in heights]
    humans = jax.tree.map(lambda *x: jnp.stack(x), *lanes)
    rep = lambda a: np.concatenate([a] * 3)  # noqa: E731
    gains = jax.tree.map(lambda a: jnp.asarray(rep(a), jnp.float32), gs)
    tasks = sims.Task(*(jnp.asarray(rep(x), jnp.float32) for x in (
        o[:, 0], rot[:, 0], o[:, 1], rot[:, 1])))
    res = sims.rollout_batch(self.env, gains, tasks, humans,
                             jax.random.split(jax.random.PRNGKey(0), 3 * s * m7),
                             compiler_options=dict(self.options))
    x = np.asarray(res.traj.x).reshape(3, s, m7, -1, 3)
    ok = np.asarray(res.metrics.finite).reshape(3, s, m7).all(0)
    dev = {1: x[1] - x[0], 3: x[2] - x[0]}
    for a in dev:
      dev[a] = np.where(ok[..., None, None], dev[a], np.nan)
    return dev


def _cell(c) -> str:
  lo, hi = c["ci"]
  return f"{c['median']:.2f} [{lo:.2f}, {hi:.2f}] {100 * c['fraction']:.0f}%"


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=list(ROWS))
  ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
  ap.add_argument("--frames", type=int, default=16, help="new frame pairs per seed (Fig. 6)")
  ap.add_argument("--frames7", type=int, default=4, help="of them, pushed (Fig. 7)")
  ap.add_argument("--n-steps", type=int, default=250, help="T samples per demonstration")
  ap.add_argument("--no-fig7", action="store_true", help="skip the rollouts")
  ap.add_argument("--set", nargs="*", default=[], help="overrides of the paper config "
                  "(section.key=value), e.g. control.coupling=full")
  args = ap.parse_args(argv)
  config, _ = config_lib.load("paper", tuple(args.set))
  bench = Bench(config, args.seeds, args.frames, min(args.frames7, args.frames), args.n_steps)
  names = list(pc.CLAIMS)[:3] + ([] if args.no_fig7 else list(pc.CLAIMS)[3:])
  say(device_line(f"seeds {args.seeds}, {args.frames} frame pairs each for Fig. 6, "
                  f"{bench.m7} pushed for Fig. 7; K = {config.model.n_components}, "
                  f"T = {args.n_steps}; overrides {args.set}; cell: median [95 % CI] "
                  "fraction holding"))
  table = Table(["teacher"] + names + ["wall s"])
  for row in args.rows:
    with Stopwatch() as sw:
      out = bench.row(ROWS[row], not args.no_fig7)
    cells = [_cell(out[n]) if n in out else "-" for n in names]
    note = f" ({out['riccati_failed']} CARE failed)" if out["riccati_failed"] else ""
    table.row(f"{row}{note}", *cells, f"{sw.s:.0f}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
