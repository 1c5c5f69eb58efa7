"""Linear plants without hand-written model pieces: ``c2d``, LTI models from (A, B, C, D) or from
transfer functions, and the registered ``lti`` plant (``plant.kind: lti``).

- :func:`c2d`: continuous -> discrete, ``"zoh"`` (exact for an input held over the sample: the
  matrix exponential of the block matrix ``[[A, B], [0, 0]] Ts``) or ``"euler"``
  (``I + Ts A``, ``Ts B``). Pure JAX: jit/vmap/grad over the matrices.
- :func:`lti_ss`: a :class:`~npgmv_jax.model.StateDependentModel` and its ``theta`` (an
  :class:`~npgmv_jax.model.SDMatrices` of constant matrices) from ``(A, B, C, D)``, continuous
  (then discretised at ``Ts``) or discrete. The pieces the paper's model (1)-(3) has beyond a
  plain state-space model default to what a newcomer means: measured output = controlled output
  (``C0m = C0``, ``E0m = E0``) and process noise entering like the input (``D0 = B0``).
- :func:`lti_tf`: the same from transfer functions (SISO, or an ``r x m`` matrix of them), with
  coefficients in descending powers of ``s`` (continuous) or ``z`` (discrete), as in
  ``scipy.signal`` and MATLAB's ``tf``.
- The registered ``lti`` plant (:class:`LTIConfigParams`): matrices written in the config;
  ``theta`` is the matrices themselves (:class:`LTIMatrices`), so every entry can be uncertain.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from npgmv_jax.linalg import expm_fixed
from npgmv_jax.model import SDMatrices, StateDependentModel
from npgmv_jax.plants.base import Channel, ControllerModel, Plant, PlantSpec, register_plant
from npgmv_jax.plants.examples import lti_model
from npgmv_jax.simulate import ContinuousPlant, DiscretePlant
from npgmv_jax.transforms import relative_degree

__all__ = [
    "C2D_METHODS",
    "LTIConfigParams",
    "LTIMatrices",
    "build_lti",
    "c2d",
    "lti_ss",
    "lti_tf",
    "roots_json",
]

C2D_METHODS = ("zoh", "euler")


def _is_tracer(*xs) -> bool:
    return any(isinstance(x, jax.core.Tracer) for x in xs)


def _squarings(M, Ts, max_squarings):
    """Squarings for ``expm_fixed``: given, or (concrete input) enough for ``||M Ts||_1``."""
    if max_squarings is not None:
        return int(max_squarings)
    if _is_tracer(M, Ts):
        return 8  # accurate for ||M Ts||_1 <= 64 (NaN beyond: flagged, never silent)
    norm = float(np.max(np.sum(np.abs(np.asarray(M, float)), axis=0))) * float(Ts) if M.size else 0
    return max(6, int(math.ceil(math.log2(max(norm, 1e-300) / 0.25))) + 1)


def c2d(A, B, Ts, method: str = "zoh", *, max_squarings: int | None = None):
    """Discretise ``x' = A x + B u`` for ``u`` held constant over each sample ``Ts``.

    Args:
      A: (n, n) continuous state matrix.
      B: (n, m) continuous input matrix (stack extra columns, e.g. a disturbance input, here).
      Ts: sample time > 0 (float or scalar array; may be traced).
      method: ``"zoh"``: ``[[A0, B0], [0, I]] = expm([[A, B], [0, 0]] Ts)`` (exact for a held
        input, equal to ``scipy.signal.cont2discrete(..., method="zoh")``); ``"euler"``:
        ``A0 = I + Ts A``, ``B0 = Ts B`` (forward Euler).
      max_squarings: squaring budget of the fixed-cost matrix exponential
        (:func:`npgmv_jax.linalg.expm_fixed`: accurate for ``||[[A, B], [0, 0]] Ts||_1 <= 0.25 *
        2^max_squarings``, NaN beyond). Default: enough for concrete inputs, 8 under a trace.

    Returns:
      ``(A0 (n, n), B0 (n, m))``; the output matrices ``C, D`` are unchanged by both methods.
    """
    if method not in C2D_METHODS:
        raise ValueError(f"method: expected one of {C2D_METHODS}, got {method!r}")
    if not _is_tracer(Ts) and not float(Ts) > 0:
        raise ValueError(f"Ts: expected a float > 0, got {Ts!r}")
    A, B = jnp.asarray(A), jnp.asarray(B)
    dtype = jnp.result_type(A, B)
    A, B = A.astype(dtype), B.astype(dtype)
    n, m = B.shape
    if A.shape != (n, n):
        raise ValueError(f"A: expected shape ({n}, {n}) to match B {B.shape}, got {A.shape}")
    if method == "euler":
        return jnp.eye(n, dtype=dtype) + Ts * A, Ts * B
    M = jnp.zeros((n + m, n + m), dtype).at[:n, :n].set(A).at[:n, n:].set(B)
    E = expm_fixed(M * Ts, _squarings(M, Ts, max_squarings))
    return E[:n, :n], E[:n, n:]


def _mat(name, M, shape=None) -> np.ndarray:
    """A finite float matrix (ValueError naming ``name``)."""
    try:
        a = np.asarray(M, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a numeric matrix, got {M!r}") from None
    if a.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D matrix (list of rows), got shape {a.shape}")
    if shape is not None and a.shape != tuple(shape):
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: expected finite entries, got {a.tolist()!r}")
    return a


def lti_ss(
    A,
    B,
    C,
    D=None,
    *,
    continuous: bool = False,
    Ts: float | None = None,
    method: str = "zoh",
    Cm=None,
    Dm=None,
    G=None,
    name: str = "LTI",
    dtype=None,
) -> tuple[StateDependentModel, SDMatrices]:
    """An LTI controller model from its state-space matrices, with the defaults a newcomer expects.

    Args:
      A, B, C: (n, n), (n, m), (r, n) state-space matrices.
      D: (r, m) through term (default 0). Continuous: kept as the discrete ``E0``.
      continuous: the matrices are continuous-time; then ``Ts`` is required and ``(A, B)`` (and
        ``G``) are discretised by :func:`c2d` with ``method``.
      Ts: sample time (required when ``continuous``; otherwise ignored).
      method: ``"zoh"`` or ``"euler"`` (continuous only).
      Cm, Dm: measured output ``ym = Cm x + Dm u`` (default: the controlled output, ``C, D``).
      G: (n, nw0) process-noise input (continuous when ``continuous``; default: like the input,
        i.e. ``D0 = B0`` after discretisation).
      name: model label.
      dtype: float dtype of ``theta`` (default JAX's default float).

    Returns:
      ``(model, theta)``: :func:`~npgmv_jax.plants.examples.lti_model` sized for the matrices,
      and ``theta = SDMatrices(A0, B0, C0, E0, C0m, E0m, D0)`` (use it as ``make_params(theta)``).
    """
    A = _mat("A", A)
    n = A.shape[0]
    if A.shape != (n, n):
        raise ValueError(f"A: expected a square matrix, got shape {A.shape}")
    B = _mat("B", B)
    if B.shape[0] != n:
        raise ValueError(f"B: expected {n} rows (A is {n}x{n}), got shape {B.shape}")
    m = B.shape[1]
    C = _mat("C", C)
    if C.shape[1] != n:
        raise ValueError(f"C: expected {n} columns (A is {n}x{n}), got shape {C.shape}")
    r = C.shape[0]
    D = np.zeros((r, m)) if D is None else _mat("D", D, (r, m))
    Cm = C if Cm is None else _mat("Cm", Cm)
    if Cm.shape[1] != n:
        raise ValueError(f"Cm: expected {n} columns, got shape {Cm.shape}")
    Dm = (D if Cm is C else np.zeros((Cm.shape[0], m))) if Dm is None else Dm
    Dm = _mat("Dm", Dm, (Cm.shape[0], m))
    Gm = None if G is None else _mat("G", G)
    if Gm is not None and Gm.shape[0] != n:
        raise ValueError(f"G: expected {n} rows, got shape {Gm.shape}")
    if continuous:
        if Ts is None or not float(Ts) > 0:
            raise ValueError(f"Ts: continuous matrices need a sample time > 0, got {Ts!r}")
        BG = B if Gm is None else np.concatenate([B, Gm], axis=1)
        A0, BG0 = (np.asarray(x) for x in c2d(A, BG, float(Ts), method))
        B0, D0 = BG0[:, :m], (BG0[:, :m] if Gm is None else BG0[:, m:])
    else:
        A0, B0, D0 = A, B, (B if Gm is None else Gm)
    mats = SDMatrices(A0, B0, C, D, Cm, Dm, D0)
    theta = SDMatrices(*(jnp.asarray(x, dtype) for x in mats))
    model = lti_model(n, m, r, Cm.shape[0], D0.shape[1], name=name)
    return model, theta


def _trim(c, what):
    c = np.atleast_1d(np.asarray(c, dtype=float))
    if c.ndim != 1 or not np.all(np.isfinite(c)):
        raise ValueError(f"{what}: expected a finite 1-D coefficient list, got {c.tolist()!r}")
    nz = np.flatnonzero(c)
    return c[nz[0] :] if nz.size else np.zeros(1)


def _tf_element(num, den, where):
    """(A, B, C, D) of one proper SISO ``num/den`` (descending powers), controllable form."""
    import scipy.signal

    num, den = _trim(num, f"{where}.num"), _trim(den, f"{where}.den")
    if not np.any(den):
        raise ValueError(f"{where}.den: expected a non-zero denominator, got {den.tolist()!r}")
    if num.size > den.size:
        raise ValueError(
            f"{where}: expected a proper transfer function (deg num <= deg den), got "
            f"num {num.tolist()} / den {den.tolist()}"
        )
    A, B, C, D = scipy.signal.tf2ss(num, den)
    n = den.size - 1
    return (
        np.asarray(A, float).reshape(n, n),
        np.asarray(B, float).reshape(n, 1),
        np.asarray(C, float).reshape(1, n),
        np.asarray(D, float).reshape(1, 1),
    )


def _depth(x) -> int:
    """Nesting depth of a (possibly ragged) list: 0 for a scalar, 1 for a coefficient list."""
    if isinstance(x, (list, tuple)) or (isinstance(x, np.ndarray) and x.ndim > 0):
        return 1 + (_depth(x[0]) if len(x) else 0)
    return 0


def lti_tf(
    num,
    den,
    *,
    continuous: bool = False,
    Ts: float | None = None,
    method: str = "zoh",
    name: str = "LTI (tf)",
    dtype=None,
) -> tuple[StateDependentModel, SDMatrices]:
    """An LTI controller model from transfer functions.

    Args:
      num, den: SISO: coefficient lists in *descending* powers of ``s`` (``continuous=True``) or
        ``z`` (discrete), e.g. ``num=[1, -2.3], den=[1, -0.8]`` is ``(z - 2.3)/(z - 0.8)``.
        MIMO: ``r x m`` nested lists of such lists (``num[i][j] / den[i][j]`` from input ``j`` to
        output ``i``). Each element must be proper.
      continuous, Ts, method: as in :func:`lti_ss` (a continuous model is discretised at ``Ts``).
      name, dtype: as in :func:`lti_ss`.

    Returns:
      ``(model, theta)`` as :func:`lti_ss`, with measured = controlled output and ``D0 = B0``.
      The MIMO realisation stacks one controllable-form realisation per element (exact but not
      minimal: ``n0`` = the sum of the element orders).
    """
    siso = _depth(num) <= 1
    nums = [[num]] if siso else num
    dens = [[den]] if siso else den
    r = len(nums)
    if r == 0 or len(dens) != r:
        raise ValueError(f"den: expected {r} rows of denominators like num, got {len(dens)}")
    m = len(nums[0])
    parts = []
    for i in range(r):
        if len(nums[i]) != m or len(dens[i]) != m:
            raise ValueError(
                f"num/den: expected {m} entries in row {i}, got {len(nums[i])}/{len(dens[i])}"
            )
        for j in range(m):
            parts.append((i, j, _tf_element(nums[i][j], dens[i][j], f"tf[{i}][{j}]")))
    n = sum(p[2][0].shape[0] for p in parts)
    A, B, C, D = np.zeros((n, n)), np.zeros((n, m)), np.zeros((r, n)), np.zeros((r, m))
    at = 0
    for i, j, (Ae, Be, Ce, De) in parts:
        q = Ae.shape[0]
        A[at : at + q, at : at + q] = Ae
        B[at : at + q, j : j + 1] = Be
        C[i : i + 1, at : at + q] = Ce
        D[i, j] = De[0, 0]
        at += q
    if n == 0:  # static gains only: one dummy state that nothing excites keeps n0 >= 1
        A, B, C = np.zeros((1, 1)), np.zeros((1, m)), np.zeros((r, 1))
    return lti_ss(A, B, C, D, continuous=continuous, Ts=Ts, method=method, name=name, dtype=dtype)


# ---------------------------------------------------------------------------------------------
# Registry entry (``plant.kind: lti``)


class LTIMatrices(NamedTuple):
    """``theta`` of the ``lti`` plant: the matrices as written in the config (array leaves)."""

    A: Any  # (n, n)
    B: Any  # (n, m)
    C: Any  # (r, n)
    D: Any  # (r, m)  (zero: see LTIConfigParams)
    G: Any  # (n, nw) process-disturbance input


class LTIConfigParams(BaseModel):
    """A linear plant written in the config: ``x' = A x + B u + G w`` (``continuous: true``) or
    ``x(t+1) = A x + B u + G w`` at ``sample_time`` (``continuous: false``), ``y = C x``.

    ``D`` (the through term) must be zero: the loop measures ``y(t)`` before it applies ``u``, so
    a true plant with a through term needs a transport delay realised inside the plant, which
    :class:`~npgmv_jax.plants.base.Plant` cannot express yet. ``G`` defaults to ``B`` (the
    disturbance enters like the input).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    A: list[list[float]] = Field(description="state matrix (n x n), list of rows")
    B: list[list[float]] = Field(description="input matrix (n x m)")
    C: list[list[float]] = Field(description="output matrix (r x n)")
    D: list[list[float]] | None = Field(None, description="through term (r x m), must be zero")
    G: list[list[float]] | None = Field(None, description="disturbance input (n x nw), default B")
    continuous: bool = Field(True, description="continuous-time matrices (discretised at Ts)")
    sample_time: float | None = Field(
        None, gt=0, description="the sample time of discrete matrices [s] (continuous: false)"
    )
    delay: int = Field(0, ge=0, description="transport delay of the plant [samples]")
    input_names: list[str] | None = Field(None, description="input channel names (u1, u2, ...)")
    output_names: list[str] | None = Field(None, description="output names (y1, y2, ...)")
    input_unit: str = Field("", description="unit of every input")
    output_unit: str = Field("", description="unit of every output")
    x_bound: float = Field(1e6, gt=0, description="divergence bound on |x|")
    u_bound: float = Field(1e9, gt=0, description="divergence bound on |u|")

    @model_validator(mode="after")
    def _shapes(self):
        A = _mat("A", self.A)
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"A: expected a square matrix, got shape {A.shape}")
        B = _mat("B", self.B)
        if B.shape[0] != n:
            raise ValueError(f"B: expected {n} rows like A, got shape {B.shape}")
        C = _mat("C", self.C)
        if C.shape[1] != n:
            raise ValueError(f"C: expected {n} columns like A, got shape {C.shape}")
        r, m = C.shape[0], B.shape[1]
        if self.D is not None and np.any(_mat("D", self.D, (r, m)) != 0):
            raise ValueError(
                "D: expected a zero through term (the loop measures y(t) before it applies u; a "
                "through term needs the delay inside the true plant), got "
                f"{np.asarray(self.D).tolist()}"
            )
        if self.G is not None and _mat("G", self.G).shape[0] != n:
            raise ValueError(f"G: expected {n} rows like A, got shape {np.shape(self.G)}")
        if not self.continuous and self.sample_time is None:
            raise ValueError("sample_time: discrete matrices (continuous: false) need it, got None")
        for fname, count in (("input_names", m), ("output_names", r)):
            names = getattr(self, fname)
            if names is not None and len(names) != count:
                raise ValueError(f"{fname}: expected {count} names, got {len(names)}: {names}")
        return self

    def matrices(self) -> dict[str, np.ndarray]:
        """The nominal matrices (``D`` and ``G`` filled in)."""
        A, B, C = (np.asarray(x, float) for x in (self.A, self.B, self.C))
        D = np.zeros((C.shape[0], B.shape[1])) if self.D is None else np.asarray(self.D, float)
        G = B if self.G is None else np.asarray(self.G, float)
        return dict(A=A, B=B, C=C, D=D, G=G)


def _lti_theta(values) -> LTIMatrices:
    d = dict(values)
    return LTIMatrices(**{k: jnp.asarray(d[k]) for k in LTIMatrices._fields})


def _lti_Ts(params: LTIConfigParams, Ts) -> float:
    if isinstance(Ts, bool) or not (
        isinstance(Ts, (int, float, np.floating, np.integer)) and Ts > 0
    ):
        raise ValueError(f"Ts: expected a float > 0, got {Ts!r}")
    given = params.sample_time
    if not params.continuous and abs(float(Ts) - given) > 1e-12 * given:
        raise ValueError(
            f"Ts: the lti plant's matrices are discrete at sample_time = {given:g} s; expected "
            f"that sample time, got {Ts!r}"
        )
    return float(Ts)


def _lti_true_plant(params: LTIConfigParams, sizes, Ts):
    n, m, r, nw = sizes
    _lti_Ts(params, Ts)
    f = lambda x, u, w, th: th.A @ x + th.B @ u + th.G @ w
    out = lambda x, th: th.C @ x
    if params.continuous:
        return ContinuousPlant(nx=n, m=m, ny=r, rhs=f, output=out, nw=nw)
    return DiscretePlant(nx=n, m=m, ny=r, step=f, output=out, nw=nw)


def _lti_controller_model(params: LTIConfigParams, nom, Ts, discretisation) -> ControllerModel:
    Ts = _lti_Ts(params, Ts)
    discs = C2D_METHODS if params.continuous else ("exact",)
    if discretisation not in discs:
        raise ValueError(f"discretisation: expected one of {discs}, got {discretisation!r}")
    n, m = nom["B"].shape
    r, nw = nom["C"].shape[0], nom["G"].shape[1]

    def matrices(x0, u0_delayed, p, th):
        del x0, u0_delayed, p
        A0, BG = th.A, jnp.concatenate([th.B, th.G], axis=1)
        if params.continuous:
            A0, BG = c2d(th.A, BG, Ts, discretisation)
        return SDMatrices(A0, BG[:, :m], th.C, th.D, th.C, th.D, BG[:, m:])

    model = StateDependentModel(
        n0=n, m=m, r=r, rm=r, nw0=nw, matrices=matrices, name=f"lti ({discretisation})"
    )
    dt = jnp.zeros(()).dtype
    mats = matrices(jnp.zeros(n, dt), jnp.zeros(m, dt), jnp.zeros(0, dt), _lti_theta(nom))
    rd = relative_degree(mats)
    if rd is None:
        raise ValueError("lti: the transfer from u to y is zero (all Markov parameters vanish)")
    return ControllerModel(model, None, rd)


def _lti_analysis(params: LTIConfigParams, nom, Ts: float | None = None) -> dict:
    from npgmv_jax.stability import transmission_zeros

    z = transmission_zeros(nom["A"], nom["B"], nom["C"], nom["D"])
    inside = (lambda s: s.real < 0) if params.continuous else (lambda s: abs(s) < 1)
    return dict(
        continuous=params.continuous,
        poles=roots_json(np.linalg.eigvals(nom["A"])),
        transmission_zeros=roots_json(z),
        minimum_phase=bool(all(inside(s) for s in z)),
    )


def build_lti(params: LTIConfigParams) -> Plant:
    """The ``lti`` plant: true plant and controller model from the config's matrices.

    ``analysis()`` gives the poles, the transmission zeros (square plants) and whether the plant
    is minimum phase (zeros in the open left half plane / inside the unit circle).
    """
    nom = params.matrices()
    n, m = nom["B"].shape
    r, nw = nom["C"].shape[0], nom["G"].shape[1]
    names_u = params.input_names or [f"u{i + 1}" for i in range(m)]
    names_y = params.output_names or [f"y{i + 1}" for i in range(r)]
    return Plant(
        name="lti",
        inputs=tuple(Channel(s, params.input_unit) for s in names_u),
        outputs=tuple(Channel(s, params.output_unit) for s in names_y),
        disturbances=tuple(Channel(f"w{i + 1}") for i in range(nw)),
        theta=_lti_theta,
        nominal=dict(nom),
        true_plant=functools.partial(_lti_true_plant, params, (n, m, r, nw)),
        controller_model=functools.partial(_lti_controller_model, params, nom),
        discretisations=C2D_METHODS if params.continuous else ("exact",),
        x_bound=params.x_bound,
        u_bound=params.u_bound,
        delay=params.delay,
        description=f"LTI plant from the config ({n} states, {m} inputs, {r} outputs)",
        analysis=functools.partial(_lti_analysis, params, nom) if m == r else None,
    )


def roots_json(z) -> list:
    """JSON-friendly roots: a float when real (|imag| <= 1e-12 |z|), else ``[re, im]``."""
    out = []
    for s in sorted(np.atleast_1d(z), key=lambda s: (s.real, s.imag)):
        s = complex(s)
        out.append(s.real if abs(s.imag) <= 1e-12 * max(abs(s), 1.0) else [s.real, s.imag])
    return out


LTI_SPEC = register_plant(
    PlantSpec(
        name="lti",
        params=LTIConfigParams,
        build=build_lti,
        description="a linear plant given by its matrices (continuous or discrete)",
    )
)
