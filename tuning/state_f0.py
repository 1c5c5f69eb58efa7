"""State-dependent PID-derived control weighting: ``F0 = (Ep E0(x))'`` along the state.

The PID-derived ``F0 = (Ep E0)'`` of :mod:`tuning.pid` is frozen at one operating point. On a
state-dependent model the N = 0 law ``Y0(t)' ep_hat + F0 u = 0`` then realises
``u = -F0^-1 Y0(t)' ep_hat``, off the PID acting on the predicted error by
``Y0(x0)^-T Y0(t)'`` (on the arm ``H(q0) H(q)^-1``). :func:`state_dependent_f0` wraps a controller
so that ``F0`` is re-evaluated from the model matrices at ``xhat(t+k|t)`` inside every step.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from npgmv_jax import estimator as est_mod
from npgmv_jax.predictor import Signals, eval_aug, predict_k_steps, sizes_of

__all__ = ["state_dependent_f0"]


def state_dependent_f0(ctrl, *, form: str = "absolute", row_scale=None, control_scale=1.0):
    """``ctrl`` (an NPGMV ``Controller``) with the PID-derived ``F0`` evaluated along the state.

    Every step first computes, exactly as the step itself will, the filtered estimate
    ``xhat(t|t)``, the k-step prediction ``xhat(t+k|t)`` and the augmented matrices there (at the
    first scheduled ``Δu0`` of the horizon: zero / ``u0(t-1)`` for ``"frozen"``, the shifted plan
    for ``"previous"``), and then runs the original step with::

        F0(t) = control_scale diag(row_scale) (-Epa(xhat(t+k|t)))' = c (Ep E0(xhat(t+k|t)))'

    in ``params.Fc`` (``F0``, and for ``form="absolute"``, ``Fc = F0/(1 - z^-1)``, also ``Cf``).
    At ``N = 0`` the law is then ``Y0(t)' (ep_hat(t+k|t) - u(t)) = 0`` (absolute form), i.e.
    ``u(t) = ep_hat(t+k|t)``, the PID on the predicted error at every state, where the frozen
    ``F0`` gives ``u = -F0^-1 Y0(t)' ep_hat``. ``row_scale`` (m,) is the horizon scale ``c`` for
    ``N > 0`` (:func:`tuning.pid.pid_row_scale`, held fixed), default ones.

    The filter correction and the k-step prediction are computed twice per step (here and in the
    step); an engine hook that hands the step's own ``xhat(t+k|t)`` matrices to a control-weighting
    callback would avoid that and also cover ``scheduling=("iterate", n)``. Needs ``W1 = I``, a
    PID-derived ``Fc`` (``dim ep = m``) and ``scheduling`` ``"frozen"`` or ``"previous"``
    (``ValueError`` otherwise). ``make_params``, ``init`` and ``correct_applied`` are unchanged.
    """
    if form not in ("absolute", "static"):
        raise ValueError(
            f"form: expected 'absolute' (Fc = F0/(1 - z^-1)) or 'static', got {form!r}"
        )
    if ctrl.scheduling not in ("frozen", "previous"):
        raise ValueError(
            f"ctrl.scheduling: expected 'frozen' or 'previous', got {ctrl.scheduling!r}"
        )
    if not ctrl.input_subsystem.is_identity:
        raise ValueError("ctrl.input_subsystem: the PID-derived F0 needs W1 = I")
    model, k, beta, N = ctrl.model, ctrl.delay, ctrl.beta, ctrl.horizon
    m = model.m
    if form == "absolute" and beta != 1:
        raise ValueError("form: 'absolute' (Fc = F0/(1 - z^-1)) is the beta = 1 form")
    rs = np.ones(m) if row_scale is None else np.asarray(row_scale, float)
    if rs.shape != (m,) or not np.all(np.isfinite(rs)):
        raise ValueError(f"row_scale: expected ({m},) finite values, got {rs!r}")
    absolute = form == "absolute"

    def f0_at(params, state, observation, r_preview, signals):
        sz = sizes_of(model, params, beta)
        dt = params.Rf.dtype
        L = ctrl.preview_length
        sig = _window_signals(signals, jnp.asarray(r_preview, dt).reshape(L, model.r), L, model)
        du0_d = state.buf[0] if k else (jnp.zeros(m, dt) if beta else state.u0_prev)
        aug_c = eval_aug(model, params, sz, beta, state.est.xhat, du0_d, sig.p[0])
        x_tt, _, _ = est_mod.correct(
            ctrl.estimator,
            aug_c,
            state.est,
            observation,
            sig.dm[0],
            du0_d,
            params.Rf,
            sz.n0 + sz.nd,
        )
        aug_t = eval_aug(model, params, sz, beta, x_tt, du0_d, sig.p[0]) if k else None
        x_tk = predict_k_steps(model, params, sz, beta, x_tt, state.buf, sig, aug_t)
        if ctrl.scheduling == "frozen":
            du0 = jnp.zeros(m, dt) if beta else state.u0_prev
        else:
            du0 = state.du0_plan[1] if N > 0 else state.du0_plan[0]
        aug_k = eval_aug(model, params, sz, beta, x_tk, du0, sig.p[k])
        return -aug_k.Epa.T * jnp.asarray(rs * control_scale, dt)[:, None]

    def step(params, state, observation, r_preview, signals=None):
        F0 = f0_at(params, state, observation, r_preview, signals)
        Fc = params.Fc._replace(F0=F0, Cf=F0 if absolute else params.Fc.Cf)
        return ctrl.step(params._replace(Fc=Fc), state, observation, r_preview, signals)

    return dataclasses.replace(ctrl, step=step)


def _window_signals(signals, r_preview, L, model):
    """``Signals`` over the preview window (zeros where not given), as the step builds them."""
    dt = r_preview.dtype

    def get(name, dim):
        val = None if signals is None else getattr(signals, name)
        return jnp.zeros((L, dim), dt) if val is None else jnp.asarray(val, dt).reshape(L, dim)

    return Signals(
        r_preview, get("p", model.n_p), get("d", model.r), get("dm", model.rm), get("d0", model.n0)
    )
