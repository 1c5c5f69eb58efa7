"""Study configuration: YAML -> frozen, validated pydantic models.

A configuration is loaded and validated *before* anything is built or compiled. Every problem in a
file is collected and reported together as a :class:`ConfigError` (a ``ValueError``), one line per
problem, naming the dotted field path, what was expected and what was got, e.g.::

    configs/bad.yaml:41: controllers.npgmv.horizon: expected int >= 0, got -3
    configs/bad.yaml:7: scenario.Ts: expected float > 0, got 'abc'
    configs/bad.yaml:44: controllers.npgmv.foo: unknown key (did you mean 'horizon'?)

Validation runs in two passes: the ``plant`` block first (its kind names a registered plant,
whose parameter model validates ``plant.params``), then the whole study with the plant's channel
names as the validation context, so that every per-channel field is checked against the plant's
number of inputs, outputs, measured outputs and disturbance inputs.

Modules: :mod:`.errors` (problems and messages), :mod:`.loader` (YAML with line numbers),
:mod:`.types` (value types), :mod:`.schema` (the study), :mod:`.studies` (tune and sweep),
:mod:`.plant` (plant lookup). The field reference ``docs/config.md`` is generated from the models
(:func:`experiments.config.docs.schema_markdown`).

API: :func:`load_config`, :func:`validate_config`, :func:`resolve`, :func:`apply_overrides`,
:func:`plant_of`, :func:`parse_path`, :func:`load_yaml`.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from .errors import ConfigError, Problem, format_path, parse_path, problems_from, show, with_lines
from .loader import load_yaml
from .plant import build_plant
from .schema import (
    Actuator,
    ControlWeight,
    FilterNoise,
    Limits,
    NPGMVConfig,
    OutputConfig,
    PIDConfig,
    PIDWeight,
    PlantConfig,
    RunConfig,
    Scenario,
    StudyConfig,
    TFWeight,
    Weights,
    base_dir_of,
    kind_message,
)
from .studies import (
    AXES,
    GridCandidates,
    ObjectiveConfig,
    RandomCandidates,
    RefineConfig,
    SearchConfig,
    SweepConfig,
    TuneConfig,
)
from .types import broadcast

__all__ = [
    "AXES",
    "Actuator",
    "ConfigError",
    "ControlWeight",
    "FilterNoise",
    "GridCandidates",
    "Limits",
    "NPGMVConfig",
    "ObjectiveConfig",
    "OutputConfig",
    "PIDConfig",
    "PIDWeight",
    "PlantConfig",
    "Problem",
    "RandomCandidates",
    "RefineConfig",
    "RunConfig",
    "Scenario",
    "SearchConfig",
    "StudyConfig",
    "SweepConfig",
    "TFWeight",
    "TuneConfig",
    "Weights",
    "apply_overrides",
    "apply_overrides_data",
    "broadcast",
    "format_path",
    "load_config",
    "load_yaml",
    "parse_path",
    "plant_of",
    "variant_configs",
    "resolve",
    "validate_config",
]

_CLASSES: dict[str, type[StudyConfig]] = {
    "run": RunConfig,
    "tune": TuneConfig,
    "sweep": SweepConfig,
}


def _build_plant(pc: PlantConfig):
    """The :class:`~npgmv_jax.plants.Plant` of a validated plant block (cached by its content)."""
    return build_plant(pc.spec, dict(pc.params))


def plant_of(config: StudyConfig):
    """The built plant of a validated config."""
    return _build_plant(config.plant)


def variant_configs(config: StudyConfig) -> dict[str | None, StudyConfig]:
    """``{variant: config with its overrides}``, or ``{None: config}`` without variants."""
    if not config.variants:
        return {None: config}
    base = resolve(config)
    base["variants"] = {}
    cls = type(config)
    return {v: apply_overrides_data(cls, base, over) for v, over in config.variants.items()}


def _variant_problems(config, info) -> list[tuple[str, str]]:
    """Each variant's overrides must give a valid study (checked like a sweep point)."""
    if not config.variants:
        return []
    problems = []
    base = resolve(config)
    base["variants"] = {}
    for name, over in config.variants.items():
        for path in over:
            head = parse_path(path)[:1] if isinstance(path, str) else ()
            if head in (("variants",), ("kind",)):
                problems.append((f"variants.{name}", f"cannot override {path!r} in a variant"))
        try:
            apply_overrides_data(type(config), base, over)
        except ConfigError as e:
            problems.extend((f"variants.{name}", str(p)) for p in e.problems)
    return problems


def _context(data: Mapping, base_dir: Path | None) -> dict:
    """Validation context from the plant block alone (empty if the block is itself invalid)."""
    ctx: dict[str, Any] = {"base_dir": base_dir}
    plant_data = data.get("plant", {})
    if not isinstance(plant_data, Mapping):
        return ctx
    try:
        pc = PlantConfig.model_validate(dict(plant_data), context=ctx)
        plant = _build_plant(pc)
    except (ValidationError, ValueError):
        return ctx  # its problems are reported by the full validation
    ctx["channels"] = {
        "inputs": tuple(c.name for c in plant.inputs),
        "outputs": tuple(c.name for c in plant.outputs),
        "measured": tuple(c.name for c in plant.measured),
        "disturbances": tuple(c.name for c in plant.disturbances) or ("w",),
    }
    ctx["discretisations"] = plant.discretisations
    return ctx


def _validate(cls: type[StudyConfig], data: Mapping, context: dict | None) -> StudyConfig:
    ctx = context if context is not None else _context(data, None)
    try:
        return cls.model_validate(dict(data), context=ctx)
    except ValidationError as e:
        raise ConfigError(problems_from(e, cls)) from None
    except ValueError as e:  # a plant's build raised: report it at the plant block
        raise ConfigError([Problem(("plant",), f"the plant could not be built: {e}")]) from None


def validate_config(
    data: Any,
    kind: str = "run",
    *,
    source: str | Path | None = None,
    positions: Mapping[tuple, int] | None = None,
) -> StudyConfig:
    """Validate plain data (a mapping) into a ``RunConfig``, ``TuneConfig`` or ``SweepConfig``.

    ``kind``: ``"run"``, ``"tune"``, ``"sweep"``, or ``"auto"`` (the data's ``kind`` key, default
    run). Relative paths in the config (a plant factory file) are resolved against the folder of
    ``source``. Raises :class:`ConfigError` listing every problem.
    """
    if not isinstance(data, Mapping):
        line = 1 if positions else None
        msg = f"expected a mapping of settings at the top level, got {show(data)}"
        raise ConfigError([Problem((), msg, line)], source)
    if kind == "auto":
        kind = data.get("kind", "run") if data.get("kind") in _CLASSES else "run"
    if kind not in _CLASSES:
        raise ValueError(f"kind: expected one of {', '.join(_CLASSES)}, got {kind!r}")
    given = data.get("kind")
    if isinstance(given, str) and given in _CLASSES and given != kind:
        # another command's config: its other fields would only add "unknown key" noise
        problem = Problem(("kind",), kind_message(kind, given))
        raise ConfigError(with_lines([problem], positions), source)
    ctx = _context(data, base_dir_of(source))
    try:
        return _validate(_CLASSES[kind], data, ctx)
    except ConfigError as e:
        raise ConfigError(with_lines(list(e.problems), positions), source) from None


def load_config(path: str | Path, kind: str = "run") -> StudyConfig:
    """Read and validate a YAML study file (nothing is built or compiled).

    Raises :class:`ConfigError` for a missing/unreadable file, invalid YAML (with its line) or any
    schema problem (each with its dotted path and line).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(["no such file"], path) from None
    except IsADirectoryError:
        raise ConfigError(["expected a YAML file, got a folder"], path) from None
    except OSError as e:
        raise ConfigError([f"cannot read the file: {e.strerror or e}"], path) from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(
            [f"expected a UTF-8 text file, got undecodable bytes at offset {e.start}"], path
        ) from None
    data, positions = load_yaml(text, path)
    return validate_config(data, kind, source=path, positions=positions)


def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def resolve(config: StudyConfig) -> dict:
    """The config as plain data (dicts, lists, floats; defaults filled, keys as in YAML).

    ``validate_config(resolve(c), c.kind) == c``; infinite limits stay floats (YAML ``.inf``).
    """
    return _plain(config.model_dump(by_alias=True, mode="python"))


def _set_path(data: dict, loc: tuple, value: Any) -> None:
    cur = data
    for i, key in enumerate(loc):
        last = i == len(loc) - 1
        here = format_path(loc[:i]) or "<top>"
        if isinstance(cur, dict) and isinstance(key, int):
            msg = f"cannot index it with [{key}]: it is a mapping of settings, not a list"
            raise ConfigError([Problem(loc[:i], msg)])
        if isinstance(cur, dict):
            if last:
                cur[key] = value
            else:
                if cur.get(key) is None:
                    cur[key] = {}
                cur = cur[key]
        elif isinstance(cur, list):
            if not isinstance(key, int) or not -len(cur) <= key < len(cur):
                msg = f"index out of range (the list at {here} has {len(cur)} entries)"
                raise ConfigError([Problem(loc[: i + 1], msg)])
            if last:
                cur[key] = value
            else:
                if cur[key] is None:
                    cur[key] = {}
                cur = cur[key]
        else:
            msg = f"cannot set {format_path(loc[i:])!r} inside {show(cur)}"
            raise ConfigError([Problem(loc[:i], msg)])


def apply_overrides_data(
    cls: type[StudyConfig], data: Mapping, overrides: Mapping[str, Any], context: dict | None = None
) -> StudyConfig:
    """Apply ``{dotted path: value}`` to plain config data and validate it as ``cls``."""
    new = copy.deepcopy(dict(data))
    problems = []
    for path, value in overrides.items():
        try:
            _set_path(new, parse_path(path), _plain(value))
        except ValueError as e:  # ConfigError or a malformed path
            problems.extend(e.problems if isinstance(e, ConfigError) else [Problem((), str(e))])
    if problems:
        raise ConfigError(problems)
    ctx = None
    if context is not None and not any(str(p).startswith("plant") for p in overrides):
        ctx = context
    return _validate(
        cls, new, ctx if ctx is not None else _context(new, (context or {}).get("base_dir"))
    )


def apply_overrides(config: StudyConfig, overrides: Mapping[str, Any]) -> StudyConfig:
    """Return a new validated config with ``{dotted path: value}`` overrides applied.

    ``apply_overrides(c, {"controllers.npgmv.horizon": 20})``; a path may index lists
    (``weights.error[1].kp``). The original is unchanged. Raises :class:`ConfigError`.
    """
    return apply_overrides_data(type(config), resolve(config), overrides)
