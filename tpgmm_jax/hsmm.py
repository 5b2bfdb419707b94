"""Task-parameterized hidden semi-Markov model: the forward variable with explicit durations.

States are the TP-GMM's components (Section IV) with an initial distribution `pi`, transitions
`a` (zero diagonal; an absorbing state has `a_ii = 1`) and a Gaussian duration per state in
steps, whose mean may follow an observed scalar u (adaptive durations, ADHSMM, Rozo et al.
2016): `p_i(d | u) = N(d | a_i + b_i u, sigma_i^2)`, normalized over `d = 1..d_max` (static).

One step per t on the elapsed-duration buffer `F_t(i, d) = e_{t-d}(i) prod_{s>t-d} N_i(xi_s)`,
`e_t(i) = sum_j alpha_{t,j} a_{ji}`, gives the probability that a segment of i ends at t,
`alpha_{t,i} = sum_d F_t(i, d) p_i(d | u_t)`, and the occupancy
`h_{t,i} = sum_d F_t(i, d) P(D_i >= d | u_t)` (`P(s_t = i | xi_1..t)` once normalized; Yu &
Kobayashi 2006). All in log space, renormalized each step; a zero probability is the finite
`NEG` so that gradients stay finite. `log_obs = None` (`N_i = 1`) is the duration-only
prediction of reproduction. Derivation and checks: docs/hsmm.md.
"""

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tpgmm_jax import _validate
from tpgmm_jax.gaussian import HIGHEST, check_mixture, log_normal_chol, symmetrize
from tpgmm_jax.gmr import _as_dims, _check_dims, _conditional
from tpgmm_jax.types import GMM, TPGMM

NEG = -1e30  # log of a zero probability: finite, so exp() is 0 and gradients stay finite


class TPHSMM(NamedTuple):
  """A task-parameterized HSMM: K states, P frames, D dims.

  Attributes:
    gmm: TP-GMM emissions, weights (K,), means (K, P, D), covs (K, P, D, D); the weights are
      not used by the forward variable (the transitions and durations replace them).
    initial: (K,) initial state distribution `pi_i`.
    transition: (K, K) `a_{i,j} = P(next state j | state i ended)`, rows summing to one, zero
      diagonal except for an absorbing state (a row whose only transition is to itself: its
      segments restart, e.g. the last state of a left-right task).
    duration_mean: (K,) `a_i`, the expected duration (steps) at `u = 0`.
    duration_slope: (K,) `b_i`, steps per unit of u (zero: durations do not adapt).
    duration_std: (K,) `sigma_i > 0`, the duration's standard deviation (steps).
  """

  gmm: TPGMM
  initial: jax.Array
  transition: jax.Array
  duration_mean: jax.Array
  duration_slope: jax.Array
  duration_std: jax.Array


class ForwardState(NamedTuple):
  """The forward variable after t steps (one instance; `lax.scan` carry).

  Attributes:
    log_elapsed: (K, d_max) `log F_t(i, d)` (normalized): a segment of state i began d steps
      ago (counting step t) and explains the observations since.
    log_entry: (K,) `log e_t(i)` (normalized): a segment of i begins at step t + 1.
    h: (K,) `P(s_t = i | xi_1..t)`, the occupancy (sums to one).
    alpha: (K,) `P(a segment of i ends at t | ...)`, Rozo et al. 2016's normalized forward
      variable (sums to one; zeros before the first step).
    log_likelihood: () `log p(xi_1..t)` accumulated from the normalizers (0 without
      observations).
  """

  log_elapsed: jax.Array
  log_entry: jax.Array
  h: jax.Array
  alpha: jax.Array
  log_likelihood: jax.Array


class FilterResult(NamedTuple):
  """A run of `forward_filter`: state, the `ForwardState` after the last step; h (T, K) the
  occupancies `h_t`; alpha (T, K) the normalized `alpha_t`."""

  state: ForwardState
  h: jax.Array
  alpha: jax.Array


def _safe_log(p: jax.Array) -> jax.Array:
  """log p, `NEG` where p == 0 (gradient-safe)."""
  pos = p > 0
  return jnp.where(pos, jnp.log(jnp.where(pos, p, 1.0)), NEG)


def check_semi_markov(model: TPHSMM) -> int:
  """Validates the initial, transition and duration fields before tracing; returns K.

  Raises:
    ValueError: on shapes, non-finite values, negative probabilities, rows not summing to one
      or non-positive duration stds (values only when concrete).
  """
  _validate.check_ndim("model.initial", model.initial, (1,), "(K,)")
  k = int(np.shape(model.initial)[0])
  _validate.check_shape("model.transition", model.transition, (k, k), "(K, K)")
  for name in ("duration_mean", "duration_slope", "duration_std"):
    _validate.check_shape(f"model.{name}", getattr(model, name), (k,), "(K,)")
  for name in ("initial", "transition", "duration_mean", "duration_slope", "duration_std"):
    _validate.check_finite(f"model.{name}", getattr(model, name))
  for name, axis in (("initial", None), ("transition", 1)):
    x = getattr(model, name)
    if _validate.is_concrete(x):
      x = np.asarray(x, np.float64)
      if np.any(x < 0) or not np.allclose(x.sum(axis=axis), 1.0, atol=1e-6):
        raise ValueError(f"model.{name}: expected non-negative entries summing to one"
                         f"{' per row' if axis else ''}, got {x}")
  if _validate.is_concrete(model.duration_std) and not np.all(np.asarray(model.duration_std) > 0):
    raise ValueError(f"model.duration_std: expected positive stds, got {model.duration_std}")
  return k


def _check_d_max(d_max) -> None:
  if not isinstance(d_max, int) or isinstance(d_max, bool) or d_max < 1:
    raise ValueError(f"d_max: expected a static int >= 1, got {d_max!r}")


def _check_u(u) -> None:
  if u is not None:
    _validate.check_shape("u", u, (), "a scalar")
    _validate.check_finite("u", u)


def duration_log_probs(model: TPHSMM, d_max: int, u=None) -> jax.Array:
  """`log p_i(d | u)` for d = 1..d_max: Gaussians `N(a_i + b_i u, sigma_i^2)` normalized on d.

  Args:
    model: TP-HSMM with K states.
    d_max: static maximum duration (steps, >= 1).
    u: () observed variable of the adaptive durations; None is u = 0.

  Returns:
    (K, d_max) log-probabilities, each row summing (in probability) to one.
  """
  _check_d_max(d_max)
  check_semi_markov(model)
  _check_u(u)
  return _duration_log_probs(model, d_max, u)


def _duration_log_probs(model, d_max, u):
  mean = model.duration_mean
  if u is not None:
    mean = mean + model.duration_slope * u
  d = jnp.arange(1, d_max + 1, dtype=mean.dtype)
  z = (d - mean[:, None]) / model.duration_std[:, None]
  lp = -0.5 * z * z
  return lp - jax.nn.logsumexp(lp, axis=1, keepdims=True)


def init_forward(model: TPHSMM, d_max: int) -> ForwardState:
  """The forward variable before the first step: the first segment is entered from `pi`.

  Args:
    model: TP-HSMM with K states.
    d_max: static maximum duration in steps (>= 1); longer segments have probability zero.
      Take it well above the longest `a_i + b_i u + 3 sigma_i` the task may need.

  Returns:
    `ForwardState` with log_elapsed (K, d_max), h = pi, alpha = 0.
  """
  _check_d_max(d_max)
  k = check_semi_markov(model)
  initial = jnp.asarray(model.initial)
  dtype = jnp.result_type(initial.dtype, jnp.asarray(model.duration_mean).dtype, float)
  initial = initial.astype(dtype)
  return ForwardState(log_elapsed=jnp.full((k, d_max), NEG, dtype), log_entry=_safe_log(initial),
                      h=initial, alpha=jnp.zeros((k,), dtype),
                      log_likelihood=jnp.zeros((), dtype))


def forward_step(model: TPHSMM, state: ForwardState, log_obs=None, u=None) -> ForwardState:
  """One step of the explicit-duration HSMM forward variable (module docstring).

  Pure, on one instance: `lax.scan` it over t, vmap it over instances, differentiate it in the
  model's fields (durations, transitions) and in `log_obs` and `u`. Online use: one call per
  step with the current observation; `log_obs = None` predicts (no observation).

  Args:
    model: TP-HSMM with K states (only initial, transition and the durations are read).
    state: `ForwardState` from `init_forward` or a previous step, log_elapsed (K, d_max).
    log_obs: (K,) `log N_i(xi_t)`, the observation's log-density under each state (e.g.
      `observation_loglik`), or None for no observation.
    u: () the adaptive-duration input at step t; None is u = 0.

  Returns:
    The `ForwardState` at step t.

  Raises:
    ValueError: on shapes inconsistent with the model or the state.
  """
  k = check_semi_markov(model)
  _validate.check_ndim("state.log_elapsed", state.log_elapsed, (2,), "(K, d_max)")
  _validate.check_shape("state.log_elapsed", state.log_elapsed, (k, None), "(K, d_max)")
  _validate.check_shape("state.log_entry", state.log_entry, (k,), "(K,)")
  if log_obs is not None:
    _validate.check_shape("log_obs", log_obs, (k,), "(K,)")
  _check_u(u)
  return _forward_step(model, state, log_obs, u)


def _forward_step(model, state, log_obs, u):
  d_max = state.log_elapsed.shape[1]
  logp = _duration_log_probs(model, d_max, u)  # (K, d_max) log p_i(d | u_t)
  log_surv = jax.lax.cumlogsumexp(logp, axis=1, reverse=True)  # log P(D_i >= d | u_t)
  return _step(model, state, log_obs, logp, log_surv)


def _step(model, state, log_obs, log_ends, log_surv):
  """The forward step given, per (state, segment age), the log-probabilities that the segment
  ends at this step (`log_ends`) and that it lasts at least until this step (`log_surv`)."""
  shifted = jnp.concatenate([state.log_entry[:, None], state.log_elapsed[:, :-1]], axis=1)
  F = shifted if log_obs is None else shifted + jnp.asarray(log_obs, shifted.dtype)[:, None]
  log_end = jax.nn.logsumexp(F + log_ends, axis=1)  # alpha_{t,i}
  log_occ = jax.nn.logsumexp(F + log_surv, axis=1)  # P(s_t = i, xi_1..t)
  z = jax.nn.logsumexp(log_occ)  # log p(xi_t | xi_1..t-1)
  log_end = log_end - z
  log_a = _safe_log(jnp.asarray(model.transition, F.dtype))
  log_entry = jax.nn.logsumexp(log_end[:, None] + log_a, axis=0)  # e_t(i) = sum_j alpha a_ji
  return ForwardState(log_elapsed=jnp.maximum(F - z, NEG), log_entry=jnp.maximum(log_entry, NEG),
                      h=jnp.exp(log_occ - z), alpha=jax.nn.softmax(log_end),
                      log_likelihood=state.log_likelihood + z)


def survival_at(log_surv: jax.Array, x: jax.Array) -> jax.Array:
  """`P(D_i >= x)` at fractional elapsed durations x: the survival `exp(log_surv)` (K, d_max)
  of d = 1..d_max interpolated linearly in probability (1 below d = 1, 0 from d_max + 1).

  Args:
    log_surv: (K, d_max) `log P(D_i >= d)`. x: (M,) elapsed durations, steps.

  Returns:
    (K, M) probabilities.
  """
  k, d_max = log_surv.shape
  knots = jnp.concatenate([jnp.exp(log_surv), jnp.zeros((k, 1), log_surv.dtype)], axis=1)
  pos = jnp.clip(x - 1.0, 0.0, float(d_max))
  lo = jnp.clip(jnp.floor(pos).astype(jnp.int32), 0, d_max - 1)
  w = pos - lo
  return knots[:, lo] * (1.0 - w) + knots[:, lo + 1] * w


def warped_forward_step(model: TPHSMM, state: ForwardState, clock: jax.Array, advance,
                        log_obs=None) -> ForwardState:
  """`forward_step` on a warped clock: the durations are read in the demonstrations' time.

  A segment of age d (steps since it began, counting this one) has lasted `clock[d-1]` of the
  demonstrations' steps; this step adds `advance` (the phase rate times one step; 1 every
  step is `forward_step` without u). The occupancy uses `P(D_i >= clock_d)` and a segment
  ends at this step with `P(D_i >= clock_d) - P(D_i >= clock_d + advance)` (`survival_at`),
  so a slower clock stretches every state's duration and a stopped one (0) holds the chain
  where it is: adaptive durations with the rate as the observed variable.

  Args:
    model: TP-HSMM with K states. state: `ForwardState`, log_elapsed (K, d_max).
    clock: (d_max,) elapsed demonstrations' steps of each segment age, after this step
      (non-decreasing, `clock[0] = advance`). advance: () >= 0, this step's increment.
    log_obs: (K,) observation log-densities, or None.

  Returns:
    The `ForwardState` at this step.
  """
  d_max = state.log_elapsed.shape[1]
  logp = _duration_log_probs(model, d_max, None)
  log_surv = jax.lax.cumlogsumexp(logp, axis=1, reverse=True)
  surv = survival_at(log_surv, clock)
  ends = jnp.maximum(surv - survival_at(log_surv, clock + advance), 0.0)
  return _step(model, state, log_obs, _safe_log(ends), _safe_log(surv))


def forward_filter(model: TPHSMM, state: ForwardState, log_obs=None, u=None,
                   n_steps: int | None = None) -> FilterResult:
  """`forward_step` scanned over T steps (filtering, or prediction when `log_obs` is None).

  Args:
    model: TP-HSMM with K states.
    state: `ForwardState` to start from (`init_forward`, or an online state to predict from).
    log_obs: (T, K) observation log-densities, or None (prediction; then give n_steps).
    u: (T,) adaptive-duration inputs, or None (u = 0).
    n_steps: static T when neither log_obs nor u gives it.

  Returns:
    `FilterResult` with the final state, h (T, K) and alpha (T, K).
  """
  k = check_semi_markov(model)
  _validate.check_ndim("state.log_elapsed", state.log_elapsed, (2,), "(K, d_max)")
  _validate.check_shape("state.log_elapsed", state.log_elapsed, (k, None), "(K, d_max)")
  lengths = []
  if log_obs is not None:
    _validate.check_ndim("log_obs", log_obs, (2,), "(T, K)")
    _validate.check_shape("log_obs", log_obs, (None, k), "(T, K)")
    lengths.append(np.shape(log_obs)[0])
  if u is not None:
    _validate.check_ndim("u", u, (1,), "(T,)")
    _validate.check_finite("u", u)
    lengths.append(np.shape(u)[0])
  if n_steps is not None:
    if not isinstance(n_steps, int) or isinstance(n_steps, bool) or n_steps < 1:
      raise ValueError(f"n_steps: expected a static int >= 1, got {n_steps!r}")
    lengths.append(n_steps)
  if not lengths:
    raise ValueError("n_steps: expected an int when log_obs and u are both None")
  if len(set(lengths)) != 1:
    raise ValueError(f"log_obs/u/n_steps: expected one length T, got {lengths}")
  xs = (log_obs, u)

  def body(s, x):
    s = _forward_step(model, s, x[0], x[1])
    return s, (s.h, s.alpha)

  final, (h, alpha) = jax.lax.scan(body, state, xs, length=lengths[0])
  return FilterResult(state=final, h=h, alpha=alpha)


def observation_loglik(gmm: GMM, x: jax.Array, dims: Sequence[int]) -> jax.Array:
  """`log N(x | mu_i^dims, Sigma_i^dims)` per state: the emission term of the forward step.

  Use the GMM of the current frames (`product(model.gmm, A, b)`, Eqs. (6)-(8)) and the sensed
  dims only (e.g. position, velocity and force, not time). The mixing weights are not used.

  Args:
    gmm: GMM with K components in D dims.
    x: (I,) observed values, I = len(dims).
    dims: static observed dims.

  Returns:
    (K,) log-densities.
  """
  _validate.check_ndim("gmm.means", gmm.means, (2,), "(K, D)")
  d = gmm.means.shape[1]
  check_mixture("gmm", gmm, (None, d))
  dims = _as_dims("dims", dims, d)
  _validate.check_shape("x", x, (len(dims),), "(I,) with I = len(dims)")
  _validate.check_finite("x", x)
  idx = np.asarray(dims)
  means = gmm.means[:, idx]
  covs = gmm.covs[:, idx][:, :, idx]
  chol = jnp.linalg.cholesky(covs)
  x = jnp.asarray(x, means.dtype)
  return jax.vmap(lambda m, c: log_normal_chol(x[None], m, c)[0])(means, chol)


def state_gmr(gmm: GMM, h: jax.Array, out_dims: Sequence[int],
              in_dims: Sequence[int] = (), x_in=None) -> tuple[jax.Array, jax.Array]:
  """State-driven GMR: the output given the forward variable instead of time.

  `muhat = sum_i h_i muhat_i`, `Sigmahat = sum_i h_i (Sigmahat_i + muhat_i muhat_i^T) -
  muhat muhat^T` (Eqs. (14)-(15) with `gamma_i` replaced by `h_{t,i}`), where `muhat_i,
  Sigmahat_i` are the output block `mu_i^O, Sigma_i^O`, or, with `in_dims`, the conditional
  of Eqs. (11)-(12) at `x_in`. Works on any GMM, e.g. the product for new frames (Eqs. 6-8).

  Args:
    gmm: GMM with K components in D dims.
    h: (K,) state weights (non-negative, summing to one), e.g. `ForwardState.h`.
    out_dims: static output dims O.
    in_dims: static input dims I to condition each state on (default none).
    x_in: (I,) input values when in_dims is not empty.

  Returns:
    mean: (O,) and cov: (O, O).

  Raises:
    ValueError: on dims, shapes, or an invalid GMM.
  """
  _validate.check_ndim("gmm.means", gmm.means, (2,), "(K, D)")
  k, d = gmm.means.shape
  check_mixture("gmm", gmm, (None, d))
  _validate.check_shape("h", h, (k,), "(K,)")
  _validate.check_finite("h", h)
  if _validate.is_concrete(h):
    hv = np.asarray(h, np.float64)
    if np.any(hv < 0) or not abs(hv.sum() - 1.0) < 1e-6:
      raise ValueError(f"h: expected non-negative weights summing to one, got {hv}")
  dtype = gmm.means.dtype
  h = jnp.asarray(h, dtype)
  if len(tuple(in_dims)) == 0:
    if x_in is not None:
      raise ValueError("x_in: expected None when in_dims is empty")
    oo = np.asarray(_as_dims("out_dims", out_dims, d))
    mus, sigmas = gmm.means[:, oo], gmm.covs[:, oo][:, :, oo]
  else:
    in_dims, out_dims = _check_dims(in_dims, out_dims, d)
    if x_in is None:
      raise ValueError(f"x_in: expected shape ({len(in_dims)},) for in_dims {in_dims}, got None")
    _validate.check_shape("x_in", x_in, (len(in_dims),), "(I,) with I = len(in_dims)")
    _validate.check_finite("x_in", x_in)
    x_in = jnp.asarray(x_in, dtype)
    mus, sigmas, _ = jax.vmap(lambda m, c: _conditional(m, c, x_in, in_dims, out_dims))(
        gmm.means, gmm.covs)
  mean = jnp.matmul(h, mus, precision=HIGHEST)
  second = jnp.einsum("k,kij->ij", h, sigmas + mus[:, :, None] * mus[:, None, :],
                      precision=HIGHEST)
  return mean, symmetrize(second - jnp.outer(mean, mean))
