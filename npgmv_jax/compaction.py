"""A batched function on some lanes of a batch only: the lanes gathered into sub-batches.

Under ``jax.vmap`` a ``lax.cond`` becomes a select of both branches, so an expensive branch
costs every lane. Inside a batching rule (``jax.custom_batching.custom_vmap``) the lanes that
need it can instead be gathered into a compact sub-batch, solved, and scattered back
(:func:`compact_map`). Used by the QP only on the lanes whose unconstrained solution breaks a row
(``qp.solve_qp_lanes``) and by the box solver's interior-point fallback (``qp_box``).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def capacity_lanes(capacity, batch: int) -> int:
    """Sub-batch size: ``capacity`` lanes if an int, ``ceil(capacity * batch)`` if a float, at
    most ``batch`` (the whole batch for None)."""
    if capacity is None:
        return batch
    if isinstance(capacity, float):
        return max(1, min(batch, math.ceil(capacity * batch)))
    return max(1, min(batch, capacity))


def compact_map(fn, active, outs, data, batched, C: int):
    """``fn`` on the lanes where ``active``, ``outs`` elsewhere, ``C`` lanes at a time.

    Args:
      fn: batched function, ``fn(*sub) -> tuple`` of arrays with a leading lane axis, where
        ``sub`` is ``data`` with the batched entries cut to the lanes of one pass (the entries
        that are not batched passed as they are, shared by the lanes).
      active: (B,) bool.
      outs: tuple of (B, ...) arrays, the results where inactive (and the shapes of ``fn``'s).
      data: sequence of arrays; ``batched``: the matching flags (leading axis B where True).
      C: static sub-batch size (``capacity_lanes``). One size only: each size would be another
        copy of ``fn`` in the compiled program. A smaller last pass (3/4 of ``C`` when the lanes
        left fit it) was measured no faster with the active-set QP (study arm, N = 40: compacted
        / unconstrained 1.19-1.25 with it and 1.20-1.24 without at batch 64, 1.16-1.20 and
        1.16-1.23 at batch 1024) and cost 1-3 s more compile of the constrained step.

    Returns:
      ``outs`` with the active lanes replaced by ``fn``'s results: a ``lax.while_loop`` of
      ``ceil(count / C)`` passes over the active lanes in order (none when no lane is active).
      Unused slots of a pass repeat its first lane and are dropped at the scatter, so a lane's
      result does not depend on the other lanes beyond the rounding of the batched kernels.
    """
    B = active.shape[0]
    rank = jnp.cumsum(active.astype(jnp.int32)) - 1
    count = jnp.sum(active.astype(jnp.int32))

    def one_pass(carry):
        """The active lanes of rank start .. start + C - 1 as a sub-batch of ``C``."""
        start, outs = carry
        sel = active & (rank >= start) & (rank < start + C)
        idx = jnp.nonzero(sel, size=C, fill_value=B)[0]
        gidx = jnp.where(idx < B, idx, idx[0])  # pad with the pass's first lane
        # jnp.asarray: a batched input can arrive as a NumPy array (a constant closed over by a
        # jitted function and vmapped), which a traced index cannot cut
        sub = [jnp.asarray(a)[gidx] if b else a for a, b in zip(data, batched, strict=True)]
        res = fn(*sub)
        return start + C, tuple(
            o.at[idx].set(r, mode="drop") for o, r in zip(outs, res, strict=True)
        )

    carry = (jnp.zeros((), jnp.int32), tuple(outs))
    _, outs = jax.lax.while_loop(lambda c: c[0] < count, one_pass, carry)
    return outs
