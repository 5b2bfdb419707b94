"""The config schema: one frozen dataclass per TOML section, every key a typed `opt`.

Every key has a type, a default, a meaning and a unit (the `doc` of its field) and, where it
makes sense, a range (`lo`, `hi`) or a set of `choices`; `experiments.config_check` enforces
them. To add a key, add a field with `opt(...)` to its section: loading, overrides, `keys`,
the resolved `config.toml` and the shipped-config tests pick it up.
"""

import dataclasses


class ConfigError(ValueError):
  """A config, override or input-file error; its message is one line naming the key."""


def opt(default, doc: str, *, lo=None, hi=None, lo_open=False, choices=None, min_len=0):
  """A config field: its default, its documentation (meaning and unit) and its valid range."""
  meta = dict(doc=doc, lo=lo, hi=hi, lo_open=lo_open, choices=choices, min_len=min_len)
  return dataclasses.field(default=default, metadata=meta)



@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
  kind: str = opt("quickstart", "what to run: quickstart | paper | sweep | tune",
                  choices=("quickstart", "paper", "sweep", "tune"))
  seed: int = opt(0, "seed of every random draw (demonstrations, init, frames, noise)", lo=0)
  dtype: str = opt("float32", "floating-point type of the computation",
                   choices=("float32", "float64"))
  fast_compile: bool = opt(False, "compile with XLA's cheap optimization level: faster "
                           "compile, slower run (tiny runs, where compiling dominates)")
  compile_ahead: str = opt("auto", "compile the later stages (EM, controllers, rollouts) in "
                           "a background thread while the simulated teacher demonstrates "
                           "(experiments/ahead.py; the results do not change): auto (on with "
                           "an accelerator or >= 4 CPU cores) | on | off",
                           choices=("auto", "on", "off"))


@dataclasses.dataclass(frozen=True)
class DemosConfig:
  source: str = opt("sim", "where demonstrations come from: sim (simulated teacher) | npz",
                    choices=("sim", "npz"))
  path: str = opt("", "npz file with data (N, T, D), A, b (source = npz); relative paths are "
                  "relative to the config file")
  n_demos: int = opt(5, "N, number of demonstrations (source = sim)", lo=1)
  heldout: tuple[int, ...] = opt((), "indices of demonstrations left out of learning and "
                                 "reproduced on their own frames, each compared with what the "
                                 "person did (metrics heldout; docs/robots.md); [] = none",
                                 lo=0)
  n_steps: int = opt(200, "T, samples recorded per demonstration (source = sim)", lo=5)
  duration: float = opt(10.0, "length of one demonstration, s (source = sim)", lo=0.0,
                        lo_open=True)
  # The simulated teacher's sources of variability (`sims.demos.Variability`; docs/teacher.md, "The
  # simulated teacher's sources of variability"). [] = the teacher's default rule.
  approach_timing: tuple[float, ...] = opt((), "s, half-width of the jitter of when the "
                                           "teacher's hand reaches the handle; [] = 2 % of "
                                           "the duration (source = sim)", lo=0.0)
  carry_timing: tuple[float, ...] = opt((), "s, half-width of the jitter of the carry's start "
                                        "and end; [] = 2 % of the duration", lo=0.0)
  release_timing: tuple[float, ...] = opt((), "s, half-width of the jitter of the retreat "
                                          "after the release; [] = 2 % of the duration", lo=0.0)
  approach_distance: float = opt(0.0, "m, half-width of where along its direction the reach "
                                 "starts", lo=0.0)
  approach_elevation: tuple[float, ...] = opt((), "rad, the approach direction above the "
                                              "horizontal in frame S; [] = pi/4")
  retreat_elevation: tuple[float, ...] = opt((), "rad, the retreat direction above the "
                                             "horizontal in frame T; [] = atan(2)")
  grasp_offset: float = opt(0.0, "m, std per axis of where the hand takes the handle", lo=0.0)
  height: tuple[float, ...] = opt((), "m, [lo, hi] of the carry's peak height (uniform); "
                                  "[] = 8-17 % of the reach", lo=0.0)
  lateral: float = opt(0.0, "m, std of the carry's sideways excursion at mid-carry", lo=0.0)
  partner_lag: tuple[float, ...] = opt((), "s, [lo, hi] of the partner's timing lag behind "
                                       "the teacher; [] = -1 to 4 % of the duration")
  partner_height: tuple[float, ...] = opt((), "m, std of the partner's peak-height error; "
                                          "[] = 1 % of the reach", lo=0.0)
  partner_lateral: float = opt(0.0, "m, std of the partner's sideways excursion", lo=0.0)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
  n_components: int = opt(7, "K, Gaussian components of the TP-GMM", lo=1)
  reg: float = opt(1e-4, "regularization added to every covariance after the M-step "
                   "(units of the data squared)", lo=0.0)
  tol: float = opt(1e-6, "EM stops when the mean per-datapoint log-likelihood gains less", lo=0.0)
  max_iter: int = opt(100, "maximum EM iterations", lo=1)
  init: str = opt("time_slices", "EM initialization: time_slices (K equal bins of time) | "
                  "kmeans (k-means in the frames, the paper's; docs/closed_loop.md)",
                  choices=("time_slices", "kmeans"))
  path: str = opt("", "a saved model.npz (a run folder's) to reuse instead of learning: its "
                  "demonstrations, TP-GMM and fit are loaded and EM is skipped (n_components "
                  "and the EM keys are then unused); '' learns")


@dataclasses.dataclass(frozen=True)
class ControlConfig:
  r: float = opt(0.01, "scale r of the control cost R = blockdiag(R^u, R^v), Eq. (18)",
                 lo=0.0, lo_open=True)
  ratio: float = opt(0.1, "R^v : R^u, the human-effort weight relative to the robot's; sets "
                     "K^F, hence the mass the person feels, 1 / (1 - K^F) (docs/compliance.md)",
                     lo=0.0, lo_open=True)
  shape: tuple[float, ...] = opt((1.0, 1.0, 1.0), "relative diagonal of R^u and R^v along "
                                 "x1, x2, x3 (multiplies r)", lo=0.0, lo_open=True, min_len=1)
  horizon: str = opt("infinite", "Riccati mode: infinite (one CARE per step, as the paper) | "
                     "finite (discrete backward recursion) | finite_ode (Riccati ODE)",
                     choices=("infinite", "finite", "finite_ode"))
  feedforward: bool = opt(True, "use the feedforward term d_t of Eq. (22)")
  reference: str = opt("smooth", "the reference fed to Eq. (22): smooth (the path that best "
                       "explains GMR's position and velocity, trajectory-GMM retrieval) | "
                       "derivative (GMR's position, its exact derivatives) | gmr (GMR's own "
                       "velocity: inconsistent) (tpgmm_jax.reproduction)",
                       choices=("smooth", "derivative", "gmr"))
  cov_floor: tuple[float, ...] = opt((4e-6, 1e-2, 0.01), "variances added to the GMR "
                                     "covariance's diagonal before Q = Sigma^-1 (Eq. 18): "
                                     "[position m^2, velocity (m/s)^2, force N^2]: 2 mm "
                                     "(how precisely a person places the object), a tenth "
                                     "of the carry's speed "
                                     "(10 cm/s, damping ratio <= 3), the F/T sensor's "
                                     "resolution (0.1 N) (docs/compliance.md); 0 disables",
                                     lo=0.0, min_len=3)
  coupling: str = opt("passive", "force-motion coupling of the gains: passive (the (x, xd)-f "
                      "cross-covariance dropped before Q, sym(K^F) <= force_gain_bound) | "
                      "full (the paper's Eq. 18 unchanged)", choices=("passive", "full"))
  force_gain_bound: float = opt(0.9, "passive coupling: safety clip on the largest eigenvalue "
                                "of sym(K^F) (0.9: the person never feels more than 10 times the "
                                "unit mass; 1: the robot may cancel a push, never push back)",
                                lo=0.0, lo_open=True)
  phase: str = opt("time", "what drives the reproduction: time (GMR on t, the paper) | hsmm "
                   "(each control step's reference and gains at the phase the partner's "
                   "force implies, the TP-HSMM's durations on its clock; docs/hsmm.md)",
                   choices=("time", "hsmm"))
  hsmm_beta: float = opt(0.0, "hsmm: temper of the observation term [0-1] (0: none, the "
                         "phase follows the partner's force alone; the robot's own x, xd "
                         "confirm whatever phase it tracks): 1 counts each control step as "
                         "independent", lo=0.0, hi=1.0)
  hsmm_bandwidth: float = opt(5.0, "hsmm: bandwidth of the phase filter (1/s): how fast the "
                              "phase follows the partner's lead the force implies", lo=0.0,
                              lo_open=True)
  hsmm_partner_stiffness: float = opt(300.0, "hsmm: N/m, the partner's arm stiffness the "
                                      "robot reads the partner's lead with (a lead of delta s "
                                      "pulls with stiffness x speed x delta)", lo=0.0,
                                      lo_open=True)
  hsmm_v0: float = opt(0.1, "hsmm: m/s, the path speed below which a force implies little "
                       "lead (at rest a pull says nothing of timing)", lo=0.0, lo_open=True)
  hsmm_window: float = opt(0.5, "hsmm: s, half-width of the path's chord the partner's lead "
                           "is read along", lo=0.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
  robot: str = opt("wam", "simulated robot: wam (7-DOF Barrett WAM) | arm3 (3-joint test arm) "
                   "| planar (a point mass on two slide joints, for planar demonstrations, "
                   "D = 7, from an npz; sims.planar)", choices=("wam", "arm3", "planar"))
  n_rollouts: int = opt(4, "B, closed-loop reproductions with randomized new frames (each "
                        "as long as the demonstrations)", lo=1)
  physics_dt: float = opt(0.002, "MuJoCo time step, s", lo=0.0, lo_open=True)
  control_dt: float = opt(0.01, "controller update period (>= physics_dt), s", lo=0.0,
                          lo_open=True)
  frame_jitter: float = opt(0.1, "new start/target positions: uniform offset per axis, m",
                            lo=0.0)
  angle_jitter: float = opt(0.2, "new start/target orientations: uniform yaw offset, rad",
                            lo=0.0)
  human: str = opt("bell", "partner model: bell (minimum-jerk carrier) | optimal (Eq. 19)",
                   choices=("bell", "optimal"))
  force_noise: float = opt(0.0, "std of the noise on the sensed force, N", lo=0.0)
  inertia_shaping: bool = opt(True, "add J^T (Lambda [f; 0] - [f; m_f]) so that xdd = u + f "
                              "(Eq. 16)")
  force_feedback: str = opt("compensated", "the wrist force f of the state, recorded in the "
                            "demonstrations and fed back: compensated (the partner's force: "
                            "payload inertia and tare removed) | tared (zeroed at the lift, "
                            "the object's inertia still in it)", choices=("compensated", "tared"))
  object_mass: float = opt(0.0, "kg, the carried plank's mass in the rollouts (WAM; 0: the "
                           "model's 1 kg, as in the simulated demonstrations)", lo=0.0)
  payload_error: float = opt(0.0, "relative error of the wrist sensor's payload model (0.05: "
                             "it compensates 5 % too much mass and inertia)", lo=-0.5, hi=0.5)
  partner_lag: tuple[float, ...] = opt((), "s, [lo, hi] of the rollout partner's timing lag "
                                       "behind the reference (negative: leads); [] = the "
                                       "demonstrations' partners' (-1 to 4 % of the duration)")
  partner: str = opt("auto", "the rollout partner's plan: plan (their own bell-shaped carry "
                     "along the reference's height, as the simulated teacher's partner) | "
                     "reference (carries along the learned reference with its force, as "
                     "recordings' partners did) | auto (the robot's: plan for the arms, "
                     "reference for planar)", choices=("auto", "plan", "reference"))
  mass: float = opt(0.0, "kg, the planar robot's mass; 0 = the mass the demonstrated force "
                    "moves (f ~ m a + c v; docs/robots.md)", lo=0.0)
  force_limit: float = opt(0.0, "N per axis, the planar robot's actuator limit; 0 = twice the "
                           "force the demonstrated motion needs with that mass", lo=0.0)
  speed_limit: float = opt(0.0, "speed beyond which a rollout counts as unstable (the arms: "
                           "joint rad/s, 0 = 50; planar: m/s, 0 = three times the "
                           "demonstrated peak speed)", lo=0.0)
  partner_tempo: tuple[float, ...] = opt((), "[lo, hi], the partner's carrying speed "
                                         "relative to the demonstrations, drawn per rollout "
                                         "(1 = as demonstrated); [] = 1", lo=0.0, lo_open=True)
  partner_pause: tuple[float, ...] = opt((), "s, [lo, hi] of a halt of the partner's plan at "
                                         "the middle of their carry, drawn per rollout; [] = "
                                         "none", lo=0.0)
  target_shift: tuple[float, ...] = opt((), "m, [dx, dy, dz] the target frame moves by during "
                                        "the carry (the product of Gaussians follows it at "
                                        "every control step; the partner sees it); [] = none")
  target_shift_time: float = opt(5.0, "s, when the target starts to move", lo=0.0)
  target_shift_duration: float = opt(0.5, "s, how long the move takes (minimum jerk; 0: a "
                                     "jump)", lo=0.0)


@dataclasses.dataclass(frozen=True)
class FramesConfig:
  path: str = opt("", "npz of the task parameters to reproduce for: A (B, P, D, D), b (B, P, "
                  "D) as tpgmm_jax.to_frames takes them (frames 0 and 1: start and target); "
                  "'' = rollout.n_rollouts draws around the demonstrations' frames")


@dataclasses.dataclass(frozen=True)
class PerturbationConfig:
  enabled: bool = opt(True, "run the perturbation experiment of Fig. 7")
  axes: tuple[int, ...] = opt((1, 3), "axes pushed, one run each (1 = x1, 2 = x2, 3 = x3)",
                              lo=1, hi=3, min_len=1)
  time: float = opt(0.5, "centre of the pulse, as a fraction of the duration", lo=0.0, hi=1.0)
  magnitude: float = opt(10.0, "peak force of the pulse, N", lo=0.0)
  width: float = opt(0.3, "length of the pulse, s", lo=0.0, lo_open=True)
  n_frames: int = opt(0, "new frame sets also pushed along each axis (with their own partner "
                      "and noise), so that the Fig. 7 claim is measured over 1 + n_frames "
                      "reproductions (metrics paper_claims); at most rollout.n_rollouts; 0: "
                      "the nominal frames only", lo=0)


@dataclasses.dataclass(frozen=True)
class RecordConfig:
  enabled: bool = opt(True, "write the Rerun recording (recording.rrd)")
  n_sample: int = opt(4, "rollouts logged in full; the rest only as statistics", lo=0)
  robot: bool = opt(True, "log the robot's links from the simulation")
  stride: int = opt(1, "log every stride-th time step of trajectories", lo=1)


@dataclasses.dataclass(frozen=True)
class SweepConfig:
  r_scales: tuple[float, ...] = opt((0.001, 0.01, 0.1), "grid of r (R = r * shape), "
                                    "unitless weights", lo=0.0, lo_open=True, min_len=1)
  ratios: tuple[float, ...] = opt((0.1, 1.0, 10.0), "grid of R^v : R^u", lo=0.0, lo_open=True,
                                  min_len=1)
  shapes: tuple[tuple[float, ...], ...] = opt(((1.0, 1.0, 1.0),), "grid of diagonal shapes "
                                              "along x1, x2, x3", lo=0.0, lo_open=True,
                                              min_len=1)
  n_components: tuple[int, ...] = opt((3, 5, 7), "grid of K (BIC reported per K)", lo=1,
                                      min_len=1)
  n_rollouts: int = opt(4096, "rollouts per grid point, randomized frames", lo=1)
  confidence: float = opt(0.95, "level of the confidence intervals in sweep.csv", lo=0.0,
                          hi=1.0, lo_open=True)
  min_finite_fraction: float = opt(0.9, "a grid point is ranked (eligible as best) only when "
                                   "at least this fraction of its rollouts is valid (stable, "
                                   "started where asked)", lo=0.0, hi=1.0)
  n_devices: int = opt(0, "devices to shard over; 0 = all of the machine", lo=0)
  chunk_size: int = opt(4096, "rollouts vmapped at once per device (bounds memory); 0 = all "
                        "of a device's share at once", lo=0)
  max_unstable: int = opt(0, "a ranked point has at most this many unstable rollouts",
                          lo=0)
  max_placement: float = opt(0.012, "a ranked point's mean placement error is at most this, m",
                             lo=0.0, lo_open=True)
  max_saturation: float = opt(0.002, "a ranked point's mean fraction of torque-saturated "
                              "physics steps is at most this", lo=0.0, hi=1.0)
  max_peak_force: float = opt(20.0, "a ranked point's mean peak partner force is at most "
                              "this, N", lo=0.0, lo_open=True)


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
  kind: str = opt("weighted", "the problem: weighted (a sum of four scaled terms) | "
                  "constrained (the partner's effort under a tracking budget and a felt-mass "
                  "bound); experiments/objective.py", choices=("weighted", "constrained"))
  placement_scale: float = opt(0.01, "placement error that scores 1 (term (e_place / scale)^2), m",
                               lo=0.0, lo_open=True)
  tracking_scale: float = opt(0.01, "RMS tracking error that scores 1, m", lo=0.0, lo_open=True)
  force_scale: float = opt(5.0, "the partner's RMS active force that scores 1, N", lo=0.0,
                           lo_open=True)
  accel_scale: float = opt(5.0, "the robot's RMS command u (Eq. 16: xdd = u + f) that scores "
                           "1, m/s^2", lo=0.0, lo_open=True)
  failure_penalty: float = opt(100.0, "score of a rollout that went unstable or did not start "
                               "where asked (100: a 10 cm placement error), unitless", lo=0.0)
  tracking_budget: float = opt(0.005, "constrained: the RMS tracking error the robot may "
                               "reach before it is penalized, m", lo=0.0, lo_open=True)
  placement_budget: float = opt(0.005, "constrained: the controller's share of the placement "
                                "error (|x - xbar| at the release) allowed before it is "
                                "penalized, m", lo=0.0, lo_open=True)
  felt_mass_max: float = opt(4.0, "constrained: the largest felt mass 1 / (1 - K^F_ii) (mean "
                             "while carrying, worst axis) before it is penalized, kg per kg "
                             "of the unit-mass model", lo=1.0, lo_open=True)
  penalty: float = opt(10.0, "constrained: weight w of the squared constraint violations",
                       lo=0.0)


@dataclasses.dataclass(frozen=True)
class TuneConfig:
  optimizer: str = opt("adam", "optax optimizer", choices=("adam", "sgd", "adamw", "lbfgs"))
  learning_rate: float = opt(0.05, "learning rate (on log R)", lo=0.0, lo_open=True)
  steps: int = opt(50, "gradient steps", lo=1)
  parameterization: str = opt("log_diag", "how R is tuned: log_diag (constant diagonal) | "
                              "cholesky (constant full) | time_basis (a diagonal R_t, log R_t "
                              "on tune.n_basis Bernstein polynomials of time)",
                              choices=("log_diag", "cholesky", "time_basis"))
  n_basis: int = opt(4, "time_basis: J, basis functions of time per diagonal entry (1: "
                     "constant R)", lo=1)
  init: str = opt("config", "where tuning starts: config (control.r, ratio, shape) | "
                  "grid_best (the constant grid's best point on the training frames: a grid "
                  "search, then the gradient from there)", choices=("config", "grid_best"))
  n_train_frames: int = opt(64, "training start/target frame pairs", lo=1)
  n_validation_frames: int = opt(0, "of the training frames, the last ones held back as a "
                                 "validation split: a step is accepted only if their J does "
                                 "not rise either (early stopping); 0 = none", lo=0)
  n_heldout_frames: int = opt(256, "held-out frame pairs (reported against r = 0.01 I)", lo=1)
  smooth_constraints: bool = opt(False, "constrained objective: the tuner's J estimates each "
                                 "squared hinge's mean on new frames by a Gaussian kernel of "
                                 "Silverman's bandwidth over the training rollouts")
  chance_constraints: bool = opt(False, "constrained objective: the tuner's J takes each "
                                 "budget on its figure's one-sided 95 % prediction bound "
                                 "for a new frame over the training rollouts (mean + t s "
                                 "sqrt(1 + 1/n)): the budgets hold on 19 new frames in 20")
  gradient: str = opt("auto", "where the gradient is taken: shaped (through the arm's "
                      "task-space plant of Eq. (16), sims.robots.shaped, corrected to the arm's "
                      "figures at each accepted step; J and every acceptance stay the arm's) | "
                      "arm (through the MJX rollouts) | auto (shaped on an arm with inertia "
                      "shaping and the compensated force, else arm)",
                      choices=("auto", "arm", "shaped"))
  checkpoint: bool = opt(True, "jax.checkpoint the rollout (memory for recompute)")
  n_devices: int = opt(0, "devices to shard over; 0 = all of the machine", lo=0)
  grid_r: tuple[float, ...] = opt((0.001, 0.003, 0.01, 0.03, 0.1), "the constant grid "
                                  "R = blockdiag(r I, ratio r I) evaluated beside the tuned R "
                                  "(its best point chosen on the training frames): r values; "
                                  "[] = none", lo=0.0, lo_open=True)
  grid_ratios: tuple[float, ...] = opt((1.0,), "the constant grid's R^v : R^u values",
                                       lo=0.0, lo_open=True, min_len=1)
  step_timeout: float = opt(1800.0, "watchdog: end the run with a message when one device "
                            "call (a gradient step, compile included) takes longer, s; 0 = off",
                            lo=0.0)


@dataclasses.dataclass(frozen=True)
class VerdictConfig:
  """The physical bounds a run is judged by (`experiments.verdict`): outside any, it ends
  with exit 3 and a banner naming the bound (`--allow-unstable`: exit 0, the banner stays)."""
  max_unstable_fraction: float = opt(0.05, "fraction of the rollouts that may go unstable "
                                     "(tune: fail, unstable or not started)", lo=0.0, hi=1.0)
  max_ik_failed_fraction: float = opt(0.05, "fraction of the rollouts whose start pose the "
                                      "IK may miss (new frames out of the arm's reach)",
                                      lo=0.0, hi=1.0)
  max_riccati_failed: int = opt(0, "Riccati solves that may fail (reproduce: control steps; "
                                "sweep: rollouts with a failed step, per grid point)", lo=0)
  max_saturation: float = opt(0.05, "mean fraction of physics steps with a joint at its "
                              "torque limit (Eq. 16's xdd = u + f holds only unsaturated)",
                              lo=0.0, hi=1.0)
  max_spectral_radius: float = opt(1.0, "the linearized physics-step loop with the partner "
                                   "(stability.max_spectral_radius) must stay below this; "
                                   "1: the sampled loop diverges", lo=0.0, lo_open=True)
  min_coupled_stiffness: float = opt(0.0, "1/s^2, robot and partner's static stiffness "
                                     "(stability.min_coupled_stiffness) must stay above this "
                                     "(<= 0: statically unstable pair)")
  max_peak_force: float = opt(100.0, "N, mean over the rollouts of the partner's peak wrist "
                              "force (about the push a person sustains with both arms; the "
                              "1 kg object's weight is 10 N)", lo=0.0, lo_open=True)
  max_placement_error: float = opt(0.05, "m, mean placement error at the target (5x the "
                                   "1 cm position resolution of control.cov_floor)", lo=0.0,
                                   lo_open=True)


@dataclasses.dataclass(frozen=True)
class Config:
  """A whole experiment. Sections not used by `experiment.kind` keep their defaults."""
  experiment: ExperimentConfig = ExperimentConfig()
  demos: DemosConfig = DemosConfig()
  model: ModelConfig = ModelConfig()
  control: ControlConfig = ControlConfig()
  rollout: RolloutConfig = RolloutConfig()
  frames: FramesConfig = FramesConfig()
  perturbation: PerturbationConfig = PerturbationConfig()
  record: RecordConfig = RecordConfig()
  sweep: SweepConfig = SweepConfig()
  objective: ObjectiveConfig = ObjectiveConfig()
  tune: TuneConfig = TuneConfig()
  verdict: VerdictConfig = VerdictConfig()

