"""The stable-inverse condition of the ``N = 0`` law (paper (90)) and transmission zeros.

For a frozen linearisation, the roots that the ``N = 0`` NPGMV law puts in the closed loop are the
transmission zeros of the operator ``Fck - Y0' Pc W'`` (the combination of the control weighting
and the error-weighted plant, :func:`gmv_operator`); the loop is stable when they lie inside the
unit circle (:func:`inverse_condition`; for a linear plant without control weighting: when the
plant is minimum phase). docs/algorithm.md §8.3 derives it; the tests check it against the frozen
closed loop's spectrum. Re-exported by :mod:`npgmv_jax.stability`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .model import ControlWeighting, ErrorWeighting, SDMatrices

__all__ = [
    "InverseCondition",
    "controller_inverse_condition",
    "gmv_operator",
    "inverse_condition",
    "transmission_zeros",
]


def transmission_zeros(A, B, C, D, tol: float = 1e-10) -> np.ndarray:
    """Finite invariant zeros of a square system ``(A (n,n), B (n,m), C (m,n), D (m,m))``.

    With ``D`` well conditioned: the eigenvalues of ``A - B D^-1 C``; otherwise the finite
    generalized eigenvalues of the Rosenbrock pencil ``[[A, B], [C, D]] - z [[I, 0], [0, 0]]``
    (``scipy.linalg.eig``; ``|z| > 1 / tol`` counts as infinite). Input- or output-decoupling
    zeros (uncontrollable / unobservable modes) are included: they are zeros of the realisation.
    Continuous or discrete alike (the pencil does not know). Returns a complex array (<= n,).

    Raises ValueError for a non-square system or a pencil of deficient normal rank (then every
    ``z`` is a zero, e.g. an identically singular transfer matrix).
    """
    import scipy.linalg

    A, B, C, D = (np.atleast_2d(np.asarray(M, float)) for M in (A, B, C, D))
    n = A.shape[0]
    m = B.shape[1] if B.size else D.shape[1]
    if D.shape != (m, m) or C.shape[0] != m:
        raise ValueError(f"transmission_zeros: expected a square system, got D of shape {D.shape}")
    if n == 0:
        return np.zeros(0, complex)
    if np.linalg.cond(D) < 1e8:
        return np.linalg.eigvals(A - B @ np.linalg.solve(D, C)).astype(complex)
    M = np.block([[A, B], [C, D]])
    N = np.zeros_like(M)
    N[:n, :n] = np.eye(n)
    z0 = 0.7071 + 0.4132j  # a generic point: the pencil must be regular there
    if np.linalg.matrix_rank(M - z0 * N) < n + m:
        raise ValueError(
            "transmission_zeros: the system pencil has deficient normal rank (its transfer "
            "matrix is singular for every z); expected a regular square system"
        )
    ab = scipy.linalg.eig(M, N, right=False, homogeneous_eigvals=True)
    alpha, beta = ab[0], ab[1]
    finite = np.abs(beta) > tol * np.abs(alpha)
    return (alpha[finite] / beta[finite]).astype(complex)


def _reachable_basis(A: np.ndarray, B: np.ndarray, tol: float) -> np.ndarray:
    """Orthonormal basis of the reachable subspace of ``(A, B)`` (orthogonalised Krylov)."""
    n = A.shape[0]
    if B.size == 0:
        return np.zeros((n, 0))
    norms = np.linalg.norm(B, axis=0)
    B = B[:, norms > 0] / norms[norms > 0]
    scale = max(1.0, np.linalg.norm(A, 2))

    def orth(W, thr):
        if W.shape[1] == 0:
            return np.zeros((n, 0))
        U, s, _ = np.linalg.svd(W, full_matrices=False)
        return U[:, s > thr]

    Q = orth(B, tol * max(1.0, np.sqrt(B.shape[1])))
    new = Q
    while new.shape[1] and Q.shape[1] < n:
        W = A @ new
        for _ in range(2):
            W = W - Q @ (Q.T @ W)
        new = orth(W, tol * scale)
        Q = np.hstack([Q, new])
    return Q


UNIT_CIRCLE_TOL = 1e-9
"""A zero within this distance of the unit circle is not strictly inside it: rounding puts an
exact zero at ``z = 1`` at ``1 - 1e-16`` with some LAPACK builds, and either side of 1 is noise."""


class InverseCondition(NamedTuple):
    """The paper's §6 stable-inverse condition at one frozen point (see the module docstring)."""

    zeros: np.ndarray  # complex: the predicted closed-loop characteristic roots (N = 0)
    radius: float  # max |zero| (0.0 when there are none)
    stable: bool  # radius < 1 - UNIT_CIRCLE_TOL


def gmv_operator(mats: SDMatrices, Pc: ErrorWeighting, Fc=None, beta: int = 0, lam=None):
    """State-space ``(A, B, C, D)`` (NumPy) of ``Fck D_beta + (Ep E0)' Pc W'`` acting on ``u``.

    Args:
      mats: the frozen plant ``W'`` (``A0, B0, C0, E0`` are used; ``E0`` is the through term).
      Pc: error weighting ``(Ap, Bp, Cp, Ep)``.
      Fc: control weighting ``(Af, Bf, Cf, F0)`` on the controller output ``v`` (None: 0).
      beta: 0 (``v = u``) or 1 (``v = Δu``: ``D_beta = 1 - z^-1``, one state ``u(t-1)``).
      lam: optional move weight of ``N = 0`` ((m,) or (1, m)): adds ``diag(lam^2)`` to ``F0``.

    States ``[x0; xp; xf; u(t-1)]`` (the last block only for ``beta = 1``).
    """
    if beta not in (0, 1) or isinstance(beta, bool):
        raise ValueError(f"beta: expected 0 or 1, got {beta!r}")
    f = lambda M: np.atleast_2d(np.asarray(M, float))
    A0, B0, C0, E0 = (f(M) for M in (mats.A0, mats.B0, mats.C0, mats.E0))
    n0, m = B0.shape
    Ep = f(Pc.Ep)
    re, r, npp = Ep.shape[0], C0.shape[0], np.shape(Pc.Ap)[0]
    Ap = np.asarray(Pc.Ap, float).reshape(npp, npp)
    Bp, Cp = np.asarray(Pc.Bp, float).reshape(npp, r), np.asarray(Pc.Cp, float).reshape(re, npp)
    if Fc is None:
        Fc = ControlWeighting(
            np.zeros((0, 0)), np.zeros((0, m)), np.zeros((m, 0)), np.zeros((m, m))
        )
    nf = np.shape(Fc.Af)[0]
    Af, Bf = np.asarray(Fc.Af, float).reshape(nf, nf), np.asarray(Fc.Bf, float).reshape(nf, m)
    Cf, F0 = np.asarray(Fc.Cf, float).reshape(m, nf), np.asarray(Fc.F0, float).reshape(m, m).copy()
    if lam is not None:
        F0 += np.diag(np.broadcast_to(np.asarray(lam, float).reshape(-1), (m,)) ** 2)
    nb = m * beta
    K = (Ep @ E0).T  # -Y0' (m, re)
    n = n0 + npp + nf + nb
    A, B = np.zeros((n, n)), np.zeros((n, m))
    C, D = np.zeros((m, n)), K @ Ep @ E0 + F0
    i1, i2, i3 = n0, n0 + npp, n0 + npp + nf
    A[:i1, :i1], B[:i1] = A0, B0
    A[i1:i2, :i1], A[i1:i2, i1:i2], B[i1:i2] = Bp @ C0, Ap, Bp @ E0
    A[i2:i3, i2:i3], B[i2:i3] = Af, Bf
    C[:, :i1], C[:, i1:i2], C[:, i2:i3] = K @ Ep @ C0, K @ Cp, Cf
    if beta:  # v = u - u(t-1)
        A[i2:i3, i3:] = -Bf
        B[i3:] = np.eye(m)
        C[:, i3:] = -F0
    return A, B, C, D


def inverse_condition(
    mats: SDMatrices,
    Pc: ErrorWeighting,
    Fc=None,
    *,
    beta: int = 0,
    lam=None,
    tol: float = 1e-10,
    modes: str = "reachable",
) -> InverseCondition:
    """The §6 condition: zeros of ``Fck D_beta + (Ep E0)' Pc W'`` (:func:`gmv_operator`) and
    whether they all lie strictly inside the unit circle, by more than :data:`UNIT_CIRCLE_TOL`
    (the N = 0 closed loop is stable).

    ``modes="reachable"`` (default) takes the zeros of the realisation's part reachable from ``u``:
    a mode no input reaches is a zero of the realisation but never excited in the loop (as
    ``spectral_radius(loop, "reachable")``). The absolute PID form ``Fck = F0 / (1 - z^-1)``
    with ``beta = 1`` has one per input at ``z = 1`` (its integrator duplicates ``u(t-1)``), which
    ``modes="all"`` keeps and counts as unstable."""
    if modes not in ("reachable", "all"):
        raise ValueError(f"modes: expected 'reachable' or 'all', got {modes!r}")
    A, B, C, D = gmv_operator(mats, Pc, Fc, beta, lam)
    if modes == "reachable" and A.shape[0]:
        Q = _reachable_basis(A, B, 1e-9)
        A, B, C = Q.T @ A @ Q, Q.T @ B, C @ Q
    z = transmission_zeros(A, B, C, D, tol=tol)
    radius = float(np.max(np.abs(z))) if z.size else 0.0
    return InverseCondition(z, radius, bool(radius < 1.0 - UNIT_CIRCLE_TOL))


def controller_inverse_condition(
    controller, params, x0=None, u0=None, p=None, modes: str = "reachable"
) -> InverseCondition:
    """:func:`inverse_condition` for an ``N = 0`` NPGMV controller (``make_npgmv(horizon=0)``)
    with ``W1 = I``: its model's matrices at ``(x0, u0, p)`` (default zeros, ``params.theta``),
    its ``Pc``, ``Fc``, ``beta`` and move weight ``lam`` (``modes``: as there). ValueError for ``N > 0`` (use
    :func:`spectral_radius` of :func:`linearise_loop`) or a nonlinear ``W1``."""
    if int(getattr(controller, "horizon", -1)) != 0:
        raise ValueError(
            f"controller: the stable-inverse condition is the N = 0 law's, got horizon "
            f"{getattr(controller, 'horizon', None)!r}; for N > 0 use spectral_radius"
        )
    if not controller.input_subsystem.is_identity:
        raise ValueError("controller: the stable-inverse condition needs W1 = I")
    model = controller.model
    dt = jnp.asarray(params.Rf).dtype
    z = lambda v, k: jnp.zeros(k, dt) if v is None else jnp.asarray(v, dt)
    mats = model.matrices(z(x0, model.n0), z(u0, model.m), z(p, model.n_p), params.theta)
    lam = np.asarray(params.lam, float)[0]
    beta = int(controller.beta)
    return inverse_condition(mats, params.Pc, params.Fc, beta=beta, lam=lam, modes=modes)


# ----------------------------------------------------------------------------------------------
# Monte-Carlo summary
# ----------------------------------------------------------------------------------------------
