"""PID-derived weightings (spec §9): the exact Smith-predictor identity, constructor validation,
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
    """u_NPGMV(t) = u_PID(t) and y_NPGMV(t+k) = y_PID(t) to ID_TOL (spec §9, exact test)."""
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
