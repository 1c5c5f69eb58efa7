"""Model layer (docs/algorithm.md §2): state-dependent plant, disturbance model, weightings, augmented system.

Notation (fixed once for the package, the paper's symbols):

- ``x0`` plant state (n0), ``u0`` output of the input subsystem ``W1`` (m), ``k`` transport delay;
- ``y`` controlled output (r), ``ym`` measured output (rm), ``zm = ym + vm`` observation;
- ``xd`` LTI output-disturbance state (nd), ``xp`` error-weighting state (np), ``xi`` integrator (m or 0);
- ``Pc`` error weighting on ``e = r - y`` giving ``ep`` (re), ``Fc`` control weighting on ``v``;
- ``beta = 0``: absolute control, ``beta = 1``: incremental control (``Δu0`` enters the model).

The augmented state is ordered ``x = [x0; xd; xp; xi]`` (the paper orders ``[x0; xd; xi; xp]``; the
order is a convention). With ``beta = 0`` the integrator state is dropped (``ni = 0``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

PyTree = Any


class SDMatrices(NamedTuple):
    """State-dependent plant matrices, evaluated at ``(x0, u0(t-k), p, theta)`` (eqs (1)-(3))."""

    A0: Any  # (n0, n0)
    B0: Any  # (n0, m)
    C0: Any  # (r, n0)
    E0: Any  # (r, m)   through term of the controlled output
    C0m: Any  # (rm, n0)
    E0m: Any  # (rm, m)  through term of the measured output
    D0: Any  # (n0, nw0) process-noise input


@dataclass(frozen=True)
class StateDependentModel:
    """A state-dependent (LPV) output subsystem ``W0k`` (docs/algorithm.md §2, eqs (1)-(3)).

    Attributes:
      n0, m, r, rm, nw0: sizes of ``x0``, ``u0``, ``y``, ``ym`` and of the process noise ``zeta0``.
      matrices: pure JAX function ``(x0 (n0,), u0_delayed (m,), p (n_p,), theta) -> SDMatrices``.
      n_p: number of known scheduling variables ``p``.
      name: label for reports.
    """

    n0: int
    m: int
    r: int
    rm: int
    nw0: int
    matrices: Callable[..., SDMatrices]
    n_p: int = 0
    name: str = ""

    def __post_init__(self):
        for fname in ("n0", "m", "r", "rm", "nw0", "n_p"):
            val = getattr(self, fname)
            lo = 0 if fname in ("nw0", "n_p") else 1
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
                raise ValueError(f"model.{fname}: expected int >= {lo}, got {val!r}")
        if not callable(self.matrices):
            raise ValueError(f"model.matrices: expected a callable, got {self.matrices!r}")


class Disturbance(NamedTuple):
    """LTI output-disturbance model ``xd(t+1) = Ad xd + Dd w``, ``y += Cd xd``, ``ym += Cdm xd``."""

    Ad: Any  # (nd, nd)
    Dd: Any  # (nd, nw)
    Cd: Any  # (r, nd)
    Cdm: Any  # (rm, nd)


class ErrorWeighting(NamedTuple):
    """Error weighting ``Pc`` (eqs (8),(9)): ``xp+ = Ap xp + Bp e``, ``ep = Cp xp + Ep e``."""

    Ap: Any  # (np, np)
    Bp: Any  # (np, r)
    Cp: Any  # (re, np)
    Ep: Any  # (re, r)


class ControlWeighting(NamedTuple):
    """Linear dynamic control weighting ``Fc(z^-1) = F0 + F1(z^-1)`` on the controller output ``v``.

    ``f(t) = Cf xf(t) + F0 v(t)``, ``xf(t+1) = Af xf(t) + Bf v(t)`` (so ``F1`` has at least one delay).
    """

    Af: Any  # (nf, nf)
    Bf: Any  # (nf, m)
    Cf: Any  # (m, nf)
    F0: Any  # (m, m)


@dataclass(frozen=True)
class InputSubsystem:
    """Nonlinear input subsystem ``W1`` (a stateful operator ``u -> u0``), docs/algorithm.md §2.

    Attributes:
      init: ``theta -> s_w`` initial internal state (any pytree; may be empty ``()``).
      apply: ``(theta, s_w, u (m,)) -> (u0 (m,), s_w_next)``; pure, differentiable in ``u``.
      name: label.
    """

    init: Callable[[PyTree], PyTree]
    apply: Callable[[PyTree, PyTree, Any], tuple[Any, PyTree]]
    name: str = "W1"
    is_identity: bool = field(default=False)


def identity_input() -> InputSubsystem:
    """``W1 = I``."""
    return InputSubsystem(
        init=lambda theta: (), apply=lambda theta, s, u: (u, s), name="I", is_identity=True
    )


# ----------------------------------------------------------------------------------------------
# Weighting filters from transfer functions
# ----------------------------------------------------------------------------------------------


def tf_to_ss(num, den, order: int | None = None):
    """Observable canonical state space of a SISO ``H(z^-1) = num(z^-1) / den(z^-1)``.

    Args:
      num: coefficients ``[b0, b1, ..., bq]`` of ``b0 + b1 z^-1 + ...``.
      den: coefficients ``[1, a1, ..., aq]`` (``den[0]`` must be non-zero; it is normalised).

    Returns:
      ``(A (q,q), B (q,1), C (1,q), D (1,1))`` NumPy arrays with ``x+ = A x + B e``,
      ``y = C x + D e``. ``q = max(len(num), len(den)) - 1`` (after trimming trailing zeros), or
      exactly ``order`` states when given (zero-padded; used for fixed-size families).
    """
    num = np.atleast_1d(np.asarray(num, dtype=float))
    den = np.atleast_1d(np.asarray(den, dtype=float))
    if den.size == 0 or den[0] == 0.0:
        raise ValueError(f"den: expected a leading coefficient != 0, got {den.tolist()!r}")
    if not (np.all(np.isfinite(num)) and np.all(np.isfinite(den))):
        raise ValueError(
            f"num/den: expected finite coefficients, got {num.tolist()}/{den.tolist()}"
        )
    num, den = num / den[0], den / den[0]
    q = max(num.size, den.size) - 1
    b = np.zeros(q + 1)
    a = np.zeros(q + 1)
    b[: num.size] = num
    a[: den.size] = den
    if order is not None:  # a fixed state count (sizes independent of the values: families)
        if order < q:
            raise ValueError(f"order: expected >= {q} (the transfer function's order), got {order}")
        q = int(order)
        b = np.pad(b, (0, q + 1 - b.size))
        a = np.pad(a, (0, q + 1 - a.size))
    else:  # trim common trailing zeros (no effect on the transfer function)
        while q > 0 and b[q] == 0.0 and a[q] == 0.0:
            q -= 1
        b, a = b[: q + 1], a[: q + 1]
    A = np.zeros((q, q))
    if q:
        A[:, 0] = -a[1:]
        A[: q - 1, 1:] += np.eye(q - 1)
    B = (b[1:] - a[1:] * b[0]).reshape(q, 1)
    C = np.zeros((1, q))
    if q:
        C[0, 0] = 1.0
    D = np.array([[b[0]]])
    return A, B, C, D


def _block_diag(mats):
    rows = sum(M.shape[0] for M in mats)
    cols = sum(M.shape[1] for M in mats)
    out = np.zeros((rows, cols))
    i = j = 0
    for M in mats:
        out[i : i + M.shape[0], j : j + M.shape[1]] = M
        i += M.shape[0]
        j += M.shape[1]
    return out


def diagonal_tf_ss(nums, dens, channels: int, field: str = "weighting"):
    """Block-diagonal state space of ``channels`` SISO transfer functions (one per channel).

    ``nums``/``dens`` are lists of coefficient lists (or a single list used for every channel).
    Returns NumPy ``(A, B, C, D)`` with ``D`` of shape (channels, channels).
    """

    def per_channel(x, name):
        x = list(x)
        if x and np.ndim(x[0]) == 0:
            return [x] * channels
        if len(x) != channels:
            raise ValueError(f"{field}.{name}: expected {channels} coefficient lists, got {len(x)}")
        return x

    nums, dens = per_channel(nums, "num"), per_channel(dens, "den")
    parts = [tf_to_ss(n, d) for n, d in zip(nums, dens, strict=True)]
    return tuple(_block_diag([p[i] for p in parts]) for i in range(4))


def error_weighting_tf(nums, dens, r: int, dtype=None) -> ErrorWeighting:
    """Diagonal error weighting ``Pc`` from per-channel transfer functions in ``z^-1``."""
    A, B, C, D = diagonal_tf_ss(nums, dens, r, "Pc")
    return ErrorWeighting(*(jnp.asarray(M, dtype) for M in (A, B, C, D)))


def error_weighting_static(Ep, r: int | None = None, dtype=None) -> ErrorWeighting:
    """Static error weighting ``ep = Ep e`` (no state).

    Args:
      Ep: (re, r) matrix, or a scalar / (r,) vector made diagonal, like
        :func:`control_weighting_static` (a scalar without ``r`` gives a (1, 1) weighting).
      r: number of controlled outputs: the size of the diagonal made from a scalar ``Ep``;
        checked against a vector's length or a matrix's columns.
      dtype: float dtype (default: JAX's default float). For backward compatibility a dtype
        given as the second positional argument (``error_weighting_static(Ep, jnp.float32)``)
        is accepted.

    Returns:
      :class:`ErrorWeighting` with ``np = 0``, ``Ep`` of shape (re, r).
    """
    if r is not None and (isinstance(r, bool) or not isinstance(r, (int, np.integer))):
        if dtype is not None:
            raise ValueError(f"r: expected an int >= 1 or None, got {r!r}")
        r, dtype = None, r  # the old positional signature error_weighting_static(Ep, dtype)
    if r is not None and r < 1:
        raise ValueError(f"r: expected an int >= 1 or None, got {r!r}")
    Ep = jnp.asarray(Ep, dtype)
    if Ep.ndim == 0:  # without r: a (1, 1) weighting, as before r existed
        Ep = jnp.eye(1 if r is None else r, dtype=Ep.dtype) * Ep
    elif Ep.ndim == 1:
        if r is not None and Ep.shape[0] != r:
            raise ValueError(f"Ep: expected {r} diagonal entries for r = {r}, got {Ep.shape[0]}")
        Ep = jnp.diag(Ep)
    elif Ep.ndim != 2:
        raise ValueError(f"Ep: expected a scalar, a vector or a matrix, got shape {Ep.shape}")
    elif r is not None and Ep.shape[1] != r:
        raise ValueError(f"Ep: expected {r} columns for r = {r}, got shape {Ep.shape}")
    re, r = Ep.shape
    return ErrorWeighting(
        jnp.zeros((0, 0), dtype), jnp.zeros((0, r), dtype), jnp.zeros((re, 0), dtype), Ep
    )


def pid_tf(kp: float, ki: float, kd: float, Ts: float, tf: float = 0.0):
    """Discrete PID ``K(z^-1) = kp + ki Ts/(1 - z^-1) + kd (1 - z^-1)/(Ts + tf (1 - z^-1))``.

    With ``tf = 0`` the derivative is the plain backward difference ``kd (1 - z^-1)/Ts``; with
    ``tf > 0`` it is filtered (the backward-Euler discretisation of ``kd s/(tf s + 1)``).
    Returns ``(num, den)`` coefficient lists in ``z^-1``.
    """
    if Ts <= 0:
        raise ValueError(f"Ts: expected float > 0, got {Ts!r}")
    if tf < 0:
        raise ValueError(f"tf: expected float >= 0, got {tf!r}")
    # K = [kp (1-z)(c) + ki Ts c + kd (1-z)^2] / [(1-z) c],  c = (Ts + tf) - tf z  (z := z^-1)
    c = np.array([Ts + tf, -tf])
    one_m = np.array([1.0, -1.0])
    num = kp * np.polymul(one_m, c) + np.pad(ki * Ts * c, (0, 1)) + kd * np.polymul(one_m, one_m)
    den = np.polymul(one_m, c)
    return num.tolist(), den.tolist()


def control_weighting_tf(nums, dens, m: int, dtype=None) -> ControlWeighting:
    """Diagonal control weighting ``Fc = F0 + F1(z^-1)`` from per-channel transfer functions."""
    A, B, C, D = diagonal_tf_ss(nums, dens, m, "Fc")
    return ControlWeighting(*(jnp.asarray(M, dtype) for M in (A, B, C, D)))


def control_weighting_static(F0, m: int | None = None, dtype=None) -> ControlWeighting:
    """Constant control weighting ``Fc = F0``: (m, m), or a scalar/vector made diagonal (needs m)."""
    F0 = jnp.asarray(F0, dtype)
    if F0.ndim < 2:
        if m is None:
            raise ValueError("m: needed when F0 is a scalar or a vector")
        F0 = jnp.diag(jnp.broadcast_to(F0, (m,)))
    m = F0.shape[0]
    return ControlWeighting(
        jnp.zeros((0, 0), dtype), jnp.zeros((0, m), dtype), jnp.zeros((m, 0), dtype), F0
    )


def no_disturbance(r: int, rm: int, dtype=None) -> Disturbance:
    """An empty disturbance model (nd = 0)."""
    return Disturbance(
        jnp.zeros((0, 0), dtype),
        jnp.zeros((0, 0), dtype),
        jnp.zeros((r, 0), dtype),
        jnp.zeros((rm, 0), dtype),
    )


# ----------------------------------------------------------------------------------------------
# Augmented system (docs/algorithm.md §2, eqs (12)-(21))
# ----------------------------------------------------------------------------------------------


class AugMatrices(NamedTuple):
    """Augmented-system matrices for ``x = [x0; xd; xp; xi]`` and input ``Δu0(t-k)``."""

    A: Any  # (n, n)
    B: Any  # (n, m)
    D: Any  # (n, nw0 + nw)
    C: Any  # (r, n)
    E: Any  # (r, m)
    Cm: Any  # (rm, n)
    Em: Any  # (rm, m)
    Cpa: Any  # (re, n)
    Epa: Any  # (re, m)
    Bp: Any  # (np, r)   kept for the deterministic terms
    Ep: Any  # (re, r)


def _z(dtype, *shape):
    return jnp.zeros(shape, dtype)


def augment(
    mats: SDMatrices, dist: Disturbance, Pc: ErrorWeighting, beta: int, D0_scale=None
) -> AugMatrices:
    """Build the augmented matrices of docs/algorithm.md §2 from the pieces.

    Args:
      mats: plant matrices at the current operating point.
      dist: LTI disturbance model (nd may be 0).
      Pc: error weighting (np may be 0).
      beta: 0 (absolute) or 1 (incremental; adds the integrator state xi of size m).
      D0_scale: optional (nw0,) scaling of the columns of ``D0`` (process-noise std).
    """
    A0, B0, C0, E0, C0m, E0m, D0 = mats
    Ad, Dd, Cd, Cdm = dist
    Ap, Bp, Cp, Ep = Pc
    dt = A0.dtype
    n0, m = B0.shape
    nd, nw = Dd.shape
    npp = Ap.shape[0]
    ni = m if beta else 0
    r = C0.shape[0]
    if D0_scale is not None:
        D0 = D0 * D0_scale[None, :]
    nw0 = D0.shape[1]
    cat = jnp.concatenate
    rows = [
        cat([A0, _z(dt, n0, nd), _z(dt, n0, npp), B0 if ni else _z(dt, n0, 0)], axis=1),
        cat([_z(dt, nd, n0), Ad, _z(dt, nd, npp), _z(dt, nd, ni)], axis=1),
        cat([-Bp @ C0, -Bp @ Cd, Ap, -Bp @ E0 if ni else _z(dt, npp, 0)], axis=1),
    ]
    if ni:
        rows.append(cat([_z(dt, m, n0 + nd + npp), jnp.eye(m, dtype=dt)], axis=1))
    A = cat(rows, axis=0)
    B = cat([B0, _z(dt, nd, m), -Bp @ E0] + ([jnp.eye(m, dtype=dt)] if ni else []), axis=0)
    D = cat(
        [
            cat([D0, _z(dt, n0, nw)], axis=1),
            cat([_z(dt, nd, nw0), Dd], axis=1),
            _z(dt, npp + ni, nw0 + nw),
        ],
        axis=0,
    )
    xi_cols = (lambda M: M) if ni else (lambda M: _z(dt, M.shape[0], 0))
    C = cat([C0, Cd, _z(dt, r, npp), xi_cols(E0)], axis=1)
    Cm = cat([C0m, Cdm, _z(dt, C0m.shape[0], npp), xi_cols(E0m)], axis=1)
    Cpa = cat([-Ep @ C0, -Ep @ Cd, Cp, xi_cols(-Ep @ E0)], axis=1)
    return AugMatrices(A, B, D, C, E0, Cm, E0m, Cpa, -Ep @ E0, Bp, Ep)


def aug_offsets(aug: AugMatrices, n0: int, nd: int, ni: int, r_t, d_t, d0_t):
    """Deterministic terms at one time: ``dx = [d0; 0; Bp (r - d); 0]`` (n,), ``dp = Ep (r - d)``."""
    e = r_t - d_t
    dt = aug.A.dtype
    dx = jnp.concatenate([d0_t, _z(dt, nd), aug.Bp @ e, _z(dt, ni)])
    return dx, aug.Ep @ e
