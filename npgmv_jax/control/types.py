"""The controller's data: traced parameters, state, per-step diagnostics, and the built controller.

Every piece is a small pytree (``NamedTuple``) with shapes in trailing comments; the static options
live in :class:`~npgmv_jax.control.options.Spec`, closed over by the ``(init, step)`` pair.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from ..estimator import EstimatorState
from ..model import InputSubsystem, StateDependentModel


class NPGMVParams(NamedTuple):
    """Traced parameters of a controller (a pytree; vmap/grad over any leaf)."""

    theta: Any  # plant parameters passed to model.matrices and W1
    Pc: Any  # ErrorWeighting: error weighting
    Fc: Any  # ControlWeighting: control weighting F0 + F1(z^-1)
    lam: Any  # (nv, m)   Λ_Nu: weight of each move (per channel)
    dist: Any  # Disturbance: LTI output-disturbance model
    Rf: Any  # (rm, rm)   measurement-noise covariance
    q_std: Any  # (nw0,)  process-noise std scaling the columns of D0


class NPGMVState(NamedTuple):
    """Controller state (a pytree)."""

    est: EstimatorState  # xhat(t|t-1) (n,), P(t|t-1) (nf, nf)
    buf: Any  # (k, m)       Δu0(t-k) .. Δu0(t-1)
    u_prev: Any  # (m,)      u(t-1)
    u0_prev: Any  # (m,)     u0(t-1)
    s_w: Any  # pytree       state of W1
    xf: Any  # (nfc,)        state of the dynamic control weighting F1
    V: Any  # (nv m,)        previous optimal moves (warm start)
    du0_plan: Any  # (N+1, m)  previous optimal Δu0(t) .. Δu0(t+N) (scheduling)
    B_last: Any  # (n, m)    input matrix of the last time update (for correct_applied, k = 0)
    t: Any  # ()             step counter
    qp_y: Any = None  # (nq,) last QP multipliers (qp_options warm_multipliers; else (0,))


class Diagnostics(NamedTuple):
    """Per-step diagnostics (failures inside jit are data; see the status table of
    :mod:`npgmv_jax.control`). With ``diagnostics="minimal"`` the horizon predictions
    ``ep_pred`` and ``y_pred`` are ``None`` (not computed)."""

    residual: Any  # ()      ||Φ(V*)||
    iterations: Any  # ()    Newton iterations (0 for a linear solve)
    v: Any  # (m,)           controller output v(t)
    du0: Any  # (m,)         Δu0(t) pushed into the delay buffer
    ep_pred: Any  # (N+1, re)  predicted weighted error at the solver's plan (None: "minimal")
    y_pred: Any  # (N+1, r)    predicted controlled output at the solver's plan (None: "minimal")
    x_tk: Any  # (n,)        xhat(t+k|t)
    innovation: Any  # (rm,) zm - zhat (state error for "state"; 0 when the update was skipped)
    qp_status: Any  # ()     0 solved (or unconstrained), 1 max iterations, 2 failed, 3 relaxed
    # (3: qp_options relax, the hard rows were infeasible and relaxed amplitude first, then the
    # QP solved or its budget spent; status bit 128 qp_relaxed; npgmv_jax.control documents it)
    qp_iterations: Any  # ()
    max_violation: Any  # () hard-constraint violation at the solution
    soft_violation: Any  # () output-limit (soft) violation
    status: Any = 0  # ()    int32 health bit flags (0: healthy); table in npgmv_jax.control


@dataclass(frozen=True)
class Controller:
    """A controller: pure ``init`` and ``step`` plus the static options it was built with.

    It satisfies :class:`npgmv_jax.protocols.LoopController` (what ``ClosedLoop`` relies on).
    """

    init: Callable
    step: Callable
    make_params: Callable
    correct_applied: Callable
    model: StateDependentModel
    horizon: int
    delay: int
    beta: int
    nv: int
    profile: tuple
    scheduling: str
    iterations: int
    estimator: str
    solver: str
    T_u: np.ndarray
    S: np.ndarray
    input_subsystem: InputSubsystem
    constraints: Any = None
    diagnostics: str = "full"
    spec: Any = field(default=None, repr=False, compare=False)  # the options.Spec
    solve_method: str = ""  # how the step solves (solvers.solve_method), e.g. the Riccati path

    @property
    def preview_length(self) -> int:
        """Rows of ``r_preview``/signals a step needs: ``k + N + 1`` (times t .. t+k+N)."""
        return self.delay + self.horizon + 1
