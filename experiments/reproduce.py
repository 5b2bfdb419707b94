"""The quickstart / paper experiment: learn from demonstrations, reproduce for new frames.

Stages (each timed, then logged after it ran), the shared ones from `experiments.pipeline`:
  1. demonstrations: from the simulated teacher, an .npz, or a saved model (`model.path`);
  2. learning (Section IV): `to_frames` -> `init_model` -> `fit` (EM), BIC; skipped with
     `model.path`; the model, its fit, the control times and the nominal gains are saved as
     `model.npz` (`experiments.saved`);
  3. controllers (Sections IV-V), for B new start/target frames plus the nominal ones:
     `pipeline.Evaluator.controller` (task frames -> product (Eqs. 6-8) -> GMR (Eqs. 10-15)
     -> `impedance_gains` (Eqs. 18-22)), in one compiled, vmapped program;
  4. simulation (`experiments.simulate`): closed-loop MJX rollouts (`sims.rollout_batch`)
     with the partner for the new frames, and the nominal frames unperturbed and pushed
     along each perturbation axis;
  5. metrics (`sims.summarize`) and, for `paper`, the paper's checks
     (`experiments.paper_checks`).
"""

from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

import sims
import tpgmm_jax as tg
from experiments import ahead as ahead_lib, data as data_lib
from experiments import frames as frames_lib
from experiments import paper_checks, phase, pipeline, saved, simulate
from experiments import world as world_lib
from sims import payload, robots, stability


def gain_limits(gains, physics_dt: float) -> dict:
  """Sizes of the learned gains, reported in the metrics (never silently).

  The impedance law runs once per physics step on the latest state, so a damping K^V
  with `physics_dt * max |eig(K^V)| > 1` overshoots within one step (the explicit-Euler
  limit of `xd' = -K^V xd` is 2; 1 is the non-oscillating one). The loop's stability with
  the partner is `stability_report`'s.

  Args:
    gains: ImpedanceGains with leading (B, T) axes.
    physics_dt: s.

  Returns:
    dict: `max_damping_dt` (max over B, T of physics_dt |eig K^V|), `steps_damping_dt_over_1`
    (count of (b, t) above 1), `max_stiffness` (1/s^2, max |eig K^P|), `max_force_gain`
    (max spectral norm of K^F) and `max_force_gain_sym` (max eigenvalue of sym(K^F); <= 1
    means the force feedback never pushes back harder than it is pushed).
  """
  eig = lambda k: np.abs(np.linalg.eigvals(np.asarray(k, np.float64))).max(-1)  # noqa: E731
  kv_dt = physics_dt * eig(gains.damping)
  kf = np.asarray(gains.force_gain, np.float64)
  kf_sym = np.linalg.eigvalsh(0.5 * (kf + np.swapaxes(kf, -1, -2)))[..., -1]
  return {"max_damping_dt": float(kv_dt.max()),
          "steps_damping_dt_over_1": int(np.sum(kv_dt > 1.0)),
          "max_stiffness": float(eig(gains.stiffness).max()),
          "max_force_gain": float(np.linalg.norm(kf, ord=2, axis=(-2, -1)).max()),
          "max_force_gain_sym": float(kf_sym.max())}


def stability_report(gains, physics_dt: float, human) -> dict:
  """`sims.stability.report` of gains (B, T leading) with the partner's impedance of `human`
  (model (a): its stiffness and damping, the largest over the batch)."""
  k_h = float(np.max(np.asarray(human.stiffness)))
  d_h = float(np.max(np.asarray(human.damping)))
  return stability.report(gains.stiffness, gains.damping, gains.force_gain, physics_dt,
                          k_h, d_h)


def good_gains(gains) -> np.ndarray:
  """(B, T) bool: the steps whose Riccati solve converged and whose gains are finite
  (`ImpedanceGains.converged`); the reports below read only those, so that a failed solve
  is counted (`riccati_failed`), never a traceback."""
  ok = np.array(gains.converged, bool)
  for g in (gains.stiffness, gains.damping, gains.force_gain, gains.feedforward):
    g = np.asarray(g)
    ok &= np.all(np.isfinite(g.reshape(g.shape[:2] + (-1,))), axis=-1)
  return ok


def compliance_report(env, gains, good, sim, times) -> dict:
  """What the person feels and what the robot commands, from the gains and the rollouts
  (`good` (B, T): the steps with valid gains, `good_gains`; the others are left out).

  Returns:
    dict: `max_force_gain_sym` (max eigenvalue of sym(K^F) over every reproduction and
    step); `max_damping_ratio` (max of K^V_ii / (2 sqrt(K^P_ii))); `min_coupled_stiffness_0_1000`
    (1/s^2, `sims.stability.coupled_stiffness` for partners of 0 to 1000 N/m); `felt_mass_kg` {axis: {max, median} while the partner holds the object}, the
    pusher's felt mass `1 / (1 - K^F_ii)` of the inertia-shaped loop (`tg.felt_mass`);
    `max_feedforward` (m/s^2, the largest |u_ff| of Eq. (22) at any step) and
    `max_command_t0` (m/s^2, the largest |u| at t = 0 over the rollouts); and per step of
    the nominal reproduction: `times`, `felt_mass` (T, d) and `no_shaping_margin` (T,),
    `lambda_min(sym(Lambda^-1 - K^F))` (1/kg: >= 0 where the force port would stay passive
    without inertia shaping, `sims.links.mobility`).
  """
  mask = lambda a: np.where(good[..., None, None], np.asarray(a, np.float64), 0.0)  # noqa: E731
  kf = mask(gains.force_gain)
  kf_sym = np.where(good, np.linalg.eigvalsh(0.5 * (kf + np.swapaxes(kf, -1, -2)))[..., -1],
                    np.nan)
  felt = np.where(good[..., None], tg.felt_mass(kf), np.nan)  # (B, T, d)
  h = sim.humans
  t = np.asarray(times, np.float64)
  first = jax.tree.map(lambda a: float(np.asarray(a)[0]), (h.grasp_time, h.release_time,
                                                          h.ramp))
  held = (t >= first[0] + first[2]) & (t <= first[1] - first[2])  # fully engaged
  names = ("x1", "x2", "x3")[:felt.shape[-1]]
  kp = np.diagonal(mask(gains.stiffness), axis1=-2, axis2=-1)[good]
  kv = np.diagonal(mask(gains.damping), axis1=-2, axis2=-1)[good]
  k_h = np.linspace(0.0, 1000.0, 11)  # N/m: passive partners from slack to stiff
  coupled = min(float(stability.coupled_stiffness(mask(gains.stiffness)[good], kf[good],
                                                  k).min()) for k in k_h)
  out = {"max_force_gain_sym": float(np.nanmax(kf_sym)),
         "max_damping_ratio": float((kv / (2.0 * np.sqrt(np.maximum(kp, 1e-12)))).max()),
         "min_coupled_stiffness_0_1000": coupled,
         "felt_mass_kg": {n: {"max": float(np.nanmax(felt[:, held, i])),
                              "median": float(np.nanmedian(felt[:, held, i]))}
                          for i, n in enumerate(names)} if held.any() else {},
         "max_feedforward": float(np.linalg.norm(np.asarray(gains.feedforward),
                                                 axis=-1)[good].max()),
         "max_command_t0": float(np.max(np.linalg.norm(sim.command_t0, axis=-1))),
         "times": t.tolist(), "felt_mass": felt[0].tolist()}
  lift = np.asarray(payload.lift(jax.tree.map(lambda a: a[0], h), t))
  mob = robots.of(env).mobility(env, sim.nominal.q, lift)
  margin = np.linalg.eigvalsh(0.5 * (mob - kf[0] + np.swapaxes(mob - kf[0], -1, -2)))[:, 0]
  margin = np.where(good[0], margin, np.nan)
  out["no_shaping_margin"] = margin.tolist()
  out["min_no_shaping_margin"] = float(np.nanmin(margin)) if good[0].any() else None
  return out


def save_demos(demos: data_lib.Demos, out_dir) -> None:
  """Writes the demonstrations as `demos.npz` (data, A, b): rerun with demos.source = npz."""
  np.savez(Path(out_dir) / "demos.npz", data=demos.data, A=demos.A, b=demos.b)


def rollout_statistics(metrics: sims.Metrics) -> dict:
  """Counts and, per metric, {mean, std, max} over the valid rollouts (`sims.summarize`)."""
  s = sims.summarize(metrics)
  out = {"n_rollouts": s["n"], "rollouts_not_finite": s["n_not_finite"],
         "rollouts_ik_failed": s["n_ik_failed"]}
  for name in metrics._fields:
    if f"mean_{name}" in s:
      out[name] = {stat: s[f"{stat}_{name}"] for stat in ("mean", "std", "max")}
  return out


class _Simulated(NamedTuple):
  """What the stages from learning to the simulation give (`_simulate`)."""

  demos: data_lib.Demos
  heldout: object
  env: object
  X: object
  model: tg.TPGMM
  info: object
  bic: object
  frames: object
  times: np.ndarray
  rep: tg.Reproduction
  sim: simulate.SimResult | None


def _simulate(ctx: pipeline.Context, all_demos, progress, *,
              compile_only: bool = False) -> _Simulated:
  """Learning, the controllers and the simulation (stages 2-4) from the demonstrations;
  `compile_only`: the rollouts compiled, not run (`sim` None; `experiments.ahead`)."""
  config = ctx.config
  ro, c = config.rollout, config.control
  demos, heldout = frames_lib.split(config, all_demos)
  env = pipeline.adapt_env(config, ctx.env, demos)
  with progress.stage("model (loaded)" if config.model.path else "learning (EM)"):
    X, model, info, bic = pipeline.learn(config, demos, ctx.keys["init"])
    jax.block_until_ready(model)
  fr = frames_lib.frames(config, ctx.keys["frames"], demos, heldout, env)
  origins, rotations = pipeline.frame_poses(fr.A, fr.b, env.dim)
  times = pipeline.control_times(demos, ro.control_dt)
  ev = pipeline.Evaluator.from_config(config, times, env)
  cost = pipeline.cost_matrix(c.r, c.ratio, c.shape)
  with progress.stage("controllers (GMR, CARE)"):
    rep = jax.block_until_ready(pipeline.controllers(config, ev, model, cost=cost,
                                                     frames=(fr.A, fr.b)))
  sim_gains, online = phase.run_controllers(config, env, model, X, demos, rep, (fr.A, fr.b),
                                            cost, times)
  with progress.stage("simulation (compile and run)"):
    sim = simulate.run(config, env, origins, rotations, times, sim_gains, ctx.keys["rollouts"],
                       online, compile_only=compile_only)
  return _Simulated(demos, heldout, env, X, model, info, bic, fr, times, rep, sim)


def run(ctx: pipeline.Context, out_dir, recorder, progress) -> dict:
  """Runs the experiment; returns the metrics (see the module docstring)."""
  config = ctx.config
  ro = config.rollout
  ahead = ahead_lib.start(ctx, lambda demos, quiet: _simulate(ctx, demos, quiet,
                                                               compile_only=True))
  with progress.stage("demonstrations"):
    all_demos = pipeline.demonstrations(ctx)
  ahead.wait(progress)
  save_demos(all_demos, out_dir)
  s = _simulate(ctx, all_demos, progress)
  demos, heldout, env, X, model, info, bic, fr, times, rep, sim = s
  gains = rep.gains
  nominal_gains = jax.tree.map(lambda a: np.asarray(a)[0], gains)
  saved.save(Path(out_dir) / saved.FILENAME, demos, model, info, bic, times, nominal_gains)

  good = good_gains(gains)
  n_good = int(good.sum())
  good_steps = jax.tree.map(lambda a: np.asarray(a)[good], gains._replace(riccati=None))
  metrics = {
      "n_demos": int(demos.data.shape[0]), "n_steps": int(demos.data.shape[1]),
      "demos_unstable": int(demos.n_dropped),
      "n_components": int(model.means.shape[0]),
      "frames": fr.source, "robot": robot_report(env),
      "em": {"n_iter": int(info.n_iter), "converged": bool(info.converged),
             "log_likelihood": float(np.asarray(info.log_likelihood)[int(info.n_iter) - 1]),
             "bic": float(bic)},
      "riccati_failed": int(np.sum(~np.asarray(gains.converged))),
      "riccati_fallbacks": 0 if gains.fallback is None else int(np.sum(gains.fallback)),
      "reproductions_with_failed_gains": int(np.sum(~np.all(good, axis=-1))),
      "gain_limits": gain_limits(good_steps, ro.physics_dt) if n_good else {},
      "stability": stability_report(good_steps, ro.physics_dt, sim.humans) if n_good else {},
      **rollout_statistics(sim.metrics),
      "compile_ahead": ahead.report(),
  }
  if config.model.path:
    metrics["model_path"] = config.model.path
  checks = paper_checks.stiffness_checks(times, nominal_gains.stiffness)
  checks.update(paper_checks.perturbation_checks(sim.deviations))
  metrics["paper_checks"] = checks
  # The same claims over every reproduction of the run (Fig. 6: the nominal and the B new
  # frame sets; Fig. 7: the nominal and `perturbation.n_frames` new frame sets, pushed), with
  # intervals (`paper_checks.claims`).
  metrics["paper_claims"] = paper_checks.claims(times, np.asarray(gains.stiffness),
                                                sim.push_deviations or sim.deviations)
  if sim.push_deviations:
    pt = config.perturbation
    centre = pt.time * float(times[-1])
    metrics["fig7"] = paper_checks.push_report(sim.push_deviations, sim.push_sensed, times,
                                               pt.magnitude, centre - pt.width / 2,
                                               centre + pt.width / 2)
  if n_good:
    metrics["compliance"] = compliance_report(env, gains, good, sim, times)
  if heldout is not None:
    metrics["heldout"] = frames_lib.heldout_report(config, heldout, times,
                                                   np.asarray(gains.reference)[1:],
                                                   sim.positions, sim.forces)

  if recorder.active:
    with progress.stage("logging"):
      _log(config, env, recorder, demos, X, model, rep, times, sim, heldout)
  return metrics


def robot_report(env) -> dict:
  """The robot the rollouts ran on: `dim` (d), `speed_limit` (the unstable threshold: joint
  rad/s for the arms, m/s for the planar robot) and, where the robot has them as sizes (the
  planar robot, `sims.robots.planar.adapt`), `mass_kg` and `force_limit_n` (per axis)."""
  return {"dim": int(env.dim), "speed_limit": float(env.vel_limit),
          **robots.of(env).sizes(env)}


def _log(config, env, recorder, demos, X, model, rep, times, sim, heldout) -> None:
  """Everything the recording and figures show, from the computed arrays (numpy), in the
  world's 3-D (`record.World` of the robot)."""
  robot = robots.of(env)
  w = world_lib.World(robot.to_world, robot.to_world_rotation, env.dim)
  gmm, cov, gains = rep.gmm, rep.reference.covariance, rep.gains
  npy = lambda a: np.asarray(a, np.float64)  # noqa: E731
  origins, rotations = demos.frame_poses()
  recorder.demos(w.data(demos.data), w.vec(origins), w.rotation(rotations))
  recorder.tpgmm(w.data(npy(X)), w.data(npy(model.means)), w.data_cov(npy(model.covs)))
  n_show = min(config.record.n_sample + 1, len(gains.reference))
  for i in range(n_show):
    name = "nominal" if i == 0 else f"reproduction_{i}"
    recorder.reproduction(name, w.data(npy(gmm.means[i])), w.data_cov(npy(gmm.covs[i])),
                          w.state(npy(gains.reference[i])))
  recorder.reference(times, w.state(npy(gains.reference[0])), w.state_cov(npy(cov[0])))
  recorder.gains(times, w.mat(npy(gains.stiffness[0])), w.mat(npy(gains.damping[0])),
                 w.mat(npy(gains.force_gain[0])),
                 batch=(w.mat(npy(gains.stiffness)), w.mat(npy(gains.damping)),
                        w.mat(npy(gains.force_gain))))
  simulate.log(config, env, recorder, sim, w)
  if sim.push_deviations:
    recorder.pushes(times, w.axes(sim.push_deviations), w.axes(sim.push_sensed),
                    w.axes(sim.pulses))
  nominal = sim.nominal
  recorder.compliance(times, w.vec(nominal.x), w.mat(npy(gains.stiffness[0])),
                      w.vec(tg.felt_mass(npy(gains.force_gain[0]))), w.vec(nominal.f),
                      w.vec(nominal.f_human))
  if heldout is not None:
    recorder.heldout(times, w.data(heldout.data), w.state(npy(gains.reference[1:])),
                     w.vec(sim.positions))
