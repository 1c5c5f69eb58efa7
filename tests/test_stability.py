"""Frozen-loop stability diagnostics (docs/algorithm.md §8): spectral radius by hand, stability vs simulation,
the small-gain margin against an independent NumPy/SciPy frequency response, diverged_fraction."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from npgmv_jax import make_npgmv, tf_to_ss
from npgmv_jax.closed_loop import ClosedLoop, Metrics
from npgmv_jax.model import SDMatrices, control_weighting_static, error_weighting_static
from npgmv_jax.plants.examples import (
    lti_model,
    mimo_through_term_model,
    mimo_through_term_nominal,
    siso_through_term_model,
    siso_through_term_nominal,
)
from npgmv_jax.simulate import DiscretePlant
from npgmv_jax.stability import (
    diverged_fraction,
    frequency_response,
    hinf_norm,
    linearise_closed_loop,
    linearise_loop,
    loop_eigenvalues,
    small_gain_margin,
    spectral_radius,
)
from tuning.pid import apply_weights, nominal_through_term, pid_family, pid_gains, pid_weights


def _scalar(a, b, c, e, d0=0.3):
    M = [[a]], [[b]], [[c]], [[e]], [[c]], [[e]], [[d0]]
    return SDMatrices(*(jnp.asarray(x, jnp.float64) for x in M))


A_, B_, C_, E_ = 1.1, 0.5, 1.0, 0.3  # open-loop unstable scalar plant with a through term


def _p_controller(mats, k, kp, estimator, Rf=1e-2):
    """NPGMV N = 0, beta = 0 with PID-derived weights of a pure P controller (u = kp e_hat)."""
    ctrl = make_npgmv(lti_model(1, 1, 1, 1, 1), horizon=0, delay=k, beta=0, estimator=estimator)
    w = pid_weights(pid_gains(kp, m=1), Ts=1.0, E0=np.asarray(mats.E0), beta=0)
    return ctrl, apply_weights(ctrl.make_params(mats, Rf=Rf), w)


@pytest.mark.parametrize("k", [0, 2])
def test_spectral_radius_scalar_state_feedback(k):
    """x+ = a x + b u(t-k), y = c x + e u(t-k), u = kp (r - y_hat(t+k|t)): with state feedback the
    only non-zero closed-loop pole is a - b c kp/(1 + kp e) (finite spectrum assignment: the
    unstable open-loop pole 1.1 is not a closed-loop pole for any k). Tolerance 1e-10."""
    mats = _scalar(A_, B_, C_, E_)
    kp = 1.2
    ctrl, params = _p_controller(mats, k, kp, "state")
    loop = linearise_loop(ctrl, params, mats)
    pole = A_ - B_ * C_ * kp / (1.0 + kp * E_)
    assert abs(spectral_radius(loop) - abs(pole)) < 1e-10
    ev = loop_eigenvalues(loop)
    assert np.min(np.abs(ev - pole)) < 1e-10
    # the rest is a nilpotent block (eigenvalue 0, computed to ~eps^(1/size) ~ 1e-4)
    assert np.all((np.abs(ev) < 1e-3) | (np.abs(ev - pole) < 1e-10))


def test_spectral_radius_scalar_kalman_separation():
    """Reduced Kalman filter, k = 1: eigenvalues = controller pole and the filter's error pole
    a (1 - L c), L from the scalar Riccati equation solved by hand. Tolerance 1e-10."""
    mats = _scalar(A_, B_, C_, E_, d0=0.3)
    Rf, Q = 1e-2, 0.3**2
    ctrl, params = _p_controller(mats, 1, 3.0, "kalman", Rf=Rf)
    loop = linearise_loop(ctrl, params, mats)
    # c^2 P^2 + (R - a^2 R - Q c^2) P - Q R = 0 (prior covariance)
    qa, qb, qc = C_**2, Rf - A_**2 * Rf - Q * C_**2, -Q * Rf
    P = (-qb + np.sqrt(qb**2 - 4 * qa * qc)) / (2 * qa)
    L = P * C_ / (C_**2 * P + Rf)
    est_pole = A_ * (1 - L * C_)
    ctrl_pole = A_ - B_ * C_ * 3.0 / (1 + 3.0 * E_)
    ev = loop_eigenvalues(loop)
    for pole in (est_pole, ctrl_pole):
        assert np.min(np.abs(ev - pole)) < 1e-10
    assert abs(spectral_radius(loop) - max(abs(est_pole), abs(ctrl_pole))) < 1e-10


def test_absolute_form_redundant_mode_is_unreachable():
    """PID form="absolute" (Fc = F0/(1 - z^-1)) duplicates u(t-1): an eigenvalue exactly 1 of the
    full matrix that no input reaches; 'reachable' equals the velocity form's radius (1e-9)."""
    model, theta = siso_through_term_model(), siso_through_term_nominal()
    E0 = nominal_through_term(model, theta)
    g = pid_gains(0.8, 0.5, 0.05, 0.02, m=1)
    rho = {}
    for form in ("velocity", "absolute"):
        ctrl = make_npgmv(model, horizon=0, delay=1, beta=1, estimator="state")
        params = apply_weights(
            ctrl.make_params(theta), pid_weights(g, Ts=0.1, E0=E0, beta=1, form=form)
        )
        loop = linearise_loop(ctrl, params, theta)
        rho[form] = (spectral_radius(loop, "reachable"), spectral_radius(loop, "all"))
    assert rho["absolute"][1] > 1 - 1e-9
    assert abs(rho["absolute"][0] - rho["velocity"][0]) < 1e-9
    assert rho["velocity"][0] < 1.0


def test_inverse_condition_of_the_absolute_form_drops_its_unreachable_mode():
    """Absolute PID form (Fc = F0/(1 - z^-1), beta = 1, N = 0): the operator's realisation has an
    unreachable zero at exactly 1 (kept by modes="all", which calls the loop unstable); the
    default drops it, and the predicted roots are the reachable frozen loop's non-zero
    eigenvalues (1e-8), inside the unit circle."""
    from npgmv_jax.stability import controller_inverse_condition

    model, theta = siso_through_term_model(), siso_through_term_nominal()
    E0 = nominal_through_term(model, theta)
    g = pid_gains(0.8, 0.5, 0.05, 0.02, m=1)
    ctrl = make_npgmv(model, horizon=0, delay=1, beta=1, estimator="state")
    params = apply_weights(
        ctrl.make_params(theta), pid_weights(g, Ts=0.1, E0=E0, beta=1, form="absolute")
    )
    every = controller_inverse_condition(ctrl, params, modes="all")
    assert np.min(np.abs(every.zeros - 1.0)) < 1e-9 and not every.stable
    cond = controller_inverse_condition(ctrl, params)
    assert np.min(np.abs(cond.zeros - 1.0)) > 1e-3 and cond.stable
    loop = linearise_loop(ctrl, params, theta)
    np.testing.assert_allclose(
        _nonzero(cond.zeros), _nonzero(loop_eigenvalues(loop, "reachable")), atol=1e-8
    )
    with pytest.raises(ValueError, match="modes: expected"):
        controller_inverse_condition(ctrl, params, modes="minimal")


def _simulate(ctrl, params, mats, k, x_init, T):
    """Direct loop: plant x+ = A0 x + B0 u(t-k), zm = C0m x + E0m u(t-k) (no noise), r = 0."""

    def run(params):
        M = mats

        def body(c, _):
            x, buf, cs = c
            zm = M.C0m @ x + M.E0m @ buf[0]
            u, cs, _ = ctrl.step(params, cs, zm, jnp.zeros((ctrl.preview_length, 1)))
            x = M.A0 @ x + M.B0 @ buf[0]
            buf = jnp.concatenate([buf[1:], u[None]], axis=0)
            return (x, buf, cs), jnp.linalg.norm(x)

        c0 = (jnp.asarray(x_init), jnp.zeros((k, 1)), ctrl.init(params))
        return jax.lax.scan(body, c0, None, length=T)[1]

    return jax.jit(jax.vmap(run))


def test_stability_agrees_with_simulation():
    """Two PID-derived candidates on the SISO through-term plant (k = 1, Kalman filter): the
    frozen-loop radius (vmapped over the stacked family, 'all' modes of the velocity form) says
    stable / unstable, and a noise-free simulation from x0 = [1, 0] decays below 1e-3 / grows
    above 1e3 in 300 steps."""
    model, theta = siso_through_term_model(), siso_through_term_nominal()
    k = 1
    ctrl = make_npgmv(model, horizon=0, delay=k, beta=1, estimator="kalman")
    fam = pid_family(
        [(0.8, 0.5, 0.05, 0.02), (-1.6, 0.0, 0.3, 0.02)],
        Ts=0.1,
        E0=nominal_through_term(model, theta),
        beta=1,
        form="velocity",  # tuning.pid's beta = 1 default is now "absolute" (duplicate mode at 1)
    )
    params = ctrl.make_params(theta, Rf=1e-3)
    A = jax.jit(jax.vmap(lambda w: linearise_loop(ctrl, apply_weights(params, w), theta).A))(fam)
    rho = [float(np.max(np.abs(np.linalg.eigvals(np.asarray(a))))) for a in A]
    assert rho[0] < 0.99 and rho[1] > 1.02, rho
    sim = _simulate(ctrl, params, theta, k, np.array([1.0, 0.0]), 300)
    norms = np.asarray(sim(jax.vmap(lambda w: apply_weights(params, w))(fam)))
    assert norms[0, -1] < 1e-3 and norms[1, -1] > 1e3, norms[:, -1]


def test_small_gain_margin_vs_numpy():
    """S1 (additive measured-output disturbance -> u) of W = z^-1 (0.1 + 0.6 z^-1)/(1 - 0.95 z^-1)
    under a static NPGMV law with the reduced Kalman filter, against a hand-built NumPy controller
    (steady-state gain from scipy's DARE): |S1| on a grid to 1e-8 and 1/||S1||_inf to 1e-6 (the
    peak, ~1.125 at w ~ 2.4 rad/sample, is inside the band, so the refinement is exercised)."""
    A, B, C, D = tf_to_ss([0.1, 0.6], [1.0, -0.95])
    mats = SDMatrices(*(jnp.asarray(M) for M in (A, B, C, D, C, D, np.array([[0.5]]))))
    Ep, F0, Rf, k = 1.5, 0.2, 0.05, 1
    ctrl = make_npgmv(lti_model(1, 1, 1, 1, 1), horizon=0, delay=k, beta=0, estimator="kalman")
    params = ctrl.make_params(
        mats, Pc=error_weighting_static([[Ep]]), Fc=control_weighting_static([[F0]]), Rf=Rf
    )
    loop = linearise_loop(ctrl, params, mats)
    # --- independent NumPy controller: state [xhat(t|t-1), u(t-1)], input zm, output u
    a, b, c, d = (float(np.asarray(M)[0, 0]) for M in (A, B, C, D))
    P = scipy.linalg.solve_discrete_are(
        np.array([[a]]), np.array([[c]]), np.array([[0.25]]), np.array([[Rf]])
    )[0, 0]
    L = P * c / (c * c * P + Rf)
    gain = Ep**2 * d / (Ep**2 * d**2 + F0)  # N = 0 law: u = gain (r - c xhat(t+1|t))
    # xtt = (1 - L c) xh + L zm - L d u1 ; xp1 = a xtt + b u1 ; u = -gain c xp1
    Ax = np.array([[a * (1 - L * c), b - a * L * d], [0.0, 0.0]])
    Bx = np.array([[a * L], [0.0]])
    Cu = -gain * c * np.array([a * (1 - L * c), b - a * L * d])
    Du = -gain * c * a * L
    Ax[1] = Cu
    Bx[1, 0] = Du

    def s1(w):
        z = np.exp(1j * np.atleast_1d(w))
        K = np.array([Cu @ np.linalg.solve(zi * np.eye(2) - Ax, Bx)[:, 0] + Du for zi in z])
        W = z**-k * (d + c * b / (z - a))
        return K / (1 - K * W)

    w = np.linspace(0, np.pi, 501)
    H = frequency_response(loop, w)[:, 0, 0]
    np.testing.assert_allclose(np.abs(H), np.abs(s1(w)), rtol=1e-8, atol=1e-10)
    wd = np.linspace(0, np.pi, 20001)
    i = int(np.argmax(np.abs(s1(wd))))
    opt = scipy.optimize.minimize_scalar(
        lambda x: -abs(s1(x)[0]),
        bounds=(wd[max(i - 1, 0)], wd[min(i + 1, wd.size - 1)]),
        method="bounded",
        options={"xatol": 1e-12},
    )
    ref_norm = max(-opt.fun, float(np.abs(s1(wd)).max()))
    norm, w_peak = hinf_norm(loop)
    assert 0.1 < w_peak < 3.0
    assert abs(norm - ref_norm) / ref_norm < 1e-6
    assert abs(small_gain_margin(loop) - 1.0 / ref_norm) * ref_norm < 1e-6
    assert spectral_radius(loop) < 1.0


def test_margin_unstable_loop_is_zero_and_state_feedback_inf():
    mats = _scalar(A_, B_, C_, E_)
    ctrl, params = _p_controller(mats, 1, 0.1, "kalman")  # pole 1.1 - 0.5*0.097 > 1
    loop = linearise_loop(ctrl, params, mats)
    assert spectral_radius(loop) > 1.0 and small_gain_margin(loop) == 0.0
    ctrl_s, params_s = _p_controller(mats, 1, 1.2, "state")
    assert small_gain_margin(linearise_loop(ctrl_s, params_s, mats)) == float("inf")


def test_pid_scaled_start_for_horizon_is_stable():
    """The scaled PID start for N = 4 (Pc / sqrt(5), Fc = F0/(1 - z^-1)) on the 2x2 through-term
    plant with the Kalman filter gives a stable frozen loop with a finite small-gain margin."""
    model, theta = mimo_through_term_model(), mimo_through_term_nominal()
    g = pid_gains([0.6, 0.9], [0.4, 0.3], [0.03, 0.06], [0.0, 0.05], m=2)
    w = pid_weights(
        g, Ts=0.1, E0=nominal_through_term(model, theta), beta=1, form="absolute", horizon=4
    )
    ctrl = make_npgmv(model, horizon=4, delay=1, beta=1, estimator="kalman")
    loop = linearise_loop(ctrl, apply_weights(ctrl.make_params(theta, Rf=1e-3), w), theta)
    assert spectral_radius(loop) < 0.99
    assert 0.0 < small_gain_margin(loop) < float("inf")


def test_general_plant_path_matches_lti_path():
    """The same LTI plant (no through term) as SDMatrices and as a DiscretePlant inside a
    ClosedLoop with an extra 2-sample input delay gives the same closed-loop spectrum (1e-10)."""
    A = np.array([[0.9, 0.2], [0.0, 0.7]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0, 0.0]])
    Z = np.zeros((1, 1))
    mats = SDMatrices(*(jnp.asarray(M) for M in (A, B, C, Z, C, Z, 0.1 * B)))
    k = 2
    ctrl = make_npgmv(lti_model(2, 1, 1, 1, 1), horizon=1, delay=k, beta=1, estimator="kalman")
    params = ctrl.make_params(mats, Pc=error_weighting_static([[1.0]]), lam=0.3, Rf=1e-2)
    plant = DiscretePlant(
        nx=2,
        m=1,
        ny=1,
        step=lambda x, u, w, th: th.A0 @ x + th.B0 @ u,
        output=lambda x, th: th.C0 @ x,
    )
    cl = ClosedLoop(plant, ctrl, 1.0, 10, io_delay=k)
    rho_cl = spectral_radius(linearise_closed_loop(cl, params, mats))
    rho_lti = spectral_radius(linearise_loop(ctrl, params, mats))
    assert abs(rho_cl - rho_lti) < 1e-10 and rho_lti < 1.0


def test_diverged_fraction():
    div = jnp.array([[False, True, False, False], [True, True, False, False]])
    rms = jnp.ones((2, 4, 2)).at[0, 2, 1].set(jnp.nan)
    z = jnp.zeros((2, 4))
    met = Metrics(**{**{f: z for f in Metrics._fields}, "rms_error": rms, "diverged": div})
    np.testing.assert_allclose(diverged_fraction(met), [0.5, 0.5], rtol=0, atol=0)
    assert float(diverged_fraction(met, axis=None)) == 0.5
    assert float(diverged_fraction(jnp.array([True, False, False, False]))) == 0.25


# ----------------------------------------------------------------------------------------------
# The paper's §6 stable-inverse condition: zeros of Fck D_beta + (Ep E0)' Pc W'


def _growth_rate(ctrl, params, mats, T=60):
    """|x(T)| / |x(T-1)| of the noise-free N = 0 loop from x = 1 (state feedback, k = 1)."""

    def body(c, _):
        x, buf, cs = c
        u, cs, _ = ctrl.step(params, cs, x, jnp.zeros((ctrl.preview_length, 1)))
        x = mats.A0 @ x + mats.B0 @ buf[0]
        return (x, jnp.concatenate([buf[1:], u[None]], axis=0), cs), x[0]

    c0 = (jnp.ones(1), jnp.zeros((1, 1)), ctrl.init(params))
    xs = np.asarray(jax.jit(lambda: jax.lax.scan(body, c0, None, length=T)[1])())
    return abs(xs[-1] / xs[-2])


@pytest.mark.parametrize(("F0", "root"), [(0.0, 2.3), (0.5, 1.8), (2.0, 1.3), (5.0, 1.05)])
def test_inverse_condition_predicts_growth_rate(F0, root):
    """SISO, beta = 0, k = 1, W' = (z - 2.3)/(z - 0.8) (x+ = 0.8 x + u(t-1), y = -1.5 x + u(t-1)),
    Pc = 1: the predicted root (0.8 F0 + 2.3)/(F0 + 1) = 2.3 / 1.8 / 1.3 / 1.05 equals the growth
    rate of the simulated make_npgmv loop at N = 0 to 4 digits (rtol 1e-4), and the plant's own
    transmission zero is 2.3 (1e-12)."""
    from npgmv_jax.stability import controller_inverse_condition, transmission_zeros

    mats = _scalar(0.8, 1.0, -1.5, 1.0, d0=1.0)
    z = transmission_zeros(mats.A0, mats.B0, mats.C0, mats.E0)
    assert abs(z[0] - 2.3) < 1e-12
    ctrl = make_npgmv(lti_model(1, 1, 1, 1, 1), horizon=0, delay=1, beta=0, estimator="state")
    params = ctrl.make_params(mats, Fc=control_weighting_static(F0, m=1))
    cond = controller_inverse_condition(ctrl, params)
    assert cond.zeros.size == 1 and abs(cond.zeros[0] - root) < 1e-12
    assert cond.stable is False and abs(cond.radius - root) < 1e-12
    assert abs(_growth_rate(ctrl, params, mats) - root) < 1e-4 * root


def _nonzero(ev, tol=1e-3):
    ev = np.asarray(ev)
    return np.sort_complex(ev[np.abs(ev) > tol])


def test_inverse_condition_equals_frozen_loop_spectrum_dynamic_weights():
    """SISO through-term plant, beta = 1, integrating Pc = (1 - 0.5 z^-1)/(1 - z^-1) and dynamic
    Fc = 0.3/(1 - 0.6 z^-1), move weight lam = 0.4: the predicted roots are exactly the non-zero
    eigenvalues of the linearised N = 0 loop (state feedback, k = 2), 1e-8; beta = 0 likewise."""
    from npgmv_jax.model import control_weighting_tf, error_weighting_tf
    from npgmv_jax.stability import controller_inverse_condition

    model, theta = siso_through_term_model(), siso_through_term_nominal()
    Pc = error_weighting_tf([1.0, -0.5], [1.0, -1.0], r=1)
    Fc = control_weighting_tf([0.3], [1.0, -0.6], m=1)
    for beta in (0, 1):
        ctrl = make_npgmv(model, horizon=0, delay=2, beta=beta, estimator="state")
        params = ctrl.make_params(theta, Pc=Pc, Fc=Fc, lam=0.4)
        cond = controller_inverse_condition(ctrl, params)
        ev = _nonzero(loop_eigenvalues(linearise_loop(ctrl, params, theta), "all"))
        zs = _nonzero(cond.zeros)
        assert zs.size == ev.size, (zs, ev)
        np.testing.assert_allclose(zs, ev, atol=1e-8)
        assert cond.stable == (spectral_radius(linearise_loop(ctrl, params, theta)) < 1)


def _tank_exposed(op, Ts=5.0):
    """The quadruple tank's ZOH model at its operating point with the through term exposed
    (d = 1): W' = (A0, B0, C0 A0, C0 B0), delay k + 1 = 1."""
    from npgmv_jax.plants import get_plant
    from npgmv_jax.transforms import expose_through_term

    spec = get_plant("quadruple_tank")
    plant = spec.build(spec.params(operating_point=op))
    theta = plant.theta(plant.nominal)
    model = expose_through_term(plant.controller_model(Ts, "zoh").model, 1, theta)
    mats = jax.jit(model.matrices)(jnp.zeros(4), jnp.zeros(2), jnp.zeros(0), theta)
    return lti_model(4, 2, 2, 2, 2), mats, plant.analysis(Ts=Ts)


def test_inverse_condition_quadruple_tank():
    """Quadruple tank (Ts = 5 s, N = 0, Pc = I, Fc = rho I): at P+ the zero weighting fails (the
    non-minimum-phase discrete zero, 1.066 ~ exp(0.0128 * 5), is a closed-loop root) and rho = 1 passes;
    at P- rho = 0 passes. beta = 0 and beta = 1: the predicted roots are the frozen loop's
    non-zero eigenvalues (1e-8). With integral action (beta = 1) and a static diagonal Fc, P+
    fails for every rho in 1e-3 .. 1e3 (a root above 1 tends to 1 from above: det(C0 B0) and
    det W(1) have opposite signs), while an Fc aligned with the DC gain passes for large rho."""
    from npgmv_jax.model import ControlWeighting
    from npgmv_jax.stability import inverse_condition

    Pc = error_weighting_static(1.0, r=2)
    model, mats, an = _tank_exposed("P+")
    c0 = inverse_condition(mats, Pc, control_weighting_static(0.0, m=2))
    # at Fc = 0 the roots are the plant's discrete zeros (~ exp(s_z Ts)) and two at 0
    np.testing.assert_allclose(_nonzero(c0.zeros).real, np.sort(an["zeros_discrete"]), atol=1e-10)
    assert not c0.stable and abs(c0.radius - max(an["zeros_discrete"])) < 1e-10
    assert inverse_condition(mats, Pc, control_weighting_static(1.0, m=2)).stable
    for beta, rho in ((0, 0.0), (0, 1.0), (1, 1.0)):
        ctrl = make_npgmv(model, horizon=0, delay=1, beta=beta, estimator="state")
        params = ctrl.make_params(mats, Pc=Pc, Fc=control_weighting_static(rho, m=2))
        ev = _nonzero(loop_eigenvalues(linearise_loop(ctrl, params, mats), "all"))
        zs = _nonzero(inverse_condition(mats, Pc, params.Fc, beta=beta).zeros)
        np.testing.assert_allclose(zs, ev, atol=1e-8)
    radii = [
        inverse_condition(mats, Pc, control_weighting_static(r, m=2), beta=1).radius
        for r in np.logspace(-3, 3, 13)
    ]
    assert min(radii) > 1.0
    A0, B0, C0 = (np.asarray(x) for x in (mats.A0, mats.B0, mats.C0))
    W1 = C0 @ np.linalg.solve(np.eye(4) - A0, B0) + np.asarray(mats.E0)  # W'(1)
    assert np.linalg.det(np.asarray(mats.E0)) * np.linalg.det(W1) < 0
    KG = np.asarray(mats.E0).T @ W1
    Fc = ControlWeighting(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((2, 0)), 100.0 * KG)
    assert inverse_condition(mats, Pc, Fc, beta=1).stable
    _, mats_m, _ = _tank_exposed("P-")
    assert inverse_condition(mats_m, Pc, control_weighting_static(0.0, m=2)).stable


def test_inverse_condition_validation():
    """N > 0 and a nonlinear W1 are refused with messages naming the controller."""
    from npgmv_jax.plants.examples import lag_saturation, pendulum_model, pendulum_nominal
    from npgmv_jax.stability import controller_inverse_condition

    model, theta = siso_through_term_model(), siso_through_term_nominal()
    ctrl = make_npgmv(model, horizon=2, delay=1, beta=1)
    with pytest.raises(ValueError, match="horizon"):
        controller_inverse_condition(ctrl, ctrl.make_params(theta))
    ctrl = make_npgmv(
        pendulum_model(), horizon=0, delay=2, beta=0, input_subsystem=lag_saturation()
    )
    with pytest.raises(ValueError, match="W1"):
        controller_inverse_condition(ctrl, ctrl.make_params(pendulum_nominal()))
