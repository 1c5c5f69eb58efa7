"""Cost-weighting maths shared by the tuning layer: stacked weights, per-channel scalings, the
gain basis of a PID error weighting, and the horizon sensitivities that carry the PID-derived
control costing from ``N = 0`` to ``N > 0``.

Weights
-------
:class:`Weights` ``(Pc, Fc, lam)`` is the part of ``NPGMVParams`` a tuner varies; a family is the
same pytree with a leading candidate axis ``C`` on every leaf (``jax.vmap`` over it).
:func:`apply_scales` multiplies it per channel (traceable). :class:`GainBasis` writes a PID error
weighting (and its PID-derived ``F0``) as a linear function of the gains, for gradient refinement.
:func:`pad_weights` / :func:`stack_weights` realise weights of different state dimensions on a
common one (extra states decoupled: zero ``A``, ``B``, ``C`` rows and columns, so every transfer
function is unchanged), so that any candidates stack.

The exact PID-derived map, traced (:func:`pid_gain_map`, :func:`pid_gain_weights`): ``Pc`` and
``F0 = (Ep E0)'`` are linear in the gains, but for ``N > 0`` the row scale ``c`` of the control
costing depends on them (below). The map holds the unit-gain sensitivities ``(Y_P T)_f`` so that
``Y_P(g) T = sum_f (1 (x) diag g_f) (Y_P T)_f``, solves for ``c(g)`` by Newton's method inside the
trace (stopped gradients) and takes one differentiable Newton step at the solution, so its
derivative is the implicit function's ``dc/dg = -J^-1 dr/dg``. It equals
:func:`tuning.pid.pid_start_weights` at every gain (the same function the run builder calls), so
weights refined through it are exactly those that ``weights.error`` (the PID) with ``F0: auto``
rebuilds.

Horizon sensitivities (paper §6.2, eq (91); the PID-derived start for ``N > 0``)
---------------------------------------------------------------------------------
At a frozen operating point the prediction ``E_P = Dt + Y_P ΔU0`` has the block-Toeplitz
sensitivity ``Y_P[i, j] = Y_{i-j}``, the Markov parameters of the error-weighted plant from the
controller output to ``ep``::

    Y_i = - sum_{l=0..i} P_l s_{i-l}                        (i = 0..N)
    P_0 = Ep,  P_l = Cp Ap^(l-1) Bp                          (Pc's Markov parameters)
    s_i = g_i (beta = 0)  or  sum_{l<=i} g_l (beta = 1),   g_0 = E0, g_l = C0 A0^(l-1) B0

(the response of ``y(t+k+i)`` to a unit ``Δu0(t)``: an impulse of ``u0`` for ``beta = 0``, a
step for ``beta = 1``; the delay ``k`` does not enter at a frozen point). With the profile's
connection matrix ``T_u`` the solve is ``(T'(Y'Y + Toeplitz_F)T + Λ²) V = -T'(Y'Dt + f_free)``.

The PID-derived control costing is carried to ``N > 0`` by a per-channel row scale
``Fc -> diag(c) Fc``; two rules (:func:`control_scale`):

*First-move gain* (``method="gain"``, the default). With ``Dt = 1 (x) d`` (the same predicted
weighted error ``d`` at every sample of the horizon, ``f_free = 0``) the first move is
``v = G d`` with::

    G_N(c) = -[(T'Y_P'Y_P T + T' Toeplitz_F(c) T)^-1 T'Y_P' (1 (x) I)]_{first m rows}
    G_0    = -(Y0'Y0 + F0)^-1 Y0' = (I + Ep E0)^-1          (N = 0, F0 = -Y0')

(:func:`first_move_gain`), and ``c`` solves ``diag G_N(c) = diag G_0`` (:func:`gain_scale`):
the ``N > 0`` law answers a steady predicted error with the same first move as the PID acting on
the predicted error. ``c = 1`` at ``N = 0``.

*Hessian diagonal* (``method="hessian"``). The control costing's share of the first move's
equation, the ratio of the diagonal entries of its two Hessian blocks, is kept::

    rho_j(N) = [T' Toeplitz_F T]_jj / [T' Y_P' Y_P T]_jj = tau_j c_j F0_jj / ||y_j||^2
    rho_j(0) = F0_jj / ||Y0 e_j||^2
    c_j      = ||y_j||^2 / (tau_j ||Y0 e_j||^2),    y_j = (Y_P T)[:, j]

with ``tau_j = [T' Toeplitz_F T]_jj / F0_jj`` fixed by the costing's shape (1 for ``beta = 1``,
whose first move is one increment; the first interval's length for a static ``Fc`` and
``beta = 0``) (:func:`hessian_ratio`). For flat sensitivities (``Y_i = Y0``, ``beta = 1``)
``c_j = N + 1``: the old ``"spread"`` rule (``Pc / sqrt(N+1)`` is the same law as ``Fc (N+1)``).

Why the gain rule is the default. At ``N = 0`` the PID-derived costing is large against the error
term (``F0 = (Ep E0)'`` versus ``Y0'Y0 = (Ep E0)'(Ep E0)``, a ratio ``1/(Ep E0) ~ 10`` on the arm):
the law is a signal balance ``Y0' ep + F0 u = 0``, linear in ``F0``, not a quadratic trade-off, so a
quadratic measure such as the Hessian ratio is not what the PID relies on. On the ZOH arm with the
exposed through term ``y_j`` grows like ``(i+1)^2`` and the Hessian rule gives ``c ~ N^5/5``
(5e5 at N = 40): the loop hardly moves (RMS error 83/162 deg on the study's reference against
6.8/7.2 for the PD). The gain rule gives ``c`` = 142/86 there: RMS error 2.3/3.6 deg with a
torque spread of 12/6 N m (``"spread"``, ``c = 41``: 1.7/3.5 deg, 19/8 N m; the PD 50/54 N m). Matching a "gain" needs an assumed shape of ``Dt`` (the first move
depends on the whole predicted free response); a constant one is the simplest, does not depend on
the gains, and is the steady-offset response of the law. Both rules are starting points, not
identities: the ``N > 0`` law is not the PID.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npgmv_jax.model import ControlWeighting, ErrorWeighting
from npgmv_jax.profiles import connection_matrix, validate_profile

__all__ = [
    "GainBasis",
    "HorizonSensitivity",
    "PIDGainMap",
    "Weights",
    "apply_scales",
    "control_scale",
    "error_gain_basis",
    "first_move_gain",
    "gain_scale",
    "gain_weights",
    "hessian_ratio",
    "horizon_sensitivity",
    "pad_weights",
    "pid_gain_basis",
    "pid_gain_map",
    "pid_gain_weights",
    "stack_weights",
    "weighted_plant_markov",
]


class Weights(NamedTuple):
    """The tuned part of ``NPGMVParams``; a family has a leading axis ``C`` on every leaf."""

    Pc: ErrorWeighting  # error weighting
    Fc: ControlWeighting  # control weighting
    lam: Any  # (nv, m) move weights Lambda


# ----------------------------------------------------------------------------------------------
# Scalings (traceable)
# ----------------------------------------------------------------------------------------------


def apply_scales(w, scales: Mapping[str, Any], auto_f0: bool):
    """Weights with per-channel scales applied (traceable; one candidate, no leading axis).

    ``scales["error"]`` (m,) multiplies output row j of ``Pc`` (with ``auto_f0``, i.e. a
    PID-derived ``F0 = (Ep E0)'`` that scales with the gains, also column j of ``F0`` and, for the
    absolute form ``Fc = F0/(1 - z^-1)``, of ``Cf``); ``scales["control"]`` (m,) or () multiplies
    row j of ``Fc`` (``F0`` and ``Cf``); ``scales["lambda"]`` (m,) column j of ``Lambda``. Missing
    keys leave that weighting unchanged. Returns the same type as ``w`` (any ``(Pc, Fc, lam)``
    named tuple).
    """
    Pc, Fc, lam = w
    m = Fc.F0.shape[-1]
    e = scales.get("error")
    if e is not None:
        e = jnp.broadcast_to(jnp.asarray(e, Pc.Ep.dtype), (m,))
        Pc = Pc._replace(Cp=Pc.Cp * e[:, None], Ep=Pc.Ep * e[:, None])
        if auto_f0:
            Cf = Fc.Cf * e[None, :] if Fc.Cf.shape[-1] == m else Fc.Cf  # Cf = F0 (absolute form)
            Fc = Fc._replace(Cf=Cf, F0=Fc.F0 * e[None, :])
    c = scales.get("control")
    if c is not None:
        c = jnp.broadcast_to(jnp.asarray(c, Fc.F0.dtype), (m,))
        Fc = Fc._replace(Cf=Fc.Cf * c[:, None], F0=Fc.F0 * c[:, None])
    lam_s = scales.get("lambda")
    if lam_s is not None:
        lam = lam * jnp.broadcast_to(jnp.asarray(lam_s, lam.dtype), (m,))[None, :]
    return type(w)(Pc, Fc, lam)


class GainBasis(NamedTuple):
    """A PID error weighting (and, with a PID-derived ``F0``, ``F0``) is linear in the gains for
    a fixed structure and filter constant: ``Bp(g) = sum_f Bp_f diag(g_f)``,
    ``Ep(g) = sum_f Ep_f diag(g_f)``, ``F0(g) = sum_f F0_f diag(g_f)`` (``f`` in kp, ki, kd; ``*_f``
    at unit gain f on every channel). With the horizon-sensitivity scaling the row scale ``c``
    depends on the gains' ratios; a basis holds it fixed (``F0_f`` built with the start's ``c``)."""

    Ap: Any  # (np, np)
    Cp: Any  # (m, np)
    Bp: dict  # gain -> (np, m)
    Ep: dict  # gain -> (m, m)
    F0: dict | None  # gain -> (m, m) (PID-derived F0), else None
    absolute: bool  # PID-derived Fc = F0 / (1 - z^-1) (then Cf = F0)


def gain_weights(
    basis: GainBasis, gains: Mapping[str, Any], Fc: ControlWeighting, control_scale=1.0
) -> tuple[ErrorWeighting, ControlWeighting]:
    """``Pc`` (and, with a PID-derived basis, ``Fc`` times ``control_scale``) at per-channel
    ``gains`` ``{"kp": (m,), ...}`` (traceable); ``Fc`` is returned unchanged when
    ``basis.F0 is None``."""
    Bp = sum(basis.Bp[f] * jnp.asarray(gains[f])[None, :] for f in basis.Bp)
    Ep = sum(basis.Ep[f] * jnp.asarray(gains[f])[None, :] for f in basis.Ep)
    Pc = ErrorWeighting(basis.Ap, Bp, basis.Cp, Ep)
    if basis.F0 is not None:
        F0 = sum(basis.F0[f] * jnp.asarray(gains[f])[None, :] for f in basis.F0) * control_scale
        Fc = Fc._replace(F0=F0, Cf=F0 if basis.absolute else Fc.Cf)
    return Pc, Fc


def pid_gain_basis(
    tf,
    *,
    Ts: float,
    E0,
    beta: int,
    form: str | None = None,
    row_scale=None,
    integral: bool = True,
    derivative: bool = True,
    dtype=None,
):
    """:class:`GainBasis` of the PID-derived weights for a fixed filter constant
    ``tf`` (m,) and structure: ``Pc`` and ``F0`` at unit gain of each of kp (ki, kd), so that
    :func:`gain_weights` gives the weights at any gains by linearity. The
    horizon row scale ``row_scale`` (m,) (:func:`tuning.pid.pid_row_scale`, default ones) is held fixed:
    with ``scaling="gain"`` the exact scale depends on the gains' ratios, so the basis is the
    exact weighting only at the gains ``row_scale`` was computed for (a refinement start)."""
    from tuning.pid import PIDGains, pid_weights  # tuning.pid imports this module

    E0 = np.atleast_2d(np.asarray(E0, float))
    m = E0.shape[1]
    tf = np.broadcast_to(np.asarray(tf, float), (m,))
    c = np.ones(m) if row_scale is None else np.asarray(row_scale, float).reshape(m)
    fields = ["kp"] + (["ki"] if integral else []) + (["kd"] if derivative else [])
    Bp, Ep, F0 = {}, {}, {}
    w = None
    for f in fields:
        unit = {g: np.zeros(m) for g in ("kp", "ki", "kd")}
        unit[f] = np.ones(m)
        w = pid_weights(
            PIDGains(unit["kp"], unit["ki"], unit["kd"], tf), Ts=Ts, E0=E0, beta=beta,
            form=form, scaling="none", integral=integral, derivative=derivative, dtype=dtype,
        )  # fmt: skip
        Bp[f], Ep[f] = w.Pc.Bp, w.Pc.Ep
        F0[f] = jnp.asarray(c[:, None], w.Fc.F0.dtype) * w.Fc.F0
    return GainBasis(w.Pc.Ap, w.Pc.Cp, Bp, Ep, F0, w.Fc.Cf.shape[-1] == m)


# ----------------------------------------------------------------------------------------------
# Horizon sensitivities at a frozen point (NumPy, float64)
# ----------------------------------------------------------------------------------------------


class HorizonSensitivity(NamedTuple):
    """Horizon sensitivities of the error-weighted plant at a frozen point (module docstring)."""

    Y: np.ndarray  # (N+1, re, m) Markov blocks Y_0 .. Y_N (Y_P[i, j] = Y_{i-j})
    YT: np.ndarray  # ((N+1) re, nv m) Y_P T_u
    T: np.ndarray  # ((N+1) m, nv m) connection matrix T_u
    beta: int
    profile: tuple  # the validated profile


def _markov(A, B, C, D, count: int) -> np.ndarray:
    """``[D, C B, C A B, ...]`` (count, p, q) of a state space (NumPy)."""
    out = [np.asarray(D, float)]
    G = np.asarray(B, float)
    A, C = np.asarray(A, float), np.asarray(C, float)
    for _ in range(1, count):
        out.append(C @ G if G.size else np.zeros_like(out[0]))
        G = A @ G
    return np.stack(out)


def weighted_plant_markov(mats, Pc: ErrorWeighting, *, beta: int, count: int) -> np.ndarray:
    """``Y_0 .. Y_{count-1}`` (count, re, m): response of ``ep(t+k+i)`` to a unit ``Δu0(t)``
    (impulse of ``u0`` for ``beta = 0``, step for ``beta = 1``) of the frozen plant ``mats``
    (an ``SDMatrices``: ``A0, B0, C0, E0``) weighted by ``Pc`` (module docstring)."""
    if beta not in (0, 1) or isinstance(beta, bool):
        raise ValueError(f"beta: expected 0 or 1, got {beta!r}")
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count < 1:
        raise ValueError(f"count: expected an int >= 1, got {count!r}")
    g = _markov(mats.A0, mats.B0, mats.C0, mats.E0, count)  # (count, r, m)
    s = np.cumsum(g, axis=0) if beta else g
    P = _markov(*(np.asarray(x, float) for x in Pc), count)  # (count, re, r)
    return -np.stack([sum(P[lag] @ s[i - lag] for lag in range(i + 1)) for i in range(count)])


WEIGHT_SHAPES = ("static", "integral", "move")
SCALE_METHODS = ("gain", "hessian")


def horizon_sensitivity(mats, Pc: ErrorWeighting, *, beta: int, horizon: int, profile=None):
    """:class:`HorizonSensitivity` of the frozen model ``mats`` (``SDMatrices`` of the
    controller's model at the operating point, through term exposed where the plant has none)
    weighted by ``Pc`` (e.g. the PID ``K`` or ``(1 - z^-1) K``) for horizon ``N`` and ``profile``
    (None: a move every sample)."""
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
        raise ValueError(f"horizon: expected an int >= 0, got {horizon!r}")
    prof = validate_profile(profile, horizon)
    m = np.shape(mats.B0)[1]
    Y = weighted_plant_markov(mats, Pc, beta=beta, count=horizon + 1)  # (N+1, re, m)
    N1, re = horizon + 1, Y.shape[1]
    YP = np.zeros((N1 * re, N1 * m))
    for i in range(N1):
        for j in range(i + 1):
            YP[i * re : (i + 1) * re, j * m : (j + 1) * m] = Y[i - j]
    T = connection_matrix(prof, m, incremental=bool(beta))
    return HorizonSensitivity(Y, YP @ T, T, int(beta), prof)


def _check_weight(weight: str) -> None:
    if weight not in WEIGHT_SHAPES:
        raise ValueError(f"weight: expected one of {WEIGHT_SHAPES}, got {weight!r}")


def _control_block(hs: HorizonSensitivity, F0: np.ndarray, weight: str) -> np.ndarray:
    """``T' Toeplitz_F T`` (``"static"``, ``"integral"``) or ``Lambda^2`` (``"move"``, with
    ``Lambda^2 = diag(F0)`` on every move), (nv m, nv m), of the control costing ``F0``."""
    m = F0.shape[0]
    if weight == "move":
        nv = hs.T.shape[1] // m
        return np.kron(np.eye(nv), np.diag(np.diag(F0)))
    N1 = hs.Y.shape[0]
    Phi = np.tril(np.ones((N1, N1))) if weight == "integral" else np.eye(N1)
    return hs.T.T @ np.kron(Phi, F0) @ hs.T


def first_move_gain(hs: HorizonSensitivity, F0, *, weight: str = "static") -> np.ndarray:
    """``G`` (m, m): the first move ``v(t) = G d`` of the law with control costing ``F0``
    (row-scaled as given) when the predicted free weighted error is ``d`` at every sample of the
    horizon (``Dt = 1 (x) d``, no free response of ``Fc``):
    ``G = -[(T'Y'YT + T'F T)^-1 T'Y' (1 (x) I)]_{first m rows}``. At ``N = 0`` with the
    PID-derived ``F0 = -Y0'`` it is ``(I + Ep E0)^-1``, the delay-free PID loop's gain."""
    _check_weight(weight)
    F0 = np.asarray(F0, float)
    m = F0.shape[0]
    M = hs.YT.T @ hs.YT + _control_block(hs, F0, weight)
    ones = np.kron(np.ones((hs.Y.shape[0], 1)), np.eye(hs.Y.shape[1]))
    return -np.linalg.solve(M, hs.YT.T @ ones)[:m]


def hessian_ratio(hs: HorizonSensitivity, *, weight: str = "static", tol: float = 1e-12):
    """``c`` (m,) that keeps the first move's Hessian-diagonal ratio
    ``[T'F T]_jj / [T'Y'YT]_jj`` at its N = 0 value ``F0_jj / ||Y0 e_j||^2`` (module docstring):
    ``c_j = ||(Y_P T)[:, j]||^2 / (tau ||Y0 e_j||^2)``."""
    _check_weight(weight)
    m = hs.Y.shape[2]
    n0 = np.sum(hs.Y[0] ** 2, axis=0)
    if not np.all(np.isfinite(n0)) or np.max(n0) == 0 or np.any(n0 <= tol**2 * np.max(n0)):
        raise ValueError(
            f"hessian_ratio: Y0 = -Ep E0 has a zero column ({np.sqrt(n0).tolist()}); "
            "the N = 0 weighting ratio is undefined (expose the through term first)"
        )
    tau = np.diag(_control_block(hs, np.eye(m), weight))[:m]
    return np.sum(hs.YT[:, :m] ** 2, axis=0) / (tau * n0)


def gain_scale(
    hs: HorizonSensitivity,
    F0,
    *,
    weight: str = "static",
    tol: float = 1e-10,
    max_iter: int = 100,
) -> np.ndarray:
    """``c`` (m,) such that the rows ``diag(c) F0`` give the ``N > 0`` law the ``N = 0`` law's
    first-move gain, channel by channel: ``diag G_N(diag(c) F0) = diag G_0(F0)``
    (:func:`first_move_gain`; ``G_0`` of the one-sample problem ``Y0'Y0 + F0``).

    Solved by Newton's method on ``log c`` with a finite-difference Jacobian (the gain falls
    monotonically as ``c`` grows, about like ``c^-0.4`` on the arm), from ``c = N + 1``; step
    clipped to a factor ``e^2``. Raises ``ValueError`` when a gain is not positive or it does not
    converge to ``tol`` (relative), e.g. when even ``c -> 0`` (GPC) gives a smaller gain."""
    _check_weight(weight)
    F0 = np.asarray(F0, float)
    m = F0.shape[0]
    Y0 = hs.Y[0]
    W0 = np.diag(np.diag(F0)) if weight == "move" else F0
    target = np.diag(-np.linalg.solve(Y0.T @ Y0 + W0, Y0.T))
    if np.any(~(target > 0)):
        raise ValueError(f"gain_scale: the N = 0 first-move gains {target.tolist()} are not > 0")

    def resid(logc):
        g = np.diag(first_move_gain(hs, np.exp(logc)[:, None] * F0, weight=weight))
        if np.any(~(g > 0)):
            raise ValueError(f"gain_scale: first-move gains {g.tolist()} are not > 0")
        return np.log(g) - np.log(target)

    logc = np.full(m, np.log(hs.Y.shape[0]))
    r = resid(logc)
    for _ in range(max_iter):
        if np.max(np.abs(r)) < tol:
            return np.exp(logc)
        h = 1e-6
        J = np.stack([(resid(logc + h * e) - r) / h for e in np.eye(m)], axis=1)
        step = np.clip(np.linalg.solve(J, -r), -2.0, 2.0)
        logc = np.clip(logc + step, np.log(1e-12), np.log(1e15))
        r = resid(logc)
    if np.max(np.abs(r)) < tol:
        return np.exp(logc)
    raise ValueError(
        f"gain_scale: no row scale matches the N = 0 first-move gains {target.tolist()} "
        f"(relative mismatch {np.expm1(r).tolist()} at c = {np.exp(logc).tolist()})"
    )


def control_scale(hs: HorizonSensitivity, F0, *, method: str = "gain", weight: str = "static"):
    """The row scale ``c`` (m,) of the PID-derived control costing for ``N > 0``:
    ``method="gain"`` (:func:`gain_scale`) or ``"hessian"`` (:func:`hessian_ratio`)."""
    if method not in SCALE_METHODS:
        raise ValueError(f"method: expected one of {SCALE_METHODS}, got {method!r}")
    if method == "gain":
        return gain_scale(hs, F0, weight=weight)
    return hessian_ratio(hs, weight=weight)


# ----------------------------------------------------------------------------------------------
# Padding and stacking
# ----------------------------------------------------------------------------------------------


def _pad_ss(A, B, C, n: int):
    """``(A, B, C)`` of a state space padded to ``n`` states (decoupled zero states)."""
    k = A.shape[-1]
    if n < k:
        raise ValueError(f"n: expected at least the {k} states of the weighting, got {n}")
    if n == k:
        return A, B, C
    A2 = jnp.zeros((n, n), A.dtype).at[:k, :k].set(A)
    B2 = jnp.zeros((n, B.shape[-1]), B.dtype).at[:k].set(B)
    C2 = jnp.zeros((C.shape[0], n), C.dtype).at[:, :k].set(C)
    return A2, B2, C2


def pad_weights(w, n_p: int, n_f: int):
    """``w`` (one candidate, no leading axis) with ``Pc`` on ``n_p`` states and ``Fc`` on ``n_f``.

    The extra states have zero dynamics, input and output (``A``, ``B``, ``C`` padded with zeros):
    they stay at zero and every transfer function is unchanged. Returns the type of ``w``."""
    Pc, Fc, lam = w
    Ap, Bp, Cp = _pad_ss(jnp.asarray(Pc.Ap), jnp.asarray(Pc.Bp), jnp.asarray(Pc.Cp), n_p)
    Af, Bf, Cf = _pad_ss(jnp.asarray(Fc.Af), jnp.asarray(Fc.Bf), jnp.asarray(Fc.Cf), n_f)
    return type(w)(
        ErrorWeighting(Ap, Bp, Cp, jnp.asarray(Pc.Ep)),
        ControlWeighting(Af, Bf, Cf, jnp.asarray(Fc.F0)),
        jnp.asarray(lam),
    )


def weight_sizes(w) -> tuple[int, int]:
    """``(n_p, n_f)``: the state dimensions of ``Pc`` and ``Fc`` of one candidate."""
    return int(np.shape(w[0].Ap)[-1]), int(np.shape(w[1].Af)[-1])


def stack_weights(ws: Sequence, sizes: tuple[int, int] | None = None) -> Weights:
    """Stack candidates (each a ``(Pc, Fc, lam)`` tuple) into one :class:`Weights` with a leading
    axis, padded (:func:`pad_weights`) to the largest state dimensions (or ``sizes``)."""
    if not ws:
        raise ValueError("ws: expected at least one candidate, got none")
    n_p, n_f = sizes or tuple(max(s) for s in zip(*(weight_sizes(w) for w in ws), strict=True))
    padded = [Weights(*pad_weights(w, n_p, n_f)) for w in ws]
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *padded)


# ----------------------------------------------------------------------------------------------
# Gain bases and the exact PID-derived map (traced)
# ----------------------------------------------------------------------------------------------


def error_gain_basis(
    tf, *, Ts: float, form: str = "absolute", integral=True, derivative=True, dtype=None
) -> GainBasis:
    """:class:`GainBasis` of the PID error weighting alone (``Pc = K`` or ``(1 - z^-1) K``,
    :func:`tuning.pid.pid_error_weighting`) for a fixed filter constant ``tf`` (m,): ``F0`` is
    ``None``, the control weighting is not a function of the gains (an explicit ``F0``)."""
    from tuning.pid import PIDGains, pid_error_weighting

    tf = np.atleast_1d(np.asarray(tf, float))
    m = tf.shape[0]
    fields = ["kp"] + (["ki"] if integral else []) + (["kd"] if derivative else [])
    Bp, Ep, Pc = {}, {}, None
    for f in fields:
        unit = {g: np.zeros(m) for g in ("kp", "ki", "kd")}
        unit[f] = np.ones(m)
        g = PIDGains(unit["kp"], unit["ki"], unit["kd"], tf)
        Pc = pid_error_weighting(
            g, Ts, form=form, integral=integral, derivative=derivative, dtype=dtype
        )
        Bp[f], Ep[f] = Pc.Bp, Pc.Ep
    return GainBasis(Pc.Ap, Pc.Cp, Bp, Ep, None, False)


class PIDGainMap(NamedTuple):
    """The exact PID-derived weights as a traceable function of the gains (module docstring)."""

    basis: GainBasis  # Pc and the unscaled F0 = (Ep E0)' at unit gains (c = 1)
    YT: dict  # gain -> ((N+1) m, nv m) Y_P T at unit gain (empty unless scaling gain/hessian)
    T: Any  # ((N+1) m, nv m) connection matrix (None unless scaling gain/hessian)
    weight: str  # "static" | "integral": the shape of the control costing over the horizon
    scaling: str  # "gain" | "hessian" | "spread" | "none"
    n1: int  # N + 1
    tau: Any  # (m,) Hessian shape factors (scaling "hessian")
    c0: Any  # (m,) start of Newton's method for c (scaling "gain")
    pc_scale: float  # 1/sqrt(N+1) for "spread", else 1


def pid_gain_map(
    mats,
    tf,
    *,
    Ts: float,
    beta: int,
    form: str | None = None,
    horizon: int = 0,
    profile=None,
    scaling: str = "gain",
    integral: bool = True,
    derivative: bool = True,
    c0=None,
    dtype=None,
) -> PIDGainMap:
    """:class:`PIDGainMap` of :func:`tuning.pid.pid_start_weights` for the frozen model ``mats``
    (``SDMatrices`` at the operating point, through term exposed), filter constants ``tf`` (m,),
    and the controller's ``beta``, ``horizon``, ``profile``; ``scaling`` as ``pid_start_weights``.
    ``c0`` (m,): where Newton's method for the row scale starts (e.g. the start's
    :func:`tuning.pid.pid_row_scale`; default ``N + 1``)."""
    if scaling not in ("gain", "hessian", "spread", "none"):
        raise ValueError(f"scaling: expected gain, hessian, spread or none, got {scaling!r}")
    basis = pid_gain_basis(
        tf, Ts=Ts, E0=mats.E0, beta=beta, form=form, integral=integral,
        derivative=derivative, dtype=dtype,
    )  # fmt: skip
    m = np.shape(mats.E0)[1]
    weight = "integral" if basis.absolute else "static"
    YT, T, tau = {}, None, None
    if horizon > 0 and scaling in ("gain", "hessian"):
        for f in basis.Bp:
            Pc_f = ErrorWeighting(*(np.asarray(x, float) for x in (
                basis.Ap, basis.Bp[f], basis.Cp, basis.Ep[f])))  # fmt: skip
            hs = horizon_sensitivity(mats, Pc_f, beta=beta, horizon=horizon, profile=profile)
            YT[f], T = jnp.asarray(hs.YT, dtype), jnp.asarray(hs.T, dtype)
        tau = jnp.asarray(np.diag(_control_block(hs, np.eye(m), weight))[:m], dtype)
    c0 = np.full(m, horizon + 1.0) if c0 is None else np.broadcast_to(np.asarray(c0, float), (m,))
    s = 1.0 / np.sqrt(horizon + 1.0) if (scaling == "spread" and horizon > 0) else 1.0
    return PIDGainMap(basis, YT, T, weight, scaling, horizon + 1, tau, jnp.asarray(c0, dtype), s)


def _first_move_diag(YT, T, F, weight: str, n1: int, m: int):
    """``diag G_N`` (m,) of :func:`first_move_gain` (traceable)."""
    Phi = jnp.tril(jnp.ones((n1, n1), F.dtype)) if weight == "integral" else jnp.eye(n1)
    M = YT.T @ YT + T.T @ jnp.kron(Phi, F) @ T
    ones = jnp.kron(jnp.ones((n1, 1), F.dtype), jnp.eye(m, dtype=F.dtype))
    return jnp.diagonal(-jnp.linalg.solve(M, YT.T @ ones)[:m])


def _gain_row_scale(gm: PIDGainMap, YT, F0, iters: int = 30):
    """``c`` (m,) with ``diag G_N(diag(c) F0) = diag G_0(F0)``: Newton on ``log c`` under
    stopped gradients, then one differentiable step (the implicit-function derivative)."""
    m = F0.shape[0]
    Y0 = -F0.T
    target = jnp.diagonal(-jnp.linalg.solve(Y0.T @ Y0 + F0, Y0.T))

    def resid(logc, YT, F0, target):
        g = _first_move_diag(YT, gm.T, jnp.exp(logc)[:, None] * F0, gm.weight, gm.n1, m)
        return jnp.log(g) - jnp.log(target)

    sg = jax.lax.stop_gradient
    args = (sg(YT), sg(F0), sg(target))

    def step(_, logc):
        r = resid(logc, *args)
        J = jax.jacfwd(resid)(logc, *args)
        return jnp.clip(logc + jnp.clip(jnp.linalg.solve(J, -r), -2.0, 2.0), -27.6, 34.5)

    logc = jax.lax.fori_loop(0, iters, step, jnp.log(gm.c0.astype(F0.dtype)))
    J = jax.jacfwd(resid)(logc, *args)
    return jnp.exp(logc - jnp.linalg.solve(J, resid(logc, YT, F0, target)))


def pid_gain_weights(gm: PIDGainMap, gains: Mapping[str, Any], control_scale=1.0):
    """``(Pc, Fc)`` of :func:`tuning.pid.pid_start_weights` at per-channel ``gains``
    ``{"kp": (m,), ...}`` (traceable), ``Fc`` times ``control_scale``. A gain <= 0 where the
    first-move gains need positive values gives non-finite weights (no exception)."""
    b = gm.basis
    g = {f: jnp.asarray(gains[f]) for f in b.Bp}
    Bp = sum(b.Bp[f] * g[f][None, :] for f in b.Bp)
    Ep = sum(b.Ep[f] * g[f][None, :] for f in b.Ep)
    F0 = sum(b.F0[f] * g[f][None, :] for f in b.F0)
    Pc = ErrorWeighting(b.Ap, Bp, b.Cp * gm.pc_scale, Ep * gm.pc_scale)
    m = F0.shape[0]
    if gm.YT:
        YT = sum(jnp.tile(g[f], gm.n1)[:, None] * gm.YT[f] for f in gm.YT)
        if gm.scaling == "gain":
            c = _gain_row_scale(gm, YT, F0)
        else:
            n0 = jnp.sum(F0**2, axis=1)  # ||Y0 e_j||^2, Y0 = -F0'
            c = jnp.sum(YT[:, :m] ** 2, axis=0) / (gm.tau * n0)
        F0 = c[:, None] * F0
    F0 = F0 * control_scale
    if b.absolute:
        eye = jnp.eye(m, dtype=F0.dtype)
        Fc = ControlWeighting(eye, eye, F0, F0)
    else:
        dt = F0.dtype
        Fc = ControlWeighting(
            jnp.zeros((0, 0), dt), jnp.zeros((0, m), dt), jnp.zeros((m, 0), dt), F0
        )
    return Pc, Fc
