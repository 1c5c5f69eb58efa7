"""Result files: atomic writers (JSON, YAML, CSV, Markdown, text, bytes) and run folders.

Every writer builds the whole content in memory first, writes it to a temporary file in the target's
directory, flushes and fsyncs it, then renames it over the target with ``os.replace`` (atomic on
POSIX and Windows). A failure at any point leaves the previous file (if any) untouched and removes
the temporary file: a reader never sees a partial file.

JSON handles NumPy and JAX arrays and scalars, NamedTuples, dataclasses, pydantic models, paths and
non-finite floats. Strict JSON has no NaN/inf, so by default they are written as the strings
``"NaN"``, ``"Infinity"``, ``"-Infinity"`` (:func:`read_json` turns them back into floats);
``nonfinite="null"`` writes ``null`` and ``nonfinite="token"`` writes the non-standard ``NaN``
tokens that Python's ``json`` reads.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import datetime as _dt
import enum
import io
import json
import math
import os
import re
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "atomic_write",
    "make_run_dir",
    "markdown_table",
    "read_json",
    "to_jsonable",
    "write_bytes",
    "write_csv",
    "write_json",
    "write_markdown_table",
    "write_text",
    "write_yaml",
]

_NONFINITE = {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}


def _default_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _default_mode()


def atomic_write(path: str | Path, data: str | bytes, *, encoding: str = "utf-8") -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same directory + ``os.replace``).

    Creates the parent directory. Keeps an existing file's permissions. Returns the path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = data.encode(encoding) if isinstance(data, str) else bytes(data)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        try:
            mode = path.stat().st_mode & 0o7777
        except FileNotFoundError:
            mode = _FILE_MODE
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def write_text(path: str | Path, text: str) -> Path:
    """Write a text file atomically."""
    if not isinstance(text, str):
        raise TypeError(f"text: expected str, got {type(text).__name__}")
    return atomic_write(path, text)


def write_bytes(path: str | Path, data: bytes) -> Path:
    """Write a binary file atomically."""
    return atomic_write(path, data)


# ---------------------------------------------------------------------------------------------
# Conversion to plain data


def _float(x: float, nonfinite: str):
    if math.isfinite(x) or nonfinite == "keep" or nonfinite == "token":
        return x
    if nonfinite == "null":
        return None
    if nonfinite == "string":
        return "NaN" if math.isnan(x) else ("Infinity" if x > 0 else "-Infinity")
    raise ValueError(f"nonfinite: expected 'string', 'null', 'token' or 'keep', got {nonfinite!r}")


def to_jsonable(obj: Any, nonfinite: str = "string", _where: str = "") -> Any:
    """Convert ``obj`` to JSON-compatible plain data (dict, list, str, int, float, bool, None).

    Arrays (NumPy, JAX, anything with ``__array__``) become nested lists, NumPy scalars Python
    scalars, NamedTuples/dataclasses/pydantic models dicts, tuples and sets lists, paths strings,
    dates ISO strings, enums their value. Non-finite floats follow ``nonfinite`` (see the module
    doc; ``"keep"`` leaves them as floats, for YAML). Raises ``TypeError`` naming where an
    unsupported object was found.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return _float(float(obj), nonfinite)
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item(), nonfinite, _where)
    if isinstance(obj, Mapping):
        return {_key(k): to_jsonable(v, nonfinite, f"{_where}.{k}") for k, v in obj.items()}
    if hasattr(obj, "_asdict") and isinstance(obj, tuple):  # NamedTuple
        return to_jsonable(obj._asdict(), nonfinite, _where)
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v, nonfinite, f"{_where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, (set, frozenset)):
        items = list(obj)
        with contextlib.suppress(TypeError):
            items = sorted(items)
        return [to_jsonable(v, nonfinite, _where) for v in items]
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__"):
        arr = np.asarray(obj)
        if arr.dtype.kind == "c":
            raise TypeError(f"{_where or 'value'}: complex arrays are not supported")
        return to_jsonable(arr.tolist(), nonfinite, _where)
    if isinstance(obj, complex):
        raise TypeError(f"{_where or 'value'}: complex numbers are not supported")
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, (_dt.datetime, _dt.date, _dt.time)):
        return obj.isoformat()
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value, nonfinite, _where)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
        return to_jsonable(fields, nonfinite, _where)
    if hasattr(obj, "model_dump"):  # pydantic model
        return to_jsonable(obj.model_dump(by_alias=True), nonfinite, _where)
    raise TypeError(f"{_where or 'value'}: cannot serialise an object of type {type(obj).__name__}")


def _key(k: Any) -> str:
    if isinstance(k, str):
        return k
    if isinstance(k, np.generic):
        k = k.item()
    if isinstance(k, (int, float, bool)) or k is None:
        return json.dumps(k)
    if isinstance(k, enum.Enum):
        return str(k.value)
    raise TypeError(f"mapping key: expected str or a number, got {type(k).__name__}")


def write_json(
    path: str | Path, obj: Any, *, indent: int | None = 2, nonfinite: str = "string"
) -> Path:
    """Write ``obj`` as JSON atomically (see :func:`to_jsonable` for what is accepted)."""
    data = to_jsonable(obj, nonfinite)
    text = json.dumps(data, indent=indent, allow_nan=nonfinite == "token", ensure_ascii=False)
    return atomic_write(path, text + "\n")


def _restore(obj: Any) -> Any:
    if isinstance(obj, str) and obj in _NONFINITE:
        return _NONFINITE[obj]
    if isinstance(obj, list):
        return [_restore(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _restore(v) for k, v in obj.items()}
    return obj


def read_json(path: str | Path, *, restore_nonfinite: bool = True) -> Any:
    """Read JSON written by :func:`write_json`; ``"NaN"``/``"Infinity"`` strings become floats."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    return _restore(data) if restore_nonfinite else data


def write_yaml(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as YAML atomically: block style, leaf lists inline, inf as ``.inf``.

    Key order is preserved. Accepts what :func:`to_jsonable` accepts.
    """
    import yaml

    data = to_jsonable(obj, nonfinite="keep")
    text = yaml.safe_dump(
        data, sort_keys=False, default_flow_style=None, allow_unicode=True, width=100
    )
    return atomic_write(path, text)


# ---------------------------------------------------------------------------------------------
# Tables


def _cell(v: Any) -> Any:
    v = to_jsonable(v, nonfinite="keep")
    if isinstance(v, float):
        return (
            repr(v)
            if math.isfinite(v)
            else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
        )
    if isinstance(v, (list, dict)):
        return json.dumps(to_jsonable(v, nonfinite="string"))
    return "" if v is None else v


def _columns(rows: Sequence[Mapping], columns: Sequence[str] | None) -> list[str]:
    if columns is not None:
        return list(columns)
    out: dict[str, None] = {}
    for row in rows:
        for k in row:
            out.setdefault(str(k), None)
    return list(out)


def write_csv(
    path: str | Path, rows: Iterable[Mapping[str, Any]], columns: Sequence[str] | None = None
) -> Path:
    """Write rows (mappings column -> value) as CSV atomically.

    ``columns``: the column order (default: keys in order of first appearance); a row's missing
    keys give empty cells. Floats are written in full precision (``repr``), NaN/inf as
    ``nan``/``inf``/``-inf``, lists as JSON.
    """
    rows = [dict(r) for r in rows]
    cols = _columns(rows, columns)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(cols)
    for row in rows:
        writer.writerow([_cell(row.get(c)) for c in cols])
    return atomic_write(path, buf.getvalue())


def _md_cell(v: Any, floatfmt: str) -> str:
    v = to_jsonable(v, nonfinite="keep")
    if isinstance(v, bool) or v is None:
        text = "" if v is None else str(v).lower()
    elif isinstance(v, float):
        text = (
            format(v, floatfmt)
            if math.isfinite(v)
            else ("nan" if math.isnan(v) else ("inf" if v > 0 else "-inf"))
        )
    elif isinstance(v, (list, dict)):
        text = json.dumps(to_jsonable(v, nonfinite="string"))
    else:
        text = str(v)
    return text.replace("|", r"\|").replace("\n", " ")


def markdown_table(
    rows: Iterable[Mapping[str, Any]],
    columns: Sequence[str] | None = None,
    *,
    floatfmt: str = ".4g",
) -> str:
    """Render rows (mappings) as a GitHub Markdown table; numeric columns are right-aligned."""
    rows = [dict(r) for r in rows]
    cols = _columns(rows, columns)
    numeric = [
        bool(rows)
        and all(
            isinstance(r.get(c), (int, float, np.number)) and not isinstance(r.get(c), bool)
            for r in rows
            if r.get(c) is not None
        )
        for c in cols
    ]
    head = "| " + " | ".join(_md_cell(c, floatfmt) for c in cols) + " |"
    rule = "|" + "|".join("---:" if n else "---" for n in numeric) + "|"
    body = ["| " + " | ".join(_md_cell(r.get(c), floatfmt) for c in cols) + " |" for r in rows]
    return "\n".join([head, rule, *body]) + "\n"


def write_markdown_table(
    path: str | Path,
    rows: Iterable[Mapping[str, Any]],
    columns: Sequence[str] | None = None,
    *,
    title: str | None = None,
    note: str | None = None,
    floatfmt: str = ".4g",
) -> Path:
    """Write a Markdown file holding one table (optional ``# title`` above, ``note`` below)."""
    parts = []
    if title:
        parts.append(f"# {title}\n")
    parts.append(markdown_table(rows, columns, floatfmt=floatfmt))
    if note:
        parts.append(f"\n{note.rstrip()}\n")
    return atomic_write(path, "\n".join(parts))


# ---------------------------------------------------------------------------------------------
# Run folders


def _safe_name(name: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "-", str(name)).strip("-.")
    return safe or "run"


def make_run_dir(
    base: str | Path = "runs", name: str = "run", *, now: _dt.datetime | None = None
) -> Path:
    """Create and return a fresh folder ``base/<name>-<YYYYmmdd-HHMMSS>`` (never an existing one).

    If the folder exists (same second), ``-2``, ``-3``, ... are appended; creation is atomic
    (``mkdir`` without ``exist_ok``), so concurrent callers get different folders.
    """
    base = Path(base)
    base.mkdir(parents=True, exist_ok=True)
    stamp = (now or _dt.datetime.now()).strftime("%Y%m%d-%H%M%S")
    stem = f"{_safe_name(name)}-{stamp}"
    for i in range(1, 10_000):
        path = base / (stem if i == 1 else f"{stem}-{i}")
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise FileExistsError(f"make_run_dir: no free folder name for {stem!r} in {base}")
