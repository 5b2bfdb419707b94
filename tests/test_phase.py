"""Issue 22's closed loop: the partner's tempo, pause and moved target (`sims.human`), the
per-step pieces of the phase-driven reproduction (`tpgmm_jax.online`) against the
time-driven chain and plain restatements, and the loop's online path against its
time-driven path (planar robot, float64)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import sims
import tpgmm_jax as tg
from sims import human as human_lib, planar_demos
from sims import phase as sims_phase
from sims.robots import loop, planar
from tpgmm_jax import online
from tpgmm_jax.frames import task_frames
from tpgmm_jax.hsmm import TPHSMM, _forward_step, init_forward, warped_forward_step

F64 = jnp.float64


def test_tempo_and_pause_stretch_the_plan_and_progress_maps_back():
  h = sims.make_human(10.0, dtype=F64)
  for tempo, pause in ((1.0, 0.0), (0.7, 0.0), (1.3, 0.0), (0.8, 0.6)):
    ht = human_lib.with_tempo(h, tempo, pause_start=4.0, pause_length=pause)
    carry = float(h.path_end - h.path_start)
    np.testing.assert_allclose(float(ht.path_end - ht.path_start), carry / tempo, rtol=1e-12)
    np.testing.assert_allclose(float(ht.release_time - ht.path_end),
                               float(h.release_time - h.path_end) + pause, rtol=1e-12)
    # the plan at t of the slowed partner is the demonstrated plan at their progress(t)
    p0, p1 = jnp.zeros(3, F64), jnp.asarray([0.4, 0.1, 0.0], F64)
    for t in np.linspace(0.0, 10.0, 41):
      pt = human_lib.plan_time(ht, t)
      got = human_lib.bell_path(pt, ht.path_start, ht.path_end, p0, p1, h.peak_height)[0]
      want = human_lib.bell_path(human_lib.progress(ht, t), h.path_start, h.path_end, p0, p1,
                                 h.peak_height)[0]
      np.testing.assert_allclose(got, want, atol=1e-12)
  # defaults leave the partner's clock and goal exactly as they were
  t = jnp.asarray(3.3, F64)
  assert float(human_lib.plan_time(h, t)) == 3.3
  assert float(human_lib.progress(h, t)) == 3.3
  x = jnp.asarray([0.1, 0.2, 0.3], F64)
  assert np.array_equal(np.asarray(human_lib.moved_target(h, x, t)), np.asarray(x))


def test_target_shift_is_a_minimum_jerk_move_or_a_step():
  h = human_lib.with_target_shift(sims.make_human(10.0, dtype=F64), [0.1, 0.0, -0.05], 5.0,
                                  0.5)
  x = jnp.zeros(3, F64)
  np.testing.assert_allclose(human_lib.moved_target(h, x, 4.9), 0.0)
  np.testing.assert_allclose(human_lib.moved_target(h, x, 5.25), [0.05, 0.0, -0.025],
                             atol=1e-12)
  np.testing.assert_allclose(human_lib.moved_target(h, x, 5.6), [0.1, 0.0, -0.05])
  assert float(online.shift_fraction(jnp.asarray(4.99), 5.0, 0.0)) == 0.0
  assert float(online.shift_fraction(jnp.asarray(5.0), 5.0, 0.0)) == 1.0


@pytest.fixture(scope="module")
def planar_model():
  demos = planar_demos.generate(jax.random.PRNGKey(1), 5, n_samples=100, duration=4.0,
                                dtype=F64)
  X = tg.to_frames(demos.data, demos.A, demos.b)
  model, _ = tg.fit(X, tg.init_time_slices(X, 6, reg=1e-4), reg=1e-4, tol=1e-7, max_iter=100)
  o, r = planar_demos.sample_frames(jax.random.PRNGKey(7), 2, 2, dtype=F64)
  return demos, X, model, o, r


def _planar_phase_model(model, a, b, b_shift, times, dt=0.01):
  """A PhaseModel of the planar TP-GMM for frames (P, 7, 7), (P, 7) moving by b_shift at
  2 s over 0.5 s, its path the smooth time-driven reference on `times`."""
  k = model.means.shape[0]
  hs = TPHSMM(model, jnp.full(k, 1.0 / k, F64), jnp.full((k, k), 1.0 / k, F64),
              jnp.full(k, 10.0, F64), jnp.zeros(k, F64), jnp.ones(k, F64))
  ref, moved = (tg.time_reference(tg.product(model, a, bb), times, dt, "smooth", (4e-6, 1e-2))
                for bb in (b, b + b_shift))
  return online.PhaseModel(hs, a, b, b_shift, 2.0, 0.5, online.state_onsets(hs, dt),
                           0.5, jnp.asarray([1.0, 0.0], F64), jnp.eye(4, dtype=F64), 0.0, dt,
                           3.0, 2.0, 300.0, 0.05, times[-1], online.path_from_reference(ref),
                           online.path_from_reference(moved)), ref


def test_phase_reference_reads_the_time_path_and_moves_with_the_frames(planar_model):
  _, _, model, o, r = planar_model
  a, b = task_frames(o[0], r[0])
  times = jnp.arange(0, 401, dtype=F64) * 0.01
  shift = jnp.zeros_like(b).at[1, 1:3].set(jnp.asarray([0.05, -0.03], F64))
  pm, ref = _planar_phase_model(model, a, b, shift, times)
  # frames at rest, tau on a control time: the time-driven reference, velocity x rate
  tau, rate = jnp.asarray(1.7, F64), jnp.asarray(0.6, F64)
  state, rrate, cov = online.phase_reference(pm, tau, rate, jnp.asarray(1.0, F64))
  i = 170
  np.testing.assert_allclose(state[:2], ref.state[i, :2], atol=1e-12)
  np.testing.assert_allclose(state[2:4], 0.6 * ref.state[i, 2:4], atol=1e-12)
  np.testing.assert_allclose(state[4:], ref.state[i, 4:], atol=1e-12)
  np.testing.assert_allclose(rrate[:2], state[2:4], atol=1e-12)
  np.testing.assert_allclose(rrate[2:4], 0.36 * ref.rate[i, 2:4], atol=1e-12)
  np.testing.assert_allclose(cov, ref.covariance[i], atol=1e-12)
  # a partner at tempo 0.7: the horizontal force (x1) expected 0.7 times, the vertical as is
  slow, slow_rate, _ = online.phase_reference(pm, tau, rate, jnp.asarray(1.0, F64), 0.7)
  np.testing.assert_allclose(slow[4:], [0.7 * state[4], state[5]], atol=1e-12)
  np.testing.assert_allclose(slow_rate[4:], [0.7 * rrate[4], rrate[5]], atol=1e-12)
  # mid-move: the rates are the total derivatives along (tau + rate s, t + s)
  t = jnp.asarray(2.2, F64)
  ref_at = lambda s: online.phase_reference(pm, tau + rate * s, rate, t + s)[0]  # noqa: E731
  state, rrate, _ = online.phase_reference(pm, tau, rate, t)
  eps = 1e-5
  fd = (ref_at(eps) - ref_at(-eps)) / (2 * eps)
  np.testing.assert_allclose(rrate[:2], state[2:4], atol=1e-12)
  np.testing.assert_allclose(state[2:4], fd[:2], rtol=1e-5, atol=1e-7)
  np.testing.assert_allclose(rrate[2:4], fd[2:4], rtol=1e-4, atol=1e-6)
  np.testing.assert_allclose(rrate[4:], fd[4:], rtol=1e-5, atol=1e-6)
  # after the move: the time-driven path of the moved frames
  t = jnp.asarray(3.0, F64)
  state = online.phase_reference(pm, tau, rate, t)[0]
  moved = tg.time_reference(tg.product(model, a, b + shift), times, 0.01, "smooth",
                            (4e-6, 1e-2)).state[i]
  np.testing.assert_allclose(state[:2], moved[:2], atol=1e-12)
  np.testing.assert_allclose(state[2:4], rate * moved[2:4], atol=1e-12)
  assert float(jnp.linalg.norm(moved[:2] - ref.state[i, :2])) > 0.01


def test_path_chord_is_the_mean_velocity_around_the_phase(planar_model):
  _, _, model, o, r = planar_model
  a, b = task_frames(o[0], r[0])
  times = jnp.arange(0, 401, dtype=F64) * 0.01
  pm, ref = _planar_phase_model(model, a, b, jnp.zeros_like(b), times)
  x = ref.state[:, :2]
  np.testing.assert_allclose(online.path_chord(pm, jnp.asarray(2.0, F64)),
                             (x[250] - x[150]) / 1.0, atol=1e-12)
  # clipped to the demonstrations' times at the ends
  np.testing.assert_allclose(online.path_chord(pm, jnp.asarray(0.2, F64)),
                             (x[70] - x[0]) / 0.7, atol=1e-12)


def test_step_gains_equal_the_trajectory_gains_row(planar_model):
  _, _, model, o, r = planar_model
  a, b = task_frames(o[0], r[0])
  times = jnp.linspace(0.0, 4.0, 41, dtype=F64)
  mean, cov = tg.gmr_trajectory(tg.product(model, a, b), times)
  rate = jnp.gradient(mean, 0.1, axis=0)
  rr = 0.01 * jnp.eye(4, dtype=F64)
  opts = dict(cov_floor=(4e-6, 1e-2, 0.01), coupling="passive", force_gain_bound=0.9)
  full = tg.impedance_gains(mean, cov, rr, dt=0.1, reference_rate=rate,
                            care_solver="per_step", **opts)
  for t in (3, 20, 37):
    one = online.step_gains(mean[t], rate[t], cov[t], rr, **opts)
    for name in ("stiffness", "damping", "force_gain", "feedforward", "human_gain"):
      np.testing.assert_allclose(getattr(one, name), getattr(full, name)[t], rtol=1e-9,
                                 atol=1e-9)


def test_moving_reference_with_fixed_frames_is_the_time_reference(planar_model):
  _, _, model, o, r = planar_model
  a, b = task_frames(o[0], r[0])
  times = jnp.arange(0, 401, dtype=F64) * 0.01
  want = tg.time_reference(tg.product(model, a, b), times, 0.01, "smooth", (4e-6, 1e-2))
  got = online.moving_time_reference(model, a, jnp.broadcast_to(b, (401,) + b.shape), times,
                                     0.01, (4e-6, 1e-2))
  for w, g in zip(want, got):
    np.testing.assert_allclose(g, w, atol=1e-9)


def _chain():
  """A left-right chain of durations 30, 50, 40 steps (std 2) and its PhaseModel (dt 0.01 s)."""
  k, dt = 3, 0.01
  means = jnp.zeros((k, 1, 7), F64).at[:, 0, 0].set(jnp.asarray([0.15, 0.55, 1.0]))
  gmm = tg.TPGMM(jnp.full(k, 1 / k, F64), means, jnp.tile(jnp.eye(7, dtype=F64), (k, 1, 1, 1)))
  trans = jnp.asarray([[0, 1, 0], [0, 0, 1], [0, 0, 1]], F64)
  hs = TPHSMM(gmm, jnp.asarray([1.0, 0, 0], F64), trans, jnp.asarray([30.0, 50.0, 40.0], F64),
              jnp.zeros(k, F64), jnp.full(k, 2.0, F64))
  pm = online.PhaseModel(hs, jnp.tile(jnp.eye(7, dtype=F64), (1, 1, 1)), jnp.zeros((1, 7), F64),
                         jnp.zeros((1, 7), F64), 0.0, 0.0, online.state_onsets(hs, dt),
                         0.5, jnp.ones(2, F64), jnp.eye(4, dtype=F64), 0.0, dt, 3.0, 2.0,
                         300.0, 0.05, 10.0, jnp.zeros((1001, 3, 2), F64),
                         jnp.zeros((1001, 3, 2), F64))
  return hs, pm


def _run_clock(hs, pm, advances, d_max=240):
  s, clock, taus = init_forward(hs, d_max), jnp.zeros(d_max, F64), []
  for a in advances:
    clock = jnp.concatenate([jnp.asarray([a], F64), clock[:-1] + a])
    s = warped_forward_step(hs, s, clock, a)
    taus.append(float(online.forward_phase(pm, s, clock)[0]))
  return s, np.asarray(taus)


def test_forward_phase_without_observations_runs_at_the_durations_clock():
  hs, pm = _chain()
  np.testing.assert_allclose(pm.onset, [0.0, 0.3, 0.8], atol=1e-12)
  # mid-segment the phase is the clock (the age distribution is sharp there); a clock at half
  # rate stretches every state (the phase at half the time), a stopped one holds it
  _, tau = _run_clock(hs, pm, [1.0] * 100)
  for step in (10, 20, 45, 60, 95):
    np.testing.assert_allclose(tau[step - 1], step * pm.dt, atol=0.015)
  _, tau = _run_clock(hs, pm, [0.5] * 180)
  for step in (20, 40, 90, 120, 170):
    np.testing.assert_allclose(tau[step - 1], 0.5 * step * pm.dt, atol=0.015)
  s, tau = _run_clock(hs, pm, [1.0] * 45 + [0.0] * 60 + [1.0] * 10)
  np.testing.assert_allclose(tau[44:105], tau[44], atol=1e-9)
  np.testing.assert_allclose(tau[-1], 0.55, atol=0.015)
  assert np.all(np.diff(tau) >= -1e-9)  # the phase never runs back


def test_partner_lead_reads_a_lead_from_the_force_and_the_filter_locks_on_a_tempo():
  _, pm = _chain()
  ps = online.PhaseState(None, None, jnp.asarray(1.0, F64), jnp.asarray(1.0, F64),
                         jnp.asarray([0.2, 0.0], F64), jnp.asarray([2.0, -1.0], F64))
  # a partner 0.1 s ahead on a path moving at 0.2 m/s along x pulls 300 * 0.02 N beyond the
  # reference's force; a pull across the path says nothing of timing
  u, delta = online.partner_lead(pm, ps, jnp.asarray([8.0, 2.0], F64))
  np.testing.assert_allclose(u, 6.0, atol=1e-12)
  np.testing.assert_allclose(delta, 0.1 * 0.04 / (0.04 + 0.0025), rtol=1e-12)
  np.testing.assert_allclose(online.partner_lead(pm, ps, jnp.asarray([2.0, 5.0], F64))[1], 0.0,
                             atol=1e-15)
  # the filter on a partner at tempo 0.7 on a path that moves (w = 1): the lead (partner -
  # phase) fed back settles the rate on 0.7 with no steady lead
  def locked(pm, ps, n=1000):
    tau, rho, p = 0.0, 1.0, 0.0
    for _ in range(n):
      p += 0.7 * pm.dt
      lead = p - tau
      adv, rho_new = online.phase_filter(pm, ps._replace(rho=jnp.asarray(rho, F64)),
                                         jnp.asarray(lead, F64))
      tau, rho = tau + float(adv), float(rho_new)
    return rho, lead

  rho, lead = locked(pm._replace(v0=0.0), ps)
  np.testing.assert_allclose(rho, 0.7, atol=1e-3)
  np.testing.assert_allclose(lead, 0.0, atol=1e-4)
  # at w = 0.2 the rate learns slower (its slow mode: omega (1 - sqrt(1 - w)) = 0.32/s) and
  # still settles with no steady lead
  rho, lead = locked(pm._replace(v0=0.4), ps, 3000)
  np.testing.assert_allclose(rho, 0.7, atol=1e-3)
  np.testing.assert_allclose(lead, 0.0, atol=1e-3)
  # where the path rests (v = 0) a force moves the phase but not the rate
  rest = ps._replace(v=jnp.zeros(2, F64), rho=jnp.asarray(0.5, F64))
  adv, rho = online.phase_filter(pm, rest, jnp.asarray(-0.001, F64))
  np.testing.assert_allclose(rho, 0.5, rtol=1e-12)
  np.testing.assert_allclose(adv, 0.5 * 0.01 - 2 * 3.0 * 0.01 * 0.001, rtol=1e-12)


class _Replay:
  """An online controller that replays given gains (the time-driven path in online form)."""

  def __init__(self, gains, dt):
    self.g, self.dt = gains, dt

  def init(self):
    return jnp.zeros((), jnp.int32)

  def step(self, i, zeta, t):
    return i + 1, jax.tree.map(lambda v: v[i], self.g), ()


def test_online_loop_replaying_the_gains_is_the_time_driven_loop(planar_model):
  _, _, model, o, r = planar_model
  a, b = task_frames(o[0], r[0])
  times = jnp.arange(0, 401, dtype=F64) * 0.01
  rep = tg.reproduce(model, a, b, times, 0.01 * jnp.eye(4, dtype=F64), dt=0.01,
                     cov_floor=(4e-6, 1e-2, 0.01))
  g = rep.gains._replace(riccati=None, converged=None)
  env = planar.make_env(control_dt=0.01, dtype=F64)
  h = sims.make_human(4.0, dim=2, dtype=F64)
  task = sims.Task(o[0, 0], r[0, 0], o[0, 1], r[0, 1])
  key = jax.random.PRNGKey(3)
  want = jax.jit(lambda g: loop.rollout(planar, env, g, task, h, key))(g)
  got = jax.jit(lambda g: loop.rollout(planar, env, g, task, h, key,
                                       online=_Replay(g, 0.01)))(g)
  for w, v in zip(want.traj, got.traj):
    np.testing.assert_allclose(v, w, rtol=0, atol=1e-12)
  for w, v in zip(want.metrics, got.metrics):
    np.testing.assert_allclose(v, w, rtol=0, atol=1e-12)


@pytest.mark.slow  # 76 s on the loaded 2-core VM; `python -m pytest -m slow` runs it
def test_hsmm_rollout_on_the_planar_robot_follows_a_slow_partner(planar_model):
  """The phase-driven loop end to end (planar, reference-following partner off: own plan),
  against the time-driven one on the same frames and partners at tempo 0.7."""
  from experiments import phase as phase_lib
  demos, X, model, o, r = planar_model
  dt = 0.01
  hs = phase_lib.fit_hsmm(model, X, demos, dt)
  a, b = jax.vmap(task_frames)(o, r)
  times = np.arange(0, 401) * dt
  cost = 0.01 * np.eye(4)
  cfg = _Cfg()
  g = jax.vmap(lambda a1, b1: tg.reproduce(model, a1, b1, jnp.asarray(times), jnp.asarray(
      cost), dt=dt, cov_floor=cfg.control.cov_floor).gains)(a, b)
  g = g._replace(riccati=None, converged=None)
  env = planar.make_env(control_dt=dt, dtype=F64)
  heights = human_lib.reference_height(g.reference, o[:, 0], o[:, 1])
  hum = jax.tree.map(lambda *x: jnp.stack(x), *[
      sims.make_human(4.0, dim=2, peak_height=float(hh), dtype=F64) for hh in heights])
  hum = human_lib.with_tempo(hum, jnp.asarray([0.7, 0.7], F64))
  tasks = sims.Task(o[:, 0], r[:, 0], o[:, 1], r[:, 1])
  keys = jax.random.split(jax.random.PRNGKey(2), 2)
  on = phase_lib.online(cfg, hs, np.asarray(a), np.asarray(b), np.zeros(np.shape(b)), cost,
                        times, F64)
  res_t = sims.rollout_batch(env, g, tasks, hum, keys, compiler_options=sims.FAST_COMPILE)
  res_h = sims_phase.rollout_batch(env, g, tasks, hum, keys, on,
                                   compiler_options=sims.FAST_COMPILE)
  assert bool(np.all(res_h.metrics.finite))
  tau = np.asarray(res_h.online.info.tau)
  prog = phase_lib.progress_error(times, tau, hum)
  prog_t = phase_lib.progress_error(times, np.broadcast_to(times, tau.shape), hum)
  print("phase rms hsmm / time (s):", prog["rms_s"], prog_t["rms_s"],
        "effort:", res_h.metrics.human_effort, res_t.metrics.human_effort)
  # the phase follows the partner better than the clock does, and the person works less
  np.testing.assert_array_less(prog["rms_s"], prog_t["rms_s"])
  np.testing.assert_array_less(res_h.metrics.human_effort, res_t.metrics.human_effort)


@dataclasses.dataclass(frozen=True)
class _Control:
  cov_floor: tuple = (4e-6, 1e-2, 0.01)
  coupling: str = "passive"
  force_gain_bound: float = 0.9
  feedforward: bool = True
  hsmm_beta: float = 0.0
  hsmm_bandwidth: float = 3.0
  hsmm_partner_stiffness: float = 300.0
  hsmm_v0: float = 0.05
  hsmm_window: float = 0.5
  reference: str = "smooth"


@dataclasses.dataclass(frozen=True)
class _Rollout:
  control_dt: float = 0.01
  target_shift_time: float = 2.0
  target_shift_duration: float = 0.5
  partner_tempo: tuple = (0.7, 1.0)


@dataclasses.dataclass(frozen=True)
class _Cfg:
  control: _Control = _Control()
  rollout: _Rollout = _Rollout()


@pytest.mark.slow  # about 65 s on the 2-core VM; `python -m pytest -m slow` runs it
def test_phase_study_runs_both_modes_on_the_same_frames_and_partners(tmp_path):
  """`experiments.phase_study` end to end (arm3, quickstart config, 2 frame sets): both modes
  finite, the moved target's partners re-aimed, the phase tracked within 0.5 s of the
  partner's progress, the outputs written."""
  import json

  from experiments import config as config_lib
  from experiments import phase_study
  config, _ = config_lib.load("quickstart", ("rollout.robot=arm3", "record.enabled=false"))
  conds = {k: phase_study.CONDITIONS[k] for k in ("tempo_1", "target_moved")}
  out = phase_study.study(config, tmp_path, conds, n_frames=2)
  for name in conds:
    c = out["conditions"][name]
    for mode in ("time", "hsmm"):
      assert c[mode]["n_not_finite"] == 0 and c[mode]["n"] == 2
      assert c[mode]["mean_placement_error"] < 0.03
    assert max(c["per_rollout"]["phase_rms_s"]) < 0.5
    assert max(c["per_rollout"]["time_phase_rms_s"]) < 1e-5  # tempo 1: the clock is the truth
  assert json.loads((tmp_path / "metrics.json").read_text())["config"]["n_frames"] == 2
  assert (tmp_path / "phase.png").exists() and (tmp_path / "phase.npz").exists()


def test_phase_keys_are_checked_and_refused_where_not_read():
  from experiments import config as config_lib
  from experiments.config import ConfigError
  config_lib.load("paper", ("control.phase=hsmm", "rollout.partner_tempo=[0.7, 0.75]",
                            "rollout.target_shift=[0, 0.1, 0]"))
  for kind, sets, words in (
      ("paper", ("rollout.partner_tempo=[0.7]",), "rollout.partner_tempo: expected [] or 2"),
      ("paper", ("rollout.partner_tempo=[0.8, 0.7]",), "0 < lo <= hi"),
      ("sweep", ("control.phase=hsmm",), "control.phase: the sweep kind runs time-driven"),
      ("tune", ("rollout.target_shift=[0, 0.1, 0]",), "rollout.target_shift: the tune kind")):
    with pytest.raises(ConfigError, match=words.replace("[", r"\[").replace("]", r"\]")):
      config_lib.load(kind, sets)


@pytest.mark.slow  # about 50 s on the 2-core VM; `python -m pytest -m slow` runs it
def test_reproduce_runs_phase_driven_with_slow_partners():
  """`control.phase = hsmm` in the reproduce kind (arm3, small): the rollouts last until the
  slow partners let go, every one finite, placed within 3 cm."""
  import experiments
  sets = ["rollout.robot=arm3", "rollout.n_rollouts=2", "perturbation.n_frames=1",
          "record.enabled=false", "control.phase=hsmm", "rollout.partner_tempo=[0.7, 0.75]"]
  m = experiments.run("quickstart", overrides=sets)
  assert m["rollouts_not_finite"] == 0 and m["n_rollouts"] == 2
  assert m["placement_error"]["max"] < 0.03
