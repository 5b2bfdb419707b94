"""Closed-loop rollout throughput: vmapped MJX (controller in the loop) vs MuJoCo C on the CPU.

What is timed:
  * `sims.rollout_batch` on the WAM: PD impedance (Eq. (5)) -> OSC (Eq. (2), orientation hold,
    null-space damping, torque clip) -> MJX physics, the partner (model (a)) at the handle and
    the wrist sensor, per physics step; env-steps/s = B * T * n_sub / wall time (after compile).
  * the same model and controller in MuJoCo C: `mj_step1` -> the controller in numpy ->
    `mj_step2` in a Python loop, one process per CPU core (`multiprocessing`), rollouts split
    over them. (`mujoco.rollout` runs open-loop ctrl sequences only, so it cannot host a
    state-feedback controller.)
  * one forward+backward gradient step: d/d log r of the mean rollout loss over a batch,
    through `tpgmm_jax.gains.impedance_gains` (R = r I_6, Eqs. (18)-(22)) and MJX.

Run: `python benchmarks/bench_rollout.py [--batch 64 256] [--horizon 100] [--grad-batch 16]`
(the lead: `--batch 1024 4096 16384 65536 --grad-batch 1024` on a GPU).
"""

import argparse
import multiprocessing as mp
import os
import time

from tpgmm_jax import runtime  # noqa: E402

runtime.setup()  # before jax starts: the jaxlib 0.10 CPU flag, the intra-op pool

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

import sims
from sims import ik, wam
from sims import model as model_lib
from timing import Table, device_line, say, timed
from tpgmm_jax import ImpedanceGains
from tpgmm_jax import gains as gains_lib

CONTROL_DT = 0.02
KP, KD = 150.0, 30.0
OSC = sims.OSCConfig(compensate="bias")


def _reference(tasks, t_steps):
  """(B, T, 9) minimum-jerk straight references start -> target over the horizon."""
  s = np.linspace(0.0, 1.0, t_steps)
  blend = 10 * s**3 - 15 * s**4 + 6 * s**5
  rate = (30 * s**2 - 60 * s**3 + 30 * s**4) / (t_steps * CONTROL_DT)
  x0, x1 = np.asarray(tasks.start_pos), np.asarray(tasks.target_pos)
  ref = np.zeros((x0.shape[0], t_steps, 9), np.float32)
  ref[..., :3] = x0[:, None] + blend[None, :, None] * (x1 - x0)[:, None]
  ref[..., 3:6] = rate[None, :, None] * (x1 - x0)[:, None]
  return ref


def _pd_gains(ref):
  b, t = ref.shape[:2]
  eye = np.broadcast_to(np.eye(3, dtype=np.float32), (b, t, 3, 3))
  z = lambda *s: jnp.zeros(s, jnp.float32)
  return ImpedanceGains(jnp.asarray(ref), jnp.asarray(KP * eye), jnp.asarray(KD * eye),
                        z(b, t, 3, 3), z(b, t, 3), z(b, t, 3, 9), z(b, t, 3), z(b, t, 9, 9),
                        jnp.ones((b, t), bool))


def _problem(env, b, t_steps, seed=0):
  key = jax.random.PRNGKey(seed)
  tasks = sims.sample_tasks(key, b, env.sm)
  humans = sims.sample_humans(jax.random.fold_in(key, 1), b, t_steps * CONTROL_DT)
  return tasks, humans, jax.random.split(jax.random.fold_in(key, 2), b)


def bench_mjx(env, b, t_steps, reps):
  tasks, humans, keys = _problem(env, b, t_steps)
  gains = _pd_gains(_reference(tasks, t_steps))
  t = timed(sims.rollout_batch, env, gains, tasks, humans, keys, repeats=reps)
  res = t.out
  n_bad = sims.summarize(res.metrics)["n_not_finite"]
  return b * t_steps * env.n_sub / t.median_s, t.first_s, n_bad, res, (tasks, humans, gains)


# ---------------------------------------------------------------- MuJoCo C + numpy controller

def _c_rollouts(args):
  """Runs a chunk of rollouts in MuJoCo C; returns (physics steps, final ee positions,
  seconds spent in the loop -- the process start-up and imports are not counted)."""
  (q0s, refs, starts, targets, humans, t_steps, n_sub, rot_des) = args
  t_start = time.perf_counter()
  m = model_lib.load_mj_model("wam")
  m.actuator_ctrllimited[:] = 0
  d = mujoco.MjData(m)
  ee, handle = m.site("ee").id, m.site("handle").id
  obj = m.body("object").id
  limits = np.asarray(wam.TORQUE_LIMITS)
  nv = m.nv
  jp, jr, h = np.zeros((3, nv)), np.zeros((3, nv)), np.zeros((nv, nv))
  dt = m.opt.timestep
  finals = []
  for q0, ref, x_s, x_t, hp in zip(q0s, refs, starts, targets, humans):
    mujoco.mj_resetData(m, d)
    d.qpos[:] = q0
    f_meas = np.zeros(3)
    grip = None
    for step in range(t_steps):
      g_ref = ref[step]
      for sub in range(n_sub):
        t = (step * n_sub + sub) * dt
        mujoco.mj_step1(m, d)
        x = d.site_xpos[ee]
        mujoco.mj_jacSite(m, d, jp, jr, ee)
        xd, om = jp @ d.qvel, jr @ d.qvel
        u = -KP * (x - g_ref[:3]) - KD * (xd - g_ref[3:6])
        rot = d.site_xmat[ee].reshape(3, 3)
        e_rot = 0.5 * np.sum(np.cross(rot.T, rot_des.T), axis=0)
        a_rot = OSC.orient_stiffness * e_rot - OSC.orient_damping * om
        jac = np.vstack([jp, jr])
        mujoco.mj_fullM(m, d, h)
        v_null = -OSC.null_damping * d.qvel
        hinv = np.linalg.solve(h, np.column_stack([jac.T, v_null]))
        a_mat = jac @ hinv[:, :6] + OSC.singular_damping * np.eye(6)
        tau = jac.T @ np.linalg.solve(a_mat, np.concatenate([u, a_rot]))
        tau += v_null - jac.T @ np.linalg.solve(a_mat, jac @ hinv[:, 6])
        tau = np.clip(tau + d.qfrc_bias, -limits, limits)
        # partner, model (a)
        p_h = d.site_xpos[handle]
        if t < hp["grasp_time"] or grip is None:
          grip = (p_h.copy(), p_h - x)
        v_h = xd + np.cross(om, p_h - x)
        f_h = np.zeros(3)
        if hp["grasp_time"] <= t <= hp["release_time"]:
          dur = max(hp["path_end"] - hp["path_start"], 1e-6)
          tau_s = np.clip((t - hp["path_start"]) / dur, 0, 1)
          s = tau_s**3 * (10 - 15 * tau_s + 6 * tau_s**2)
          sd = 30 * tau_s**2 * (1 - tau_s)**2 / dur
          p1 = x_t + grip[1]
          bump = np.sin(np.pi * s)**2
          plan = grip[0] + (p1 - grip[0]) * s + np.array([0, 0, hp["peak_height"] * bump])
          dplan = ((p1 - grip[0]) + np.array(
              [0, 0, hp["peak_height"] * 2 * np.pi * np.sin(np.pi * s) * np.cos(np.pi * s)])) * sd
          w = min((t - hp["grasp_time"]) / hp["ramp"], (hp["release_time"] - t) / hp["ramp"], 1)
          f_h = (0.5 - 0.5 * np.cos(np.pi * w)) * (
              hp["stiffness"] * (plan - p_h) + hp["damping"] * (dplan - v_h))
        d.xfrc_applied[obj, :3] = f_h
        d.xfrc_applied[obj, 3:] = np.cross(p_h - d.xipos[obj], f_h)
        d.ctrl[:] = tau
        mujoco.mj_step2(m, d)
        f_meas = -d.cfrc_int[obj, 3:] - m.body_mass[obj] * m.opt.gravity
    mujoco.mj_forward(m, d)
    finals.append(d.site_xpos[ee].copy())
  return len(q0s) * t_steps * n_sub, np.array(finals), time.perf_counter() - t_start


def bench_c(env, res, problem, n_roll, t_steps, procs):
  tasks, humans, gains = problem
  q0s = np.asarray(res.traj.q[:n_roll, 0], np.float64)
  refs = np.asarray(gains.reference[:n_roll], np.float64)
  hp = [{k: float(np.asarray(v)[i]) for k, v in humans._asdict().items()
         if not k.startswith("pulse")} for i in range(n_roll)]
  rot_des = np.asarray(ik.home_orientation(env.sm), np.float64)
  chunks = np.array_split(np.arange(n_roll), procs)
  jobs = [(q0s[c], refs[c], np.asarray(tasks.start_pos)[c], np.asarray(tasks.target_pos)[c],
           [hp[i] for i in c], t_steps, env.n_sub, rot_des) for c in chunks if len(c)]
  with mp.get_context("spawn").Pool(len(jobs)) as pool:
    out = pool.map(_c_rollouts, jobs)
  wall = max(o[2] for o in out)  # the processes run concurrently
  steps = sum(o[0] for o in out)
  finals = np.concatenate([o[1] for o in out])
  # agreement with MJX (float32) at the final state, a sanity check of "same controller"
  x_mjx = np.asarray(res.traj.x[:n_roll, -1], np.float64)
  return steps / wall, float(np.max(np.linalg.norm(finals - x_mjx, axis=1)))


def bench_c_open_loop(n_roll, n_steps, procs):
  """Physics alone: `mujoco.rollout` (multithreaded C) with open-loop ctrl = the home pose's
  gravity torques, an upper bound for MuJoCo C without a Python controller."""
  from mujoco import rollout as mj_rollout  # pylint: disable=g-import-not-at-top
  m = model_lib.load_mj_model("wam")
  d = mujoco.MjData(m)
  d.qpos[:] = wam.HOME_QPOS
  mujoco.mj_forward(m, d)
  state = np.zeros(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS))
  mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
  states = np.tile(state, (n_roll, 1))
  ctrl = np.tile(d.qfrc_bias, (n_roll, n_steps, 1))
  datas = [mujoco.MjData(m) for _ in range(procs)]
  with mj_rollout.Rollout(nthread=procs) as r:
    r.rollout(m, datas, states, ctrl)  # warm-up
    t0 = time.perf_counter()
    r.rollout(m, datas, states, ctrl)
    wall = time.perf_counter() - t0
  return n_roll * n_steps / wall


def bench_grad(env, b, t_steps):
  tasks, humans, keys = _problem(env, b, t_steps, seed=1)
  ref = _reference(tasks, t_steps)
  var = jnp.asarray([1e-4] * 3 + [1e-2] * 3 + [1.0] * 3, jnp.float32)
  cov = jnp.broadcast_to(jnp.diag(var), (t_steps, 9, 9))
  ref_j = jnp.asarray(ref)

  def loss(log_r):
    def one(ref_b, task, human, key):
      g = gains_lib.impedance_gains(ref_b, cov, jnp.exp(log_r) * jnp.eye(6, dtype=jnp.float32),
                                    dt=CONTROL_DT)
      res = sims.rollout(env, g, task, human, key)
      return res.metrics.placement_error**2 + 1e-4 * res.metrics.robot_effort
    return jnp.mean(jax.vmap(one)(ref_j, tasks, humans, keys))

  vg = jax.jit(jax.value_and_grad(loss))
  x = jnp.asarray(np.log(0.01), jnp.float32)
  t = timed(vg, x, repeats=1)
  value, grad = t.out
  return t.median_s, t.first_s, float(value), float(grad)


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--batch", type=int, nargs="+", default=[64, 256])
  p.add_argument("--horizon", type=int, default=100, help="control steps T per rollout")
  p.add_argument("--reps", type=int, default=2)
  p.add_argument("--c-rollouts", type=int, default=0,
                 help="rollouts run in MuJoCo C (default: 2 per process)")
  p.add_argument("--grad-batch", type=int, default=16)
  p.add_argument("--grad-horizon", type=int, default=50)
  p.add_argument("--no-grad", action="store_true", help="skip the gradient step")
  a = p.parse_args()
  env = sims.make_env("wam", control_dt=CONTROL_DT, osc=OSC)
  procs = os.cpu_count() or 1
  say(device_line())
  say(f"WAM, physics dt {env.physics_dt}s, control dt {env.control_dt}s, T = {a.horizon} "
      f"control steps ({a.horizon * env.n_sub} physics steps) per rollout, float32")
  rows, last = [], None
  for b in a.batch:
    sps, comp, bad, res, prob = bench_mjx(env, b, a.horizon, a.reps)
    say(f"  MJX batch {b:,}: {sps:,.0f} env-steps/s (compile {comp:.0f} s, {bad} not finite)")
    rows.append((b, sps, comp, bad))
    last = (res, prob, b)
  n_c = a.c_rollouts or min(2 * procs, last[2])
  c_sps, c_err = bench_c(env, last[0], last[1], n_c, a.horizon, procs)
  say(f"MuJoCo C + numpy controller, {procs} processes, {n_c} rollouts: "
      f"{c_sps:,.0f} steps/s (final ee within {c_err * 1e3:.2f} mm of MJX's)")
  open_sps = bench_c_open_loop(max(8, 2 * procs), a.horizon * env.n_sub, procs)
  say(f"MuJoCo C physics alone (mujoco.rollout, open-loop ctrl, {procs} threads): "
      f"{open_sps:,.0f} steps/s")
  table = Table(["batch", "MJX env-steps/s", "x MuJoCo C (all cores)", "compile s",
                 "not finite"])
  for b, sps, comp, bad in rows:
    table.row(f"{b:,}", f"{sps:,.0f}", f"{sps / c_sps:.2f}", f"{comp:.0f}", bad)
  if a.no_grad:
    return
  g_s, g_comp, val, grad = bench_grad(env, a.grad_batch, a.grad_horizon)
  say(f"grad step (d loss / d log r through impedance_gains + MJX), batch {a.grad_batch}, "
      f"T = {a.grad_horizon}: {g_s * 1e3:.0f} ms (compile {g_comp:.0f} s); "
      f"forward only at that size ~ "
      f"{a.grad_batch * a.grad_horizon * env.n_sub / rows[0][1] * 1e3:.0f} ms "
      f"(from the batch-{rows[0][0]} rate); loss {val:.4g}, grad {grad:.3g}")


if __name__ == "__main__":
  main()
