"""LTI conveniences (npgmv_jax/plants/lti.py): c2d against scipy.signal.cont2discrete, lti_ss /
lti_tf against SciPy simulations, the registered ``lti`` plant, error_weighting_static(r=)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from npgmv_jax.model import error_weighting_static
from npgmv_jax.plants import get_plant
from npgmv_jax.plants.lti import LTIConfigParams, c2d, lti_ss, lti_tf
from npgmv_jax.simulate import ContinuousPlant, DiscretePlant, plant_step
from npgmv_jax.stability import transmission_zeros


def _random_ss(n, m, seed, scale=1.0):
    rng = np.random.default_rng(seed)
    return scale * rng.normal(size=(n, n)), rng.normal(size=(n, m))


@pytest.mark.parametrize("method", ["zoh", "euler"])
@pytest.mark.parametrize(("n", "m", "Ts", "scale"), [(3, 2, 0.1, 1.0), (5, 1, 0.7, 3.0)])
def test_c2d_vs_scipy(method, n, m, Ts, scale):
    """c2d equals scipy.signal.cont2discrete ("zoh" / "euler") to 1e-12 relative, including a
    block norm ||[A B] Ts||_1 > 16 (more squarings than the default six)."""
    A, B = _random_ss(n, m, n + m, scale)
    Ad, Bd = c2d(A, B, Ts, method)
    ref = scipy.signal.cont2discrete((A, B, np.eye(n), np.zeros((n, m))), Ts, method=method)
    np.testing.assert_allclose(Ad, ref[0], rtol=1e-12, atol=1e-12 * np.abs(ref[0]).max())
    np.testing.assert_allclose(Bd, ref[1], rtol=1e-12, atol=1e-12 * np.abs(ref[1]).max())


def test_c2d_traced_vmapped_float32():
    """c2d under jit + vmap over matrices equals the per-sample loop (1e-12); float32 stays float32
    and agrees with float64 to 1e-5."""
    A, B = _random_ss(3, 2, 7)
    As = jnp.asarray(A)[None] * jnp.linspace(0.5, 1.5, 4)[:, None, None]
    f = jax.jit(jax.vmap(lambda a: c2d(a, jnp.asarray(B), 0.2)))
    Ad, Bd = f(As)
    for i in range(4):
        a1, b1 = c2d(np.asarray(As[i]), B, 0.2)
        np.testing.assert_allclose(Ad[i], a1, atol=1e-12)
        np.testing.assert_allclose(Bd[i], b1, atol=1e-12)
    a32, _ = c2d(jnp.asarray(A, jnp.float32), jnp.asarray(B, jnp.float32), 0.2)
    assert a32.dtype == jnp.float32
    np.testing.assert_allclose(a32, c2d(A, B, 0.2)[0], atol=1e-5)
    with pytest.raises(ValueError, match="method"):
        c2d(A, B, 0.1, "tustin")
    with pytest.raises(ValueError, match="Ts"):
        c2d(A, B, -0.1)


def test_lti_ss_defaults_and_continuous():
    """lti_ss: measured = controlled (C0m = C, E0m = D), D0 = B0, sizes from the matrices; a
    continuous model is the ZOH of (A, B) (scipy, 1e-12), a continuous G is discretised with B."""
    A, B = _random_ss(3, 2, 3)
    C, D = np.array([[1.0, 0.0, 0.0]]), np.array([[0.5, 0.0]])
    model, th = lti_ss(A, B, C, D)
    assert (model.n0, model.m, model.r, model.rm, model.nw0) == (3, 2, 1, 1, 2)
    np.testing.assert_array_equal(th.C0m, C)
    np.testing.assert_array_equal(th.E0m, D)
    np.testing.assert_array_equal(th.D0, B)
    mats = model.matrices(jnp.zeros(3), jnp.zeros(2), jnp.zeros(0), th)
    np.testing.assert_array_equal(mats.A0, A)
    G = np.array([[1.0], [0.0], [0.0]])
    model_c, thc = lti_ss(A, B, C, continuous=True, Ts=0.1, G=G)
    ref = scipy.signal.cont2discrete((A, np.hstack([B, G]), C, np.zeros((1, 3))), 0.1)
    np.testing.assert_allclose(thc.A0, ref[0], atol=1e-12)
    np.testing.assert_allclose(thc.B0, ref[1][:, :2], atol=1e-12)
    np.testing.assert_allclose(thc.D0, ref[1][:, 2:], atol=1e-12)
    assert model_c.nw0 == 1
    with pytest.raises(ValueError, match="Ts"):
        lti_ss(A, B, C, continuous=True)
    with pytest.raises(ValueError, match="C: expected 3 columns"):
        lti_ss(A, B, np.eye(2))
    with pytest.raises(ValueError, match="D: expected shape"):
        lti_ss(A, B, C, np.zeros((2, 2)))


def _impulse(th, T):
    """Markov parameters E, C B, C A B, ... of the SDMatrices th (T of them), (T, r, m)."""
    A, B, C, E = (np.asarray(x) for x in (th.A0, th.B0, th.C0, th.E0))
    out, G = [E], B
    for _ in range(T - 1):
        out.append(C @ G)
        G = A @ G
    return np.array(out)


def test_lti_tf_siso_and_mimo_vs_scipy():
    """lti_tf: the impulse response of the realisation equals scipy.signal.dimpulse of each
    transfer function element (descending powers of z) to 1e-12; continuous elements are
    discretised (cont2discrete of tf2ss, 1e-12)."""
    num, den = [1.0, -2.3], [1.0, -0.8]
    _, th = lti_tf(num, den)
    h = _impulse(th, 12)[:, 0, 0]
    _, (ref,) = scipy.signal.dimpulse((num, den, 1.0), n=12)
    np.testing.assert_allclose(h, ref[:, 0], atol=1e-12)
    nums = [[[0.5], [1.0, 0.2]], [[0.0, 1.0], [2.0]]]
    dens = [[[1.0, -0.5], [1.0, -0.3, 0.02]], [[1.0, 0.4], [1.0, 0.1]]]
    model, th = lti_tf(nums, dens)
    assert (model.m, model.r, model.n0) == (2, 2, 5)
    H = _impulse(th, 10)
    for i in range(2):
        for j in range(2):
            num_ij = np.trim_zeros(np.asarray(nums[i][j]), "f")  # scipy warns on a leading 0
            _, (ref,) = scipy.signal.dimpulse((num_ij, dens[i][j], 1.0), n=10)
            np.testing.assert_allclose(H[:, i, j], ref[:, 0], atol=1e-12)
    _, thc = lti_tf([2.0], [1.0, 3.0], continuous=True, Ts=0.1)
    ref = scipy.signal.cont2discrete(scipy.signal.tf2ss([2.0], [1.0, 3.0]), 0.1)
    np.testing.assert_allclose(thc.A0, ref[0], atol=1e-12)
    with pytest.raises(ValueError, match="proper"):
        lti_tf([1.0, 0.0, 0.0], [1.0, 0.5])


def test_error_weighting_static_r():
    """error_weighting_static: a scalar with r -> r x r diagonal, a vector -> diagonal, a matrix as
    is; the old positional dtype still works; mismatched r is an error naming Ep."""
    assert error_weighting_static(2.0, r=3).Ep.tolist() == (2.0 * np.eye(3)).tolist()
    assert error_weighting_static([1.0, 2.0]).Ep.tolist() == [[1.0, 0.0], [0.0, 2.0]]
    assert error_weighting_static(3.0).Ep.shape == (1, 1)
    Pc = error_weighting_static(np.eye(2), jnp.float32)
    assert Pc.Ep.dtype == jnp.float32 and Pc.Bp.shape == (0, 2) and Pc.Cp.shape == (2, 0)
    assert error_weighting_static(np.ones((1, 2)), r=2, dtype=jnp.float32).Ep.shape == (1, 2)
    with pytest.raises(ValueError, match="Ep"):
        error_weighting_static([1.0, 2.0], r=3)
    with pytest.raises(ValueError, match="Ep"):
        error_weighting_static(np.eye(2), r=3)


def test_registered_lti_plant_continuous():
    """plant.kind lti (continuous): the true plant is x' = A x + B u + G w (one RK4 step vs the
    exact ZOH for constant u, 1e-9 at Ts = 0.01 with 4 sub-steps), the controller's zoh model is
    c2d of the config's matrices (1e-12), theta is the matrices, relative degree 1; the analysis
    reports the poles and the transmission zero of (s + 3)/((s + 1)(s + 2))."""
    spec = get_plant("lti")
    A = [[0.0, 1.0], [-2.0, -3.0]]
    params = spec.params(A=A, B=[[0.0], [1.0]], C=[[3.0, 1.0]], output_names=["pos"])
    plant = spec.build(params)
    assert (plant.m, plant.r, plant.nw) == (1, 1, 1) and plant.outputs[0].name == "pos"
    th = plant.theta(plant.nominal)
    tp = plant.true_plant(0.01)
    assert isinstance(tp, ContinuousPlant)
    x = jnp.array([0.3, -0.1])
    xn = plant_step(tp, th, x, jnp.array([1.0]), jnp.zeros(1), 0.01, 4)
    Ad, Bd = c2d(np.asarray(A), np.array([[0.0], [1.0]]), 0.01)
    np.testing.assert_allclose(xn, Ad @ x + Bd[:, 0], atol=1e-9)
    cm = plant.controller_model(0.01, "zoh")
    assert cm.relative_degree == 1 and cm.input_subsystem is None
    mats = cm.model.matrices(jnp.zeros(2), jnp.zeros(1), jnp.zeros(0), th)
    np.testing.assert_allclose(mats.A0, Ad, atol=1e-12)
    np.testing.assert_allclose(mats.D0, Bd, atol=1e-12)
    an = plant.analysis()
    assert np.allclose(sorted(an["poles"]), [-2.0, -1.0], atol=1e-12)
    assert np.allclose(an["transmission_zeros"], [-3.0], atol=1e-10) and an["minimum_phase"]
    with pytest.raises(ValueError, match="discretisation"):
        plant.controller_model(0.01, "exact")


def test_registered_lti_plant_discrete_and_validation():
    """Discrete matrices at a stated sample time: DiscretePlant step, model = the matrices, a
    different Ts is refused; D != 0, missing sample_time and wrong shapes are config errors."""
    spec = get_plant("lti")
    p = spec.params(A=[[0.9]], B=[[0.5]], C=[[1.0]], continuous=False, sample_time=0.5)
    plant = spec.build(p)
    assert isinstance(plant.true_plant(0.5), DiscretePlant) and plant.discretisations == ("exact",)
    th = plant.theta(plant.nominal)
    xn = plant.true_plant(0.5).step(jnp.array([1.0]), jnp.array([2.0]), jnp.zeros(1), th)
    assert abs(float(xn[0]) - 1.9) < 1e-15
    assert plant.controller_model(0.5, "exact").relative_degree == 1
    with pytest.raises(ValueError, match="sample_time = 0.5"):
        plant.controller_model(0.1, "exact")
    with pytest.raises(ValueError, match="D: expected a zero through term"):
        LTIConfigParams(A=[[0.9]], B=[[0.5]], C=[[1.0]], D=[[0.2]])
    with pytest.raises(ValueError, match="sample_time"):
        LTIConfigParams(A=[[0.9]], B=[[0.5]], C=[[1.0]], continuous=False)
    with pytest.raises(ValueError, match="B: expected 1 rows"):
        LTIConfigParams(A=[[0.9]], B=[[0.5], [1.0]], C=[[1.0]])
    with pytest.raises(ValueError, match="input_names"):
        LTIConfigParams(A=[[0.9]], B=[[0.5]], C=[[1.0]], input_names=["a", "b"])


def test_transmission_zeros_vs_scipy_siso():
    """transmission_zeros of random SISO systems (D = 0: the pencil path; D != 0: A - B C / D)
    equal the roots of scipy.signal.ss2tf's numerator (1e-8)."""
    for seed in range(5):
        A, B = _random_ss(4, 1, 20 + seed)
        C = np.random.default_rng(seed).normal(size=(1, 4))
        for D in (np.zeros((1, 1)), np.array([[0.7]])):
            num, _ = scipy.signal.ss2tf(A, B, C, D)
            ref = np.roots(np.trim_zeros(num[0], "f"))
            z = transmission_zeros(A, B, C, D)
            assert z.size == ref.size
            for zi in z:
                assert np.min(np.abs(ref - zi)) < 1e-8 * max(1.0, abs(zi))
