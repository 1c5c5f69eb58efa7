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
system in backward order, without pivoting across stages: it needs every stage matrix
nonsingular, guaranteed in the symmetric case with ``Λ > 0``, and otherwise not guaranteed where
the dense LU would still succeed; the residual in the diagnostics shows it).

Move blocking (``T_u ≠ I``) is handled by the recursion itself when ``T_u`` comes from a control
profile (``profiles.connection_matrix``): incremental moves (``beta = 1``) act at the first
sample of their interval and are zero elsewhere (a decision only at those steps), absolute moves
(``beta = 0``) are held (the held value is carried as an extra state ``w``, ``u_i = w_i``).
:func:`move_plan` returns ``None`` for any other ``T_u``; the caller then uses the dense form
(:func:`npgmv_jax.predictor.dense_prediction` gives ``Y_P`` from the same per-step matrices).

State of the sweep: ``z = [x; w; xf]`` (``w`` only with held moves, ``xf`` only with ``F1``
dynamics); costate rows only for ``[x; w]`` (``xf`` has none: ``F_N`` enters the special form
directly, not as a cost). Per step: O((n + m + nf)³) flops, so O(N) in all.

Diagnostics without ``Y_P``: the predicted weighted error and output at the optimum come from the
forward pass, and the residual ``||M V + b||`` from an independent adjoint pass on the original
per-step data (it does not reuse the sweep's gains, so it measures the solve's error).

How the controller uses it: ``make_npgmv(..., solver="riccati")`` (``symmetric=True``, a static
symmetric PSD ``F0``) or ``"riccati_lu"`` (``symmetric=False``, any linear ``Fc``), and
``solver="auto"`` past the crossover in N (``npgmv_jax.control.solvers.auto_solver``). The
unconstrained step then calls :func:`npgmv_jax.predictor.predict_matrices` instead of
``predict_horizon`` and takes the diagnostics (``ep_pred``, ``y_pred``, residual) from this
solution (``npgmv_jax.control.solvers._solve_riccati``).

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


SMALL_K = 16  # contractions up to this length are unrolled into fused multiply-adds


def _mm(a, b):
    """``a @ b`` of small per-step matrices: for a contraction length ``<= SMALL_K`` a sum of
    outer products (elementwise multiply-adds that XLA fuses into one loop, vectorised over a
    ``vmap`` batch; ~1.5x faster than XLA:CPU's batched dot of tiny matrices), else ``@``."""
    K = a.shape[-1]
    if K > SMALL_K or K == 0:
        return a @ b
    out = a[..., :, 0:1] * b[..., 0:1, :]
    for k in range(1, K):
        out = out + a[..., :, k : k + 1] * b[..., k : k + 1, :]
    return out


def _bt(a):
    """Batched transpose of the last two axes."""
    return jnp.swapaxes(a, -1, -2)


def _stage_system(hm: HorizonMatrices, Fc: ControlWeighting, dl, hd, lam2, nw: int):
    """Stage data of the sweep for all steps at once (leading axis N+1).

    Variables of a step: ``zt = [z; 1]`` with ``z = [x; w; xf]`` (nz), the decision ``v`` (m).
    Returns ``Xi`` (N+1, nz+1, nz+1+m) with ``zt(i+1) = Xi_i [zt; v]``, ``Q`` (N+1, nc+m,
    nz+1+m) the stationarity rows (costate rows ``[x; w]`` then the ``v`` rows) as a linear map
    of ``[zt; v]``, ``Gam`` (N+1, nc, nc+m) = ``[Acc, Bc]`` (the costate part of ``Xi``) and the
    output map ``W`` (N+1, re, nz+1+m) with ``ep = W [zt; v]``.
    """
    A, B, Cpa, Epa, dx, dp = hm.A, hm.B, hm.Cpa, hm.Epa, hm.dx, hm.dp
    N1, n, m = B.shape
    re = Cpa.shape[1]
    nf = Fc.Af.shape[0]
    dtype = A.dtype
    nz = n + nw + nf
    dl3, hd3 = dl[:, None, None], hd[:, None, None]
    F0 = jnp.broadcast_to(Fc.F0, (N1, m, m))
    eye_m = jnp.broadcast_to(jnp.eye(m, dtype=dtype), (N1, m, m))

    def z(*s):
        return jnp.zeros((N1,) + s, dtype)

    def cat(parts, axis):
        return jnp.concatenate([p for p in parts if p is not None], axis=axis)

    W_ = hd3 * eye_m if nw else None
    Af = jnp.broadcast_to(Fc.Af, (N1, nf, nf)) if nf else None
    Bf = jnp.broadcast_to(Fc.Bf, (N1, nf, m)) if nf else None
    Cf = jnp.broadcast_to(Fc.Cf, (N1, m, nf)) if nf else None
    one = jnp.ones((N1, 1, 1), dtype)
    # zt(i+1) = Xi [z; 1; v], rows x, w, xf, 1
    rows = [cat([A, hd3 * B if nw else None, z(n, nf) if nf else None, dx[:, :, None], dl3 * B], 2)]
    if nw:
        rows.append(cat([z(m, n), W_, z(m, nf) if nf else None, z(m, 1), dl3 * eye_m], 2))
    if nf:
        rows.append(cat([z(nf, n), hd3 * Bf if nw else None, Af, z(nf, 1), dl3 * Bf], 2))
    rows.append(cat([z(1, nz), one, z(1, m)], 2))
    Xi = cat(rows, 1)
    nc = n + nw
    Gam = jnp.concatenate([Xi[:, :nc, :nc], Xi[:, :nc, nz + 1 :]], axis=2)
    # ep = W [z; 1; v];  f = Fm [z; 1; v];  u = Gm [z; 1; v]
    W = cat(
        [Cpa, hd3 * Epa if nw else None, z(re, nf) if nf else None, dp[:, :, None], dl3 * Epa], 2
    )
    Fm = cat([z(m, n), hd3 * F0 if nw else None, Cf, z(m, 1), dl3 * F0], 2)
    Gm = cat([z(m, n), W_, z(m, nf) if nf else None, z(m, 1), dl3 * eye_m], 2)
    # stationarity rows: d/d[x; w] and d/dv of the pseudo-cost, as maps of [z; 1; v]
    sel = lambda M: jnp.concatenate([M[:, :, :nc], M[:, :, nz + 1 :]], axis=2)  # noqa: E731
    Q = _bt(sel(W)) @ W + _bt(sel(Gm)) @ Fm
    Rv = jnp.eye(m, dtype=dtype)[None] * (dl[:, None] * lam2 + (1.0 - dl[:, None]))[:, None, :]
    Q = Q.at[:, nc:, nz + 1 :].add(Rv)
    return Xi, Q, Gam, W


SMALL_M = 4  # stage matrices up to this size are solved by unrolled elementwise elimination


def _spd_solve(H, rhs):
    """``H^-1 rhs`` for a symmetric positive-definite (m, m) ``H``: Cholesky, unrolled into
    elementwise operations for ``m <= SMALL_M`` (XLA fuses them; a LAPACK call per step costs
    more than the arithmetic at these sizes), ``cho_solve`` above."""
    m = H.shape[0]
    if m > SMALL_M:
        return cho_solve(cho_factor(0.5 * (H + H.T)), rhs)
    L = [[None] * m for _ in range(m)]
    for j in range(m):
        s = H[j, j] - sum(L[j][k] * L[j][k] for k in range(j))
        L[j][j] = jnp.sqrt(s)
        for i in range(j + 1, m):
            L[i][j] = (0.5 * (H[i, j] + H[j, i]) - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][
                j
            ]
    y = []
    for i in range(m):  # L y = rhs
        y.append((rhs[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i])
    x = [None] * m
    for i in reversed(range(m)):  # L' x = y
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, m))) / L[i][i]
    return jnp.stack(x)


def _lu_solve(H, rhs):
    """``H^-1 rhs`` for a general (m, m) ``H``: Gaussian elimination with partial pivoting,
    unrolled into elementwise operations for ``m <= SMALL_M`` (row swaps are selects: the
    largest remaining pivot by a compare-and-swap pass), ``jnp.linalg.solve`` above."""
    m = H.shape[0]
    if m > SMALL_M:
        return jnp.linalg.solve(H, rhs)
    rows = [([H[i, j] for j in range(m)], rhs[i]) for i in range(m)]
    for j in range(m):
        for i in range(j + 1, m):  # bring the largest |pivot| of column j to row j
            swap = jnp.abs(rows[i][0][j]) > jnp.abs(rows[j][0][j])
            a, b = rows[j], rows[i]
            rows[j] = (
                [jnp.where(swap, y, x) for x, y in zip(a[0], b[0], strict=True)],
                jnp.where(swap, b[1], a[1]),
            )
            rows[i] = (
                [jnp.where(swap, x, y) for x, y in zip(a[0], b[0], strict=True)],
                jnp.where(swap, a[1], b[1]),
            )
        piv = rows[j][0][j]
        for i in range(j + 1, m):
            f = rows[i][0][j] / piv
            rows[i] = (
                [rows[i][0][c] - f * rows[j][0][c] for c in range(m)],
                rows[i][1] - f * rows[j][1],
            )
    x = [None] * m
    for i in reversed(range(m)):
        acc = rows[i][1]
        for c in range(i + 1, m):
            acc = acc - rows[i][0][c] * x[c]
        x[i] = acc / rows[i][0][i]
    return jnp.stack(x)


def solve_special_riccati(
    hm: HorizonMatrices,
    x_tk,
    lam,
    Fc: ControlWeighting,
    xf0,
    plan: MovePlan,
    *,
    symmetric: bool = False,
    residual: bool = True,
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
      residual: static; False skips the adjoint pass of the residual (reported as 0; for callers
        that do not want the diagnostic: one scan of N+1 steps less).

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
    Fc = ControlWeighting(*(jnp.asarray(a, dtype) for a in Fc))
    lam = jnp.asarray(lam, dtype).reshape(-1, m)
    dl = jnp.asarray(plan.decide, dtype)
    hd = jnp.asarray(plan.hold, dtype)
    move = np.asarray(plan.move, dtype=int)
    lam2 = jnp.where((move >= 0)[:, None], lam[np.clip(move, 0, None)] ** 2, jnp.ones((), dtype))
    Xi, Q, Gam, W = _stage_system(hm, Fc, dl, hd, lam2, nw)
    nc, nz = n + nw, n + nw + nf

    def backward(Pp, inp):
        Xi_i, Q_i, Gam_i = inp  # Pp = [P, p] (nc, nz+1): λ = P z + p
        S = Q_i + _mm(_bt(Gam_i), _mm(Pp, Xi_i))  # (nc+m, nz+1+m)
        H, rhs = S[nc:, nz + 1 :], S[nc:, : nz + 1]
        if symmetric:
            sol = -_spd_solve(H, rhs)
        else:
            sol = -_lu_solve(H, rhs)  # [K, k]: v = K z + k
        Pp_new = S[:nc, : nz + 1] + _mm(S[:nc, nz + 1 :], sol)
        if symmetric:
            Pp_new = Pp_new.at[:, :nz].set(0.5 * (Pp_new[:, :nz] + Pp_new[:, :nz].T))
        return Pp_new, sol

    _, Kk = jax.lax.scan(
        backward, jnp.zeros((nc, nz + 1), dtype), (Xi, Q, Gam), reverse=True
    )  # (N+1, m, nz+1)
    # closed loop zt(i+1) = (Xi_z + Xi_v [K, k]) zt(i): one product per step
    Acl = Xi[:, :, : nz + 1] + Xi[:, :, nz + 1 :] @ Kk

    def forward(zt, Acl_i):
        return Acl_i @ zt, zt

    zt0 = jnp.concatenate(
        [jnp.asarray(x_tk, dtype), jnp.zeros(nw, dtype), jnp.asarray(xf0, dtype).reshape(nf)]
        + [jnp.ones(1, dtype)]
    )
    _, zt = jax.lax.scan(forward, zt0, Acl)  # (N+1, nz+1) before each step
    v = jnp.einsum("imk,ik->im", Kk, zt)
    ztv = jnp.concatenate([zt, v], axis=1)
    dU = dl[:, None] * v + (hd[:, None] * zt[:, n : n + nw] if nw else 0.0)
    ep = jnp.einsum("irk,ik->ir", W, ztv)
    x = zt[:, :n]
    y = jnp.einsum("irn,in->ir", hm.C, x) + jnp.einsum("irm,im->ir", hm.E, dU) + hm.d
    f = dU @ Fc.F0.T + (zt[:, nc:nz] @ Fc.Cf.T if nf else 0.0)
    V = dU[np.asarray(plan.steps, dtype=int)].reshape(-1)
    res = special_form_residual(hm, ep, f, V, lam, plan) if residual else jnp.zeros((), dtype)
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
    c = jnp.einsum("irn,ir->in", hm.Cpa, ep)

    def body(lam_next, inp):
        A_i, c_i = inp
        return c_i + A_i.T @ lam_next, lam_next

    n = hm.A.shape[1]
    _, lam_next = jax.lax.scan(body, jnp.zeros(n, ep.dtype), (hm.A, c), reverse=True)
    g = jnp.einsum("irm,ir->im", hm.Epa, ep) + jnp.einsum("inm,in->im", hm.B, lam_next) + f
    m = plan.m
    T = jnp.asarray(_small_T(plan), g.dtype)  # (N+1, nv) 0/1
    r = T.T @ g + jnp.asarray(lam, g.dtype).reshape(-1, m) ** 2 * V.reshape(-1, m)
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
