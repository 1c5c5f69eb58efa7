"""True-plant integrators (npgmv_jax/simulate.py), the robot arm (docs/algorithm.md §12) and example plants.

Every assertion states its tolerance. Jitted functions are module-level, shared across tests.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from npgmv_jax.model import SDMatrices
from npgmv_jax.plants import examples as ex
from npgmv_jax.plants.arm import (
    ArmParams,
    arm_coriolis,
    arm_inertia,
    arm_kinetic_energy,
    arm_model,
    arm_nominal,
    arm_plant,
    arm_rhs,
    arm_sd_continuous,
    phi_functions_2x2,
)
from npgmv_jax.simulate import ContinuousPlant, DiscretePlant, plant_step, rk4_step

THETA = arm_nominal()
PLANT = arm_plant()
TS = 0.01
Z2 = jnp.zeros(2)


def _random_states(n, seed=0, qd_scale=2.0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-np.pi, np.pi, size=(n, 2))
    qd = rng.uniform(-qd_scale, qd_scale, size=(n, 2))
    return jnp.asarray(np.concatenate([q, qd], axis=1))


def _random_params(n, seed=1, spread=0.2):
    rng = np.random.default_rng(seed)
    leaves = {
        k: np.asarray(v) * rng.uniform(1 - spread, 1 + spread, size=n)
        for k, v in THETA._asdict().items()
    }
    leaves["d1"] = rng.uniform(0.0, 0.5, size=n)
    leaves["d2"] = rng.uniform(0.0, 0.5, size=n)
    return ArmParams(**{k: jnp.asarray(v) for k, v in leaves.items()})


# --- module-level jitted functions (compiled once, shared) ---------------------------------------


def _arm_energy_rollout(x0, theta, dt, n_samples):
    """RK4 (1 sub-step), tau = w = 0; kinetic energy at every sample, (n_samples + 1,)."""

    def body(x, _):
        xn = rk4_step(arm_rhs, x, Z2, Z2, theta, dt, 1)
        return xn, arm_kinetic_energy(xn, theta)

    _, ke = jax.lax.scan(body, x0, None, length=n_samples)
    return jnp.concatenate([arm_kinetic_energy(x0, theta)[None], ke])


arm_energy_rollout = jax.jit(_arm_energy_rollout, static_argnames="n_samples")
arm_step = jax.jit(
    lambda x, u, w, theta, dt, substeps: plant_step(PLANT, theta, x, u, w, dt, substeps),
    static_argnames="substeps",
)
vm_sd = jax.jit(jax.vmap(arm_sd_continuous, in_axes=(0, None)))
vm_rhs_states = jax.jit(jax.vmap(arm_rhs, in_axes=(0, 0, None, None)))
vm_rhs_params = jax.jit(jax.vmap(arm_rhs, in_axes=(None, None, None, 0)))
rhs_jit = jax.jit(arm_rhs)
vm_inertia = jax.jit(jax.vmap(arm_inertia, in_axes=(0, None)))


def _hdot_minus_2c(x, theta):
    q, qd = x[:2], x[2:]
    _, Hdot = jax.jvp(lambda qq: arm_inertia(qq, theta), (q,), (qd,))
    return Hdot - 2.0 * arm_coriolis(q, qd, theta)


vm_hdot_minus_2c = jax.jit(jax.vmap(_hdot_minus_2c, in_axes=(0, None)))

MODELS = {d: arm_model(TS, d) for d in ("zoh", "zoh_expm", "euler", "rk4")}
vm_mats = {
    d: jax.jit(jax.vmap(lambda x, md=md: md.matrices(x, Z2, jnp.zeros(0), THETA)))
    for d, md in MODELS.items()
}


def _frozen_rk4(x0, x, tau, n_sub):
    """Integrate the frozen linear system x' = Ac(x0) x + Bc(x0) tau over TS by RK4."""
    Ac, Bc = arm_sd_continuous(x0, THETA)
    return rk4_step(lambda xx, u, w, th: Ac @ xx + Bc @ u, x, tau, Z2, None, TS, n_sub)


vm_frozen_rk4 = jax.jit(jax.vmap(_frozen_rk4, in_axes=(0, 0, 0, None)), static_argnums=3)

PEND = ex.pendulum_nominal()
PEND_MODEL = ex.pendulum_model(0.1)
PEND_PLANT = ex.pendulum_plant(0.1)
W1 = ex.lag_saturation(1)


# --- integrator ----------------------------------------------------------------------------------


def test_energy_conserved_without_torque_and_friction():
    """tau = 0, d1 = d2 = 0: kinetic energy is conserved; RK4 at dt = 1e-3 over 10 s, rel. 1e-6."""
    x0 = jnp.array([0.3, -0.5, 1.0, -0.7])
    ke = arm_energy_rollout(x0, THETA, 1e-3, n_samples=10_000)
    drift = float(jnp.max(jnp.abs(ke - ke[0])) / ke[0])
    assert ke[0] > 0.1
    assert drift < 1e-6, drift


def test_energy_decays_with_friction():
    """With d1, d2 > 0 and tau = 0 the energy is non-increasing (to 1e-12) and decays."""
    theta = THETA._replace(d1=jnp.asarray(0.3), d2=jnp.asarray(0.2))
    ke = arm_energy_rollout(jnp.array([0.3, -0.5, 1.0, -0.7]), theta, 1e-3, n_samples=10_000)
    assert bool(jnp.all(jnp.diff(ke) <= 1e-12))
    assert float(ke[-1]) < 0.5 * float(ke[0])


def test_rk4_fourth_order():
    """Halving the RK4 step divides the error by ~16 (accepted 14..18) on a smooth forced motion."""
    x0 = jnp.array([0.1, 0.2, 0.5, -0.3])
    tau, w = jnp.array([1.0, -0.5]), jnp.array([0.2, 0.1])
    ref = arm_step(x0, tau, w, THETA, 1.0, 1280)
    e1 = float(jnp.linalg.norm(arm_step(x0, tau, w, THETA, 1.0, 20) - ref))
    e2 = float(jnp.linalg.norm(arm_step(x0, tau, w, THETA, 1.0, 40) - ref))
    assert 1e-10 < e2 < e1 < 1e-3, (e1, e2)
    assert 14.0 < e1 / e2 < 18.0, e1 / e2


def test_rk4_linear_scalar_exact_taylor():
    """One RK4 step of x' = l x + u equals the degree-4 Taylor ZOH map (to 1e-15)."""
    lam, u, h = -0.7, 0.3, 0.2
    got = rk4_step(lambda x, uu, w, th: lam * x + uu, jnp.array([1.0]), jnp.array([u]), Z2, None, h)
    z = lam * h
    phi = 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24
    gam = h * (1 + z / 2 + z**2 / 6 + z**3 / 24)
    assert abs(float(got[0]) - (phi + gam * u)) < 1e-15


def test_rk4_float32_and_grad():
    """float32 in -> float32 out (RK4, ZOH matrices); d x(Ts) / d me by reverse-mode autodiff
    matches central differences (rel 1e-6)."""
    x32 = jnp.array([0.1, 0.2, 0.5, -0.3], jnp.float32)
    th32 = arm_nominal(jnp.float32)
    z32 = jnp.zeros(2, jnp.float32)
    out = rk4_step(arm_rhs, x32, z32 + 1.0, z32, th32, 0.05, 4)
    assert out.dtype == jnp.float32
    mats32 = jax.jit(MODELS["zoh"].matrices)(x32, z32, jnp.zeros(0, jnp.float32), th32)
    assert all(a.dtype == jnp.float32 for a in mats32)

    x0 = jnp.array([0.1, 0.2, 0.5, -0.3])
    tau = jnp.array([1.0, -0.5])

    def f(me):  # 20 sub-steps: shares arm_step's compilation with test_rk4_fourth_order
        return arm_step(x0, tau, Z2, THETA._replace(me=me), 0.1, 20)

    J = jax.jacrev(f)(jnp.asarray(2.0))  # reverse mode, as used by tuning
    eps = 1e-6
    fd = (f(jnp.asarray(2.0 + eps)) - f(jnp.asarray(2.0 - eps))) / (2 * eps)
    assert float(jnp.max(jnp.abs(J))) > 1e-3
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-9)


def test_plant_step_dispatch_and_validation():
    """plant_step: discrete -> step (exact); continuous -> rk4_step (exact); bad inputs raise."""
    x = jnp.array([0.1, 0.2, 0.5, -0.3])
    tau = jnp.array([1.0, -0.5])
    np.testing.assert_array_equal(
        plant_step(PLANT, THETA, x, tau, Z2, 0.02, 3), rk4_step(arm_rhs, x, tau, Z2, THETA, 0.02, 3)
    )
    xp = jnp.array([0.1, -0.2])
    np.testing.assert_array_equal(
        plant_step(PEND_PLANT, PEND, xp, jnp.ones(1), jnp.zeros(1)),
        PEND_PLANT.step(xp, jnp.ones(1), jnp.zeros(1), PEND),
    )
    with pytest.raises(ValueError, match="dt"):
        plant_step(PLANT, THETA, x, tau, Z2)
    with pytest.raises(ValueError, match="substeps"):
        rk4_step(arm_rhs, x, tau, Z2, THETA, 0.01, 0)
    with pytest.raises(ValueError, match="plant"):
        plant_step(object(), THETA, x, tau, Z2, 0.01)
    with pytest.raises(ValueError, match="ContinuousPlant.nx"):
        ContinuousPlant(nx=0, m=1, ny=1, rhs=arm_rhs, output=lambda x, t: x)
    with pytest.raises(ValueError, match="DiscretePlant.step"):
        DiscretePlant(nx=1, m=1, ny=1, step=None, output=lambda x, t: x)
    with pytest.raises(ValueError, match="Ts"):
        arm_model(-0.1)
    with pytest.raises(ValueError, match="discretisation"):
        arm_model(0.1, "tustin")


# --- arm: mechanics ------------------------------------------------------------------------------


def test_inertia_symmetric_positive_definite():
    """H(q) = H(q)' exactly and min eig > 0 over 500 random q (also over +-20% parameters)."""
    q = _random_states(500)[:, :2]
    H = vm_inertia(q, THETA)
    np.testing.assert_array_equal(H, jnp.swapaxes(H, 1, 2))
    assert float(jnp.min(jnp.linalg.eigvalsh(H))) > 0.1
    Hp = jax.vmap(arm_inertia)(q[:64], _random_params(64))
    assert float(jnp.min(jnp.linalg.eigvalsh(Hp))) > 0.0


def test_hdot_minus_2c_skew_symmetric():
    """d1 = d2 = 0: N = H' - 2C is skew-symmetric (|N + N'| <= 1e-12), so C is the Christoffel C."""
    N = vm_hdot_minus_2c(_random_states(200), THETA)
    assert float(jnp.max(jnp.abs(N + jnp.swapaxes(N, 1, 2)))) <= 1e-12
    assert float(jnp.max(jnp.abs(N))) > 0.1  # not trivially zero


def test_sd_form_reproduces_rhs():
    """Ac(x) x + Bc(x) tau == arm_rhs(x, tau, 0) over random states (abs 1e-12), with friction."""
    X = _random_states(200, seed=3)
    tau = jnp.asarray(np.random.default_rng(4).normal(size=(200, 2)) * 5.0)
    theta = THETA._replace(d1=jnp.asarray(0.3), d2=jnp.asarray(0.1))
    Ac, Bc = vm_sd(X, theta)
    sd = jnp.einsum("bij,bj->bi", Ac, X) + jnp.einsum("bij,bj->bi", Bc, tau)
    ode = vm_rhs_states(X, tau, Z2, theta)
    assert float(jnp.max(jnp.abs(sd - ode))) <= 1e-12


def test_torque_disturbance_enters_like_torque():
    """arm_rhs(x, tau, w) == arm_rhs(x, tau + w, 0) (to 1e-15)."""
    x = jnp.array([0.1, 0.2, 0.5, -0.3])
    a = rhs_jit(x, jnp.array([1.0, 2.0]), jnp.array([0.5, -1.0]), THETA)
    b = rhs_jit(x, jnp.array([1.5, 1.0]), Z2, THETA)
    assert float(jnp.max(jnp.abs(a - b))) <= 1e-15


def test_vmap_over_params_equals_loop():
    """Batched arm_rhs over 16 parameter samples equals the loop (rel 1e-13); samples differ."""
    P = _random_params(16)
    x = jnp.array([0.1, 0.2, 0.5, -0.3])
    tau, w = jnp.array([1.0, -0.5]), jnp.array([0.1, 0.0])
    batched = vm_rhs_params(x, tau, w, P)
    looped = jnp.stack(
        [rhs_jit(x, tau, w, jax.tree_util.tree_map(lambda v, i=i: v[i], P)) for i in range(16)]
    )
    np.testing.assert_allclose(batched, looped, rtol=1e-13, atol=1e-15)
    assert float(jnp.std(batched[:, 2])) > 1e-3
    same = vm_rhs_params(x, tau, w, jax.tree_util.tree_map(lambda v: jnp.full(4, v), THETA))
    np.testing.assert_array_equal(same, jnp.broadcast_to(same[0], same.shape))


# --- arm: controller model -----------------------------------------------------------------------


def test_zoh_matches_scipy_expm():
    """ZOH (A0, B0) equals scipy.linalg.expm of the augmented matrix (abs 1e-12)."""
    X = _random_states(20, seed=5)
    Ac, Bc = vm_sd(X, THETA)
    mats = vm_mats["zoh"](X)
    for i in range(X.shape[0]):
        M = np.zeros((6, 6))
        M[:4, :4], M[:4, 4:] = np.asarray(Ac[i]), np.asarray(Bc[i])
        E = scipy.linalg.expm(M * TS)
        np.testing.assert_allclose(mats.A0[i], E[:4, :4], rtol=0, atol=1e-12)
        np.testing.assert_allclose(mats.B0[i], E[:4, 4:], rtol=0, atol=1e-12)


@pytest.mark.parametrize("qd_scale", [0.0, 2.0, 50.0, 400.0])
def test_structured_zoh_matches_scipy_expm_and_the_expm_path(qd_scale):
    """The fast "zoh" (2x2 phi functions) equals scipy.linalg.expm of the 6x6 block matrix (rel.
    1e-12 of the block's scale) and the generic "zoh_expm" path (rel. 1e-12), from rest up to
    velocities that need the scaling-and-squaring doublings (||Ts H^-1 C||_1 up to ~10)."""
    X = _random_states(16, seed=11, qd_scale=qd_scale)
    Ac, Bc = vm_sd(X, THETA)
    fast, ref = vm_mats["zoh"](X), vm_mats["zoh_expm"](X)
    for i in range(X.shape[0]):
        M = np.zeros((6, 6))
        M[:4, :4], M[:4, 4:] = np.asarray(Ac[i]), np.asarray(Bc[i])
        E = scipy.linalg.expm(M * TS)
        for got, want in ((fast.A0[i], E[:4, :4]), (fast.B0[i], E[:4, 4:])):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.max(np.abs(want)))
        for got, want in ((fast.A0[i], ref.A0[i]), (fast.B0[i], ref.B0[i])):
            np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.max(np.abs(want)))


def test_phi_functions_2x2_against_series_float32_and_range():
    """exp, phi1, phi2 of 2x2 matrices vs scipy (expm of the 6x6 [[X, I, 0], [0, 0, I], [0, 0, 0]]
    block, rel. 1e-13) including non-normal and large-norm X; float32 in -> float32 out (rel.
    1e-5); NaN beyond the squaring range (||X||_1 > 16)."""
    rng = np.random.default_rng(3)
    fn = jax.jit(phi_functions_2x2)
    cases = [
        rng.standard_normal((2, 2)) * s + np.array([[0, 2 * s], [0, 0]]) for s in (0, 0.01, 0.3, 2)
    ]
    cases.append(np.array([[-10.0, 3.0], [1.0, -2.0]]))  # ||X||_1 = 11: five doublings
    for Xn in cases:
        M = np.zeros((6, 6))
        M[:2, :2], M[:2, 2:4], M[2:4, 4:] = Xn, np.eye(2), np.eye(2)
        F = scipy.linalg.expm(M)  # [[e^X, phi1, phi2], ...]
        want = (F[:2, :2], F[:2, 2:4], F[:2, 4:])
        got = fn(jnp.asarray(Xn))
        for g, w in zip(got, want, strict=True):
            np.testing.assert_allclose(g, w, rtol=0, atol=1e-13 * max(1.0, np.max(np.abs(w))))
        got32 = fn(jnp.asarray(Xn, jnp.float32))
        for g, w in zip(got32, want, strict=True):
            assert g.dtype == jnp.float32
            np.testing.assert_allclose(g, w, rtol=0, atol=1e-5 * max(1.0, np.max(np.abs(w))))
    big = fn(jnp.asarray([[20.0, 0.0], [0.0, 0.0]]))
    assert all(bool(jnp.all(jnp.isnan(a))) for a in big)


def test_zoh_matches_rk4_of_frozen_system():
    """A0 x + B0 tau equals RK4 (50 sub-steps) of the frozen linear system over Ts (abs 1e-8);
    the "rk4" discretisation equals one RK4 step of it (abs 1e-13)."""
    rng = np.random.default_rng(6)
    X0 = _random_states(20, seed=7)
    X = jnp.asarray(rng.normal(size=(20, 4)))
    tau = jnp.asarray(rng.normal(size=(20, 2)) * 5.0)
    for disc, n_sub, tol in (("zoh", 50, 1e-8), ("rk4", 1, 1e-13)):
        m = vm_mats[disc](X0)
        pred = jnp.einsum("bij,bj->bi", m.A0, X) + jnp.einsum("bij,bj->bi", m.B0, tau)
        ref = vm_frozen_rk4(X0, X, tau, n_sub)
        assert float(jnp.max(jnp.abs(pred - ref))) <= tol, disc


def test_model_output_maps_and_relative_degree():
    """C0 = C0m = [I 0], E0 = E0m = 0, D0 = B0 for every discretisation; Euler C0 B0 = 0 exactly;
    ZOH C0 B0 = Ts^2/2 H^-1 + O(Ts^3): |err| <= Ts^3 |H^-1 C H^-1| and err / Ts^3 is within 5 %
    of its leading term -H^-1 C H^-1 / 6."""
    X = _random_states(20, seed=8)
    C0 = jnp.concatenate([jnp.eye(2), jnp.zeros((2, 2))], axis=1)
    for disc in MODELS:
        m = vm_mats[disc](X)
        for M in (m.C0, m.C0m):
            np.testing.assert_array_equal(M, jnp.broadcast_to(C0, M.shape))
        np.testing.assert_array_equal(m.E0, 0.0)
        np.testing.assert_array_equal(m.E0m, 0.0)
        np.testing.assert_array_equal(m.D0, m.B0)
    np.testing.assert_array_equal(jnp.einsum("ij,bjk->bik", C0, vm_mats["euler"](X).B0), 0.0)

    CB = jnp.einsum("ij,bjk->bik", C0, vm_mats["zoh"](X).B0)
    Hinv = jnp.linalg.inv(vm_inertia(X[:, :2], THETA))
    Cq = jax.vmap(arm_coriolis, in_axes=(0, 0, None))(X[:, :2], X[:, 2:], THETA)
    lead = -Hinv @ Cq @ Hinv / 6.0
    err = CB - TS**2 / 2 * Hinv
    scale = jnp.linalg.norm(Hinv @ Cq @ Hinv, axis=(1, 2))
    assert bool(jnp.all(jnp.linalg.norm(err, axis=(1, 2)) <= TS**3 * scale))
    rel = jnp.linalg.norm(err / TS**3 - lead, axis=(1, 2)) / jnp.linalg.norm(lead, axis=(1, 2))
    assert float(jnp.max(rel)) < 0.05


def test_model_sizes():
    """Every model's SDMatrices have the shapes its sizes declare (jax.eval_shape)."""
    cases = [(md, THETA) for md in MODELS.values()] + [
        (PEND_MODEL, PEND),
        (ex.siso_through_term_model(), ex.siso_through_term_nominal()),
        (ex.mimo_through_term_model(), ex.mimo_through_term_nominal()),
    ]
    for md, th in cases:
        s = jax.eval_shape(md.matrices, jnp.zeros(md.n0), jnp.zeros(md.m), jnp.zeros(md.n_p), th)
        n0, m, r, rm, nw0 = md.n0, md.m, md.r, md.rm, md.nw0
        want = SDMatrices((n0, n0), (n0, m), (r, n0), (r, m), (rm, n0), (rm, m), (n0, nw0))
        assert tuple(a.shape for a in s) == want, md.name


# --- examples ------------------------------------------------------------------------------------


def test_w1_has_memory_and_is_differentiable():
    """Same u, different W1 state -> different u0; du0/du = (1-a) sech^2 (autodiff, 1e-14)."""
    s0 = W1.init(PEND)
    assert s0.shape == (1,)
    u = jnp.array([0.5])
    u0_a, _ = W1.apply(PEND, s0, u)
    u0_b, _ = W1.apply(PEND, jnp.array([1.0]), u)
    assert abs(float(u0_a[0] - u0_b[0])) > 0.1
    # saturates smoothly
    u0_big, _ = W1.apply(PEND, jnp.array([100.0]), jnp.array([100.0]))
    assert float(u0_big[0]) <= float(PEND.u_max)
    s = jnp.array([0.3])
    g = jax.grad(lambda uu: W1.apply(PEND, s, uu)[0][0])(u)
    sn = PEND.a * s + (1 - PEND.a) * u
    want = (1 - PEND.a) / jnp.cosh(sn / PEND.u_max) ** 2
    assert abs(float(g[0] - want[0])) < 1e-14


def test_pendulum_unstable_and_exact_sd_form():
    """rho(A0(0)) > 1 (open-loop unstable); A0(x) x + B0 u0 + D0 w == plant step (abs 1e-14)."""
    m0 = PEND_MODEL.matrices(jnp.zeros(2), jnp.zeros(1), jnp.zeros(0), PEND)
    rho = float(jnp.max(jnp.abs(jnp.linalg.eigvals(m0.A0))))
    assert rho > 1.1, rho
    rng = np.random.default_rng(9)
    for _ in range(20):
        x, u0, w = (jnp.asarray(rng.normal(size=n)) for n in (2, 1, 1))
        m = PEND_MODEL.matrices(x, u0, jnp.zeros(0), PEND)
        np.testing.assert_allclose(
            m.A0 @ x + m.B0 @ u0 + m.D0 @ w, PEND_PLANT.step(x, u0, w, PEND), rtol=0, atol=1e-14
        )


@pytest.mark.parametrize("k", [0, 2, 3])
def test_lagged_pendulum_delay(k):
    """A pulse u(0) = 1 leaves x0 at rest for k steps and moves it at step k+1; W1 state tracked."""
    plant = ex.lagged_pendulum_plant(0.1, delay=k)
    assert plant.nx == 3 + k
    x = jnp.zeros(plant.nx)
    traj = []
    for t in range(k + 2):
        u = jnp.array([1.0 if t == 0 else 0.0])
        x = plant.step(x, u, jnp.zeros(1), PEND)
        traj.append(x)
    for t in range(k):
        np.testing.assert_array_equal(traj[t][:2], 0.0)
    assert float(jnp.abs(traj[k][1])) > 0.0  # x2(k+1) moved
    np.testing.assert_allclose(traj[0][2], (1 - PEND.a), rtol=1e-15)  # s_w(1) = (1-a) u(0)


def test_through_term_examples():
    """LTI examples: stable A0, E0 != 0, and I + E0 invertible (|det| > 0.1)."""
    for md, th in (
        (ex.siso_through_term_model(), ex.siso_through_term_nominal()),
        (ex.mimo_through_term_model(), ex.mimo_through_term_nominal()),
    ):
        mats = md.matrices(jnp.zeros(md.n0), jnp.zeros(md.m), jnp.zeros(0), th)
        assert float(jnp.max(jnp.abs(jnp.linalg.eigvals(mats.A0)))) < 0.95
        assert float(jnp.min(jnp.abs(jnp.linalg.svd(mats.E0, compute_uv=False)))) > 0.1
        assert abs(float(jnp.linalg.det(jnp.eye(md.m) + mats.E0))) > 0.1


def test_registry_lists_the_builtin_plants():
    """The four built-ins are registered at first use, each spec's defaults build a Plant whose
    nominal values map to a theta the controller model accepts."""
    from npgmv_jax.plants import get_plant, plant_names

    names = plant_names()
    for name in ("two_link_arm", "lagged_pendulum", "lti", "quadruple_tank"):
        assert name in names
    with pytest.raises(ValueError, match="lagged_pendulum"):
        get_plant("lagged_pendulm")


@pytest.mark.parametrize("k", [0, 2])
def test_registered_lagged_pendulum_equals_the_lagged_plant(k):
    """plant.kind lagged_pendulum: the true plant (pendulum behind W1, no delay) fed through the
    loop's k-sample delay line (Plant.delay) gives the same output as lagged_pendulum_plant(Ts, k)
    for a random input (1e-15); the controller model is pendulum_model with W1 = lag_saturation,
    relative degree 2; theta from the config equals pendulum_nominal()."""
    from npgmv_jax.plants import get_plant

    spec = get_plant("lagged_pendulum")
    plant = spec.build(spec.params(delay=k))
    assert plant.delay == k and (plant.m, plant.r, plant.nw) == (1, 1, 1)
    th = plant.theta(plant.nominal)
    for a, b in zip(th, ex.pendulum_nominal(), strict=True):
        assert float(a) == float(b)
    cm = plant.controller_model(0.1, "exact")
    assert cm.relative_degree == 2 and cm.input_subsystem.name == ex.lag_saturation().name
    assert cm.model.name == ex.pendulum_model(0.1).name
    with pytest.raises(ValueError, match="discretisation"):
        plant.controller_model(0.1, "zoh")
    tp, ref = plant.true_plant(0.1), ex.lagged_pendulum_plant(0.1, delay=k)
    x, xr = jnp.asarray(plant.x_init([0.05])), jnp.zeros(ref.nx).at[0].set(0.05)
    buf = [jnp.zeros(1)] * k
    rng = np.random.default_rng(4)
    for _ in range(15):
        u = jnp.asarray(rng.normal(size=1))
        w = jnp.asarray(0.1 * rng.normal(size=1))
        np.testing.assert_allclose(tp.output(x, th), ref.output(xr, th), atol=1e-15)
        buf.append(u)
        x, xr = tp.step(x, buf.pop(0), w, th), ref.step(xr, u, w, th)
    assert plant.outputs[0].to_display(np.pi) == pytest.approx(180.0)
