"""The controller factories: option checks, then the module-level pieces wired to one spec."""

from __future__ import annotations

from . import params as params_mod
from . import step as step_mod
from .options import check_options
from .solvers import solve_method
from .types import Controller


def _bind(spec):
    """The four public callables of a controller, bound to its spec (with the pieces' docs)."""

    def make_params(theta, **kw):
        return params_mod.make_params(spec, theta, **kw)

    def init(params, x0_hat=None, P0=None, u_prev=None, u0_prev=None):
        return step_mod.init(spec, params, x0_hat, P0, u_prev, u0_prev)

    def step(params, state, observation, r_preview, signals=None):
        return step_mod.step(spec, params, state, observation, r_preview, signals)

    def correct_applied(params, state, u_applied):
        return step_mod.correct_applied(spec, params, state, u_applied)

    for f, src in (
        (make_params, params_mod.make_params),
        (init, step_mod.init),
        (step, step_mod.step),
        (correct_applied, step_mod.correct_applied),
    ):
        f.__doc__ = src.__doc__
    return make_params, init, step, correct_applied


def make_npgmv(
    model,
    *,
    horizon: int,
    delay: int = 0,
    beta: int = 1,
    profile=None,
    scheduling="previous",
    estimator: str = "kalman",
    input_subsystem=None,
    solver: str = "auto",
    newton_iters: int = 8,
    newton_backtracks: int = 12,
    constraints=None,
    qp_options: dict | None = None,
    diagnostics: str = "full",
) -> Controller:
    """Build an NPGMV (or GPC) controller.

    Args:
      model: the controller's state-dependent model.
      horizon: N >= 0; errors ``t+k .. t+k+N`` are predicted.
      delay: common transport delay k >= 0.
      beta: 0 absolute control (v = u), 1 incremental (v = Δu, integrator in the model).
      profile: control profile rows ``[interval_length, repetitions]`` covering N+1 samples
        (None: a move every sample).
      scheduling: ``"frozen"``, ``"previous"`` (default) or ``("iterate", n)``.
      estimator: ``"kalman"`` (reduced filter), ``"kalman_full"`` or ``"state"``.
      input_subsystem: nonlinear input subsystem ``W1`` (None: identity).
      solver: ``"auto"`` (:func:`npgmv_jax.control.solvers.auto_solver`: Newton for a
        nonlinear ``W1``; else the special form, dense LU with limits or below the measured
        crossover in N, the O(N) ``riccati_lu`` past it) or a key of
        :data:`npgmv_jax.control.solvers.SOLVERS`: ``"special"`` (LU), ``"cholesky"`` (the
        special form by Cholesky; requires a static symmetric positive semi-definite ``F0`` and no
        ``F1`` dynamics, checked by ``make_params``), ``"riccati"`` (O(N) recursion, same
        requirement), ``"riccati_lu"`` (O(N), any linear ``Fc``), ``"newton"``, or ``"gpc"``
        (Cholesky on the symmetric GPC matrix; requires ``Fc = 0``).
      newton_iters: fixed Newton budget (general form).
      newton_backtracks: step halvings tried per Newton iteration (damped Newton: the first
        step length that decreases ``||Φ||`` is taken; none: the iterate is kept).
      constraints: optional limits (see :mod:`npgmv_jax.constraints`) making the step solve a QP.
      qp_options: options of the QP: ``iters``, ``tol``, ``compact`` (None, lanes or a
        fraction of a ``vmap`` batch; default ``DEFAULT_COMPACT``), ``relax`` (bool),
        ``warm_multipliers`` (bool); see :mod:`npgmv_jax.control`.
      diagnostics: ``"full"`` (default) or ``"minimal"``: skip the horizon predictions
        ``ep_pred``/``y_pred`` of :class:`Diagnostics` (``None``), for a leaner standalone step.
    """
    spec = check_options(
        model,
        horizon=horizon,
        delay=delay,
        beta=beta,
        profile=profile,
        scheduling=scheduling,
        estimator=estimator,
        input_subsystem=input_subsystem,
        solver=solver,
        newton_iters=newton_iters,
        newton_backtracks=newton_backtracks,
        constraints=constraints,
        qp_options=qp_options,
        diagnostics=diagnostics,
    )

    make_params, init, step, correct_applied = _bind(spec)
    return Controller(
        init=init,
        step=step,
        make_params=make_params,
        correct_applied=correct_applied,
        model=model,
        horizon=spec.N,
        delay=spec.k,
        beta=spec.beta,
        nv=spec.nv,
        profile=spec.profile,
        scheduling=spec.scheduling,
        iterations=spec.n_iter,
        estimator=spec.estimator,
        solver=spec.solver,
        T_u=spec.T_u,
        S=spec.S,
        input_subsystem=spec.W1,
        constraints=spec.limits,
        diagnostics=spec.diagnostics,
        spec=spec,
        solve_method=solve_method(spec),
    )


def make_gpc(
    model,
    *,
    horizon: int,
    delay: int = 0,
    beta: int = 1,
    profile=None,
    scheduling="previous",
    estimator: str = "kalman",
    constraints=None,
    qp_options=None,
    diagnostics: str = "full",
) -> Controller:
    """GPC for state-dependent systems (Theorem 1, eq (53)): NPGMV with ``W1 = I``, ``Fc = 0``,
    solved by Cholesky of the symmetric positive-definite ``T'Y'YT + Λ²``."""
    return make_npgmv(
        model,
        horizon=horizon,
        delay=delay,
        beta=beta,
        profile=profile,
        scheduling=scheduling,
        estimator=estimator,
        solver="gpc",
        constraints=constraints,
        qp_options=qp_options,
        diagnostics=diagnostics,
    )
