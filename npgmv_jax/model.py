"""Model layer (spec §1): state-dependent plant, disturbance model, weightings, augmented system.

Notation (fixed once for the package, the paper's symbols):

- ``x0`` plant state (n0), ``u0`` output of the input subsystem ``W1`` (m), ``k`` transport delay;
- ``y`` controlled output (r), ``ym`` measured output (rm), ``zm = ym + vm`` observation;
- ``xd`` LTI output-disturbance state (nd), ``xp`` error-weighting state (np), ``xi`` integrator (m or 0);
- ``Pc`` error weighting on ``e = r - y`` giving ``ep`` (re), ``Fc`` control weighting on ``v``;
- ``beta = 0``: absolute control, ``beta = 1``: incremental control (``Δu0`` enters the model).

The augmented state is ordered ``x = [x0; xd; xp; xi]`` (the paper orders ``[x0; xd; xi; xp]``; the
order is a convention). With ``beta = 0`` the integrator state is dropped (``ni = 0``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import jax.numpy as jnp
import numpy as np

PyTree = Any


class SDMatrices(NamedTuple):
    """State-dependent plant matrices, evaluated at ``(x0, u0(t-k), p, theta)`` (eqs (1)-(3))."""

    A0: Any  # (n0, n0)
    B0: Any  # (n0, m)
    C0: Any  # (r, n0)
    E0: Any  # (r, m)   through term of the controlled output
    C0m: Any  # (rm, n0)
    E0m: Any  # (rm, m)  through term of the measured output
    D0: Any  # (n0, nw0) process-noise input


@dataclass(frozen=True)
class StateDependentModel:
    """A state-dependent (LPV) output subsystem ``W0k`` (spec §1, eqs (1)-(3)).

    Attributes:
      n0, m, r, rm, nw0: sizes of ``x0``, ``u0``, ``y``, ``ym`` and of the process noise ``zeta0``.
      matrices: pure JAX function ``(x0 (n0,), u0_delayed (m,), p (n_p,), theta) -> SDMatrices``.
      n_p: number of known scheduling variables ``p``.
      name: label for reports.
    """

    n0: int
    m: int
    r: int
    rm: int
    nw0: int
    matrices: Callable[..., SDMatrices]
    n_p: int = 0
    name: str = ""

    def __post_init__(self):
        for fname in ("n0", "m", "r", "rm", "nw0", "n_p"):
            val = getattr(self, fname)
            lo = 0 if fname in ("nw0", "n_p") else 1
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
                raise ValueError(f"model.{fname}: expected int >= {lo}, got {val!r}")
        if not callable(self.matrices):
            raise ValueError(f"model.matrices: expected a callable, got {self.matrices!r}")


class Disturbance(NamedTuple):
    """LTI output-disturbance model ``xd(t+1) = Ad xd + Dd w``, ``y += Cd xd``, ``ym += Cdm xd``."""

    Ad: Any  # (nd, nd)
    Dd: Any  # (nd, nw)
    Cd: Any  # (r, nd)
    Cdm: Any  # (rm, nd)


class ErrorWeighting(NamedTuple):
    """Error weighting ``Pc`` (eqs (8),(9)): ``xp+ = Ap xp + Bp e``, ``ep = Cp xp + Ep e``."""

    Ap: Any  # (np, np)
    Bp: Any  # (np, r)
    Cp: Any  # (re, np)
    Ep: Any  # (re, r)


class ControlWeighting(NamedTuple):
    """Linear dynamic control weighting ``Fc(z^-1) = F0 + F1(z^-1)`` on the controller output ``v``.

    ``f(t) = Cf xf(t) + F0 v(t)``, ``xf(t+1) = Af xf(t) + Bf v(t)`` (so ``F1`` has at least one delay).
    """

    Af: Any  # (nf, nf)
    Bf: Any  # (nf, m)
    Cf: Any  # (m, nf)
    F0: Any  # (m, m)


@dataclass(frozen=True)
class InputSubsystem:
    """Nonlinear input subsystem ``W1`` (a stateful operator ``u -> u0``), spec §1.

    Attributes:
      init: ``theta -> s_w`` initial internal state (any pytree; may be empty ``()``).
      apply: ``(theta, s_w, u (m,)) -> (u0 (m,), s_w_next)``; pure, differentiable in ``u``.
      name: label.
    """

    init: Callable[[PyTree], PyTree]
    apply: Callable[[PyTree, PyTree, Any], tuple[Any, PyTree]]
    name: str = "W1"
    is_identity: bool = field(default=False)


def identity_input() -> InputSubsystem:
    """``W1 = I``."""
    return InputSubsystem(init=lambda theta: (), apply=lambda theta, s, u: (u, s), name="I",
                          is_identity=True)
