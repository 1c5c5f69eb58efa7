"""Time-varying Kalman filter in predictor-corrector form (docs/algorithm.md §4, paper §3.4).

Three kinds (static choice):

- ``"kalman"`` (default): the *reduced* filter. The covariance covers the plant and disturbance
  states ``[x0; xd]`` only; the weighting state ``xp`` and the integrator ``xi`` are propagated from
  known signals and the filtered output estimate (``xi`` is exactly known from past controls). The
  mean's time update is the augmented model itself, which does exactly that propagation. This
  avoids the unbounded growth of the ``xp`` covariance when ``Pc`` integrates (``(A, Cm)`` is then
  undetectable). With an integrating ``Pc`` the propagated ``xp`` drifts slowly from the true one;
  that is harmless: it is a controller state.
- ``"kalman_full"``: the paper's filter on the whole augmented state (``xp`` and ``xi`` start with
  zero prior covariance).
- ``"state"``: the true ``[x0; xd]`` is measured (idealised studies and tests).

The filter state holds the *predicted* estimate ``xhat(t|t-1)`` and ``P(t|t-1)``; a control step
first corrects with ``zm(t)``, then (after the control is known) predicts to ``t+1``.

A non-finite observation (any entry NaN or ±inf) carries no usable information:
:func:`correct_if_finite` then skips the measurement update (``xhat(t|t) = xhat(t|t-1)``,
``P(t|t) = P(t|t-1)``; the time update still runs, so the covariance stays finite and grows by one
step of process noise). The observation is replaced by zeros *before* the update is computed (the
double-``where`` pattern), so neither the value nor a derivative of the skipped update can be
non-finite. The next finite observation is used as usual: the filter has no memory of the bad
sample beyond the one skipped update.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve

from .model import AugMatrices

ESTIMATORS = ("kalman", "kalman_full", "state")


class EstimatorState(NamedTuple):
    xhat: Any  # (n,)      xhat(t|t-1), augmented
    P: Any  # (nf, nf)     P(t|t-1) over the filtered states (nf = n0+nd, n, or 0)


def filtered_size(kind: str, n0: int, nd: int, n: int) -> int:
    """Number of leading augmented states the covariance covers."""
    return {"kalman": n0 + nd, "kalman_full": n, "state": 0}[kind]


def correct(
    kind: str,
    aug: AugMatrices,
    est: EstimatorState,
    observation,
    dm_t,
    du0_delayed,
    Rf,
    n_meas_state: int,
):
    """Measurement update (Joseph form). Returns ``(xhat(t|t) (n,), P(t|t), innovation)``.

    Args:
      aug: matrices at ``(xhat(t|t-1), u0(t-k), p(t))``.
      observation: ``zm(t)`` (rm,) for the Kalman kinds; ``[x0; xd](t)`` for ``"state"``.
      dm_t: (rm,) known measured-output disturbance at t.
      du0_delayed: (m,) ``Δu0(t-k)``.
      Rf: (rm, rm) measurement-noise covariance.
      n_meas_state: n0 + nd (for ``"state"``).
    """
    xhat, P = est
    if kind == "state":
        x = xhat.at[:n_meas_state].set(observation)
        return x, P, observation - xhat[:n_meas_state]
    nf = P.shape[0]
    zhat = dm_t + aug.Cm @ xhat + aug.Em @ du0_delayed
    innov = observation - zhat
    Cf = aug.Cm[:, :nf]
    PCt = P @ Cf.T
    S = Cf @ PCt + Rf
    S = 0.5 * (S + S.T)
    K = cho_solve(cho_factor(S), PCt.T).T  # (nf, rm)
    x = xhat.at[:nf].add(K @ innov)
    IKC = jnp.eye(nf, dtype=P.dtype) - K @ Cf
    P = IKC @ P @ IKC.T + K @ Rf @ K.T
    return x, 0.5 * (P + P.T), innov


def correct_if_finite(
    kind: str,
    aug: AugMatrices,
    est: EstimatorState,
    observation,
    dm_t,
    du0_delayed,
    Rf,
    n_meas_state: int,
):
    """:func:`correct` when every entry of ``observation`` is finite, otherwise no update.

    Returns ``(xhat(t|t) (n,), P(t|t), innovation, ok)``: for a non-finite observation
    ``xhat(t|t-1)``, ``P(t|t-1)``, a zero innovation and ``ok = False`` (``()`` bool).
    """
    ok = jnp.all(jnp.isfinite(observation))
    safe = jnp.where(ok, observation, jnp.zeros((), observation.dtype))
    x, P, innov = correct(kind, aug, est, safe, dm_t, du0_delayed, Rf, n_meas_state)
    x = jnp.where(ok, x, est.xhat)
    P = jnp.where(ok, P, est.P)
    innov = jnp.where(ok, innov, jnp.zeros((), innov.dtype))
    return x, P, innov, ok


def time_update(aug: AugMatrices, x_tt, P_tt, du0_delayed, dx_t):
    """``xhat(t+1|t) = A xhat(t|t) + B Δu0(t-k) + dx(t)``, ``P(t+1|t) = A P A' + D D'``."""
    nf = P_tt.shape[0]
    x = aug.A @ x_tt + aug.B @ du0_delayed + dx_t
    Af = aug.A[:nf, :nf]
    Df = aug.D[:nf]
    P = Af @ P_tt @ Af.T + Df @ Df.T
    return EstimatorState(x, 0.5 * (P + P.T))
