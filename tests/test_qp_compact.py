"""The QP only on the lanes that need it (qp.solve_qp_lanes, solve_constrained(compact=...)).

Reference: the same problems solved lane by lane without compaction (``compact=None``: the QP on
every lane under ``vmap``) and unbatched. Cases include more active lanes than the compact
buffer holds (overflow: several passes), no active lane (no pass), a capacity of the whole batch,
and derivatives (forward and reverse mode) against the uncompacted solve. float64.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_constraints import PROFILE, npgmv_problem

from npgmv_jax.constraints import constraint_rows, make_limits, solve_constrained
from npgmv_jax.profiles import connection_matrix
from npgmv_jax.qp import solve_qp, solve_qp_lanes

M_IN, R_OUT, BETA = 2, 1, 1
T_U = connection_matrix(PROFILE, M_IN, incremental=True)
LIM = make_limits(M_IN, R_OUT, u_min=-0.6, u_max=0.6, du_min=-0.3, du_max=0.3, y_max=2.0)


def _step(compact, M, b, u_prev, y_free, Gy, V_w):
    hard, soft = constraint_rows(LIM, T_U, BETA, u_prev, M_IN, y_free, Gy)
    return solve_constrained(M, b, *hard, (V_w, None), soft=soft, compact=compact)


@functools.cache
def batched_step(compact):
    return jax.jit(jax.vmap(functools.partial(_step, compact)))


unbatched_step = jax.jit(functools.partial(_step, 0.25))  # compact: no effect without vmap


def _batch(n=64, seed=12, scale_hi=2.0):
    rng = np.random.default_rng(seed)
    probs = []
    for i in range(n):
        _, M, b, Y, y_free = npgmv_problem(
            rng, M_IN, R_OUT, BETA, scale=0.2 + scale_hi * (i % 7) / 7
        )
        probs.append((M, b, 0.1 * rng.standard_normal(M_IN), y_free, Y))
    M, b, u_prev, y_free, Y = (jnp.asarray(np.stack(a)) for a in zip(*probs, strict=True))
    V_w = jnp.asarray(0.1 * rng.standard_normal(b.shape))
    return M, b, u_prev, y_free, Y, V_w


@pytest.mark.parametrize("compact", [0.25, 4])
def test_compacted_equals_uncompacted_per_lane(compact):
    """Moves to 1e-12, statuses and iteration counts equal per lane; the batch has
    more active lanes than a capacity of 16 (0.25 x 64) or 4 (overflow: several passes)."""
    args = _batch()
    V0, i0 = batched_step(None)(*args)
    V1, i1 = batched_step(compact)(*args)
    n_active = int(np.sum(~np.asarray(i0.unconstrained)))
    assert 20 < n_active < 64  # a mix, and more than 16 lanes need the QP
    np.testing.assert_allclose(np.asarray(V1), np.asarray(V0), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(i1.status), np.asarray(i0.status))
    np.testing.assert_array_equal(np.asarray(i1.iterations), np.asarray(i0.iterations))
    np.testing.assert_array_equal(np.asarray(i1.unconstrained), np.asarray(i0.unconstrained))
    # multipliers to 1e-5 relative: on a lane with dependent active rows they are not unique, and
    # the batched kernels' rounding differs with the batch's size
    np.testing.assert_allclose(np.asarray(i1.qp_y), np.asarray(i0.qp_y), rtol=1e-5, atol=1e-9)
    assert np.all(np.asarray(i1.iterations)[np.asarray(i1.unconstrained)] == 0)
    # and equal to the unbatched solve of lane 5 and of an unconstrained lane
    unc = int(np.flatnonzero(np.asarray(i0.unconstrained))[0])
    for lane in (5, unc):
        V, _ = unbatched_step(*(a[lane] for a in args))
        np.testing.assert_allclose(np.asarray(V1[lane]), np.asarray(V), rtol=0, atol=1e-10)


def test_no_active_lane_and_all_active_lanes():
    """No lane active (small errors): zero passes, the unconstrained solutions exactly. Every
    lane active: the compacted solve = the uncompacted one (1e-12). Capacity = the batch: the
    plain batched path, equal too."""
    args = _batch(seed=3, scale_hi=0.0)
    M, b = np.asarray(args[0]), np.asarray(args[1])
    V0, i0 = batched_step(0.25)(args[0], args[1] * 1e-3, *args[2:])
    assert bool(np.all(np.asarray(i0.unconstrained)))
    V_unc = np.linalg.solve(M, -1e-3 * b[..., None])[..., 0]
    np.testing.assert_allclose(np.asarray(V0), V_unc, rtol=0, atol=1e-12)
    big = (args[0], args[1] * 50.0, *args[2:])
    V1, i1 = batched_step(0.25)(*big)
    V2, i2 = batched_step(None)(*big)
    assert not bool(np.any(np.asarray(i1.unconstrained)))
    np.testing.assert_allclose(np.asarray(V1), np.asarray(V2), rtol=0, atol=1e-12)
    V3, _ = batched_step(1.0)(*args)
    V4, _ = batched_step(None)(*args)
    np.testing.assert_allclose(np.asarray(V3), np.asarray(V4), rtol=0, atol=1e-12)


def test_solve_qp_lanes_matches_solve_qp():
    """Random convex QPs, a random active mask, capacity 3 of 10: active lanes = ``solve_qp``
    (1e-12, same iterations), inactive lanes = ``x_default`` with 0 iterations; unbatched = a
    cond."""
    rng = np.random.default_rng(0)
    n, mc, B = 5, 6, 10
    A = rng.standard_normal((B, n, n))
    H = jnp.asarray(A @ np.swapaxes(A, 1, 2) + 0.5 * np.eye(n))
    g = jnp.asarray(rng.standard_normal((B, n)))
    G = jnp.asarray(rng.standard_normal((B, mc, n)))
    lo, hi = jnp.full((B, mc), -0.3), jnp.full((B, mc), 0.4)
    active = jnp.asarray(rng.uniform(size=B) < 0.6)
    xd = jnp.asarray(rng.standard_normal((B, n)))
    f = jax.jit(jax.vmap(functools.partial(solve_qp_lanes, capacity=3)))
    x, info = f(active, xd, H, g, G, lo, hi)
    xr, ir = jax.jit(jax.vmap(solve_qp))(H, g, G, lo, hi)
    a = np.asarray(active)
    assert 3 < a.sum() < B
    np.testing.assert_allclose(np.asarray(x)[a], np.asarray(xr)[a], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(info.iterations)[a], np.asarray(ir.iterations)[a])
    np.testing.assert_array_equal(np.asarray(x)[~a], np.asarray(xd)[~a])
    assert np.all(np.asarray(info.iterations)[~a] == 0)
    x1, _ = jax.jit(solve_qp_lanes)(active[0], xd[0], H[0], g[0], G[0], lo[0], hi[0])
    np.testing.assert_allclose(np.asarray(x1), np.asarray(x[0]), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="capacity: expected None, an int >= 1"):
        solve_qp_lanes(active[0], xd[0], H[0], g[0], G[0], lo[0], hi[0], capacity=0)


def test_derivatives_through_the_compacted_solve():
    """``jax.grad`` (reverse) and ``jax.jvp`` (forward) of a batch loss through the compacted
    solve equal those of the uncompacted solve (1e-9 relative): active lanes get the implicit
    KKT derivative, inactive lanes that of the unconstrained solution."""
    M, b, u_prev, y_free, Y, V_w = _batch(n=12, seed=7)
    w = jnp.asarray(np.random.default_rng(1).standard_normal(b.shape))

    def loss(compact, M, b):
        def one(M, b, u, yf, Gy):
            hard, soft = constraint_rows(LIM, T_U, BETA, u, M_IN, yf, Gy)
            return solve_constrained(M, b, *hard, soft=soft, compact=compact)[0]

        return jnp.sum(w * jax.vmap(one)(M, b, u_prev, y_free, Y))

    g0 = jax.jit(jax.grad(functools.partial(loss, None), argnums=(0, 1)))(M, b)
    g1 = jax.jit(jax.grad(functools.partial(loss, 3), argnums=(0, 1)))(M, b)
    for a, c in zip(g0, g1, strict=True):
        scale = float(np.max(np.abs(np.asarray(a))))
        assert scale > 1e-3
        np.testing.assert_allclose(np.asarray(c), np.asarray(a), rtol=0, atol=1e-9 * scale)
    db = jnp.asarray(np.random.default_rng(2).standard_normal(b.shape))
    jv = [
        jax.jit(lambda bb, c=c: jax.jvp(lambda x: loss(c, M, x), (bb,), (db,)))(b)[1]
        for c in (None, 3)
    ]
    assert abs(float(jv[1]) - float(jv[0])) <= 1e-9 * (1 + abs(float(jv[0])))


def test_float32_compacted_lanes():
    """float32: the compacted lanes equal the float32 ``solve_qp`` lane by lane (1e-6)."""
    rng = np.random.default_rng(5)
    n, mc, B = 4, 5, 8
    A = rng.standard_normal((B, n, n))
    H = jnp.asarray(A @ np.swapaxes(A, 1, 2) + np.eye(n), jnp.float32)
    g = jnp.asarray(rng.standard_normal((B, n)), jnp.float32)
    G = jnp.asarray(rng.standard_normal((B, mc, n)), jnp.float32)
    lo, hi = jnp.full((B, mc), -0.2, jnp.float32), jnp.full((B, mc), 0.3, jnp.float32)
    active = jnp.asarray(np.arange(B) % 3 != 0)
    xd = jnp.zeros((B, n), jnp.float32)
    x, info = jax.jit(jax.vmap(functools.partial(solve_qp_lanes, capacity=2)))(
        active, xd, H, g, G, lo, hi
    )
    xr, _ = jax.jit(jax.vmap(solve_qp))(H, g, G, lo, hi)
    a = np.asarray(active)
    assert x.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(x)[a], np.asarray(xr)[a], rtol=0, atol=1e-6)
    assert np.all(np.asarray(info.status)[a] == 0)
