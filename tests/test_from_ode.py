"""from_ode (npgmv_jax/plants/from_ode.py): the exact factorisation against the ODE (1e-12), against
the hand-written arm form (96), its discretisations against SciPy, drift handling, validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from npgmv_jax.plants.arm import arm_nominal, arm_rhs, arm_sd_continuous
from npgmv_jax.plants.from_ode import (
    exact_factorisation,
    from_ode,
    gauss_legendre_01,
    model_relative_degree,
)

ARM = arm_nominal()


def _arm_f(x, u, theta):
    return arm_rhs(x, u, jnp.zeros(2, x.dtype), theta)


def _poly_f(degree):
    """A random polynomial vector field of total degree ``degree`` in (x (3,), u (2,))."""
    rng = np.random.default_rng(degree)
    W = [jnp.asarray(rng.normal(size=(3, 5))) for _ in range(degree)]

    def f(x, u, theta):
        z = jnp.concatenate([x, u])
        out, p = jnp.zeros(3, z.dtype), jnp.ones(5, z.dtype)
        for k in range(degree):  # sum_k W_k (z * z^k-ish): degree k+1 terms
            p = p * z if k else z
            out = out + W[k] @ p
        return out + theta * jnp.sum(z) ** degree * jnp.ones(3)

    return f


def _residual(f, n_nodes, X, U, theta, x_eq, u_eq):
    fac = jax.jit(jax.vmap(exact_factorisation(f, n_nodes), in_axes=(None, None, 0, 0, None)))
    A, B = fac(x_eq, u_eq, X, U, theta)
    lhs = jnp.einsum("bij,bj->bi", A, X) + jnp.einsum("bij,bj->bi", B, U)
    fx = jax.vmap(lambda dx, du: f(x_eq + dx, u_eq + du, theta) - f(x_eq, u_eq, theta))(X, U)
    return float(jnp.max(jnp.abs(lhs - fx))), float(jnp.max(jnp.abs(fx)))


def test_gauss_legendre_nodes_integrate_polynomials():
    """n nodes on [0, 1] integrate s^j exactly (1e-14) for j <= 2n - 1, not for j = 2n."""
    s, w = gauss_legendre_01(3)
    assert abs(w.sum() - 1.0) < 1e-15
    for j in range(6):
        assert abs(w @ s**j - 1.0 / (j + 1)) < 1e-14
    assert abs(w @ s**6 - 1.0 / 7) > 1e-6
    with pytest.raises(ValueError, match="n_nodes"):
        gauss_legendre_01(0)


@pytest.mark.parametrize("degree", [2, 3, 4])
def test_factorisation_exact_for_polynomials(degree):
    """A degree-p polynomial f: the derivative along the segment has degree p - 1 in s, so 2 nodes
    (exact to degree 3) reproduce f(x_eq + dx, u_eq + du) - f(x_eq, u_eq) = A dx + B du to 1e-12
    (relative to |f|) at 50 random points; 1 node does not for p >= 3."""
    f = _poly_f(degree)
    rng = np.random.default_rng(10 + degree)
    X, U = jnp.asarray(rng.normal(size=(50, 3))), jnp.asarray(rng.normal(size=(50, 2)))
    x_eq, u_eq = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal(size=2))
    err, scale = _residual(f, 2, X, U, 0.3, x_eq, u_eq)
    assert err < 1e-12 * max(scale, 1.0), (err, scale)
    if degree >= 3:
        err1, _ = _residual(f, 1, X, U, 0.3, x_eq, u_eq)
        assert err1 > 1e-3 * scale


@pytest.mark.parametrize(("spread", "n_nodes"), [(1.0, 16), (2.0, 32)])
def test_factorisation_reproduces_arm_ode(spread, n_nodes):
    """The arm (trigonometric, rational in cos q2): A dx + B du equals the ODE right-hand side to
    1e-12 at 50 random states (|q|, |q'| <= spread) and torques (|tau| <= 5), x_eq = u_eq = 0
    (convergence is exponential in the nodes: 1e-5 at 12 nodes for spread 2)."""
    rng = np.random.default_rng(1)
    X = jnp.asarray(rng.uniform(-spread, spread, (50, 4)))
    U = jnp.asarray(rng.uniform(-5, 5, (50, 2)))
    err, scale = _residual(_arm_f, n_nodes, X, U, ARM, jnp.zeros(4), jnp.zeros(2))
    assert err < 1e-12 * scale, (err, scale)


def test_factorisation_vs_hand_written_arm_form():
    """SD factorisations are not unique: the exact one and the hand-written form (96)
    ``Ac(x) x + Bc(x) tau`` both reproduce the arm ODE (1e-12) but differ as matrices (by more
    than 1e-2 at random states); at the origin both are the Jacobian (1e-12)."""
    fac = jax.jit(exact_factorisation(_arm_f, 24))
    sd_hand, f_arm = jax.jit(arm_sd_continuous), jax.jit(_arm_f)
    rng = np.random.default_rng(2)
    for _ in range(10):
        x = jnp.asarray(rng.uniform(-1.5, 1.5, 4))
        tau = jnp.asarray(rng.uniform(-5, 5, 2))
        A, B = fac(jnp.zeros(4), jnp.zeros(2), x, tau, ARM)
        Ah, Bh = sd_hand(x, ARM)
        f = f_arm(x, tau, ARM)
        assert float(jnp.max(jnp.abs(A @ x + B @ tau - f))) < 1e-12 * float(jnp.max(jnp.abs(f)))
        assert float(jnp.max(jnp.abs(Ah @ x + Bh @ tau - f))) < 1e-12 * float(jnp.max(jnp.abs(f)))
        assert float(jnp.max(jnp.abs(A - Ah))) > 1e-2
    A0, B0 = fac(jnp.zeros(4), jnp.zeros(2), jnp.zeros(4), jnp.zeros(2), ARM)
    Ah0, Bh0 = sd_hand(jnp.zeros(4), ARM)
    Jx, Ju = jax.jacfwd(_arm_f, argnums=(0, 1))(jnp.zeros(4), jnp.zeros(2), ARM)
    for a, b in ((A0, Jx), (Ah0, Jx), (B0, Ju), (Bh0, Ju)):
        assert float(jnp.max(jnp.abs(a - b))) < 1e-12


def _pendulum_f(x, u, theta):
    """Continuous pendulum with a cubic spring: x' = [x2, -w2 sin x1 - c x2 - k x1^3 + b u]."""
    return jnp.stack(
        [x[1], -theta * jnp.sin(x[0]) - 0.3 * x[1] - 0.5 * x[0] ** 3 + 2.0 * u[0] * (1 + x[0] ** 2)]
    )


@pytest.mark.parametrize("disc", ["zoh", "euler"])
def test_model_discretisation_vs_scipy(disc):
    """matrices(x0, u0_delayed): the frozen exact factorisation at (x0, u0_delayed), discretised by
    ZOH (scipy.linalg.expm of the block matrix, 1e-12) or Euler; C0 = C0m = C, E0 = 0, D0 = B0."""
    x_eq, u_eq = np.array([0.3, 0.0]), np.array([0.5])
    Ts = 0.1
    model = from_ode(_pendulum_f, x_eq, u_eq, Ts=Ts, output=[[1.0, 0.0]], discretisation=disc)
    assert (model.n0, model.m, model.r, model.rm, model.nw0, model.n_p) == (2, 1, 1, 1, 1, 0)
    x0, du = jnp.array([0.2, -0.4]), jnp.array([0.7])
    M = jax.jit(model.matrices)(x0, du, jnp.zeros(0), 4.0)
    A, B = exact_factorisation(_pendulum_f, 8)(x_eq, u_eq, x0, du, 4.0)
    A, B = np.asarray(A), np.asarray(B)
    if disc == "zoh":
        E = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * Ts)
        A0, B0 = E[:2, :2], E[:2, 2:]
    else:
        A0, B0 = np.eye(2) + Ts * A, Ts * B
    np.testing.assert_allclose(M.A0, A0, atol=1e-12)
    np.testing.assert_allclose(M.B0, B0, atol=1e-12)
    np.testing.assert_allclose(M.D0, B0, atol=1e-12)
    np.testing.assert_array_equal(M.C0, [[1.0, 0.0]])
    np.testing.assert_array_equal(M.C0m, M.C0)
    np.testing.assert_array_equal(M.E0, [[0.0]])
    # the matrices depend on the delayed input deviation (B contains (1 + x1^2) u)
    M2 = jax.jit(model.matrices)(x0, du + 1.0, jnp.zeros(0), 4.0)
    assert float(jnp.max(jnp.abs(M2.A0 - M.A0))) > 1e-4
    assert model_relative_degree(model, 4.0) == (1 if disc == "zoh" else 2)


def test_drift_ignore_and_state():
    """A non-equilibrium point (f0 = f(x_eq, u_eq) != 0): "ignore" models f - f0 (1e-12);
    "state" appends c = 1 and its ZOH step equals scipy's expm of [[A, f0, B], [0, 0, 0]] (1e-12),
    i.e. the exact frozen step of x' = f0 + A dx + B du; initial_state appends the 1."""
    x_eq, u_eq = np.array([0.3, 0.1]), np.array([0.2])
    f0 = np.asarray(_pendulum_f(jnp.asarray(x_eq), jnp.asarray(u_eq), 4.0))
    assert np.max(np.abs(f0)) > 0.1
    dx, du = jnp.array([0.1, -0.2]), jnp.array([0.3])
    ign = from_ode(_pendulum_f, x_eq, u_eq, Ts=0.05)
    want = _pendulum_f(x_eq + dx, u_eq + du, 4.0) - f0
    assert float(jnp.max(jnp.abs(ign.deviation_rhs(dx, du, 4.0) - want))) < 1e-12
    A, B = ign.continuous(dx, du, 4.0)
    assert float(jnp.max(jnp.abs(A @ dx + B @ du - want))) < 1e-12
    np.testing.assert_allclose(ign.f0(4.0), f0, atol=1e-15)
    st = from_ode(_pendulum_f, x_eq, u_eq, Ts=0.05, drift="state")
    assert (st.n0, st.nx) == (3, 2)
    np.testing.assert_array_equal(st.initial_state(dx), [0.1, -0.2, 1.0])
    M = jax.jit(st.matrices)(jnp.asarray(st.initial_state(dx)), du, jnp.zeros(0), 4.0)
    A, B = np.asarray(A), np.asarray(B)
    blk = np.zeros((4, 4))
    blk[:2, :2], blk[:2, 2], blk[:2, 3:] = np.asarray(A), f0, B
    E = scipy.linalg.expm(blk * 0.05)
    np.testing.assert_allclose(M.A0, E[:3, :3], atol=1e-12)
    np.testing.assert_allclose(M.B0, E[:3, 3:], atol=1e-12)
    np.testing.assert_array_equal(M.C0, np.eye(2, 3))
    assert float(jnp.max(jnp.abs(st.deviation_rhs(dx, du, 4.0) - (want + f0)))) < 1e-12


def test_nonlinear_output_and_disturbance_matrix():
    """output = h(x): C0(dx) dx = h(x_eq + dx) - h(x_eq) (1e-12); a continuous G discretised with
    B by ZOH (scipy, 1e-12); the sizes are inferred."""
    h = lambda x, theta: jnp.stack([jnp.sin(x[0]) + x[1] ** 2])
    G = np.array([[0.0, 1.0], [1.0, 0.5]])
    x_eq, u_eq = np.array([0.0, 0.0]), np.array([0.0])
    model = from_ode(_pendulum_f, x_eq, u_eq, Ts=0.1, output=h, measured=None, disturbance=G)
    assert (model.r, model.rm, model.nw0) == (1, 1, 2)
    dx = jnp.array([0.4, -0.3])
    M = jax.jit(model.matrices)(dx, jnp.zeros(1), jnp.zeros(0), 4.0)
    assert abs(float((M.C0 @ dx)[0] - (h(dx, None) - h(jnp.zeros(2), None))[0])) < 1e-12
    A, B = (np.asarray(x) for x in model.continuous(dx, jnp.zeros(1), 4.0))
    blk = np.zeros((5, 5))
    blk[:2, :2], blk[:2, 2:3], blk[:2, 3:] = A, B, G
    E = scipy.linalg.expm(blk * 0.1)
    np.testing.assert_allclose(M.D0, E[:2, 3:], atol=1e-12)
    np.testing.assert_allclose(M.B0, E[:2, 2:3], atol=1e-12)


def test_float32_jit_vmap_and_grad():
    """float32 in, float32 out; vmap over states; grad through the ZOH w.r.t. theta is finite and
    matches a central difference (2e-2 relative, float32)."""
    model = from_ode(_pendulum_f, np.zeros(2), np.zeros(1), Ts=0.1)
    X = jnp.asarray(np.random.default_rng(3).normal(size=(5, 2)), jnp.float32)
    M = jax.jit(jax.vmap(model.matrices, (0, None, None, None)))(
        X, jnp.zeros(1, jnp.float32), jnp.zeros(0, jnp.float32), jnp.float32(4.0)
    )
    assert M.A0.dtype == jnp.float32 and M.A0.shape == (5, 2, 2)
    loss = jax.jit(
        lambda th: jnp.sum(
            model.matrices(X[0], jnp.zeros(1, jnp.float32), jnp.zeros(0, jnp.float32), th).A0
        )
    )
    g = float(jax.jit(jax.grad(loss))(jnp.float32(4.0)))
    fd = (float(loss(jnp.float32(4.01))) - float(loss(jnp.float32(3.99)))) / 0.02
    assert np.isfinite(g) and abs(g - fd) < 2e-2 * abs(fd)


def test_validation_messages():
    f = _pendulum_f
    with pytest.raises(ValueError, match="Ts"):
        from_ode(f, np.zeros(2), np.zeros(1), Ts=0.0)
    with pytest.raises(ValueError, match="discretisation"):
        from_ode(f, np.zeros(2), np.zeros(1), Ts=0.1, discretisation="rk4")
    with pytest.raises(ValueError, match="drift"):
        from_ode(f, np.zeros(2), np.zeros(1), Ts=0.1, drift="zero")
    with pytest.raises(ValueError, match="output"):
        from_ode(f, np.zeros(2), np.zeros(1), Ts=0.1, output=np.eye(3))
    with pytest.raises(ValueError, match="disturbance"):
        from_ode(f, np.zeros(2), np.zeros(1), Ts=0.1, disturbance=np.eye(3))
    with pytest.raises(ValueError, match="x_eq"):
        from_ode(f, [np.nan, 0.0], np.zeros(1), Ts=0.1)
    with pytest.raises(ValueError, match="vanishes"):
        model_relative_degree(
            from_ode(f, np.zeros(2), np.zeros(1), Ts=0.1, output=[[0.0, 0.0]]), 4.0
        )
