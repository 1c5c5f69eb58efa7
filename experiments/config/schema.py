"""The study schema: scenario, plant, controllers, output, execution (``npgmv run``).

Units: values that are *signals* of the plant (reference, initial output, limits, noise levels)
are written in each channel's display unit (the plant's :class:`~npgmv_jax.plants.Channel`:
degrees for the arm's angles, cm for the tank levels); spreads (noise std, rate limits) take the
display scale without the offset. Gains act on the model's own units. Per-channel fields take a
scalar (every channel) or one value per channel (see :mod:`.types`).

The schema reference ``docs/config.md`` is generated from these models (``npgmv schema``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    Discriminator,
    Field,
    Tag,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from .errors import cross, expected, num, problems_from, show
from .plant import PlantLookupError, resolve_spec
from .types import (
    Bool,
    Float,
    Key,
    LowerLimit,
    Model,
    Name,
    NonNegFloat,
    NonNegInt,
    PosFloat,
    PosInt,
    Str,
    UnitInterval,
    UpperLimit,
    broadcast,
    channels_of,
    choice,
    per,
)

__all__ = [
    "Actuator",
    "ControlWeight",
    "Controller",
    "DivergenceConfig",
    "ExecutionConfig",
    "FilterNoise",
    "Limits",
    "NPGMVConfig",
    "OutputConfig",
    "PIDConfig",
    "PIDWeight",
    "PlantConfig",
    "Reference",
    "Scenario",
    "StudyConfig",
    "TFWeight",
    "Weights",
]


# ---------------------------------------------------------------------------------------------
# Scenario


def _waypoints(v):
    """One channel's waypoints: a non-empty list of ``[time_s, value]`` with non-decreasing times."""
    if not isinstance(v, (list, tuple)) or not v:
        raise expected("a non-empty list of [time_s, value] pairs")
    out = []
    for i, row in enumerate(v):
        ok = isinstance(row, (list, tuple)) and len(row) == 2
        good = ok and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
            for x in row
        )
        if not good or row[0] < 0:
            raise expected("a [time_s >= 0, value] pair", f"[{i}]", row)
        if out and row[0] < out[-1][0]:
            raise expected(
                f"time >= {num(float(out[-1][0]))} (times must not decrease)", f"[{i}][0]", row[0]
            )
        out.append((float(row[0]), float(row[1])))
    return tuple(out)


from pydantic import PlainValidator, WithJsonSchema  # noqa: E402

Waypoints = Annotated[
    tuple[tuple[float, float], ...],
    PlainValidator(_waypoints),
    WithJsonSchema({"type": "array", "items": {"type": "array"}}),
]


class WaypointReference(Model):
    """Waypoints per output ``[time_s, value]``: held (``step``) or ramped (``linear``) between
    them, then smoothed by a first-order filter of time constant ``smoothing``."""

    kind: Literal["waypoints"] = "waypoints"
    waypoints: per("outputs", Waypoints, "a list of [time_s, value] waypoints per output") = Field(
        default=(((0.0, 0.0),),), description="per output, [time_s, value] waypoints"
    )
    interpolation: choice("step", "linear") = Field(
        "step", description="'step': hold each waypoint's value; 'linear': ramp between them"
    )
    smoothing: NonNegFloat = Field(0.2, description="first-order smoothing time constant [s]")

    def times(self):
        return [(j, i, t) for j, ch in enumerate(self.waypoints) for i, (t, _) in enumerate(ch)]


class PointToPointReference(Model):
    """Point-to-point moves as a manipulator is driven: from each target time, a minimum-jerk
    (quintic) move of ``move_time`` seconds from the current value to the new target."""

    kind: Literal["point_to_point"]
    points: per("outputs", Waypoints, "a list of [time_s, target] per output") = Field(
        description="per output, [start_time_s, target] pairs (the first value is the start)"
    )
    move_time: PosFloat = Field(0.5, description="duration of each move [s]")

    def times(self):
        return [(j, i, t) for j, ch in enumerate(self.points) for i, (t, _) in enumerate(ch)]


class PeriodicReference(Model):
    """``offset + amplitude * sin(2 pi t / period + phase)`` per output, the amplitude ramped in
    over ``ramp`` seconds (so the motion starts smoothly from rest at ``offset``)."""

    kind: Literal["periodic"]
    amplitude: per("outputs", Float) = Field(description="amplitude per output")
    period: per("outputs", PosFloat) = Field(description="period per output [s]")
    phase_deg: per("outputs", Float) = Field((0.0,), description="phase per output [deg]")
    offset: per("outputs", Float) = Field((0.0,), description="centre value per output")
    ramp: NonNegFloat = Field(1.0, description="amplitude ramp-in time [s]")

    def times(self):
        return []


def _ref_kind(v):
    if isinstance(v, Mapping):
        return v.get("kind", "waypoints")
    return getattr(v, "kind", "waypoints")


Reference = Annotated[
    Annotated[WaypointReference, Tag("waypoints")]
    | Annotated[PointToPointReference, Tag("point_to_point")]
    | Annotated[PeriodicReference, Tag("periodic")],
    Discriminator(_ref_kind),
]


class ProcessDisturbance(Model):
    """Coloured process disturbance per disturbance input:
    ``w(t+1) = pole w(t) + sqrt(1 - pole^2) std e(t)`` (``std`` stationary, display units)."""

    std: per("disturbances", NonNegFloat) = Field((0.0,), description="stationary std per input")
    pole: UnitInterval = Field(0.9, description="colouring pole in [0, 1); 0 = white")


class DivergenceConfig(Model):
    """Bounds beyond which a rollout counts as diverged (null: the plant's own)."""

    x_bound: tuple[PosFloat, ...] | None = Field(
        None, description="bound on |x| per true-plant state (model units); null = plant's"
    )
    u_bound: PosFloat | None = Field(
        None, description="bound on |u| commanded (model units); null = plant's"
    )


class Actuator(Model):
    """Actuator limits at the plant input, applied to the controllers listed in ``apply_to``."""

    rate_limit: per("inputs", PosFloat) | None = Field(
        None, description="max |u(t) - u(t-1)| per input [display unit per sample]; null = none"
    )
    u_min: per("inputs", LowerLimit) = Field((-math.inf,), description="lower limit per input")
    u_max: per("inputs", UpperLimit) = Field((math.inf,), description="upper limit per input")
    apply_to: tuple[Key, ...] = Field((), description="controller keys whose input is limited")
    limited_copies: tuple[Key, ...] = Field(
        (),
        description="controllers also run once more with these limits, as '<key>_limited' "
        "(e.g. the PD baseline under the predictive controllers' rate limits)",
    )
    inform_controller: Bool = Field(
        True, description="tell the predictive controllers the limited control (anti-windup)"
    )

    @property
    def active(self) -> bool:
        lim = (*self.u_min, *self.u_max)
        return self.rate_limit is not None or any(math.isfinite(x) for x in lim)


class Scenario(Model):
    """The simulated experiment: timing, reference, noise, Monte-Carlo count, limits."""

    Ts: PosFloat = Field(0.01, description="sample time [s]")
    duration: PosFloat = Field(8.0, description="simulated time [s]; round(duration/Ts) samples")
    substeps: PosInt = Field(4, description="RK4 substeps per sample of a continuous true plant")
    initial_output: per("outputs", Float) | None = Field(
        None, description="initial controlled output (at rest); null = the operating point"
    )
    reference: Reference = Field(default_factory=WaypointReference, description="reference")
    disturbance: ProcessDisturbance = Field(
        default_factory=ProcessDisturbance, description="coloured process disturbance"
    )
    measurement_noise: per("measured", NonNegFloat) = Field(
        (0.0,), description="white measurement-noise std per measured output"
    )
    samples: PosInt = Field(1, description="Monte-Carlo samples; 1 = the nominal plant only")
    divergence: DivergenceConfig = Field(
        default_factory=DivergenceConfig, description="divergence bounds"
    )
    io_delay: NonNegInt = Field(
        1, description="computation delay of the loop [samples] (adds to the plant's own delay)"
    )
    actuator: Actuator = Field(default_factory=Actuator, description="actuator limits")
    mc_chunk: PosInt = Field(64, description="Monte-Carlo samples per batched call")

    @property
    def steps(self) -> int:
        return max(1, int(round(self.duration / self.Ts)))

    @model_validator(mode="after")
    def _check(self):
        problems = []
        if self.duration < self.Ts:
            problems.append(
                ("duration", f"expected >= Ts ({num(self.Ts)}), got {show(self.duration)}")
            )
        field = "waypoints" if self.reference.kind == "waypoints" else "points"
        for j, i, t in self.reference.times():
            if t > self.duration:
                problems.append(
                    (
                        f"reference.{field}[{j}][{i}][0]",
                        f"expected time <= duration ({num(self.duration)} s), got {show(t)}",
                    )
                )
        if problems:
            raise cross(problems)
        return self


# ---------------------------------------------------------------------------------------------
# Plant


class PlantConfig(Model):
    """The plant: a registered ``kind`` (or ``python`` with a ``factory``), its parameters,
    their Monte-Carlo uncertainty and optional named variants (e.g. operating points).

    ``params`` are validated by the plant's own parameter model (defaults filled in);
    ``uncertainty`` maps a parameter to a distribution (``kind: uniform_frac | uniform | normal |
    lognormal | choice | fixed``, the rules of :mod:`tuning.uncertainty`, inside the parameter's
    support); ``variants`` maps a name to parameter overrides: a study runs every controller on
    every variant (results keyed ``controller@variant``).
    """

    kind: Str = Field("two_link_arm", description="registered plant name, or 'python'")
    factory: Str | None = Field(
        None, description="kind: python: 'package.module:function' or 'file.py:function'"
    )
    params: dict[Str, Any] = Field(default_factory=dict, description="plant parameters")
    uncertainty: dict[Str, dict[Str, Any]] = Field(
        default_factory=dict, description="parameter -> distribution for Monte-Carlo samples"
    )
    variants: dict[Name, dict[Str, Any]] = Field(
        default_factory=dict, description="variant name -> parameter overrides"
    )

    @model_validator(mode="after")
    def _check(self, info: ValidationInfo):
        ctx = info.context or {}
        try:
            spec = resolve_spec(self.kind, self.factory, ctx.get("base_dir"))
        except PlantLookupError as e:
            raise cross([(e.field, e.message)]) from None
        problems: list[tuple[str, str]] = []
        filled = _validated_params(spec, self.params, "params", problems)
        variants = {}
        for name, over in self.variants.items():
            variants[name] = _validated_params(
                spec, {**self.params, **over}, f"variants.{name}", problems, over
            )
        if filled is not None:
            object.__setattr__(self, "params", filled)
            _check_uncertainty(spec, filled, self.uncertainty, problems)
        if problems:
            raise cross(problems)
        return self

    @property
    def spec(self):
        """The :class:`~npgmv_jax.plants.PlantSpec` (registered by validation)."""
        return resolve_spec(self.kind, self.factory, None)


def _validated_params(spec, params, where, problems, shown=None):
    try:
        return spec.params.model_validate(dict(params)).model_dump()
    except ValidationError as e:
        for p in problems_from(e, spec.params):
            sub = p.path
            if shown is not None and p.loc and p.loc[0] not in shown:
                sub = f"{sub} (from params)"
            problems.append((f"{where}.{sub}" if sub else where, p.message))
    return None


def _numeric_params(params: Mapping) -> dict:
    out = {}
    for k, v in params.items():
        if isinstance(v, bool) or isinstance(v, str) or v is None:
            continue
        out[k] = v
    return out


def _check_uncertainty(spec, params, uncertainty, problems):
    from tuning.uncertainty import UncertaintyError, supports_of_model, validate_distribution

    numeric = _numeric_params(params)
    supports = supports_of_model(spec.params)
    for name, dist in uncertainty.items():
        if name not in numeric:
            problems.append(
                (
                    f"uncertainty.{name}",
                    f"invalid key: expected a numeric parameter of {spec.name}: "
                    + ", ".join(numeric),
                )
            )
            continue
        try:
            validate_distribution(name, dist, numeric[name], supports.get(name))
        except UncertaintyError as e:
            path = ".".join(["uncertainty", *map(str, e.path)])
            problems.append((path, e.message))


# ---------------------------------------------------------------------------------------------
# Controllers


class PIDConfig(Model):
    """Decentralised discrete PID baseline, input ``j`` driven by the error of output ``j``:
    ``K = kp + ki Ts/(1 - z^-1) + kd (1 - z^-1)/(Ts + tf (1 - z^-1))`` (``type: pd`` = the same).

    Optional limits on its own output (the scenario's actuator limits act at the plant too)."""

    type: Literal["pid", "pd"]
    kp: per("inputs", Float) = Field((1.0,), description="proportional gain per input")
    ki: per("inputs", Float) = Field((0.0,), description="integral gain per input [1/s]")
    kd: per("inputs", Float) = Field((0.0,), description="derivative gain per input [s]")
    derivative: choice("error", "measurement") = Field(
        "error", description="differentiate the error, or only the measured output"
    )
    derivative_filter: NonNegFloat = Field(0.0, description="derivative filter constant [s]")
    rate_limit: per("inputs", PosFloat) | None = Field(
        None, description="max |u(t) - u(t-1)| per input [per sample]; null = none"
    )
    u_min: per("inputs", LowerLimit) = Field((-math.inf,), description="lower output limit")
    u_max: per("inputs", UpperLimit) = Field((math.inf,), description="upper output limit")

    @model_validator(mode="after")
    def _square(self, info: ValidationInfo):
        ins, outs = channels_of(info, "inputs"), channels_of(info, "outputs")
        if ins is not None and outs is not None and len(ins) != len(outs):
            raise cross(
                [
                    (
                        "type",
                        f"a decentralised PID needs as many inputs as outputs, got "
                        f"{len(ins)} inputs and {len(outs)} outputs",
                    )
                ]
            )
        return _limits_ordered(self, (("u", "u_min", "u_max"),))


class TFWeight(Model):
    """A transfer function in ``z^-1``: ``(num[0] + num[1] z^-1 + ...) / (den[0] + ...)``."""

    num: Annotated[tuple[Float, ...], Field(min_length=1)] = Field(
        description="numerator coefficients of 1, z^-1, ..."
    )
    den: Annotated[tuple[Float, ...], Field(min_length=1)] = Field(
        (1.0,), description="denominator coefficients; den[0] != 0"
    )

    @field_validator("num", "den", mode="before")
    @classmethod
    def _scalar(cls, v):
        return [v] if isinstance(v, (int, float)) and not isinstance(v, bool) else v

    @model_validator(mode="after")
    def _check(self):
        if self.den[0] == 0:
            raise cross([("den[0]", "expected a non-zero leading coefficient, got 0")])
        return self


class PIDWeight(Model):
    """A discrete PID as the error weighting ``Pc`` (paper §6.2):
    ``K = kp + ki Ts/(1 - z^-1) + kd (1 - z^-1)/(Ts + td (1 - z^-1))``, gains per output."""

    kp: per("outputs", Float) = Field((0.0,), description="proportional gain")
    ki: per("outputs", Float) = Field((0.0,), description="integral gain [1/s]")
    kd: per("outputs", Float) = Field((0.0,), description="derivative gain [s]")
    td: NonNegFloat = Field(0.0, description="derivative filter time constant [s]; 0 = none")


def _tf_or_pid(v):
    if isinstance(v, (TFWeight, PIDWeight)):
        return "tf" if isinstance(v, TFWeight) else "pid"
    if isinstance(v, Mapping):
        if any(k in v for k in ("kp", "ki", "kd", "td")):
            return "pid"
        if any(k in v for k in ("num", "den")):
            return "tf"
    return None


ErrorEntry = Annotated[
    Annotated[PIDWeight, Tag("pid")] | Annotated[TFWeight, Tag("tf")],
    Discriminator(
        _tf_or_pid,
        custom_error_type="config_expected",
        custom_error_message="expected a PID (kp, ki, kd, td) or a transfer function (num, den)",
    ),
]


def _single_or_list(v):
    return "per_channel" if isinstance(v, (list, tuple)) else "single"


def _count(kind):
    from .types import _count_check

    return _count_check(kind)


from pydantic import AfterValidator  # noqa: E402

ErrorWeights = Annotated[
    Annotated[ErrorEntry, Tag("single")]
    | Annotated[
        Annotated[tuple[ErrorEntry, ...], Field(min_length=1), AfterValidator(_count("outputs"))],
        Tag("per_channel"),
    ],
    Discriminator(_single_or_list),
]
DynamicWeights = Annotated[
    Annotated[TFWeight | None, Tag("single")]
    | Annotated[
        Annotated[tuple[TFWeight, ...], Field(min_length=1), AfterValidator(_count("inputs"))],
        Tag("per_channel"),
    ],
    Discriminator(_single_or_list),
]


def _f0(v):
    return "auto" if v == "auto" else "values"


F0Type = Annotated[
    Annotated[Literal["auto"], Tag("auto")] | Annotated[per("inputs", Float), Tag("values")],
    Discriminator(_f0),
]


class ControlWeight(Model):
    """Control weighting ``Fc = scale * (F0 + F1(z^-1))`` on the controller output (paper §5, §7).

    ``F0: auto`` derives it from the model (``docs/algorithm.md``, PID-derived weights):
    ``F0 = (Ep E0)'`` of the re-parametrised model at the operating point, which with a PID error
    weighting and ``N = 0`` makes NPGMV the PID acting on the k-step predicted error.
    ``dynamic`` gives ``F1`` per input with ``num[0] = 0`` (at least one unit delay)."""

    F0: F0Type = Field("auto", description="'auto' (PID-derived) or the constant weight per input")
    scale: PosFloat = Field(1.0, description="multiplier of F0 and F1")
    dynamic: DynamicWeights = Field(
        None, description="F1(z^-1) per input (num[0] = 0); null = none"
    )

    @model_validator(mode="after")
    def _check(self):
        problems = []
        entries = self.dynamic if isinstance(self.dynamic, tuple) else (self.dynamic,)
        for i, tf in enumerate(entries):
            if tf is not None and tf.num[0] != 0:
                where = (
                    f"dynamic[{i}].num[0]" if isinstance(self.dynamic, tuple) else "dynamic.num[0]"
                )
                problems.append(
                    (
                        where,
                        f"expected 0 (F1 must contain at least one unit delay), got {show(tf.num[0])}",
                    )
                )
        if problems:
            raise cross(problems)
        return self


def _lambda(v):
    """``Lambda``: a scalar, one value per move, or per-move lists of per-input values."""
    desc = "float >= 0, a list of them (one per move), or a list of per-input lists (nv x m)"

    def one(e):
        ok = isinstance(e, (int, float)) and not isinstance(e, bool) and math.isfinite(e) and e >= 0
        return float(e) if ok else None

    if not isinstance(v, (list, tuple)):
        x = one(v)
        if x is None:
            raise expected(desc)
        return x
    out = []
    for i, e in enumerate(v):
        if isinstance(e, (list, tuple)):
            row = tuple(one(a) for a in e)
            if not row or any(a is None for a in row):
                raise expected("a list of floats >= 0 (one per input)", f"[{i}]", e)
            out.append(row)
        else:
            x = one(e)
            if x is None:
                raise expected("float >= 0", f"[{i}]", e)
            out.append(x)
    if not out:
        raise expected(desc)
    return tuple(out)


LambdaType = Annotated[float | tuple, PlainValidator(_lambda), WithJsonSchema({})]


class Weights(Model):
    """Cost weightings: error weighting ``Pc``, control weighting ``Fc``, move weights ``Lambda``."""

    error: ErrorWeights = Field(
        default_factory=lambda: TFWeight(num=(1.0,)),
        description="Pc on e = r - y: a PID {kp, ki, kd, td} or a transfer function {num, den}, "
        "or a list of them (one per output)",
    )
    pid_form: choice("auto", "position", "velocity") = Field(
        "auto",
        description="how a PID error weighting enters with beta = 1 (paper §6.2): 'position' "
        "(absolute form: Pc = K, Fc = F0/(1 - z^-1)) or 'velocity' (Pc = (1 - z^-1) K, Fc = F0); "
        "'auto' = position",
    )
    control: ControlWeight = Field(default_factory=ControlWeight, description="Fc = F0 + F1(z^-1)")
    lam: LambdaType = Field(
        0.0,
        alias="lambda",
        description="Lambda move weights: a scalar, one per move (nv), or nv per-input lists",
    )


class FilterNoise(Model):
    """Noise model of the controller's Kalman filter; null entries copy the scenario's values."""

    process_std: per("disturbances", NonNegFloat) | None = Field(
        None, description="process-noise std per disturbance input; null = scenario's"
    )
    measurement_std: per("measured", NonNegFloat) | None = Field(
        None, description="measurement-noise std per measured output; null = scenario's"
    )


def _limits_ordered(obj, triples):
    problems = []
    for _sig, lo_name, hi_name in triples:
        lo, hi = getattr(obj, lo_name), getattr(obj, hi_name)
        n = max(len(lo), len(hi))
        try:
            pairs = list(zip(broadcast(lo, n), broadcast(hi, n), strict=True))
        except ValueError:
            continue  # length mismatch: reported per field
        for j, (a, b) in enumerate(pairs):
            if a > b:
                where = lo_name + (f"[{j}]" if len(lo) > 1 else "")
                problems.append((where, f"expected <= {hi_name} ({num(b)}), got {show(a)}"))
    if problems:
        raise cross(problems)
    return obj


class Limits(Model):
    """Limits of the constrained NPGMV (paper §8): inputs, input rates, predicted outputs (soft,
    ``soft_penalty`` on the slack). Display units; ``null``/``.inf`` = no limit."""

    u_min: per("inputs", LowerLimit) = Field((-math.inf,), description="input lower limit")
    u_max: per("inputs", UpperLimit) = Field((math.inf,), description="input upper limit")
    du_min: per("inputs", LowerLimit) = Field((-math.inf,), description="input rate lower limit")
    du_max: per("inputs", UpperLimit) = Field((math.inf,), description="input rate upper limit")
    y_min: per("outputs", LowerLimit) = Field((-math.inf,), description="output lower limit (soft)")
    y_max: per("outputs", UpperLimit) = Field((math.inf,), description="output upper limit (soft)")
    soft_penalty: PosFloat = Field(1e4, description="penalty weight on output-limit slack")

    @property
    def active(self) -> bool:
        vals = (self.u_min, self.u_max, self.du_min, self.du_max, self.y_min, self.y_max)
        return any(math.isfinite(x) for v in vals for x in v)

    @model_validator(mode="after")
    def _check(self):
        return _limits_ordered(
            self, (("u", "u_min", "u_max"), ("du", "du_min", "du_max"), ("y", "y_min", "y_max"))
        )


class QPConfig(Model):
    """Settings of the constrained solver."""

    iters: PosInt = Field(100, description="maximum QP iterations (fixed, jit-friendly)")
    tol: PosFloat = Field(1e-8, description="QP convergence tolerance")


class Iterate(Model):
    """Scheduling by re-predicting along the new solution ``iterate`` times."""

    iterate: PosInt = Field(description="number of prediction passes, >= 1")


def _sched_tag(v):
    return "iterate" if isinstance(v, (Mapping, Iterate)) else "mode"


Scheduling = Annotated[
    Annotated[choice("frozen", "previous"), Tag("mode")] | Annotated[Iterate, Tag("iterate")],
    Discriminator(_sched_tag),
]


def _profile(v):
    """A control profile ``[[interval_length, repetitions], ...]`` (paper §4.1) or null."""
    if v is None:
        return None
    from npgmv_jax.profiles import validate_profile

    if not isinstance(v, (list, tuple)):
        raise expected("a list of [interval_length, repetitions] pairs, or null")
    try:
        return validate_profile(v, None, field="profile")
    except ValueError as e:
        where, _, msg = str(e).partition(": ")
        rel = where[len("profile") :] if where.startswith("profile") else ""
        raise PydanticCustomError(
            "config_message", "{message}", {"message": msg, "relpath": rel}
        ) from None


ProfileType = Annotated[
    tuple[tuple[int, int], ...] | None,
    PlainValidator(_profile),
    WithJsonSchema({"type": ["array", "null"]}),
]


def _delay(v):
    return "auto" if v == "auto" else "int"


DelayType = Annotated[
    Annotated[Literal["auto"], Tag("auto")] | Annotated[NonNegInt, Tag("int")],
    Discriminator(_delay),
]


class NPGMVConfig(Model):
    """NPGMV controller (paper §5-§8); constrained when ``limits`` has a finite entry."""

    type: Literal["npgmv"]
    horizon: NonNegInt = Field(10, description="error horizon N (errors t+k .. t+k+N)")
    delay: DelayType = Field(
        "auto", description="model delay k [samples]; 'auto' = the plant's delay + io_delay"
    )
    beta: choice(0, 1) = Field(1, description="0: absolute control, 1: incremental (Δu)")
    profile: ProfileType = Field(
        None,
        description="control profile [[length, reps], ...] covering N+1 samples; null = a "
        "move every sample",
    )
    scheduling: Scheduling = Field(
        "previous",
        description="horizon matrices: 'frozen' (at t), 'previous' (along the previous "
        "solution's prediction) or {iterate: n}",
    )
    estimator: choice("kalman", "kalman_full", "state") = Field(
        "kalman", description="reduced Kalman filter, full filter, or the true state"
    )
    discretisation: Str | None = Field(
        None, description="the controller model's discretisation; null = the plant's default"
    )
    relative_degree: Annotated[
        Annotated[Literal["auto"], Tag("auto")] | Annotated[NonNegInt, Tag("int")],
        Discriminator(_delay),
    ] = Field(
        "auto",
        description="d of the through-term re-parametrisation (output map C0 A0^d, delay k + d): "
        "'auto' = the model's relative degree where the PID-derived F0 needs it, else 0",
    )
    weights: Weights = Field(default_factory=Weights, description="cost weightings")
    noise: FilterNoise = Field(default_factory=FilterNoise, description="filter noise model")
    limits: Limits = Field(default_factory=Limits, description="constraints; all infinite = none")
    qp: QPConfig = Field(default_factory=QPConfig, description="QP solver settings")
    solver: choice("auto", "special", "cholesky", "newton", "gpc") = Field(
        "auto", description="unconstrained solve (auto: special form for W1 = I, else Newton)"
    )
    newton_iters: PosInt = Field(20, description="Newton iterations of the general solution")

    @property
    def n_moves(self) -> int:
        """Number of moves ``nv`` of the profile (``N + 1`` without one)."""
        if self.profile is None:
            return self.horizon + 1
        return sum(reps for _, reps in self.profile)

    @field_validator("discretisation")
    @classmethod
    def _disc(cls, v, info: ValidationInfo):
        allowed = ((info.context or {}).get("discretisations")) or None
        if v is not None and allowed is not None and v not in allowed:
            raise expected("one of " + ", ".join(repr(a) for a in allowed))
        return v

    @model_validator(mode="after")
    def _check(self, info: ValidationInfo):
        from npgmv_jax.profiles import validate_profile

        problems = []
        if self.profile is not None:
            try:
                validate_profile([list(r) for r in self.profile], self.horizon, field="profile")
            except ValueError as e:
                problems.append(("profile", str(e).partition(": ")[2]))
        lam = self.weights.lam
        if isinstance(lam, tuple) and not problems and len(lam) != self.n_moves:
            problems.append(
                (
                    "weights.lambda",
                    f"expected a scalar or {self.n_moves} values (one per move, nv), got {len(lam)}",
                )
            )
        ins = channels_of(info, "inputs")
        if isinstance(lam, tuple) and ins is not None:
            for i, row in enumerate(lam):
                if isinstance(row, tuple) and len(row) not in (1, len(ins)):
                    problems.append(
                        (
                            f"weights.lambda[{i}]",
                            f"expected 1 or {len(ins)} values (one per input), got {len(row)}",
                        )
                    )
                    break
        if problems:
            raise cross(problems)
        return self


Controller = Annotated[PIDConfig | NPGMVConfig, Field(discriminator="type")]


# ---------------------------------------------------------------------------------------------
# Output and execution


class OutputConfig(Model):
    """What a study writes besides its tables (always: config.yaml, JSON, CSV, Markdown)."""

    figures: Bool = Field(True, description="write figures")
    formats: Annotated[tuple[choice("png", "pdf", "svg"), ...], Field(min_length=1)] = Field(
        ("png",), description="figure formats"
    )
    dpi: Annotated[int, Field(ge=20, le=1200, strict=True)] = Field(
        150, description="raster resolution of figures, in [20, 1200]"
    )
    trajectories: Bool = Field(True, description="save the nominal time series (npz)")


class DistributedConfig(Model):
    """One process of a multi-host run (``jax.distributed.initialize``)."""

    coordinator: Str = Field(description="host:port of process 0 (the same on every process)")
    num_processes: PosInt = Field(description="number of processes (one per host)")
    process_id: NonNegInt = Field(description="this process's index, 0 .. num_processes - 1")

    @model_validator(mode="after")
    def _check(self):
        problems = []
        if self.process_id >= self.num_processes:
            problems.append(
                (
                    "process_id",
                    f"expected < num_processes ({self.num_processes}), got {self.process_id}",
                )
            )
        host, _, port = self.coordinator.rpartition(":")
        if not host or not port.isdigit():
            problems.append(("coordinator", f"expected 'host:port', got {self.coordinator!r}"))
        if problems:
            raise cross(problems)
        return self


class ExecutionConfig(Model):
    """Where the batched Monte-Carlo rollouts run (results do not depend on it)."""

    shard: Bool = Field(False, description="lay the samples over all JAX devices")
    host_devices: PosInt | None = Field(
        None, description="CPU only: split this host into N XLA devices before JAX starts"
    )
    distributed: DistributedConfig | None = Field(
        None, description="multi-host run: this process's place (jax.distributed.initialize)"
    )


# ---------------------------------------------------------------------------------------------
# The study


def _kind_type(kind: str):
    def validate(v):
        if v == kind:
            return v
        hint = f" (a {v} config: use `npgmv {v}`)" if v in ("run", "tune", "sweep") else ""
        raise PydanticCustomError(
            "config_message",
            "{message}",
            {"message": f"expected {kind!r}, got {show(v)}{hint}", "relpath": ""},
        )

    return Annotated[str, PlainValidator(validate), WithJsonSchema({"const": kind})]


class StudyConfig(Model):
    """What every study has: scenario, plant, controllers, output."""

    kind: str = "run"
    name: Name = Field("study", description="study name; names the output folder")
    description: Str = Field("", description="free text, copied into the report")
    seed: NonNegInt = Field(0, description="seed of every random draw (jax.random)")
    precision: choice("float64", "float32") = Field(
        "float64", description="floating-point precision of the whole study"
    )
    scenario: Scenario = Field(default_factory=Scenario, description="the simulated experiment")
    plant: PlantConfig = Field(default_factory=PlantConfig, description="the plant")
    controllers: Annotated[dict[Key, Controller], Field(min_length=1)] = Field(
        description="controllers compared, by key"
    )
    findings: Str | None = Field(
        "auto",
        description="the finding set checked on the results ('auto': the plant's, if any; "
        "null: none)",
    )
    output: OutputConfig = Field(default_factory=OutputConfig, description="figures and files")
    execution: ExecutionConfig = Field(
        default_factory=ExecutionConfig, description="devices and hosts of the rollouts"
    )

    @model_validator(mode="after")
    def _check_keys(self):
        problems = []
        act = self.scenario.actuator
        named = [("apply_to", i, k) for i, k in enumerate(act.apply_to)]
        named += [("limited_copies", i, k) for i, k in enumerate(act.limited_copies)]
        for field_name, i, key in named:
            if key not in self.controllers:
                problems.append(
                    (
                        f"scenario.actuator.{field_name}[{i}]",
                        f"expected one of the controllers ({', '.join(self.controllers)}), got {key!r}",
                    )
                )
        if problems:
            raise cross(problems)
        return self


class RunConfig(StudyConfig):
    """``npgmv run``: simulate every controller on the scenario (nominal or Monte-Carlo)."""

    kind: _kind_type("run") = Field("run", description="must be 'run'")


def base_dir_of(source: str | Path | None) -> Path | None:
    """The folder a config file's relative paths are resolved against."""
    return None if source is None else Path(source).resolve().parent
