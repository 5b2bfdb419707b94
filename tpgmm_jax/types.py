"""The library's pytrees, in one place so every module and package agrees on them.

Shape letters, used in every docstring of the project:
  N demonstrations, T time steps, K mixture components, P task frames, D data dimensions,
  B batch; `d` is the spatial dimension (3 for the paper, 2 for planar data) and
  `n = 3 d` the controller's state `zeta = [x; xd; f]`.
"""

from typing import NamedTuple

import jax


class GMM(NamedTuple):
  """A Gaussian mixture in one coordinate system.

  Attributes:
    weights: (K,) mixing weights `pi_i`; zero for inactive components.
    means: (K, D) component means.
    covs: (K, D, D) component covariances (symmetric positive definite).
  """

  weights: jax.Array
  means: jax.Array
  covs: jax.Array


class TPGMM(NamedTuple):
  """A task-parameterized GMM: one set of local Gaussians per frame (Section IV).

  Attributes:
    weights: (K,) mixing weights `pi_i`, shared by all frames; zero for inactive components.
    means: (K, P, D) local means `mu_i^(j)`.
    covs: (K, P, D, D) local covariances `Sigma_i^(j)`.
  """

  weights: jax.Array
  means: jax.Array
  covs: jax.Array


class ImpedanceGains(NamedTuple):
  """The paper's controller along a trajectory (Section V, Eqs. (5), (19)-(22)).

  The robot's command at step t is
    `u_t = -[stiffness_t, damping_t, force_gain_t] (zeta_t - reference_t) + feedforward_t`
  and the optimal human input of Eq. (19), second block, is
    `v_t = -human_gain_t (zeta_t - reference_t) + human_feedforward_t`.

  Attributes:
    reference: (T, n) desired state `zetabar_t = [xbar; xdbar; fbar]` (GMR mean, Eq. (14)).
    stiffness: (T, d, d) `K^P`.
    damping: (T, d, d) `K^V`.
    force_gain: (T, d, d) `K^F`.
    feedforward: (T, d) `(R^u)^{-1} B1^T d_t`, an acceleration.
    human_gain: (T, d, n) `(R^v)^{-1} B2^T S_t`.
    human_feedforward: (T, d) `(R^v)^{-1} B2^T d_t`.
    riccati: (T, n, n) the Riccati solution `S_t`.
    converged: (T,) bool, whether every Riccati solve along the trajectory converged.
    fallback: (T,) bool, the steps whose solve is the path solver's per-step fallback
      (`care_path`: its warm-started Newton did not converge there); None where not recorded.
  """

  reference: jax.Array
  stiffness: jax.Array
  damping: jax.Array
  force_gain: jax.Array
  feedforward: jax.Array
  human_gain: jax.Array
  human_feedforward: jax.Array
  riccati: jax.Array
  converged: jax.Array
  fallback: jax.Array | None = None

  def controller(self) -> "ImpedanceGains":
    """The fields a controller runs on: the solver's diagnostics (riccati, converged,
    fallback) dropped, as a rollout takes them."""
    return self._replace(riccati=None, converged=None, fallback=None)
