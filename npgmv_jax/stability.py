"""Stability diagnostics of a frozen loop (docs/algorithm.md §8, paper §6).

For a frozen (LTI) operating point, the closed loop of the true plant, the estimator (state feedback
or Kalman filter with its covariance held at a fixed value) and the NPGMV controller is a linear
system. :func:`linearise_loop` builds one closed-loop step as a pure map of the stacked vector
``z = [plant state; controller state]`` (zero noise, a fixed reference) and differentiates it with
``jax.jacfwd``, which gives the closed-loop state matrix ``A`` and the input/output matrices of
three exogenous channels::

    z(t+1) = A z(t) + B_eps eps(t) + B_din din(t) + B_r dr(t)
    u(t)   = C_u z(t) + D_eps eps(t) + D_din din(t) + D_r dr(t)

- ``eps`` (rm,): additive disturbance on the *measured output* (added to ``ym`` before the
  observation noise and the controller see it);
- ``din`` (m,): additive disturbance at the *plant input* (the plant receives ``u + din``);
- ``dr`` (r,): a perturbation of the (constant) reference, added to every row of the preview;
- ``u`` (m,): the control the controller applies at time t (before ``din``).

For an LTI plant and controller model the map is affine, so ``A`` does not depend on the point;
for a state-dependent one it is the local linearisation at the point given (meaningful at an
equilibrium, e.g. the arm at rest with ``r = q``).

Controller-state coordinates (NPGMV): every array of :class:`~npgmv_jax.control.NPGMVState` except
the covariance ``P`` (held fixed: it does not depend on the state for an LTI model; by default it is
iterated to its steady state at the point, ``riccati_iters`` steps of the filter's own recursion),
the step counter and, for ``beta = 1``, the integrator ``xi``: that one is tied to the other states
by ``xi(t) = u0(t-k-1) = u0(t-1) - sum(Δu0 buffer)``, which always holds in a consistently started
controller. Left free it would add an eigenvalue exactly 1 (a mismatch between ``xi`` and the input
history persists forever) that no input can excite. Other copies of known signals (``V``, the
scheduling plan, ``u_prev``/``u0_prev``) are re-set every step and only add eigenvalues 0. For any
other controller (e.g. :mod:`npgmv_jax.baselines`) every inexact leaf of its state is a coordinate
and an integer step counter ``t`` is set to 1 (no first-step special case).

:func:`spectral_radius` reports ``max |eig|`` of ``A`` restricted to

- ``modes="reachable"`` (default): the modes reachable from a perturbation of the plant state and
  from the three exogenous channels. This drops redundant controller modes that a consistent start
  never excites, e.g. the state of ``Fc = F0/(1 - z^-1)`` (PID ``form="absolute"``) duplicates
  ``u(t-1)``: their mismatch is an eigenvalue 1 of ``A`` that no signal reaches;
- ``modes="minimal"``: additionally only the modes observable in the plant state or in ``u``
  (drops, e.g., a dead weighting integrator, which *does* drift internally);
- ``modes="all"``: every eigenvalue of ``A``.

Robustness (§6.1, small-gain theorem): with an additive uncertainty ``W = W0 + ΔW`` (``W`` the
whole plant from ``u`` to the measured output, delay included), the loop seen by ``ΔW`` is
``ΔW: u -> eps`` in feedback with ``S1: eps -> u``: the perturbation's output ``ΔW u`` enters
where the measured output enters the controller (in the paper's Smith-predictor form, Figs. 3-4,
it is exactly the mismatch between plant and internal model that is fed back), and its input is
the plant input. The small-gain theorem then guarantees stability for every stable ``ΔW`` with
``||S1||_inf ||ΔW||_inf < 1``; :func:`small_gain_margin` returns ``1 / ||S1||_inf``, the
admissible uncertainty gain, with ``S1`` the transfer ``eps -> u`` above (``channel="output"``,
the default).
``channel="input"`` gives instead ``din -> u`` (minus the complementary sensitivity at the plant
input), the corresponding bound for a multiplicative input uncertainty ``W = W0 (I + Δ)``. The norm
is the peak over a frequency grid on ``[0, pi]`` (rad/sample) of the largest singular value, refined
by a golden-section search around the best grid point. If the nominal loop is unstable, ``S1`` has
no finite ``H_inf`` norm and the margin is 0.

:func:`diverged_fraction` summarises Monte-Carlo rollouts (:class:`~npgmv_jax.closed_loop.Metrics`).

Stable-inverse condition (paper §6, the operator (90)): for a frozen linearisation with the
delay-free plant ``W'`` (``y(t+k) = W' u0(t)``, the model's ``(A0, B0, C0, E0)`` at a point),
``N = 0``, ``W1 = I`` and ``T_u = I``, the NPGMV law is ``Y0' ep_hat(t+k|t) + Fck v(t) = 0`` with
``Y0 = -Ep E0`` (the N = 0 through term of the weighted error) and ``ep = Pc (r - y)``. With exact
predictions this is ``(Fck D_beta - Y0' Pc W') u = -Y0' Pc r`` (``D_beta = 1`` for ``beta = 0``,
``1 - z^-1`` for ``beta = 1``; a move weighting ``Λ`` adds ``Λ²`` to ``F0``), so the closed-loop
characteristic roots are the transmission zeros of ``Fck D_beta + (Ep E0)' Pc W'``, computed on
the realisation whose states are those the controller carries (plant, ``Pc``, ``Fc``, ``u(t-1)``):
:func:`inverse_condition` returns them and whether they all lie inside the unit circle. The
delay adds only roots at 0 (its predictions are exact) and a Kalman filter its own error poles
(separation). A plant without a through term (``E0 = 0``, any sampled plant) makes ``Y0 = 0``: the
law then ignores the plant, the roots include the open-loop poles; re-parametrise it first
(:func:`~npgmv_jax.transforms.expose_through_term`). For ``N > 0`` the frozen loop's
:func:`spectral_radius` is the test.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from .control import NPGMVState
from .estimator import EstimatorState
from .model import SDMatrices
from .simulate import ContinuousPlant, DiscretePlant, plant_step
from .zeros import (  # noqa: F401 - re-exported: the condition (90) is a stability fact
    InverseCondition,
    _reachable_basis,
    controller_inverse_condition,
    gmv_operator,
    inverse_condition,
    transmission_zeros,
)

__all__ = [
    "FrozenLoop",
    "InverseCondition",
    "controller_inverse_condition",
    "diverged_fraction",
    "frequency_response",
    "gmv_operator",
    "hinf_norm",
    "inverse_condition",
    "linearise_closed_loop",
    "linearise_loop",
    "loop_eigenvalues",
    "small_gain_margin",
    "spectral_radius",
    "transmission_zeros",
]

MODES = ("reachable", "minimal", "all")
CHANNELS = ("output", "input")


class FrozenLoop(NamedTuple):
    """Linear frozen closed loop ``z+ = A z + B_eps eps + B_din din + B_r dr``,
    ``u = C_u z + D_eps eps + D_din din + D_r dr`` (see module docstring)."""

    A: Any  # (nz, nz)    closed-loop state matrix
    B_eps: Any  # (nz, rm)  additive measured-output disturbance
    B_din: Any  # (nz, m)   additive plant-input disturbance
    B_r: Any  # (nz, r)     reference perturbation
    C_u: Any  # (m, nz)     control applied at t
    D_eps: Any  # (m, rm)
    D_din: Any  # (m, m)
    D_r: Any  # (m, r)
    plant_mask: Any  # (nz,) bool: coordinate belongs to the plant (state and delay line)
    z: Any  # (nz,)       linearisation point


# ----------------------------------------------------------------------------------------------
# Plant side of the step map
# ----------------------------------------------------------------------------------------------


def _estimator_kind(controller) -> str | None:
    return getattr(controller, "estimator", None)


def _lti_plant(mats: SDMatrices, delay: int, controller, ctrl_params, observe):
    """(x_init, measure, observe, step) for a discrete LTI plant with a through term; the functions
    take the plant data (an ``SDMatrices``) as their first argument."""
    n0, m = np.shape(mats.B0)
    kind = _estimator_kind(controller)
    uses_zm = observe is not None or kind != "state"
    if delay == 0 and uses_zm and np.any(np.asarray(mats.E0m) != 0):
        raise ValueError(
            "plant: delay 0 with a measurement through term E0m != 0 and an "
            "output-feedback controller is an algebraic loop; expected delay >= 1"
        )
    nd = ctrl_params.dist.Ad.shape[0] if kind == "state" else 0

    def split(xv):
        return xv[:n0], xv[n0:].reshape(delay, m)

    def measure(M, xv):
        x0, buf = split(xv)
        return M.C0m @ x0 + (M.E0m @ buf[0] if delay else 0.0)

    def obs(M, xv, zm):
        if observe is not None:
            return observe(xv, M, zm)
        if kind == "state":
            return jnp.concatenate([split(xv)[0], jnp.zeros(nd, xv.dtype)])
        return zm

    def step(M, xv, u_plant):
        x0, buf = split(xv)
        u_del = buf[0] if delay else u_plant
        x0n = M.A0 @ x0 + M.B0 @ u_del
        bufn = jnp.concatenate([buf[1:], u_plant[None]], axis=0) if delay else buf
        return jnp.concatenate([x0n, bufn.reshape(-1)])

    x_init = jnp.zeros(n0 + delay * m, jnp.result_type(mats.A0))
    return x_init, measure, obs, step


def _general_plant(plant, x_plant, Ts, substeps, delay, observe, measure_fn):
    """The same for a Continuous/DiscretePlant; the functions take ``theta`` first."""
    nx, m, nw = plant.nx, plant.m, plant.nw
    measure_fn = measure_fn or plant.output
    if isinstance(plant, ContinuousPlant) and Ts is None:
        raise ValueError("Ts: a ContinuousPlant needs the sample time, got None")

    def split(xv):
        return xv[:nx], xv[nx:].reshape(delay, m)

    def measure(theta, xv):
        return measure_fn(split(xv)[0], theta)

    def obs(theta, xv, zm):
        return zm if observe is None else observe(split(xv)[0], theta, zm)

    def step(theta, xv, u_plant):
        x, buf = split(xv)
        u_now = buf[0] if delay else u_plant
        xn = plant_step(plant, theta, x, u_now, jnp.zeros(nw, x.dtype), Ts, substeps)
        bufn = jnp.concatenate([buf[1:], u_plant[None]], axis=0) if delay else buf
        return jnp.concatenate([xn, bufn.reshape(-1)])

    x = jnp.zeros(nx) if x_plant is None else jnp.asarray(x_plant)
    x_init = jnp.concatenate([x, jnp.zeros(delay * m, x.dtype)])
    return x_init, measure, obs, step


# ----------------------------------------------------------------------------------------------
# Controller-state coordinates
# ----------------------------------------------------------------------------------------------


def _coordinates(controller, template):
    """``(coords(state) -> pytree, rebuild(coords, P) -> state)`` for the controller state."""
    if isinstance(template, NPGMVState):
        beta = int(controller.beta)
        m = template.u_prev.shape[0]
        ni = m if beta else 0
        others = tuple(f for f in template._fields if f not in ("est", "t"))

        def coords(s):
            n = s.est.xhat.shape[0]
            return (s.est.xhat[: n - ni], {f: getattr(s, f) for f in others})

        def rebuild(c, P):
            xh, rest = c
            if beta:
                buf, u0_prev = rest["buf"], rest["u0_prev"]
                xi = u0_prev - jnp.sum(buf, axis=0) if buf.shape[0] else u0_prev
                xh = jnp.concatenate([xh, xi])
            return template._replace(est=EstimatorState(xh, P), **rest)

        return coords, rebuild, lambda s: s.est.P

    fields = getattr(template, "_fields", ())
    if "t" in fields and not jnp.issubdtype(jnp.result_type(template.t), jnp.inexact):
        template = template._replace(t=jnp.ones_like(template.t))
    fixed, treedef = jax.tree_util.tree_flatten(template)
    inexact = [jnp.issubdtype(jnp.result_type(x), jnp.inexact) for x in fixed]

    def coords(s):
        ls = jax.tree_util.tree_leaves(s)
        return tuple(x for x, f in zip(ls, inexact, strict=True) if f)

    def rebuild(c, P):
        it = iter(c)
        return jax.tree_util.tree_unflatten(
            treedef, [next(it) if f else x for x, f in zip(fixed, inexact, strict=True)]
        )

    return coords, rebuild, lambda s: None


# ----------------------------------------------------------------------------------------------
# Linearisation
# ----------------------------------------------------------------------------------------------


def linearise_loop(
    controller,
    ctrl_params,
    plant,
    plant_theta=None,
    *,
    Ts=None,
    substeps: int = 1,
    plant_delay: int | None = None,
    observe=None,
    measure=None,
    x_plant=None,
    reference=None,
    ctrl_state=None,
    init_kwargs=None,
    P=None,
    riccati_iters: int = 300,
) -> FrozenLoop:
    """Linearise one closed-loop step (``jax.jacfwd``) at a point; see the module docstring.

    Args:
      controller: an NPGMV ``Controller`` (or anything with ``init``/``step``).
      ctrl_params: its params.
      plant: an :class:`~npgmv_jax.model.SDMatrices` (a discrete LTI plant
        ``x0+ = A0 x0 + B0 u(t-kp)``, ``ym = C0m x0 + E0m u(t-kp)``, through terms allowed, state
        ``[x0; u(t-kp) .. u(t-1)]``) or a :class:`ContinuousPlant` / :class:`DiscretePlant` (as
        in :class:`~npgmv_jax.closed_loop.ClosedLoop`: output without through term, an extra input
        delay line of ``plant_delay`` samples).
      plant_theta: parameters of a Continuous/DiscretePlant (and passed to ``observe``).
      Ts, substeps: sample time and RK4 sub-steps (continuous plant).
      plant_delay: input delay of the plant: default the controller's ``delay`` for an
        ``SDMatrices`` plant, 0 (like ``ClosedLoop.io_delay``) otherwise.
      observe: ``(x_plant, theta, zm) -> observation`` (default: ``zm``; for an ``SDMatrices``
        plant and ``estimator="state"`` the default is ``[x0; 0]``, and ``theta`` is the
        ``SDMatrices`` itself).
      measure: ``(x, theta) -> ym`` for a Continuous/DiscretePlant (default ``plant.output``).
      x_plant: linearisation point of the plant state (default zeros).
      reference: (r,) constant reference at the point (default zeros).
      ctrl_state: controller state at the point (default ``controller.init(ctrl_params,
        **init_kwargs)``).
      P: covariance to hold (default: ``riccati_iters`` steps of the filter recursion at the point).

    Returns:
      :class:`FrozenLoop` (jnp arrays). The work is one ``jax.jit``-compiled function of
      ``ctrl_params`` and the plant data (compiled on every call: to screen many candidates call
      it once under ``jax.vmap`` over the params, it is traceable).
    """
    k_ctrl = int(getattr(controller, "delay", 0))
    m = controller.model.m if hasattr(controller, "model") else int(controller.m)
    if isinstance(plant, SDMatrices):
        kp = k_ctrl if plant_delay is None else int(plant_delay)
        x_init, meas, obs_fn, pstep = _lti_plant(plant, kp, controller, ctrl_params, observe)
        if x_plant is not None:
            x_init = x_init.at[: x_init.shape[0] - kp * m].set(jnp.asarray(x_plant))
        r_dim = np.shape(plant.C0)[0]
        pdata = plant
    elif isinstance(plant, (ContinuousPlant, DiscretePlant)):
        kp = 0 if plant_delay is None else int(plant_delay)
        x_init, meas, obs_fn, pstep = _general_plant(
            plant, x_plant, Ts, substeps, kp, observe, measure
        )
        r_dim = plant.ny
        pdata = plant_theta
    else:
        raise ValueError(
            f"plant: expected SDMatrices, ContinuousPlant or DiscretePlant, got "
            f"{type(plant).__name__}"
        )
    if kp < 0:
        raise ValueError(f"plant_delay: expected an int >= 0, got {plant_delay!r}")
    if hasattr(controller, "model"):
        r_dim = controller.model.r
    L = int(getattr(controller, "preview_length", 1))
    dt = x_init.dtype
    ref = jnp.zeros(r_dim, dt) if reference is None else jnp.asarray(reference, dt)
    n_pl = x_init.shape[0]
    iters = int(riccati_iters)

    def core(ctrl_params, pdata, x_init, ref, ctrl_state, P_given):
        r_prev = jnp.broadcast_to(ref, (L, r_dim))
        cs0 = (
            controller.init(ctrl_params, **(init_kwargs or {}))
            if ctrl_state is None
            else ctrl_state
        )
        coords, rebuild, get_P = _coordinates(controller, cs0)
        P0 = get_P(cs0)
        zm0 = meas(pdata, x_init)
        obs0 = obs_fn(pdata, x_init, zm0)
        if P0 is not None and P0.size:
            if P_given is not None:
                P0 = jnp.asarray(P_given, P0.dtype)
            else:

                def ric(Pi, _):
                    _, s2, _ = controller.step(ctrl_params, rebuild(coords(cs0), Pi), obs0, r_prev)
                    return s2.est.P, None

                P0, _ = jax.lax.scan(ric, P0, None, length=iters)
        c_vec, unravel = ravel_pytree(coords(cs0))

        def F(z, eps, din, dr):
            xv = z[:n_pl]
            cs = rebuild(unravel(z[n_pl:]), P0)
            zm = meas(pdata, xv) + eps
            u, cs2, _ = controller.step(ctrl_params, cs, obs_fn(pdata, xv, zm), r_prev + dr)
            xn = pstep(pdata, xv, u + din)
            cn, _ = ravel_pytree(coords(cs2))
            return jnp.concatenate([xn, cn]), u

        z0 = jnp.concatenate([x_init, c_vec.astype(dt)])
        args = (z0, jnp.zeros(zm0.shape[0], dt), jnp.zeros(m, dt), jnp.zeros(r_dim, dt))
        (Az, Be, Bd, Br), (Cu, De, Dd, Dr) = jax.jacfwd(F, argnums=(0, 1, 2, 3))(*args)
        mask = jnp.arange(z0.shape[0]) < n_pl
        return FrozenLoop(Az, Be, Bd, Br, Cu, De, Dd, Dr, mask, z0)

    return jax.jit(core)(ctrl_params, pdata, x_init, ref, ctrl_state, P)


def linearise_closed_loop(cl, ctrl_params, theta, **kw) -> FrozenLoop:
    """:func:`linearise_loop` for a :class:`~npgmv_jax.closed_loop.ClosedLoop` (its plant,
    controller, ``Ts``, ``substeps``, ``io_delay``, ``observe`` and ``measure``) with true-plant
    parameters ``theta``."""
    return linearise_loop(
        cl.controller,
        ctrl_params,
        cl.plant,
        theta,
        Ts=cl.Ts,
        substeps=cl.substeps,
        plant_delay=cl.io_delay,
        observe=cl.observe,
        measure=cl.measure,
        **kw,
    )


# ----------------------------------------------------------------------------------------------
# Modes
# ----------------------------------------------------------------------------------------------


def loop_eigenvalues(loop: FrozenLoop, modes: str = "reachable", tol: float = 1e-9):
    """Eigenvalues of the frozen loop restricted to ``modes`` (see module docstring)."""
    if modes not in MODES:
        raise ValueError(f"modes: expected one of {MODES}, got {modes!r}")
    A = np.asarray(loop.A, float)
    if modes == "all":
        return np.linalg.eigvals(A)
    mask = np.asarray(loop.plant_mask, bool)
    Bx = np.eye(A.shape[0])[:, mask]
    B = np.hstack([Bx] + [np.asarray(b, float) for b in (loop.B_eps, loop.B_din, loop.B_r)])
    Q = _reachable_basis(A, B, tol)
    Ar = Q.T @ A @ Q
    if modes == "reachable":
        return np.linalg.eigvals(Ar)
    Cobs = np.vstack([np.eye(A.shape[0])[mask], np.asarray(loop.C_u, float)]) @ Q
    W = _reachable_basis(Ar.T, Cobs.T, tol)
    return np.linalg.eigvals(W.T @ Ar.T @ W)


def spectral_radius(loop: FrozenLoop, modes: str = "reachable", tol: float = 1e-9) -> float:
    """``max |eig|`` of the frozen closed loop (``modes``: ``"reachable"`` | ``"minimal"`` |
    ``"all"``); the loop is asymptotically stable iff it is < 1. 0.0 for an empty set."""
    ev = loop_eigenvalues(loop, modes, tol)
    return float(np.max(np.abs(ev))) if ev.size else 0.0


# ----------------------------------------------------------------------------------------------
# Frequency response and small-gain margin
# ----------------------------------------------------------------------------------------------


def _channel(loop: FrozenLoop, channel: str):
    if channel not in CHANNELS:
        raise ValueError(f"channel: expected one of {CHANNELS}, got {channel!r}")
    B, D = (loop.B_eps, loop.D_eps) if channel == "output" else (loop.B_din, loop.D_din)
    return (
        np.asarray(loop.A, float),
        np.asarray(B, float),
        np.asarray(loop.C_u, float),
        np.asarray(D, float),
    )


def _minimal(A, B, C, tol):
    """Minimal realisation (reachable, then observable part) of ``(A, B, C)``."""
    Q = _reachable_basis(A, B, tol)
    Ar, Br, Cr = Q.T @ A @ Q, Q.T @ B, C @ Q
    W = _reachable_basis(Ar.T, Cr.T, tol)
    return W.T @ Ar @ W, W.T @ Br, Cr @ W


def frequency_response(loop: FrozenLoop, omegas, channel: str = "output", tol: float = 1e-9):
    """``S1(e^{jw}) = C_u (e^{jw} I - A)^-1 B + D`` for ``w`` in ``omegas`` (rad/sample):
    complex array (len(omegas), m, n_in). Computed on the minimal realisation of the channel, so
    unreachable/unobservable modes on the unit circle do not matter."""
    A, B, C, D = _channel(loop, channel)
    return _response(*_minimal(A, B, C, tol), D, omegas)


def _response(Am, Bm, Cm, D, omegas):
    """``Cm (e^{jw} I - Am)^-1 Bm + D`` (len(omegas), m, n_in) of a realisation."""
    w = np.atleast_1d(np.asarray(omegas, float))
    z = np.exp(1j * w)
    n = Am.shape[0]
    if n == 0:
        return np.broadcast_to(D.astype(complex), (w.size,) + D.shape).copy()
    M = z[:, None, None] * np.eye(n)[None] - Am[None]
    X = np.linalg.solve(M, np.broadcast_to(Bm.astype(complex), (w.size,) + Bm.shape))
    return Cm[None] @ X + D[None]


def _sigma_max(realisation, w):
    """Largest singular value of the realisation's response at each of ``w``."""
    H = _response(*realisation, w)
    if H.shape[1] == 0 or H.shape[2] == 0:
        return np.zeros(np.size(w))
    return np.linalg.svd(H, compute_uv=False)[..., 0]


def hinf_norm(
    loop: FrozenLoop, channel: str = "output", n_grid: int = 2048, tol: float = 1e-9
) -> tuple[float, float]:
    """``(||S1||_inf, w_peak)``: peak of the largest singular value over ``[0, pi]``.

    Grid: ``n_grid`` uniform points plus ``n_grid // 4`` logarithmic points in ``[1e-5, pi]``,
    then a golden-section search on the bracket around the best grid point. ``inf`` when the
    channel's minimal realisation is not stable (``rho >= 1``).
    """
    A, B, C, D = _channel(loop, channel)
    # the minimal realisation once: every frequency below is evaluated on it
    real = (*_minimal(A, B, C, tol), D)
    Am = real[0]
    if Am.size and np.max(np.abs(np.linalg.eigvals(Am))) >= 1.0:
        return float("inf"), float("nan")
    w = np.unique(
        np.concatenate(
            [np.linspace(0.0, np.pi, n_grid), np.logspace(-5, np.log10(np.pi), max(n_grid // 4, 2))]
        )
    )
    s = _sigma_max(real, w)
    i = int(np.argmax(s))
    lo, hi = w[max(i - 1, 0)], w[min(i + 1, w.size - 1)]
    f = lambda x: float(_sigma_max(real, np.array([x]))[0])
    g = (np.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    for _ in range(60):
        if fc >= fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    best = max((s[i], w[i]), (fc, c), (fd, d))
    return float(best[0]), float(best[1])


def small_gain_margin(
    loop: FrozenLoop, channel: str = "output", n_grid: int = 2048, tol: float = 1e-9
) -> float:
    """``1 / ||S1||_inf``: the admissible gain of an additive uncertainty ``||ΔW||_inf`` (docs/algorithm.md §8;
    ``channel="input"``: of a multiplicative input uncertainty). 0 for an unstable nominal loop,
    ``inf`` when ``S1 = 0`` (e.g. state feedback: the measured output is never used)."""
    norm, _ = hinf_norm(loop, channel, n_grid, tol)
    if norm == 0.0:
        return float("inf")
    return 1.0 / norm


# ----------------------------------------------------------------------------------------------
# Transmission zeros and the stable-inverse condition (paper §6, operator (90))


def diverged_fraction(metrics, axis: int | None = -1):
    """Fraction of diverged rollouts: ``metrics.diverged`` (or a bool array), also counting any
    rollout whose RMS error is non-finite. ``metrics`` may be batched ``(S,)`` or ``(C, S)``; the
    mean is over ``axis`` (default the last, i.e. over samples; ``None``: over everything).
    Traceable (returns a jnp array)."""
    if hasattr(metrics, "diverged"):
        div = jnp.asarray(metrics.diverged, bool)
        rms = getattr(metrics, "rms_error", None)
        if rms is not None:
            rms = jnp.asarray(rms)
            bad = (
                ~jnp.all(jnp.isfinite(rms), axis=-1) if rms.ndim > div.ndim else ~jnp.isfinite(rms)
            )
            div = div | bad
    else:
        div = jnp.asarray(metrics, bool)
    frac = div.astype(jnp.result_type(float))
    return frac if div.ndim == 0 else jnp.mean(frac, axis=axis)
