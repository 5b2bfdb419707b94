"""Phase-driven reproduction in the experiments: `control.phase`, the partner's
tempo and pauses (`rollout.partner_tempo`, `rollout.partner_pause`) and a target that moves
during the carry (`rollout.target_shift`, `target_shift_time`, `target_shift_duration`).

  fit_hsmm(model, X, demos, control_dt)   the TP-HSMM of the learned TP-GMM: its states are
                                          the components; transitions and durations from
                                          the demonstrations' most responsible states
                                          (`tpgmm_jax.hsmm_fit.estimate_semi_markov`), the
                                          durations adapting to the force along the carrying
                                          direction, in control steps
  online(config, hsmm, A, b, b_shift, ...) the per-lane `sims.phase.Online` controllers
  moving_gains(...)                       time-driven gains for frames that move (the product
                                          per control step)
  partners(config, humans, key)           the partners at their drawn tempo, pause and with
                                          the target's move
  report(...)                             per rollout: the phase estimate against the
                                          partner's true progress

`python -m experiments.phase` runs the issue's comparison (time against hsmm, partners at
tempo 1, slow and fast, and the target moved at mid-carry) on one config's frames and
partners and writes `metrics.json`, `phase.png` and `phase.rrd` (the forward variable over
time beside the time-driven baseline).
"""

import jax
import jax.numpy as jnp
import numpy as np

import sims
import tpgmm_jax as tg
from sims import phase as sims_phase
from tpgmm_jax import online as online_lib
from tpgmm_jax.hsmm import TPHSMM
from tpgmm_jax.hsmm_fit import estimate_semi_markov, state_sequences
from tpgmm_jax.reproduction import reference_floor

DURATION_REG = 1.0  # steps^2 of the demonstrations' sampling, added to each duration variance
SLOPE_REG = 1.0  # N^2 ridge on the duration slope's denominator


def carry_axis(b, d: int) -> np.ndarray:
  """(..., d) unit vectors start -> target of frames b (..., P, D) (positions dims 1..d)."""
  v = np.asarray(b)[..., 1, 1:1 + d] - np.asarray(b)[..., 0, 1:1 + d]
  return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


def fit_hsmm(model: tg.TPGMM, X, demos, control_dt: float) -> TPHSMM:
  """The TP-HSMM of `model` (module docstring); durations in control steps.

  u, the adaptive durations' input, is the sensed force along the carrying direction (N).
  """
  data = np.asarray(demos.data)
  d = (data.shape[-1] - 1) // 3
  states = state_sequences(model, X)
  axis = carry_axis(np.asarray(demos.b), d)
  if axis.ndim == 3:  # frames over time: take the first step's
    axis = axis[:, 0]
  u = np.einsum("ntk,nk->nt", data[..., 1 + 2 * d:1 + 3 * d], axis)
  dtype = model.means.dtype
  init, trans, mean, slope, std = estimate_semi_markov(
      states, int(model.means.shape[0]), jnp.asarray(u, dtype), duration_reg=DURATION_REG,
      slope_reg=SLOPE_REG)
  ratio = float(np.mean(np.diff(data[:, :, 0], axis=1))) / control_dt
  return TPHSMM(model, init, trans, mean * ratio, slope * ratio, std * ratio)


def d_max(hsmm: TPHSMM, slowest: float) -> int:
  """Control steps a state may last: its mean at the slowest tempo plus 4 std, twice over
  (a pause), at least 10."""
  m = np.asarray(hsmm.duration_mean) / max(slowest, 0.1) + 4 * np.asarray(hsmm.duration_std)
  return int(max(10, np.ceil(2.0 * m.max())))


def target_shift(config, b, d: int) -> np.ndarray:
  """(B, P, D) the frames' move: `rollout.target_shift` on the target frame's origin (frame
  1); zeros when none."""
  out = np.zeros(np.shape(b))
  shift = config.rollout.target_shift
  if shift:
    out[:, 1, 1:1 + d] = np.asarray(shift, np.float64)[:d]
  return out


def gain_options(config) -> tuple:
  c = config.control
  return (("cov_floor", tuple(float(x) for x in c.cov_floor)), ("coupling", c.coupling),
          ("force_gain_bound", float(c.force_gain_bound)), ("feedforward", bool(c.feedforward)))


def online(config, hsmm: TPHSMM, a, b, b_shift, cost, times, dtype) -> sims_phase.Online:
  """B phase-driven controllers for frames A (B, P, D, D), b (B, P, D) moving by b_shift."""
  ro, c = config.rollout, config.control
  n = a.shape[0]
  d = (a.shape[-1] - 1) // 3
  f = lambda v: jnp.asarray(v, dtype)  # noqa: E731
  rep = lambda v: jnp.broadcast_to(f(v), (n,) + np.shape(v))  # noqa: E731
  hs = jax.tree.map(lambda v: rep(v), hsmm)
  dt = ro.control_dt
  pm = online_lib.PhaseModel(
      hsmm=hs, a=f(a), b=f(b), b_shift=f(b_shift),
      shift_time=rep(ro.target_shift_time), shift_duration=rep(ro.target_shift_duration),
      onset=rep(online_lib.state_onsets(hsmm, dt)), axis=f(carry_axis(b, d)), r=rep(cost),
      beta=rep(c.hsmm_beta), dt=rep(dt), omega=rep(c.hsmm_bandwidth), rho_max=rep(2.0))
  tempo = ro.partner_tempo or (1.0, 1.0)
  return sims_phase.Online(model=pm, t0=rep(float(times[0])),
                           d_max=d_max(hsmm, min(tempo)), obs_dims=tuple(range(1, 1 + 3 * d)),
                           gain_options=gain_options(config))


def moving_gains(config, model: tg.TPGMM, a, b, b_shift, cost, times, dtype):
  """Time-driven gains (B, T leading) for frames that move by b_shift (B, P, D) at
  `rollout.target_shift_time` (`tpgmm_jax.online.moving_time_reference`)."""
  ro, c = config.rollout, config.control
  t = jnp.asarray(times, dtype)
  dt = jnp.asarray(ro.control_dt, dtype)
  floor = reference_floor(tuple(c.cov_floor))

  def one(a1, b1, s1):
    b_t = jax.vmap(lambda tt: online_lib.frames_at(b1, s1, tt, ro.target_shift_time,
                                                   ro.target_shift_duration))(t)
    ref = online_lib.moving_time_reference(model, a1, b_t, t, dt, floor)
    return tg.impedance_gains(ref.state, ref.covariance, cost, dt=dt, reference_rate=ref.rate,
                              mode=c.horizon, **dict(gain_options(config)))

  return jax.jit(jax.vmap(one))(jnp.asarray(a, dtype), jnp.asarray(b, dtype),
                                jnp.asarray(b_shift, dtype))


def partners(config, humans: sims.HumanParams, key, carry_mid=None) -> sims.HumanParams:
  """`humans` (B leading) at tempos drawn uniformly in `rollout.partner_tempo` (per rollout),
  pausing `rollout.partner_pause` s (drawn likewise) at the middle of their carry, and seeing
  the target move (`rollout.target_shift*`)."""
  ro = config.rollout
  n = humans.tempo.shape[0]
  dtype = humans.tempo.dtype
  k1, k2 = jax.random.split(key)
  lo, hi = ro.partner_tempo or (1.0, 1.0)
  tempo = jax.random.uniform(k1, (n,), dtype, lo, hi)
  plo, phi = ro.partner_pause or (0.0, 0.0)
  pause = jax.random.uniform(k2, (n,), dtype, plo, phi)
  mid = 0.5 * (humans.path_start + humans.path_end) if carry_mid is None else carry_mid
  h = sims.human.with_tempo(humans, tempo, pause_start=humans.path_start + (mid - humans.path_start)
                            / tempo, pause_length=pause)
  if ro.target_shift:
    d = humans.goal_shift.shape[-1]
    h = sims.human.with_target_shift(h, np.asarray(ro.target_shift)[:d], ro.target_shift_time,
                                     ro.target_shift_duration)
  return h


def progress_error(times, tau, human: sims.HumanParams, window=None) -> dict:
  """Per rollout (B,): the phase estimate tau (B, T) against the partner's true progress
  (`sims.human.progress`) while the partner holds the object: RMS and largest |tau - p| (s),
  and the final lag (s, at the release)."""
  t = np.asarray(times)
  prog = np.asarray(jax.vmap(lambda h: jax.vmap(lambda s: sims.human.progress(h, s))(
      jnp.asarray(t, human.tempo.dtype)))(human))
  held = (t[None] >= np.asarray(human.grasp_time)[:, None]) & (
      t[None] <= np.asarray(human.release_time)[:, None])
  err = np.where(held, np.asarray(tau) - prog, 0.0)
  cnt = np.maximum(held.sum(-1), 1)
  i_rel = np.clip(np.round((np.asarray(human.release_time) - t[0]) / (t[1] - t[0])), 0,
                  len(t) - 1).astype(int)
  b = np.arange(len(i_rel))
  return {"rms_s": np.sqrt((err ** 2).sum(-1) / cnt), "max_s": np.abs(err).max(-1),
          "at_release_s": (np.asarray(tau) - prog)[b, i_rel], "progress": prog}


# ----------------------------------------------------------------------------------------------
# The comparison: time against hsmm on the same frames and partners.

CONDITIONS = {  # name -> rollout overrides
    "tempo_1": {"partner_tempo": (1.0, 1.0)},
    "slow": {"partner_tempo": (0.7, 0.75)},
    "fast": {"partner_tempo": (1.25, 1.3)},
    "target_moved": {"partner_tempo": (1.0, 1.0), "target_shift": (0.1, 0.0, 0.0)},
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
  import dataclasses
  import json
  from pathlib import Path

  from experiments import frames as frames_lib
  from experiments import pipeline, simulate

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
    g = (moving_gains(cfg, model, a_new, b_new, shift, jnp.asarray(cost, dtype), times, dtype)
         if cfg.rollout.target_shift else jax.tree.map(lambda v: v[1:], rep.gains))
    cfg_o = dataclasses.replace(cfg, rollout=dataclasses.replace(cfg.rollout,
                                                                 partner_tempo=(slowest, 1.0)))
    lanes_time.append(g._replace(riccati=None, converged=None))
    lanes_online.append(online(cfg_o, hsmm, a_new, b_new, shift, cost, times, dtype))
    lanes_h.append(h)
    names.append(name)
  cat = lambda xs: jax.tree.map(lambda *v: jnp.concatenate(v), *xs)  # noqa: E731
  g_all, h_all = cat(lanes_time), cat(lanes_h)
  on_all = dataclasses.replace(lanes_online[0], model=cat([o.model for o in lanes_online]),
                               t0=cat([o.t0 for o in lanes_online]))
  m = len(names)
  task_all = jax.tree.map(lambda v: jnp.concatenate([v] * m), tasks)
  key_all = jnp.concatenate([keys] * m)
  import time as _time
  t0 = _time.perf_counter()
  res_t = jax.block_until_ready(sims.rollout_batch(env, g_all, task_all, h_all, key_all,
                                                   finite_gains=False))
  wall_t = _time.perf_counter() - t0
  t0 = _time.perf_counter()
  res_h = jax.block_until_ready(sims_phase.rollout_batch(env, g_all, task_all, h_all, key_all,
                                                         on_all))
  wall_h = _time.perf_counter() - t0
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
           f_time=np.asarray(res_t.traj.f_human), f_hsmm=np.asarray(res_h.traj.f_human))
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
