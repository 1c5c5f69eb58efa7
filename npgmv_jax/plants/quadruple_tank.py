"""Johansson's quadruple-tank process (``plant.kind: quadruple_tank``).

K. H. Johansson, "The quadruple-tank process: a multivariable laboratory process with an
adjustable zero", IEEE Transactions on Control Systems Technology 8(3):456-465, 2000.

Four tanks, two pumps. Pump ``i`` (voltage ``v_i``, flow ``k_i v_i``) feeds lower tank ``i`` with
the fraction ``γ_i`` and the upper tank diagonally opposite (pump 1 -> tank 4, pump 2 -> tank 3)
with ``1 - γ_i``; tanks 3 and 4 drain into tanks 1 and 2, tanks 1 and 2 into the sump. Mass
balance with Torricelli outflows ``q_i = a_i sqrt(2 g h_i)`` (the paper's nonlinear model)::

    A1 h1' = -q1 + q3 + γ1 k1 v1          A3 h3' = -q3 + (1 - γ2) k2 v2
    A2 h2' = -q2 + q4 + γ2 k2 v2          A4 h4' = -q4 + (1 - γ1) k1 v1

The two lower levels ``h1, h2`` are controlled. The linearisation has the transmission zeros of
``(1 + s T3)(1 + s T4) - (1 - γ1)(1 - γ2) / (γ1 γ2)`` (``T_i = (A_i / a_i) sqrt(2 h_i / g)``):
one always in the left half plane, the other in the left half plane when ``γ1 + γ2 > 1``
(minimum phase) and in the right half plane when ``γ1 + γ2 < 1`` (non-minimum phase).

Numbers (all from Johansson (2000), the table of parameter values and the table of the two
operating points): ``A1 = A3 = 28 cm^2``, ``A2 = A4 = 32 cm^2``, ``a1 = a3 = 0.071 cm^2``,
``a2 = a4 = 0.057 cm^2``, ``kc = 0.50 V/cm``, ``g = 981 cm/s^2``; minimum-phase ``P-``:
``(h1, h2) = (12.4, 12.7) cm``, ``(h3, h4) = (1.8, 1.4) cm``, ``(v1, v2) = (3.00, 3.00) V``,
``(k1, k2) = (3.33, 3.35) cm^3/(V s)``, ``(γ1, γ2) = (0.70, 0.60)``; non-minimum-phase ``P+``:
``(12.6, 13.0)``, ``(4.8, 4.9)`` cm, ``(3.15, 3.15)`` V, ``(3.14, 3.29)`` cm^3/(V s), ``(0.43,
0.34)``. The paper reports the time constants ``T = (62, 90, 23, 30)`` s (P-) and ``(63, 91, 39,
56)`` s (P+) and the zeros ``-0.060, -0.018`` (P-) and ``-0.057, +0.013`` (P+) rad/s.

Operating point used here: the model's exact equilibrium at the published voltages
(:func:`equilibrium_levels`). The published levels are measurements of the laboratory process
and not an exact equilibrium of the model with the published constants (``h3`` differs by 0.17
cm at P-); at the model's equilibrium the computed zeros match the published ones to their
two digits (``Plant.analysis()``).

Signals in the loop are deviations from the operating point: states ``δh`` (cm), inputs ``δv``
(V), outputs ``δh1, δh2`` (cm); the channels' display maps add the operating levels and voltages
back (``offset``). True plant (:class:`~npgmv_jax.simulate.ContinuousPlant`): the square-root
outflows with levels clipped at 0 inside the square root (an empty tank has no outflow, so
levels stay >= 0 up to the integrator's error), the pumps saturated to ``[v_min, v_max] = [0, 10]
V`` at the plant input (the disturbance ``w`` (V) adds to the commanded voltage before the
saturation). Controller model: :func:`~npgmv_jax.plants.from_ode.from_ode` of the same ODE
(no saturation) around the operating point; the pump saturation is the input subsystem ``W1``
(:func:`pump_saturation`); the optional transport delay of the pipes is ``Plant.delay``. With the
default 8 Gauss-Legendre nodes the state-dependent form reproduces the ODE to ~1e-14 for level
deviations up to half the operating levels and to ~1e-6 cm/s at 90 % drained (the square root is
singular at an empty tank; more nodes, ``n_nodes``, help there).

At N = 0 the sampled model has no through term (``E0 = 0``); the NPGMV law then needs the
relative-degree re-parametrisation (relative degree 1,
:func:`~npgmv_jax.transforms.expose_through_term`). At P+ the zero weighting is unstable at
N = 0 (the non-minimum-phase zero is a closed-loop root) and a static ``Fc = rho I`` with
``v = u`` (``beta = 0``) is stable for rho above a threshold; with integral action (``beta = 1``,
or an integrating ``Pc``) and static diagonal weights it is unstable for every rho, because
``det(C0 B0)`` and ``det W(1)`` have opposite signs there
(:func:`~npgmv_jax.stability.inverse_condition`).
"""

from __future__ import annotations

import functools
from typing import Any, Literal, NamedTuple

import jax.numpy as jnp
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from npgmv_jax.model import InputSubsystem
from npgmv_jax.plants.base import Channel, ControllerModel, Plant, PlantSpec, register_plant
from npgmv_jax.plants.from_ode import from_ode, model_relative_degree
from npgmv_jax.plants.lti import c2d, roots_json
from npgmv_jax.simulate import ContinuousPlant

__all__ = [
    "PUBLISHED",
    "QuadrupleTankConfigParams",
    "TankParams",
    "build_quadruple_tank",
    "equilibrium_levels",
    "equilibrium_voltages",
    "linearisation",
    "pump_saturation",
    "tank_rhs",
    "tank_theta",
]

# Johansson (2000): parameter values (common) and the two operating points.
PUBLISHED = {
    "common": dict(
        A1=28.0, A2=32.0, A3=28.0, A4=32.0, a1=0.071, a2=0.057, a3=0.071, a4=0.057, g=981.0
    ),
    "kc": 0.50,
    "P-": dict(
        levels=(12.4, 12.7, 1.8, 1.4),
        voltages=(3.00, 3.00),
        k=(3.33, 3.35),
        gamma=(0.70, 0.60),
        time_constants=(62.0, 90.0, 23.0, 30.0),
        zeros=(-0.060, -0.018),
    ),
    "P+": dict(
        levels=(12.6, 13.0, 4.8, 4.9),
        voltages=(3.15, 3.15),
        k=(3.14, 3.29),
        gamma=(0.43, 0.34),
        time_constants=(63.0, 91.0, 39.0, 56.0),
        zeros=(-0.057, 0.013),
    ),
}


class TankParams(NamedTuple):
    """``theta`` of the tank (array leaves; vmap over Monte-Carlo samples)."""

    A: Any  # (4,) tank cross-sections [cm^2]
    a: Any  # (4,) outlet cross-sections [cm^2]
    k: Any  # (2,) pump constants [cm^3/(V s)]
    gamma: Any  # (2,) valve ratios: fraction of pump i's flow to lower tank i
    g: Any  # () gravity [cm/s^2]


_KEYS = ("A1", "A2", "A3", "A4", "a1", "a2", "a3", "a4", "k1", "k2", "gamma1", "gamma2", "g")


def tank_theta(values, xp=jnp) -> TankParams:
    """Config-unit values (keys ``A1..A4, a1..a4, k1, k2, gamma1, gamma2, g``) -> :class:`TankParams`
    (jnp, vmappable; ``xp=np``: NumPy arrays, which do not start JAX's backend)."""
    d = dict(values)
    v = lambda *ks: xp.stack([xp.asarray(d[k]) for k in ks])
    return TankParams(
        A=v("A1", "A2", "A3", "A4"),
        a=v("a1", "a2", "a3", "a4"),
        k=v("k1", "k2"),
        gamma=v("gamma1", "gamma2"),
        g=xp.asarray(d["g"]),
    )


def _sqrt_pos(h):
    """``sqrt(max(h, 0))`` with a finite gradient everywhere (0 for ``h <= 0``)."""
    pos = h > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, h, 1.0)), 0.0)


def tank_rhs(h, v, theta: TankParams):
    """Level dynamics ``h'`` (4,) [cm/s] at levels ``h`` (4,) [cm] and pump voltages ``v`` (2,) [V]
    (no saturation here; levels below 0 have no outflow)."""
    q = theta.a * jnp.sqrt(2.0 * theta.g) * _sqrt_pos(h)
    g1, g2 = theta.gamma[0], theta.gamma[1]
    p1, p2 = theta.k[0] * v[0], theta.k[1] * v[1]
    inflow = jnp.stack([q[2] + g1 * p1, q[3] + g2 * p2, (1.0 - g2) * p2, (1.0 - g1) * p1])
    return (inflow - q) / theta.A


def equilibrium_levels(v, theta: TankParams, xp=jnp):
    """The levels (4,) at rest under constant voltages ``v`` (2,) (closed form; jnp, or NumPy
    with ``xp=np``)."""
    s = theta.a * xp.sqrt(2.0 * theta.g)
    g1, g2 = theta.gamma[0], theta.gamma[1]
    p1, p2 = theta.k[0] * v[0], theta.k[1] * v[1]
    r3, r4 = (1.0 - g2) * p2 / s[2], (1.0 - g1) * p1 / s[3]  # sqrt(h3), sqrt(h4)
    r1, r2 = (g1 * p1 + (1.0 - g2) * p2) / s[0], (g2 * p2 + (1.0 - g1) * p1) / s[1]
    return xp.stack([r1, r2, r3, r4]) ** 2


def equilibrium_voltages(h12, theta: TankParams):
    """The voltages (2,) that hold the lower levels at ``h12`` (2,) at rest (closed form: the lower
    tanks' balances are linear in ``v``; singular when ``γ1 + γ2 = 1``)."""
    s = np.asarray(theta.a) * np.sqrt(2.0 * float(theta.g))
    g1, g2 = (float(x) for x in theta.gamma)
    k1, k2 = (float(x) for x in theta.k)
    M = np.array([[g1 * k1, (1.0 - g2) * k2], [(1.0 - g1) * k1, g2 * k2]])
    if abs(np.linalg.det(M)) < 1e-12 * np.abs(M).max() ** 2:
        raise ValueError(
            f"gamma1/gamma2: no unique voltages when gamma1 + gamma2 = 1, got {g1} + {g2}"
        )
    rhs = s[:2] * np.sqrt(np.maximum(np.asarray(h12, float), 0.0))
    return np.linalg.solve(M, rhs)


def linearisation(h0, theta: TankParams):
    """``(Ac (4,4), Bc (4,2), C (2,4))`` of the levels model at levels ``h0``, written out as in the
    paper's linearised model (``y = h1, h2`` in cm: multiply ``C`` by ``kc`` for its volts)."""
    A, a = np.asarray(theta.A, float), np.asarray(theta.a, float)
    g1, g2 = (float(x) for x in theta.gamma)
    k1, k2 = (float(x) for x in theta.k)
    T = A / a * np.sqrt(2.0 * np.asarray(h0, float) / float(theta.g))
    Ac = np.diag(-1.0 / T)
    Ac[0, 2], Ac[1, 3] = A[2] / (A[0] * T[2]), A[3] / (A[1] * T[3])
    Bc = np.array(
        [
            [g1 * k1 / A[0], 0.0],
            [0.0, g2 * k2 / A[1]],
            [0.0, (1 - g2) * k2 / A[2]],
            [(1 - g1) * k1 / A[3], 0.0],
        ]
    )
    return Ac, Bc, np.eye(2, 4)


def pump_saturation(v0, v_min=0.0, v_max=10.0, mode="smooth", width=0.05) -> InputSubsystem:
    """``W1``: the pumps' voltage limits in deviation coordinates, ``δu0 = sat(v0 + δu) - v0``.

    ``mode="exact"``: ``sat = clip`` (zero derivative outside the limits: Newton's Jacobian is
    singular for a saturated channel); ``"smooth"``: ``sat(v) = v_min + sp(v - v_min) -
    sp(v - v_max)``, ``sp(z) = width log(1 + exp(z / width))`` (softplus), strictly increasing,
    within ``width log 2`` of the clip at the corners and within ``width exp(-d / width)`` at a
    distance ``d`` from both limits (at the published operating voltages, 3 V from 0: ~1e-27 V
    for the default width 0.05 V). Memoryless (state ``()``).
    """
    v0 = np.asarray(v0, float)
    if mode not in ("smooth", "exact"):
        raise ValueError(f"saturation: expected 'smooth' or 'exact', got {mode!r}")
    if not (v_min < v_max and width > 0):
        raise ValueError(
            f"pump limits: expected v_min < v_max and width > 0, got {v_min}, {v_max}, {width}"
        )

    def sat(v):
        if mode == "exact":
            return jnp.clip(v, v_min, v_max)
        sp = lambda z: width * jnp.logaddexp(0.0, z / width)
        return v_min + sp(v - v_min) - sp(v - v_max)

    def apply(theta, s, u):
        base = jnp.asarray(v0, u.dtype)
        return sat(base + u) - base, s

    return InputSubsystem(init=lambda theta: (), apply=apply, name=f"pump saturation ({mode})")


class QuadrupleTankConfigParams(BaseModel):
    """The quadruple tank's parameters as a config writes them (cm, s, V).

    ``operating_point`` picks Johansson's published ``P-`` (minimum phase) or ``P+`` (non-minimum
    phase): the nominal pump constants ``k1, k2``, valve ratios ``gamma1, gamma2`` and operating
    voltages ``v1, v2`` (any of them overridable; None: the published value). The operating
    levels are the model's equilibrium at ``v1, v2``. The uncertain physical parameters are
    ``theta`` leaves: ``A1..A4, a1..a4, k1, k2, gamma1, gamma2, g``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    operating_point: Literal["P-", "P+"] = Field("P-", description="Johansson's P- or P+")
    A1: float = Field(28.0, gt=0, description="tank 1 cross-section [cm^2]")
    A2: float = Field(32.0, gt=0, description="tank 2 cross-section [cm^2]")
    A3: float = Field(28.0, gt=0, description="tank 3 cross-section [cm^2]")
    A4: float = Field(32.0, gt=0, description="tank 4 cross-section [cm^2]")
    a1: float = Field(0.071, gt=0, description="tank 1 outlet cross-section [cm^2]")
    a2: float = Field(0.057, gt=0, description="tank 2 outlet cross-section [cm^2]")
    a3: float = Field(0.071, gt=0, description="tank 3 outlet cross-section [cm^2]")
    a4: float = Field(0.057, gt=0, description="tank 4 outlet cross-section [cm^2]")
    g: float = Field(981.0, gt=0, description="gravity [cm/s^2]")
    kc: float = Field(0.50, gt=0, description="level sensor gain [V/cm] (reports only)")
    k1: float | None = Field(None, gt=0, description="pump 1 constant [cm^3/(V s)]")
    k2: float | None = Field(None, gt=0, description="pump 2 constant [cm^3/(V s)]")
    gamma1: float | None = Field(None, gt=0, lt=1, description="valve 1 ratio to tank 1")
    gamma2: float | None = Field(None, gt=0, lt=1, description="valve 2 ratio to tank 2")
    v1: float | None = Field(None, gt=0, lt=10, description="operating voltage of pump 1 [V]")
    v2: float | None = Field(None, gt=0, lt=10, description="operating voltage of pump 2 [V]")
    v_min: float = Field(0.0, description="pump voltage lower limit [V]")
    v_max: float = Field(10.0, description="pump voltage upper limit [V]")
    saturation: Literal["smooth", "exact"] = Field("smooth", description="W1 of the controller")
    saturation_width: float = Field(0.05, gt=0, description="smooth saturation corner [V]")
    delay: int = Field(0, ge=0, description="transport delay of the pipes [samples]")
    n_nodes: int = Field(8, ge=1, le=64, description="quadrature nodes of the SD factorisation")

    def resolved(self) -> dict:
        """All values with the operating point's published defaults filled in."""
        op = PUBLISHED[self.operating_point]
        d = self.model_dump()
        for key, val in (
            ("k1", op["k"][0]),
            ("k2", op["k"][1]),
            ("gamma1", op["gamma"][0]),
            ("gamma2", op["gamma"][1]),
            ("v1", op["voltages"][0]),
            ("v2", op["voltages"][1]),
        ):
            if d[key] is None:
                d[key] = float(val)
        return d


def _analysis(params: QuadrupleTankConfigParams, theta, h0, v0, Ts: float = 1.0) -> dict:
    """Plant facts for reports: operating point, time constants, gains and transmission zeros of
    the linearisation (continuous, and discrete by ZOH at ``Ts``)."""
    from npgmv_jax.stability import transmission_zeros

    d = params.resolved()
    op = PUBLISHED[params.operating_point]
    Ac, Bc, C = linearisation(h0, theta)
    zc = transmission_zeros(Ac, Bc, C, np.zeros((2, 2)))
    A0, B0 = (np.asarray(x) for x in c2d(Ac, Bc, float(Ts), "zoh"))
    zd = transmission_zeros(A0, B0, C, np.zeros((2, 2)))
    T = -1.0 / np.diag(Ac)
    G0 = params.kc * C @ np.linalg.solve(-Ac, Bc)  # steady-state gains [V/V], the paper's units
    return dict(
        operating_point=params.operating_point,
        gamma_sum=d["gamma1"] + d["gamma2"],
        levels_cm=[float(x) for x in h0],
        published_levels_cm=list(op["levels"]),
        voltages_V=[float(x) for x in v0],
        time_constants_s=[float(x) for x in T],
        published_time_constants_s=list(op["time_constants"]),
        steady_state_gains_V_per_V=G0.tolist(),
        zeros_continuous=roots_json(zc),
        published_zeros=list(op["zeros"]),
        minimum_phase_continuous=bool(np.all(zc.real < 0)),
        Ts=float(Ts),
        zeros_discrete=roots_json(zd),
        minimum_phase_discrete=bool(np.all(np.abs(zd) < 1)),
    )


def build_quadruple_tank(params: QuadrupleTankConfigParams) -> Plant:
    """The quadruple tank as a :class:`~npgmv_jax.plants.base.Plant` (deviation variables)."""
    d = params.resolved()
    if not params.v_min < params.v_max:
        raise ValueError(f"v_max: expected > v_min = {params.v_min}, got {params.v_max}")
    nominal = {k: float(d[k]) for k in _KEYS}
    # NumPy while building: a config's validation builds the plant, and JAX must not start
    # then (local worker processes join through jax.distributed before it does)
    theta_nom = tank_theta(nominal, np)
    v0 = np.array([d["v1"], d["v2"]])
    h0 = equilibrium_levels(v0, theta_nom, np)
    v_min, v_max = params.v_min, params.v_max

    def rhs(x, u, w, theta):
        base_h, base_v = jnp.asarray(h0, x.dtype), jnp.asarray(v0, x.dtype)
        return tank_rhs(base_h + x, jnp.clip(base_v + u + w, v_min, v_max), theta)

    true = ContinuousPlant(nx=4, m=2, ny=2, rhs=rhs, output=lambda x, th: x[:2], nw=2)
    W1 = pump_saturation(v0, v_min, v_max, params.saturation, params.saturation_width)

    def controller_model(Ts, discretisation):
        model = from_ode(
            tank_rhs,
            h0,
            v0,
            Ts=Ts,
            output=np.eye(2, 4),
            discretisation=discretisation,
            n_nodes=params.n_nodes,
            name=f"quadruple tank {params.operating_point} ({discretisation}, Ts={float(Ts):g})",
        )
        return ControllerModel(model, W1, model_relative_degree(model, theta_nom))

    def initial_state(y0):
        """At rest with the lower levels ``h0[:2] + y0`` (the voltages that hold them)."""
        v = equilibrium_voltages(h0[:2] + np.asarray(y0, float), theta_nom)
        return equilibrium_levels(v, theta_nom, np) - h0

    return Plant(
        name="quadruple_tank",
        inputs=tuple(Channel(f"v{i + 1}", "V", "V", offset=float(v0[i])) for i in range(2)),
        outputs=tuple(Channel(f"h{i + 1}", "cm", "cm", offset=float(h0[i])) for i in range(2)),
        disturbances=(Channel("w1", "V"), Channel("w2", "V")),
        theta=tank_theta,
        nominal=nominal,
        true_plant=lambda Ts: true,
        controller_model=controller_model,
        discretisations=("zoh", "euler"),
        initial_state=initial_state,
        x_bound=1e3,
        u_bound=1e3,
        delay=params.delay,
        description=(
            f"Johansson's quadruple tank at {params.operating_point} "
            f"({'minimum' if d['gamma1'] + d['gamma2'] > 1 else 'non-minimum'} phase)"
        ),
        analysis=functools.partial(_analysis, params, theta_nom, h0, v0),
    )


QUADRUPLE_TANK_SPEC = register_plant(
    PlantSpec(
        name="quadruple_tank",
        params=QuadrupleTankConfigParams,
        build=build_quadruple_tank,
        description="Johansson's quadruple-tank process (P- minimum / P+ non-minimum phase), "
        "2 pump voltages -> 2 lower levels",
    )
)
