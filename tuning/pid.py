"""PID-derived cost weightings (paper §6.2, eq (91)).

For ``N = 0``, ``Lambda = 0``, ``W1 = I`` and ``T_u = I`` the NPGMV optimality condition is
``Fc v(t) + Y0' ep_hat(t+k|t) = 0`` with the through term ``Y0 = -Ep E0`` from ``Δu0(t)`` to
``ep(t+k)``. With ``Fc = F0 = -Y0' = (Ep E0)'`` it becomes ``Y0' (ep_hat - v) = 0``, i.e.
``v(t) = ep_hat(t+k|t)``: the controller output *is* the weighted predicted error. Choosing ``Pc``
so that ``ep = K e`` makes NPGMV the PID ``K`` acting on the k-step-ahead predicted error (a Smith
predictor):

============  ====================================  ==========================  ===============
``beta``      ``form``                              ``Pc``                      ``Fc``
============  ====================================  ==========================  ===============
0             (absolute control)                    ``K``                       ``F0``
1             ``"absolute"`` (default)              ``K``                       ``F0/(1 - z^-1)``
1             ``"velocity"``                        ``(1 - z^-1) K``            ``F0``
============  ====================================  ==========================  ===============

with ``F0 = (Ep E0)'`` and ``Ep`` the direct term of ``Pc`` (the same for both beta = 1 forms).
``K`` is the discrete PID of :func:`npgmv_jax.model.pid_tf`, per channel::

    K(z^-1) = kp + ki Ts/(1 - z^-1) + kd (1 - z^-1)/(Ts + tf (1 - z^-1))

The matrix of the N = 0 solve is ``Y0'Y0 + F0 = (Ep E0)'(I + Ep E0)``: it needs ``dim ep = m``,
``Y0`` invertible and ``det(I + Ep E0) != 0`` (the delay-free PID loop well posed). All three are
checked at construction (``ValueError`` naming the value). A plant without a through term
(``E0 = 0``) must first be re-parametrised with :func:`npgmv_jax.transforms.expose_through_term`.

With ``form="absolute"`` the state of ``Fc`` is the integral of ``v`` (= ``u(t-1)``); it starts at
zero, so a loop that starts with ``u(-1) != 0`` must set ``state.xf`` to it
(:func:`absolute_form_state`).

Which beta = 1 form (the default is ``"absolute"``; ``"velocity"`` on request): both are exact
under the §9 start-up condition (zero error for ``t < k``) on the nominal model. Otherwise they
differ. The velocity form applies ``u(t) = sum_{tau<=t} Δu(tau)`` with
``Δu(tau) = [(1 - z^-1) K e](tau + k)``: it weights only the *change* of the PID output, so the
absolute level of ``u`` is unweighted; model mismatch, noise or a non-zero start error (the sum
telescopes to ``[K e](t+k) - [K e](k-1)``) shift it for good, and only integral action, if any,
makes up for it. The absolute form keeps position action (``u(t) = [K e](t+k)``). On the ZOH arm
(through term exposed, d = 1) with a reference of 0.144 rad on q2 already at t = 0 the velocity
form tracked q2 with an RMS error of 0.36 rad against about 0.077 for ``beta = 0`` and the
absolute form; with the PD's own gains, no limits and the Kalman filter on the RK4 arm the velocity
form drifted (q2 to about 150 deg) while the absolute form tracked better than the PD itself.
Off the nominal model the two forms are different controllers: on the SISO example with the
Kalman filter, k = 1 and the same PID, the small-gain margin
(:func:`npgmv_jax.stability.small_gain_margin`) was 1.52 for the velocity form and 0.93 for the
absolute one.

Horizons ``N > 0`` (a starting point, not an identity), ``scaling``: the rows of ``Fc`` are
multiplied by a per-channel ``c`` (``Pc`` is kept, so ``ep`` stays the PID's output) computed from
the frozen model's horizon sensitivities ``Y_P`` at the operating point
(:mod:`tuning.weights`, equations there; needs ``plant=`` and the ``profile``):

- ``"gain"`` (:func:`pid_start_weights`' default): ``c`` such that the first move's response to a
  constant predicted weighted error, ``v = G_N d``, has the N = 0 law's diagonal gain
  ``(I + Ep E0)^-1``. On the arm (N = 40, profile [[1,5],[4,9]], the study's PD gains) ``c`` is
  142/86 and the control costing acts (RMS error 2.3/3.6 deg, torque std 12/6 N m; PD 6.8/7.2
  deg, 50/54 N m);
- ``"hessian"``: ``c`` keeps the first move's Hessian-diagonal ratio
  ``[T' Toeplitz_F T]_jj / [T' Y_P' Y_P T]_jj`` at its N = 0 value ``F0_jj / ||Y0 e_j||^2``. On
  the arm ``c`` is about 5e5 (the sensitivities grow like ``(i+1)^2``, so ``c ~ N^5/5``) and the
  law hardly moves the arm (RMS error 83/162 deg on the study's reference, PD 6.8/7.2);
- ``"spread"`` (the default of :func:`pid_weights`, kept for compatibility): ``Pc / sqrt(N+1)``,
  the same law as ``c = N + 1``: the Hessian rule for flat sensitivities ``Y_i = Y0``;
- ``"none"`` keeps the N = 0 weights.

``control="lambda"`` instead moves the control weight to the move penalty, ``Lambda^2 = F0``
(``Fc = 0``): for a SISO plant with ``Ep E0 > 0`` this is the same N = 0 law (a symmetric
matrix, so even GPC can use it); for MIMO only the diagonal of the symmetric part of ``F0`` is
kept (``Lambda`` is per channel), an approximation. Not available with ``form="absolute"``.

State-dependent ``F0`` (:func:`state_dependent_f0`): ``F0`` frozen at one point makes the realised
law ``u = -F0^-1 Y0(x)' ep_hat``, off the PID by ``Y0(x0)^-T Y0(x)'`` (on the arm
``H(q0) H(q)^-1``). The wrapper re-evaluates ``F0(t) = diag(c) (Ep E0(xhat(t+k|t)))'`` inside
every step, so that at N = 0 ``Y0(t)' (ep_hat - u) = 0``, i.e. ``u(t) = ep_hat(t+k|t)`` at every
state.

Families (candidates of the robust search, paper §6.2): :func:`pid_grid` (Cartesian product), :func:`pid_random`
(log-uniform or uniform draws from a seed) and :class:`PIDGains` lists all give stacked gains
``(C, m)``; :func:`pid_family` turns them into one stacked :class:`PIDWeighting` (leading axis ``C``
on every leaf, same shapes for every candidate), so ``jax.vmap`` over candidates just works with
:func:`apply_weights` inside the mapped function.

Realisation of ``Pc`` (per channel, fixed size so that candidates stack): an integrator state when
the family has integral action (``ki != 0`` anywhere), a derivative state when it has derivative
action (``kd != 0`` anywhere); the velocity form adds the ``e(t-1)`` state. An unused state would be
a dead (unobservable) mode of the weighting filter: a pole at 1 for the integrator, which would
make the weighting state drift; so it is left out unless asked for (``integral=True``).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from npgmv_jax.model import (
    ControlWeighting,
    ErrorWeighting,
    SDMatrices,
    StateDependentModel,
    tf_to_ss,
)
from npgmv_jax.profiles import validate_profile
from tuning.pid_gains import PIDGains, pid_gains, pid_grid, pid_random, stack_gains
from tuning.state_f0 import state_dependent_f0
from tuning.weights import control_scale, horizon_sensitivity, pid_gain_basis

__all__ = [
    "PIDGains",
    "PIDWeighting",
    "absolute_form_state",
    "apply_weights",
    "frozen_matrices",
    "nominal_through_term",
    "pid_error_weighting",
    "pid_gain_basis",
    "pid_family",
    "pid_gains",
    "pid_grid",
    "pid_random",
    "pid_row_scale",
    "pid_start_weights",
    "pid_weights",
    "stack_gains",
    "state_dependent_f0",
]

FORMS = ("velocity", "absolute")
SCALINGS = ("gain", "hessian", "spread", "none")
CONTROLS = ("fc", "lambda")


class PIDWeighting(NamedTuple):
    """Weightings for NPGMV: plug into ``NPGMVParams`` with :func:`apply_weights`."""

    Pc: ErrorWeighting  # error weighting (np = m * states per channel)
    Fc: ControlWeighting  # control weighting (static F0, or F0/(1 - z^-1))
    lam: Any  # (nv, m) move penalty Lambda_Nu (zeros unless control="lambda")


# ----------------------------------------------------------------------------------------------
# Weighting filters
# ----------------------------------------------------------------------------------------------


def _ocf(num: np.ndarray, den: np.ndarray, q: int):
    """Observable canonical form of ``num/den`` in ``z^-1`` with exactly ``q`` states (no
    trimming, so the size does not depend on the values). ``den[0] = 1``."""
    return tf_to_ss(num, den, order=q)


def _channel_tf(kp, ki, kd, tf, Ts, form, integral, derivative):
    """``(num, den, q)`` of ``K`` (``form="absolute"``) or ``(1 - z^-1) K`` (``"velocity"``)."""
    one_m = np.array([1.0, -1.0])
    a = tf / (Ts + tf)
    g = kd / (Ts + tf)
    lag = np.array([1.0, -a]) if derivative else np.array([1.0])  # 1 - a z^-1
    integ = one_m if (integral and form == "absolute") else np.array([1.0])
    den = np.polymul(integ, lag)
    # K (1 - z^-1)^[velocity] times den
    terms = []
    if form == "absolute":
        terms.append(kp * den)
        if integral:
            terms.append(ki * Ts * lag)
        if derivative:
            terms.append(g * np.polymul(one_m, integ))
    else:
        terms.append(kp * np.polymul(one_m, lag))
        if integral:
            terms.append(ki * Ts * lag)
        if derivative:
            terms.append(g * np.polymul(one_m, one_m))
    q = max(max(t.size for t in terms), den.size) - 1
    num = np.zeros(q + 1)
    for t in terms:
        num[: t.size] += t
    return num, den, q


def _direct_term(g: PIDGains, Ts: float, integral: bool, derivative: bool) -> np.ndarray:
    """``Ep``: the leading coefficient of ``K`` (and of ``(1 - z^-1) K``), per channel (m,)."""
    return (
        np.asarray(g.kp)
        + (np.asarray(g.ki) * Ts if integral else 0.0)
        + (np.asarray(g.kd) / (Ts + np.asarray(g.tf)) if derivative else 0.0)
    )


def _structure(g: PIDGains, integral, derivative):
    ki, kd = np.asarray(g.ki), np.asarray(g.kd)
    integral = bool(np.any(ki != 0)) if integral is None else bool(integral)
    derivative = bool(np.any(kd != 0)) if derivative is None else bool(derivative)
    if not integral and np.any(ki != 0):
        raise ValueError(f"pid.ki: integral=False but ki = {ki.tolist()!r} != 0")
    if not derivative and np.any(kd != 0):
        raise ValueError(f"pid.kd: derivative=False but kd = {kd.tolist()!r} != 0")
    return integral, derivative


def _check_Ts(Ts) -> float:
    if (
        isinstance(Ts, bool)
        or not isinstance(Ts, (int, float, np.floating, np.integer))
        or (not Ts > 0)
    ):
        raise ValueError(f"Ts: expected a float > 0, got {Ts!r}")
    return float(Ts)


def pid_error_weighting(
    gains: PIDGains,
    Ts: float,
    *,
    form: str = "absolute",
    integral: bool | None = None,
    derivative: bool | None = None,
    dtype=None,
) -> ErrorWeighting:
    """Diagonal error weighting ``Pc = K`` (``form="absolute"``) or ``(1 - z^-1) K``
    (``"velocity"``), one PID per channel, as a fixed-size state space (see module docstring).

    Args:
      gains: one candidate, each field (m,).
      Ts: sample time (> 0).
      form: ``"absolute"`` or ``"velocity"``.
      integral, derivative: include the integrator / derivative state (default: when some
        ``ki`` / ``kd`` is non-zero).
    """
    Ts = _check_Ts(Ts)
    if form not in FORMS:
        raise ValueError(f"form: expected one of {FORMS}, got {form!r}")
    integral, derivative = _structure(gains, integral, derivative)
    parts = [
        _ocf(
            *_channel_tf(float(kp), float(ki), float(kd), float(tf), Ts, form, integral, derivative)
        )
        for kp, ki, kd, tf in zip(
            *(np.atleast_1d(np.asarray(x, float)) for x in gains), strict=True
        )
    ]
    dt = dtype or jnp.zeros(()).dtype
    return ErrorWeighting(*(jnp.asarray(_blockdiag([p[i] for p in parts]), dt) for i in range(4)))


def _blockdiag(mats) -> np.ndarray:
    out = np.zeros((sum(M.shape[0] for M in mats), sum(M.shape[1] for M in mats)))
    i = j = 0
    for M in mats:
        out[i : i + M.shape[0], j : j + M.shape[1]] = M
        i, j = i + M.shape[0], j + M.shape[1]
    return out


def nominal_through_term(model: StateDependentModel, theta, x0=None, u0=None, p=None) -> np.ndarray:
    """``E0`` (r, m) of ``model`` at a nominal point (default zeros), for :func:`pid_weights`."""
    dt = jnp.zeros(()).dtype
    x0 = jnp.zeros(model.n0, dt) if x0 is None else jnp.asarray(x0)
    u0 = jnp.zeros(model.m, dt) if u0 is None else jnp.asarray(u0)
    p = jnp.zeros(model.n_p, dt) if p is None else jnp.asarray(p)
    return np.asarray(jax.jit(model.matrices)(x0, u0, p, theta).E0, float)


def _validate_through_term(Ep: np.ndarray, E0: np.ndarray, tol: float):
    r, m = E0.shape
    if Ep.shape[0] != m or r != m:
        raise ValueError(
            f"pid: the PID-derived weighting needs dim ep = r = m (one PID per input channel); "
            f"got {Ep.shape[0]} PID channels, E0 of shape {E0.shape} (r = {r}, m = {m})"
        )
    EpE0 = Ep[:, None] * E0
    sv = np.linalg.svd(EpE0, compute_uv=False)
    if not np.all(np.isfinite(sv)) or sv[-1] <= tol * max(sv[0], 1.0):
        raise ValueError(
            f"pid: Y0 = -Ep E0 must be invertible; got Ep = {Ep.tolist()}, "
            f"E0 = {E0.tolist()} (singular values of Ep E0 {sv.tolist()}). A plant without a "
            "through term (E0 = 0) needs npgmv_jax.transforms.expose_through_term first."
        )
    det = np.linalg.det(np.eye(m) + EpE0)
    scale = np.prod(1.0 + sv)
    if not abs(det) > tol * scale:
        raise ValueError(
            f"pid: det(I + Ep E0) = {det:.3g} ~ 0: the delay-free PID loop is ill-posed "
            f"(Y0'Y0 + F0 singular); got Ep = {Ep.tolist()}, E0 = {E0.tolist()}"
        )
    return EpE0


def pid_weights(
    gains: PIDGains,
    *,
    Ts: float,
    E0=None,
    beta: int,
    form: str | None = None,
    horizon: int = 0,
    nv: int | None = None,
    scaling: str = "spread",
    control: str = "fc",
    plant=None,
    profile=None,
    integral: bool | None = None,
    derivative: bool | None = None,
    tol: float = 1e-10,
    dtype=None,
) -> PIDWeighting:
    """PID-derived ``Pc``, ``Fc`` and ``Lambda`` (paper §6.2; table in the module docstring).

    Args:
      gains: one candidate (:func:`pid_gains`), each field (m,).
      Ts: sample time of the PID.
      E0: (r, m) through term of the controlled output at the operating point
        (:func:`nominal_through_term`), so ``Y0 = -Ep E0``; default ``plant.E0``.
      beta: 0 (absolute control) or 1 (incremental).
      form: for ``beta = 1``: ``"absolute"`` (default; ``Pc = K``, ``Fc = F0/(1 - z^-1)``) or
        ``"velocity"`` (``Pc = (1 - z^-1) K``, ``Fc = F0``); must be None/"absolute" for beta = 0.
      horizon: N. ``N = 0`` gives the exact PID weights; ``N > 0`` the scaled starting point.
      nv: number of moves (rows of ``lam``; default: the profile's, ``N + 1`` without one).
      scaling: for ``N > 0``: ``"gain"`` (rows of ``Fc`` times the ``c`` that gives the N = 0
        first-move gain, from the horizon sensitivities at ``plant``), ``"hessian"`` (``c`` that
        keeps the first move's Hessian-diagonal ratio), ``"spread"`` (``Pc / sqrt(N+1)``, the
        flat-sensitivity approximation; the default only for compatibility) or ``"none"``.
      control: ``"fc"`` (weight in ``Fc``) or ``"lambda"`` (``Lambda^2 = F0``, ``Fc = 0``).
      plant: ``SDMatrices`` of the controller's model at the operating point
        (:func:`frozen_matrices`), for ``scaling="gain"``/``"hessian"`` (and ``E0``).
      profile: the controller's control profile (for the scaling and ``nv``).
      integral, derivative: force the realisation's structure (families: see :func:`pid_family`).
      tol: relative tolerance of the invertibility checks.

    Raises:
      ValueError: bad option, ``dim ep != m``, ``Y0`` singular, ``det(I + Ep E0) = 0``,
        a horizon-aware scaling without ``plant`` (or without a solution), or
        ``control="lambda"`` with a non-positive diagonal of ``F0``.
    """
    Ts = _check_Ts(Ts)
    if beta not in (0, 1) or isinstance(beta, bool):
        raise ValueError(f"beta: expected 0 or 1, got {beta!r}")
    if beta == 0:
        if form not in (None, "absolute"):
            raise ValueError(f"form: beta = 0 has only the absolute form (Pc = K), got {form!r}")
        form = "absolute"
    else:
        form = "absolute" if form is None else form
        if form not in FORMS:
            raise ValueError(f"form: expected one of {FORMS}, got {form!r}")
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
        raise ValueError(f"horizon: expected an int >= 0, got {horizon!r}")
    prof = validate_profile(profile, horizon)
    nv = sum(r for _, r in prof) if nv is None else nv
    if isinstance(nv, bool) or not isinstance(nv, (int, np.integer)) or not 1 <= nv <= horizon + 1:
        raise ValueError(f"nv: expected an int in 1..{horizon + 1}, got {nv!r}")
    if scaling not in SCALINGS:
        raise ValueError(f"scaling: expected one of {SCALINGS}, got {scaling!r}")
    if scaling in ("gain", "hessian") and horizon > 0 and plant is None:
        raise ValueError(
            f"plant: scaling={scaling!r} needs the model's SDMatrices at the operating point "
            "(tuning.pid.frozen_matrices), got None"
        )
    if control not in CONTROLS:
        raise ValueError(f"control: expected one of {CONTROLS}, got {control!r}")
    if control == "lambda" and beta == 1 and form == "absolute":
        raise ValueError("control: 'lambda' needs a static Fc; form='absolute' has a dynamic one")
    if E0 is None:
        if plant is None:
            raise ValueError("E0: expected an (r, m) through term (or plant=), got None")
        E0 = plant.E0
    E0 = np.atleast_2d(np.asarray(E0, float))
    m = E0.shape[1]
    gains = pid_gains(*gains, m=np.atleast_1d(np.asarray(gains.kp)).shape[0])
    integral, derivative = _structure(gains, integral, derivative)
    Ep = _direct_term(gains, Ts, integral, derivative)
    EpE0 = _validate_through_term(Ep, E0, tol)
    F0 = EpE0.T  # = -Y0'
    dt = dtype or jnp.zeros(()).dtype
    Pc = pid_error_weighting(
        gains, Ts, form=form, integral=integral, derivative=derivative, dtype=dt
    )
    absolute = beta == 1 and form == "absolute"
    if scaling == "spread" and horizon > 0:
        s = 1.0 / np.sqrt(horizon + 1.0)
        Pc = Pc._replace(Cp=Pc.Cp * s, Ep=Pc.Ep * s)
    elif scaling in ("gain", "hessian") and horizon > 0:
        shape = "move" if control == "lambda" else ("integral" if absolute else "static")
        F0 = _row_scale(Pc, F0, plant._replace(E0=E0), beta, horizon, prof, shape, scaling) * F0
    lam = np.zeros((nv, m))
    if control == "lambda":
        d = np.diag(0.5 * (F0 + F0.T))
        if np.any(d <= 0):
            raise ValueError(
                f"control: 'lambda' needs diag(F0) > 0 (Lambda^2 = F0), got {d.tolist()}"
            )
        lam = np.broadcast_to(np.sqrt(d), (nv, m)).copy()
        Fc = ControlWeighting(
            np.zeros((0, 0)), np.zeros((0, m)), np.zeros((m, 0)), np.zeros((m, m))
        )
    elif absolute:
        # f(t) = F0 sum_{j<=t} v(j): xf(t+1) = xf(t) + v(t), f = F0 xf + F0 v
        Fc = ControlWeighting(np.eye(m), np.eye(m), F0, F0)
    else:
        Fc = ControlWeighting(np.zeros((0, 0)), np.zeros((0, m)), np.zeros((m, 0)), F0)
    Fc = ControlWeighting(*(jnp.asarray(x, dt) for x in Fc))
    return PIDWeighting(Pc, Fc, jnp.asarray(lam, dt))


def _row_scale(Pc, F0, mats, beta, horizon, prof, shape, method) -> np.ndarray:
    hs = horizon_sensitivity(
        mats,
        ErrorWeighting(*(np.asarray(x, float) for x in Pc)),
        beta=beta,
        horizon=horizon,
        profile=prof,
    )
    return control_scale(hs, F0, method=method, weight=shape)[:, None]


def pid_row_scale(gains: PIDGains, *, Ts: float, plant, beta: int, horizon: int, **kw):
    """The row scale ``c`` (m,) that :func:`pid_weights` applies to ``Fc`` for ``N > 0`` with a
    horizon-aware ``scaling`` (default ``"gain"``); ``plant`` the ``SDMatrices`` at the operating
    point, other keywords (``profile``, ``form``, ``control``, ``integral``, ``derivative``) as
    :func:`pid_weights`. Use it with :func:`state_dependent_f0`."""
    kw.setdefault("scaling", "gain")
    w = pid_weights(gains, Ts=Ts, beta=beta, horizon=horizon, plant=plant, **kw)
    kw["scaling"] = "none"
    w0 = pid_weights(gains, Ts=Ts, beta=beta, horizon=horizon, plant=plant, **kw)
    F, F_0 = np.asarray(w.Fc.F0, float), np.asarray(w0.Fc.F0, float)
    if kw.get("control") == "lambda":
        F, F_0 = np.asarray(w.lam, float)[0] ** 2, np.asarray(w0.lam, float)[0] ** 2
        return F / F_0
    j = np.argmax(np.abs(F_0), axis=1)
    return F[np.arange(F.shape[0]), j] / F_0[np.arange(F.shape[0]), j]


def frozen_matrices(model: StateDependentModel, theta, x0=None, u0=None, p=None) -> SDMatrices:
    """``model.matrices`` at one operating point (default zeros) as float64 NumPy arrays."""
    dt = jnp.zeros(()).dtype
    x0 = jnp.zeros(model.n0, dt) if x0 is None else jnp.asarray(x0, dt)
    u0 = jnp.zeros(model.m, dt) if u0 is None else jnp.asarray(u0, dt)
    p = jnp.zeros(model.n_p, dt) if p is None else jnp.asarray(p, dt)
    M = jax.jit(model.matrices)(x0, u0, p, theta)
    return SDMatrices(*(np.asarray(x, float) for x in M))


def pid_start_weights(
    model: StateDependentModel,
    theta,
    gains: PIDGains,
    *,
    Ts: float,
    beta: int,
    horizon: int = 0,
    profile=None,
    form: str | None = None,
    x0=None,
    u0=None,
    p=None,
    scaling: str = "gain",
    **kw,
) -> PIDWeighting:
    """The PID-derived NPGMV weights of ``gains`` for a controller built on ``model``
    (through term exposed where needed) with horizon ``N`` and ``profile``: ``E0`` and, for
    ``N > 0``, the horizon-sensitivity scaling evaluated at the operating point ``(x0, u0, p)``
    (default zeros). Other keyword arguments as :func:`pid_weights`."""
    mats = frozen_matrices(model, theta, x0, u0, p)
    return pid_weights(
        gains,
        Ts=Ts,
        E0=mats.E0,
        beta=beta,
        form=form,
        horizon=horizon,
        profile=profile,
        scaling=scaling,
        plant=mats,
        **kw,
    )


def pid_family(gains, *, Ts: float, E0, beta: int, m: int | None = None, **kw) -> PIDWeighting:
    """A stacked family of PID-derived weightings (leading axis ``C`` on every leaf).

    Args:
      gains: stacked :class:`PIDGains` ``(C, m)`` (from :func:`pid_grid` / :func:`pid_random`) or
        a list of candidates (see :func:`stack_gains`).
      Ts, E0, beta, **kw: as :func:`pid_weights` (``form``, ``horizon``, ``nv``, ``scaling``,
        ``control``, ``integral``, ``derivative``, ``tol``, ``dtype``). The realisation's structure
        is fixed over the family (integrator / derivative states present when any candidate needs
        them), so every candidate has the same shapes.
      m: channels (default ``E0.shape[1]``).

    Every candidate is validated (``ValueError`` names its index).
    """
    E0a = np.atleast_2d(np.asarray(E0, float))
    m = E0a.shape[1] if m is None else m
    if not isinstance(gains, PIDGains):
        gains = stack_gains(gains, m)
    G = PIDGains(*(np.asarray(x, float).reshape(-1, m) for x in gains))
    C = G.kp.shape[0]
    if any(x.shape != (C, m) for x in G):
        raise ValueError(
            f"pid family: expected every gain of shape ({C}, {m}), got {[x.shape for x in G]}"
        )
    kw.setdefault("integral", bool(np.any(G.ki != 0)))
    kw.setdefault("derivative", bool(np.any(G.kd != 0)))
    out = []
    for i in range(C):
        try:
            out.append(pid_weights(PIDGains(*(x[i] for x in G)), Ts=Ts, E0=E0a, beta=beta, **kw))
        except ValueError as err:
            raise ValueError(f"pid family[{i}]: {err}") from None
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *out)


def apply_weights(params, w: PIDWeighting):
    """``params`` (``NPGMVParams``) with ``Pc``, ``Fc`` and ``lam`` from ``w`` (cast to the
    params' dtype). Traceable: use inside ``jax.vmap`` over a :func:`pid_family`."""
    dt = params.Rf.dtype
    cast = lambda t: jax.tree_util.tree_map(lambda x: jnp.asarray(x, dt), t)
    return params._replace(Pc=cast(w.Pc), Fc=cast(w.Fc), lam=cast(w.lam))


def absolute_form_state(state, u_prev):
    """Controller state with the ``F0/(1 - z^-1)`` weighting's state set to ``u(t-1)``
    (``form="absolute"``, a loop that does not start from ``u = 0``)."""
    return state._replace(xf=jnp.asarray(u_prev, state.xf.dtype).reshape(state.xf.shape))
