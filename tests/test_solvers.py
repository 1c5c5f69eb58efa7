"""The solvers of npgmv_jax.control.solvers, each called alone on one synthetic problem, and the
registry table (a solver added with one line is accepted by make_npgmv and used by the step).

The problem: a random block lower-triangular ``Y_P`` ((N+1) re x (N+1) m), free response ``Dt``,
a dynamic control weighting's Toeplitz ``TF`` and free response ``f_free``, a profile with move
blocking (``T_u != I``). References are written here in NumPy from the optimality conditions
(stationarity of ``Φ``, least squares for GPC). Every assertion states its tolerance (float64).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_theta, sd_test_model, tanh_saturation

from npgmv_jax.constraints import make_limits
from npgmv_jax.control import make_npgmv
from npgmv_jax.control import solvers as S
from npgmv_jax.model import control_weighting_static, control_weighting_tf
from npgmv_jax.predictor import Prediction

N0, M, R, RM, NW0 = 3, 2, 2, 2, 1
N = 4
N1 = N + 1
PROFILE = ((1, 2), (3, 1))  # nv = 3 moves over 5 samples
MODEL = sd_test_model(N0, M, R, RM, NW0)
THETA = random_theta(np.random.default_rng(0), N0, M, R, RM, NW0, radius=0.8, through=0.3)
FC = control_weighting_tf([[0.3, -0.2], [0.5, 0.1]], [[1.0, -0.6], [1.0, 0.4]], M)
FC0 = control_weighting_static(np.array([[0.4, 0.1], [0.1, 0.2]]))


def _ctrl(solver, **kw):
    return make_npgmv(MODEL, horizon=N, delay=1, beta=1, profile=PROFILE, solver=solver, **kw)


def _problem(ctrl, Fc, seed=0):
    """(params, state, Problem) with a random prediction and the weighting pieces of ``Fc``."""
    rng = np.random.default_rng(seed)
    params = ctrl.make_params(THETA, Fc=Fc, lam=rng.uniform(0.2, 0.8, (ctrl.nv, M)), Rf=1e-2)
    state = ctrl.init(params)._replace(xf=jnp.asarray(rng.standard_normal(Fc.Af.shape[0])))
    mask = np.kron(np.tril(np.ones((N1, N1))), np.ones((R, M)))
    YP = jnp.asarray(rng.standard_normal((N1 * R, N1 * M)) * mask)
    Dt = jnp.asarray(rng.standard_normal((N1, R)))
    pred = Prediction(Dt, YP, jnp.zeros((N1, R)), jnp.zeros((N1 * R, N1 * M)), None)
    TF = S.markov_toeplitz(params.Fc, N1, M)
    f_free = S.free_fc(params.Fc, state.xf, N1).reshape(-1)
    V_warm = jnp.zeros(ctrl.nv * M)
    return params, state, S.Problem(pred, TF, f_free, V_warm, None, None, None)


def _for(spec, prob):
    """``prob`` (full-basis ``Y_P``) as the step gives it to ``spec``'s solver: in the moves
    (``Y_P T_u``, ``Gy T_u``) where ``solvers.moves_basis(spec)`` (the dense linear forms with
    move blocking), unchanged otherwise (Newton)."""
    if not S.moves_basis(spec):
        return prob
    T = jnp.asarray(spec.T_u, prob.pred.YP.dtype)
    return prob._replace(pred=prob.pred._replace(YP=prob.pred.YP @ T, Gy=prob.pred.Gy @ T))


def _phi(ctrl, params, prob, V):
    """Stationarity of the special form, in NumPy: ``T'(Y'(Dt + Y T V) + f + TF T V) + Λ² V``."""
    T = ctrl.T_u
    Y, Dt = np.asarray(prob.pred.YP), np.asarray(prob.pred.Dt).reshape(-1)
    TF, f = np.asarray(prob.TF), np.asarray(prob.f_free)
    lam2 = np.asarray(params.lam).reshape(-1) ** 2
    dU = T @ V
    return T.T @ (Y.T @ (Dt + Y @ dU) + f + TF @ dU) + lam2 * V


def test_markov_toeplitz_and_free_response_match_a_simulation():
    """``TF ΔU + f_free`` = the control weighting simulated from its state on ``ΔU`` (1e-12)."""
    ctrl = _ctrl("special")
    params, state, prob = _problem(ctrl, FC)
    dU = np.random.default_rng(3).standard_normal((N1, M))
    Af, Bf, Cf, F0 = (np.asarray(a) for a in params.Fc)
    x, f = np.asarray(state.xf), []
    for v in dU:
        f.append(Cf @ x + F0 @ v)
        x = Af @ x + Bf @ v
    got = np.asarray(prob.TF) @ dU.reshape(-1) + np.asarray(prob.f_free)
    np.testing.assert_allclose(got, np.concatenate(f), rtol=0, atol=1e-12)


def test_special_lu_solves_phi():
    """``solve_special_lu`` alone: ``Φ(V) = 0`` (||Φ|| < 1e-10 |V|), ``ΔU = T_u V`` and the
    reported residual is ``||M V + b||`` (< 1e-10)."""
    ctrl = _ctrl("special")
    params, state, prob = _problem(ctrl, FC)
    sol = jax.jit(S.solve_special_lu, static_argnums=0)(
        ctrl.spec, params, state, _for(ctrl.spec, prob)
    )
    V = np.asarray(sol.V)
    assert np.linalg.norm(_phi(ctrl, params, prob, V)) < 1e-10 * max(1.0, np.linalg.norm(V))
    np.testing.assert_allclose(np.asarray(sol.dU).reshape(-1), ctrl.T_u @ V, atol=1e-14)
    assert float(sol.residual) < 1e-10 and int(sol.qp_status) == 0


def test_cholesky_equals_lu_for_static_symmetric_f0():
    """``solve_cholesky`` = ``solve_special_lu`` for a static symmetric PSD ``F0`` (1e-12)."""
    ctrl = _ctrl("cholesky")
    params, state, prob = _problem(ctrl, FC0)
    v_ch = S.solve_cholesky(ctrl.spec, params, state, _for(ctrl.spec, prob)).V
    v_lu = S.solve_special_lu(ctrl.spec, params, state, _for(ctrl.spec, prob)).V
    np.testing.assert_allclose(np.asarray(v_ch), np.asarray(v_lu), rtol=0, atol=1e-12)
    assert np.linalg.norm(_phi(ctrl, params, prob, np.asarray(v_ch))) < 1e-10


def test_gpc_equals_least_squares():
    """``solve_gpc`` (Fc = 0) = ``lstsq([Y T; Λ] V + [Dt; 0])`` (1e-10)."""
    ctrl = make_npgmv(MODEL, horizon=N, delay=1, beta=1, profile=PROFILE, solver="gpc")
    params, state, prob = _problem(ctrl, control_weighting_static(np.zeros((M, M))))
    V = np.asarray(S.solve_gpc(ctrl.spec, params, state, _for(ctrl.spec, prob)).V)
    Y, Dt = np.asarray(prob.pred.YP), np.asarray(prob.pred.Dt).reshape(-1)
    lam = np.asarray(params.lam).reshape(-1)
    A = np.vstack([Y @ ctrl.T_u, np.diag(lam)])
    V_ls = np.linalg.lstsq(A, -np.concatenate([Dt, np.zeros(lam.size)]), rcond=None)[0]
    np.testing.assert_allclose(V, V_ls, rtol=0, atol=1e-10)


def test_newton_with_identity_w1_equals_the_linear_solve():
    """``solve_newton`` with ``W1 = I`` converges to the special-form solution (1e-10) with a
    final residual below 1e-10, from a zero warm start."""
    ctrl = _ctrl("newton")
    params, state, prob = _problem(ctrl, FC)
    sol = jax.jit(S.solve_newton, static_argnums=0)(ctrl.spec, params, state, prob)
    lu_spec = _ctrl("special").spec
    v_lu = S.solve_special_lu(lu_spec, params, state, _for(lu_spec, prob)).V
    np.testing.assert_allclose(np.asarray(sol.V), np.asarray(v_lu), rtol=0, atol=1e-10)
    assert float(sol.residual) < 1e-10 and int(sol.iterations) == ctrl.spec.newton_iters


def test_qp_with_inactive_limits_equals_unconstrained_and_active_limits_hold():
    """``solve_qp`` with far limits returns the special-form ``V`` exactly (atol 0); with a
    tight move limit ``|v| <= 0.05`` the moves respect it (to 1e-8) and the status is 0."""
    far = _ctrl("special", constraints=make_limits(M, v_min=-1e3, v_max=1e3))
    params, state, prob = _problem(far, FC)
    sol = S.solve_qp(far.spec, params, state, _for(far.spec, prob))
    v_lu = S.solve_special_lu(far.spec, params, state, _for(far.spec, prob)).V
    np.testing.assert_array_equal(np.asarray(sol.V), np.asarray(v_lu))
    tight = _ctrl("special", constraints=make_limits(M, v_min=-0.05, v_max=0.05))
    assert np.max(np.abs(np.asarray(v_lu))) > 0.1  # the limit is active
    sol = S.solve_qp(tight.spec, params, state, _for(tight.spec, prob))
    assert np.max(np.abs(np.asarray(sol.V))) <= 0.05 + 1e-8 and int(sol.qp_status) == 0


def test_registry_accepts_a_solver_added_with_one_line():
    """A solver registered with one ``register_solver`` line (here: GPC by least squares) is
    accepted by ``make_npgmv``, its ``check_params`` runs in ``make_params``, and the step using it
    equals the built-in ``gpc`` step (u, V, 1e-10); its flags refuse a nonlinear ``W1`` and
    constraints; an unknown name lists it."""

    def solve_lstsq(spec, params, state, prob):
        T = jnp.asarray(spec.T_u, prob.pred.YP.dtype)
        A = jnp.concatenate([prob.pred.YP @ T, jnp.diag(params.lam.reshape(-1))])
        rhs = -jnp.concatenate([prob.pred.Dt.reshape(-1), jnp.zeros(T.shape[1], T.dtype)])
        V = jnp.linalg.lstsq(A, rhs)[0]
        M_, b = S.normal_gpc(spec, params, prob)
        return S._linear_solution(spec, M_, b, V)

    S.register_solver("lstsq_test", S.SolverEntry(solve_lstsq, check_params=S.check_zero_fc))
    try:
        assert "lstsq_test" in S.solver_names()
        mine = make_npgmv(MODEL, horizon=N, delay=1, beta=1, profile=PROFILE, solver="lstsq_test")
        ref = make_npgmv(MODEL, horizon=N, delay=1, beta=1, profile=PROFILE, solver="gpc")
        kw = dict(lam=0.4, Rf=1e-2)
        p = mine.make_params(THETA, **kw)
        with pytest.raises(ValueError, match=r"Fc: solver 'gpc' needs Fc = 0"):
            mine.make_params(THETA, Fc=FC0, **kw)
        rng = np.random.default_rng(9)
        z, r = jnp.asarray(rng.standard_normal(RM)), jnp.asarray(rng.standard_normal((N1 + 1, R)))
        u1, s1, _ = jax.jit(mine.step)(p, mine.init(p), z, r)
        u2, s2, _ = jax.jit(ref.step)(p, ref.init(p), z, r)
        np.testing.assert_allclose(np.asarray(u1), np.asarray(u2), rtol=0, atol=1e-10)
        np.testing.assert_allclose(np.asarray(s1.V), np.asarray(s2.V), rtol=0, atol=1e-10)
        with pytest.raises(ValueError, match=r"solver: 'lstsq_test' needs W1 = I"):
            make_npgmv(MODEL, horizon=N, solver="lstsq_test", input_subsystem=tanh_saturation(M))
        with pytest.raises(
            ValueError, match=r"constraints: the constrained QP needs .*'lstsq_test'"
        ):
            make_npgmv(MODEL, horizon=N, solver="lstsq_test", constraints=make_limits(M, u_max=1))
    finally:
        del S.SOLVERS["lstsq_test"]
    with pytest.raises(
        ValueError, match=r"solver: expected one of \('auto', 'special', .*got 'lstsq_test'"
    ):
        make_npgmv(MODEL, horizon=N, solver="lstsq_test")
    with pytest.raises(ValueError, match=r"qp_objective needs the normal-equations function"):
        S.register_solver("bad", S.SolverEntry(solve_lstsq, qp_objective="signal"))


def test_public_names_of_the_former_module_remain():
    """Names other modules import from ``npgmv_jax.control`` still resolve (the package split)."""
    import npgmv_jax
    from npgmv_jax import control

    for name in (
        "make_npgmv",
        "make_gpc",
        "Controller",
        "Diagnostics",
        "NPGMVParams",
        "NPGMVState",
        "preview_window",
        "_markov_toeplitz",
    ):
        assert hasattr(control, name), name
    assert npgmv_jax.make_npgmv is control.make_npgmv
    assert control._markov_toeplitz is S.markov_toeplitz
    import importlib

    assert importlib.import_module("npgmv_jax.control.step").__name__ == "npgmv_jax.control.step"
