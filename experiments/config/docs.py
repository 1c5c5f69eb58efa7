"""The config reference, generated from the models (``npgmv schema`` prints it; ``docs/config.md``
is this text, checked by a test so that it never goes stale)."""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal, Union, get_args, get_origin

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from .errors import _is_model, _strip_annotated, describe

__all__ = ["schema_markdown"]


def _models_in(t, seen: list) -> None:
    bare, _ = _strip_annotated(t)
    if _is_model(bare):
        if bare not in seen:
            seen.append(bare)
            for info in bare.model_fields.values():
                ann = (
                    info.annotation
                    if not info.metadata
                    else Annotated[(info.annotation, *info.metadata)]
                )
                _models_in(ann, seen)
        return
    for a in get_args(bare):
        if a is not Ellipsis and a is not type(None):
            _models_in(a, seen)


def _type_text(t) -> str:
    bare, meta = _strip_annotated(t)
    if _is_model(bare):
        return f"[{bare.__name__}](#{bare.__name__.lower()})"
    origin = get_origin(bare)
    if origin in (Union,) or str(type(bare)) == "<class 'types.UnionType'>":
        parts = [_type_text(a) for a in get_args(bare)]
        return " or ".join(p.replace("NoneType", "null") for p in parts)
    if origin is dict:
        k, v = get_args(bare)
        return f"mapping of {describe(k) or 'key'} to {_type_text(v)}"
    text = describe(t)
    if text:
        return text
    if origin is Literal:
        return " or ".join(repr(a) for a in get_args(bare))
    if bare is type(None):
        return "null"
    return getattr(bare, "__name__", str(bare))


def _default(info) -> str:
    if info.default is PydanticUndefined and info.default_factory is None:
        return "required"
    if info.default_factory is not None:
        try:
            v = info.default_factory()
        except TypeError:
            return "(computed)"
    else:
        v = info.default
    if isinstance(v, BaseModel):
        return "(defaults below)"
    return _show(v)


def _show(v: Any) -> str:
    if isinstance(v, tuple):
        if len(v) == 1:
            return _show(v[0])
        return "[" + ", ".join(_show(x) for x in v) + "]"
    if isinstance(v, float) and math.isinf(v):
        return ".inf" if v > 0 else "-.inf"
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_show(x)}" for k, x in v.items()) + "}" if v else "{}"
    return repr(v) if isinstance(v, str) else str(v)


def _model_section(model: type[BaseModel]) -> str:
    doc = " ".join((model.__doc__ or "").split())
    rows = ["| field | type | default | meaning |", "|---|---|---|---|"]
    for name, info in model.model_fields.items():
        ann = info.annotation if not info.metadata else Annotated[(info.annotation, *info.metadata)]
        cell = lambda s: str(s).replace("|", "\\|").replace("\n", " ")  # noqa: E731
        rows.append(
            f"| `{info.alias or name}` | {cell(_type_text(ann))} | {cell(_default(info))} | "
            f"{cell(info.description or '')} |"
        )
    return f"### {model.__name__}\n\n{doc}\n\n" + "\n".join(rows) + "\n"


def schema_markdown() -> str:
    """The field reference of the run, tune and sweep configs as Markdown."""
    from . import RunConfig, SweepConfig, TuneConfig

    parts = [
        "# Config reference (generated)\n",
        "Generated from the pydantic models by `npgmv schema`; do not edit by hand. Per-channel "
        "fields take a scalar (every channel) or one value per channel of the plant (inputs, "
        "outputs, measured outputs or disturbance inputs, as the type says). Signals are in the "
        "plant's display units (degrees for the arm's angles, cm for the tank levels).\n",
        "Plant parameters (`plant.params`) are validated by the plant's own parameter model: see "
        "`npgmv run --help` for the registered plants and their docstrings for the fields.\n",
    ]
    for title, cls in (("run", RunConfig), ("tune", TuneConfig), ("sweep", SweepConfig)):
        seen: list = []
        _models_in(cls, seen)
        if title != "run":
            own = ("studies", "candidates")  # the tune / sweep modules (not the study's own)
            seen = [m for m in seen if m is cls or m.__module__.endswith(own)]
        parts.append(f"## `npgmv {title}`\n")
        parts.extend(_model_section(m) for m in seen)
    return "\n".join(parts)
