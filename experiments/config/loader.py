"""YAML reading: line positions of every key and item, duplicate keys refused.

:func:`load_yaml` returns the plain data and a map from field path to 1-based line, so that
every config problem can be reported as ``file:line: path: message``.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError, Problem

__all__ = ["load_yaml"]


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
