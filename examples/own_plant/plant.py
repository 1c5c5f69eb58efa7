"""A user plant, outside the package: two cascaded tanks with Torricelli outflows (SISO).

This file is all a user writes to tune NPGMV for their own plant: a pydantic model of the
parameters, the ODE, and a factory returning a :class:`npgmv_jax.plants.PlantSpec`. The configs
beside it name it as ``plant: {kind: python, factory: "plant.py:make_plant"}`` (a path relative
to the config file):

    npgmv run  examples/own_plant/own_plant.yaml
    npgmv tune examples/own_plant/tune_own_plant.yaml

The pump (voltage ``u``, flow ``k u``) fills tank 1, which drains into tank 2, which drains into
the sump; the level of tank 2 is controlled::

    A1 h1' = k u - a1 sqrt(2 g h1)
    A2 h2' = a1 sqrt(2 g h1) - a2 sqrt(2 g h2)

The controller's state-dependent model comes from the ODE itself (``from_ode``: the exact
factorisation around the operating point, no hand work), in deviation variables; the channels'
display offsets show absolute levels and voltages.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from npgmv_jax.plants import Channel, ControllerModel, Plant, PlantSpec
from npgmv_jax.plants.from_ode import from_ode, model_relative_degree
from npgmv_jax.simulate import ContinuousPlant


class TwoTankParams(BaseModel):
    """Parameters (cm, s, V). The operating point is the level of tank 2 held at rest."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    A1: float = Field(28.0, gt=0, description="tank 1 cross-section [cm^2]")
    A2: float = Field(32.0, gt=0, description="tank 2 cross-section [cm^2]")
    a1: float = Field(0.071, gt=0, description="tank 1 outlet [cm^2]")
    a2: float = Field(0.057, gt=0, description="tank 2 outlet [cm^2]")
    k: float = Field(3.3, gt=0, description="pump constant [cm^3/(V s)]")
    g: float = Field(981.0, gt=0, description="gravity [cm/s^2]")
    level: float = Field(10.0, gt=0, description="operating level of tank 2 [cm]")


NAMES = ("A1", "A2", "a1", "a2", "k", "g")


def theta_of(values):
    """Config-unit values -> theta (the uncertain parameters as array leaves)."""
    return {n: jnp.asarray(values[n]) for n in NAMES}


def rhs(h, u, th):
    """``h' = f(h, u)``; levels are clipped at 0 inside the square roots."""
    q1 = th["a1"] * jnp.sqrt(2 * th["g"] * jnp.maximum(h[0], 0.0))
    q2 = th["a2"] * jnp.sqrt(2 * th["g"] * jnp.maximum(h[1], 0.0))
    return jnp.stack([(th["k"] * u[0] - q1) / th["A1"], (q1 - q2) / th["A2"]])


def operating_point(p: TwoTankParams):
    """Levels and voltage at rest with tank 2 at ``p.level``: q1 = q2 = k u."""
    q = p.a2 * np.sqrt(2 * p.g * p.level)
    h1 = (q / p.a1) ** 2 / (2 * p.g)
    return np.array([h1, p.level]), np.array([q / p.k])


def build(p: TwoTankParams) -> Plant:
    h0, u0 = operating_point(p)  # NumPy: building must not start JAX (see PlantSpec)

    def true_rhs(x, u, w, th):  # deviation state, pump saturated to 0..10 V
        return rhs(h0 + x, jnp.clip(u0 + u + w, 0.0, 10.0), th)

    def controller_model(Ts, discretisation):
        model = from_ode(
            rhs, h0, u0, Ts=Ts, output=np.array([[0.0, 1.0]]), discretisation=discretisation
        )
        return ControllerModel(model, None, model_relative_degree(model, theta_of(p.model_dump())))

    return Plant(
        name="two_tanks",
        inputs=(Channel("u", "V", offset=float(u0[0])),),
        outputs=(Channel("h2", "cm", offset=float(h0[1])),),
        disturbances=(Channel("w", "V"),),
        theta=theta_of,
        nominal=p.model_dump(),
        true_plant=lambda Ts: ContinuousPlant(2, 1, 1, true_rhs, lambda x, th: x[1:2], nw=1),
        controller_model=controller_model,
        discretisations=("zoh", "euler"),
        initial_state=lambda y0: np.zeros(2),
        x_bound=100.0,
        u_bound=100.0,
        description="two cascaded tanks (a user plant from examples/own_plant)",
    )


def make_plant() -> PlantSpec:
    """The factory a config names: ``factory: "plant.py:make_plant"``."""
    return PlantSpec("two_tanks", TwoTankParams, build, "two cascaded tanks, pump -> level 2")
