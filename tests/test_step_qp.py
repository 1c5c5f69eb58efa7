"""The constrained control step's QP options (``make_npgmv(qp_options=...)``): lane compaction
under ``vmap`` (``compact``), relaxed infeasible rows (``relax``: status 3) and the multiplier
warm start carried in the state (``warm_multipliers``).

References: the same batch stepped with ``compact=None`` (the QP on every lane), the unbatched
step per lane, and the same closed loop warm-started with the shifted moves only. float64; every
assertion states its tolerance.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_theta, sd_test_model

from npgmv_jax.constraints import make_limits
from npgmv_jax.control import health as H
from npgmv_jax.control import make_npgmv
from npgmv_jax.control.options import DEFAULT_COMPACT

N0, M, R, RM, NW0 = 3, 2, 2, 2, 1
MODEL = sd_test_model(N0, M, R, RM, NW0)
THETA = random_theta(np.random.default_rng(1), N0, M, R, RM, NW0, g=0.0, radius=0.9)
LIM = make_limits(M, R, u_min=-1.0, u_max=1.0, du_min=-0.15, du_max=0.15)
N, B = 6, 16


def _ctrl(**qp):
    return make_npgmv(
        MODEL, horizon=N, delay=1, beta=1, profile=[[1, 3], [4, 1]], estimator="state",
        constraints=LIM, qp_options={"iters": 40, "tol": 1e-10, **qp},
    )  # fmt: skip


def _batch(ctrl, params, seed=3):
    """B lanes: a quarter with small references (no limit active), the rest with large ones."""
    rng = np.random.default_rng(seed)
    s0 = ctrl.init(params)
    states = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), s0)
    obs = jnp.asarray(0.1 * rng.standard_normal((B, N0)))
    amp = np.where(np.arange(B) % 4 == 0, 0.01, 3.0)[:, None, None]
    refs = jnp.asarray(amp * rng.standard_normal((B, 1, R)) * np.ones((1, ctrl.preview_length, 1)))
    return states, obs, refs


def test_compaction_is_on_by_default_and_validated():
    """Default capacity ``DEFAULT_COMPACT`` of the batch; bad values name the option."""
    assert _ctrl().spec.qp_compact == DEFAULT_COMPACT
    assert _ctrl(compact=None).spec.qp_compact is None
    for bad in (0, 1.5, "x", True):
        with pytest.raises(ValueError, match="qp_options.compact"):
            _ctrl(compact=bad)
    with pytest.raises(ValueError, match="qp_options.relax"):
        _ctrl(relax="yes")


@pytest.mark.parametrize("compact", [2, 0.25])
def test_compacted_step_equals_uncompacted_per_lane(compact):
    """vmap of the step with the QP on the active lanes only (capacity 2 lanes: more active
    lanes than the buffer, several passes; and a quarter of the batch) = the QP on every lane:
    controls and moves to 1e-10, QP statuses and iterations equal, per lane; and = the unbatched
    step on an active and an inactive lane (1e-10)."""
    c0, c1 = _ctrl(compact=None), _ctrl(compact=compact)
    params = c0.make_params(THETA, lam=0.2, Rf=1e-2)
    args = _batch(c0, params)
    run = lambda c: jax.jit(jax.vmap(c.step, in_axes=(None, 0, 0, 0)))(params, *args)  # noqa: E731
    (u0, s0, d0), (u1, s1, d1) = run(c0), run(c1)
    active = np.asarray(d0.qp_iterations) > 0
    cap = compact if isinstance(compact, int) else int(np.ceil(compact * B))
    assert active.sum() > cap and (~active).sum() >= 1, active  # overflow, and a skipped lane
    np.testing.assert_allclose(np.asarray(u1), np.asarray(u0), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(s1.V), np.asarray(s0.V), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(np.asarray(d1.qp_status), np.asarray(d0.qp_status))
    np.testing.assert_array_equal(np.asarray(d1.qp_iterations), np.asarray(d0.qp_iterations))
    assert np.all(np.asarray(d0.qp_status) == 0)
    step1 = jax.jit(c1.step)
    for i in (int(np.argmax(active)), int(np.argmax(~active))):
        lane = jax.tree_util.tree_map(lambda a: a[i], args)  # noqa: B023
        u, _, _ = step1(params, *lane)
        np.testing.assert_allclose(np.asarray(u), np.asarray(u1[i]), rtol=0, atol=1e-10)


def _closed_loop(ctrl, params, steps=30):
    """Closed loop on the (LTI) model itself with the true state observed; a reference step
    that makes the rate limit bind for several samples. Returns controls and QP iterations."""
    th = THETA.mats
    step = jax.jit(ctrl.step)
    state = ctrl.init(params)
    x = np.zeros(N0)
    ref = np.array([2.0, -1.5])
    us, its = [], []
    for _ in range(steps):
        win = jnp.broadcast_to(jnp.asarray(ref), (ctrl.preview_length, R))
        u, state, d = step(params, state, jnp.asarray(x), win)
        assert int(d.qp_status) == 0 and int(d.status) == 0
        us.append(np.asarray(u))
        its.append(int(d.qp_iterations))
        x = np.asarray(th.A0) @ x + np.asarray(th.B0) @ np.asarray(u)
    return np.array(us), np.array(its)


def test_multiplier_warm_start_same_loop_no_more_iterations():
    """``warm_multipliers``: the state carries the QP multipliers, shifted at the next step. The
    closed loop applies the same controls as the moves-only warm start (1e-6: the QP tolerance
    at rows with tiny multipliers) in no more QP iterations in total, and the limits bind on
    several steps (so the comparison means something)."""
    c_x, c_y = _ctrl(), _ctrl(warm_multipliers=True)
    params = c_x.make_params(THETA, lam=0.2, Rf=1e-2)
    assert c_x.init(params).qp_y.shape == (0,) and c_y.init(params).qp_y.shape[0] > 0
    u_x, it_x = _closed_loop(c_x, params)
    u_y, it_y = _closed_loop(c_y, params)
    assert np.sum(it_x > 0) >= 5, it_x
    np.testing.assert_allclose(u_y, u_x, rtol=0, atol=1e-6)
    assert it_y.sum() <= it_x.sum(), (it_y, it_x)


def test_relaxed_rows_give_status_3_without_nan():
    """u(t-1) = 3 outside |u| <= 1 by more than a rate step (0.15): the hard rows are infeasible.
    Without ``relax`` the QP reports status 2 (bit qp_failed); with it the rows are relaxed
    amplitude first: status 3, bit qp_relaxed, a finite control whose first rate returns to the
    box boundary (u = 1, 1e-8) and no NaN anywhere in the diagnostics."""
    params = _ctrl().make_params(THETA, lam=0.2, Rf=1e-2)
    ref = jnp.zeros((_ctrl().preview_length, R))
    out = {}
    for relax in (False, True):
        c = _ctrl(relax=relax)
        state = c.init(params, u_prev=jnp.asarray([3.0, 0.0]))
        out[relax] = jax.jit(c.step)(params, state, jnp.zeros(N0), ref)
    _, _, d_f = out[False]
    u, s, d = out[True]
    assert int(d_f.qp_status) == 2 and int(d_f.status) & H.QP_FAILED
    assert int(d.qp_status) == 3, int(d.qp_status)
    assert int(d.status) & H.QP_RELAXED and not int(d.status) & H.QP_FAILED
    assert not int(d.status) & H.SOLVE_NONFINITE
    leaves = jax.tree_util.tree_leaves((u, s, d))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in leaves)
    np.testing.assert_allclose(float(u[0]), 1.0, rtol=0, atol=1e-8)
