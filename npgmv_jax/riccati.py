"""O(N) solve of the NPGMV special form by a backward Riccati sweep (paper §7, eq (94)).

The special form (``W1 = I``, linear ``Fc = F0 + F1(z^-1)``) is the linear system

    (T_u'(Y_P'Y_P + Toeplitz_F) T_u + Λ²) V = -T_u'(Y_P' Dt + f_free)

whose dense solve costs O(N³) flops (the ``cholesky``/``special`` solvers). Its rows are the
stationarity conditions of a two-point boundary-value problem on the horizon model of
:class:`npgmv_jax.predictor.HorizonMatrices` (``x(i+1) = A_i x + B_i u_i + dx_i``,
``ep_i = Cpa_i x + Epa_i u_i + dp_i``, ``u_i = Δu0(t+i)``, ``U = T_u V``)::

    λ_i = Cpa_i' ep_i + A_i' λ_{i+1},  λ_{N+1} = 0              (adjoint of the prediction)
    g_i = Epa_i' ep_i + B_i' λ_{i+1} + f_i                        ((Y_P'E_P + F_N(ΔU))_i)
    T_u' g + Λ² V = 0                                             (the special form)

with ``f_i = Cf xf_i + F0 u_i`` the control weighting's output (``xf`` its state, from the
controller's ``xf(t)``: that is ``f_free``). With a static symmetric positive semi-definite ``F0``
(the ``cholesky`` solver's case) this is the normal equation of

    J = ||E_P||² + Σ_i u_i' F0 u_i + ||Λ V||²,

an LQ problem with cross terms solved by the classical Riccati recursion; in general (``F0`` not
symmetric, or ``F1`` dynamics) the same backward sweep ``λ_i = P_i z_i + p_i`` applies with a
non-symmetric ``P_i`` and an LU solve of each ``m x m`` stage matrix (block elimination of the
system in backward order, without pivoting across stages: it needs the trailing blocks
nonsingular, which holds whenever ``Λ² + F0`` is positive definite).

Move blocking (``T_u ≠ I``) is handled by the recursion itself when ``T_u`` comes from a control
profile (``profiles.connection_matrix``): incremental moves (``beta = 1``) act at the first sample of
their interval and are zero elsewhere (a decision only at those steps), absolute moves
(``beta = 0``) are held (the held value is carried as an extra state ``w``, ``u_i = w_i``).
:func:`move_plan` returns ``None`` for any other ``T_u``; the caller then uses the dense form
(:func:`npgmv_jax.predictor.dense_prediction` gives ``Y_P`` from the same per-step matrices).

State of the sweep: ``z = [x; w; xf]`` (``w`` only with held moves, ``xf`` only with ``F1``
dynamics); costate rows only for ``[x; w]`` (``xf`` has none: ``F_N`` enters the special form
directly, not as a cost). Per step: O((n + m + nf)³) flops, so O(N) in all.

Diagnostics without ``Y_P``: the predicted weighted error and output at the optimum come from the
forward pass, and the residual ``||M V + b||`` from an independent adjoint pass on the original
per-step data (it does not reuse the sweep's gains, so it measures the solve's error).

How the solver registry calls it: with the per-step matrices from
:func:`npgmv_jax.predictor.predict_matrices` (instead of ``predict_horizon``),
:func:`solve_special_riccati` has the inputs and outputs of the dense special-form solve::

    plan = move_plan(T_np, m)                       # at construction; None -> dense solver
    hm = predict_matrices(model, params, sz, beta, x_tk, du0_bar, sig_h, frozen_du)
    sol = solve_special_riccati(hm, x_tk, params.lam, params.Fc, state.xf, plan,
                                symmetric=(solver == "cholesky"))
    V, dU, dU0, res = sol.V, sol.dU, sol.dU, sol.residual
    ep_pred, y_pred = sol.ep, sol.y                 # the diagnostics, no Y_P needed

Unconstrained only: the constrained step needs the dense QP data (``M``, ``b``, ``Gy``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve

from .model import ControlWeighting
from .predictor import HorizonMatrices


class MovePlan(NamedTuple):
    """Static description of ``U = T_u V`` step by step (see :func:`move_plan`).

    Fields are tuples (hashable: a plan can be a static argument of ``jax.jit``).
    """

    decide: tuple  # (N+1,) 1.0 where a new move starts (u_i = v_j), else 0.0
    hold: tuple  # (N+1,) 1.0 where the previous step's input is held (u_i = u_{i-1})
    move: tuple  # (N+1,) int: index j of the move starting at step i, -1 where none
    steps: tuple  # (nv,) int: the step at which each move starts
    m: int  # inputs per step

    @property
    def has_hold(self) -> bool:
        return any(self.hold)


def move_plan(T_u, m: int) -> MovePlan | None:
    """Step-by-step reading of a connection matrix, or ``None`` if the recursion cannot use it.

    Args:
      T_u: ((N+1) m, nv m) concrete connection matrix (``profiles.connection_matrix``).
      m: number of inputs.

    Returns:
      ``MovePlan`` when ``T_u = kron(T, I_m)`` with a 0/1 ``T`` whose rows each use at most one
      move, every move used, moves starting in order, and a move reused only on the steps right
      after its start (held); ``None`` otherwise (use the dense form).
    """
    T_u = np.asarray(T_u, dtype=float)
    if T_u.ndim != 2 or T_u.shape[0] % m or T_u.shape[1] % m:
        raise ValueError(f"T_u: expected ((N+1) m, nv m) with m = {m}, got shape {T_u.shape}")
    T = T_u[::m, ::m]
    if not np.array_equal(T_u, np.kron(T, np.eye(m))) or not np.all((T == 0) | (T == 1)):
        return None
    if np.any(T.sum(axis=1) > 1):
        return None
    n1, nv = T.shape
    decide, hold = np.zeros(n1), np.zeros(n1)
    move = np.full(n1, -1)
    steps, prev = [], -1
    for i in range(n1):
        nz = np.flatnonzero(T[i])
        if nz.size == 0:
            prev = -1
            continue
        j = int(nz[0])
        if j == prev:
            hold[i] = 1.0
        elif j == len(steps):
            decide[i], move[i] = 1.0, j
            steps.append(i)
        else:
            return None
        prev = j
    if len(steps) != nv:
        return None
    return MovePlan(
        tuple(float(a) for a in decide),
        tuple(float(a) for a in hold),
        tuple(int(a) for a in move),
        tuple(steps),
        int(m),
    )


class RiccatiSolution(NamedTuple):
    """Result of :func:`solve_special_riccati`."""

    V: Any  # (nv m,) optimal moves
    dU: Any  # (N+1, m) full-horizon sequence T_u V (= ΔU0 for W1 = I)
    ep: Any  # (N+1, re) predicted weighted error at the optimum (Dt + Y_P ΔU0)
    y: Any  # (N+1, r) predicted controlled output at the optimum (y_free + Gy ΔU0)
    residual: Any  # () ||M V + b|| by an independent adjoint pass


def _stage_data(Fc: ControlWeighting, nw: int, nf: int, dtype):
    """Per-step builders of the augmented sweep system for z = [x; w; xf]."""
    F0, Af, Bf, Cf = Fc.F0, Fc.Af, Fc.Bf, Fc.Cf
    m = F0.shape[0]
    eye_m = jnp.eye(m, dtype=dtype)

    def build(A, B, Cpa, Epa, dx, dp, dl, h):
        n = A.shape[0]
        re = Cpa.shape[0]
        nc, nz = n + nw, n + nw + nf
        z = lambda r, c: jnp.zeros((r, c), dtype)  # noqa: E731
        rows_x = [A] + ([h * B] if nw else []) + ([z(n, nf)] if nf else [])
        Az_rows = [jnp.concatenate(rows_x, axis=1)]
        Bz_rows = [dl * B]
        Ce = [Cpa] + ([h * Epa] if nw else []) + ([z(re, nf)] if nf else [])
        Fz = [z(m, n)] + ([h * F0] if nw else []) + ([Cf] if nf else [])
        Gz = [z(m, n)] + ([h * eye_m] if nw else []) + ([z(m, nf)] if nf else [])
        if nw:
            Az_rows.append(jnp.concatenate([z(m, n), h * eye_m] + ([z(m, nf)] if nf else []), 1))
            Bz_rows.append(dl * eye_m)
        if nf:
            Az_rows.append(jnp.concatenate([z(nf, n)] + ([h * Bf] if nw else []) + [Af], 1))
            Bz_rows.append(dl * Bf)
        Az = jnp.concatenate(Az_rows, axis=0)
        Bz = jnp.concatenate(Bz_rows, axis=0)
        cz = jnp.concatenate([dx, jnp.zeros(nw + nf, dtype)])
        Ce, Fz, Gz = (jnp.concatenate(p, axis=1) for p in (Ce, Fz, Gz))
        return Az, Bz, cz, Ce, Fz, Gz, nc, nz

    return build


def solve_special_riccati(
    hm: HorizonMatrices,
    x_tk,
    lam,
    Fc: ControlWeighting,
    xf0,
    plan: MovePlan,
    *,
    symmetric: bool = False,
) -> RiccatiSolution:
    """Solve the special form by a backward Riccati sweep and a forward pass: O(N).

    Args:
      hm: per-step horizon matrices (:func:`npgmv_jax.predictor.predict_matrices`), N+1 steps.
      x_tk: (n,) ``xhat(t+k|t)`` (the horizon's initial state).
      lam: (nv, m) move weights Λ (``NPGMVParams.lam``).
      Fc: control weighting ``F0 + F1(z^-1)`` (``F0`` (m, m), ``Af`` (nf, nf), ...).
      xf0: (nf,) state of ``F1`` at time t (its free response is ``f_free``).
      plan: :func:`move_plan` of the connection matrix ``T_u`` (static).
      symmetric: static; True when ``F0`` is symmetric and ``nf = 0`` (the ``cholesky`` solver's
        case, validated by ``make_params``): Cholesky of the stage matrices and a symmetrised
        ``P_i``; False: LU (any ``F0``, dynamic ``F1``).

    Returns:
      :class:`RiccatiSolution`; equals the dense solve of the special form to round-off.
    """
    dtype = jnp.result_type(hm.A, x_tk)
    N1, n, m = hm.B.shape
    nf = Fc.Af.shape[0]
    nw = m if plan.has_hold else 0
    if len(plan.decide) != N1 or plan.m != m:
        raise ValueError(
            f"plan: expected a plan for N+1 = {N1} steps and m = {m}, got "
            f"{len(plan.decide)} steps and m = {plan.m}"
        )
    if nf and symmetric:
        raise ValueError("symmetric: expected False with F1 dynamics (nf > 0), got True")
    lam = jnp.asarray(lam, dtype).reshape(-1, m)
    F0 = jnp.asarray(Fc.F0, dtype)
    dl = jnp.asarray(plan.decide, dtype)
    hd = jnp.asarray(plan.hold, dtype)
    move = np.asarray(plan.move, dtype=int)
    lam2 = jnp.where(
        (move >= 0)[:, None], lam[np.clip(move, 0, None)] ** 2, jnp.ones((), dtype)
    )  # (N+1, m): Λ_j² at a move's start, 1 (a dummy decision, zero) elsewhere
    build = _stage_data(Fc._replace(F0=F0), nw, nf, dtype)

    def backward(carry, inp):
        P, p = carry  # (nc, nz), (nc,)
        A, B, Cpa, Epa, dx, dp, dli, hi, l2 = inp
        Az, Bz, cz, Ce, Fz, Gz, nc, _ = build(A, B, Cpa, Epa, dx, dp, dli, hi)
        Acc, Bc = Az[:nc, :nc], Bz[:nc]
        PA, PB, Pc = P @ Az, P @ Bz, P @ cz + p
        De = dli * Epa
        Qvz = dli * (Epa.T @ Ce + Fz)
        Qvv = dli * (Epa.T @ Epa + F0) + jnp.diag(dli * l2 + (1.0 - dli))
        H = Qvv + Bc.T @ PB
        G = Qvz + Bc.T @ PA
        hv = dli * (Epa.T @ dp) + Bc.T @ Pc
        rhs = jnp.concatenate([G, hv[:, None]], axis=1)
        if symmetric:
            sol = -cho_solve(cho_factor(0.5 * (H + H.T)), rhs)
        else:
            sol = -jnp.linalg.solve(H, rhs)
        K, k = sol[:, :-1], sol[:, -1]
        Cec = Ce[:, :nc]
        L = Cec.T @ De + Gz[:, :nc].T @ (dli * F0) + Acc.T @ PB
        P_new = Cec.T @ Ce + Gz[:, :nc].T @ Fz + Acc.T @ PA + L @ K
        p_new = Cec.T @ dp + Acc.T @ Pc + L @ k
        if symmetric:
            P_new = 0.5 * (P_new + P_new.T)
        return (P_new, p_new), (K, k)

    nc, nz = n + nw, n + nw + nf
    carry0 = (jnp.zeros((nc, nz), dtype), jnp.zeros(nc, dtype))
    xs = (hm.A, hm.B, hm.Cpa, hm.Epa, hm.dx, hm.dp, dl, hd, lam2)
    _, (K, k) = jax.lax.scan(backward, carry0, xs, reverse=True)

    def forward(carry, inp):
        x, w, xf = carry
        A, B, Cpa, Epa, C, E, dx, dp, d, Ki, ki, dli, hi = inp
        zc = jnp.concatenate([x] + ([w] if nw else []) + ([xf] if nf else []))
        v = Ki @ zc + ki
        u = dli * v + (hi * w if nw else 0.0)
        f = F0 @ u + (Fc.Cf @ xf if nf else 0.0)
        ep = Cpa @ x + Epa @ u + dp
        y = C @ x + E @ u + d
        x_next = A @ x + B @ u + dx
        xf_next = Fc.Af @ xf + Fc.Bf @ u if nf else xf
        return (x_next, u, xf_next), (u, ep, y, f)

    x0 = jnp.asarray(x_tk, dtype)
    carry0 = (x0, jnp.zeros(m, dtype), jnp.asarray(xf0, dtype).reshape(nf))
    xs = (hm.A, hm.B, hm.Cpa, hm.Epa, hm.C, hm.E, hm.dx, hm.dp, hm.d, K, k, dl, hd)
    _, (dU, ep, y, f) = jax.lax.scan(forward, carry0, xs)
    V = dU[np.asarray(plan.steps, dtype=int)].reshape(-1)
    res = special_form_residual(hm, ep, f, V, lam, plan)
    return RiccatiSolution(V, dU, ep, y, res)


def special_form_residual(hm: HorizonMatrices, ep, f, V, lam, plan: MovePlan):
    """``||M V + b||`` of the special form, O(N), without ``Y_P``.

    Args:
      hm: per-step matrices.
      ep: (N+1, re) predicted weighted error ``Dt + Y_P T_u V``.
      f: (N+1, m) control weighting output ``F_N(T_u V)`` (``f_free + Toeplitz_F T_u V``).
      V: (nv m,) moves; lam: (nv, m) move weights; plan: :func:`move_plan` of ``T_u``.

    Returns:
      the Euclidean norm of ``T_u'(Y_P' ep + f) + Λ² V`` (an adjoint pass for ``Y_P' ep``).
    """

    def body(lam_next, inp):
        A, B, Cpa, Epa, e = inp
        g = Epa.T @ e + B.T @ lam_next
        return Cpa.T @ e + A.T @ lam_next, g

    n = hm.A.shape[1]
    _, g = jax.lax.scan(
        body, jnp.zeros(n, ep.dtype), (hm.A, hm.B, hm.Cpa, hm.Epa, ep), reverse=True
    )
    g = g + f
    m = plan.m
    T = _small_T(plan)  # (N+1, nv) 0/1
    r = jnp.asarray(T.T, g.dtype) @ g + jnp.asarray(lam, g.dtype).reshape(-1, m) ** 2 * V.reshape(
        -1, m
    )
    return jnp.linalg.norm(r.reshape(-1))


def _small_T(plan: MovePlan) -> np.ndarray:
    """The 0/1 matrix ``T`` (N+1, nv) of ``T_u = kron(T, I_m)`` rebuilt from the plan."""
    n1, nv = len(plan.decide), len(plan.steps)
    T = np.zeros((n1, nv))
    j = -1
    for i in range(n1):
        if plan.decide[i]:
            j = int(plan.move[i])
            T[i, j] = 1.0
        elif plan.hold[i]:
            T[i, j] = 1.0
    return T


__all__ = [
    "MovePlan",
    "RiccatiSolution",
    "move_plan",
    "solve_special_riccati",
    "special_form_residual",
]
