"""Control profiles and connection matrices (docs/algorithm.md §5, paper §4.1).

Every comparison is exact (the matrices hold 0/1 entries), stated as ``atol = 0``.
"""

from __future__ import annotations

import numpy as np
import pytest

from npgmv_jax.profiles import (
    connection_matrix,
    first_sample_selector,
    profile_size,
    validate_profile,
)

PAPER_PROFILE = [[1, 3], [2, 2], [3, 1]]


def _rows(*cols, nv=6):
    """Rows of a 0/1 matrix: each entry a 1-based column index (e_j) or 0 (zero row)."""
    out = np.zeros((len(cols), nv))
    for i, j in enumerate(cols):
        if j:
            out[i, j - 1] = 1.0
    return out


# Paper §4.1, printed matrices (10 x 6)
PAPER_ABSOLUTE = _rows(1, 2, 3, 4, 4, 5, 5, 6, 6, 6)
PAPER_INCREMENTAL = _rows(1, 2, 3, 4, 0, 5, 0, 6, 0, 0)


def test_paper_example_absolute_and_incremental_exact():
    """Both 10x6 matrices of paper §4.1 reproduced exactly (atol = 0)."""
    assert profile_size(PAPER_PROFILE) == (10, 6)
    Ta = connection_matrix(PAPER_PROFILE)
    Ti = connection_matrix(PAPER_PROFILE, incremental=True)
    assert Ta.shape == (10, 6) and Ti.shape == (10, 6)
    np.testing.assert_array_equal(Ta, PAPER_ABSOLUTE)
    np.testing.assert_array_equal(Ti, PAPER_INCREMENTAL)
    # horizon given and consistent (N = 9): same matrices
    np.testing.assert_array_equal(connection_matrix(PAPER_PROFILE, horizon=9), PAPER_ABSOLUTE)


@pytest.mark.parametrize("incremental", [False, True])
def test_kron_with_two_channels(incremental):
    """``T_u = kron(T, I_2)`` per channel (exact, atol = 0): sample-major, channel-minor order."""
    T1 = connection_matrix(PAPER_PROFILE, incremental=incremental)
    T2 = connection_matrix(PAPER_PROFILE, m=2, incremental=incremental)
    assert T2.shape == (20, 12)
    np.testing.assert_array_equal(T2, np.kron(T1, np.eye(2)))
    # channel c of sample i depends only on channel c of the moves
    for c in range(2):
        np.testing.assert_array_equal(T2[c::2, c::2], T1)
        np.testing.assert_array_equal(T2[c::2, (1 - c) :: 2], np.zeros_like(T1))


@pytest.mark.parametrize("profile", [PAPER_PROFILE, [[2, 1], [1, 2], [4, 1]], [[1, 5]], [[5, 1]]])
@pytest.mark.parametrize("m", [1, 2])
def test_first_sample_selector_inverts_both_connections(profile, m):
    """``S T_u = I`` for absolute and incremental ``T_u`` (exact, atol = 0)."""
    n1, nv = profile_size(profile)
    S = first_sample_selector(profile, m)
    assert S.shape == (nv * m, n1 * m)
    for incremental in (False, True):
        T = connection_matrix(profile, m, incremental=incremental)
        np.testing.assert_array_equal(S @ T, np.eye(nv * m))


def test_first_sample_selector_paper_rows():
    """``S`` of the paper profile picks samples 0, 1, 2, 3, 5, 7 (exact)."""
    S = first_sample_selector(PAPER_PROFILE)
    np.testing.assert_array_equal(np.argmax(S, axis=1), [0, 1, 2, 3, 5, 7])
    np.testing.assert_array_equal(S.sum(axis=1), np.ones(6))


@pytest.mark.parametrize("N, Nu", [(5, 2), (9, 1), (4, 4)])
def test_control_horizon_profile(N, Nu):
    """``[[1, Nu], [N+1-Nu, 1]]``: Nu free moves, then the last one held (absolute) or zero
    increments (incremental) to the end of the horizon (exact)."""
    profile = [[1, Nu], [N + 1 - Nu, 1]]
    Ta = connection_matrix(profile, horizon=N)
    Ti = connection_matrix(profile, horizon=N, incremental=True)
    assert Ta.shape == (N + 1, Nu + 1)
    expect_a = np.zeros((N + 1, Nu + 1))
    expect_a[:Nu, :Nu] = np.eye(Nu)
    expect_a[Nu:, Nu] = 1.0
    expect_i = np.zeros((N + 1, Nu + 1))
    expect_i[:Nu, :Nu] = np.eye(Nu)
    expect_i[Nu, Nu] = 1.0
    np.testing.assert_array_equal(Ta, expect_a)
    np.testing.assert_array_equal(Ti, expect_i)


def test_no_profile_is_identity():
    """``profile=None`` means a move every sample: ``T_u = I`` (exact)."""
    np.testing.assert_array_equal(connection_matrix(None, m=2, horizon=3), np.eye(8))
    np.testing.assert_array_equal(connection_matrix(None, horizon=3, incremental=True), np.eye(4))
    np.testing.assert_array_equal(first_sample_selector(None, 2, horizon=3), np.eye(8))


def test_validation_errors():
    """Malformed profiles raise ``ValueError`` naming the field and the value."""
    with pytest.raises(ValueError, match=r"profile: covers 10 samples, expected N \+ 1 = 8"):
        connection_matrix(PAPER_PROFILE, horizon=7)
    with pytest.raises(ValueError, match=r"profile: covers 10 samples, expected N \+ 1 = 11"):
        validate_profile(PAPER_PROFILE, 10)
    with pytest.raises(ValueError, match=r"profile\[1\].interval_length: expected int >= 1, got 0"):
        validate_profile([[1, 2], [0, 3]])
    with pytest.raises(ValueError, match=r"profile\[0\].repetitions: expected int >= 1, got -1"):
        validate_profile([[2, -1]])
    with pytest.raises(
        ValueError, match=r"profile\[0\].interval_length: expected int >= 1, got 1.5"
    ):
        validate_profile([[1.5, 2]])
    with pytest.raises(ValueError, match=r"profile\[0\].repetitions: expected int >= 1, got True"):
        validate_profile([[1, True]])
    with pytest.raises(
        ValueError,
        match=r"profile\[1\]: expected a pair \[interval_length, "
        r"repetitions\], got \[1, 2, 3\]",
    ):
        validate_profile([[1, 1], [1, 2, 3]])
    with pytest.raises(ValueError, match=r"profile\[0\]: expected a pair .*got 3"):
        validate_profile([3])
    with pytest.raises(ValueError, match=r"profile: expected at least one row, got \[\]"):
        validate_profile([])
    with pytest.raises(ValueError, match=r"profile: a profile of None needs the horizon N"):
        connection_matrix(None)
    with pytest.raises(ValueError, match=r"m: expected int >= 1, got 0"):
        connection_matrix(PAPER_PROFILE, m=0)
    with pytest.raises(ValueError, match=r"Pu: covers 10 samples"):
        validate_profile(PAPER_PROFILE, 4, field="Pu")
