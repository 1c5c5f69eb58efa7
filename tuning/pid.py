"""PID-derived cost weightings (spec §9, paper §6.2 eq (91)).

For ``N = 0``, ``Lambda = 0``, ``W1 = I`` and ``T_u = I`` the NPGMV optimality condition is
``Fc v(t) + Y0' ep_hat(t+k|t) = 0`` with the through term ``Y0 = -Ep E0`` from ``Δu0(t)`` to
``ep(t+k)``. With ``Fc = F0 = -Y0' = (Ep E0)'`` it becomes ``Y0' (ep_hat - v) = 0``, i.e.
``v(t) = ep_hat(t+k|t)``: the controller output *is* the weighted predicted error. Choosing ``Pc``
so that ``ep = K e`` makes NPGMV the PID ``K`` acting on the k-step-ahead predicted error (a Smith
predictor):

============  ====================================  ==========================  ===============
``beta``      ``form``                              ``Pc``                      ``Fc``
============  ====================================  ==========================  ===============
0             (absolute control)                    ``K``                       ``F0``
1             ``"velocity"`` (default)              ``(1 - z^-1) K``            ``F0``
1             ``"absolute"``                        ``K``                       ``F0/(1 - z^-1)``
============  ====================================  ==========================  ===============

with ``F0 = (Ep E0)'`` and ``Ep`` the direct term of ``Pc`` (the same for both beta = 1 forms).
``K`` is the discrete PID of :func:`npgmv_jax.model.pid_tf`, per channel::

    K(z^-1) = kp + ki Ts/(1 - z^-1) + kd (1 - z^-1)/(Ts + tf (1 - z^-1))

The matrix of the N = 0 solve is ``Y0'Y0 + F0 = (Ep E0)'(I + Ep E0)``: it needs ``dim ep = m``,
``Y0`` invertible and ``det(I + Ep E0) != 0`` (the delay-free PID loop well posed). All three are
checked at construction (``ValueError`` naming the value). A plant without a through term
(``E0 = 0``) must first be re-parametrised with :func:`npgmv_jax.transforms.expose_through_term`.

With ``form="absolute"`` the state of ``Fc`` is the integral of ``v`` (= ``u(t-1)``); it starts at
zero, so a loop that starts with ``u(-1) != 0`` must set ``state.xf`` to it
(:func:`absolute_form_state`).

Which beta = 1 form: both are exact under the §9 start-up condition (zero error for ``t < k``).
Without it they differ. The velocity form applies ``u(t) = sum_{tau<=t} Δu(tau)`` with
``Δu(tau) = [(1 - z^-1) K e](tau + k)``; the sum telescopes to ``[K e](t+k) - [K e](k-1)``, so
the PID's output from the errors at ``t < k`` is lost for good, and only integral action slowly
makes up for it. The absolute form keeps it (``u(t) = [K e](t+k)``). On the ZOH arm
(re-parametrised with d = 1, so ``k + d = 1``) with a reference of 0.144 rad on q2 already at
t = 0, the velocity form tracked q2 with an RMS error of 0.36 rad against about 0.077 for
``beta = 0`` and for ``form="absolute"``; with a reference starting from rest the two forms agree
(0.0064 vs 0.0060 rad). Prefer ``form="absolute"`` when the loop may start with a non-zero error.
Off the nominal model the two forms are different controllers (the filter's corrections enter
them differently): on the SISO example with the Kalman filter, k = 1 and the same PID, the
small-gain margin (:func:`npgmv_jax.stability.small_gain_margin`) was 1.52 for the velocity form
and 0.93 for the absolute one.

Horizons ``N > 0`` (a starting point, not an identity): :func:`pid_weights` with ``horizon=N`` and
``scaling="spread"`` divides ``Pc`` (its output rows ``Cp, Ep``) by ``sqrt(N + 1)`` and keeps
``Fc``. The error cost becomes the *average* of the ``N + 1`` squared weighted errors. Reason: the
first move's optimality condition is ``sum_i Y_{i,0}' ep(t+k+i) + F0 v(t) = 0``; if the predicted
errors and sensitivities were the same over the horizon, the sum would be ``(N + 1)`` times the
``N = 0`` term, and the ``1/(N+1)`` from the squared scaling cancels it, giving back the PID move.
``scaling="none"`` keeps ``Pc`` as it is. ``control="lambda"`` instead moves the control weight to
the move penalty, ``Lambda^2 = F0`` (``Fc = 0``): for a SISO plant with ``Ep E0 > 0`` this is the
same N = 0 law (``Y0'Y0 + Lambda^2 = Y0'Y0 + F0``, a symmetric matrix, so even GPC can use it); for
MIMO only the diagonal of the symmetric part of ``F0`` is kept (``Lambda`` is per channel), an
approximation. It is not available with ``form="absolute"`` (``Fc`` there is dynamic).

Families (spec §10 candidates): :func:`pid_grid` (Cartesian product), :func:`pid_random`
(log-uniform or uniform draws from a seed) and :class:`PIDGains` lists all give stacked gains
``(C, m)``; :func:`pid_family` turns them into one stacked :class:`PIDWeighting` (leading axis ``C``
on every leaf, same shapes for every candidate), so ``jax.vmap`` over candidates just works with
:func:`apply_weights` inside the mapped function.

Realisation of ``Pc`` (per channel, fixed size so that candidates stack): an integrator state when
the family has integral action (``ki != 0`` anywhere), a derivative state when it has derivative
action (``kd != 0`` anywhere); the velocity form adds the ``e(t-1)`` state. An unused state would be
a dead (unobservable) mode of the weighting filter: a pole at 1 for the integrator, which would
make the weighting state drift; so it is left out unless asked for (``integral=True``).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npgmv_jax.model import (
    ControlWeighting,
    ErrorWeighting,
    StateDependentModel,
    _block_diag,
    tf_to_ss,
)

__all__ = [
    "PIDGains",
    "PIDWeighting",
    "absolute_form_state",
    "apply_weights",
    "nominal_through_term",
    "pid_error_weighting",
    "pid_family",
    "pid_gains",
    "pid_grid",
    "pid_random",
    "pid_weights",
    "stack_gains",
]

FORMS = ("velocity", "absolute")
SCALINGS = ("spread", "none")
CONTROLS = ("fc", "lambda")


class PIDGains(NamedTuple):
    """Per-channel discrete PID gains (one candidate ``(m,)``, or a family ``(C, m)``)."""

    kp: Any  # (m,) | (C, m) proportional gain
    ki: Any  # (m,) | (C, m) integral gain (K has ki Ts/(1 - z^-1))
    kd: Any  # (m,) | (C, m) derivative gain
    tf: Any  # (m,) | (C, m) derivative filter time constant (0: backward difference)


class PIDWeighting(NamedTuple):
    """Weightings for NPGMV: plug into ``NPGMVParams`` with :func:`apply_weights`."""

    Pc: ErrorWeighting  # error weighting (np = m * states per channel)
    Fc: ControlWeighting  # control weighting (static F0, or F0/(1 - z^-1))
    lam: Any  # (nv, m) move penalty Lambda_Nu (zeros unless control="lambda")


# ----------------------------------------------------------------------------------------------
# Gains
# ----------------------------------------------------------------------------------------------


def pid_gains(kp, ki=0.0, kd=0.0, tf=0.0, *, m: int) -> PIDGains:
    """One candidate: each gain a scalar (same on every channel) or an (m,) vector.

    Raises ``ValueError`` for a wrong length, a non-finite gain or ``tf < 0``.
    """
    out = {}
    for name, v in (("kp", kp), ("ki", ki), ("kd", kd), ("tf", tf)):
        a = np.asarray(v, float)
        if a.ndim > 1 or (a.ndim == 1 and a.shape[0] != m):
            raise ValueError(f"pid.{name}: expected a scalar or ({m},), got shape {a.shape}")
        a = np.broadcast_to(a, (m,)).copy()
        if not np.all(np.isfinite(a)):
            raise ValueError(f"pid.{name}: expected finite values, got {a.tolist()!r}")
        out[name] = a
    if np.any(out["tf"] < 0):
        raise ValueError(f"pid.tf: expected values >= 0, got {out['tf'].tolist()!r}")
    return PIDGains(**out)


def stack_gains(cands: Sequence, m: int) -> PIDGains:
    """Stack a list of candidates (``PIDGains``, dicts of gains, or ``(kp, ki, kd[, tf])``
    tuples) into one ``PIDGains`` of shape ``(C, m)``."""
    rows = []
    for i, c in enumerate(cands):
        if isinstance(c, PIDGains):
            g = pid_gains(*c, m=m)
        elif isinstance(c, dict):
            g = pid_gains(**c, m=m)
        elif isinstance(c, (tuple, list)) and 1 <= len(c) <= 4:
            g = pid_gains(*c, m=m)
        else:
            raise ValueError(
                f"pid family[{i}]: expected PIDGains, a dict or a (kp, ki, kd, tf) tuple, got {c!r}"
            )
        rows.append(g)
    if not rows:
        raise ValueError("pid family: expected at least one candidate, got none")
    return PIDGains(*(np.stack([getattr(g, f) for g in rows]) for f in PIDGains._fields))


def pid_grid(
    m: int,
    *,
    kp: Sequence[float],
    ki: Sequence[float] = (0.0,),
    kd: Sequence[float] = (0.0,),
    tf: Sequence[float] = (0.0,),
) -> PIDGains:
    """Cartesian product of gain values (the same gains on every channel): ``(C, m)`` with
    ``C = len(kp) len(ki) len(kd) len(tf)``, ordered with ``tf`` varying fastest."""
    cands = [pid_gains(a, b, c, d, m=m) for a, b, c, d in itertools.product(kp, ki, kd, tf)]
    return stack_gains(cands, m)


def pid_random(
    seed: int,
    n: int,
    m: int,
    *,
    kp,
    ki=0.0,
    kd=0.0,
    tf=0.0,
    log: bool = True,
    per_channel: bool = False,
) -> PIDGains:
    """``n`` random candidates from ``jax.random.PRNGKey(seed)`` (reproducible).

    Each of ``kp, ki, kd, tf`` is a fixed value or a ``(lo, hi)`` range drawn log-uniformly
    (``log=True``, needs ``0 < lo <= hi``) or uniformly. ``per_channel=True`` draws every channel
    independently; otherwise one value per candidate is used on all channels.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected an int >= 1, got {n!r}")
    keys = jax.random.split(jax.random.PRNGKey(seed), 4)
    cols = {}
    for key, name, spec in zip(keys, ("kp", "ki", "kd", "tf"), (kp, ki, kd, tf), strict=True):
        if np.ndim(spec) == 0:
            cols[name] = np.full((n, m), float(spec))
            continue
        if len(spec) != 2:
            raise ValueError(f"pid_random.{name}: expected a value or (lo, hi), got {spec!r}")
        lo, hi = float(spec[0]), float(spec[1])
        if not lo <= hi or (log and lo <= 0):
            raise ValueError(
                f"pid_random.{name}: expected {'0 < ' if log else ''}lo <= hi, got ({lo}, {hi})"
            )
        shape = (n, m) if per_channel else (n, 1)
        uni = np.asarray(jax.random.uniform(key, shape), float)
        vals = np.exp(np.log(lo) + uni * (np.log(hi) - np.log(lo))) if log else lo + uni * (hi - lo)
        cols[name] = np.broadcast_to(vals, (n, m)).copy()
    return stack_gains([tuple(cols[f][i] for f in PIDGains._fields) for i in range(n)], m)


# ----------------------------------------------------------------------------------------------
# Weighting filters
# ----------------------------------------------------------------------------------------------


def _ocf(num: np.ndarray, den: np.ndarray, q: int):
    """Observable canonical form of ``num/den`` in ``z^-1`` with exactly ``q`` states (no
    trimming, so the size does not depend on the values). ``den[0] = 1``."""
    return tf_to_ss(num, den, order=q)


def _channel_tf(kp, ki, kd, tf, Ts, form, integral, derivative):
    """``(num, den, q)`` of ``K`` (``form="absolute"``) or ``(1 - z^-1) K`` (``"velocity"``)."""
    one_m = np.array([1.0, -1.0])
    a = tf / (Ts + tf)
    g = kd / (Ts + tf)
    lag = np.array([1.0, -a]) if derivative else np.array([1.0])  # 1 - a z^-1
    integ = one_m if (integral and form == "absolute") else np.array([1.0])
    den = np.polymul(integ, lag)
    # K (1 - z^-1)^[velocity] times den
    terms = []
    if form == "absolute":
        terms.append(kp * den)
        if integral:
            terms.append(ki * Ts * lag)
        if derivative:
            terms.append(g * np.polymul(one_m, integ))
    else:
        terms.append(kp * np.polymul(one_m, lag))
        if integral:
            terms.append(ki * Ts * lag)
        if derivative:
            terms.append(g * np.polymul(one_m, one_m))
    q = max(max(t.size for t in terms), den.size) - 1
    num = np.zeros(q + 1)
    for t in terms:
        num[: t.size] += t
    return num, den, q


def _direct_term(g: PIDGains, Ts: float, integral: bool, derivative: bool) -> np.ndarray:
    """``Ep``: the leading coefficient of ``K`` (and of ``(1 - z^-1) K``), per channel (m,)."""
    return (
        np.asarray(g.kp)
        + (np.asarray(g.ki) * Ts if integral else 0.0)
        + (np.asarray(g.kd) / (Ts + np.asarray(g.tf)) if derivative else 0.0)
    )


def _structure(g: PIDGains, integral, derivative):
    ki, kd = np.asarray(g.ki), np.asarray(g.kd)
    integral = bool(np.any(ki != 0)) if integral is None else bool(integral)
    derivative = bool(np.any(kd != 0)) if derivative is None else bool(derivative)
    if not integral and np.any(ki != 0):
        raise ValueError(f"pid.ki: integral=False but ki = {ki.tolist()!r} != 0")
    if not derivative and np.any(kd != 0):
        raise ValueError(f"pid.kd: derivative=False but kd = {kd.tolist()!r} != 0")
    return integral, derivative


def _check_Ts(Ts) -> float:
    if (
        isinstance(Ts, bool)
        or not isinstance(Ts, (int, float, np.floating, np.integer))
        or (not Ts > 0)
    ):
        raise ValueError(f"Ts: expected a float > 0, got {Ts!r}")
    return float(Ts)


def pid_error_weighting(
    gains: PIDGains,
    Ts: float,
    *,
    form: str = "absolute",
    integral: bool | None = None,
    derivative: bool | None = None,
    dtype=None,
) -> ErrorWeighting:
    """Diagonal error weighting ``Pc = K`` (``form="absolute"``) or ``(1 - z^-1) K``
    (``"velocity"``), one PID per channel, as a fixed-size state space (see module docstring).

    Args:
      gains: one candidate, each field (m,).
      Ts: sample time (> 0).
      form: ``"absolute"`` or ``"velocity"``.
      integral, derivative: include the integrator / derivative state (default: when some
        ``ki`` / ``kd`` is non-zero).
    """
    Ts = _check_Ts(Ts)
    if form not in FORMS:
        raise ValueError(f"form: expected one of {FORMS}, got {form!r}")
    integral, derivative = _structure(gains, integral, derivative)
    parts = [
        _ocf(
            *_channel_tf(float(kp), float(ki), float(kd), float(tf), Ts, form, integral, derivative)
        )
        for kp, ki, kd, tf in zip(
            *(np.atleast_1d(np.asarray(x, float)) for x in gains), strict=True
        )
    ]
    dt = dtype or jnp.zeros(()).dtype
    return ErrorWeighting(*(jnp.asarray(_block_diag([p[i] for p in parts]), dt) for i in range(4)))


def nominal_through_term(model: StateDependentModel, theta, x0=None, u0=None, p=None) -> np.ndarray:
    """``E0`` (r, m) of ``model`` at a nominal point (default zeros), for :func:`pid_weights`."""
    dt = jnp.zeros(()).dtype
    x0 = jnp.zeros(model.n0, dt) if x0 is None else jnp.asarray(x0)
    u0 = jnp.zeros(model.m, dt) if u0 is None else jnp.asarray(u0)
    p = jnp.zeros(model.n_p, dt) if p is None else jnp.asarray(p)
    return np.asarray(jax.jit(model.matrices)(x0, u0, p, theta).E0, float)


def _validate_through_term(Ep: np.ndarray, E0: np.ndarray, tol: float):
    r, m = E0.shape
    if Ep.shape[0] != m or r != m:
        raise ValueError(
            f"pid: the PID-derived weighting needs dim ep = r = m (one PID per input channel); "
            f"got {Ep.shape[0]} PID channels, E0 of shape {E0.shape} (r = {r}, m = {m})"
        )
    EpE0 = Ep[:, None] * E0
    sv = np.linalg.svd(EpE0, compute_uv=False)
    if not np.all(np.isfinite(sv)) or sv[-1] <= tol * max(sv[0], 1.0):
        raise ValueError(
            f"pid: Y0 = -Ep E0 must be invertible; got Ep = {Ep.tolist()}, "
            f"E0 = {E0.tolist()} (singular values of Ep E0 {sv.tolist()}). A plant without a "
            "through term (E0 = 0) needs npgmv_jax.transforms.expose_through_term first."
        )
    det = np.linalg.det(np.eye(m) + EpE0)
    scale = np.prod(1.0 + sv)
    if not abs(det) > tol * scale:
        raise ValueError(
            f"pid: det(I + Ep E0) = {det:.3g} ~ 0: the delay-free PID loop is ill-posed "
            f"(Y0'Y0 + F0 singular); got Ep = {Ep.tolist()}, E0 = {E0.tolist()}"
        )
    return EpE0


def pid_weights(
    gains: PIDGains,
    *,
    Ts: float,
    E0,
    beta: int,
    form: str | None = None,
    horizon: int = 0,
    nv: int | None = None,
    scaling: str = "spread",
    control: str = "fc",
    integral: bool | None = None,
    derivative: bool | None = None,
    tol: float = 1e-10,
    dtype=None,
) -> PIDWeighting:
    """PID-derived ``Pc``, ``Fc`` and ``Lambda`` (spec §9; table in the module docstring).

    Args:
      gains: one candidate (:func:`pid_gains`), each field (m,).
      Ts: sample time of the PID.
      E0: (r, m) through term of the controlled output at the nominal operating point
        (:func:`nominal_through_term`), so ``Y0 = -Ep E0``.
      beta: 0 (absolute control) or 1 (incremental).
      form: for ``beta = 1``: ``"velocity"`` (default; ``Pc = (1 - z^-1) K``, ``Fc = F0``) or
        ``"absolute"`` (``Pc = K``, ``Fc = F0/(1 - z^-1)``); must be None/"absolute" for beta = 0.
      horizon: N. ``N = 0`` gives the exact PID weights; ``N > 0`` the scaled starting point.
      nv: number of moves (rows of ``lam``; default ``N + 1``, i.e. no profile).
      scaling: ``"spread"`` (``Pc / sqrt(N+1)``) or ``"none"``.
      control: ``"fc"`` (weight in ``Fc``) or ``"lambda"`` (``Lambda^2 = F0``, ``Fc = 0``).
      integral, derivative: force the realisation's structure (families: see :func:`pid_family`).
      tol: relative tolerance of the invertibility checks.

    Raises:
      ValueError: bad option, ``dim ep != m``, ``Y0`` singular, ``det(I + Ep E0) = 0``, or
        ``control="lambda"`` with a non-positive diagonal of ``F0``.
    """
    Ts = _check_Ts(Ts)
    if beta not in (0, 1) or isinstance(beta, bool):
        raise ValueError(f"beta: expected 0 or 1, got {beta!r}")
    if beta == 0:
        if form not in (None, "absolute"):
            raise ValueError(f"form: beta = 0 has only the absolute form (Pc = K), got {form!r}")
        form = "absolute"
    else:
        form = "velocity" if form is None else form
        if form not in FORMS:
            raise ValueError(f"form: expected one of {FORMS}, got {form!r}")
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
        raise ValueError(f"horizon: expected an int >= 0, got {horizon!r}")
    nv = horizon + 1 if nv is None else nv
    if isinstance(nv, bool) or not isinstance(nv, (int, np.integer)) or not 1 <= nv <= horizon + 1:
        raise ValueError(f"nv: expected an int in 1..{horizon + 1}, got {nv!r}")
    if scaling not in SCALINGS:
        raise ValueError(f"scaling: expected one of {SCALINGS}, got {scaling!r}")
    if control not in CONTROLS:
        raise ValueError(f"control: expected one of {CONTROLS}, got {control!r}")
    if control == "lambda" and beta == 1 and form == "absolute":
        raise ValueError("control: 'lambda' needs a static Fc; form='absolute' has a dynamic one")
    E0 = np.atleast_2d(np.asarray(E0, float))
    m = E0.shape[1]
    gains = pid_gains(*gains, m=np.atleast_1d(np.asarray(gains.kp)).shape[0])
    integral, derivative = _structure(gains, integral, derivative)
    Ep = _direct_term(gains, Ts, integral, derivative)
    EpE0 = _validate_through_term(Ep, E0, tol)
    F0 = EpE0.T  # = -Y0'
    dt = dtype or jnp.zeros(()).dtype
    Pc = pid_error_weighting(
        gains, Ts, form=form, integral=integral, derivative=derivative, dtype=dt
    )
    if scaling == "spread" and horizon > 0:
        s = 1.0 / np.sqrt(horizon + 1.0)
        Pc = Pc._replace(Cp=Pc.Cp * s, Ep=Pc.Ep * s)
    lam = np.zeros((nv, m))
    if control == "lambda":
        d = np.diag(0.5 * (F0 + F0.T))
        if np.any(d <= 0):
            raise ValueError(
                f"control: 'lambda' needs diag(F0) > 0 (Lambda^2 = F0), got {d.tolist()}"
            )
        lam = np.broadcast_to(np.sqrt(d), (nv, m)).copy()
        Fc = ControlWeighting(
            np.zeros((0, 0)), np.zeros((0, m)), np.zeros((m, 0)), np.zeros((m, m))
        )
    elif beta == 1 and form == "absolute":
        # f(t) = F0 sum_{j<=t} v(j): xf(t+1) = xf(t) + v(t), f = F0 xf + F0 v
        Fc = ControlWeighting(np.eye(m), np.eye(m), F0, F0)
    else:
        Fc = ControlWeighting(np.zeros((0, 0)), np.zeros((0, m)), np.zeros((m, 0)), F0)
    Fc = ControlWeighting(*(jnp.asarray(x, dt) for x in Fc))
    return PIDWeighting(Pc, Fc, jnp.asarray(lam, dt))


def pid_family(gains, *, Ts: float, E0, beta: int, m: int | None = None, **kw) -> PIDWeighting:
    """A stacked family of PID-derived weightings (leading axis ``C`` on every leaf).

    Args:
      gains: stacked :class:`PIDGains` ``(C, m)`` (from :func:`pid_grid` / :func:`pid_random`) or
        a list of candidates (see :func:`stack_gains`).
      Ts, E0, beta, **kw: as :func:`pid_weights` (``form``, ``horizon``, ``nv``, ``scaling``,
        ``control``, ``integral``, ``derivative``, ``tol``, ``dtype``). The realisation's structure
        is fixed over the family (integrator / derivative states present when any candidate needs
        them), so every candidate has the same shapes.
      m: channels (default ``E0.shape[1]``).

    Every candidate is validated (``ValueError`` names its index).
    """
    E0a = np.atleast_2d(np.asarray(E0, float))
    m = E0a.shape[1] if m is None else m
    if not isinstance(gains, PIDGains):
        gains = stack_gains(gains, m)
    G = PIDGains(*(np.asarray(x, float).reshape(-1, m) for x in gains))
    C = G.kp.shape[0]
    if any(x.shape != (C, m) for x in G):
        raise ValueError(
            f"pid family: expected every gain of shape ({C}, {m}), got {[x.shape for x in G]}"
        )
    kw.setdefault("integral", bool(np.any(G.ki != 0)))
    kw.setdefault("derivative", bool(np.any(G.kd != 0)))
    out = []
    for i in range(C):
        try:
            out.append(pid_weights(PIDGains(*(x[i] for x in G)), Ts=Ts, E0=E0a, beta=beta, **kw))
        except ValueError as err:
            raise ValueError(f"pid family[{i}]: {err}") from None
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *out)


def apply_weights(params, w: PIDWeighting):
    """``params`` (``NPGMVParams``) with ``Pc``, ``Fc`` and ``lam`` from ``w`` (cast to the
    params' dtype). Traceable: use inside ``jax.vmap`` over a :func:`pid_family`."""
    dt = params.Rf.dtype
    cast = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(x, dt), t)
    return params._replace(Pc=cast(w.Pc), Fc=cast(w.Fc), lam=cast(w.lam))


def absolute_form_state(state, u_prev):
    """Controller state with the ``F0/(1 - z^-1)`` weighting's state set to ``u(t-1)``
    (``form="absolute"``, a loop that does not start from ``u = 0``)."""
    return state._replace(xf=jnp.asarray(u_prev, state.xf.dtype).reshape(state.xf.shape))
