"""Robustness of the constrained step: infeasible merged rows relaxed (status RELAXED) and the QP
warm-started with the multipliers as well as the moves.

References: the limits' definitions by a direct loop over samples (test_constraints.py), OSQP on
the relaxed rows, and, for the warm start, the same closed loop solved cold. float64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_constraints import PROFILE, direct_sequences, npgmv_problem, osqp_reference

from npgmv_jax.constraints import (
    RELAXED,
    constraint_rows,
    constraint_rows_relaxed,
    make_limits,
    solve_constrained,
)
from npgmv_jax.profiles import connection_matrix
from npgmv_jax.qp import INFEASIBLE, SOLVED
from npgmv_jax.warm_start import multiplier_shift

solve_c = jax.jit(solve_constrained)


@pytest.mark.parametrize("beta", [0, 1])
def test_u_prev_outside_the_box_is_relaxed_amplitude_first(beta):
    """u(t-1) = 0.8 > u_max = 0.5 with |Δu| <= 0.1: today's rows have lo > hi and the QP fails
    (status 2); the relaxed rows hold the amplitude box on every sample, the first rate of that
    channel becomes exactly u_max - u(t-1), every other rate holds (1e-8), status RELAXED, and the
    moves equal OSQP's on the relaxed rows (1e-5)."""
    rng = np.random.default_rng(30 + beta)
    m = 2
    T = connection_matrix(PROFILE, m, incremental=beta == 1)
    _, M, b, _, _ = npgmv_problem(rng, m, 1, beta, scale=2.0)
    lim = make_limits(m, 0, u_min=-0.5, u_max=0.5, du_min=-0.1, du_max=0.1)
    u_prev = np.array([0.8, -0.2])
    hard, _ = constraint_rows(lim, T, beta, u_prev, m)
    assert bool(np.any(np.asarray(hard.lo) > np.asarray(hard.hi)))
    _, info_bad = solve_c(M, b, *hard)
    assert int(info_bad.status) == INFEASIBLE  # the defect: no fallback
    rows, _, relaxed = constraint_rows_relaxed(lim, T, beta, u_prev, m)
    assert bool(relaxed)
    G, lo, hi = (np.asarray(a) for a in rows)
    assert np.all(lo <= hi)
    V, info = jax.jit(solve_constrained)(M, b, G, lo, hi, relaxed=relaxed)
    V = np.asarray(V)
    assert int(info.status) == RELAXED and np.all(np.isfinite(V))
    assert float(info.max_violation) <= 1e-8
    U, dU = direct_sequences(T, beta, u_prev, V, m)
    assert np.all(U >= -0.5 - 1e-8) and np.all(U <= 0.5 + 1e-8)
    assert abs(dU[0, 0] - (0.5 - 0.8)) <= 1e-8  # back to the box boundary at once
    rest = np.ones_like(dU, bool)
    rest[0, 0] = False
    assert np.all(np.abs(dU[rest]) <= 0.1 + 1e-8)
    V_ref, _ = osqp_reference(M, b, G, lo, hi)
    assert np.max(np.abs(V - V_ref)) <= 1e-5


def test_feasible_rows_unchanged_and_rows_without_amplitude_use_the_midpoint():
    """Feasible limits: the relaxed rows are the rows (bitwise) and ``relaxed`` is False. A rate
    limit [-0.1, 0.1] against a move limit [0.2, 0.3] (no amplitude row in the merge): each
    merged row becomes the equality at the midpoint 0.15."""
    m, beta = 2, 1
    T = connection_matrix(PROFILE, m, incremental=True)
    lim = make_limits(m, 0, u_min=-0.5, u_max=0.5, du_min=-0.1, du_max=0.1)
    u_prev = np.array([0.3, -0.2])
    a, _ = constraint_rows(lim, T, beta, u_prev, m)
    r, _, relaxed = constraint_rows_relaxed(lim, T, beta, u_prev, m)
    assert not bool(relaxed)
    for x, y in zip(a, r, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    lim2 = make_limits(m, 0, du_min=-0.1, du_max=0.1, v_min=0.2, v_max=0.3)
    r2, _, relaxed2 = constraint_rows_relaxed(lim2, T, beta, u_prev, m, blocks=("du", "v"))
    assert bool(relaxed2)
    np.testing.assert_allclose(np.asarray(r2.lo), 0.15, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(r2.hi), 0.15, rtol=0, atol=1e-15)


def test_multiplier_shift_maps_each_row_to_the_same_limit_one_sample_later():
    """T_u = I, beta = 1, blocks u and du: the amplitude row of sample i (the cumulative sum up to
    i; at i = 0 merged with the first rate row) maps to the amplitude row of sample i + 1, the
    rate row of sample i >= 1 to the rate row of sample i + 1, the last sample to itself; the soft
    rows likewise in each of their three parts."""
    m, n1, r = 2, 5, 1
    T = np.eye(n1 * m)
    lim = make_limits(m, r, u_min=-1, u_max=1, du_min=-0.2, du_max=0.2, y_max=1.0)
    hard, _ = constraint_rows(lim, T, 1, np.zeros(m), m, blocks=("u", "du"))
    idx = multiplier_shift(T, 1, m, blocks=("u", "du"), r_soft=r)
    G = np.asarray(hard.G)
    mc = G.shape[0]
    assert idx.shape == (mc + 3 * n1 * r,) and mc == 2 * n1 * m - m
    cum = np.kron(np.tril(np.ones((n1, n1))), np.eye(m))
    eye = np.eye(n1 * m)
    amp = {cum[i * m + c].tobytes(): (i, c) for i in range(n1) for c in range(m)}
    rate = {eye[i * m + c].tobytes(): (i, c) for i in range(1, n1) for c in range(m)}
    for k in range(mc):
        key = G[k].tobytes()
        if key in amp:
            i, c = amp[key]
            assert np.array_equal(G[idx[k]], cum[min(i + 1, n1 - 1) * m + c]), k
        else:
            i, c = rate[key]
            assert np.array_equal(G[idx[k]], eye[min(i + 1, n1 - 1) * m + c]), k
    for p in range(3):
        part = idx[mc + p * n1 * r : mc + (p + 1) * n1 * r] - mc - p * n1 * r
        np.testing.assert_array_equal(part, [1, 2, 3, 4, 4])


def _lti_loop(warm_y: bool, steps: int = 25):
    """A receding-horizon loop of a rate- and amplitude-limited LTI special form (beta = 1,
    T_u = I, N + 1 = 8): ``M = Y'Y + λ²I``, ``b = Y'Dt`` from the plant's free response, the
    first move applied, the QP warm-started with the shifted plan (and the shifted multipliers)."""
    rng = np.random.default_rng(4)
    n, m, n1 = 3, 2, 8
    A = 0.9 * np.linalg.qr(rng.standard_normal((n, n)))[0]
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((m, n))
    lam = 0.1
    lim = make_limits(m, 0, u_min=-0.4, u_max=0.4, du_min=-0.1, du_max=0.1)
    T = np.eye(n1 * m)
    idx = multiplier_shift(T, 1, m)
    # Y: effect of the increments on e = r - y over the horizon (u(t+i) = u_prev + sum Δu)
    Y = np.zeros((n1 * m, n1 * m))
    for i in range(n1):
        for j in range(i + 1):
            G = sum(np.linalg.matrix_power(A, i - 1 - l) @ B for l in range(j, i)) if i > j else 0
            Y[i * m : (i + 1) * m, j * m : (j + 1) * m] = -(C @ G) if i > j else 0.0
    M = Y.T @ Y + lam**2 * np.eye(n1 * m)
    x, u, V, y = np.zeros(n), np.zeros(m), np.zeros(n1 * m), None
    ref = np.array([2.0, -1.5])
    its, us = [], []
    for _ in range(steps):
        xs, Dt = x.copy(), []
        for _i in range(n1):  # free response with u held
            Dt.append(ref - C @ xs)
            xs = A @ xs + B @ u
        b = Y.T @ np.concatenate(Dt)
        hard, _ = constraint_rows(lim, T, 1, u, m)
        V_w = np.concatenate([V[m:], V[-m:]])
        y_w = None
        if warm_y and y is not None:
            y_w = jnp.where(idx >= 0, y[np.maximum(idx, 0)], 0.0)
        V, info = solve_c(M, b, *hard, (V_w, y_w))
        V, y = np.asarray(V), np.asarray(info.qp_y)
        assert int(info.status) == SOLVED
        its.append(int(info.iterations))
        u = u + V[:m]
        us.append(u.copy())
        x = A @ x + B @ u
    return np.array(us), np.array(its)


def test_multiplier_warm_start_same_loop_fewer_iterations():
    """The closed loop warm-started with the shifted multipliers too applies the same controls
    (2e-6: the interior point's accuracy at a row with a tiny multiplier, whose slack stops at
    ~mu / y) in fewer QP iterations than with the shifted moves only (measured: 124 against 166
    over 13 constrained steps)."""
    u_x, it_x = _lti_loop(False)
    u_y, it_y = _lti_loop(True)
    assert np.sum(it_x > 0) >= 5  # the limits bind on several steps
    np.testing.assert_allclose(u_y, u_x, rtol=0, atol=2e-6)
    assert it_y.sum() < it_x.sum(), (it_y.sum(), it_x.sum())


def test_zero_multiplier_warm_start_equals_moves_only_warm_start():
    """A zero multiplier warm start (the previous step needed no QP) gives the moves-only warm
    start: the same moves (to rounding, 1e-12: two compiled programs, whose floating-point order
    the compiler may choose differently) and the same iterations."""
    rng = np.random.default_rng(21)
    m, beta = 2, 1
    T = connection_matrix(PROFILE, m, incremental=True)
    _, M, b, _, _ = npgmv_problem(rng, m, 1, beta, scale=3.0)
    lim = make_limits(m, 0, u_min=-0.5, u_max=0.5, du_min=-0.3, du_max=0.3)
    hard, _ = constraint_rows(lim, T, beta, np.zeros(m), m)
    V_w = 0.1 * rng.standard_normal(b.shape[0])
    Vx, ix = solve_c(M, b, *hard, (V_w, None))
    Vz, iz = solve_c(M, b, *hard, (V_w, np.zeros(hard.lo.shape[0])))
    assert int(ix.status) == SOLVED and int(ix.iterations) > 0
    np.testing.assert_allclose(np.asarray(Vz), np.asarray(Vx), rtol=0, atol=1e-12)
    assert int(iz.iterations) == int(ix.iterations)
