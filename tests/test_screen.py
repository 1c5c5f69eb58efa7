"""PID stability screens (tuning.screen): the PID realisation, the loop matrix against independent
simulations (the baseline PID on the frozen plant; a hand-written delay-free loop), the rate
limiter's describing function against a numerical Fourier coefficient, the describing-function
prediction against a rate-limited simulation, and the screens on the two-link arm (kept / dropped
PIDs verified by linear and nonlinear simulation)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npgmv_jax import pid_tf, tf_to_ss
from npgmv_jax.baselines import make_pid
from npgmv_jax.closed_loop import ClosedLoop, sim_params
from npgmv_jax.model import SDMatrices
from npgmv_jax.plants.arm import arm_model, arm_nominal, arm_plant
from npgmv_jax.transforms import expose_through_term
from tuning.pid import PIDGains, frozen_matrices
from tuning.screen import (
    hit_rate,
    loop_damping,
    pid_loop_matrix,
    pid_state_space,
    rate_limit_describing_function,
    rate_limit_oscillation,
    screen_delay_free,
    screen_strict,
)

TS = 0.01


def _impulse(ss, n, j=0):
    A, B, C, D = (np.asarray(x, float) for x in ss)
    x = np.zeros(A.shape[0])
    out = []
    for t in range(n):
        e = np.zeros(B.shape[1])
        if t == 0:
            e[j] = 1.0
        out.append(C @ x + D @ e)
        x = A @ x + B @ e
    return np.array(out)


def test_pid_state_space_matches_pid_tf():
    """The minimal realisation has pid_tf's impulse response (1e-12), and no integrator state
    (no eigenvalue 1) when ki = 0."""
    cases = [
        (1.0, 0.7, 0.2, 0.03),
        (2.0, 0.0, 0.3, 0.0),
        (0.5, 1.5, 0.0, 0.0),
        (3.0, 0.0, 0.0, 0.0),
    ]
    for kp, ki, kd, tf in cases:
        g = PIDGains(np.array([kp]), np.array([ki]), np.array([kd]), np.array([tf]))
        ref = _impulse(tf_to_ss(*pid_tf(kp, ki, kd, 0.05, tf)), 30)
        ss = pid_state_space(g, 0.05)
        np.testing.assert_allclose(_impulse(ss, 30), ref, rtol=0, atol=1e-12)
        if ki == 0:
            assert not np.any(np.isclose(np.linalg.eigvals(ss[0]), 1.0)) if ss[0].size else True


def _arm():
    """(exposed model, nominal SDMatrices of it, the plain ZOH matrices) at rest."""
    theta = arm_nominal()
    model = expose_through_term(arm_model(TS, "zoh"), 1, theta)
    return model, frozen_matrices(model, theta), frozen_matrices(arm_model(TS, "zoh"), theta)


def _pd(kp, kd):
    kp, kd = np.asarray(kp, float), np.asarray(kd, float)
    return PIDGains(kp, np.zeros(2), kd, np.zeros(2))


def _baseline_linear(P, g, io_delay, T, x0):
    """The baseline PD (npgmv_jax.baselines.make_pid) on the frozen ZOH plant with io_delay
    samples of input delay (its own recursion, nothing from tuning.screen): ||x(t)|| (T,)."""
    pid = make_pid(TS, 2)
    params = pid.make_params(kp=g.kp, ki=g.ki, kd=g.kd, tf=g.tf)
    A, B, C = (jnp.asarray(getattr(P, f)) for f in ("A0", "B0", "C0"))

    def body(c, _):
        x, buf, s = c
        u, s, _ = pid.step(params, s, C @ x, jnp.zeros((1, 2)))
        x = A @ x + B @ buf[0]
        buf = jnp.concatenate([buf[1:], u[None]], axis=0)
        return (x, buf, s), jnp.linalg.norm(x)

    c0 = (jnp.asarray(x0), jnp.zeros((io_delay, 2)), pid.init(params))
    return np.asarray(jax.lax.scan(body, c0, None, length=T)[1])


def test_loop_matrix_equals_baseline_pd_simulation():
    """With delay = io_delay + 1 on the exposed arm model (= the PD on the ZOH plant with io_delay
    samples), the loop matrix's power iterates predict the baseline PD's simulated decay/growth:
    log ||x(T)|| / T ~ log rho (within 0.02) for a stable and an unstable PD."""
    _, Pe, P = _arm()
    x0 = np.array([0.1, -0.05, 0.0, 0.0])
    for g in (_pd([60.0, 30.0], [6.0, 3.0]), _pd([1000.0, 500.0], [12.0, 6.0])):
        rho = np.max(np.abs(np.linalg.eigvals(pid_loop_matrix(Pe, g, TS, delay=2))))
        norms = _baseline_linear(P, g, 1, 1500, x0)
        rate = (np.log(norms[-1]) - np.log(norms[-500])) / 500.0
        assert abs(rate - np.log(rho)) < 0.02, (rate, np.log(rho))


def _delay_free_sim(P, g, T, x0):
    """The PID on the delay-free exposed plant (through term), algebraic loop solved by hand."""
    A, B, C, E = (np.asarray(getattr(P, f)) for f in ("A0", "B0", "C0", "E0"))
    kp, ki, kd = (np.asarray(getattr(g, f), float) for f in ("kp", "ki", "kd"))
    G = np.diag(kp + ki * TS + kd / TS)
    x, integ, eprev = np.asarray(x0, float), np.zeros(2), np.zeros(2)
    norms = []
    for _ in range(T):
        a = ki * integ - kd * eprev / TS
        e = np.linalg.solve(np.eye(2) + E @ G, -C @ x - E @ a)
        u = a + G @ e
        integ, eprev = integ + TS * e, e
        x = A @ x + B @ u
        norms.append(np.linalg.norm(x))
    return np.array(norms)


def test_delay_free_screen_rejects_destabilising_keeps_stabilising():
    """§6.2 screen on the exposed arm at rest: a PD with positive feedback (kp < 0) is dropped and
    the study's PD (kp = [200, 100], kd = [20, 10]) kept; a hand-written delay-free loop grows
    above 1e3 / decays below 1e-3 of its start in 1000 steps."""
    _, Pe, _ = _arm()
    bad, good = _pd([-50.0, -25.0], [5.0, 2.5]), _pd([200.0, 100.0], [20.0, 10.0])
    fam = PIDGains(*(np.stack([a, b]) for a, b in zip(bad, good, strict=True)))
    res = screen_delay_free(Pe, fam, TS)
    assert res.keep.tolist() == [False, True]
    assert "unstable delay-free" in res.reason[0] and res.reason[1] == ""
    x0 = np.array([0.1, -0.05, 0.0, 0.0])
    assert _delay_free_sim(Pe, bad, 1000, x0)[-1] > 1e3 * np.linalg.norm(x0)
    assert _delay_free_sim(Pe, good, 1000, x0)[-1] < 1e-3 * np.linalg.norm(x0)


def test_loop_damping():
    """zeta of z = exp(s Ts) equals the continuous damping of s (1e-12); negative iff unstable."""
    for zeta, wn in ((0.1, 5.0), (0.7, 20.0)):
        s = -zeta * wn + 1j * wn * math.sqrt(1 - zeta**2)
        z = np.exp(s * TS)
        Z = np.array([[z.real, -z.imag], [z.imag, z.real]])
        assert abs(loop_damping(Z) - zeta) < 1e-12
    assert loop_damping(np.diag([1.01, 0.5])) < 0 and loop_damping(np.diag([0.9, 0.5])) == 1.0


def test_rate_limiter_describing_function_vs_fourier():
    """N(rho) against the first Fourier coefficient of a simulated discrete rate limiter driven by
    a sin(w t), w = 0.01 rad/sample, in the triangular (rho <= 0.537) and the partial regime: magnitude within
    2 %, phase within 0.03 rad; rho >= 1 gives N = 1."""
    w, delta = 0.01, 0.01
    t = np.arange(int(40 * 2 * np.pi / w))
    for rho in (0.1, 0.3, 0.5, 0.6, 0.8, 0.95):
        a = delta / (2 * rho * math.sin(w / 2))
        x = a * np.sin(w * t)
        y = np.zeros_like(x)
        for i in range(1, x.size):
            y[i] = y[i - 1] + np.clip(x[i] - y[i - 1], -delta, delta)
        tail = slice(x.size // 2, None)  # periodic steady state
        c1 = 2 * np.mean(y[tail] * np.exp(-1j * w * t[tail])) * 1j  # a N for x = a sin
        N = rate_limit_describing_function(rho)
        assert abs(abs(c1 / a) - abs(N)) < 0.02 * abs(N), (rho, c1 / a, N)
        assert abs(np.angle(c1 / a) - np.angle(N)) < 0.03, (rho, c1 / a, N)
    np.testing.assert_allclose(rate_limit_describing_function([1.0, 2.0]), [1.0, 1.0])


def _siso_double_integrator():
    A = np.array([[1.0, TS], [0.0, 1.0]])
    B = np.array([[TS**2 / 2], [TS]])
    C = np.array([[1.0, 0.0]])
    z = np.zeros((1, 1))
    return SDMatrices(A, B, C, z, C, z, B)


def _rate_limited_growth(P, g, delay, delta, amp, T=4000):
    """SISO PD loop with a rate limiter at the plant input, started from a command oscillation
    of about ``amp``: max |u| over the last quarter (NumPy, independent of tuning.screen)."""
    A, B, C = P.A0, P.B0, P.C0
    kp, kd = float(g.kp[0]), float(g.kd[0])
    # start from the position that a PD with output amp needs: e = -amp / kp
    x = np.array([amp / kp, 0.0])
    eprev, up, buf = -amp / kp, 0.0, [0.0] * delay
    us = []
    for _ in range(T):
        e = -(C @ x)[0]
        u = kp * e + kd * (e - eprev) / TS
        eprev = e
        buf.append(u)
        ucmd = buf.pop(0) if delay else u
        up = up + np.clip(ucmd - up, -delta, delta)
        x = A @ x + B[:, 0] * up
        us.append(up)
        if not np.isfinite(up) or abs(up) > 1e6:
            return np.inf
    return float(np.max(np.abs(us[-T // 4 :])))


def test_rate_limit_oscillation_predicts_divergence():
    """SISO double integrator, PD, one sample of delay, rate limit delta: the describing function
    gives a finite a*; the rate-limited loop started at 0.3 a* settles (final swing < 0.3 a*),
    started at 3 a* it does not (final swing > a*); and N(rho*) L(w*) = -1 there (1e-2)."""
    P = _siso_double_integrator()
    g = PIDGains(np.array([100.0]), np.zeros(1), np.array([8.0]), np.zeros(1))
    delta = 2.0
    assert np.max(np.abs(np.linalg.eigvals(pid_loop_matrix(P, g, TS, delay=1)))) < 1
    a_star, w_star = rate_limit_oscillation(P, g, TS, 1, delta)
    assert np.isfinite(a_star) and 0 < w_star < np.pi
    low = _rate_limited_growth(P, g, 1, delta, 0.3 * a_star)
    high = _rate_limited_growth(P, g, 1, delta, 3.0 * a_star)
    assert low < 0.3 * a_star and high > a_star, (a_star, low, high)
    from tuning.screen import _loop_transfer

    L = _loop_transfer(P, g, TS, 1, [w_star])[0, 0, 0]
    rho = delta / (2 * a_star * math.sin(w_star / 2))
    assert abs(1 + rate_limit_describing_function(rho) * L) < 1e-2 * abs(L)


# ---------------------------------------------------------------------------------------------
# The strict screen on the nonlinear arm
# ---------------------------------------------------------------------------------------------


def _study_reference(n):
    way = (
        [[0.0, 0.0], [0.5, 30.0], [3.0, -20.0], [5.5, 10.0]],
        [[0.0, 0.0], [1.0, -40.0], [3.5, 20.0], [6.0, 0.0]],
    )
    t = np.arange(n) * TS
    raw = np.zeros((n, 2))
    for j, pts in enumerate(way):
        ts, vs = np.array([p[0] for p in pts]), np.radians([p[1] for p in pts])
        raw[:, j] = vs[np.searchsorted(ts, t, side="right") - 1]
    out, a = np.zeros_like(raw), math.exp(-TS / 0.2)
    for i in range(1, n):
        out[i] = a * out[i - 1] + (1 - a) * raw[i]
    return out


@pytest.mark.slow
def test_strict_screen_predicts_the_nonlinear_arm():
    """robot_arm.yaml's scenario (8 s, io_delay 1, noise, torque disturbance), four PDs: the
    delay-free screen keeps all four; the strict screen (delay 2 on the exposed model, points
    q2 = 0, -40, -20, 20 deg, zeta >= 0.01, rate limit 15 N m/sample vs 0.5 x the reference's
    linear command peak) keeps exactly those whose nonlinear loop stays bounded, without and with
    the rate limit (values from examples/screen_hit_rate.py's grid)."""
    model, Pe, _ = _arm()
    theta = arm_nominal()
    kp = np.array([[60.9, 30.45], [106.3, 53.15], [985.2, 492.6], [323.6, 161.8]])
    kd = np.array([[6.31, 3.155], [11.89, 5.945], [11.89, 5.945], [11.89, 5.945]])
    G = PIDGains(kp, np.zeros_like(kp), kd, np.zeros_like(kp))
    pts = [
        frozen_matrices(model, theta, x0=np.array([0.0, math.radians(q), 0.0, 0.0]))
        for q in (0.0, -40.0, -20.0, 20.0)
    ]
    steps = 800
    ref = _study_reference(steps + 10)
    free = screen_delay_free(pts[0], G, TS)
    strict = screen_strict(pts, G, TS, delay=2)
    rate = screen_strict(pts, G, TS, delay=2, rate_limit=15.0, reference=ref[:steps])
    assert free.keep.all()
    pd = make_pid(TS, 2)
    P = pd.make_params(kp=np.zeros(2))._replace(
        kp=jnp.asarray(kp), kd=jnp.asarray(kd), ki=jnp.zeros((4, 2)), tf=jnp.zeros((4, 2))
    )
    loop = ClosedLoop(
        arm_plant(), pd, TS, steps, substeps=4, io_delay=1, x_bound=(6.283, 6.283, 1e4, 1e4),
        u_bound=1e4,
    )  # fmt: skip
    run = jax.jit(jax.vmap(loop.rollout, in_axes=(None, 0, None, None)))
    key = jax.random.fold_in(jax.random.split(jax.random.PRNGKey(0))[1], 0)
    for scr, du in ((strict, np.inf), (rate, 15.0)):
        sim = sim_params(
            arm_plant(), theta, w_std=np.array([5.0, 2.0]), w_pole=0.9,
            v_std=np.radians(0.05), du_max=du,
        )  # fmt: skip
        bounded = ~np.asarray(run(sim, P, jnp.asarray(ref), key).metrics.diverged)
        assert scr.keep.tolist() == bounded.tolist(), (du, scr.reason, bounded)
    assert strict.keep.tolist() == [True, True, False, True]
    assert rate.keep.tolist() == [True, True, False, False]


def test_hit_rate_and_validation():
    h = hit_rate([True, True, False, False, True], [True, False, False, True, True])
    assert (h["kept_bounded"], h["kept_diverged"], h["dropped_bounded"], h["dropped_diverged"]) == (
        2,
        1,
        1,
        1,
    )
    assert h["hit_rate"] == pytest.approx(0.6) and h["precision"] == pytest.approx(2 / 3)
    _, Pe, _ = _arm()
    g = _pd([60.0, 30.0], [6.0, 3.0])
    with pytest.raises(ValueError, match="reference"):
        screen_strict(Pe, g, TS, delay=2, rate_limit=15.0)
    with pytest.raises(ValueError, match="delay"):
        pid_loop_matrix(Pe, g, TS, delay=-1)
    with pytest.raises(ValueError, match="points_mats"):
        screen_strict([], g, TS, delay=2)
