"""PID gains for the paper's §6.2 tuning path: one candidate, a family, a grid or random draws.

:class:`PIDGains` holds per-channel discrete gains (``(m,)`` for one candidate, ``(C, m)`` for a
family); :func:`pid_gains`, :func:`stack_gains`, :func:`pid_grid` and :func:`pid_random` build
them with the arguments checked. :mod:`tuning.pid` maps them to NPGMV weightings (and
re-exports these names).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

__all__ = ["PIDGains", "pid_gains", "pid_grid", "pid_random", "stack_gains"]


class PIDGains(NamedTuple):
    """Per-channel discrete PID gains (one candidate ``(m,)``, or a family ``(C, m)``)."""

    kp: Any  # (m,) | (C, m) proportional gain
    ki: Any  # (m,) | (C, m) integral gain (K has ki Ts/(1 - z^-1))
    kd: Any  # (m,) | (C, m) derivative gain
    tf: Any  # (m,) | (C, m) derivative filter time constant (0: backward difference)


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

    Each of ``kp, ki, kd, tf`` is a fixed value (a scalar, or an (m,) ``np.ndarray``) or a
    ``(lo, hi)`` pair (any length-2 sequence) drawn
    log-uniformly (``log=True``, needs ``0 < lo <= hi``) or uniformly; ``lo`` and ``hi`` may each be
    a scalar or an (m,) per-channel bound. ``per_channel=True`` (or per-channel bounds) draws every
    channel independently; otherwise one uniform number per candidate is used on all channels.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected an int >= 1, got {n!r}")
    keys = jax.random.split(jax.random.PRNGKey(seed), 4)
    cols = {}
    for key, name, spec in zip(keys, ("kp", "ki", "kd", "tf"), (kp, ki, kd, tf), strict=True):
        if isinstance(spec, (int, float, np.integer, np.floating, np.ndarray)):
            try:
                cols[name] = np.broadcast_to(np.asarray(spec, float), (n, m)).copy()
            except ValueError:
                raise ValueError(
                    f"pid_random.{name}: expected a scalar or ({m},) fixed value, got {spec!r}"
                ) from None
            continue
        if not isinstance(spec, Sequence) or len(spec) != 2:
            raise ValueError(f"pid_random.{name}: expected a value or (lo, hi), got {spec!r}")
        try:
            lo = np.broadcast_to(np.asarray(spec[0], float), (m,))
            hi = np.broadcast_to(np.asarray(spec[1], float), (m,))
        except ValueError:
            raise ValueError(
                f"pid_random.{name}: expected scalar or ({m},) bounds, got {spec!r}"
            ) from None
        if not np.all(lo <= hi) or (log and np.any(lo <= 0)):
            raise ValueError(
                f"pid_random.{name}: expected {'0 < ' if log else ''}lo <= hi, "
                f"got ({lo.tolist()}, {hi.tolist()})"
            )
        indep = per_channel or np.ndim(spec[0]) > 0 or np.ndim(spec[1]) > 0
        shape = (n, m) if indep else (n, 1)
        uni = np.asarray(jax.random.uniform(key, shape), float)
        vals = np.exp(np.log(lo) + uni * (np.log(hi) - np.log(lo))) if log else lo + uni * (hi - lo)
        cols[name] = np.broadcast_to(vals, (n, m)).copy()
    return stack_gains([tuple(cols[f][i] for f in PIDGains._fields) for i in range(n)], m)
