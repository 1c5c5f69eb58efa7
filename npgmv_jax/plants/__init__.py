"""Plants: the plant description and registry (:mod:`.base`) and the built-in plants.

Built-in registry entries (``plant.kind`` in a config):

- ``two_link_arm``: the paper's §8 two-link robot arm (:mod:`.arm`);
- ``lagged_pendulum``: an inverted pendulum behind a nonlinear actuator with memory and a
  transport delay (:mod:`.examples`);
- ``lti``: a linear plant given by its matrices (:mod:`.lti`);
- ``quadruple_tank``: Johansson's quadruple-tank process (:mod:`.quadruple_tank`).

A user plant is one :class:`PlantSpec` and one :func:`register_plant` call (or, from a YAML
config, ``plant: {kind: python, factory: "package.module:function"}``).
"""

from .base import Channel, ControllerModel, Plant, PlantSpec, get_plant, plant_names, register_plant

_BUILTINS = ("arm", "examples", "lti", "quadruple_tank")
_registered = False


def _register_builtins() -> None:
    """Import the built-in plant modules once; each registers its spec at import."""
    global _registered
    if _registered:
        return
    _registered = True
    import importlib

    for mod in _BUILTINS:
        try:
            importlib.import_module(f"{__name__}.{mod}")
        except ModuleNotFoundError as e:  # a built-in not written yet must not break the others
            if e.name != f"{__name__}.{mod}":
                raise


__all__ = [
    "Channel",
    "ControllerModel",
    "Plant",
    "PlantSpec",
    "get_plant",
    "plant_names",
    "register_plant",
]
