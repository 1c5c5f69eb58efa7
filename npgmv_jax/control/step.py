"""The execute side of a controller: ``init``, ``step``, ``correct_applied`` as module-level
functions of a :class:`~npgmv_jax.control.options.Spec` (the factory binds the spec).

The step: (1) measurement update (skipped for a non-finite observation), (2) k-step prediction,
(3) control-weighting pieces, (4) horizon prediction on the scheduling trajectory and the solve
(:mod:`npgmv_jax.control.solvers`), (5) the first sample applied (or the last control held when
the step is unhealthy), (6) the filter's time update. The health bits and the fallback policy are
documented in :mod:`npgmv_jax.control`.
"""

from __future__ import annotations

import functools
import weakref

import jax
import jax.numpy as jnp

from .. import estimator as est_mod
from ..model import aug_offsets
from ..predictor import (
    Signals,
    Sizes,
    eval_aug,
    predict_horizon,
    predict_k_steps,
    predict_matrices,
    sizes_of,
)
from ..warm_start import multiplier_shift
from . import health as H
from .options import Spec
from .params import check_model_shapes, check_param_shapes, evaluate_model
from .solvers import (
    Problem,
    free_fc,
    markov_toeplitz,
    moves_basis,
    select_solver,
    uses_matrices,
)
from .types import Diagnostics, NPGMVParams, NPGMVState

# ------------------------------------------------------------------------------------------------
# init

_SHIFT: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def multiplier_index(spec: Spec):
    """Static index map of the QP multipliers one step later (``warm_start.multiplier_shift``),
    or None when the state carries none (no limits or ``warm_multipliers`` off)."""
    if spec.limits is None or not spec.qp_warm_multipliers:
        return None
    if spec not in _SHIFT:
        r_soft = spec.model.r if spec.cons_soft else 0
        _SHIFT[spec] = multiplier_shift(
            spec.T_u, spec.beta, spec.m, blocks=spec.cons_blocks, r_soft=r_soft
        )
    return _SHIFT[spec]


def init(
    spec: Spec, params: NPGMVParams, x0_hat=None, P0=None, u_prev=None, u0_prev=None
) -> NPGMVState:
    """Initial controller state.

    Args:
      x0_hat: (n0 + nd,) prior mean of ``[x0; xd]`` at t = 0 (default zeros).
      P0: (n0 + nd, n0 + nd) prior covariance (default identity).
      u_prev: (m,) control before t = 0 (plant at rest), default zeros.
      u0_prev: (m,) ``W1`` output before t = 0 (default ``u_prev``).
    """
    model, m, k, N1, beta = spec.model, spec.m, spec.k, spec.N1, spec.beta
    check_param_shapes(spec, params, "params.")
    sz = sizes_of(model, params, beta)
    dt = params.Rf.dtype
    nx = sz.n0 + sz.nd
    for name, val, shape in (
        ("x0_hat", x0_hat, (nx,)),
        ("P0", P0, (nx, nx)),
        ("u_prev", u_prev, (m,)),
        ("u0_prev", u0_prev, (m,)),
    ):
        if val is not None and tuple(jnp.shape(val)) != shape:
            raise ValueError(f"init: {name}: expected shape {shape}, got {tuple(jnp.shape(val))}")
    x_pl = jnp.zeros(nx, dt) if x0_hat is None else jnp.asarray(x0_hat, dt)
    u_prev = jnp.zeros(m, dt) if u_prev is None else jnp.asarray(u_prev, dt)
    u0_prev = u_prev if u0_prev is None else jnp.asarray(u0_prev, dt)
    xi = u0_prev if beta else jnp.zeros(0, dt)
    xhat = jnp.concatenate([x_pl, jnp.zeros(sz.np, dt), xi])
    nf = est_mod.filtered_size(spec.estimator, sz.n0, sz.nd, sz.n)
    P = jnp.zeros((nf, nf), dt)
    if nf:
        P0 = jnp.eye(nx, dtype=dt) if P0 is None else jnp.asarray(P0, dt)
        P = P.at[:nx, :nx].set(P0)
    buf = jnp.zeros((k, m), dt) if beta else jnp.broadcast_to(u0_prev, (k, m))
    plan = jnp.zeros((N1, m), dt) if beta else jnp.broadcast_to(u0_prev, (N1, m))
    return NPGMVState(
        est=est_mod.EstimatorState(xhat, P),
        buf=jnp.asarray(buf),
        u_prev=u_prev,
        u0_prev=u0_prev,
        s_w=spec.W1.init(params.theta),
        xf=jnp.zeros(params.Fc.Af.shape[0], dt),
        V=jnp.asarray(spec.S, dt) @ plan.reshape(-1),
        du0_plan=jnp.asarray(plan),
        B_last=jnp.zeros((sz.n, m), dt),
        t=jnp.zeros((), jnp.int32),
        qp_y=_qp_y0(spec, dt),
    )


def _qp_y0(spec: Spec, dt):
    idx = multiplier_index(spec)
    return jnp.zeros(0 if idx is None else idx.shape[0], dt)


# ------------------------------------------------------------------------------------------------
# Trace-time argument checks (Python level: free at run time)

_THETA_CHECKED: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _check_theta(spec: Spec, theta, dtype) -> None:
    """Abstract evaluation of the model with ``theta`` (once per spec and theta signature)."""
    leaves, treedef = jax.tree_util.tree_flatten(theta)
    key = (treedef, tuple((jnp.shape(x), jnp.result_type(x)) for x in leaves), jnp.dtype(dtype))
    seen = _THETA_CHECKED.setdefault(spec, set())
    if key in seen:
        return
    abstract = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x)), theta
    )
    mats = jax.eval_shape(lambda th: evaluate_model(spec, th, dtype, "params."), abstract)
    check_model_shapes(spec, mats, "params.theta: ")
    seen.add(key)


def _check_rows(name: str, val, L: int, dim: int, what: str) -> None:
    got = tuple(jnp.shape(val))
    if got != (L, dim) and not (dim == 1 and got == (L,)):
        raise ValueError(f"{name}: expected shape ({L}, {dim}) ({what}), got {got}")


def check_step_args(spec: Spec, params, state, observation, r_preview, signals) -> None:
    """``ValueError`` naming the argument whose shape does not fit the controller."""
    model, m, L = spec.model, spec.m, spec.preview_length
    check_param_shapes(spec, params, "params.")
    _check_theta(spec, params.theta, params.Rf.dtype)
    sz = sizes_of(model, params, spec.beta)
    if spec.estimator == "state":
        nobs, what = sz.n0 + sz.nd, f"[x0; xd](t), n0 + nd = {sz.n0 + sz.nd} states"
    else:
        nobs, what = model.rm, f"zm(t), the rm = {model.rm} measured outputs"
    got = tuple(jnp.shape(observation))
    if got != (nobs,) and not (nobs == 1 and got == ()):
        raise ValueError(f"observation: expected shape ({nobs},) ({what}), got {got}")
    rows = f"rows t .. t+k+N, k + N + 1 = {L}"
    _check_rows("r_preview", r_preview, L, model.r, f"the reference r(t .. t+k+N), {rows}")
    if signals is not None:
        for name, dim in (("p", model.n_p), ("d", model.r), ("dm", model.rm), ("d0", model.n0)):
            val = getattr(signals, name)
            if val is not None:
                _check_rows(f"signals.{name}", val, L, dim, rows)
    if not isinstance(state, NPGMVState):
        raise ValueError(f"state: expected NPGMVState (init), got {type(state).__name__}")
    for name, val, shape in (
        ("state.est.xhat", state.est.xhat, (sz.n,)),
        ("state.buf", state.buf, (spec.k, m)),
        ("state.u_prev", state.u_prev, (m,)),
        ("state.V", state.V, (spec.nv * m,)),
        ("state.du0_plan", state.du0_plan, (spec.N1, m)),
        ("state.xf", state.xf, (params.Fc.Af.shape[0],)),
        ("state.qp_y", state.qp_y, tuple(_qp_y0(spec, params.Rf.dtype).shape)),
    ):
        if tuple(jnp.shape(val)) != shape:
            raise ValueError(
                f"{name}: expected shape {shape}, got {tuple(jnp.shape(val))} (a state from "
                "this controller's init with these params)"
            )


# ------------------------------------------------------------------------------------------------
# step


def _fill_signals(signals, r_preview, L, model, dt) -> Signals:
    def get(name, dim):
        val = None if signals is None else getattr(signals, name)
        if val is None:
            return jnp.zeros((L, dim), dt)
        return jnp.asarray(val, dt).reshape(L, dim)

    return Signals(
        r_preview, get("p", model.n_p), get("d", model.r), get("dm", model.rm), get("d0", model.n0)
    )


def _offsets(aug, sz: Sizes, sig: Signals, i: int):
    return aug_offsets(aug, sz.n0, sz.nd, sz.ni, sig.r[i], sig.d[i], sig.d0[i])


def _plan(spec: Spec, params, state, x_tk, sig_h, sz):
    """Steps 3-4: control-weighting pieces, scheduling trajectory, prediction and solve.

    The prediction is the dense one (``predict_horizon``: ``Y_P``) or, for a solver that takes
    per-step matrices (``riccati``), ``predict_matrices`` (O(N), no Toeplitz of ``Fc``)."""
    model, N1, m, beta = spec.model, spec.N1, spec.m, spec.beta
    dt = params.Rf.dtype
    matrices = uses_matrices(spec)
    predict = predict_matrices if matrices else predict_horizon
    TF = f_free = None
    if not matrices:
        TF = markov_toeplitz(params.Fc, N1, m)
        f_free = free_fc(params.Fc, state.xf, N1).reshape(-1)
    shifted = jnp.concatenate([state.du0_plan[1:], state.du0_plan[-1:]], axis=0)
    T = jnp.asarray(spec.T_u, dt)
    Sm = jnp.asarray(spec.S, dt)
    V_prev_full = (T @ state.V).reshape(N1, m)
    V_warm = Sm @ jnp.concatenate([V_prev_full[1:], V_prev_full[-1:]], axis=0).reshape(-1)
    idx = multiplier_index(spec)
    y_warm = None
    if idx is not None:
        y_warm = jnp.where(idx >= 0, state.qp_y[jnp.maximum(idx, 0)], 0.0)
    frozen_du = None
    if spec.scheduling == "frozen":
        frozen_du = jnp.zeros(m, dt) if beta else state.u0_prev
    solve = select_solver(spec)
    if moves_basis(spec):  # Y_P T_u directly (nV columns instead of (N+1) m)
        predict = functools.partial(predict_horizon, moves=spec.T_u)
    pred = predict(model, params, sz, beta, x_tk, shifted, sig_h, frozen_du)
    sol = solve(spec, params, state, Problem(pred, TF, f_free, V_warm, x_tk, sig_h, sz, y_warm))
    for _ in range(spec.n_iter):
        pred = predict(model, params, sz, beta, x_tk, sol.dU0, sig_h, None)
        prob = Problem(pred, TF, f_free, sol.V, x_tk, sig_h, sz, y_warm)
        sol = solve(spec, params, state, prob)
    return pred, sol


def _diagnostics(spec: Spec, pred, sol, sz, v, du0, x_tk, innov, status) -> Diagnostics:
    """The step's :class:`Diagnostics`; ``ep_pred``/``y_pred`` at the solver's plan (also when
    the step held the control: the status says so), None with ``diagnostics="minimal"``; a
    solver that computes them itself (Riccati: forward pass, no ``Y_P``) gives them in the
    :class:`Solution`. ``qp_status`` 3 where the rows were relaxed (and the QP did not fail)."""
    ep_pred = y_pred = None
    if spec.diagnostics == "full":
        if sol.ep_pred is not None:
            ep_pred, y_pred = sol.ep_pred, sol.y_pred
        else:  # in the moves basis ΔU0 = T_u V (W1 = I)
            dU0 = sol.V if moves_basis(spec) else sol.dU0.reshape(-1)
            ep_pred = pred.Dt + (pred.YP @ dU0).reshape(spec.N1, sz.re)
            y_pred = pred.y_free + (pred.Gy @ dU0).reshape(spec.N1, spec.model.r)
    qp_status = sol.qp_status
    if sol.qp_relaxed is not None:
        qp_status = jnp.where(sol.qp_relaxed & (qp_status != 2), jnp.int32(3), qp_status)
    return Diagnostics(
        sol.residual,
        sol.iterations,
        v,
        du0,
        ep_pred,
        y_pred,
        x_tk,
        innov,
        qp_status,
        sol.qp_iterations,
        sol.max_violation,
        sol.soft_violation,
        status,
    )


def step(spec: Spec, params: NPGMVParams, state: NPGMVState, observation, r_preview, signals=None):
    """One control step at time t (see :mod:`npgmv_jax.control` for the health policy).

    Args:
      params: :class:`NPGMVParams`.
      state: :class:`NPGMVState` from ``init`` or the previous step.
      observation: ``zm(t)`` (rm,) for the Kalman estimators, ``[x0; xd](t)`` for ``"state"``.
      r_preview: (k+N+1, r) reference ``r(t .. t+k+N)``.
      signals: optional :class:`Signals` of known ``p, d, dm, d0`` over the same window
        (``r`` field ignored; zeros where None).

    Returns:
      ``(u, state, diagnostics)``: ``u`` (m,) the control to apply at time t.
    """
    check_step_args(spec, params, state, observation, r_preview, signals)
    model, k, m, beta = spec.model, spec.k, spec.m, spec.beta
    sz = sizes_of(model, params, beta)
    dt = params.Rf.dtype
    L = spec.preview_length
    r_preview = jnp.asarray(r_preview, dt).reshape(L, model.r)
    given = [r_preview]
    if signals is not None:
        given += [getattr(signals, f) for f in ("p", "d", "dm", "d0")]
    sig_ok = H.all_finite(given)  # the zero signals filled in below are finite by construction
    sig = H.zero_nonfinite(_fill_signals(signals, r_preview, L, model, dt))
    # delayed input Δu0(t-k) (proxy for k = 0: hold the last u0)
    if k:
        du0_d = state.buf[0]
    else:
        du0_d = jnp.zeros(m, dt) if beta else state.u0_prev
    # 1. measurement update (skipped for a non-finite observation)
    aug_c = eval_aug(model, params, sz, beta, state.est.xhat, du0_d, sig.p[0])
    obs = jnp.asarray(observation, dt)
    x_tt, P_tt, innov, meas_ok = est_mod.correct_if_finite(
        spec.estimator, aug_c, state.est, obs, sig.dm[0], du0_d, params.Rf, sz.n0 + sz.nd
    )
    # 2. k-step prediction (its first matrices are shared with the filter's time update)
    aug_t = eval_aug(model, params, sz, beta, x_tt, du0_d, sig.p[0]) if k else None
    x_tk = predict_k_steps(model, params, sz, beta, x_tt, state.buf, sig, aug_t)
    sig_h = Signals(*(s[k:] for s in sig))
    # 3-4. plan
    pred, sol = _plan(spec, params, state, x_tk, sig_h, sz)
    # the residual (||M V + b||, ||Φ(V)||) is computed from V and ΔU0: finite iff the solve is
    solve_ok = jnp.isfinite(sol.residual)
    # the params are checked only when the solve failed (a non-finite leaf the step uses breaks
    # the solve): a healthy step at batch 1 skips the check (under vmap both branches run)
    par_ok = jax.lax.cond(solve_ok, lambda p: jnp.ones((), bool), lambda p: H.all_finite(p), params)
    hold = ~(solve_ok & sig_ok)
    # 5. receding horizon: apply the first sample (or hold the last control)
    v = jnp.where(hold, jnp.zeros(m, dt) if beta else state.u_prev, sol.dU[0])
    u = state.u_prev + v if beta else v
    u0, s_w = spec.W1.apply(params.theta, state.s_w, u)
    du0 = u0 - state.u0_prev if beta else u0
    # 6. filter time update to t+1 (the previous estimate kept if it turns non-finite or the
    # params are non-finite)
    du0_now = state.buf[0] if k else du0
    aug_p = aug_t if k else eval_aug(model, params, sz, beta, x_tt, du0_now, sig.p[0])
    dx_t, _ = _offsets(aug_p, sz, sig, 0)
    est = est_mod.time_update(aug_p, x_tt, P_tt, du0_now, dx_t)
    est_ok = H.all_finite(jnp.concatenate([est.xhat, est.P.reshape(-1)]))  # one fused check
    keep_est = est_ok & par_ok
    est = H.select(keep_est, est, state.est)
    B_last = jnp.where(keep_est, aug_p.B, state.B_last)
    buf = jnp.concatenate([state.buf[1:], du0[None]], axis=0) if k else state.buf
    xf = params.Fc.Af @ state.xf + params.Fc.Bf @ v
    if xf.size:
        xf = jnp.where(par_ok, xf, state.xf)
    V = jnp.where(hold, state.V, sol.V)
    plan = jnp.where(hold, state.du0_plan, sol.dU0)
    qp_y = state.qp_y if sol.qp_y is None else jnp.where(hold, state.qp_y, sol.qp_y)
    new_state = NPGMVState(est, buf, u, u0, s_w, xf, V, plan, B_last, state.t + 1, qp_y)
    status = H.flags(
        (~meas_ok, H.MEASUREMENT_NONFINITE),
        (~sig_ok, H.REFERENCE_NONFINITE),
        (~par_ok, H.PARAMS_NONFINITE),
        (~solve_ok, H.SOLVE_NONFINITE),
        (sol.qp_status == 1, H.QP_MAX_ITER) if spec.limits is not None else (False, 0),
        (sol.qp_status == 2, H.QP_FAILED) if spec.limits is not None else (False, 0),
        (sol.qp_relaxed, H.QP_RELAXED) if sol.qp_relaxed is not None else (False, 0),
        (~est_ok, H.ESTIMATE_NONFINITE),
    )
    diag = _diagnostics(spec, pred, sol, sz, v, du0, x_tk, innov, status)
    return u, new_state, diag


# ------------------------------------------------------------------------------------------------
# anti-windup


def correct_applied(spec: Spec, params: NPGMVParams, state: NPGMVState, u_applied) -> NPGMVState:
    """Tell the controller the control actually applied at t (after actuator limits).

    Call it after ``step`` with the limited ``u_applied`` (m,): the controller's record of
    ``u(t)``, ``u0(t)``, the delay buffer, the filter's prediction and the ``Fc`` state are
    shifted by ``delta = u_applied - u_cmd``, so the estimator and the next move see what the
    plant got (anti-windup). Needs ``W1 = I``. For ``k = 0`` the filter's prediction is
    corrected with the last input matrix (exact when the model's matrices do not depend on
    ``u0``, e.g. the robot arm).
    """
    if not spec.W1.is_identity:
        raise ValueError("correct_applied: needs W1 = I (input_subsystem is nonlinear)")
    if tuple(jnp.shape(u_applied)) != (spec.m,):
        raise ValueError(
            f"u_applied: expected shape ({spec.m},), got {tuple(jnp.shape(u_applied))}"
        )
    delta = jnp.asarray(u_applied, state.u_prev.dtype) - state.u_prev
    if spec.k:
        buf = state.buf.at[-1].add(delta)
        est = state.est
    else:
        buf = state.buf
        est = state.est._replace(xhat=state.est.xhat + state.B_last @ delta)
    xf = state.xf + params.Fc.Bf @ delta
    return state._replace(
        est=est,
        buf=buf,
        u_prev=state.u_prev + delta,
        u0_prev=state.u0_prev + delta,
        xf=xf,
        du0_plan=state.du0_plan.at[0].add(delta),
    )


def preview_window(seq, t, length):
    """Rows ``t .. t+length-1`` of ``seq`` (T, dim), the last row repeated past the end.

    Jittable with a traced ``t``; used to build ``r_preview`` from a stored reference.
    """
    T = seq.shape[0]
    idx = jnp.clip(t + jnp.arange(length), 0, T - 1)
    return seq[idx]
