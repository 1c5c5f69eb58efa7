"""The solvers of one control step, as module-level functions chosen from a registry table.

Every solver has the same signature::

    solve(spec: Spec, params: NPGMVParams, state: NPGMVState, prob: Problem) -> Solution

``spec`` holds the static options (connection matrix ``T_u``, selector ``S``, ``beta``, ``W1``,
Newton budget, limits), ``prob`` the traced data of this step (the horizon prediction, the
control-weighting pieces, the warm start), and the :class:`Solution` the moves ``V``, the
full-horizon ``ΔU = T_u V`` and ``ΔU0 = W1_N(ΔU)``, the optimality residual and the QP diagnostics.

Table (:data:`SOLVERS`, name -> :class:`SolverEntry`):

=============  ==============================================================  ================
name           method                                                          QP (constraints)
=============  ==============================================================  ================
``special``    special form (94), ``W1 = I``: one LU solve of                   ``"signal"``
               ``(T'(Y'Y + Toeplitz_F)T + Λ²) V = -T'(Y'Dt + f_free)``
``cholesky``   the same by Cholesky; needs a static symmetric PSD ``F0``        ``"signal"``
``gpc``        GPC (53): Cholesky of ``T'Y'YT + Λ²``; needs ``Fc = 0``           ``"cost"``
``newton``     general form (81), nonlinear ``W1``: damped Newton on ``Φ(V)``   none
``riccati``    special form by the O(N) Riccati recursion on the per-step      ``"signal"``
               matrices (no ``Y_P``); static symmetric PSD ``F0``              (dense QP)
``riccati_lu`` the same for any linear ``Fc`` (LU of each stage matrix)         ``"signal"``
                                                                                (dense QP)
=============  ==============================================================  ================

The Riccati entries have ``predictor="matrices"``: the unconstrained step gives them the
per-step :class:`~npgmv_jax.predictor.HorizonMatrices` instead of ``Y_P`` and takes ``ep_pred``,
``y_pred`` and the residual from the solver (forward and adjoint passes, O(N)); move blocking is
a blocked recursion (:func:`_solve_riccati`). With limits they run the dense QP like
``special``. ``solver="auto"`` is :func:`auto_solver` (the measured crossover in N).

With move blocking (``T_u != I``) the built-in dense entries declare ``moves_basis=True``: the
step then takes the prediction in the moves (``prob.pred.YP = Y_P T_u``, ``Gy T_u``;
:func:`moves_basis` is the rule), which their linear forms need instead of ``Y_P``. An entry
without it (the default, e.g. ``newton``) gets the full ``Y_P``.

With limits (``make_npgmv(constraints=...)``) the step calls :func:`solve_qp` instead, which builds
the entry's normal equations (its ``normal`` function) and solves the QP with the entry's
``qp_objective`` (``"signal"``: ``min ||M V + b||²``; ``"cost"``: the GPC cost).

Adding a solver (e.g. an O(N) Riccati recursion) is one function and one line. Write
``solve_riccati(spec, params, state, prob) -> Solution`` (``prob.pred`` is whatever
``predictor.predict_horizon`` returns; ``prob.x_tk``, ``prob.sig_h`` and ``prob.sizes`` give the
point and the signals to re-evaluate stage matrices from), then register it, here in the table
below or from the module that defines it::

    from npgmv_jax.control.solvers import SolverEntry, check_static_psd_fc, register_solver

    register_solver(
        "riccati",
        SolverEntry(solve_riccati, needs_identity_w1=True, check_params=check_static_psd_fc),
    )

``make_npgmv(..., solver="riccati")`` then accepts it: :func:`solver_names` feeds the option check,
``needs_identity_w1`` refuses a nonlinear ``W1``, ``check_params(spec, params)`` runs in
``make_params`` (raise ``ValueError`` naming the field), and ``qp_objective=None`` (the default)
refuses constraints unless you also give ``normal`` (a function ``(spec, params, prob) -> (M, b)``
of the normal equations ``M V = -b``) and ``qp_objective``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve

from ..constraints import constraint_rows, constraint_rows_relaxed, solve_constrained
from ..predictor import dense_prediction
from ..riccati import move_plan, solve_special_riccati
from .options import Spec


class Problem(NamedTuple):
    """Traced data of one solve."""

    pred: Any  # predictor.Prediction: Dt (N+1, re), YP ((N+1) re, (N+1) m), y_free, Gy, x_bar
    TF: Any  # ((N+1) m, (N+1) m)  block Toeplitz of the Markov blocks of Fc
    f_free: Any  # ((N+1) m,)       free response of Fc
    V_warm: Any  # (nv m,)          warm start (previous moves, shifted)
    x_tk: Any  # (n,)               xhat(t+k|t)
    sig_h: Any  # predictor.Signals with N+1 rows from t+k
    sizes: Any  # predictor.Sizes
    y_warm: Any = None  # (nq,) QP multiplier warm start (shifted), None: moves only


class Solution(NamedTuple):
    """Result of one solve."""

    V: Any  # (nv m,)        optimal moves
    dU: Any  # (N+1, m)      ΔU = T_u V (controller outputs over the horizon)
    dU0: Any  # (N+1, m)     ΔU0 = W1_N(ΔU)
    residual: Any  # ()      ||Φ(V)|| (linear forms: ||M V + b||)
    iterations: Any  # ()    int32 Newton iterations (0 for a linear solve)
    qp_status: Any  # ()     int32 0 solved / unconstrained, 1 max iterations, 2 failed
    qp_iterations: Any  # () int32
    max_violation: Any  # () hard-row violation
    soft_violation: Any  # () soft-row violation
    ep_pred: Any = None  # (N+1, re) Dt + Y_P ΔU0 from the solver (None: the step forms it)
    y_pred: Any = None  # (N+1, r)   y_free + Gy ΔU0 from the solver (None: the step forms it)
    qp_relaxed: Any = None  # () bool: hard rows were infeasible and relaxed (qp_options relax)
    qp_y: Any = None  # (nq,)       QP multipliers (warm start of the next step), None: no QP


@dataclass(frozen=True)
class SolverEntry:
    """One row of :data:`SOLVERS` (see the module docstring)."""

    solve: Callable  # (spec, params, state, prob) -> Solution, unconstrained
    needs_identity_w1: bool = True
    qp_objective: str | None = None  # "signal" | "cost" | None (no constrained form)
    normal: Callable | None = None  # (spec, params, prob) -> (M, b) for the QP
    check_params: Callable | None = None  # (spec, params) -> None, ValueError naming the field
    predictor: str = "dense"  # "dense": prob.pred is a Prediction (Y_P); "matrices": the
    # per-step HorizonMatrices (predictor.predict_matrices), prob.TF / prob.f_free None
    moves_basis: bool = False  # True: with move blocking (T_u != I) the dense prediction is
    # taken in the moves, prob.pred.YP = Y_P T_u and .Gy = Gy T_u (see moves_basis below)


# ------------------------------------------------------------------------------------------------
# Control-weighting pieces and W1 over the horizon


def markov_toeplitz(Fc, N1: int, m: int):
    """Block lower-triangular Toeplitz ((N+1)m)^2 of the Markov blocks of ``Fc``."""
    F0 = Fc.F0
    if Fc.Af.shape[0] == 0:
        return jnp.kron(jnp.eye(N1, dtype=F0.dtype), F0)

    def body(G, _):  # G = Af^j Bf
        return Fc.Af @ G, Fc.Cf @ G

    _, hs = jax.lax.scan(body, Fc.Bf, None, length=N1 - 1)  # h_1 .. h_N
    blocks = jnp.concatenate([F0[None], hs], axis=0)  # (N1, m, m)
    idx = np.arange(N1)[:, None] - np.arange(N1)[None, :]
    T = jnp.where((idx >= 0)[:, :, None, None], blocks[np.clip(idx, 0, None)], 0.0)
    return T.transpose(0, 2, 1, 3).reshape(N1 * m, N1 * m)


def free_fc(Fc, xf, N1: int):
    """Free response of ``Fc`` to past controller outputs: ``Cf Af^i xf`` for i = 0..N, (N+1, m)."""
    m = Fc.F0.shape[0]
    if Fc.Af.shape[0] == 0:
        return jnp.zeros((N1, m), Fc.F0.dtype)

    def body(x, _):
        return Fc.Af @ x, Fc.Cf @ x

    _, f = jax.lax.scan(body, xf, None, length=N1)
    return f


def w1_horizon(spec: Spec, theta, s_w, u_prev, u0_prev, dU):
    """``ΔU0 = W1_N(ΔU)``: (N+1, m) -> (N+1, m), scanning the stateful operator."""
    U = u_prev + jnp.cumsum(dU, axis=0) if spec.beta else dU

    def body(s, u):
        u0, s = spec.W1.apply(theta, s, u)
        return s, u0

    _, U0 = jax.lax.scan(body, s_w, U)
    if spec.beta:
        return U0 - jnp.concatenate([u0_prev[None], U0[:-1]], axis=0)
    return U0


# ------------------------------------------------------------------------------------------------
# Linear forms


def moves_basis(spec: Spec) -> bool:
    """Whether the step's dense prediction is taken with respect to the moves ``V``
    (``predict_horizon(..., moves=T_u)``: ``YP = Y_P T_u``, ``Gy = Gy T_u``, ((N+1) re, nV)).

    The one rule: move blocking (``T_u != I``), a dense prediction (a constrained step, or an
    entry with ``predictor="dense"``) and an entry that declares ``moves_basis`` (its solve
    only needs ``Y_P T_u``: the linear forms, ``W1 = I``, ``ΔU0 = T_u V``). It saves the
    (N+1) m - nV columns of the sensitivity recursion and the product with ``T_u``
    (the study's N = 40, 14 moves: 84 -> 30 columns per horizon step)."""
    return (
        not spec.T_identity
        and SOLVERS[spec.solver].moves_basis
        and (spec.limits is not None or SOLVERS[spec.solver].predictor == "dense")
    )


def _moves_matrix(spec: Spec, prob: Problem):
    T = jnp.asarray(spec.T_u, prob.pred.YP.dtype)
    in_moves = spec.T_identity or moves_basis(spec)
    YT = prob.pred.YP if in_moves else prob.pred.YP @ T  # ((N+1) re, nV)
    return T, YT


def _rhs(spec: Spec, prob: Problem, T, YT):
    dt_vec = prob.pred.Dt.reshape(-1)
    return YT.T @ dt_vec + (prob.f_free if spec.T_identity else T.T @ prob.f_free)


def normal_special(spec: Spec, params, prob: Problem):
    """Special form: ``M = T'(Y'Y + Toeplitz_F)T + Λ²``, ``b = T'(Y'Dt + f_free)``."""
    T, YT = _moves_matrix(spec, prob)
    lam2 = params.lam.reshape(-1) ** 2
    b = _rhs(spec, prob, T, YT)
    TF = prob.TF
    M = YT.T @ YT + (TF if spec.T_identity else T.T @ TF @ T) + jnp.diag(lam2)
    return M, b


def normal_gpc(spec: Spec, params, prob: Problem):
    """GPC (53): ``M = T'Y'YT + Λ²`` (symmetric positive definite), ``b = T'(Y'Dt + f_free)``."""
    T, YT = _moves_matrix(spec, prob)
    lam2 = params.lam.reshape(-1) ** 2
    b = _rhs(spec, prob, T, YT)
    M = YT.T @ YT + jnp.diag(lam2)
    return M, b


def _linear_solution(spec: Spec, M, b, V, qp=None) -> Solution:
    res = jnp.linalg.norm(M @ V + b)
    T = jnp.asarray(spec.T_u, V.dtype)
    dU = (T @ V).reshape(spec.N1, spec.m)
    zero = jnp.zeros((), jnp.int32)
    fzero = jnp.zeros((), V.dtype)
    qp = (zero, zero, fzero, fzero) if qp is None else qp
    return Solution(V, dU, dU, res, zero, *qp)


def solve_special_lu(spec: Spec, params, state, prob: Problem) -> Solution:
    """Special form (94) by LU (``M`` is not symmetric when ``Fc`` is dynamic)."""
    M, b = normal_special(spec, params, prob)
    return _linear_solution(spec, M, b, -jnp.linalg.solve(M, b))


def solve_cholesky(spec: Spec, params, state, prob: Problem) -> Solution:
    """Special form by Cholesky (symmetric positive definite ``M`` for a static PSD ``F0``)."""
    M, b = normal_special(spec, params, prob)
    return _linear_solution(spec, M, b, -cho_solve(cho_factor(M), b))


def solve_gpc(spec: Spec, params, state, prob: Problem) -> Solution:
    """GPC (53) by Cholesky of ``T'Y'YT + Λ²``."""
    M, b = normal_gpc(spec, params, prob)
    return _linear_solution(spec, M, b, -cho_solve(cho_factor(M), b))


def solve_qp(spec: Spec, params, state, prob: Problem) -> Solution:
    """The constrained step: the entry's normal equations and the QP of
    :func:`npgmv_jax.constraints.solve_constrained` with the entry's objective.

    Static QP options (``spec``, from ``make_npgmv(qp_options=...)``): ``compact`` (the QP only
    on the lanes whose special-form solution breaks a row, under ``vmap``), ``relax`` (infeasible
    merged hard rows relaxed by :func:`~npgmv_jax.constraints.constraint_rows_relaxed`; reported
    in ``Solution.qp_relaxed``), ``warm_multipliers`` (``prob.y_warm`` used, ``Solution.qp_y``
    returned for the next step). ``Solution.qp_status`` is the QP's own 0/1/2 (the step turns a
    relaxed step into status 3)."""
    entry = SOLVERS[spec.solver]
    M, b = entry.normal(spec, params, prob)
    pred = prob.pred
    row_args = (
        spec.limits,
        spec.T_u,
        spec.beta,
        state.u_prev,
        spec.m,
        pred.y_free if spec.cons_soft else None,
        pred.Gy if spec.cons_soft else None,
    )
    kw = dict(blocks=spec.cons_blocks, gy_moves=moves_basis(spec))
    relaxed = None
    if spec.qp_relax:
        hard, soft, relaxed = constraint_rows_relaxed(*row_args, **kw)
    else:
        hard, soft = constraint_rows(*row_args, **kw)
    y_warm = prob.y_warm if spec.qp_warm_multipliers else None
    V, ci = solve_constrained(
        M,
        b,
        hard.G,
        hard.lo,
        hard.hi,
        (prob.V_warm, y_warm),
        soft=soft,
        objective=entry.qp_objective,
        compact=spec.qp_compact,
        **spec.qp_options,
    )
    qp = (ci.status, ci.iterations, ci.max_violation, ci.soft_violation)
    sol = _linear_solution(spec, M, b, V, qp)
    return sol._replace(qp_relaxed=relaxed, qp_y=ci.qp_y if spec.qp_warm_multipliers else None)


# ------------------------------------------------------------------------------------------------
# O(N) Riccati recursion of the special form (npgmv_jax.riccati)


def _solve_riccati(spec: Spec, params, state, prob: Problem, symmetric: bool) -> Solution:
    """Special form (94) by the backward Riccati sweep of
    :func:`npgmv_jax.riccati.solve_special_riccati` on the per-step matrices ``prob.pred``
    (:class:`~npgmv_jax.predictor.HorizonMatrices`); O(N) instead of the dense O(N³).

    Move blocking (``T_u ≠ I``) is handled in the recursion (decisions only at the first sample
    of each move; absolute moves held as an extra state). A ``T_u`` that is not a control
    profile's (:func:`~npgmv_jax.riccati.move_plan` is None; never for the ``T_u`` of
    ``make_npgmv``) falls back to the dense form from the same matrices
    (:func:`~npgmv_jax.predictor.dense_prediction`, then Cholesky / LU as ``cholesky`` /
    ``special``); :func:`solve_method` names the path. The predictions and the residual
    ``||M V + b||`` come from the forward pass and an independent adjoint pass, without ``Y_P``.
    """
    plan = move_plan(spec.T_u, spec.m)
    hm = prob.pred
    if plan is None:  # dense fallback, same matrices
        pred = dense_prediction(hm, prob.x_tk)
        TF = markov_toeplitz(params.Fc, spec.N1, spec.m)
        f_free = free_fc(params.Fc, state.xf, spec.N1).reshape(-1)
        dense = prob._replace(pred=pred, TF=TF, f_free=f_free)
        # full-basis Y_P here: moves_basis(spec) is False for a "matrices" entry without limits
        sol = (solve_cholesky if symmetric else solve_special_lu)(spec, params, state, dense)
        dU0 = sol.dU0.reshape(-1)
        ep = pred.Dt + (pred.YP @ dU0).reshape(spec.N1, -1)
        y = pred.y_free + (pred.Gy @ dU0).reshape(spec.N1, -1)
        return sol._replace(ep_pred=ep, y_pred=y)
    r = solve_special_riccati(
        hm, prob.x_tk, params.lam, params.Fc, state.xf, plan, symmetric=symmetric
    )
    zero = jnp.zeros((), jnp.int32)
    fzero = jnp.zeros((), r.V.dtype)
    return Solution(
        r.V, r.dU, r.dU, r.residual, zero, zero, zero, fzero, fzero, ep_pred=r.ep, y_pred=r.y
    )


def solve_riccati(spec: Spec, params, state, prob: Problem) -> Solution:
    """``riccati``: static symmetric PSD ``F0`` (Cholesky of each ``m x m`` stage matrix)."""
    return _solve_riccati(spec, params, state, prob, symmetric=True)


def solve_riccati_lu(spec: Spec, params, state, prob: Problem) -> Solution:
    """``riccati_lu``: any linear ``Fc`` (LU of each stage matrix; it needs every stage matrix
    nonsingular, guaranteed for a symmetric PSD ``F0`` with ``Λ > 0``; a breakdown shows as a
    non-finite residual: status bit 8, control held)."""
    return _solve_riccati(spec, params, state, prob, symmetric=False)


def solve_method(spec: Spec) -> str:
    """One line naming how a built controller solves its step (for logs and reports)."""
    name = spec.solver
    if spec.limits is not None:
        return f"{name}: dense normal equations and the QP (constraints)"
    if SOLVERS[name].predictor == "matrices":
        if move_plan(spec.T_u, spec.m) is None:
            return f"{name}: dense fallback (T_u is not a control profile's)"
        blocked = "" if spec.T_identity else ", blocked recursion (T_u != I)"
        return f"{name}: O(N) Riccati recursion{blocked}"
    return name


# ------------------------------------------------------------------------------------------------
# General form: damped Newton


def solve_newton(spec: Spec, params, state, prob: Problem) -> Solution:
    """General form (81), nonlinear ``W1``: damped Newton on
    ``Φ(V) = T'Y'(Dt + Y ΔU0) + Λ² S ΔU0 + T' F_N(ΔU) = 0`` (Jacobian by ``jax.jacfwd``), warm
    started, a fixed budget of ``spec.newton_iters`` iterations, ``spec.newton_backtracks`` step
    halvings each (the first step length that decreases ``||Φ||`` is taken; none: kept)."""
    N1, m = spec.N1, spec.m
    pred = prob.pred
    T, YT = _moves_matrix(spec, prob)
    dt_vec = pred.Dt.reshape(-1)
    lam2 = params.lam.reshape(-1) ** 2
    Sm = jnp.asarray(spec.S, T.dtype)
    horizon = lambda dU: w1_horizon(spec, params.theta, state.s_w, state.u_prev, state.u0_prev, dU)

    def phi(V):
        dU = (T @ V).reshape(N1, m)
        dU0 = horizon(dU)
        e = dt_vec + pred.YP @ dU0.reshape(-1)
        return (
            YT.T @ e
            + lam2 * (Sm @ dU0.reshape(-1))
            + T.T @ (prob.f_free + prob.TF @ dU.reshape(-1))
        )

    def newton(V, _):
        F = phi(V)
        J = jax.jacfwd(phi)(V)
        step = jnp.linalg.solve(J, F)
        nF = jnp.linalg.norm(F)

        def trial(carry, a):
            best, found = carry
            Vt = V - a * step
            nt = jnp.linalg.norm(phi(Vt))
            ok = (~found) & jnp.isfinite(nt) & (nt <= (1.0 - 1e-4 * a) * nF)
            return (jnp.where(ok, Vt, best), found | ok), None

        alphas = 0.5 ** jnp.arange(spec.newton_backtracks, dtype=V.dtype)
        (Vn, _), _ = jax.lax.scan(trial, (V, jnp.zeros((), bool)), alphas)
        return Vn, None

    V, _ = jax.lax.scan(newton, prob.V_warm, None, length=spec.newton_iters)
    res = jnp.linalg.norm(phi(V))
    dU = (T @ V).reshape(N1, m)
    dU0 = horizon(dU)
    zero = jnp.zeros((), jnp.int32)
    fzero = jnp.zeros((), dt_vec.dtype)
    return Solution(
        V, dU, dU0, res, jnp.asarray(spec.newton_iters, jnp.int32), zero, zero, fzero, fzero
    )


# ------------------------------------------------------------------------------------------------
# Parameter requirements of the solvers (run by make_params on concrete values)


def check_zero_fc(spec: Spec, p) -> None:
    """GPC: ``Fc = 0`` (no ``F0``, no ``F1`` dynamics)."""
    if np.any(np.asarray(p.Fc.F0) != 0) or p.Fc.Af.shape[0] > 0:
        raise ValueError("Fc: solver 'gpc' needs Fc = 0 (use 'special' for NPGMV)")


def check_static_psd_fc(spec: Spec, p) -> None:
    """Cholesky of the special form: a static (no ``F1``) symmetric positive semi-definite ``F0``
    (a negative or indefinite ``F0``, legitimate for the LU form, is refused here)."""
    name = spec.solver
    nfc = p.Fc.Af.shape[0]
    F0 = np.asarray(p.Fc.F0, dtype=float)
    scale = max(float(np.max(np.abs(F0))), 1e-300)
    if nfc > 0:
        raise ValueError(
            f"Fc: solver {name!r} needs a static Fc (no F1 dynamics), got {nfc} "
            "F1 states; use solver 'special'"
        )
    if np.max(np.abs(F0 - F0.T)) > 1e-12 * scale or (
        np.min(np.linalg.eigvalsh(0.5 * (F0 + F0.T))) < -1e-12 * scale
    ):
        raise ValueError(
            f"Fc.F0: solver {name!r} needs a symmetric positive semi-definite F0, "
            f"got {F0.tolist()!r}; use solver 'special'"
        )


# ------------------------------------------------------------------------------------------------
# The table

SOLVERS: dict[str, SolverEntry] = {
    "special": SolverEntry(solve_special_lu, True, "signal", normal_special, moves_basis=True),
    "cholesky": SolverEntry(
        solve_cholesky, True, "signal", normal_special, check_static_psd_fc, moves_basis=True
    ),
    "gpc": SolverEntry(solve_gpc, True, "cost", normal_gpc, check_zero_fc, moves_basis=True),
    "newton": SolverEntry(solve_newton, needs_identity_w1=False),
    "riccati": SolverEntry(
        solve_riccati,
        True,
        "signal",
        normal_special,
        check_static_psd_fc,
        predictor="matrices",
        moves_basis=True,
    ),
    "riccati_lu": SolverEntry(
        solve_riccati_lu, True, "signal", normal_special, predictor="matrices", moves_basis=True
    ),
}


def register_solver(name: str, entry: SolverEntry) -> None:
    """Add (or replace) a solver in :data:`SOLVERS` (see the module docstring)."""
    if not isinstance(name, str) or not name or name == "auto":
        raise ValueError(
            f"solver name: expected a non-empty string other than 'auto', got {name!r}"
        )
    if not isinstance(entry, SolverEntry):
        raise ValueError(f"solver entry: expected a SolverEntry, got {type(entry).__name__}")
    if entry.qp_objective is not None and entry.normal is None:
        raise ValueError(f"solver {name!r}: qp_objective needs the normal-equations function")
    SOLVERS[name] = entry


# Smallest horizon N from which ``solver="auto"`` takes the Riccati recursion (see auto_solver).
RICCATI_MIN_N = {"batched": 20, "single": 60}


def auto_solver(
    N: int, *, w1_identity: bool = True, constrained: bool = False, T_u=None, m=None, batch=None
) -> str:
    """The solver ``solver="auto"`` resolves to (the one place of the rule).

    - a nonlinear ``W1``: ``"newton"`` (the general form);
    - with limits: ``"special"`` (the QP needs the dense normal equations);
    - else ``"riccati_lu"`` (the O(N) recursion; any linear ``Fc``, like ``special``) when
      ``N >= RICCATI_MIN_N[...]`` and ``T_u`` (if given, with ``m``) is a control profile's,
      otherwise ``"special"`` (dense LU).

    The threshold is ``RICCATI_MIN_N["batched"]`` unless ``batch == 1`` (``"single"``): the
    controller does not know how it will be batched, and Monte-Carlo runs are batched, so
    ``make_npgmv`` uses the batched one. Measured (``benchmarks/bench_riccati.py``, the wired
    step, robot arm, float64, dense ``special`` against ``riccati_lu`` side by side in one
    process on the 2-core CPU machine, heavily loaded: ±30 % noise; speedup of the whole step
    over ``special``, pinned / unpinned):

    ========  =================  =================  =========================
    N         batch 64           batch 1            batch 64, study profile
    ========  =================  =================  =========================
    10        1.20 / 0.91        1.20 / 0.77
    20        1.41 / 1.50        1.20 / 1.57
    40        3.62 / 3.55        1.50 / 2.32        1.69 / 1.99 (14 moves)
    60        6.18 / 6.40        1.85 / 1.49
    ========  =================  =================  =========================

    (the symmetric ``riccati``: 0.98 / 0.76, 1.24 / 1.21, 3.73 / 2.67, 4.88 / 4.78 at batch 64).
    The batch-1 figures were the noisiest (N = 60 timed faster than N = 40); the earlier quiet
    measurement put the batch-1 crossover at N ≈ 60, kept as ``"single"``. With move blocking
    the dense step now takes its prediction in the moves (:func:`moves_basis`): at the study
    profile (N = 40, 14 moves, batch 32, one pinned process) ``special`` went from 22.3k to
    28.5k sample-steps/s, ``riccati_lu`` ran 36k in the same hour, so the rule stands.
    """
    if not w1_identity:
        return "newton"
    if constrained:
        return "special"
    key = "single" if batch == 1 else "batched"
    if N < RICCATI_MIN_N[key]:
        return "special"
    if T_u is not None and move_plan(T_u, m) is None:
        return "special"
    return "riccati_lu"


def solver_names() -> tuple[str, ...]:
    """Accepted values of ``make_npgmv(solver=...)``: ``"auto"`` and the table's keys."""
    return ("auto", *SOLVERS)


def uses_matrices(spec: Spec) -> bool:
    """Whether the step gives the solver per-step matrices (``predict_matrices``) instead of the
    dense prediction: an unconstrained step of an entry with ``predictor="matrices"``."""
    return spec.limits is None and SOLVERS[spec.solver].predictor == "matrices"


def select_solver(spec: Spec) -> Callable:
    """The solve function of a step: :func:`solve_qp` with limits, else the entry's ``solve``."""
    if spec.limits is not None:
        return solve_qp
    return SOLVERS[spec.solver].solve
