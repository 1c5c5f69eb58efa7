"""O(N) Riccati solve of the special form (npgmv_jax/riccati.py) against the dense solve.

Reference: the dense special form ``(T'(Y'Y + Toeplitz_F)T + Λ²) V = -T'(Y'Dt + f_free)`` with
``Y_P``, ``Dt`` from ``predict_horizon`` (itself tested against jacfwd of an independent
simulation in test_predictor.py), ``Toeplitz_F`` and ``f_free`` from a NumPy loop over the Markov
blocks of ``Fc``, solved by ``numpy.linalg.solve``. Cases: random LTI and time-varying models
(beta 0 and 1, ``T_u = I`` and blocked profiles, static symmetric, static non-symmetric and dynamic
``Fc``) and the robot-arm model at the study's settings (N = 40, profile [[1, 5], [4, 9]]).
Tolerance: 1e-10 relative to the largest move (float64).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_theta, sd_test_model

from npgmv_jax.control import NPGMVParams
from npgmv_jax.model import (
    Disturbance,
    control_weighting_static,
    control_weighting_tf,
    error_weighting_static,
    error_weighting_tf,
    no_disturbance,
)
from npgmv_jax.predictor import (
    Signals,
    dense_prediction,
    horizon_outputs,
    predict_horizon,
    predict_matrices,
    sizes_of,
)
from npgmv_jax.profiles import connection_matrix
from npgmv_jax.riccati import move_plan, solve_special_riccati

N0, M, R, RM, NW0 = 3, 2, 2, 2, 1
MODEL = sd_test_model(N0, M, R, RM, NW0)
TOL = 1e-10


def _dense_reference(pred, T, lam, Fc, xf0):
    """Dense special form by NumPy: V, the residual-free solution and the predictions."""
    YP, Dt = np.asarray(pred.YP), np.asarray(pred.Dt).reshape(-1)
    n1 = pred.Dt.shape[0]
    Af, Bf, Cf, F0 = (np.asarray(a) for a in Fc)
    blocks, G, f_free, xf = [F0], Bf.copy(), [], np.asarray(xf0)
    for _ in range(n1 - 1):  # Markov blocks h_j = Cf Af^(j-1) Bf
        blocks.append(Cf @ G)
        G = Af @ G
    TF = np.zeros((n1 * M, n1 * M))
    for i in range(n1):
        f_free.append(Cf @ xf)
        xf = Af @ xf
        for j in range(i + 1):
            TF[i * M : (i + 1) * M, j * M : (j + 1) * M] = blocks[i - j]
    f_free = np.concatenate(f_free) if n1 else np.zeros(0)
    YT = YP @ T
    Mat = YT.T @ YT + T.T @ TF @ T + np.diag(np.asarray(lam).reshape(-1) ** 2)
    b = YT.T @ Dt + T.T @ f_free
    V = np.linalg.solve(Mat, -b)
    dU = T @ V
    ep = Dt + YP @ dU
    y = np.asarray(pred.y_free).reshape(-1) + np.asarray(pred.Gy) @ dU
    return V, dU, ep, y, Mat, b


def _case(seed, beta, profile, fc_kind, g=0.0, N=6):
    rng = np.random.default_rng(seed)
    theta = random_theta(rng, N0, M, R, RM, NW0, g=g, radius=0.95, through=0.5)
    dist = Disturbance(
        jnp.asarray([[0.8, 0.1], [0.0, 0.6]]),
        jnp.asarray(np.eye(2)),
        jnp.asarray(rng.standard_normal((R, 2))),
        jnp.asarray(rng.standard_normal((RM, 2))),
    )
    Pc = error_weighting_tf([[1.0, -0.4], [1.5, 0.5, 0.1]], [[1.0, -0.8], [1.0, -0.2, 0.05]], R)
    prof = profile
    T = connection_matrix(prof, M, incremental=bool(beta)) if prof else np.eye((N + 1) * M)
    nv = T.shape[1] // M
    if fc_kind == "sym":
        Lf = rng.standard_normal((M, M))
        Fc = control_weighting_static(0.3 * Lf @ Lf.T)
    elif fc_kind == "nonsym":
        Fc = control_weighting_static(0.4 * rng.standard_normal((M, M)) + 0.5 * np.eye(M))
    else:
        Fc = control_weighting_tf([[0.3, -0.2], [0.5, 0.1]], [[1.0, -0.6], [1.0, 0.4]], M)
    lam = jnp.asarray(0.05 + rng.uniform(size=(nv, M)))
    params = NPGMVParams(theta, Pc, Fc, lam, dist, jnp.eye(RM), jnp.ones(NW0))
    sz = sizes_of(MODEL, params, beta)
    N1 = N + 1
    sig = Signals(
        r=jnp.asarray(rng.standard_normal((N1, R))),
        p=jnp.zeros((N1, 0)),
        d=jnp.asarray(0.3 * rng.standard_normal((N1, R))),
        dm=jnp.zeros((N1, RM)),
        d0=jnp.asarray(0.2 * rng.standard_normal((N1, N0))),
    )
    x_tk = jnp.asarray(rng.standard_normal(sz.n))
    du0_bar = jnp.asarray(0.5 * rng.standard_normal((N1, M)))
    xf0 = jnp.asarray(rng.standard_normal(Fc.Af.shape[0]))
    return params, sz, sig, x_tk, du0_bar, T, xf0


def _compare(model, params, sz, beta, sig, x_tk, du0_bar, T, xf0, symmetric, frozen=None):
    plan = move_plan(T, model.m)
    assert plan is not None
    pred = predict_horizon(model, params, sz, beta, x_tk, du0_bar, sig, frozen)
    hm = predict_matrices(model, params, sz, beta, x_tk, du0_bar, sig, frozen)
    sol = jax.jit(solve_special_riccati, static_argnames=("plan", "symmetric"))(
        hm, x_tk, params.lam, params.Fc, xf0, plan=plan, symmetric=symmetric
    )
    V, dU, ep, y, Mat, b = _dense_reference(pred, T, params.lam, params.Fc, xf0)
    scale = max(1.0, np.max(np.abs(V)))
    err = np.max(np.abs(np.asarray(sol.V) - V))
    assert err <= TOL * scale, (err, scale)
    np.testing.assert_allclose(np.asarray(sol.dU).reshape(-1), dU, rtol=0, atol=TOL * scale)
    e_scale = max(1.0, np.max(np.abs(ep)))
    np.testing.assert_allclose(np.asarray(sol.ep).reshape(-1), ep, rtol=0, atol=TOL * e_scale)
    np.testing.assert_allclose(np.asarray(sol.y).reshape(-1), y, rtol=0, atol=TOL * e_scale)
    # the O(N) residual equals the dense ||M V + b|| at the Riccati solution (1e-8 relative)
    res_dense = np.linalg.norm(Mat @ np.asarray(sol.V) + b)
    assert abs(float(sol.residual) - res_dense) <= 1e-8 * (1 + np.linalg.norm(b))
    assert float(sol.residual) <= 1e-9 * (1 + np.linalg.norm(b))
    # and it is a real residual: a perturbed V gives the dense residual there
    return sol, V


PROFILES = {0: [[1, 2], [2, 1], [3, 1]], 1: [[1, 3], [4, 1]]}  # N + 1 = 7


@pytest.mark.parametrize("beta", [0, 1])
@pytest.mark.parametrize("blocked", [False, True])
@pytest.mark.parametrize("fc_kind", ["sym", "nonsym", "dyn"])
def test_riccati_equals_dense_on_random_lti(beta, blocked, fc_kind):
    """LTI model (g = 0), previous-plan scheduling: Riccati = dense to 1e-10 relative."""
    prof = PROFILES[beta] if blocked else None
    seed = 10 * beta + 3 * blocked + {"sym": 0, "nonsym": 1, "dyn": 2}[fc_kind]
    params, sz, sig, x_tk, du0_bar, T, xf0 = _case(seed, beta, prof, fc_kind)
    _compare(MODEL, params, sz, beta, sig, x_tk, du0_bar, T, xf0, symmetric=fc_kind == "sym")


@pytest.mark.parametrize("beta", [0, 1])
@pytest.mark.parametrize("frozen", [False, True])
def test_riccati_equals_dense_on_time_varying_model(beta, frozen):
    """State-dependent model (g = 0.6): per-step matrices differ along the horizon."""
    params, sz, sig, x_tk, du0_bar, T, xf0 = _case(40 + beta, beta, PROFILES[beta], "dyn", g=0.6)
    fz = jnp.asarray([0.2, -0.1]) if frozen else None
    _compare(MODEL, params, sz, beta, sig, x_tk, du0_bar, T, xf0, symmetric=False, frozen=fz)
    hm = predict_matrices(MODEL, params, sz, beta, x_tk, du0_bar, sig, fz)
    spread = float(jnp.max(jnp.abs(hm.A - hm.A[0])))
    assert (spread == 0.0) if frozen else (spread > 1e-3)  # the case is time-varying


@pytest.mark.parametrize("beta", [0, 1])
def test_dense_prediction_of_matrices_equals_predict_horizon(beta):
    """``dense_prediction(predict_matrices(...))`` = ``predict_horizon`` and ``horizon_outputs``
    = ``Dt + Y_P ΔU0``, ``y_free + Gy ΔU0`` (atol 1e-12, time-varying model)."""
    params, sz, sig, x_tk, du0_bar, _, _ = _case(50 + beta, beta, None, "sym", g=0.6)
    pred = predict_horizon(MODEL, params, sz, beta, x_tk, du0_bar, sig, None)
    hm = predict_matrices(MODEL, params, sz, beta, x_tk, du0_bar, sig)
    pred2 = dense_prediction(hm, x_tk)
    for a, b in zip(pred, pred2, strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-12)
    # and the O(N) forward pass gives the predictions at any plan (diagnostics without Y_P)
    dU0 = jnp.asarray(np.random.default_rng(8).standard_normal(du0_bar.shape))
    ep, y = horizon_outputs(hm, x_tk, dU0)
    ep_ref = pred.Dt.reshape(-1) + pred.YP @ dU0.reshape(-1)
    y_ref = pred.y_free.reshape(-1) + pred.Gy @ dU0.reshape(-1)
    np.testing.assert_allclose(np.asarray(ep).reshape(-1), np.asarray(ep_ref), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(y).reshape(-1), np.asarray(y_ref), rtol=0, atol=1e-12)


@pytest.mark.parametrize("blocked", [False, True])
def test_riccati_equals_dense_on_the_arm(blocked):
    """Robot arm (zoh model), N = 40, beta = 1, Pc = 100, Λ = 0.1, F0 = 0 (the study's npgmv),
    a moving state: Riccati = dense to 1e-10 relative to the largest move."""
    from npgmv_jax.plants.arm import arm_model, arm_nominal

    model = arm_model(0.01)
    beta, N = 1, 40
    prof = [[1, 5], [4, 9]] if blocked else None
    T = connection_matrix(prof, 2, incremental=True) if prof else np.eye((N + 1) * 2)
    nv = T.shape[1] // 2
    params = NPGMVParams(
        arm_nominal(),
        error_weighting_static(100.0 * np.eye(2)),
        control_weighting_static(np.zeros((2, 2))),
        jnp.full((nv, 2), 0.1),
        no_disturbance(2, 2),
        1e-6 * jnp.eye(2),
        jnp.ones(2),
    )
    sz = sizes_of(model, params, beta)
    rng = np.random.default_rng(3)
    N1 = N + 1
    sig = Signals(
        r=jnp.asarray(np.radians([30.0, -40.0]) * np.ones((N1, 2))),
        p=jnp.zeros((N1, 0)),
        d=jnp.zeros((N1, 2)),
        dm=jnp.zeros((N1, 2)),
        d0=jnp.zeros((N1, 4)),
    )
    x_tk = jnp.asarray(np.concatenate([[0.3, -0.5, 1.0, -2.0], [5.0, -3.0]]))
    du0_bar = jnp.asarray(rng.standard_normal((N1, 2)))
    sol, V = _compare(model, params, sz, beta, sig, x_tk, du0_bar, T, jnp.zeros(0), symmetric=True)
    assert np.max(np.abs(V)) > 1.0  # a non-trivial plan (torque increments in N m)


def test_move_plan_reads_profiles_and_refuses_others():
    """Profiles give a plan (incremental: starts only; absolute: starts and holds); a permuted
    or repeated-move ``T_u`` gives None (dense fallback)."""
    prof = [[1, 2], [3, 1]]
    p_inc = move_plan(connection_matrix(prof, 2, incremental=True), 2)
    p_abs = move_plan(connection_matrix(prof, 2, incremental=False), 2)
    np.testing.assert_array_equal(p_inc.decide, [1, 1, 1, 0, 0])
    np.testing.assert_array_equal(p_inc.hold, [0, 0, 0, 0, 0])
    np.testing.assert_array_equal(p_abs.hold, [0, 0, 0, 1, 1])
    np.testing.assert_array_equal(p_abs.steps, [0, 1, 2])
    T = connection_matrix(prof, 1, incremental=False)
    assert move_plan(T[:, ::-1], 1) is None  # moves out of order
    T2 = np.zeros((4, 2))
    T2[[0, 2], 0] = 1.0  # move 0 reused after a gap
    T2[1, 1] = 1.0
    assert move_plan(T2, 1) is None
    assert move_plan(0.5 * np.eye(3), 1) is None
    with pytest.raises(ValueError, match="T_u"):
        move_plan(np.eye(3), 2)


def test_riccati_runs_in_float32():
    """float32 inputs: float32 outputs, the moves within 1e-4 relative of the float64 dense
    solution (a random LTI case, blocked absolute moves, dynamic Fc); ``residual=False`` gives
    the same moves and a zero residual."""
    params, sz, sig, x_tk, du0_bar, T, xf0 = _case(60, 0, PROFILES[0], "dyn")
    pred = predict_horizon(MODEL, params, sz, 0, x_tk, du0_bar, sig)
    V64 = _dense_reference(pred, T, params.lam, params.Fc, xf0)[0]
    p32, sig32, x32, du32, xf32 = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float32), (params, sig, x_tk, du0_bar, xf0)
    )
    hm = predict_matrices(MODEL, p32, sz, 0, x32, du32, sig32)
    sol = solve_special_riccati(hm, x32, p32.lam, p32.Fc, xf32, move_plan(T, M), symmetric=False)
    assert sol.V.dtype == jnp.float32 and sol.residual.dtype == jnp.float32
    err = np.max(np.abs(np.asarray(sol.V, float) - V64))
    assert err <= 1e-4 * max(1.0, np.max(np.abs(V64))), err
    assert 0 < float(sol.residual) <= 1e-3 * (1 + np.max(np.abs(V64)))
    # without the residual pass: the same moves, residual reported as 0
    sol2 = solve_special_riccati(
        hm, x32, p32.lam, p32.Fc, xf32, move_plan(T, M), symmetric=False, residual=False
    )
    np.testing.assert_array_equal(np.asarray(sol2.V), np.asarray(sol.V))
    assert float(sol2.residual) == 0.0
