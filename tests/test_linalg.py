"""Fixed-cost matrix exponential against scipy.linalg.expm and jax.scipy.linalg.expm."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from npgmv_jax.linalg import expm_fixed

EXPM = jax.jit(expm_fixed)


@pytest.mark.parametrize("norm", [0.0, 1e-6, 0.01, 0.3, 1.0, 4.0, 15.0])
def test_expm_fixed_matches_scipy(norm):
    rng = np.random.default_rng(int(norm * 100))
    for n in (2, 6):
        A = rng.standard_normal((n, n))
        A *= norm / max(np.abs(A).sum(0).max(), 1e-300)
        ref = scipy.linalg.expm(A)
        got = np.asarray(EXPM(jnp.asarray(A)))
        # relative to ||expm(A)||: a few ulps times the squarings' growth
        np.testing.assert_allclose(got, ref, rtol=0, atol=2e-12 * np.abs(ref).max())


def test_expm_fixed_gradient_matches_jax_expm():
    A = jnp.asarray(np.random.default_rng(1).standard_normal((6, 6)) * 0.1)
    f = lambda expm: jax.grad(lambda a: jnp.sum(jnp.sin(expm(a)) * jnp.arange(36.0).reshape(6, 6)))
    np.testing.assert_allclose(f(expm_fixed)(A), f(jax.scipy.linalg.expm)(A), atol=1e-12)


def test_expm_fixed_vmap_float32_and_out_of_range():
    rng = np.random.default_rng(2)
    As = rng.standard_normal((5, 4, 4)) * 0.2
    batched = np.asarray(jax.vmap(expm_fixed)(jnp.asarray(As)))
    for i in range(5):
        np.testing.assert_allclose(batched[i], scipy.linalg.expm(As[i]), atol=1e-14)
    f32 = np.asarray(expm_fixed(jnp.asarray(As[0], jnp.float32)))
    assert f32.dtype == np.float32
    np.testing.assert_allclose(f32, scipy.linalg.expm(As[0]), atol=2e-6)
    # past 0.25 * 2^max_squarings the result is NaN, never silently wrong
    assert np.all(np.isnan(np.asarray(expm_fixed(jnp.eye(3) * 100.0))))
