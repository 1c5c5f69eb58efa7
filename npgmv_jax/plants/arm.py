"""Two-link planar robot arm (docs/algorithm.md §12; paper §8, data from Slotine & Li).

Dynamics in the horizontal plane (no gravity), ``q = [q1, q2]`` joint angles, ``tau`` joint torques,
``w`` an additive torque disturbance::

    H(q) q'' + C(q, q') q' = tau + w
    H11 = a1 + 2 a3 cos q2 + 2 a4 sin q2,  H12 = H21 = a2 + a3 cos q2 + a4 sin q2,  H22 = a2
    h   = a3 sin q2 - a4 cos q2
    C   = [[-h q2' + d1, -h (q1' + q2')], [h q1', d2]]
    a1 = I1 + m1 lc1^2 + Ie + me lce^2 + me l1^2,  a2 = Ie + me lce^2
    a3 = me l1 lce cos(de),  a4 = me l1 lce sin(de)

With ``d1 = d2 = 0`` this is the Christoffel-symbol ``C``: ``H' - 2 C`` is skew-symmetric, so with
``tau = w = 0`` the kinetic energy ``q' H q' / 2`` is conserved.

True plant: :func:`arm_plant` (state ``x = [q1, q2, q1', q2']``, integrated by RK4 with sub-steps).
Controller model: :func:`arm_model`, the state-dependent form (96)
``x' = [[0, I], [0, -H^-1 C]] x + [0; H^-1] tau`` frozen at ``x0`` and discretised at ``Ts``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npgmv_jax.linalg import expm_fixed
from npgmv_jax.model import SDMatrices, StateDependentModel
from npgmv_jax.simulate import ContinuousPlant

DISCRETISATIONS = ("zoh", "zoh_expm", "euler", "rk4")


class ArmParams(NamedTuple):
    """Physical parameters of the arm (each a scalar array leaf; vmap over samples)."""

    m1: Any  # () mass of link 1 [kg]
    l1: Any  # () length of link 1 [m]
    me: Any  # () mass of link 2 with end effector [kg]
    de: Any  # () angle of the end-effector centre of mass [rad]
    I1: Any  # () inertia of link 1 about its centre of mass [kg m^2]
    lc1: Any  # () distance joint 1 -> centre of mass of link 1 [m]
    Ie: Any  # () inertia of link 2 + end effector [kg m^2]
    lce: Any  # () distance joint 2 -> centre of mass of link 2 [m]
    d1: Any  # () viscous friction of joint 1 [N m s]
    d2: Any  # () viscous friction of joint 2 [N m s]


def arm_nominal(dtype=None) -> ArmParams:
    """Nominal Slotine & Li data (docs/algorithm.md §12): ``de = 30 deg`` in radians, ``d1 = d2 = 0``.

    ``dtype=None`` gives JAX's default float (float64 when x64 is enabled).
    """
    vals = dict(
        m1=1.0,
        l1=1.0,
        me=2.0,
        de=float(np.deg2rad(30.0)),
        I1=0.12,
        lc1=0.5,
        Ie=0.25,
        lce=0.6,
        d1=0.0,
        d2=0.0,
    )
    return ArmParams(**{k: jnp.asarray(v, dtype=dtype) for k, v in vals.items()})


def arm_coefficients(theta: ArmParams):
    """Return the lumped inertia coefficients ``(a1, a2, a3, a4)`` (scalars)."""
    a1 = (
        theta.I1
        + theta.m1 * theta.lc1**2
        + theta.Ie
        + theta.me * theta.lce**2
        + theta.me * theta.l1**2
    )
    a2 = theta.Ie + theta.me * theta.lce**2
    a3 = theta.me * theta.l1 * theta.lce * jnp.cos(theta.de)
    a4 = theta.me * theta.l1 * theta.lce * jnp.sin(theta.de)
    return a1, a2, a3, a4


def arm_inertia(q: jax.Array, theta: ArmParams) -> jax.Array:
    """Inertia matrix ``H(q)``.

    Args:
      q: (2,) joint angles.
      theta: :class:`ArmParams`.

    Returns:
      (2, 2) symmetric positive definite ``H``.
    """
    a1, a2, a3, a4 = arm_coefficients(theta)
    c2, s2 = jnp.cos(q[1]), jnp.sin(q[1])
    h11 = a1 + 2.0 * a3 * c2 + 2.0 * a4 * s2
    h12 = a2 + a3 * c2 + a4 * s2
    h22 = a2 * jnp.ones_like(h12)
    return jnp.stack([jnp.stack([h11, h12]), jnp.stack([h12, h22])])


def arm_coriolis(q: jax.Array, qd: jax.Array, theta: ArmParams) -> jax.Array:
    """Coriolis/centrifugal matrix ``C(q, q')`` with viscous friction ``d1, d2`` on its diagonal.

    Args:
      q: (2,) joint angles.
      qd: (2,) joint velocities.
      theta: :class:`ArmParams`.

    Returns:
      (2, 2) ``C`` such that the torque balance is ``H q'' + C q' = tau + w``.
    """
    _, _, a3, a4 = arm_coefficients(theta)
    h = a3 * jnp.sin(q[1]) - a4 * jnp.cos(q[1])
    c11 = -h * qd[1] + theta.d1
    c12 = -h * (qd[0] + qd[1])
    c21 = h * qd[0]
    c22 = theta.d2 * jnp.ones_like(c21)
    return jnp.stack([jnp.stack([c11, c12]), jnp.stack([c21, c22])])


def _inv2(M: jax.Array) -> jax.Array:
    """Inverse of a (2, 2) matrix (closed form: cheap under vmap, exact to rounding)."""
    det = M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    adj = jnp.stack([jnp.stack([M[1, 1], -M[0, 1]]), jnp.stack([-M[1, 0], M[0, 0]])])
    return adj / det


def arm_rhs(x: jax.Array, tau: jax.Array, w: jax.Array, theta: ArmParams) -> jax.Array:
    """Arm ODE ``x' = [q'; H^-1 (tau + w - C q')]``.

    Args:
      x: (4,) state ``[q1, q2, q1', q2']``.
      tau: (2,) joint torques.
      w: (2,) additive torque disturbance.
      theta: :class:`ArmParams`.

    Returns:
      (4,) ``xdot``.
    """
    q, qd = x[:2], x[2:]
    Hinv = _inv2(arm_inertia(q, theta))
    qdd = Hinv @ (tau + w - arm_coriolis(q, qd, theta) @ qd)
    return jnp.concatenate([qd, qdd])


def arm_output(x: jax.Array, theta: ArmParams) -> jax.Array:
    """Controlled output ``y = q`` (2,) of the state ``x`` (4,)."""
    del theta
    return x[:2]


def arm_kinetic_energy(x: jax.Array, theta: ArmParams) -> jax.Array:
    """Kinetic energy ``q' H(q) q' / 2`` (scalar) of the state ``x`` (4,)."""
    q, qd = x[:2], x[2:]
    return 0.5 * qd @ arm_inertia(q, theta) @ qd


def arm_plant() -> ContinuousPlant:
    """The arm as a true plant: ``nx = 4``, ``m = 2`` (torques), ``ny = 2`` (y = q), ``nw = 2``."""
    return ContinuousPlant(nx=4, m=2, ny=2, rhs=arm_rhs, output=arm_output, nw=2)


def arm_sd_continuous(x0: jax.Array, theta: ArmParams) -> tuple[jax.Array, jax.Array]:
    """Continuous state-dependent form (96) frozen at ``x0``.

    Args:
      x0: (4,) state ``[q; q']`` at which ``H`` and ``C`` are evaluated.
      theta: :class:`ArmParams`.

    Returns:
      ``Ac`` (4, 4) ``[[0, I], [0, -H^-1 C]]`` and ``Bc`` (4, 2) ``[0; H^-1]``, with
      ``Ac x0 + Bc tau == arm_rhs(x0, tau, 0, theta)``.
    """
    q, qd = x0[:2], x0[2:]
    Hinv = _inv2(arm_inertia(q, theta))
    C = arm_coriolis(q, qd, theta)
    dtype = Hinv.dtype
    Z, I2 = jnp.zeros((2, 2), dtype), jnp.eye(2, dtype=dtype)
    Ac = jnp.block([[Z, I2], [Z, -Hinv @ C]])
    Bc = jnp.concatenate([Z, Hinv], axis=0)
    return Ac, Bc


def phi_functions_2x2(X, max_squarings: int = 4):
    """``exp(X)``, ``phi1(X) = sum X^j/(j+1)!`` and ``phi2(X) = sum X^j/(j+2)!`` of a (2, 2) ``X``.

    Scaling and squaring with a fixed operation count (16 2x2 products): ``phi2`` at
    ``Xs = X / 2^s``, ``s = clip(ceil(log2(||X||_1)), 0, max_squarings)``, by its degree-16
    Taylor polynomial (Paterson-Stockmeyer: 6 products), ``phi1 = I + Xs phi2``, then ``s`` masked
    doublings of two products each, ``phi2(2Y) = phi2/2 + phi1^2/4`` and
    ``phi1(2Y) = phi1 + Y phi1^2/2``, and finally ``exp = I + X phi1``. Truncation below
    ``1/19! ~ 8e-18`` (relative, ``||Xs||_1 <= 1``); NaN for ``||X||_1 > 2^max_squarings``.
    Returns three (2, 2) arrays.

    (2x2 products are cheap under ``vmap``; a batched 6x6 product, as in the generic ZOH
    ``expm``, costs ~40x more on XLA:CPU. Written as entry-wise scalar arithmetic instead, XLA
    fuses the whole chain into its consumers and re-evaluates it per use, which is slower still.)
    """
    dtype = X.dtype
    eye = jnp.eye(2, dtype=dtype)
    norm = jnp.max(jnp.sum(jnp.abs(X), axis=0))
    s = jnp.clip(jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300))), 0, max_squarings)
    Y = X * 0.5**s
    c = [1.0 / math.factorial(j + 2) for j in range(17)]
    Y2 = Y @ Y
    Y3 = Y2 @ Y
    Y4 = Y2 @ Y2

    def block(k):
        return c[k] * eye + c[k + 1] * Y + c[k + 2] * Y2 + c[k + 3] * Y3

    P = block(12) + c[16] * Y4
    P = block(8) + Y4 @ P
    P = block(4) + Y4 @ P
    p2 = block(0) + Y4 @ P
    p1 = eye + Y @ p2
    for i in range(max_squarings):
        on = i < s
        q = p1 @ p1
        p1n = p1 + 0.5 * (Y @ q)
        p2n = 0.5 * p2 + 0.25 * q
        p1 = jnp.where(on, p1n, p1)
        p2 = jnp.where(on, p2n, p2)
        Y = jnp.where(on, 2.0 * Y, Y)
    E = eye + Y @ p1
    ok = norm <= 2.0**max_squarings
    return tuple(jnp.where(ok, a, jnp.nan) for a in (E, p1, p2))


def arm_zoh(x0: jax.Array, theta: ArmParams, Ts: float) -> tuple[jax.Array, jax.Array]:
    """Exact ZOH of the frozen form (96) from its 2x2 blocks (the fast ``"zoh"`` path).

    With ``G = H^-1 C`` and ``X = -Ts G`` the block matrix ``[[0, I, 0], [0, -G, H^-1], [0, 0, 0]]``
    has the exponential ``[[I, Ts phi1(X), Ts^2 phi2(X) H^-1], [0, exp(X), Ts phi1(X) H^-1],
    [0, 0, I]]``, so ``A0 = [[I, Ts phi1], [0, exp(X)]]`` and ``B0 = [[Ts^2 phi2 H^-1];
    [Ts phi1 H^-1]]`` (:func:`phi_functions_2x2`). Equal to
    ``discretise(Ac, Bc, Ts, "zoh_expm")`` to rounding (tests).

    Returns ``A0`` (4, 4), ``B0`` (4, 2).
    """
    q, qd = x0[:2], x0[2:]
    Hinv = _inv2(arm_inertia(q, theta))
    G = Hinv @ arm_coriolis(q, qd, theta)
    E, p1, p2 = phi_functions_2x2(-Ts * G)
    dtype = E.dtype
    Z, I2 = jnp.zeros((2, 2), dtype), jnp.eye(2, dtype=dtype)
    A0 = jnp.block([[I2, Ts * p1], [Z, E]])
    B0 = jnp.concatenate([(Ts * Ts) * (p2 @ Hinv), Ts * (p1 @ Hinv)], axis=0)
    return A0, B0


def discretise(Ac: jax.Array, Bc: jax.Array, Ts: float, method: str) -> tuple[jax.Array, jax.Array]:
    """Discretise a frozen ``x' = Ac x + Bc u`` with ``u`` held over ``Ts``.

    Args:
      Ac: (n, n); Bc: (n, m); Ts: sample time (static float or scalar array).
      method: ``"zoh"`` / ``"zoh_expm"`` exact ZOH via ``expm([[Ac, Bc], [0, 0]] Ts)`` (the arm
        model's ``"zoh"`` uses the structured :func:`arm_zoh` instead); ``"euler"``
        ``(I + Ts Ac, Ts Bc)``; ``"rk4"`` one classical RK4 step of the frozen system (the degree-4
        Taylor truncation of the ZOH pair).

    Returns:
      ``A0`` (n, n), ``B0`` (n, m).
    """
    n, m = Bc.shape
    eye = jnp.eye(n, dtype=Ac.dtype)
    if method == "euler":
        return eye + Ts * Ac, Ts * Bc
    if method in ("zoh", "zoh_expm"):
        M = jnp.zeros((n + m, n + m), Ac.dtype).at[:n, :n].set(Ac).at[:n, n:].set(Bc)
        E = expm_fixed(M * Ts)  # fixed-cost expm (npgmv_jax.linalg): ~2x faster under vmap
        return E[:n, :n], E[:n, n:]
    if method == "rk4":
        F = Ts * Ac
        F2 = F @ F
        F3 = F2 @ F
        A0 = eye + F + F2 / 2.0 + F3 / 6.0 + F3 @ F / 24.0
        B0 = Ts * (eye + F / 2.0 + F2 / 6.0 + F3 / 24.0) @ Bc
        return A0, B0
    raise ValueError(f"discretisation: expected one of {DISCRETISATIONS}, got {method!r}")


def arm_model(Ts: float, discretisation: str = "zoh") -> StateDependentModel:
    """The controller's state-dependent arm model, form (96) discretised at ``Ts``.

    ``matrices(x0 (4,), u0_delayed (2,), p (0,), theta: ArmParams)`` returns ``SDMatrices`` with
    ``A0, B0`` the discretisation of ``Ac(x0), Bc(x0)``: ``"zoh"`` (exact, by the structured
    :func:`arm_zoh`: 2x2 entry-wise arithmetic, the fast path), ``"zoh_expm"`` (exact, by the
    6x6 :func:`npgmv_jax.linalg.expm_fixed`, the reference), ``"euler"`` or ``"rk4"`` (see
    :func:`discretise`); ``C0 = C0m = [I 0]`` (y = ym = q), ``E0 = E0m = 0`` and ``D0 = B0`` (the
    torque disturbance enters like the torque). ``u0_delayed`` and ``p`` are unused.

    Sizes: ``n0 = 4, m = 2, r = 2, rm = 2, nw0 = 2, n_p = 0``.
    """
    if (
        isinstance(Ts, bool)
        or not isinstance(Ts, (int, float, np.floating, np.integer))
        or not Ts > 0
    ):
        raise ValueError(f"Ts: expected a float > 0, got {Ts!r}")
    if discretisation not in DISCRETISATIONS:
        raise ValueError(
            f"discretisation: expected one of {DISCRETISATIONS}, got {discretisation!r}"
        )
    Ts = float(Ts)

    def matrices(x0, u0_delayed, p, theta):
        del u0_delayed, p
        if discretisation == "zoh":
            A0, B0 = arm_zoh(x0, theta, Ts)
        else:
            Ac, Bc = arm_sd_continuous(x0, theta)
            A0, B0 = discretise(Ac, Bc, Ts, discretisation)
        dtype = A0.dtype
        C0 = jnp.concatenate([jnp.eye(2, dtype=dtype), jnp.zeros((2, 2), dtype)], axis=1)
        E0 = jnp.zeros((2, 2), dtype)
        return SDMatrices(A0=A0, B0=B0, C0=C0, E0=E0, C0m=C0, E0m=E0, D0=B0)

    return StateDependentModel(
        n0=4,
        m=2,
        r=2,
        rm=2,
        nw0=2,
        matrices=matrices,
        n_p=0,
        name=f"two-link arm ({discretisation}, Ts={Ts:g})",
    )


# ---------------------------------------------------------------------------------------------
# Registry entry (``plant.kind: two_link_arm``)

from pydantic import BaseModel, ConfigDict, Field  # noqa: E402

from npgmv_jax.plants.base import Channel, ControllerModel, Plant, PlantSpec, register_plant  # noqa: E402

_ARM_RELATIVE_DEGREE = {"zoh": 1, "zoh_expm": 1, "rk4": 1, "euler": 2}


class ArmConfigParams(BaseModel):
    """The arm's physical parameters as a config writes them (Slotine & Li's data by default;
    ``de`` in degrees, the rest SI). Masses, lengths and inertias are > 0, frictions >= 0."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    m1: float = Field(1.0, gt=0, description="link 1 mass [kg]")
    l1: float = Field(1.0, gt=0, description="link 1 length [m]")
    me: float = Field(2.0, gt=0, description="link 2 + end-effector mass [kg]")
    de: float = Field(30.0, description="end-effector mass offset angle [deg]")
    I1: float = Field(0.12, gt=0, description="link 1 inertia [kg m^2]")
    lc1: float = Field(0.5, gt=0, description="joint 1 to link 1 centre of mass [m]")
    Ie: float = Field(0.25, gt=0, description="link 2 + end-effector inertia [kg m^2]")
    lce: float = Field(0.6, gt=0, description="joint 2 to link 2 centre of mass [m]")
    d1: float = Field(0.0, ge=0, description="joint 1 viscous friction [N m s]")
    d2: float = Field(0.0, ge=0, description="joint 2 viscous friction [N m s]")


def arm_theta_from_config(values) -> ArmParams:
    """Config-unit parameter values (``de`` in degrees) -> :class:`ArmParams` (jnp, vmappable)."""
    d = dict(values)
    out = {k: jnp.asarray(d[k]) for k in ArmParams._fields}
    out["de"] = jnp.deg2rad(out["de"])
    return ArmParams(**out)


def _arm_controller_model(Ts: float, discretisation: str) -> ControllerModel:
    return ControllerModel(
        arm_model(Ts, discretisation), None, _ARM_RELATIVE_DEGREE[discretisation]
    )


def build_arm(params: ArmConfigParams) -> Plant:
    """The two-link arm as a :class:`~npgmv_jax.plants.base.Plant` (angles shown in degrees)."""
    deg = 180.0 / math.pi
    return Plant(
        name="two_link_arm",
        inputs=(Channel("tau1", "N m"), Channel("tau2", "N m")),
        outputs=(
            Channel("q1", "rad", "deg", scale=deg),
            Channel("q2", "rad", "deg", scale=deg),
        ),
        disturbances=(Channel("w1", "N m"), Channel("w2", "N m")),
        theta=arm_theta_from_config,
        nominal=params.model_dump(),
        true_plant=lambda Ts: arm_plant(),
        controller_model=_arm_controller_model,
        discretisations=("zoh", "zoh_expm", "euler", "rk4"),
        initial_state=lambda y0: np.concatenate([np.asarray(y0, float), np.zeros(2)]),
        x_bound=(2 * math.pi, 2 * math.pi, 1e4, 1e4),
        u_bound=1e4,
        description="two-link planar robot arm of the paper's §8 (Slotine & Li's data)",
    )


ARM_SPEC = register_plant(
    PlantSpec(
        name="two_link_arm",
        params=ArmConfigParams,
        build=build_arm,
        description="two-link planar robot arm (paper §8; Slotine & Li's data), 2 torques -> 2 angles",
    )
)
