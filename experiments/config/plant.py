"""``plant.kind`` and ``plant.factory`` -> the registered :class:`~npgmv_jax.plants.PlantSpec`.

``kind`` names a registered plant (``npgmv_jax.plants.plant_names()``), or is ``python`` with
``factory: "package.module:function"`` (an importable module) or ``factory: "path/to/file.py:function"``
(a file, relative to the config file's folder, else to the working directory). The function is
called with no arguments and must return a ``PlantSpec``; it is registered under its name, so a
run, a tune and a sweep of the same config see the same plant.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from pathlib import Path

from npgmv_jax.plants import PlantSpec, get_plant, plant_names, register_plant

__all__ = ["PlantLookupError", "build_plant", "resolve_spec"]

_FACTORIES: dict[str, PlantSpec] = {}
_BUILT: dict[str, object] = {}


def build_plant(spec: PlantSpec, params: dict):
    """``spec.build`` of validated ``params`` (cached by their content and JAX's precision:
    building is pure, but operating points computed with jnp follow the active precision)."""
    import json

    import jax

    x64 = bool(jax.config.jax_enable_x64)
    key = json.dumps([id(spec), spec.name, params, x64], sort_keys=True, default=str)
    if key not in _BUILT:
        _BUILT[key] = spec.build(spec.params.model_validate(params))
    return _BUILT[key]


class PlantLookupError(ValueError):
    """A plant that cannot be found: ``field`` (``kind`` or ``factory``) and ``message``."""

    def __init__(self, field: str, message: str):
        self.field = field
        self.message = message
        super().__init__(f"plant.{field}: {message}")


def _is_file_ref(ref: str) -> bool:
    return ref.endswith(".py") or "/" in ref or "\\" in ref


def _file_of(ref: str, base_dir: Path | None) -> Path:
    candidates = [Path(ref)] if Path(ref).is_absolute() else []
    if not candidates:
        candidates = [d / ref for d in (base_dir, Path.cwd()) if d is not None]
    path = next((c for c in candidates if c.is_file()), None)
    if path is None:
        tried = ", ".join(str(c) for c in candidates)
        raise PlantLookupError("factory", f"no such file {ref!r} (looked at {tried})")
    return path.resolve()


def _load_module(ref: str, base_dir: Path | None):
    if _is_file_ref(ref):
        path = _file_of(ref, base_dir)
        name = "npgmv_user_plant_" + str(abs(hash(str(path.resolve()))))
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except Exception as e:  # the user's file: report what it raised
            del sys.modules[name]
            raise PlantLookupError(
                "factory", f"importing {str(path)!r} raised {type(e).__name__}: {e}"
            ) from None
        return module
    extra = [str(d) for d in (base_dir, Path.cwd()) if d is not None and str(d) not in sys.path]
    sys.path[:0] = extra
    try:
        return importlib.import_module(ref)
    except ModuleNotFoundError as e:
        raise PlantLookupError(
            "factory",
            f"cannot import module {ref!r} ({e}); expected 'package.module:function' "
            "importable from the working directory, or 'path/to/file.py:function'",
        ) from None
    except Exception as e:
        raise PlantLookupError(
            "factory", f"importing {ref!r} raised {type(e).__name__}: {e}"
        ) from None
    finally:
        for d in extra:
            if d in sys.path:
                sys.path.remove(d)


def _from_factory(factory: str, base_dir: Path | None) -> PlantSpec:
    mod_ref, sep, fn_name = factory.rpartition(":")
    if not sep or not mod_ref or not fn_name.isidentifier():
        raise PlantLookupError(
            "factory", f"expected 'package.module:function' or 'file.py:function', got {factory!r}"
        )
    if _is_file_ref(mod_ref):
        path = _file_of(mod_ref, base_dir)
        key = f"{path}:{path.stat().st_mtime_ns}:{fn_name}"
    else:
        key = factory
    if key in _FACTORIES:
        return _FACTORIES[key]
    module = _load_module(mod_ref, base_dir)
    fn = getattr(module, fn_name, None)
    if fn is None or not callable(fn):
        raise PlantLookupError(
            "factory",
            f"module {mod_ref!r} has no function {fn_name!r}"
            + ("" if fn is None else f" (it is a {type(fn).__name__})"),
        )
    try:
        spec = fn()
    except Exception as e:
        raise PlantLookupError("factory", f"{factory} raised {type(e).__name__}: {e}") from None
    if not isinstance(spec, PlantSpec):
        raise PlantLookupError(
            "factory",
            f"{factory} must return an npgmv_jax.plants.PlantSpec, got {type(spec).__name__}",
        )
    register_plant(spec, replace=True)
    _FACTORIES[key] = spec
    return spec


def absolute_factory(factory: str, base_dir: Path | None) -> str:
    """``factory`` with a file reference made absolute (``path/plant.py:fn`` found against
    ``base_dir``, then the working directory), so that the config means the same file wherever
    it is validated again: the config written to a run's folder, a tune's ``best.yaml``, a local
    worker process, an override or a sweep point. A module reference is returned unchanged.
    Raises :class:`PlantLookupError` for a file that is not there."""
    mod_ref, sep, fn_name = factory.rpartition(":")
    if not sep or not _is_file_ref(mod_ref) or Path(mod_ref).is_absolute():
        return factory
    return f"{_file_of(mod_ref, base_dir)}:{fn_name}"


def resolve_spec(kind: str, factory: str | None, base_dir: Path | None = None) -> PlantSpec:
    """The :class:`PlantSpec` a config's ``plant`` block names (raises :class:`PlantLookupError`)."""
    if kind == "python":
        if not factory:
            raise PlantLookupError(
                "factory", "field required for kind: python ('package.module:function')"
            )
        return _from_factory(factory, base_dir)
    if factory is not None:
        raise PlantLookupError("factory", f"only used with kind: python, got kind {kind!r}")
    try:
        return get_plant(kind)
    except ValueError:
        names = ", ".join(repr(n) for n in [*plant_names(), "python"])
        raise PlantLookupError("kind", f"expected one of {names}, got {kind!r}") from None
