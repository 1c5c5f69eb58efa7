"""Kalman filters (docs/algorithm.md §4): Riccati limits, reduced vs full filter in closed loop, and the
covariance behaviour with an integrating error weighting.

All scenarios share one LTI model (``y = ym``, a 2-state output disturbance, ``beta = 0``,
``k = 1``) and two closed-loop rollouts (reduced and full filter), compiled once at module
level; the weighting ``Pc`` (np = 2) is a params leaf, so the stable and the integrating one
share them.
Every assertion states its tolerance (float64).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from helpers import make_rollout, random_theta, sd_test_model, tree_allclose, tree_max_abs_diff

from npgmv_jax.control import make_npgmv
from npgmv_jax.model import Disturbance, augment, error_weighting_tf, pid_tf

N0, M, R, RM, NW0 = 2, 1, 1, 1, 1
K, N, BETA = 1, 4, 0
T = 300
Q_STD = 0.7
MODEL = sd_test_model(N0, M, R, RM, NW0)

_rng = np.random.default_rng(0)
THETA = random_theta(_rng, N0, M, R, RM, NW0, g=0.0, radius=0.85, through=0.5)
THETA = THETA._replace(mats=THETA.mats._replace(C0m=THETA.mats.C0, E0m=THETA.mats.E0))  # y = ym
DIST = Disturbance(
    jnp.asarray([[0.9, 0.1], [0.0, 0.5]]),
    jnp.asarray(0.3 * np.eye(2)),
    jnp.asarray([[1.0, 0.5]]),
    jnp.asarray([[1.0, 0.5]]),
)
PC_STABLE = error_weighting_tf([1.0, -0.5, 0.1], [1.0, -0.6, 0.08], R)  # poles 0.2, 0.4
PC_PID = error_weighting_tf(*pid_tf(1.0, 2.0, 0.05, 0.1, tf=0.02), R)  # poles 1, 1/6
assert PC_STABLE.Ap.shape == PC_PID.Ap.shape == (2, 2)

CTRL = {
    e: make_npgmv(MODEL, horizon=N, delay=K, beta=BETA, estimator=e)
    for e in ("kalman", "kalman_full")
}
ROLLOUT = {e: make_rollout(c) for e, c in CTRL.items()}


def _run(estimator, Pc, sigma, seed=1):
    """Closed loop, process-noise std Q_STD, measurement-noise std ``sigma`` (Rf = sigma^2)."""
    ctrl = CTRL[estimator]
    params = ctrl.make_params(THETA, Pc=Pc, lam=0.1, dist=DIST, Rf=sigma**2, q_std=Q_STD)
    rng = np.random.default_rng(seed)
    ref = jnp.asarray(np.repeat(rng.standard_normal((T // 20 + 2, R)), 20, axis=0)[: T + K + N])
    w0 = jnp.asarray(Q_STD * rng.standard_normal((T, NW0)))
    vm = jnp.asarray(sigma * rng.standard_normal((T, RM)))
    return params, ROLLOUT[estimator](params, THETA, jnp.zeros(N0), ref, w0, vm)


def test_full_filter_covariance_converges_to_dare():
    """Stable Pc, beta = 0, measurement-noise std 0.3: the full filter's predicted covariance
    ``P(t+1|t)`` converges to
    ``solve_discrete_are(A', Cm', D D', Rf)`` of the augmented system (atol 1e-8 after T steps);
    its ``[x0; xd]`` block equals the reduced filter's covariance at every step (atol 1e-12)."""
    params, out = _run("kalman_full", PC_STABLE, 0.3)
    aug = augment(THETA.mats, DIST, PC_STABLE, BETA, D0_scale=params.q_std)
    P_dare = scipy.linalg.solve_discrete_are(
        np.asarray(aug.A).T,
        np.asarray(aug.Cm).T,
        np.asarray(aug.D @ aug.D.T),
        np.asarray(params.Rf),
    )
    assert out["P"].shape == (T, 6, 6)
    assert tree_allclose(out["P"][-1], P_dare, atol=1e-8), tree_max_abs_diff(out["P"][-1], P_dare)
    assert np.max(np.abs(P_dare[4:, 4:])) > 1e-3  # the xp block is non-trivial
    _, out_r = _run("kalman", PC_STABLE, 0.3)
    nx = N0 + 2
    assert tree_allclose(out["P"][:, :nx, :nx], out_r["P"], atol=1e-12)


def test_reduced_filter_covariance_converges_to_plant_dare():
    """The reduced filter's covariance over ``[x0; xd]`` converges to the DARE of the plant and
    disturbance part ``(blockdiag(A0, Ad), [C0m, Cdm], blockdiag(D0 q q' D0', Dd Dd'), Rf)``,
    built here from the pieces (atol 1e-8)."""
    params, out = _run("kalman", PC_STABLE, 0.3)
    mats = THETA.mats
    A = scipy.linalg.block_diag(mats.A0, DIST.Ad)
    Cm = np.hstack([mats.C0m, DIST.Cdm])
    D0 = np.asarray(mats.D0) * Q_STD
    Q = scipy.linalg.block_diag(D0 @ D0.T, np.asarray(DIST.Dd @ DIST.Dd.T))
    P_dare = scipy.linalg.solve_discrete_are(A.T, Cm.T, Q, np.asarray(params.Rf))
    assert out["P"].shape == (T, 4, 4)
    assert tree_allclose(out["P"][-1], P_dare, atol=1e-8), tree_max_abs_diff(out["P"][-1], P_dare)


@pytest.mark.parametrize("sigma, tol", [(1e-2, 1e-4), (1e-3, 1e-6)])
def test_reduced_and_full_filters_agree_in_closed_loop(sigma, tol):
    """LTI closed loop, stable Pc, y = ym, same noise: the closed-loop controls of the reduced and
    full filters agree to ``tol`` (1e-4 at measurement-noise std 1e-2, 1e-6 at 1e-3), over T = 300
    steps with |u| up to about 3. Measured: max |Δu| 1.1e-5 at std 1e-2 and 1.1e-7 at 1e-3
    (process-noise std 0.7): the gap scales with the noise variance. They are not identical
    (the full filter also corrects ``xp``): the gap exceeds 1e-3 * tol."""
    _, out_r = _run("kalman", PC_STABLE, sigma)
    _, out_f = _run("kalman_full", PC_STABLE, sigma)
    du = float(np.max(np.abs(np.asarray(out_r["u"]) - np.asarray(out_f["u"]))))
    assert np.max(np.abs(out_r["u"])) > 1.0  # the loop does move
    print(f"sigma={sigma}: max|u_reduced - u_full| = {du:.3e}")
    assert du < tol, du
    assert du > 1e-3 * tol, du


def test_integrating_pc_full_covariance_grows_reduced_converges():
    """PID weighting (pole at 1): the full filter's ``xp`` variance grows about linearly (equal
    increments over equal windows within 5%, and P(T) > 2.5 P(T/3)) while the reduced filter's
    covariance converges (change over the last 100 steps < 1e-12)."""
    _, out_f = _run("kalman_full", PC_PID, 1e-2)
    _, out_r = _run("kalman", PC_PID, 1e-2)
    nx = N0 + 2
    var_xp = np.asarray([np.trace(P[nx:, nx:]) for P in out_f["P"]])
    inc = [var_xp[t + 99] - var_xp[t] for t in (100, 200)]
    assert inc[0] > 0 and abs(inc[1] / inc[0] - 1.0) < 0.05, inc
    assert var_xp[-1] > 2.5 * var_xp[T // 3 - 1], (var_xp[-1], var_xp[T // 3 - 1])
    assert tree_allclose(out_r["P"][-1], out_r["P"][-101], atol=1e-12)
    # the growth is confined to xp: the full filter's [x0; xd] block is the reduced covariance
    assert tree_allclose(out_f["P"][:, :nx, :nx], out_r["P"], atol=1e-12)
