"""The box path of :mod:`npgmv_jax.qp` (docs/algorithm.md §7): a primal-dual active-set method
for ``min 1/2 x'Hx + g'x  s.t.  lo <= x <= hi``, with the interior-point method of
:mod:`npgmv_jax.qp_ipm` as its fallback.

Method (Hintermüller, Ito & Kunisch, "The primal-dual active set strategy as a semismooth Newton
method", SIAM J. Optim. 13(3), 2002). Given a guess of the active sides, fix those variables at
their bounds, solve for the free ones (one Cholesky factorisation of ``H`` with the active rows
and columns replaced by the identity), take the multipliers ``y = -(H x + g)`` on the active
variables (zero on the free ones, the OSQP sign convention ``H x + g + y = 0``), and guess again:

    upper active  where  y_i + c (x_i - hi_i) > 0,      lower active  where  y_i + c (x_i - lo_i) < 0

(``c`` the mean diagonal of ``H``, so that both terms have the units of ``H x``). The first guess
is the set of bounds that the unconstrained minimiser breaks (``x_guess`` of ``solve_qp``, the
special-form solution in the constrained step; else computed), or one step from a warm start
``(x, y)`` given without a guess. The method stops when the iterate satisfies the KKT conditions
to ``tol`` (free variables inside their bounds, multipliers of the right sign); the solution is
then exact up to the rounding of one Cholesky solve of ``H`` (with ``H = M'M``, the constrained
step's signal form, at the conditioning of ``M`` squared), not to an interior-point tolerance.
On the study's rate-limited arm it takes 1-7 linear solves (mean 2.9) where the interior-point
method takes 10-12 iterations of a factorisation and two solves each.

The method is not guaranteed to converge for every positive definite ``H`` (it may cycle), and
it does not handle infeasible bounds: a lane that has not met the KKT conditions after
``ACTIVE_SET_ITERS`` solves, or met a non-finite value or ``lo > hi``, is solved again from
its original starting point by the interior-point method (its status and iterations are then the
interior-point method's, the active-set solves added to the iterations). Under ``jax.vmap`` a
``custom_vmap`` rule gathers the failed lanes into sub-batches of ``FALLBACK_SHARE`` of the batch
(:func:`npgmv_jax.compaction.compact_map`): no fallback runs when no lane failed, and a lane's
result does not depend on the other lanes. On the study's arm 3-5 % of the QP lanes cycle (large
active sets alternating between the two joints' bounds).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl

from npgmv_jax.compaction import capacity_lanes, compact_map
from npgmv_jax.qp_ipm import SOLVED, _ipm

ACTIVE_SET_ITERS = 8  # linear solves before a lane falls back to the interior-point method
FALLBACK_SHARE = 0.25  # fallback sub-batch, a share of the batch (at least one lane)


def _active_set(H, g, lo, hi, xw, yw, xg, tol, warm_x, warm_y, guess_given):
    """The primal-dual active-set iterations; ``(x, y, stats, converged)`` with ``stats`` as
    :func:`npgmv_jax.qp_ipm._ipm` returns them (``[status, solves, violation, dual residual]``).
    The first active set: the bounds that ``xg`` breaks (``guess_given``); else one active-set
    step from the warm start ``(xw, yw)`` when both are given; else the bounds that the
    unconstrained minimiser breaks (one more solve). The warm start always seeds the fallback."""
    dtype = g.dtype
    n = g.shape[0]
    fin_l, fin_u = jnp.isfinite(lo), jnp.isfinite(hi)
    eq = fin_l & fin_u & (lo == hi)
    lo0, hi0 = jnp.where(fin_l, lo, 0.0), jnp.where(fin_u, hi, 0.0)
    hd = jnp.mean(jnp.abs(jnp.diag(H))) if n else jnp.ones((), dtype)
    c = jnp.where(hd > 0, hd, 1.0)
    bscale = 1.0 + jnp.max(jnp.abs(jnp.concatenate([lo0, hi0])), initial=0.0)
    dscale = 1.0 + jnp.max(jnp.abs(g), initial=0.0)

    def guess(x, y):
        """Active sides ``(low, up)`` from an iterate (equalities always on ``up``)."""
        up = eq | (fin_u & (y + c * (x - hi0) > 0))
        low = ~up & fin_l & (y + c * (x - lo0) < 0)
        return low, up

    def solve(low, up):
        act = low | up
        xa = jnp.where(up, hi0, jnp.where(low, lo0, 0.0))
        free = ~act
        K = jnp.where(free[:, None] & free[None, :], H, 0.0) + c * jnp.diag(act.astype(dtype))
        r = jnp.where(free, -g - H @ xa, c * xa)
        x = jnp.where(act, xa, jsl.cho_solve(jsl.cho_factor(K), r))
        y = jnp.where(act, -(H @ x + g), 0.0)
        return x, y

    def kkt(x, y, low, up):
        """Free variables inside their bounds and multipliers of the right sign, to ``tol``."""
        free = ~(low | up)
        out = jnp.where(free, jnp.maximum(jnp.maximum(lo - x, x - hi), 0.0), 0.0)
        wrong = jnp.where(up & ~eq, -y, 0.0) + jnp.where(low, y, 0.0)
        finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
        return (
            finite
            & (jnp.max(out, initial=0.0) <= tol * bscale)
            & (jnp.max(wrong, initial=0.0) <= tol * dscale)
        )

    # The guess wins over the warm start: on the study's rate-limited arm the bounds that the
    # unconstrained minimiser breaks took 2.9 solves in the mean, a step from the shifted last
    # solution and multipliers 4.0 (175 recorded problems), their union 3.0.
    from_warm = warm_x and warm_y and not guess_given
    if from_warm:  # an active-set step from the warm start (e.g. the last solution)
        x0 = xw
    else:
        x0 = xg if guess_given else jsl.cho_solve(jsl.cho_factor(H), -g)
    y0 = yw if from_warm else jnp.zeros(n, dtype)
    finite = lambda v: jnp.where(jnp.isfinite(v), v, 0.0)  # noqa: E731
    low0, up0 = guess(finite(x0), finite(y0))

    def body(st):
        _, _, low, up, k, _, _ = st
        x, y = solve(low, up)
        conv = kkt(x, y, low, up)
        low_n, up_n = guess(x, y)
        # the same guess again without a KKT point (rounding at a degenerate point): no progress
        stuck = jnp.all(low_n == low) & jnp.all(up_n == up)
        return x, y, low_n, up_n, k + 1, conv, stuck

    false = jnp.zeros((), bool)
    st = (x0, y0, low0, up0, jnp.zeros((), jnp.int32), false, false)
    x, y, _, _, k, conv, _ = jax.lax.while_loop(
        lambda s: (s[4] < ACTIVE_SET_ITERS) & ~s[5] & ~s[6], body, st
    )
    conv = conv & ~jnp.any(fin_l & fin_u & (lo > hi))
    viol = jnp.max(jnp.maximum(jnp.maximum(lo - x, x - hi), 0.0), initial=0.0)
    dres = jnp.max(jnp.abs(H @ x + g + y), initial=0.0) / dscale
    stats = jnp.stack([jnp.asarray(SOLVED, dtype), k.astype(dtype), viol, dres])
    return x, y, stats, conv


@functools.cache
def box_solver(iters: int, tol: float, warm_x: bool, warm_y: bool, guess_given: bool = False):
    """``solve(H, g, G, lo, hi, xw, yw, xg) -> (x, y, stats)`` for a box (``G`` the identity,
    unused by the active-set method): the active-set method, seeded by the bounds that ``xg``
    breaks when ``guess_given`` (e.g. the unconstrained minimiser, when the caller has it), and
    the interior-point method (``iters``, from ``xw``, ``yw``) on the lanes where it fails.
    Vmappable: under ``jax.vmap`` the failed lanes are gathered into sub-batches of
    ``ceil(FALLBACK_SHARE * batch)`` lanes (:func:`npgmv_jax.compaction.compact_map`), none
    when no lane failed."""

    def ipm(H, g, G, lo, hi, xw, yw, xg):
        return _ipm(H, g, G, lo, hi, xw, yw, iters, tol, warm_x, warm_y, True)

    def active(H, g, G, lo, hi, xw, yw, xg):
        return _active_set(H, g, lo, hi, xw, yw, xg, tol, warm_x, warm_y, guess_given)

    def after(st_ipm, st):  # the interior-point statistics, its iterations after the solves
        return st_ipm.at[..., 1].add(st[..., 1])

    @jax.custom_batching.custom_vmap
    def solve(*args):
        x, y, st, conv = active(*args)

        def fall_back():
            xi, yi, sti = ipm(*args)
            return xi, yi, after(sti, st)

        return jax.lax.cond(conv, lambda: (x, y, st), fall_back)

    @solve.def_vmap
    def solve_rule(axis_size, in_batched, *args):
        axes = tuple(0 if b else None for b in in_batched)
        x, y, st, conv = jax.vmap(active, in_axes=axes, axis_size=axis_size)(*args)
        batch_ipm = jax.vmap(ipm, in_axes=axes)  # on sub-batches of the batched inputs
        C = capacity_lanes(FALLBACK_SHARE, axis_size)
        xi, yi, sti = compact_map(batch_ipm, ~conv, (x, y, st), args, in_batched, C)
        sti = jnp.where(conv[:, None], st, after(sti, st))
        return (xi, yi, sti), (True, True, True)

    return solve
