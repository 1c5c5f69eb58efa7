"""Stability screens of PID controllers on a plant's frozen linearisation (paper §6.2).

§6.2: if a PID stabilises the delay-free plant, the PID-derived NPGMV weights (:mod:`tuning.pid`)
give a stable NPGMV loop on the nominal model (at N = 0 the NPGMV *is* that PID acting on the
k-step-ahead prediction, a Smith predictor). So a family of candidate PIDs is first screened on
the plant's frozen linearisation and the unstabilising ones are dropped.

The loop (per candidate, zero reference, at one operating point)::

    x(t+1) = A x(t) + B u(t - d),    y(t) = C x(t) + E u(t - d)          (frozen plant)
    xk(t+1) = Ak xk(t) + Bk e(t),    u(t) = Ck xk(t) + Dk e(t),   e = -y    (the PID, per channel)

with the PID ``K(z^-1) = kp + ki Ts/(1 - z^-1) + kd (1 - z^-1)/(Ts + tf (1 - z^-1))`` of
:func:`npgmv_jax.model.pid_tf` (the baseline :func:`npgmv_jax.baselines.make_pid` implements the
same recursion) realised minimally per channel (:func:`pid_state_space`), and ``d`` samples of
input delay held in a delay line. For ``d = 0`` with a through term the algebraic loop is solved:
``u = (I + Dk E)^-1 (Ck xk - Dk C x)`` (ill-posed when ``det(I + Dk E) = 0``). The closed-loop
state ``z = [x; xk; u(t-d) .. u(t-1)]`` has the matrix :func:`pid_loop_matrix`; the loop is stable
iff its spectral radius is < 1.

Two screens:

- :func:`screen_delay_free` (§6.2): the model the NPGMV uses (through term exposed,
  :func:`npgmv_jax.transforms.expose_through_term`), ``d = 0``, at the nominal point. This is the
  loop the N = 0 PID-derived NPGMV reproduces exactly.
- :func:`screen_strict`: what the §6.2 screen leaves out and the nonlinear loop has: the loop
  delay (``d`` = the NPGMV's delay ``k``: for the exposed model that is the plant's own delay plus
  the relative degree, i.e. the PID as the baseline runs it), every operating point in
  ``points`` (the frozen matrices move with the state: on the arm ``H(q2)``), and a damping floor
  (the least damped pole's ``zeta = -ln|z| / |ln z| >= zeta_min``) so that a barely damped loop,
  which noise and the neglected nonlinearity push over, counts as unstable (a floor on the
  spectral radius would instead reject slow, well damped poles near 1). With ``rate_limit``
  (per sample) it adds a describing-function test of the actuator rate limiter (below).

Rate limit (describing function). A rate limiter ``|u(t) - u(t-1)| <= delta`` driven by
``a sin(w t)`` passes it unchanged when ``2 a sin(w/2) <= delta``; beyond, its output is a ramp
at the limit, approximately a triangle wave lagging the input. With
``rho = delta / (2 a sin(w/2))`` (< 1) the describing function of the fully rate-limited
(triangular) regime, ``rho <= 1/sqrt(1 + pi^2/4) ~ 0.537``, is
``N(rho) = (4 rho / pi) exp(-j arccos(pi rho / 2))``; between that and 1 the output alternates
between following the input and ramping, and ``N`` is its first harmonic computed from the
switching angles (:func:`rate_limit_describing_function`). A self-sustained oscillation (the onset of
divergence) is predicted where ``det(I + N L(e^jw)) = 0`` with ``L`` the loop transfer at the
actuator (``L = K G z^-d``), the same ``N`` on every channel: an eigenvalue ``lambda_i(w)`` of
``L(e^jw)`` on the locus ``-1/N(rho)``. :func:`rate_limit_oscillation` finds the intersection
with the smallest amplitude ``a* = delta / (2 rho sin(w/2))``, the boundary of the region in
which the rate-limited loop still returns to rest: a command swing larger than ``a*`` grows. The
strict screen rejects a PID whose ``a*`` is below ``amplitude_factor`` times the peak command
``max_t |u(t)|`` of the linear frozen loop driven by the scenario's reference
(:func:`reference_command_peak`), the swing the scenario asks for. The describing function is an
approximation (one harmonic, the same ``N`` on every channel), hence the calibrated factor.

All functions are NumPy (float64) on concrete matrices; screening a family loops over its
candidates (small eigenvalue problems).
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import numpy as np

__all__ = [
    "ScreenResult",
    "hit_rate",
    "loop_damping",
    "pid_loop_matrix",
    "pid_state_space",
    "rate_limit_describing_function",
    "reference_command_peak",
    "rate_limit_oscillation",
    "screen_delay_free",
    "screen_strict",
]


class ScreenResult(NamedTuple):
    """Per-candidate screen of a PID family (C candidates, P operating points)."""

    keep: np.ndarray  # (C,) bool: passed
    rho: np.ndarray  # (C,) worst spectral radius over the points (inf: ill-posed loop)
    rho_points: np.ndarray  # (C, P) spectral radius at each operating point
    reason: list  # (C,) "" when kept, else why it was dropped
    zeta: Any = None  # (C,) smallest pole damping ratio over the points (strict screen)
    rate_amplitude: Any = None  # (C,) smallest rate-limit oscillation amplitude a* (inf: none)
    command_peak: Any = None  # (C,) peak |u| of the linear loop under the reference


def hit_rate(keep, bounded) -> dict:
    """Confusion counts of a screen against simulation: ``keep`` (C,) screened stable,
    ``bounded`` (C,) the nonlinear loop stayed bounded. ``hit_rate`` = fraction of agreements,
    ``precision`` = bounded fraction of the kept, ``recall`` = kept fraction of the bounded."""
    k, b = np.asarray(keep, bool), np.asarray(bounded, bool)
    tp, fp = int(np.sum(k & b)), int(np.sum(k & ~b))
    fn, tn = int(np.sum(~k & b)), int(np.sum(~k & ~b))
    n = max(k.size, 1)
    return {
        "kept_bounded": tp,
        "kept_diverged": fp,
        "dropped_bounded": fn,
        "dropped_diverged": tn,
        "hit_rate": (tp + tn) / n,
        "precision": tp / max(tp + fp, 1),
        "recall": tp / max(tp + fn, 1),
    }


# ----------------------------------------------------------------------------------------------
# The PID and the loop
# ----------------------------------------------------------------------------------------------


def _gain_rows(gains, m: int) -> list[tuple[float, float, float, float]]:
    vals = [np.broadcast_to(np.asarray(getattr(gains, f), float), (m,)) for f in gains._fields]
    return list(zip(*vals, strict=True))


def _channel_ss(kp: float, ki: float, kd: float, tf: float, Ts: float):
    """Minimal parallel realisation of one channel's PID: ``kp``; the integrator
    ``ki Ts/(1 - z^-1)`` (state ``s+ = s + ki Ts e``, out ``s + ki Ts e``) when ``ki != 0``; the
    filtered difference ``g (1 - z^-1)/(1 - a z^-1)``, ``g = kd/(Ts + tf)``, ``a = tf/(Ts + tf)``
    (state ``s+ = a s + e``, out ``g ((a - 1) s + e)``) when ``kd != 0``."""
    A, B, C = [], [], []
    D = kp
    if ki != 0.0:
        A.append(1.0)
        B.append(ki * Ts)
        C.append(1.0)
        D += ki * Ts
    if kd != 0.0:
        a, g = tf / (Ts + tf), kd / (Ts + tf)
        A.append(a)
        B.append(1.0)
        C.append(g * (a - 1.0))
        D += g
    q = len(A)
    return np.diag(A).reshape(q, q), np.reshape(B, (q, 1)), np.reshape(C, (1, q)), np.array([[D]])


def pid_state_space(gains, Ts: float, m: int | None = None):
    """Block-diagonal ``(Ak, Bk, Ck, Dk)`` of the per-channel discrete PID (one candidate: fields
    (m,) or scalars, ``tf`` the derivative filter constant), a minimal realisation: no
    integrator state where ``ki = 0`` (:func:`npgmv_jax.model.pid_tf`'s common denominator
    ``(1 - z^-1)`` would add an uncontrollable pole at 1), no derivative state where ``kd = 0``.
    Its transfer function is ``pid_tf``'s."""
    m = int(np.size(gains.kp)) if m is None else m
    parts = [_channel_ss(kp, ki, kd, tf, Ts) for kp, ki, kd, tf in _gain_rows(gains, m)]
    out = []
    for i in range(4):
        mats = [p[i] for p in parts]
        M = np.zeros((sum(x.shape[0] for x in mats), sum(x.shape[1] for x in mats)))
        r = c = 0
        for x in mats:
            M[r : r + x.shape[0], c : c + x.shape[1]] = x
            r, c = r + x.shape[0], c + x.shape[1]
        out.append(M)
    return tuple(out)


def _plant(mats):
    A, B, C = (np.asarray(getattr(mats, f), float) for f in ("A0", "B0", "C0"))
    E = np.asarray(getattr(mats, "E0", np.zeros((C.shape[0], B.shape[1]))), float)
    return A, B, C, E


def pid_loop_matrix(mats, gains, Ts: float, *, delay: int = 0) -> np.ndarray:
    """Closed-loop state matrix of the PID on the frozen plant ``mats`` (``A0, B0, C0, E0``) with
    ``delay`` samples of input delay, state ``[x; xk; u(t-d) .. u(t-1)]``.

    Raises ``ValueError`` when ``dim y != m`` or the delay-free loop is ill-posed
    (``det(I + Dk E) = 0``)."""
    A, B, C, E = _plant(mats)
    n, m = B.shape
    if C.shape[0] != m:
        raise ValueError(
            f"screen: one PID per output needs dim y = m, got C {C.shape}, B {B.shape}"
        )
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise ValueError(f"delay: expected an int >= 0, got {delay!r}")
    Ak, Bk, Ck, Dk = pid_state_space(gains, Ts, m)
    nk = Ak.shape[0]
    if delay == 0:
        W = np.eye(m) + Dk @ E
        if abs(np.linalg.det(W)) <= 1e-12 * max(1.0, np.linalg.norm(Dk @ E)):
            raise ValueError(f"screen: det(I + Dk E) = {np.linalg.det(W):.3g}: ill-posed loop")
        # u = Wi (Ck xk - Dk C x); e = -(C x + E u)
        Wi = np.linalg.inv(W)
        Ux, Uk = -Wi @ Dk @ C, Wi @ Ck
        Ex, Ek = -(C + E @ Ux), -E @ Uk
        return np.block([[A + B @ Ux, B @ Uk], [Bk @ Ex, Ak + Bk @ Ek]])
    nb = delay * m
    Z = np.zeros((n + nk + nb, n + nk + nb))
    # e = -(C x + E b0), u = Ck xk + Dk e; x+ = A x + B b0; buffer shifts, last slot = u
    Z[:n, :n] = A
    Z[:n, n + nk : n + nk + m] = B
    Z[n : n + nk, :n] = -Bk @ C
    Z[n : n + nk, n : n + nk] = Ak
    Z[n : n + nk, n + nk : n + nk + m] = -Bk @ E
    for i in range(delay - 1):
        o = n + nk + i * m
        Z[o : o + m, o + m : o + 2 * m] = np.eye(m)
    last = n + nk + (delay - 1) * m
    Z[last : last + m, :n] = -Dk @ C
    Z[last : last + m, n : n + nk] = Ck
    Z[last : last + m, n + nk : n + nk + m] += -Dk @ E
    return Z


def loop_damping(Z: np.ndarray) -> float:
    """Smallest damping ratio ``zeta = -ln|z| / |ln z|`` over the non-zero eigenvalues ``z`` of
    a discrete loop matrix (the damping of the continuous pole ``ln z / Ts``): negative iff some
    ``|z| > 1``, 1 for a pole on ``(0, 1)``; 1.0 for a nilpotent matrix."""
    ev = np.linalg.eigvals(Z) if Z.size else np.zeros(0)
    ev = ev[np.abs(ev) > 1e-12]
    if ev.size == 0:
        return 1.0
    s = np.log(ev.astype(complex))
    return float(np.min(-s.real / np.abs(s)))


def _rho(Z: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(Z)))) if Z.size else 0.0


def _family(gains):
    """Per-candidate gain tuples of a stacked family (fields (C, m)) or a single candidate."""
    kp = np.asarray(gains.kp, float)
    if kp.ndim <= 1:
        return [gains]
    return [
        type(gains)(*(np.asarray(getattr(gains, f))[i] for f in gains._fields))
        for i in range(kp.shape[0])
    ]


def _radii(points_mats, cands, Ts, delay):
    rho = np.full((len(cands), len(points_mats)), np.inf)
    bad = [""] * len(cands)
    for i, g in enumerate(cands):
        for p, mats in enumerate(points_mats):
            try:
                rho[i, p] = _rho(pid_loop_matrix(mats, g, Ts, delay=delay))
            except ValueError as err:
                bad[i] = f"ill-posed loop ({err})"
            except np.linalg.LinAlgError:
                bad[i] = "eigenvalue computation failed"
            if not np.isfinite(rho[i, p]):
                bad[i] = bad[i] or "non-finite loop matrix"
    return rho, bad


def screen_delay_free(mats, gains, Ts: float, *, rho_max: float = 1.0) -> ScreenResult:
    """§6.2's screen: keep the PIDs that stabilise the delay-free frozen loop (``rho < rho_max``).

    Args:
      mats: ``SDMatrices`` (``A0, B0, C0, E0``) of the NPGMV's model at the nominal point
        (through term exposed), e.g. :func:`tuning.pid.frozen_matrices`.
      gains: a ``PIDGains`` family (fields (C, m)) or one candidate (m,).
      Ts: sample time.
      rho_max: stability threshold on the spectral radius (1: asymptotic stability).
    """
    cands = _family(gains)
    rho, bad = _radii([mats], cands, Ts, 0)
    r = rho[:, 0]
    keep = np.array([not b and x < rho_max for b, x in zip(bad, r, strict=True)])
    reason = [
        b or ("" if k else f"unstable delay-free frozen loop (rho = {x:.4f})")
        for b, k, x in zip(bad, keep, r, strict=True)
    ]
    return ScreenResult(keep, r, rho, reason)


def screen_strict(
    points_mats,
    gains,
    Ts: float,
    *,
    delay: int,
    zeta_min: float = 0.01,
    rate_limit=None,
    reference=None,
    amplitude_factor: float = 0.5,
    amplitude_floor=None,
    n_freq: int = 400,
) -> ScreenResult:
    """The stricter screen: the loop delay, every operating point, a damping floor, optionally
    the rate limit (module docstring).

    A candidate is kept when, at every point, the loop with ``delay`` samples is stable and its
    least damped pole has ``zeta >= zeta_min`` (:func:`loop_damping`), and, with ``rate_limit``,
    the describing function's smallest oscillation amplitude ``a*`` (at ``points_mats[0]``,
    :func:`rate_limit_oscillation`) is at least the larger of ``amplitude_floor`` and
    ``amplitude_factor`` times the peak command of the linear loop under ``reference``
    (:func:`reference_command_peak`).

    Args:
      points_mats: a list of ``SDMatrices`` (the model at each operating point), or one; the
        first is the nominal point.
      gains: ``PIDGains`` family (C, m) or one candidate.
      Ts: sample time.
      delay: input delay ``d`` of the loop in samples (the NPGMV's ``k`` for the exposed model).
      zeta_min: damping floor (0: stability only).
      rate_limit: scalar or (m,) ``delta`` per sample (None: not screened; the smallest is used).
      reference: (T, m) the scenario's reference, for the command peak.
      amplitude_factor, amplitude_floor: see above (at least one of ``reference`` and
        ``amplitude_floor`` with ``rate_limit``).
      n_freq: frequency grid of the describing-function search.

    Defaults calibrated on the arm (see the report of ``examples/screen_hit_rate.py``):
    ``zeta_min = 0.01``, ``amplitude_factor = 0.5``.
    """
    pts = [points_mats] if hasattr(points_mats, "A0") else list(points_mats)
    if not pts:
        raise ValueError("points_mats: expected at least one operating point, got none")
    if rate_limit is not None and reference is None and amplitude_floor is None:
        raise ValueError("reference: rate_limit needs a reference or an amplitude_floor")
    cands = _family(gains)
    C = len(cands)
    rho = np.full((C, len(pts)), np.inf)
    zeta = np.full(C, -np.inf)
    amp = np.full(C, np.inf) if rate_limit is not None else None
    peak = np.full(C, np.nan) if rate_limit is not None else None
    reason = []
    for i, g in enumerate(cands):
        try:
            Zs = [pid_loop_matrix(M, g, Ts, delay=delay) for M in pts]
            rho[i] = [_rho(Z) for Z in Zs]
            zs = [loop_damping(Z) for Z in Zs]
        except (ValueError, np.linalg.LinAlgError) as err:
            reason.append(f"ill-posed loop ({err})")
            continue
        zeta[i] = min(zs)
        p = int(np.argmin(zs))
        if not np.all(rho[i] < 1.0):
            reason.append(
                f"unstable frozen loop with delay {delay} at point {p} (rho = {rho[i, p]:.4f})"
            )
            continue
        if zeta[i] < zeta_min:
            reason.append(
                f"frozen loop with delay {delay} too lightly damped at point {p} "
                f"(zeta = {zeta[i]:.4f} < {zeta_min})"
            )
            continue
        if rate_limit is not None:
            amp[i] = rate_limit_oscillation(pts[0], g, Ts, delay, rate_limit, n_freq=n_freq)[0]
            floor = 0.0 if amplitude_floor is None else float(np.max(amplitude_floor))
            if reference is not None:
                peak[i] = float(np.max(reference_command_peak(pts[0], g, Ts, delay, reference)))
                floor = max(floor, amplitude_factor * peak[i])
            if amp[i] < floor:
                reason.append(
                    f"rate-limit oscillation predicted at command amplitude {amp[i]:.3g} "
                    f"< {floor:.3g}"
                )
                continue
        reason.append("")
    keep = np.array([not r for r in reason])
    return ScreenResult(keep, np.max(rho, axis=1), rho, reason, zeta, amp, peak)


# ----------------------------------------------------------------------------------------------
# Rate limiter: describing function
# ----------------------------------------------------------------------------------------------


RHO_TRIANGLE = 1.0 / math.sqrt(1.0 + math.pi**2 / 4.0)  # ~0.537: fully rate-limited below


def _partial_df(rho: float, n: int = 4096) -> complex:
    """Describing function for ``RHO_TRIANGLE < rho < 1`` (normalised ``a = w = 1``, rate
    ``rho``): the output follows ``sin`` while ``|cos| <= rho``, leaves it at
    ``tb = pi - arccos(rho)`` on a ramp of slope ``-rho`` and rejoins it at the root ``tc`` of
    ``sin tc = sin tb - rho (tc - tb)`` in ``(pi + arccos(rho), tb + pi]``; the half-wave
    symmetry gives the rest. Returns ``b1 + j a1`` of the output's first harmonic."""
    tb = math.pi - math.acos(rho)
    lo, hi = math.pi + math.acos(rho), tb + math.pi
    f = lambda t: math.sin(t) - math.sin(tb) + rho * (t - tb)
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) < 0 else (lo, mid)
    tc = 0.5 * (lo + hi)
    th = np.linspace(tc - math.pi, tc, n, endpoint=False) + math.pi / n  # one half period
    y = np.where(th <= tb, np.sin(th), math.sin(tb) - rho * (th - tb))
    # half-wave symmetry y(t + pi) = -y(t): b1 + j a1 = (2/pi) int_half y (sin t + j cos t) dt
    c = (2.0 / math.pi) * np.sum(y * (np.sin(th) + 1j * np.cos(th))) * (math.pi / n)
    return complex(c)


@functools.lru_cache(maxsize=1)
def _df_table(n: int = 2000):
    rho = np.linspace(RHO_TRIANGLE, 1.0, n + 1)[1:-1]
    return rho, np.array([_partial_df(float(r)) for r in rho])


def rate_limit_describing_function(rho) -> np.ndarray:
    """``N(rho)`` of a rate limiter for ``rho = delta / (2 a sin(w/2))``, the continuous-time
    describing function with rate ``delta / Ts`` at frequency ``w / Ts`` (module docstring):
    1 for ``rho >= 1``; ``(4 rho/pi) exp(-j arccos(pi rho/2))`` in the fully rate-limited
    (triangular) regime ``rho <= 1/sqrt(1 + pi^2/4) ~ 0.537``; in between the exact first
    harmonic of the follow/ramp output (tabulated, linear interpolation)."""
    rho = np.asarray(rho, float)
    rc = np.clip(rho, 1e-12, RHO_TRIANGLE)
    tri = (4.0 * rc / np.pi) * np.exp(-1j * np.arccos(np.clip(np.pi * rc / 2.0, 0.0, 1.0)))
    rt, Nt = _df_table()
    mid = np.interp(rho, rt, Nt.real) + 1j * np.interp(rho, rt, Nt.imag)
    return np.where(rho >= 1.0, 1.0 + 0j, np.where(rho <= RHO_TRIANGLE, tri, mid))


def _loop_transfer(mats, gains, Ts, delay, w):
    """``L(e^jw) = K(e^jw) G(e^jw) e^{-j w d}`` (m, m) for each ``w`` (W,), G with through term."""
    A, B, C, E = _plant(mats)
    Ak, Bk, Ck, Dk = pid_state_space(gains, Ts, B.shape[1])
    out = []
    for wi in w:
        z = np.exp(1j * wi)
        G = C @ np.linalg.solve(z * np.eye(A.shape[0]) - A, B) + E
        K = (Ck @ np.linalg.solve(z * np.eye(Ak.shape[0]) - Ak, Bk) if Ak.size else 0.0) + Dk
        out.append(K @ G * z ** (-delay))
    return np.array(out)


def rate_limit_oscillation(mats, gains, Ts, delay, rate_limit, *, n_freq: int = 400):
    """``(a*, w*)``: the smallest command amplitude at which the describing function predicts a
    self-sustained oscillation of the rate-limited loop, and its frequency (rad/sample);
    ``(inf, nan)`` when the eigen-loci of ``L`` never meet ``-1/N``.

    For each frequency ``w`` of a grid on ``(0, pi)`` and each eigenvalue ``lambda`` of
    ``L(e^jw)``, ``N = -1/lambda`` must be a value of the describing function: its phase must be
    a lag in ``[0, pi/2)`` and ``|N| < 1``; ``rho`` is read off the magnitude
    (:func:`rate_limit_describing_function` is monotone in ``rho``), the lag implied by that
    ``rho`` is compared with ``N``'s, and a sign change of the mismatch between neighbouring
    frequencies is an intersection (located by linear interpolation).
    """
    delta = float(np.min(np.asarray(rate_limit, float)))
    w = np.linspace(1e-3, np.pi - 1e-3, n_freq)
    L = _loop_transfer(mats, gains, Ts, delay, w)
    rho_grid = np.linspace(1e-4, 1.0, 4000)
    Ng = rate_limit_describing_function(rho_grid)
    mag_g, lag_g = np.abs(Ng), -np.angle(Ng)
    best = (np.inf, np.nan)
    prev = None
    lam_prev = None
    for i, Li in enumerate(L):
        lam = np.linalg.eigvals(Li)
        if lam_prev is not None:  # follow each locus: greedy nearest-neighbour ordering
            order, free = [], list(range(lam.size))
            for lp in lam_prev:
                j = min(free, key=lambda q, lp=lp: abs(lam[q] - lp))
                order.append(j)
                free.remove(j)
            lam = lam[order]
        lam_prev = lam
        cur = []
        for lv in lam:
            Nreq = -1.0 / lv if lv != 0 else np.inf
            mag, lag = np.abs(Nreq), -np.angle(Nreq)
            if not (np.isfinite(mag) and mag < 1.0 and -np.pi / 2 < lag < np.pi):
                cur.append(None)
                continue
            j = int(np.clip(np.searchsorted(mag_g, mag), 0, rho_grid.size - 1))
            cur.append((lag - lag_g[j], rho_grid[j]))
        if prev is not None:
            for a, b in zip(prev, cur, strict=True):
                if a is None or b is None or np.sign(a[0]) == np.sign(b[0]):
                    continue
                f = a[0] / (a[0] - b[0])
                ws = w[i - 1] + f * (w[i] - w[i - 1])
                rs = a[1] + f * (b[1] - a[1])
                amp = delta / (2.0 * rs * np.sin(ws / 2.0))
                if amp < best[0]:
                    best = (float(amp), float(ws))
        prev = cur
    return best


def reference_command_peak(mats, gains, Ts: float, delay: int, reference) -> np.ndarray:
    """Peak ``|u(t)|`` (m,) of the PID on the frozen linear loop (``delay`` samples of input
    delay, from rest) driven by ``reference`` (T, m): the size of the command swings the
    scenario's reference asks for, the excitation to compare with the rate-limit oscillation
    amplitude ``a*``. ``inf`` when the linear loop blows up (non-finite)."""
    A, B, C, E = _plant(mats)
    n, m = B.shape
    Ak, Bk, Ck, Dk = pid_state_space(gains, Ts, m)
    r = np.asarray(reference, float).reshape(-1, m)
    x, xk = np.zeros(n), np.zeros(Ak.shape[0])
    buf = np.zeros((delay, m))
    W = np.linalg.inv(np.eye(m) + Dk @ E) if delay == 0 else None
    peak = np.zeros(m)
    with np.errstate(all="ignore"):
        for rt in r:
            if delay == 0:
                u = W @ (Ck @ xk + Dk @ (rt - C @ x))
                up = u
            else:
                up = buf[0]
                u = Ck @ xk + Dk @ (rt - C @ x - E @ up)
            e = rt - C @ x - E @ up
            xk = Ak @ xk + Bk @ e
            x = A @ x + B @ up
            if delay:
                buf = np.concatenate([buf[1:], u[None]], axis=0)
            peak = np.maximum(peak, np.abs(u))
    return np.where(np.isfinite(peak), peak, np.inf)
