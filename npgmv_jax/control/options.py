"""Static options of a controller: checked once at construction into a frozen :class:`Spec`.

Everything here is a Python value (horizon, delay, profile, solver name, connection matrices as
NumPy arrays): the step closes over a ``Spec``, never traces it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import estimator as est_mod
from ..model import InputSubsystem, StateDependentModel, identity_input
from ..profiles import connection_matrix, first_sample_selector, validate_profile

SCHEDULING = ("frozen", "previous", "iterate")
DIAGNOSTICS = ("full", "minimal")
QP_OPTION_KEYS = ("iters", "tol", "compact", "relax", "warm_multipliers")
# QP capacity under vmap when qp_options gives no "compact" (a fraction of the batch; see
# solvers.solve_qp and benchmarks/bench_constrained.py for the measurement behind it)
DEFAULT_COMPACT = 0.25


@dataclass(frozen=True, eq=False)
class Spec:
    """The checked static options of one controller (hashable by identity)."""

    model: StateDependentModel
    N: int  # horizon
    k: int  # delay
    beta: int  # 0 absolute, 1 incremental
    profile: tuple  # ((length, repetitions), ...)
    scheduling: str  # "frozen" | "previous" | "iterate"
    n_iter: int  # extra scheduling iterations ("iterate")
    estimator: str
    solver: str  # a key of npgmv_jax.control.solvers.SOLVERS ("auto" resolved)
    newton_iters: int
    newton_backtracks: int
    W1: InputSubsystem
    T_u: np.ndarray  # ((N+1) m, nv m) connection matrix
    S: np.ndarray  # (nv m, (N+1) m) first-sample selector
    T_identity: bool  # T_u = I (a move every sample)
    nv: int
    limits: Any  # constraints.Limits with at least one finite limit, or None
    cons_blocks: tuple  # hard limit blocks present ("u", "du", "v")
    cons_soft: bool  # output (soft) limits present
    qp_options: dict  # passed to solve_constrained: "iters", "tol"
    diagnostics: str  # "full" | "minimal"
    qp_compact: Any = None  # None (QP on every lane) | int >= 1 | float in (0, 1]
    qp_relax: bool = False  # relax infeasible hard rows (status 3) instead of failing (2)
    qp_warm_multipliers: bool = False  # carry the shifted QP multipliers in the state

    @property
    def N1(self) -> int:
        return self.N + 1

    @property
    def m(self) -> int:
        return self.model.m

    @property
    def preview_length(self) -> int:
        return self.k + self.N + 1


def check_int(name: str, val, lo: int) -> int:
    """``val`` as an int ``>= lo`` (bools refused), else ``ValueError`` naming ``name``."""
    if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
        raise ValueError(f"{name}: expected int >= {lo}, got {val!r}")
    return int(val)


def parse_scheduling(scheduling) -> tuple[str, int]:
    """``"frozen"``, ``"previous"``, ``("iterate", n)`` or ``{"iterate": n}`` -> ``(mode, n)``."""
    if isinstance(scheduling, str):
        if scheduling not in ("frozen", "previous"):
            raise ValueError(
                f"scheduling: expected 'frozen', 'previous' or ('iterate', n), got {scheduling!r}"
            )
        return scheduling, 0
    if isinstance(scheduling, dict) and set(scheduling) == {"iterate"}:
        scheduling = ("iterate", scheduling["iterate"])
    if (
        isinstance(scheduling, (tuple, list))
        and len(scheduling) == 2
        and scheduling[0] == "iterate"
    ):
        return "iterate", check_int("scheduling.iterate", scheduling[1], 1)
    raise ValueError(
        f"scheduling: expected 'frozen', 'previous' or ('iterate', n), got {scheduling!r}"
    )


def _check_limits(constraints, model: StateDependentModel):
    """``(limits or None, blocks, soft)``; all-infinite limits give the unconstrained step."""
    from ..constraints import Limits, has_output_limits, limit_blocks

    if not isinstance(constraints, Limits):
        raise ValueError(
            f"constraints: expected npgmv_jax.constraints.Limits (make_limits), "
            f"got {type(constraints).__name__}"
        )
    m = model.m
    if constraints.u_min.shape != (m,) or constraints.y_min.shape not in ((0,), (model.r,)):
        raise ValueError(
            f"constraints: expected limits for m = {m} inputs and r = {model.r} "
            f"outputs, got u {constraints.u_min.shape}, y {constraints.y_min.shape}"
        )
    blocks = limit_blocks(constraints)
    soft = has_output_limits(constraints)
    if not blocks and not soft:
        return None, blocks, soft
    return constraints, blocks, soft


def check_options(
    model,
    *,
    horizon,
    delay,
    beta,
    profile,
    scheduling,
    estimator,
    input_subsystem,
    solver,
    newton_iters,
    newton_backtracks,
    constraints,
    qp_options,
    diagnostics,
) -> Spec:
    """Check the factory's static options (``ValueError`` naming the option) into a :class:`Spec`.

    The solver name is resolved against :data:`npgmv_jax.control.solvers.SOLVERS` (``"auto"``:
    :func:`npgmv_jax.control.solvers.auto_solver`).
    """
    from .solvers import SOLVERS, auto_solver, solver_names

    if not isinstance(model, StateDependentModel):
        raise ValueError(f"model: expected a StateDependentModel, got {type(model).__name__}")
    N = check_int("horizon", horizon, 0)
    k = check_int("delay", delay, 0)
    if beta not in (0, 1) or isinstance(beta, bool):
        raise ValueError(f"beta: expected 0 or 1, got {beta!r}")
    prof = validate_profile(profile, N)
    sched, n_iter = parse_scheduling(scheduling)
    if estimator not in est_mod.ESTIMATORS:
        raise ValueError(f"estimator: expected one of {est_mod.ESTIMATORS}, got {estimator!r}")
    names = solver_names()
    if solver not in names:
        raise ValueError(f"solver: expected one of {names}, got {solver!r}")
    newton_iters = check_int("newton_iters", newton_iters, 1)
    newton_backtracks = check_int("newton_backtracks", newton_backtracks, 1)
    if diagnostics not in DIAGNOSTICS:
        raise ValueError(f"diagnostics: expected one of {DIAGNOSTICS}, got {diagnostics!r}")
    W1 = input_subsystem if input_subsystem is not None else identity_input()
    if not isinstance(W1, InputSubsystem):
        raise ValueError(f"input_subsystem: expected an InputSubsystem, got {type(W1).__name__}")
    m = model.m
    T_np = connection_matrix(prof, m, incremental=bool(beta))
    if solver == "auto" and not W1.is_identity:
        solver = "newton"
    if solver != "auto":
        entry = SOLVERS[solver]
        if entry.needs_identity_w1 and not W1.is_identity:
            raise ValueError(f"solver: {solver!r} needs W1 = I; use 'newton' for a nonlinear W1")
        if constraints is not None and entry.qp_objective is None:
            raise ValueError(
                f"constraints: the constrained QP needs W1 = I and a solver with a QP form "
                f"(solver 'special', 'cholesky', 'riccati', 'riccati_lu' or 'gpc'), got solver "
                f"{solver!r}"
            )
    limits, blocks, soft = (None, (), False)
    if constraints is not None:
        limits, blocks, soft = _check_limits(constraints, model)
    if solver == "auto":  # W1 = I here; every solver auto picks has a QP form
        solver = auto_solver(N, constrained=limits is not None, T_u=T_np, m=m)
    S_np = first_sample_selector(prof, m)
    T_identity = T_np.shape[0] == T_np.shape[1] and bool(np.all(T_np == np.eye(T_np.shape[0])))
    qp_options, compact, relax, warm_y = _check_qp_options(qp_options)
    return Spec(
        model=model,
        N=N,
        k=k,
        beta=int(beta),
        profile=prof,
        scheduling=sched,
        n_iter=n_iter,
        estimator=estimator,
        solver=solver,
        newton_iters=newton_iters,
        newton_backtracks=newton_backtracks,
        W1=W1,
        T_u=T_np,
        S=S_np,
        T_identity=T_identity,
        nv=sum(r for _, r in prof),
        limits=limits,
        cons_blocks=blocks,
        cons_soft=soft,
        qp_options=qp_options,
        diagnostics=diagnostics,
        qp_compact=compact,
        qp_relax=relax,
        qp_warm_multipliers=warm_y,
    )


def _check_qp_options(qp_options):
    """``(solve_constrained options, compact, relax, warm_multipliers)`` from ``qp_options``.

    Keys: ``iters`` (int >= 1), ``tol`` (float > 0), ``compact`` (None: the QP on every lane of
    a ``vmap`` batch; an int >= 1 or a float in (0, 1]: the QP only on the lanes that need it,
    that many (or that fraction of the batch) at a time; default :data:`DEFAULT_COMPACT`),
    ``relax`` (bool, default False), ``warm_multipliers`` (bool, default False).
    """
    opts = dict(qp_options or {})
    bad = set(opts) - set(QP_OPTION_KEYS)
    if bad:
        raise ValueError(f"qp_options: unknown keys {sorted(bad)}, expected {QP_OPTION_KEYS}")
    if "iters" in opts:
        opts["iters"] = check_int("qp_options.iters", opts["iters"], 1)
    if "tol" in opts and opts["tol"] is not None:
        tol = opts["tol"]
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not tol > 0:
            raise ValueError(f"qp_options.tol: expected a float > 0, got {tol!r}")
    compact = opts.pop("compact", DEFAULT_COMPACT)
    if compact is not None:
        ok_int = isinstance(compact, (int, np.integer)) and not isinstance(compact, bool)
        ok_int = ok_int and compact >= 1
        ok_frac = isinstance(compact, float) and 0.0 < compact <= 1.0
        if not (ok_int or ok_frac):
            raise ValueError(
                f"qp_options.compact: expected None, an int >= 1 (lanes) or a float in (0, 1] "
                f"(fraction of the batch), got {compact!r}"
            )
        compact = int(compact) if ok_int else float(compact)
    flags = []
    for key in ("relax", "warm_multipliers"):
        val = opts.pop(key, False)
        if not isinstance(val, (bool, np.bool_)):
            raise ValueError(f"qp_options.{key}: expected true or false, got {val!r}")
        flags.append(bool(val))
    return opts, compact, flags[0], flags[1]
