"""Study configuration: YAML -> frozen, validated pydantic v2 models (STYLE §10).

A configuration is loaded and validated *before* anything is built or compiled. Every problem in a
file is collected and reported together as a :class:`ConfigError` (a ``ValueError``), one line per
problem, naming the dotted field path, what was expected and what was got, e.g.::

    configs/bad.yaml:41: controllers.npgmv.horizon: expected int >= 0, got -3
    configs/bad.yaml:7: scenario.Ts: expected float > 0, got 'abc'
    configs/bad.yaml:44: controllers.npgmv.foo: unknown key
    configs/bad.yaml:20: plant.params.m1: field required

Units. Angles a user writes as *signals* are degrees (reference waypoints, initial angles,
measurement noise, the filter's measurement std, output limits ``y_min``/``y_max``) and so is the
arm parameter ``de``; the divergence bound is in rad (``max_abs_q_rad``); torques are N m, torque
rates N m per sample, times s. Gains (PD ``kp``/``kd``, PID error weightings) act on the model's
signals in SI units (rad, rad/s).

Per-joint values ("per channel") are a scalar (the same for every joint) or a list with one value
per joint (``N_JOINTS = 2`` for the two-link arm); use :func:`per_channel` to broadcast.

Schema (``RunConfig``; defaults in the field descriptions)::

    kind: run                       name, description, seed
    scenario:    Ts, duration, substeps, q0_deg, samples,
                 reference: {waypoints: per joint [[t_s, angle_deg], ...], interpolation, smoothing}
                 torque_disturbance: {std, pole}, measurement_noise_deg,
                 divergence: {max_abs_q_rad, max_abs_tau}
    plant:       kind: two_link_arm, params: {m1, l1, me, de, I1, lc1, Ie, lce, d1, d2},
                 uncertainty: {param: {kind: uniform_frac|uniform|normal|lognormal|choice|fixed,
                                       ...}}
    controllers: {key: PD (type: pd) | NPGMV (type: npgmv)}
      pd:    kp, kd, derivative, derivative_filter, rate_limit, amplitude_limit
      npgmv: horizon, delay, beta, profile, scheduling, estimator, discretisation, relative_degree,
             weights: {error: PID {kp, ki, kd, td} | TF {num, den} (one, or one per joint),
                       pid_form, control: {F0, scale, dynamic}, lambda},
             noise: {process_std, measurement_std_deg},
             limits: {u_min, u_max, du_min, du_max, y_min, y_max, soft_penalty},
             qp: {iters, tol}, solver, newton_iters
    output:      figures, formats, dpi, trajectories

``TuneConfig`` adds ``tune`` (the controller key tuned), ``search`` {candidates (grid | random),
chunk_size, objective {kind, kappa, alpha, diverged_penalty, terms}, n_train, n_heldout, stability}
and ``refine`` {steps, learning_rate, schedule, top_k}. ``SweepConfig`` adds ``grid`` (dotted field
path -> list of values, each validated against the schema), ``mode``, ``objective``, ``evaluate``
(the controllers simulated at each point) and ``chunk_size``.

API: :func:`load_config`, :func:`validate_config`, :func:`resolve`, :func:`apply_overrides`,
:func:`per_channel`, :func:`parse_path`, :func:`load_yaml`.
"""

import difflib
import math
import numbers
import re
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    PlainValidator,
    Tag,
    ValidationError,
    WithJsonSchema,
    model_validator,
)
from pydantic_core import PydanticCustomError

N_JOINTS = 2
"""Number of joints (control channels, outputs) of the two-link arm (spec §11)."""

ARM_PARAMS = ("m1", "l1", "me", "de", "I1", "lc1", "Ie", "lce", "d1", "d2")
"""Names of the arm's physical parameters ``theta`` (spec §11), in this order."""

_POSITIVE_PARAMS = frozenset({"m1", "l1", "me", "I1", "lc1", "Ie", "lce"})
_NONNEG_PARAMS = frozenset({"d1", "d2"})

__all__ = [
    "ARM_PARAMS",
    "N_JOINTS",
    "ArmParams",
    "ConfigError",
    "ControlWeight",
    "FilterNoise",
    "Limits",
    "NPGMVConfig",
    "ObjectiveConfig",
    "OutputConfig",
    "PDConfig",
    "PIDWeight",
    "PlantConfig",
    "Problem",
    "RefineConfig",
    "RunConfig",
    "Scenario",
    "SearchConfig",
    "StudyConfig",
    "SweepConfig",
    "TFWeight",
    "TuneConfig",
    "Weights",
    "apply_overrides",
    "format_path",
    "load_config",
    "load_yaml",
    "parse_path",
    "per_channel",
    "resolve",
    "validate_config",
]


# ---------------------------------------------------------------------------------------------
# Errors


@dataclass(frozen=True)
class Problem:
    """One configuration problem: where (``loc``, a path tuple; ``line`` in the file) and what."""

    loc: tuple  # path of str keys and int indices; () for the whole file
    message: str
    line: int | None = None

    @property
    def path(self) -> str:
        """The dotted field path, e.g. ``controllers.npgmv.weights.error[1].kp``."""
        return format_path(self.loc)

    def __str__(self) -> str:
        return f"{self.path}: {self.message}" if self.loc else self.message


class ConfigError(ValueError):
    """A configuration could not be read or failed validation.

    Attributes:
      problems: the :class:`Problem` s found, all of them, in file order.
      source: the file (or ``"overrides"``) the problems refer to, if any.
    """

    def __init__(self, problems: Sequence[Problem | str], source: str | Path | None = None):
        self.problems = tuple(
            p if isinstance(p, Problem) else Problem((), str(p)) for p in problems
        )
        self.source = None if source is None else str(source)
        super().__init__("\n".join(self.lines()))

    def lines(self) -> list[str]:
        """One line per problem, prefixed ``source:line:`` where known (compiler style)."""
        out = []
        for p in self.problems:
            where = ""
            if self.source and p.line is not None:
                where = f"{self.source}:{p.line}: "
            elif self.source:
                where = f"{self.source}: "
            out.append(where + str(p))
        return out


def _show(value: Any, limit: int = 60) -> str:
    """Short repr of an offending input for messages."""
    if isinstance(value, tuple):
        value = list(value)
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _num(x: float) -> str:
    """Render a bound in a message: ``0``, ``1``, ``0.5``, ``inf``."""
    if isinstance(x, float) and x.is_integer():
        return str(int(x))
    return repr(x)


def _expected(description: str, relpath: str = "") -> PydanticCustomError:
    """Error raised by this module's validators: the formatter adds ``, got <input>``."""
    return PydanticCustomError(
        "config_expected", "expected {expected}", {"expected": description, "relpath": relpath}
    )


def _cross(problems: list[tuple[str, str]]) -> PydanticCustomError:
    """Error carrying several ``(relative path, message)`` problems found by a model validator."""
    summary = "; ".join(f"{p}: {m}" if p else m for p, m in problems)
    return PydanticCustomError(
        "config_cross", "{summary}", {"summary": summary, "problems": problems}
    )


# ---------------------------------------------------------------------------------------------
# Value types with one clear message each


class _PerChannel:
    """Annotation marker: a field holding one value for all joints or one per joint."""

    def __init__(self, what: str = "values"):
        self.what = what

    def __repr__(self) -> str:
        return "PerChannel"


def _bounds_text(kind: str, gt=None, ge=None, lt=None, le=None) -> str:
    lo = (
        (f"({_num(gt)}" if gt is not None else f"[{_num(ge)}") if (gt, ge) != (None, None) else None
    )
    hi = (
        (f"{_num(lt)})" if lt is not None else f"{_num(le)}]") if (lt, le) != (None, None) else None
    )
    if lo and hi:
        return f"{kind} in {lo}, {hi}"
    if gt is not None:
        return f"{kind} > {_num(gt)}"
    if ge is not None:
        return f"{kind} >= {_num(ge)}"
    if lt is not None:
        return f"{kind} < {_num(lt)}"
    if le is not None:
        return f"{kind} <= {_num(le)}"
    return kind if kind == "int" else f"finite {kind}"


_INF_WORDS = {"inf": math.inf, "+inf": math.inf, ".inf": math.inf, "-inf": -math.inf}
_INF_WORDS["-.inf"] = -math.inf


def _check_number(v, *, integer, gt, ge, lt, le, allow_inf=False, none=False):
    """Return ``v`` as int/float if it is a number within the bounds, else ``None`` (invalid)."""
    if v is None and none is not False:
        return none
    if isinstance(v, str) and allow_inf and v.strip().lower() in _INF_WORDS:
        v = _INF_WORDS[v.strip().lower()]
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return None
    x = float(v)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        return None
    if integer:
        if not x.is_integer():
            return None
        x = int(v)
    for bound, ok in (
        (gt, x > (gt or 0)),
        (ge, x >= (ge or 0)),
        (lt, x < (lt or 0)),
        (le, x <= (le or 0)),
    ):
        if bound is not None and not ok:
            return None
    return x


def _number_type(
    kind="float", *, gt=None, ge=None, lt=None, le=None, allow_inf=False, optional=False
):
    """An ``int``/``float`` field type with bounds and the message ``expected float > 0``."""
    integer = kind == "int"
    desc = _bounds_text(kind, gt, ge, lt, le)
    if allow_inf:
        desc += " (inf allowed)"
    if optional:
        desc += " or null"

    def validate(v):
        if v is None and optional:
            return None
        x = _check_number(v, integer=integer, gt=gt, ge=ge, lt=lt, le=le, allow_inf=allow_inf)
        if x is None:
            raise _expected(desc)
        return x

    schema = {"type": "integer" if integer else "number"}
    return Annotated[int if integer else float, PlainValidator(validate), WithJsonSchema(schema)]


def _channel_type(*, gt=None, ge=None, lt=None, le=None, optional=False, inf_none=None):
    """A per-joint float field: a scalar or a list of floats, one per joint.

    ``inf_none``: for limits, entries may be ``null``/``.inf`` and ``null`` becomes this value
    (``-inf`` for a lower limit, ``+inf`` for an upper one).
    """
    allow_inf = inf_none is not None
    item = _bounds_text("float", gt, ge, lt, le)
    if allow_inf:
        item += ", .inf or null"
    desc = f"{item} or a list of them (one per joint)"
    if optional:
        desc += ", or null"

    def one(v):
        none = inf_none if allow_inf else False
        return _check_number(
            v, integer=False, gt=gt, ge=ge, lt=lt, le=le, allow_inf=allow_inf, none=none
        )

    def validate(v):
        if v is None and optional:
            return None
        if isinstance(v, (list, tuple)):
            if not v:
                raise _expected(desc)
            out = []
            for i, e in enumerate(v):
                x = one(e)
                if x is None:
                    raise PydanticCustomError(
                        "config_expected",
                        "expected {expected}",
                        {"expected": item, "relpath": f"[{i}]", "input": e},
                    )
                out.append(x)
            return tuple(out)
        x = one(v)
        if x is None:
            raise _expected(desc)
        return x

    schema = {"anyOf": [{"type": "number"}, {"type": "array", "items": {"type": "number"}}]}
    return Annotated[
        float | tuple[float, ...], PlainValidator(validate), WithJsonSchema(schema), _PerChannel()
    ]


def _choice_type(*values, optional=False):
    """A field taking one of a few literal values (``expected one of 'a', 'b', got 'c'``)."""
    desc = (
        " or ".join(repr(v) for v in values)
        if len(values) <= 2
        else "one of " + ", ".join(repr(v) for v in values)
    )

    def validate(v):
        if v is None and optional:
            return None
        for c in values:
            if type(v) is type(c) and v == c:
                return c
        raise _expected(desc)

    return Annotated[
        Literal[values], PlainValidator(validate), WithJsonSchema({"enum": list(values)})
    ]


def _bool(v):
    if isinstance(v, bool):
        return v
    raise _expected("true or false")


def _str(v):
    if isinstance(v, str):
        return v
    raise _expected("a string")


_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _name(v):
    if isinstance(v, str) and _NAME_RE.match(v):
        return v
    raise _expected("a name of letters, digits, '_', '.', '-' (a folder name)")


def _key(v):
    if isinstance(v, str) and _KEY_RE.match(v):
        return v
    raise _expected("an identifier (letters, digits, '_')")


def _coeffs(v):
    """Polynomial coefficients in ``z^-1``: a non-empty list of finite floats."""
    if isinstance(v, bool) or isinstance(v, numbers.Real):
        v = [v]
    if not isinstance(v, (list, tuple)) or not v:
        raise _expected("a non-empty list of finite floats (coefficients of 1, z^-1, z^-2, ...)")
    out = []
    for i, e in enumerate(v):
        x = _check_number(e, integer=False, gt=None, ge=None, lt=None, le=None)
        if x is None:
            raise PydanticCustomError(
                "config_expected",
                "expected {expected}",
                {"expected": "finite float", "relpath": f"[{i}]", "input": e},
            )
        out.append(x)
    return tuple(out)


def _waypoints(v):
    """One joint's reference: a non-empty list of ``[time_s, angle_deg]`` with increasing times."""
    if not isinstance(v, (list, tuple)) or not v:
        raise _expected("a non-empty list of [time_s, angle_deg] pairs")
    out = []
    for i, row in enumerate(v):
        ok = isinstance(row, (list, tuple)) and len(row) == 2
        t = _check_number(row[0], integer=False, gt=None, ge=0, lt=None, le=None) if ok else None
        q = _check_number(row[1], integer=False, gt=None, ge=None, lt=None, le=None) if ok else None
        if t is None or q is None:
            raise PydanticCustomError(
                "config_expected",
                "expected {expected}",
                {"expected": "a [time_s >= 0, angle_deg] pair", "relpath": f"[{i}]", "input": row},
            )
        if out and t < out[-1][0]:
            raise PydanticCustomError(
                "config_expected",
                "expected {expected}",
                {
                    "expected": f"time >= {_num(out[-1][0])} (times must not decrease)",
                    "relpath": f"[{i}][0]",
                    "input": row[0],
                },
            )
        out.append((t, q))
    return tuple(out)


def _profile(v):
    """A control profile ``[[interval_length, repetitions], ...]`` (spec §4) or null."""
    if v is None:
        return None
    from npgmv_jax.profiles import validate_profile

    if not isinstance(v, (list, tuple)):
        raise _expected("a list of [interval_length, repetitions] pairs, or null")
    try:
        return validate_profile(v, None, field="profile")
    except ValueError as e:
        where, _, msg = str(e).partition(": ")
        rel = where[len("profile") :] if where.startswith("profile") else ""
        raise PydanticCustomError(
            "config_message", "{message}", {"message": msg, "relpath": rel}
        ) from None


def _lambda(v):
    """``Lambda`` weights: a scalar, one value per move, or a per-move list of per-joint values."""
    desc = "float >= 0, a list of them (one per move), or a list of per-joint lists (nv x m)"

    def one(e):
        return _check_number(e, integer=False, gt=None, ge=0, lt=None, le=None)

    if not isinstance(v, (list, tuple)):
        x = one(v)
        if x is None:
            raise _expected(desc)
        return x
    out = []
    for i, e in enumerate(v):
        if isinstance(e, (list, tuple)):
            row = tuple(one(a) for a in e)
            if not row or any(a is None for a in row):
                raise PydanticCustomError(
                    "config_expected",
                    "expected {expected}",
                    {
                        "expected": "a list of floats >= 0 (one per joint)",
                        "relpath": f"[{i}]",
                        "input": e,
                    },
                )
            out.append(row)
        else:
            x = one(e)
            if x is None:
                raise PydanticCustomError(
                    "config_expected",
                    "expected {expected}",
                    {"expected": "float >= 0", "relpath": f"[{i}]", "input": e},
                )
            out.append(x)
    if not out:
        raise _expected(desc)
    return tuple(out)


def _f0(v):
    """``F0``: ``'auto'`` (PID-derived, spec §9) or per-joint floats."""
    if v == "auto":
        return "auto"
    desc = "'auto', a float, or a list of floats (one per joint)"
    if isinstance(v, (list, tuple)):
        out = tuple(_check_number(e, integer=False, gt=None, ge=None, lt=None, le=None) for e in v)
        if not out or any(x is None for x in out):
            raise _expected(desc)
        return out
    x = _check_number(v, integer=False, gt=None, ge=None, lt=None, le=None)
    if x is None:
        raise _expected(desc)
    return x


def _relative_degree(v):
    if v == "auto":
        return "auto"
    x = _check_number(v, integer=True, gt=None, ge=0, lt=None, le=None)
    if x is None:
        raise _expected("'auto' or int >= 0")
    return x


Bool = Annotated[bool, PlainValidator(_bool), WithJsonSchema({"type": "boolean"})]
Str = Annotated[str, PlainValidator(_str), WithJsonSchema({"type": "string"})]
Name = Annotated[str, PlainValidator(_name), WithJsonSchema({"type": "string"})]
Key = Annotated[str, PlainValidator(_key), WithJsonSchema({"type": "string"})]
Real = _number_type("float")
OptReal = _number_type("float", optional=True)
PosReal = _number_type("float", gt=0)
NonNegReal = _number_type("float", ge=0)
PosInt = _number_type("int", ge=1)
NonNegInt = _number_type("int", ge=0)
Coeffs = Annotated[tuple[float, ...], PlainValidator(_coeffs), WithJsonSchema({"type": "array"})]
Waypoints = Annotated[
    tuple[tuple[float, float], ...], PlainValidator(_waypoints), WithJsonSchema({})
]
ProfileT = Annotated[
    tuple[tuple[int, int], ...] | None, PlainValidator(_profile), WithJsonSchema({})
]
LambdaT = Annotated[float | tuple, PlainValidator(_lambda), WithJsonSchema({})]
F0T = Annotated[
    str | float | tuple[float, ...], PlainValidator(_f0), WithJsonSchema({}), _PerChannel()
]
RelDegT = Annotated[str | int, PlainValidator(_relative_degree), WithJsonSchema({})]
ChanReal = _channel_type()
ChanNonNeg = _channel_type(ge=0)
OptChanNonNeg = _channel_type(ge=0, optional=True)
OptChanPos = _channel_type(gt=0, optional=True)
LowerLimit = _channel_type(inf_none=-math.inf)
UpperLimit = _channel_type(inf_none=math.inf)


class _Model(BaseModel):
    """Base of every config model: unknown keys are errors, instances are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def per_channel(value: Any, m: int = N_JOINTS) -> tuple:
    """Broadcast a per-joint field (scalar, or one entry per joint) to a tuple of ``m`` entries."""
    if isinstance(value, tuple):
        if len(value) == m:
            return value
        if len(value) == 1:
            return value * m
        raise ValueError(f"expected 1 or {m} entries, got {len(value)}")
    return (value,) * m


# ---------------------------------------------------------------------------------------------
# Scenario


class Reference(_Model):
    """The reference ``r(t)`` per joint, known in advance (the controllers get its preview).

    Each joint's reference is a list of waypoints ``[time_s, angle_deg]``; before the first waypoint
    it holds the first angle. With ``interpolation: step`` the angle jumps at each waypoint time,
    with ``linear`` it ramps from one waypoint to the next. The result is then smoothed by a
    first-order filter of time constant ``smoothing`` (0: no smoothing).
    """

    waypoints: Annotated[tuple[Waypoints, ...], _PerChannel("joint references")] = Field(
        default=(
            ((0.0, 0.0), (0.5, 30.0), (3.0, -20.0), (5.5, 10.0)),
            ((0.0, 0.0), (1.0, -40.0), (3.5, 20.0), (6.0, 0.0)),
        ),
        description="per joint, a list of [time_s, angle_deg] waypoints with non-decreasing times",
    )
    interpolation: _choice_type("step", "linear") = Field(
        "step", description="'step': hold each waypoint's angle; 'linear': ramp between waypoints"
    )
    smoothing: NonNegReal = Field(
        0.2, description="first-order smoothing time constant [s]; 0 = none"
    )


class TorqueDisturbance(_Model):
    """Stochastic torque disturbance added to the applied torque (coloured noise per joint).

    ``w(t+1) = pole * w(t) + sqrt(1 - pole^2) * std * e(t)``, ``e`` white unit Gaussian, so ``std``
    is the stationary standard deviation; ``w`` is held over each sample (RK4 substeps).
    """

    std: ChanNonNeg = Field((5.0, 2.0), description="stationary std per joint [N m]; 0 = none")
    pole: _number_type("float", ge=0, lt=1) = Field(
        0.9, description="pole of the first-order colouring filter, in [0, 1); 0 = white"
    )


class Divergence(_Model):
    """Bounds beyond which a rollout counts as diverged (spec §8; never averaged in silently)."""

    max_abs_q_rad: PosReal = Field(2 * math.pi, description="max |q| over joints [rad]")
    max_abs_tau: PosReal = Field(1e4, description="max |tau| over joints [N m]")


class Actuator(_Model):
    """Actuator limits at the plant input, applied to the controllers listed in ``apply_to``.

    The paper applies the torque rate limits to both predictive controllers (the constrained one
    also takes them into account in its QP) but not to the PD baseline; the study also runs the PD
    loop with these limits (``pd_rate_limited``) to check that it then loses stability.
    """

    rate_limit: OptChanPos = Field(
        None, description="max |tau(t) - tau(t-1)| per joint [N m per sample]; null = none"
    )
    amplitude_limit: OptChanPos = Field(None, description="max |tau| per joint [N m]; null = none")
    apply_to: tuple[Key, ...] = Field(
        ("npgmv", "npgmv_constrained"), description="controller keys whose plant input is limited"
    )
    inform_controller: Bool = Field(
        True, description="tell predictive controllers the limited torque (anti-windup)"
    )


class Scenario(_Model):
    """The simulated experiment: timing, reference, noise, Monte-Carlo count, divergence bounds."""

    Ts: PosReal = Field(0.01, description="sample time [s]")
    duration: PosReal = Field(8.0, description="simulated time [s]; int(duration / Ts) samples")
    substeps: PosInt = Field(4, description="RK4 substeps per sample for the true plant")
    q0_deg: ChanReal = Field(0.0, description="initial joint angles [deg] (at rest)")
    reference: Reference = Field(default_factory=Reference, description="reference per joint")
    torque_disturbance: TorqueDisturbance = Field(
        default_factory=TorqueDisturbance, description="coloured torque disturbance"
    )
    measurement_noise_deg: ChanNonNeg = Field(
        0.05, description="white measurement noise std per joint on q [deg]"
    )
    samples: PosInt = Field(1, description="Monte-Carlo samples; 1 = the nominal arm only")
    divergence: Divergence = Field(default_factory=Divergence, description="divergence bounds")
    io_delay: NonNegInt = Field(
        1,
        description="computational delay of the true loop [samples]: tau computed at t acts from t + io_delay",
    )
    actuator: Actuator = Field(default_factory=Actuator, description="actuator limits at the plant")
    mc_chunk: PosInt = Field(
        64, description="Monte-Carlo samples per batched call (progress, memory)"
    )

    @model_validator(mode="after")
    def _check(self):
        problems = []
        if self.duration < self.Ts:
            problems.append(
                ("duration", f"expected >= Ts ({_num(self.Ts)}), got {_show(self.duration)}")
            )
        for j, joint in enumerate(self.reference.waypoints):
            for i, (t, _) in enumerate(joint):
                if t > self.duration:
                    problems.append(
                        (
                            f"reference.waypoints[{j}][{i}][0]",
                            f"expected time <= duration ({_num(self.duration)} s), got {_show(t)}",
                        )
                    )
        if problems:
            raise _cross(problems)
        return self


# ---------------------------------------------------------------------------------------------
# Plant and uncertainty


class ArmParams(_Model):
    """Nominal two-link arm parameters (spec §11; Slotine & Li: m1=1, l1=1, me=2, de=30, I1=0.12,
    lc1=0.5, Ie=0.25, lce=0.6, d1=d2=0)."""

    m1: PosReal = Field(description="mass of link 1 [kg]")
    l1: PosReal = Field(description="length of link 1 [m]")
    me: PosReal = Field(description="mass of link 2 with end effector [kg]")
    de: Real = Field(description="angle of the end effector's centre of mass offset [deg]")
    I1: PosReal = Field(description="inertia of link 1 [kg m^2]")
    lc1: PosReal = Field(description="distance joint 1 to link 1's centre of mass [m]")
    Ie: PosReal = Field(description="inertia of link 2 with end effector [kg m^2]")
    lce: PosReal = Field(description="distance joint 2 to link 2's centre of mass [m]")
    d1: NonNegReal = Field(description="viscous friction of joint 1 [N m s]")
    d2: NonNegReal = Field(description="viscous friction of joint 2 [N m s]")


class UniformFrac(_Model):
    """Uniform on ``nominal * [1 - frac, 1 + frac]``."""

    kind: Literal["uniform_frac"]
    frac: _number_type("float", ge=0, lt=1) = Field(description="relative half-width, in [0, 1)")


class Uniform(_Model):
    """Uniform on ``[low, high]`` (absolute values)."""

    kind: Literal["uniform"]
    low: Real = Field(description="lower end")
    high: Real = Field(description="upper end (>= low)")

    @model_validator(mode="after")
    def _check(self):
        if self.low > self.high:
            raise _cross([("high", f"expected >= low ({_num(self.low)}), got {_show(self.high)}")])
        return self


class Normal(_Model):
    """Gaussian ``N(mean, std^2)``; ``mean: null`` = nominal. Samples are not clipped."""

    kind: Literal["normal"]
    mean: OptReal = Field(None, description="mean; null = nominal")
    std: NonNegReal = Field(description="standard deviation")


class LogNormal(_Model):
    """Log-normal: ``median * exp(sigma * e)``, ``e ~ N(0, 1)``; ``median: null`` = nominal."""

    kind: Literal["lognormal"]
    median: _number_type("float", gt=0, optional=True) = Field(
        None, description="median; null = nominal"
    )
    sigma: NonNegReal = Field(description="std of the logarithm")


class ChoiceDist(_Model):
    """A discrete set of values with optional probabilities (normalised)."""

    kind: Literal["choice"]
    values: Annotated[tuple[Real, ...], Field(min_length=1)] = Field(description="the values")
    probs: tuple[NonNegReal, ...] | None = Field(None, description="probabilities; null = equal")

    @model_validator(mode="after")
    def _check(self):
        if self.probs is not None:
            if len(self.probs) != len(self.values):
                raise _cross(
                    [
                        (
                            "probs",
                            f"expected {len(self.values)} values (one per value), "
                            f"got {len(self.probs)}",
                        )
                    ]
                )
            if sum(self.probs) <= 0:
                raise _cross([("probs", "expected a positive sum, got 0")])
        return self


class Fixed(_Model):
    """A fixed value (``null`` = nominal): pins a parameter in a Monte-Carlo study."""

    kind: Literal["fixed"]
    value: OptReal = Field(None, description="the value; null = nominal")


Uncertainty = Annotated[
    UniformFrac | Uniform | Normal | LogNormal | ChoiceDist | Fixed, Field(discriminator="kind")
]
ParamName = Annotated[
    str, PlainValidator(lambda v: _param_name(v)), WithJsonSchema({"enum": list(ARM_PARAMS)})
]


def _param_name(v):
    if isinstance(v, str) and v in ARM_PARAMS:
        return v
    raise _expected("an arm parameter: " + ", ".join(ARM_PARAMS))


class PlantConfig(_Model):
    """The true plant: the two-link arm of spec §11, nominal parameters and their uncertainty.

    ``uncertainty`` maps a parameter name to its distribution over Monte-Carlo samples; parameters
    not named stay nominal. With ``scenario.samples: 1`` only the nominal arm is simulated.
    """

    kind: _choice_type("two_link_arm") = Field("two_link_arm", description="plant model")
    params: ArmParams = Field(description="nominal parameters")
    uncertainty: dict[ParamName, Uncertainty] = Field(
        default_factory=dict, description="per-parameter distribution for Monte-Carlo samples"
    )

    @model_validator(mode="after")
    def _check(self):
        problems = []
        for name, spec in self.uncertainty.items():
            nominal = getattr(self.params, name)
            where = f"uncertainty.{name}"
            if isinstance(spec, UniformFrac) and nominal == 0 and spec.frac > 0:
                problems.append(
                    (
                        where,
                        "uniform_frac of a zero nominal value has no effect "
                        "(use kind: uniform with low/high)",
                    )
                )
            values = []
            if isinstance(spec, Uniform):
                values = [("low", spec.low), ("high", spec.high)]
            elif isinstance(spec, ChoiceDist):
                values = [(f"values[{i}]", v) for i, v in enumerate(spec.values)]
            elif isinstance(spec, Fixed) and spec.value is not None:
                values = [("value", spec.value)]
            for sub, v in values:
                if name in _POSITIVE_PARAMS and v <= 0:
                    problems.append(
                        (f"{where}.{sub}", f"expected > 0 ({name} is positive), got {_show(v)}")
                    )
                if name in _NONNEG_PARAMS and v < 0:
                    problems.append(
                        (f"{where}.{sub}", f"expected >= 0 ({name} is a damping), got {_show(v)}")
                    )
        if problems:
            raise _cross(problems)
        return self


# ---------------------------------------------------------------------------------------------
# Controllers


class PDConfig(_Model):
    """Discrete PD baseline: ``tau = kp e + kd (e(t) - e(t-1)) / Ts`` per joint, ``e = r - q``.

    Optional limits: ``tau(t)`` is clipped to ``tau(t-1) +- rate_limit``, then to
    ``+- amplitude_limit``. The paper's finding to check: the PD loop loses stability once the same
    rate limits as the constrained NPGMV are applied to it.
    """

    type: Literal["pd"]
    kp: ChanNonNeg = Field((200.0, 100.0), description="proportional gain per joint [N m / rad]")
    kd: ChanNonNeg = Field((40.0, 20.0), description="derivative gain per joint [N m s / rad]")
    derivative: _choice_type("error", "measurement") = Field(
        "error", description="differentiate the error or only the measured angle"
    )
    derivative_filter: NonNegReal = Field(
        0.0, description="first-order filter time constant of the derivative [s]; 0 = none"
    )
    rate_limit: OptChanPos = Field(
        None, description="max |tau(t) - tau(t-1)| per joint [N m per sample]; null = none"
    )
    amplitude_limit: OptChanPos = Field(None, description="max |tau| per joint [N m]; null = none")


class TFWeight(_Model):
    """A transfer function in ``z^-1``: ``(num[0] + num[1] z^-1 + ...) / (den[0] + ...)``.

    Used for ``Pc`` per joint and for the dynamic part ``F1`` of ``Fc``.
    """

    num: Coeffs = Field(description="numerator coefficients of 1, z^-1, z^-2, ...")
    den: Coeffs = Field((1.0,), description="denominator coefficients; den[0] != 0")

    @model_validator(mode="after")
    def _check(self):
        if self.den[0] == 0:
            raise _cross([("den[0]", "expected a non-zero leading coefficient, got 0")])
        return self


class PIDWeight(_Model):
    """A discrete PID ``K = kp + ki Ts / (1 - z^-1) + kd (1 - z^-1) / Ts`` (spec §9).

    ``td > 0`` filters the derivative: ``kd (1 - z^-1) / (Ts + td (1 - z^-1))``. Gains are scalars
    or one per joint; they act on the error in rad.
    """

    kp: ChanNonNeg = Field(0.0, description="proportional gain")
    ki: ChanNonNeg = Field(0.0, description="integral gain [1/s]")
    kd: ChanNonNeg = Field(0.0, description="derivative gain [s]")
    td: NonNegReal = Field(0.0, description="derivative filter time constant [s]; 0 = none")


def _tf_or_pid(v):
    if isinstance(v, Mapping):
        if any(k in v for k in ("kp", "ki", "kd", "td")):
            return "pid"
        if any(k in v for k in ("num", "den")):
            return "tf"
    if isinstance(v, (TFWeight, PIDWeight)):
        return "tf" if isinstance(v, TFWeight) else "pid"
    return None


def _single_or_list(v):
    if isinstance(v, (list, tuple)):
        return "per_joint"
    return "single"


_ERR_MSG = (
    "a PID {kp, ki, kd, td} or a transfer function {num, den}, or a list of them (one per joint)"
)
ErrorEntry = Annotated[
    Annotated[PIDWeight, Tag("pid")] | Annotated[TFWeight, Tag("tf")],
    Discriminator(
        _tf_or_pid,
        custom_error_type="config_expected",
        custom_error_message="expected a PID (kp, ki, kd, td) or a transfer function (num, den)",
    ),
]
ErrorWeights = Annotated[
    Annotated[ErrorEntry, Tag("single")] | Annotated[tuple[ErrorEntry, ...], Tag("per_joint")],
    Discriminator(_single_or_list),
    _PerChannel("error weightings"),
]


def _opt_single_or_list(v):
    return "per_joint" if isinstance(v, (list, tuple)) else "single"


DynamicWeights = Annotated[
    Annotated[TFWeight | None, Tag("single")] | Annotated[tuple[TFWeight, ...], Tag("per_joint")],
    Discriminator(_opt_single_or_list),
    _PerChannel("dynamic weightings"),
]


class ControlWeight(_Model):
    """Control weighting ``Fc = F0 + F1(z^-1)`` on the controller output ``v`` (spec §6, §7.1).

    ``F0: auto`` derives it from the model as in spec §9 (``F0 = (Ep E0)'`` of the re-parametrised
    model at the nominal operating point), which with a PID error weighting and ``N = 0`` makes
    NPGMV the PID acting on the k-step predicted error. ``scale`` multiplies ``F0`` and ``F1``.
    ``dynamic`` gives ``F1`` per joint as a transfer function with ``num[0] = 0`` (at least one
    unit delay), or null for a constant weighting.
    """

    F0: F0T = Field("auto", description="'auto' (spec §9) or the constant weighting per joint")
    scale: PosReal = Field(1.0, description="multiplier of F0 and the dynamic part")
    dynamic: DynamicWeights = Field(
        None, description="F1(z^-1) per joint, num[0] must be 0; null = none"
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
                        f"expected 0 (F1 must contain at least one unit delay, "
                        f"spec §7.1), got {_show(tf.num[0])}",
                    )
                )
        if problems:
            raise _cross(problems)
        return self


class Weights(_Model):
    """Cost weightings: error weighting ``Pc``, control weighting ``Fc``, moves ``Lambda``."""

    error: ErrorWeights = Field(
        default_factory=lambda: PIDWeight(kp=(200.0, 100.0), kd=(40.0, 20.0)),
        description=f"Pc on e = r - y: {_ERR_MSG}",
    )
    pid_form: _choice_type("auto", "position", "velocity") = Field(
        "auto",
        description="how a PID error weighting enters (spec §9): 'velocity' uses "
        "Pc = (1 - z^-1) K, 'position' uses Pc = K; 'auto' = with F0: auto, velocity if beta = 1 "
        "else position; with an explicit F0, position",
    )
    control: ControlWeight = Field(default_factory=ControlWeight, description="Fc = F0 + F1(z^-1)")
    lam: LambdaT = Field(
        0.0,
        alias="lambda",
        description="Lambda_Nu move weights: a scalar, one per move (nv), or nv lists of "
        "per-joint values",
    )


class FilterNoise(_Model):
    """Noise model of the controller's Kalman filter; null entries copy the scenario's values."""

    process_std: OptChanNonNeg = Field(
        None,
        description="torque (process) noise std per joint [N m]; null = scenario's disturbance std",
    )
    measurement_std_deg: OptChanNonNeg = Field(
        None,
        description="measurement noise std per joint [deg]; null = scenario's measurement noise",
    )


class Limits(_Model):
    """Limits for the constrained NPGMV (spec §7), per joint; ``null``/``.inf`` = no limit.

    ``u``: torque [N m], ``du``: torque change per sample [N m], ``y``: predicted joint angle [deg]
    (soft, with ``soft_penalty`` on the slack).
    """

    u_min: LowerLimit = Field(-math.inf, description="torque lower limit [N m]")
    u_max: UpperLimit = Field(math.inf, description="torque upper limit [N m]")
    du_min: LowerLimit = Field(-math.inf, description="torque rate lower limit [N m per sample]")
    du_max: UpperLimit = Field(math.inf, description="torque rate upper limit [N m per sample]")
    y_min: LowerLimit = Field(-math.inf, description="output lower limit [deg] (soft)")
    y_max: UpperLimit = Field(math.inf, description="output upper limit [deg] (soft)")
    soft_penalty: PosReal = Field(1e4, description="penalty weight on output-limit slack")

    @property
    def active(self) -> bool:
        """True when any limit is finite."""
        vals = [self.u_min, self.u_max, self.du_min, self.du_max, self.y_min, self.y_max]
        return any(math.isfinite(x) for v in vals for x in (v if isinstance(v, tuple) else (v,)))

    @model_validator(mode="after")
    def _check(self):
        problems = []
        for sig in ("u", "du", "y"):
            lo, hi = getattr(self, f"{sig}_min"), getattr(self, f"{sig}_max")
            n = max(len(x) if isinstance(x, tuple) else 1 for x in (lo, hi))
            try:
                los, his = per_channel(lo, n), per_channel(hi, n)
            except ValueError:
                continue  # length mismatch: reported by the study-level check
            for j, (a, b) in enumerate(zip(los, his, strict=True)):
                if a > b:
                    where = f"{sig}_min" + (f"[{j}]" if isinstance(lo, tuple) else "")
                    problems.append((where, f"expected <= {sig}_max ({_num(b)}), got {_show(a)}"))
        if problems:
            raise _cross(problems)
        return self


class QPConfig(_Model):
    """Settings of the constrained solver (spec §7)."""

    iters: PosInt = Field(100, description="maximum QP iterations (fixed, jit-friendly)")
    tol: PosReal = Field(1e-8, description="QP convergence tolerance")


class Iterate(_Model):
    """Scheduling by fixed-point iteration over the horizon's predicted trajectory (spec §2)."""

    iterate: PosInt = Field(description="number of prediction passes, >= 1")


def _sched_tag(v):
    return "iterate" if isinstance(v, (Mapping, Iterate)) else "mode"


Scheduling = Annotated[
    Annotated[_choice_type("frozen", "previous"), Tag("mode")] | Annotated[Iterate, Tag("iterate")],
    Discriminator(_sched_tag),
]


class NPGMVConfig(_Model):
    """NPGMV controller (spec §5-7); constrained when ``limits`` has a finite entry."""

    type: Literal["npgmv"]
    horizon: NonNegInt = Field(10, description="error horizon N (errors t+k .. t+k+N)")
    delay: NonNegInt = Field(1, description="transport delay k of the model [samples]")
    beta: _choice_type(0, 1) = Field(1, description="0: absolute control, 1: incremental (Δu)")
    profile: ProfileT = Field(
        None,
        description="control profile [[length, reps], ...] covering N+1 samples; null = a move "
        "every sample",
    )
    scheduling: Scheduling = Field(
        "previous",
        description="state-dependent matrices over the horizon: 'frozen' (at t), 'previous' (along "
        "the previous solution's prediction) or {iterate: n}",
    )
    estimator: _choice_type("kalman", "kalman_full", "state") = Field(
        "kalman", description="state estimate: reduced Kalman filter, full filter or true state"
    )
    discretisation: _choice_type("euler", "zoh") = Field(
        "zoh", description="discretisation of the state-dependent model at Ts"
    )
    relative_degree: RelDegT = Field(
        "auto",
        description="d of the spec §9 re-parametrisation (output map C0 A0^d, delay k + d): "
        "'auto' = "
        "the discretisation's relative degree (zoh 1, euler 2) where needed, 0 = none",
    )
    weights: Weights = Field(default_factory=Weights, description="cost weightings")
    noise: FilterNoise = Field(default_factory=FilterNoise, description="filter noise model")
    limits: Limits = Field(default_factory=Limits, description="constraints; all infinite = none")
    qp: QPConfig = Field(default_factory=QPConfig, description="QP solver settings")
    solver: _choice_type("auto", "special", "cholesky", "newton") = Field(
        "auto",
        description="unconstrained solve: special form (LU), special form by Cholesky (static"
        " symmetric PSD F0), Newton, or chosen automatically",
    )
    newton_iters: PosInt = Field(20, description="Newton iterations of the general solution")

    @property
    def n_moves(self) -> int:
        """Number of moves ``nv`` of the profile (``N + 1`` without one)."""
        if self.profile is None:
            return self.horizon + 1
        return sum(reps for _, reps in self.profile)

    @model_validator(mode="after")
    def _check(self):
        from npgmv_jax.profiles import validate_profile

        problems = []
        if self.profile is not None:
            try:
                validate_profile(self.profile, self.horizon, field="profile")
            except ValueError as e:
                problems.append(("profile", str(e).partition(": ")[2]))
        lam = self.weights.lam
        if isinstance(lam, tuple) and not problems and len(lam) != self.n_moves:
            problems.append(
                (
                    "weights.lambda",
                    f"expected a scalar or {self.n_moves} values (one per "
                    f"move, nv), got {len(lam)}",
                )
            )
        if isinstance(lam, tuple):
            for i, row in enumerate(lam):
                if isinstance(row, tuple) and len(row) not in (1, N_JOINTS):
                    problems.append(
                        (
                            f"weights.lambda[{i}]",
                            f"expected 1 or {N_JOINTS} values (one per joint), got {len(row)}",
                        )
                    )
                    break
        if problems:
            raise _cross(problems)
        return self


Controller = Annotated[PDConfig | NPGMVConfig, Field(discriminator="type")]


class DistributedConfig(_Model):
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
            raise _cross(problems)
        return self


class ExecutionConfig(_Model):
    """Where the batched Monte-Carlo rollouts run (``npgmv run``; results do not depend on it)."""

    shard: Bool = Field(
        False,
        description="lay the Monte-Carlo samples over all JAX devices (jax.sharding Mesh over "
        "the sample axis); results equal the unsharded run",
    )
    host_devices: PosInt | None = Field(
        None,
        description="CPU only: split this host into N XLA devices "
        "(--xla_force_host_platform_device_count), applied before JAX starts",
    )
    distributed: DistributedConfig | None = Field(
        None, description="multi-host run: this process's place (jax.distributed.initialize)"
    )


class OutputConfig(_Model):
    """What a study writes besides its tables (always written: config.yaml, JSON, CSV, Markdown)."""

    figures: Bool = Field(True, description="write figures")
    formats: Annotated[tuple[_choice_type("png", "pdf", "svg"), ...], Field(min_length=1)] = Field(
        ("png",), description="figure formats"
    )
    dpi: PosInt = Field(150, description="raster resolution of figures")
    trajectories: Bool = Field(True, description="save the nominal time series (npz)")


# ---------------------------------------------------------------------------------------------
# Studies


def _kind_type(kind: str):
    def validate(v):
        if v == kind:
            return v
        hint = f" (a {v} config: use `npgmv {v}`)" if v in ("run", "tune", "sweep") else ""
        raise PydanticCustomError(
            "config_message",
            "{message}",
            {"message": f"expected {kind!r}, got {_show(v)}{hint}", "relpath": ""},
        )

    return Annotated[str, PlainValidator(validate), WithJsonSchema({"const": kind})]


def _walk_per_channel(obj, loc=()):
    """Yield ``(loc, value, marker)`` for every per-joint field under a model instance."""
    if isinstance(obj, BaseModel):
        for name, info in type(obj).model_fields.items():
            value = getattr(obj, name)
            key = info.alias or name
            for meta in info.metadata:
                if isinstance(meta, _PerChannel):
                    yield loc + (key,), value, meta
            yield from _walk_per_channel(value, loc + (key,))
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _walk_per_channel(v, loc + (k,))
    elif isinstance(obj, tuple):
        for i, v in enumerate(obj):
            if isinstance(v, BaseModel):
                yield from _walk_per_channel(v, loc + (i,))


class StudyConfig(_Model):
    """What every study has: scenario, plant, controllers, output (``RunConfig`` is just this)."""

    kind: str = "run"
    name: Name = Field("robot_arm", description="study name; names the output folder")
    description: Str = Field("", description="free text, copied into the report")
    seed: NonNegInt = Field(0, description="seed of every random draw (jax.random)")
    precision: _choice_type("float64", "float32") = Field(
        "float64", description="floating-point precision of the whole study (jax_enable_x64)"
    )
    scenario: Scenario = Field(default_factory=Scenario, description="the simulated experiment")
    plant: PlantConfig = Field(description="the true plant")
    controllers: Annotated[dict[Key, Controller], Field(min_length=1)] = Field(
        description="controllers compared, by key (the study expects pd, npgmv, npgmv_constrained)"
    )
    output: OutputConfig = Field(default_factory=OutputConfig, description="figures and files")
    execution: ExecutionConfig = Field(
        default_factory=ExecutionConfig,
        description="devices and hosts of the Monte-Carlo rollouts (npgmv run)",
    )

    @model_validator(mode="after")
    def _check_channels(self):
        problems = []
        for loc, value, marker in _walk_per_channel(self):
            if loc[:1] == ("grid",):
                continue
            exact = marker.what == "joint references"
            if isinstance(value, tuple) and (len(value) != N_JOINTS and (exact or len(value) != 1)):
                one = "a scalar" if marker.what == "values" else "one"
                want = f"{N_JOINTS}" if exact else f"{one} or {N_JOINTS}"
                problems.append(
                    (
                        format_path(loc),
                        f"expected {want} {marker.what} (one per joint), got {len(value)}",
                    )
                )
        if problems:
            raise _cross(problems)
        return self


class RunConfig(StudyConfig):
    """``npgmv run``: simulate every controller on the scenario (nominal or Monte-Carlo)."""

    kind: _kind_type("run") = Field("run", description="must be 'run'")


class AxisRange(_Model):
    """A random-search range: uniform on ``[low, high]``, or log-uniform with ``log: true``."""

    low: ChanReal = Field(description="lower end (scalar or per joint)")
    high: ChanReal = Field(description="upper end (scalar or per joint)")
    log: Bool = Field(False, description="sample log-uniformly (needs low > 0)")

    @model_validator(mode="after")
    def _check(self):
        problems = []
        n = max(len(x) if isinstance(x, tuple) else 1 for x in (self.low, self.high))
        try:
            pairs = list(zip(per_channel(self.low, n), per_channel(self.high, n), strict=True))
        except ValueError:
            return self
        for j, (a, b) in enumerate(pairs):
            if a > b:
                problems.append(
                    ("high", f"expected >= low ({_num(a)}), got {_show(b)} (entry {j})")
                )
            if self.log and a <= 0:
                problems.append(("low", f"expected > 0 for log: true, got {_show(a)}"))
        if problems:
            raise _cross(problems)
        return self


AXES = ("kp", "ki", "kd", "error_scale", "f0_scale", "lambda_scale")
"""Candidate axes: PID gains of the error weighting (absolute), scales of the error weighting
``Pc``, of the control weighting ``F0`` (with its dynamic part) and of ``Lambda``."""


def _axis_name(v):
    if isinstance(v, str) and v in AXES:
        return v
    raise _expected("a candidate axis: " + ", ".join(AXES))


AxisName = Annotated[str, PlainValidator(_axis_name), WithJsonSchema({"enum": list(AXES)})]


class GridCandidates(_Model):
    """Cartesian product of the axes' values (a value is a scalar or one per joint)."""

    kind: Literal["grid"]
    axes: dict[AxisName, Annotated[tuple[ChanNonNeg, ...], Field(min_length=1)]] = Field(
        default_factory=lambda: {"f0_scale": (0.25, 0.5, 1.0, 2.0, 4.0)},
        description="axis -> list of values",
    )


class RandomCandidates(_Model):
    """``n`` candidates drawn from the axes' ranges (reproducible from the study's seed)."""

    kind: Literal["random"]
    n: PosInt = Field(256, description="number of candidates")
    axes: dict[AxisName, AxisRange] = Field(default_factory=dict, description="axis -> range")


Candidates = Annotated[GridCandidates | RandomCandidates, Field(discriminator="kind")]


class ObjectiveTerms(_Model):
    """Weights of the per-rollout metrics summed into one cost (spec §10)."""

    tracking: NonNegReal = Field(1.0, description="RMS tracking error, summed over joints [deg]")
    effort: NonNegReal = Field(
        0.0, description="torque standard deviation, summed over joints [N m]"
    )
    rate: NonNegReal = Field(
        0.0, description="max torque rate, summed over joints [N m per sample]"
    )
    violation: NonNegReal = Field(0.0, description="max constraint violation")


class ObjectiveConfig(_Model):
    """Robust objective of a candidate over samples (spec §10); lower is better.

    ``mean``, ``mean_std`` (mean + kappa std), ``cvar`` (mean of the worst ``alpha`` fraction),
    ``worst``. A diverged sample's cost is replaced by ``diverged_penalty``.
    """

    kind: _choice_type("mean", "mean_std", "cvar", "worst") = Field(
        "mean_std", description="statistic"
    )
    kappa: NonNegReal = Field(1.0, description="std multiplier of mean_std")
    alpha: _number_type("float", gt=0, le=1) = Field(
        0.1, description="tail fraction of cvar, in (0, 1]"
    )
    diverged_penalty: NonNegReal = Field(1e3, description="cost of a diverged sample")
    terms: ObjectiveTerms = Field(default_factory=ObjectiveTerms, description="metric weights")


class SearchConfig(_Model):
    """Batched robust search over candidate weightings (spec §10)."""

    candidates: Candidates = Field(
        default_factory=lambda: GridCandidates(kind="grid"), description="grid or random candidates"
    )
    chunk_size: PosInt = Field(64, description="candidates evaluated per vmapped batch")
    objective: ObjectiveConfig = Field(
        default_factory=ObjectiveConfig, description="robust objective"
    )
    n_train: PosInt = Field(64, description="Monte-Carlo samples used to rank candidates")
    n_heldout: NonNegInt = Field(64, description="fresh samples used to report the winners")
    stability: Bool = Field(
        True,
        description="screen every candidate's frozen loop at the nominal operating point "
        "(spectral radius, small-gain margin; spec §8)",
    )


class RefineConfig(_Model):
    """Gradient refinement of the best candidates' continuous weights with optax (spec §10)."""

    steps: NonNegInt = Field(0, description="optimiser steps; 0 = no refinement")
    learning_rate: PosReal = Field(1e-2, description="learning rate (log-scaled parameters)")
    schedule: _choice_type("constant", "cosine", "exponential") = Field(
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
    def _check_tuned(self):
        ctrl = self.controllers.get(self.tune)
        if ctrl is None:
            raise _cross(
                [
                    (
                        "tune",
                        f"expected one of the controllers ({', '.join(self.controllers)}), "
                        f"got {self.tune!r}",
                    )
                ]
            )
        if not isinstance(ctrl, NPGMVConfig):
            raise _cross(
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
            if isinstance(cands, GridCandidates):
                for i, v in enumerate(cands.axes[axis]):
                    if isinstance(v, tuple) and len(v) not in (1, N_JOINTS):
                        problems.append(
                            (
                                f"search.candidates.axes.{axis}[{i}]",
                                f"expected a scalar or {N_JOINTS} values (one per joint), "
                                f"got {len(v)}",
                            )
                        )
        if problems:
            raise _cross(problems)
        return self


_SWEEP_ONLY = ("kind", "grid", "mode", "objective", "evaluate", "chunk_size")


class SweepConfig(StudyConfig):
    """``npgmv sweep``: re-run the study over a grid of field values (dotted paths)."""

    kind: _kind_type("sweep") = Field("sweep", description="must be 'sweep'")
    grid: Annotated[
        dict[Str, Annotated[tuple[Any, ...], Field(min_length=1)]], Field(min_length=1)
    ] = Field(description="dotted field path (e.g. controllers.npgmv.horizon) -> list of values")
    mode: _choice_type("product", "zip") = Field("product", description="combine the paths' values")
    objective: ObjectiveConfig = Field(
        default_factory=ObjectiveConfig, description="reported objective"
    )
    evaluate: tuple[Key, ...] | None = Field(
        None,
        description="controllers simulated at each point; null = those the grid's paths name "
        "(controllers.<key>...), or every controller if none is named",
    )
    chunk_size: PosInt = Field(64, description="points evaluated per vmapped batch")

    def base(self) -> RunConfig:
        """The study without the sweep fields, as a :class:`RunConfig`."""
        data = {k: v for k, v in resolve(self).items() if k not in _SWEEP_ONLY}
        return RunConfig.model_validate(data)

    @model_validator(mode="after")
    def _check_grid(self):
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
                    apply_overrides_data(RunConfig, base, {path: value})
                except ConfigError as e:
                    sub = where if len(values) == 1 or _is_path_problem(e) else f"{where}[{i}]"
                    problems.extend((sub, str(p)) for p in e.problems)
                    if _is_path_problem(e):
                        break
        for i, key in enumerate(self.evaluate or ()):
            if key not in self.controllers:
                problems.append(
                    (
                        f"evaluate[{i}]",
                        f"expected one of the controllers ({', '.join(self.controllers)}), "
                        f"got {key!r}",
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
            raise _cross(problems)
        return self


def _is_path_problem(err: "ConfigError") -> bool:
    return any(p.message.startswith(("unknown key", "cannot set", "index")) for p in err.problems)


_CLASSES: dict[str, type[StudyConfig]] = {
    "run": RunConfig,
    "tune": TuneConfig,
    "sweep": SweepConfig,
}


# ---------------------------------------------------------------------------------------------
# Paths


_SEG_RE = re.compile(r"""\[(\d+)\]|\[('([^']*)'|"([^"]*)")\]|\.?([^.\[\]]+)""")


def parse_path(path: str) -> tuple:
    """Split a field path ``a.b[0].c`` (or ``a.b.0.c``, ``grid['x.y']``) into a tuple.

    ``parse_path("a.b[0].c") == ("a", "b", 0, "c")``; raises ``ValueError`` on a malformed path.
    """
    if not isinstance(path, str) or not path.strip():
        raise ValueError(f"expected a dotted field path, got {path!r}")
    out, pos = [], 0
    while pos < len(path):
        m = _SEG_RE.match(path, pos)
        if not m or m.end() == pos or (path[pos] not in ".[" if pos else path[0] == "."):
            raise ValueError(f"expected a dotted field path like a.b[0].c, got {path!r}")
        if m.group(1) is not None:
            out.append(int(m.group(1)))
        elif m.group(2) is not None:
            out.append(m.group(3) if m.group(3) is not None else m.group(4))
        else:
            seg = m.group(5)
            out.append(int(seg) if seg.isdigit() else seg)
        pos = m.end()
    return tuple(out)


def format_path(loc: Sequence) -> str:
    """Inverse of :func:`parse_path`: ``('a', 'b', 0)`` -> ``a.b[0]``."""
    out = ""
    for e in loc:
        if isinstance(e, int):
            out += f"[{e}]"
        elif isinstance(e, str) and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", e):
            out += ("." if out else "") + e
        else:
            out += f"[{str(e)!r}]"
    return out


def _join(base: str, rel: str) -> str:
    if not rel:
        return base
    if rel.startswith("[") or not base:
        return base + rel
    return f"{base}.{rel}"


# ---------------------------------------------------------------------------------------------
# Validation errors -> problems


def _strip_annotated(t):
    meta = []
    while get_origin(t) is Annotated:
        args = get_args(t)
        t, meta = args[0], meta + list(args[1:])
    return t, meta


def _is_union(t) -> bool:
    return get_origin(t) in (Union, types.UnionType)


def _is_model(t) -> bool:
    return isinstance(t, type) and issubclass(t, BaseModel)


def _model_field(model, key):
    for name, info in model.model_fields.items():
        if (info.alias or name) == key:
            return (
                info.annotation
                if not info.metadata
                else Annotated[(info.annotation, *info.metadata)]
            )
    return None


def _union_member(t, tag):
    for member in get_args(t):
        inner, meta = _strip_annotated(member)
        if any(isinstance(m, Tag) and m.tag == tag for m in meta):
            return member
        if _is_model(inner):
            for info in inner.model_fields.values():
                if get_origin(info.annotation) is Literal and tag in get_args(info.annotation):
                    return member
    return None


def _clean_loc(root: type, loc: Sequence) -> tuple[tuple, Any]:
    """Drop pydantic's union tags from an error location; return ``(loc, parent type)``."""
    out, t, parent = [], root, None
    for elem in loc:
        while True:
            t, _ = _strip_annotated(t)
            if not _is_union(t):
                break
            members = [m for m in get_args(t) if m is not type(None)]
            if len(members) == 1:
                t = members[0]
                continue
            member = _union_member(t, elem) if isinstance(elem, str) else None
            if member is None:
                break
            t, elem = member, None
            break
        if elem is None:
            continue
        parent = t
        out.append(elem)
        if _is_model(t):
            t = _model_field(t, elem)
        elif get_origin(t) in (dict, Mapping):
            t = get_args(t)[1] if elem != "[key]" else None
        elif get_origin(t) in (list, tuple):
            args = get_args(t)
            t = args[0] if args else None
        else:
            t = None
    return tuple(out), parent


def _known_keys(parent) -> list[str]:
    parent, _ = _strip_annotated(parent)
    if _is_model(parent):
        return [info.alias or name for name, info in parent.model_fields.items()]
    return []


def _problems_from(err: ValidationError, root: type) -> list[Problem]:
    problems = []
    for e in err.errors(include_url=False):
        loc, parent = _clean_loc(root, e["loc"])
        typ, ctx, inp = e["type"], e.get("ctx") or {}, e.get("input")
        path = format_path(loc)
        if typ == "config_cross":
            for rel, msg in ctx["problems"]:
                problems.append((_join(path, rel), msg))
            continue
        if loc and loc[-1] == "[key]":
            path = format_path(loc[:-1])
            if typ == "config_expected":
                problems.append(
                    (path, f"invalid key: expected {ctx['expected']}, got {_show(inp)}")
                )
            else:
                problems.append((path, f"invalid key: {e['msg']}"))
            continue
        if typ == "config_expected":
            got = ctx.get("input", inp)
            what = f"expected {ctx['expected']}" if "expected" in ctx else e["msg"]
            problems.append((_join(path, ctx.get("relpath", "")), f"{what}, got {_show(got)}"))
        elif typ == "config_message":
            problems.append((_join(path, ctx.get("relpath", "")), ctx["message"]))
        elif typ == "extra_forbidden":
            msg = "unknown key"
            close = difflib.get_close_matches(str(loc[-1]), _known_keys(parent), n=1)
            if close:
                msg += f" (did you mean {close[0]!r}?)"
            problems.append((path, msg))
        elif typ == "missing":
            problems.append((path, "field required"))
        elif typ == "union_tag_invalid":
            disc = ctx.get("discriminator", "").strip("'")
            problems.append(
                (
                    _join(path, disc),
                    f"expected one of {ctx.get('expected_tags')}, got {_show(ctx.get('tag'))}",
                )
            )
        elif typ == "union_tag_not_found":
            disc = ctx.get("discriminator", "").strip("'")
            if isinstance(inp, Mapping):
                problems.append((_join(path, disc), "field required"))
            else:
                problems.append((path, f"expected a mapping with a {disc!r} key, got {_show(inp)}"))
        elif typ in ("model_type", "model_attributes_type", "dict_type"):
            problems.append((path, f"expected a mapping, got {_show(inp)}"))
        elif typ in ("list_type", "tuple_type", "iterable_type", "sequence_str"):
            problems.append((path, f"expected a list, got {_show(inp)}"))
        elif typ in ("too_short", "too_long"):
            n = ctx.get("min_length") if typ == "too_short" else ctx.get("max_length")
            word = "at least" if typ == "too_short" else "at most"
            problems.append((path, f"expected {word} {n} entries, got {ctx.get('actual_length')}"))
        elif typ == "literal_error":
            problems.append((path, f"expected {ctx.get('expected')}, got {_show(inp)}"))
        elif typ == "string_type":
            problems.append((path, f"expected a string, got {_show(inp)}"))
        else:
            problems.append((path, f"{e['msg'][:1].lower()}{e['msg'][1:]}, got {_show(inp)}"))
    return [Problem(parse_path(p) if p else (), m) for p, m in problems]


def _with_lines(problems: list[Problem], positions: Mapping[tuple, int] | None) -> list[Problem]:
    if not positions:
        return problems
    out = []
    for p in problems:
        line = None
        for n in range(len(p.loc), -1, -1):
            if p.loc[:n] in positions:
                line = positions[p.loc[:n]]
                break
        out.append(Problem(p.loc, p.message, line))
    return sorted(out, key=lambda p: (p.line is None, p.line or 0))


# ---------------------------------------------------------------------------------------------
# YAML


class _Loader(yaml.SafeLoader):
    """Safe loader that also reads ``1e-3`` as a float (YAML 1.1 needs ``1.0e-3``)."""


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    ),
    list("-+0123456789."),
)


def _yaml_problem(e: yaml.YAMLError) -> Problem:
    mark = getattr(e, "problem_mark", None) or getattr(e, "context_mark", None)
    what = " ".join(
        x for x in (getattr(e, "context", None), getattr(e, "problem", None)) if x
    ) or str(e)
    if mark is not None:
        return Problem((), f"invalid YAML: {what} (column {mark.column + 1})", mark.line + 1)
    return Problem((), f"invalid YAML: {what}")


def load_yaml(text: str, source: str | Path | None = None) -> tuple[Any, dict[tuple, int]]:
    """Parse YAML text; return ``(data, positions)`` with the 1-based line of every key and item.

    Duplicate keys are errors (PyYAML silently keeps the last). Raises :class:`ConfigError`
    with the line number on invalid YAML.
    """
    positions: dict[tuple, int] = {}
    loader = _Loader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None, positions
        positions[()] = node.start_mark.line + 1
        data = _build(loader, node, (), positions, set())
    except yaml.YAMLError as e:
        raise ConfigError([_yaml_problem(e)], source) from None
    except ConfigError as e:
        raise ConfigError(e.problems, source) from None
    finally:
        loader.dispose()
    return data, positions


def _build(loader, node, loc, positions, stack):
    if id(node) in stack:
        raise ConfigError([Problem(loc, "recursive YAML alias", node.start_mark.line + 1)])
    if isinstance(node, yaml.MappingNode) and node.tag == "tag:yaml.org,2002:map":
        seen = {}
        for key_node, _ in node.value:
            if isinstance(key_node, yaml.ScalarNode) and key_node.tag != "tag:yaml.org,2002:merge":
                key = loader.construct_object(key_node)
                if key in seen:
                    line = key_node.start_mark.line + 1
                    raise ConfigError(
                        [Problem(loc + (key,), f"duplicate key (first on line {seen[key]})", line)]
                    )
                seen[key] = key_node.start_mark.line + 1
        loader.flatten_mapping(node)
        out = {}
        stack = stack | {id(node)}
        for key_node, value_node in node.value:
            key = loader.construct_object(key_node, deep=True)
            try:
                hash(key)
            except TypeError:
                raise ConfigError(
                    [Problem(loc, "mapping keys must be scalars", key_node.start_mark.line + 1)]
                ) from None
            positions[loc + (key,)] = key_node.start_mark.line + 1
            out[key] = _build(loader, value_node, loc + (key,), positions, stack)
        return out
    if isinstance(node, yaml.SequenceNode) and node.tag == "tag:yaml.org,2002:seq":
        stack = stack | {id(node)}
        out = []
        for i, item in enumerate(node.value):
            positions[loc + (i,)] = item.start_mark.line + 1
            out.append(_build(loader, item, loc + (i,), positions, stack))
        return out
    return loader.construct_object(node, deep=True)


# ---------------------------------------------------------------------------------------------
# Entry points


def validate_config(
    data: Any,
    kind: str = "run",
    *,
    source: str | Path | None = None,
    positions: Mapping[tuple, int] | None = None,
) -> StudyConfig:
    """Validate plain data (a mapping) into a ``RunConfig``, ``TuneConfig`` or ``SweepConfig``.

    ``kind``: ``"run"``, ``"tune"``, ``"sweep"``, or ``"auto"`` (the data's ``kind`` key, default
    run). Raises :class:`ConfigError` listing every problem.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(
            [
                Problem(
                    (),
                    f"expected a mapping of settings at the top level, got {_show(data)}",
                    1 if positions else None,
                )
            ],
            source,
        )
    if kind == "auto":
        kind = data.get("kind", "run") if data.get("kind") in _CLASSES else "run"
    if kind not in _CLASSES:
        raise ValueError(f"kind: expected one of {', '.join(_CLASSES)}, got {kind!r}")
    cls = _CLASSES[kind]
    try:
        return cls.model_validate(dict(data))
    except ValidationError as e:
        problems = _problems_from(e, cls)
    raise ConfigError(_with_lines(problems, positions), source)


def load_config(path: str | Path, kind: str = "run") -> StudyConfig:
    """Read and validate a YAML study file (nothing is built or compiled).

    Raises :class:`ConfigError` for a missing/unreadable file, invalid YAML (with its line) or any
    schema problem (each with its dotted path and line).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(["no such file"], path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError([f"cannot read the file: {e}"], path) from None
    data, positions = load_yaml(text, path)
    return validate_config(data, kind, source=path, positions=positions)


def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def resolve(config: StudyConfig) -> dict:
    """The config as plain data (dicts, lists, floats; defaults filled, keys as in YAML).

    ``validate_config(resolve(c), c.kind) == c``; infinite limits stay floats (YAML ``.inf``).
    """
    return _plain(config.model_dump(by_alias=True, mode="python"))


def _set_path(data: dict, loc: tuple, value: Any) -> None:
    cur = data
    for i, key in enumerate(loc):
        last = i == len(loc) - 1
        here = format_path(loc[:i]) or "<top>"
        if isinstance(cur, dict):
            if last:
                cur[key] = value
            else:
                if cur.get(key) is None:
                    cur[key] = {}
                cur = cur[key]
        elif isinstance(cur, list):
            if not isinstance(key, int) or not -len(cur) <= key < len(cur):
                raise ConfigError(
                    [
                        Problem(
                            loc[: i + 1],
                            f"index out of range (the list at {here} has {len(cur)} entries)",
                        )
                    ]
                )
            if last:
                cur[key] = value
            else:
                if cur[key] is None:
                    cur[key] = {}
                cur = cur[key]
        else:
            raise ConfigError(
                [Problem(loc[:i], f"cannot set {format_path(loc[i:])!r} inside {_show(cur)}")]
            )


def apply_overrides_data(
    cls: type[StudyConfig], data: Mapping, overrides: Mapping[str, Any]
) -> StudyConfig:
    """Apply ``{dotted path: value}`` to plain config data and validate it as ``cls``."""
    import copy

    new = copy.deepcopy(dict(data))
    problems = []
    for path, value in overrides.items():
        try:
            _set_path(new, parse_path(path), _plain(value))
        except ValueError as e:  # ConfigError or a malformed path
            problems.extend(e.problems if isinstance(e, ConfigError) else [Problem((), str(e))])
    if problems:
        raise ConfigError(problems)
    try:
        return cls.model_validate(new)
    except ValidationError as e:
        raise ConfigError(_problems_from(e, cls)) from None


def apply_overrides(config: StudyConfig, overrides: Mapping[str, Any]) -> StudyConfig:
    """Return a new validated config with ``{dotted path: value}`` overrides applied.

    ``apply_overrides(c, {"controllers.npgmv.horizon": 20})``; a path may index lists
    (``weights.error[1].kp``). The original is unchanged. Raises :class:`ConfigError`.
    """
    return apply_overrides_data(type(config), resolve(config), overrides)
