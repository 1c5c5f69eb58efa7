"""Simple-bound rows (qp.bounds_rows): a NumPy ``G`` with one nonzero per row and distinct columns
is solved as a box on ``x``: the active-set method of qp_box, the interior-point method with no
products with ``G`` (Newton matrix ``H`` + a diagonal) as its fallback.

References: the same problems through the dense path (``G`` as a ``jax.Array``, which is never
recognised) — itself tested against OSQP in test_qp.py — and the KKT conditions checked directly
(stationarity with the returned multipliers, feasibility, complementarity). Cases: scaled,
negative, permuted and missing columns, equality rows, infinite sides, multiplier warm starts,
derivatives, the compacted lanes (with overflow) and float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npgmv_jax.qp import SOLVED, _to_bounds, bounds_rows, row_violation, solve_qp, solve_qp_lanes
from npgmv_jax.qp_box import ACTIVE_SET_ITERS
from npgmv_jax.qp_ipm import _ipm


def box_qp(rng, n, cols, scale, neq=0, inf_frac=0.2):
    """Strictly convex QP with rows ``scale_i x[cols_i]``, bounds around a random point (many
    active); the first ``neq`` rows are equalities."""
    A = rng.standard_normal((n, n))
    H = A @ A.T / n + 0.1 * np.eye(n)
    g = 3.0 * rng.standard_normal(n)
    G = np.zeros((len(cols), n))
    G[np.arange(len(cols)), cols] = scale
    Gx0 = G @ (0.2 * rng.standard_normal(n))
    lo = Gx0 - rng.uniform(0.05, 0.5, len(cols))
    hi = Gx0 + rng.uniform(0.05, 0.5, len(cols))
    lo[rng.uniform(size=len(cols)) < inf_frac] = -np.inf
    hi[rng.uniform(size=len(cols)) < inf_frac] = np.inf
    lo[:neq] = hi[:neq] = Gx0[:neq]
    return H, g, G, lo, hi


CASES = {
    "identity": (8, np.arange(8), np.ones(8)),
    "scaled, negative, permuted": (8, np.array([3, 0, 7, 5, 1, 2, 6, 4]), np.linspace(-2, 3, 8)),
    "subset of the columns": (9, np.array([7, 1, 4, 0]), np.array([0.5, -1.0, 2.0, 1.0])),
}


def test_bounds_rows_recognises_only_simple_bounds():
    cols, scale = bounds_rows(np.array([[0.0, 2.0, 0.0], [-1.0, 0.0, 0.0]]))
    np.testing.assert_array_equal(cols, [1, 0])
    np.testing.assert_array_equal(scale, [2.0, -1.0])
    assert bounds_rows(np.array([[1.0, 1.0, 0.0]])) is None  # two nonzeros in a row
    assert bounds_rows(np.array([[1.0, 0.0], [2.0, 0.0]])) is None  # a column bounded twice
    assert bounds_rows(np.array([[0.0, 0.0]])) is None  # an empty row
    assert bounds_rows(np.zeros((0, 3))) is None
    assert bounds_rows(jnp.eye(3)) is None  # a jax.Array (traced inside jit) is never recognised


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("neq", [0, 2])
def test_bounds_path_equals_dense_path_and_kkt(case, neq):
    n, cols, scale = CASES[case]
    rng = np.random.default_rng(len(case) + 10 * neq)
    for _ in range(3):
        H, g, G, lo, hi = box_qp(rng, n, cols, scale, neq)
        xb, ib = solve_qp(H, g, G, lo, hi)  # NumPy G: the bounds path
        xd, i_d = solve_qp(H, g, jnp.asarray(G), lo, hi)  # the dense path
        xb, yb = np.asarray(xb), np.asarray(ib.y)
        assert int(ib.status) == int(i_d.status) == SOLVED
        # the box path's active-set solution = the dense path's interior-point one: x to 1e-8,
        # y to 1e-6, without the interior-point fallback (at most ACTIVE_SET_ITERS solves)
        np.testing.assert_allclose(xb, np.asarray(xd), rtol=0, atol=1e-8)
        np.testing.assert_allclose(yb, np.asarray(i_d.y), rtol=0, atol=1e-6)
        assert 1 <= int(ib.iterations) <= min(ACTIVE_SET_ITERS, int(i_d.iterations))
        # KKT conditions with the returned row multipliers (independent of either path)
        assert np.max(np.abs(H @ xb + g + G.T @ yb)) <= 1e-7
        assert float(row_violation(G, lo, hi, xb)) <= 1e-8
        Gx = G @ xb
        gap = np.where(yb > 0, hi - Gx, np.where(yb < 0, Gx - lo, 0.0))
        assert np.max(np.abs(yb) * np.abs(gap)) <= 1e-8
        assert np.sum(np.abs(yb) > 1e-6) >= 1  # some row active
        # the reported residuals are in the rows' units
        assert float(ib.primal_residual) == pytest.approx(
            float(row_violation(G, lo, hi, xb)), abs=1e-14
        )
        assert float(ib.dual_residual) <= 1e-7


@pytest.mark.parametrize("case", list(CASES))
def test_interior_point_box_path_equals_dense_path(case):
    """The box path's fallback, the interior-point method on ``G = I`` with the products
    skipped, takes the dense path's iterates (x to 1e-8, iterations within one)."""
    n, cols, scale = CASES[case]
    rng = np.random.default_rng(len(case))
    for _ in range(3):
        H, g, G, lo, hi = box_qp(rng, n, cols, scale, 1)
        H, g, G, lo, hi = (jnp.asarray(a) for a in (H, g, G, lo, hi))
        z = jnp.zeros(n)

        def ipm(G_, lo_, hi_, ident, H=H, g=g, z=z):
            return _ipm(H, g, G_, lo_, hi_, z, jnp.zeros(lo_.shape), 30, 1e-10, False, False, ident)

        lo_x, hi_x, _ = _to_bounds(bounds_rows(np.asarray(G)), n, lo, hi, jnp.zeros(lo.shape))
        xb, _, sb = ipm(jnp.eye(n), lo_x, hi_x, True)
        xd, _, sd = ipm(G, lo, hi, False)
        assert int(sb[0]) == int(sd[0]) == SOLVED
        np.testing.assert_allclose(np.asarray(xb), np.asarray(xd), rtol=0, atol=1e-8)
        assert abs(int(sb[1]) - int(sd[1])) <= 1


def test_bounds_path_warm_start_and_derivatives():
    n, cols, scale = CASES["scaled, negative, permuted"]
    H, g, G, lo, hi = box_qp(np.random.default_rng(3), n, cols, scale, inf_frac=0.0)
    x0, i0 = solve_qp(H, g, G, lo, hi)
    # a multiplier warm start from the solution converges in fewer iterations, same solution
    xw, iw = solve_qp(H, g, G, lo, hi, x0, i0.y)
    assert int(iw.status) == SOLVED and int(iw.iterations) < int(i0.iterations)
    np.testing.assert_allclose(np.asarray(xw), np.asarray(x0), rtol=0, atol=1e-8)

    # derivatives in g, lo, hi through the bounds path = through the dense path (1e-8)
    def x_of(Gm):
        return lambda g, lo, hi: solve_qp(H, g, Gm, lo, hi, tol=1e-12, iters=60)[0]

    jb = jax.jacfwd(x_of(G), argnums=(0, 1, 2))(g, lo, hi)
    jd = jax.jacfwd(x_of(jnp.asarray(G)), argnums=(0, 1, 2))(g, lo, hi)
    for a, b in zip(jb, jd, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-8)
    assert np.max(np.abs(np.asarray(jb[2]))) > 1e-2  # an upper bound moves the solution
    gb = jax.grad(lambda hi: jnp.sum(x_of(G)(g, lo, hi) ** 2))(hi)
    gd = jax.grad(lambda hi: jnp.sum(x_of(jnp.asarray(G))(g, lo, hi) ** 2))(hi)
    np.testing.assert_allclose(np.asarray(gb), np.asarray(gd), rtol=0, atol=1e-8)


@pytest.mark.parametrize("capacity", [0.25, 3])
def test_compacted_lanes_with_bounds_equal_dense_uncompacted(capacity):
    """``solve_qp_lanes`` under ``vmap`` with a NumPy bounds ``G`` (shared by the lanes) = the
    dense path with the QP on every lane, per lane; capacity 3 overflows (several passes)."""
    n, cols, scale = CASES["subset of the columns"]
    rng = np.random.default_rng(4)
    probs = [box_qp(rng, n, cols, scale, neq=1, inf_frac=0.0) for _ in range(16)]
    H, g, _, lo, hi = (np.stack(a) for a in zip(*probs, strict=True))
    G = probs[0][2]
    active = np.arange(16) % 3 != 0  # 10 of 16 lanes
    x_def = np.stack([np.linalg.solve(h, -q) for h, q in zip(H, g, strict=True)])

    def run(Gm, cap):
        def one(a, xd, H, g, lo, hi):
            x, info = solve_qp_lanes(a, xd, H, g, Gm, lo, hi, capacity=cap)
            return x, info.y, info.status, info.iterations

        return jax.jit(jax.vmap(one))(active, x_def, H, g, lo, hi)

    xb, yb, sb, kb = run(G, capacity)
    xd, yd, sd, kd = run(jnp.asarray(G), None)
    xe, ye, se, ke = run(G, None)  # the box path on every lane
    np.testing.assert_allclose(np.asarray(xb), np.asarray(xd), rtol=0, atol=1e-8)
    np.testing.assert_allclose(np.asarray(yb), np.asarray(yd), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(sb), np.asarray(sd))
    np.testing.assert_allclose(np.asarray(xb), np.asarray(xe), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(kb), np.asarray(ke))  # the same solves per lane
    # inactive lanes: the default, no iterations, zero multipliers
    np.testing.assert_array_equal(np.asarray(xb)[~active], x_def[~active])
    assert np.all(np.asarray(kb)[~active] == 0) and np.all(np.asarray(yb)[~active] == 0)
    assert np.all(np.asarray(kb)[active] > 0)


def test_bounds_path_float32():
    n, cols, scale = CASES["scaled, negative, permuted"]
    H, g, G, lo, hi = box_qp(np.random.default_rng(5), n, cols, scale, neq=1)
    xd, _ = solve_qp(H, g, jnp.asarray(G), lo, hi)
    a32 = [np.asarray(a, np.float32) for a in (H, g, G, lo, hi)]
    x, info = solve_qp(*a32)
    assert x.dtype == jnp.float32 and info.y.dtype == jnp.float32
    assert int(info.status) == SOLVED
    # float32: 1e-3 relative to the float64 solution
    err = np.max(np.abs(np.asarray(x, np.float64) - np.asarray(xd)))
    assert err <= 1e-3 * (1 + np.max(np.abs(np.asarray(xd))))


@pytest.mark.parametrize("n_active", [5, 6, 7, 8, 9, 14, 15])
def test_pass_boundaries_equal_uncompacted(n_active):
    """Capacity 8: every active lane is solved once, whatever the count left for the last pass
    (below, at and above 8, a second pass partly padded), and equals the QP on every lane;
    inactive lanes keep the default."""
    n, cols, scale = CASES["identity"]
    rng = np.random.default_rng(n_active)
    probs = [box_qp(rng, n, cols, scale, inf_frac=0.0) for _ in range(16)]
    H, g, _, lo, hi = (np.stack(a) for a in zip(*probs, strict=True))
    G = probs[0][2]
    active = np.zeros(16, bool)
    active[rng.permutation(16)[:n_active]] = True
    x_def = np.zeros((16, n))

    def run(cap):
        def one(a, xd, H, g, lo, hi):
            x, info = solve_qp_lanes(a, xd, H, g, G, lo, hi, capacity=cap)
            return x, info.status, info.iterations

        return jax.jit(jax.vmap(one))(active, x_def, H, g, lo, hi)

    xc, sc, kc = run(8)
    xe, se, ke = run(None)
    np.testing.assert_allclose(np.asarray(xc), np.asarray(xe), rtol=0, atol=1e-8)
    np.testing.assert_array_equal(np.asarray(sc), np.asarray(se))
    assert np.all(np.abs(np.asarray(kc) - np.asarray(ke)) <= 1)
    assert np.all(np.asarray(kc)[active] > 0) and np.all(np.asarray(kc)[~active] == 0)
    assert np.all(np.asarray(xc)[~active] == 0.0)
