"""The ``npgmv`` command line.

::

    npgmv run   CONFIG [--out DIR] [--samples S] [--seed N] [--set PATH=VALUE ...]
    npgmv tune  CONFIG [--out DIR] [--resume] [--set PATH=VALUE ...]
    npgmv sweep CONFIG [--out DIR] [--resume] [--set PATH=VALUE ...]
    npgmv bench [--out DIR] [--quick] [--resume]
    npgmv check CONFIG [--kind auto|run|tune|sweep] [--set PATH=VALUE ...]

Every command reads and validates its configuration first, before anything is imported from the
numerical layers or compiled; overrides (``--samples``, ``--seed``, ``--set``) go through
:func:`experiments.config.apply_overrides`, so they are validated too. A bad file, a bad override,
a missing file or invalid YAML prints ``npgmv: error: ...`` (one line per problem, with the file and
line) to stderr and exits with status 2, without a traceback. The resolved configuration (defaults
filled) is written to ``DIR/config.yaml``, then the work is dispatched by a lazy import to
``experiments.robot_arm.run_study``, ``experiments.tune.run_tune``, ``experiments.sweep.run_sweep`` or
``benchmarks.run.main``; if that module is missing the command exits with status 1.

Without ``--out``, results go to a fresh ``runs/<name>-<timestamp>/``. ``--resume`` continues a
tune/sweep in ``--out DIR`` and refuses to if the configuration differs from ``DIR/config.yaml``.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from experiments.config import (
    ConfigError,
    StudyConfig,
    apply_overrides,
    format_path,
    load_config,
    load_yaml,
    resolve,
)

PROG = "npgmv"

__all__ = ["main", "build_parser"]


class CLIError(Exception):
    """An error reported as ``npgmv: error: <lines>`` with exit status ``code`` (no traceback)."""

    def __init__(self, lines: str | Sequence[str], code: int = 2):
        self.lines = [lines] if isinstance(lines, str) else list(lines)
        self.code = code
        super().__init__("\n".join(self.lines))


def _entry(module: str, attr: str, command: str):
    """Import ``module.attr`` lazily; a missing module or function is a CLIError (status 1)."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name and (module == e.name or module.startswith(e.name + ".")):
            raise CLIError(
                f"`{PROG} {command}` needs {module}, which is not available ({e})", 1
            ) from None
        raise CLIError(f"importing {module} for `{PROG} {command}` failed: {e}", 1) from None
    fn = getattr(mod, attr, None)
    if not callable(fn):
        raise CLIError(
            f"`{PROG} {command}` needs {module}.{attr}(), which {module} does not define", 1
        )
    return fn


def _parse_sets(items: Sequence[str] | None) -> dict[str, Any]:
    """``["a.b=3", "c=[1, 2]"]`` -> ``{"a.b": 3, "c": [1, 2]}`` (values parsed as YAML)."""
    out: dict[str, Any] = {}
    for item in items or ():
        path, sep, text = item.partition("=")
        if not sep or not path.strip():
            raise CLIError(f"--set: expected PATH=VALUE, got {item!r}")
        try:
            value, _ = load_yaml(text)
        except ConfigError as e:
            raise CLIError([f"--set {path.strip()}: {line}" for line in e.lines()]) from None
        out[path.strip()] = value
    return out


def _load(path: str, kind: str, overrides: dict[str, Any]) -> StudyConfig:
    config = load_config(path, kind)
    if overrides:
        try:
            config = apply_overrides(config, overrides)
        except ConfigError as e:
            raise ConfigError(e.problems, "overrides") from None
    return config


def _diff(a: Any, b: Any, loc: tuple = ()) -> list[str]:
    """Dotted paths where two plain data trees differ."""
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


def _out_dir(
    out: str | None, config: StudyConfig, *, resume: bool = False, guard: bool = False
) -> Path:
    """The output folder: ``--out DIR`` (created), else a fresh ``runs/<name>-<timestamp>``."""
    from experiments.io import make_run_dir, to_jsonable

    if out is None:
        if resume:
            raise CLIError("--resume needs --out DIR, the folder of the run to continue")
        return make_run_dir("runs", config.name)
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise CLIError(f"--out {out}: exists and is not a folder")
    saved = path / "config.yaml"
    if resume:
        if not saved.is_file():
            raise CLIError(f"--resume: nothing to continue in {out} (no config.yaml)")
        try:
            old, _ = load_yaml(saved.read_text(encoding="utf-8"), saved)
        except (OSError, ConfigError) as e:
            raise CLIError(f"--resume: cannot read {saved}: {e}") from None
        diff = _diff(to_jsonable(old, "string"), to_jsonable(resolve(config), "string"))
        if diff:
            shown = ", ".join(diff[:10]) + (
                f" (and {len(diff) - 10} more)" if len(diff) > 10 else ""
            )
            raise CLIError(f"--resume: the config differs from {saved} at: {shown}")
    elif guard and saved.exists():
        raise CLIError(
            f"--out {out} already holds a run (config.yaml): pass --resume to continue it, "
            "or choose another folder"
        )
    path.mkdir(parents=True, exist_ok=True)
    return path


def _write_config(out: Path, config: StudyConfig) -> None:
    from experiments.io import write_yaml

    write_yaml(out / "config.yaml", resolve(config))


def _precision(config: StudyConfig) -> None:
    from experiments.execution import start, use_precision

    start(config.execution)  # devices / hosts first: before JAX starts its backends
    use_precision(config.precision)


def _rc(value: Any) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) else 0


def _cmd_run(args) -> int:
    overrides: dict[str, Any] = {}
    if args.samples is not None:
        overrides["scenario.samples"] = args.samples
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.shard:
        overrides["execution.shard"] = True
    if args.devices is not None:
        overrides["execution.host_devices"] = args.devices
    overrides.update(_parse_sets(args.set))
    config = _load(args.config, "run", overrides)
    run_study = _entry("experiments.run", "run_study", "run")
    out = _out_dir(args.out, config)
    _precision(config)
    _write_config(out, config)
    print(f"{PROG}: run {config.name!r}: results in {out}", file=sys.stderr)
    return _rc(run_study(config, out, samples=config.scenario.samples, seed=config.seed))


def _cmd_tune(args) -> int:
    config = _load(args.config, "tune", _parse_sets(args.set))
    run_tune = _entry("experiments.tune", "run_tune", "tune")
    out = _out_dir(args.out, config, resume=args.resume, guard=True)
    _precision(config)
    _write_config(out, config)
    print(f"{PROG}: tune {config.name!r}: results in {out}", file=sys.stderr)
    return _rc(run_tune(config, out, args.resume))


def _cmd_sweep(args) -> int:
    config = _load(args.config, "sweep", _parse_sets(args.set))
    run_sweep = _entry("experiments.sweep", "run_sweep", "sweep")
    out = _out_dir(args.out, config, resume=args.resume, guard=True)
    _precision(config)
    _write_config(out, config)
    print(f"{PROG}: sweep {config.name!r}: results in {out}", file=sys.stderr)
    return _rc(run_sweep(config, out, args.resume))


def _cmd_bench(args) -> int:
    from experiments.io import make_run_dir

    bench = _entry("benchmarks.run", "main", "bench")
    out = Path(args.out) if args.out else make_run_dir("runs", "bench")
    out.mkdir(parents=True, exist_ok=True)
    print(f"{PROG}: bench: results in {out}", file=sys.stderr)
    return _rc(bench(out, args.quick, args.resume))


def _cmd_check(args) -> int:
    import yaml

    from experiments.io import to_jsonable

    config = _load(args.config, args.kind, _parse_sets(args.set))
    text = yaml.safe_dump(
        to_jsonable(resolve(config), "keep"), sort_keys=False, default_flow_style=None
    )
    sys.stdout.write(f"# {args.config}: valid {config.kind} config (defaults filled)\n{text}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``npgmv`` (subcommands run, tune, sweep, bench, check)."""
    parser = argparse.ArgumentParser(
        prog=PROG, description="NPGMV predictive control studies (JAX)."
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def common(p, resume: bool):
        p.add_argument("config", metavar="CONFIG", help="YAML study file")
        p.add_argument(
            "--out", metavar="DIR", help="output folder (default: runs/<name>-<timestamp>)"
        )
        if resume:
            p.add_argument("--resume", action="store_true", help="continue the run in --out DIR")
        p.add_argument(
            "--set",
            action="append",
            metavar="PATH=VALUE",
            help="override a field, e.g. controllers.npgmv.horizon=20 (repeatable)",
        )

    p = sub.add_parser("run", help="simulate the controllers on the scenario (Table 1, Figs 6-7)")
    common(p, resume=False)
    p.add_argument(
        "--samples", type=int, metavar="S", help="Monte-Carlo samples (scenario.samples)"
    )
    p.add_argument("--seed", type=int, metavar="N", help="random seed (seed)")
    p.add_argument(
        "--shard",
        action="store_true",
        help="shard the Monte-Carlo samples over all JAX devices (execution.shard)",
    )
    p.add_argument(
        "--devices",
        type=int,
        metavar="N",
        help="CPU: split the host into N XLA devices (execution.host_devices)",
    )
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("tune", help="robust weight search and refinement (spec §10)")
    common(p, resume=True)
    p.set_defaults(func=_cmd_tune)

    p = sub.add_parser("sweep", help="re-run a study over a grid of field values")
    common(p, resume=True)
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("bench", help="timing benchmarks")
    p.add_argument("--out", metavar="DIR", help="output folder (default: runs/bench-<timestamp>)")
    p.add_argument("--quick", action="store_true", help="small sizes, for a smoke test")
    p.add_argument(
        "--resume", action="store_true", help="keep the sections already finished in --out DIR"
    )
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("check", help="validate a config and print it with defaults filled")
    p.add_argument("config", metavar="CONFIG", help="YAML study file")
    p.add_argument(
        "--kind",
        choices=("auto", "run", "tune", "sweep"),
        default="auto",
        help="schema to check against (default: the file's `kind`, else run)",
    )
    p.add_argument(
        "--set", action="append", metavar="PATH=VALUE", help="override a field (repeatable)"
    )
    p.set_defaults(func=_cmd_check)
    return parser


def _fail(lines: Sequence[str], code: int):
    for line in lines:
        print(f"{PROG}: error: {line}", file=sys.stderr)
    raise SystemExit(code)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``npgmv`` with ``argv`` (default ``sys.argv[1:]``); return 0 on success.

    Errors raise ``SystemExit``: 2 for usage and configuration errors (messages on stderr, no
    traceback), 1 when the module a command dispatches to is missing, 130 on Ctrl-C.
    """
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        _fail(e.lines(), 2)
    except CLIError as e:
        _fail(e.lines, e.code)
    except KeyboardInterrupt:
        _fail(["interrupted"], 130)
    return 1  # unreachable


if __name__ == "__main__":
    sys.exit(main())
