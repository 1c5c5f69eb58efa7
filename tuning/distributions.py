"""Distributions over named plant parameters and their validation (docs/algorithm.md §10).

The specification format, the supports and the rules are described in :mod:`tuning.uncertainty`,
which draws the samples and re-exports every public name here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "DISTRIBUTION_KINDS",
    "ParamDistribution",
    "Support",
    "UncertaintyError",
    "supports_of_model",
    "validate_distribution",
    "validate_spec",
]

_FIELDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # kind: (required fields, optional fields)
    "uniform_frac": (("frac",), ()),
    "uniform": (("low", "high"), ()),
    "normal": (("std",), ("mean", "low", "high")),
    "lognormal": (("sigma",), ()),
    "choice": (("values",), ("probs",)),
    "fixed": ((), ("value",)),
}

DISTRIBUTION_KINDS: tuple[str, ...] = tuple(_FIELDS)
"""Valid ``kind`` values of a parameter distribution."""


class UncertaintyError(ValueError):
    """A distribution that cannot be sampled: ``path`` (e.g. ``("m1", "frac")``) and ``message``."""

    def __init__(self, path: tuple, message: str):
        self.path = tuple(path)
        self.message = message
        where = ".".join(["uncertainty", *map(str, self.path)])
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class Support:
    """The set a parameter lives in: ``lo < x`` (``lo <= x`` if ``lo_closed``), same for ``hi``."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_closed: bool = False
    hi_closed: bool = False

    def contains(self, x) -> np.ndarray:
        x = np.asarray(x, np.float64)
        lo_ok = x >= self.lo if self.lo_closed else x > self.lo
        hi_ok = x <= self.hi if self.hi_closed else x < self.hi
        return lo_ok & hi_ok

    @property
    def bounded(self) -> bool:
        return math.isfinite(self.lo) or math.isfinite(self.hi)

    def __str__(self) -> str:
        parts = []
        if math.isfinite(self.lo):
            parts.append(f"{'>=' if self.lo_closed else '>'} {self.lo:g}")
        if math.isfinite(self.hi):
            parts.append(f"{'<=' if self.hi_closed else '<'} {self.hi:g}")
        return " and ".join(parts) or "any real"


def supports_of_model(model: type) -> dict[str, Support]:
    """Supports of a pydantic model's float fields from their ``gt/ge/lt/le`` constraints."""
    import annotated_types as at

    out: dict[str, Support] = {}
    for name, info in model.model_fields.items():
        lo, hi, loc, hic = -math.inf, math.inf, False, False
        for m in info.metadata:
            if isinstance(m, at.Gt):
                lo, loc = float(m.gt), False
            elif isinstance(m, at.Ge):
                lo, loc = float(m.ge), True
            elif isinstance(m, at.Lt):
                hi, hic = float(m.lt), False
            elif isinstance(m, at.Le):
                hi, hic = float(m.le), True
        out[name] = Support(lo, hi, loc, hic)
    return out


@dataclass(frozen=True)
class ParamDistribution:
    """A validated distribution for one parameter (numeric fields as float64 NumPy arrays)."""

    name: str
    kind: str
    fields: Mapping[str, np.ndarray]


# --------------------------------------------------------------------------------------------
# Validation
# --------------------------------------------------------------------------------------------


def _numeric(path: tuple, value: Any, what: str = "finite float") -> np.ndarray:
    """A finite real number or nested list of numbers, as a float64 array."""
    if isinstance(value, bool | str | bytes) or value is None:
        raise UncertaintyError(path, f"expected {what}, got {value!r} ({type(value).__name__})")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise UncertaintyError(
            path, f"expected {what}, got {value!r} ({type(value).__name__})"
        ) from None
    if arr.dtype == object or np.asarray(value).dtype == np.bool_:
        raise UncertaintyError(path, f"expected {what}, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise UncertaintyError(path, f"expected {what} (finite), got {value!r}")
    return arr


def _positive(path: tuple, value: Any, what: str) -> np.ndarray:
    arr = _numeric(path, value, what)
    if np.any(arr <= 0):
        raise UncertaintyError(
            path, f"expected {what} (use kind: fixed for a constant), got {value!r}"
        )
    return arr


def _fmt(v: Any) -> str:
    a = np.asarray(v)
    return f"{float(a):g}" if a.ndim == 0 else repr(a.tolist())


def _inside(path: tuple, name: str, value: np.ndarray, support: Support | None) -> None:
    if support is not None and not np.all(support.contains(value)):
        raise UncertaintyError(
            path, f"expected a value {support} ({name}'s support), got {_fmt(value)}"
        )


_KIND_CHECKS: dict[str, Any] = {}


def _kind(name: str):
    def register(fn):
        _KIND_CHECKS[name] = fn
        return fn

    return register


@_kind("uniform_frac")
def _check_uniform_frac(name, dist, ctx):
    frac = _numeric((name, "frac"), dist["frac"], "float in (0, 1)")
    if np.any(frac <= 0) or np.any(frac >= 1):
        raise UncertaintyError(
            (name, "frac"),
            f"expected float in (0, 1) (use kind: fixed for a constant), got {dist['frac']!r}",
        )
    ctx.shape_of("frac", frac)
    if ctx.nominal is not None:
        if np.any(ctx.nominal == 0):
            raise UncertaintyError(
                (name,), "uniform_frac of a zero nominal value has no effect (use kind: uniform)"
            )
        for end in (ctx.nominal * (1 - frac), ctx.nominal * (1 + frac)):
            _inside((name, "frac"), name, end, ctx.support)
    return {"frac": frac}


@_kind("uniform")
def _check_uniform(name, dist, ctx):
    low = ctx.shape_of("low", _numeric((name, "low"), dist["low"]))
    high = ctx.shape_of("high", _numeric((name, "high"), dist["high"]))
    if np.any(low >= high):
        raise UncertaintyError(
            (name, "high"),
            f"expected high > low, got low={dist['low']!r}, high={dist['high']!r}"
            + (" (use kind: fixed for a constant)" if np.any(low == high) else ""),
        )
    _inside((name, "low"), name, low, ctx.support)
    _inside((name, "high"), name, high, ctx.support)
    return {"low": low, "high": high}


@_kind("normal")
def _check_normal(name, dist, ctx):
    fields = {"std": ctx.shape_of("std", _positive((name, "std"), dist["std"], "float > 0"))}
    for f in ("mean", "low", "high"):
        if f in dist:
            fields[f] = ctx.shape_of(f, _numeric((name, f), dist[f]))
    if "low" in fields and "high" in fields and np.any(fields["low"] >= fields["high"]):
        raise UncertaintyError(
            (name, "high"), f"expected high > low, got low={dist['low']!r}, high={dist['high']!r}"
        )
    sup = ctx.support
    if sup is not None:
        for f in ("mean", "low", "high"):
            if f in fields:
                _inside((name, f), name, fields[f], sup)
        if (math.isfinite(sup.lo) and "low" not in fields) or (
            math.isfinite(sup.hi) and "high" not in fields
        ):
            raise UncertaintyError(
                (name, "kind"),
                f"a normal distribution can leave {name}'s support ({sup}): truncate it with "
                "low/high inside the support, or use kind: lognormal or uniform",
            )
    if ctx.nominal is not None and "mean" not in fields:
        _inside((name, "kind"), name, ctx.nominal, sup)
    return fields


@_kind("lognormal")
def _check_lognormal(name, dist, ctx):
    fields = {
        "sigma": ctx.shape_of("sigma", _positive((name, "sigma"), dist["sigma"], "float > 0"))
    }
    sup = ctx.support
    if sup is not None and (sup.lo < 0 or math.isfinite(sup.hi)):
        raise UncertaintyError(
            (name, "kind"),
            f"lognormal draws any positive value, but {name}'s support is {sup}: use kind: "
            "uniform or a truncated normal",
        )
    if ctx.nominal is not None and np.any(ctx.nominal <= 0):
        raise UncertaintyError(
            (name, "kind"),
            f"lognormal needs a positive nominal (it is the median), got nominal "
            f"{ctx.nominal.tolist()!r}",
        )
    return fields


@_kind("choice")
def _check_choice(name, dist, ctx):
    raw = dist["values"]
    if isinstance(raw, str | bytes) or not isinstance(raw, Sequence | np.ndarray):
        raise UncertaintyError((name, "values"), f"expected a non-empty list, got {raw!r}")
    values = _numeric((name, "values"), raw, "a non-empty list of floats")
    if values.ndim == 0 or values.shape[0] == 0:
        raise UncertaintyError((name, "values"), f"expected a non-empty list, got {raw!r}")
    if ctx.shape is not None and values.shape[1:] != ctx.shape:
        raise UncertaintyError(
            (name, "values"),
            f"each value must have the parameter's shape {ctx.shape}, got values of shape "
            f"{values.shape[1:]}",
        )
    for i, v in enumerate(values):
        _inside((name, "values", i), name, v, ctx.support)
    fields = {"values": values}
    if "probs" in dist:
        probs = _numeric((name, "probs"), dist["probs"], "a list of probabilities")
        if probs.shape != (values.shape[0],):
            raise UncertaintyError(
                (name, "probs"),
                f"expected {values.shape[0]} probabilities (one per value), got shape "
                f"{probs.shape}",
            )
        if np.any(probs < 0) or not probs.sum() > 0:
            raise UncertaintyError(
                (name, "probs"),
                f"expected non-negative probabilities with a positive sum, got {dist['probs']!r}",
            )
        fields["probs"] = probs / probs.sum()  # normalised
    return fields


@_kind("fixed")
def _check_fixed(name, dist, ctx):
    if "value" not in dist:
        return {}
    value = ctx.shape_of("value", _numeric((name, "value"), dist["value"]))
    _inside((name, "value"), name, value, ctx.support)
    return {"value": value}


@dataclass(frozen=True)
class _Context:
    name: str
    shape: tuple[int, ...] | None
    nominal: np.ndarray | None
    support: Support | None

    def shape_of(self, field: str, arr: np.ndarray) -> np.ndarray:
        if self.shape is not None:
            try:
                ok = np.broadcast_shapes(arr.shape, self.shape) == self.shape
            except ValueError:
                ok = False
            if not ok:
                raise UncertaintyError(
                    (self.name, field),
                    f"shape {arr.shape} does not broadcast to the parameter's shape {self.shape}",
                )
        return arr


def validate_distribution(
    name: str, dist: Any, nominal: Any = None, support: Support | None = None
) -> ParamDistribution:
    """Validate one parameter's distribution (a mapping with ``kind``; see module docstring).

    Args:
      name: the parameter's name (for messages).
      dist: ``{"kind": ..., fields}``.
      nominal: the parameter's nominal value (scalar or array), or None (shape not checked).
      support: the parameter's support, or None (unbounded).

    Raises:
      :class:`UncertaintyError` (a ``ValueError``) with the path below ``uncertainty``.
    """
    if not isinstance(dist, Mapping):
        raise UncertaintyError((name,), f"expected a mapping with a 'kind' field, got {dist!r}")
    if "kind" not in dist:
        raise UncertaintyError((name, "kind"), f"required (one of {list(DISTRIBUTION_KINDS)})")
    kind = dist["kind"]
    if kind not in _FIELDS:
        raise UncertaintyError(
            (name, "kind"), f"expected one of {list(DISTRIBUTION_KINDS)}, got {kind!r}"
        )
    required, optional = _FIELDS[kind]
    for f in dist:
        if f != "kind" and f not in required and f not in optional:
            raise UncertaintyError(
                (name, f),
                f"unknown field for kind {kind!r} (allowed: {sorted((*required, *optional))})",
            )
    for f in required:
        if f not in dist:
            raise UncertaintyError((name, f), f"required for kind {kind!r}")
    nom = None if nominal is None else np.asarray(nominal, np.float64)
    ctx = _Context(name, None if nom is None else nom.shape, nom, support)
    return ParamDistribution(name=name, kind=kind, fields=_KIND_CHECKS[kind](name, dist, ctx))


def _field_names(nominal: Any) -> tuple[str, ...]:
    if isinstance(nominal, Mapping):
        return tuple(nominal)
    if isinstance(nominal, tuple) and hasattr(nominal, "_fields"):
        return tuple(nominal._fields)
    raise ValueError(
        f"uncertainty: nominal must be a NamedTuple or a mapping of parameters, got "
        f"{type(nominal).__name__}"
    )


def _field_values(nominal: Any) -> dict[str, Any]:
    if isinstance(nominal, Mapping):
        return dict(nominal)
    return dict(nominal._asdict())


def validate_spec(
    spec: Mapping[str, Any],
    nominal: Any = None,
    supports: Mapping[str, Support] | None = None,
) -> dict[str, ParamDistribution]:
    """Validate an uncertainty specification.

    Args:
      spec: mapping parameter name -> distribution mapping (see module docstring).
      nominal: optional NamedTuple (or mapping) of nominal parameters; when given, names must be
        its fields, shapes must broadcast, and ``lognormal`` needs a positive nominal.
      supports: optional mapping name -> :class:`Support` (e.g. :func:`supports_of_model`).

    Returns:
      mapping name -> :class:`ParamDistribution` (in the spec's order).

    Raises:
      :class:`UncertaintyError` (a ``ValueError``) naming ``uncertainty.<name>.<field>``, the
      value and what was expected.
    """
    if spec is None:
        spec = {}
    if not isinstance(spec, Mapping):
        raise UncertaintyError((), f"expected a mapping of parameter -> distribution, got {spec!r}")
    values = None
    if nominal is not None:
        names = _field_names(nominal)
        values = _field_values(nominal)
    supports = supports or {}
    out: dict[str, ParamDistribution] = {}
    for name, dist in spec.items():
        if not isinstance(name, str):
            raise UncertaintyError((), f"parameter names must be strings, got {name!r}")
        if values is not None and name not in values:
            raise UncertaintyError((name,), f"unknown parameter (expected one of {list(names)})")
        nom = None if values is None else values[name]
        out[name] = validate_distribution(name, dist, nom, supports.get(name))
    return out
