"""Typed protocols: what :class:`~npgmv_jax.closed_loop.ClosedLoop` relies on in a controller.

A controller for the closed loop is any object with

- ``preview_length`` (int): rows of the reference preview a step needs (``k + N + 1`` for NPGMV,
  1 for the PID baseline);
- ``init(params, **init_kwargs) -> state``;
- ``step(params, state, observation, r_preview) -> (u (m,), state, diagnostics)`` with
  ``diagnostics`` satisfying :class:`StepDiagnostics`;
- ``correct_applied``: either ``None`` (the controller takes no anti-windup information) or
  ``(params, state, u_applied (m,)) -> state``, called with the actuator-limited control.

``npgmv_jax.control.Controller`` (NPGMV / GPC) and ``npgmv_jax.baselines.PIDController`` satisfy
it; ``isinstance(obj, LoopController)`` checks that the members exist (``typing`` protocols are
structural: a type checker checks the signatures).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class StepDiagnostics(Protocol):
    """The per-step diagnostics fields the closed loop reads (scalars per sample)."""

    @property
    def residual(self) -> Any:
        """() optimality residual of the step (0 when the controller solves nothing)."""
        ...

    @property
    def qp_status(self) -> Any:
        """() int32 QP status: 0 solved or unconstrained, 1 iteration budget, 2 failed."""
        ...

    @property
    def max_violation(self) -> Any:
        """() hard-constraint violation of the applied plan (0 when unconstrained)."""
        ...

    @property
    def status(self) -> Any:
        """() int32 health bit flags (``npgmv_jax.control.health.STATUS_BITS``; 0 healthy)."""
        ...


@runtime_checkable
class LoopController(Protocol):
    """A controller :class:`~npgmv_jax.closed_loop.ClosedLoop` can run (see the module docstring)."""

    @property
    def preview_length(self) -> int: ...

    @property
    def correct_applied(self) -> Callable[[Any, Any, Any], Any] | None: ...

    def init(self, params: Any, **init_kwargs: Any) -> Any: ...

    def step(self, params: Any, state: Any, observation: Any, r_preview: Any) -> tuple: ...


def missing_members(obj) -> list[str]:
    """Names of the :class:`LoopController` members ``obj`` lacks (for error messages)."""
    return [
        name
        for name in ("preview_length", "correct_applied", "init", "step")
        if not hasattr(obj, name)
    ]
