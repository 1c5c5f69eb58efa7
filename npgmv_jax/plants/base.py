"""The plant description every layer above the engine consumes, and the plant registry.

A plant is registered once, under a name, as a :class:`PlantSpec`: a pydantic model of its
physical parameters (in the units a user writes in a config) and a ``build`` function that turns
validated parameters into a concrete :class:`Plant`::

    from npgmv_jax.plants import PlantSpec, register_plant

    register_plant(PlantSpec(name="my_plant", params=MyParams, build=build_my_plant))

A :class:`Plant` says everything the study, tuning and sweep layers need and nothing more:

- its channels (:class:`Channel`: name, model unit, display unit and the affine display map
  ``display = scale * model + offset``): control inputs ``u`` (m), controlled outputs ``y`` (r),
  measured outputs ``ym`` (rm; by default the controlled outputs) and process-disturbance inputs
  ``w`` (nw);
- ``theta``: config-unit parameter values (a mapping of scalars or arrays) -> the ``theta`` pytree
  of array leaves that the true plant and the controller's model read; written with ``jnp`` so
  that it ``vmap``s over Monte-Carlo samples (unit conversions live here, e.g. degrees -> rad);
- ``true_plant(Ts)``: the plant simulated in closed loop (``ContinuousPlant`` or
  ``DiscretePlant``; a discrete plant may depend on ``Ts``);
- ``controller_model(Ts, discretisation)``: the controller's state-dependent model
  (:class:`ControllerModel`: ``StateDependentModel``, optional nonlinear input subsystem ``W1``,
  and the relative degree of its controlled output, which the PID-derived weights of the paper's
  §6.2 need, see ``docs/algorithm.md``);
- ``initial_state(y0)``: the true state at rest with controlled output ``y0`` (model units);
- divergence bounds on ``|x|`` (per state) and on ``|u|``;
- ``delay``: a transport delay that the true plant itself has (samples; the loop's computation
  delay is a scenario setting and adds to it).

Signals inside the loop are in *model units* (SI, or deviations from an operating point); configs,
tables and figures use each channel's display unit, converted by :meth:`Channel.to_display` /
:meth:`Channel.from_display` (offsets apply to levels, never to spreads such as noise std).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic import BaseModel

from npgmv_jax.model import InputSubsystem, StateDependentModel
from npgmv_jax.simulate import ContinuousPlant, DiscretePlant

__all__ = [
    "Channel",
    "ControllerModel",
    "Plant",
    "PlantSpec",
    "get_plant",
    "plant_names",
    "register_plant",
]


@dataclass(frozen=True)
class Channel:
    """One signal channel: its name, model unit and display map ``display = scale*model + offset``.

    Attributes:
      name: short label, e.g. ``"q1"`` (tables, plots, config error messages).
      unit: the unit of the value inside the loop, e.g. ``"rad"``.
      display_unit: the unit configs and reports use (default: ``unit``).
      scale, offset: ``display = scale * model + offset``; ``scale`` must be non-zero and finite.
    """

    name: str
    unit: str = ""
    display_unit: str | None = None
    scale: float = 1.0
    offset: float = 0.0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Channel.name: expected a non-empty str, got {self.name!r}")
        if not (math.isfinite(self.scale) and self.scale != 0.0):
            raise ValueError(f"Channel.scale: expected a finite non-zero float, got {self.scale!r}")
        if not math.isfinite(self.offset):
            raise ValueError(f"Channel.offset: expected a finite float, got {self.offset!r}")

    @property
    def shown_unit(self) -> str:
        """The display unit (the model unit when none is set)."""
        return self.unit if self.display_unit is None else self.display_unit

    @property
    def label(self) -> str:
        """``"name [unit]"`` in display units, for table headers and axis labels."""
        return f"{self.name} [{self.shown_unit}]" if self.shown_unit else self.name

    def to_display(self, v, spread: bool = False):
        """Model -> display units (``spread=True``: a difference or std, no offset)."""
        v = np.asarray(v, float) * self.scale
        return v if spread else v + self.offset

    def from_display(self, v, spread: bool = False):
        """Display -> model units (``spread=True``: a difference or std, no offset)."""
        v = np.asarray(v, float)
        return v / self.scale if spread else (v - self.offset) / self.scale


def _channels(where: str, chans: Sequence[Channel], allow_empty: bool = False) -> tuple:
    chans = tuple(chans)
    if not allow_empty and not chans:
        raise ValueError(f"{where}: expected at least one Channel, got none")
    for c in chans:
        if not isinstance(c, Channel):
            raise ValueError(f"{where}: expected Channel entries, got {type(c).__name__}")
    names = [c.name for c in chans]
    if len(set(names)) != len(names):
        raise ValueError(f"{where}: channel names must be unique, got {names}")
    return chans


@dataclass(frozen=True)
class ControllerModel:
    """The controller's side of a plant for one sample time and discretisation.

    Attributes:
      model: the state-dependent model (paper eqs (1)-(3)).
      input_subsystem: nonlinear input subsystem ``W1`` (None: ``W1 = I``).
      relative_degree: samples from ``u0(t)`` to the first non-zero response of the controlled
        output ``y`` (0 when the model has a through term ``E0 != 0``). The PID-derived weights
        re-parametrise the model by this many samples (``docs/algorithm.md``, PID-derived weights).
    """

    model: StateDependentModel
    input_subsystem: InputSubsystem | None = None
    relative_degree: int = 0

    def __post_init__(self):
        if not isinstance(self.model, StateDependentModel):
            raise ValueError(
                f"ControllerModel.model: expected a StateDependentModel, got "
                f"{type(self.model).__name__}"
            )
        if self.input_subsystem is not None and not isinstance(
            self.input_subsystem, InputSubsystem
        ):
            raise ValueError(
                f"ControllerModel.input_subsystem: expected an InputSubsystem or None, got "
                f"{type(self.input_subsystem).__name__}"
            )
        rd = self.relative_degree
        if isinstance(rd, bool) or not isinstance(rd, (int, np.integer)) or rd < 0:
            raise ValueError(f"ControllerModel.relative_degree: expected int >= 0, got {rd!r}")


@dataclass(frozen=True)
class Plant:
    """A concrete plant (built by a :class:`PlantSpec` from validated parameters).

    Attributes:
      name: registry name.
      inputs: control channels ``u`` (m).
      outputs: controlled outputs ``y`` (r); the reference has the same channels.
      theta: ``Mapping[str, value] -> theta`` (config units in, model pytree out; jnp, vmappable).
      nominal: the nominal parameter values in config units (name -> float or array).
      true_plant: ``Ts -> ContinuousPlant | DiscretePlant`` whose input is ``u`` (m) and whose
        output is ``y`` (r), both in model units; its disturbance input has ``len(disturbances)``
        entries.
      controller_model: ``(Ts, discretisation) -> ControllerModel``.
      discretisations: the names ``controller_model`` accepts (the first is the default).
      initial_state: ``y0 (r,) -> x (nx,)``, the true state at rest with output ``y0`` (model
        units); default: zeros with ``x[:r] = y0``.
      x_bound: bound on ``|x|`` beyond which a rollout counts as diverged (float or (nx,)).
      u_bound: bound on ``|u|`` (commanded control) beyond which a rollout counts as diverged.
      disturbances: process-disturbance channels ``w`` (nw), model units.
      measurements: measured outputs ``ym`` (rm); None: the controlled outputs (``ym = y``).
      delay: transport delay of the true plant itself [samples] (added to the loop's own delay).
      description: one line for ``npgmv run --help`` and reports.
      analysis: optional ``(Ts=None) -> dict`` of plant facts for reports (e.g. the linearised
        plant's transmission zeros, discrete ones at the study's sample time ``Ts``).
    """

    name: str
    inputs: tuple[Channel, ...]
    outputs: tuple[Channel, ...]
    theta: Callable[[Mapping[str, Any]], Any]
    nominal: Mapping[str, Any]
    true_plant: Callable[[float], ContinuousPlant | DiscretePlant]
    controller_model: Callable[[float, str], ControllerModel]
    discretisations: tuple[str, ...] = ("zoh",)
    initial_state: Callable[[np.ndarray], np.ndarray] | None = None
    x_bound: Any = 1e6
    u_bound: float = 1e9
    disturbances: tuple[Channel, ...] = ()
    measurements: tuple[Channel, ...] | None = None
    delay: int = 0
    description: str = ""
    analysis: Callable[..., dict] | None = field(default=None, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "inputs", _channels("Plant.inputs", self.inputs))
        object.__setattr__(self, "outputs", _channels("Plant.outputs", self.outputs))
        object.__setattr__(
            self,
            "disturbances",
            _channels("Plant.disturbances", self.disturbances, allow_empty=True),
        )
        if self.measurements is not None:
            object.__setattr__(
                self, "measurements", _channels("Plant.measurements", self.measurements)
            )
        for name in ("theta", "true_plant", "controller_model"):
            if not callable(getattr(self, name)):
                raise ValueError(f"Plant.{name}: expected a callable, got {getattr(self, name)!r}")
        if not self.discretisations or not all(isinstance(d, str) for d in self.discretisations):
            raise ValueError(
                f"Plant.discretisations: expected a non-empty tuple of str, got "
                f"{self.discretisations!r}"
            )
        object.__setattr__(self, "discretisations", tuple(self.discretisations))
        d = self.delay
        if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
            raise ValueError(f"Plant.delay: expected int >= 0, got {d!r}")
        if not (isinstance(self.u_bound, (int, float)) and self.u_bound > 0):
            raise ValueError(f"Plant.u_bound: expected a float > 0, got {self.u_bound!r}")

    # ---- sizes
    @property
    def m(self) -> int:
        """Number of control inputs."""
        return len(self.inputs)

    @property
    def r(self) -> int:
        """Number of controlled outputs (and reference channels)."""
        return len(self.outputs)

    @property
    def rm(self) -> int:
        """Number of measured outputs."""
        return len(self.measured)

    @property
    def nw(self) -> int:
        """Number of process-disturbance inputs."""
        return len(self.disturbances)

    @property
    def measured(self) -> tuple[Channel, ...]:
        """The measured-output channels (the controlled outputs unless set)."""
        return self.outputs if self.measurements is None else self.measurements

    def x_init(self, y0=None) -> np.ndarray:
        """The true initial state at rest with controlled output ``y0`` (model units, default 0)."""
        y0 = np.zeros(self.r) if y0 is None else np.broadcast_to(np.asarray(y0, float), (self.r,))
        if self.initial_state is not None:
            return np.asarray(self.initial_state(y0), float)
        nx = self.true_plant(1.0).nx
        x = np.zeros(nx)
        x[: min(self.r, nx)] = y0[: min(self.r, nx)]
        return x


@dataclass(frozen=True)
class PlantSpec:
    """A registry entry: a plant's parameter model and how to build it.

    Attributes:
      name: the ``plant.kind`` a config names.
      params: pydantic model of the physical parameters in config units. Its field constraints
        (``Field(gt=0)``, ...) are the parameters' supports: the config refuses an uncertainty
        distribution that can leave them (e.g. a normal distribution on a mass).
      build: ``params (an instance of `params`) -> Plant``. Validating a config builds its
        plant, so ``build`` should compute with NumPy (operating points, offsets) and leave JAX
        to the functions it returns: a ``build`` that makes JAX arrays starts JAX's backend in
        the command's process, which then cannot join ``npgmv``'s local worker processes; with
        ``--processes N`` every rank then runs as a worker (one more process start).
      description: one line for ``npgmv run --help``.
    """

    name: str
    params: type[BaseModel]
    build: Callable[[BaseModel], Plant]
    description: str = ""

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"PlantSpec.name: expected a non-empty str, got {self.name!r}")
        if not (isinstance(self.params, type) and issubclass(self.params, BaseModel)):
            raise ValueError(
                f"PlantSpec.params: expected a pydantic BaseModel class, got {self.params!r}"
            )
        if not callable(self.build):
            raise ValueError(f"PlantSpec.build: expected a callable, got {self.build!r}")


_PLANTS: dict[str, PlantSpec] = {}


def register_plant(spec: PlantSpec, *, replace: bool = False) -> PlantSpec:
    """Register ``spec`` under ``spec.name`` (``replace=True`` to overwrite an existing entry)."""
    if not isinstance(spec, PlantSpec):
        raise ValueError(f"register_plant: expected a PlantSpec, got {type(spec).__name__}")
    if spec.name in _PLANTS and not replace and _PLANTS[spec.name] is not spec:
        raise ValueError(
            f"register_plant: a plant named {spec.name!r} is already registered "
            "(pass replace=True to overwrite it)"
        )
    _PLANTS[spec.name] = spec
    return spec


def get_plant(name: str) -> PlantSpec:
    """The registered :class:`PlantSpec` called ``name`` (``ValueError`` naming the known ones)."""
    from npgmv_jax.plants import _register_builtins

    _register_builtins()
    try:
        return _PLANTS[name]
    except KeyError:
        raise ValueError(
            f"plant.kind: unknown plant {name!r}, expected one of {plant_names()}"
        ) from None


def plant_names() -> list[str]:
    """Names of the registered plants (the built-ins first)."""
    from npgmv_jax.plants import _register_builtins

    _register_builtins()
    return list(_PLANTS)
