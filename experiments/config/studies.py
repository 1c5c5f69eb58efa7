"""``npgmv tune`` and ``npgmv sweep`` configs: a study plus a search or a grid."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import Field, ValidationInfo, model_validator

from .candidates import (  # noqa: F401 - re-exported: the search's candidate families
    AXES,
    FAMILIES,
    AxisRange,
    Candidates,
    GainRange,
    GPCCandidates,
    GridCandidates,
    PIDCandidates,
    RandomCandidates,
    _gain_values,
)
from .errors import ConfigError, cross, parse_path
from .schema import NPGMVConfig, PIDWeight, RunConfig, StudyConfig, _kind_type
from .types import (
    Bool,
    Key,
    Model,
    NonNegFloat,
    NonNegInt,
    PosFloat,
    PosInt,
    Str,
    channels_of,
    choice,
)

__all__ = [
    "AXES",
    "AxisRange",
    "FAMILIES",
    "GPCCandidates",
    "GainRange",
    "GridCandidates",
    "PIDCandidates",
    "ObjectiveConfig",
    "ObjectiveTerms",
    "RandomCandidates",
    "RefineConfig",
    "SearchConfig",
    "SweepConfig",
    "TuneConfig",
    "ValidationConfig",
]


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
        default_factory=lambda: GridCandidates(kind="grid"),
        description="the candidate family: scales (kind: grid or random over axes), pid "
        "(§6.2's screened PIDs) or gpc_weights",
    )
    chunk_size: PosInt = Field(64, description="candidates per resumable search chunk")
    rollout_batch: PosInt = Field(
        32,
        description="rollouts per compiled call: every evaluation of the tune (search, report, "
        "refinement steps, nominal runs) is cut into batches of this size, so the rollout "
        "compiles once",
    )
    objective: ObjectiveConfig = Field(default_factory=ObjectiveConfig, description="objective")
    n_train: PosInt = Field(64, description="Monte-Carlo samples used to rank candidates")
    n_heldout: NonNegInt = Field(64, description="fresh samples used to report the winners")
    validate_top: NonNegInt = Field(
        4,
        description="the best candidates by the train objective that are also evaluated on the "
        "held-out and validation samples; the search best is the best of them (and the start) by "
        "the final choice's rule; 0 = the train ranking alone",
    )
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


class ValidationConfig(Model):
    """Validation samples: a wider or shifted plant uncertainty on which every stage is reported
    and which guards the refinement (a step that worsens it is vetoed)."""

    n: NonNegInt = Field(32, description="validation samples; 0 = none")
    uncertainty: dict[Str, dict[Str, Any]] | None = Field(
        None,
        description="parameter -> distribution (the rules of plant.uncertainty); null = "
        "plant.uncertainty",
    )
    veto: Bool = Field(True, description="stop the refinement at a step that worsens validation")
    tolerance: NonNegFloat = Field(
        0.0,
        description="relative worsening of the validation objective a step may have: vetoed when "
        "above the last accepted step's times (1 + tolerance)",
    )
    rho_max: PosFloat | None = Field(
        None,
        description="also veto a step whose frozen-loop spectral radius exceeds this at the "
        "margin points (nominal, each validation parameter at its extremes); null = no check",
    )


class TuneConfig(StudyConfig):
    """``npgmv tune``: robust weight search (and refinement) for one NPGMV controller."""

    kind: _kind_type("tune") = Field("tune", description="must be 'tune'")
    tune: Key = Field("npgmv", description="key of the controller (type npgmv) being tuned")
    search: SearchConfig = Field(default_factory=SearchConfig, description="candidate search")
    refine: RefineConfig = Field(default_factory=RefineConfig, description="gradient refinement")
    validation: ValidationConfig = Field(
        default_factory=ValidationConfig, description="validation samples and the refinement guard"
    )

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
        problems: list[tuple[str, str]] = []
        cands = self.search.candidates
        if isinstance(cands, (GridCandidates, RandomCandidates)):
            _check_axes(self.tune, ctrl, cands, info, problems)
        else:
            _check_family(self, ctrl, cands, info, problems)
        if ctrl.weights.control.along_state:
            problems.append(
                (
                    f"controllers.{self.tune}.weights.control.along_state",
                    "expected false: npgmv tune varies F0 per candidate, a state-dependent F0 "
                    "is built for one PID",
                )
            )
        _check_validation(self, problems)
        if problems:
            raise cross(problems)
        return self


def _is_pid(ctrl) -> bool:
    err = ctrl.weights.error
    return all(isinstance(e, PIDWeight) for e in (err if isinstance(err, tuple) else (err,)))


def _check_axes(key, ctrl, cands, info, problems) -> None:
    """Family ``scales``: gain axes need a PID error weighting; per-channel value counts."""
    is_pid = _is_pid(ctrl)
    for axis in cands.axes:
        where = f"search.candidates.axes.{axis}"
        if axis in ("kp", "ki", "kd") and not is_pid:
            problems.append((where, f"needs a PID error weighting on controllers.{key}"))
        names = channels_of(info, AXES[axis])
        if names is None:
            continue
        values = cands.axes[axis]
        rows = values if isinstance(cands, GridCandidates) else (values.low, values.high)
        for i, v in enumerate(rows):
            if len(v) not in (1, len(names)):
                sub = f"[{i}]" if isinstance(cands, GridCandidates) else f".{('low', 'high')[i]}"
                problems.append(
                    (
                        where + sub,
                        f"expected a scalar or {len(names)} values (one per "
                        f"{AXES[axis][:-1]}), got {len(v)}",
                    )
                )


def _gain_entries(v):
    """``(relative path, value)`` of every per-channel entry of a :data:`Gain`."""
    if isinstance(v, GainRange):
        return [("low", v.low), ("high", v.high)]
    return [(f"[{i}]", x) for i, x in enumerate(v)]


def _qp_keeps_rate(ctrl, rate_limit) -> bool:
    """The controller's own rate limits (its QP's ``du_min``/``du_max``) are within the
    actuator's ``rate_limit`` on every channel (a one-entry list stands for every channel)."""
    lim = getattr(ctrl, "limits", None)
    if lim is None:
        return False
    lo, hi, rate = list(lim.du_min), list(lim.du_max), [abs(float(r)) for r in rate_limit]
    n = max(len(lo), len(hi), len(rate))
    pick = lambda v, i: v[0] if len(v) == 1 else v[i]
    if any(len(v) not in (1, n) for v in (lo, hi, rate)):
        return False
    return all(pick(hi, i) <= pick(rate, i) and -pick(lo, i) <= pick(rate, i) for i in range(n))


def _check_family(config, ctrl, cands, info, problems) -> None:
    """Families ``pid`` and ``gpc_weights``: what the tuned controller must have; channel counts."""
    where = "search.candidates"
    key = config.tune
    if isinstance(cands, PIDCandidates):
        if ctrl.weights.control.F0 != "auto":
            problems.append(
                (
                    f"{where}.family",
                    f"family pid maps PIDs to (Pc, Fc) by F0: auto; controllers.{key}.weights"
                    ".control.F0 is explicit (use family: scales with kp/ki/kd axes, or F0: auto)",
                )
            )
        act = config.scenario.actuator
        if cands.rate_limit_screen and (key not in act.apply_to or act.rate_limit is None):
            problems.append(
                (
                    f"{where}.rate_limit_screen",
                    f"needs scenario.actuator.rate_limit and {key!r} in scenario.actuator.apply_to",
                )
            )
        elif cands.rate_limit_screen and _qp_keeps_rate(ctrl, act.rate_limit):
            problems.append(
                (
                    f"{where}.rate_limit_screen",
                    f"controllers.{key}.limits keep every move within scenario.actuator.rate_limit "
                    f"{list(act.rate_limit)} (its QP's du_min/du_max), so the actuator's rate "
                    "limit never acts and its describing-function test would drop stable "
                    "candidates; expected rate_limit_screen: false (screen: delay_free or strict "
                    "still applies)",
                )
            )
    outs = channels_of(info, "outputs")
    ins = channels_of(info, "inputs")
    fields = {"kp": outs, "ki": outs, "kd": outs, "error_scale": outs, "lambda_scale": ins}
    for name, names in fields.items():
        v = getattr(cands, name, None)
        if v is None or names is None:
            continue
        if isinstance(v, tuple) and cands.kind == "random":
            entries = [("", _gain_values(v, "random")[0])]
        else:
            entries = _gain_entries(v)
        for sub, x in entries:
            if len(x) not in (1, len(names)):
                problems.append(
                    (
                        f"{where}.{name}{('.' + sub) if sub and sub[0] != '[' else sub}",
                        f"expected a scalar or {len(names)} values (one per channel), got {len(x)}",
                    )
                )


def _check_validation(config, problems) -> None:
    """``validation.uncertainty``: the rules of ``plant.uncertainty`` (tuning.uncertainty)."""
    spec = config.validation.uncertainty
    if spec is None:
        return
    from tuning.uncertainty import UncertaintyError, supports_of_model, validate_spec

    from .plant import build_plant

    try:
        nominal = build_plant(config.plant.spec, config.plant.params).nominal
    except ValueError:
        return  # reported by the plant's own validation
    numeric = {k: v for k, v in nominal.items() if not (isinstance(v, (bool, str)) or v is None)}
    try:
        validate_spec(spec, numeric, supports_of_model(config.plant.spec.params))
    except UncertaintyError as e:
        problems.append((".".join(["validation.uncertainty", *map(str, e.path)]), e.message))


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
