"""Reference signals ``r(t)`` from a config's ``scenario.reference`` (a registry by ``kind``).

Every generator returns ``(n_rows, r)`` values in the outputs' *display* units, one row per sample
``t = 0, Ts, 2 Ts, ...``; :func:`reference_signal` converts them to model units with the plant's
output channels (``relative: true``: the values are changes from the operating point, so the
display offset is not applied). A new kind is one function and one :func:`register_reference` call (plus its
config model in :mod:`experiments.config.schema`).

- ``waypoints``: per output ``[time_s, value]`` waypoints, held (``step``) or ramped (``linear``),
  then smoothed by a first-order filter ``rf(t) = a rf(t-1) + (1 - a) r(t)``, ``a = exp(-Ts/tau)``.
- ``point_to_point``: from each ``[t_i, target_i]`` a minimum-jerk move of ``move_time`` seconds,
  ``r = r0 + (target - r0) (10 s^3 - 15 s^4 + 6 s^5)``, ``s = (t - t_i)/move_time``, from the value
  the reference has at ``t_i``: smooth in position, velocity and acceleration.
- ``periodic``: ``offset + a(t) amplitude (sin(2 pi t/period + phase) - sin(phase))``, starting at
  ``offset``, the amplitude ramped in by the same quintic, ``a(t) = q(t/ramp)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from experiments.config.types import broadcast

__all__ = ["reference_signal", "register_reference"]

_KINDS: dict[str, Callable] = {}


def register_reference(kind: str, fn: Callable) -> None:
    """Register ``fn(cfg, Ts, n_rows, r) -> (n_rows, r)`` display-unit values for ``kind``."""
    _KINDS[kind] = fn


def _quintic(s):
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def _waypoints(cfg, Ts, n_rows, r):
    t = np.arange(n_rows) * Ts
    raw = np.zeros((n_rows, r))
    first = np.zeros(r)
    for j, points in enumerate(broadcast(cfg.waypoints, r)):
        pts = sorted(points)
        ts = np.array([p[0] for p in pts])
        vs = np.array([p[1] for p in pts])
        first[j] = vs[0]
        if cfg.interpolation == "linear":
            raw[:, j] = np.interp(t, ts, vs)
        else:
            idx = np.searchsorted(ts, t, side="right") - 1
            raw[:, j] = np.where(idx >= 0, vs[np.clip(idx, 0, None)], vs[0])
    if cfg.smoothing <= 0:
        return raw
    a = math.exp(-Ts / cfg.smoothing)
    out = np.empty_like(raw)
    out[0] = first
    for i in range(1, n_rows):
        out[i] = a * out[i - 1] + (1 - a) * raw[i]
    return out


def _point_to_point(cfg, Ts, n_rows, r):
    t = np.arange(n_rows) * Ts
    out = np.zeros((n_rows, r))
    for j, points in enumerate(broadcast(cfg.points, r)):
        pts = sorted(points)
        y = np.full(n_rows, pts[0][1])
        for t0, target in pts[1:]:
            start = np.interp(t0, t, y)  # the value the moves so far give at t0
            y = np.where(t >= t0, start + (target - start) * _quintic((t - t0) / cfg.move_time), y)
        out[:, j] = y
    return out


def _periodic(cfg, Ts, n_rows, r):
    t = np.arange(n_rows) * Ts
    amp, per = broadcast(cfg.amplitude, r), broadcast(cfg.period, r)
    ph, off = broadcast(cfg.phase_deg, r), broadcast(cfg.offset, r)
    ramp = _quintic(t / cfg.ramp) if cfg.ramp > 0 else np.ones_like(t)
    out = np.zeros((n_rows, r))
    for j in range(r):
        phase = math.radians(ph[j])
        out[:, j] = off[j] + ramp * amp[j] * (
            np.sin(2 * math.pi * t / per[j] + phase) - math.sin(phase)
        )
    return out


register_reference("waypoints", _waypoints)
register_reference("point_to_point", _point_to_point)
register_reference("periodic", _periodic)


def reference_signal(scn, plant, n_rows: int) -> np.ndarray:
    """``(n_rows, r)`` reference in model units for ``scenario`` on ``plant``."""
    ref = scn.reference
    disp = _KINDS[ref.kind](ref, scn.Ts, n_rows, plant.r)
    return np.stack(
        [c.from_display(disp[:, j], spread=ref.relative) for j, c in enumerate(plant.outputs)],
        axis=1,
    )
