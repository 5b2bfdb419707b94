"""The simulated robots, each one implementation of one interface, generic in d.

  `arm`     the 7-DOF Barrett WAM ("wam") and the 3-joint test arm ("arm3"): MJCF arms
            carrying a plank with the partner at its handle (d = 3);
  `planar`  a point mass on two slide joints, for planar demonstrations (d = 2);
  `shaped`  an arm's task-space plant, Eq. (16) `xdd = u + f` with the arm's partner, no
            MJX (`shaped.from_arm(env)`; the tuner's gradient, `tune.gradient`).

A robot module gives:
  make_env(...)                          its env (a frozen pytree: `dim`, `dtype`,
                                         `physics_dt`, `control_dt`, `n_sub`, `vel_limit`,
                                         `ik_tol`, `checkpoint`, `reach`); keys of another
                                         robot's are refused (ValueError naming the key)
  PARTNER                                its default rollout partner: plan | reference
  TEACHER                                whether the simulated teacher demonstrates on it
  initial_pose(env, x)                   joints putting the end-effector at x
  adapt(env, data, mass=, force_limit=, speed_limit=)   the env sized for demonstrations
  start(env, gains, task, human, q0)     the initial `loop.State`, IK residual, a constant
  physics_step(env, state, const, g, t, task, human, f_b, key) -> `loop.Step`
  check_tasks(env, tasks), reachable(env, points)       frames it can take (before tracing)
  to_world(x), to_world_rotation(r)      task space -> the world's 3-D (recording, figures)
  body_poses(env, q), link_geoms(env)    its bodies, for the recording
  mobility(env, q, lift)                 the end-effector's mobility Lambda^-1 (1/kg)
  sizes(env)                             the sizes a run reports (planar: mass, force limit)
and `sims.robots.loop` runs the closed loop, the batch and the metrics for all of them.
"""

from sims.robots import arm, planar, shaped

ROBOTS = {"wam": arm, "arm3": arm, "planar": planar}


def of(env):
  """The robot module of an env."""
  if isinstance(env, planar.PlanarEnv):
    return planar
  return shaped if isinstance(env, shaped.ShapedEnv) else arm


def make_env(robot: str, **kwargs):
  """The env of `robot` (a name of ROBOTS) with that module's `make_env(**kwargs)`.

  Raises:
    ValueError: an unknown robot (the known ones listed).
  """
  if robot not in ROBOTS:
    raise ValueError(f"robot: expected one of {', '.join(ROBOTS)}, got {robot!r}")
  if ROBOTS[robot] is arm:
    return arm.make_env(robot, **kwargs)
  return planar.make_env(**kwargs)
