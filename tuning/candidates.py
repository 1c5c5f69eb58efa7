"""Candidate families for the robust weight search (paper §6.2), as a registry.

A family is a function of plain arguments (model, theta, sample time, horizon, ...; no config
objects) returning a :class:`CandidateSet`: the stacked weights of the candidates that survived
(:class:`tuning.weights.Weights`, leading axis ``C`` on every leaf, ready for ``jax.vmap``), their
labels and descriptors, and a record of how many were generated and dropped, and why.
``register_family(name, fn)`` adds one; :func:`make_candidates` calls one by name.

Families registered here:

- ``"pid"`` (:func:`pid_candidates`): §6.2's set of stabilising PIDs. Gains per channel from a
  grid or a seeded random draw (log-uniform by default); each is screened on the frozen
  linearisation (:mod:`tuning.screen`: ``"delay_free"``, §6.2; ``"strict"``, adding the loop
  delay, the operating points, a damping floor and optionally the rate limit; or ``"none"``);
  each survivor is mapped to NPGMV weights by §9 (``Pc`` and ``Fc``, :func:`tuning.pid.
  pid_start_weights`, with the horizon-aware scaling of the control costing).
- ``"gpc_weights"`` (:func:`gpc_candidates`): the search over error weightings with ``F0 = 0``
  (GPC costs): ``Pc = K`` of drawn PID gains, or a given ``Pc`` times per-channel scales, and the
  move weights ``Lambda`` times per-channel scales. An optional ``screen_fn`` prunes them.

Axis values: a grid takes the Cartesian product of value lists (a value is a scalar, the same on
every channel, or an (m,) list); a random family draws ``n`` candidates, each axis either fixed (a
scalar or an (m,) ``np.ndarray``) or a ``(lo, hi)`` range (bounds scalar or (m,)), log-uniformly
(``log=True``) or uniformly, every channel independently (``per_channel=True``), reproducibly from
``seed``.
"""

from __future__ import annotations

import itertools
import zlib
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npgmv_jax.model import ControlWeighting, ErrorWeighting
from tuning.pid import (
    PIDGains,
    frozen_matrices,
    pid_error_weighting,
    pid_gains,
    pid_random,
    pid_start_weights,
    stack_gains,
)
from tuning.screen import screen_delay_free, screen_strict
from tuning.weights import Weights

__all__ = [
    "CandidateSet",
    "family_names",
    "get_family",
    "gpc_candidates",
    "make_candidates",
    "pid_candidates",
    "register_family",
]


class CandidateSet(NamedTuple):
    """The output of a candidate family."""

    family: str
    weights: Weights  # stacked (C, ...) weights of the kept candidates
    labels: list  # (C,) str
    descriptors: dict  # name -> (C, m) values (gains, scales) of the kept candidates
    n_generated: int  # candidates generated (before the screen)
    n_screened_out: int  # dropped by the screen or by an invalid weighting
    dropped: dict  # reason code -> count
    records: list  # one dict per generated candidate: label, kept, reason, code, screen values
    # (and for "pid" its gains kp, ki, kd, tf as lists)
    screen: Any = None  # the ScreenResult(s) used, or None


_FAMILIES: dict[str, Callable[..., CandidateSet]] = {}


def register_family(name: str, fn: Callable[..., CandidateSet]) -> Callable[..., CandidateSet]:
    """Register ``fn(**kwargs) -> CandidateSet`` under ``name`` (replacing raises)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"name: expected a non-empty str, got {name!r}")
    if not callable(fn):
        raise ValueError(f"fn: expected a callable, got {fn!r}")
    if name in _FAMILIES and _FAMILIES[name] is not fn:
        raise ValueError(f"name: candidate family {name!r} is already registered")
    _FAMILIES[name] = fn
    return fn


def get_family(name: str) -> Callable[..., CandidateSet]:
    if name not in _FAMILIES:
        raise ValueError(f"family: expected one of {sorted(_FAMILIES)}, got {name!r}")
    return _FAMILIES[name]


def family_names() -> tuple[str, ...]:
    return tuple(sorted(_FAMILIES))


def make_candidates(family: str, **kwargs) -> CandidateSet:
    """``get_family(family)(**kwargs)``."""
    return get_family(family)(**kwargs)


# ----------------------------------------------------------------------------------------------
# Drawing axis values
# ----------------------------------------------------------------------------------------------


def _chan(v, m: int, name: str) -> np.ndarray:
    try:
        return np.broadcast_to(np.asarray(v, float), (m,)).copy()
    except ValueError:
        raise ValueError(f"{name}: expected a scalar or ({m},) values, got {v!r}") from None


def _grid_rows(axes: Mapping[str, Sequence], m: int) -> list[dict[str, np.ndarray]]:
    names = list(axes)
    vals = []
    for a in names:
        seq = axes[a]
        if isinstance(seq, (int, float, np.ndarray)) and np.ndim(seq) == 0:
            seq = [seq]
        if len(seq) == 0:
            raise ValueError(f"{a}: expected at least one grid value, got none")
        vals.append([_chan(v, m, a) for v in seq])
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*vals)]


def _random_scales(axes, n: int, m: int, seed: int, log: bool, per_channel: bool):
    """Per-axis draws (n, m) from ``numpy`` generators seeded by ``[seed, crc32(axis)]``."""
    out = {}
    for a, spec in axes.items():
        if isinstance(spec, (int, float, np.integer, np.floating, np.ndarray)):
            out[a] = np.broadcast_to(_chan(spec, m, a), (n, m)).copy()
            continue
        if not isinstance(spec, Sequence) or len(spec) != 2:
            raise ValueError(f"{a}: expected a value or a (lo, hi) range, got {spec!r}")
        lo, hi = _chan(spec[0], m, a), _chan(spec[1], m, a)
        if not np.all(lo <= hi) or (log and np.any(lo <= 0)):
            raise ValueError(
                f"{a}: expected {'0 < ' if log else ''}lo <= hi, got ({lo.tolist()}, {hi.tolist()})"
            )
        gen = np.random.default_rng([int(seed), zlib.crc32(a.encode())])
        u = gen.random((n, m if per_channel or np.ndim(spec[0]) or np.ndim(spec[1]) else 1))
        u = np.broadcast_to(u, (n, m))
        out[a] = np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo))) if log else lo + u * (hi - lo)
    return out


def _check_n(kind: str, n) -> None:
    if kind not in ("grid", "random"):
        raise ValueError(f"kind: expected 'grid' or 'random', got {kind!r}")
    if kind == "random" and (isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1):
        raise ValueError(f"n: expected an int >= 1 for kind='random', got {n!r}")


def _fmt(v) -> str:
    v = np.asarray(v, float)
    return f"{v[0]:.3g}" if np.all(v == v[0]) else "[" + ",".join(f"{x:.3g}" for x in v) + "]"


def _stack(ws: list) -> Weights:
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *ws)


_CODES = (
    ("unstable delay-free", "unstable_delay_free"),
    ("unstable frozen loop with delay", "unstable_with_delay"),
    ("lightly damped", "lightly_damped"),
    ("rate-limit", "rate_limit"),
    ("ill-posed", "ill_posed"),
)


def _code(reason: str) -> str:
    if not reason:
        return ""
    for key, code in _CODES:
        if key in reason:
            return code
    return "weights" if reason.startswith("weights") else "screen"


# ----------------------------------------------------------------------------------------------
# Family "pid": §6.2's stabilising PIDs mapped to NPGMV weights
# ----------------------------------------------------------------------------------------------


def _pid_gain_family(kind, n, seed, m, kp, ki, kd, tf, log, per_channel) -> PIDGains:
    if kind == "random":
        return pid_random(seed, n, m, kp=kp, ki=ki, kd=kd, tf=tf, log=log, per_channel=per_channel)
    rows = _grid_rows({"kp": kp, "ki": ki, "kd": kd, "tf": tf}, m)
    return stack_gains([pid_gains(r["kp"], r["ki"], r["kd"], r["tf"], m=m) for r in rows], m)


def pid_candidates(
    *,
    model,
    theta,
    Ts: float,
    beta: int,
    horizon: int,
    delay: int,
    profile=None,
    kind: str = "random",
    n: int = 32,
    seed: int = 0,
    kp=(10.0, 1000.0),
    ki=0.0,
    kd=0.0,
    tf=0.0,
    log: bool = True,
    per_channel: bool = True,
    start: PIDGains | None = None,
    form: str | None = None,
    scaling: str = "gain",
    control: str = "fc",
    screen: str = "delay_free",
    x0=None,
    points=None,
    zeta_min: float = 0.01,
    rate_limit=None,
    reference=None,
    amplitude_factor: float = 0.5,
    keep_start: bool = True,
    dtype=None,
) -> CandidateSet:
    """§6.2's candidates: PIDs that stabilise the frozen plant, mapped to NPGMV weights.

    Args:
      model: the NPGMV's ``StateDependentModel`` (through term exposed where the plant has none:
        :func:`npgmv_jax.transforms.expose_through_term`); ``theta`` its nominal parameters.
      Ts: sample time. beta: 0 or 1. horizon: N. profile: the control profile (None: a move
        every sample). delay: the NPGMV's delay ``k`` (plant delay plus relative degree), used
        by the strict screen.
      kind: ``"random"`` (``n`` draws from ``seed``) or ``"grid"`` (Cartesian product).
      kp, ki, kd, tf: per-channel gains: ranges ``(lo, hi)`` / fixed values (random) or value
        lists (grid); see the module docstring. ``log``, ``per_channel``: random draws.
      start: an extra first candidate (e.g. the baseline PD), labelled ``"start"``; with
        ``keep_start`` it is kept even if the screen drops it (its verdict is recorded).
      form, scaling, control: as :func:`tuning.pid.pid_weights` (``form=None``: the absolute form
        for beta = 1; ``scaling="gain"``: the first-move-gain matching for N > 0).
      screen: ``"delay_free"`` (§6.2: delay 0 at the nominal point; with ``rate_limit`` also the
        describing-function test of the *delay-free* loop at every point, against the linear
        loop's command peak under ``reference`` times ``amplitude_factor``: the loop an NPGMV
        that is told the clipped input closes around the rate limiter), ``"strict"`` (the PID as
        a baseline runs it: also the loop delay ``delay`` at every point of ``points``, the
        damping floor ``zeta_min`` and, with ``rate_limit``, the describing-function test with
        the delay) or ``"none"``. Measured on the arm (``examples/screen_hit_rate.py``, 100
        PDs): for the PID-derived NPGMV without limits every ``delay_free`` survivor stayed
        bounded (N = 0 and N = 40); with a 15 N m/sample rate limit ``delay_free`` alone kept
        58 (N = 0) / 13 (N = 40) that diverged, ``delay_free`` with ``rate_limit`` kept 23 / 1
        that diverged and dropped 0 / 23 that stayed bounded; ``strict`` predicts the PD's own
        loop (no kept PD diverged) but drops most PIDs whose NPGMV is fine.
      x0: nominal operating point (n0,) of ``model`` (default zeros); ``points``: further
        operating points (list of (n0,)) for the strict screen.
      dtype: float dtype of the weights (default JAX's).

    Returns:
      :class:`CandidateSet` (``family="pid"``); descriptors ``kp, ki, kd, tf`` (C, m). Raises
      ``ValueError`` for bad arguments or when no candidate survives.
    """
    _check_n(kind, n)
    if screen not in ("delay_free", "strict", "none"):
        raise ValueError(f"screen: expected 'delay_free', 'strict' or 'none', got {screen!r}")
    m = model.m
    G = _pid_gain_family(kind, n, seed, m, kp, ki, kd, tf, log, per_channel)
    labels = [
        f"kp={_fmt(G.kp[i])} ki={_fmt(G.ki[i])} kd={_fmt(G.kd[i])}" for i in range(G.kp.shape[0])
    ]
    if start is not None:
        s0 = pid_gains(*start, m=m)
        G = PIDGains(*(np.concatenate([s[None], x]) for s, x in zip(s0, G, strict=True)))
        labels = ["start"] + labels
    C = G.kp.shape[0]
    mats0 = frozen_matrices(model, theta, x0)
    screens = {}
    reasons = [""] * C
    if screen != "none":
        screens["delay_free"] = screen_delay_free(mats0, G, Ts)
        reasons = list(screens["delay_free"].reason)
    if screen == "strict" or (screen == "delay_free" and rate_limit is not None):
        pts = [mats0] + [frozen_matrices(model, theta, p) for p in (points or [])]
        name = "strict" if screen == "strict" else "delay_free_rate"
        st = screen_strict(
            pts, G, Ts, delay=delay if screen == "strict" else 0,
            zeta_min=zeta_min if screen == "strict" else 0.0, rate_limit=rate_limit,
            reference=reference, amplitude_factor=amplitude_factor,
        )  # fmt: skip
        screens[name] = st
        reasons = [a or b for a, b in zip(reasons, st.reason, strict=True)]
    integral, derivative = bool(np.any(G.ki != 0)), bool(np.any(G.kd != 0))
    ws, kept, records = [], [], []
    for i in range(C):
        g = PIDGains(*(x[i] for x in G))
        reason = reasons[i]
        screened = bool(reason)
        w = None
        if not screened or (i == 0 and start is not None and keep_start):
            try:
                w = pid_start_weights(
                    model, theta, g, Ts=Ts, beta=beta, horizon=horizon, profile=profile,
                    form=form, x0=x0, scaling=scaling, control=control, integral=integral,
                    derivative=derivative, dtype=dtype,
                )  # fmt: skip
            except ValueError as err:
                reason = reason or f"weights: {err}"
        rec = {"label": labels[i], "kept": w is not None, "reason": reason, "code": _code(reason)}
        rec.update({f: np.asarray(getattr(g, f), float).tolist() for f in PIDGains._fields})
        for name, sr in screens.items():
            rec[f"rho_{name}"] = float(sr.rho[i])
            if sr.zeta is not None:
                rec["zeta"] = float(sr.zeta[i])
            if sr.rate_amplitude is not None:
                rec["rate_amplitude"] = float(sr.rate_amplitude[i])
                rec["command_peak"] = float(sr.command_peak[i])
        records.append(rec)
        if w is not None:
            ws.append(Weights(w.Pc, w.Fc, w.lam))
            kept.append(i)
    if not kept:
        raise ValueError(f"pid_candidates: all {C} candidates were dropped ({_summary(records)})")
    idx = np.asarray(kept)
    return CandidateSet(
        family="pid",
        weights=_stack(ws),
        labels=[labels[i] for i in kept],
        descriptors={f: np.asarray(getattr(G, f))[idx] for f in PIDGains._fields},
        n_generated=C,
        n_screened_out=C - len(kept),
        dropped=_summary(records),
        records=records,
        screen=screens or None,
    )


def _summary(records) -> dict:
    out: dict[str, int] = {}
    for r in records:
        if not r["kept"]:
            out[r["code"]] = out.get(r["code"], 0) + 1
    return out


# ----------------------------------------------------------------------------------------------
# Family "gpc_weights": error-weighting shapes and scales with F0 = 0
# ----------------------------------------------------------------------------------------------


def gpc_candidates(
    *,
    m: int,
    nv: int,
    Ts: float | None = None,
    Pc: ErrorWeighting | None = None,
    lam=0.1,
    kind: str = "random",
    n: int = 32,
    seed: int = 0,
    kp=None,
    ki=0.0,
    kd=0.0,
    tf=0.0,
    error_scale=None,
    lambda_scale=None,
    log: bool = True,
    per_channel: bool = True,
    include_base: bool = True,
    screen_fn: Callable[[Weights], tuple[np.ndarray, list]] | None = None,
    dtype=None,
) -> CandidateSet:
    """GPC-cost candidates (``Fc = 0``): error weightings and move weights.

    Args:
      m: channels; nv: moves (rows of ``Lambda``).
      Ts: sample time (needed with ``kp``).
      Pc: the base error weighting (used when ``kp`` is None; scaled by ``error_scale``).
      lam: base ``Lambda``: scalar, (nv,) or (nv, m) (scaled by ``lambda_scale``).
      kind, n, seed, log, per_channel: as :func:`pid_candidates`.
      kp, ki, kd, tf: PID gains of ``Pc = K`` (absolute form, the transfer function an explicit
        ``F0`` config builds); None: use ``Pc``.
      error_scale, lambda_scale: per-channel multipliers of ``Pc``'s output rows and of
        ``Lambda``'s columns (ranges / values as the gains; None: 1).
      include_base: the unscaled base (``Pc``, ``lam``) as a first candidate ``"start"`` (only
        when ``kp`` is None).
      screen_fn: optional ``weights (C, ...) -> (keep (C,) bool, reasons (C,) str)`` pruning the
        stacked candidates (e.g. a frozen-loop screen of the whole NPGMV loop).

    Returns:
      :class:`CandidateSet` (``family="gpc_weights"``); descriptors: the drawn axes.
    """
    _check_n(kind, n)
    if kp is None and Pc is None:
        raise ValueError("Pc: expected a base error weighting when kp is None, got None")
    if kp is not None and Ts is None:
        raise ValueError("Ts: expected the sample time with kp (Pc = K), got None")
    dt = dtype or jnp.zeros(()).dtype
    lam0 = np.asarray(lam, float)
    lam0 = np.broadcast_to(lam0[:, None] if lam0.ndim == 1 else lam0, (nv, m)).astype(float)
    axes = {"kp": kp, "ki": ki, "kd": kd, "tf": tf} if kp is not None else {}
    for a, v in (("error_scale", error_scale), ("lambda_scale", lambda_scale)):
        if v is not None:
            axes[a] = v
    if not axes:
        rows = [{}]
    elif kind == "grid":
        rows = _grid_rows(axes, m)
    else:
        draws = _random_scales(
            {a: v for a, v in axes.items() if a not in ("kp", "ki", "kd", "tf")},
            n, m, seed, log, per_channel,
        )  # fmt: skip
        if kp is not None:
            G = pid_random(seed, n, m, kp=kp, ki=ki, kd=kd, tf=tf, log=log, per_channel=per_channel)
            draws.update({f: np.asarray(getattr(G, f)) for f in PIDGains._fields})
        rows = [{a: draws[a][i] for a in draws} for i in range(n)]
    base_first = include_base and kp is None and axes
    if base_first:
        rows = [{}] + rows
    Fc0 = ControlWeighting(
        jnp.zeros((0, 0), dt), jnp.zeros((0, m), dt), jnp.zeros((m, 0), dt), jnp.zeros((m, m), dt)
    )
    integral = kp is not None and bool(np.any([np.any(r.get("ki", 0) != 0) for r in rows]))
    derivative = kp is not None and bool(np.any([np.any(r.get("kd", 0) != 0) for r in rows]))
    ws, labels = [], []
    for i, r in enumerate(rows):
        if kp is not None:
            g = pid_gains(r["kp"], r.get("ki", 0.0), r.get("kd", 0.0), r.get("tf", 0.0), m=m)
            P = pid_error_weighting(
                g, Ts, form="absolute", integral=integral, derivative=derivative, dtype=dt
            )
        else:
            P = ErrorWeighting(*(jnp.asarray(x, dt) for x in Pc))
        e = jnp.asarray(r.get("error_scale", np.ones(m)), dt)
        P = P._replace(Cp=P.Cp * e[:, None], Ep=P.Ep * e[:, None])
        L = jnp.asarray(lam0 * r.get("lambda_scale", np.ones(m))[None, :], dt)
        ws.append(Weights(P, Fc0, L))
        labels.append(
            "start" if (base_first and i == 0) else " ".join(f"{a}={_fmt(v)}" for a, v in r.items())
        )
    W = _stack(ws)
    C = len(rows)
    keep, reasons = np.ones(C, bool), [""] * C
    if screen_fn is not None:
        keep, reasons = screen_fn(W)
        keep = np.asarray(keep, bool).reshape(C)
        reasons = [str(x) for x in reasons]
    records = [
        {"label": labels[i], "kept": bool(keep[i]), "reason": reasons[i], "code": _code(reasons[i])}
        for i in range(C)
    ]
    idx = np.flatnonzero(keep)
    if idx.size == 0:
        raise ValueError(f"gpc_candidates: all {C} candidates were dropped by screen_fn")
    desc = {a: np.stack([np.broadcast_to(r.get(a, np.nan), (m,)) for r in rows])[idx] for a in axes}
    return CandidateSet(
        family="gpc_weights",
        weights=jax.tree_util.tree_map(lambda x: x[idx], W),
        labels=[labels[i] for i in idx],
        descriptors=desc,
        n_generated=C,
        n_screened_out=int(C - idx.size),
        dropped=_summary(records),
        records=records,
        screen=None,
    )


register_family("pid", pid_candidates)
register_family("gpc_weights", gpc_candidates)
