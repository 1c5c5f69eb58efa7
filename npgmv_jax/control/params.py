"""Parameter construction and validation: :func:`make_params` and the shape table it checks.

``make_params`` runs on concrete values (Python level) and raises ``ValueError`` naming the field,
the value or shape received and the one expected. :func:`check_param_shapes` is the same shape
table without values, reused by the step at trace time (it costs nothing at run time).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..model import (
    ControlWeighting,
    Disturbance,
    ErrorWeighting,
    control_weighting_static,
    error_weighting_static,
    no_disturbance,
)
from .options import Spec
from .types import NPGMVParams

MODEL_MATRIX_FIELDS = ("A0", "B0", "C0", "E0", "C0m", "E0m", "D0")


def make_params(
    spec: Spec, theta, *, Pc=None, Fc=None, lam=0.0, dist=None, Rf=None, q_std=None, dtype=None
) -> NPGMVParams:
    """Validated :class:`NPGMVParams` (concrete arrays; raises ``ValueError`` naming fields).

    Args:
      theta: plant parameters (pytree of arrays).
      Pc: :class:`ErrorWeighting` (default: ``Ep = I_r``, no dynamics).
      Fc: :class:`ControlWeighting` (default: ``F0 = 0``). ``F0`` may be negative or indefinite
        (e.g. a PID-derived ``F0 = (Ep E0)'``) unless the solver needs otherwise (``"cholesky"``:
        symmetric positive semi-definite; ``"gpc"``: zero).
      lam: Λ_Nu >= 0, scalar, (nv,) or (nv, m).
      dist: :class:`Disturbance` (default: none).
      Rf: (rm, rm) measurement-noise covariance (symmetric positive definite), or a scalar/vector
        variance (default 1e-4 I).
      q_std: (nw0,) process-noise std >= 0 (default ones).
      dtype: float dtype of all leaves (default: jnp's default float).
    """
    model, m, nv = spec.model, spec.m, spec.nv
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
        raise ValueError(f"lam: expected a scalar, ({nv},) or ({nv}, {m}), got shape {lam.shape}")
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
    validate_params(spec, p)
    return p


def param_shapes(spec: Spec, p: NPGMVParams) -> dict[str, tuple]:
    """Expected shape of every weighting/noise leaf, given the sizes ``p`` itself declares
    (``np`` from ``Pc.Ap``, ``re`` from ``Pc.Ep``, ``nfc`` from ``Fc.Af``, ``nd`` from ``dist.Ad``)."""
    model, m = spec.model, spec.m
    Ap, _, _, Ep = p.Pc
    npp = Ap.shape[0] if np.ndim(Ap) == 2 else -1
    re = Ep.shape[0] if np.ndim(Ep) == 2 else -1
    nfc = p.Fc.Af.shape[0] if np.ndim(p.Fc.Af) == 2 else -1
    nd = p.dist.Ad.shape[0] if np.ndim(p.dist.Ad) == 2 else -1
    nw = p.dist.Dd.shape[1] if np.ndim(p.dist.Dd) == 2 else "nw"
    return {
        "Pc.Ap": (npp, npp),
        "Pc.Bp": (npp, model.r),
        "Pc.Cp": (re, npp),
        "Pc.Ep": (re, model.r),
        "Fc.Af": (nfc, nfc),
        "Fc.Bf": (nfc, m),
        "Fc.Cf": (m, nfc),
        "Fc.F0": (m, m),
        "dist.Ad": (nd, nd),
        "dist.Dd": (nd, nw),
        "dist.Cd": (model.r, nd),
        "dist.Cdm": (model.rm, nd),
        "Rf": (model.rm, model.rm),
        "lam": (spec.nv, m),
        "q_std": (model.nw0,),
    }


def param_leaves(p: NPGMVParams) -> dict:
    """The weighting/noise leaves of ``p`` by field name (``"Pc.Ep"``, ``"lam"``, ...)."""
    leaves = {"Pc." + f: v for f, v in p.Pc._asdict().items()}
    leaves.update({"Fc." + f: v for f, v in p.Fc._asdict().items()})
    leaves.update({"dist." + f: v for f, v in p.dist._asdict().items()})
    leaves.update({"Rf": p.Rf, "lam": p.lam, "q_std": p.q_std})
    return leaves


def check_param_shapes(spec: Spec, p: NPGMVParams, where: str = "") -> None:
    """``ValueError`` naming the first leaf whose shape does not fit the model (no values read)."""
    if not isinstance(p, NPGMVParams):
        raise ValueError(
            f"{where}params: expected NPGMVParams (make_params), got {type(p).__name__}"
        )
    for fname, part in (("Pc", p.Pc), ("Fc", p.Fc), ("dist", p.dist)):
        if not hasattr(part, "_fields"):
            raise ValueError(
                f"{where}params.{fname}: expected an ErrorWeighting/ControlWeighting/"
                f"Disturbance NamedTuple, got {type(part).__name__}"
            )
    leaves = param_leaves(p)
    for name, shape in param_shapes(spec, p).items():
        got = tuple(np.shape(leaves[name]))
        if got != tuple(shape):
            raise ValueError(f"{where}{name}: expected shape {tuple(shape)}, got {got}")


def evaluate_model(spec: Spec, theta, dtype, where: str = ""):
    """``model.matrices`` at the nominal point ``x0 = 0, u0 = 0, p = 0`` with ``theta``; a failure
    (a missing key, a wrong leaf shape) becomes a ``ValueError`` naming ``theta``."""
    model = spec.model
    args = (jnp.zeros(model.n0, dtype), jnp.zeros(spec.m, dtype), jnp.zeros(model.n_p, dtype))
    try:
        return model.matrices(*args, theta)
    except Exception as exc:  # noqa: BLE001 - re-raised with the argument named
        raise ValueError(
            f"{where}theta: the model's matrices(x0, u0, p, theta) failed with "
            f"{type(exc).__name__}: {exc}; expected the plant parameters model "
            f"{model.name!r} was built for"
        ) from exc


def check_model_shapes(spec: Spec, mats, where: str = "") -> None:
    """``ValueError`` when the model's matrices do not have the declared sizes."""
    model, m = spec.model, spec.m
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
            raise ValueError(f"{where}model.matrices().{name}: expected shape {shape}, got {got}")


def _leaf_name(path) -> str:
    return "theta" + jax.tree_util.keystr(path)


def validate_params(spec: Spec, p: NPGMVParams) -> None:
    """All construction-time checks of ``p`` (concrete values): shapes, finiteness, signs,
    covariance, the solver's requirements on ``Fc`` and the model's sizes at a nominal point."""
    check_param_shapes(spec, p)
    leaves = param_leaves(p)
    for name, val in leaves.items():
        arr = np.asarray(val)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: expected finite values, got {arr.tolist()!r}")
    for path, val in jax.tree_util.tree_flatten_with_path(p.theta)[0]:
        arr = np.asarray(val)
        if np.issubdtype(arr.dtype, np.inexact) and not np.all(np.isfinite(arr)):
            raise ValueError(f"{_leaf_name(path)}: expected finite values, got {arr.tolist()!r}")
    for name, why in (
        ("lam", "Λ enters squared, so a negative move weight is a sign mistake"),
        ("q_std", "a standard deviation enters squared, so a negative one is a sign mistake"),
    ):
        arr = np.asarray(leaves[name], dtype=float)
        if arr.size and np.min(arr) < 0:
            raise ValueError(
                f"{name}: expected values >= 0 ({why}), got {arr.tolist()!r} "
                f"(min {float(np.min(arr))})"
            )
    Rf = np.asarray(p.Rf, dtype=float)
    if spec.estimator != "state":
        if not np.allclose(Rf, Rf.T) or np.min(np.linalg.eigvalsh(0.5 * (Rf + Rf.T))) <= 0:
            raise ValueError(
                f"Rf: expected a symmetric positive-definite covariance, got {Rf.tolist()!r}"
            )
    from .solvers import SOLVERS

    check = SOLVERS[spec.solver].check_params
    if check is not None:
        check(spec, p)
    mats = evaluate_model(spec, p.theta, p.Rf.dtype)
    check_model_shapes(spec, mats)
    if spec.k == 0 and spec.estimator != "state" and np.any(np.asarray(mats.E0m) != 0):
        raise ValueError(
            "delay: k = 0 with a measurement through term E0m != 0 creates an algebraic loop; "
            "expected k >= 1 or E0m = 0"
        )
