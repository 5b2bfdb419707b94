"""tpgmm-jax: task-parameterized GMMs, GMR and optimal impedance gains in JAX.

Implements Rozo et al., "Learning Optimal Controllers in Human-robot Cooperative
Transportation Tasks with Position and Force Constraints" (IROS 2015). Every function acts on
one instance and is not jitted: callers `jax.jit` and `jax.vmap`. Importing it changes no
environment variable and no jax setting; entry points call `tpgmm_jax.runtime.setup()` before
their first computation (the CPU flags jaxlib needs).
"""

from tpgmm_jax import runtime
from tpgmm_jax.types import GMM, TPGMM, ImpedanceGains

# --- learning (Section IV): exports added by the TP-GMM / GMR modules ---
from tpgmm_jax.em import FitInfo, e_step, fit, m_step, mean_log_likelihood
from tpgmm_jax.frames import task_frames, to_frames
from tpgmm_jax.gmr import gmr, gmr_rates, gmr_trajectory
from tpgmm_jax.kmeans import init_kmeans, init_time_slices
from tpgmm_jax.product import product
from tpgmm_jax.selection import bic, n_parameters

# --- control (Section V): exports added by the Riccati / gains modules ---
from tpgmm_jax.care import CareResult, count_failed, solve_care, solve_care_result
from tpgmm_jax.dare import solve_dare, solve_dare_result
from tpgmm_jax.gains import (
    feedforward_term, impedance_gains)
from tpgmm_jax.cost import (
    bernstein_basis, precision_from_covariance, r_blockdiag, r_from_cholesky, r_from_log_diag,
    r_from_time_basis, state_weight)
from tpgmm_jax.reproduction import (
    Reproduction, TimeReference, felt_mass, reproduce, smooth_positions, time_reference)
from tpgmm_jax.lqr import LqrSolution, riccati_ode, tracking_recursion
from tpgmm_jax.system import discretize, force_augmented_system

# --- phase: the task-parameterized HSMM and state-driven GMR ---
from tpgmm_jax.hsmm import (
    FilterResult, ForwardState, TPHSMM, duration_log_probs, forward_filter, forward_step,
    init_forward, observation_loglik, state_gmr)
from tpgmm_jax.hsmm_fit import estimate_semi_markov, fit_hsmm, state_sequences
