"""Cross-implementation equivalence: the JAX closed loop equals the plain NumPy NPGMV of
``benchmarks/numpy_ref.py`` (which shares no code with the engine) on the arm, in float64.

Tolerances: outputs ``y`` and states to 1e-8 absolute; controls to 1e-8 relative to their peak
(the torques reach ~200 N m; the NPGMV normal equations have a condition number ~1e6 here, so the
two LAPACK solves agree to ~1e-12 relative, i.e. ~1e-9 N m absolute).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks import numpy_ref as nr
from benchmarks.scenario import X_INIT, Scenario, jax_setup, noise_sequences, theta_np

STEPS = 50


def _compare(sc: Scenario, theta_true=None, key=0, zoh="structured"):
    loop, _, cparams, sim, ref = jax_setup(sc)
    if theta_true is not None:
        sim = sim._replace(theta=theta_true)
    k = jax.random.PRNGKey(key)
    res = jax.jit(loop.rollout)(sim, cparams, ref, k)
    v, xi, w0 = noise_sequences(sc, k, sc.steps)
    nr.limit_blas_threads(1)
    out = nr.rollout(
        nr.from_scenario(sc, theta_np(), zoh=zoh),
        theta_np(sim.theta),
        X_INIT,
        np.asarray(ref),
        sc.steps,
        sc.Ts,
        sc.substeps,
        v_std=sc.v_std,
        v_noise=v,
        w_std=sc.w_std,
        w_pole=sc.w_pole,
        xi_noise=xi,
        w0=w0,
    )
    tr = res.trajectory
    u_jax, y_jax, x_jax = (np.asarray(a) for a in (tr.u, tr.y, tr.x))
    assert not bool(res.metrics.diverged)
    np.testing.assert_allclose(out["y"], y_jax, rtol=0, atol=1e-8)
    np.testing.assert_allclose(out["x"], x_jax, rtol=0, atol=1e-8)
    u_scale = max(1.0, float(np.max(np.abs(u_jax))))
    np.testing.assert_allclose(out["u"], u_jax, rtol=0, atol=1e-8 * u_scale)
    # the loop really moves: the reference changes and the controls are far from zero
    assert np.ptp(y_jax[:, 0]) > 0.1 and u_scale > 10.0
    return out, u_jax


def test_noise_free_matches_jax():
    """k = 1, no disturbance model, non-zero initial state, changing reference, no noise
    (JAX: structured ZOH, Cholesky; NumPy: the same algorithms)."""
    _compare(Scenario(N=10, k=1, nd=0, steps=STEPS))


def test_scipy_expm_and_lu_variant_matches_jax():
    """The NumPy variant a user would write first (``scipy.linalg.expm`` of the 6x6 ZOH block,
    LU solve) against the JAX loop with the LU special form (``solver="special"``)."""
    _compare(Scenario(N=10, k=1, nd=0, steps=STEPS, solver="special"), zoh="expm")


def test_same_noise_sequence_matches_jax():
    """k = 2 (k-step loop), nd = 2 disturbance states, measurement noise and a coloured torque
    disturbance drawn exactly as the JAX rollout draws them (``fold_in(key, t)``), true plant
    different from the model."""
    from benchmarks.scenario import perturbed_thetas

    th = jax.tree_util.tree_map(lambda a: a[3], perturbed_thetas(8, seed=1))
    sc = Scenario(N=6, k=2, nd=2, steps=STEPS, v_std=1e-3, w_std=0.5, w_pole=0.9)
    _compare(sc, theta_true=th, key=3)


def test_reference_rejects_k0():
    """The NumPy reference covers k >= 1 only (constructor validation)."""
    sc = Scenario(N=4, k=0)
    with pytest.raises(ValueError, match="k"):
        nr.from_scenario(sc, theta_np())


def test_noise_helper_reproduces_rollout_draws():
    """``noise_sequences`` reproduces the measurement noise of the JAX loop: zm - y = v_std v."""
    sc = Scenario(N=4, k=1, steps=10, v_std=1e-2)
    loop, _, cparams, sim, ref = jax_setup(sc)
    key = jax.random.PRNGKey(5)
    tr = jax.jit(loop.rollout)(sim, cparams, ref, key).trajectory
    v, _, _ = noise_sequences(sc, key, sc.steps)
    np.testing.assert_allclose(np.asarray(tr.zm - tr.y), sc.v_std * v, rtol=0, atol=1e-15)
    assert jnp.asarray(tr.zm).dtype == jnp.float64
