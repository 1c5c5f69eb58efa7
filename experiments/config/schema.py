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
    PrivateAttr,
    Tag,
    ValidationError,
    ValidationInfo,
    model_validator,
)
from pydantic_core import PydanticCustomError

from .controllers import (
    Controller,
    ControlWeight,
    FilterNoise,
    Limits,
    NPGMVConfig,
    PIDConfig,
    PIDWeight,
    TFWeight,
    Weights,
)
from .errors import Desc, cross, expected, join, num, problems_from, show
from .plant import PlantLookupError, absolute_factory, build_plant, resolve_spec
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
    relative: Bool = Field(
        False, description="values are changes from the operating point (no display offset)"
    )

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
    relative: Bool = Field(
        False, description="values are changes from the operating point (no display offset)"
    )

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
    relative: Bool = Field(
        False, description="values are changes from the operating point (no display offset)"
    )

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
    """The plant: a registered ``kind`` (or ``python`` with a ``factory``), its parameters and
    their Monte-Carlo uncertainty.

    ``params`` are validated by the plant's own parameter model (defaults filled in);
    ``uncertainty`` maps a parameter to a distribution (``kind: uniform_frac | uniform | normal |
    lognormal | choice | fixed``, the rules of :mod:`tuning.uncertainty`, inside the parameter's
    support).
    """

    kind: Str = Field("two_link_arm", description="registered plant name, or 'python'")
    factory: Str | None = Field(
        None, description="kind: python: 'package.module:function' or 'file.py:function'"
    )
    params: dict[Str, Any] = Field(default_factory=dict, description="plant parameters")
    uncertainty: dict[Str, dict[Str, Any]] = Field(
        default_factory=dict, description="parameter -> distribution for Monte-Carlo samples"
    )

    _spec: Any = PrivateAttr(None)

    @model_validator(mode="after")
    def _check(self, info: ValidationInfo):
        ctx = info.context or {}
        try:
            spec = resolve_spec(self.kind, self.factory, ctx.get("base_dir"))
            if self.factory is not None:  # the file it names, wherever it is validated again
                object.__setattr__(
                    self, "factory", absolute_factory(self.factory, ctx.get("base_dir"))
                )
        except PlantLookupError as e:
            raise cross([(e.field, e.message)]) from None
        self._spec = spec
        problems: list[tuple[str, str]] = []
        filled = _validated_params(spec, self.params, "params", problems)
        if filled is not None:
            object.__setattr__(self, "params", filled)
            try:
                nominal = build_plant(spec, filled).nominal
            except ValueError as e:
                problems.append(("params", f"the plant could not be built: {e}"))
            else:
                _check_uncertainty(spec, nominal, self.uncertainty, problems)
        if problems:
            raise cross(problems)
        return self

    @property
    def spec(self):
        """The :class:`~npgmv_jax.plants.PlantSpec` found by validation."""
        return self._spec if self._spec is not None else resolve_spec(self.kind, self.factory)


def _validated_params(spec, params, where, problems):
    try:
        return spec.params.model_validate(dict(params)).model_dump()
    except ValidationError as e:
        for p in problems_from(e, spec.params):
            problems.append((join(where, p.path), p.message))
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
    stability: choice("none", "n0", "full") = Field(
        "n0",
        description="design-time stability facts in metrics.json: 'n0' the stable-inverse "
        "condition of every N = 0 NPGMV controller (cheap), 'full' also the frozen-loop "
        "spectral radius of every NPGMV controller (one linearisation each), 'none'",
    )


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


def _processes(v):
    if v == "auto" or (isinstance(v, int) and not isinstance(v, bool) and v >= 1):
        return v
    raise expected("'auto' or an int >= 1", value=v)


Processes = Annotated[
    Any,
    PlainValidator(_processes),
    WithJsonSchema({"anyOf": [{"const": "auto"}, {"type": "integer", "minimum": 1}]}),
    Desc("'auto' or an int >= 1"),
]


class ExecutionConfig(Model):
    """Where the batched Monte-Carlo rollouts run (results do not depend on it)."""

    shard: Bool = Field(False, description="lay the samples over all JAX devices")
    host_devices: PosInt | None = Field(
        None, description="CPU only: split this host into N XLA devices before JAX starts"
    )
    distributed: DistributedConfig | None = Field(
        None, description="multi-host run: this process's place (jax.distributed.initialize)"
    )
    processes: Processes = Field(
        "auto",
        description="local worker processes of `npgmv run/sweep/tune`, each pinned to its own "
        "core, the samples split between them (jax.distributed on localhost); 'auto': one per "
        "core when the run is large enough to repay their start, else 1 (README.md, section Performance)",
    )
    pin: choice("auto", True, False) = Field(
        "auto",
        description="pin each process to one core (os.sched_setaffinity); 'auto': when "
        "processes > 1",
    )

    @model_validator(mode="after")
    def _check(self):
        if self.processes != "auto" and self.processes > 1:
            for name in ("host_devices", "distributed"):
                if getattr(self, name) is not None:
                    raise cross(
                        [
                            (
                                "processes",
                                f"expected 1 or 'auto' with execution.{name} set, got "
                                f"{self.processes} (local processes replace {name})",
                            )
                        ]
                    )
        return self


# ---------------------------------------------------------------------------------------------
# The study


def kind_message(kind: str, v) -> str:
    """The problem of a config whose ``kind`` is ``v`` read as a ``kind`` config."""
    hint = f" (a {v} config: use `npgmv {v}`)" if v in ("run", "tune", "sweep") else ""
    return f"expected {kind!r}, got {show(v)}{hint}"


def _kind_type(kind: str):
    def validate(v):
        if v == kind:
            return v
        raise PydanticCustomError(
            "config_message", "{message}", {"message": kind_message(kind, v), "relpath": ""}
        )

    return Annotated[str, PlainValidator(validate), WithJsonSchema({"const": kind})]


class StudyConfig(Model):
    """What every study has: scenario, plant, controllers, output."""

    kind: str = "run"
    name: Name = Field("study", description="study name; names the output folder")
    description: Str = Field("", description="free text, copied into the report")
    seed: NonNegInt = Field(0, description="seed of every random draw (jax.random)")
    precision: choice("float64", "float32") = Field(
        "float64",
        description="floating-point precision of the whole study (the noise differs: JAX draws "
        "other samples from the same key in float32; compare precisions without noise or over "
        "Monte-Carlo statistics)",
    )
    scenario: Scenario = Field(default_factory=Scenario, description="the simulated experiment")
    plant: PlantConfig = Field(default_factory=PlantConfig, description="the plant")
    controllers: Annotated[dict[Key, Controller], Field(min_length=1)] = Field(
        description="controllers compared, by key"
    )
    variants: dict[Name, dict[Str, Any]] = Field(
        default_factory=dict,
        description="named sets of overrides {dotted path: value} (e.g. operating points): "
        "every controller runs on every variant, results keyed '<controller>@<variant>'",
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
    def _check_variants(self, info: ValidationInfo):
        from . import _variant_problems

        problems = _variant_problems(self, info)
        if problems:
            raise cross(problems)
        return self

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
