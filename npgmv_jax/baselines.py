"""Baseline controllers with the same ``(init, step)`` interface as NPGMV: discrete PID / PD.

``K(z^-1) = kp + ki Ts/(1 - z^-1) + kd (1 - z^-1)/(Ts + tf (1 - z^-1))`` per channel on the error
``e(t) = r(t) - zm(t)`` (the observation is the measured output), as in the paper's comparison.
Optional amplitude and rate limits on the controller's own output (the closed loop applies the
actuator limits too).

It satisfies :class:`npgmv_jax.protocols.LoopController` (``correct_applied`` is ``None``: the PID
takes no anti-windup information). Health: a non-finite observation or reference sets the status
bits ``measurement_nonfinite`` / ``reference_nonfinite`` of :mod:`npgmv_jax.control` and the step
holds its last output with its state unchanged (the integrator is not fed a NaN).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from .control.health import MEASUREMENT_NONFINITE, REFERENCE_NONFINITE


class PIDParams(NamedTuple):
    kp: Any  # (m,)
    ki: Any  # (m,)
    kd: Any  # (m,)
    tf: Any  # (m,) derivative filter time constant (0: plain backward difference)


class PIDState(NamedTuple):
    integ: Any  # (m,)  integral of the error (times Ts)
    e_prev: Any  # (m,)
    dfilt: Any  # (m,)  filtered derivative
    u_prev: Any  # (m,)
    t: Any  # ()


class PIDDiagnostics(NamedTuple):
    e: Any  # (m,) error used
    v: Any  # (m,) unclipped output
    residual: Any = 0.0  # () nothing is solved
    qp_status: Any = 0  # () no QP
    max_violation: Any = 0.0  # ()
    status: Any = 0  # () int32 health bits (see the module docstring)


@dataclass(frozen=True)
class PIDController:
    """A discrete PID per channel. ``step(params, state, observation, r_preview) -> (u, state, d)``."""

    Ts: float
    m: int
    u_min: Any = None
    u_max: Any = None
    du_max: Any = None
    derivative_on: str = "error"  # "error": d(r - y)/dt, "measurement": -dy/dt (no set-point kick)

    preview_length = 1
    correct_applied = None  # no anti-windup information taken (LoopController protocol)

    def make_params(self, kp, ki=0.0, kd=0.0, tf=0.0, dtype=None) -> PIDParams:
        dt = dtype or jnp.zeros(()).dtype
        vals = {}
        for name, v in (("kp", kp), ("ki", ki), ("kd", kd), ("tf", tf)):
            a = np.broadcast_to(np.asarray(v, float), (self.m,))
            if not np.all(np.isfinite(a)):
                raise ValueError(f"pid.{name}: expected finite values, got {a.tolist()!r}")
            vals[name] = jnp.asarray(a, dt)
        if np.any(np.asarray(vals["tf"]) < 0):
            raise ValueError(f"pid.tf: expected >= 0, got {np.asarray(vals['tf']).tolist()!r}")
        return PIDParams(**vals)

    def init(self, params: PIDParams, x0_hat=None, P0=None, u_prev=None, u0_prev=None):
        dt = params.kp.dtype
        z = jnp.zeros(self.m, dt)
        u_prev = z if u_prev is None else jnp.asarray(u_prev, dt)
        return PIDState(z, z, z, u_prev, jnp.zeros((), jnp.int32))

    def step(self, params: PIDParams, state: PIDState, observation, r_preview, signals=None):
        r_t = jnp.asarray(r_preview).reshape(-1, self.m)[0]
        obs = jnp.asarray(observation)
        obs_ok = jnp.all(jnp.isfinite(obs))
        ref_ok = jnp.all(jnp.isfinite(r_t))
        ok = obs_ok & ref_ok
        obs = jnp.where(ok, obs, jnp.zeros((), obs.dtype))  # safe values (double where)
        r_t = jnp.where(ok, r_t, jnp.zeros((), r_t.dtype))
        e = r_t - obs
        Ts = self.Ts
        integ = state.integ + Ts * e
        # filtered derivative: d = (tf d_prev + (e - e_prev)) / (Ts + tf); first step: no kick.
        # On the measurement, e_prev stores -y so that the same difference gives -dy.
        sig = e if self.derivative_on == "error" else -jnp.asarray(obs, e.dtype)
        first = state.t == 0
        de = jnp.where(first, 0.0, sig - state.e_prev)
        dfilt = (params.tf * state.dfilt + de) / (Ts + params.tf)
        v = params.kp * e + params.ki * integ + params.kd * dfilt
        u = v
        if self.du_max is not None:
            du = jnp.asarray(self.du_max, u.dtype)
            u = jnp.clip(u, state.u_prev - du, state.u_prev + du)
        if self.u_min is not None or self.u_max is not None:
            lo = -jnp.inf if self.u_min is None else jnp.asarray(self.u_min, u.dtype)
            hi = jnp.inf if self.u_max is None else jnp.asarray(self.u_max, u.dtype)
            u = jnp.clip(u, lo, hi)
        new = PIDState(integ, sig, dfilt, u, state.t + 1)
        new = PIDState(*(jnp.where(ok, a, b) for a, b in zip(new, state, strict=True)))
        new = new._replace(t=state.t + 1)
        status = jnp.where(obs_ok, 0, MEASUREMENT_NONFINITE) | jnp.where(
            ref_ok, 0, REFERENCE_NONFINITE
        )
        zero = jnp.zeros((), u.dtype)
        diag = PIDDiagnostics(e, v, zero, jnp.zeros((), jnp.int32), zero, status.astype(jnp.int32))
        return new.u_prev, new, diag


def make_pid(
    Ts: float, m: int, *, u_min=None, u_max=None, du_max=None, derivative_on: str = "error"
) -> PIDController:
    """A diagonal discrete PID/PD baseline (see module docstring).

    ``derivative_on``: ``"error"`` differentiates ``e = r - y``; ``"measurement"`` only ``-y``.
    """
    if derivative_on not in ("error", "measurement"):
        raise ValueError(f"derivative_on: expected 'error' or 'measurement', got {derivative_on!r}")
    if not (isinstance(Ts, (int, float)) and Ts > 0):
        raise ValueError(f"Ts: expected float > 0, got {Ts!r}")
    if isinstance(m, bool) or not isinstance(m, int) or m < 1:
        raise ValueError(f"m: expected int >= 1, got {m!r}")
    return PIDController(float(Ts), m, u_min, u_max, du_max, derivative_on)
