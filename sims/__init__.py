"""sims: the simulated robot side of the paper (Sections III and VI) in MJX.

The robots, siblings behind one interface (`robots`: the arms `robots.arm`, WAM and arm3,
and the planar robot `robots.planar`), the closed loop they share (`robots.loop`, run by
`rollout`), the arms' model carrying an object (`model`), operational-space control Eq. (2)
(`control`), the wrist force sensor (`sensing`), the human partner (`human`) and the
simulated teacher's demonstrations (`demos`; planar ones: `planar_demos`).
Scripts call `tpgmm_jax.runtime.setup()` before their first jax computation (importing sets
nothing).
"""

import contextlib as _contextlib
import io as _io

with _contextlib.redirect_stdout(_io.StringIO()):  # mujoco.mjx prints "Failed to import
  from mujoco import mjx as _mjx  # noqa: E402,F401  (mujoco_)warp" on stdout: not ours to show

from sims.control import OSCConfig  # noqa: E402
from sims.env import Env, make_env  # noqa: E402
from sims.human import HumanParams, make_human, sample_humans  # noqa: E402
from sims.model import SimModel, build_model  # noqa: E402
from sims.demos import Demos, generate_demos  # noqa: E402
from sims.rollout import (FAST_COMPILE, Metrics, RolloutResult, Trajectory, rollout,  # noqa: E402
                          rollout_batch, summarize)
from sims import robots  # noqa: E402
from sims.tasks import Task, check_task, sample_tasks  # noqa: E402
