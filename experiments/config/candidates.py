"""The candidate families of ``npgmv tune`` (``search.candidates``): scalings of the configured
weights on a grid or at random (``scales``), PID gains mapped to NPGMV weights by the paper's
§6.2 (``pid``) and GPC error weights (``gpc_weights``). Re-exported by
:mod:`experiments.config.studies`, whose tune config validates them against the tuned
controller."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Annotated, Literal

from pydantic import BeforeValidator, Discriminator, Field, Tag, model_validator
from pydantic_core import PydanticCustomError

from .errors import cross, expected, num, show
from .types import (
    Bool,
    Float,
    Model,
    NonNegFloat,
    PosFloat,
    PosInt,
    broadcast,
    choice,
    per_any,
)

__all__ = [
    "AXES",
    "AxisRange",
    "Candidates",
    "FAMILIES",
    "GPCCandidates",
    "GainRange",
    "GridCandidates",
    "PIDCandidates",
    "RandomCandidates",
]

AXES = {
    "kp": "outputs",
    "ki": "outputs",
    "kd": "outputs",
    "error_scale": "outputs",
    "f0_scale": "inputs",
    "lambda_scale": "inputs",
}
"""Candidate axes and their channels: PID gains of the error weighting (absolute), and scales of
the error weighting ``Pc``, of the control weighting (``F0`` with its dynamic part) and of
``Lambda``."""

AxisName = Annotated[choice(*AXES), Field(description="a candidate axis")]


class AxisRange(Model):
    """A random-search range: uniform on ``[low, high]``, or log-uniform with ``log: true``."""

    low: per_any(Float) = Field(description="lower end (scalar or per channel)")
    high: per_any(Float) = Field(description="upper end (scalar or per channel)")
    log: Bool = Field(False, description="sample log-uniformly (needs low > 0)")

    @model_validator(mode="after")
    def _check(self):
        problems = []
        n = max(len(self.low), len(self.high))
        try:
            pairs = list(zip(broadcast(self.low, n), broadcast(self.high, n), strict=True))
        except ValueError:
            return self
        for j, (a, b) in enumerate(pairs):
            if a > b:
                problems.append(("high", f"expected >= low ({num(a)}), got {show(b)} (entry {j})"))
            if self.log and a <= 0:
                problems.append(("low", f"expected > 0 for log: true, got {show(a)}"))
        if problems:
            raise cross(problems)
        return self


class GridCandidates(Model):
    """Family ``scales``: the Cartesian product of the axes' values (a value is a scalar or one
    per channel)."""

    family: Literal["scales"] = Field("scales", description="candidate family")
    kind: Literal["grid"]
    axes: dict[AxisName, Annotated[tuple[per_any(NonNegFloat), ...], Field(min_length=1)]] = Field(
        default_factory=lambda: {"f0_scale": ((0.25,), (0.5,), (1.0,), (2.0,), (4.0,))},
        description="axis -> list of values",
    )


class RandomCandidates(Model):
    """Family ``scales``: ``n`` candidates drawn from the axes' ranges (reproducible from the
    study's seed)."""

    family: Literal["scales"] = Field("scales", description="candidate family")
    kind: Literal["random"]
    n: PosInt = Field(256, description="number of candidates")
    axes: dict[AxisName, AxisRange] = Field(default_factory=dict, description="axis -> range")


class GainRange(Model):
    """A range of PID gains for a random family (drawn log-uniformly with the family's
    ``log: true``, else uniformly); ``low`` and ``high`` a scalar or one per output."""

    low: per_any(NonNegFloat) = Field(description="lower end (scalar or per output)")
    high: per_any(NonNegFloat) = Field(description="upper end (scalar or per output)")

    @model_validator(mode="after")
    def _check(self):
        n = max(len(self.low), len(self.high))
        try:
            pairs = list(zip(broadcast(self.low, n), broadcast(self.high, n), strict=True))
        except ValueError:
            return self
        problems = [
            ("high", f"expected >= low ({num(a)}), got {show(b)} (entry {j})")
            for j, (a, b) in enumerate(pairs)
            if a > b
        ]
        if problems:
            raise cross(problems)
        return self


def _range_or_values(v):
    return "range" if isinstance(v, (Mapping, GainRange)) else "values"


def _scalar_to_list(v):
    return [v] if isinstance(v, (int, float)) and not isinstance(v, bool) else v


Gain = Annotated[
    Annotated[GainRange, Tag("range")]
    | Annotated[tuple[per_any(NonNegFloat), ...], Field(min_length=1), Tag("values")],
    Discriminator(_range_or_values),
    BeforeValidator(_scalar_to_list),
    Field(
        description="a range {low, high} (kind: random) or values (kind: grid: the grid's values, "
        "each a scalar or one per output; kind: random: one fixed value, a scalar or per output)"
    ),
]


def _gain_values(v, kind: str) -> tuple:
    """A :data:`Gain` as its list of values (grid) or its one fixed value (random)."""
    if kind == "grid":
        return tuple(v)
    if len(v) == 1:
        return (v[0],)
    return (tuple(x[0] for x in v),) if all(len(x) == 1 for x in v) else tuple(v)


class PIDCandidates(Model):
    """Family ``pid`` (paper §6.2): PID gains per output, each screened on the frozen nominal
    linearisation of the tuned controller's model (``screen``), the survivors mapped to NPGMV
    weights (``Pc`` and ``Fc``, docs/algorithm.md: PID-derived weights). Needs the tuned
    controller's ``weights.control.F0: auto``. Candidate 0 is the config's own PID."""

    family: Literal["pid"] = Field(description="must be 'pid'")
    kind: choice("random", "grid") = Field("random", description="random draws or a grid")
    n: PosInt = Field(32, description="kind: random: number of candidates drawn")
    kp: Gain = Field(description="proportional gain [input unit / output unit]")
    ki: Gain = Field(((0.0,),), description="integral gain [1/s]")
    kd: Gain = Field(((0.0,),), description="derivative gain [s]")
    td: NonNegFloat = Field(0.0, description="derivative filter time constant [s] (fixed)")
    log: Bool = Field(True, description="kind: random: draw log-uniformly (ranges need low > 0)")
    per_channel: Bool = Field(True, description="kind: random: draw every output independently")
    screen: choice("delay_free", "strict", "none") = Field(
        "delay_free",
        description="delay_free: paper §6.2 (the PID on the delay-free frozen plant); strict: "
        "the loop delay, a damping floor (zeta_min); none: no screen",
    )
    rate_limit_screen: Bool = Field(
        False,
        description="add the describing-function test of the scenario's actuator rate limit "
        "(needs the tuned controller in scenario.actuator.apply_to with a rate_limit)",
    )
    amplitude_factor: PosFloat = Field(
        0.5, description="rate-limit screen: admissible command swing / the linear loop's peak"
    )
    zeta_min: NonNegFloat = Field(0.01, description="screen: strict: least pole damping ratio")
    keep_start: Bool = Field(
        True, description="keep candidate 0 (the config's PID) in the search even if screened out"
    )

    @model_validator(mode="after")
    def _check(self):
        problems = []
        for name in ("kp", "ki", "kd"):
            v = getattr(self, name)
            if isinstance(v, GainRange) and self.kind == "grid":
                problems.append((name, "expected a list of values for kind: grid, got a range"))
            elif isinstance(v, GainRange) and self.log and min(v.low) <= 0:
                problems.append(
                    (f"{name}.low", f"expected > 0 for log: true, got {show(min(v.low))}")
                )
            elif not isinstance(v, GainRange) and self.kind == "random":
                if len(_gain_values(v, "random")) != 1:
                    problems.append(
                        (name, "expected a range {low, high} or one value for kind: random")
                    )
        if problems:
            raise cross(problems)
        return self


class GPCCandidates(Model):
    """Family ``gpc_weights``: GPC costs (``F0 = 0``): error weightings ``Pc = K`` of PID gains
    (``kp`` given) or the config's ``Pc`` times ``error_scale``, and ``Lambda`` times
    ``lambda_scale``. Candidate 0 is the config's own weights."""

    family: Literal["gpc_weights"] = Field(description="must be 'gpc_weights'")
    kind: choice("random", "grid") = Field("random", description="random draws or a grid")
    n: PosInt = Field(32, description="kind: random: number of candidates drawn")
    kp: Gain | None = Field(
        None, description="proportional gain of Pc = K; null: scale the config's Pc"
    )
    ki: Gain = Field(((0.0,),), description="integral gain [1/s] (with kp)")
    kd: Gain = Field(((0.0,),), description="derivative gain [s] (with kp)")
    td: NonNegFloat = Field(0.0, description="derivative filter time constant [s] (fixed)")
    error_scale: Gain | None = Field(None, description="multiplier of Pc's rows (per output)")
    lambda_scale: Gain | None = Field(
        None, description="multiplier of Lambda's columns (per input)"
    )
    log: Bool = Field(True, description="kind: random: draw log-uniformly")
    per_channel: Bool = Field(True, description="kind: random: draw every channel independently")


FAMILIES = ("scales", "pid", "gpc_weights")


def _candidates_tag(v):
    if isinstance(v, (GridCandidates, RandomCandidates)):
        return v.kind
    if isinstance(v, (PIDCandidates, GPCCandidates)):
        return v.family
    if isinstance(v, Mapping):
        fam = v.get("family", "scales")
        return v.get("kind") if fam == "scales" else fam
    return None


def _check_candidates_tag(v):
    if not isinstance(v, Mapping):
        return v
    fam = v.get("family", "scales")
    if fam not in FAMILIES:
        raise expected("one of " + ", ".join(repr(f) for f in FAMILIES), "family", fam)
    if fam == "scales":
        if "kind" not in v:
            raise PydanticCustomError(
                "config_message", "{message}", {"message": "field required", "relpath": "kind"}
            )
        if v["kind"] not in ("grid", "random"):
            raise expected("'grid' or 'random'", "kind", v["kind"])
    return v


Candidates = Annotated[
    Annotated[GridCandidates, Tag("grid")]
    | Annotated[RandomCandidates, Tag("random")]
    | Annotated[PIDCandidates, Tag("pid")]
    | Annotated[GPCCandidates, Tag("gpc_weights")],
    Discriminator(_candidates_tag),
    BeforeValidator(_check_candidates_tag),
]
