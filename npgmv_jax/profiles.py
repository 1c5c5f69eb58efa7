"""Control profiles and connection matrices (docs/algorithm.md §5, paper §4.1).

A profile is a list of rows ``[interval_length, repetitions]``. It defines ``nv = sum(repetitions)``
moves covering ``N + 1 = sum(length * repetitions)`` samples, and the connection matrix ``T_u`` with
``U = T_u V`` (per channel, ``T_u = kron(T, I_m)``):

- absolute (``beta = 0``): a move holds its value over its interval;
- incremental (``beta = 1``): a move is the increment at the first sample of its interval; the other
  samples of the interval have zero increment.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

Profile = Sequence[Sequence[int]]


def _is_count(val) -> bool:
    """``val`` is a whole number >= 1 (an int, or a float with an integer value; not a bool)."""
    if isinstance(val, bool) or not isinstance(val, (int, float, np.integer, np.floating)):
        return False
    return float(val).is_integer() and val >= 1


def validate_profile(profile: Profile | None, horizon: int | None = None, field: str = "profile"):
    """Check a profile and return it as a tuple of ``(length, repetitions)`` int pairs.

    Raises ``ValueError`` naming ``field`` when a row is malformed or, given ``horizon`` N, when the
    profile does not cover exactly ``N + 1`` samples. ``None`` means a move every sample.
    """
    if profile is None:
        if horizon is None:
            raise ValueError(f"{field}: a profile of None needs the horizon N")
        return ((1, int(horizon) + 1),)
    rows = []
    for i, row in enumerate(profile):
        try:
            length, reps = row
        except (TypeError, ValueError):
            raise ValueError(
                f"{field}[{i}]: expected a pair [interval_length, repetitions], got {row!r}"
            ) from None
        for name, val in (("interval_length", length), ("repetitions", reps)):
            if not _is_count(val):
                raise ValueError(f"{field}[{i}].{name}: expected int >= 1, got {val!r}")
        rows.append((int(length), int(reps)))
    if not rows:
        raise ValueError(f"{field}: expected at least one row, got {profile!r}")
    covered = sum(length * reps for length, reps in rows)
    if horizon is not None and covered != horizon + 1:
        raise ValueError(
            f"{field}: covers {covered} samples, expected N + 1 = {horizon + 1} "
            f"(sum of interval_length * repetitions must equal horizon + 1)"
        )
    return tuple(rows)


def profile_size(profile: Profile) -> tuple[int, int]:
    """Return ``(N + 1, nv)``: samples covered and number of moves of a (validated) profile."""
    rows = validate_profile(profile)
    return sum(a * b for a, b in rows), sum(b for _, b in rows)


def connection_matrix(
    profile: Profile | None, m: int = 1, incremental: bool = False, horizon: int | None = None
) -> np.ndarray:
    """Connection matrix ``T_u`` of a control profile (paper §4.1).

    Args:
      profile: rows ``[interval_length, repetitions]``; ``None`` means a move every sample (needs
        ``horizon``).
      m: number of control channels; ``T_u = kron(T, I_m)``.
      incremental: ``False`` for absolute moves (``beta = 0``: hold over the interval), ``True`` for
        incremental moves (``beta = 1``: the increment at the interval's first sample, zero after).
      horizon: optional N; if given, the profile must cover ``N + 1`` samples.

    Returns:
      ``T_u``: ((N+1) m, nv m) float64 NumPy array.
    """
    if isinstance(m, bool) or int(m) != m or m < 1:
        raise ValueError(f"m: expected int >= 1, got {m!r}")
    rows = validate_profile(profile, horizon)
    n_samples, nv = profile_size(rows)
    T = np.zeros((n_samples, nv))
    s = j = 0
    for length, reps in rows:
        for _ in range(reps):
            if incremental:
                T[s, j] = 1.0
            else:
                T[s : s + length, j] = 1.0
            s += length
            j += 1
    return np.kron(T, np.eye(int(m)))


def first_sample_selector(profile: Profile | None, m: int = 1, horizon: int | None = None):
    """``S`` (nv m, (N+1) m): picks the first sample of each move's interval, so ``S T_u = I``."""
    rows = validate_profile(profile, horizon)
    n_samples, nv = profile_size(rows)
    S = np.zeros((nv, n_samples))
    s = j = 0
    for length, reps in rows:
        for _ in range(reps):
            S[j, s] = 1.0
            s += length
            j += 1
    return np.kron(S, np.eye(int(m)))
