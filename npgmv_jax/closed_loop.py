"""Closed-loop rollouts: true plant + estimator + controller as one pure ``lax.scan``.

The true plant is separate from the controller's model (its own parameters, integrated by RK4
with sub-steps and a zero-order hold on the control, or a discrete map). Actuator amplitude and
rate limits act at the plant input; a coloured torque/process disturbance, a constant (or step)
input disturbance and white measurement noise are drawn from ``jax.random`` keys inside the scan
(``fold_in(key, t)``, so memory does not grow with the horizon). A rollout is a single-sample
function: batch it with ``jax.vmap`` (see :func:`batched`).

Divergence (non-finite or out-of-bound state or control, or a controller step whose health status
has a bit of ``diverge_on`` set: by default the bits where the controller could not compute a
control and held the last one, see :mod:`npgmv_jax.control`) is detected per sample; once a sample
diverges its state is frozen and the flag and the step it happened at are reported, so its
metrics are never silently averaged with the others. The metrics count each status bit per sample
(``status_counts``) and the fraction of steps each input channel was changed by the actuator
limits (``clip_fraction``).

Gradients through diverging samples stay finite (``safe_gradients=True``, the default): the
controller step and the plant step are each wrapped (:func:`guarded_call`) so that, on a step
whose result is bad (the divergence test above), their derivatives are taken at safe inputs (the
rollout's initial state, a zero input) instead of at the point that overflowed: the
double-``where`` pattern applied where the bad value is made, so reverse-mode ``jax.grad`` of a
batch cost with diverging samples is finite and the diverged samples contribute exact zeros. The
primal values are unchanged, and a rollout that is not differentiated pays nothing; under
differentiation each wrapped call is evaluated twice (measured on the arm, batch 16: reverse mode
about 1.1x, forward mode with two directions about 1.35x the unwrapped time). Forward mode
(``jax.jvp``/``jax.jacfwd``) is NaN-free without the wrapping (the freezing selects discard bad
tangents), so a forward-mode-only user can pass ``safe_gradients=False``. Metric accumulations
use the same pattern (no ``0 * NaN``).

The controller is anything satisfying :class:`npgmv_jax.protocols.LoopController` (NPGMV, GPC,
the PID baseline): ``init``, ``step``, ``preview_length`` and ``correct_applied`` (or ``None``).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .control import preview_window
from .control.health import (
    ESTIMATE_NONFINITE,
    PARAMS_NONFINITE,
    REFERENCE_NONFINITE,
    SOLVE_NONFINITE,
    STATUS_BITS,
    all_finite,
)
from .protocols import LoopController, missing_members
from .simulate import ContinuousPlant, DiscretePlant, plant_step

# status bits that end a rollout as diverged by default: the controller could not compute a
# control (it held the last one); a non-finite measurement or a QP status alone does not
DIVERGE_ON = REFERENCE_NONFINITE | PARAMS_NONFINITE | SOLVE_NONFINITE | ESTIMATE_NONFINITE
STATUS_NAMES = tuple(STATUS_BITS)  # order of Metrics.status_counts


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
    clip_fraction: Any  # (m,) per input channel: fraction of counted steps the limits changed it
    diverged: Any  # ()     bool
    diverged_at: Any  # ()  first step of divergence (-1: none)
    max_residual: Any  # () largest optimality residual of the controller (0 if none)
    qp_failures: Any  # ()  steps whose QP did not report status 0
    max_violation: Any  # () largest hard-constraint violation reported by the controller
    clip_fraction_any: Any  # () fraction of counted steps where a limit changed any channel
    status_counts: Any  # (len(STATUS_NAMES),) int32 steps with each status bit set (see rollout)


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
    status: Any  # (T,)   controller's health status bits (0: healthy)


class _Env(NamedTuple):
    """Traced context of one rollout shared by every step."""

    sim: Any  # SimParams
    ctrl_params: Any
    reference: Any  # (T, ny)
    k_w: Any  # key of the process disturbance
    k_v: Any  # key of the measurement noise
    safe: Any  # safe inputs of the wrapped controller and plant steps (see guarded_call)


class RolloutResult(NamedTuple):
    metrics: Metrics
    trajectory: Any  # Trajectory or None


def _zero_tangent(t):
    return t if t.dtype == jax.dtypes.float0 else jnp.zeros_like(t)


def guarded_call(f: Callable, args: tuple, safe_args: tuple, ok_fn: Callable):
    """``f(*args)``, with its derivatives taken at ``safe_args`` (and zeroed) where
    ``ok_fn(f(*args))`` is False.

    The double-``where`` pattern for a value that becomes bad inside ``f``: the primal is
    ``f(*args)`` unchanged (a call that is not differentiated costs nothing extra); under
    ``jax.jvp`` / ``jax.grad`` the tangent map is the one at ``where(ok, args, safe_args)``, so no
    non-finite intermediate of a bad call enters the derivative. ``f`` must close over static
    values only; ``safe_args`` must give a finite evaluation (e.g. a rollout's initial state).
    """

    @jax.custom_jvp
    def call(args, safe_args):
        return f(*args)

    @call.defjvp
    def call_jvp(primals, tangents):
        args, safe_args = primals
        t_args = tangents[0]
        out = f(*args)
        ok = ok_fn(out)
        use = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), args, safe_args)

        def mask(t):
            return t if t.dtype == jax.dtypes.float0 else jnp.where(ok, t, jnp.zeros_like(t))

        t_use = jax.tree_util.tree_map(mask, t_args)
        _, t_out = jax.jvp(lambda *a: f(*a), tuple(use), tuple(t_use))
        return out, jax.tree_util.tree_map(mask, t_out)

    return call(tuple(args), tuple(safe_args))


@dataclass(frozen=True)
class ClosedLoop:
    """Static description of a closed loop; call :meth:`rollout` (jittable, vmappable)."""

    plant: ContinuousPlant | DiscretePlant
    controller: LoopController  # NPGMV Controller, PIDController, ... (npgmv_jax.protocols)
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
    diverge_on: int = DIVERGE_ON  # controller status bits that count as divergence
    safe_gradients: bool = True  # derivatives of bad steps at safe inputs (see module docstring)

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
        if not isinstance(self.controller, LoopController):
            raise ValueError(
                "closed_loop.controller: expected a controller with init, step, preview_length "
                "and correct_applied (npgmv_jax.protocols.LoopController), got "
                f"{type(self.controller).__name__} missing {missing_members(self.controller)}"
            )
        d = self.diverge_on
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
            raise ValueError(f"closed_loop.diverge_on: expected int bit mask >= 0, got {d!r}")

    # -------------------------------------------------------------------------- wrapped steps
    def _controller_step(self, params, cs, obs, r_prev, safe):
        step = self.controller.step
        if not self.safe_gradients:
            return step(params, cs, obs, r_prev)
        u_bound, mask = self.u_bound, int(self.diverge_on)

        def ok_fn(out):
            u, cs_new, diag = out
            status = jnp.asarray(diag.status, jnp.int32)
            return (
                all_finite((u, cs_new)) & (jnp.max(jnp.abs(u)) <= u_bound) & ((status & mask) == 0)
            )

        return guarded_call(step, (params, cs, obs, r_prev), (params, *safe["ctrl"]), ok_fn)

    def _plant_step(self, theta, x, u, w, safe):
        plant, Ts, sub = self.plant, self.Ts, self.substeps
        f = lambda th, x_, u_, w_: plant_step(plant, th, x_, u_, w_, Ts, sub)
        if not self.safe_gradients:
            return f(theta, x, u, w)
        x_bound = self.x_bound

        def ok_fn(x_next):
            bound = jnp.asarray(x_bound, x_next.dtype)
            return jnp.all(jnp.isfinite(x_next)) & ~jnp.any(jnp.abs(x_next) > bound)

        return guarded_call(f, (theta, x, u, w), (theta, *safe["plant"]), ok_fn)

    # -------------------------------------------------------------------------- rollout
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
          :class:`RolloutResult`. ``metrics.status_counts[i]`` counts the steps (warm-up
          included, up to and including the diverging step) whose controller status has the bit
          ``STATUS_NAMES[i]`` set.
        """
        plant, ctrl = self.plant, self.controller
        dt = sim.x_init.dtype
        L = ctrl.preview_length
        reference = jnp.asarray(reference, dt)
        measure = self.measure or plant.output
        cstate0 = ctrl.init(ctrl_params, **(ctrl_init_kwargs or {}))
        k_w, k_v = jax.random.split(key)
        nw = plant.nw
        w0 = (
            sim.w_std * jax.random.normal(jax.random.fold_in(key, 7), (nw,), dt)
            if nw
            else jnp.zeros(0, dt)
        )
        zm0 = measure(sim.x_init, sim.theta)
        obs0 = zm0 if self.observe is None else self.observe(sim.x_init, sim.theta, zm0)
        safe = dict(
            ctrl=(cstate0, obs0, preview_window(reference, 0, L)),
            plant=(sim.x_init, jnp.zeros(plant.m, dt), jnp.zeros_like(w0)),
        )
        env = _Env(sim, ctrl_params, reference, k_w, k_v, safe)
        body = functools.partial(self._body, env)
        c, traj = jax.lax.scan(
            body, self._carry0(sim, cstate0, w0), jnp.arange(self.steps, dtype=jnp.int32)
        )
        return RolloutResult(self._metrics(c), traj)

    def _carry0(self, sim: SimParams, cstate0, w0) -> dict:
        plant = self.plant
        dt = sim.x_init.dtype
        zeros_m = jnp.zeros(plant.m, dt)
        return dict(
            x=sim.x_init,
            cs=cstate0,
            w=w0,
            u_prev=zeros_m,
            dbuf=jnp.zeros((self.io_delay, plant.m), dt),
            div=jnp.zeros((), bool),
            div_at=-jnp.ones((), jnp.int32),
            se=jnp.zeros(plant.ny, dt),
            su=zeros_m,
            su2=zeros_m,
            mr=zeros_m,
            mcr=zeros_m,
            clip=zeros_m,
            clip_any=jnp.zeros((), dt),
            mres=jnp.zeros((), dt),
            qpf=jnp.zeros((), jnp.int32),
            mviol=jnp.zeros((), dt),
            stat=jnp.zeros(len(STATUS_NAMES), jnp.int32),
            cmd_prev=zeros_m,
            cnt=jnp.zeros((), dt),
        )

    def _body(self, env: _Env, c: dict, t):
        """One sample of the loop: measure, control, limit, plant, divergence, metrics."""
        plant, ctrl, sim = self.plant, self.controller, env.sim
        dt = sim.x_init.dtype
        reference = env.reference
        measure = self.measure or plant.output

        def noise(k, n):
            return jax.random.normal(jax.random.fold_in(k, t), (n,), dt)

        x = c["x"]
        y = plant.output(x, sim.theta)
        zm = measure(x, sim.theta) + sim.v_std * noise(env.k_v, plant.ny)
        obs = zm if self.observe is None else self.observe(x, sim.theta, zm)
        r_prev = preview_window(reference, t, ctrl.preview_length)
        u_cmd, cs, diag = self._controller_step(env.ctrl_params, c["cs"], obs, r_prev, env.safe)
        u_lim = jnp.clip(u_cmd, c["u_prev"] - sim.du_max, c["u_prev"] + sim.du_max)
        u_lim = jnp.clip(u_lim, sim.u_min, sim.u_max)
        if self.inform_controller and ctrl.correct_applied is not None:
            cs = ctrl.correct_applied(env.ctrl_params, cs, u_lim)
        if self.io_delay:
            u_plant = c["dbuf"][0]
            dbuf = jnp.concatenate([c["dbuf"][1:], u_lim[None]], axis=0)
        else:
            u_plant, dbuf = u_lim, c["dbuf"]
        w_in = c["w"] + sim.w_const
        x_next = self._plant_step(sim.theta, x, u_plant, w_in, env.safe)
        a = sim.w_pole
        w_next = (
            a * c["w"] + jnp.sqrt(1 - a**2) * sim.w_std * noise(env.k_w, plant.nw)
            if plant.nw
            else c["w"]
        )
        status = jnp.asarray(diag.status, jnp.int32)
        bad = (
            (~jnp.all(jnp.isfinite(x_next)))
            | jnp.any(jnp.abs(x_next) > jnp.asarray(self.x_bound, dt))
            | (~jnp.all(jnp.isfinite(u_cmd)))
            | (jnp.max(jnp.abs(u_cmd)) > self.u_bound)
            | ((status & int(self.diverge_on)) != 0)
        )
        div = c["div"] | bad
        keep = lambda new, old: jax.tree_util.tree_map(
            lambda a_, b_: jnp.where(div, b_, a_), new, old
        )
        r_t = reference[jnp.clip(t, 0, reference.shape[0] - 1)]
        nc = dict(
            x=keep(x_next, x),
            cs=keep(cs, c["cs"]),
            w=keep(w_next, c["w"]),
            u_prev=keep(u_lim, c["u_prev"]),
            dbuf=keep(dbuf, c["dbuf"]),
            div=div,
            div_at=jnp.where(bad & ~c["div"], t, c["div_at"]),
            cmd_prev=u_cmd,
        )
        nc.update(self._accumulate(c, t, div, r_t - y, u_lim, u_cmd, diag, status))
        out = None
        if self.record == "full":
            out = Trajectory(
                x,
                y,
                r_t,
                u_lim,
                u_cmd,
                zm,
                jnp.asarray(diag.residual, dt),
                jnp.asarray(diag.qp_status, jnp.int32),
                status,
            )
        return nc, out

    def _accumulate(self, c, t, div, e, u_lim, u_cmd, diag, status) -> dict:
        """Running sums/maxima of the metrics over the counted steps (``t >= warmup`` and not
        diverged). Every input is replaced by 0 outside the counted steps *before* it is used
        (double ``where``), so a non-finite value of a diverging step reaches neither the sums
        nor their derivatives."""
        dt = e.dtype
        counted = (t >= self.warmup) & ~div
        live = ~c["div"]  # status counts include the diverging step itself

        def cm(a):
            a = jnp.asarray(a, dt)
            return jnp.where(counted, a, jnp.zeros((), dt))

        u_c = cm(u_lim)  # e is always finite: it comes from the (frozen) carried state
        rate = jnp.abs(cm(u_lim - c["u_prev"]))
        cmd_rate = jnp.abs(cm(u_cmd - c["cmd_prev"]))
        clipped = u_lim != u_cmd
        res = jnp.nan_to_num(cm(diag.residual), nan=jnp.inf)
        viol = cm(diag.max_violation)
        qps = jnp.asarray(diag.qp_status, jnp.int32)
        bits = jnp.asarray([STATUS_BITS[n] for n in STATUS_NAMES], jnp.int32)
        after = counted & (t > 0)
        wgt = counted.astype(dt)
        return dict(
            se=c["se"] + wgt * e**2,
            su=c["su"] + wgt * u_c,
            su2=c["su2"] + wgt * u_c**2,
            mr=jnp.where(after, jnp.maximum(c["mr"], rate), c["mr"]),
            mcr=jnp.where(after, jnp.maximum(c["mcr"], cmd_rate), c["mcr"]),
            clip=c["clip"] + wgt * clipped.astype(dt),
            clip_any=c["clip_any"] + wgt * jnp.any(clipped).astype(dt),
            mres=jnp.where(counted, jnp.maximum(c["mres"], res), c["mres"]),
            qpf=c["qpf"] + (counted & (qps != 0)).astype(jnp.int32),
            mviol=jnp.where(counted, jnp.maximum(c["mviol"], viol), c["mviol"]),
            stat=c["stat"] + (live & ((status & bits) != 0)).astype(jnp.int32),
            cnt=c["cnt"] + wgt,
        )

    @staticmethod
    def _metrics(c) -> Metrics:
        n = jnp.maximum(c["cnt"], 1.0)
        mean_u = c["su"] / n
        return Metrics(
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
            clip_fraction_any=c["clip_any"] / n,
            status_counts=c["stat"],
        )


def _safe_sqrt(x):
    """sqrt with a finite (zero) gradient at 0 and clipping of tiny negative round-off."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def batched(rollout: Callable, in_axes) -> Callable:
    """``jax.jit(jax.vmap(rollout, in_axes))``: batch a rollout over Monte-Carlo samples."""
    return jax.jit(jax.vmap(rollout, in_axes=in_axes))
