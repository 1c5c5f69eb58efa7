"""True-plant types and fixed-step integrators for simulation (design.md, "True plants").

A true plant is what a closed-loop rollout advances one sample ``Ts`` at a time:

- :class:`ContinuousPlant` ``x' = rhs(x, u, w, theta)``, integrated by classical RK4 with
  ``substeps`` sub-steps per sample; ``u`` and ``w`` are held over the sample (zero-order hold);
- :class:`DiscretePlant` ``x(t+1) = step(x(t), u(t), w(t), theta)``.

Both give the controlled output ``y = output(x, theta)``. Everything here is pure and jittable;
``theta`` is a pytree of array leaves (vmap over Monte-Carlo samples, grad for tuning), the
callables and ``substeps`` are static.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

PyTree = Any


def _check_sizes(obj, names_lo: tuple[tuple[str, int], ...], callables: tuple[str, ...]):
    kind = type(obj).__name__
    for fname, lo in names_lo:
        val = getattr(obj, fname)
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
            raise ValueError(f"{kind}.{fname}: expected int >= {lo}, got {val!r}")
    for fname in callables:
        if not callable(getattr(obj, fname)):
            raise ValueError(f"{kind}.{fname}: expected a callable, got {getattr(obj, fname)!r}")


@dataclass(frozen=True)
class ContinuousPlant:
    """Continuous-time true plant, integrated by RK4 with ZOH on ``u`` and ``w``.

    Attributes:
      nx, m, ny: sizes of the state ``x``, input ``u`` and controlled output ``y``.
      rhs: ``(x (nx,), u (m,), w (nw,), theta) -> xdot (nx,)``; ``w`` is a process/torque
        disturbance held over the sample.
      output: ``(x (nx,), theta) -> y (ny,)``.
      nw: size of ``w`` (0: pass an empty ``(0,)`` array).
    """

    nx: int
    m: int
    ny: int
    rhs: Callable[[Any, Any, Any, PyTree], Any]
    output: Callable[[Any, PyTree], Any]
    nw: int = 0

    def __post_init__(self):
        _check_sizes(self, (("nx", 1), ("m", 1), ("ny", 1), ("nw", 0)), ("rhs", "output"))


@dataclass(frozen=True)
class DiscretePlant:
    """Discrete-time true plant ``x(t+1) = step(x, u, w, theta)``.

    Attributes:
      nx, m, ny: sizes of the state ``x``, input ``u`` and controlled output ``y``.
      step: ``(x (nx,), u (m,), w (nw,), theta) -> x_next (nx,)``.
      output: ``(x (nx,), theta) -> y (ny,)``.
      nw: size of ``w`` (0: pass an empty ``(0,)`` array).
    """

    nx: int
    m: int
    ny: int
    step: Callable[[Any, Any, Any, PyTree], Any]
    output: Callable[[Any, PyTree], Any]
    nw: int = 0

    def __post_init__(self):
        _check_sizes(self, (("nx", 1), ("m", 1), ("ny", 1), ("nw", 0)), ("step", "output"))


def _check_substeps(substeps) -> int:
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise ValueError(f"substeps: expected a static int >= 1, got {substeps!r}")
    return int(substeps)


def rk4_step(
    rhs: Callable[[Any, Any, Any, PyTree], Any],
    x: jax.Array,
    u: jax.Array,
    w: jax.Array,
    theta: PyTree,
    dt,
    substeps: int = 1,
) -> jax.Array:
    """Advance ``x' = rhs(x, u, w, theta)`` over one sample ``dt`` by classical RK4.

    ``u`` and ``w`` are held constant over the sample (zero-order hold); the sample is split into
    ``substeps`` equal RK4 steps of ``h = dt / substeps`` (global error ``O(h^4)``).

    Args:
      rhs: ``(x (nx,), u (m,), w (nw,), theta) -> xdot (nx,)``, pure JAX.
      x: (nx,) state at the start of the sample.
      u: (m,) input held over the sample.
      w: (nw,) disturbance held over the sample.
      theta: parameter pytree passed to ``rhs``.
      dt: sample time (Python float or scalar array; may be traced, differentiable).
      substeps: static number of RK4 steps per sample (>= 1).

    Returns:
      (nx,) state at the end of the sample, dtype of ``x``.
    """
    n_sub = _check_substeps(substeps)
    x = jnp.asarray(x)
    h = (jnp.asarray(dt) / n_sub).astype(x.dtype)

    def one(xk):
        k1 = rhs(xk, u, w, theta)
        k2 = rhs(xk + (0.5 * h) * k1, u, w, theta)
        k3 = rhs(xk + (0.5 * h) * k2, u, w, theta)
        k4 = rhs(xk + h * k3, u, w, theta)
        return (xk + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)).astype(x.dtype)

    if n_sub == 1:
        return one(x)
    return jax.lax.fori_loop(0, n_sub, lambda _, xk: one(xk), x)


def plant_step(
    plant: ContinuousPlant | DiscretePlant,
    theta: PyTree,
    x: jax.Array,
    u: jax.Array,
    w: jax.Array,
    dt=None,
    substeps: int = 1,
) -> jax.Array:
    """One sample of a true plant: RK4 (``substeps`` per sample, ZOH) or the discrete map.

    Args:
      plant: a :class:`ContinuousPlant` or :class:`DiscretePlant` (static).
      theta: plant parameter pytree.
      x: (nx,) state at time t.
      u: (m,) input applied over [t, t+1).
      w: (nw,) disturbance over [t, t+1).
      dt: sample time ``Ts``; required for a continuous plant, ignored for a discrete one.
      substeps: RK4 sub-steps per sample (continuous plant only).

    Returns:
      (nx,) state at time t+1.
    """
    if isinstance(plant, DiscretePlant):
        return plant.step(x, u, w, theta)
    if isinstance(plant, ContinuousPlant):
        if dt is None:
            raise ValueError("dt: a ContinuousPlant needs the sample time dt, got None")
        return rk4_step(plant.rhs, x, u, w, theta, dt, substeps)
    raise ValueError(f"plant: expected a ContinuousPlant or DiscretePlant, got {type(plant)!r}")
