"""Step health (status bits and fallback policy of npgmv_jax.control), argument checks at
construction and at trace time, and the ``diagnostics`` option.

One small state-dependent model (n0 = 2, m = r = rm = 1, one scheduling variable ``p``); its
matrices turn NaN where ``p > 0.5``, so a finite signal can break the horizon prediction (and
with it the solve) without touching the estimator. Steps run as a jitted ``lax.scan`` over given
observations and per-step windows (open loop: the data do not depend on the controls), compiled
once at module level. Every assertion states its tolerance (float64).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import SDTheta, sd_matrices, tree_allclose, tree_max_abs_diff

from npgmv_jax.constraints import make_limits
from npgmv_jax.control import STATUS_BITS, decode_status, make_npgmv
from npgmv_jax.control import health as H
from npgmv_jax.model import (
    Disturbance,
    SDMatrices,
    StateDependentModel,
    augment,
    control_weighting_static,
    error_weighting_static,
    error_weighting_tf,
)
from npgmv_jax.predictor import Signals

N0, M, R, RM, NW0, NP = 2, 1, 1, 1, 1, 1
K, N = 1, 4
L = K + N + 1
T = 50


def _matrices(x0, u0, p, theta):
    mats = sd_matrices(x0, u0, jnp.zeros(0, x0.dtype), theta)
    bad = p[0] > 0.5
    return mats._replace(A0=jnp.where(bad, jnp.nan, mats.A0))


MODEL = StateDependentModel(
    n0=N0, m=M, r=R, rm=RM, nw0=NW0, matrices=_matrices, n_p=NP, name="health test"
)
THETA = SDTheta(  # a stable, well-damped plant with a mild state dependence (g = 0.1)
    SDMatrices(
        jnp.asarray([[0.9, 0.2], [0.0, 0.7]]),
        jnp.asarray([[0.0], [1.0]]),
        jnp.asarray([[1.0, 0.0]]),
        jnp.zeros((1, 1)),
        jnp.asarray([[1.0, 0.0]]),
        jnp.zeros((1, 1)),
        jnp.asarray([[0.1], [0.3]]),
    ),
    jnp.asarray([[0.0, 0.1], [0.1, 0.0]]),
    jnp.asarray(0.1),
    jnp.asarray(5.0),
    jnp.asarray(0.5),
)
DIST = Disturbance(
    jnp.asarray([[0.9]]), jnp.asarray([[0.3]]), jnp.asarray([[1.0]]), jnp.asarray([[1.0]])
)
PC = error_weighting_tf([1.0, -0.5], [1.0, -0.8], R)
CTRL = make_npgmv(MODEL, horizon=N, delay=K, beta=1)
CTRL_MIN = make_npgmv(MODEL, horizon=N, delay=K, beta=1, diagnostics="minimal")
PARAMS = CTRL.make_params(THETA, Pc=PC, lam=0.2, dist=DIST, Rf=0.05**2, q_std=0.3)


def _run_impl(ctrl, params, vm, ref, pwin, w):
    """Closed loop on the true plant (the model itself at ``p = 0``, input delay k = 1).

    ``vm`` (T, rm) measurement noise (a NaN there is a NaN measurement), ``ref`` (T, L, r) and
    ``pwin`` (T, L, n_p) the per-step windows, ``w`` (T, nw0) process noise. Per step: u, status,
    innovation, xhat(t+1|t), P(t+1|t), V, v.
    """
    zp = jnp.zeros(NP)

    def body(c, inp):
        x0, buf, s = c
        vm_t, r, p, w_t = inp
        u0d = buf[0]
        mats = _matrices(x0, u0d, zp, THETA)
        obs = mats.C0m @ x0 + mats.E0m @ u0d + vm_t
        u, s2, d = ctrl.step(params, s, obs, r, Signals(None, p, None, None, None))
        x0n = mats.A0 @ x0 + mats.B0 @ u0d + mats.D0 @ w_t
        bufn = jnp.concatenate([buf[1:], u[None]], axis=0)
        out = dict(
            u=u, status=d.status, innov=d.innovation, xhat=s2.est.xhat, P=s2.est.P, V=s2.V, v=d.v
        )
        return (x0n, bufn, s2), out

    c0 = (jnp.zeros(N0), jnp.zeros((K, M)), ctrl.init(params))
    return jax.lax.scan(body, c0, (vm, ref, pwin, w))[1]


RUN = jax.jit(lambda params, vm, ref, pwin, w: _run_impl(CTRL, params, vm, ref, pwin, w))
RUN_B = jax.jit(
    jax.vmap(lambda params, vm, ref, pwin, w: _run_impl(CTRL, params, vm, ref, pwin, w),
             in_axes=(None, 0, None, None, None))
)  # fmt: skip


def _data(seed=1):
    """(vm, ref, pwin, w) of one closed loop."""
    rng = np.random.default_rng(seed)
    vm = jnp.asarray(0.05 * rng.standard_normal((T, RM)))
    base = np.repeat(rng.standard_normal((T // 8 + 2, R)), 8, axis=0)[: T + L]
    ref = jnp.asarray(np.stack([base[t : t + L] for t in range(T)]))  # (T, L, r)
    pwin = jnp.zeros((T, L, NP))
    w = jnp.asarray(0.3 * rng.standard_normal((T, NW0)))
    return vm, ref, pwin, w


def _finite(tree) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))


# ---------------------------------------------------------------------------------------------
# Measurement: skipped update, vmap isolation, recovery
# ---------------------------------------------------------------------------------------------

T0 = 10
RECOVERY_STEPS = 20  # clean steps after which the estimate gap is below 1e-3 of its peak


def test_nan_measurement_in_vmapped_batch_flags_only_its_sample_and_recovers():
    """4 samples, sample 2 gets a NaN measurement at t0 = 10 (sample 3 an inf at 20):

    - only those steps carry a status (``measurement_nonfinite``), every output is finite;
    - every other sample equals its unbatched run (atol 1e-12), the clean samples have status 0;
    - the update is skipped: zero innovation, and ``P(t0+1|t0) = A P(t0|t0-1) A' + D D'`` from the
      augmented matrices built here (atol 1e-12) instead of the corrected covariance;
    - recovery: the estimate differs from the clean run's right after t0 (> 1e-3) and the gap is
      below 1e-3 of its peak after RECOVERY_STEPS = 20 clean measurements (measured: 2e-4 of the
      peak; it decays at the closed loop's own rate).
    """
    vm, ref, pwin, w = _data()
    rng = np.random.default_rng(7)
    batch = jnp.stack(
        [vm + 0.05 * i * jnp.asarray(rng.standard_normal(vm.shape)) for i in range(4)]
    )
    bad = batch.at[2, T0, 0].set(jnp.nan).at[3, 20, 0].set(jnp.inf)
    out = RUN_B(PARAMS, bad, ref, pwin, w)
    assert _finite((out["u"], out["xhat"], out["P"], out["V"]))
    status = np.asarray(out["status"])
    expect = np.zeros_like(status)
    expect[2, T0] = expect[3, 20] = STATUS_BITS["measurement_nonfinite"]
    np.testing.assert_array_equal(status, expect)
    for i in range(4):
        single = RUN(PARAMS, bad[i], ref, pwin, w)
        row = jax.tree_util.tree_map(lambda a, i=i: a[i], out)
        assert tree_allclose(row, single, atol=1e-12), i
    assert float(out["innov"][2, T0, 0]) == 0.0
    # the skipped update, from the augmented matrices at the (LTI part of the) model
    clean = RUN(PARAMS, batch[2], ref, pwin, w)
    P_prior = np.asarray(clean["P"][T0 - 1])  # P(t0|t0-1), shared up to t0
    x_prior = np.asarray(clean["xhat"][T0 - 1])
    mats = _matrices(jnp.asarray(x_prior[:N0]), jnp.zeros(M), jnp.zeros(NP), THETA)
    aug = augment(mats, DIST, PC, 1, PARAMS.q_std)
    nf = P_prior.shape[0]
    Af, Df = np.asarray(aug.A)[:nf, :nf], np.asarray(aug.D)[:nf]
    P_skip = Af @ P_prior @ Af.T + Df @ Df.T
    assert tree_allclose(out["P"][2, T0], P_skip, atol=1e-12), tree_max_abs_diff(
        out["P"][2, T0], P_skip
    )
    assert tree_max_abs_diff(out["P"][2, T0], clean["P"][T0]) > 1e-6  # not the corrected one
    gap = np.max(np.abs(np.asarray(out["xhat"][2]) - np.asarray(clean["xhat"])), axis=1)
    assert gap[T0] > 1e-3, gap[T0]
    assert np.all(gap[:T0] < 1e-12)  # batched vs unbatched round-off only
    peak = np.max(gap)
    assert gap[T0 + RECOVERY_STEPS] < 1e-3 * peak, gap[T0 : T0 + RECOVERY_STEPS + 1] / peak
    assert decode_status(status[2, T0]) == ("measurement_nonfinite",)


# ---------------------------------------------------------------------------------------------
# Reference, params, solve: hold the last control
# ---------------------------------------------------------------------------------------------


def _held(out, t):
    """u(t) == u(t-1), V(t) == V(t-1) exactly (beta = 1: v = 0)."""
    return (
        float(out["v"][t, 0]) == 0.0
        and np.array_equal(np.asarray(out["u"][t]), np.asarray(out["u"][t - 1]))
        and np.array_equal(np.asarray(out["V"][t]), np.asarray(out["V"][t - 1]))
    )


def test_nan_reference_holds_control_then_resumes():
    """A NaN in the preview window of step 12 and an inf at step 30: those steps are flagged
    ``reference_nonfinite``, hold u and the plan exactly, keep a finite estimate; the other steps
    have status 0 and the loop resumes (u moves again, |Δu| > 1e-6 somewhere after)."""
    vm, ref, pwin, w = _data(2)
    bad = ref.at[12, 3, 0].set(jnp.nan).at[30, 0, 0].set(jnp.inf)
    out = RUN(PARAMS, vm, bad, pwin, w)
    status = np.asarray(out["status"])
    assert set(np.flatnonzero(status)) == {12, 30}
    assert status[12] == status[30] == STATUS_BITS["reference_nonfinite"]
    assert _held(out, 12) and _held(out, 30)
    assert _finite((out["u"], out["xhat"], out["P"]))
    assert np.max(np.abs(np.diff(np.asarray(out["u"][13:30]), axis=0))) > 1e-6


def test_solve_breakdown_holds_control_and_keeps_plan():
    """Finite signals that make the horizon matrices NaN (``p > 0.5`` on the horizon rows of
    step 15): ``solve_nonfinite`` only, u and the plan held exactly; the estimate is the one of
    the clean run (the time update does not use this step's control for k = 1; atol 0)."""
    vm, ref, pwin, w = _data(3)
    bad_p = pwin.at[15, K + 1 :, 0].set(1.0)
    out = RUN(PARAMS, vm, ref, bad_p, w)
    clean = RUN(PARAMS, vm, ref, pwin, w)
    status = np.asarray(out["status"])
    assert set(np.flatnonzero(status)) == {15}
    assert status[15] == STATUS_BITS["solve_nonfinite"]
    assert _held(out, 15)
    np.testing.assert_array_equal(np.asarray(out["xhat"][15]), np.asarray(clean["xhat"][15]))
    np.testing.assert_array_equal(np.asarray(out["u"][:15]), np.asarray(clean["u"][:15]))
    assert _finite(out)


def test_nonfinite_params_keep_state_and_hold():
    """A NaN in ``theta``: every step is flagged ``params_nonfinite`` (with the consequential
    bits), the state stays at ``init`` (atol 0) and ``u`` stays at 0: nothing NaN escapes."""
    vm, ref, pwin, w = _data(4)
    bad = PARAMS._replace(theta=PARAMS.theta._replace(g=jnp.asarray(jnp.nan)))
    out = RUN(bad, vm, ref, pwin, w)
    status = np.asarray(out["status"])
    assert np.all(status & STATUS_BITS["params_nonfinite"])
    s0 = CTRL.init(PARAMS)
    np.testing.assert_array_equal(np.asarray(out["u"]), 0.0)
    np.testing.assert_array_equal(
        np.asarray(out["xhat"]), np.broadcast_to(s0.est.xhat, out["xhat"].shape)
    )
    assert _finite((out["u"], out["xhat"], out["P"], out["V"]))


def test_status_flags_helper():
    f = H.flags(
        (jnp.asarray(True), 1), (False, 4), (jnp.asarray(False), 8), (jnp.asarray(True), 64)
    )
    assert int(f) == 65 and decode_status(65) == ("measurement_nonfinite", "estimate_nonfinite")
    assert len(set(STATUS_BITS.values())) == len(STATUS_BITS)  # distinct single bits
    assert all(b & (b - 1) == 0 for b in STATUS_BITS.values())


# ---------------------------------------------------------------------------------------------
# QP statuses
# ---------------------------------------------------------------------------------------------

LIM = make_limits(M, u_min=-0.2, u_max=0.2, du_max=0.05)
QP_CTRL = make_npgmv(MODEL, horizon=N, delay=K, beta=1, constraints=LIM, qp_options={"iters": 5})
QP_STEP = jax.jit(QP_CTRL.step)


def test_qp_status_bits_follow_qp_status():
    """The constrained step: ``qp_max_iter`` set exactly when ``qp_status == 1`` and
    ``qp_failed`` exactly when ``qp_status == 2``, over steps that hit both (an infeasible start
    ``u(t-1) = 1`` outside ``|u| <= 0.2`` with ``|Δu| <= 0.05`` gives status 2; 5 interior-point
    iterations on active limits give status 1)."""
    params = QP_CTRL.make_params(THETA, Pc=PC, lam=0.2, dist=DIST, Rf=0.05**2, q_std=0.3)
    vm, ref, pwin, _ = _data(5)
    obs = vm
    seen = set()
    for u_prev in (1.0, 0.0):
        state = QP_CTRL.init(params, u_prev=jnp.asarray([u_prev]))
        for t in range(6):
            _, state, d = QP_STEP(
                params, state, obs[t], 4.0 * ref[t], Signals(None, pwin[t], None, None, None)
            )
            qs, st = int(d.qp_status), int(d.status)
            seen.add(qs)
            assert bool(st & H.QP_MAX_ITER) == (qs == 1), (qs, st)
            assert bool(st & H.QP_FAILED) == (qs == 2), (qs, st)
    assert {1, 2} <= seen, seen


# ---------------------------------------------------------------------------------------------
# diagnostics="minimal"
# ---------------------------------------------------------------------------------------------


def test_minimal_diagnostics_skip_predictions_and_change_nothing_else():
    """``diagnostics="minimal"``: ``ep_pred``/``y_pred`` are None; u, the state and every other
    diagnostics field equal the full step's exactly (atol 0)."""
    vm, ref, pwin, _ = _data(6)
    obs = vm
    sig = Signals(None, pwin[0], None, None, None)
    s = CTRL.init(PARAMS)
    u_f, s_f, d_f = jax.jit(CTRL.step)(PARAMS, s, obs[0], ref[0], sig)
    u_m, s_m, d_m = jax.jit(CTRL_MIN.step)(PARAMS, s, obs[0], ref[0], sig)
    assert d_m.ep_pred is None and d_m.y_pred is None
    assert d_f.ep_pred.shape == (N + 1, R) and d_f.y_pred.shape == (N + 1, R)
    assert tree_allclose((u_m, s_m), (u_f, s_f), atol=0.0)
    rest = lambda d: d._replace(ep_pred=None, y_pred=None)
    assert tree_allclose(rest(d_m), rest(d_f), atol=0.0)


# ---------------------------------------------------------------------------------------------
# Argument checks: construction (make_params / make_npgmv) and trace time (jitted step)
# ---------------------------------------------------------------------------------------------


def _readme_matrices(x0, u0_delayed, p, theta):
    stiff = theta["k"] * (1.0 + 0.5 * x0[0] ** 2)
    A0 = jnp.array([[1.0, 0.1], [-0.1 * stiff, 0.9]])
    B0 = jnp.array([[0.0], [0.1]])
    C0 = jnp.array([[1.0, 0.0]])
    E0 = jnp.zeros((1, 1))
    return SDMatrices(A0, B0, C0, E0, C0m=C0, E0m=E0, D0=B0)


README_MODEL = StateDependentModel(n0=2, m=1, r=1, rm=1, nw0=1, matrices=_readme_matrices)
README_CTRL = make_npgmv(README_MODEL, horizon=10, delay=2, beta=1, profile=[[1, 4], [7, 1]])


def test_make_params_rejects_bad_values_naming_the_argument():
    """Negative/non-finite ``lam`` and ``q_std``, a non-finite ``theta`` leaf, a ``theta`` without
    the model's key: ``ValueError`` naming the argument and the value; ``F0 < 0`` is accepted by
    the LU form (a PID-derived ``F0`` can be negative) and refused by ``cholesky``."""
    mk = README_CTRL.make_params
    good = dict(Pc=error_weighting_static([[1.0]]), lam=0.3, Rf=1e-4, q_std=0.01)
    mk({"k": 1.0}, **good)
    with pytest.raises(ValueError, match=r"lam: expected values >= 0 .*got .*-1\.0"):
        mk({"k": 1.0}, **{**good, "lam": -1.0})
    with pytest.raises(ValueError, match=r"q_std: expected values >= 0 .*-1\.0"):
        mk({"k": 1.0}, **{**good, "q_std": -1.0})
    with pytest.raises(ValueError, match=r"q_std: expected finite values"):
        mk({"k": 1.0}, **{**good, "q_std": np.nan})
    with pytest.raises(ValueError, match=r"theta\['k'\]: expected finite values, got nan"):
        mk({"k": np.nan}, **good)
    with pytest.raises(
        ValueError,
        match=r"theta: the model's matrices\(x0, u0, p, theta\) failed with KeyError: 'k'",
    ):
        mk({"stiffness": 1.0}, **good)
    with pytest.raises(ValueError, match=r"Rf: expected a symmetric positive-definite"):
        mk({"k": 1.0}, **{**good, "Rf": -1e-4})
    neg = control_weighting_static([[-0.5]])
    mk({"k": 1.0}, **good, Fc=neg)  # LU form: fine
    chol = make_npgmv(README_MODEL, horizon=10, delay=2, beta=1, solver="cholesky")
    with pytest.raises(
        ValueError, match=r"Fc.F0: solver 'cholesky' needs a symmetric positive semi"
    ):
        chol.make_params({"k": 1.0}, **good, Fc=neg)
    with pytest.raises(
        ValueError, match=r"diagnostics: expected one of \('full', 'minimal'\), got 'all'"
    ):
        make_npgmv(README_MODEL, horizon=10, diagnostics="all")


def test_jitted_step_shape_errors_are_clear_at_trace_time():
    """Under ``jax.jit`` a (3,) measurement for a 1-output model, an ``r_preview`` of the wrong
    length, a ``theta`` without the model's key, ``lam`` and a state of the wrong shape raise
    ``ValueError`` naming the argument and the expected shape (raised while tracing)."""
    params = README_CTRL.make_params({"k": 1.0}, lam=0.3, Rf=1e-4, q_std=0.01)
    state = README_CTRL.init(params)
    step = jax.jit(README_CTRL.step)
    L_r = README_CTRL.preview_length
    r_ok = jnp.ones((L_r, 1))
    z_ok = jnp.zeros(1)
    cases = [
        ((params, state, jnp.zeros(3), r_ok), r"observation: expected shape \(1,\) .*got \(3,\)"),
        (
            (params, state, z_ok, jnp.ones((5, 1))),
            rf"r_preview: expected shape \({L_r}, 1\) .*got \(5, 1\)",
        ),
        (
            (params._replace(theta={"stiffness": jnp.asarray(1.0)}), state, z_ok, r_ok),
            r"params.theta: the model's matrices\(x0, u0, p, theta\) failed with KeyError: 'k'",
        ),
        (
            (params._replace(lam=params.lam[:3]), state, z_ok, r_ok),
            r"params.lam: expected shape \(5, 1\), got \(3, 1\)",
        ),
        (
            (params, state._replace(V=state.V[:2]), z_ok, r_ok),
            r"state.V: expected shape \(5,\), got \(2,\)",
        ),
    ]
    for args, msg in cases:
        with pytest.raises(ValueError, match=msg):
            step(*args)
    u, _, d = step(params, state, z_ok, r_ok)  # the good call runs
    assert u.shape == (1,) and int(d.status) == 0
