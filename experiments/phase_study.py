"""The phase study: time-driven against phase-driven (`control.phase = hsmm`) reproduction on
one config's frames and partners, at the partner's tempo 1, slow (0.7-0.75) and fast
(1.25-1.3), and with the target moved 10 cm at mid-carry.

`python -m experiments.phase_study paper --frames 8` writes `metrics.json` (per condition and
mode: unstable count, placement, the partner's effort, tracking, peak force, saturation; per
rollout: the phase against the partner's true progress), `phase.npz`, `phase.png` and
`phase.rrd` (the forward variable over time beside the time-driven baseline).
"""

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import sims
from experiments import frames as frames_lib
from experiments import pipeline, simulate
from experiments.phase import (check_reach, fit_hsmm, hold_last, horizon, moving_gains, online,
                               partners, progress_error, target_shift)
from sims import phase as sims_phase

CONDITIONS = {  # name -> rollout overrides
    "tempo_1": {"partner_tempo": (1.0, 1.0)},
    "slow": {"partner_tempo": (0.7, 0.75)},
    "fast": {"partner_tempo": (1.25, 1.3)},
    "target_moved": {"partner_tempo": (1.0, 1.0), "target_shift": (0.0, 0.1, 0.0)},
}


def summary(m: sims.Metrics) -> dict:
  """A batch's figures: unstable count, placement (mean, max, m), human effort (mean, N^2 s),
  tracking (mean, m), peak force (max, N), saturation (max)."""
  s = sims.summarize(m)
  return {k: s[k] for k in ("n", "n_not_finite", "n_valid", "mean_placement_error",
                            "max_placement_error", "mean_human_effort", "max_human_effort",
                            "mean_tracking_error", "max_tracking_error", "max_peak_force",
                            "max_saturation", "mean_robot_effort")}


def study(config, out_dir, conditions=None, n_frames=None) -> dict:
  """Runs CONDITIONS (or `conditions`) in both phase modes; writes metrics.json, phase.png,
  phase.rrd in out_dir; returns the metrics."""
  conditions = conditions or CONDITIONS
  if n_frames:
    config = dataclasses.replace(config, rollout=dataclasses.replace(config.rollout,
                                                                     n_rollouts=n_frames))
  ctx = pipeline.resolve(config)
  demos = pipeline.demonstrations(ctx)
  env = pipeline.adapt_env(config, ctx.env, demos)
  X, model, _, _ = pipeline.learn(config, demos, ctx.keys["init"])
  fr = frames_lib.frames(config, ctx.keys["frames"], demos, None, env)
  origins, rotations = pipeline.frame_poses(fr.A, fr.b, env.dim)
  times = pipeline.control_times(demos, config.rollout.control_dt)
  ev = pipeline.Evaluator.from_config(config, times, env)
  c = config.control
  cost = pipeline.cost_matrix(c.r, c.ratio, c.shape)
  dtype = env.dtype
  rep = pipeline.controllers(config, ev, model, cost=cost, frames=(fr.A, fr.b))
  n_new = len(origins) - 1
  duration = float(times[-1])
  heights = sims.human.reference_height(np.asarray(rep.gains.reference), origins[:, 0],
                                        origins[:, 1])
  base, _ = simulate.humans(config, env, ctx.keys["rollouts"], n_new, duration, heights)
  base = jax.tree.map(lambda v: v[:n_new], base)
  hsmm = fit_hsmm(model, X, demos, config.rollout.control_dt)
  a_new, b_new = np.asarray(fr.A)[1:], np.asarray(fr.b)[1:]
  keys = jax.random.split(jax.random.fold_in(ctx.keys["rollouts"], 7), n_new)
  tasks = pipeline.tasks(origins[1:], rotations[1:], dtype)
  d = env.dim
  slowest = min(min(o.get("partner_tempo", (1.0,))) for o in conditions.values())
  lanes_time, lanes_online, lanes_h, names = [], [], [], []
  for name, over in conditions.items():
    cfg = dataclasses.replace(config, rollout=dataclasses.replace(config.rollout, **over))
    h = partners(cfg, base, jax.random.fold_in(ctx.keys["rollouts"], 11))
    shift = target_shift(cfg, b_new, d)
    check_reach(env, origins[1:, 1], shift[:, 1, 1:1 + d], cfg.rollout.target_shift)
    g = (moving_gains(cfg, model, a_new, b_new, shift, jnp.asarray(cost, dtype), times, dtype)
         if cfg.rollout.target_shift else jax.tree.map(lambda v: v[1:], rep.gains))
    cfg_o = dataclasses.replace(cfg, rollout=dataclasses.replace(cfg.rollout,
                                                                 partner_tempo=(slowest, 1.0)))
    lanes_time.append(g.controller())
    lanes_online.append(online(cfg_o, hsmm, a_new, b_new, shift, cost, times, dtype))
    lanes_h.append(h)
    names.append(name)
  cat = lambda xs: jax.tree.map(lambda *v: jnp.concatenate(v), *xs)  # noqa: E731
  h_all = cat(lanes_h)
  n_t = horizon(times, base, h_all, config.rollout.control_dt)
  times = np.asarray(times[0]) + config.rollout.control_dt * np.arange(n_t)
  g_all = hold_last(cat(lanes_time), n_t)
  on_all = dataclasses.replace(lanes_online[0], model=cat([o.model for o in lanes_online]),
                               t0=cat([o.t0 for o in lanes_online]))
  m = len(names)
  task_all = jax.tree.map(lambda v: jnp.concatenate([v] * m), tasks)
  key_all = jnp.concatenate([keys] * m)
  t0 = time.perf_counter()
  res_t = jax.block_until_ready(sims.rollout_batch(env, g_all, task_all, h_all, key_all,
                                                   finite_gains=False))
  wall_t = time.perf_counter() - t0
  t0 = time.perf_counter()
  res_h = jax.block_until_ready(sims_phase.rollout_batch(env, g_all, task_all, h_all, key_all,
                                                         on_all))
  wall_h = time.perf_counter() - t0
  info = jax.tree.map(np.asarray, res_h.online.info)
  prog = progress_error(times, info.tau, h_all)
  out = {"config": {"robot": config.rollout.robot, "n_frames": n_new,
                    "hsmm_beta": c.hsmm_beta, "hsmm_bandwidth": c.hsmm_bandwidth,
                    "target_shift_time": config.rollout.target_shift_time,
                    "target_shift_duration": config.rollout.target_shift_duration,
                    "d_max": on_all.d_max},
         "hsmm": {"duration_mean_s": (np.asarray(hsmm.duration_mean) * config.rollout.control_dt
                                      ).tolist(),
                  "duration_slope_s_per_n": (np.asarray(hsmm.duration_slope)
                                             * config.rollout.control_dt).tolist(),
                  "duration_std_s": (np.asarray(hsmm.duration_std)
                                     * config.rollout.control_dt).tolist()},
         "wall_s": {"time": wall_t, "hsmm": wall_h}, "conditions": {}}
  tempo = np.asarray(h_all.tempo)
  for i, name in enumerate(names):
    sl = slice(i * n_new, (i + 1) * n_new)
    pick = lambda r: jax.tree.map(lambda v: np.asarray(v)[sl], r.metrics)  # noqa: E731
    mt, mh = pick(res_t), pick(res_h)
    out["conditions"][name] = {
        "tempo": tempo[sl].tolist(),
        "time": summary(mt), "hsmm": summary(mh),
        "per_rollout": {
            "placement_error_m": {"time": np.asarray(mt.placement_error).tolist(),
                                  "hsmm": np.asarray(mh.placement_error).tolist()},
            "human_effort": {"time": np.asarray(mt.human_effort).tolist(),
                             "hsmm": np.asarray(mh.human_effort).tolist()},
            "phase_rms_s": prog["rms_s"][sl].tolist(),
            "phase_at_release_s": prog["at_release_s"][sl].tolist(),
            "time_phase_rms_s": progress_error(times, np.broadcast_to(
                times, (n_new, len(times))), jax.tree.map(lambda v: v[sl], h_all))["rms_s"
                                                                                   ].tolist()}}
  ref = out["conditions"].get("tempo_1")
  if ref:
    for name, cnd in out["conditions"].items():
      cnd["hsmm_effort_over_tempo1"] = cnd["hsmm"]["mean_human_effort"] / ref["hsmm"][
          "mean_human_effort"]
      cnd["hsmm_effort_vs_time"] = 1.0 - cnd["hsmm"]["mean_human_effort"] / cnd["time"][
          "mean_human_effort"]
  out_dir = Path(out_dir)
  out_dir.mkdir(parents=True, exist_ok=True)
  (out_dir / "metrics.json").write_text(json.dumps(out, indent=1))
  np.savez(out_dir / "phase.npz", times=times, tau=info.tau, tau_hat=info.tau_hat,
           rho=info.rho, h=info.h, u=info.u, progress=prog["progress"], names=np.array(names),
           n_new=n_new, x_time=np.asarray(res_t.traj.x), x_hsmm=np.asarray(res_h.traj.x),
           f_time=np.asarray(res_t.traj.f_human), f_hsmm=np.asarray(res_h.traj.f_human),
           ref_time=np.asarray(g_all.reference), ref_hsmm=np.asarray(res_h.online.gains.reference))
  figure(out_dir / "phase.png", out_dir / "phase.npz")
  rerun_view(out_dir / "phase.rrd", out_dir / "phase.npz")
  return out


def figure(path, npz) -> None:
  """Per condition (first rollout): the phase (hsmm's tau, the time-driven t, the partner's
  true progress), the forward variable h over time, the partner's force (both modes)."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  z = np.load(npz)
  names, n = list(z["names"]), int(z["n_new"])
  t = z["times"]
  fig, ax = plt.subplots(3, len(names), figsize=(4.2 * len(names), 9), squeeze=False)
  for j, name in enumerate(names):
    i = j * n
    ax[0, j].plot(t, z["progress"][i], "k", lw=2, label="partner's progress")
    ax[0, j].plot(t, t, "C0--", label="time")
    ax[0, j].plot(t, z["tau"][i], "C1", label="hsmm tau")
    ax[0, j].set_title(name)
    ax[0, j].set_ylabel("demonstration time, s")
    ax[0, j].legend(fontsize=7)
    ax[1, j].imshow(z["h"][i].T, aspect="auto", origin="lower", extent=(t[0], t[-1], -0.5,
                                                                         z["h"].shape[-1] - .5))
    ax[1, j].set_ylabel("state (h)")
    ax[2, j].plot(t, np.linalg.norm(z["f_time"][i], axis=-1), "C0", label="time")
    ax[2, j].plot(t, np.linalg.norm(z["f_hsmm"][i], axis=-1), "C1", label="hsmm")
    ax[2, j].set_ylabel("|partner force|, N")
    ax[2, j].set_xlabel("t, s")
    ax[2, j].legend(fontsize=7)
  fig.tight_layout()
  fig.savefig(path, dpi=90)
  plt.close(fig)


def rerun_view(path, npz) -> None:
  """A Rerun recording: per condition and rollout, plots/phase/<cond>/<i>/{tau, time,
  progress, rho}, the forward variable h/<state>, the partner's force |f_h| in both modes."""
  try:
    import rerun as rr
  except ImportError:
    return
  z = np.load(npz)
  names, n = list(z["names"]), int(z["n_new"])
  t = z["times"]
  rr.init("tpgmm_jax_phase", spawn=False)
  rr.save(str(path))
  idx = [rr.TimeColumn("time", duration=t)]
  for j, name in enumerate(names):
    for k in range(min(n, 2)):
      i = j * n + k
      base = f"plots/phase/{name}/{k}"
      series = {"tau_hsmm": z["tau"][i], "time": t, "progress": z["progress"][i],
                "rho": z["rho"][i], "force_time": np.linalg.norm(z["f_time"][i], axis=-1),
                "force_hsmm": np.linalg.norm(z["f_hsmm"][i], axis=-1)}
      for s, v in series.items():
        rr.send_columns(f"{base}/{s}", indexes=idx, columns=rr.Scalars.columns(scalars=v))
      for q in range(z["h"].shape[-1]):
        rr.send_columns(f"{base}/h/{q}", indexes=idx,
                        columns=rr.Scalars.columns(scalars=z["h"][i, :, q]))


def main(argv=None) -> None:
  import argparse
  from experiments import config as config_lib
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("config", help="config name or .toml (e.g. paper)")
  p.add_argument("--out", default="runs/phase")
  p.add_argument("--frames", type=int, default=0, help="new frame sets (0: the config's)")
  p.add_argument("--only", default="", help="comma-separated conditions")
  p.add_argument("--set", action="append", default=[], help="section.key=value")
  a = p.parse_args(argv)
  config, _ = config_lib.load(a.config, tuple(a.set))
  conds = {k: CONDITIONS[k] for k in a.only.split(",")} if a.only else None
  out = study(config, a.out, conds, a.frames or None)
  for name, cnd in out["conditions"].items():
    for mode in ("time", "hsmm"):
      s = cnd[mode]
      print(f"{name:13s} {mode:5s} unstable {s['n_not_finite']}/{s['n']} placement mean "
            f"{100 * s['mean_placement_error']:.2f} max {100 * s['max_placement_error']:.2f} cm "
            f"effort {s['mean_human_effort']:.1f} tracking {1000 * s['mean_tracking_error']:.2f}"
            f" mm peak {s['max_peak_force']:.1f} N sat {s['max_saturation']:.3f}")
    print(f"{'':13s} phase rms {np.mean(cnd['per_rollout']['phase_rms_s']):.3f} s "
          f"(time {np.mean(cnd['per_rollout']['time_phase_rms_s']):.3f} s)")
  print("wall", out["wall_s"])


if __name__ == "__main__":
  from tpgmm_jax import runtime
  runtime.setup()
  main()
