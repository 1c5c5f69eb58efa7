"""Closed-loop rollouts: true plant + estimator + controller as one pure ``lax.scan``.

The true plant is separate from the controller's model (its own parameters, integrated by RK4
with sub-steps and a zero-order hold on the control, or a discrete map). Actuator amplitude and
rate limits act at the plant input; a coloured torque/process disturbance, a constant (or step)
input disturbance and white measurement noise are drawn from ``jax.random`` keys inside the scan
(``fold_in(key, t)``, so memory does not grow with the horizon). A rollout is a single-sample
function: batch it with ``jax.vmap`` (see :func:`batched`).

Divergence (non-finite or out-of-bound state or control) is detected per sample; once a sample
diverges its state is frozen and the flag and the step it happened at are reported, so its
metrics are never silently averaged with the others.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .control import preview_window
from .simulate import ContinuousPlant, DiscretePlant, plant_step


class SimParams(NamedTuple):
    """Traced parameters of a rollout (vmap over any leaf)."""

    theta: Any  # true-plant parameters
    x_init: Any  # (nx,) initial true state
    w_std: Any  # (nw,) stationary std of the coloured process disturbance
    w_pole: Any  # (nw,) pole a of w(t+1) = a w(t) + sqrt(1 - a^2) std xi(t)
    w_const: Any  # (nw,) constant input disturbance (added to w), e.g. a load torque
    v_std: Any  # (ny,) measurement-noise std
    u_min: Any  # (m,) actuator amplitude limits (-inf: none)
    u_max: Any  # (m,)
    du_max: Any  # (m,) actuator rate limit per sample (inf: none)


def sim_params(
    plant,
    theta,
    x_init=None,
    *,
    w_std=0.0,
    w_pole=0.0,
    w_const=0.0,
    v_std=0.0,
    u_min=-np.inf,
    u_max=np.inf,
    du_max=np.inf,
    dtype=None,
) -> SimParams:
    """Validated :class:`SimParams` with broadcasting of scalars (raises ``ValueError``)."""
    dt = dtype or jnp.zeros(()).dtype
    nw = plant.nw

    def vec(name, v, n, lo=None, hi=None, finite=True):
        a = np.broadcast_to(np.asarray(v, float), (n,)).copy()
        if np.any(np.isnan(a)) or (finite and not np.all(np.isfinite(a))):
            raise ValueError(f"sim.{name}: expected finite values, got {a.tolist()!r}")
        if lo is not None and np.any(a < lo):
            raise ValueError(f"sim.{name}: expected values >= {lo}, got {a.tolist()!r}")
        if hi is not None and np.any(a >= hi):
            raise ValueError(f"sim.{name}: expected values < {hi}, got {a.tolist()!r}")
        return jnp.asarray(a, dt)

    x_init = np.zeros(plant.nx) if x_init is None else x_init
    p = SimParams(
        theta=jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt), theta),
        x_init=vec("x_init", x_init, plant.nx),
        w_std=vec("w_std", w_std, nw, lo=0.0),
        w_pole=vec("w_pole", w_pole, nw, lo=0.0, hi=1.0),
        w_const=vec("w_const", w_const, nw),
        v_std=vec("v_std", v_std, plant.ny, lo=0.0),
        u_min=vec("u_min", u_min, plant.m, finite=False),
        u_max=vec("u_max", u_max, plant.m, finite=False),
        du_max=vec("du_max", du_max, plant.m, lo=0.0, finite=False),
    )
    if np.any(np.asarray(p.u_min) > np.asarray(p.u_max)):
        raise ValueError(
            f"sim.u_min: expected <= u_max, got {np.asarray(p.u_min).tolist()} > "
            f"{np.asarray(p.u_max).tolist()}"
        )
    return p


class Metrics(NamedTuple):
    """Summary of one rollout (memory O(1) in the horizon)."""

    rms_error: Any  # (ny,)  RMS of r - y over the counted samples
    u_mean: Any  # (m,)
    u_std: Any  # (m,)      standard deviation of the applied control
    max_rate: Any  # (m,)   max |u(t) - u(t-1)| applied
    max_cmd_rate: Any  # (m,) max |Δu| commanded by the controller
    clip_fraction: Any  # () fraction of steps where a limit clipped the command
    diverged: Any  # ()     bool
    diverged_at: Any  # ()  first step of divergence (-1: none)
    max_residual: Any  # () largest optimality residual of the controller (0 if none)
    qp_failures: Any  # ()  steps whose QP did not report status 0
    max_violation: Any  # () largest hard-constraint violation reported by the controller


class Trajectory(NamedTuple):
    """Full trajectories (record="full")."""

    x: Any  # (T, nx)   true state at t
    y: Any  # (T, ny)   controlled output at t
    r: Any  # (T, ny)   reference at t
    u: Any  # (T, m)    control applied over [t, t+1)
    u_cmd: Any  # (T, m)  commanded control
    zm: Any  # (T, ny)  observation
    residual: Any  # (T,)  controller's optimality residual (0 if none)
    qp_status: Any  # (T,) controller's QP status (0 solved / unconstrained; 0 if none)


class RolloutResult(NamedTuple):
    metrics: Metrics
    trajectory: Any  # Trajectory or None


@dataclass(frozen=True)
class ClosedLoop:
    """Static description of a closed loop; call :meth:`rollout` (jittable, vmappable)."""

    plant: ContinuousPlant | DiscretePlant
    controller: Any  # anything with init/step (NPGMV Controller, PIDController)
    Ts: float
    steps: int
    substeps: int = 1
    io_delay: int = 0  # extra transport delay of the true plant (samples)
    observe: Callable | None = None  # (x, theta, zm) -> controller observation (default zm)
    measure: Callable | None = None  # (x, theta) -> measured output (default plant.output)
    x_bound: Any = 1e6  # float, or a per-state tuple (nx,) of bounds on |x|
    u_bound: float = 1e9
    record: str = "metrics"  # "metrics" or "full"
    warmup: int = 0  # samples excluded from the metrics
    inform_controller: bool = True  # tell the controller the limited control (anti-windup)

    def __post_init__(self):
        for name, lo in (("steps", 1), ("substeps", 1), ("io_delay", 0), ("warmup", 0)):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
                raise ValueError(f"closed_loop.{name}: expected int >= {lo}, got {val!r}")
        if self.record not in ("metrics", "full"):
            raise ValueError(
                f"closed_loop.record: expected 'metrics' or 'full', got {self.record!r}"
            )
        if not self.Ts > 0:
            raise ValueError(f"closed_loop.Ts: expected float > 0, got {self.Ts!r}")
        if self.warmup >= self.steps:
            raise ValueError(
                f"closed_loop.warmup: expected < steps = {self.steps}, got {self.warmup}"
            )

    def rollout(self, sim: SimParams, ctrl_params, reference, key, ctrl_init_kwargs=None):
        """Simulate ``steps`` samples.

        Args:
          sim: :class:`SimParams` of the true plant and the disturbances.
          ctrl_params: the controller's params pytree.
          reference: (steps + L, ny) reference from t = 0 (L = the controller's preview length;
            shorter is padded by repeating the last row).
          key: a ``jax.random`` key (noise).
          ctrl_init_kwargs: extra keyword arguments of ``controller.init`` (static structure).

        Returns:
          :class:`RolloutResult`.
        """
        plant, ctrl = self.plant, self.controller
        dt = sim.x_init.dtype
        L = getattr(ctrl, "preview_length", 1)
        reference = jnp.asarray(reference, dt)
        m, nw, ny = plant.m, plant.nw, plant.ny
        measure = self.measure or plant.output
        cstate0 = ctrl.init(ctrl_params, **(ctrl_init_kwargs or {}))
        k_w, k_v = jax.random.split(key)

        def noise(k, t, n):
            return jax.random.normal(jax.random.fold_in(k, t), (n,), dt)

        w0 = (
            sim.w_std * jax.random.normal(jax.random.fold_in(key, 7), (nw,), dt)
            if nw
            else jnp.zeros(0, dt)
        )
        zeros_m = jnp.zeros(m, dt)
        carry0 = dict(
            x=sim.x_init,
            cs=cstate0,
            w=w0,
            u_prev=zeros_m,
            dbuf=jnp.zeros((self.io_delay, m), dt),
            div=jnp.zeros((), bool),
            div_at=-jnp.ones((), jnp.int32),
            se=jnp.zeros(ny, dt),
            su=zeros_m,
            su2=zeros_m,
            mr=zeros_m,
            mcr=zeros_m,
            clip=jnp.zeros((), dt),
            mres=jnp.zeros((), dt),
            qpf=jnp.zeros((), jnp.int32),
            mviol=jnp.zeros((), dt),
            cmd_prev=zeros_m,
            cnt=jnp.zeros((), dt),
        )

        def body(c, t):
            x = c["x"]
            y = plant.output(x, sim.theta)
            zm = measure(x, sim.theta) + sim.v_std * noise(k_v, t, ny)
            obs = zm if self.observe is None else self.observe(x, sim.theta, zm)
            r_prev = preview_window(reference, t, L)
            u_cmd, cs, diag = ctrl.step(ctrl_params, c["cs"], obs, r_prev)
            u_lim = jnp.clip(u_cmd, c["u_prev"] - sim.du_max, c["u_prev"] + sim.du_max)
            u_lim = jnp.clip(u_lim, sim.u_min, sim.u_max)
            if self.inform_controller and hasattr(ctrl, "correct_applied"):
                cs = ctrl.correct_applied(ctrl_params, cs, u_lim)
            if self.io_delay:
                u_plant = c["dbuf"][0]
                dbuf = jnp.concatenate([c["dbuf"][1:], u_lim[None]], axis=0)
            else:
                u_plant, dbuf = u_lim, c["dbuf"]
            w_in = c["w"] + sim.w_const
            x_next = plant_step(plant, sim.theta, x, u_plant, w_in, self.Ts, self.substeps)
            a = sim.w_pole
            w_next = (
                a * c["w"] + jnp.sqrt(1 - a**2) * sim.w_std * noise(k_w, t, nw) if nw else c["w"]
            )
            bad = (
                (~jnp.all(jnp.isfinite(x_next)))
                | jnp.any(jnp.abs(x_next) > jnp.asarray(self.x_bound, dt))
                | (~jnp.all(jnp.isfinite(u_cmd)))
                | (jnp.max(jnp.abs(u_cmd)) > self.u_bound)
            )
            div = c["div"] | bad
            keep = lambda new, old: jax.tree_util.tree_map(
                lambda a_, b_: jnp.where(div, b_, a_), new, old
            )
            counted = (t >= self.warmup) & ~div
            wgt = counted.astype(dt)
            e = reference[jnp.clip(t, 0, reference.shape[0] - 1)] - y
            rate = jnp.abs(u_lim - c["u_prev"])
            cmd_rate = jnp.abs(u_cmd - c["cmd_prev"])
            res = jnp.asarray(getattr(diag, "residual", 0.0), dt)
            qps = getattr(diag, "qp_status", None)
            viol = jnp.asarray(getattr(diag, "max_violation", 0.0), dt)
            nc = dict(
                x=keep(x_next, x),
                cs=keep(cs, c["cs"]),
                w=keep(w_next, c["w"]),
                u_prev=keep(u_lim, c["u_prev"]),
                dbuf=keep(dbuf, c["dbuf"]),
                div=div,
                div_at=jnp.where(bad & ~c["div"], t, c["div_at"]),
                se=c["se"] + wgt * e**2,
                su=c["su"] + wgt * u_lim,
                su2=c["su2"] + wgt * u_lim**2,
                mr=jnp.where(counted & (t > 0), jnp.maximum(c["mr"], rate), c["mr"]),
                mcr=jnp.where(counted & (t > 0), jnp.maximum(c["mcr"], cmd_rate), c["mcr"]),
                clip=c["clip"] + wgt * jnp.any(u_lim != u_cmd).astype(dt),
                mres=jnp.where(
                    counted, jnp.maximum(c["mres"], jnp.nan_to_num(res, nan=jnp.inf)), c["mres"]
                ),
                qpf=c["qpf"] + (counted & (qps != 0)).astype(jnp.int32)
                if qps is not None
                else c["qpf"],
                mviol=jnp.where(counted, jnp.maximum(c["mviol"], viol), c["mviol"]),
                cmd_prev=u_cmd,
                cnt=c["cnt"] + wgt,
            )
            out = None
            if self.record == "full":
                out = Trajectory(
                    x,
                    y,
                    reference[jnp.clip(t, 0, reference.shape[0] - 1)],
                    u_lim,
                    u_cmd,
                    zm,
                    res,
                    jnp.zeros((), jnp.int32) if qps is None else qps,
                )
            return nc, out

        c, traj = jax.lax.scan(body, carry0, jnp.arange(self.steps, dtype=jnp.int32))
        n = jnp.maximum(c["cnt"], 1.0)
        mean_u = c["su"] / n
        metrics = Metrics(
            rms_error=_safe_sqrt(c["se"] / n),
            u_mean=mean_u,
            u_std=_safe_sqrt(c["su2"] / n - mean_u**2),
            max_rate=c["mr"],
            max_cmd_rate=c["mcr"],
            clip_fraction=c["clip"] / n,
            diverged=c["div"],
            diverged_at=c["div_at"],
            max_residual=c["mres"],
            qp_failures=c["qpf"],
            max_violation=c["mviol"],
        )
        return RolloutResult(metrics, traj)


def _safe_sqrt(x):
    """sqrt with a finite (zero) gradient at 0 and clipping of tiny negative round-off."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def batched(rollout: Callable, in_axes) -> Callable:
    """``jax.jit(jax.vmap(rollout, in_axes))``: batch a rollout over Monte-Carlo samples."""
    return jax.jit(jax.vmap(rollout, in_axes=in_axes))
