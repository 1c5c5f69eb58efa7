"""Model transforms: the relative-degree re-parametrisation of docs/algorithm.md §9.

A plant without a through term (``E0 = 0``, e.g. any ZOH- or Euler-sampled plant such as the arm of
§11) makes the N = 0 through term ``Y0 = -Ep E0`` vanish, so the PID-derived weightings of §9 (and
any N = 0 NPGMV law) are empty. If the controlled output has relative degree ``d``
(``C0 A0^i B0 = 0`` for ``i < d - 1``, ``C0 A0^(d-1) B0 != 0``), then, from (1)-(2) with
``E0 = 0``::

    y(t + d) = C0 A0^d x0(t) + C0 A0^(d-1) B0 u0(t-k)
               + sum_{i<d} C0 A0^(d-1-i) (D0 zeta0 + d0)(t+i)

so with the *lagged* state ``x0'(t) := x0(t - d)`` the same plant reads::

    x0'(t+1) = A0 x0'(t) + B0 u0(t - (k+d)) + D0 zeta0(t-d) + d0(t-d)
    y(t)     = C0 A0^d x0'(t) + C0 A0^(d-1) B0 u0(t - (k+d))      [+ noise/disturbance terms]

i.e. a model with output map ``C0' = C0 A0^d``, through term ``E0' = C0 A0^(d-1) B0`` and delay
``k + d``. :func:`expose_through_term` builds that model; use it with
``make_npgmv(..., delay=k+d)``.

Conditions (docs/algorithm.md §9), all the caller's responsibility except the first, which is checked:

1. The measured output ``ym`` must have relative degree ``>= d`` too (checked at a nominal point;
   ``ValueError`` otherwise); it is transformed the same way (``C0m' = C0m A0^d``,
   ``E0m' = C0m A0^(d-1) B0``). The controlled output must have relative degree ``>= d`` as well.
2. The model state lags the plant by ``d`` samples: ``x0'(t) = x0(t - d)``. With
   ``estimator="state"`` the observation must therefore be ``x0(t - d)`` (keep a ``d``-sample
   buffer of the measured state); the Kalman estimators handle the lag by themselves (they estimate
   ``x0'`` from ``zm``).
3. Known disturbances shift: the state-equation disturbance of the new model is ``d0(t - d)``, and
   the part of ``d0`` that reaches ``y(t)`` within ``d`` samples,
   ``sum_{i<d} C0 A0^(d-1-i) d0(t-d+i)``, moves into the output disturbance ``d`` (and likewise
   with ``C0m`` into ``dm``). Build those signals before calling the controller.
4. It is exact only when ``C0 A0^i D0 = 0`` (and ``C0m A0^i D0 = 0``) for ``i < d``: otherwise the
   process noise of the last ``d`` samples reaches the output directly (a measurement noise
   correlated with the process noise, which the filter ignores). On the arm ``D0 = B0`` and
   ``C0 B0 != 0`` for ZOH, so there it is an approximation.
5. For a state-dependent model the matrices are evaluated at the lagged state ``x0(t - d)``, and
   ``A0^d`` is the power of one frozen ``A0`` (not the product along the trajectory): exact for an
   LTI model, an approximation of order ``d`` samples of drift otherwise.
6. The zero-error start-up of the §9 identity becomes ``t < k + d``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .model import SDMatrices, StateDependentModel

__all__ = ["expose_through_term", "markov_parameters", "relative_degree"]


def markov_parameters(mats: SDMatrices, count: int, output: str = "y") -> list[np.ndarray]:
    """``[E, C B, C A B, ..., C A^(count-2) B]`` (``count`` entries) of ``y`` or ``ym`` at a point.

    Args:
      mats: plant matrices at one operating point (concrete arrays).
      count: number of Markov parameters ``h_0 .. h_{count-1}``.
      output: ``"y"`` (``C0, E0``) or ``"ym"`` (``C0m, E0m``).
    """
    C, E = _output_pair(mats, output)
    A, B = np.asarray(mats.A0, float), np.asarray(mats.B0, float)
    out = [E]
    G = B
    for _ in range(1, count):
        out.append(C @ G)
        G = A @ G
    return out


def _output_pair(mats: SDMatrices, output: str):
    if output == "y":
        return np.asarray(mats.C0, float), np.asarray(mats.E0, float)
    if output == "ym":
        return np.asarray(mats.C0m, float), np.asarray(mats.E0m, float)
    raise ValueError(f"output: expected 'y' or 'ym', got {output!r}")


def relative_degree(mats: SDMatrices, tol: float = 1e-9, output: str = "y") -> int | None:
    """Relative degree of ``y`` (or ``ym``) at one operating point: the index of the first
    non-zero Markov parameter ``h_0 = E``, ``h_j = C A^(j-1) B``.

    A Markov parameter counts as zero when ``||h_j|| <= tol * ||C|| ||A||^(j-1) ||B||`` (2-norms;
    for ``h_0`` the reference is ``max(||C|| ||B||, ||E||)``), so the test is scale-free: on the ZOH
    arm ``||C0 B0|| / (||C0|| ||B0||) ~ Ts / 2``, far above the default ``tol``.

    Returns:
      ``d`` in ``0 .. n0``, or ``None`` when ``h_0 .. h_n0`` all vanish (the transfer from ``u0`` to
      the output is zero).
    """
    if not tol >= 0:
        raise ValueError(f"tol: expected a float >= 0, got {tol!r}")
    C, E = _output_pair(mats, output)
    A, B = np.asarray(mats.A0, float), np.asarray(mats.B0, float)
    n0 = A.shape[0]
    nC, nA, nB = (np.linalg.norm(M, 2) if M.size else 0.0 for M in (C, A, B))
    hs = markov_parameters(mats, n0 + 1, output)
    for j, h in enumerate(hs):
        ref = (
            max(nC * nB, np.linalg.norm(E, 2) if E.size else 0.0)
            if j == 0
            else (nC * nA ** (j - 1) * nB)
        )
        hn = np.linalg.norm(h, 2) if h.size else 0.0
        if hn > tol * ref and hn > 0.0:
            return j
    return None


def expose_through_term(
    model: StateDependentModel, d: int, theta, *, x0=None, u0=None, p=None, tol: float = 1e-9
) -> StateDependentModel:
    """The re-parametrised model of docs/algorithm.md §9: ``C0' = C0 A0^d``, ``E0' = C0 A0^(d-1) B0`` (and the
    same for the measured output); to be used with delay ``k + d``. See the module docstring for
    the conditions (state lags by ``d``; known disturbances shift; exact only when
    ``C0 A0^i D0 = 0`` for ``i < d``; state feedback must supply ``x0(t-d)``).

    Args:
      model: the original model (controlled and measured outputs of relative degree ``>= d``).
      d: number of samples to shift, ``d >= 1`` (``d = 0`` returns ``model`` itself).
      theta: plant parameters for the check at the nominal point.
      x0, u0, p: nominal point (default zeros) at which the relative degrees are checked.
      tol: relative tolerance of :func:`relative_degree`.

    Returns:
      A :class:`StateDependentModel` with the same sizes, whose ``matrices`` returns
      ``SDMatrices(A0, B0, C0 A0^d, C0 A0^(d-1) B0, C0m A0^d, C0m A0^(d-1) B0, D0)`` evaluated at
      the (lagged) model state.

    Raises:
      ValueError: ``d`` not an int >= 0, or ``y`` / ``ym`` of relative degree ``< d`` at the
        nominal point (their through term would be dropped).
    """
    if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
        raise ValueError(f"d: expected an int >= 0, got {d!r}")
    d = int(d)
    if d == 0:
        return model
    dt = jnp.zeros(()).dtype
    x0 = jnp.zeros(model.n0, dt) if x0 is None else jnp.asarray(x0)
    u0 = jnp.zeros(model.m, dt) if u0 is None else jnp.asarray(u0)
    p = jnp.zeros(model.n_p, dt) if p is None else jnp.asarray(p)
    mats = jax.jit(model.matrices)(x0, u0, p, theta)
    for output, label in (
        ("y", "controlled output y (C0, E0)"),
        ("ym", "measured output ym (C0m, E0m)"),
    ):
        rd = relative_degree(mats, tol, output)
        if rd is not None and rd < d:
            raise ValueError(
                f"expose_through_term: the {label} has relative degree {rd} < d = {d} at the "
                f"nominal point (Markov parameter h_{rd} != 0); shifting by d would drop its "
                f"through term. Expected relative degree >= {d}; use d = {rd} or less."
            )

    base = model.matrices

    def matrices(x0, u0_delayed, p, theta):
        M = base(x0, u0_delayed, p, theta)
        Ad = M.A0
        for _ in range(d - 2):
            Ad = Ad @ M.A0
        # Ad = A0^(d-1) (identity for d = 1)
        if d == 1:
            C_lag, Cm_lag = M.C0, M.C0m
        else:
            C_lag, Cm_lag = M.C0 @ Ad, M.C0m @ Ad
        return SDMatrices(
            A0=M.A0,
            B0=M.B0,
            C0=C_lag @ M.A0,
            E0=C_lag @ M.B0,
            C0m=Cm_lag @ M.A0,
            E0m=Cm_lag @ M.B0,
            D0=M.D0,
        )

    name = (
        f"{model.name} [through term exposed, d={d}]"
        if model.name
        else (f"through term exposed, d={d}")
    )
    return StateDependentModel(
        n0=model.n0,
        m=model.m,
        r=model.r,
        rm=model.rm,
        nw0=model.nw0,
        matrices=matrices,
        n_p=model.n_p,
        name=name,
    )
