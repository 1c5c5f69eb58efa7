"""Step health: the status bit flags of :class:`~npgmv_jax.control.types.Diagnostics` and helpers.

``Diagnostics.status`` is an int32 made of the bits below (0: a healthy step). The table and the
fallback policy are documented in :mod:`npgmv_jax.control`; :data:`STATUS_BITS` is the one source
both the step and the closed-loop counters read.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MEASUREMENT_NONFINITE = 1  # observation non-finite: no measurement update (time update only)
REFERENCE_NONFINITE = 2  # r_preview / signals non-finite: entries -> 0, control held
PARAMS_NONFINITE = 4  # a params leaf non-finite: state kept, control held
SOLVE_NONFINITE = 8  # the solver returned a non-finite plan or residual: control held, plan kept
QP_MAX_ITER = 16  # the QP spent its iteration budget (qp_status 1): its iterate is applied
QP_FAILED = 32  # the QP reported infeasible / non-finite data (qp_status 2)
ESTIMATE_NONFINITE = 64  # the new estimate or covariance was non-finite: previous one kept
QP_RELAXED = 128  # infeasible hard rows relaxed (qp_options relax; qp_status 3): QP iterate applied

STATUS_BITS: dict[str, int] = {
    "measurement_nonfinite": MEASUREMENT_NONFINITE,
    "reference_nonfinite": REFERENCE_NONFINITE,
    "params_nonfinite": PARAMS_NONFINITE,
    "solve_nonfinite": SOLVE_NONFINITE,
    "qp_max_iter": QP_MAX_ITER,
    "qp_failed": QP_FAILED,
    "estimate_nonfinite": ESTIMATE_NONFINITE,
    "qp_relaxed": QP_RELAXED,
}


def decode_status(code: int) -> tuple[str, ...]:
    """Names of the bits set in a (concrete) status code, in table order."""
    code = int(code)
    return tuple(name for name, bit in STATUS_BITS.items() if code & bit)


def all_finite(tree) -> jax.Array:
    """``()`` bool: every inexact leaf of ``tree`` is finite (integer leaves are ignored)."""
    oks = [
        jnp.all(jnp.isfinite(x))
        for x in jax.tree_util.tree_leaves(tree)
        if jnp.issubdtype(jnp.result_type(x), jnp.inexact) and jnp.size(x)
    ]
    out = jnp.ones((), bool)
    for o in oks:
        out = out & o
    return out


def zero_nonfinite(tree):
    """``tree`` with every non-finite entry of an inexact leaf replaced by 0 (the safe values of
    the double-``where`` pattern: finite inputs keep derivatives finite)."""

    def fix(x):
        if not jnp.issubdtype(jnp.result_type(x), jnp.inexact):
            return x
        return jnp.where(jnp.isfinite(x), x, jnp.zeros((), jnp.result_type(x)))

    return jax.tree_util.tree_map(fix, tree)


def select(ok, new, old):
    """Leafwise ``where(ok, new, old)`` over two pytrees of the same structure."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, old)


def flags(*pairs) -> jax.Array:
    """``()`` int32 status from ``(condition, bit)`` pairs (a condition may be a Python bool)."""
    out = jnp.zeros((), jnp.int32)
    for cond, bit in pairs:
        if cond is False:
            continue
        out = out | jnp.where(cond, jnp.int32(bit), jnp.int32(0))
    return out
