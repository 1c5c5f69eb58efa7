"""QP solver (docs/algorithm.md §7): against OSQP at high accuracy, qpax as a second reference, batching,
warm starts, float32, failure statuses, and implicit derivatives against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from npgmv_jax.qp import INFEASIBLE, SOLVED, active_set, row_violation, solve_qp, solve_qp_qpax

# Module-level jitted entry points, shared by the tests (one compilation per problem size).
solve = jax.jit(solve_qp, static_argnames=("iters", "tol"))
solve_warm = jax.jit(lambda H, g, G, lo, hi, x, y: solve_qp(H, g, G, lo, hi, x, y))
solve_batch = jax.jit(jax.vmap(solve_qp))
solve_qpax = jax.jit(solve_qp_qpax)


def random_qp(rng, n, mc, neq=0, inf_frac=0.2):
    """Strictly convex QP whose rows hold at a random point (so it is feasible); many active."""
    A = rng.standard_normal((n, n))
    H = A @ A.T / n + 0.1 * np.eye(n)
    g = 2.0 * rng.standard_normal(n)
    G = rng.standard_normal((mc, n))
    x0 = 0.3 * rng.standard_normal(n)
    Gx0 = G @ x0
    lo = Gx0 - rng.uniform(0.1, 1.0, mc)
    hi = Gx0 + rng.uniform(0.1, 1.0, mc)
    lo[rng.uniform(size=mc) < inf_frac] = -np.inf
    hi[rng.uniform(size=mc) < inf_frac] = np.inf
    lo[:neq] = hi[:neq] = Gx0[:neq]
    return H, g, G, lo, hi


def osqp_solve(H, g, G, lo, hi):
    """Independent CPU reference: OSQP at eps 1e-10 with solution polishing."""
    prob = osqp.OSQP()
    big = 1e30
    prob.setup(
        sp.csc_matrix(np.triu(H)),
        g,
        sp.csc_matrix(G),
        np.where(np.isfinite(lo), lo, -big),
        np.where(np.isfinite(hi), hi, big),
        eps_abs=1e-10,
        eps_rel=1e-10,
        polishing=True,
        max_iter=200_000,
        verbose=False,
    )
    res = prob.solve(raise_error=False)
    assert res.info.status == "solved", res.info.status
    return res.x


def objective(H, g, x):
    return 0.5 * x @ H @ x + g @ x


@pytest.mark.parametrize("n, mc, neq", [(4, 8, 0), (12, 30, 0), (12, 30, 3), (30, 70, 4)])
def test_matches_osqp(n, mc, neq):
    rng = np.random.default_rng(n * 100 + mc + neq)
    for _ in range(4):
        H, g, G, lo, hi = random_qp(rng, n, mc, neq)
        x, info = solve(H, g, G, lo, hi)
        x = np.asarray(x)
        xo = osqp_solve(H, g, G, lo, hi)
        fo = objective(H, g, xo)
        assert int(info.status) == SOLVED
        # objective to 1e-6 relative, rows to 1e-6, solution to 1e-5
        assert abs(objective(H, g, x) - fo) <= 1e-6 * (1 + abs(fo))
        assert abs(float(info.objective) - fo) <= 1e-6 * (1 + abs(fo))
        assert float(row_violation(G, lo, hi, x)) <= 1e-6
        assert np.max(np.abs(x - xo)) <= 1e-5
        # equality rows hold to 1e-8
        if neq:
            assert np.max(np.abs(G[:neq] @ x - lo[:neq])) <= 1e-8
        # multipliers satisfy stationarity H x + g + G'y = 0 (OSQP convention) to 1e-6
        assert np.max(np.abs(H @ x + g + G.T @ np.asarray(info.y))) <= 1e-6


def test_qpax_second_reference():
    rng = np.random.default_rng(7)
    for _ in range(3):
        H, g, G, lo, hi = random_qp(rng, 12, 30, inf_frac=0.0)
        x, info = solve(H, g, G, lo, hi)
        xq, _, _ = solve_qpax(H, g, G, lo, hi)
        # the two interior-point codes agree to 1e-6 in the objective and 1e-5 in x
        assert abs(float(objective(H, g, np.asarray(xq)) - info.objective)) <= 1e-6
        assert np.max(np.abs(np.asarray(x) - np.asarray(xq))) <= 1e-5


def test_inactive_constraints_give_unconstrained_solution():
    rng = np.random.default_rng(1)
    H, g, G, _, _ = random_qp(rng, 12, 30)
    x_unc = np.linalg.solve(H, -g)
    Gx = G @ x_unc
    lo, hi = Gx - 10.0, Gx + 10.0
    lo[::3], hi[1::3] = -np.inf, np.inf
    x, info = solve(H, g, G, lo, hi)
    assert int(info.status) == SOLVED
    # every row inactive: the barrier's bias is O(mu / slack), here below 1e-10
    assert np.max(np.abs(np.asarray(x) - x_unc)) <= 1e-10
    assert np.max(np.abs(np.asarray(info.y))) <= 1e-10


def test_no_rows_and_all_infinite_rows():
    rng = np.random.default_rng(2)
    H, g, G, _, _ = random_qp(rng, 4, 8)
    x_unc = np.linalg.solve(H, -g)
    x0, info0 = solve(H, g, np.zeros((0, 4)), np.zeros(0), np.zeros(0))
    inf = np.full(8, np.inf)
    x1, info1 = solve(H, g, G, -inf, inf)
    for x, info in ((x0, info0), (x1, info1)):
        assert int(info.status) == SOLVED
        assert np.max(np.abs(np.asarray(x) - x_unc)) <= 1e-12


def test_infeasible_problems_report_status_2():
    H, g = np.eye(2), np.array([1.0, -1.0])
    # inconsistent bounds on one row
    G = np.array([[1.0, 0.0], [0.0, 1.0]])
    x, info = solve(H, g, G, np.array([1.0, -1.0]), np.array([0.0, 1.0]))
    assert int(info.status) == INFEASIBLE
    # consistent bounds per row, but the rows contradict each other: x1 >= 1 and x1 + 0 x2 <= 0
    G = np.array([[1.0, 0.0], [1.0, 0.0]])
    x, info = solve(H, g, G, np.array([1.0, -np.inf]), np.array([np.inf, 0.0]))
    assert int(info.status) == INFEASIBLE
    assert np.all(np.isfinite(np.asarray(x)))


def test_vmap_equals_loop():
    rng = np.random.default_rng(3)
    probs = [random_qp(rng, 12, 30, neq=int(i % 3 == 0)) for i in range(64)]
    batch = [jnp.asarray(np.stack(a)) for a in zip(*probs, strict=True)]
    xb, ib = solve_batch(*batch)
    for i, p in enumerate(probs):
        x, info = solve(*p)
        # batched = looped to 1e-10 (converged lanes are frozen while others finish)
        np.testing.assert_allclose(np.asarray(xb[i]), np.asarray(x), rtol=0, atol=1e-10)
        assert int(ib.status[i]) == int(info.status) == SOLVED
        assert int(ib.iterations[i]) == int(info.iterations)


def test_warm_start_same_solution_fewer_iterations():
    rng = np.random.default_rng(4)
    its_cold, its_warm = [], []
    for _ in range(4):
        H, g, G, lo, hi = random_qp(rng, 12, 30)
        x, info = solve(H, g, G, lo, hi)
        g2 = g + 0.05 * rng.standard_normal(12)  # next step: a nearby problem
        x_cold, i_cold = solve(H, g2, G, lo, hi)
        x_warm, i_warm = solve_warm(H, g2, G, lo, hi, x, info.y)
        assert int(i_warm.status) == SOLVED
        np.testing.assert_allclose(np.asarray(x_warm), np.asarray(x_cold), rtol=0, atol=1e-7)
        its_cold.append(int(i_cold.iterations))
        its_warm.append(int(i_warm.iterations))
    assert sum(its_warm) < sum(its_cold), (its_warm, its_cold)


def test_float32():
    rng = np.random.default_rng(5)
    for _ in range(3):
        H, g, G, lo, hi = random_qp(rng, 12, 30, neq=2)
        xo = osqp_solve(H, g, G, lo, hi)
        args32 = [jnp.asarray(a, jnp.float32) for a in (H, g, G, lo, hi)]
        x, info = solve(*args32)
        assert x.dtype == jnp.float32 and info.objective.dtype == jnp.float32
        assert int(info.status) == SOLVED
        # float32: 1e-3 relative in x, 1e-4 relative in the objective
        assert np.max(np.abs(np.asarray(x, np.float64) - xo)) <= 1e-3 * (1 + np.abs(xo).max())
        fo = objective(H, g, xo)
        assert abs(float(info.objective) - fo) <= 1e-4 * (1 + abs(fo))


def _fd_problem():
    """Small problem with 3 of 6 rows active (two lower, one upper) in 5 variables, multipliers
    >= 0.2 and inactive slacks >= 0.25 (strict complementarity, a locally constant active set)."""
    rng = np.random.default_rng(10)
    H, g, G, lo, hi = random_qp(rng, 5, 6, inf_frac=0.0)
    x, info = solve(H, g, G, lo, hi, tol=1e-13, iters=60)
    act_lo, act_hi = (np.asarray(a) for a in active_set(G, lo, hi, x, info.y))
    assert act_lo.sum() == 2 and act_hi.sum() == 1, (act_lo, act_hi)
    return H, g, G, lo, hi


def test_gradient_matches_finite_differences():
    H, g, G, lo, hi = _fd_problem()
    w = np.linspace(1.0, -0.5, g.shape[0])

    def loss(H, g, G, lo, hi):
        x, _ = solve_qp(H, g, G, lo, hi, tol=1e-13, iters=60)
        return w @ x

    loss_j = jax.jit(loss)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3, 4)))(H, g, G, lo, hi)
    args = [H, g, G, lo, hi]
    h = 1e-6
    for k in range(5):
        fd = np.zeros_like(args[k])
        for idx in np.ndindex(args[k].shape):
            plus, minus = [a.copy() for a in args], [a.copy() for a in args]
            plus[k][idx] += h
            minus[k][idx] -= h
            fd[idx] = (loss_j(*plus) - loss_j(*minus)) / (2 * h)
        # central differences vs implicit KKT derivative: 1e-4 relative to the largest entry
        err = np.max(np.abs(np.asarray(grads[k]) - fd))
        assert err <= 1e-4 * np.max(np.abs(fd)), (k, err)
        assert np.max(np.abs(fd)) > 1e-2  # not a vertex: every argument moves the solution


def test_jvp_of_equality_bound_moves_solution_along_it():
    # min 1/2 |x|^2 s.t. x0 + x1 = c: x = (c/2, c/2), and dx/dc = (1/2, 1/2) as lo == hi == c moves
    H, g, G = np.eye(2), np.zeros(2), np.array([[1.0, 1.0]])

    def x_of(c):
        return solve_qp(H, g, G, c[None], c[None])[0]

    x, dx = jax.jit(lambda c, t: jax.jvp(x_of, (c,), (t,)))(jnp.asarray(3.0), jnp.asarray(1.0))
    np.testing.assert_allclose(np.asarray(x), [1.5, 1.5], atol=1e-10)
    np.testing.assert_allclose(np.asarray(dx), [0.5, 0.5], atol=1e-10)


def test_second_call_does_not_recompile():
    rng = np.random.default_rng(6)
    step = jax.jit(lambda *a: solve_qp(*a))  # a fresh function: its own compilation cache
    p1, p2 = random_qp(rng, 4, 8), random_qp(rng, 4, 8)
    step(*p1)
    n = step._cache_size()
    step(*p2)  # new numbers, same shapes and static options
    assert step._cache_size() == n == 1


def test_float32_raises_a_float64_tolerance_to_what_it_can_reach():
    """A tolerance below FLOAT32_MIN_TOL (a float64 config's qp.tol run in float32) is raised
    to it: the solve reports success instead of spending its budget on an unreachable target,
    at the same point as asking for FLOAT32_MIN_TOL itself; float64 keeps the tolerance."""
    from npgmv_jax.qp import FLOAT32_MIN_TOL, resolve_tol

    assert resolve_tol(1e-8, jnp.float32) == FLOAT32_MIN_TOL == resolve_tol(None, jnp.float32)
    assert resolve_tol(1e-3, jnp.float32) == 1e-3 and resolve_tol(1e-13, jnp.float64) == 1e-13
    H, g, G, lo, hi = random_qp(np.random.default_rng(11), 8, 6)
    a32 = [np.asarray(a, np.float32) for a in (H, g, G, lo, hi)]
    x, info = solve(*a32, iters=40, tol=1e-10)
    x_min, info_min = solve(*a32, iters=40, tol=FLOAT32_MIN_TOL)
    assert int(info.status) == SOLVED and int(info.iterations) < 40
    np.testing.assert_array_equal(np.asarray(x), np.asarray(x_min))
    assert int(info.iterations) == int(info_min.iterations)
    ref = osqp_solve(H, g, G, lo, hi)
    assert np.max(np.abs(np.asarray(x, np.float64) - ref)) <= 1e-3 * (1 + np.max(np.abs(ref)))
