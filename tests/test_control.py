"""GPC and NPGMV controllers (docs/algorithm.md §6.1, §6.2): cross-implementation equivalences, optimality residuals,
batching, compilation, differentiation, dtypes and construction-time validation.

Closed loops run on the true plant built from the model itself (tests/helpers.py ``make_rollout``,
jitted once per controller at module level). References (least squares, ``Φ(V)``) are recomputed
here from an independent step-by-step prediction (tests/helpers.py ``reference_horizon``) at the
controller's ``x(t+k|t)``. Every assertion states its tolerance (float64 unless said otherwise).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    lag_tanh,
    make_rollout,
    random_theta,
    reference_horizon,
    sd_test_model,
    tanh_saturation,
    tree_allclose,
    tree_max_abs_diff,
)

from npgmv_jax.control import make_gpc, make_npgmv
from npgmv_jax.model import (
    Disturbance,
    SDMatrices,
    StateDependentModel,
    control_weighting_static,
    control_weighting_tf,
    error_weighting_tf,
)
from npgmv_jax.profiles import connection_matrix, first_sample_selector

N0, M, R, RM, NW0 = 3, 2, 2, 2, 1
N = 4
N1 = N + 1
T_SIM = 8
MODEL = sd_test_model(N0, M, R, RM, NW0)
PC = error_weighting_tf([[1.0, -0.5], [2.0, 0.4]], [[1.0, -0.7], [1.0, 0.3]], R)  # np = 2, stable
DIST = Disturbance(
    jnp.asarray([[0.8, 0.1], [0.0, 0.5]]),
    jnp.asarray(0.3 * np.eye(2)),
    jnp.asarray([[1.0, 0.0], [0.5, 1.0]]),
    jnp.asarray([[1.0, 0.2], [0.0, 1.0]]),
)
FC_DYN = control_weighting_tf([[0.3, -0.2], [0.5, 0.1]], [[1.0, -0.6], [1.0, 0.4]], M)


def _theta(seed, k, g=0.0, **kw):
    rng = np.random.default_rng(seed)
    return random_theta(
        rng, N0, M, R, RM, NW0, g=g, radius=0.9, through=0.5, meas_through=0.4 if k else 0.0, **kw
    )


def _inputs(seed, k, T=T_SIM, q=0.1, sigma=0.05):
    """Reference (T+k+N, r) piecewise constant, process and measurement noise, initial state."""
    rng = np.random.default_rng(100 + seed)
    ref = jnp.asarray(np.repeat(rng.standard_normal((T // 3 + 3, R)), 3, axis=0)[: T + k + N])
    return (
        jnp.asarray(0.3 * rng.standard_normal(N0)),
        ref,
        jnp.asarray(q * rng.standard_normal((T, NW0))),
        jnp.asarray(sigma * rng.standard_normal((T, RM))),
    )


def _yp_dt_impl(mats, dist, Pc, beta, x_tk, ref_h):
    sizes = (N0, dist.Ad.shape[0], Pc.Ap.shape[0], M)

    def ep_of(dU0):
        ep, _ = reference_horizon(
            [mats] * N1,
            dist,
            Pc,
            beta,
            x_tk,
            dU0.reshape(N1, M),
            ref_h,
            jnp.zeros((N1, R)),
            jnp.zeros((N1, N0)),
            sizes,
        )
        return ep.reshape(-1)

    zero = jnp.zeros(N1 * M)
    return jax.jacfwd(ep_of)(zero), ep_of(zero)


_yp_dt_jit = jax.jit(_yp_dt_impl, static_argnums=3)


def _yp_dt(theta, params, beta, x_tk, ref_h):
    """Independent ``Y_P`` (jacfwd of the pieces' simulation) and ``Dt`` for an LTI model."""
    YP, Dt = _yp_dt_jit(theta.mats, params.dist, params.Pc, beta, x_tk, ref_h)
    return np.asarray(YP), np.asarray(Dt)


# ---------------------------------------------------------------------------------------------
# GPC = least squares (53)
# ---------------------------------------------------------------------------------------------

GPC_CASES = [  # (beta, k, profile): profiles cover N + 1 = 5 samples
    (0, 0, None),
    (1, 1, ((1, 2), (3, 1))),
    (0, 2, ((2, 2), (1, 1))),
    (1, 3, ((1, 1), (4, 1))),
]
GPC = {c: make_gpc(MODEL, horizon=N, delay=c[1], beta=c[0], profile=c[2]) for c in GPC_CASES}
GPC_ROLLOUT = {c: make_rollout(ctrl) for c, ctrl in GPC.items()}


def _gpc_run(case, seed):
    beta, k, profile = case
    ctrl = GPC[case]
    theta = _theta(seed, k)
    lam = np.random.default_rng(seed).uniform(0.1, 1.0, (ctrl.nv, M))  # a weight per move/channel
    params = ctrl.make_params(theta, Pc=PC, lam=lam, dist=DIST, Rf=0.05**2, q_std=0.1)
    out = GPC_ROLLOUT[case](params, theta, *_inputs(seed, k))
    return ctrl, theta, params, out


@pytest.mark.parametrize("case", GPC_CASES, ids=lambda c: f"beta{c[0]}-k{c[1]}-{c[2]}")
def test_gpc_equals_least_squares(case):
    """At every step of a closed loop, ``V`` = ``lstsq([Y_P T_u; Λ] V + [Dt; 0])`` with ``Y_P``,
    ``Dt`` recomputed independently at the controller's ``x(t+k|t)`` (atol 1e-9 * max(1, |V|))."""
    beta, k, profile = case
    ctrl, theta, params, out = _gpc_run(case, seed=GPC_CASES.index(case))
    T = connection_matrix(profile, M, incremental=bool(beta), horizon=N)
    lam = np.asarray(params.lam).reshape(-1)
    _, ref, _, _ = _inputs(GPC_CASES.index(case), k)
    for t in range(T_SIM):
        YP, Dt = _yp_dt(theta, params, beta, out["x_tk"][t], ref[t + k : t + k + N1])
        A = np.vstack([YP @ T, np.diag(lam)])
        b = -np.concatenate([Dt, np.zeros(lam.size)])
        V_ls = np.linalg.lstsq(A, b, rcond=None)[0]
        V = np.asarray(out["V"][t])
        assert tree_allclose(V, V_ls, atol=1e-9 * max(1.0, np.max(np.abs(V_ls)))), (
            t,
            tree_max_abs_diff(V, V_ls),
        )
    assert np.max(np.abs(out["u"])) > 0.1  # non-trivial controls


# ---------------------------------------------------------------------------------------------
# NPGMV: Φ(V) = 0 (77),(80); special form (94) vs Newton; nonlinear W1
# ---------------------------------------------------------------------------------------------


def _fc_free_and_forced(Fc, xf, dU):
    """``F_N(ΔU)``: the control weighting simulated from its state ``xf`` on the sequence ``ΔU``."""
    Af, Bf, Cf, F0 = (np.asarray(a) for a in Fc)
    x, f = np.asarray(xf), []
    for v in dU:
        f.append(Cf @ x + F0 @ v)
        x = Af @ x + Bf @ v
    return (np.concatenate(f) if f else np.zeros(0)), x


def _phi_reference(ctrl, params, W1, out, ref, theta, t):
    """``Φ(V)`` at step ``t``, from the past controls ``u(0..t-1)`` (to rebuild the states of ``W1``
    and ``Fc``) and the independent ``Y_P``, ``Dt`` at the controller's ``x(t+k|t)``."""
    beta, k = ctrl.beta, ctrl.delay
    T = connection_matrix(ctrl.profile, M, incremental=bool(beta))
    S = first_sample_selector(ctrl.profile, M)
    u = np.asarray(out["u"])
    # states at time t from the past controls (plant at rest before t = 0)
    s_w, u_prev, u0_prev = W1.init(theta), np.zeros(M), np.zeros(M)
    v_past = []
    for j in range(t):
        u0_prev, s_w = W1.apply(theta, s_w, jnp.asarray(u[j]))
        v_past.append(u[j] - u_prev if beta else u[j])
        u_prev = u[j]
    nf = params.Fc.Af.shape[0]
    _, xf = _fc_free_and_forced(params.Fc, np.zeros(nf), v_past)
    YP, Dt = _yp_dt(theta, params, beta, out["x_tk"][t], ref[t + k : t + k + N1])
    lam2 = np.asarray(params.lam).reshape(-1) ** 2

    def phi(V):
        dU = (T @ V).reshape(N1, M)
        U = u_prev + np.cumsum(dU, axis=0) if beta else dU
        s, U0 = s_w, []
        for u_i in U:
            u0_i, s = W1.apply(theta, s, jnp.asarray(u_i))
            U0.append(np.asarray(u0_i))
        U0 = np.asarray(U0)
        dU0 = U0 - np.vstack([np.asarray(u0_prev)[None], U0[:-1]]) if beta else U0
        F, _ = _fc_free_and_forced(params.Fc, xf, dU)
        return T.T @ YP.T @ (Dt + YP @ dU0.reshape(-1)) + lam2 * (S @ dU0.reshape(-1)) + T.T @ F

    return phi


# one special-form controller (beta = 1, k = 1, the profile of GPC_CASES[1]) serves the Fc, GPC
# equality, vmap, compilation, float32 and gradient tests (one compiled rollout)
FC_CASE = dict(horizon=N, delay=1, beta=1, profile=GPC_CASES[1][2])
SPECIAL_FC = make_npgmv(MODEL, solver="special", **FC_CASE)
NEWTON_FC = make_npgmv(MODEL, solver="newton", **FC_CASE)
SPECIAL_FC_ROLLOUT = make_rollout(SPECIAL_FC)
NEWTON_FC_ROLLOUT = make_rollout(NEWTON_FC)
FC_ZERO = FC_DYN._replace(Cf=0 * FC_DYN.Cf, F0=0 * FC_DYN.F0)  # Fc = 0 with the same shapes


def test_npgmv_special_with_identity_w1_and_zero_fc_equals_gpc():
    """``W1 = I``, ``Fc = 0``: the NPGMV special form (LU) gives the GPC closed loop (Cholesky) of
    ``test_gpc_equals_least_squares``: ``u`` and ``V`` agree at every step (atol 1e-10)."""
    case = GPC_CASES[1]
    _, theta, params, out_gpc = _gpc_run(case, seed=1)
    p_npgmv = SPECIAL_FC.make_params(
        theta, Pc=PC, Fc=FC_ZERO, lam=params.lam, dist=DIST, Rf=0.05**2, q_std=0.1
    )
    out = SPECIAL_FC_ROLLOUT(p_npgmv, theta, *_inputs(1, case[1]))
    assert tree_allclose((out["u"], out["V"]), (out_gpc["u"], out_gpc["V"]), atol=1e-10), (
        tree_max_abs_diff(out["u"], out_gpc["u"])
    )


def test_special_form_with_dynamic_fc_solves_phi_and_equals_newton():
    """Dynamic ``Fc`` (``control_weighting_tf``): the special-form ``V`` solves ``Φ(V) = 0``
    recomputed independently (||Φ|| < 1e-9 at every step), and the Newton solver on the same problem
    gives the same closed loop (``u``, ``V`` atol 1e-8)."""
    theta = _theta(7, 1)
    params = SPECIAL_FC.make_params(
        theta, Pc=PC, Fc=FC_DYN, lam=0.3, dist=DIST, Rf=0.05**2, q_std=0.1
    )
    inputs = _inputs(7, 1)
    out = SPECIAL_FC_ROLLOUT(params, theta, *inputs)
    out_n = NEWTON_FC_ROLLOUT(params, theta, *inputs)
    from npgmv_jax.model import identity_input

    for t in range(T_SIM):
        phi = _phi_reference(SPECIAL_FC, params, identity_input(), out, inputs[1], theta, t)
        res = np.linalg.norm(phi(np.asarray(out["V"][t])))
        assert res < 1e-9, (t, res)
    assert np.max(np.asarray(out["residual"])) < 1e-9
    assert tree_allclose((out_n["u"], out_n["V"]), (out["u"], out["V"]), atol=1e-8), (
        tree_max_abs_diff(out_n["u"], out["u"])
    )
    # the dynamic Fc matters: without it the loop differs (> 1e-3)
    out0 = SPECIAL_FC_ROLLOUT(params._replace(Fc=FC_ZERO), theta, *inputs)
    assert tree_max_abs_diff(out0["u"], out["u"]) > 1e-3


CHOL_FC = make_npgmv(MODEL, solver="cholesky", **FC_CASE)
CHOL_FC_ROLLOUT = make_rollout(CHOL_FC)


def test_cholesky_solver_equals_special_form_with_static_symmetric_f0():
    """``solver="cholesky"`` with a static symmetric positive-definite ``F0`` gives the LU special
    form's closed loop (``u``, ``V`` atol 1e-10) and ``||Φ|| < 1e-9``; a non-symmetric or
    indefinite ``F0`` and a dynamic ``Fc`` are refused by ``make_params``, naming the field."""
    theta = _theta(5, 1)
    F0 = np.array([[0.4, 0.1], [0.1, 0.2]])
    Fc = control_weighting_static(F0)
    kw = dict(Pc=PC, lam=0.3, dist=DIST, Rf=0.05**2, q_std=0.1)
    p_lu = SPECIAL_FC.make_params(theta, Fc=Fc, **kw)
    p_ch = CHOL_FC.make_params(theta, Fc=Fc, **kw)
    inputs = _inputs(5, 1)
    out_lu = SPECIAL_FC_ROLLOUT(p_lu, theta, *inputs)
    out_ch = CHOL_FC_ROLLOUT(p_ch, theta, *inputs)
    assert tree_allclose((out_ch["u"], out_ch["V"]), (out_lu["u"], out_lu["V"]), atol=1e-10), (
        tree_max_abs_diff(out_ch["u"], out_lu["u"])
    )
    assert np.max(np.asarray(out_ch["residual"])) < 1e-9
    # F0 matters (so the equality is not vacuous)
    out0 = CHOL_FC_ROLLOUT(
        p_ch._replace(Fc=FC_ZERO._replace(Af=Fc.Af, Bf=Fc.Bf, Cf=Fc.Cf)), theta, *inputs
    )
    assert tree_max_abs_diff(out0["u"], out_ch["u"]) > 1e-4
    with pytest.raises(ValueError, match=r"Fc.F0: solver 'cholesky' needs a symmetric"):
        CHOL_FC.make_params(
            theta, Fc=control_weighting_static(np.array([[0.4, 0.1], [0.0, 0.2]])), **kw
        )
    with pytest.raises(ValueError, match=r"Fc.F0: solver 'cholesky' needs a symmetric"):
        CHOL_FC.make_params(theta, Fc=control_weighting_static(np.diag([0.4, -0.2])), **kw)
    with pytest.raises(ValueError, match=r"Fc: solver 'cholesky' needs a static Fc"):
        CHOL_FC.make_params(theta, Fc=FC_DYN, **kw)
    with pytest.raises(ValueError, match=r"solver: 'cholesky' needs W1 = I"):
        make_npgmv(MODEL, solver="cholesky", input_subsystem=tanh_saturation(M), **FC_CASE)


W1_CASES = {  # name: (input subsystem, beta, k)
    "tanh": (tanh_saturation(M), 0, 2),
    "lag_tanh": (lag_tanh(M), 1, 1),
}
W1_CTRL = {
    name: make_npgmv(
        MODEL, horizon=N, delay=k, beta=beta, input_subsystem=W1, profile=[[1, 3], [2, 1]]
    )
    for name, (W1, beta, k) in W1_CASES.items()
}
W1_ROLLOUT = {name: make_rollout(c) for name, c in W1_CTRL.items()}


@pytest.mark.parametrize("name", list(W1_CASES))
def test_newton_with_nonlinear_w1_drives_residual_to_zero(name):
    """Nonlinear ``W1`` (static ``umax tanh(u/umax)``; first-order lag then tanh): Newton drives
    ``diag.residual`` below 1e-10 at every step, the saturation is used (``|u - umax tanh(u/umax)|``
    > 0.1 somewhere, |u| up to about 2.4 for umax = 2), and the independently recomputed
    ``||Φ(V)||`` is below 1e-9."""
    W1, beta, k = W1_CASES[name]
    ctrl = W1_CTRL[name]
    assert ctrl.solver == "newton"
    theta = _theta(11, k, umax=2.0, a=0.4)
    params = ctrl.make_params(theta, Pc=PC, Fc=FC_DYN, lam=0.2, dist=DIST, Rf=0.05**2, q_std=0.1)
    inputs = _inputs(11, k)
    out = W1_ROLLOUT[name](params, theta, *inputs)
    res = np.asarray(out["residual"])
    assert np.all(np.isfinite(res)) and np.max(res) < 1e-10, res
    u = np.asarray(out["u"])
    assert np.max(np.abs(u - 2.0 * np.tanh(u / 2.0))) > 1e-1
    for t in (0, T_SIM // 2, T_SIM - 1):
        phi = _phi_reference(ctrl, params, W1, out, inputs[1], theta, t)
        r_ind = np.linalg.norm(phi(np.asarray(out["V"][t])))
        assert r_ind < 1e-9, (t, r_ind)


def test_newton_deep_saturation_converges_when_a_root_exists():
    """Static tanh ``W1`` with ``umax = 1.5`` and a reference 1.5 times larger: at ``t = 1`` a
    damped (backtracking) Newton from the controller's own warm start finds ``Φ(V) = 0``
    (||Φ|| < 1e-12, |V| < 5), so the engine's Newton should too (residual < 1e-10). Before the
    engine's Newton was damped, the full step diverged (||Φ|| 54 -> 334 over 8 iterations) and
    the loop applied |u| ~ 140."""
    W1, beta, k = W1_CASES["tanh"]
    ctrl = W1_CTRL["tanh"]
    theta = _theta(11, k, umax=1.5, a=0.4)
    params = ctrl.make_params(theta, Pc=PC, Fc=FC_DYN, lam=0.2, dist=DIST, Rf=0.05**2, q_std=0.1)
    inputs = _inputs(11, k)
    inputs = (inputs[0], 1.5 * inputs[1], *inputs[2:])
    out = W1_ROLLOUT["tanh"](params, theta, *inputs)
    # a root exists: damped Newton (central-difference Jacobian) from the engine's warm start
    phi = _phi_reference(ctrl, params, W1, out, inputs[1], theta, 1)
    full = (ctrl.T_u @ np.asarray(out["V"][0])).reshape(N1, M)
    V = ctrl.S @ np.concatenate([full[1:], full[-1:]]).reshape(-1)
    eye = np.eye(V.size)
    for _ in range(40):
        f = phi(V)
        J = np.stack([(phi(V + 1e-7 * e) - phi(V - 1e-7 * e)) / 2e-7 for e in eye], axis=1)
        step, a = np.linalg.solve(J, f), 1.0
        while np.linalg.norm(phi(V - a * step)) > (1 - 1e-4 * a) * np.linalg.norm(f) and a > 1e-6:
            a /= 2
        V = V - a * step
    assert np.linalg.norm(phi(V)) < 1e-12 and np.max(np.abs(V)) < 5.0
    assert np.max(np.asarray(out["residual"])) < 1e-10, np.asarray(out["residual"])


# ---------------------------------------------------------------------------------------------
# Batching (brax style), compilation, autodiff, float32
# ---------------------------------------------------------------------------------------------

VM_CTRL = SPECIAL_FC
_vm_single = SPECIAL_FC_ROLLOUT


def _vm_params(theta, dtype=None):
    return VM_CTRL.make_params(
        theta, Pc=PC, Fc=FC_DYN, lam=0.3, dist=DIST, Rf=0.05**2, q_std=0.1, dtype=dtype
    )


def _batched_rollout(params, theta_true, *inputs):
    def one(params, theta_true):
        return _vm_single(params, theta_true, *inputs)

    axes = params._replace(**{f: None for f in params._fields if f != "theta"})
    return jax.vmap(one, in_axes=(axes._replace(theta=0), 0))(params, theta_true)


_vm_batched = jax.jit(_batched_rollout)


def _row(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


def test_vmap_over_parameter_samples_equals_loop():
    """``vmap`` of the closed-loop step over 8 different ``theta`` (nonlinear model, perturbed
    matrices) = a Python loop of the single-sample rollout (atol 1e-12); identical samples give
    identical outputs (atol 0), different samples differ (pairwise > 1e-6)."""
    thetas = [_theta(20 + i, 1, g=0.2 + 0.05 * i) for i in range(8)]
    inputs = _inputs(20, 1)
    base = _vm_params(thetas[0])
    batched_theta = _stack(thetas)
    params_b = base._replace(theta=batched_theta)
    out_b = _vm_batched(params_b, batched_theta, *inputs)
    for i, th in enumerate(thetas):
        out_i = _vm_single(base._replace(theta=th), th, *inputs)
        assert tree_allclose(_row(out_b, i), out_i, atol=1e-12), i
    u = np.asarray(out_b["u"])
    for i in range(8):
        for j in range(i):
            assert np.max(np.abs(u[i] - u[j])) > 1e-6, (i, j)
    same = _stack([thetas[3]] * 8)
    out_s = _vm_batched(base._replace(theta=same), same, *inputs)
    for i in range(1, 8):
        assert tree_allclose(_row(out_s, i), _row(out_s, 0), atol=0.0), i


_TRACES = []


def _counted_step(params, state, obs, r_prev):
    _TRACES.append(1)  # runs once per trace only
    return VM_CTRL.step(params, state, obs, r_prev)


COUNTED_STEP = jax.jit(_counted_step)


def _count_compiles(fn, *args):
    """``(fn(*args), number of backend compilations during the call)``."""
    events = []

    def listener(event, duration, **kw):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        out = jax.block_until_ready(fn(*args))
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    return out, len(events)


def _step_loop(params, dtype, steps):
    state = VM_CTRL.init(params)
    rng = np.random.default_rng(5)
    obs = [jnp.asarray(rng.standard_normal(RM), dtype) for _ in range(steps)]
    r_prev = jnp.asarray(rng.standard_normal((1 + N1, R)), dtype)
    outs, compiles = [], []
    for t in range(steps):
        (u, state, diag), n = _count_compiles(COUNTED_STEP, params, state, obs[t], r_prev)
        outs.append((u, diag))
        compiles.append(n)
    return state, outs, compiles


def test_second_call_of_jitted_step_does_not_recompile():
    """The jitted step traces and compiles once; later calls (new observations, the state it
    returned) neither retrace (trace counter) nor compile (jax.monitoring compile events)."""
    params = _vm_params(_theta(30, 1, g=0.2))
    n0 = len(_TRACES)
    _, _, compiles = _step_loop(params, jnp.float64, 4)
    assert len(_TRACES) - n0 <= 1  # 0 if an earlier test already traced this signature
    assert compiles[1:] == [0, 0, 0], compiles


def test_float32_params_run():
    """float32 params (``make_params(dtype=float32)``): the step runs, keeps every state leaf in
    float32 (no retrace after the first call, which would signal a dtype promotion) and gives
    finite outputs; u agrees with float64 to 1e-3 (float32 round-off)."""
    theta = _theta(31, 1, g=0.2)
    p32 = _vm_params(theta, dtype=jnp.float32)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(p32))
    n0 = len(_TRACES)
    state, outs, compiles = _step_loop(p32, jnp.float32, 5)
    assert len(_TRACES) - n0 <= 1 and compiles[1:] == [0] * 4, compiles
    for leaf in jax.tree_util.tree_leaves(state):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert leaf.dtype == jnp.float32, leaf.dtype
    for u, diag in outs:
        assert u.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(u)))
        assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(diag))
    _, outs64, _ = _step_loop(_vm_params(theta), jnp.float64, 5)
    u32 = np.asarray([np.asarray(u) for u, _ in outs], float)
    u64 = np.asarray([np.asarray(u) for u, _ in outs64])
    assert np.max(np.abs(u32 - u64)) < 1e-3 * max(1.0, np.max(np.abs(u64)))


def _loss(lam, Ep, params, inputs):
    """Tracking cost of a closed-loop rollout (lax.scan of the step) as a function of lam and Ep."""
    params = params._replace(lam=lam, Pc=params.Pc._replace(Ep=Ep))
    out = _vm_single(params, params.theta, *inputs)
    ref = inputs[1][VM_CTRL.delay : VM_CTRL.delay + T_SIM]
    return jnp.mean((ref - out["y"]) ** 2) + 0.01 * jnp.mean(out["u"] ** 2)


_loss_jit = _loss  # the rollout inside is jitted already (shared compilation)
_grad_jit = jax.jit(jax.grad(_loss, argnums=(0, 1)))


def test_rollout_gradient_matches_finite_differences():
    """``jax.grad`` of a closed-loop cost w.r.t. ``lam`` (nv, m) and ``Pc.Ep`` (re, r) through the
    ``lax.scan`` rollout (Kalman filter, prediction, LU solve) = central finite differences along
    random directions (relative 1e-5, h = 1e-5)."""
    theta = _theta(40, 1, g=0.2)
    inputs = _inputs(40, 1, q=0.05, sigma=0.02)
    p = _vm_params(theta)
    lam, Ep = p.lam, p.Pc.Ep
    g_lam, g_Ep = _grad_jit(lam, Ep, p, inputs)
    assert np.all(np.isfinite(np.asarray(g_lam))) and np.all(np.isfinite(np.asarray(g_Ep)))
    rng = np.random.default_rng(41)
    h = 1e-5
    for which in ("lam", "Ep", "both"):
        d_lam = jnp.asarray(rng.standard_normal(lam.shape)) if which != "Ep" else 0 * lam
        d_Ep = jnp.asarray(rng.standard_normal(Ep.shape)) if which != "lam" else 0 * Ep
        ad = float(jnp.sum(g_lam * d_lam) + jnp.sum(g_Ep * d_Ep))
        fd = float(
            _loss_jit(lam + h * d_lam, Ep + h * d_Ep, p, inputs)
            - _loss_jit(lam - h * d_lam, Ep - h * d_Ep, p, inputs)
        ) / (2 * h)
        assert abs(ad) > 1e-6, which
        assert abs(ad - fd) <= 1e-5 * abs(fd), (which, ad, fd)


# ---------------------------------------------------------------------------------------------
# Construction-time validation
# ---------------------------------------------------------------------------------------------


def test_params_validation_errors():
    """``make_params`` raises ``ValueError`` naming the field, the value and what was expected."""
    ctrl = make_npgmv(MODEL, horizon=N, delay=1, beta=1)
    theta = _theta(50, 1)
    good = dict(Pc=PC, dist=DIST, Rf=1e-2, lam=0.1)
    ctrl.make_params(theta, **good)  # valid
    bad_Ep = PC._replace(Ep=jnp.ones((2, 3)))  # e.g. Ep built for r = 3
    with pytest.raises(ValueError, match=r"Pc.Ep: expected shape \(2, 2\), got \(2, 3\)"):
        ctrl.make_params(theta, **{**good, "Pc": bad_Ep})
    with pytest.raises(ValueError, match=r"Pc.Bp: expected shape \(2, 2\), got \(2, 1\)"):
        ctrl.make_params(theta, **{**good, "Pc": PC._replace(Bp=jnp.ones((2, 1)))})
    with pytest.raises(ValueError, match=r"Fc.F0: expected shape \(2, 2\), got \(1, 1\)"):
        ctrl.make_params(
            theta, **good, Fc=control_weighting_static(np.eye(2))._replace(F0=jnp.eye(1))
        )
    with pytest.raises(ValueError, match=r"Fc.Bf: expected shape \(0, 2\), got \(0, 1\)"):
        ctrl.make_params(theta, **good, Fc=control_weighting_static(np.eye(1)))
    with pytest.raises(ValueError, match=r"dist.Cdm: expected shape \(2, 2\), got \(3, 2\)"):
        ctrl.make_params(theta, **{**good, "dist": DIST._replace(Cdm=jnp.ones((3, 2)))})
    with pytest.raises(
        ValueError,
        match=r"lam: expected a scalar, \(5,\) or \(5, 2\), got shape "
        r"\(3,\)",
    ):
        ctrl.make_params(theta, **{**good, "lam": np.ones(3)})
    with pytest.raises(ValueError, match=r"Rf: expected shape \(2, 2\), got \(3, 3\)"):
        ctrl.make_params(theta, **{**good, "Rf": np.eye(3)})
    with pytest.raises(ValueError, match=r"Rf: expected a symmetric positive-definite covariance"):
        ctrl.make_params(theta, **{**good, "Rf": 0.0})
    with pytest.raises(ValueError, match=r"Rf: expected a symmetric positive-definite covariance"):
        ctrl.make_params(theta, **{**good, "Rf": np.array([[1.0, 2.0], [2.0, 1.0]])})
    with pytest.raises(ValueError, match=r"Rf: expected a symmetric positive-definite covariance"):
        ctrl.make_params(theta, **{**good, "Rf": np.array([[1.0, 0.5], [0.0, 1.0]])})
    with pytest.raises(ValueError, match=r"lam: expected finite values"):
        ctrl.make_params(theta, **{**good, "lam": np.inf})
    with pytest.raises(ValueError, match=r"Pc.Ep: expected finite values"):
        ctrl.make_params(theta, **{**good, "Pc": PC._replace(Ep=jnp.full((2, 2), jnp.nan))})
    with pytest.raises(ValueError, match=r"Fc.Cf: expected finite values"):
        ctrl.make_params(theta, **good, Fc=FC_DYN._replace(Cf=FC_DYN.Cf.at[0, 0].set(jnp.inf)))
    with pytest.raises(ValueError, match=r"Rf: expected finite values"):
        ctrl.make_params(theta, **{**good, "Rf": np.nan})
    # the model's matrices must have the declared sizes
    bad_theta = theta._replace(mats=theta.mats._replace(B0=jnp.ones((N0, 3))))
    with pytest.raises(
        ValueError,
        match=r"model.matrices\(\).B0: expected shape \(3, 2\), got "
        r"\(3, 3\)",
    ):
        ctrl.make_params(bad_theta, **good)
    # solver 'gpc' needs Fc = 0
    with pytest.raises(ValueError, match=r"Fc: solver 'gpc' needs Fc = 0"):
        make_gpc(MODEL, horizon=N, delay=1).make_params(theta, **good, Fc=FC_DYN)


def test_delay_zero_with_measurement_through_term_rejected():
    """``k = 0`` with ``E0m != 0`` is an algebraic loop: rejected with a clear message; accepted
    with ``E0m = 0`` or with the ``state`` estimator."""
    theta = _theta(51, 1)
    assert np.any(np.asarray(theta.mats.E0m) != 0)
    ctrl = make_npgmv(MODEL, horizon=N, delay=0, beta=0)
    with pytest.raises(
        ValueError,
        match=r"delay: k = 0 with a measurement through term E0m != 0 "
        r"creates an algebraic loop; expected k >= 1 or E0m = 0",
    ):
        ctrl.make_params(theta)
    ctrl.make_params(_theta(51, 0))
    make_npgmv(MODEL, horizon=N, delay=0, beta=0, estimator="state").make_params(theta)


def test_factory_validation_errors():
    """``make_npgmv`` rejects bad static options with messages naming the field and value."""
    ok = dict(horizon=N, delay=1, beta=1)
    cases = [
        (dict(profile=[[1, 3], [1, 1]]), r"profile: covers 4 samples, expected N \+ 1 = 5"),
        (dict(profile=[[1, 0], [5, 1]]), r"profile\[0\].repetitions: expected int >= 1, got 0"),
        (dict(beta=2), r"beta: expected 0 or 1, got 2"),
        (dict(beta=True), r"beta: expected 0 or 1, got True"),
        (dict(horizon=-1), r"horizon: expected int >= 0, got -1"),
        (dict(horizon=2.0), r"horizon: expected int >= 0, got 2.0"),
        (dict(delay=-1), r"delay: expected int >= 0, got -1"),
        (
            dict(scheduling="frozn"),
            r"scheduling: expected 'frozen', 'previous' or \('iterate', n\), got 'frozn'",
        ),
        (dict(scheduling=("iterate", 0)), r"scheduling.iterate: expected int >= 1, got 0"),
        (dict(scheduling={"iterate": 1.5}), r"scheduling.iterate: expected int >= 1, got 1.5"),
        (dict(scheduling=("repeat", 2)), r"scheduling: expected .*got \('repeat', 2\)"),
        (
            dict(estimator="ekf"),
            r"estimator: expected one of \('kalman', 'kalman_full', 'state'\), "
            r"got 'ekf'",
        ),
        (dict(solver="qr"), r"solver: expected one of .*got 'qr'"),
        (dict(newton_iters=0), r"newton_iters: expected int >= 1, got 0"),
        (
            dict(input_subsystem=lambda u: u),
            r"input_subsystem: expected an InputSubsystem, got "
            r"function",
        ),
        (
            dict(input_subsystem=tanh_saturation(M), solver="special"),
            r"solver: 'special' needs W1 = I; use 'newton' for a nonlinear W1",
        ),
        (
            dict(input_subsystem=tanh_saturation(M), constraints=object()),
            r"constraints: the constrained QP needs W1 = I",
        ),
    ]
    for kw, msg in cases:
        with pytest.raises(ValueError, match=msg):
            make_npgmv(MODEL, **{**ok, **kw})
    with pytest.raises(ValueError, match=r"model: expected a StateDependentModel, got dict"):
        make_npgmv({}, horizon=N)
    # valid alternatives are accepted
    for sched in ("frozen", ("iterate", 2), {"iterate": 1}):
        make_npgmv(MODEL, **ok, scheduling=sched)
    with pytest.raises(ValueError, match=r"model.m: expected int >= 1, got 0"):
        StateDependentModel(n0=1, m=0, r=1, rm=1, nw0=0, matrices=lambda *a: SDMatrices(*a))
