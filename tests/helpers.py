"""Shared test helpers: one ``tree_allclose``, small test models, independent reference loops.

Nothing here calls the engine's augmentation or prediction code: the references below are written
from the plant equations of docs/algorithm.md §2 directly, so the tests compare two independent implementations.
"""

from __future__ import annotations

import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from experiments.execution import without_device_count
from npgmv_jax.model import InputSubsystem, SDMatrices, StateDependentModel

# ---------------------------------------------------------------------------------------------
# Comparison
# ---------------------------------------------------------------------------------------------


def subprocess_env(**extra: str) -> dict[str, str]:
    """This process's environment for a subprocess: the test run's XLA flags (tests/conftest.py)
    without a forced host device count, plus ``extra``."""
    env = dict(os.environ, XLA_FLAGS=without_device_count(os.environ.get("XLA_FLAGS", "")))
    env.update(extra)
    return env


def tree_max_abs_diff(a, b) -> float:
    """Largest absolute difference over all leaves of two pytrees of the same structure."""
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    if ta != tb:
        raise AssertionError(f"tree structures differ: {ta} vs {tb}")
    out = 0.0
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        if x.shape != y.shape:
            raise AssertionError(f"leaf shapes differ: {x.shape} vs {y.shape}")
        if x.size:
            out = max(out, float(np.max(np.abs(x - y))))
    return out


def tree_allclose(a, b, *, atol: float = 0.0, rtol: float = 0.0) -> bool:
    """``True`` when every leaf pair satisfies ``|a - b| <= atol + rtol |b|``.

    Structure or shape mismatches raise ``AssertionError`` (never a silent ``False``).
    """
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    if ta != tb:
        raise AssertionError(f"tree structures differ: {ta} vs {tb}")
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        if x.shape != y.shape:
            raise AssertionError(f"leaf shapes differ: {x.shape} vs {y.shape}")
        if not np.all(np.abs(x - y) <= atol + rtol * np.abs(y)):
            return False
    return True


# ---------------------------------------------------------------------------------------------
# Test models
# ---------------------------------------------------------------------------------------------


class SDTheta(NamedTuple):
    """Parameters of :func:`sd_test_model` (array leaves; vmap/grad over any of them)."""

    mats: SDMatrices  # nominal matrices (A0 (n0,n0), B0 (n0,m), ...)
    A1: Any  # (n0, n0) direction of the state/scheduling dependence of A0
    g: Any  # () strength of the nonlinearity (0: LTI)
    umax: Any  # () saturation level of the test input subsystems
    a: Any  # () lag pole of :func:`lag_tanh`


def sd_matrices(x0, u0, p, theta: SDTheta) -> SDMatrices:
    """State-, input- and scheduling-dependent matrices (smooth; LTI when ``g = 0``)::

    A0 = A0n + g (sin x0[0] + sum p) A1
    B0 = B0n (1 + g/2 tanh u0[0])
    E0 = E0n (1 + g x0[-1]^2 / (1 + x0[-1]^2)),  E0m likewise
    C0, C0m, D0 constant
    """
    M = theta.mats
    s = jnp.sin(x0[0]) + jnp.sum(p)
    A0 = M.A0 + theta.g * s * theta.A1
    B0 = M.B0 * (1.0 + 0.5 * theta.g * jnp.tanh(u0[0]))
    q = x0[-1] ** 2 / (1.0 + x0[-1] ** 2)
    E0 = M.E0 * (1.0 + theta.g * q)
    E0m = M.E0m * (1.0 + theta.g * q)
    return SDMatrices(A0, B0, M.C0, E0, M.C0m, E0m, M.D0)


def sd_test_model(n0: int, m: int, r: int, rm: int, nw0: int, n_p: int = 0) -> StateDependentModel:
    """A :class:`StateDependentModel` using :func:`sd_matrices`; theta: :class:`SDTheta`."""
    return StateDependentModel(
        n0=n0, m=m, r=r, rm=rm, nw0=nw0, matrices=sd_matrices, n_p=n_p, name="test SD model"
    )


def random_mats(rng, n0, m, r, rm, nw0, radius=0.8, through=0.3, meas_through=0.3) -> SDMatrices:
    """Random plant matrices: ``A0`` with spectral radius ``radius``, through terms scaled."""
    A0 = rng.standard_normal((n0, n0))
    A0 *= radius / max(np.max(np.abs(np.linalg.eigvals(A0))), 1e-12)
    return SDMatrices(
        A0=jnp.asarray(A0),
        B0=jnp.asarray(rng.standard_normal((n0, m))),
        C0=jnp.asarray(rng.standard_normal((r, n0))),
        E0=jnp.asarray(through * rng.standard_normal((r, m))),
        C0m=jnp.asarray(rng.standard_normal((rm, n0))),
        E0m=jnp.asarray(meas_through * rng.standard_normal((rm, m))),
        D0=jnp.asarray(0.3 * rng.standard_normal((n0, nw0))),
    )


def random_theta(rng, n0, m, r, rm, nw0, g=0.0, umax=5.0, a=0.5, **kw) -> SDTheta:
    """A :class:`SDTheta` with random nominal matrices (see :func:`random_mats`)."""
    A1 = 0.1 * rng.standard_normal((n0, n0))
    return SDTheta(
        random_mats(rng, n0, m, r, rm, nw0, **kw),
        jnp.asarray(A1),
        jnp.asarray(g),
        jnp.asarray(umax),
        jnp.asarray(a),
    )


def tanh_saturation(m: int) -> InputSubsystem:
    """Static smooth saturation ``u0 = umax tanh(u / umax)`` (no state); ``umax`` from theta."""

    def apply(theta, s, u):
        return theta.umax * jnp.tanh(u / theta.umax), s

    return InputSubsystem(init=lambda theta: (), apply=apply, name="tanh")


def lag_tanh(m: int) -> InputSubsystem:
    """First-order lag then saturation: ``s+ = a s + (1-a) u``, ``u0 = umax tanh(s+ / umax)``."""

    def init(theta):
        return jnp.zeros((m,), jnp.result_type(theta.a))

    def apply(theta, s, u):
        s_next = theta.a * s + (1.0 - theta.a) * u
        return theta.umax * jnp.tanh(s_next / theta.umax), s_next

    return InputSubsystem(init=init, apply=apply, name="lag+tanh")


# ---------------------------------------------------------------------------------------------
# Independent reference: one step of the un-augmented pieces (docs/algorithm.md §2)
# ---------------------------------------------------------------------------------------------


class Pieces(NamedTuple):
    """Un-augmented state: plant, disturbance model, weighting filter, integrator."""

    x0: Any  # (n0,)
    xd: Any  # (nd,)
    xp: Any  # (np,)
    xi: Any  # (m,) u0(t-k-1) for beta = 1; unused for beta = 0


def pieces_outputs(mats: SDMatrices, dist, Pc, s: Pieces, u0d, r_t, d_t, dm_t):
    """``y, ym, e = r - y, ep`` at one time, with ``u0d = u0(t-k)`` the plant's actual input."""
    y = mats.C0 @ s.x0 + mats.E0 @ u0d + dist.Cd @ s.xd + d_t
    ym = mats.C0m @ s.x0 + mats.E0m @ u0d + dist.Cdm @ s.xd + dm_t
    e = r_t - y
    ep = Pc.Cp @ s.xp + Pc.Ep @ e
    return y, ym, e, ep


def pieces_step(mats: SDMatrices, dist, Pc, s: Pieces, u0d, e, d0_t, zeta0, w, D0_scale=None):
    """Advance each piece one sample: eqs (1), disturbance model, (8), integrator (10)."""
    D0 = mats.D0 if D0_scale is None else mats.D0 * D0_scale[None, :]
    x0 = mats.A0 @ s.x0 + mats.B0 @ u0d + D0 @ zeta0 + d0_t
    xd = dist.Ad @ s.xd + dist.Dd @ w
    xp = Pc.Ap @ s.xp + Pc.Bp @ e
    return Pieces(x0, xd, xp, u0d)  # xi(t+1) = u0(t-k) (= beta xi + Δu0(t-k) for beta = 1)


def split_aug(x, n0: int, nd: int, npp: int, m: int, beta: int) -> Pieces:
    """Split an augmented state ``[x0; xd; xp; xi]`` (order of design.md) into its pieces."""
    xi = x[n0 + nd + npp :] if beta else jnp.zeros((m,), x.dtype)
    return Pieces(x[:n0], x[n0 : n0 + nd], x[n0 + nd : n0 + nd + npp], xi)


def join_aug(s: Pieces, beta: int):
    """Inverse of :func:`split_aug`."""
    parts = [s.x0, s.xd, s.xp] + ([s.xi] if beta else [])
    return jnp.concatenate(parts)


def _plant_input(s: Pieces, du0, beta):
    """``u0(t-k) = beta xi + Δu0(t-k)`` (10),(11)."""
    return s.xi + du0 if beta else du0


def reference_k_steps(model, theta, dist, Pc, beta, x_tt, buf, r, p, d, d0, sizes):
    """``x(t+k|t)`` by simulating the pieces ``k`` steps, matrices at their own (known) states.

    ``buf`` (k, m): ``Δu0(t-k) .. Δu0(t-1)``; ``r, p, d, d0`` rows from time t. ``sizes`` =
    ``(n0, nd, np, m)``.
    """
    n0, nd, npp, m = sizes
    s = split_aug(x_tt, n0, nd, npp, m, beta)
    for j in range(buf.shape[0]):
        u0d = _plant_input(s, buf[j], beta)
        mats = model.matrices(s.x0, u0d, p[j], theta)
        y = mats.C0 @ s.x0 + mats.E0 @ u0d + dist.Cd @ s.xd + d[j]
        s = pieces_step(
            mats,
            dist,
            Pc,
            s,
            u0d,
            r[j] - y,
            d0[j],
            jnp.zeros(mats.D0.shape[1]),
            jnp.zeros(dist.Dd.shape[1]),
        )
    return join_aug(s, beta)


def reference_schedule(
    model, theta, dist, Pc, beta, x_tk, du0_bar, r, p, d, d0, sizes, frozen_du=None
):
    """Matrices along the horizon: ``(list of SDMatrices for t+k .. t+k+N, states (N+1, n))``.

    Either every entry evaluated once at ``(x0(t+k), u0, p(t+k))`` with ``u0 = beta xi + frozen_du``
    (frozen), or along the trajectory of the pieces driven by the guess ``du0_bar`` (N+1, m).
    """
    n0, nd, npp, m = sizes
    N1 = du0_bar.shape[0]
    s = split_aug(x_tk, n0, nd, npp, m, beta)
    if frozen_du is not None:
        mats = model.matrices(s.x0, _plant_input(s, frozen_du, beta), p[0], theta)
        return [mats] * N1, None
    out, states = [], []
    for i in range(N1):
        states.append(join_aug(s, beta))
        u0d = _plant_input(s, du0_bar[i], beta)
        mats = model.matrices(s.x0, u0d, p[i], theta)
        out.append(mats)
        y = mats.C0 @ s.x0 + mats.E0 @ u0d + dist.Cd @ s.xd + d[i]
        s = pieces_step(
            mats,
            dist,
            Pc,
            s,
            u0d,
            r[i] - y,
            d0[i],
            jnp.zeros(mats.D0.shape[1]),
            jnp.zeros(dist.Dd.shape[1]),
        )
    return out, jnp.stack(states)


def reference_horizon(mats_list, dist, Pc, beta, x_tk, dU0, r, d, d0, sizes):
    """Predicted ``(ep (N+1, re), y (N+1, r))`` for inputs ``dU0`` (N+1, m) on fixed matrices.

    A step-by-step simulation of the pieces with the given (scheduled) matrices: affine in ``dU0``.
    """
    n0, nd, npp, m = sizes
    s = split_aug(x_tk, n0, nd, npp, m, beta)
    eps, ys = [], []
    for i, mats in enumerate(mats_list):
        u0d = _plant_input(s, dU0[i], beta)
        y = mats.C0 @ s.x0 + mats.E0 @ u0d + dist.Cd @ s.xd + d[i]
        e = r[i] - y
        eps.append(Pc.Cp @ s.xp + Pc.Ep @ e)
        ys.append(y)
        s = pieces_step(
            mats,
            dist,
            Pc,
            s,
            u0d,
            e,
            d0[i],
            jnp.zeros(mats.D0.shape[1]),
            jnp.zeros(dist.Dd.shape[1]),
        )
    return jnp.stack(eps), jnp.stack(ys)


# ---------------------------------------------------------------------------------------------
# Closed loop: true plant (the model's own equations, perfect model) + controller in lax.scan
# ---------------------------------------------------------------------------------------------


def make_rollout(ctrl, W1_true: InputSubsystem | None = None):
    """A jitted closed-loop rollout of ``ctrl`` on the true plant ``W0k W1`` built from the model.

    ``rollout(params, theta_true, x0 (n0,), ref (T+k+N, r), w0 (T, nw0), vm (T, rm))`` returns a
    dict of per-step arrays: ``u`` (T, m), ``y`` (T, r), ``residual`` (T,), ``P`` (T, nf, nf) (the
    filter's ``P(t+1|t)``), ``x_tk`` (T, n), ``V`` (T, nV). ``w0`` is the process noise already
    scaled (``x0+ = A0 x0 + B0 u0(t-k) + D0 w0``), ``vm`` the measurement noise. The plant starts at
    rest: ``u0(t) = 0`` for ``t < 0``. For ``estimator = "state"`` the observation is ``x0``.
    """
    model, k, N = ctrl.model, ctrl.delay, ctrl.horizon
    W1 = W1_true if W1_true is not None else ctrl.input_subsystem

    def rollout(params, theta_true, x0, ref, w0, vm):
        dt = x0.dtype
        T = w0.shape[0]
        cs = ctrl.init(params)
        carry0 = (x0, jnp.zeros((k, model.m), dt), W1.init(theta_true), cs)

        def body(carry, inp):
            x0, buf, s_w, cs = carry
            t, w0_t, vm_t = inp
            zp = jnp.zeros((model.n_p,), dt)
            if k:
                u0d = buf[0]
                mats = model.matrices(x0, u0d, zp, theta_true)
                ym = mats.C0m @ x0 + mats.E0m @ u0d
            else:  # E0m = 0 is required for k = 0, ym does not depend on u0(t)
                mats = model.matrices(x0, jnp.zeros((model.m,), dt), zp, theta_true)
                ym = mats.C0m @ x0
            obs = x0 if ctrl.estimator == "state" else ym + vm_t
            r_prev = jax.lax.dynamic_slice_in_dim(ref, t, k + N + 1, axis=0)
            u, cs, diag = ctrl.step(params, cs, obs, r_prev)
            u0, s_w = W1.apply(theta_true, s_w, u)
            if not k:
                u0d = u0
                mats = model.matrices(x0, u0d, zp, theta_true)
            y = mats.C0 @ x0 + mats.E0 @ u0d
            x0n = mats.A0 @ x0 + mats.B0 @ u0d + mats.D0 @ w0_t
            bufn = jnp.concatenate([buf[1:], u0[None]], axis=0) if k else buf
            out = dict(u=u, y=y, residual=diag.residual, P=cs.est.P, x_tk=diag.x_tk, V=cs.V)
            return (x0n, bufn, s_w, cs), out

        _, outs = jax.lax.scan(body, carry0, (jnp.arange(T), w0, vm))
        return outs

    return jax.jit(rollout)
