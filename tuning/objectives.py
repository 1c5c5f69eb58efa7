"""Robust objectives over Monte-Carlo samples and per-rollout metrics (docs/algorithm.md §8, §10).

Notation: a candidate (one weighting) is evaluated on ``S`` Monte-Carlo samples, giving a cost
array ``costs (..., S)`` (leading axes: candidates, or anything else) and a boolean mask
``diverged (..., S)`` (docs/algorithm.md §8: state or control left its bound, or became non-finite).

Diverged samples are never averaged in silently: before aggregation every sample that is flagged
diverged *or* whose cost is non-finite is replaced by ``penalty`` (a finite configured value), and
the number of such samples is reported by :func:`robust_objective`. The replacement is a
``jnp.where``, so gradients w.r.t. the costs of penalised samples are exactly zero and a NaN in a
penalised sample's cost does not leak into the gradient of this function. (A NaN produced *inside*
the rollout can still poison the rollout's own backward pass; guarding that is the rollout's job.)

All functions are pure JAX, jittable and vmappable; static options (``kind``, ``alpha``,
``kappa``) are Python values. Gradients exist wherever the objective is differentiable:

- ``mean``: everywhere (linear).
- ``mean_plus_kstd``: everywhere except where all samples are equal (std = 0, a kink like
  ``|t|``); there the gradient of the std term is taken as 0, a valid subgradient.
- ``cvar``: a.e. (piecewise linear in the costs; kinks where two samples tie at the tail
  boundary). Continuous in ``alpha`` on [0, 1].
- ``worst_case``: a.e. (kinks at ties for the maximum).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax.numpy as jnp
from jax import Array
from jax.typing import ArrayLike

__all__ = [
    "DEFAULT_PENALTY",
    "OBJECTIVE_KINDS",
    "ObjectiveValue",
    "RolloutMetrics",
    "apply_divergence_penalty",
    "cvar",
    "mean",
    "mean_plus_kstd",
    "metrics_cost",
    "robust_objective",
    "rollout_metrics",
    "validate_objective",
    "worst_case",
]

DEFAULT_PENALTY = 1.0e6
"""Cost given to a diverged sample unless configured otherwise."""


# --------------------------------------------------------------------------------------------
# Validation helpers (construction time: plain ValueErrors naming the field)
# --------------------------------------------------------------------------------------------


def _is_concrete_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _check_penalty(penalty: Any) -> None:
    if _is_concrete_number(penalty) and not math.isfinite(penalty):
        raise ValueError(f"objective.penalty: expected a finite float, got {penalty!r}")
    if isinstance(penalty, bool) or isinstance(penalty, str):
        raise ValueError(f"objective.penalty: expected a finite float, got {penalty!r}")


def _check_alpha(alpha: Any) -> None:
    if isinstance(alpha, bool) or isinstance(alpha, str):
        raise ValueError(f"objective.alpha: expected float in [0, 1], got {alpha!r}")
    if _is_concrete_number(alpha) and not (0.0 <= alpha <= 1.0):
        raise ValueError(f"objective.alpha: expected float in [0, 1], got {alpha!r}")


def _check_kappa(kappa: Any) -> None:
    if isinstance(kappa, bool) or isinstance(kappa, str):
        raise ValueError(f"objective.kappa: expected a finite float, got {kappa!r}")
    if _is_concrete_number(kappa) and not math.isfinite(kappa):
        raise ValueError(f"objective.kappa: expected a finite float, got {kappa!r}")


def _check_costs(costs: Array) -> None:
    if costs.ndim < 1 or costs.shape[-1] < 1:
        raise ValueError(
            f"objective.costs: expected shape (..., S) with S >= 1 samples, got {costs.shape}"
        )


# --------------------------------------------------------------------------------------------
# Divergence penalty
# --------------------------------------------------------------------------------------------


def apply_divergence_penalty(
    costs: ArrayLike, diverged: ArrayLike | None = None, *, penalty: ArrayLike = DEFAULT_PENALTY
) -> tuple[Array, Array]:
    """Replace diverged or non-finite sample costs by ``penalty``.

    Args:
      costs: (..., S) per-sample costs.
      diverged: (..., S) bool, True where the rollout diverged; ``None`` means none flagged
        (non-finite costs are still penalised).
      penalty: finite scalar cost given to each penalised sample.

    Returns:
      ``(penalised (..., S), bad (..., S) bool)`` where ``bad = diverged | ~isfinite(costs)``.
    """
    _check_penalty(penalty)
    costs = jnp.asarray(costs)
    if not jnp.issubdtype(costs.dtype, jnp.floating):
        costs = costs.astype(jnp.result_type(float))
    bad = ~jnp.isfinite(costs)
    if diverged is not None:
        diverged = jnp.asarray(diverged)
        if diverged.dtype != jnp.bool_:
            raise ValueError(
                f"objective.diverged: expected a bool mask, got dtype {diverged.dtype}"
            )
        bad = bad | jnp.broadcast_to(diverged, costs.shape)
    penalty = jnp.asarray(penalty, dtype=costs.dtype)
    return jnp.where(bad, penalty, costs), bad


# --------------------------------------------------------------------------------------------
# Objectives: (..., S) -> (...,)
# --------------------------------------------------------------------------------------------


def mean(
    costs: ArrayLike, diverged: ArrayLike | None = None, *, penalty: ArrayLike = DEFAULT_PENALTY
) -> Array:
    """Sample mean of the penalised costs.

    Args:
      costs: (..., S); diverged: (..., S) bool or None; penalty: scalar.

    Returns:
      (...,) ``(1/S) sum_s c_s``.
    """
    c, _ = apply_divergence_penalty(costs, diverged, penalty=penalty)
    _check_costs(c)
    return jnp.mean(c, axis=-1)


def _safe_std(c: Array) -> Array:
    """Population std (ddof = 0) over the last axis, with gradient 0 where it is 0."""
    var = jnp.mean(jnp.square(c - jnp.mean(c, axis=-1, keepdims=True)), axis=-1)
    pos = var > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, var, 1.0)), 0.0)


def mean_plus_kstd(
    costs: ArrayLike,
    diverged: ArrayLike | None = None,
    *,
    kappa: float = 1.0,
    penalty: ArrayLike = DEFAULT_PENALTY,
) -> Array:
    """Mean plus ``kappa`` times the population standard deviation (ddof = 0).

    Args:
      costs: (..., S); diverged: (..., S) bool or None; kappa: finite scalar (>= 0 for a
        risk-averse objective); penalty: scalar.

    Returns:
      (...,) ``mean(c) + kappa * sqrt((1/S) sum_s (c_s - mean(c))^2)``.
    """
    _check_kappa(kappa)
    c, _ = apply_divergence_penalty(costs, diverged, penalty=penalty)
    _check_costs(c)
    return jnp.mean(c, axis=-1) + kappa * _safe_std(c)


def cvar(
    costs: ArrayLike,
    diverged: ArrayLike | None = None,
    *,
    alpha: float = 0.9,
    penalty: ArrayLike = DEFAULT_PENALTY,
) -> Array:
    """Conditional value at risk: mean of the worst ``1 - alpha`` fraction of the samples.

    Finite-sample definition (Rockafellar–Uryasev on the empirical distribution, each sample of
    mass ``1/S``)::

        CVaR_alpha(c) = min_t  t + 1/((1 - alpha) S) * sum_s max(c_s - t, 0)        (alpha < 1)

    which equals, with the costs sorted ascending ``c_(1) <= ... <= c_(S)``::

        CVaR_alpha(c) = 1/(1 - alpha) * sum_i w_i c_(i),   w_i = clip(i/S - alpha, 0, 1/S)

    i.e. the samples entirely inside the upper tail of mass ``1 - alpha`` get weight ``1/S``, the
    boundary sample gets the fractional weight ``i/S - alpha``, the rest get 0 (weights sum to
    ``1 - alpha``). It is continuous in ``alpha`` on [0, 1]: ``alpha = 0`` gives the mean and the
    limit ``alpha -> 1`` is the maximum, which is the value used at ``alpha = 1``. For
    ``alpha = 1 - j/S`` it is exactly the mean of the ``j`` largest costs.

    Args:
      costs: (..., S); diverged: (..., S) bool or None; alpha: confidence level in [0, 1] (Python
        float or a traced scalar); penalty: scalar.

    Returns:
      (...,) CVaR of the penalised costs. Differentiable a.e. in ``costs`` (through the sort).
    """
    _check_alpha(alpha)
    c, _ = apply_divergence_penalty(costs, diverged, penalty=penalty)
    _check_costs(c)
    S = c.shape[-1]
    dtype = c.dtype
    cs = jnp.sort(c, axis=-1)
    alpha = jnp.asarray(alpha, dtype=dtype)
    i = jnp.arange(1, S + 1, dtype=dtype)
    w = jnp.clip(i / S - alpha, 0.0, 1.0 / S)
    tail = 1.0 - alpha
    ok = tail > 0
    w = jnp.where(ok, w / jnp.where(ok, tail, 1.0), (i == S).astype(dtype))
    return jnp.sum(w * cs, axis=-1)


def worst_case(
    costs: ArrayLike, diverged: ArrayLike | None = None, *, penalty: ArrayLike = DEFAULT_PENALTY
) -> Array:
    """Largest penalised cost over the samples.

    Args:
      costs: (..., S); diverged: (..., S) bool or None; penalty: scalar.

    Returns:
      (...,) ``max_s c_s`` (equal to ``penalty`` whenever a sample diverged and all finite costs
      are below the penalty).
    """
    c, _ = apply_divergence_penalty(costs, diverged, penalty=penalty)
    _check_costs(c)
    return jnp.max(c, axis=-1)


_OBJECTIVES: dict[str, tuple[Callable[..., Array], tuple[str, ...]]] = {
    "mean": (mean, ()),
    "mean_plus_kstd": (mean_plus_kstd, ("kappa",)),
    "cvar": (cvar, ("alpha",)),
    "worst_case": (worst_case, ()),
}

OBJECTIVE_KINDS: tuple[str, ...] = tuple(_OBJECTIVES)
"""Valid values of ``kind`` for :func:`robust_objective`."""


class ObjectiveValue(NamedTuple):
    """Per-candidate robust objective and divergence bookkeeping."""

    value: Array  # (...,) robust objective over the S samples (penalised)
    n_diverged: Array  # (...,) int32, samples replaced by the penalty (diverged or non-finite)
    frac_diverged: Array  # (...,) n_diverged / S


def validate_objective(kind: str, opts: dict[str, Any] | None = None) -> None:
    """Check an objective configuration up front; raise ``ValueError`` naming the field.

    Args:
      kind: one of :data:`OBJECTIVE_KINDS`.
      opts: keyword options for that kind (``kappa`` for ``mean_plus_kstd``, ``alpha`` for
        ``cvar``) and optionally ``penalty``.
    """
    opts = dict(opts or {})
    if kind not in _OBJECTIVES:
        raise ValueError(f"objective.kind: expected one of {list(OBJECTIVE_KINDS)}, got {kind!r}")
    _, allowed = _OBJECTIVES[kind]
    for name in opts:
        if name != "penalty" and name not in allowed:
            raise ValueError(
                f"objective.{name}: not an option of kind {kind!r} "
                f"(allowed: {sorted((*allowed, 'penalty'))})"
            )
    if "penalty" in opts:
        _check_penalty(opts["penalty"])
    if "alpha" in opts:
        _check_alpha(opts["alpha"])
    if "kappa" in opts:
        _check_kappa(opts["kappa"])


def robust_objective(
    costs: ArrayLike,
    diverged: ArrayLike | None,
    kind: str,
    *,
    penalty: ArrayLike = DEFAULT_PENALTY,
    **opts: Any,
) -> ObjectiveValue:
    """Robust objective of kind ``kind`` over the sample axis, with divergence counts.

    Args:
      costs: (..., S) per-sample costs.
      diverged: (..., S) bool mask or None.
      kind: ``"mean" | "mean_plus_kstd" | "cvar" | "worst_case"`` (static).
      penalty: cost given to each diverged / non-finite sample.
      **opts: ``kappa`` (mean_plus_kstd, default 1.0), ``alpha`` (cvar, default 0.9).

    Returns:
      :class:`ObjectiveValue` with fields of shape (...,). For ``jax.grad`` take ``.value``.
    """
    validate_objective(kind, {**opts, "penalty": penalty})
    fn, _ = _OBJECTIVES[kind]
    value = fn(costs, diverged, penalty=penalty, **opts)
    _, bad = apply_divergence_penalty(costs, diverged, penalty=penalty)
    n_bad = jnp.sum(bad, axis=-1, dtype=jnp.int32)
    return ObjectiveValue(value, n_bad, n_bad.astype(value.dtype) / bad.shape[-1])


# --------------------------------------------------------------------------------------------
# Per-rollout metrics
# --------------------------------------------------------------------------------------------


class RolloutMetrics(NamedTuple):
    """Per-rollout summary metrics (leading axes ``...`` as in the trajectories)."""

    rms_error: Array  # (..., r) sqrt(mean_t (r_j(t) - y_j(t))^2)
    u_std: Array  # (..., m) population std over time of u_j(t)
    max_rate: Array  # (..., m) max_t |u_j(t) - u_j(t-1)|


def _safe_sqrt(x: Array) -> Array:
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def rollout_metrics(
    y: ArrayLike, r: ArrayLike, u: ArrayLike, *, u_prev: ArrayLike | None = None
) -> RolloutMetrics:
    """RMS tracking error, control standard deviation and max control rate of a trajectory.

    Args:
      y: (..., T, r) controlled outputs y(t).
      r: (..., T, r) references r(t) (same time alignment as ``y``).
      u: (..., T, m) controls u(t).
      u_prev: optional (..., m) control before the trajectory, u(-1); when given the first move
        ``u(0) - u(-1)`` counts towards ``max_rate``. Without it and with ``T = 1``,
        ``max_rate = 0``.

    Returns:
      :class:`RolloutMetrics`. Square roots have gradient 0 at 0 (a valid subgradient), so the
      metrics are differentiable a.e. (``max_rate`` through ``max``/``abs``).
    """
    y = jnp.asarray(y)
    r = jnp.asarray(r)
    u = jnp.asarray(u)
    if y.ndim < 2 or y.shape != r.shape:
        raise ValueError(
            f"rollout_metrics: y and r must both have shape (..., T, r), got {y.shape}, {r.shape}"
        )
    if u.ndim < 2 or u.shape[-2] != y.shape[-2]:
        raise ValueError(
            f"rollout_metrics.u: expected shape (..., T={y.shape[-2]}, m), got {u.shape}"
        )
    e = r - y
    rms = _safe_sqrt(jnp.mean(jnp.square(e), axis=-2))
    du_mean = jnp.mean(u, axis=-2, keepdims=True)
    u_std = _safe_sqrt(jnp.mean(jnp.square(u - du_mean), axis=-2))
    if u_prev is not None:
        u_prev = jnp.asarray(u_prev)
        if u_prev.shape[-1:] != u.shape[-1:]:
            raise ValueError(
                f"rollout_metrics.u_prev: expected shape (..., m={u.shape[-1]}), got {u_prev.shape}"
            )
        u_ext = jnp.concatenate(
            [jnp.broadcast_to(u_prev[..., None, :], (*u.shape[:-2], 1, u.shape[-1])), u], axis=-2
        )
    else:
        u_ext = u
    if u_ext.shape[-2] < 2:
        max_rate = jnp.zeros(u.shape[:-2] + u.shape[-1:], dtype=u.dtype)
    else:
        max_rate = jnp.max(jnp.abs(jnp.diff(u_ext, axis=-2)), axis=-2)
    return RolloutMetrics(rms, u_std, max_rate)


def metrics_cost(
    metrics: RolloutMetrics,
    *,
    rms_error: ArrayLike = 1.0,
    u_std: ArrayLike = 0.0,
    max_rate: ArrayLike = 0.0,
) -> Array:
    """Scalar per-rollout cost: weighted sum of the metrics over channels.

    ``cost = sum_j rms_error_j * e_j + sum_j u_std_j * s_j + sum_j max_rate_j * d_j`` where the
    weights are scalars or per-channel arrays ((r,) for ``rms_error``, (m,) for the others).
    Weights come straight from a config mapping: ``metrics_cost(m, **cfg["weights"])``.

    Field names match ``npgmv_jax.closed_loop.Metrics`` (``rms_error``, ``u_std``,
    ``max_rate``), so the rollout's own metrics can be passed directly.

    Args:
      metrics: :class:`RolloutMetrics` (or any object with those three fields) with leading
        axes ``...``.
      rms_error, u_std, max_rate: non-negative weights (scalar or per channel).

    Returns:
      (...,) cost.
    """
    for name, w in (("rms_error", rms_error), ("u_std", u_std), ("max_rate", max_rate)):
        if isinstance(w, bool) or isinstance(w, str):
            raise ValueError(f"metrics_cost.{name}: expected a float weight, got {w!r}")
        if _is_concrete_number(w) and not (math.isfinite(w) and w >= 0):
            raise ValueError(f"metrics_cost.{name}: expected a finite weight >= 0, got {w!r}")
    return (
        jnp.sum(jnp.asarray(rms_error) * metrics.rms_error, axis=-1)
        + jnp.sum(jnp.asarray(u_std) * metrics.u_std, axis=-1)
        + jnp.sum(jnp.asarray(max_rate) * metrics.max_rate, axis=-1)
    )
