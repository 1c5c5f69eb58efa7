"""Prediction (docs/algorithm.md §3): ``Y_P``, ``Dt``, ``Gy``, ``y_free`` and the k-step prediction against an
independent step-by-step simulation of the un-augmented pieces (tests/helpers.py) on a nonlinear
state-, input- and scheduling-dependent model; ``Y_P`` against ``jax.jacfwd`` of that simulation.

Every assertion states its tolerance (float64).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import (
    random_theta,
    reference_horizon,
    reference_k_steps,
    reference_schedule,
    sd_test_model,
    tree_allclose,
    tree_max_abs_diff,
)

from npgmv_jax.control import NPGMVParams
from npgmv_jax.model import Disturbance, control_weighting_static, error_weighting_tf
from npgmv_jax.predictor import Signals, predict_horizon, predict_k_steps, sizes_of

N0, M, R, RM, NW0, NP_SCHED = 3, 2, 2, 2, 1, 1
N = 4
N1 = N + 1
MODEL = sd_test_model(N0, M, R, RM, NW0, n_p=NP_SCHED)

# jitted once per (beta, frozen/not) at module level; model, sizes, beta are static
_horizon = jax.jit(predict_horizon, static_argnums=(0, 2, 3))
_k_steps = jax.jit(predict_k_steps, static_argnums=(0, 2, 3))


def _setup(beta, seed=0):
    rng = np.random.default_rng(seed)
    theta = random_theta(rng, N0, M, R, RM, NW0, g=0.6, radius=0.9, through=0.5, meas_through=0.4)
    dist = Disturbance(
        jnp.asarray([[0.8, 0.1], [0.0, 0.6]]),
        jnp.asarray(np.eye(2)),
        jnp.asarray(rng.standard_normal((R, 2))),
        jnp.asarray(rng.standard_normal((RM, 2))),
    )
    Pc = error_weighting_tf([[1.0, -0.4], [1.5, 0.5, 0.1]], [[1.0, -0.8], [1.0, -0.2, 0.05]], R)
    params = NPGMVParams(
        theta,
        Pc,
        control_weighting_static(np.zeros((M, M))),
        jnp.zeros((N1, M)),
        dist,
        jnp.eye(RM),
        jnp.ones(NW0),
    )
    sz = sizes_of(MODEL, params, beta)
    L = 3 + N1  # rows for k <= 3 plus the horizon
    sig = Signals(
        r=jnp.asarray(rng.standard_normal((L, R))),
        p=jnp.asarray(0.5 * rng.standard_normal((L, NP_SCHED))),
        d=jnp.asarray(rng.standard_normal((L, R))),
        dm=jnp.asarray(rng.standard_normal((L, RM))),
        d0=jnp.asarray(0.3 * rng.standard_normal((L, N0))),
    )
    x = jnp.asarray(rng.standard_normal(sz.n))
    du0_bar = jnp.asarray(0.5 * rng.standard_normal((N1, M)))
    return params, sz, sig, x, du0_bar


def _reference(params, sz, beta, x_tk, du0_bar, sig_h, frozen_du=None):
    """Independent prediction: matrices on the scheduling trajectory, then the pieces' simulation
    ``ΔU0 -> (ep, y)``; ``Y_P``/``Gy`` by ``jax.jacfwd`` of it, ``Dt``/``y_free`` at ``ΔU0 = 0``."""
    sizes = (sz.n0, sz.nd, sz.np, sz.m)
    mats_list, states = reference_schedule(
        MODEL,
        params.theta,
        params.dist,
        params.Pc,
        beta,
        x_tk,
        du0_bar,
        sig_h.r,
        sig_h.p,
        sig_h.d,
        sig_h.d0,
        sizes,
        frozen_du=frozen_du,
    )

    def ep_of(dU0_flat):
        ep, _ = reference_horizon(
            mats_list,
            params.dist,
            params.Pc,
            beta,
            x_tk,
            dU0_flat.reshape(N1, M),
            sig_h.r,
            sig_h.d,
            sig_h.d0,
            sizes,
        )
        return ep.reshape(-1)

    def y_of(dU0_flat):
        _, y = reference_horizon(
            mats_list,
            params.dist,
            params.Pc,
            beta,
            x_tk,
            dU0_flat.reshape(N1, M),
            sig_h.r,
            sig_h.d,
            sig_h.d0,
            sizes,
        )
        return y.reshape(-1)

    zero = jnp.zeros(N1 * M)
    return dict(
        Dt=ep_of(zero).reshape(N1, -1),
        YP=jax.jacfwd(ep_of)(zero),
        y_free=y_of(zero).reshape(N1, -1),
        Gy=jax.jacfwd(y_of)(zero),
        states=states,
        ep_of=ep_of,
    )


@pytest.mark.parametrize("beta", [0, 1])
def test_time_varying_prediction_equals_jacobian_of_independent_simulation(beta):
    """Scheduling trajectory fixed (driven by ``ΔU0bar``): ``Y_P``, ``Gy`` = jacfwd of the pieces'
    simulation, ``Dt``, ``y_free`` = that simulation at ``ΔU0 = 0``, ``x_bar`` = the trajectory
    (all atol 1e-10); the prediction is affine: at a random ``ΔU0``, ``Dt + Y_P ΔU0`` = the
    simulation."""
    params, sz, sig, x_tk, du0_bar = _setup(beta)
    sig_h = Signals(*(s[:N1] for s in sig))
    pred = _horizon(MODEL, params, sz, beta, x_tk, du0_bar, sig_h, None)
    ref = _reference(params, sz, beta, x_tk, du0_bar, sig_h)
    assert pred.YP.shape == (N1 * R, N1 * M) and pred.Dt.shape == (N1, R)
    assert tree_allclose(pred.YP, ref["YP"], atol=1e-10), tree_max_abs_diff(pred.YP, ref["YP"])
    assert tree_allclose(pred.Dt, ref["Dt"], atol=1e-10), tree_max_abs_diff(pred.Dt, ref["Dt"])
    assert tree_allclose(pred.Gy, ref["Gy"], atol=1e-10), tree_max_abs_diff(pred.Gy, ref["Gy"])
    assert tree_allclose(pred.y_free, ref["y_free"], atol=1e-10)
    assert tree_allclose(pred.x_bar, ref["states"], atol=1e-10)
    dU0 = jnp.asarray(np.random.default_rng(9).standard_normal(N1 * M))
    assert tree_allclose(pred.Dt.reshape(-1) + pred.YP @ dU0, ref["ep_of"](dU0), atol=1e-10)
    # Y_P is block lower-triangular (exact zeros above the diagonal blocks)
    blocks = np.asarray(pred.YP).reshape(N1, R, N1, M)
    for i in range(N1):
        for j in range(i + 1, N1):
            assert np.all(blocks[i, :, j, :] == 0.0)
    # the test is not trivially frozen: the time-varying Y_P differs from the frozen one (> 1e-3)
    frozen_du = jnp.zeros(M) if beta else du0_bar[0]
    pred_f = _horizon(MODEL, params, sz, beta, x_tk, du0_bar, sig_h, frozen_du)
    assert tree_max_abs_diff(pred.YP, pred_f.YP) > 1e-3


_horizon_moves = jax.jit(predict_horizon, static_argnums=(0, 2, 3), static_argnames="moves")


class _Static:
    """A NumPy connection matrix as a hashable static argument (by identity)."""

    def __init__(self, a):
        self.a = a

    def __array__(self, dtype=None, copy=None):
        return self.a if dtype is None else self.a.astype(dtype)


@pytest.mark.parametrize("beta", [0, 1])
@pytest.mark.parametrize("kind", ["profile", "random"])
def test_prediction_in_the_moves_equals_the_full_prediction_times_T(beta, kind):
    """``predict_horizon(..., moves=T_u)`` (the sensitivities taken in the moves, used by the
    dense solvers with move blocking) = ``Y_P T_u``, ``Gy T_u`` of the full prediction, and the
    same free responses, atol 1e-12: for a control profile's ``T_u`` (beta 0: held moves, beta 1:
    increments; 0/1 entries) and for a dense random ``T`` (any connection matrix)."""
    from npgmv_jax.profiles import connection_matrix

    params, sz, sig, x_tk, du0_bar = _setup(beta, seed=3)
    sig_h = Signals(*(s[1 : 1 + N1] for s in sig))
    if kind == "profile":
        T = connection_matrix([[1, 2], [3, 1]], M, incremental=bool(beta), horizon=N)
    else:
        T = np.random.default_rng(4).standard_normal((N1 * M, 3 * M))
    full = _horizon(MODEL, params, sz, beta, x_tk, du0_bar, sig_h, None)
    mv = _horizon_moves(MODEL, params, sz, beta, x_tk, du0_bar, sig_h, None, moves=_Static(T))
    assert mv.YP.shape == (N1 * R, T.shape[1]) and mv.Gy.shape == (N1 * R, T.shape[1])
    assert tree_allclose(mv.YP, full.YP @ T, atol=1e-12), tree_max_abs_diff(mv.YP, full.YP @ T)
    assert tree_allclose(mv.Gy, full.Gy @ T, atol=1e-12), tree_max_abs_diff(mv.Gy, full.Gy @ T)
    assert tree_allclose((mv.Dt, mv.y_free, mv.x_bar), (full.Dt, full.y_free, full.x_bar), atol=0)
    assert float(jnp.max(jnp.abs(mv.YP))) > 0.1  # not trivially zero
    with pytest.raises(ValueError, match="moves: expected a"):
        predict_horizon(MODEL, params, sz, beta, x_tk, du0_bar, sig_h, None, moves=T[:-1])


@pytest.mark.parametrize("beta", [0, 1])
def test_frozen_prediction_uses_one_set_of_matrices(beta):
    """Frozen scheduling: every horizon matrix evaluated once at ``(x(t+k), u0, p(t+k))``; equals
    the pieces' simulation with that single set (atol 1e-10), and ignores the guess ``ΔU0bar``."""
    params, sz, sig, x_tk, du0_bar = _setup(beta, seed=1)
    sig_h = Signals(*(s[2 : 2 + N1] for s in sig))
    frozen_du = jnp.asarray([0.3, -0.2])
    pred = _horizon(MODEL, params, sz, beta, x_tk, du0_bar, sig_h, frozen_du)
    ref = _reference(params, sz, beta, x_tk, du0_bar, sig_h, frozen_du=frozen_du)
    assert tree_allclose(
        (pred.YP, pred.Dt, pred.Gy, pred.y_free),
        (ref["YP"], ref["Dt"], ref["Gy"], ref["y_free"]),
        atol=1e-10,
    )
    pred2 = _horizon(MODEL, params, sz, beta, x_tk, 5.0 * du0_bar + 1.0, sig_h, frozen_du)
    assert tree_allclose((pred2.YP, pred2.Dt), (pred.YP, pred.Dt), atol=0.0)
    # one set of matrices: Y_P is block Toeplitz (Markov parameters of one LTI model), atol 1e-12
    blocks = np.asarray(pred.YP).reshape(N1, R, N1, M)
    for i in range(1, N1):
        for j in range(1, i + 1):
            np.testing.assert_allclose(blocks[i, :, j, :], blocks[i - 1, :, j - 1, :], atol=1e-12)


@pytest.mark.parametrize("k", [0, 1, 2, 3])
@pytest.mark.parametrize("beta", [0, 1])
def test_k_step_prediction_equals_direct_loop(k, beta):
    """``predict_k_steps`` = a direct k-step loop of the pieces with the known past inputs, matrices
    along their own trajectory (atol 1e-12); with ``aug_t`` given the result is the same."""
    from npgmv_jax.predictor import eval_aug

    params, sz, sig, x_tt, _ = _setup(beta, seed=2 + k)
    buf = jnp.asarray(0.7 * np.random.default_rng(k).standard_normal((k, M)))
    x_k = _k_steps(MODEL, params, sz, beta, x_tt, buf, sig, None)
    sizes = (sz.n0, sz.nd, sz.np, sz.m)
    ref = reference_k_steps(
        MODEL,
        params.theta,
        params.dist,
        params.Pc,
        beta,
        x_tt,
        buf,
        sig.r,
        sig.p,
        sig.d,
        sig.d0,
        sizes,
    )
    assert tree_allclose(x_k, ref, atol=1e-12), tree_max_abs_diff(x_k, ref)
    if k:
        aug_t = eval_aug(MODEL, params, sz, beta, x_tt, buf[0], sig.p[0])
        x_k2 = _k_steps(MODEL, params, sz, beta, x_tt, buf, sig, aug_t)
        assert tree_allclose(x_k2, ref, atol=1e-12)
    else:
        assert tree_allclose(x_k, x_tt, atol=0.0)
