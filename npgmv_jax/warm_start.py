"""Warm start of the constrained step's QP multipliers one step later (receding horizon).

:func:`multiplier_shift` is the static index map from the multipliers of step t to those of step
t+1 (the rows of :func:`npgmv_jax.constraints.constraint_rows`, one sample later); the control
step carries the multipliers in ``NPGMVState.qp_y`` and re-indexes them with it
(``qp_options={"warm_multipliers": True}``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .constraints import HARD_BLOCKS, _row_groups, _static, sequences

__all__ = ["multiplier_shift"]


def multiplier_shift(
    T_u, beta: int, m: int, *, blocks: Sequence[str] = HARD_BLOCKS, r_soft: int = 0
) -> np.ndarray:
    """Index map for warm-starting the QP multipliers one step later (receding horizon).

    The QP of step t+1 has the rows of step t, one sample later: the row of block ``b``, sample
    (or move) ``i`` and channel ``c`` at t+1 constrains what the row ``(b, i + 1, c)`` did at t
    (the last one repeats, as the shifted plan does). Warm start with
    ``y_warm = jnp.where(idx >= 0, qp_y[jnp.maximum(idx, 0)], 0.0)``.

    Args:
      T_u: concrete connection matrix (the rows are deduplicated as in ``constraint_rows``).
      beta, m, blocks: as ``constraint_rows``.
      r_soft: controlled outputs with soft rows (0: no soft rows; else ``r``, the QP then has
        ``3 (N+1) r`` more multipliers: lower side, upper side, slack sign).

    Returns:
      (mc + 3 ms,) int array: for each multiplier of step t+1, the index of the multiplier of
      step t it starts from, -1 for none (start at zero).
    """
    T_np = _static(T_u)
    if T_np is None:
        raise ValueError("T_u: expected a concrete array (multiplier_shift is static)")
    Su, _, Sdu, _ = sequences(T_np, beta, np.zeros(m), m)
    nU, nV = Su.shape
    n1 = nU // m
    As, keys = [], []
    for blk in HARD_BLOCKS:
        if blk not in blocks:
            continue
        A = {"u": Su, "du": Sdu, "v": np.eye(nV)}[blk]
        As.append(np.asarray(A))
        keys += [(blk, i // m, i % m) for i in range(A.shape[0])]
    idx_hard = np.zeros(0, dtype=int)
    if As:
        keep, group = _row_groups(np.concatenate(As))
        where = {k: g for k, g in zip(keys, group, strict=True)}
        last = {blk: max(i for b2, i, _ in keys if b2 == blk) for blk, _, _ in keys}
        idx_hard = np.full(keep.shape[0], -1)
        for k, r in enumerate(keep):
            blk, i, c = keys[r]
            idx_hard[k] = where[(blk, min(i + 1, last[blk]), c)]
    ms = n1 * r_soft
    mc = idx_hard.shape[0]
    parts = [idx_hard]
    if ms:
        soft = np.arange(ms).reshape(n1, r_soft)
        soft = np.concatenate([soft[1:], soft[-1:]]).reshape(-1)
        parts += [mc + p * ms + soft for p in range(3)]
    return np.concatenate(parts).astype(int)


# ------------------------------------------------------------------------------------------------
# Constrained step
