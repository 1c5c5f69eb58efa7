"""Limits on the NPGMV moves as QP rows, and the constrained NPGMV step (docs/algorithm.md §7).

The move vector ``V`` (nV = nv m, sample-major: ``V = [v_0; v_1; ...]``, each ``v_j`` (m,)) gives
the full-horizon controller output sequence through the connection matrix, ``T_u V`` ((N+1) m):

- ``beta = 0`` (absolute): ``U = T_u V`` and ``ΔU = D U - [u(t-1); 0; ...]`` (``D`` the block
  first difference);
- ``beta = 1`` (incremental): ``ΔU = T_u V`` and ``U = 1 ⊗ u(t-1) + C ΔU`` (``C`` the block
  lower-triangular matrix of ones, a cumulative sum).

Limits (per channel, ``±inf`` meaning none) on ``U`` (``u_min, u_max``), on ``ΔU`` per sample
(``du_min, du_max``), on the moves ``V`` themselves (``v_min, v_max``) are hard rows. Limits on the
predicted controlled outputs ``y(t+k+i|t) = y_free[i] + (Gy ΔU0)[i]``, i = 0..N, with
``ΔU0 = T_u V`` (``W1 = I``), are soft: each soft row gets a slack ``eps_i >= 0``,
``lo_i - eps_i <= G_i V <= hi_i + eps_i``, penalised by ``slack_l2 ||eps||^2 + slack_l1 sum(eps)``,
so infeasible output limits never fail the step.

``solve_constrained`` minimises ``||M V + b||^2`` (the NPGMV signal of the special form, docs/algorithm.md §6.2:
``M = T_u'(Y_P'Y_P + Toeplitz_F) T_u + Lambda^2``, ``b = T_u'(Y_P' Dt + f_free)``) subject to the
rows. Its unconstrained minimiser is the special-form solution ``V = -M^-1 b``; when that is
feasible it is returned exactly (no QP round-off), so with no active limit the constrained and
unconstrained controllers agree to machine precision. Under ``jax.vmap`` the QP can run on the
lanes that need it only (``compact=``, see ``qp.solve_qp_lanes``). Static hard rows that are
simple bounds on ``V`` (a NumPy ``G`` with one nonzero per row, distinct columns; no soft rows)
are solved as a box (``qp.bounds_rows``).

Status codes (``ConstrainedInfo.status``): 0 solved (or no limit active), 1 QP iteration budget
spent, 2 failed (infeasible bounds, stalled, non-finite), 3 ``RELAXED``: the hard rows were
infeasible (``u(t-1)`` outside the amplitude box by more than a rate step) and were relaxed by
:func:`constraint_rows_relaxed` (amplitude first), then solved or the budget spent.
Warm starts: the moves (shifted plan) and the multipliers (``ConstrainedInfo.qp_y`` of the last
step, re-indexed by :func:`npgmv_jax.warm_start.multiplier_shift`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npgmv_jax.qp import INFEASIBLE, SOLVED, QPInfo, row_violation, solve_qp, solve_qp_lanes

HARD_BLOCKS = ("u", "du", "v")
RELAXED = 3  # status: the hard rows were infeasible (lo > hi) and were relaxed, then solved


class Limits(NamedTuple):
    """Per-channel limits (arrays; ``±inf`` = no limit). Build with ``make_limits`` (validated)."""

    u_min: Any  # (m,) on the applied control u(t+i), i = 0..N
    u_max: Any  # (m,)
    du_min: Any  # (m,) on the rate Δu(t+i) = u(t+i) - u(t+i-1), per sample
    du_max: Any  # (m,)
    y_min: Any  # (r,) soft, on the predicted controlled outputs y(t+k+i|t), i = 0..N
    y_max: Any  # (r,)
    v_min: Any  # (m,) on the moves V themselves (u for beta = 0, Δu for beta = 1)
    v_max: Any  # (m,)
    slack_l2: Any  # () weight of ||eps||^2 on the soft-row slacks (units of ||M V + b||^2)
    slack_l1: Any  # () weight of sum(eps) (exact penalty when larger than the multipliers)


class Rows(NamedTuple):
    """Hard QP rows ``lo <= G V <= hi``."""

    G: Any  # (mc, nV); a NumPy array when the rows are static (deduplicated from a concrete T_u)
    lo: Any  # (mc,)
    hi: Any  # (mc,)


class SoftRows(NamedTuple):
    """Soft QP rows ``lo - eps <= G V <= hi + eps``, ``eps >= 0`` penalised by the weights."""

    G: Any  # (ms, nV)
    lo: Any  # (ms,)
    hi: Any  # (ms,)
    slack_l2: Any  # ()
    slack_l1: Any  # ()


class ConstrainedInfo(NamedTuple):
    """Diagnostics of ``solve_constrained`` (scalars except ``qp_x``, ``qp_y``)."""

    status: Any  # () int32: 0 solved, 1 QP budget spent, 2 infeasible / non-finite, 3 RELAXED
    iterations: Any  # () int32 QP iterations (0 when the unconstrained solution was feasible)
    max_violation: Any  # () max violation of the hard rows
    soft_violation: Any  # () max violation of the soft rows (the largest slack)
    unconstrained: Any  # () bool: the unconstrained minimiser was feasible and is returned
    objective: Any  # () ||M V + b||^2 + slack_l2 ||eps||^2 + slack_l1 sum(eps)
    qp_x: Any  # (nV + ms,) QP variables [V; eps] (warm start of the next step)
    qp_y: Any  # (mc + 3 ms,) QP multipliers (warm start of the next step)


# ------------------------------------------------------------------------------------------------
# Construction


def _limit_vector(name: str, value, size: int, default: float) -> np.ndarray:
    field = f"limits.{name}"
    if value is None:
        return np.full(size, default)
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(
            f"{field}: expected a number or a sequence of {size} numbers, got {value!r}"
        ) from None
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if arr.shape != (size,):
        raise ValueError(f"{field}: expected shape ({size},), got shape {arr.shape}")
    bad = np.flatnonzero(np.isnan(arr))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{field}[{i}]: expected a number or ±inf, got nan")
    return arr


def make_limits(
    m: int,
    r: int = 0,
    *,
    u_min=None,
    u_max=None,
    du_min=None,
    du_max=None,
    y_min=None,
    y_max=None,
    v_min=None,
    v_max=None,
    slack_l2: float = 1e4,
    slack_l1: float = 0.0,
) -> Limits:
    """Validated ``Limits`` for ``m`` inputs and ``r`` controlled outputs.

    Each limit is ``None`` (no limit), a scalar (same for every channel) or a sequence of ``m``
    (``r`` for ``y``) numbers; ``±inf`` means no limit. Raises ``ValueError`` naming the field, the
    value and what was expected (shape, NaN, ``min > max``, negative or all-zero slack weights).

    Returns:
      ``Limits`` of float64 NumPy arrays (convert with ``jnp.asarray`` to follow another dtype).
    """
    for name, val in (("m", m), ("r", r)):
        if isinstance(val, bool) or int(val) != val or val < (1 if name == "m" else 0):
            raise ValueError(
                f"limits.{name}: expected int >= {1 if name == 'm' else 0}, got {val!r}"
            )
    vals = {}
    for name, val, size in (
        ("u_min", u_min, m),
        ("u_max", u_max, m),
        ("du_min", du_min, m),
        ("du_max", du_max, m),
        ("y_min", y_min, r),
        ("y_max", y_max, r),
        ("v_min", v_min, m),
        ("v_max", v_max, m),
    ):
        vals[name] = _limit_vector(name, val, size, -np.inf if name.endswith("min") else np.inf)
    for base in ("u", "du", "y", "v"):
        lo, hi = vals[f"{base}_min"], vals[f"{base}_max"]
        for i in range(lo.shape[0]):
            if lo[i] == np.inf:
                raise ValueError(f"limits.{base}_min[{i}]: expected < inf, got inf")
            if hi[i] == -np.inf:
                raise ValueError(f"limits.{base}_max[{i}]: expected > -inf, got -inf")
            if lo[i] > hi[i]:
                raise ValueError(
                    f"limits.{base}_min[{i}]: expected <= {base}_max[{i}] = {hi[i]}, got {lo[i]}"
                )
    weights = {}
    for name, val in (("slack_l2", slack_l2), ("slack_l1", slack_l1)):
        try:
            w = float(val)
        except (TypeError, ValueError):
            raise ValueError(f"limits.{name}: expected a finite number >= 0, got {val!r}") from None
        if not np.isfinite(w) or w < 0:
            raise ValueError(f"limits.{name}: expected a finite number >= 0, got {val!r}")
        weights[name] = np.asarray(w)
    if np.any(np.isfinite(vals["y_min"]) | np.isfinite(vals["y_max"])) and not (
        weights["slack_l2"] > 0 or weights["slack_l1"] > 0
    ):
        raise ValueError(
            f"limits.slack_l2: expected slack_l2 > 0 or slack_l1 > 0 with output limits, got "
            f"slack_l2 = {slack_l2}, slack_l1 = {slack_l1}"
        )
    return Limits(**vals, **weights)


def limit_blocks(limits: Limits) -> tuple[str, ...]:
    """Names of the hard blocks (``"u"``, ``"du"``, ``"v"``) with at least one finite limit.

    Use at construction time (concrete limits) to pass ``blocks=`` to ``constraint_rows`` and keep
    the QP small; a block left out costs nothing, a block kept with infinite limits costs flops.
    """
    out = []
    for base in HARD_BLOCKS:
        lo = np.asarray(getattr(limits, f"{base}_min"))
        hi = np.asarray(getattr(limits, f"{base}_max"))
        if np.any(np.isfinite(lo)) or np.any(np.isfinite(hi)):
            out.append(base)
    return tuple(out)


def has_output_limits(limits: Limits) -> bool:
    """True when some output limit is finite (concrete limits): soft rows are needed."""
    return bool(
        np.any(np.isfinite(np.asarray(limits.y_min)))
        or np.any(np.isfinite(np.asarray(limits.y_max)))
    )


# ------------------------------------------------------------------------------------------------
# Rows


def _static(a) -> np.ndarray | None:
    """NumPy value of a concrete array, None for a tracer."""
    if isinstance(a, jax.core.Tracer):
        return None
    return np.asarray(a)


def sequences(T_u, beta: int, u_prev, m: int):
    """Affine maps from the moves to the full-horizon input sequences.

    Args:
      T_u: ((N+1) m, nV) connection matrix (``profiles.connection_matrix``; incremental for beta 1).
      beta: 0 (absolute moves) or 1 (incremental moves).
      u_prev: (m,) applied control u(t-1).
      m: number of inputs.

    Returns:
      ``(Su, su, Sdu, sdu)`` with ``U = Su V + su`` and ``ΔU = Sdu V + sdu``, all (N+1) m long:
      ``Su, Sdu`` ((N+1) m, nV), ``su, sdu`` ((N+1) m,).
    """
    if beta not in (0, 1):
        raise ValueError(f"beta: expected 0 or 1, got {beta!r}")
    T_np = _static(T_u)
    xp = np if T_np is not None else jnp
    T = T_np if T_np is not None else T_u
    nU = T.shape[0]
    if nU % m:
        raise ValueError(f"T_u: expected (N+1)*m = multiple of m = {m} rows, got {nU}")
    n1 = nU // m
    u_prev = jnp.asarray(u_prev)
    dtype = jnp.result_type(u_prev, float)
    ones = np.ones((n1, 1))
    if beta == 0:
        D = np.kron(np.eye(n1) - np.eye(n1, k=-1), np.eye(m))  # block first difference
        Su, Sdu = T, xp.asarray(D) @ T
        su = jnp.zeros(nU, dtype)
        sdu = jnp.concatenate([-u_prev.astype(dtype), jnp.zeros(nU - m, dtype)])
    else:
        C = np.kron(np.tril(np.ones((n1, n1))), np.eye(m))  # block cumulative sum
        Su, Sdu = xp.asarray(C) @ T, T
        su = jnp.asarray(np.kron(ones, np.eye(m)), dtype) @ u_prev.astype(dtype)
        sdu = jnp.zeros(nU, dtype)
    return Su, su, Sdu, sdu


def _row_groups(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct nonzero rows of ``A``.

    Returns ``keep`` (indices of first occurrences, in order) and ``group`` (for each row of ``A``
    the index into ``keep`` of its copy; -1 for a zero row).
    """
    keep, group, seen = [], np.full(A.shape[0], -1), {}
    for i, row in enumerate(A):
        if not np.any(row):
            continue
        key = row.tobytes()
        if key not in seen:
            seen[key] = len(keep)
            keep.append(i)
        group[i] = seen[key]
    return np.asarray(keep, dtype=int), group


def constraint_rows(
    limits: Limits,
    T_u,
    beta: int,
    u_prev,
    m: int,
    y_free=None,
    Gy=None,
    *,
    blocks: Sequence[str] = HARD_BLOCKS,
    dedupe: bool = True,
    gy_moves: bool = False,
) -> tuple[Rows, SoftRows | None]:
    """QP rows in the move vector ``V`` from the limits (docs/algorithm.md §7).

    Args:
      limits: ``Limits`` (from ``make_limits``); array leaves may be traced.
      T_u: ((N+1) m, nV) connection matrix, incremental (``beta = 1``) or absolute (``beta = 0``).
      beta: 0 or 1 (static).
      u_prev: (m,) applied control u(t-1).
      m: number of inputs (static).
      y_free: optional (N+1, r) free response of the controlled outputs y(t+k+i|t), i = 0..N.
      Gy: optional ((N+1) r, (N+1) m) dynamic matrix, ``y = y_free + Gy ΔU0`` with ``ΔU0 = T_u V``.
      gy_moves: static; ``Gy`` is already ``Gy T_u`` ((N+1) r, nV: ``predict_horizon(moves=)``).
      blocks: hard blocks to build, a subset of ``("u", "du", "v")`` (static; see ``limit_blocks``).
      dedupe: when ``T_u`` is concrete, merge repeated rows (across blocks too) into one row with
        the intersected bounds, and drop all-zero rows (e.g. the rate inside a held move). Rows of
        a held move repeat, and repeated active rows would make the active-set KKT matrix singular.
        A dropped zero row is ignored even when its bounds exclude 0 (a rate limit that forbids
        holding a move: a modelling error).

    Returns:
      ``(hard, soft)``: ``Rows`` with the hard rows (without dedupe: blocks u, du, v in that order,
      each per sample with the channel minor, (N+1) m + (N+1) m + nV rows), and ``SoftRows`` for
      the output limits ((N+1) r rows, sample-major; ``None`` without ``y_free``/``Gy``). With
      dedupe and a concrete ``T_u`` the hard ``G`` is a NumPy constant, so that
      ``solve_constrained`` can recognise simple bounds on ``V`` (``qp.bounds_rows``: e.g. the
      rate rows of an incremental plan, ``G = I``) and skip the products with ``G`` in the QP.
    """
    hard, soft, _ = _rows(
        limits, T_u, beta, u_prev, m, y_free, Gy, blocks, dedupe, relax=False, gy_moves=gy_moves
    )
    return hard, soft


def constraint_rows_relaxed(
    limits: Limits,
    T_u,
    beta: int,
    u_prev,
    m: int,
    y_free=None,
    Gy=None,
    *,
    blocks: Sequence[str] = HARD_BLOCKS,
    gy_moves: bool = False,
) -> tuple[Rows, SoftRows | None, jax.Array]:
    """``constraint_rows`` with infeasible merged rows relaxed to the nearest feasible box.

    A merged row (deduplicated, concrete ``T_u``) whose intersected bounds are empty,
    ``lo > hi``, arises when ``u(t-1)`` lies outside the amplitude box by more than one rate
    step: the first sample's amplitude row ``u_min <= u(t-1) + v_0 <= u_max`` and its rate row
    ``du_min <= v_0 <= du_max`` cannot both hold. Policy (amplitude first, as an actuator that
    clips the amplitude after the rate): such a row becomes the equality at the point of its
    amplitude interval nearest to the other limits' interval (the rate or move limit is moved just
    far enough: the plan returns to the box boundary at once); a row without an amplitude limit
    becomes the equality at the midpoint of ``hi .. lo``. With the profiles of
    ``profiles.connection_matrix`` every infeasibility of the hard rows is of this kind, so the
    relaxed rows are feasible. Rows are returned unchanged where feasible. (Without dedupe or with
    a traced ``T_u`` rows are not merged and nothing is relaxed; the QP then reports status 2.)

    Returns:
      ``(hard, soft, relaxed)``: as ``constraint_rows``, and ``relaxed`` a () bool, True when a
      row was relaxed (pass it to ``solve_constrained(relaxed=...)``: status ``RELAXED``).
    """
    return _rows(
        limits, T_u, beta, u_prev, m, y_free, Gy, blocks, True, relax=True, gy_moves=gy_moves
    )


def _rows(limits, T_u, beta, u_prev, m, y_free, Gy, blocks, dedupe, *, relax, gy_moves=False):
    T_np = _static(T_u)
    nV = (T_np if T_np is not None else T_u).shape[1]
    if nV % m:
        raise ValueError(f"T_u: expected nV = nv*m = multiple of m = {m} columns, got {nV}")
    for blk in blocks:
        if blk not in HARD_BLOCKS:
            raise ValueError(f"blocks: expected names from {HARD_BLOCKS}, got {blk!r}")
    Su, su, Sdu, sdu = sequences(T_u, beta, u_prev, m)
    dtype = su.dtype
    n1 = Su.shape[0] // m

    def lim(name, reps):
        return jnp.tile(jnp.asarray(getattr(limits, name), dtype), reps)

    As, los, his = [], [], []
    for blk in HARD_BLOCKS:
        if blk not in blocks:
            continue
        if blk == "u":
            A, off, lo, hi = Su, su, lim("u_min", n1), lim("u_max", n1)
        elif blk == "du":
            A, off, lo, hi = Sdu, sdu, lim("du_min", n1), lim("du_max", n1)
        else:
            A = np.eye(nV) if T_np is not None else jnp.eye(nV, dtype=dtype)
            off, lo, hi = jnp.zeros(nV, dtype), lim("v_min", nV // m), lim("v_max", nV // m)
        As.append(A)
        los.append(lo - off)
        his.append(hi - off)
    relaxed = jnp.zeros((), bool)
    if not As:
        hard = Rows(jnp.zeros((0, nV), dtype), jnp.zeros(0, dtype), jnp.zeros(0, dtype))
    elif dedupe and all(isinstance(A, np.ndarray) for A in As):
        A_all = np.concatenate(As)
        keep, group = _row_groups(A_all)
        lo_all, hi_all = jnp.concatenate(los), jnp.concatenate(his)
        used = group >= 0
        nu = keep.shape[0]

        def merged(sel):
            lo_g = jnp.full(nu, -jnp.inf, dtype).at[group[sel]].max(lo_all[sel])
            hi_g = jnp.full(nu, jnp.inf, dtype).at[group[sel]].min(hi_all[sel])
            return lo_g, hi_g

        lo_u, hi_u = merged(used)
        if relax:
            block_of = np.concatenate([np.full(A.shape[0], i) for i, A in enumerate(As)])
            names = [b for b in HARD_BLOCKS if b in blocks]
            is_amp = used & (block_of == (names.index("u") if "u" in names else -1))
            lo_a, hi_a = merged(is_amp)
            lo_r, hi_r = merged(used & ~is_amp)
            has_amp = np.zeros(nu, bool)
            has_amp[group[is_amp]] = True
            bad = lo_u > hi_u
            amp_ok = jnp.asarray(has_amp) & (lo_a <= hi_a)
            point = jnp.where(
                amp_ok, jnp.where(hi_r < lo_a, lo_a, hi_a), 0.5 * (lo_u + hi_u)
            )  # amplitude kept; the others moved
            lo_u, hi_u = jnp.where(bad, point, lo_u), jnp.where(bad, point, hi_u)
            relaxed = jnp.any(bad)
        # G stays a NumPy constant: the QP recognises simple bounds on it (qp.bounds_rows)
        hard = Rows(np.asarray(A_all[keep], np.dtype(dtype)), lo_u, hi_u)
    else:
        hard = Rows(
            jnp.concatenate([jnp.asarray(A, dtype) for A in As]),
            jnp.concatenate(los),
            jnp.concatenate(his),
        )

    soft = None
    if (y_free is None) != (Gy is None):
        raise ValueError("y_free, Gy: expected both or neither")
    if y_free is not None:
        y_free = jnp.asarray(y_free, dtype)
        r = y_free.shape[1]
        cols = nV if gy_moves else n1 * m
        if y_free.shape != (n1, r) or Gy.shape != (n1 * r, cols):
            raise ValueError(
                f"y_free, Gy: expected shapes ({n1}, r) and ({n1} r, {cols}), got "
                f"{y_free.shape} and {Gy.shape}"
            )
        Gy = jnp.asarray(Gy, dtype)
        Gsoft = Gy if gy_moves else Gy @ jnp.asarray(T_u, dtype)
        yf = y_free.reshape(-1)
        soft = SoftRows(
            Gsoft,
            lim("y_min", n1) - yf,
            lim("y_max", n1) - yf,
            jnp.asarray(limits.slack_l2, dtype),
            jnp.asarray(limits.slack_l1, dtype),
        )
    return hard, soft, relaxed


# The QP cost (H, g) per objective: ||M V + b||^2 / 2 ("signal"), 1/2 V'MV + b'V ("cost")
QP_COSTS = {"signal": lambda M, b: (M.T @ M, M.T @ b), "cost": lambda M, b: (0.5 * (M + M.T), b)}


def _qp_data(M, b, G, lo, hi, soft: SoftRows | None, objective: str):
    """QP ``(H, g, Gq, loq, hiq)`` in ``x = [V; eps]`` (see ``solve_constrained``)."""
    nV = M.shape[0]
    H, g = QP_COSTS[objective](M, b)
    if soft is None:
        return H, g, G, lo, hi
    ms = soft.G.shape[0]
    dtype = H.dtype
    z = jnp.zeros
    Hq = jnp.block([[H, z((nV, ms), dtype)], [z((ms, nV), dtype), soft.slack_l2 * jnp.eye(ms)]])
    w1 = soft.slack_l1 if objective == "cost" else 0.5 * soft.slack_l1
    if objective == "cost":
        Hq = Hq.at[nV:, nV:].multiply(2.0)  # same penalty as in the signal form (J / 2 there)
    gq = jnp.concatenate([g, jnp.full(ms, w1, dtype)])
    eye, inf = jnp.eye(ms, dtype=dtype), jnp.full(ms, jnp.inf, dtype)
    Gq = jnp.concatenate(
        [
            jnp.concatenate([G, z((G.shape[0], ms), dtype)], axis=1),
            jnp.concatenate([soft.G, eye], axis=1),  # G V + eps >= lo
            jnp.concatenate([soft.G, -eye], axis=1),  # G V - eps <= hi
            jnp.concatenate([z((ms, nV), dtype), eye], axis=1),  # eps >= 0
        ]
    )
    loq = jnp.concatenate([lo, soft.lo, -inf, z(ms, dtype)])
    hiq = jnp.concatenate([hi, inf, soft.hi, inf])
    return Hq, gq, Gq, loq, hiq


def solve_constrained(
    M,
    b,
    G,
    lo,
    hi,
    warm: tuple | None = None,
    *,
    soft: SoftRows | None = None,
    objective: str = "signal",
    iters: int = 30,
    tol: float | None = None,
    compact: float | int | None = None,
    relaxed=None,
) -> tuple[jax.Array, ConstrainedInfo]:
    """Constrained NPGMV moves: ``min ||M V + b||^2 (+ slack penalties)`` s.t. the rows.

    Args:
      M: (nV, nV) special-form matrix (not necessarily symmetric), assumed nonsingular.
      b: (nV,) right-hand side; the unconstrained minimiser is ``V = -M^-1 b``.
      G, lo, hi: hard rows ``lo <= G V <= hi`` ((mc, nV), (mc,), (mc,); mc may be 0).
      warm: optional ``(V_warm (nV,), y_warm (mc + 3 ms,) or None)``, e.g. the previous step's
        shifted moves and ``info.qp_y``; the slacks are warm-started at their optimum given V_warm.
      soft: optional ``SoftRows`` (output limits; each gets a slack).
      objective: static; ``"signal"`` minimises ``||M V + b||^2`` (docs/algorithm.md §7); ``"cost"`` minimises
        ``1/2 V'MV + b'V`` for a symmetric positive definite ``M`` (the GPC cost itself, whose
        constrained minimiser differs from the signal's when limits are active).
      iters, tol: QP iteration budget and tolerance (``solve_qp``).
      compact: static QP capacity under ``jax.vmap`` (``qp.solve_qp_lanes``): None solves the QP
        on every lane of a batch (the ``lax.cond`` that skips it becomes a select); an int
        ``C >= 1`` or a float fraction of the batch runs it only on the lanes whose
        unconstrained solution breaks a row, ``C`` lanes at a time (more passes when more lanes
        need it). The same per-lane iterates either way, up to the rounding of the batched
        kernels (which depends on the batch); no effect without ``vmap``.
      relaxed: optional () bool from :func:`constraint_rows_relaxed` (rows were infeasible and
        relaxed): the status is then ``RELAXED`` (3) unless the QP failed (2).

    Returns:
      ``V`` (nV,) and ``ConstrainedInfo``. Differentiable in M, b and the row data.
    """
    if objective not in ("signal", "cost"):
        raise ValueError(f"objective: expected 'signal' or 'cost', got {objective!r}")
    M, b = jnp.asarray(M), jnp.asarray(b)
    dtype = jnp.result_type(M, b, float)
    M, b = M.astype(dtype), b.astype(dtype)
    # a NumPy G (constraint_rows' static rows) goes to the QP as it is: the QP skips the
    # products with rows that are simple bounds (qp.bounds_rows)
    G_qp = np.asarray(G, np.dtype(dtype)) if isinstance(G, np.ndarray) else None
    G, lo, hi = (jnp.asarray(a, dtype) for a in (G, lo, hi))
    nV = b.shape[0]
    ms = 0 if soft is None else soft.G.shape[0]
    if soft is not None:
        soft = SoftRows(*(jnp.asarray(a, dtype) for a in soft))

    V_unc = jnp.linalg.solve(M, -b)
    feasible = row_violation(G, lo, hi, V_unc) <= 0
    if soft is not None:
        feasible &= row_violation(soft.G, soft.lo, soft.hi, V_unc) <= 0
    Hq, gq, Gq, loq, hiq = _qp_data(M, b, G if G_qp is None else G_qp, lo, hi, soft, objective)

    x_w, y_w = (None, None) if warm is None else (jnp.asarray(warm[0], dtype), warm[1])
    if warm is not None and soft is not None:  # the slacks at their optimum given V_warm
        Gw = soft.G @ x_w
        x_w = jnp.concatenate([x_w, jnp.maximum(jnp.maximum(soft.lo - Gw, Gw - soft.hi), 0.0)])
    x_unc = jnp.concatenate([V_unc, jnp.zeros(ms, dtype)])

    def unconstrained(_):
        zero = jnp.zeros((), dtype)
        y0 = jnp.zeros(loq.shape, dtype)
        return x_unc, QPInfo(jnp.int32(SOLVED), jnp.int32(0), zero, zero, zero, y0)

    def constrained(_):
        return solve_qp(Hq, gq, Gq, loq, hiq, x_w, y_w, iters=iters, tol=tol, x_guess=x_unc)

    if compact is None:
        # lax.cond skips the QP when the special-form solution is feasible (under vmap both run
        # and the result is selected per sample).
        x, qinfo = jax.lax.cond(feasible, unconstrained, constrained, None)
    else:  # under vmap: the QP on the infeasible lanes only, gathered; without soft rows its
        # cost (M'M for the signal) is formed for those lanes only
        lazy = soft is None
        x, qinfo = solve_qp_lanes(
            ~feasible, x_unc, *((M, b) if lazy else (Hq, gq)), Gq, loq, hiq, x_w, y_w,
            iters=iters, tol=tol, capacity=compact, prepare=QP_COSTS[objective] if lazy else None,
        )  # fmt: skip
    status = qinfo.status
    if relaxed is not None:
        status = jnp.where(jnp.asarray(relaxed) & (status != INFEASIBLE), RELAXED, status)
    V = x[:nV]
    eps = x[nV:]
    hard_viol = row_violation(G, lo, hi, V)
    soft_viol = jnp.zeros((), dtype) if soft is None else row_violation(soft.G, soft.lo, soft.hi, V)
    if objective == "signal":
        J = jnp.sum((M @ V + b) ** 2)
    else:
        J = 0.5 * V @ (M @ V) + b @ V
    if soft is not None:
        J = J + soft.slack_l2 * jnp.sum(eps**2) + soft.slack_l1 * jnp.sum(eps)
    info = ConstrainedInfo(
        status=status.astype(jnp.int32),
        iterations=qinfo.iterations,
        max_violation=hard_viol,
        soft_violation=soft_viol,
        unconstrained=feasible,
        objective=J,
        qp_x=x,
        qp_y=qinfo.y,
    )
    return V, info
