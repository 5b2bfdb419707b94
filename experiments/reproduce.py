"""The quickstart / paper experiment: learn from demonstrations, reproduce for new frames.

Stages (each timed, then logged after it ran):
  1. demonstrations: from the simulated teacher or an .npz (`experiments.data`);
  2. learning (Section IV): `to_frames` -> `init_model` -> `fit` (EM), BIC;
  3. controllers (Sections IV-V), for B new start/target frames plus the nominal ones:
     `task_frames` -> `product` (Eqs. 6-8) -> `gmr_trajectory` (Eqs. 10-15) ->
     `impedance_gains` (Eqs. 18-22), in one compiled, vmapped program;
  4. simulation (`experiments.simulate`): closed-loop MJX rollouts with the partner for the new
     frames, and the nominal frames unperturbed and pushed along each perturbation axis;
  5. metrics and, for `paper`, the paper's checks (`experiments.paper_checks`).
"""

import jax
import jax.numpy as jnp
import numpy as np

import experiments
import tpgmm_jax as tg
from tpgmm_jax.task_frames import task_frames
from experiments import data as data_lib
from experiments import paper_checks
from experiments.config import Config, ConfigError
from sims import tasks as tasks_lib


def keys(seed: int) -> dict[str, jax.Array]:
  """Independent PRNG keys of the experiment's random draws, all from one seed."""
  root = jax.random.PRNGKey(seed)
  names = ("demos", "init", "frames", "rollouts")
  return {n: jax.random.fold_in(root, i) for i, n in enumerate(names)}


def init_model(key, X, n_components: int, *, reg, method: str, n_active=None) -> tg.TPGMM:
  """The EM's initial TP-GMM (`model.init`): K equal time bins, or k-means in the frames.

  Time bins are the default: for a time-driven reproduction (GMR on t) EM from k-means
  settled, for some seeds, on components that mix phases of the task in time, and the
  reference missed the target by up to 13 cm at the release (README, "EM initialization").
  """
  if method == "time_slices":
    return tg.init_time_slices(X, n_components, reg=reg, n_active=n_active)
  return tg.init_kmeans(key, X, n_components, reg=reg, n_active=n_active)


def _learn(key, X, reg, tol, *, n_components, max_iter, init):
  model, info = tg.fit(X, init_model(key, X, n_components, reg=reg, method=init), reg=reg,
                       tol=tol, max_iter=max_iter)
  return model, info, tg.bic(model, X)


def learn(config: Config, demos: data_lib.Demos, key: jax.Array):
  """TP-GMM from the demonstrations. Returns (X (N, T, P, D), model, info, bic)."""
  dtype = jnp.dtype(config.experiment.dtype)
  n, t, _ = demos.data.shape
  k = config.model.n_components
  if k > n * t:
    raise ConfigError(f"model.n_components: expected K <= N T = {n * t} datapoints, got {k}")
  X = tg.to_frames(*(jnp.asarray(a, dtype) for a in (demos.data, demos.A, demos.b)))
  learn_fn = experiments.jit(_learn, fast_compile=config.experiment.fast_compile,
                             static_argnames=("n_components", "max_iter", "init"))
  model, info, bic = learn_fn(key, X, config.model.reg, config.model.tol, n_components=k,
                              max_iter=config.model.max_iter, init=config.model.init)
  return X, model, info, bic


def cost_matrix(r: float, ratio: float, shape, dtype) -> jax.Array:
  """`R = blockdiag(R^u, R^v)`, `R^u = r diag(shape)`, `R^v = ratio r diag(shape)` (Eq. 18)."""
  diag = r * jnp.asarray(shape, dtype)
  return jnp.diag(jnp.concatenate([diag, ratio * diag]))


def new_frames(key: jax.Array, origins: np.ndarray, rotations: np.ndarray, n: int,
               jitter: float, angle: float, sm=None) -> tuple[np.ndarray, np.ndarray]:
  """Nominal frames and n randomized ones around them.

  The nominal frame j has the demonstrations' mean origin and the first demonstration's
  rotation; a new frame is offset uniformly in [-jitter, jitter] per axis and turned by a
  uniform yaw in [-angle, angle] about the world's vertical. With `sm` (a `sims.SimModel`)
  only frame sets whose origins the arm can reach are kept (`sims.tasks.reachable`): draws
  are repeated until n are found.

  Args:
    origins: (N, P, 3), rotations: (N, P, 3, 3) of the demonstrations' frames.

  Returns:
    origins (1 + n, P, 3) and rotations (1 + n, P, 3, 3); index 0 is the nominal set.

  Raises:
    ConfigError: fewer than n reachable sets in 20 rounds of draws.
  """
  p = origins.shape[1]
  nominal_o, nominal_r = origins.mean(0), rotations[0]
  kept_o, kept_r = [], []
  for i in range(20):
    k1, k2 = jax.random.split(jax.random.fold_in(key, i) if i else key)
    offset = np.asarray(jax.random.uniform(k1, (n, p, 3), minval=-jitter, maxval=jitter))
    yaw = np.asarray(jax.random.uniform(k2, (n, p), minval=-angle, maxval=angle))
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.zeros((n, p, 3, 3))
    rz[..., 0, 0], rz[..., 0, 1], rz[..., 1, 0], rz[..., 1, 1], rz[..., 2, 2] = c, -s, s, c, 1.0
    o, r = nominal_o[None] + offset, rz @ nominal_r[None]
    ok = np.all(tasks_lib.reachable(sm, o), axis=-1) if sm is not None else np.ones(n, bool)
    kept_o.append(o[ok])
    kept_r.append(r[ok])
    if sum(len(a) for a in kept_o) >= n:
      break
  o, r = np.concatenate(kept_o)[:n], np.concatenate(kept_r)[:n]
  if len(o) < n:
    raise ConfigError(f"rollout.frame_jitter: only {len(o)} of {n} new frame sets within the "
                      f"robot's reach after 20 rounds of draws; reduce the jitter")
  return np.concatenate([nominal_o[None], o]), np.concatenate([nominal_r[None], r])


def _controllers(model, origins, rotations, times, r, dt, cov_floor, *, mode, feedforward,
                 coupling, force_gain_bound):
  def one(o, rot):
    a, b = task_frames(o, rot)
    gmm = tg.product(model, a, b)
    mean, cov = tg.gmr_trajectory(gmm, times)
    gains = tg.impedance_gains(mean, cov, r, dt=dt, mode=mode, feedforward=feedforward,
                               cov_floor=cov_floor, coupling=coupling,
                               force_gain_bound=force_gain_bound)
    return gmm, cov, gains
  return jax.vmap(one)(origins, rotations)


def control_times(demos: data_lib.Demos, control_dt: float) -> np.ndarray:
  """(T,) times of the control steps, every `control_dt` over the demonstrations' span."""
  t0, t1 = demos.data[:, 0, 0].mean(), demos.data[:, -1, 0].mean()
  return t0 + control_dt * np.arange(int(np.floor((t1 - t0) / control_dt + 1e-9)) + 1)


def controllers(config: Config, model: tg.TPGMM, times: np.ndarray, origins: np.ndarray,
                rotations: np.ndarray):
  """Product, GMR and gains at `times` (T,) for every set of frames (B, P, 3), (B, P, 3, 3).

  Returns:
    product GMMs (B leading), GMR covariances (B, T, 9, 9), gains (B, T leading).
  """
  dtype = jnp.dtype(config.experiment.dtype)
  c, ro = config.control, config.rollout
  times = jnp.asarray(times, dtype)
  r = cost_matrix(c.r, c.ratio, c.shape, dtype)
  fn = experiments.jit(_controllers, fast_compile=config.experiment.fast_compile,
                       static_argnames=("mode", "feedforward", "coupling", "force_gain_bound"))
  gmm, cov, gains = fn(model, jnp.asarray(origins, dtype), jnp.asarray(rotations, dtype),
                       times, r, jnp.asarray(ro.control_dt, dtype),
                       jnp.asarray(c.cov_floor, dtype), mode=c.horizon,
                       feedforward=c.feedforward, coupling=c.coupling,
                       force_gain_bound=float(c.force_gain_bound))
  return gmm, cov, gains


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
  from sims import stability
  k_h = float(np.max(np.asarray(human.stiffness)))
  d_h = float(np.max(np.asarray(human.damping)))
  return stability.report(gains.stiffness, gains.damping, gains.force_gain, physics_dt,
                          k_h, d_h)


def _summary(values: np.ndarray) -> dict:
  v = np.asarray(values, np.float64)
  v = v[np.isfinite(v)]
  if not v.size:
    return {"mean": float("nan"), "std": float("nan"), "max": float("nan")}
  return {"mean": float(v.mean()), "std": float(v.std()), "max": float(v.max())}


def save_demos(demos: data_lib.Demos, out_dir) -> None:
  """Writes the demonstrations as `demos.npz` (data, A, b): rerun with demos.source = npz."""
  from pathlib import Path
  np.savez(Path(out_dir) / "demos.npz", data=demos.data, A=demos.A, b=demos.b)


def run(config: Config, out_dir, recorder, progress) -> dict:
  """Runs the experiment; returns the metrics (see the module docstring)."""
  from experiments import simulate

  ks = keys(config.experiment.seed)
  with progress.stage("demonstrations"):
    demos = data_lib.load_demos(config, ks["demos"])
  save_demos(demos, out_dir)
  if demos.spatial_dim != 3:
    raise ConfigError(f"demos.path: the WAM experiments need D = 10 ([t; x; xd; f] in 3-D), "
                      f"got D = {demos.data.shape[-1]}")
  with progress.stage("learning (EM)"):
    X, model, info, bic = learn(config, demos, ks["init"])
    jax.block_until_ready(model)
  d_origins, d_rotations = demos.frame_poses()
  origins, rotations = new_frames(ks["frames"], d_origins, d_rotations,
                                  config.rollout.n_rollouts, config.rollout.frame_jitter,
                                  config.rollout.angle_jitter, sm=simulate.make_env(config).sm)
  with progress.stage("controllers (GMR, CARE)"):
    times = control_times(demos, config.rollout.control_dt)
    gmm, cov, gains = controllers(config, model, times, origins, rotations)
    jax.block_until_ready(gains)
  with progress.stage("simulation"):
    sim = simulate.run(config, demos, origins, rotations, times, gains, ks["rollouts"],
                       progress)

  metrics = {
      "n_demos": int(demos.data.shape[0]), "n_steps": int(demos.data.shape[1]),
      "demos_unstable": int(demos.extra.get("n_unstable", 0)),
      "n_components": config.model.n_components,
      "em": {"n_iter": int(info.n_iter), "converged": bool(info.converged),
             "log_likelihood": float(info.log_likelihood[int(info.n_iter) - 1]),
             "bic": float(bic)},
      "riccati_failed": int(np.sum(~np.asarray(gains.converged))),
      "gain_limits": gain_limits(gains, config.rollout.physics_dt),
      "stability": stability_report(gains, config.rollout.physics_dt, sim.humans),
      "n_rollouts": int(config.rollout.n_rollouts),
      "rollouts_not_finite": int(np.sum(~sim.metrics["finite"])),
      "rollouts_ik_failed": int(np.sum(~sim.metrics["ik_ok"])),
  }
  valid = sim.metrics["finite"] & sim.metrics["ik_ok"]
  for name, values in sim.metrics.items():
    if name not in ("finite", "ik_ok"):
      metrics[name] = _summary(np.asarray(values)[valid])
  nominal_gains = jax.tree.map(lambda a: np.asarray(a[0]), gains)
  checks = paper_checks.stiffness_checks(times, nominal_gains.stiffness)
  checks.update(paper_checks.perturbation_checks(sim.deviations))
  metrics["paper_checks"] = checks

  if recorder.active:
    with progress.stage("logging"):
      _log(config, recorder, demos, X, model, gmm, cov, gains, times, sim)
  return metrics


def _log(config, recorder, demos, X, model, gmm, cov, gains, times, sim) -> None:
  """Everything the recording and figures show, from the computed arrays (numpy)."""
  from experiments import simulate
  npy = lambda a: np.asarray(a, np.float64)  # noqa: E731
  origins, rotations = demos.frame_poses()
  recorder.demos(demos.data, origins, rotations)
  recorder.tpgmm(npy(X), npy(model.means), npy(model.covs))
  n_show = min(config.record.n_sample + 1, len(gains.reference))
  for i in range(n_show):
    name = "nominal" if i == 0 else f"reproduction_{i}"
    recorder.reproduction(name, npy(gmm.means[i]), npy(gmm.covs[i]), npy(gains.reference[i]))
  recorder.reference(times, npy(gains.reference[0]), npy(cov[0]))
  recorder.gains(times, npy(gains.stiffness[0]), npy(gains.damping[0]),
                 npy(gains.force_gain[0]))
  simulate.log(config, recorder, sim)
