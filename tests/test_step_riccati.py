"""The Riccati solvers wired into the control step (``solver="riccati"`` / ``"riccati_lu"``) and
the ``solver="auto"`` rule (npgmv_jax.control.solvers.auto_solver).

Reference: the same controller with the dense special form (``solver="cholesky"`` for a static
symmetric PSD ``F0``, ``"special"`` (LU) otherwise), which builds ``Y_P`` and solves the
normal equations; both run a short open loop on the same observations and reference windows (the
data do not depend on the controls), and the controls, the moves kept in the state, the plan
and the predicted errors/outputs of the diagnostics are compared. Cases: random time-varying
models (beta 0 and 1, ``T_u = I`` and blocked profiles, static symmetric and dynamic ``Fc``,
scheduling ``previous``, ``frozen`` and ``iterate``) and the robot arm at the study's N = 40
(``T_u = I`` and the study's profile). Tolerance: 1e-10 relative to the largest entry (float64;
the arm's moves 1e-9, the dense reference's own accuracy there).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_theta, sd_test_model

from npgmv_jax.constraints import make_limits
from npgmv_jax.control import make_npgmv
from npgmv_jax.control import solvers as S
from npgmv_jax.model import (
    Disturbance,
    control_weighting_static,
    control_weighting_tf,
    error_weighting_static,
    error_weighting_tf,
)

N0, M, R, RM, NW0 = 3, 2, 2, 2, 1
MODEL = sd_test_model(N0, M, R, RM, NW0)
TOL = 1e-10
STEPS = 4


def _rel(a, b) -> float:
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b))) / max(1.0, float(np.max(np.abs(b))))


def _loop(ctrl, params, obs, refs):
    """``STEPS`` jitted steps on given data; returns the stacked (u, state.V, plan, diagnostics)."""
    step = jax.jit(ctrl.step)
    state = ctrl.init(params)
    out = []
    for t in range(STEPS):
        u, state, d = step(params, state, obs[t], refs[t])
        out.append((u, state.V, state.du0_plan, d.ep_pred, d.y_pred, d.residual, d.status))
    return [np.stack([np.asarray(o[i]) for o in out]) for i in range(7)]


def _compare(ric, ref, tol=TOL):
    for name, i in (("u", 0), ("V", 1), ("plan", 2), ("ep_pred", 3), ("y_pred", 4)):
        err = _rel(ric[i], ref[i])
        assert err <= tol, (name, err)
    assert np.all(ric[6] == 0) and np.all(ref[6] == 0)  # healthy steps
    assert np.max(ric[5]) <= 1e-9 * (1 + np.max(np.abs(ref[1])))  # a real, small residual


def _random_case(seed, beta, profile, fc_kind, scheduling, N=6):
    rng = np.random.default_rng(seed)
    theta = random_theta(rng, N0, M, R, RM, NW0, g=0.4, radius=0.9, through=0.3)
    dist = Disturbance(
        jnp.asarray([[0.8, 0.1], [0.0, 0.6]]),
        jnp.asarray(np.eye(2)),
        jnp.asarray(rng.standard_normal((R, 2))),
        jnp.asarray(rng.standard_normal((RM, 2))),
    )
    Pc = error_weighting_tf([[1.0, -0.4], [1.5, 0.5, 0.1]], [[1.0, -0.8], [1.0, -0.2, 0.05]], R)
    if fc_kind == "sym":
        Lf = rng.standard_normal((M, M))
        Fc, solvers = control_weighting_static(0.3 * Lf @ Lf.T), ("riccati", "cholesky")
    else:
        Fc = control_weighting_tf([[0.3, -0.2], [0.5, 0.1]], [[1.0, -0.6], [1.0, 0.4]], M)
        solvers = ("riccati_lu", "special")
    ctrls = [
        make_npgmv(
            MODEL, horizon=N, delay=1, beta=beta, profile=profile, scheduling=scheduling, solver=s
        )
        for s in solvers
    ]
    lam = rng.uniform(0.1, 0.6, (ctrls[0].nv, M))
    params = ctrls[0].make_params(theta, Pc=Pc, Fc=Fc, lam=lam, dist=dist, Rf=1e-2)
    L = ctrls[0].preview_length
    obs = jnp.asarray(rng.standard_normal((STEPS, RM)))
    refs = jnp.asarray(rng.standard_normal((STEPS, L, R)))
    return ctrls, params, obs, refs


PROFILES = {0: [[1, 2], [2, 1], [3, 1]], 1: [[1, 3], [4, 1]]}  # N + 1 = 7


@pytest.mark.parametrize(
    "beta, blocked, fc_kind, scheduling",
    [
        (1, False, "sym", "previous"),
        (1, True, "sym", "previous"),
        (0, True, "sym", "frozen"),
        (0, False, "dyn", "previous"),
        (1, True, "dyn", ("iterate", 1)),
        (0, True, "dyn", "previous"),
    ],
)
def test_riccati_step_equals_dense_step_on_random_models(beta, blocked, fc_kind, scheduling):
    """Random state-dependent model: the Riccati step = the dense step to 1e-10 relative (u,
    moves, plan, ep_pred, y_pred over 4 steps); the residual ||M V + b|| is reported small."""
    prof = PROFILES[beta] if blocked else None
    seed = 7 + 10 * beta + 3 * blocked + (fc_kind == "dyn")
    ctrls, params, obs, refs = _random_case(seed, beta, prof, fc_kind, scheduling)
    ric, ref = (_loop(c, params, obs, refs) for c in ctrls)
    _compare(ric, ref)
    assert np.max(np.abs(ref[0])) > 1e-2  # non-trivial controls


def _arm(N, profile, solver):
    from npgmv_jax.plants.arm import arm_model, arm_nominal

    ctrl = make_npgmv(arm_model(0.01), horizon=N, delay=1, beta=1, profile=profile, solver=solver)
    params = ctrl.make_params(
        arm_nominal(), Pc=error_weighting_static(100.0 * np.eye(2)), lam=0.1, Rf=1e-6
    )
    return ctrl, params


@pytest.mark.parametrize("profile", [None, [[1, 5], [4, 9]]])
def test_riccati_step_equals_dense_step_on_the_arm(profile):
    """Robot arm, N = 40 (the study's npgmv: Pc = 100, Λ = 0.1, F0 = 0), T_u = I and the study's
    profile: riccati = cholesky to 1e-9 relative to the largest entry (torques ~270 N m). Not
    1e-10: the dense reference itself is only that accurate here (cond(M) ~ 5e6 at N = 40 on the
    arm; measured 1.2e-10 relative on the moves, the controls agree to ~2e-11)."""
    rng = np.random.default_rng(5)
    (c_r, p), (c_d, _) = _arm(40, profile, "riccati"), _arm(40, profile, "cholesky")
    obs = jnp.asarray(rng.uniform(-0.3, 0.3, (STEPS, 2)))
    refs = jnp.broadcast_to(jnp.radians(jnp.asarray([30.0, -40.0])), (STEPS, c_r.preview_length, 2))
    ric, ref = _loop(c_r, p, obs, refs), _loop(c_d, p, obs, refs)
    _compare(ric, ref, tol=1e-9)
    assert _rel(ric[0], ref[0]) <= TOL  # the applied controls to 1e-10
    assert np.max(np.abs(ref[0])) > 10.0
    assert "Riccati" in c_r.solve_method and "Riccati" not in c_d.solve_method
    assert ("blocked" in c_r.solve_method) == (profile is not None)


def test_dense_fallback_for_a_connection_matrix_that_is_not_a_profile():
    """A ``T_u`` the recursion cannot read (``move_plan`` None) falls back to the dense form from
    the same per-step matrices: the solution equals the cholesky solver's (1e-12) and
    ``solve_method`` says so."""
    from npgmv_jax.riccati import move_plan

    ctrl, params = _arm(4, None, "riccati")
    T = np.kron(np.eye(5)[:, ::-1], np.eye(2))  # moves in reverse order: not a profile's
    assert move_plan(T, 2) is None
    spec = ctrl.spec
    import dataclasses

    spec_fb = dataclasses.replace(spec, T_u=T, T_identity=False)
    assert "dense fallback" in S.solve_method(spec_fb)
    spec_ch = dataclasses.replace(spec_fb, solver="cholesky")
    from npgmv_jax.control import step as step_mod

    state = ctrl.init(params)
    ref = jnp.broadcast_to(jnp.asarray([0.5, -0.5]), (ctrl.preview_length, 2))
    out_fb = jax.jit(lambda s: step_mod.step(spec_fb, params, s, jnp.zeros(2), ref))(state)
    out_ch = jax.jit(lambda s: step_mod.step(spec_ch, params, s, jnp.zeros(2), ref))(state)
    assert _rel(out_fb[0], out_ch[0]) <= 1e-12
    assert _rel(out_fb[2].ep_pred, out_ch[2].ep_pred) <= 1e-12


def test_riccati_refuses_what_it_cannot_solve():
    """``riccati`` needs a static symmetric PSD F0 (make_params names Fc); with limits every
    W1 = I solver runs the dense QP (the Riccati entry has the special form's QP data)."""
    ctrl, params = _arm(6, None, "riccati")
    with pytest.raises(ValueError, match="Fc"):
        ctrl.make_params(params.theta, Fc=control_weighting_static(np.array([[1.0, 2.0], [0, 1]])))
    from npgmv_jax.plants.arm import arm_model

    lim = make_limits(2, du_min=-1.0, du_max=1.0)
    c = make_npgmv(arm_model(0.01), horizon=6, delay=1, constraints=lim, solver="riccati")
    assert not S.uses_matrices(c.spec) and "QP" in c.solve_method


def test_auto_picks_per_the_rule():
    """``solver="auto"`` resolves to ``auto_solver``: special below ``RICCATI_MIN_N["batched"]``,
    riccati_lu from it on (T_u = I and blocked), special with limits at any N, newton for a
    nonlinear W1; ``batch=1`` uses the ``"single"`` threshold."""
    from helpers import tanh_saturation

    n_b, n_s = S.RICCATI_MIN_N["batched"], S.RICCATI_MIN_N["single"]
    assert 0 < n_b <= n_s
    lim = make_limits(M, du_min=-1.0, du_max=1.0)
    for N in sorted({max(n_b - 1, 0), n_b, n_s, n_s + 5}):
        for prof in (None, [[1, N + 1]]):
            c = make_npgmv(MODEL, horizon=N, delay=1, profile=prof)
            want = "riccati_lu" if N >= n_b else "special"
            assert c.solver == want, (N, prof, c.solver)
            assert S.auto_solver(N, T_u=c.T_u, m=M) == want
        assert make_npgmv(MODEL, horizon=N, delay=1, constraints=lim).solver == "special"
        c = make_npgmv(MODEL, horizon=N, delay=1, input_subsystem=tanh_saturation(M))
        assert c.solver == "newton"
        assert S.auto_solver(N, batch=1) == ("riccati_lu" if N >= n_s else "special")
    T_bad = np.kron(np.eye(n_b + 1)[:, ::-1], np.eye(M))
    assert S.auto_solver(n_b, T_u=T_bad, m=M) == "special"  # not a profile's: dense
