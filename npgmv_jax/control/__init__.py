"""GPC and NPGMV controllers for state-dependent systems (paper Theorems 1, 2; docs/design.md).

A controller is an ``(init, step)`` pair of pure functions built by a factory that closes over the
static options (horizon ``N``, delay ``k``, ``beta``, profile, scheduling, estimator, solver)::

    ctrl = make_npgmv(model, horizon=10, delay=1, beta=1)
    params = ctrl.make_params(theta, Pc=..., Fc=..., lam=0.1, Rf=...)
    state = ctrl.init(params)
    u, state, diag = jax.jit(ctrl.step)(params, state, zm, r_preview)

``params`` (:class:`NPGMVParams`) holds the plant parameters ``theta`` and every cost weighting as
array leaves, so ``jax.vmap`` over Monte-Carlo samples and ``jax.grad`` w.r.t. weightings work
without rebuilding anything.

Layout (each piece usable alone):

- :mod:`.options`: the static option checks, into a frozen ``Spec``;
- :mod:`.params`: ``make_params`` and its validation (shapes, finiteness, signs, covariance, the
  solver's requirements on ``Fc``, the model's sizes);
- :mod:`.solvers`: the solvers (special LU, Cholesky, Riccati O(N), GPC, Newton, the QP) with
  one signature, chosen from the table ``SOLVERS`` (its docstring says how to add one) and the
  ``"auto"`` rule ``auto_solver``;
- :mod:`.step`: ``init``, ``step``, ``correct_applied``; :mod:`.health`: the status bits;
- :mod:`.factory`: ``make_npgmv`` / ``make_gpc`` wiring the pieces to one ``Spec``.

Solutions (move space, ``ΔU = T_u V``, ``ΔU0 = W1_N(ΔU)``):

- GPC (53): ``V* = -(T'Y'YT + Λ²)^-1 T'Y'Dt`` by Cholesky (``make_gpc``).
- NPGMV special form (94), ``W1 = I`` and linear ``Fc = F0 + F1(z^-1)``: one LU solve of
  ``(T'(Y'Y + Toeplitz_F)T + Λ²) V = -T'(Y'Dt + f_free)`` (not symmetric when ``Fc`` is dynamic).
- ``solver="cholesky"``: the same special form when ``Fc = F0`` is static and symmetric positive
  semi-definite (checked by ``make_params``): the matrix is then symmetric positive definite and one
  Cholesky factorisation replaces the LU (about 2x cheaper batched on CPU).
- NPGMV general form (81), nonlinear ``W1``: Newton's method on
  ``Φ(V) = T'Y'(Dt + Y ΔU0) + Λ² S ΔU0 + T' F_N(ΔU) = 0`` with the Jacobian from ``jax.jacfwd``,
  warm-started from the previous (shifted) solution, a fixed iteration budget, the final residual
  in the diagnostics.

Choice documented: ``W1`` and ``Fc`` act on the *full-horizon* sequence ``T_u V`` (what the plant
sees), not on the move vector as if moves were consecutive samples; the two agree for ``T_u = I``.

Step health
-----------
``Diagnostics.status`` is an int32 of bit flags (0: a healthy step); several may be set at once.
:func:`~npgmv_jax.control.health.decode_status` names them.

=====  ========================  ==========================================================
bit    name                      condition -> what the step does (fallback policy)
=====  ========================  ==========================================================
1      ``measurement_nonfinite``  an entry of the observation is NaN/inf -> no measurement
                                 update: ``xhat(t|t) = xhat(t|t-1)``, ``P(t|t) = P(t|t-1)``;
                                 the time update runs (the covariance stays finite); the
                                 control is computed from that prediction as usual
2      ``reference_nonfinite``   an entry of ``r_preview`` or ``signals`` is NaN/inf -> those
                                 entries are replaced by 0 (for the weighting-state update)
                                 and the last control is held, the previous plan kept
4      ``params_nonfinite``      the solve failed and a leaf of ``params`` (theta or a
                                 weighting) is NaN/inf (checked only then: a leaf the step
                                 uses breaks the solve) -> the last control is held, the
                                 estimate and the ``Fc`` state are kept (with a nonlinear
                                 ``W1`` its own state may turn non-finite)
8      ``solve_nonfinite``       the solver returned a non-finite plan or residual -> the last
                                 control is held (``u(t) = u(t-1)``), the previous plan kept
16     ``qp_max_iter``           the QP spent its iteration budget (``qp_status`` 1) -> its last
                                 iterate is applied (reported)
32     ``qp_failed``             the QP reported infeasible rows or non-finite data
                                 (``qp_status`` 2) -> its iterate is applied if finite (bit 8
                                 and the hold otherwise)
64     ``estimate_nonfinite``    the new estimate or covariance is non-finite (overflow) -> the
                                 previous estimate ``xhat(t|t-1), P(t|t-1)`` is kept
128    ``qp_relaxed``            ``qp_options={"relax": True}`` and the hard rows were
                                 infeasible (``u(t-1)`` outside the amplitude box by more than
                                 one rate step): they were relaxed amplitude first
                                 (``constraints.constraint_rows_relaxed``) and the QP solved;
                                 ``qp_status`` 3 (a relaxed QP that spends its budget is
                                 also bit 16, one that fails is ``qp_status`` 2 and bit 32)
=====  ========================  ==========================================================

QP options (``make_npgmv(qp_options=...)``): ``iters``, ``tol``; ``compact`` (under ``vmap``
the QP runs only on the lanes whose special-form solution breaks a row, gathered ``compact``
lanes (int) or that fraction of the batch (float) at a time, more passes when more lanes need
it; None: on every lane; default ``options.DEFAULT_COMPACT``; the same per-lane result);
``relax`` (default False: infeasible rows give ``qp_status`` 2); ``warm_multipliers`` (default
False: the state's ``qp_y`` carries the QP multipliers, shifted one sample at the next step).

"Hold the last control" means the applied sequence stays at ``u(t-1)`` (``v = Δu = 0`` for
``beta = 1``, ``v = u(t-1)`` for ``beta = 0``); the control returned is always finite when the
state's ``u(t-1)`` is. Recovery: a non-finite measurement costs exactly one skipped update; the
estimate is finite throughout and the next finite measurement is used at once (the Kalman gain
then pulls the estimate back at the filter's own rate; tests/test_health.py measures it). A bad
reference or solve costs one held sample. Under ``jax.vmap`` all of this is per sample: a bad
sample never changes another's numbers. The non-finite observation and reference entries are
zeroed *before* they are used (double ``where``), so derivatives stay finite for them; a
non-finite ``theta`` or a solve that breaks down on finite data is flagged and held, but a
derivative taken through that very step is not guaranteed finite.

Argument checks: ``make_params`` raises ``ValueError`` for shapes that do not fit the model,
non-finite values, negative ``lam``/``q_std``, a non-positive-definite ``Rf`` and the solver's
requirements on ``Fc`` (``F0`` itself may be negative or indefinite for the LU form). The step
checks the shapes of its arguments (observation, ``r_preview``, signals, params, state, and
``theta`` by an abstract evaluation of the model) at trace time and raises ``ValueError`` naming
the argument and the expected shape; nothing of this runs inside the compiled step.
"""

from __future__ import annotations

from .factory import make_gpc, make_npgmv
from .health import STATUS_BITS, decode_status
from .options import DIAGNOSTICS, SCHEDULING, Spec, check_options
from .params import make_params, validate_params
from .solvers import (
    SOLVERS,
    Problem,
    Solution,
    SolverEntry,
    free_fc,
    markov_toeplitz,
    register_solver,
    solver_names,
)
from .step import preview_window
from .types import Controller, Diagnostics, NPGMVParams, NPGMVState

_markov_toeplitz = markov_toeplitz  # former private name (benchmarks/run.py imports it)
_free_fc = free_fc

__all__ = [
    "Controller",
    "DIAGNOSTICS",
    "Diagnostics",
    "NPGMVParams",
    "NPGMVState",
    "Problem",
    "SCHEDULING",
    "SOLVERS",
    "STATUS_BITS",
    "Solution",
    "SolverEntry",
    "Spec",
    "check_options",
    "decode_status",
    "make_gpc",
    "make_npgmv",
    "make_params",
    "preview_window",
    "register_solver",
    "solver_names",
    "validate_params",
]
