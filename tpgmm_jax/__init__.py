"""tpgmm-jax: task-parameterized GMMs, GMR and optimal impedance gains in JAX.

Implements Rozo et al., "Learning Optimal Controllers in Human-robot Cooperative
Transportation Tasks with Position and Force Constraints" (IROS 2015). Every function acts on
one instance and is not jitted: callers `jax.jit` and `jax.vmap`.
"""

from tpgmm_jax import _xla_cpu

_xla_cpu.configure()

from tpgmm_jax.types import GMM, TPGMM, ImpedanceGains  # noqa: E402

# --- learning (Section IV): exports added by the TP-GMM / GMR modules ---
from tpgmm_jax.em import FitInfo, e_step, fit, m_step, mean_log_likelihood  # noqa: E402
from tpgmm_jax.frames import task_frames, to_frames  # noqa: E402
from tpgmm_jax.gmr import gmr, gmr_trajectory  # noqa: E402
from tpgmm_jax.kmeans import init_kmeans, init_time_slices  # noqa: E402
from tpgmm_jax.product import product  # noqa: E402
from tpgmm_jax.selection import bic, n_parameters  # noqa: E402

# --- control (Section V): exports added by the Riccati / gains modules ---
from tpgmm_jax.care import CareResult, count_failed, solve_care, solve_care_result  # noqa: E402
from tpgmm_jax.dare import solve_dare, solve_dare_result  # noqa: E402
from tpgmm_jax.gains import (  # noqa: E402
    impedance_gains, precision_from_covariance, r_from_cholesky, r_from_log_diag)
from tpgmm_jax.lqr import LqrSolution, riccati_ode, tracking_recursion  # noqa: E402
from tpgmm_jax.system import discretize, force_augmented_system  # noqa: E402
