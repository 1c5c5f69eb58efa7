"""The one builder: a validated config -> plant, controllers, reference, loop, samples.

``run``, ``tune`` and ``sweep`` only orchestrate on top of this module; none of them builds a
controller, a loop or a sample set itself. Everything here works for any registered plant
(:mod:`npgmv_jax.plants`): channel counts and units come from the plant, never from constants.

Units: the config is in display units (:class:`~npgmv_jax.plants.Channel`), the built objects in
model units; every conversion is in this module (:func:`to_model`).

API:

- :func:`build_study` -> :class:`Study` (plant, nominal theta, controllers, reference, steps);
- :func:`build_controller` (a registry by controller ``type``: :func:`register_controller`);
- :func:`closed_loop`, :func:`sim_params_for` (the rollout pieces of one controller);
- :func:`draw_samples` (Monte-Carlo plant samples and noise keys);
- :func:`weights_of` / :func:`weights_to_config` (the NPGMV weights <-> config round trip).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments.config import StudyConfig, broadcast, plant_of
from experiments.reference import reference_signal
from npgmv_jax.baselines import make_pid
from npgmv_jax.closed_loop import ClosedLoop, sim_params
from npgmv_jax.control import make_npgmv
from npgmv_jax.model import (
    ControlWeighting,
    ErrorWeighting,
    _block_diag,
    control_weighting_static,
    error_weighting_tf,
    pid_tf,
    tf_to_ss,
)
from npgmv_jax.profiles import validate_profile

__all__ = [
    "BuiltController",
    "Study",
    "Weights",
    "build_controller",
    "build_study",
    "closed_loop",
    "draw_samples",
    "numeric_params",
    "register_controller",
    "sim_params_for",
    "theta_of",
    "to_model",
    "weights_of",
    "weights_to_config",
]


class Weights(NamedTuple):
    """The traced weightings of one NPGMV controller (or a stack, leading axis C on every leaf)."""

    Pc: ErrorWeighting  # error weighting (output rows per output channel)
    Fc: ControlWeighting  # control weighting F0 + F1(z^-1)
    lam: Any  # (nv, m) move weights Lambda


@dataclass(frozen=True)
class BuiltController:
    """A controller built from its config: static object, traced params, derived choices."""

    key: str
    type: str  # "npgmv" | "pid"
    ctrl: Any  # Controller / PIDController (init, step, preview_length)
    params: Any  # its params pytree
    info: dict = field(default_factory=dict)  # delay used, relative degree, F0, ...


@dataclass(frozen=True)
class Study:
    """What a study evaluates, built once from a config (one plant variant)."""

    config: StudyConfig
    plant: Any  # npgmv_jax.plants.Plant
    theta_nom: Any  # model-unit theta of the nominal plant
    controllers: dict[str, BuiltController]
    steps: int
    reference: np.ndarray  # (steps + L + 1, r) model units

    @property
    def preview(self) -> int:
        return max(int(getattr(b.ctrl, "preview_length", 1)) for b in self.controllers.values())


# ---------------------------------------------------------------------------------------------
# Units and parameters


def to_model(channels, values, spread: bool = False) -> np.ndarray:
    """Per-channel config values (display units, scalar or per channel) -> model units (n,)."""
    vals = broadcast(values if isinstance(values, tuple) else (values,), len(channels))
    return np.array([c.from_display(v, spread) for c, v in zip(channels, vals, strict=True)])


def numeric_params(params: Mapping) -> dict:
    """The numeric parameters (the ones ``theta`` and the uncertainty act on)."""
    return {k: v for k, v in params.items() if not (isinstance(v, (bool, str)) or v is None)}


def nominal_values(plant, dtype=None) -> dict:
    """The plant's nominal numeric parameters (config units) as arrays of ``dtype``."""
    dt = dtype or jnp.zeros(()).dtype
    return {k: jnp.asarray(v, dt) for k, v in numeric_params(plant.nominal).items()}


def theta_of(plant, dtype=None) -> Any:
    """Model-unit ``theta`` of the plant's nominal parameters (in the default dtype)."""
    dt = dtype or jnp.zeros(()).dtype
    return jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, dt), plant.theta(nominal_values(plant, dt))
    )


# ---------------------------------------------------------------------------------------------
# Controllers (registry by type)

_BUILDERS: dict[str, Callable] = {}


def register_controller(type_name: str, builder: Callable) -> None:
    """Register ``builder(key, ccfg, scenario, plant, theta_nom) -> BuiltController``."""
    _BUILDERS[type_name] = builder


def build_controller(key, ccfg, scn, plant, theta_nom) -> BuiltController:
    """The controller configured as ``ccfg`` for ``plant`` (nominal model ``theta_nom``)."""
    return _BUILDERS[ccfg.type](key, ccfg, scn, plant, theta_nom)


def _build_pid(key, ccfg, scn, plant, theta_nom, actuator=False) -> BuiltController:
    ins = plant.inputs
    rl = ccfg.rate_limit
    u_min, u_max = to_model(ins, ccfg.u_min), to_model(ins, ccfg.u_max)
    pid = make_pid(
        scn.Ts,
        plant.m,
        du_max=None if rl is None else to_model(ins, rl, spread=True),
        u_min=None if np.all(np.isinf(u_min)) else u_min,
        u_max=None if np.all(np.isinf(u_max)) else u_max,
        derivative_on=ccfg.derivative,
    )
    m = plant.m
    params = pid.make_params(
        kp=np.asarray(broadcast(ccfg.kp, m)),
        ki=np.asarray(broadcast(ccfg.ki, m)),
        kd=np.asarray(broadcast(ccfg.kd, m)),
        tf=ccfg.derivative_filter,
    )
    return BuiltController(key, "pid", pid, params, {})


def pid_form_of(weights, auto_f0: bool) -> str:
    """The :mod:`tuning.pid` form of ``weights.pid_form`` (``absolute`` unless ``velocity``)."""
    return "velocity" if weights.pid_form == "velocity" else "absolute"


def _pid_entries(weights, r: int):
    """(kp, ki, kd, td) arrays (r,) when the error weighting is a PID (one or per output)."""
    entries = weights.error if isinstance(weights.error, tuple) else (weights.error,)
    if any(hasattr(e, "num") for e in entries):
        return None
    entries = broadcast(entries, r)
    return tuple(
        np.array(
            [
                broadcast(getattr(e, f) if f != "td" else (e.td,), r)[j]
                for j, e in enumerate(entries)
            ]
        )
        for f in ("kp", "ki", "kd", "td")
    )


def error_weighting_of(weights, Ts: float, r: int):
    """``Pc`` per output from ``weights.error`` (PID entries enter as ``K``, or ``(1 - z^-1) K``
    with ``pid_form: velocity``)."""
    entries = weights.error if isinstance(weights.error, tuple) else (weights.error,)
    entries = broadcast(entries, r)
    velocity = weights.pid_form == "velocity"
    nums, dens = [], []
    for j, e in enumerate(entries):
        if hasattr(e, "num"):
            nums.append(list(e.num))
            dens.append(list(e.den))
            continue
        n, d = pid_tf(*(broadcast(getattr(e, f), r)[j] for f in ("kp", "ki", "kd")), Ts, e.td)
        if velocity:
            n = np.convolve(np.asarray(n, float), [1.0, -1.0]).tolist()
        nums.append(n)
        dens.append(d)
    return error_weighting_tf(nums, dens, r)


def control_weighting_of(control, m: int) -> ControlWeighting:
    """``Fc = scale * (F0 + F1(z^-1))`` with an explicit ``F0`` (per input) and optional ``F1``."""
    F0 = np.asarray(broadcast(control.F0, m), float) * control.scale
    if control.dynamic is None:
        return control_weighting_static(F0, m=m)
    dyn = broadcast(
        control.dynamic if isinstance(control.dynamic, tuple) else (control.dynamic,), m
    )
    parts = []
    for j, tf in enumerate(dyn):
        num = control.scale * np.asarray(tf.num, float)
        den = np.asarray(tf.den, float)
        L = max(len(num), len(den))
        num = np.pad(num, (0, L - len(num))) + F0[j] * np.pad(den, (0, L - len(den))) / den[0]
        parts.append(tf_to_ss(num.tolist(), den.tolist()))
    return ControlWeighting(*(jnp.asarray(_block_diag([p[i] for p in parts])) for i in range(4)))


def _lambda_array(lam, nv: int, m: int) -> np.ndarray:
    a = np.asarray(lam, float) if not isinstance(lam, tuple) else None
    if a is not None and a.ndim == 0:
        return np.full((nv, m), float(a))
    rows = [np.broadcast_to(np.asarray(row, float), (m,)) for row in lam]
    return np.stack(rows)


def _limits_for(ccfg, plant):
    lim = ccfg.limits
    if not lim.active:
        return None
    from npgmv_jax.constraints import make_limits

    ins, outs = plant.inputs, plant.outputs
    return make_limits(
        u_min=to_model(ins, lim.u_min),
        u_max=to_model(ins, lim.u_max),
        du_min=to_model(ins, lim.du_min, spread=True),
        du_max=to_model(ins, lim.du_max, spread=True),
        y_min=to_model(outs, lim.y_min, spread=lim.y_relative),
        y_max=to_model(outs, lim.y_max, spread=lim.y_relative),
        slack_l2=lim.soft_penalty,
        m=plant.m,
        r=plant.r,
    )


def _qp_options(qp) -> dict:
    """``make_npgmv(qp_options=...)`` from the config's ``qp`` section ('auto' compact: the
    library default)."""
    opts = {"iters": qp.iters, "tol": qp.tol, "relax": qp.relax}
    opts["warm_multipliers"] = qp.warm_multipliers
    if qp.compact != "auto":
        opts["compact"] = qp.compact
    return opts


def _build_npgmv(key, ccfg, scn, plant, theta_nom) -> BuiltController:
    from npgmv_jax.transforms import expose_through_term
    from tuning.pid import frozen_matrices, pid_gains, pid_row_scale, pid_start_weights

    Ts, m, r = scn.Ts, plant.m, plant.r
    disc = ccfg.discretisation or plant.discretisations[0]
    cm = plant.controller_model(Ts, disc)
    model, W1 = cm.model, (cm.input_subsystem if ccfg.input_model == "plant" else None)
    if W1 is not None and not W1.is_identity and ccfg.limits.active:
        raise ValueError(
            f"controllers.{key}.limits: the constrained QP needs W1 = I, but the plant's input "
            "subsystem is nonlinear: set input_model: identity (the limits then model it)"
        )
    w = ccfg.weights
    auto_f0 = w.control.F0 == "auto"
    if ccfg.relative_degree == "auto":
        d = cm.relative_degree if auto_f0 else 0
    else:
        d = int(ccfg.relative_degree)
    if d:
        model = expose_through_term(model, d, theta_nom)
    base_delay = plant.delay + scn.io_delay if ccfg.delay == "auto" else int(ccfg.delay)
    delay = base_delay + d
    info: dict[str, Any] = {"delay_used": delay, "relative_degree": d, "discretisation": disc}
    profile = [list(row) for row in ccfg.profile] if ccfg.profile is not None else None
    nv = sum(reps for _, reps in validate_profile(profile, ccfg.horizon))
    lam = _lambda_array(w.lam, nv, m)
    if auto_f0:
        gains = _pid_entries(w, r)
        if gains is None:
            raise ValueError(
                f"controllers.{key}.weights.control.F0: 'auto' needs a PID error weighting "
                "(weights.error: {kp, ki, kd, td})"
            )
        g = pid_gains(*gains, m=r)
        form = pid_form_of(w, True)
        scaling = w.control.horizon_scaling
        pw = pid_start_weights(
            model, theta_nom, g, Ts=Ts, beta=ccfg.beta, horizon=ccfg.horizon,
            profile=profile, form=form, scaling=scaling,
        )  # fmt: skip
        Pc = pw.Pc
        Fc = ControlWeighting(*(x * w.control.scale if i >= 2 else x for i, x in enumerate(pw.Fc)))
        info["F0"] = np.asarray(Fc.F0).tolist()
        row_scale = None
        if w.control.along_state and ccfg.horizon > 0 and scaling != "none":
            row_scale = pid_row_scale(
                g, Ts=Ts, plant=frozen_matrices(model, theta_nom), beta=ccfg.beta,
                horizon=ccfg.horizon, profile=profile, scaling=scaling, form=form,
            )  # fmt: skip
    else:
        Pc = error_weighting_of(w, Ts, r)
        Fc = control_weighting_of(w.control, m)
    sched = (
        ccfg.scheduling
        if isinstance(ccfg.scheduling, str)
        else ("iterate", ccfg.scheduling.iterate)
    )
    ctrl = make_npgmv(
        model,
        horizon=ccfg.horizon,
        delay=delay,
        beta=ccfg.beta,
        profile=profile,
        scheduling=sched,
        estimator=ccfg.estimator,
        input_subsystem=W1,
        solver=ccfg.solver,
        newton_iters=ccfg.newton_iters,
        constraints=_limits_for(ccfg, plant),
        qp_options=_qp_options(ccfg.qp),
    )
    dist = plant.disturbances
    q_std = ccfg.noise.process_std
    q_std = scn.disturbance.std if q_std is None else q_std
    q_std = np.maximum(to_model(dist, q_std, spread=True) if dist else np.ones(model.nw0), 1e-3)
    if q_std.shape != (model.nw0,):
        q_std = np.full(model.nw0, float(np.max(q_std)))
    meas = ccfg.noise.measurement_std
    meas = to_model(plant.measured, scn.measurement_noise if meas is None else meas, spread=True)
    Rf = np.diag(np.maximum(np.abs(meas), 1e-6) ** 2)
    params = ctrl.make_params(theta_nom, Pc=Pc, Fc=Fc, lam=lam, Rf=Rf, q_std=q_std)
    if auto_f0 and w.control.along_state:
        from tuning.state_f0 import state_dependent_f0

        ctrl = state_dependent_f0(
            ctrl,
            form="absolute" if (ccfg.beta == 1 and form == "absolute") else "static",
            row_scale=row_scale,
            control_scale=w.control.scale,
        )
    return BuiltController(key, "npgmv", ctrl, params, info)


register_controller("npgmv", _build_npgmv)
register_controller("pid", _build_pid)
register_controller("pd", _build_pid)


def weights_of(params) -> Weights:
    """The traced weights of NPGMV params."""
    return Weights(params.Pc, params.Fc, params.lam)


def weights_to_config(ccfg_data: dict, *, gains=None, F0=None, lam=None) -> dict:
    """An NPGMV controller's config data with new weights written in (the inverse of the build).

    Args:
      ccfg_data: the controller's resolved config (plain data).
      gains: ``{"kp", "ki", "kd": (r,), "td": float}`` of a PID error weighting (per output).
      F0: (m,) explicit constant control weighting (replaces ``F0: auto``); None: unchanged.
      lam: (nv, m) move weights; None: unchanged.
    """
    import copy

    data = copy.deepcopy(ccfg_data)
    w = data["weights"]
    if gains is not None:
        td = float(np.max(np.asarray(gains.get("td", 0.0), float)))
        w["error"] = {
            "kp": np.asarray(gains["kp"], float).tolist(),
            "ki": np.asarray(gains["ki"], float).tolist(),
            "kd": np.asarray(gains["kd"], float).tolist(),
            "td": td,
        }
    if F0 is not None:
        w["control"]["F0"] = np.asarray(F0, float).tolist()
    if lam is not None:
        lam = np.asarray(lam, float)
        w["lambda"] = float(lam.flat[0]) if np.all(lam == lam.flat[0]) else lam.tolist()
    return data


# ---------------------------------------------------------------------------------------------
# Loop pieces


def closed_loop(plant, ctrl, scn, steps: int, record: str = "metrics", inform=None) -> ClosedLoop:
    """The closed loop of the true ``plant`` and ``ctrl`` on scenario ``scn``."""
    div = scn.divergence
    x_bound = plant.x_bound if div.x_bound is None else tuple(div.x_bound)
    inform = scn.actuator.inform_controller if inform is None else inform
    w1 = getattr(ctrl, "input_subsystem", None)
    if w1 is not None and not w1.is_identity:
        inform = False  # correct_applied needs W1 = I; a nonlinear W1 models the limits itself
    return ClosedLoop(
        plant.true_plant(scn.Ts),
        ctrl,
        scn.Ts,
        steps,
        substeps=scn.substeps,
        io_delay=plant.delay + scn.io_delay,
        x_bound=x_bound,
        u_bound=plant.u_bound if div.u_bound is None else div.u_bound,
        record=record,
        inform_controller=inform,
    )


def sim_params_for(plant, scn, theta, limited: bool):
    """:class:`~npgmv_jax.closed_loop.SimParams` of the true plant (actuator limits if ``limited``)."""
    act = scn.actuator
    ins = plant.inputs
    inf = np.full(plant.m, np.inf)
    rl = inf if (act.rate_limit is None or not limited) else to_model(ins, act.rate_limit, True)
    u_min = to_model(ins, act.u_min) if limited else -inf
    u_max = to_model(ins, act.u_max) if limited else inf
    y0 = None if scn.initial_output is None else to_model(plant.outputs, scn.initial_output)
    nw = plant.nw
    w_std = to_model(plant.disturbances, scn.disturbance.std, True) if nw else 0.0
    return sim_params(
        plant.true_plant(scn.Ts),
        theta,
        x_init=plant.x_init(y0),
        w_std=w_std,
        w_pole=scn.disturbance.pole,
        v_std=to_model(plant.measured, scn.measurement_noise, True),
        u_min=u_min,
        u_max=u_max,
        du_max=rl,
    )


# ---------------------------------------------------------------------------------------------
# Samples


def draw_samples(config: StudyConfig, n: int, key):
    """``n`` Monte-Carlo samples of the true plant (``plant.uncertainty``) and noise keys.

    Returns ``(samples, params)``: :class:`~tuning.uncertainty.MonteCarloSamples` with model-unit
    ``theta`` (leading axis n) and the drawn config-unit parameters ``{name: (n,)}`` (for reports).
    """
    from tuning.uncertainty import MonteCarloSamples, noise_keys, sample_params, supports_of_model

    plant = plant_of(config)
    nominal = nominal_values(plant)
    spec = dict(config.plant.uncertainty)
    if spec:
        drawn = sample_params(nominal, spec, key, n, supports_of_model(config.plant.spec.params))
    else:
        drawn = {k: jnp.broadcast_to(v, (n, *v.shape)) for k, v in nominal.items()}
    theta = jax.vmap(plant.theta)(drawn)
    return MonteCarloSamples(theta, noise_keys(key, n)), {
        k: np.asarray(v) for k, v in drawn.items()
    }


# ---------------------------------------------------------------------------------------------
# The study


def build_study(config: StudyConfig, keys=None) -> Study:
    """Plant, nominal model, controllers and reference of a validated config (one variant:
    :func:`experiments.config.variant_configs` gives a config per variant).

    ``keys``: the controller keys to build (default: all).
    """
    plant = plant_of(config)
    theta_nom = theta_of(plant)
    scn = config.scenario
    built = {
        k: build_controller(k, c, scn, plant, theta_nom)
        for k, c in config.controllers.items()
        if keys is None or k in keys
    }
    steps = scn.steps
    L = max(int(getattr(b.ctrl, "preview_length", 1)) for b in built.values())
    ref = reference_signal(scn, plant, steps + L + 1)
    return Study(config, plant, theta_nom, built, steps, ref)
