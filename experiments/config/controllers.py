"""Controller configs: the PID baseline and NPGMV (weights, filter noise, limits, QP).

Per-channel fields follow :mod:`.types` (a scalar or one value per input / output). Units as in
:mod:`.schema`: limits and noise levels in display units, gains in model units.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    Discriminator,
    Field,
    PlainValidator,
    Strict,
    Tag,
    ValidationInfo,
    WithJsonSchema,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from .errors import cross, expected, num, show
from .types import (
    Bool,
    Float,
    LowerLimit,
    Model,
    NonNegFloat,
    NonNegInt,
    PosFloat,
    PosInt,
    Str,
    UpperLimit,
    broadcast,
    channels_of,
    choice,
    per,
)

__all__ = [
    "ControlWeight",
    "Controller",
    "FilterNoise",
    "Limits",
    "NPGMVConfig",
    "PIDConfig",
    "PIDWeight",
    "QPConfig",
    "TFWeight",
    "Weights",
]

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
    horizon_scaling: choice("gain", "hessian", "spread", "none") = Field(
        "gain",
        description="F0: auto with N > 0: how the control costing keeps its N = 0 weight "
        "(docs/algorithm.md, PID-derived weights): 'gain' matches the first move's gain, "
        "'hessian' the first move's Hessian ratio, 'spread' assumes flat sensitivities",
    )
    along_state: Bool = Field(
        False,
        description="F0: auto: evaluate F0 = (Ep E0(x))' along the state at xhat(t+k|t) "
        "instead of at the operating point",
    )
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
        "(absolute form: Pc = K, Fc = F0/(1 - z^-1)) or 'velocity' (Pc = (1 - z^-1) K, Fc = F0; "
        "leaves the level of u unweighted, so it can drift); 'auto' = position",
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
    y_relative: Bool = Field(
        False, description="y_min/y_max are changes from the operating point (no display offset)"
    )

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

    iters: PosInt = Field(
        100,
        description="maximum interior-point iterations (fixed, jit-friendly); limits that are a "
        "box on the moves take up to 8 active-set solves first, this budget only where those fail",
    )
    tol: PosFloat = Field(
        1e-8,
        description="QP convergence tolerance (relative KKT residuals); with precision: float32 "
        "at least 1e-6, a smaller one is raised to it (float32 cannot meet it)",
    )
    compact: (
        Literal["auto"]
        | Annotated[float, Strict(), Field(gt=0, le=1, allow_inf_nan=False)]
        | PosInt
        | None
    ) = Field(
        "auto",
        description="batched runs: the QP only on the samples whose unconstrained plan breaks a "
        "limit, gathered that many at a time: 'auto' (the library default, a quarter of the "
        "batch), a fraction of the batch in (0, 1], a number of samples >= 1, or null (the QP "
        "on every sample); the result is the same (more passes when more samples need it)",
    )
    relax: Bool = Field(
        False,
        description="infeasible hard limits (u(t-1) outside the amplitude box by more than one "
        "rate step) relaxed amplitude first and solved (QP status 3, status bit qp_relaxed) "
        "instead of failing (QP status 2, status bit qp_failed)",
    )
    warm_multipliers: Bool = Field(
        False,
        description="warm-start each QP with the previous step's multipliers (shifted) as well "
        "as its moves (for limits that are a box on the moves: the interior-point fallback only)",
    )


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
    input_model: choice("plant", "identity") = Field(
        "plant",
        description="the controller's input subsystem W1: the plant's own (e.g. a pump "
        "saturation; solved by Newton) or the identity (W1 = I; needed by the QP of limits)",
    )
    weights: Weights = Field(default_factory=Weights, description="cost weightings")
    noise: FilterNoise = Field(default_factory=FilterNoise, description="filter noise model")
    limits: Limits = Field(default_factory=Limits, description="constraints; all infinite = none")
    qp: QPConfig = Field(default_factory=QPConfig, description="QP solver settings")
    solver: choice("auto", "special", "cholesky", "riccati", "riccati_lu", "newton", "gpc") = Field(
        "auto",
        description="unconstrained solve: 'special' (dense LU), 'cholesky' (dense, static PSD "
        "F0), 'riccati' (O(N) recursion, static PSD F0), 'riccati_lu' (O(N), any linear Fc), "
        "'newton' (nonlinear W1), 'gpc' (Fc = 0); 'auto': Newton for a nonlinear W1, else "
        "special with limits or below the measured crossover in N, riccati_lu past it "
        "(npgmv_jax.control.solvers.auto_solver); with limits every W1 = I solver solves the "
        "dense QP",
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
