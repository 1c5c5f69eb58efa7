"""Small example plants that exercise what the arm does not.

1. **Lagged inverted pendulum** (SISO, discrete, open-loop unstable, nonlinear ``W1`` with memory),
   meant for a transport delay ``k >= 2``:

   - input subsystem ``W1`` (:func:`lag_saturation`): first-order actuator lag followed by a smooth
     saturation, ``s_w(t+1) = a s_w(t) + (1 - a) u(t)``, ``u0(t) = u_max tanh(s_w(t+1) / u_max)``
     (``u0(t)`` depends on ``u(t)`` directly, ``du0/du = (1 - a) sech^2 > 0``);
   - output subsystem ``W0`` (Euler-sampled pendulum about its upright position, ``y = angle``)::

         x1(t+1) = x1 + Ts x2
         x2(t+1) = x2 + Ts (w2 sin(x1) - c x2 + b u0(t-k) + zeta0)

     written exactly in state-dependent form with ``sin(x1) = sinc(x1) x1``:
     ``A0(x0) = [[1, Ts], [Ts w2 sinc(x1), 1 - Ts c]]``, ``B0 = [0; Ts b]``, ``D0 = [0; Ts]``,
     ``C0 = C0m = [1 0]``, ``E0 = E0m = 0``. At the nominal data ``rho(A0(0)) ≈ 1.18 > 1``.

   Two true plants (both :class:`DiscretePlant`): :func:`pendulum_plant` takes ``u0`` directly (the
   rollout applies ``W1`` and the delay), :func:`lagged_pendulum_plant` takes ``u`` and carries
   ``W1``'s state and the delay line in its own state, ``x = [x0 (2); s_w (1); u0(t-k..t-1) (k)]``.

2. **LTI examples with a through term** ``E0 != 0`` (for the PID / Smith-predictor identity of §9):
   :func:`siso_through_term_model` and :func:`mimo_through_term_model` (2x2). ``theta`` is an
   :class:`~npgmv_jax.model.SDMatrices` of constant matrices (:func:`lti_model`); nominal values
   from :func:`siso_through_term_nominal` / :func:`mimo_through_term_nominal`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

from npgmv_jax.model import InputSubsystem, SDMatrices, StateDependentModel
from npgmv_jax.simulate import DiscretePlant

# ---------------------------------------------------------------------------------------------
# Lagged inverted pendulum
# ---------------------------------------------------------------------------------------------


class PendulumParams(NamedTuple):
    """Parameters of the lagged inverted pendulum (scalar array leaves)."""

    w2: Any  # () g / l [1/s^2], > 0 makes the upright position unstable
    c: Any  # () viscous damping [1/s]
    b: Any  # () input gain
    a: Any  # () actuator-lag pole of W1, in [0, 1)
    u_max: Any  # () smooth saturation level of W1


def pendulum_nominal(dtype=None) -> PendulumParams:
    """Nominal data ``w2 = 4, c = 0.5, b = 1, a = 0.6, u_max = 2`` (``dtype=None``: JAX default)."""
    vals = dict(w2=4.0, c=0.5, b=1.0, a=0.6, u_max=2.0)
    return PendulumParams(**{k: jnp.asarray(v, dtype=dtype) for k, v in vals.items()})


def _check_Ts(Ts) -> float:
    if (
        isinstance(Ts, bool)
        or not isinstance(Ts, (int, float, np.floating, np.integer))
        or not Ts > 0
    ):
        raise ValueError(f"Ts: expected a float > 0, got {Ts!r}")
    return float(Ts)


def lag_saturation(m: int = 1) -> InputSubsystem:
    """``W1``: first-order lag then smooth saturation, per channel (state ``s_w`` (m,)).

    ``apply(theta, s_w (m,), u (m,)) -> (u0 (m,), s_w_next (m,))`` with
    ``s_w_next = a s_w + (1 - a) u`` and ``u0 = u_max tanh(s_w_next / u_max)``; ``theta`` is any
    pytree with scalar fields ``a`` and ``u_max`` (e.g. :class:`PendulumParams`).
    ``init(theta) -> zeros (m,)``.
    """
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
        raise ValueError(f"m: expected int >= 1, got {m!r}")

    def init(theta):
        return jnp.zeros((m,), jnp.result_type(theta.a))

    def apply(theta, s_w, u):
        s_next = theta.a * s_w + (1.0 - theta.a) * u
        u0 = theta.u_max * jnp.tanh(s_next / theta.u_max)
        return u0, s_next

    return InputSubsystem(init=init, apply=apply, name="lag+tanh saturation")


def _pendulum_matrices(Ts: float):
    def matrices(x0, u0_delayed, p, theta):
        del u0_delayed, p
        dtype = jnp.result_type(x0, theta.w2)
        one, zero = jnp.ones((), dtype), jnp.zeros((), dtype)
        sinc = jnp.sinc(x0[0] / jnp.pi)  # sin(x1) / x1, smooth at 0
        A0 = jnp.stack(
            [jnp.stack([one, Ts * one]), jnp.stack([Ts * theta.w2 * sinc, 1.0 - Ts * theta.c])]
        ).astype(dtype)
        B0 = jnp.stack([zero, Ts * theta.b]).astype(dtype).reshape(2, 1)
        D0 = jnp.stack([zero, Ts * one]).reshape(2, 1)
        C0 = jnp.array([[1.0, 0.0]], dtype)
        E0 = jnp.zeros((1, 1), dtype)
        return SDMatrices(A0=A0, B0=B0, C0=C0, E0=E0, C0m=C0, E0m=E0, D0=D0)

    return matrices


def pendulum_model(Ts: float = 0.1) -> StateDependentModel:
    """Controller model of the pendulum (exact SD form of :func:`pendulum_plant`).

    ``matrices(x0 (2,), u0_delayed (1,), p (0,), theta: PendulumParams) -> SDMatrices``;
    sizes ``n0 = 2, m = r = rm = nw0 = 1``. Use with ``input_subsystem=lag_saturation()`` and a
    delay ``k >= 2``.
    """
    Ts = _check_Ts(Ts)
    return StateDependentModel(
        n0=2,
        m=1,
        r=1,
        rm=1,
        nw0=1,
        matrices=_pendulum_matrices(Ts),
        name=f"inverted pendulum (Ts={Ts:g})",
    )


def _pendulum_step(Ts: float):
    def step(x0, u0, w, theta):
        x1, x2 = x0[0], x0[1]
        x2n = x2 + Ts * (theta.w2 * jnp.sin(x1) - theta.c * x2 + theta.b * u0[0] + w[0])
        return jnp.stack([x1 + Ts * x2, x2n])

    return step


def pendulum_plant(Ts: float = 0.1) -> DiscretePlant:
    """True pendulum driven by ``u0`` (after ``W1`` and the delay): ``nx = 2, m = ny = nw = 1``.

    ``step(x0 (2,), u0 (1,), w (1,), theta: PendulumParams)``, ``output = x0[:1]``. The rollout
    must apply ``W1`` and the transport delay itself.
    """
    Ts = _check_Ts(Ts)
    return DiscretePlant(
        nx=2, m=1, ny=1, step=_pendulum_step(Ts), output=lambda x, theta: x[:1], nw=1
    )


def lagged_pendulum_plant(Ts: float = 0.1, delay: int = 2) -> DiscretePlant:
    """True plant ``W0k W1``: the pendulum behind ``W1`` and a ``delay``-sample transport delay.

    State ``x = [x0 (2); s_w (1); u0(t-k), ..., u0(t-1) (k)]`` (``nx = 3 + k``), input ``u`` (1,),
    disturbance ``w`` (1,), output ``y = x0[0]``. One step: ``u0(t), s_w+ = W1(s_w, u(t))``, then
    ``x0+ = f(x0, u0(t-k), w)`` (``u0(t)`` itself when ``k = 0``), then the delay line shifts.
    Start from ``jnp.zeros(3 + k)`` (``W1`` at rest, plant at the upright position).
    """
    Ts = _check_Ts(Ts)
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise ValueError(f"delay: expected int >= 0, got {delay!r}")
    k = int(delay)
    f = _pendulum_step(Ts)
    w1 = lag_saturation(1)

    def step(x, u, w, theta):
        x0, s_w, buf = x[:2], x[2:3], x[3:]
        u0, s_next = w1.apply(theta, s_w, u)
        if k == 0:
            return jnp.concatenate([f(x0, u0, w, theta), s_next])
        x0n = f(x0, buf[:1], w, theta)
        return jnp.concatenate([x0n, s_next, buf[1:], u0])

    return DiscretePlant(nx=3 + k, m=1, ny=1, step=step, output=lambda x, theta: x[:1], nw=1)


# ---------------------------------------------------------------------------------------------
# LTI models with a through term
# ---------------------------------------------------------------------------------------------


def lti_model(n0: int, m: int, r: int, rm: int, nw0: int, name: str = "LTI") -> StateDependentModel:
    """An LTI ``StateDependentModel`` whose constant matrices are ``theta`` (an ``SDMatrices``).

    ``matrices(x0, u0_delayed, p, theta) -> theta`` (shapes as in ``SDMatrices`` for the sizes
    given), so the matrices are array leaves: vmap over samples, grad for tuning.
    """

    def matrices(x0, u0_delayed, p, theta):
        del x0, u0_delayed, p
        return SDMatrices(*(jnp.asarray(a) for a in theta))

    return StateDependentModel(n0=n0, m=m, r=r, rm=rm, nw0=nw0, matrices=matrices, name=name)


def siso_through_term_model() -> StateDependentModel:
    """SISO LTI model with a through term (``n0 = 2, m = r = rm = nw0 = 1``); theta: ``SDMatrices``.

    Nominal matrices in :func:`siso_through_term_nominal`.
    """
    return lti_model(2, 1, 1, 1, 1, name="SISO LTI with through term")


def siso_through_term_nominal(dtype=None) -> SDMatrices:
    """Stable SISO data: ``A0`` eigenvalues ``0.75 ± 0.13j``, ``E0 = 0.4`` (``1 + E0 != 0``)."""
    C0 = [[1.0, 0.5]]
    E0 = [[0.4]]
    mats = dict(
        A0=[[0.8, 0.2], [-0.1, 0.7]],
        B0=[[0.5], [1.0]],
        C0=C0,
        E0=E0,
        C0m=C0,
        E0m=E0,
        D0=[[0.1], [0.2]],
    )
    return SDMatrices(**{k: jnp.asarray(v, dtype=dtype) for k, v in mats.items()})


def mimo_through_term_model() -> StateDependentModel:
    """2x2 LTI model with an invertible through term (``n0 = 3, m = r = rm = nw0 = 2``).

    Nominal matrices in :func:`mimo_through_term_nominal`; theta: ``SDMatrices``.
    """
    return lti_model(3, 2, 2, 2, 2, name="2x2 LTI with through term")


def mimo_through_term_nominal(dtype=None) -> SDMatrices:
    """Stable, coupled 2x2 data; ``E0 = [[0.5, 0.1], [0.2, 0.4]]`` invertible."""
    B0 = [[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]
    C0 = [[1.0, 0.0, 0.5], [0.0, 1.0, 0.0]]
    E0 = [[0.5, 0.1], [0.2, 0.4]]
    mats = dict(
        A0=[[0.7, 0.1, 0.0], [0.0, 0.8, 0.1], [0.05, 0.0, 0.6]],
        B0=B0,
        C0=C0,
        E0=E0,
        C0m=C0,
        E0m=E0,
        D0=(0.1 * np.asarray(B0)).tolist(),
    )
    return SDMatrices(**{k: jnp.asarray(v, dtype=dtype) for k, v in mats.items()})


__all__ = [
    "PendulumParams",
    "pendulum_nominal",
    "lag_saturation",
    "pendulum_model",
    "pendulum_plant",
    "lagged_pendulum_plant",
    "lti_model",
    "siso_through_term_model",
    "siso_through_term_nominal",
    "mimo_through_term_model",
    "mimo_through_term_nominal",
]


# ---------------------------------------------------------------------------------------------
# Registry entry (``plant.kind: lagged_pendulum``)

import math  # noqa: E402

from pydantic import BaseModel, ConfigDict, Field  # noqa: E402

from npgmv_jax.plants.base import (  # noqa: E402
    Channel,
    ControllerModel,
    Plant,
    PlantSpec,
    register_plant,
)
from npgmv_jax.transforms import relative_degree  # noqa: E402


class LaggedPendulumConfigParams(BaseModel):
    """The lagged pendulum's data as a config writes them (the defaults are
    :func:`pendulum_nominal`'s) and its transport delay (samples; the example is meant for
    ``delay >= 2``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    w2: float = Field(4.0, gt=0, description="g / l [1/s^2] (> 0: upright position unstable)")
    c: float = Field(0.5, ge=0, description="viscous damping [1/s]")
    b: float = Field(1.0, gt=0, description="input gain [rad/s^2 per unit u0]")
    a: float = Field(0.6, ge=0, lt=1, description="actuator-lag pole of W1")
    u_max: float = Field(2.0, gt=0, description="smooth saturation level of W1")
    delay: int = Field(2, ge=0, description="transport delay [samples]")


def pendulum_theta_from_config(values) -> PendulumParams:
    """Config values -> :class:`PendulumParams` (jnp, vmappable; no unit conversion)."""
    d = dict(values)
    return PendulumParams(**{k: jnp.asarray(d[k]) for k in PendulumParams._fields})


def build_lagged_pendulum(params: LaggedPendulumConfigParams) -> Plant:
    """The lagged pendulum as a :class:`~npgmv_jax.plants.base.Plant`.

    True plant: :func:`lagged_pendulum_plant` with ``delay=0`` (pendulum behind ``W1``, state
    ``[x0; s_w]``); the transport delay is ``Plant.delay`` (the loop's delay line: ``W1`` is
    time-invariant, so delaying its input or its output is the same). Controller model:
    :func:`pendulum_model` (exact for the Euler-sampled true plant at the same ``Ts``, hence the
    single discretisation ``"exact"``) with ``W1 =`` :func:`lag_saturation`; its relative degree
    (computed: 2, ``C0 B0 = 0``, ``C0 A0 B0 = Ts^2 b``). Angle shown in degrees.
    """
    nominal = {k: float(getattr(params, k)) for k in PendulumParams._fields}

    def controller_model(Ts, discretisation):
        if discretisation != "exact":
            raise ValueError(f"discretisation: expected one of ('exact',), got {discretisation!r}")
        model = pendulum_model(Ts)
        z = jnp.zeros(2)
        mats = model.matrices(z, z[:1], z[:0], pendulum_theta_from_config(nominal))
        return ControllerModel(model, lag_saturation(1), relative_degree(mats))

    return Plant(
        name="lagged_pendulum",
        inputs=(Channel("u", ""),),
        outputs=(Channel("angle", "rad", "deg", scale=180.0 / math.pi),),
        disturbances=(Channel("w", "rad/s^2"),),
        theta=pendulum_theta_from_config,
        nominal=nominal,
        true_plant=lambda Ts: lagged_pendulum_plant(Ts, delay=0),
        controller_model=controller_model,
        discretisations=("exact",),
        initial_state=lambda y0: np.array([float(np.asarray(y0).reshape(-1)[0]), 0.0, 0.0]),
        x_bound=(math.pi, 1e3, 1e3),
        u_bound=1e4,
        delay=params.delay,
        description="inverted pendulum behind a lag + saturation actuator with a transport delay",
    )


LAGGED_PENDULUM_SPEC = register_plant(
    PlantSpec(
        name="lagged_pendulum",
        params=LaggedPendulumConfigParams,
        build=build_lagged_pendulum,
        description="SISO inverted pendulum behind a nonlinear actuator with memory (W1) and a "
        "transport delay",
    )
)

__all__ += [
    "LaggedPendulumConfigParams",
    "build_lagged_pendulum",
    "pendulum_theta_from_config",
]
