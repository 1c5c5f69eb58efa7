"""Value types of the config schema: pydantic's own constraints, one message table.

Scalars are strict (``"1.5"`` is not a float, ``true`` is not an int) and finite unless a type says
otherwise; bounds are ``Field(gt=..., ...)`` constraints, which :func:`~.errors.describe` renders
in messages (``expected float > 0, got -1``).

Per-channel values (:func:`per`): a scalar (the same for every channel) or a list with one value
per channel. Which channels is part of the type: ``inputs`` (the plant's control inputs u),
``outputs`` (controlled outputs y, and the reference), ``measured`` (measured outputs ym) or
``disturbances`` (process-disturbance inputs w). Their number comes from the plant, passed to
validation as the context ``{"channels": {"inputs": (names...), ...}}`` by
:func:`~experiments.config.validate_config`; a scalar is stored as a 1-tuple.
"""

from __future__ import annotations

import math
from typing import Annotated, Any

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    ValidationInfo,
    WrapValidator,
)
from pydantic_core import PydanticCustomError

from .errors import Desc, expected, num

__all__ = [
    "Bool",
    "CHANNEL_KINDS",
    "Float",
    "Key",
    "LowerLimit",
    "Name",
    "NonNegFloat",
    "NonNegInt",
    "PosFloat",
    "PosInt",
    "Str",
    "UpperLimit",
    "channels_of",
    "choice",
    "per",
    "per_any",
    "broadcast",
    "Model",
]

CHANNEL_KINDS = {
    "inputs": "input",
    "outputs": "output",
    "measured": "measured output",
    "disturbances": "disturbance input",
}


class Model(BaseModel):
    """Base of every config model: unknown keys are errors, instances are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


Float = Annotated[float, Strict(), Field(allow_inf_nan=False)]
PosFloat = Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Strict(), Field(ge=0, allow_inf_nan=False)]
UnitInterval = Annotated[float, Strict(), Field(ge=0, lt=1, allow_inf_nan=False)]
PosInt = Annotated[int, Strict(), Field(ge=1)]
NonNegInt = Annotated[int, Strict(), Field(ge=0)]
Bool = Annotated[bool, Strict()]
Str = Annotated[str, Strict()]
Name = Annotated[
    str,
    Strict(),
    Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.@+-]*$"),
    Desc("a name of letters, digits, '_', '.', '-', '@', '+' (a folder name)"),
]
Key = Annotated[
    str,
    Strict(),
    Field(pattern=r"^[A-Za-z_][A-Za-z0-9_]*$"),
    Desc("an identifier (letters, digits, '_')"),
]


def choice(*values):
    """One of a few literal values (``expected 0 or 1, got 2``); a bool never passes for an int."""
    from typing import Literal

    lit = Literal[values]

    def no_bool(v):
        if isinstance(v, bool) and not any(isinstance(c, bool) for c in values):
            from .errors import describe

            raise expected(describe(lit), value=v)
        return v

    return Annotated[lit, BeforeValidator(no_bool)]


def _no_nan(v: float) -> float:
    if math.isnan(v):
        raise expected("a number, .inf or null", value=v)
    return v


_INF_WORDS = {"inf": math.inf, "+inf": math.inf, ".inf": math.inf, "-inf": -math.inf}
_INF_WORDS["-.inf"] = -math.inf


def _limit(default: float):
    def before(v):
        if isinstance(v, str) and v.strip().lower() in _INF_WORDS:
            return _INF_WORDS[v.strip().lower()]
        return default if v is None else v

    return Annotated[
        float,
        BeforeValidator(before),
        Strict(),
        AfterValidator(_no_nan),
        Desc(f"float, {'-' if default < 0 else ''}.inf or null"),
    ]


LowerLimit = _limit(-math.inf)
UpperLimit = _limit(math.inf)


def channels_of(info: ValidationInfo | None, kind: str) -> tuple[str, ...] | None:
    """The channel names of ``kind`` from the validation context (None outside a study)."""
    ctx = getattr(info, "context", None) or {}
    chans = ctx.get("channels") or {}
    return chans.get(kind)


def _wrap_scalar(v: Any, handler, info: ValidationInfo):
    if isinstance(v, (list, tuple)):
        return handler(v)
    try:
        return handler((v,))
    except ValidationError as e:  # report the scalar's own error at the field itself
        inner = e.errors(include_url=False)[0]
        raise PydanticCustomError(
            "config_scalar", "{msg}", {"msg": inner["msg"], "inner": inner}
        ) from None


def _count_check(kind: str):
    def check(v: tuple, info: ValidationInfo) -> tuple:
        names = channels_of(info, kind)
        if names is None or len(v) in (1, len(names)):
            return v
        word = CHANNEL_KINDS[kind]
        listed = ", ".join(names)
        raise PydanticCustomError(
            "config_message",
            "{message}",
            {
                "message": f"expected a scalar or {len(names)} values (one per {word}: {listed}), "
                f"got {len(v)}",
                "relpath": "",
            },
        )

    return check


def per(kind: str, item: Any, what: str | None = None):
    """A per-channel field of ``item`` values: a scalar or one value per channel of ``kind``."""
    if kind not in CHANNEL_KINDS:
        raise ValueError(f"per: kind must be one of {list(CHANNEL_KINDS)}, got {kind!r}")
    from .errors import describe

    inner = describe(item) or "value"
    desc = what or f"{inner} or a list of them (one per {CHANNEL_KINDS[kind]})"
    return Annotated[
        tuple[item, ...],
        WrapValidator(_wrap_scalar),
        Field(min_length=1),
        AfterValidator(_count_check(kind)),
        Desc(desc),
    ]


def per_any(item: Any):
    """A scalar or a list of ``item`` values whose length a model validator checks."""
    return Annotated[tuple[item, ...], WrapValidator(_wrap_scalar), Field(min_length=1)]


def broadcast(value: tuple | Any, n: int) -> tuple:
    """A per-channel value as ``n`` entries (a 1-tuple or scalar is repeated)."""
    if not isinstance(value, tuple):
        return (value,) * n
    if len(value) == n:
        return value
    if len(value) == 1:
        return value * n
    raise ValueError(f"expected 1 or {n} entries, got {len(value)}")


def bounds_text(lo: float, hi: float) -> str:
    """``[lo, hi]`` for messages."""
    return f"[{num(lo)}, {num(hi)}]"
