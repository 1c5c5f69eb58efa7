"""The box path's active-set method (qp_box, docs/algorithm.md §7) and its interior-point fallback.

References: OSQP (polished, eps 1e-10; ``test_qp.osqp_solve``) and the dense interior-point path
(``G`` as a ``jax.Array``); the KKT conditions checked directly. Cases: random box QPs with
equalities and infinite sides, an instance on which the active-set iteration cycles (so it falls
back to the interior-point method, alone and beside lanes that do not), infeasible bounds, warm
starts, the guess, ``vmap`` inside a ``lax.cond``, and float32.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npgmv_jax.qp import INFEASIBLE, SOLVED, solve_qp
from npgmv_jax.qp_box import ACTIVE_SET_ITERS
from tests.test_qp import osqp_solve

# A 3 x 3 box QP (|x_i| <= 1) on which the primal-dual active-set iteration cycles (found by a
# random search; H is positive definite, eigenvalues 0.12 .. 3.58, but not an M-matrix).
H_CYCLE = np.array([[2.936, -0.224, 1.324], [-0.224, 0.760, 0.012], [1.324, 0.012, 0.765]])
G_CYCLE = np.array([1.472, -0.126, 1.340])
EYE3 = np.eye(3)
box = jax.jit(lambda H, g, lo, hi: solve_qp(H, g, EYE3, lo, hi))  # NumPy G: the box path
dense = jax.jit(lambda H, g, lo, hi: solve_qp(H, g, jnp.eye(3), lo, hi))  # interior point


def random_box(rng, n, inf_frac=0.2, neq=0):
    A = rng.standard_normal((n, n))
    H = A @ A.T / n + 0.05 * np.eye(n)
    g = 4.0 * rng.standard_normal(n)
    lo, hi = -rng.uniform(0.2, 1.0, n), rng.uniform(0.2, 1.0, n)
    lo[rng.uniform(size=n) < inf_frac] = -np.inf
    hi[rng.uniform(size=n) < inf_frac] = np.inf
    lo[:neq] = hi[:neq] = 0.1
    return H, g, lo, hi


def test_active_set_solution_is_exact_and_equals_osqp():
    """Random box QPs (n = 10): the solution = OSQP's to 1e-7; the active variables sit exactly
    on their bounds, the free ones inside, multipliers of the right sign, stationarity to 1e-12;
    the active-set method converged by itself (at most ACTIVE_SET_ITERS solves)."""
    rng = np.random.default_rng(0)
    n, I = 10, np.eye(10)
    for trial in range(12):
        H, g, lo, hi = random_box(rng, n, neq=trial % 3)
        x, info = solve_qp(H, g, I, lo, hi)
        x, y = np.asarray(x), np.asarray(info.y)
        assert int(info.status) == SOLVED and 1 <= int(info.iterations) <= ACTIVE_SET_ITERS
        np.testing.assert_allclose(x, osqp_solve(H, g, I, lo, hi), rtol=0, atol=1e-7)
        up, low = y > 0, y < 0
        assert np.all(x[up] == hi[up]) and np.all(x[low] == lo[low])  # exactly on the bound
        free = y == 0
        assert np.all((x[free] >= lo[free]) & (x[free] <= hi[free]))
        assert np.max(np.abs(H @ x + g + y)) <= 1e-12 * (1 + np.max(np.abs(g)))
        assert np.sum(~free) >= 1


def test_cycling_instance_falls_back_to_interior_point():
    lo, hi = -np.ones(3), np.ones(3)
    x, info = box(H_CYCLE, G_CYCLE, lo, hi)
    xd, idn = dense(H_CYCLE, G_CYCLE, lo, hi)
    assert int(info.status) == SOLVED
    # the active-set solves, then the interior-point iterations (as many as the dense path's)
    assert int(info.iterations) - ACTIVE_SET_ITERS == pytest.approx(int(idn.iterations), abs=1)
    np.testing.assert_allclose(np.asarray(x), np.asarray(xd), rtol=0, atol=1e-9)
    np.testing.assert_allclose(
        np.asarray(x), osqp_solve(H_CYCLE, G_CYCLE, EYE3, lo, hi), rtol=0, atol=1e-7
    )


def test_batch_with_a_falling_back_lane_equals_each_lane_alone():
    """Under ``vmap`` the lanes that fall back are gathered (here 2 of 9, sub-batches of
    ceil(9 / 4) = 3 lanes): every lane = its unbatched solve (x to 1e-12, same iterations and
    status), and the lanes that converged did not pay the fallback's iterations."""
    rng = np.random.default_rng(1)
    probs = [random_box(rng, 3, inf_frac=0.0) for _ in range(9)]
    for i in (2, 6):
        probs[i] = (H_CYCLE, G_CYCLE, -np.ones(3), np.ones(3))
    H, g, lo, hi = (np.stack(a) for a in zip(*probs, strict=True))
    xb, ib = jax.jit(jax.vmap(box))(H, g, lo, hi)
    its = np.asarray(ib.iterations)
    for i in range(9):
        x1, i1 = box(H[i], g[i], lo[i], hi[i])
        np.testing.assert_allclose(np.asarray(xb[i]), np.asarray(x1), rtol=0, atol=1e-12)
        assert its[i] == int(i1.iterations) and int(ib.status[i]) == int(i1.status) == SOLVED
    assert np.all(its[[2, 6]] > ACTIVE_SET_ITERS)
    assert np.all(np.delete(its, [2, 6]) <= ACTIVE_SET_ITERS)


def test_infeasible_bounds_report_infeasible():
    lo, hi = -np.ones(3), np.ones(3)
    lo[1], hi[1] = 0.5, -0.5
    x, info = box(np.eye(3) * 2.0, np.ones(3), lo, hi)
    assert int(info.status) == INFEASIBLE and np.all(np.isfinite(np.asarray(x)))


def test_warm_start_from_the_solution_takes_one_solve():
    rng = np.random.default_rng(2)
    H, g, lo, hi = random_box(rng, 8, inf_frac=0.0)
    x0, i0 = solve_qp(H, g, np.eye(8), lo, hi)
    assert int(i0.iterations) >= 2
    xw, iw = solve_qp(H, g, np.eye(8), lo, hi, x0, i0.y)
    assert int(iw.status) == SOLVED and int(iw.iterations) == 1
    np.testing.assert_allclose(np.asarray(xw), np.asarray(x0), rtol=0, atol=1e-12)
    # the unconstrained minimiser as the guess: the cold start's first active set (without
    # computing it), the same solves; the solution as the guess: one solve
    xu = np.linalg.solve(H, -g)
    xg, ig = solve_qp(H, g, np.eye(8), lo, hi, x_guess=xu)
    assert int(ig.iterations) == int(i0.iterations)
    np.testing.assert_allclose(np.asarray(xg), np.asarray(x0), rtol=0, atol=1e-12)
    xs = np.where(np.asarray(i0.y) > 0, hi + 1, np.where(np.asarray(i0.y) < 0, lo - 1, x0))
    xg, ig = solve_qp(H, g, np.eye(8), lo, hi, x_guess=xs)
    assert int(ig.iterations) == 1
    np.testing.assert_allclose(np.asarray(xg), np.asarray(x0), rtol=0, atol=1e-12)


def test_box_path_under_a_vmapped_cond():
    """A ``lax.cond`` with a batched predicate batches every operand: the box solver's
    ``custom_vmap`` must close over no array constant (it cannot batch one)."""

    def f(g, lo):
        return jax.lax.cond(
            g[0] > 0, lambda: -g / 2, lambda: solve_qp(2 * jnp.eye(3), g, EYE3, lo, 1 + lo)[0]
        )

    g = jnp.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    x = jax.jit(jax.vmap(f))(g, -jnp.ones((2, 3)))
    np.testing.assert_allclose(np.asarray(x), [[-0.5, -1.0, -1.5], [0.0, -1.0, 0.0]], atol=1e-12)


def test_float32_ill_conditioned_falls_back_without_nan():
    """float32, cond(H) ~ 1e9: the active-set solve's Cholesky may fail (non-finite); the lane
    falls back to the (regularised) interior-point method, never a silent NaN."""
    rng = np.random.default_rng(3)
    Q, _ = np.linalg.qr(rng.standard_normal((6, 6)))
    H = (Q * np.logspace(0, 9, 6)) @ Q.T
    g = rng.standard_normal(6) * 1e3
    lo, hi = -np.ones(6), np.ones(6)
    x, info = solve_qp(*(np.asarray(a, np.float32) for a in (H, g, np.eye(6), lo, hi)))
    assert x.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(x)))
    assert int(info.status) in (SOLVED, 1)
    assert float(info.primal_residual) <= 1e-5


def _constrained_batch(rng, B=6, n=6):
    """Constrained-step QPs ``min ||M V + b||^2`` with a box on V (a NumPy identity: the box
    path); about half of the lanes need the QP."""
    M = rng.standard_normal((B, n, n)) + 3 * np.eye(n)
    b = 3 * rng.standard_normal((B, n))
    b[::2] *= 0.05  # these lanes' unconstrained solution is feasible
    return M, b, np.eye(n), -np.ones(n), np.ones(n)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_constrained_compacted_box_equals_every_lane_with_derivatives(dtype):
    """``solve_constrained`` under ``vmap`` with ``compact`` (the cost ``M'M`` formed inside the
    pass, ``solve_qp_lanes(prepare=...)``) = the QP on every lane: the moves (1e-10; float32
    2e-4) and their derivative in ``b`` (forward mode, 1e-8; float32 2e-3)."""
    from npgmv_jax.constraints import solve_constrained

    M, b, G, lo, hi = (np.asarray(a, dtype) for a in _constrained_batch(np.random.default_rng(4)))

    def run(compact):
        def one(M, b):
            return solve_constrained(M, b, G.astype(dtype), lo, hi, compact=compact)

        def moves(b):
            return jax.vmap(lambda M, b: one(M, b)[0])(M, b)

        V, info = jax.jit(jax.vmap(one))(M, b)
        _, dV = jax.jit(lambda b: jax.jvp(moves, (b,), (jnp.ones_like(b),)))(b)
        return np.asarray(V), np.asarray(dV), info

    Vc, dVc, ic = run(0.5)
    Ve, dVe, ie = run(None)
    assert Vc.dtype == dtype
    need = ~np.asarray(ic.unconstrained)
    assert 0 < need.sum() < len(need)
    tol, dtol = (1e-10, 1e-8) if dtype == np.float64 else (2e-4, 2e-3)
    np.testing.assert_allclose(Vc, Ve, rtol=0, atol=tol)
    np.testing.assert_allclose(dVc, dVe, rtol=0, atol=dtol * (1 + np.abs(dVe).max()))
    assert np.all(np.asarray(ic.status) == SOLVED) and np.all(np.isfinite(dVc))
    assert np.all(np.asarray(ic.iterations)[need] >= 1)
    assert np.max(np.abs(Vc)) <= 1 + 1e-6  # inside the box


def test_constrained_compacted_box_reverse_mode():
    """Reverse mode through the compacted box path (``prepare``'s tangent is linear) = through
    the QP on every lane (1e-12)."""
    from npgmv_jax.constraints import solve_constrained

    M, b, G, lo, hi = _constrained_batch(np.random.default_rng(5))

    def loss(b, compact):
        V = jax.vmap(lambda M, b: solve_constrained(M, b, G, lo, hi, compact=compact)[0])(M, b)
        return jnp.sum(V**2 * jnp.arange(V.shape[-1]))

    gc = jax.jit(jax.grad(lambda b: loss(b, 0.5)))(b)
    ge = jax.jit(jax.grad(lambda b: loss(b, None)))(b)
    assert np.max(np.abs(np.asarray(ge))) > 1e-2
    np.testing.assert_allclose(np.asarray(gc), np.asarray(ge), rtol=0, atol=1e-12)


def test_start_of_the_wrong_shape_is_one_clear_error():
    H, g = 2.0 * np.eye(3), np.ones(3)
    lo, hi = -np.ones(3), np.ones(3)
    with pytest.raises(ValueError, match=r"solve_qp: x_guess: expected shape \(3,\), got shape"):
        solve_qp(H, g, EYE3, lo, hi, x_guess=np.zeros(4))
    with pytest.raises(ValueError, match=r"solve_qp: y_warm: expected shape \(3,\)"):
        solve_qp(H, g, EYE3, lo, hi, np.zeros(3), np.zeros(2))
    from npgmv_jax.qp import solve_qp_lanes

    with pytest.raises(ValueError, match=r"solve_qp_lanes: x_warm: expected shape \(3,\)"):
        solve_qp_lanes(True, np.zeros(3), H, g, EYE3, lo, hi, np.zeros(5))
