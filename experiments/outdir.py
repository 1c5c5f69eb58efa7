"""Output folders of the ``npgmv`` commands: created, checked writable, refused when not empty
unless ``--resume`` (same configuration, ``execution`` excepted) or ``--force`` (only a folder
holding an ``npgmv`` result); the resolved configuration written first. The rules are in the
module docstring of :mod:`experiments.cli`.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from experiments.config import StudyConfig

PROG = "npgmv"

__all__ = ["CLIError", "result_markers", "out_dir", "why", "write_config"]

_MARKERS = {"bench": ("bench_partial.json", "bench.json")}
_DEFAULT_MARKERS = ("config.yaml",)


def result_markers(command: str | None) -> tuple[str, ...]:
    """The files that mark a folder as holding an ``npgmv <command>`` result."""
    return _MARKERS.get(command or "", _DEFAULT_MARKERS)


class CLIError(Exception):
    """An error reported as ``npgmv: error: <lines>`` with exit status ``code`` (no traceback)."""

    def __init__(self, lines: str | Sequence[str], code: int = 2):
        self.lines = [lines] if isinstance(lines, str) else list(lines)
        self.code = code
        super().__init__("\n".join(self.lines))


def _diff(a: Any, b: Any, loc: tuple = ()) -> list[str]:
    """Dotted paths where two plain data trees differ."""
    from experiments.config import format_path

    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in list(dict.fromkeys([*a, *b])):
            if k not in a or k not in b:
                out.append(format_path(loc + (k,)))
            else:
                out.extend(_diff(a[k], b[k], loc + (k,)))
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [
            p for i, (x, y) in enumerate(zip(a, b, strict=True)) for p in _diff(x, y, loc + (i,))
        ]
    return [] if a == b else [format_path(loc) or "<top>"]


def why(e: OSError) -> str:
    return e.strerror or str(e)


def _check_resume(path: Path, config: StudyConfig | None, command: str) -> None:
    """``--resume`` into ``path``: something to continue, with the same configuration."""
    from experiments.config import ConfigError, load_yaml, resolve
    from experiments.io import to_jsonable

    markers = result_markers(command)
    if not any((path / m).is_file() for m in markers):
        raise CLIError(f"--resume: nothing to continue in {path} (no {markers[0]})")
    if config is None:
        return
    saved = path / "config.yaml"
    try:
        old, _ = load_yaml(saved.read_text(encoding="utf-8"), saved)
    except (OSError, UnicodeDecodeError, ConfigError) as e:
        raise CLIError(f"--resume: cannot read {saved}: {e}") from None
    # `execution` (processes, devices, hosts) never changes results: a run may resume with
    # another process count
    diff = [
        d
        for d in _diff(to_jsonable(old, "string"), to_jsonable(resolve(config), "string"))
        if d != "execution" and not d.startswith("execution.")
    ]
    if diff:
        shown = ", ".join(diff[:10]) + (f" (and {len(diff) - 10} more)" if len(diff) > 10 else "")
        raise CLIError(
            f"--resume: the config differs from {saved} at: {shown} (continue with the same "
            "config and options, or use --force to start over)"
        )


def _is_within(inner: Path, outer: Path) -> bool:
    try:
        inner.relative_to(outer)
        return True
    except ValueError:
        return False


def _clear(path: Path, command: str, config_file: str | None) -> None:
    """``--force``: delete the previous results in ``path`` (an ``npgmv`` folder only)."""
    if path.is_symlink():
        raise CLIError(f"--force: {path} is a symbolic link; not clearing it")
    real = path.resolve()
    cwd = Path.cwd().resolve()
    if real == Path(real.anchor) or real == Path.home().resolve() or _is_within(cwd, real):
        raise CLIError(
            f"--force: refusing to clear {path} (the current folder, one above it, or the home "
            "folder)"
        )
    if config_file is not None and _is_within(Path(config_file).resolve(), real):
        raise CLIError(
            f"--force: {path} holds the config file {config_file} being run; not clearing it "
            "(copy the config elsewhere first)"
        )
    markers = result_markers(command)
    if not any((path / m).is_file() for m in markers):
        raise CLIError(
            f"--force: {path} does not look like an {PROG} {command} result (no {markers[0]}); "
            "not clearing it: delete it yourself or choose another folder"
        )
    # Move it aside first (atomic), so that an interruption never leaves a half-cleared folder
    # that could be mistaken for results; then delete the moved copy.
    aside = real.with_name(f".{real.name}.cleared-{os.getpid()}-{time.time_ns()}")
    try:
        real.rename(aside)
    except OSError as e:
        raise CLIError(f"--force: cannot clear {path}: {why(e)}") from None
    shutil.rmtree(aside, ignore_errors=True)
    if aside.exists():
        print(f"{PROG}: warning: could not delete all of {aside}", file=sys.stderr)


def _writable(path: Path, label: str) -> None:
    """Create ``path`` (and parents) and prove a file can be written there."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=path, prefix=".npgmv-write-test-")
        try:
            os.write(fd, b"ok")
        finally:
            os.close(fd)
            os.unlink(probe)
    except OSError as e:
        raise CLIError(f"{label} {path}: cannot write there ({why(e)})") from None


def out_dir(
    out: str | None,
    config: StudyConfig | None,
    *,
    command: str,
    resume: bool = False,
    force: bool = False,
    config_file: str | None = None,
    name: str = "run",
) -> Path:
    """The output folder, created, checked writable, and empty unless resumed (see module doc)."""
    from experiments.io import make_run_dir

    if resume and force:
        raise CLIError("--resume and --force exclude each other")
    if out is None:
        if resume:
            raise CLIError("--resume needs --out DIR, the folder of the run to continue")
        try:
            path = make_run_dir("runs", name)
        except OSError as e:
            raise CLIError(f"cannot create a run folder under runs/: {why(e)}") from None
        _writable(path, "run folder")
        return path
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise CLIError(f"--out {out}: exists and is not a folder")
    try:
        entries = sorted(p.name for p in path.iterdir()) if path.is_dir() else []
    except OSError as e:
        raise CLIError(f"--out {out}: cannot read the folder ({why(e)})") from None
    if resume:
        _check_resume(path, config, command)
    elif entries and force:
        _clear(path, command, config_file)
    elif entries:
        shown = ", ".join(entries[:4]) + (", ..." if len(entries) > 4 else "")
        raise CLIError(
            f"--out {out} is not empty ({shown}): pass --resume to continue the run there, "
            "--force to delete it and start over, or choose another folder"
        )
    _writable(path, "--out")
    return path


def write_config(out: Path, config: StudyConfig) -> None:
    from experiments.config import resolve
    from experiments.io import write_yaml

    try:
        write_yaml(out / "config.yaml", resolve(config))
    except OSError as e:
        raise CLIError(f"cannot write {out / 'config.yaml'}: {why(e)}") from None
