"""Dense convex QP solver for the constrained NPGMV step (docs/algorithm.md §7).

Problem, for one sample (batch with ``jax.vmap``)::

    minimise   1/2 x' H x + g' x        H (n, n) symmetric positive definite
    subject to lo <= G x <= hi          G (mc, n); entries of lo, hi may be -inf / +inf

Rows with ``lo == hi`` are equalities. Multipliers ``y`` follow the OSQP sign convention
``H x + g + G' y = 0``: ``y_i > 0`` at an active upper bound, ``y_i < 0`` at an active lower bound.

Method: a primal-dual interior point method with Mehrotra's predictor-corrector, written for the
two-sided rows directly (one slack/dual pair per finite side, no doubling of ``G``; the two sides
are stacked so that each elementwise step is one operation). Each iteration forms and
Cholesky-factors the ``n x n`` normal matrix ``H + G' W G``. The problem is scaled first (rows of
``G`` to unit infinity norm, the cost to unit mean diagonal). Simple bounds: when ``G`` is a
NumPy array whose rows each hold one nonzero in distinct columns (:func:`bounds_rows`; e.g. the
rate rows of an incremental move plan), the rows become bounds on ``x``, solved by the
primal-dual active-set method of :mod:`npgmv_jax.qp_box` (exact, 1-8 linear solves; ``x_guess``
seeds its first active set), with the interior-point method as its fallback, every product with
``G`` skipped there (the normal matrix is ``H`` plus a diagonal); the multipliers and residuals
are returned for the rows as given. ``QPInfo.iterations`` counts the active-set solves plus any
interior-point iterations. A ``lax.while_loop`` with a
small, fixed maximum number of iterations stops when all lanes of a batch have converged; converged
lanes are frozen (no drift) while others finish.

Derivatives (``jax.jvp``, ``jax.grad``) are implicit: a ``custom_jvp`` differentiates the KKT
system at the active set found by the solver,
``[H, G_A'; G_A, 0] [dx; dy_A] = -[dH x + dg + dG' y; dG_A x - db_A]``, inactive multipliers fixed
at zero. This is the exact derivative wherever the active set is locally constant (strict
complementarity, independent active rows); at degenerate points it is a one-sided derivative.

Failures inside jit are data: ``QPInfo.status`` is 0 (solved to ``tol``), 1 (iteration budget
spent), 2 (infeasible bounds ``lo > hi``, stalled primal residual, or non-finite values).

Batches: :func:`solve_qp_lanes` solves only where a flag asks for it; under ``jax.vmap`` it gathers
those lanes into a compact sub-batch (``custom_vmap``) instead of running the QP on every lane.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npgmv_jax.compaction import capacity_lanes, compact_map
from npgmv_jax.qp_box import box_solver
from npgmv_jax.qp_ipm import (  # noqa: F401 - the core's constants and active_set re-exported
    INFEASIBLE,
    MAX_ITER,
    S0_WARM,
    SOLVED,
    _ipm,
    _kkt_tangent,
    _solve,
    active_set,
)


class QPInfo(NamedTuple):
    """Solver diagnostics (all scalars except ``y``); batched leading axes under ``vmap``."""

    status: jax.Array  # () int32: 0 solved, 1 max iterations, 2 infeasible / non-finite
    iterations: jax.Array  # () int32: interior-point iterations (box: active-set solves + those)
    primal_residual: jax.Array  # () max row violation max(lo - Gx, Gx - hi, 0), unscaled
    dual_residual: jax.Array  # () ||H x + g + G' y||_inf / (1 + ||g||_inf), unscaled
    objective: jax.Array  # () 1/2 x'Hx + g'x (differentiable)
    y: jax.Array  # (mc,) multipliers, OSQP convention H x + g + G' y = 0 (for warm starts)


FLOAT32_MIN_TOL = 1e-6  # ~8 eps: float32 cannot meet a smaller relative KKT tolerance


def default_tol(dtype) -> float:
    """Default relative KKT tolerance: 1e-10 in float64, 1e-6 in float32."""
    return 1e-10 if jnp.finfo(dtype).bits >= 64 else FLOAT32_MIN_TOL


def resolve_tol(tol, dtype) -> float:
    """The tolerance a solve uses: ``default_tol(dtype)`` for None; in float32 at least
    ``FLOAT32_MIN_TOL``. A tolerance meant for float64 (e.g. a config's ``qp.tol: 1e-8`` run with
    ``precision: float32``) is unreachable there: every active QP would spend its iteration
    budget and report status 1 (measured on the quadruple tank at P+: 101 of 300 steps "failed"
    at 1e-8 and none at 1e-6, with the same levels to 0.01 cm)."""
    if tol is None:
        return default_tol(dtype)
    return float(tol) if jnp.finfo(dtype).bits >= 64 else max(float(tol), FLOAT32_MIN_TOL)


def solve_qp(
    H: jax.Array,
    g: jax.Array,
    G: jax.Array,
    lo: jax.Array,
    hi: jax.Array,
    x_warm: jax.Array | None = None,
    y_warm: jax.Array | None = None,
    *,
    iters: int = 30,
    tol: float | None = None,
    x_guess: jax.Array | None = None,
) -> tuple[jax.Array, QPInfo]:
    """Solve ``min 1/2 x'Hx + g'x  s.t.  lo <= G x <= hi`` (jittable, vmappable, differentiable).

    Args:
      H: (n, n) symmetric positive definite cost matrix (only its symmetric part is used).
      g: (n,) linear cost.
      G: (mc, n) constraint rows (``mc`` may be 0).
      lo, hi: (mc,) bounds; ``-inf`` / ``+inf`` mean no bound, ``lo == hi`` an equality.
      x_warm: optional (n,) primal warm start (e.g. the previous step's shifted solution).
      y_warm: optional (mc,) multiplier warm start (``QPInfo.y`` of a previous solve).
      iters: static maximum number of interior-point iterations.
      tol: static relative tolerance on the scaled primal and dual residuals; the mean
        complementarity must fall below ``1e-3 tol`` (default ``default_tol(dtype)``; in
        float32 at least ``FLOAT32_MIN_TOL``, see :func:`resolve_tol`).
      x_guess: optional (n,) point whose broken bounds are the box path's first active set,
        e.g. the unconstrained minimiser when the caller has it (saves a solve); by default the
        box path computes the unconstrained minimiser. Unused by rows that are not a box.

    Returns:
      ``x`` (n,) and ``QPInfo``. Gradients flow to ``H, g, G, lo, hi`` (not to the warm starts
      or the guess).
    """
    H = jnp.asarray(H)
    dtype = jnp.result_type(H, g, G, lo, hi)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    bounds = bounds_rows(G)
    H, g, G, lo, hi = (jnp.asarray(a, dtype) for a in (H, g, G, lo, hi))
    n, mc = g.shape[0], lo.shape[0]
    if H.shape != (n, n) or G.shape != (mc, n) or hi.shape != (mc,):
        raise ValueError(
            f"solve_qp: expected H (n, n), g (n,), G (mc, n), lo (mc,), hi (mc,); got H "
            f"{H.shape}, g {g.shape}, G {G.shape}, lo {lo.shape}, hi {hi.shape}"
        )
    tol = resolve_tol(tol, dtype)
    warm_x, warm_y = x_warm is not None, y_warm is not None
    xw = jnp.zeros(n, dtype) if x_warm is None else jnp.asarray(x_warm, dtype)
    yw = jnp.zeros(mc, dtype) if y_warm is None else jnp.asarray(y_warm, dtype)
    H = 0.5 * (H + H.T)
    ident = bounds is not None

    guess = x_guess is not None
    xg = jnp.zeros(n, dtype) if x_guess is None else jnp.asarray(x_guess, dtype)
    _check_start("solve_qp", n, mc, xw, yw, xg)

    def solve(G_, lo_, hi_, yw_):
        return _solve(
            H, g, G_, lo_, hi_, xw, yw_, xg, int(iters), tol, warm_x, warm_y, ident, guess
        )

    x, y, stats = _rows_or_box(solve, bounds, G, lo, hi, yw)
    objective = 0.5 * x @ (H @ x) + g @ x
    info = QPInfo(
        status=stats[0].astype(jnp.int32),
        iterations=stats[1].astype(jnp.int32),
        primal_residual=stats[2],
        dual_residual=stats[3],
        objective=objective,
        y=y,
    )
    return x, info


def _check_start(where: str, n: int, mc: int, xw, yw, xg=None):
    """One clear error for a warm start or guess of the wrong shape (else a deep traceback)."""
    for name, v, want in (("x_warm", xw, (n,)), ("y_warm", yw, (mc,)), ("x_guess", xg, (n,))):
        if v is not None and v.shape != want:
            raise ValueError(f"{where}: {name}: expected shape {want}, got shape {v.shape}")


def row_violation(G: jax.Array, lo: jax.Array, hi: jax.Array, x: jax.Array) -> jax.Array:
    """Max violation ``max_i max(lo_i - G_i x, G_i x - hi_i, 0)`` (scalar; 0 when ``mc == 0``)."""
    Gx = G @ x
    v = jnp.maximum(jnp.maximum(lo - Gx, Gx - hi), 0.0)
    return jnp.max(v, initial=0.0)


def bounds_rows(G) -> tuple[np.ndarray, np.ndarray] | None:
    """``(cols, scale)`` when the rows of a concrete (NumPy) ``G`` are simple bounds, else None.

    Simple bounds: every row has exactly one nonzero, ``G[i, cols[i]] = scale[i]``, and no two
    rows share a column. Then ``lo <= G x <= hi`` is a box on ``x`` and the solvers skip every
    product with ``G`` (the Newton matrix is ``H`` plus a diagonal). A traced ``G`` (a
    ``jax.Array`` inside ``jit``) is never recognised: pass the NumPy array to get this path.
    """
    if not isinstance(G, np.ndarray) or G.ndim != 2 or G.shape[0] == 0:
        return None
    if not np.issubdtype(G.dtype, np.number) or not np.all(np.isfinite(G)):
        return None
    nz = G != 0
    if not np.all(nz.sum(axis=1) == 1):
        return None
    cols = np.argmax(nz, axis=1)
    if np.unique(cols).size != cols.size:
        return None
    return cols, G[np.arange(cols.size), cols]


def _to_bounds(bounds, n, lo, hi, yw):
    """Rows ``lo_i <= scale_i x[cols_i] <= hi_i`` as bounds on ``x`` ((n,) each, +-inf where a
    variable has no row) and the row multipliers ``yw`` as those of the bounds."""
    cols, scale = bounds
    pos = scale > 0
    lo_r, hi_r = jnp.where(pos, lo, hi) / scale, jnp.where(pos, hi, lo) / scale
    if cols.size == n and np.array_equal(cols, np.arange(n)):
        return lo_r, hi_r, yw * scale
    lo_x = jnp.full(n, -jnp.inf, lo.dtype).at[cols].set(lo_r)
    hi_x = jnp.full(n, jnp.inf, lo.dtype).at[cols].set(hi_r)
    return lo_x, hi_x, jnp.zeros(n, yw.dtype).at[cols].set(yw * scale)


def _rows_or_box(solve, bounds, G, lo, hi, yw, active=None):
    """``solve(G, lo, hi, y_warm) -> (x, y, stats)`` on the rows as given, or, for simple
    bounds (``bounds`` of :func:`bounds_rows`), on their box ``G = I`` with the multipliers and
    the row violation mapped back to the rows (the one place of that rule)."""
    if bounds is None:
        return solve(G, lo, hi, yw)
    n = G.shape[1]
    lo_x, hi_x, yw_x = _to_bounds(bounds, n, lo, hi, yw)
    x, y, stats = solve(jnp.eye(n, dtype=lo.dtype), lo_x, hi_x, yw_x)
    y, stats = _from_bounds(bounds, G, lo, hi, x, y, stats, active)
    return x, y, stats


def _from_bounds(bounds, G, lo, hi, x, y_x, stats, active=None):
    """The row multipliers from those of the bounds; the row violation in the rows' units."""
    cols, scale = bounds
    y = (y_x if np.array_equal(cols, np.arange(y_x.shape[-1])) else y_x[cols]) / scale
    if np.any(np.abs(scale) != 1):
        viol = row_violation(G, lo, hi, x)
        if active is not None:
            viol = jnp.where(active, viol, 0.0)
        stats = stats.at[2].set(viol.astype(stats.dtype))
    return y, stats


# ------------------------------------------------------------------------------------------------
# The QP only on the lanes that need it (compaction under vmap).


def solve_qp_lanes(
    active,
    x_default,
    H,
    g,
    G,
    lo,
    hi,
    x_warm=None,
    y_warm=None,
    *,
    iters: int = 30,
    tol: float | None = None,
    capacity: float | int | None = None,
    prepare=None,
) -> tuple[jax.Array, QPInfo]:
    """``solve_qp`` where ``active``, ``x_default`` (no iterations, zero multipliers) elsewhere.

    For one sample this is a ``lax.cond``. Under ``jax.vmap`` a ``lax.cond`` becomes a select of
    both branches (every lane pays for the QP); here, with ``capacity`` given, the batched rule
    (``jax.custom_batching.custom_vmap``) gathers the active lanes into a sub-batch of ``C`` lanes
    (``capacity`` lanes if an int, ``ceil(capacity * batch)`` if a float in (0, 1]), solves it,
    scatters the results back, and repeats for the next ``C`` active lanes until none is left (a
    ``lax.while_loop`` of ``ceil(active / C)`` passes, all of ``C`` lanes; no pass when no lane is
    active). Unused slots of a pass repeat one of its lanes (no extra iterations) and are dropped at the scatter
    (:func:`npgmv_jax.compaction.compact_map`). ``capacity=None`` (or ``C >= batch``) solves
    every lane, as ``vmap`` of the cond does.
    Problem data that are not batched (e.g. a controller's rows ``G``) stay shared by the
    sub-batch; a NumPy ``G`` of simple bounds takes the box path of :func:`solve_qp`
    (:func:`bounds_rows`).

    Per lane the result equals the unbatched one (the iterates of a lane, active-set or
    interior-point, do not depend on the other lanes; a converged lane is frozen).

    Derivatives: a ``custom_jvp`` outside the batching rule gives active lanes the implicit KKT
    derivative of ``solve_qp`` and inactive lanes the derivative of ``x_default``; forward and
    reverse mode both work (the tangent is computed on every lane, one linear solve each).

    Args:
      active: () bool, whether to solve.
      x_default: (n,) returned where inactive (e.g. the unconstrained minimiser); on a box
        its broken bounds are also the active-set method's first guess (``solve_qp``'s
        ``x_guess``), so the unconstrained minimiser is the right default.
      H, g, G, lo, hi, x_warm, y_warm, iters, tol: as :func:`solve_qp`.
      capacity: static; None, an int >= 1 or a float in (0, 1].
      prepare: optional static function ``(H, g) -> (H, g)`` that forms the cost from the data
        given as ``H``, ``g`` (of any shapes it takes), e.g. ``(M, b) -> (M'M, M'b)``: it then
        runs inside the QP pass, on the lanes that need the QP only (and on every lane for the
        derivatives and ``QPInfo.objective``, when they are used).

    Returns:
      ``x`` (n,) and ``QPInfo`` (``iterations`` 0 and ``y`` zeros where inactive).
    """
    H = jnp.asarray(H)
    dtype = jnp.result_type(H, g, G, lo, hi, x_default)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    bounds = bounds_rows(G)
    H, g, G, lo, hi, x_default = (jnp.asarray(a, dtype) for a in (H, g, G, lo, hi, x_default))
    form = _symmetric_cost if prepare is None else _prepared(prepare)
    Hs, gs = jax.eval_shape(form, H, g)
    n, mc = gs.shape[0], lo.shape[0]
    if Hs.shape != (n, n) or G.shape != (mc, n) or hi.shape != (mc,) or x_default.shape != (n,):
        raise ValueError(
            f"solve_qp_lanes: expected H (n, n), g (n,), G (mc, n), lo (mc,), hi (mc,), "
            f"x_default (n,); got H {Hs.shape}, g {gs.shape}, G {G.shape}, lo {lo.shape}, "
            f"hi {hi.shape}, x_default {x_default.shape}"
            + ("" if prepare is None else " (H and g from prepare)")
        )
    if capacity is not None:
        ok_int = isinstance(capacity, int) and not isinstance(capacity, bool) and capacity >= 1
        ok_frac = isinstance(capacity, float) and 0.0 < capacity <= 1.0
        if not (ok_int or ok_frac):
            raise ValueError(
                f"capacity: expected None, an int >= 1 or a float in (0, 1], got {capacity!r}"
            )
    tol = resolve_tol(tol, dtype)
    warm_x, warm_y = x_warm is not None, y_warm is not None
    xw = jnp.zeros(n, dtype) if x_warm is None else jnp.asarray(x_warm, dtype)
    yw = jnp.zeros(mc, dtype) if y_warm is None else jnp.asarray(y_warm, dtype)
    _check_start("solve_qp_lanes", n, mc, xw, yw)
    active = jnp.asarray(active, bool)
    fn = _lane_solver(int(iters), tol, warm_x, warm_y, capacity, bounds is not None, form)
    x, y, stats = _rows_or_box(
        lambda G_, lo_, hi_, yw_: fn(active, x_default, H, g, G_, lo_, hi_, xw, yw_),
        bounds, G, lo, hi, yw, active,
    )  # fmt: skip
    Hf, gf = form(H, g)  # for the objective only (not formed when it is not used)
    info = QPInfo(
        status=stats[0].astype(jnp.int32),
        iterations=stats[1].astype(jnp.int32),
        primal_residual=stats[2],
        dual_residual=stats[3],
        objective=0.5 * x @ (Hf @ x) + gf @ x,
        y=y,
    )
    return x, info


def _symmetric_cost(H, g):
    """The cost as given, ``H`` symmetrised (only its symmetric part is used)."""
    return 0.5 * (H + H.T), g


@functools.cache
def _prepared(prepare):
    """``prepare`` then :func:`_symmetric_cost` (one function per ``prepare``: a static key)."""
    return lambda H, g: _symmetric_cost(*prepare(H, g))


@functools.cache
def _lane_solver(
    iters: int, tol: float, warm_x: bool, warm_y: bool, capacity, ident=False, form=None
):
    """The custom_jvp(custom_vmap(...)) solver for one set of static options; ``form(H, g)``
    forms the cost from the data inside the pass (``_symmetric_cost`` or ``_prepared``)."""

    def qp(xg, H, g, G, lo, hi, xw, yw):
        """One lane's QP: the cost formed, then the box or the interior-point method."""
        H, g = form(H, g)
        if ident:  # the active-set method from the default's broken bounds; the IPM if it fails
            return box_solver(iters, tol, warm_x, warm_y, True)(H, g, G, lo, hi, xw, yw, xg)
        return _ipm(H, g, G, lo, hi, xw, yw, iters, tol, warm_x, warm_y, ident)

    @jax.custom_batching.custom_vmap
    def lanes(active, x_default, H, g, G, lo, hi, xw, yw):
        def solve(_):
            return qp(x_default, H, g, G, lo, hi, xw, yw)

        def skip(_):  # stats [SOLVED = 0, 0 iterations, 0, 0]
            return x_default, jnp.zeros(lo.shape, x_default.dtype), jnp.zeros(4, x_default.dtype)

        return jax.lax.cond(active, solve, skip, None)

    @lanes.def_vmap
    def lanes_rule(axis_size, in_batched, *args):
        B = axis_size
        active, x_default = (
            a if b else jnp.broadcast_to(a, (B,) + a.shape)
            for a, b in zip(args[:2], in_batched[:2], strict=True)
        )
        # the problem data keep their batching: data shared by all lanes (e.g. the rows G of a
        # controller's limits) stay unbatched, so their products are single matrix products
        data, batched = (x_default, *args[2:]), (True, *in_batched[2:])
        axes = tuple(0 if b else None for b in batched)
        solve = jax.vmap(qp, in_axes=axes)
        C = capacity_lanes(capacity, B)
        mc = args[5].shape[-1]
        y0 = jnp.zeros((B, mc), x_default.dtype)
        st0 = jnp.zeros((B, 4), x_default.dtype)  # SOLVED, 0 iterations, 0 residuals
        if not any(batched[1:]):  # the same problem on every lane: solve it once
            x, y, st = qp(x_default[0], *data[1:])
            x, y, st = (jnp.broadcast_to(v, (B,) + v.shape) for v in (x, y, st))
            a = active[:, None]
            out = (jnp.where(a, x, x_default), jnp.where(a, y, y0), jnp.where(a, st, st0))
            return out, (True, True, True)
        if C >= B:
            x, y, st = solve(*data)
            a = active[:, None]
            out = (jnp.where(a, x, x_default), jnp.where(a, y, y0), jnp.where(a, st, st0))
            return out, (True, True, True)
        out = compact_map(solve, active, (x_default, y0, st0), data, batched, C)
        return out, (True, True, True)

    @jax.custom_jvp
    def solver(active, x_default, H, g, G, lo, hi, xw, yw):
        return lanes(active, x_default, H, g, G, lo, hi, xw, yw)

    @solver.defjvp
    def solver_jvp(primals, tangents):
        active, x_default, H, g, G, lo, hi, xw, yw = primals
        _, dxd, dH, dg, dG, dlo, dhi, _, _ = tangents
        x, y, st = lanes(*primals)
        (H, g), (dH, dg) = jax.jvp(form, (H, g), (dH, dg))
        dx, dy = _kkt_tangent(H, G, lo, hi, x, y, dH, dg, dG, dlo, dhi)
        dx = jnp.where(active, dx, dxd)
        dy = jnp.where(active, dy, 0.0)
        return (x, y, st), (dx, dy, jnp.zeros_like(st))

    return solver


# ------------------------------------------------------------------------------------------------
# Reference: the same problem through qpax (second implementation, used in tests and benchmarks).


def solve_qp_qpax(H, g, G, lo, hi, *, iters: int = 30, tol: float | None = None):
    """Solve the same QP with ``qpax`` (two-sided rows doubled into ``[G; -G] x <= [hi; -lo]``).

    Equalities are passed as two inequalities (qpax needs a static equality count). Returns
    ``(x (n,), converged (), iterations ())``. Needs the optional ``qpax`` package.
    """
    import qpax

    dtype = jnp.result_type(H, g, G, lo, hi)
    tol = (1e-9 if jnp.finfo(dtype).bits >= 64 else 1e-4) if tol is None else tol
    n = g.shape[0]
    Gq = jnp.concatenate([G, -G])
    hq = jnp.concatenate([hi, -lo])
    A, b = jnp.zeros((0, n), dtype), jnp.zeros((0,), dtype)
    x, _, _, _, conv, it = qpax.solve_qp(H, g, A, b, Gq, hq, solver_tol=tol, max_iter=iters)
    return x, conv, it
