"""The quadruple-tank process (npgmv_jax/plants/quadruple_tank.py): the ODE against an independent
NumPy transcription of Johansson's nonlinear model, the state-dependent form against the ODE, the
linearisation's zeros and time constants against the published analysis, mass balance and
positivity of the levels, the registry entry."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate

from npgmv_jax.plants import get_plant
from npgmv_jax.plants.quadruple_tank import (
    PUBLISHED,
    equilibrium_levels,
    linearisation,
    pump_saturation,
    tank_rhs,
)
from npgmv_jax.simulate import plant_step
from npgmv_jax.stability import transmission_zeros

SPEC = get_plant("quadruple_tank")
PLANTS = {op: SPEC.build(SPEC.params(operating_point=op)) for op in ("P-", "P+")}


def _np_rhs(h, v, d):
    """Johansson (2000)'s nonlinear model, written out per tank from the config dict ``d``."""
    s = lambda i: np.sqrt(2 * d["g"] * max(h[i], 0.0))
    g1, g2, k1, k2 = d["gamma1"], d["gamma2"], d["k1"], d["k2"]
    return np.array(
        [
            (-d["a1"] * s(0) + d["a3"] * s(2) + g1 * k1 * v[0]) / d["A1"],
            (-d["a2"] * s(1) + d["a4"] * s(3) + g2 * k2 * v[1]) / d["A2"],
            (-d["a3"] * s(2) + (1 - g2) * k2 * v[1]) / d["A3"],
            (-d["a4"] * s(3) + (1 - g1) * k1 * v[0]) / d["A4"],
        ]
    )


def _theta(op):
    p = PLANTS[op]
    return p, p.theta(p.nominal)


@pytest.mark.parametrize("op", ["P-", "P+"])
def test_rhs_vs_numpy_transcription(op):
    """tank_rhs equals the per-tank NumPy transcription at 20 random levels/voltages (1e-14),
    including an empty tank (no outflow)."""
    p, th = _theta(op)
    rng = np.random.default_rng(0)
    f = jax.jit(tank_rhs)
    for _ in range(20):
        h, v = rng.uniform(0, 20, 4), rng.uniform(0, 10, 2)
        h[rng.integers(4)] = -0.1 * rng.uniform()
        np.testing.assert_allclose(
            f(jnp.asarray(h), jnp.asarray(v), th), _np_rhs(h, v, p.nominal), atol=1e-14
        )


@pytest.mark.parametrize("op", ["P-", "P+"])
@pytest.mark.parametrize("disc", ["zoh", "euler"])
def test_state_dependent_form_reproduces_ode(op, disc):
    """The controller model's exact factorisation (from_ode, 8 Gauss-Legendre nodes):
    A(δh, δv) δh + B(δh, δv) δv = f(h0 + δh, v0 + δv) - f(h0, v0) to 1e-12 at 200 random points
    with |δh_i| <= h0_i / 2, |δv| <= 2 V; the operating point is an equilibrium (|f(h0, v0)| <
    1e-15); the Jacobian at the point equals the hand-derived linearisation (1e-12)."""
    p, th = _theta(op)
    model = p.controller_model(1.0, disc).model
    h0, v0 = model.x_eq, model.u_eq
    assert float(jnp.max(jnp.abs(model.f0(th)))) < 1e-15
    rng = np.random.default_rng(1)
    X = jnp.asarray(rng.uniform(-0.5, 0.5, (200, 4)) * h0)
    U = jnp.asarray(rng.uniform(-2, 2, (200, 2)))
    A, B = jax.jit(jax.vmap(model.continuous, (0, 0, None)))(X, U, th)
    lhs = jnp.einsum("bij,bj->bi", A, X) + jnp.einsum("bij,bj->bi", B, U)
    ref = np.array(
        [
            _np_rhs(h0 + x, v0 + u, p.nominal) - _np_rhs(h0, v0, p.nominal)
            for x, u in zip(np.asarray(X), np.asarray(U), strict=True)
        ]
    )
    assert float(np.max(np.abs(np.asarray(lhs) - ref))) < 1e-12
    A0, B0 = model.continuous(jnp.zeros(4), jnp.zeros(2), th)
    Ac, Bc, _ = linearisation(h0, th)
    np.testing.assert_allclose(A0, Ac, atol=1e-12)
    np.testing.assert_allclose(B0, Bc, atol=1e-12)


@pytest.mark.parametrize("op", ["P-", "P+"])
def test_zeros_match_published_analysis(op):
    """Transmission zeros of the linearisation at the operating point: equal (1e-10) to the roots of
    Johansson's zero polynomial (1 + s T3)(1 + s T4) - (1 - γ1)(1 - γ2)/(γ1 γ2), and to the
    published zeros (P-: -0.060, -0.018; P+: -0.057, +0.013) within 1e-3 (two published digits;
    the model's equilibrium levels differ from the measured published ones by up to 0.17 cm).
    The time constants are within 2 % of the published ones; P+ has one zero in the right half
    plane, P- none; the discrete (ZOH, Ts = 1 s) zeros lie outside / inside the unit circle
    accordingly."""
    p, th = _theta(op)
    an = p.analysis()
    h0 = np.asarray(an["levels_cm"])
    Ac, Bc, C = linearisation(h0, th)
    z = np.sort(transmission_zeros(Ac, Bc, C, np.zeros((2, 2))).real)
    d = p.nominal
    T = np.asarray(an["time_constants_s"])
    c = (1 - d["gamma1"]) * (1 - d["gamma2"]) / (d["gamma1"] * d["gamma2"])
    ref = np.sort(np.roots([T[2] * T[3], T[2] + T[3], 1.0 - c]).real)
    np.testing.assert_allclose(z, ref, atol=1e-10)
    np.testing.assert_allclose(z, np.sort(PUBLISHED[op]["zeros"]), atol=1e-3)
    np.testing.assert_allclose(T, PUBLISHED[op]["time_constants"], rtol=0.02)
    np.testing.assert_allclose(np.sort(an["zeros_continuous"]), z, atol=1e-12)
    rhp = op == "P+"
    assert (np.max(z) > 0) == rhp and an["minimum_phase_continuous"] == (not rhp)
    assert an["minimum_phase_discrete"] == (not rhp)
    assert (max(abs(np.asarray(an["zeros_discrete"]))) > 1) == rhp
    if rhp:
        assert 0.010 < np.max(z) < 0.016
    # discrete zeros ~ exp(s_z Ts) for a sampled zero well below the Nyquist rate (1e-3)
    np.testing.assert_allclose(np.sort(an["zeros_discrete"]), np.exp(z * an["Ts"]), atol=1e-3)


def test_minimum_phase_iff_gamma_sum_above_one():
    """Johansson's condition on 40 random valve settings: the linearisation is minimum phase iff
    γ1 + γ2 > 1 (the RHP zero's sign from the zero polynomial, independent of the levels)."""
    rng = np.random.default_rng(5)
    for _ in range(40):
        g1, g2 = rng.uniform(0.1, 0.9, 2)
        if abs(g1 + g2 - 1) < 0.02:
            continue
        p = SPEC.build(SPEC.params(operating_point="P-", gamma1=g1, gamma2=g2))
        an = p.analysis()
        assert an["minimum_phase_continuous"] == (g1 + g2 > 1), (g1, g2, an["zeros_continuous"])


@pytest.mark.parametrize("op", ["P-", "P+"])
def test_transfer_matrix_structure(op):
    """C (sI - A)^-1 B of the model's linearisation equals the paper's structure
    G11 = γ1 k1 T1/A1 / (1 + s T1), G12 = (1-γ2) k2 T1/A1 / ((1 + s T3)(1 + s T1)),
    G21 = (1-γ1) k1 T2/A2 / ((1 + s T4)(1 + s T2)), G22 = γ2 k2 T2/A2 / (1 + s T2) (levels in cm)
    at 5 frequencies (1e-12 relative)."""
    p, th = _theta(op)
    d, an = p.nominal, p.analysis()
    T = np.asarray(an["time_constants_s"])
    model = p.controller_model(1.0, "zoh").model
    A, B = (np.asarray(x) for x in model.continuous(jnp.zeros(4), jnp.zeros(2), th))
    for s in 1j * np.array([0.0, 0.003, 0.01, 0.05, 0.3]):
        G = np.eye(2, 4) @ np.linalg.solve(s * np.eye(4) - A, B)
        ref = np.array(
            [
                [d["gamma1"] * d["k1"] * T[0] / d["A1"] / (1 + s * T[0]),
                 (1 - d["gamma2"]) * d["k2"] * T[0] / d["A1"] / ((1 + s * T[2]) * (1 + s * T[0]))],
                [(1 - d["gamma1"]) * d["k1"] * T[1] / d["A2"] / ((1 + s * T[3]) * (1 + s * T[1])),
                 d["gamma2"] * d["k2"] * T[1] / d["A2"] / (1 + s * T[1])],
            ]
        )  # fmt: skip
        np.testing.assert_allclose(G, ref, rtol=1e-12)


def _absolute_ode(d, v_of_t, v_min=0.0, v_max=10.0):
    """Levels plus the integrated pump inflow and sump outflow, for scipy (independent code)."""

    def ode(t, z):
        h = z[:4]
        v = np.clip(v_of_t(t), v_min, v_max)
        out = d["a1"] * np.sqrt(2 * d["g"] * max(h[0], 0)) + d["a2"] * np.sqrt(
            2 * d["g"] * max(h[1], 0)
        )
        return np.concatenate([_np_rhs(h, v, d), [d["k1"] * v[0] + d["k2"] * v[1], out]])

    return ode


@pytest.mark.parametrize("op", ["P-", "P+"])
def test_mass_balance(op):
    """Over 300 s of random pump commands (held 20 s each, some beyond the 0..10 V limits): the
    true plant's (RK4, Ts = 1 s, 8 sub-steps) total volume change sum A_i Δh_i equals the
    integrated inflow minus outflow (scipy solve_ivp, rtol 1e-11) to 1e-6 of the inflow, and its
    levels equal scipy's to 1e-6 cm."""
    p, th = _theta(op)
    tp = p.true_plant(1.0)
    model = p.controller_model(1.0, "zoh").model
    h0, v0 = model.x_eq, model.u_eq
    rng = np.random.default_rng(7)
    cmds = rng.uniform(-1.0, 11.0, (15, 2))  # absolute volts
    v_of_t = lambda t: cmds[min(int(t // 20), 14)]
    U = jnp.asarray(np.repeat(cmds, 20, axis=0) - v0)

    def run(x, u):
        xn = plant_step(tp, th, x, u, jnp.zeros(2), 1.0, 8)
        return xn, xn

    xs = np.asarray(jax.jit(lambda U: jax.lax.scan(run, jnp.zeros(4), U)[1])(U)) + h0
    d = p.nominal
    t_eval = np.arange(1, 301, dtype=float)
    sol = scipy.integrate.solve_ivp(
        _absolute_ode(d, v_of_t), (0, 300), np.concatenate([h0, [0, 0]]), t_eval=t_eval,
        rtol=1e-11, atol=1e-11, max_step=0.5,
    )  # fmt: skip
    areas = np.array([d["A1"], d["A2"], d["A3"], d["A4"]])
    dV = areas @ (xs[-1] - h0)
    flow_in, flow_out = sol.y[4, -1], sol.y[5, -1]
    assert abs(dV - (flow_in - flow_out)) < 1e-6 * flow_in, (dV, flow_in - flow_out)
    assert np.max(np.abs(xs - sol.y[:4].T)) < 1e-6


@pytest.mark.parametrize(("substeps", "tol"), [(1, 1e-3), (10, 2e-5)])
def test_levels_stay_nonnegative_when_draining(substeps, tol):
    """Pumps off from P- for 600 s: every tank empties (final level < 1e-3 cm) and no level goes
    below -tol (the continuous solution stays >= 0: an empty tank has no outflow; RK4 can
    overshoot the corner of the square root by ~(Ts c / 6)^2: 5e-4 cm at 1 sub-step of 1 s)."""
    p, th = _theta("P-")
    tp = p.true_plant(1.0)
    model = p.controller_model(1.0, "zoh").model
    U = jnp.tile(-jnp.asarray(model.u_eq), (600, 1))

    def run(x, u):
        xn = plant_step(tp, th, x, u, jnp.zeros(2), 1.0, substeps)
        return xn, xn

    xs = np.asarray(jax.jit(lambda U: jax.lax.scan(run, jnp.zeros(4), U)[1])(U)) + model.x_eq
    assert np.all(np.isfinite(xs))
    assert xs.min() >= -tol, xs.min()
    assert np.max(np.abs(xs[-1])) < 1e-3


def test_pump_saturation_w1_and_true_plant_limit():
    """W1 in deviation coordinates: exact = clip(v0 + u, 0, 10) - v0; smooth within 0.05 log 2 V
    of it everywhere, within width exp(-d / width) = 1.03e-10 V at d = 1 V from the limits, strictly
    increasing (derivative in (0, 1] up to 0.5 V beyond the limits); the true plant
    saturates (a 15 V command acts like 10 V, a -5 V one like 0 V, 1e-15)."""
    v0 = np.array([3.0, 3.0])
    ex = pump_saturation(v0, mode="exact")
    sm = pump_saturation(v0, mode="smooth")
    u = jnp.linspace(-6, 10, 801)[:, None] * jnp.ones((1, 2))
    ue = jax.vmap(lambda x: ex.apply(None, (), x)[0])(u)
    us = jax.vmap(lambda x: sm.apply(None, (), x)[0])(u)
    np.testing.assert_allclose(ue, np.clip(v0 + np.asarray(u), 0, 10) - v0, atol=1e-15)
    assert float(jnp.max(jnp.abs(us - ue))) <= 0.05 * np.log(2) + 1e-12
    inner = (np.asarray(u[:, 0]) + 3.0 > 1.0) & (np.asarray(u[:, 0]) + 3.0 < 9.0)
    assert float(jnp.max(jnp.abs(us - ue)[inner])) <= 0.05 * np.exp(-1.0 / 0.05) * (1 + 1e-6)
    du = jax.vmap(jax.grad(lambda x: sm.apply(None, (), jnp.stack([x, x]))[0][0]))(
        jnp.linspace(-3.5, 7.5, 221)  # absolute 0.5 V beyond each limit
    )
    assert bool(jnp.all(du > 0)) and bool(jnp.all(du <= 1.0 + 1e-12))
    with pytest.raises(ValueError, match="saturation"):
        pump_saturation(v0, mode="tanh")
    p, th = _theta("P-")
    rhs = p.true_plant(1.0).rhs
    x = jnp.zeros(4)
    hi = rhs(x, jnp.array([12.0, 12.0]), jnp.zeros(2), th)
    lo = rhs(x, jnp.array([-8.0, -8.0]), jnp.zeros(2), th)
    h0 = p.controller_model(1.0, "zoh").model.x_eq
    np.testing.assert_allclose(
        hi, tank_rhs(jnp.asarray(h0), jnp.array([10.0, 10.0]), th), atol=1e-15
    )
    np.testing.assert_allclose(lo, tank_rhs(jnp.asarray(h0), jnp.zeros(2), th), atol=1e-15)


def test_registry_entry_channels_delay_and_rest_state():
    """Both operating points build; channels display absolute levels / voltages via offsets;
    theta leaves are the physical parameters (gamma, outlet areas uncertain); the delay param is
    Plant.delay; initial_state(y0) is at rest (|f| < 1e-13) with y = y0; the controller model
    has W1 and relative degree 1; equilibrium_levels reproduces the operating levels."""
    for op, plant in PLANTS.items():
        assert plant.m == 2 and plant.r == 2 and plant.delay == 0
        assert plant.discretisations == ("zoh", "euler")
        h0 = np.asarray(plant.analysis()["levels_cm"])
        assert abs(plant.outputs[0].to_display(0.5) - (h0[0] + 0.5)) < 1e-12
        assert abs(plant.inputs[1].offset - PUBLISHED[op]["voltages"][1]) < 1e-12
        th = plant.theta(plant.nominal)
        assert th.gamma.shape == (2,) and th.a.shape == (4,)
        np.testing.assert_allclose(
            equilibrium_levels(jnp.asarray(plant.inputs[0].offset * np.ones(2)), th), h0, atol=1e-12
        )
        cm = plant.controller_model(2.0, "zoh")
        assert cm.relative_degree == 1 and cm.input_subsystem is not None
        y0 = np.array([0.8, -0.5])
        x = plant.x_init(y0)
        np.testing.assert_allclose(x[:2], y0, atol=1e-12)
        f = plant.true_plant(1.0).rhs(
            jnp.asarray(x), jnp.asarray(_voltages_at_rest(plant, x)), jnp.zeros(2), th
        )
        assert float(jnp.max(jnp.abs(f))) < 1e-13
    delayed = SPEC.build(SPEC.params(operating_point="P+", delay=3, gamma1=0.45))
    assert delayed.delay == 3 and delayed.nominal["gamma1"] == 0.45
    vm = jax.vmap(delayed.theta)({k: jnp.full(5, v) for k, v in delayed.nominal.items()})
    assert vm.gamma.shape == (5, 2)
    with pytest.raises(ValueError):
        SPEC.params(operating_point="P0")
    with pytest.raises(ValueError):
        SPEC.params(gamma1=1.2)


def _voltages_at_rest(plant, x):
    """Deviation voltages holding the state x at rest (the lower tanks' balances, solved)."""
    from npgmv_jax.plants.quadruple_tank import equilibrium_voltages

    th = plant.theta(plant.nominal)
    h = plant.controller_model(1.0, "zoh").model.x_eq + np.asarray(x)
    return equilibrium_voltages(h[:2], th) - np.array([c.offset for c in plant.inputs])
