"""PID-derived weightings (docs/algorithm.md §9): the exact Smith-predictor identity, constructor validation,
families, the relative-degree transform and the arm.

The identity tests write the closed loop directly (a ``lax.scan`` of the delayed LTI plant and
``ctrl.step``) and compare it with an independent delay-free PID loop written from the PID
recursion itself (integral sum, filtered backward difference), solving the algebraic loop of the
through term explicitly. Nothing on the reference side uses ``tuning.pid`` or the engine.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose

from npgmv_jax import make_npgmv, pid_tf, tf_to_ss
from npgmv_jax.baselines import make_pid
from npgmv_jax.closed_loop import ClosedLoop, sim_params
from npgmv_jax.model import SDMatrices
from npgmv_jax.plants.arm import arm_model, arm_nominal, arm_plant
from npgmv_jax.plants.examples import (
    mimo_through_term_model,
    mimo_through_term_nominal,
    siso_through_term_model,
    siso_through_term_nominal,
)
from npgmv_jax.transforms import expose_through_term, relative_degree
from tuning.pid import (
    PIDGains,
    apply_weights,
    nominal_through_term,
    pid_error_weighting,
    pid_family,
    pid_gains,
    pid_grid,
    pid_random,
    pid_weights,
)

TS = 0.1
T_STEPS = 40
ID_TOL = 1e-10  # identity tolerance, relative to the peak of the compared signal

SISO_GAINS = dict(kp=0.8, ki=0.5, kd=0.05, tf=0.02)
MIMO_GAINS = dict(kp=[0.6, 0.9], ki=[0.4, 0.3], kd=[0.03, 0.06], tf=[0.0, 0.05])


def _case(plant: str):
    if plant == "siso":
        return siso_through_term_model(), siso_through_term_nominal(), SISO_GAINS
    return mimo_through_term_model(), mimo_through_term_nominal(), MIMO_GAINS


def _reference(r_dim: int, k: int, T: int) -> np.ndarray:
    """Zero for t < k (zero error at start-up), then steps and a slow sinusoid per channel."""
    t = np.arange(T + k + 1)
    cols = []
    for j in range(r_dim):
        rj = (1.0 + 0.5 * j) * (t >= k + 2 + 3 * j) + 0.3 * np.sin(0.2 * (t - k) + j) * (t >= k)
        cols.append(np.where(t >= k, rj, 0.0))
    return np.stack(cols, axis=1)


# ---------------------------------------------------------------------------------------------
# Independent delay-free PID loop (the reference)
# ---------------------------------------------------------------------------------------------


def pid_delay_free(mats: SDMatrices, gains: dict, Ts: float, r: np.ndarray):
    """``u_PID, y_PID`` of the PID ``K`` on the delay-free plant ``W'`` driven by ``r`` (T, r).

    ``u = kp e + ki I + kd D`` with ``I(t) = I(t-1) + Ts e(t)``,
    ``D(t) = (tf D(t-1) + e(t) - e(t-1)) / (Ts + tf)`` (zero initial state, ``e(-1) = 0``), and
    ``e = r - C0 x - E0 u`` solved jointly with ``u`` (the through term).
    """
    A, B, C, E = (np.asarray(getattr(mats, f), float) for f in ("A0", "B0", "C0", "E0"))
    m = B.shape[1]
    kp, ki, kd, tf = (
        np.broadcast_to(np.asarray(gains.get(f, 0.0), float), (m,))
        for f in ("kp", "ki", "kd", "tf")
    )
    G = np.diag(kp + ki * Ts + kd / (Ts + tf))  # u = a + G e(t)
    x = np.zeros(A.shape[0])
    integ, dprev, eprev = np.zeros(m), np.zeros(m), np.zeros(m)
    us, ys = [], []
    for rt in r:
        a = kp * 0.0 + ki * integ + kd * (tf * dprev - eprev) / (Ts + tf)
        # e = rt - C x - E (a + G e)  ->  (I + E G) e = rt - C x - E a
        e = np.linalg.solve(np.eye(m) + E @ G, rt - C @ x - E @ a)
        u = a + G @ e
        y = C @ x + E @ u
        integ = integ + Ts * e
        dprev = (tf * dprev + e - eprev) / (Ts + tf)
        eprev = e
        x = A @ x + B @ u
        us.append(u)
        ys.append(y)
    return np.array(us), np.array(ys)


# ---------------------------------------------------------------------------------------------
# NPGMV loop on the delayed plant (state feedback, perfect model)
# ---------------------------------------------------------------------------------------------


@functools.cache
def _npgmv_loop(plant: str, k: int, beta: int, T: int, horizon: int = 0):
    """A jitted rollout ``(params, r_full (T+k+N+1, r)) -> (u (T, m), y (T, r))`` of the delayed
    LTI plant ``x0+ = A0 x0 + B0 u(t-k)``, ``y = C0 x0 + E0 u(t-k)`` under NPGMV with
    ``estimator="state"``."""
    model = _case(plant)[0]
    ctrl = make_npgmv(model, horizon=horizon, delay=k, beta=beta, estimator="state")
    L = ctrl.preview_length

    def run(params, r_full):
        M = params.theta
        m = M.B0.shape[1]
        dt = M.A0.dtype

        def body(c, t):
            x, buf, cs = c
            u, cs, _ = ctrl.step(params, cs, x, jax.lax.dynamic_slice_in_dim(r_full, t, L))
            u_del = buf[0] if k else u
            y = M.C0 @ x + M.E0 @ u_del
            x = M.A0 @ x + M.B0 @ u_del
            buf = jnp.concatenate([buf[1:], u[None]], axis=0) if k else buf
            return (x, buf, cs), (u, y)

        c0 = (jnp.zeros(M.A0.shape[0], dt), jnp.zeros((k, m), dt), ctrl.init(params))
        _, (u, y) = jax.lax.scan(body, c0, jnp.arange(T))
        return u, y

    return ctrl, jax.jit(run)


def _run_identity(plant, k, beta, form, control="fc"):
    model, theta, gains = _case(plant)
    m = model.m
    E0 = nominal_through_term(model, theta)
    w = pid_weights(pid_gains(**gains, m=m), Ts=TS, E0=E0, beta=beta, form=form, control=control)
    ctrl, run = _npgmv_loop(plant, k, beta, T_STEPS)
    params = apply_weights(ctrl.make_params(theta), w)
    r_full = _reference(model.r, k, T_STEPS)
    u, y = (np.asarray(a) for a in run(params, jnp.asarray(r_full)))
    u_pid, y_pid = pid_delay_free(theta, gains, TS, r_full[k : k + T_STEPS])
    return u, y, u_pid, y_pid


def _rel_err(a, b):
    return float(np.max(np.abs(a - b)) / max(1.0, np.max(np.abs(b))))


@pytest.mark.parametrize("plant", ["siso", "mimo"])
@pytest.mark.parametrize("k", [0, 1, 3])
@pytest.mark.parametrize("beta,form", [(0, None), (1, "velocity"), (1, "absolute")])
def test_smith_predictor_identity(plant, k, beta, form):
    """u_NPGMV(t) = u_PID(t) and y_NPGMV(t+k) = y_PID(t) to ID_TOL (docs/algorithm.md §9, exact test)."""
    u, y, u_pid, y_pid = _run_identity(plant, k, beta, form)
    assert np.max(np.abs(u_pid)) > 0.1  # the loop is excited
    assert _rel_err(u, u_pid) < ID_TOL
    assert _rel_err(y[k:], y_pid[: T_STEPS - k]) < ID_TOL
    assert k == 0 or np.max(np.abs(y[:k])) == 0.0  # plant at rest for t < k


@pytest.mark.parametrize("beta,form", [(0, None), (1, "velocity")])
def test_lambda_form_equals_fc_form_siso(beta, form):
    """SISO with Ep E0 > 0: Lambda^2 = F0 (Fc = 0) is the same N = 0 law as Fc = F0."""
    u, _, u_pid, _ = _run_identity("siso", 1, beta, form, control="lambda")
    assert _rel_err(u, u_pid) < ID_TOL


def test_error_weighting_matches_pid_tf():
    """The fixed-size realisation of K has the impulse response of pid_tf + tf_to_ss (1e-12)."""
    Ts = 0.05
    for kp, ki, kd, tf in [(1.0, 0.7, 0.2, 0.03), (2.0, 0.0, 0.3, 0.0), (0.5, 1.5, 0.0, 0.0)]:
        g = pid_gains(kp, ki, kd, tf, m=1)
        ref = tf_to_ss(*pid_tf(kp, ki, kd, Ts, tf))
        for form in ("absolute", "velocity"):
            Pc = pid_error_weighting(g, Ts, form=form)
            h_ref = _impulse(ref, 30)
            if form == "velocity":
                h_ref = h_ref - np.concatenate([[0.0], h_ref[:-1]])
            h = _impulse(tuple(np.asarray(M) for M in Pc), 30)
            np.testing.assert_allclose(h, h_ref, rtol=0, atol=1e-12)


def _impulse(ss, n):
    A, B, C, D = ss
    x = np.zeros(A.shape[0])
    out = []
    for t in range(n):
        e = 1.0 if t == 0 else 0.0
        out.append((C @ x)[0] + D[0, 0] * e)
        x = A @ x + B[:, 0] * e
    return np.array(out)


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------


def test_validation_errors():
    g2 = pid_gains(1.0, 0.1, 0.0, m=2)
    with pytest.raises(ValueError, match="dim ep = r = m"):
        pid_weights(g2, Ts=TS, E0=np.ones((3, 2)), beta=0)
    with pytest.raises(ValueError, match="Y0 = -Ep E0 must be invertible"):
        pid_weights(g2, Ts=TS, E0=np.zeros((2, 2)), beta=0)
    with pytest.raises(ValueError, match="Y0 = -Ep E0 must be invertible"):
        pid_weights(g2, Ts=TS, E0=np.array([[1.0, 2.0], [0.5, 1.0]]), beta=1)
    # det(I + Ep E0) = 0: Ep = kp + ki Ts = 1.01, E0 = -1/1.01
    g1 = pid_gains(1.0, 0.1, m=1)
    with pytest.raises(ValueError, match=r"det\(I \+ Ep E0\)"):
        pid_weights(g1, Ts=TS, E0=[[-1.0 / 1.01]], beta=0)
    with pytest.raises(ValueError, match="form"):
        pid_weights(g1, Ts=TS, E0=[[0.4]], beta=0, form="velocity")
    with pytest.raises(ValueError, match="control"):
        pid_weights(g1, Ts=TS, E0=[[0.4]], beta=1, form="absolute", control="lambda")
    with pytest.raises(ValueError, match="Ts"):
        pid_weights(g1, Ts=0.0, E0=[[0.4]], beta=0)
    with pytest.raises(ValueError, match="pid.tf"):
        pid_gains(1.0, tf=-1.0, m=1)
    with pytest.raises(ValueError, match=r"pid family\[1\]"):  # Ep = -2.5: 1 + Ep E0 = 0
        pid_family([(1.0, 0.1), (-2.51, 0.1)], Ts=TS, E0=[[0.4]], beta=0)


def test_horizon_scaling_and_family_shapes():
    """N > 0 start: Pc scaled by 1/sqrt(N+1), Fc kept; a family stacks with a leading axis."""
    E0 = np.asarray(mimo_through_term_nominal().E0)
    g = pid_gains(**MIMO_GAINS, m=2)
    w0 = pid_weights(g, Ts=TS, E0=E0, beta=1)
    w4 = pid_weights(g, Ts=TS, E0=E0, beta=1, horizon=4, nv=3)
    np.testing.assert_allclose(w4.Pc.Ep, w0.Pc.Ep / np.sqrt(5.0), rtol=1e-14)
    np.testing.assert_allclose(w4.Fc.F0, w0.Fc.F0, rtol=0)
    assert w4.lam.shape == (3, 2)
    fam = pid_family(pid_grid(2, kp=[0.5, 1.0], ki=[0.0, 0.2], kd=[0.05]), Ts=TS, E0=E0, beta=0)
    assert fam.Pc.Ap.shape[0] == 4 and fam.Fc.F0.shape == (4, 2, 2)
    rnd = pid_random(0, 5, 2, kp=(0.3, 1.0), ki=(0.1, 0.5), kd=0.0)
    assert np.all((rnd.kp >= 0.3) & (rnd.kp <= 1.0)) and rnd.kp.shape == (5, 2)
    np.testing.assert_array_equal(
        pid_random(0, 5, 2, kp=(0.3, 1.0)).kp, pid_random(0, 5, 2, kp=(0.3, 1.0)).kp
    )
    famr = pid_family(rnd, Ts=TS, E0=E0, beta=1, form="absolute")
    assert famr.Fc.Af.shape == (5, 2, 2)


def test_family_vmap_equals_loop():
    """vmap over a stacked family = one run per candidate = each candidate's delay-free PID."""
    model, theta, _ = _case("siso")
    cands = [
        PIDGains(0.5, 0.3, 0.02, 0.01),
        PIDGains(1.0, 0.6, 0.0, 0.01),
        PIDGains(0.7, 0.1, 0.05, 0.01),
    ]
    fam = pid_family(cands, Ts=TS, E0=nominal_through_term(model, theta), beta=1)
    k = 1
    ctrl, run = _npgmv_loop("siso", k, 1, T_STEPS)
    params = ctrl.make_params(theta)
    r_full = jnp.asarray(_reference(1, k, T_STEPS))
    ub, _ = jax.vmap(lambda w: run(apply_weights(params, w), r_full))(fam)
    for i, c in enumerate(cands):
        u_pid, _ = pid_delay_free(theta, c._asdict(), TS, np.asarray(r_full)[k : k + T_STEPS])
        assert _rel_err(np.asarray(ub[i]), u_pid) < ID_TOL


# ---------------------------------------------------------------------------------------------
# Relative-degree transform
# ---------------------------------------------------------------------------------------------


def test_relative_degree_and_transform_lti():
    """On an LTI plant of relative degree 2 the transformed model (d = 2) reproduces y exactly
    with the state lagged by 2 samples and delay k + 2; d = 3 is refused."""
    rng = np.random.default_rng(3)
    A = np.diag([0.9, 0.5, -0.3]) + np.diag([1.0, 1.0], 1)
    B = np.array([[0.0], [1.0], [0.0]])
    C = np.array([[1.0, 0.0, 0.0]])
    mats = SDMatrices(
        *(
            jnp.asarray(M)
            for M in (A, B, C, np.zeros((1, 1)), C, np.zeros((1, 1)), np.zeros((3, 1)))
        )
    )
    assert relative_degree(mats) == 2
    assert relative_degree(mats._replace(E0=jnp.ones((1, 1)))) == 0
    from npgmv_jax.plants.examples import lti_model

    model = lti_model(3, 1, 1, 1, 1)
    with pytest.raises(ValueError, match="relative degree 2 < d = 3"):
        expose_through_term(model, 3, mats)
    mod2 = expose_through_term(model, 2, mats)
    M2 = mod2.matrices(jnp.zeros(3), jnp.zeros(1), jnp.zeros(0), mats)
    np.testing.assert_allclose(M2.C0, C @ A @ A, atol=1e-15)
    np.testing.assert_allclose(M2.E0, C @ A @ B, atol=1e-15)
    # simulate: y(t) = C0' x0(t-2) + E0' u(t-2)
    u = rng.standard_normal(30)
    x = np.zeros(3)
    xs, ys = [], []
    for t in range(30):
        xs.append(x)
        ys.append((C @ x)[0])
        x = A @ x + B[:, 0] * u[t]
    for t in range(2, 30):
        y_hat = (np.asarray(M2.C0) @ xs[t - 2])[0] + np.asarray(M2.E0)[0, 0] * u[t - 2]
        assert abs(y_hat - ys[t]) < 1e-12


def test_transform_arm_measured_output_check():
    """ZOH arm: relative degree 1, so d = 1 works and d = 2 is refused; Euler: degree 2."""
    theta = arm_nominal()
    zoh = arm_model(0.01, "zoh")
    M = jax.jit(zoh.matrices)(jnp.zeros(4), jnp.zeros(2), jnp.zeros(0), theta)
    assert relative_degree(M) == 1 and relative_degree(M, output="ym") == 1
    with pytest.raises(ValueError, match="relative degree 1 < d = 2"):
        expose_through_term(zoh, 2, theta)
    eul = arm_model(0.01, "euler")
    Me = jax.jit(eul.matrices)(jnp.zeros(4), jnp.zeros(2), jnp.zeros(0), theta)
    assert relative_degree(Me) == 2
    E0 = nominal_through_term(expose_through_term(eul, 2, theta), theta)
    assert np.linalg.cond(E0) < 1e3


# ---------------------------------------------------------------------------------------------
# The arm: PID-derived weights through the transform, Kalman filter, true RK4 plant
# ---------------------------------------------------------------------------------------------

ARM_TS = 0.01
ARM_STEPS = 400
ARM_GAINS = dict(kp=[120.0, 60.0], ki=[40.0, 20.0], kd=[25.0, 8.0], tf=[0.01, 0.01])


def _arm_reference():
    """Slow smooth excursion and return (period 4 s) of both joints, starting at rest."""
    s = 1.0 - np.cos(2 * np.pi * np.arange(ARM_STEPS + 2) * ARM_TS / 4.0)
    return np.stack([0.25 * s, -0.15 * s], axis=1)


@pytest.mark.slow
def test_arm_pid_weights_stable_tracking():
    """N = 0 NPGMV with PID weights on the ZOH arm via expose_through_term(d=1), delay 1, beta = 1
    (form="absolute"), reduced Kalman filter (it absorbs the one-sample state lag), against the
    true RK4 arm with coloured torque noise and measurement noise: no divergence, and it tracks a
    slow reference about as well as the PID itself on the same plant and noise (RMS error < 10% of
    the reference RMS and within 1.2x of the PID's)."""
    theta = arm_nominal()
    model = expose_through_term(arm_model(ARM_TS, "zoh"), 1, theta)
    ctrl = make_npgmv(model, horizon=0, delay=1, beta=1, estimator="kalman")
    E0 = nominal_through_term(model, theta)
    w = pid_weights(pid_gains(**ARM_GAINS, m=2), Ts=ARM_TS, E0=E0, beta=1, form="absolute")
    params = apply_weights(ctrl.make_params(theta, Rf=1e-6, q_std=0.5), w)
    sim = sim_params(arm_plant(), theta, w_std=0.5, w_pole=0.9, v_std=1e-3)
    ref = jnp.asarray(_arm_reference())
    cl = ClosedLoop(arm_plant(), ctrl, ARM_TS, ARM_STEPS)
    res = jax.jit(cl.rollout)(sim, params, ref, jax.random.PRNGKey(0))
    pid = make_pid(ARM_TS, 2)
    cl_pid = ClosedLoop(arm_plant(), pid, ARM_TS, ARM_STEPS)
    res_pid = jax.jit(cl_pid.rollout)(sim, pid.make_params(**ARM_GAINS), ref, jax.random.PRNGKey(0))
    rms_ref = np.sqrt(np.mean(np.asarray(ref) ** 2, axis=0))
    rms = np.asarray(res.metrics.rms_error)
    assert not bool(res.metrics.diverged)
    assert np.all(rms < 0.1 * rms_ref), (rms, rms_ref)
    assert np.all(rms < 1.2 * np.asarray(res_pid.metrics.rms_error)), (
        rms,
        res_pid.metrics.rms_error,
    )


# ---------------------------------------------------------------------------------------------
# The linearised arm: the Smith-predictor identity through expose_through_term (d = 1)
# ---------------------------------------------------------------------------------------------

ARM_PD = dict(kp=[200.0, 100.0], kd=[20.0, 10.0])
ARM_PID = dict(kp=[200.0, 100.0], ki=[50.0, 20.0], kd=[20.0, 10.0], tf=[0.01, 0.0])
ARM_K = 2  # the study's delay: io_delay 1 + relative degree 1


@functools.cache
def _linear_arm():
    """(exposed LTI model, its theta, the exposed plant matrices) of the ZOH arm frozen at rest."""
    from npgmv_jax.plants.examples import lti_model
    from tuning.pid import frozen_matrices

    base = frozen_matrices(arm_model(ARM_TS, "zoh"), arm_nominal())
    theta = SDMatrices(*(jnp.asarray(x) for x in base))
    model = expose_through_term(lti_model(4, 2, 2, 2, 2, name="linear arm"), 1, theta)
    return model, theta, frozen_matrices(model, theta)


@functools.cache
def _arm_lti_loop(beta: int, T: int, horizon: int = 0, profile=None):
    """Rollout ``(params, r_full) -> (u, y, v, ep0)`` of the exposed linear arm under NPGMV with
    state feedback (the exposed model's own state), delay ``ARM_K``."""
    model, _, P = _linear_arm()
    k = ARM_K
    ctrl = make_npgmv(
        model, horizon=horizon, delay=k, beta=beta, profile=profile, estimator="state"
    )
    L = ctrl.preview_length
    A, B, C, E = (jnp.asarray(getattr(P, f)) for f in ("A0", "B0", "C0", "E0"))

    def run(params, r_full):
        def body(c, t):
            x, buf, cs = c
            u, cs, d = ctrl.step(params, cs, x, jax.lax.dynamic_slice_in_dim(r_full, t, L))
            y = C @ x + E @ buf[0]
            x = A @ x + B @ buf[0]
            buf = jnp.concatenate([buf[1:], u[None]], axis=0)
            return (x, buf, cs), (u, y, d.v, d.ep_pred[0])

        c0 = (jnp.zeros(4), jnp.zeros((k, 2)), ctrl.init(params))
        return jax.lax.scan(body, c0, jnp.arange(T))[1]

    return ctrl, jax.jit(run)


@pytest.mark.parametrize("gains", ["pd", "pid"])
@pytest.mark.parametrize("beta,form", [(0, None), (1, "absolute"), (1, "velocity")])
def test_smith_identity_linearised_arm(gains, beta, form):
    """ZOH arm frozen at rest, through term exposed (d = 1, delay k = 2), N = 0, state feedback:
    u_NPGMV(t) = u_PID(t) and y(t+k) = y_PID(t), the PD/PID on the delay-free W' (the exposed
    model), to ID_TOL relative to the peak."""
    g = ARM_PD if gains == "pd" else ARM_PID
    model, theta, P = _linear_arm()
    w = pid_weights(pid_gains(**g, m=2), Ts=ARM_TS, E0=P.E0, beta=beta, form=form)
    ctrl, run = _arm_lti_loop(beta, T_STEPS)
    r_full = 0.2 * _reference(2, ARM_K, T_STEPS)
    u, y, _, _ = (np.asarray(a) for a in run(apply_weights(ctrl.make_params(theta), w), r_full))
    u_pid, y_pid = pid_delay_free(P, g, ARM_TS, r_full[ARM_K : ARM_K + T_STEPS])
    assert np.max(np.abs(u_pid)) > 1.0  # the loop is excited (N m)
    assert _rel_err(u, u_pid) < ID_TOL
    assert _rel_err(y[ARM_K:], y_pid[: T_STEPS - ARM_K]) < ID_TOL


def test_default_beta1_form_is_absolute():
    """beta = 1 without a form: Pc = K (one state less than the velocity form's (1 - z^-1) K)
    and Fc = F0/(1 - z^-1) (one integrator state per channel, Cf = F0)."""
    P = _linear_arm()[2]
    g = pid_gains(**ARM_PD, m=2)
    w = pid_weights(g, Ts=ARM_TS, E0=P.E0, beta=1)
    wv = pid_weights(g, Ts=ARM_TS, E0=P.E0, beta=1, form="velocity")
    assert w.Fc.Af.shape == (2, 2) and wv.Fc.Af.shape == (0, 0)
    np.testing.assert_array_equal(w.Fc.Cf, w.Fc.F0)
    assert w.Pc.Ap.shape[0] < wv.Pc.Ap.shape[0]


# ---------------------------------------------------------------------------------------------
# Horizon-aware scaling of F0 (N > 0) on the linearised arm (an LTI plant)
# ---------------------------------------------------------------------------------------------

HZ_N, HZ_PROFILE = 10, ((1, 3), (2, 4))  # 11 samples, 7 moves


def _engine_prediction(model, theta, w, beta, N, profile):
    """``Y_P`` from the engine (npgmv_jax.predictor.predict_horizon, frozen, at rest) and T_u."""
    from npgmv_jax.predictor import Signals, predict_horizon, sizes_of

    ctrl = make_npgmv(model, horizon=N, delay=ARM_K, beta=beta, profile=profile, estimator="state")
    params = apply_weights(ctrl.make_params(theta), w)
    sz = sizes_of(model, params, beta)
    z = lambda d: jnp.zeros((N + 1, d))
    sig = Signals(z(2), z(0), z(2), z(2), z(4))
    pred = predict_horizon(
        model, params, sz, beta, jnp.zeros(sz.n), z(2), sig, frozen_u0_du=jnp.zeros(2)
    )
    return np.asarray(pred.YP), ctrl.T_u, ctrl


def _fc_toeplitz(Fc, N1):
    """Block Toeplitz of the Markov blocks of Fc by direct impulse simulation (NumPy)."""
    Af, Bf, Cf, F0 = (np.asarray(x, float) for x in Fc)
    m = F0.shape[0]
    h = [F0]
    G = Bf
    for _ in range(1, N1):
        h.append(Cf @ G if G.size else np.zeros((m, m)))
        G = Af @ G
    T = np.zeros((N1 * m, N1 * m))
    for i in range(N1):
        for j in range(i + 1):
            T[i * m : (i + 1) * m, j * m : (j + 1) * m] = h[i - j]
    return T


def test_horizon_sensitivity_matches_engine_prediction():
    """tuning.weights.horizon_sensitivity's Y_P T_u (Markov parameters of the error-weighted
    frozen plant, NumPy) equals the engine's Y_P (predict_horizon) times T_u, 1e-12 relative."""
    from tuning.weights import horizon_sensitivity

    model, theta, P = _linear_arm()
    for beta, form in ((0, None), (1, "absolute"), (1, "velocity")):
        w = pid_weights(pid_gains(**ARM_PID, m=2), Ts=ARM_TS, E0=P.E0, beta=beta, form=form)
        YP, T, _ = _engine_prediction(model, theta, w, beta, HZ_N, HZ_PROFILE)
        Pc = type(w.Pc)(*(np.asarray(x) for x in w.Pc))
        hs = horizon_sensitivity(P, Pc, beta=beta, horizon=HZ_N, profile=HZ_PROFILE)
        np.testing.assert_allclose(hs.YT, YP @ T, rtol=0, atol=1e-12 * np.max(np.abs(YP @ T)))


def _first_move_ratio(YP, T, Fc):
    """rho_j = [T' Toeplitz_F T]_jj / [T' Y' Y T]_jj of the first move (m,)."""
    m = Fc.F0.shape[0]
    TF = _fc_toeplitz(Fc, T.shape[0] // m)
    return np.diag(T.T @ TF @ T)[:m] / np.diag(T.T @ YP.T @ YP @ T)[:m]


@pytest.mark.parametrize("beta,form", [(0, None), (1, "absolute")])
def test_hessian_scaling_keeps_first_move_weighting_ratio(beta, form):
    """scaling="hessian": the first move's ratio of the control to the error Hessian diagonal,
    from the engine's Y_P and Fc's impulse response, equals its N = 0 value (1e-10 relative);
    "spread" (flat sensitivities) misses it by more than a factor 2 on the arm (N = 10)."""
    model, theta, P = _linear_arm()
    g = pid_gains(**ARM_PD, m=2)
    w0 = pid_weights(g, Ts=ARM_TS, E0=P.E0, beta=beta, form=form)
    Y0 = -np.asarray(w0.Pc.Ep) @ P.E0
    rho0 = np.diag(np.asarray(w0.Fc.F0)) / np.sum(Y0**2, axis=0)
    kw = dict(Ts=ARM_TS, beta=beta, form=form, horizon=HZ_N, profile=HZ_PROFILE, plant=P)
    for scaling in ("hessian", "spread"):
        w = pid_weights(g, scaling=scaling, **kw)
        YP, T, _ = _engine_prediction(model, theta, w, beta, HZ_N, HZ_PROFILE)
        rho = _first_move_ratio(YP, T, w.Fc)
        if scaling == "hessian":
            np.testing.assert_allclose(rho, rho0, rtol=1e-10)
        else:
            assert np.all(rho < 0.5 * rho0), (rho, rho0)


@pytest.mark.parametrize("beta,form", [(0, None), (1, "absolute")])
def test_gain_scaling_reproduces_first_move_gain(beta, form):
    """scaling="gain" (the default of pid_start_weights): one engine step from rest with a
    constant reference e_j over the preview (so the predicted weighted error is kp_j e_j at every
    horizon sample) gives v_j(t) = kp_j [(I + Ep E0)^-1]_jj, the N = 0 law's first move, to 1e-8
    relative, for N = 10 with a profile; the unscaled weights ("none") miss it by > 50 %.
    (The velocity form's Pc = (1 - z^-1) K maps a constant error to ep = 0, so a constant
    reference cannot probe it; its scale is solved by the same code.)"""
    from tuning.pid import pid_start_weights

    model, theta, P = _linear_arm()
    g = pid_gains(**ARM_PD, m=2)
    Ep = np.asarray(g.kp) + np.asarray(g.kd) / ARM_TS
    G0 = np.linalg.inv(np.eye(2) + Ep[:, None] * P.E0)
    got = {}
    for scaling in ("gain", "none"):
        w = pid_start_weights(
            model,
            theta,
            g,
            Ts=ARM_TS,
            beta=beta,
            form=form,
            horizon=HZ_N,
            profile=HZ_PROFILE,
            scaling=scaling,
        )
        ctrl = make_npgmv(
            model, horizon=HZ_N, delay=ARM_K, beta=beta, profile=HZ_PROFILE, estimator="state"
        )
        params = apply_weights(ctrl.make_params(theta), w)
        step = jax.jit(ctrl.step)
        v = []
        for j in range(2):
            r = jnp.broadcast_to(jnp.eye(2)[j], (ctrl.preview_length, 2))
            _, _, d = step(params, ctrl.init(params), jnp.zeros(4), r)
            v.append(float(d.v[j]) / float(g.kp[j]))
        got[scaling] = np.array(v)
    np.testing.assert_allclose(got["gain"], np.diag(G0), rtol=1e-8)
    assert np.all(np.abs(got["none"] / np.diag(G0) - 1.0) > 0.5), got["none"]


def test_horizon_scaling_validation_and_n0():
    """N = 0: every scaling is the exact N = 0 weighting; a horizon-aware scaling without
    the plant's matrices raises; gain_scale reports a non-positive target gain."""
    from tuning.weights import gain_scale, horizon_sensitivity

    P = _linear_arm()[2]
    g = pid_gains(**ARM_PD, m=2)
    w0 = pid_weights(g, Ts=ARM_TS, E0=P.E0, beta=1)
    for scaling in ("gain", "hessian"):
        w = pid_weights(g, Ts=ARM_TS, beta=1, plant=P, scaling=scaling)
        np.testing.assert_allclose(w.Fc.F0, w0.Fc.F0, rtol=1e-12)
    with pytest.raises(ValueError, match="plant: scaling='gain'"):
        pid_weights(g, Ts=ARM_TS, E0=P.E0, beta=1, horizon=3, scaling="gain")
    with pytest.raises(ValueError, match="scaling: expected one of"):
        pid_weights(g, Ts=ARM_TS, E0=P.E0, beta=1, horizon=3, scaling="flat")
    Pc = type(w0.Pc)(*(np.asarray(x) for x in w0.Pc))
    hs = horizon_sensitivity(P, Pc, beta=1, horizon=2)
    with pytest.raises(ValueError, match="not > 0"):
        gain_scale(hs, -np.asarray(w0.Fc.F0) * 3.0)


def test_pid_random_per_channel_bounds():
    """Per-channel (lo, hi) bounds draw each channel in its own range, reproducibly; a fixed
    per-channel value is an ndarray."""
    a = pid_random(3, 50, 2, kp=([10.0, 100.0], [20.0, 200.0]), kd=np.array([1.0, 2.0]))
    assert np.all((a.kp[:, 0] >= 10) & (a.kp[:, 0] <= 20))
    assert np.all((a.kp[:, 1] >= 100) & (a.kp[:, 1] <= 200))
    assert not np.allclose(a.kp[:, 1] / a.kp[:, 0], 10.0)  # channels drawn independently
    np.testing.assert_array_equal(a.kd, np.broadcast_to([1.0, 2.0], (50, 2)))
    b = pid_random(3, 50, 2, kp=([10.0, 100.0], [20.0, 200.0]), kd=np.array([1.0, 2.0]))
    np.testing.assert_array_equal(a.kp, b.kp)
    with pytest.raises(ValueError, match="pid_random.kp"):
        pid_random(0, 3, 2, kp=([1.0, 2.0, 3.0], 5.0))


# ---------------------------------------------------------------------------------------------
# State-dependent F0 (tuning.state_f0)
# ---------------------------------------------------------------------------------------------


def test_state_dependent_f0_makes_the_law_the_pid_at_every_state():
    """Nonlinear arm model (ZOH, through term exposed) as its own plant, state feedback, N = 0,
    beta = 1, absolute form, a reference taking q2 to -40 deg: with F0 re-evaluated at
    xhat(t+k|t) the applied torque equals the predicted weighted error, u(t) = ep_hat(t+k|t), at
    every step (1e-9 relative); with F0 frozen at q = 0 it is off by more than 5 %."""
    from tuning.pid import frozen_matrices, state_dependent_f0

    theta = arm_nominal()
    model = expose_through_term(arm_model(ARM_TS, "zoh"), 1, theta)
    k, T = ARM_K, 120
    base = make_npgmv(model, horizon=0, delay=k, beta=1, estimator="state")
    P = frozen_matrices(model, theta)
    w = pid_weights(pid_gains(**ARM_PD, m=2), Ts=ARM_TS, E0=P.E0, beta=1)
    params = apply_weights(base.make_params(theta), w)
    t = np.arange(T + k + 1)
    ramp = np.clip((t - k) / 60.0, 0.0, 1.0)
    r_full = jnp.asarray(np.stack([0.5 * ramp, -0.7 * ramp], axis=1))
    zero = jnp.zeros(2)

    def rollout(ctrl):
        def body(c, t):
            x, buf, cs = c
            u, cs, d = ctrl.step(params, cs, x, jax.lax.dynamic_slice_in_dim(r_full, t, k + 1))
            M = model.matrices(x, zero, jnp.zeros(0), theta)
            x = M.A0 @ x + M.B0 @ buf[0]
            buf = jnp.concatenate([buf[1:], u[None]], axis=0)
            return (x, buf, cs), (u, d.ep_pred[0], x)

        c0 = (jnp.zeros(4), jnp.zeros((k, 2)), ctrl.init(params))
        return jax.jit(lambda: jax.lax.scan(body, c0, jnp.arange(T))[1])()

    u_s, ep_s, x_s = (np.asarray(a) for a in rollout(state_dependent_f0(base)))
    u_f, ep_f, _ = (np.asarray(a) for a in rollout(base))
    assert np.min(x_s[:, 1]) < np.radians(-30.0)  # the arm really moves away from q = 0
    assert _rel_err(u_s, ep_s) < 1e-9
    assert _rel_err(u_f, ep_f) > 0.05


def test_state_dependent_f0_validation():
    from tuning.pid import state_dependent_f0

    model = _case("siso")[0]
    with pytest.raises(ValueError, match="ctrl.scheduling"):
        state_dependent_f0(make_npgmv(model, horizon=1, delay=1, scheduling=("iterate", 2)))
    with pytest.raises(ValueError, match="row_scale"):
        state_dependent_f0(make_npgmv(model, horizon=1, delay=1), row_scale=[1.0, 2.0])
    with pytest.raises(ValueError, match="form"):
        state_dependent_f0(make_npgmv(model, horizon=0, delay=1, beta=0))


# ---------------------------------------------------------------------------------------------
# The nonlinear arm (RK4, Kalman filter, the study's delay): PID-derived NPGMV vs the PD
# ---------------------------------------------------------------------------------------------

RMS_FACTOR = 1.25  # PID-derived NPGMV's RMS error per joint <= RMS_FACTOR x the PD's


def _arm_short_reference(steps):
    """The tune study's 3 s reference: smoothed steps of tens of degrees, 1 s apart (rad)."""
    way = (
        [[0.0, 0.0], [0.3, 30.0], [1.3, -20.0], [2.3, 10.0]],
        [[0.0, 0.0], [0.5, -40.0], [1.5, 20.0], [2.5, 0.0]],
    )
    t = np.arange(steps) * ARM_TS
    raw = np.zeros((steps, 2))
    for j, pts in enumerate(way):
        ts, vs = np.array([p[0] for p in pts]), np.radians([p[1] for p in pts])
        raw[:, j] = vs[np.searchsorted(ts, t, side="right") - 1]
    out, a = np.zeros_like(raw), np.exp(-ARM_TS / 0.2)
    for i in range(1, steps):
        out[i] = a * out[i - 1] + (1 - a) * raw[i]
    return out


@pytest.mark.slow
@pytest.mark.parametrize("horizon,profile", [(0, None), (40, ((1, 5), (4, 9)))])
def test_arm_pid_derived_npgmv_vs_pd(horizon, profile):
    """The study's loop on the nominal RK4 arm (3 s, io_delay 1, torque disturbance std 5/2 N m,
    pole 0.9, 0.05 deg measurement noise, no limits): the PD kp = [200, 100], kd = [20, 10] and
    the NPGMV with its PID-derived weights (delay 1 + relative degree 1, beta = 1, absolute form,
    Kalman filter; N = 40 with the profile [[1,5],[4,9]] and the first-move-gain scaling): none
    diverges and the NPGMV's RMS error per joint is within RMS_FACTOR of the PD's (measured:
    N = 0 1.00/0.88, N = 40 0.47/0.97 of the PD's 5.07/4.27 deg)."""
    from tuning.pid import pid_start_weights

    theta = arm_nominal()
    steps = 300
    ref = jnp.asarray(_arm_short_reference(steps + 50))
    sim = sim_params(
        arm_plant(), theta, w_std=np.array([5.0, 2.0]), w_pole=0.9, v_std=np.radians(0.05)
    )
    key = jax.random.fold_in(jax.random.split(jax.random.PRNGKey(0))[1], 0)
    loop = lambda c: ClosedLoop(
        arm_plant(),
        c,
        ARM_TS,
        steps,
        substeps=4,
        io_delay=1,
        x_bound=(6.3, 6.3, 1e4, 1e4),
        u_bound=1e4,
    )
    pd = make_pid(ARM_TS, 2)
    res_pd = jax.jit(loop(pd).rollout)(sim, pd.make_params(**ARM_PD), ref, key)
    model = expose_through_term(arm_model(ARM_TS, "zoh"), 1, theta)
    ctrl = make_npgmv(model, horizon=horizon, delay=2, beta=1, profile=profile)
    w = pid_start_weights(
        model,
        theta,
        pid_gains(**ARM_PD, m=2),
        Ts=ARM_TS,
        beta=1,
        horizon=horizon,
        profile=profile,
    )
    params = ctrl.make_params(theta, Rf=np.radians(0.05) ** 2, q_std=np.array([5.0, 2.0]))
    res = jax.jit(loop(ctrl).rollout)(sim, apply_weights(params, w), ref, key)
    rms, rms_pd = np.asarray(res.metrics.rms_error), np.asarray(res_pd.metrics.rms_error)
    assert not bool(res.metrics.diverged) and not bool(res_pd.metrics.diverged)
    assert np.all(rms <= RMS_FACTOR * rms_pd), (np.degrees(rms), np.degrees(rms_pd))


def test_pid_gain_basis_is_linear_in_the_gains():
    """gain_weights(pid_gain_basis(...), g) equals the PID-derived weights at g (1e-12): with
    row scale 1 the N = 0 weights at any gains; with the start's first-move-gain row scale the
    N = 10 start weights (pid_start_weights) at the start's gains."""
    from tuning.pid import pid_gain_basis, pid_row_scale, pid_start_weights
    from tuning.weights import gain_weights

    model, theta, P = _linear_arm()
    tf = np.array([0.01, 0.0])
    for beta, form in ((0, None), (1, "absolute"), (1, "velocity")):
        basis = pid_gain_basis(tf, Ts=ARM_TS, E0=P.E0, beta=beta, form=form)
        for kp, ki, kd in (
            ([200.0, 100.0], [50.0, 20.0], [20.0, 10.0]),
            ([80.0, 30.0], [5.0, 1.0], [3.0, 9.0]),
        ):
            g = pid_gains(kp, ki, kd, tf, m=2)
            ref = pid_weights(g, Ts=ARM_TS, E0=P.E0, beta=beta, form=form)
            Pc, Fc = gain_weights(basis, dict(kp=g.kp, ki=g.ki, kd=g.kd), ref.Fc)
            assert tree_allclose((Pc, Fc), (ref.Pc, ref.Fc), rtol=1e-12, atol=1e-15)
    g = pid_gains(**ARM_PID, m=2)
    kw = dict(Ts=ARM_TS, beta=1, horizon=HZ_N, profile=HZ_PROFILE)
    c = pid_row_scale(g, plant=P, **kw)
    basis = pid_gain_basis(g.tf, Ts=ARM_TS, E0=P.E0, beta=1, row_scale=c)
    ref = pid_start_weights(model, theta, g, **kw)
    Pc, Fc = gain_weights(basis, dict(kp=g.kp, ki=g.ki, kd=g.kd), ref.Fc)
    assert tree_allclose((Pc, Fc), (ref.Pc, ref.Fc), rtol=1e-12, atol=1e-15)
