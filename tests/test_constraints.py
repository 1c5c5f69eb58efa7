"""Constraint rows in the move vector and the constrained NPGMV step (docs/algorithm.md §7)."""

import functools

import jax
import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from npgmv_jax.constraints import (
    Limits,
    constraint_rows,
    limit_blocks,
    make_limits,
    sequences,
    solve_constrained,
)
from npgmv_jax.profiles import connection_matrix
from npgmv_jax.qp import SOLVED

PROFILE = [[1, 2], [2, 2], [3, 1]]  # N + 1 = 9 samples, nv = 5 moves


# ------------------------------------------------------------------------------------------------
# Direct (loop) computations of the sequences the rows must reproduce.


def direct_sequences(T_u, beta, u_prev, V, m):
    """U and ΔU ((N+1), m) from the definitions, by a loop over samples."""
    seq = (T_u @ V).reshape(-1, m)
    if beta == 0:
        U = seq
        dU = np.empty_like(U)
        prev = u_prev
        for i in range(U.shape[0]):
            dU[i] = U[i] - prev
            prev = U[i]
    else:
        dU = seq
        U = np.empty_like(dU)
        acc = np.array(u_prev, float)
        for i in range(dU.shape[0]):
            acc = acc + dU[i]
            U[i] = acc
    return U, dU


def direct_feasible(limits: Limits, T_u, beta, u_prev, V, m, tol=0.0):
    U, dU = direct_sequences(T_u, beta, u_prev, V, m)
    Vm = V.reshape(-1, m)
    ok = True
    for arr, lo, hi in ((U, limits.u_min, limits.u_max), (dU, limits.du_min, limits.du_max)):
        ok &= bool(np.all(arr >= lo - tol) and np.all(arr <= hi + tol))
    ok &= bool(np.all(Vm >= limits.v_min - tol) and np.all(Vm <= limits.v_max + tol))
    return ok


def npgmv_problem(rng, m, r, beta, scale=1.0):
    """A special-form problem: M = T'(Y'Y + F)T + lam^2 I (F lower-triangular Toeplitz, so M is not
    symmetric), b = T'(Y'Dt + f); Y doubles as the output dynamic matrix Gy."""
    T = connection_matrix(PROFILE, m, incremental=beta == 1)
    n1 = T.shape[0] // m
    mask = np.kron(np.tril(np.ones((n1, n1))), np.ones((r, m)))
    Y = 0.5 * rng.standard_normal((n1 * r, n1 * m)) * mask
    F = np.kron(0.3 * np.eye(n1) + 0.1 * np.eye(n1, k=-1), np.eye(m))
    M = T.T @ (Y.T @ Y + F) @ T + 0.1**2 * np.eye(T.shape[1])
    Dt = scale * rng.standard_normal(n1 * r)
    b = T.T @ (Y.T @ Dt + 0.1 * rng.standard_normal(n1 * m))
    y_free = Dt.reshape(n1, r)
    return T, M, b, Y, y_free


def osqp_reference(M, b, G, lo, hi, Gs=None, los=None, his=None, l2=0.0, l1=0.0):
    """min ||MV+b||^2 + l2 (|e_lo|^2 + |e_hi|^2) + l1 sum(e) s.t. hard rows, soft rows with one
    slack per side (an independent formulation of the same optimum), by OSQP at eps 1e-10."""
    nV = M.shape[0]
    big = 1e30
    fin = lambda a, s: np.where(np.isfinite(a), a, s * big)
    if Gs is None:
        P, q, A, l, u = 2 * M.T @ M, 2 * M.T @ b, G, fin(lo, -1), fin(hi, 1)
    else:
        ms = Gs.shape[0]
        P = np.zeros((nV + 2 * ms, nV + 2 * ms))
        P[:nV, :nV] = 2 * M.T @ M
        P[nV:, nV:] = 2 * l2 * np.eye(2 * ms)
        q = np.concatenate([2 * M.T @ b, np.full(2 * ms, l1)])
        Z, I = np.zeros((ms, ms)), np.eye(ms)
        A = np.block(
            [
                [G, np.zeros((G.shape[0], 2 * ms))],
                [Gs, I, Z],  # G V + e_lo >= lo
                [Gs, Z, -I],  # G V - e_hi <= hi
                [np.zeros((2 * ms, nV)), np.eye(2 * ms)],  # e >= 0
            ]
        )
        l = np.concatenate([fin(lo, -1), fin(los, -1), np.full(ms, -big), np.zeros(2 * ms)])
        u = np.concatenate([fin(hi, 1), np.full(ms, big), fin(his, 1), np.full(2 * ms, big)])
    prob = osqp.OSQP()
    prob.setup(
        sp.csc_matrix(np.triu(P)),
        q,
        sp.csc_matrix(A),
        l,
        u,
        eps_abs=1e-10,
        eps_rel=1e-10,
        polishing=True,
        max_iter=200_000,
        verbose=False,
    )
    res = prob.solve(raise_error=False)
    assert res.info.status == "solved", res.info.status
    x = res.x
    return x[:nV], res.info.obj_val + b @ b


# ------------------------------------------------------------------------------------------------
# Shared jitted steps (static: T_u, beta, m, blocks, soft or not).


@functools.cache
def jitted_step(beta, m, with_y, objective="signal"):
    T = connection_matrix(PROFILE, m, incremental=beta == 1)

    def step(M, b, u_prev, limits, y_free, Gy):
        hard, soft = constraint_rows(limits, T, beta, u_prev, m, *((y_free, Gy) if with_y else ()))
        return solve_constrained(M, b, *hard, soft=soft, objective=objective)

    return jax.jit(step)


solve_c = jax.jit(solve_constrained)


# ------------------------------------------------------------------------------------------------
# Limits validation


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(u_min=[0.0, 3.0], u_max=[1.0, 2.0]),
            r"limits\.u_min\[1\]: expected <= u_max\[1\] = 2\.0, got 3\.0",
        ),
        (dict(du_min=[0.0, np.nan]), r"limits\.du_min\[1\]: expected a number or ±inf, got nan"),
        (dict(y_max=[1.0, 2.0, 3.0]), r"limits\.y_max: expected shape \(1,\), got shape \(3,\)"),
        (dict(v_min=np.inf), r"limits\.v_min\[0\]: expected < inf, got inf"),
        (dict(u_max="high"), r"limits\.u_max: expected a number or a sequence of 2 numbers"),
        (dict(slack_l2=-1.0), r"limits\.slack_l2: expected a finite number >= 0, got -1\.0"),
        (
            dict(y_min=0.0, slack_l2=0.0, slack_l1=0.0),
            r"limits\.slack_l2: expected slack_l2 > 0 or slack_l1 > 0 with output limits",
        ),
    ],
)
def test_make_limits_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_limits(2, 1, **kwargs)


def test_make_limits_defaults_and_broadcast():
    lim = make_limits(2, 1, u_max=1.5, du_min=[-0.1, -0.2])
    np.testing.assert_array_equal(lim.u_min, [-np.inf, -np.inf])
    np.testing.assert_array_equal(lim.u_max, [1.5, 1.5])
    np.testing.assert_array_equal(lim.du_min, [-0.1, -0.2])
    assert lim.y_min.shape == (1,) and lim.v_max.shape == (2,)
    assert limit_blocks(lim) == ("u", "du")


# ------------------------------------------------------------------------------------------------
# Rows reproduce U, ΔU, V and y


@pytest.mark.parametrize("beta", [0, 1])
@pytest.mark.parametrize("m", [1, 2])
def test_sequences_match_direct(beta, m):
    rng = np.random.default_rng(10 * beta + m)
    T = connection_matrix(PROFILE, m, incremental=beta == 1)
    u_prev = rng.standard_normal(m)
    Su, su, Sdu, sdu = sequences(T, beta, u_prev, m)
    for _ in range(3):
        V = rng.standard_normal(T.shape[1])
        U, dU = direct_sequences(T, beta, u_prev, V, m)
        # affine maps = loop definitions to 1e-12
        np.testing.assert_allclose(np.asarray(Su @ V + su), U.ravel(), atol=1e-12)
        np.testing.assert_allclose(np.asarray(Sdu @ V + sdu), dU.ravel(), atol=1e-12)


@pytest.mark.parametrize("beta", [0, 1])
@pytest.mark.parametrize("m", [1, 2])
def test_rows_without_dedupe_measure_distance_to_limits(beta, m):
    rng = np.random.default_rng(20 + 10 * beta + m)
    T = connection_matrix(PROFILE, m, incremental=beta == 1)
    n1, nV = T.shape[0] // m, T.shape[1]
    u_prev = rng.standard_normal(m)
    lim = make_limits(
        m,
        1,
        u_min=-rng.uniform(1, 2, m),
        u_max=rng.uniform(1, 2, m),
        du_min=-0.3,
        du_max=0.4,
        v_min=-2.0,
        v_max=2.5,
    )
    hard, _ = constraint_rows(lim, T, beta, u_prev, m, dedupe=False)
    assert hard.G.shape == (2 * n1 * m + nV, nV)
    V = rng.standard_normal(nV)
    U, dU = direct_sequences(T, beta, u_prev, V, m)
    GV = np.asarray(hard.G @ V)
    lo, hi = np.asarray(hard.lo), np.asarray(hard.hi)
    u_lo, u_hi = np.tile(lim.u_min, n1), np.tile(lim.u_max, n1)
    d_lo, d_hi = np.tile(lim.du_min, n1), np.tile(lim.du_max, n1)
    v_lo, v_hi = np.tile(lim.v_min, nV // m), np.tile(lim.v_max, nV // m)
    nU = n1 * m
    # G V - lo = (sequence - its lower limit), hi - G V = (upper limit - sequence), to 1e-12
    for sl, seq, a, c in (
        (slice(0, nU), U.ravel(), u_lo, u_hi),
        (slice(nU, 2 * nU), dU.ravel(), d_lo, d_hi),
        (slice(2 * nU, None), V, v_lo, v_hi),
    ):
        np.testing.assert_allclose(GV[sl] - lo[sl], seq - a, atol=1e-12)
        np.testing.assert_allclose(hi[sl] - GV[sl], c - seq, atol=1e-12)


@pytest.mark.parametrize("beta", [0, 1])
@pytest.mark.parametrize("m", [1, 2])
def test_deduplicated_rows_keep_the_feasible_set(beta, m):
    rng = np.random.default_rng(40 + 10 * beta + m)
    T = connection_matrix(PROFILE, m, incremental=beta == 1)
    u_prev = 0.2 * rng.standard_normal(m)
    lim = make_limits(m, 1, u_min=-0.8, u_max=0.9, du_min=-0.5, du_max=0.6, v_min=-0.7, v_max=0.7)
    hard, _ = constraint_rows(lim, T, beta, u_prev, m)
    full, _ = constraint_rows(lim, T, beta, u_prev, m, dedupe=False)
    assert hard.G.shape[0] < full.G.shape[0]  # held moves repeat rows; V rows repeat U or ΔU rows
    n_feasible = 0
    for _ in range(400):
        V = 0.35 * rng.standard_normal(T.shape[1])
        GV = np.asarray(hard.G @ V)
        ok_rows = bool(np.all(GV >= np.asarray(hard.lo)) and np.all(GV <= np.asarray(hard.hi)))
        assert ok_rows == direct_feasible(lim, T, beta, u_prev, V, m)
        n_feasible += ok_rows
    assert 20 < n_feasible < 380  # both outcomes were exercised


def test_output_rows_reproduce_prediction():
    rng = np.random.default_rng(3)
    m, r, beta = 2, 2, 1
    T, M, b, Y, y_free = npgmv_problem(rng, m, r, beta)
    lim = make_limits(m, r, y_min=[-1.0, -2.0], y_max=[1.5, 0.5])
    _, soft = constraint_rows(lim, T, beta, np.zeros(m), m, y_free, Y)
    V = rng.standard_normal(T.shape[1])
    y = y_free.ravel() + Y @ T @ V  # y(t+k+i|t) = y_free + Gy ΔU0, ΔU0 = T_u V
    n1 = T.shape[0] // m
    np.testing.assert_allclose(
        np.asarray(soft.G @ V - soft.lo), y - np.tile(lim.y_min, n1), atol=1e-12
    )
    np.testing.assert_allclose(
        np.asarray(soft.hi - soft.G @ V), np.tile(lim.y_max, n1) - y, atol=1e-12
    )
    # the same rows from Gy already in the moves (gy_moves: the step's moves-basis prediction)
    _, soft_mv = constraint_rows(lim, T, beta, np.zeros(m), m, y_free, Y @ T, gy_moves=True)
    for a, b in zip(soft_mv[:3], soft[:3], strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-12)
    with pytest.raises(ValueError, match=r"y_free, Gy: expected shapes"):
        constraint_rows(lim, T, beta, np.zeros(m), m, y_free, Y, gy_moves=True)


def test_shape_errors():
    T = connection_matrix(PROFILE, 2)
    lim = make_limits(2, 1)
    with pytest.raises(ValueError, match=r"beta: expected 0 or 1, got 2"):
        constraint_rows(lim, T, 2, np.zeros(2), 2)
    with pytest.raises(ValueError, match=r"y_free, Gy: expected both or neither"):
        constraint_rows(lim, T, 0, np.zeros(2), 2, np.zeros((9, 1)))
    with pytest.raises(ValueError, match=r"blocks: expected names from"):
        constraint_rows(lim, T, 0, np.zeros(2), 2, blocks=("y",))


# ------------------------------------------------------------------------------------------------
# The constrained step


def wide_limits(m, r):
    return make_limits(m, r, u_min=-1e3, u_max=1e3, du_min=-1e3, du_max=1e3, y_min=-1e3, y_max=1e3)


@pytest.mark.parametrize("beta", [0, 1])
def test_inactive_limits_return_unconstrained_solution(beta):
    rng = np.random.default_rng(5 + beta)
    m, r = 2, 1
    T, M, b, Y, y_free = npgmv_problem(rng, m, r, beta)
    V, info = jitted_step(beta, m, True)(M, b, np.zeros(m), wide_limits(m, r), y_free, Y)
    V_unc = np.linalg.solve(M, -b)
    # the special-form solution is returned as is: equal to 1e-12 (LU round-off only)
    np.testing.assert_allclose(np.asarray(V), V_unc, rtol=0, atol=1e-12)
    assert bool(info.unconstrained) and int(info.iterations) == 0 and int(info.status) == SOLVED
    assert float(info.max_violation) == 0.0 and float(info.soft_violation) == 0.0


@pytest.mark.parametrize("beta", [0, 1])
def test_active_hard_limits_match_osqp(beta):
    rng = np.random.default_rng(7 + beta)
    m = 2
    lim = make_limits(m, 0, u_min=-0.5, u_max=0.6, du_min=-0.25, du_max=0.25, v_min=-0.4, v_max=0.4)
    n_active = 0
    for _ in range(3):
        T, M, b, _, _ = npgmv_problem(rng, m, 1, beta, scale=3.0)
        u_prev = 0.1 * rng.standard_normal(m)
        V, info = jitted_step(beta, m, False)(M, b, u_prev, lim, None, None)
        hard, _ = constraint_rows(lim, T, beta, u_prev, m)
        G, lo, hi = (np.asarray(a) for a in hard)
        V_ref, J_ref = osqp_reference(M, b, G, lo, hi)
        assert int(info.status) == SOLVED and not bool(info.unconstrained)
        # objective ||MV+b||^2 to 1e-6 relative, rows to 1e-6, moves to 1e-5
        assert abs(float(info.objective) - J_ref) <= 1e-6 * (1 + abs(J_ref))
        assert float(info.max_violation) <= 1e-6
        assert np.max(np.abs(np.asarray(V) - V_ref)) <= 1e-5
        assert direct_feasible(lim, T, beta, u_prev, np.asarray(V), m, tol=1e-6)
        n_active += int(np.sum(np.abs(G @ V_ref - np.clip(G @ V_ref, lo, hi)) < 1e-6))
    assert n_active > 0


def test_infeasible_soft_output_limits_give_finite_solution():
    rng = np.random.default_rng(9)
    m, r, beta = 2, 1, 1
    T, M, b, Y, y_free = npgmv_problem(rng, m, r, beta)
    # y must exceed 50 everywhere, unreachable with |Δu| <= 0.2: the soft rows cannot all hold
    lim = make_limits(m, r, du_min=-0.2, du_max=0.2, y_min=50.0, slack_l2=10.0, slack_l1=1.0)
    u_prev = np.zeros(m)
    V, info = jitted_step(beta, m, True)(M, b, u_prev, lim, y_free, Y)
    assert np.all(np.isfinite(np.asarray(V)))
    assert int(info.status) == SOLVED
    assert float(info.soft_violation) > 1.0  # reported, not failed
    assert float(info.max_violation) <= 1e-8  # hard rate limits still hold
    hard, soft = constraint_rows(lim, T, beta, u_prev, m, y_free, Y)
    V_ref, J_ref = osqp_reference(
        M, b, *(np.asarray(a) for a in hard), *(np.asarray(a) for a in soft[:3]), l2=10.0, l1=1.0
    )
    # same optimum as OSQP on the two-slacks-per-row formulation: objective to 1e-6 relative
    assert abs(float(info.objective) - J_ref) <= 1e-6 * (1 + abs(J_ref))
    assert np.max(np.abs(np.asarray(V) - V_ref)) <= 1e-5


def test_vmap_equals_loop():
    rng = np.random.default_rng(12)
    m, r, beta = 2, 1, 1
    lim = make_limits(m, r, u_min=-0.6, u_max=0.6, du_min=-0.3, du_max=0.3, y_max=2.0)
    probs = []
    for i in range(64):  # a mix: some unconstrained, some with active hard or soft limits
        T, M, b, Y, y_free = npgmv_problem(rng, m, r, beta, scale=0.2 + 0.1 * (i % 20))
        probs.append((M, b, 0.1 * rng.standard_normal(m), y_free, Y))
    M, b, u_prev, y_free, Y = (np.stack(a) for a in zip(*probs, strict=True))
    step = jitted_step(beta, m, True)
    batched = jax.jit(jax.vmap(step, in_axes=(0, 0, 0, None, 0, 0)))
    Vb, ib = batched(M, b, u_prev, lim, y_free, Y)
    kinds = set()
    for i, (Mi, bi, ui, yi, Yi) in enumerate(probs):
        V, info = step(Mi, bi, ui, lim, yi, Yi)
        # batched = looped to 1e-10
        np.testing.assert_allclose(np.asarray(Vb[i]), np.asarray(V), rtol=0, atol=1e-10)
        assert int(ib.status[i]) == int(info.status) == SOLVED
        assert bool(ib.unconstrained[i]) == bool(info.unconstrained)
        kinds.add((bool(info.unconstrained), float(info.soft_violation) > 0))
    assert len(kinds) >= 2


def test_gradient_wrt_b_matches_finite_differences():
    # two of nine rows active (multipliers ~0.17), so the moves keep 3 free directions
    rng = np.random.default_rng(16)
    m, beta = 1, 1
    T, M, b, _, _ = npgmv_problem(rng, m, 1, beta, scale=0.5)
    lim = make_limits(m, 0, u_min=-1.0, u_max=1.0, du_min=-0.5, du_max=0.5)
    hard, _ = constraint_rows(lim, T, beta, np.zeros(m), m)
    w = np.linspace(1.0, 2.0, b.shape[0])

    def loss(M, b):
        V, _ = solve_constrained(M, b, *hard, tol=1e-13, iters=60)
        return w @ V

    loss_j = jax.jit(loss)
    _, info = solve_c(M, b, *hard)
    assert np.sum(np.abs(np.asarray(info.qp_y)) > 1e-3) == 2
    gM, gb = jax.jit(jax.grad(loss, argnums=(0, 1)))(M, b)
    h = 1e-6
    fd_b = np.array(
        [(loss_j(M, b + h * e) - loss_j(M, b - h * e)) / (2 * h) for e in np.eye(len(b))]
    )
    # implicit KKT derivative vs central differences: 1e-4 relative to the largest entry
    assert np.abs(fd_b).max() > 1e-2
    assert np.max(np.abs(np.asarray(gb) - fd_b)) <= 1e-4 * np.abs(fd_b).max()
    E = np.zeros_like(M)
    E[1, 2] = 1.0
    fd_M = (loss_j(M + h * E, b) - loss_j(M - h * E, b)) / (2 * h)
    assert abs(fd_M) > 1e-3
    assert abs(float(gM[1, 2]) - fd_M) <= 1e-4 * abs(fd_M)


def test_cost_objective_for_symmetric_M():
    rng = np.random.default_rng(15)
    m, beta = 2, 0
    T, M, b, _, _ = npgmv_problem(rng, m, 1, beta, scale=3.0)
    M = 0.5 * (M + M.T)  # GPC: the cost 1/2 V'MV + b'V itself
    lim = make_limits(m, 0, u_min=-0.4, u_max=0.4)
    V, info = jitted_step(beta, m, False, "cost")(M, b, np.zeros(m), lim, None, None)
    hard, _ = constraint_rows(lim, T, beta, np.zeros(m), m)
    G, lo, hi = (np.asarray(a) for a in hard)
    prob = osqp.OSQP()
    prob.setup(
        sp.csc_matrix(np.triu(M)), b, sp.csc_matrix(G), lo, hi, eps_abs=1e-10, eps_rel=1e-10,
        polishing=True, verbose=False,
    )  # fmt: skip
    V_ref = prob.solve(raise_error=False).x
    assert int(info.status) == SOLVED and not bool(info.unconstrained)
    # minimiser of the cost to 1e-6
    assert np.max(np.abs(np.asarray(V) - V_ref)) <= 1e-6
    J_ref = 0.5 * V_ref @ M @ V_ref + b @ V_ref
    assert abs(float(info.objective) - J_ref) <= 1e-8 * (1 + abs(J_ref))


def test_warm_start_from_previous_step():
    rng = np.random.default_rng(17)
    m, beta = 1, 1  # the sizes of the gradient test: solve_c is compiled once
    T, M, b, _, _ = npgmv_problem(rng, m, 1, beta, scale=3.0)
    lim = make_limits(m, 0, u_min=-0.5, u_max=0.5, du_min=-0.3, du_max=0.3)
    hard, _ = constraint_rows(lim, T, beta, np.zeros(m), m)
    V0, info0 = solve_c(M, b, *hard)
    b1 = b + 0.02 * rng.standard_normal(b.shape[0])
    V_cold, i_cold = solve_c(M, b1, *hard)
    V_warm, i_warm = solve_c(M, b1, *hard, (V0, info0.qp_y))
    np.testing.assert_allclose(np.asarray(V_warm), np.asarray(V_cold), atol=1e-7)
    assert int(i_warm.status) == SOLVED
    assert int(i_warm.iterations) <= int(i_cold.iterations)
