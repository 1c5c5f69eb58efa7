"""GPC and NPGMV controllers for state-dependent systems (spec §5, §6; paper Theorems 1, 2).

A controller is an ``(init, step)`` pair of pure functions built by a factory that closes over the
static options (horizon ``N``, delay ``k``, ``beta``, profile, scheduling, estimator, solver)::

    ctrl = make_npgmv(model, horizon=10, delay=1, beta=1)
    params = ctrl.make_params(theta, Pc=..., Fc=..., lam=0.1, Rf=...)
    state = ctrl.init(params)
    u, state, diag = jax.jit(ctrl.step)(params, state, zm, r_preview)

``params`` (:class:`NPGMVParams`) holds the plant parameters ``theta`` and every cost weighting as
array leaves, so ``jax.vmap`` over Monte-Carlo samples and ``jax.grad`` w.r.t. weightings work
without rebuilding anything.

Solutions (move space, ``ΔU = T_u V``, ``ΔU0 = W1_N(ΔU)``):

- GPC (53): ``V* = -(T'Y'YT + Λ²)^-1 T'Y'Dt`` by Cholesky (``make_gpc``).
- NPGMV special form (94), ``W1 = I`` and linear ``Fc = F0 + F1(z^-1)``: one LU solve of
  ``(T'(Y'Y + Toeplitz_F)T + Λ²) V = -T'(Y'Dt + f_free)`` (not symmetric when ``Fc`` is dynamic).
- ``solver="cholesky"``: the same special form when ``Fc = F0`` is static and symmetric positive
  semi-definite (checked by ``make_params``): the matrix is then symmetric positive definite and one
  Cholesky factorisation replaces the LU (about 2x cheaper batched on CPU).
- NPGMV general form (81), nonlinear ``W1``: Newton's method on
  ``Φ(V) = T'Y'(Dt + Y ΔU0) + Λ² S ΔU0 + T' F_N(ΔU) = 0`` with the Jacobian from ``jax.jacfwd``,
  warm-started from the previous (shifted) solution, a fixed iteration budget, the final residual
  in the diagnostics.

Choice documented (spec §6): ``W1`` and ``Fc`` act on the *full-horizon* sequence ``T_u V`` (what the
plant sees), not on the move vector as if moves were consecutive samples; the two agree for
``T_u = I``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve

from . import estimator as est_mod
from .constraints import constraint_rows, solve_constrained
from .model import (
    ControlWeighting,
    Disturbance,
    ErrorWeighting,
    InputSubsystem,
    StateDependentModel,
    control_weighting_static,
    error_weighting_static,
    identity_input,
    no_disturbance,
)
from .predictor import (
    Signals,
    Sizes,
    eval_aug,
    predict_horizon,
    predict_k_steps,
    sizes_of,
)
from .profiles import connection_matrix, first_sample_selector, validate_profile

SCHEDULING = ("frozen", "previous", "iterate")
SOLVERS = ("auto", "special", "cholesky", "newton", "gpc")


class NPGMVParams(NamedTuple):
    """Traced parameters of a controller (a pytree; vmap/grad over any leaf)."""

    theta: Any  # plant parameters passed to model.matrices and W1
    Pc: ErrorWeighting  # error weighting
    Fc: ControlWeighting  # control weighting F0 + F1(z^-1)
    lam: Any  # (nv, m)   Λ_Nu: weight of each move (per channel)
    dist: Disturbance  # LTI output-disturbance model
    Rf: Any  # (rm, rm)   measurement-noise covariance
    q_std: Any  # (nw0,)  process-noise std scaling the columns of D0


class NPGMVState(NamedTuple):
    """Controller state (a pytree)."""

    est: est_mod.EstimatorState  # xhat(t|t-1) (n,), P(t|t-1) (nf, nf)
    buf: Any  # (k, m)       Δu0(t-k) .. Δu0(t-1)
    u_prev: Any  # (m,)      u(t-1)
    u0_prev: Any  # (m,)     u0(t-1)
    s_w: Any  # pytree       state of W1
    xf: Any  # (nfc,)        state of the dynamic control weighting F1
    V: Any  # (nv m,)        previous optimal moves (warm start)
    du0_plan: Any  # (N+1, m)  previous optimal Δu0(t) .. Δu0(t+N) (scheduling)
    B_last: Any  # (n, m)    input matrix of the last time update (for correct_applied, k = 0)
    t: Any  # ()             step counter


class Diagnostics(NamedTuple):
    """Per-step diagnostics (failures inside jit are data)."""

    residual: Any  # ()      ||Φ(V*)||
    iterations: Any  # ()    Newton iterations (0 for a linear solve)
    v: Any  # (m,)           controller output v(t)
    du0: Any  # (m,)         Δu0(t) pushed into the delay buffer
    ep_pred: Any  # (N+1, re)  predicted weighted error at the optimum
    y_pred: Any  # (N+1, r)    predicted controlled output at the optimum
    x_tk: Any  # (n,)        xhat(t+k|t)
    innovation: Any  # (rm,) zm - zhat (state error for "state")
    qp_status: Any  # ()     0 solved (or unconstrained), 1 max iterations, 2 failed
    qp_iterations: Any  # ()
    max_violation: Any  # () hard-constraint violation at the solution
    soft_violation: Any  # () output-limit (soft) violation


@dataclass(frozen=True)
class Controller:
    """A controller: pure ``init`` and ``step`` plus the static options it was built with."""

    init: Callable
    step: Callable
    make_params: Callable
    correct_applied: Callable
    model: StateDependentModel
    horizon: int
    delay: int
    beta: int
    nv: int
    profile: tuple
    scheduling: str
    iterations: int
    estimator: str
    solver: str
    T_u: np.ndarray
    S: np.ndarray
    input_subsystem: InputSubsystem
    constraints: Any = None

    @property
    def preview_length(self) -> int:
        """Rows of ``r_preview``/signals a step needs: ``k + N + 1`` (times t .. t+k+N)."""
        return self.delay + self.horizon + 1


def _check_int(name, val, lo):
    if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
        raise ValueError(f"{name}: expected int >= {lo}, got {val!r}")
    return int(val)


def _parse_scheduling(scheduling):
    if isinstance(scheduling, str):
        if scheduling not in ("frozen", "previous"):
            raise ValueError(
                f"scheduling: expected 'frozen', 'previous' or ('iterate', n), got {scheduling!r}"
            )
        return scheduling, 0
    if isinstance(scheduling, dict) and set(scheduling) == {"iterate"}:
        scheduling = ("iterate", scheduling["iterate"])
    if (
        isinstance(scheduling, (tuple, list))
        and len(scheduling) == 2
        and scheduling[0] == "iterate"
    ):
        return "iterate", _check_int("scheduling.iterate", scheduling[1], 1)
    raise ValueError(
        f"scheduling: expected 'frozen', 'previous' or ('iterate', n), got {scheduling!r}"
    )


def _markov_toeplitz(Fc: ControlWeighting, N1: int, m: int):
    """Block lower-triangular Toeplitz ((N+1)m)^2 of the Markov blocks of ``Fc``."""
    F0 = Fc.F0
    if Fc.Af.shape[0] == 0:
        return jnp.kron(jnp.eye(N1, dtype=F0.dtype), F0)

    def body(G, _):  # G = Af^j Bf
        return Fc.Af @ G, Fc.Cf @ G

    _, hs = jax.lax.scan(body, Fc.Bf, None, length=N1 - 1)  # h_1 .. h_N
    blocks = jnp.concatenate([F0[None], hs], axis=0)  # (N1, m, m)
    idx = np.arange(N1)[:, None] - np.arange(N1)[None, :]
    T = jnp.where((idx >= 0)[:, :, None, None], blocks[np.clip(idx, 0, None)], 0.0)
    return T.transpose(0, 2, 1, 3).reshape(N1 * m, N1 * m)


def _free_fc(Fc: ControlWeighting, xf, N1: int):
    """Free response of ``Fc`` to past controller outputs: ``Cf Af^i xf`` for i = 0..N, (N+1, m)."""
    m = Fc.F0.shape[0]
    if Fc.Af.shape[0] == 0:
        return jnp.zeros((N1, m), Fc.F0.dtype)

    def body(x, _):
        return Fc.Af @ x, Fc.Cf @ x

    _, f = jax.lax.scan(body, xf, None, length=N1)
    return f


def make_npgmv(
    model: StateDependentModel,
    *,
    horizon: int,
    delay: int = 0,
    beta: int = 1,
    profile=None,
    scheduling="previous",
    estimator: str = "kalman",
    input_subsystem: InputSubsystem | None = None,
    solver: str = "auto",
    newton_iters: int = 8,
    newton_backtracks: int = 12,
    constraints=None,
    qp_options: dict | None = None,
) -> Controller:
    """Build an NPGMV (or GPC) controller.

    Args:
      model: the controller's state-dependent model.
      horizon: N >= 0; errors ``t+k .. t+k+N`` are predicted.
      delay: common transport delay k >= 0.
      beta: 0 absolute control (v = u), 1 incremental (v = Δu, integrator in the model).
      profile: control profile rows ``[interval_length, repetitions]`` covering N+1 samples
        (None: a move every sample).
      scheduling: ``"frozen"``, ``"previous"`` (default) or ``("iterate", n)``.
      estimator: ``"kalman"`` (reduced filter), ``"kalman_full"`` or ``"state"``.
      input_subsystem: nonlinear input subsystem ``W1`` (None: identity).
      solver: ``"auto"`` (special form for ``W1 = I``, Newton otherwise), ``"special"`` (LU),
        ``"cholesky"`` (the special form by Cholesky; requires a static symmetric positive
        semi-definite ``F0`` and no ``F1`` dynamics, checked by ``make_params``), ``"newton"``, or
        ``"gpc"`` (Cholesky on the symmetric GPC matrix; requires ``Fc = 0``).
      newton_iters: fixed Newton budget (general form).
      newton_backtracks: step halvings tried per Newton iteration (damped Newton: the first
        step length that decreases ``||Φ||`` is taken; none: the iterate is kept).
      constraints: optional limits (see :mod:`npgmv_jax.constraints`) making the step solve a QP.
      qp_options: options for the QP solver (iterations, tolerance).
    """
    if not isinstance(model, StateDependentModel):
        raise ValueError(f"model: expected a StateDependentModel, got {type(model).__name__}")
    N = _check_int("horizon", horizon, 0)
    k = _check_int("delay", delay, 0)
    if beta not in (0, 1) or isinstance(beta, bool):
        raise ValueError(f"beta: expected 0 or 1, got {beta!r}")
    prof = validate_profile(profile, N)
    sched, n_iter = _parse_scheduling(scheduling)
    if estimator not in est_mod.ESTIMATORS:
        raise ValueError(f"estimator: expected one of {est_mod.ESTIMATORS}, got {estimator!r}")
    if solver not in SOLVERS:
        raise ValueError(f"solver: expected one of {SOLVERS}, got {solver!r}")
    newton_iters = _check_int("newton_iters", newton_iters, 1)
    newton_backtracks = _check_int("newton_backtracks", newton_backtracks, 1)
    W1 = input_subsystem if input_subsystem is not None else identity_input()
    if not isinstance(W1, InputSubsystem):
        raise ValueError(f"input_subsystem: expected an InputSubsystem, got {type(W1).__name__}")
    if solver == "auto":
        solver = "special" if W1.is_identity else "newton"
    if solver in ("special", "cholesky", "gpc") and not W1.is_identity:
        raise ValueError(f"solver: {solver!r} needs W1 = I; use 'newton' for a nonlinear W1")
    if constraints is not None and solver == "newton":
        raise ValueError("constraints: the constrained QP needs W1 = I (solver 'special' or 'gpc')")
    m = model.m
    T_np = connection_matrix(prof, m, incremental=bool(beta))
    S_np = first_sample_selector(prof, m)
    N1 = N + 1
    T_identity = T_np.shape[0] == T_np.shape[1] and bool(np.all(T_np == np.eye(T_np.shape[0])))
    nv = sum(r for _, r in prof)
    qp_options = dict(qp_options or {})
    bad_opts = set(qp_options) - {"iters", "tol"}
    if bad_opts:
        raise ValueError(f"qp_options: unknown keys {sorted(bad_opts)}, expected 'iters', 'tol'")
    if constraints is not None:
        from .constraints import Limits, has_output_limits, limit_blocks

        if not isinstance(constraints, Limits):
            raise ValueError(
                f"constraints: expected npgmv_jax.constraints.Limits (make_limits), "
                f"got {type(constraints).__name__}"
            )
        if constraints.u_min.shape != (m,) or constraints.y_min.shape not in ((0,), (model.r,)):
            raise ValueError(
                f"constraints: expected limits for m = {m} inputs and r = {model.r} "
                f"outputs, got u {constraints.u_min.shape}, y {constraints.y_min.shape}"
            )
        cons_blocks = limit_blocks(constraints)
        cons_soft = has_output_limits(constraints)
        cons_limits = constraints
        if not cons_blocks and not cons_soft:
            constraints = None  # all limits infinite: the unconstrained step exactly

    # ------------------------------------------------------------------ params construction
    def make_params(
        theta, *, Pc=None, Fc=None, lam=0.0, dist=None, Rf=None, q_std=None, dtype=None
    ) -> NPGMVParams:
        """Validated :class:`NPGMVParams` (concrete arrays; raises ``ValueError`` naming fields).

        Args:
          theta: plant parameters (pytree of arrays).
          Pc: :class:`ErrorWeighting` (default: ``Ep = I_r``, no dynamics).
          Fc: :class:`ControlWeighting` (default: ``F0 = 0``).
          lam: Λ_Nu, scalar, (nv,) or (nv, m).
          dist: :class:`Disturbance` (default: none).
          Rf: (rm, rm) measurement-noise covariance, or a scalar/vector variance (default 1e-4 I).
          q_std: (nw0,) process-noise std (default ones).
          dtype: float dtype of all leaves (default: jnp's default float).
        """
        dt = dtype or jnp.zeros(()).dtype
        cast = lambda x: jnp.asarray(x, dt)
        Pc = error_weighting_static(np.eye(model.r), dt) if Pc is None else Pc
        Fc = control_weighting_static(np.zeros((m, m)), dtype=dt) if Fc is None else Fc
        dist = no_disturbance(model.r, model.rm, dt) if dist is None else dist
        Pc = ErrorWeighting(*map(cast, Pc))
        Fc = ControlWeighting(*map(cast, Fc))
        dist = Disturbance(*map(cast, dist))
        lam = cast(lam)
        if lam.ndim == 0:
            lam = jnp.full((nv, m), lam, dt)
        elif lam.shape == (nv,):
            lam = jnp.repeat(lam[:, None], m, axis=1)
        if lam.shape != (nv, m):
            raise ValueError(
                f"lam: expected a scalar, ({nv},) or ({nv}, {m}), got shape {lam.shape}"
            )
        Rf = 1e-4 if Rf is None else Rf
        Rf = cast(Rf)
        if Rf.ndim < 2:
            if Rf.shape not in ((), (model.rm,)):
                raise ValueError(
                    f"Rf: expected a scalar, ({model.rm},) variances or "
                    f"({model.rm}, {model.rm}), got shape {Rf.shape}"
                )
            Rf = jnp.diag(jnp.broadcast_to(Rf, (model.rm,)))
        q_std = jnp.ones((model.nw0,), dt) if q_std is None else cast(q_std)
        if q_std.shape not in ((), (model.nw0,)):
            raise ValueError(f"q_std: expected a scalar or ({model.nw0},), got shape {q_std.shape}")
        q_std = jnp.broadcast_to(q_std, (model.nw0,))
        p = NPGMVParams(jax.tree_util.tree_map(cast, theta), Pc, Fc, lam, dist, Rf, q_std)
        validate_params(p)
        return p

    def validate_params(p: NPGMVParams):
        Ap, Bp, Cp, Ep = p.Pc
        npp = Ap.shape[0] if np.ndim(Ap) == 2 else -1
        re = Ep.shape[0] if np.ndim(Ep) == 2 else -1
        expect = {
            "Pc.Ap": (npp, npp),
            "Pc.Bp": (npp, model.r),
            "Pc.Cp": (re, npp),
            "Pc.Ep": (re, model.r),
        }
        nfc = p.Fc.Af.shape[0]
        expect.update({"Fc.Af": (nfc, nfc), "Fc.Bf": (nfc, m), "Fc.Cf": (m, nfc), "Fc.F0": (m, m)})
        nd = p.dist.Ad.shape[0] if np.ndim(p.dist.Ad) == 2 else -1
        nw = p.dist.Dd.shape[1] if np.ndim(p.dist.Dd) == 2 else "nw"
        expect.update(
            {
                "dist.Ad": (nd, nd),
                "dist.Dd": (nd, nw),
                "dist.Cd": (model.r, nd),
                "dist.Cdm": (model.rm, nd),
                "Rf": (model.rm, model.rm),
            }
        )
        leaves = {"Pc." + f: v for f, v in p.Pc._asdict().items()}
        leaves.update({"Fc." + f: v for f, v in p.Fc._asdict().items()})
        leaves.update({"dist." + f: v for f, v in p.dist._asdict().items()})
        leaves.update({"Rf": p.Rf, "lam": p.lam, "q_std": p.q_std})
        for name, shape in expect.items():
            if tuple(np.shape(leaves[name])) != tuple(shape):
                raise ValueError(
                    f"{name}: expected shape {tuple(shape)}, got {tuple(np.shape(leaves[name]))}"
                )
        for name, val in leaves.items():
            arr = np.asarray(val)
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: expected finite values, got {arr.tolist()!r}")
        Rf = np.asarray(p.Rf, dtype=float)
        if estimator != "state":
            if not np.allclose(Rf, Rf.T) or np.min(np.linalg.eigvalsh(0.5 * (Rf + Rf.T))) <= 0:
                raise ValueError(
                    f"Rf: expected a symmetric positive-definite covariance, got {Rf.tolist()!r}"
                )
        if solver == "gpc" and np.any(np.asarray(p.Fc.F0) != 0) or (solver == "gpc" and nfc > 0):
            raise ValueError("Fc: solver 'gpc' needs Fc = 0 (use 'special' for NPGMV)")
        if solver == "cholesky":
            F0 = np.asarray(p.Fc.F0, dtype=float)
            scale = max(float(np.max(np.abs(F0))), 1e-300)
            if nfc > 0:
                raise ValueError(
                    f"Fc: solver 'cholesky' needs a static Fc (no F1 dynamics), got {nfc} "
                    "F1 states; use solver 'special'"
                )
            if np.max(np.abs(F0 - F0.T)) > 1e-12 * scale or (
                np.min(np.linalg.eigvalsh(0.5 * (F0 + F0.T))) < -1e-12 * scale
            ):
                raise ValueError(
                    "Fc.F0: solver 'cholesky' needs a symmetric positive semi-definite F0, "
                    f"got {F0.tolist()!r}; use solver 'special'"
                )
        # model sizes / measurement through term at a nominal point
        fdt = p.Rf.dtype
        mats = model.matrices(
            jnp.zeros(model.n0, fdt), jnp.zeros(m, fdt), jnp.zeros(model.n_p, fdt), p.theta
        )
        msz = {
            "A0": (model.n0, model.n0),
            "B0": (model.n0, m),
            "C0": (model.r, model.n0),
            "E0": (model.r, m),
            "C0m": (model.rm, model.n0),
            "E0m": (model.rm, m),
            "D0": (model.n0, model.nw0),
        }
        for name, shape in msz.items():
            got = tuple(np.shape(getattr(mats, name)))
            if got != shape:
                raise ValueError(f"model.matrices().{name}: expected shape {shape}, got {got}")
        if k == 0 and estimator != "state" and np.any(np.asarray(mats.E0m) != 0):
            raise ValueError(
                "delay: k = 0 with a measurement through term E0m != 0 creates an algebraic loop; "
                "expected k >= 1 or E0m = 0"
            )

    # ------------------------------------------------------------------ init
    def init(params: NPGMVParams, x0_hat=None, P0=None, u_prev=None, u0_prev=None) -> NPGMVState:
        """Initial controller state.

        Args:
          x0_hat: (n0 + nd,) prior mean of ``[x0; xd]`` at t = 0 (default zeros).
          P0: (n0 + nd, n0 + nd) prior covariance (default identity).
          u_prev: (m,) control before t = 0 (plant at rest), default zeros.
          u0_prev: (m,) ``W1`` output before t = 0 (default ``u_prev``).
        """
        sz = sizes_of(model, params, beta)
        dt = params.Rf.dtype
        nx = sz.n0 + sz.nd
        x_pl = jnp.zeros(nx, dt) if x0_hat is None else jnp.asarray(x0_hat, dt)
        u_prev = jnp.zeros(m, dt) if u_prev is None else jnp.asarray(u_prev, dt)
        u0_prev = u_prev if u0_prev is None else jnp.asarray(u0_prev, dt)
        xi = u0_prev if beta else jnp.zeros(0, dt)
        xhat = jnp.concatenate([x_pl, jnp.zeros(sz.np, dt), xi])
        nf = est_mod.filtered_size(estimator, sz.n0, sz.nd, sz.n)
        P = jnp.zeros((nf, nf), dt)
        if nf:
            P0 = jnp.eye(nx, dtype=dt) if P0 is None else jnp.asarray(P0, dt)
            P = P.at[:nx, :nx].set(P0)
        buf = jnp.zeros((k, m), dt) if beta else jnp.broadcast_to(u0_prev, (k, m))
        plan = jnp.zeros((N1, m), dt) if beta else jnp.broadcast_to(u0_prev, (N1, m))
        return NPGMVState(
            est=est_mod.EstimatorState(xhat, P),
            buf=jnp.asarray(buf),
            u_prev=u_prev,
            u0_prev=u0_prev,
            s_w=W1.init(params.theta),
            xf=jnp.zeros(params.Fc.Af.shape[0], dt),
            V=jnp.asarray(S_np, dt) @ plan.reshape(-1),
            du0_plan=jnp.asarray(plan),
            B_last=jnp.zeros((sz.n, m), dt),
            t=jnp.zeros((), jnp.int32),
        )

    # ------------------------------------------------------------------ W1 over the horizon
    def w1_horizon(theta, s_w, u_prev, u0_prev, dU):
        """``ΔU0 = W1_N(ΔU)``: (N+1, m) -> (N+1, m), scanning the stateful operator."""
        U = u_prev + jnp.cumsum(dU, axis=0) if beta else dU

        def body(s, u):
            u0, s = W1.apply(theta, s, u)
            return s, u0

        _, U0 = jax.lax.scan(body, s_w, U)
        if beta:
            return U0 - jnp.concatenate([u0_prev[None], U0[:-1]], axis=0)
        return U0

    # ------------------------------------------------------------------ one solve
    def solve(params, state, pred, TF, f_free, V_warm, cons_ctx):
        T = jnp.asarray(T_np, pred.YP.dtype)
        YT = pred.YP if T_identity else pred.YP @ T  # ((N+1) re, nV)
        dt_vec = pred.Dt.reshape(-1)
        lam2 = params.lam.reshape(-1) ** 2
        zero = jnp.zeros((), jnp.int32)
        qp_info = (zero, zero, jnp.zeros((), dt_vec.dtype), jnp.zeros((), dt_vec.dtype))
        if solver == "newton":
            Sm = jnp.asarray(S_np, T.dtype)

            def phi(V):
                dU = (T @ V).reshape(N1, m)
                dU0 = w1_horizon(params.theta, state.s_w, state.u_prev, state.u0_prev, dU)
                e = dt_vec + pred.YP @ dU0.reshape(-1)
                return (
                    YT.T @ e + lam2 * (Sm @ dU0.reshape(-1)) + T.T @ (f_free + TF @ dU.reshape(-1))
                )

            def newton(V, _):
                # damped Newton: backtrack a = 1, 1/2, ... until ||Φ|| decreases (Armijo-like)
                F = phi(V)
                J = jax.jacfwd(phi)(V)
                step = jnp.linalg.solve(J, F)
                nF = jnp.linalg.norm(F)

                def trial(carry, a):
                    best, found = carry
                    Vt = V - a * step
                    nt = jnp.linalg.norm(phi(Vt))
                    ok = (~found) & jnp.isfinite(nt) & (nt <= (1.0 - 1e-4 * a) * nF)
                    return (jnp.where(ok, Vt, best), found | ok), None

                alphas = 0.5 ** jnp.arange(newton_backtracks, dtype=V.dtype)
                (Vn, _), _ = jax.lax.scan(trial, (V, jnp.zeros((), bool)), alphas)
                return Vn, None

            V, _ = jax.lax.scan(newton, V_warm, None, length=newton_iters)
            res = jnp.linalg.norm(phi(V))
            dU = (T @ V).reshape(N1, m)
            dU0 = w1_horizon(params.theta, state.s_w, state.u_prev, state.u0_prev, dU)
            return V, dU, dU0, res, jnp.asarray(newton_iters, jnp.int32), qp_info
        b = YT.T @ dt_vec + (f_free if T_identity else T.T @ f_free)
        if solver == "gpc":
            M = YT.T @ YT + jnp.diag(lam2)
        else:
            M = YT.T @ YT + (TF if T_identity else T.T @ TF @ T) + jnp.diag(lam2)
        if constraints is not None:
            hard, soft = constraint_rows(
                cons_limits,
                T_np,
                beta,
                state.u_prev,
                m,
                pred.y_free if cons_soft else None,
                pred.Gy if cons_soft else None,
                blocks=cons_blocks,
            )
            V, ci = solve_constrained(
                M,
                b,
                hard.G,
                hard.lo,
                hard.hi,
                (V_warm, None),
                soft=soft,
                objective="cost" if solver == "gpc" else "signal",  # spec §7
                **qp_options,
            )
            qp_info = (ci.status, ci.iterations, ci.max_violation, ci.soft_violation)
        elif solver in ("gpc", "cholesky"):
            V = -cho_solve(cho_factor(M), b)
        else:
            V = -jnp.linalg.solve(M, b)
        res = jnp.linalg.norm(M @ V + b)
        dU = (T @ V).reshape(N1, m)
        return V, dU, dU, res, jnp.zeros((), jnp.int32), qp_info

    # ------------------------------------------------------------------ step
    def step(params: NPGMVParams, state: NPGMVState, observation, r_preview, signals=None):
        """One control step at time t.

        Args:
          params: :class:`NPGMVParams`.
          state: :class:`NPGMVState` from ``init`` or the previous step.
          observation: ``zm(t)`` (rm,) for the Kalman estimators, ``[x0; xd](t)`` for ``"state"``.
          r_preview: (k+N+1, r) reference ``r(t .. t+k+N)``.
          signals: optional :class:`Signals` of known ``p, d, dm, d0`` over the same window
            (``r`` field ignored; zeros where None).

        Returns:
          ``(u, state, diagnostics)``: ``u`` (m,) the control to apply at time t.
        """
        sz = sizes_of(model, params, beta)
        dt = params.Rf.dtype
        L = k + N1
        r_preview = jnp.asarray(r_preview, dt).reshape(L, model.r)
        sig = _fill_signals(signals, r_preview, L, model, dt)
        # delayed input Δu0(t-k) (proxy for k = 0: hold the last u0)
        if k:
            du0_d = state.buf[0]
        else:
            du0_d = jnp.zeros(m, dt) if beta else state.u0_prev
        # 1. measurement update
        aug_c = eval_aug(model, params, sz, beta, state.est.xhat, du0_d, sig.p[0])
        x_tt, P_tt, innov = est_mod.correct(
            estimator, aug_c, state.est, observation, sig.dm[0], du0_d, params.Rf, sz.n0 + sz.nd
        )
        # 2. k-step prediction (its first matrices are shared with the filter's time update)
        aug_t = eval_aug(model, params, sz, beta, x_tt, du0_d, sig.p[0]) if k else None
        x_tk = predict_k_steps(model, params, sz, beta, x_tt, state.buf, sig, aug_t)
        sig_h = Signals(*(s[k:] for s in sig))
        # 3. control weighting pieces
        TF = _markov_toeplitz(params.Fc, N1, m)
        f_free = _free_fc(params.Fc, state.xf, N1).reshape(-1)
        # 4. scheduling trajectory, prediction and solve
        shifted = jnp.concatenate([state.du0_plan[1:], state.du0_plan[-1:]], axis=0)
        T = jnp.asarray(T_np, dt)
        Sm = jnp.asarray(S_np, dt)
        V_prev_full = (T @ state.V).reshape(N1, m)
        V_warm = Sm @ jnp.concatenate([V_prev_full[1:], V_prev_full[-1:]], axis=0).reshape(-1)
        frozen_du = (jnp.zeros(m, dt) if beta else state.u0_prev) if sched == "frozen" else None
        pred = predict_horizon(model, params, sz, beta, x_tk, shifted, sig_h, frozen_du)
        V, dU, dU0, res, its, qp_info = solve(params, state, pred, TF, f_free, V_warm, sig_h)
        for _ in range(n_iter):
            pred = predict_horizon(model, params, sz, beta, x_tk, dU0, sig_h, None)
            V, dU, dU0, res, its, qp_info = solve(params, state, pred, TF, f_free, V, sig_h)
        # 5. receding horizon: apply the first sample
        v = dU[0]
        u = state.u_prev + v if beta else v
        u0, s_w = W1.apply(params.theta, state.s_w, u)
        du0 = u0 - state.u0_prev if beta else u0
        # 6. filter time update to t+1
        du0_now = state.buf[0] if k else du0
        aug_p = aug_t if k else eval_aug(model, params, sz, beta, x_tt, du0_now, sig.p[0])
        dx_t, _ = _offsets(aug_p, sz, sig, 0)
        est = est_mod.time_update(aug_p, x_tt, P_tt, du0_now, dx_t)
        buf = jnp.concatenate([state.buf[1:], du0[None]], axis=0) if k else state.buf
        xf = params.Fc.Af @ state.xf + params.Fc.Bf @ v
        ep_pred = pred.Dt + (pred.YP @ dU0.reshape(-1)).reshape(N1, sz.re)
        y_pred = pred.y_free + (pred.Gy @ dU0.reshape(-1)).reshape(N1, model.r)
        new_state = NPGMVState(est, buf, u, u0, s_w, xf, V, dU0, aug_p.B, state.t + 1)
        diag = Diagnostics(res, its, v, du0, ep_pred, y_pred, x_tk, innov, *qp_info)
        return u, new_state, diag

    # ------------------------------------------------------------------ anti-windup
    def correct_applied(params: NPGMVParams, state: NPGMVState, u_applied) -> NPGMVState:
        """Tell the controller the control actually applied at t (after actuator limits).

        Call it after ``step`` with the limited ``u_applied`` (m,): the controller's record of
        ``u(t)``, ``u0(t)``, the delay buffer, the filter's prediction and the ``Fc`` state are
        shifted by ``delta = u_applied - u_cmd``, so the estimator and the next move see what the
        plant got (anti-windup). Needs ``W1 = I``. For ``k = 0`` the filter's prediction is
        corrected with the last input matrix (exact when the model's matrices do not depend on
        ``u0``, e.g. the robot arm).
        """
        if not W1.is_identity:
            raise ValueError("correct_applied: needs W1 = I (input_subsystem is nonlinear)")
        delta = jnp.asarray(u_applied, state.u_prev.dtype) - state.u_prev
        if k:
            buf = state.buf.at[-1].add(delta)
            est = state.est
        else:
            buf = state.buf
            est = state.est._replace(xhat=state.est.xhat + state.B_last @ delta)
        xf = state.xf + params.Fc.Bf @ delta
        return state._replace(
            est=est,
            buf=buf,
            u_prev=state.u_prev + delta,
            u0_prev=state.u0_prev + delta,
            xf=xf,
            du0_plan=state.du0_plan.at[0].add(delta),
        )

    return Controller(
        init=init,
        step=step,
        make_params=make_params,
        correct_applied=correct_applied,
        model=model,
        horizon=N,
        delay=k,
        beta=int(beta),
        nv=nv,
        profile=prof,
        scheduling=sched,
        iterations=n_iter,
        estimator=estimator,
        solver=solver,
        T_u=T_np,
        S=S_np,
        input_subsystem=W1,
        constraints=constraints,
    )


def make_gpc(
    model: StateDependentModel,
    *,
    horizon: int,
    delay: int = 0,
    beta: int = 1,
    profile=None,
    scheduling="previous",
    estimator: str = "kalman",
    constraints=None,
    qp_options=None,
) -> Controller:
    """GPC for state-dependent systems (Theorem 1, eq (53)): NPGMV with ``W1 = I``, ``Fc = 0``,
    solved by Cholesky of the symmetric positive-definite ``T'Y'YT + Λ²``."""
    return make_npgmv(
        model,
        horizon=horizon,
        delay=delay,
        beta=beta,
        profile=profile,
        scheduling=scheduling,
        estimator=estimator,
        solver="gpc",
        constraints=constraints,
        qp_options=qp_options,
    )


def _offsets(aug, sz: Sizes, sig: Signals, i: int):
    from .model import aug_offsets

    return aug_offsets(aug, sz.n0, sz.nd, sz.ni, sig.r[i], sig.d[i], sig.d0[i])


def _fill_signals(signals, r_preview, L, model, dt) -> Signals:
    def get(name, dim):
        val = None if signals is None else getattr(signals, name)
        if val is None:
            return jnp.zeros((L, dim), dt)
        return jnp.asarray(val, dt).reshape(L, dim)

    return Signals(
        r_preview, get("p", model.n_p), get("d", model.r), get("dm", model.rm), get("d0", model.n0)
    )


def preview_window(seq, t, length):
    """Rows ``t .. t+length-1`` of ``seq`` (T, dim), the last row repeated past the end.

    Jittable with a traced ``t``; used to build ``r_preview`` from a stored reference.
    """
    T = seq.shape[0]
    idx = jnp.clip(t + jnp.arange(length), 0, T - 1)
    return seq[idx]


__all__ = [
    "Controller",
    "Diagnostics",
    "NPGMVParams",
    "NPGMVState",
    "make_gpc",
    "make_npgmv",
    "preview_window",
]
