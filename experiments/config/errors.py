"""Config problems and their messages: pydantic's errors in the house phrasing.

Every problem is one line ``path: expected <what>, got <input>`` (or another short sentence),
prefixed ``file:line:`` where the file is known. The field types themselves carry the rules
(pydantic's ``Field(gt=...)``, ``Literal``, strict types); :func:`describe` renders a field type as
the "what" of a message (``float > 0``, ``int >= 1``, ``'step' or 'linear'``), and
:data:`MESSAGES` maps each pydantic error type to the phrase used.

API: :class:`Problem`, :class:`ConfigError`, :func:`problems_from`, :func:`with_lines`,
:func:`parse_path`, :func:`format_path`, :func:`expected`, :func:`cross`.
"""

from __future__ import annotations

import difflib
import math
import re
import types
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, Union, get_args, get_origin

import annotated_types as at
from pydantic import BaseModel, Tag, ValidationError
from pydantic.fields import FieldInfo
from pydantic_core import PydanticCustomError

__all__ = [
    "ConfigError",
    "Desc",
    "Problem",
    "cross",
    "describe",
    "expected",
    "format_path",
    "parse_path",
    "problems_from",
    "show",
    "with_lines",
]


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


def show(value: Any, limit: int = 60) -> str:
    """Short repr of an offending input for messages."""
    if isinstance(value, tuple):
        value = list(value)
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def num(x: float) -> str:
    """Render a bound in a message: ``0``, ``1``, ``0.5``, ``inf``."""
    if isinstance(x, float) and x.is_integer():
        return str(int(x))
    if isinstance(x, float) and math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return repr(x)


def expected(description: str, relpath: str = "", value: Any = None) -> PydanticCustomError:
    """An error ``expected <description>, got <input>`` from a validator (``relpath`` below it)."""
    ctx = {"expected": description, "relpath": relpath}
    if value is not None:
        ctx["input"] = value
    return PydanticCustomError("config_expected", "expected {expected}", ctx)


def cross(problems: list[tuple[str, str]]) -> PydanticCustomError:
    """Error carrying several ``(relative path, message)`` problems found by a model validator."""
    summary = "; ".join(f"{p}: {m}" if p else m for p, m in problems)
    return PydanticCustomError(
        "config_cross", "{summary}", {"summary": summary, "problems": problems}
    )


class Desc:
    """Annotation marker overriding what :func:`describe` says of a field type."""

    def __init__(self, text: str):
        self.text = text

    def __repr__(self) -> str:
        return f"Desc({self.text!r})"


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


def join(base: str, rel: str) -> str:
    """``base`` + a relative path (``"x"``, ``"[0]"``, ``"a.b"``)."""
    if not rel:
        return base
    if rel.startswith("[") or not base:
        return base + rel
    return f"{base}.{rel}"


# ---------------------------------------------------------------------------------------------
# Walking field types (pydantic error locations -> user paths, and "what was expected")


def _strip_annotated(t):
    meta = []
    while get_origin(t) is Annotated:
        args = get_args(t)
        t, meta = args[0], meta + list(args[1:])
    flat = []
    for m in meta:
        flat.extend(m.metadata if isinstance(m, FieldInfo) else [m])
    return t, flat


def _is_union(t) -> bool:
    return get_origin(t) in (Union, types.UnionType)


def _is_model(t) -> bool:
    return isinstance(t, type) and issubclass(t, BaseModel)


def field_type(model, key):
    """The annotated type of ``model``'s field written ``key`` in YAML (alias or name)."""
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


def clean_loc(root: type, loc: Sequence) -> tuple[tuple, Any, Any]:
    """Drop pydantic's union tags from an error location.

    Returns ``(loc, parent type, leaf type)``: the user's path, the type holding its last
    element, and the annotated type of the value at the path (None where unknown).
    """
    out, t, parent = [], root, None
    for elem in loc:
        while True:
            bare, _ = _strip_annotated(t)
            if not _is_union(bare):
                break
            members = [m for m in get_args(bare) if m is not type(None)]
            if len(members) == 1:
                t = members[0]
                continue
            member = _union_member(bare, elem) if isinstance(elem, str) else None
            if member is None:
                break
            t, elem = member, None
            break
        if elem is None:
            continue
        bare, _ = _strip_annotated(t)
        parent = bare
        out.append(elem)
        if _is_model(bare):
            t = field_type(bare, elem)
        elif get_origin(bare) in (dict, Mapping):
            t = get_args(bare)[1] if elem != "[key]" else get_args(bare)[0]
        elif get_origin(bare) in (list, tuple):
            args = [a for a in get_args(bare) if a is not Ellipsis]
            t = args[0] if args else None
        else:
            t = None
    return tuple(out), parent, t


def _known_keys(parent) -> list[str]:
    parent, _ = _strip_annotated(parent)
    if _is_model(parent):
        return [info.alias or name for name, info in parent.model_fields.items()]
    return []


def _bounds(meta) -> str:
    lo = hi = None
    for m in meta:
        if isinstance(m, at.Gt):
            lo = f"({num(float(m.gt))}", "gt", m.gt
        elif isinstance(m, at.Ge):
            lo = f"[{num(float(m.ge))}", "ge", m.ge
        elif isinstance(m, at.Lt):
            hi = f"{num(float(m.lt))})", "lt", m.lt
        elif isinstance(m, at.Le):
            hi = f"{num(float(m.le))}]", "le", m.le
    if lo and hi:
        return f" in {lo[0]}, {hi[0]}"
    ops = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
    if lo:
        return f" {ops[lo[1]]} {num(float(lo[2]))}"
    if hi:
        return f" {ops[hi[1]]} {num(float(hi[2]))}"
    return ""


def describe(t) -> str | None:
    """What a field type accepts, in words (``float > 0``, ``'a' or 'b'``); None if unknown."""
    if t is None:
        return None
    bare, meta = _strip_annotated(t)
    for m in meta:
        if isinstance(m, Desc):
            return m.text
    if get_origin(bare) is Literal:
        vals = get_args(bare)
        if len(vals) <= 2:
            return " or ".join(repr(v) for v in vals)
        return "one of " + ", ".join(repr(v) for v in vals)
    if _is_union(bare):
        members = get_args(bare)
        parts = [describe(m) for m in members if m is not type(None)]
        if any(p is None for p in parts):
            return None
        text = " or ".join(parts)
        return text + " or null" if type(None) in members else text
    if bare is bool:
        return "true or false"
    if bare is str:
        return "a string"
    if bare is float:
        b = _bounds(meta)
        return "float" + b if b else "finite float"
    if bare is int:
        return "int" + _bounds(meta)
    if _is_model(bare):
        return "a mapping"
    if get_origin(bare) in (list, tuple):
        return "a list"
    if get_origin(bare) in (dict, Mapping):
        return "a mapping"
    return None


# pydantic error type -> the house phrase ("{what}" is the field's description)
MESSAGES: dict[str, str] = {
    **dict.fromkeys(
        (
            "float_type",
            "float_parsing",
            "int_type",
            "int_parsing",
            "int_from_float",
            "bool_type",
            "bool_parsing",
            "string_type",
            "greater_than",
            "greater_than_equal",
            "less_than",
            "less_than_equal",
            "finite_number",
            "literal_error",
            "enum",
        ),
        "expected {what}, got {input}",
    ),
    "extra_forbidden": "unknown key",
    "missing": "field required",
    "model_type": "expected a mapping, got {input}",
    "model_attributes_type": "expected a mapping, got {input}",
    "dict_type": "expected a mapping, got {input}",
    "list_type": "expected a list, got {input}",
    "tuple_type": "expected a list, got {input}",
    "iterable_type": "expected a list, got {input}",
    "too_short": "expected at least {min_length} entries, got {actual_length}",
    "too_long": "expected at most {max_length} entries, got {actual_length}",
}


def problems_from(err: ValidationError, root: type, prefix: tuple = ()) -> list[Problem]:
    """The :class:`Problem` s of a pydantic ``ValidationError`` raised validating ``root``."""
    problems: list[tuple[str, str]] = []
    for e in err.errors(include_url=False):
        loc, parent, leaf = clean_loc(root, e["loc"])
        typ, ctx, inp = e["type"], dict(e.get("ctx") or {}), e.get("input")
        path = format_path(prefix + loc)
        if typ == "config_cross":
            problems.extend((join(path, rel), msg) for rel, msg in ctx["problems"])
            continue
        if typ == "config_problems":  # problems of a nested validation, already phrased
            problems.extend((join(path, rel), msg) for rel, msg in ctx["problems"])
            continue
        if typ == "config_scalar":  # a scalar given for a per-channel list: the item's error
            inner = ctx["inner"]
            typ, ctx, inp = inner["type"], dict(inner.get("ctx") or {}), inner.get("input")
            bare, _ = _strip_annotated(leaf)
            args = [a for a in get_args(bare) if a is not Ellipsis]
            leaf = args[0] if args else None
        key_error = bool(loc) and loc[-1] == "[key]"
        if key_error:
            path = format_path(prefix + loc[:-1])
        if typ == "config_expected":
            got = ctx.get("input", inp)
            what = f"expected {ctx['expected']}" if "expected" in ctx else e["msg"]
            msg = f"{what}, got {show(got)}"
            problems.append((join(path, ctx.get("relpath", "")), msg))
        elif typ == "config_message":
            problems.append((join(path, ctx.get("relpath", "")), ctx["message"]))
        elif typ == "extra_forbidden":
            msg = "unknown key"
            close = difflib.get_close_matches(str(loc[-1]), _known_keys(parent), n=1)
            if close:
                msg += f" (did you mean {close[0]!r}?)"
            problems.append((path, msg))
        elif typ == "union_tag_invalid":
            disc = ctx.get("discriminator", "").strip("'")
            msg = f"expected one of {ctx.get('expected_tags')}, got {show(ctx.get('tag'))}"
            problems.append((join(path, disc), msg))
        elif typ == "union_tag_not_found":
            disc = ctx.get("discriminator", "").strip("'")
            if isinstance(inp, Mapping):
                problems.append((join(path, disc), "field required"))
            else:
                problems.append((path, f"expected a mapping with a {disc!r} key, got {show(inp)}"))
        elif typ in MESSAGES:
            what = describe(leaf) or e["msg"][:1].lower() + e["msg"][1:]
            msg = MESSAGES[typ].format(what=what, input=show(inp), **ctx)
            problems.append((path, ("invalid key: " + msg) if key_error else msg))
        else:
            msg = f"{e['msg'][:1].lower()}{e['msg'][1:]}, got {show(inp)}"
            problems.append((path, ("invalid key: " + msg) if key_error else msg))
    return [Problem(parse_path(p) if p else (), m) for p, m in problems]


def with_lines(problems: list[Problem], positions: Mapping[tuple, int] | None) -> list[Problem]:
    """Attach the YAML line of each problem's path (or of its nearest parent) and sort."""
    if not positions:
        return problems
    out = []
    for p in problems:
        line = p.line
        if line is None:
            for n in range(len(p.loc), -1, -1):
                if p.loc[:n] in positions:
                    line = positions[p.loc[:n]]
                    break
        out.append(Problem(p.loc, p.message, line))
    return sorted(out, key=lambda p: (p.line is None, p.line or 0))
