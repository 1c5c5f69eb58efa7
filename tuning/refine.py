"""Gradient refinement of continuous tuning parameters with optax (beyond the paper: docs/algorithm.md).

The tuned parameters (weights, scalings: all positive) are optimised in log space,
``z = log(params)``: the optimiser updates ``z`` and the losses see ``params = exp(z)``. This
keeps them positive and makes a step a relative change, whatever their scale. With
``log_scale=False`` the pytree is optimised as is.

Per iteration ``i`` (params ``p_i``) the history records the training loss ``L_train(p_i)`` (and
its gradient norm, in the optimised coordinates) and the held-out loss ``L_heldout(p_i)``; the
held-out loss is evaluated in its own jitted function and never differentiated. The update step
(value, gradient, optax update) is jitted once and reused for every iteration. After ``steps``
updates the final point is evaluated too, so the history has ``steps + 1`` entries when nothing
goes wrong. The best point by *training* loss is kept (selection on held-out would leak it into
training). A non-finite training loss or gradient stops the loop gracefully: the offending
iteration is recorded, no update from it is applied, and the result says why it stopped.

Validation guard (``validate``): a callback ``validate(i, params) -> StepCheck`` called at every
iteration before its training loss and gradient may veto the point. The start (``i = 0``) is the
reference and is never vetoed. A vetoed iteration ``i > 0`` ends the loop (status ``"vetoed"``);
its gradient is not computed (its training loss is recorded as NaN) and no update from it is
applied. The callback decides what worsening means (e.g. a validation objective above the
last accepted point's by more than a tolerance, new divergences, a spectral radius above a
bound). Which accepted point is returned (``select``): ``"best_train"`` (default: the lowest
training loss among the accepted iterations) or ``"last_accepted"`` (the point the loop stopped
at: every accepted step kept the validation loss within the callback's tolerance of the previous
accepted point). Each check's ``value`` and ``info`` are recorded per iteration.

Forward mode (:func:`forward_mode`): for a handful of parameters the gradient of a rollout loss is
best computed by ``jax.jacfwd`` (memory O(1) in the rollout length; a diverged, frozen sample
contributes an exact zero where reverse mode through ``jnp.where`` makes NaN of its non-finite
intermediate values). The wrapper makes such a loss usable wherever a reverse-mode gradient is
asked for (``jax.grad``, ``value_and_grad``), optionally with auxiliary outputs (``has_aux``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

__all__ = [
    "OPTIMIZERS",
    "RefineResult",
    "StepCheck",
    "forward_mode",
    "from_log",
    "log_scaled",
    "make_schedule",
    "refine",
    "to_log",
]

OPTIMIZERS: dict[str, Callable[..., optax.GradientTransformation]] = {
    "adam": optax.adam,
    "adamw": optax.adamw,
    "sgd": optax.sgd,
    "rmsprop": optax.rmsprop,
}
"""Optimizer names accepted by :func:`refine` (each called as ``factory(learning_rate)``)."""

_SCHEDULE_FIELDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # kind: (required, optional)
    "constant": (("value",), ()),
    "cosine": (("init_value",), ("decay_steps", "alpha")),
    "exponential": (("init_value", "decay_rate"), ("transition_steps", "end_value", "staircase")),
}


def to_log(params: Any) -> Any:
    """``log`` of every leaf (they must be > 0)."""
    return jax.tree_util.tree_map(jnp.log, params)


def from_log(z: Any) -> Any:
    """``exp`` of every leaf."""
    return jax.tree_util.tree_map(jnp.exp, z)


def log_scaled(loss: Callable[[Any], jax.Array]) -> Callable[[Any], jax.Array]:
    """``z -> loss(exp(z))``: the function :func:`refine` differentiates when ``log_scale``."""
    return lambda z: loss(from_log(z))


def _float_field(where: str, v: Any, *, positive: bool = False, lo: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{where}: expected a finite float, got {v!r}")
    if positive and v <= 0:
        raise ValueError(f"{where}: expected a float > 0, got {v!r}")
    if lo is not None and v < lo:
        raise ValueError(f"{where}: expected a float >= {lo}, got {v!r}")
    return float(v)


def _int_field(where: str, v: Any, *, lo: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
        raise ValueError(f"{where}: expected int >= {lo}, got {v!r}")
    return int(v)


def make_schedule(
    learning_rate: float | Mapping[str, Any] | optax.Schedule, steps: int
) -> optax.Schedule:
    """Build an optax schedule from a float, a config mapping or a callable.

    Config mappings (as from YAML)::

        {"kind": "constant", "value": 1e-2}
        {"kind": "cosine", "init_value": 1e-2, "decay_steps": steps, "alpha": 0.0}
        {"kind": "exponential", "init_value": 1e-2, "decay_rate": 0.5,
         "transition_steps": 100, "end_value": None, "staircase": False}

    Args:
      learning_rate: float > 0, mapping as above, or a callable ``step -> lr``.
      steps: total number of optimisation steps (default ``decay_steps`` of the cosine schedule;
        ``transition_steps`` defaults to ``steps``).

    Returns:
      a callable ``count -> learning rate``.
    """
    where = "refine.learning_rate"
    if callable(learning_rate):
        return learning_rate
    if not isinstance(learning_rate, Mapping):
        return optax.constant_schedule(_float_field(where, learning_rate, positive=True))
    cfg = dict(learning_rate)
    kind = cfg.pop("kind", None)
    if kind not in _SCHEDULE_FIELDS:
        raise ValueError(f"{where}.kind: expected one of {list(_SCHEDULE_FIELDS)}, got {kind!r}")
    required, optional = _SCHEDULE_FIELDS[kind]
    for f in cfg:
        if f not in required and f not in optional:
            raise ValueError(
                f"{where}.{f}: unknown field for kind {kind!r} "
                f"(allowed: {sorted((*required, *optional))})"
            )
    for f in required:
        if f not in cfg:
            raise ValueError(f"{where}.{f}: required for kind {kind!r}")
    if kind == "constant":
        return optax.constant_schedule(_float_field(f"{where}.value", cfg["value"], positive=True))
    init = _float_field(f"{where}.init_value", cfg["init_value"], positive=True)
    if kind == "cosine":
        decay_steps = _int_field(f"{where}.decay_steps", cfg.get("decay_steps", steps))
        alpha = _float_field(f"{where}.alpha", cfg.get("alpha", 0.0), lo=0.0)
        if alpha > 1:
            raise ValueError(f"{where}.alpha: expected a float in [0, 1], got {alpha!r}")
        return optax.cosine_decay_schedule(init, decay_steps, alpha)
    # exponential
    rate = _float_field(f"{where}.decay_rate", cfg["decay_rate"], positive=True)
    transition = _int_field(f"{where}.transition_steps", cfg.get("transition_steps", steps))
    end = cfg.get("end_value")
    if end is not None:
        end = _float_field(f"{where}.end_value", end, positive=True)
    staircase = cfg.get("staircase", False)
    if not isinstance(staircase, bool):
        raise ValueError(f"{where}.staircase: expected a bool, got {staircase!r}")
    return optax.exponential_decay(init, transition, rate, staircase=staircase, end_value=end)


def forward_mode(
    f: Callable[..., Any], template: Any, *, has_aux: bool = False
) -> Callable[..., Any]:
    """``f(params, *args)`` (-> scalar, or ``(scalar, aux)`` with ``has_aux``) with its reverse-mode
    derivative in ``params`` computed by forward mode (``jax.jacfwd`` over the flattened pytree,
    shaped like ``template``); see the module docstring. ``aux`` and ``args`` (data, e.g. samples)
    are passed through, not differentiated (zero cotangents)."""
    _, unravel = ravel_pytree(template)

    @jax.custom_vjp
    def g(p, *args):
        return f(p, *args)

    def g_fwd(p, *args):
        v, _ = ravel_pytree(p)
        fv = lambda u: f(unravel(u), *args)  # noqa: E731
        if has_aux:
            jac, out = jax.jacfwd(lambda u: (lambda y: (y[0], y))(fv(u)), has_aux=True)(v)
        else:
            jac, out = jax.jacfwd(lambda u: (lambda y: (y, y))(fv(u)), has_aux=True)(v)
        return out, (jac, args)

    def g_bwd(res, ct):
        jac, args = res
        ct = ct[0] if has_aux else ct
        return (unravel(ct * jac), *(jax.tree_util.tree_map(_zero_ct, a) for a in args))

    g.defvjp(g_fwd, g_bwd)
    return g


def _zero_ct(x):
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return jnp.zeros_like(x)
    return np.zeros(x.shape, jax.dtypes.float0)


class StepCheck(NamedTuple):
    """A validation callback's verdict on one refinement iteration (see the module docstring)."""

    value: float  # validation loss at the point (recorded; NaN if none)
    accept: bool  # False: veto (ignored at the start, i = 0)
    reason: str = ""  # why it was vetoed
    info: Mapping | None = None  # further values recorded for the iteration (JSON-able)


@dataclass(frozen=True)
class RefineResult:
    """Outcome of :func:`refine`; arrays have one entry per evaluated iteration (K)."""

    train_loss: np.ndarray  # (K,) L_train(p_i)
    heldout_loss: np.ndarray  # (K,) L_heldout(p_i) (never differentiated; may be NaN)
    grad_norm: np.ndarray  # (K,) global norm of d L_train / d z at p_i
    learning_rate: np.ndarray  # (K,) schedule value used for the update from p_i
    best_params: Any  # params (positive scale if log_scale) with the lowest finite train loss
    best_iteration: int  # index into the arrays above
    best_train_loss: float
    best_heldout_loss: float  # held-out loss at best_params
    final_params: Any  # params of the last evaluated iteration
    status: str  # "completed" | "non_finite" | "vetoed"
    message: str  # human-readable reason the loop ended
    validation: np.ndarray | None = None  # (K,) StepCheck values (validate given)
    accepted: np.ndarray | None = None  # (K,) bool: the point was accepted (validate given)
    checks: list | None = None  # (K,) the StepCheck of every iteration (validate given)
    aux: list | None = None  # (K,) the training loss's aux output per iteration (has_aux)

    @property
    def n_iterations(self) -> int:
        return int(self.train_loss.shape[0])


def _as_float(x: Any) -> jax.Array:
    x = jnp.asarray(x)
    return x if jnp.issubdtype(x.dtype, jnp.floating) else x.astype(jnp.result_type(float))


def _strong(tree: Any) -> Any:
    """Drop weak types so that the jitted step sees the same input types every iteration."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), tree)


def _finite_tree(tree: Any) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))


def _transform(learning_rate, steps, optimizer, clip_norm):
    schedule = make_schedule(learning_rate, max(steps, 1))
    if isinstance(optimizer, str):
        if optimizer not in OPTIMIZERS:
            raise ValueError(
                f"refine.optimizer: expected one of {list(OPTIMIZERS)}, got {optimizer!r}"
            )
        factory = OPTIMIZERS[optimizer]
    elif callable(optimizer):
        factory = optimizer
    else:
        raise ValueError(f"refine.optimizer: expected a name or a factory, got {optimizer!r}")
    tx = factory(schedule)
    if clip_norm is not None:
        tx = optax.chain(
            optax.clip_by_global_norm(_float_field("refine.clip_norm", clip_norm, positive=True)),
            tx,
        )
    return schedule, tx


def _start(params0, log_scale: bool):
    """``(z0, to_params)``: the optimised coordinates of ``params0`` and their inverse map."""
    if log_scale:
        bad = [
            jax.tree_util.keystr(p)
            for p, x in jax.tree_util.tree_flatten_with_path(params0)[0]
            if not bool(jnp.all(jnp.asarray(x) > 0))
        ]
        if bad:
            raise ValueError(
                f"refine.params0: log_scale needs every leaf > 0; not so for {', '.join(bad)}"
            )
        return _strong(to_log(jax.tree_util.tree_map(_as_float, params0))), from_log
    return _strong(jax.tree_util.tree_map(_as_float, params0)), (lambda z: z)


def _host_aux(aux):
    return jax.tree_util.tree_map(lambda x: np.asarray(x).tolist(), aux)


def refine(
    loss_train: Callable[[Any], jax.Array],
    loss_heldout: Callable[[Any], jax.Array] | None,
    params0: Any,
    *,
    steps: int,
    learning_rate: float | Mapping[str, Any] | optax.Schedule = 1e-2,
    optimizer: str | Callable[..., optax.GradientTransformation] = "adam",
    log_scale: bool = True,
    clip_norm: float | None = None,
    validate: Callable[[int, Any], StepCheck] | None = None,
    select: str = "best_train",
    has_aux: bool = False,
    batch: Callable[[int, Any], Any] | None = None,
) -> RefineResult:
    """Minimise ``loss_train`` over a pytree of (log-scaled) parameters with optax.

    Args:
      loss_train: ``params -> scalar`` training loss (e.g. robust objective over training
        samples of a differentiable rollout); differentiated. With ``has_aux`` it returns
        ``(scalar, aux)`` and ``aux`` (e.g. divergence counts) is recorded per iteration.
      loss_heldout: ``params -> scalar`` held-out loss, evaluated at every iteration, never
        differentiated; ``None`` records NaN.
      params0: initial pytree of parameters (every leaf > 0 when ``log_scale``).
      steps: number of optimiser updates (>= 0).
      learning_rate: float, schedule config mapping (see :func:`make_schedule`) or callable.
      optimizer: ``"adam" | "adamw" | "sgd" | "rmsprop"`` or a factory ``lr -> optax transform``.
      log_scale: optimise ``z = log(params)`` (default) instead of ``params``.
      clip_norm: if given, clip the gradient to this global norm before the optimiser.
      validate: optional ``(i, params) -> StepCheck`` guard (module docstring); called on the
        host at every iteration, before the training loss.
      select: ``"best_train"`` or ``"last_accepted"``: which accepted iteration is returned.
      batch: optional ``(i, params) -> data`` (host) giving the data of iteration ``i``'s training
        loss, then called as ``loss_train(params, data)`` (fixed shapes: one compile), e.g. the
        samples in a CVaR's tail with their weights; called after ``validate``.

    Returns:
      :class:`RefineResult` (history on the host as NumPy arrays; params as JAX arrays).
    """
    steps = _int_field("refine.steps", steps, lo=0)
    if select not in ("best_train", "last_accepted"):
        raise ValueError(f"refine.select: expected 'best_train' or 'last_accepted', got {select!r}")
    schedule, tx = _transform(learning_rate, steps, optimizer, clip_norm)
    z0, to_params = _start(params0, log_scale)
    update = _update_step(loss_train, to_params, tx, has_aux, batch is not None)
    heldout = None
    if loss_heldout is not None:
        heldout = jax.jit(lambda z: loss_heldout(to_params(z)))
    hooks = {"validate": validate, "batch": batch, "has_aux": has_aux, "select": select}
    return _loop(update, heldout, tx, z0, to_params, schedule, steps, hooks)


def _update_step(loss_train, to_params, tx, has_aux: bool, with_data: bool):
    """The jitted ``(z, opt_state, data) -> (z', state', loss, grad norm, aux)``."""
    f_train = lambda z, data: (  # noqa: E731
        loss_train(to_params(z), data) if with_data else loss_train(to_params(z))
    )

    @jax.jit
    def update(z, opt_state, data):
        (loss, aux), g = jax.value_and_grad(
            f_train if has_aux else (lambda z, d: (f_train(z, d), None)), has_aux=True
        )(z, data)
        gnorm = optax.tree.norm(g)
        ok = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        updates, new_state = tx.update(g, opt_state, z)
        new_z = optax.apply_updates(z, updates)
        # a non-finite step is not applied (the Python loop stops on it anyway)
        new_z = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new_z, z)
        return new_z, new_state, loss, gnorm, aux

    return update


def _loop(update, heldout, tx, z0, to_params, schedule, steps, hooks):
    """The optimisation loop of :func:`refine` (history, guard, stopping rules)."""
    validate, batch, select = hooks["validate"], hooks["batch"], hooks["select"]
    opt_state = _strong(tx.init(z0))  # fixed (non-weak) types: the step compiles once
    z = z0
    h = {"tr": [], "ho": [], "gn": [], "lr": [], "aux": [], "checks": []}
    best_i, best_loss, best_z = -1, math.inf, z0
    status, message = "completed", f"completed {steps} steps"
    for i in range(steps + 1):
        h["ho"].append(float(heldout(z)) if heldout is not None else math.nan)
        h["lr"].append(float(schedule(i)))
        if validate is not None:
            check = validate(i, to_params(z))
            h["checks"].append(check)
            if i > 0 and not check.accept:  # the vetoed point's gradient is not computed
                for k in ("tr", "gn"):
                    h[k].append(math.nan)
                h["aux"].append(None)
                status = "vetoed"
                message = f"vetoed at iteration {i} ({check.reason}); best iteration {best_i}"
                break
        data = batch(i, to_params(z)) if batch is not None else None
        new_z, new_state, loss, gnorm, aux = update(z, opt_state, data)
        loss_f, gnorm_f = float(loss), float(gnorm)
        h["tr"].append(loss_f)
        h["gn"].append(gnorm_f)
        h["aux"].append(_host_aux(aux) if hooks["has_aux"] else None)
        if not (math.isfinite(loss_f) and math.isfinite(gnorm_f)):
            what = "loss" if not math.isfinite(loss_f) else "gradient"
            status = "non_finite"
            message = (
                f"stopped at iteration {i}: non-finite training {what} "
                f"(loss={loss_f}, grad_norm={gnorm_f}); best iteration {best_i}"
            )
            break
        if loss_f < best_loss or (select == "last_accepted" and validate is not None):
            best_i, best_loss, best_z = i, loss_f, z
        if i == steps:
            break
        if not _finite_tree(new_z):  # e.g. overflow in the optimiser itself; not applied
            status = "non_finite"
            message = (
                f"stopped after iteration {i}: the update produced non-finite parameters; "
                f"best iteration {best_i}"
            )
            break
        z, opt_state = new_z, new_state
    return _result(h, best_i, best_loss, best_z, z, to_params, status, message, validate)


def _result(h, best_i, best_loss, best_z, final_z, to_params, status, message, validate):
    checks = h["checks"] if validate is not None else None
    return RefineResult(
        train_loss=np.asarray(h["tr"]),
        heldout_loss=np.asarray(h["ho"]),
        grad_norm=np.asarray(h["gn"]),
        learning_rate=np.asarray(h["lr"]),
        best_params=to_params(best_z),
        best_iteration=best_i,
        best_train_loss=best_loss,
        best_heldout_loss=h["ho"][best_i] if best_i >= 0 else math.nan,
        final_params=to_params(final_z),
        status=status,
        message=message,
        validation=None if checks is None else np.asarray([float(c.value) for c in checks]),
        accepted=None
        if checks is None
        else np.asarray([bool(c.accept) or k == 0 for k, c in enumerate(checks)]),
        checks=checks,
        aux=h["aux"] if any(a is not None for a in h["aux"]) else None,
    )
