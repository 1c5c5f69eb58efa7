"""The ``npgmv`` command line.

::

    npgmv run   CONFIG [--out DIR] [--resume | --force] [--samples S] [--seed N]
                [--processes auto|N] [--set P=V ...]
    npgmv tune  CONFIG [--out DIR] [--resume | --force] [--processes auto|N] [--set P=V ...]
    npgmv sweep CONFIG [--out DIR] [--resume | --force] [--processes auto|N] [--set P=V ...]
    npgmv bench [--out DIR] [--resume | --force] [--quick]
    npgmv check CONFIG [--kind auto|run|tune|sweep] [--set PATH=VALUE ...]

Every command reads and validates its configuration first, before anything is imported from the
numerical layers or compiled; overrides (``--samples``, ``--seed``, ``--set``) go through
:func:`experiments.config.apply_overrides`, so they are validated too. A user mistake (a bad
file or override, a missing file, invalid YAML, an unusable output folder, a run too big for this
machine) prints ``npgmv: error: ...`` (one line per problem, with the file and line where known)
to stderr and exits with status 2, without a traceback.

Output folder (``--out DIR``; default a fresh ``runs/<name>-<timestamp>/``): created and checked
for writability before anything is compiled. A folder that is not empty is refused unless

- ``--resume``: continue the work found there (``run`` from its finished Monte-Carlo chunks,
  ``tune``/``sweep`` from their checkpoints, ``bench`` from its finished sections); refused when
  the configuration differs from ``DIR/config.yaml``;
- ``--force``: delete what is there and start over; only a folder that holds an ``npgmv`` result
  (``config.yaml``, or ``bench_partial.json``/``bench.json`` for ``bench``), never one holding the
  config file being run, the current folder, one of its parents or the home folder; the folder
  is first renamed aside (atomically), then deleted.

Then the resolved configuration (defaults filled) is written to ``DIR/config.yaml`` and the work
is dispatched by a lazy import to ``experiments.run.run_study``, ``experiments.tune.run_tune``,
``experiments.sweep.run_sweep`` or ``benchmarks.run.main``; a missing module exits with status 1.
``run`` first estimates the memory the samples need (:func:`experiments.execution.estimate_run`)
and refuses what cannot fit; a long run says its measured time left once chunks are running.

Local processes (``run``, ``tune`` and ``sweep``; ``execution.processes``, ``--processes
auto|N``): with ``P > 1`` this process becomes process 0 of ``P`` joined by ``jax.distributed`` on
localhost (or only waits for ``P`` worker processes, where JAX already runs in it), each pinned to
its own core, the samples split between them (:mod:`experiments.launch`); a resume may use another
process count (``execution`` is left out of the ``--resume`` comparison). Compilation: XLA's
faster-compiling flag, and but for ``bench`` JAX's persistent cache (``experiments.execution``).

Interruption: SIGINT (Ctrl-C) and SIGTERM stop the work at once; everything finished is already
on disk (every result file, chunk and checkpoint is written atomically), the command to continue
is printed, and the exit status is 130 (SIGINT) or 143 (SIGTERM). A second signal while it stops
ends the process at once. An inherited "ignore SIGINT" (a background job of a script) is kept:
send SIGTERM. The handling is :mod:`experiments.signals` (why an interrupt is re-raised, and never
raised inside an ``import``).

Why the process ends with ``os._exit`` after an interruption (when run as the program): the
interrupt can land while XLA compiles on one of its worker threads; normal interpreter shutdown
then destroys the XLA client (``PjRtClient``, its devices and thread pool) while that thread still
runs, and the thread's next use of a destroyed device (``SingleDeviceSharding::Create``) jumps to
a null pointer: the exit status 139 (segfault) seen after "interrupted". Skipping the shutdown
(output flushed first; nothing else needs it) removes that race.
"""

from __future__ import annotations

import argparse
import importlib
import os
import shlex
import shutil
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from experiments.outdir import PROG, CLIError, out_dir, result_markers, why, write_config
from experiments.signals import Interrupted, SignalGuard, flush_std

if TYPE_CHECKING:
    from experiments.config import StudyConfig

# Nothing heavy is imported at module level, so that `python -m experiments.cli` installs its
# signal handlers (in main) before pydantic, NumPy and JAX are imported (several seconds here).


__all__ = ["CLIError", "Interrupted", "build_parser", "main"]

# ---------------------------------------------------------------------------------------------
# Helpers


class _Run:
    """What the command in progress has set up (for the resume hint after an interruption)."""

    def __init__(self) -> None:
        self.command: str | None = None
        self.out: Path | None = None


_RUN = _Run()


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
    from experiments.config import ConfigError, load_yaml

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
    from experiments.config import ConfigError, apply_overrides, load_config

    config = load_config(path, kind)
    if overrides:
        try:
            config = apply_overrides(config, overrides)
        except ConfigError as e:
            raise ConfigError(e.problems, "overrides") from None
    return config


def _precision(scale) -> None:
    from experiments.execution import start, use_precision

    if scale.delegated:  # the worker processes do the work (experiments.launch.ScaleOut)
        return
    start(scale.config.execution)  # devices / hosts first: before JAX starts its backends
    use_precision(scale.config.precision)


def _processes_override(text: str | None) -> dict[str, Any]:
    """``--processes auto|N`` as a config override (validated with the config)."""
    if text is None:
        return {}
    t = text.strip()
    return {"execution.processes": int(t) if t.lstrip("-").isdigit() else t}


def _rc(value: Any) -> int:
    return value if isinstance(value, int) and not isinstance(value, bool) else 0


def _started(command: str, out: Path) -> None:
    _RUN.command, _RUN.out = command, out


def _check_size(config: StudyConfig, out: Path, created: bool) -> None:
    """Refuse a run that cannot fit in this machine's memory or disk; warn when it is large."""
    from experiments.execution import (
        available_memory,
        estimate_run,
        fmt_bytes,
        resource_problems,
    )

    est = estimate_run(config)
    try:
        free = shutil.disk_usage(out).free
    except OSError:
        free = None
    errors, warnings = resource_problems(est, available_memory(), free)
    for w in warnings:
        print(f"{PROG}: warning: {w}", file=sys.stderr)
    if errors:
        if created:
            try:
                out.rmdir()  # ours and still empty
            except OSError:
                pass
        raise CLIError(errors)
    if est["samples"] > 1:
        work = est["samples"] * est["jobs"] * est["steps"]
        print(
            f"{PROG}: {est['samples']} samples x {est['jobs']} controller runs x "
            f"{est['steps']} steps ({work:.3g} sample-steps), about {fmt_bytes(est['total'])} "
            "of memory; the time left is said once chunks run",
            file=sys.stderr,
        )


# ---------------------------------------------------------------------------------------------
# Commands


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
    overrides.update(_processes_override(args.processes))
    overrides.update(_parse_sets(args.set))
    config = _load(args.config, "run", overrides)
    run_study = _entry("experiments.run", "run_study", "run")
    existed = args.out is not None and Path(args.out).exists()
    out = out_dir(
        args.out,
        config,
        command="run",
        resume=args.resume,
        force=args.force,
        config_file=args.config,
        name=config.name,
    )
    _started("run", out)
    _check_size(config, out, created=not existed and not args.resume)  # before workers start
    from experiments import launch

    scale = launch.ScaleOut("run", config, out, args.resume, launch.run_work(config))
    ok = False
    try:
        _precision(scale)
        write_config(out, config)
        print(f"{PROG}: run {config.name!r}: results in {out}", file=sys.stderr)
        kw = {"samples": config.scenario.samples, "seed": config.seed}
        kw.update({"resume": True} if args.resume else {})  # (as before: only when resuming)
        rc = scale.wait() if scale.delegated else _rc(run_study(scale.config, out, **kw))
        ok = True
        return rc
    finally:
        scale.close(ok)


def _cmd_study(args, command: str, module: str, attr: str) -> int:
    overrides = _processes_override(getattr(args, "processes", None))
    config = _load(args.config, command, {**overrides, **_parse_sets(args.set)})
    fn = _entry(module, attr, command)
    out = out_dir(
        args.out,
        config,
        command=command,
        resume=args.resume,
        force=args.force,
        config_file=args.config,
        name=config.name,
    )
    _started(command, out)
    from experiments import launch

    work = launch.sweep_work if command == "sweep" else launch.tune_work
    scale = launch.ScaleOut(command, config, out, args.resume, work(config))
    ok = False
    try:
        _precision(scale)
        write_config(out, config)
        print(f"{PROG}: {command} {config.name!r}: results in {out}", file=sys.stderr)
        rc = scale.wait() if scale.delegated else _rc(fn(scale.config, out, args.resume))
        ok = True
        return rc
    finally:
        scale.close(ok)


def _cmd_tune(args) -> int:
    return _cmd_study(args, "tune", "experiments.tune", "run_tune")


def _cmd_sweep(args) -> int:
    return _cmd_study(args, "sweep", "experiments.sweep", "run_sweep")


def _cmd_bench(args) -> int:
    bench = _entry("benchmarks.run", "main", "bench")
    out = out_dir(
        args.out, None, command="bench", resume=args.resume, force=args.force, name="bench"
    )
    _started("bench", out)
    print(f"{PROG}: bench: results in {out}", file=sys.stderr)
    return _rc(bench(out, args.quick, args.resume))


def _cmd_check(args) -> int:
    import yaml

    from experiments.config import resolve
    from experiments.io import to_jsonable

    config = _load(args.config, args.kind, _parse_sets(args.set))
    text = yaml.safe_dump(
        to_jsonable(resolve(config), "keep"), sort_keys=False, default_flow_style=None
    )
    sys.stdout.write(f"# {args.config}: valid {config.kind} config (defaults filled)\n{text}")
    return 0


def _cmd_plants(args) -> int:
    """List the registered plants (``plant.kind``) with their parameters."""
    from npgmv_jax.plants import get_plant, plant_names

    for name in plant_names():
        spec = get_plant(name)
        print(f"{name}: {spec.description or '(no description)'}")
        for field, info in spec.params.model_fields.items():
            default = "required" if info.is_required() else f"default {info.default!r}"
            desc = f" - {info.description}" if info.description else ""
            print(f"    {field} ({default}){desc}")
    print(
        "\nany other plant: plant: {kind: python, factory: 'module:function' | 'file.py:function'}"
    )
    return 0


def _write_or_print(text: str, out: str | None) -> int:
    if out is None:
        sys.stdout.write(text)
        return 0
    from experiments.io import write_text

    write_text(Path(out), text)
    print(f"wrote {out}")
    return 0


def _cmd_schema(args) -> int:
    from experiments.config.docs import schema_markdown

    return _write_or_print(schema_markdown(), args.out)


def _cmd_api(args) -> int:
    from experiments.apidoc import api_markdown

    return _write_or_print(api_markdown(), args.out)


class _Parser(argparse.ArgumentParser):
    """An argument parser whose epilog may be computed when help is printed (``epilog_fn``), so
    that ``npgmv run --help`` lists the registered plants without importing them otherwise."""

    epilog_fn = None

    def format_help(self) -> str:
        if self.epilog_fn is not None:
            self.epilog = self.epilog_fn()
        return super().format_help()


def _plants_epilog() -> str:
    from npgmv_jax.plants import plant_names

    return (
        f"plants (plant.kind): {', '.join(plant_names())}, or python (your own factory); "
        "`npgmv plants` lists their parameters"
    )


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("npgmv-jax")
    except PackageNotFoundError:
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``npgmv`` (subcommands run, tune, sweep, bench, check, plants,
    schema, api)."""
    parser = _Parser(prog=PROG, description="NPGMV predictive control studies (JAX).")
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = parser.add_subparsers(
        dest="command", required=True, metavar="COMMAND", parser_class=_Parser
    )

    def out_options(p, default: str):
        p.add_argument("--out", metavar="DIR", help=f"output folder (default: {default})")
        g = p.add_mutually_exclusive_group()
        g.add_argument(
            "--resume", action="store_true", help="continue the unfinished work in --out DIR"
        )
        g.add_argument(
            "--force", action="store_true", help="delete the results in --out DIR, start over"
        )

    def processes_option(p):
        p.add_argument(
            "--processes",
            metavar="auto|N",
            help="local processes, one pinned core each, the samples split between them "
            "(execution.processes; default auto)",
        )

    def common(p):
        p.add_argument("config", metavar="CONFIG", help="YAML study file")
        out_options(p, "runs/<name>-<timestamp>")
        p.add_argument(
            "--set",
            action="append",
            metavar="PATH=VALUE",
            help="override a field, e.g. controllers.npgmv.horizon=20 (repeatable)",
        )

    p = sub.add_parser("run", help="simulate the controllers on the scenario (Table 1, Figs 6-7)")
    p.epilog_fn = _plants_epilog
    common(p)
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
    processes_option(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("tune", help="robust weight search and gradient refinement")
    common(p)
    processes_option(p)
    p.set_defaults(func=_cmd_tune)

    p = sub.add_parser("sweep", help="re-run a study over a grid of field values")
    common(p)
    processes_option(p)
    p.set_defaults(func=_cmd_sweep)

    p = sub.add_parser("bench", help="timing benchmarks")
    out_options(p, "runs/bench-<timestamp>")
    p.add_argument("--quick", action="store_true", help="small sizes, for a smoke test")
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

    p = sub.add_parser("plants", help="list the registered plants (plant.kind) and their params")
    p.set_defaults(func=_cmd_plants)
    for name, what, func in (
        ("schema", "the YAML config reference (docs/config.md)", _cmd_schema),
        ("api", "the Python API reference (docs/api.md)", _cmd_api),
    ):
        p = sub.add_parser(name, help=f"print {what}")
        p.add_argument("--out", metavar="FILE", help="write it to FILE instead of stdout")
        p.set_defaults(func=func)
    return parser


def _resume_hint(argv: Sequence[str]) -> str:
    """The command line that continues the interrupted one (``--out DIR --resume``)."""
    words, skip = [], False
    for w in argv:
        if skip:
            skip = False
        elif w == "--out":
            skip = True
        elif w.startswith("--out=") or w in ("--force", "--resume"):
            continue
        else:
            words.append(w)
    return shlex.join([PROG, *words, "--out", str(_RUN.out), "--resume"])


def _interrupted(signum: int, argv: Sequence[str]) -> list[str]:
    name = signal.Signals(signum).name
    if _RUN.out is None:
        return [f"interrupted ({name}) before any work started; nothing was written"]
    try:
        kept = sum(
            1
            for p in _RUN.out.rglob("*")
            if p.is_file() and p.name != "config.yaml" and not p.name.startswith(".")
        )
    except OSError:
        kept = 0
    markers = result_markers(_RUN.command)
    if not any((_RUN.out / m).is_file() for m in markers):
        return [
            f"interrupted ({name}) before any result was written to {_RUN.out}",
            f"start again with: {shlex.join([PROG, *argv])}",
        ]
    what = (
        f"the finished work is kept in {_RUN.out} ({kept} result file(s), each written whole)"
        if kept
        else f"no result was finished yet in {_RUN.out}"
    )
    return [f"interrupted ({name}): {what}", f"continue with: {_resume_hint(argv)}"]


def _report(lines: Sequence[str]) -> None:
    for line in lines:
        print(f"{PROG}: error: {line}", file=sys.stderr)


def _dispatch(args) -> tuple[int | None, int]:
    """Run the command; ``(its return value, 0)`` or ``(None, exit code)`` after a reported
    user-facing error."""
    from experiments.config import ConfigError

    if args.func in (_cmd_run, _cmd_tune, _cmd_sweep, _cmd_bench):
        from experiments.execution import use_compilation_cache, use_fast_compile

        use_fast_compile()  # before JAX starts: XLA reads its flags once
        if args.func is not _cmd_bench:  # the bench measures compiles: its own cache only
            use_compilation_cache()
    try:
        return args.func(args), 0
    except ConfigError as e:
        _report(e.lines())
        return None, 2
    except CLIError as e:
        _report(e.lines)
        return None, e.code
    except MemoryError:
        _report(["out of memory (use fewer --samples or a smaller mc_chunk)"])
        return None, 1
    except OSError as e:
        if e.filename is None:
            raise
        _report([f"{e.filename}: {why(e)}"])
        return None, 1


def main(argv: Sequence[str] | None = None, *, hard_exit: bool | None = None) -> int:
    """Run ``npgmv`` with ``argv`` (default ``sys.argv[1:]``); return 0 on success.

    Errors raise ``SystemExit``: 2 for usage, configuration and output-folder errors (messages on
    stderr, no traceback), 1 when the module a command dispatches to is missing or a file cannot
    be written, 130 on SIGINT and 143 on SIGTERM. ``hard_exit`` (default: when ``argv`` is None,
    i.e. run as the program) ends an interrupted process with ``os._exit`` (see the module doc).

    Any exception raised once a signal has arrived is taken as its consequence (an interrupt
    inside an extension module's import, for one, surfaces as an ``ImportError``).
    """
    hard = argv is None if hard_exit is None else hard_exit
    argv = list(sys.argv[1:] if argv is None else argv)
    _RUN.__init__()
    signals = SignalGuard()
    signals.install()
    try:
        args = build_parser().parse_args(argv)
        value, code = _dispatch(args)
        if signals.signum is not None:  # an error reported after (because of) a signal
            raise Interrupted(signals.signum)
        if code == 0:
            return value
    except (Exception, KeyboardInterrupt) as e:
        if isinstance(e, Interrupted):
            signum = e.signum
        elif signals.signum is not None:
            signum = signals.signum
        elif isinstance(e, KeyboardInterrupt):  # before the handlers were installed
            signum = signal.SIGINT
        else:
            raise
        signals.handled()
        _report(_interrupted(signum, argv))
        code = 128 + signum
        if hard:
            flush_std()
            os._exit(code)
    finally:
        signals.restore()
    raise SystemExit(code)


if __name__ == "__main__":
    sys.exit(main())
