"""Prediction (docs/algorithm.md §3, paper §3, eqs (22)-(45)).

- :func:`predict_k_steps`: ``xhat(t+k|t)`` from ``xhat(t|t)`` and the buffer of the ``k`` past
  augmented inputs ``Δu0(t-k) .. Δu0(t-1)`` (eqs (44),(45)); always along its own trajectory.
- :func:`predict_horizon`: over ``t+k .. t+k+N`` the free response ``Dt`` and the block
  lower-triangular ``Y_P`` (eqs (34)-(37)) with matrices evaluated on a scheduling trajectory:
  either one frozen set of matrices or the trajectory driven by a guess ``ΔU0bar`` of the future
  inputs (``previous`` / ``iterate`` modes). The prediction is affine in ``ΔU0`` for a fixed
  scheduling trajectory, so ``Y_P`` is its Jacobian; it is built by the forward-sensitivity
  recursion ``X(i+1) = A_i X(i) + B_i ⊗ e_i`` (the cheapest one for a block-triangular ``Y_P``),
  one stacked matrix product per horizon step.
"""

from __future__ import annotations

import contextlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .model import AugMatrices, StateDependentModel, aug_offsets, augment

# Largest product (rows x inner x columns multiply-adds) written as one elementwise
# multiply-and-sum (see _small_matmul) while tracing inside fused_small_products(); 0 outside it.
SMALL_MATMUL_MAX = 0


@contextlib.contextmanager
def fused_small_products(limit: int = 4096):
    """Trace the horizon's small products as fused elementwise multiply-and-sums (``limit``:
    the largest, in multiply-adds). For a batch-1 step (``npgmv_jax.control.lean``): one
    kernel per horizon step instead of a dot plus the slicing around it (measured -8 % on the
    lean step). Under ``vmap`` the dot is faster (measured 10-15 % more sample-steps/s at batch
    64-256 without it), so it is off by default."""
    global SMALL_MATMUL_MAX
    old, SMALL_MATMUL_MAX = SMALL_MATMUL_MAX, int(limit)
    try:
        yield
    finally:
        SMALL_MATMUL_MAX = old


def _small_matmul(a, b):
    """``a @ b`` for a 2-D ``a`` (p, q) and ``b`` (q, s); a small product (inside
    :func:`fused_small_products`) as an elementwise multiply-and-sum, which XLA fuses with its
    neighbours; the sum runs over ``q`` in order, as the dot does, so the result is the same to
    rounding."""
    p, q = a.shape
    if p * q * b.shape[1] > SMALL_MATMUL_MAX:
        return a @ b
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


class Signals(NamedTuple):
    """Known signals over the preview window, row 0 being time ``t`` (each (L, dim))."""

    r: Any  # (L, r)   reference
    p: Any  # (L, n_p) scheduling variables
    d: Any  # (L, r)   known output disturbance (controlled output)
    dm: Any  # (L, rm) known disturbance on the measured output
    d0: Any  # (L, n0) known input disturbance of the state equation


class Sizes(NamedTuple):
    """Static sizes of the augmented system."""

    n0: int
    nd: int
    np: int
    ni: int
    m: int
    r: int
    re: int
    rm: int

    @property
    def n(self) -> int:
        return self.n0 + self.nd + self.np + self.ni


def sizes_of(model: StateDependentModel, params, beta: int) -> Sizes:
    """Sizes from the model and the shapes of the params' weighting/disturbance leaves."""
    nd = params.dist.Ad.shape[0]
    npp = params.Pc.Ap.shape[0]
    re = params.Pc.Ep.shape[0]
    return Sizes(model.n0, nd, npp, model.m if beta else 0, model.m, model.r, re, model.rm)


def eval_aug(model: StateDependentModel, params, sz: Sizes, beta: int, x, du0, p_t) -> AugMatrices:
    """Augmented matrices at augmented state ``x`` (n,) with delayed input ``Δu0(t-k)`` (m,).

    The plant matrices are evaluated at ``(x0, u0(t-k), p, theta)`` with
    ``u0(t-k) = beta * xi + Δu0(t-k)``.
    """
    x0 = x[: sz.n0]
    u0 = x[sz.n - sz.ni :] + du0 if beta else du0
    mats = model.matrices(x0, u0, p_t, params.theta)
    return augment(mats, params.dist, params.Pc, beta, params.q_std)


def step_aug(aug: AugMatrices, sz: Sizes, x, du0, sig_t):
    """One step of the augmented model (12): returns ``x(t+1)`` and the offsets ``(dx, dp)``."""
    r_t, d_t, d0_t = sig_t
    dx, dp = aug_offsets(aug, sz.n0, sz.nd, sz.ni, r_t, d_t, d0_t)
    return aug.A @ x + aug.B @ du0 + dx, dx, dp


def predict_k_steps(model, params, sz: Sizes, beta: int, x_tt, buf, sig: Signals, aug_t=None):
    """``xhat(t+k|t)`` (n,) by iterating the model ``k`` steps with the known past inputs.

    Args:
      x_tt: (n,) ``xhat(t|t)``.
      buf: (k, m) ``Δu0(t-k) .. Δu0(t-1)``.
      sig: signals with at least ``k`` rows from time ``t``.
      aug_t: optional matrices already evaluated at ``(xhat(t|t), Δu0(t-k), p(t))`` (shared with
        the filter's time update).
    """
    k = buf.shape[0]
    if k == 0:
        return x_tt
    x = x_tt
    if aug_t is None:
        aug_t = eval_aug(model, params, sz, beta, x, buf[0], sig.p[0])
    x, _, _ = step_aug(aug_t, sz, x, buf[0], (sig.r[0], sig.d[0], sig.d0[0]))
    if k == 1:
        return x

    def body(x, inp):
        du0, p_t, r_t, d_t, d0_t = inp
        aug = eval_aug(model, params, sz, beta, x, du0, p_t)
        x, _, _ = step_aug(aug, sz, x, du0, (r_t, d_t, d0_t))
        return x, None

    x, _ = jax.lax.scan(body, x, (buf[1:], sig.p[1:k], sig.r[1:k], sig.d[1:k], sig.d0[1:k]))
    return x


class Prediction(NamedTuple):
    """Horizon prediction ``E_P = Dt + Y_P ΔU0`` and ``Y = y_free + Gy ΔU0`` (rows t+k..t+k+N)."""

    Dt: Any  # (N+1, re)            free weighted-error response
    YP: Any  # ((N+1) re, (N+1) m)  block lower-triangular
    y_free: Any  # (N+1, r)          free controlled-output response
    Gy: Any  # ((N+1) r, (N+1) m)   output sensitivity
    x_bar: Any  # (N+1, n)          scheduling trajectory x(t+k+i)


def horizon_offsets(params, sz: Sizes, sig_h: Signals, dtype):
    """Deterministic offsets of every horizon step at once: ``dx`` (N+1, n), ``dp`` (N+1, re).

    They depend on the signals and the error weighting only (``aug_offsets`` with ``Bp``, ``Ep`` of
    ``params.Pc``), not on the scheduling trajectory, so they are computed outside the recursion.
    """
    e = jnp.asarray(sig_h.r - sig_h.d, dtype)
    N1 = e.shape[0]
    Bp, Ep = (jnp.asarray(a, dtype) for a in (params.Pc.Bp, params.Pc.Ep))
    z = lambda k: jnp.zeros((N1, k), dtype)  # noqa: E731
    dx = jnp.concatenate([jnp.asarray(sig_h.d0, dtype), z(sz.nd), e @ Bp.T, z(sz.ni)], axis=1)
    return dx, e @ Ep.T


def predict_horizon(
    model,
    params,
    sz: Sizes,
    beta: int,
    x_tk,
    du0_bar,
    sig_h: Signals,
    frozen_u0_du=None,
    moves=None,
) -> Prediction:
    """Free response and ``Y_P`` over the horizon ``t+k .. t+k+N``.

    Args:
      x_tk: (n,) ``xhat(t+k|t)``.
      du0_bar: (N+1, m) scheduling guess of ``Δu0(t) .. Δu0(t+N)`` (drives the trajectory on which
        the matrices are evaluated; ignored when frozen).
      sig_h: signals with N+1 rows from time ``t+k``.
      frozen_u0_du: if given, an (m,) ``Δu0`` value: every horizon matrix is evaluated once at
        ``(x_tk, frozen_u0_du)`` (``frozen`` scheduling).
      moves: optional static (NumPy) connection matrix ``T_u`` ((N+1) m, nV) of
        ``ΔU0 = T_u V`` (move blocking, eq (16)): the sensitivities are then taken with respect
        to the moves, ``YP = Y_P T_u`` and ``Gy = Gy T_u`` ((N+1) re, nV), by the same
        recursion with ``B_i T_i`` (``T_i`` the rows of step i) in place of ``B_i``: nV + 2
        columns per step instead of (N+1) m + 2, and no product with ``T_u`` afterwards.
    """
    N1, m = du0_bar.shape
    n, re = sz.n, sz.re
    T_rows = None
    if moves is not None:
        T_np = np.asarray(moves)
        if T_np.ndim != 2 or T_np.shape[0] != N1 * m:
            raise ValueError(
                f"moves: expected a ({N1 * m}, nV) connection matrix, got shape {T_np.shape}"
            )
        T_rows = jnp.asarray(T_np.reshape(N1, m, T_np.shape[1]), x_tk.dtype)
    nV = N1 * m if T_rows is None else T_rows.shape[2]
    frozen = None
    if frozen_u0_du is not None:
        frozen = eval_aug(model, params, sz, beta, x_tk, frozen_u0_du, sig_h.p[0])

    # One product per horizon step: [A; Cpa; C] (n+re+r, n) times Z = [X | xf | xb] (n, nV+2)
    # (the sensitivity X, the free-response state xf and the scheduling state xb side by side).
    # The column block i of X is zero before step i, so writing B_i (Epa_i, E_i) into it equals
    # the kron(e_i, B_i) addition of the recursion.
    def body(Z, inp):
        i, du0, p_t, r_t, d_t, d0_t, T_i = inp
        xb = Z[:, nV + 1]
        aug = frozen if frozen is not None else eval_aug(model, params, sz, beta, xb, du0, p_t)
        dx, dp = aug_offsets(aug, sz.n0, sz.nd, sz.ni, r_t, d_t, d0_t)
        W = _small_matmul(jnp.concatenate([aug.A, aug.Cpa, aug.C], axis=0), Z)
        if T_i is None:
            col = i * m
            zero = jnp.zeros((), i.dtype)
            yp_row = jax.lax.dynamic_update_slice(W[n : n + re, :nV], aug.Epa, (zero, col))
            gy_row = jax.lax.dynamic_update_slice(W[n + re :, :nV], aug.E, (zero, col))
            X_next = jax.lax.dynamic_update_slice(W[:n, :nV], aug.B, (zero, col))
        else:  # the input enters through the moves acting at step i: [B; Epa; E] T_i
            BT = jnp.concatenate([aug.B, aug.Epa, aug.E], axis=0) @ T_i
            X_next, yp_row, gy_row = (
                W[:n, :nV] + BT[:n],
                W[n : n + re, :nV] + BT[n : n + re],
                W[n + re :, :nV] + BT[n + re :],
            )
        ep_free = dp + W[n : n + re, nV]
        y_free = d_t + W[n + re :, nV]
        xf_next = W[:n, nV] + dx
        xb_next = W[:n, nV + 1] + _small_matmul(aug.B, du0[:, None])[:, 0] + dx
        Z_next = jnp.concatenate([X_next, xf_next[:, None], xb_next[:, None]], axis=1)
        return Z_next, (ep_free, yp_row, y_free, gy_row, xb)

    Z0 = jnp.concatenate([jnp.zeros((n, nV), x_tk.dtype), x_tk[:, None], x_tk[:, None]], axis=1)
    idx = jnp.arange(N1, dtype=jnp.int32)
    _, (Dt, YP, y_free, Gy, xbar) = jax.lax.scan(
        body, Z0, (idx, du0_bar, sig_h.p, sig_h.r, sig_h.d, sig_h.d0, T_rows)
    )
    return Prediction(Dt, YP.reshape(N1 * sz.re, nV), y_free, Gy.reshape(N1 * sz.r, nV), xbar)


class HorizonMatrices(NamedTuple):
    """Per-step matrices and offsets over the horizon ``t+k .. t+k+N`` (row i = time t+k+i).

    The affine horizon model they define, for inputs ``Δu0(t+i)``, i = 0..N::

        x(i+1) = A[i] x(i) + B[i] Δu0(t+i) + dx[i],     x(0) = x_tk
        ep(i)  = Cpa[i] x(i) + Epa[i] Δu0(t+i) + dp[i]
        y(i)   = C[i] x(i) + E[i] Δu0(t+i) + d[i]

    is the one whose stacked form is :class:`Prediction` (``Dt``, ``Y_P``, ``y_free``, ``Gy``);
    :func:`dense_prediction` stacks it. O(N) in memory, against O(N^2) for ``Y_P``.
    """

    A: Any  # (N+1, n, n)
    B: Any  # (N+1, n, m)
    Cpa: Any  # (N+1, re, n)
    Epa: Any  # (N+1, re, m)
    C: Any  # (N+1, r, n)
    E: Any  # (N+1, r, m)
    dx: Any  # (N+1, n)    deterministic state offsets [d0; 0; Bp (r - d); 0]
    dp: Any  # (N+1, re)   deterministic weighted-error offsets Ep (r - d)
    d: Any  # (N+1, r)     known output disturbance
    x_bar: Any  # (N+1, n) scheduling trajectory x(t+k+i)


def predict_matrices(
    model, params, sz: Sizes, beta: int, x_tk, du0_bar, sig_h: Signals, frozen_u0_du=None
) -> HorizonMatrices:
    """Per-step horizon matrices on the scheduling trajectory, without forming ``Y_P``.

    Same arguments and scheduling as :func:`predict_horizon` (the matrices are evaluated at the
    same points, so :func:`dense_prediction` of the result equals ``predict_horizon``). Cost: one
    model evaluation and one ``n x n`` product per step (frozen: one evaluation in all).
    """
    N1 = du0_bar.shape[0]
    frozen = None
    if frozen_u0_du is not None:
        frozen = eval_aug(model, params, sz, beta, x_tk, frozen_u0_du, sig_h.p[0])

    dx, dp = horizon_offsets(params, sz, sig_h, x_tk.dtype)

    def body(xb, inp):
        du0, p_t, dx_t = inp
        aug = frozen if frozen is not None else eval_aug(model, params, sz, beta, xb, du0, p_t)
        xb_next = aug.A @ xb + aug.B @ du0 + dx_t
        mats = () if frozen is not None else (aug.A, aug.B, aug.Cpa, aug.Epa, aug.C, aug.E)
        return xb_next, (mats, xb)

    _, (mats, xbar) = jax.lax.scan(body, x_tk, (du0_bar, sig_h.p, dx))
    if frozen is not None:
        mats = tuple(
            jnp.broadcast_to(a, (N1,) + a.shape)
            for a in (frozen.A, frozen.B, frozen.Cpa, frozen.Epa, frozen.C, frozen.E)
        )
    return HorizonMatrices(*mats, dx, dp, sig_h.d, xbar)


def dense_prediction(hm: HorizonMatrices, x_tk) -> Prediction:
    """Stack per-step matrices into :class:`Prediction` (``Dt``, block lower-triangular ``Y_P``,
    ``y_free``, ``Gy``) by the forward-sensitivity recursion of :func:`predict_horizon`."""
    N1, n, m = hm.B.shape
    re, r = hm.Cpa.shape[1], hm.C.shape[1]
    nV = N1 * m

    def body(Z, inp):
        i, A, B, Cpa, Epa, C, E, dx, dp, d = inp
        W = jnp.concatenate([A, Cpa, C], axis=0) @ Z
        col, zero = i * m, jnp.zeros((), i.dtype)
        yp_row = jax.lax.dynamic_update_slice(W[n : n + re, :nV], Epa, (zero, col))
        gy_row = jax.lax.dynamic_update_slice(W[n + re :, :nV], E, (zero, col))
        X_next = jax.lax.dynamic_update_slice(W[:n, :nV], B, (zero, col))
        Z_next = jnp.concatenate([X_next, (W[:n, nV] + dx)[:, None]], axis=1)
        return Z_next, (dp + W[n : n + re, nV], yp_row, d + W[n + re :, nV], gy_row)

    Z0 = jnp.concatenate([jnp.zeros((n, nV), x_tk.dtype), x_tk[:, None]], axis=1)
    idx = jnp.arange(N1, dtype=jnp.int32)
    xs = (idx, hm.A, hm.B, hm.Cpa, hm.Epa, hm.C, hm.E, hm.dx, hm.dp, hm.d)
    _, (Dt, YP, y_free, Gy) = jax.lax.scan(body, Z0, xs)
    return Prediction(Dt, YP.reshape(N1 * re, nV), y_free, Gy.reshape(N1 * r, nV), hm.x_bar)


def horizon_outputs(hm: HorizonMatrices, x_tk, du0):
    """Predicted ``ep`` and ``y`` for the inputs ``du0`` by one forward pass, without ``Y_P``.

    Args:
      hm: per-step matrices (:func:`predict_matrices`).
      x_tk: (n,) ``xhat(t+k|t)``.
      du0: (N+1, m) ``ΔU0``.

    Returns:
      ``ep`` (N+1, re) ``= Dt + Y_P ΔU0`` and ``y`` (N+1, r) ``= y_free + Gy ΔU0``.
    """

    def body(x, inp):
        A, B, Cpa, Epa, C, E, dx, dp, d, u = inp
        return A @ x + B @ u + dx, (Cpa @ x + Epa @ u + dp, C @ x + E @ u + d)

    xs = (hm.A, hm.B, hm.Cpa, hm.Epa, hm.C, hm.E, hm.dx, hm.dp, hm.d, du0)
    _, (ep, y) = jax.lax.scan(body, x_tk, xs)
    return ep, y
