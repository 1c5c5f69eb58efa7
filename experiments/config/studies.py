"""``npgmv tune`` and ``npgmv sweep`` configs: a study plus a search or a grid."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, ValidationInfo, model_validator

from .errors import ConfigError, cross, num, parse_path, show
from .schema import NPGMVConfig, PIDWeight, RunConfig, StudyConfig, _kind_type
from .types import (
    Bool,
    Float,
    Key,
    Model,
    NonNegFloat,
    NonNegInt,
    PosFloat,
    PosInt,
    Str,
    broadcast,
    channels_of,
    choice,
    per_any,
)

__all__ = [
    "AXES",
    "AxisRange",
    "GridCandidates",
    "ObjectiveConfig",
    "ObjectiveTerms",
    "RandomCandidates",
    "RefineConfig",
    "SearchConfig",
    "SweepConfig",
    "TuneConfig",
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
    """Cartesian product of the axes' values (a value is a scalar or one per channel)."""

    kind: Literal["grid"]
    axes: dict[AxisName, Annotated[tuple[per_any(NonNegFloat), ...], Field(min_length=1)]] = Field(
        default_factory=lambda: {"f0_scale": ((0.25,), (0.5,), (1.0,), (2.0,), (4.0,))},
        description="axis -> list of values",
    )


class RandomCandidates(Model):
    """``n`` candidates drawn from the axes' ranges (reproducible from the study's seed)."""

    kind: Literal["random"]
    n: PosInt = Field(256, description="number of candidates")
    axes: dict[AxisName, AxisRange] = Field(default_factory=dict, description="axis -> range")


Candidates = Annotated[GridCandidates | RandomCandidates, Field(discriminator="kind")]


class ObjectiveTerms(Model):
    """Weights of the per-rollout metrics summed into one cost (display units)."""

    tracking: NonNegFloat = Field(1.0, description="RMS tracking error, summed over outputs")
    effort: NonNegFloat = Field(0.0, description="control standard deviation, summed over inputs")
    rate: NonNegFloat = Field(0.0, description="max control rate, summed over inputs")
    violation: NonNegFloat = Field(0.0, description="max constraint violation")


class ObjectiveConfig(Model):
    """Robust objective of a candidate over samples; lower is better.

    ``mean``, ``mean_std`` (mean + kappa std), ``cvar`` (mean of the worst ``alpha`` fraction),
    ``worst``. A diverged sample's cost is replaced by ``diverged_penalty`` (and counted).
    """

    kind: choice("mean", "mean_std", "cvar", "worst") = Field("mean_std", description="statistic")
    kappa: NonNegFloat = Field(1.0, description="std multiplier of mean_std")
    alpha: Annotated[float, Field(gt=0, le=1, strict=True)] = Field(
        0.1, description="tail fraction of cvar, in (0, 1]"
    )
    diverged_penalty: NonNegFloat = Field(1e3, description="cost of a diverged sample")
    terms: ObjectiveTerms = Field(default_factory=ObjectiveTerms, description="metric weights")


class SearchConfig(Model):
    """Batched robust search over candidate weightings."""

    candidates: Candidates = Field(
        default_factory=lambda: GridCandidates(kind="grid"), description="grid or random candidates"
    )
    chunk_size: PosInt = Field(64, description="candidates evaluated per vmapped batch")
    objective: ObjectiveConfig = Field(default_factory=ObjectiveConfig, description="objective")
    n_train: PosInt = Field(64, description="Monte-Carlo samples used to rank candidates")
    n_heldout: NonNegInt = Field(64, description="fresh samples used to report the winners")
    stability: Bool = Field(
        True,
        description="screen every candidate's frozen loop at the nominal operating point "
        "(spectral radius, small-gain margin)",
    )


class RefineConfig(Model):
    """Gradient refinement of the best candidates' continuous weights with optax."""

    steps: NonNegInt = Field(0, description="optimiser steps; 0 = no refinement")
    learning_rate: PosFloat = Field(1e-2, description="learning rate (log-scaled parameters)")
    schedule: choice("constant", "cosine", "exponential") = Field(
        "constant", description="learning-rate schedule"
    )
    top_k: PosInt = Field(1, description="number of best candidates refined")


class TuneConfig(StudyConfig):
    """``npgmv tune``: robust weight search (and refinement) for one NPGMV controller."""

    kind: _kind_type("tune") = Field("tune", description="must be 'tune'")
    tune: Key = Field("npgmv", description="key of the controller (type npgmv) being tuned")
    search: SearchConfig = Field(default_factory=SearchConfig, description="candidate search")
    refine: RefineConfig = Field(default_factory=RefineConfig, description="gradient refinement")

    @model_validator(mode="after")
    def _check_tuned(self, info: ValidationInfo):
        ctrl = self.controllers.get(self.tune)
        if ctrl is None:
            raise cross(
                [
                    (
                        "tune",
                        f"expected one of the controllers ({', '.join(self.controllers)}), got {self.tune!r}",
                    )
                ]
            )
        if not isinstance(ctrl, NPGMVConfig):
            raise cross(
                [("tune", f"expected an npgmv controller, got {self.tune!r} of type {ctrl.type!r}")]
            )
        err = ctrl.weights.error
        is_pid = all(isinstance(e, PIDWeight) for e in (err if isinstance(err, tuple) else (err,)))
        problems = []
        cands = self.search.candidates
        for axis in cands.axes:
            if axis in ("kp", "ki", "kd") and not is_pid:
                problems.append(
                    (
                        f"search.candidates.axes.{axis}",
                        f"needs a PID error weighting on controllers.{self.tune}",
                    )
                )
            names = channels_of(info, AXES[axis])
            if names is None:
                continue
            values = cands.axes[axis]
            rows = values if isinstance(cands, GridCandidates) else (values.low, values.high)
            for i, v in enumerate(rows):
                if len(v) not in (1, len(names)):
                    where = f"search.candidates.axes.{axis}" + (
                        f"[{i}]" if isinstance(cands, GridCandidates) else f".{('low', 'high')[i]}"
                    )
                    problems.append(
                        (
                            where,
                            f"expected a scalar or {len(names)} values (one per {AXES[axis][:-1]}), got {len(v)}",
                        )
                    )
        if problems:
            raise cross(problems)
        return self


_SWEEP_ONLY = ("kind", "grid", "mode", "objective", "evaluate", "chunk_size")


class SweepConfig(StudyConfig):
    """``npgmv sweep``: re-run the study over a grid of field values (dotted paths)."""

    kind: _kind_type("sweep") = Field("sweep", description="must be 'sweep'")
    grid: Annotated[
        dict[Str, Annotated[tuple[Any, ...], Field(min_length=1)]], Field(min_length=1)
    ] = Field(description="dotted field path (e.g. controllers.npgmv.horizon) -> list of values")
    mode: choice("product", "zip") = Field("product", description="combine the paths' values")
    objective: ObjectiveConfig = Field(default_factory=ObjectiveConfig, description="objective")
    evaluate: tuple[Key, ...] | None = Field(
        None,
        description="controllers simulated at each point; null = those the grid's paths name "
        "(controllers.<key>...), or every controller if none is named",
    )
    chunk_size: PosInt = Field(64, description="points evaluated per vmapped batch")

    def base(self) -> RunConfig:
        """The study without the sweep fields, as a :class:`RunConfig`."""
        from . import resolve, validate_config

        data = {k: v for k, v in resolve(self).items() if k not in _SWEEP_ONLY}
        return validate_config(data, "run")

    @model_validator(mode="after")
    def _check_grid(self, info: ValidationInfo):
        from . import apply_overrides_data, resolve

        problems = []
        base = {k: v for k, v in resolve(self).items() if k not in _SWEEP_ONLY}
        lengths = set()
        for path, values in self.grid.items():
            where = f"grid[{path!r}]"
            lengths.add(len(values))
            try:
                loc = parse_path(path)
            except ValueError as e:
                problems.append((where, str(e)))
                continue
            if not loc or loc[0] in _SWEEP_ONLY:
                problems.append(
                    (where, f"expected a path into the study (not {_SWEEP_ONLY}), got {path!r}")
                )
                continue
            for i, value in enumerate(values):
                try:
                    apply_overrides_data(RunConfig, base, {path: value}, context=info.context)
                except ConfigError as e:
                    path_problem = _is_path_problem(e)
                    sub = where if len(values) == 1 or path_problem else f"{where}[{i}]"
                    problems.extend((sub, str(p)) for p in e.problems)
                    if path_problem:
                        break
        for i, key in enumerate(self.evaluate or ()):
            if key not in self.controllers:
                problems.append(
                    (
                        f"evaluate[{i}]",
                        f"expected one of the controllers ({', '.join(self.controllers)}), got {key!r}",
                    )
                )
        if self.mode == "zip" and len(lengths) > 1:
            problems.append(
                (
                    "grid",
                    f"expected lists of equal length for mode: zip, got lengths {sorted(lengths)}",
                )
            )
        if problems:
            raise cross(problems)
        return self


def _is_path_problem(err: ConfigError) -> bool:
    return any(p.message.startswith(("unknown key", "cannot set", "index")) for p in err.problems)
