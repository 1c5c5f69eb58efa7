"""A state-dependent controller model straight from an ODE ``x' = f(x, u, theta)``.

No hand factorisation: with deviation variables ``δx = x - x_eq``, ``δu = u - u_eq`` around an
operating point, the fundamental theorem of calculus along the segment ``s -> (x_eq + s δx,
u_eq + s δu)``, ``s in [0, 1]``, gives the *exact* factorisation::

    f(x_eq + δx, u_eq + δu) - f(x_eq, u_eq) = Ax(δx, δu) δx + Bu(δx, δu) δu
    Ax = ∫_0^1 ∂f/∂x(x_eq + s δx, u_eq + s δu) ds,   Bu = ∫_0^1 ∂f/∂u(...) ds

(:func:`exact_factorisation`). The integrals are evaluated by ``n_nodes``-point Gauss-Legendre
quadrature in ``s`` of Jacobians from ``jax.jacfwd``: exact (to rounding) for an ``f`` polynomial
of degree ``<= 2 n_nodes`` in ``(x, u)``, and exponentially convergent for an analytic ``f``. At
``δx = δu = 0`` the matrices are the Jacobians (the linearisation). Such state-dependent
factorisations are not unique (e.g. the robot arm's hand-written form (96) is a different one);
all reproduce the same ODE.

The controller model (:func:`from_ode`) freezes ``Ax, Bu`` at the model state and the delayed
input deviation ``(x0, u0(t-k))`` that ``StateDependentModel.matrices`` receives, and discretises
them by name: ``"zoh"`` (matrix exponential of the frozen matrices, exact for the frozen system
under a held input) or ``"euler"``. Outputs: ``y = C δx`` (a matrix), ``y = δx`` (None) or a
nonlinear ``h(x, theta)`` factorised the same way (``y = h(x_eq + δx) - h(x_eq)``, so display
maps add ``h(x_eq)`` back).

Operating points that are not equilibria (``f(x_eq, u_eq, theta) = f0 != 0``, e.g. the plant's
parameters ``theta`` differ from those the point was computed for), ``drift=``:

- ``"ignore"`` (default): the model is ``δx' = f(x_eq + δx, u_eq + δu) - f0``, i.e. the point
  is treated as an equilibrium; the drift ``f0`` acts on the real plant like a constant input
  disturbance, which integral action (``beta = 1``) or a disturbance model removes. Exact when
  ``f0 = 0``.
- ``"state"``: exact: one constant state ``c = 1`` is appended (``n0 = nx + 1``), with
  ``[δx; c]' = [[Ax, f0], [0, 0]] [δx; c] + [Bu; 0] δu`` (its ZOH carries ``∫ e^{Ax s} ds f0``).
  The estimator must start that state at 1 (:meth:`ODEModel.initial_state`); it has a
  marginally stable, uncontrollable mode at 1 by construction.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from npgmv_jax.model import SDMatrices, StateDependentModel
from npgmv_jax.plants.lti import c2d
from npgmv_jax.transforms import relative_degree

__all__ = [
    "DISCRETISATIONS",
    "DRIFT",
    "ODEModel",
    "exact_factorisation",
    "from_ode",
    "gauss_legendre_01",
    "model_relative_degree",
]

DISCRETISATIONS = ("zoh", "euler")
DRIFT = ("ignore", "state")


def gauss_legendre_01(n_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on ``[0, 1]`` (``n_nodes`` each, weights sum to 1)."""
    if isinstance(n_nodes, bool) or not isinstance(n_nodes, (int, np.integer)) or n_nodes < 1:
        raise ValueError(f"n_nodes: expected an int >= 1, got {n_nodes!r}")
    t, w = np.polynomial.legendre.leggauss(int(n_nodes))
    return (t + 1.0) / 2.0, w / 2.0


def exact_factorisation(f: Callable, n_nodes: int = 8) -> Callable:
    """``(x_eq, u_eq, dx, du, theta) -> (Ax (nx, nx), Bu (nx, m))`` with
    ``f(x_eq + dx, u_eq + du, theta) - f(x_eq, u_eq, theta) = Ax dx + Bu du`` (module docstring).

    Args:
      f: ``(x (nx,), u (m,), theta) -> xdot (nx,)``, pure JAX, differentiable in ``x`` and ``u``.
      n_nodes: Gauss-Legendre nodes in ``s`` (exact for polynomial ``f`` of degree
        ``<= 2 n_nodes``).

    The returned function is pure JAX (jit/vmap/grad); its dtype is that of ``dx``.
    """
    s_np, w_np = gauss_legendre_01(n_nodes)
    jac = jax.jacfwd(f, argnums=(0, 1))

    def factor(x_eq, u_eq, dx, du, theta):
        dt = jnp.result_type(dx, du)
        s, w = jnp.asarray(s_np, dt), jnp.asarray(w_np, dt)
        xe, ue = jnp.asarray(x_eq, dt), jnp.asarray(u_eq, dt)
        Jx, Ju = jax.vmap(lambda si: jac(xe + si * dx, ue + si * du, theta))(s)
        return jnp.tensordot(w, Jx, axes=1), jnp.tensordot(w, Ju, axes=1)

    return factor


def _output_factor(h: Callable, n_nodes: int) -> Callable:
    """``(x_eq, dx, theta) -> Cx (r, nx)`` with ``h(x_eq + dx) - h(x_eq) = Cx dx``."""
    fac = exact_factorisation(lambda x, u, theta: h(x, theta), n_nodes)

    def factor(x_eq, dx, theta):
        return fac(x_eq, jnp.zeros(0, dx.dtype), dx, jnp.zeros(0, dx.dtype), theta)[0]

    return factor


@dataclass(frozen=True)
class ODEModel(StateDependentModel):
    """A :class:`~npgmv_jax.model.StateDependentModel` built by :func:`from_ode`, with its pieces.

    Extra attributes:
      x_eq, u_eq: the operating point (NumPy, absolute coordinates).
      Ts, discretisation, drift: as given to :func:`from_ode`.
      continuous: ``(dx (nx,), du (m,), theta) -> (Ax, Bu)``, the exact factorisation.
      deviation_rhs: ``(dx, du, theta) -> δx'``, the deviation dynamics the model represents
        (``f(x_eq + dx, u_eq + du) - f0`` for ``drift="ignore"``, ``f(x_eq + dx, u_eq + du)``
        for ``"state"``).
      f0: ``theta -> f(x_eq, u_eq, theta)``, the drift at the operating point (0 at an equilibrium).
    """

    x_eq: Any = None
    u_eq: Any = None
    Ts: float = 0.0
    discretisation: str = "zoh"
    drift: str = "ignore"
    continuous: Callable | None = None
    deviation_rhs: Callable | None = None
    f0: Callable | None = None

    @property
    def nx(self) -> int:
        """Number of physical states (``n0`` less the drift state)."""
        return int(np.size(self.x_eq))

    def initial_state(self, dx=None) -> np.ndarray:
        """Model state for a deviation ``dx`` (default 0): ``dx``, with the constant 1 appended
        for ``drift="state"``. Use it as the estimator's prior mean ``x0_hat`` (with ``nd``
        disturbance states appended when there are any)."""
        dx = np.zeros(self.nx) if dx is None else np.asarray(dx, float).reshape(self.nx)
        return np.concatenate([dx, [1.0]]) if self.drift == "state" else dx


def _shape_of(fn, theta, *args) -> tuple:
    try:
        return tuple(jax.eval_shape(fn, *args).shape)
    except Exception as e:  # the function needs a theta to know its size
        raise ValueError(
            f"theta: the size of an output / disturbance function could not be inferred with "
            f"theta={'None' if theta is None else 'the theta given'} ({e}); pass a nominal "
            "theta to from_ode"
        ) from None


def _output(key, spec, x_eq, n_nodes, n_drift, theta):
    """``(r, fn(dx, theta) -> (r, nx + n_drift))`` for an output spec (None, matrix, function)."""
    nx = x_eq.size
    if callable(spec):
        shp = _shape_of(lambda x: spec(x, theta), theta, jnp.zeros(nx))
        if len(shp) != 1:
            raise ValueError(f"{key}: expected h(x, theta) of shape (r,), got {shp}")
        hfac, r = _output_factor(spec, n_nodes), shp[0]
    else:
        C = np.eye(nx) if spec is None else np.asarray(spec, float)
        if C.ndim != 2 or C.shape[1] != nx or not np.all(np.isfinite(C)):
            raise ValueError(
                f"{key}: expected None, a finite (r, {nx}) matrix or a function h(x, theta), "
                f"got shape {C.shape}"
            )
        hfac, r = None, C.shape[0]

    def matrix(dx, th):
        M = jnp.asarray(C, dx.dtype) if hfac is None else hfac(x_eq, dx, th)
        if not n_drift:
            return M
        return jnp.concatenate([M, jnp.zeros((M.shape[0], n_drift), dx.dtype)], axis=1)

    return r, matrix


def _disturbance(disturbance, nx, m, theta):
    """``(nw0, G_of(theta, dtype) -> (nx, nw0) or None)``."""
    if disturbance is None:
        return m, lambda th, dt: None
    if callable(disturbance):
        shape = _shape_of(lambda: jnp.asarray(disturbance(theta)), theta)
    else:
        shape = np.shape(disturbance)
    if len(shape) != 2 or shape[0] != nx:
        raise ValueError(f"disturbance: expected an ({nx}, nw0) matrix, got shape {shape}")
    G_of = lambda th, dt: jnp.asarray(disturbance(th) if callable(disturbance) else disturbance, dt)
    return shape[1], G_of


def _check_point(f, x_eq, u_eq, Ts, discretisation, drift):
    if not callable(f):
        raise ValueError(f"f: expected a callable f(x, u, theta), got {f!r}")
    x_eq = np.asarray(x_eq, float).reshape(-1)
    u_eq = np.asarray(u_eq, float).reshape(-1)
    if not (x_eq.size and u_eq.size and np.all(np.isfinite(x_eq)) and np.all(np.isfinite(u_eq))):
        raise ValueError(
            f"x_eq/u_eq: expected finite non-empty vectors, got {x_eq.tolist()} / {u_eq.tolist()}"
        )
    if isinstance(Ts, bool) or not isinstance(Ts, (int, float, np.floating, np.integer)) or Ts <= 0:
        raise ValueError(f"Ts: expected a float > 0, got {Ts!r}")
    if discretisation not in DISCRETISATIONS:
        raise ValueError(
            f"discretisation: expected one of {DISCRETISATIONS}, got {discretisation!r}"
        )
    if drift not in DRIFT:
        raise ValueError(f"drift: expected one of {DRIFT}, got {drift!r}")
    return x_eq, u_eq, float(Ts)


def from_ode(
    f: Callable,
    x_eq,
    u_eq,
    *,
    Ts: float,
    output=None,
    measured=None,
    disturbance=None,
    discretisation: str = "zoh",
    n_nodes: int = 8,
    drift: str = "ignore",
    max_squarings: int = 8,
    theta=None,
    name: str = "",
) -> ODEModel:
    """The controller's state-dependent model of ``x' = f(x, u, theta)`` in deviation variables.

    Args:
      f: ``(x (nx,), u (m,), theta) -> xdot (nx,)`` in absolute coordinates, pure JAX.
      x_eq, u_eq: the operating point, (nx,) and (m,) (concrete arrays).
      Ts: sample time > 0 of the controller.
      output: controlled output ``y``: None (``y = δx``), an (r, nx) matrix (``y = C δx``) or a
        function ``h(x, theta) -> (r,)`` (``y = h(x_eq + δx) - h(x_eq)``, factorised exactly).
      measured: measured output ``ym``, the same choices (default: ``output``).
      disturbance: process-noise input: None (``D0 = B0``, entering like the input), or a
        continuous (nx, nw0) matrix ``G`` / a function ``theta -> G`` (discretised with ``B``).
      discretisation: ``"zoh"`` or ``"euler"`` of the frozen matrices.
      n_nodes: Gauss-Legendre nodes of the factorisation.
      drift: ``"ignore"`` or ``"state"`` (see the module docstring).
      max_squarings: budget of the fixed-cost ZOH matrix exponential (``||M Ts||_1 <= 0.25 *
        2^max_squarings``; NaN beyond, which a rollout flags as diverged).
      theta: a nominal ``theta``, only to infer the sizes of a function ``output`` / ``measured``
        / ``disturbance`` (not needed when they do not read it, or for matrices).
      name: model label.

    Returns:
      :class:`ODEModel`. ``matrices(x0 (n0,), u0_delayed (m,), p (0,), theta)`` evaluates
      ``Ax, Bu`` at ``(δx, δu) = (x0[:nx], u0_delayed)`` and discretises them; ``E0 = E0m = 0``.
      Sizes: ``n0 = nx`` (+1 for ``drift="state"``), ``m``, ``r``, ``rm``, ``nw0``, ``n_p = 0``.
    """
    x_eq, u_eq, Ts = _check_point(f, x_eq, u_eq, Ts, discretisation, drift)
    nx, m, nd = x_eq.size, u_eq.size, int(drift == "state")
    fac = exact_factorisation(f, n_nodes)
    r, C_y = _output("output", output, x_eq, n_nodes, nd, theta)
    meas = output if measured is None else measured
    rm, C_m = _output("measured", meas, x_eq, n_nodes, nd, theta)
    nw0, G_of = _disturbance(disturbance, nx, m, theta)

    def at_point(dt, th):
        return f(jnp.asarray(x_eq, dt), jnp.asarray(u_eq, dt), th)

    def continuous(dx, du, th):
        return fac(x_eq, u_eq, dx, du, th)

    def deviation_rhs(dx, du, th):
        dt = jnp.result_type(dx, du)
        xdot = f(jnp.asarray(x_eq, dt) + dx, jnp.asarray(u_eq, dt) + du, th)
        return xdot if nd else xdot - at_point(dt, th)

    def matrices(x0, u0_delayed, p, th):
        del p
        dt = jnp.result_type(x0, u0_delayed)
        dx, du = x0[:nx], jnp.asarray(u0_delayed, dt)
        Ax, cols = continuous(dx, du, th)
        G = G_of(th, dt)
        if G is not None:
            cols = jnp.concatenate([cols, G], axis=1)
        if nd:  # the constant state c = 1 carries the drift f0
            f0 = at_point(dt, th).astype(dt)
            Ax = jnp.block([[Ax, f0[:, None]], [jnp.zeros((1, nx + 1), dt)]])
            cols = jnp.concatenate([cols, jnp.zeros((1, cols.shape[1]), dt)], axis=0)
        A0, BG = c2d(Ax, cols, Ts, discretisation, max_squarings=max_squarings)
        B0 = BG[:, :m]
        C0, C0m = C_y(dx, th), C_m(dx, th)
        return SDMatrices(
            A0=A0,
            B0=B0,
            C0=C0,
            E0=jnp.zeros((r, m), dt),
            C0m=C0m,
            E0m=jnp.zeros((rm, m), dt),
            D0=B0 if G is None else BG[:, m:],
        )

    return ODEModel(
        n0=nx + nd,
        m=m,
        r=r,
        rm=rm,
        nw0=nw0,
        matrices=matrices,
        n_p=0,
        name=name or f"ODE model ({discretisation}, Ts={Ts:g})",
        x_eq=x_eq,
        u_eq=u_eq,
        Ts=Ts,
        discretisation=discretisation,
        drift=drift,
        continuous=continuous,
        deviation_rhs=deviation_rhs,
        f0=lambda th: at_point(jnp.zeros(()).dtype, th),
    )


def model_relative_degree(model: StateDependentModel, theta, x0=None, u0=None, tol=1e-9) -> int:
    """Relative degree of ``y`` (:func:`~npgmv_jax.transforms.relative_degree`) of ``model`` at a
    point (default: zeros); ValueError when the transfer from ``u0`` to ``y`` vanishes."""
    dt = jnp.zeros(()).dtype
    x0 = jnp.zeros(model.n0, dt) if x0 is None else jnp.asarray(x0, dt)
    u0 = jnp.zeros(model.m, dt) if u0 is None else jnp.asarray(u0, dt)
    mats = jax.jit(model.matrices)(x0, u0, jnp.zeros(model.n_p, dt), theta)
    rd = relative_degree(mats, tol)
    if rd is None:
        raise ValueError(
            f"model {model.name!r}: the transfer from u0 to y vanishes at the point (all Markov "
            "parameters are zero); expected a controllable output"
        )
    return rd
