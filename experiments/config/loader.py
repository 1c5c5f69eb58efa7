"""YAML reading: line positions of every key and item, duplicate keys refused, hostile input refused.

:func:`load_yaml` returns the plain data and a map from field path to 1-based line, so that
every config problem can be reported as ``file:line: path: message``.

Only plain data comes out: mappings, lists, strings, numbers, booleans and null. What a study file
can never need is refused with a :class:`ConfigError` naming the line, never a traceback:

- explicit tags other than the plain ones (``!!binary``, ``!!set``, ``!!omap``, ``!!timestamp``,
  ``!!python/...``); an unquoted date such as ``2024-01-31`` is read as the string it looks like;
- aliases are allowed (``&w`` / ``*w`` to share a block) but the document, with every alias
  expanded, may hold at most :data:`MAX_NODES` values: an "alias bomb" (nine levels of
  ``b: &b [*a, *a, ...]``, 10^9 values from a few hundred bytes) is refused after reading at most
  that many values, in milliseconds, instead of being expanded;
- nesting deeper than :data:`MAX_DEPTH` levels; a scalar that cannot be converted (``!!int abc``,
  an integer of more than 4300 digits); characters YAML forbids (``\\x00``); any other error of
  the YAML reader.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError, Problem

__all__ = ["MAX_DEPTH", "MAX_NODES", "load_yaml"]

MAX_NODES = 100_000
"""Most values (mapping entries, list items, scalars) a document may expand to, aliases included.
The shipped configs hold a few hundred."""

MAX_DEPTH = 64
"""Deepest nesting of mappings and lists accepted (the schema needs about six)."""

_PLAIN_TAGS = {
    "tag:yaml.org,2002:" + t for t in ("str", "int", "float", "bool", "null", "map", "seq")
}
_MERGE = "tag:yaml.org,2002:merge"


class _Loader(yaml.SafeLoader):
    """Safe loader that also reads ``1e-3`` as a float (YAML 1.1 needs ``1.0e-3``) and leaves
    unquoted dates as strings."""


_Loader.yaml_implicit_resolvers = {
    first: [(tag, rx) for tag, rx in resolvers if tag != "tag:yaml.org,2002:timestamp"]
    for first, resolvers in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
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
    if isinstance(e, yaml.reader.ReaderError):  # a forbidden character: no mark, a position
        ch = e.character if isinstance(e.character, int) else ord(e.character[:1] or "\0")
        what = f"unacceptable character #x{ch:04x} at offset {e.position}"
    if mark is not None:
        return Problem((), f"invalid YAML: {what} (column {mark.column + 1})", mark.line + 1)
    return Problem((), f"invalid YAML: {what}")


class _Budget:
    """Counts the values built so far (aliases expanded) against :data:`MAX_NODES`."""

    def __init__(self) -> None:
        self.nodes = 0

    def take(self, loc: tuple, node) -> None:
        self.nodes += 1
        if self.nodes > MAX_NODES:
            raise ConfigError(
                [
                    Problem(
                        loc,
                        f"the document expands to more than {MAX_NODES} values (through YAML "
                        "aliases *name); a study file needs a few hundred: refusing to expand it",
                        node.start_mark.line + 1,
                    )
                ]
            )


def load_yaml(text: str, source: str | Path | None = None) -> tuple[Any, dict[tuple, int]]:
    """Parse YAML text; return ``(data, positions)`` with the 1-based line of every key and item.

    Duplicate keys are errors (PyYAML silently keeps the last). Raises :class:`ConfigError`
    with the line number on invalid YAML and on the hostile input listed in the module doc.
    """
    positions: dict[tuple, int] = {}
    loader = None
    try:
        loader = _Loader(text)
        node = loader.get_single_node()
        if node is None:
            return None, positions
        positions[()] = node.start_mark.line + 1
        _check_size(node)
        data = _build(loader, node, (), positions, set(), _Budget())
    except yaml.YAMLError as e:
        raise ConfigError([_yaml_problem(e)], source) from None
    except ConfigError as e:
        raise ConfigError(e.problems, source) from None
    except RecursionError:
        msg = f"invalid YAML: nested too deeply (more than {MAX_DEPTH} levels)"
        raise ConfigError([Problem((), msg)], source) from None
    finally:
        if loader is not None:
            loader.dispose()
    return data, positions


def _check_size(root) -> None:
    """Refuse a document whose alias-expanded size exceeds :data:`MAX_NODES`, before building it:
    the expanded size of every distinct node is counted once (memoised), so this is linear in the
    size of the file, whatever the aliases multiply it to."""
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(node) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in active:  # a recursive alias: reported with its path by _build
            return 1
        active.add(key)
        n = 1
        if isinstance(node, (yaml.MappingNode, yaml.SequenceNode)):
            for item in node.value:
                for sub in item if isinstance(item, tuple) else (item,):
                    n += size(sub)
                    if n > MAX_NODES:
                        break
        active.discard(key)
        sizes[key] = n
        return n

    if size(root) > MAX_NODES:
        raise ConfigError(
            [
                Problem(
                    (),
                    f"the document expands to more than {MAX_NODES} values (through YAML aliases "
                    "*name); a study file needs a few hundred: refusing to expand it",
                    root.start_mark.line + 1,
                )
            ]
        )


def _scalar(loader, node, loc):
    """A plain scalar; a value its tag cannot convert (``!!int abc``) is a problem at its line."""
    try:
        return loader.construct_object(node, deep=True)
    except (ValueError, TypeError, OverflowError) as e:
        line = node.start_mark.line + 1
        msg = f"invalid YAML: cannot read {node.value[:40]!r} as {node.tag.rsplit(':', 1)[-1]}"
        raise ConfigError([Problem(loc, f"{msg} ({e})", line)]) from None


def _check_node(node, loc, stack) -> None:
    line = node.start_mark.line + 1
    if id(node) in stack:
        raise ConfigError([Problem(loc, "recursive YAML alias", line)])
    if len(stack) >= MAX_DEPTH:
        raise ConfigError(
            [Problem(loc, f"invalid YAML: nested too deeply (more than {MAX_DEPTH} levels)", line)]
        )
    if node.tag not in _PLAIN_TAGS:
        tag = node.tag.replace("tag:yaml.org,2002:", "!!")
        raise ConfigError(
            [
                Problem(
                    loc,
                    f"unsupported YAML tag {tag}: expected plain data (a mapping, list, string, "
                    "number, boolean or null)",
                    line,
                )
            ]
        )


def _build(loader, node, loc, positions, stack, budget):
    _check_node(node, loc, stack)
    budget.take(loc, node)
    if isinstance(node, yaml.MappingNode):
        seen = {}
        for key_node, _ in node.value:
            if isinstance(key_node, yaml.ScalarNode) and key_node.tag != _MERGE:
                key = _scalar(loader, key_node, loc)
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
            if not isinstance(key_node, yaml.ScalarNode):
                raise ConfigError(
                    [Problem(loc, "mapping keys must be scalars", key_node.start_mark.line + 1)]
                )
            _check_node(key_node, loc, stack)
            key = _scalar(loader, key_node, loc)
            positions[loc + (key,)] = key_node.start_mark.line + 1
            out[key] = _build(loader, value_node, loc + (key,), positions, stack, budget)
        return out
    if isinstance(node, yaml.SequenceNode):
        stack = stack | {id(node)}
        out = []
        for i, item in enumerate(node.value):
            positions[loc + (i,)] = item.start_mark.line + 1
            out.append(_build(loader, item, loc + (i,), positions, stack, budget))
        return out
    return _scalar(loader, node, loc)
