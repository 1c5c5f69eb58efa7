"""The benchmark scenario: the robot-arm NPGMV closed loop (docs/algorithm.md §12), built once for every backend.

One :class:`Scenario` (static options) gives the JAX pieces (controller, loop, params) and the
plain NumPy description consumed by :mod:`benchmarks.numpy_ref`, so the three implementations timed
by :mod:`benchmarks.run` (batched JAX rollout, jitted single-sample step in a Python loop, NumPy)
run exactly the same problem:

- controller model: :func:`npgmv_jax.plants.arm.arm_model` with ZOH discretisation at ``Ts``;
- NPGMV, ``beta = 1``, ``W1 = I``, static ``Pc`` (``Ep = I``), constant ``Fc = F0``, ``lam``
  on every move, delay ``k``, ``scheduling="previous"``, a move every sample (``T_u = I``),
  the special form solved by Cholesky (``solver="cholesky"``: ``F0 = f0 I`` is symmetric);
- reduced Kalman filter (``estimator="kalman"``) on ``[x0; xd]``;
- optional LTI output-disturbance model with ``nd`` states (``nd/2`` AR(1) blocks on both joints)
  to scale the filtered state size;
- true plant: :func:`npgmv_jax.plants.arm.arm_plant`, RK4 with ``substeps`` per sample, ZOH on
  the torque, no actuator limits;
- a changing reference (two sinusoids plus steps) and a non-zero initial state.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from npgmv_jax.closed_loop import ClosedLoop, sim_params
from npgmv_jax.control import make_npgmv
from npgmv_jax.model import Disturbance, control_weighting_static, error_weighting_static
from npgmv_jax.plants.arm import arm_model, arm_nominal, arm_plant

ARM_FIELDS = ("m1", "l1", "me", "de", "I1", "lc1", "Ie", "lce", "d1", "d2")


SOLVERS = ("cholesky", "special", "riccati_lu")  # Scenario.solver


@dataclass(frozen=True)
class Scenario:
    """Static options of the benchmark loop (every value is a Python scalar)."""

    N: int = 10  # horizon
    k: int = 1  # transport delay
    nd: int = 0  # disturbance-model states (even)
    Ts: float = 0.01
    substeps: int = 2  # RK4 sub-steps of the true plant per sample
    steps: int = 1000
    lam: float = 1e-3  # move weight Λ (every move, both channels)
    f0: float = 1e-6  # constant control weighting F0 = f0 I
    rf: float = 1e-6  # measurement-noise variance (Kalman Rf = rf I)
    q_std: float = 1.0  # process-noise std scaling D0 (= B0: torque disturbance)
    d_pole: float = 0.95  # poles of the disturbance-model AR(1) states
    d_std: float = 1e-3  # their driving-noise std
    v_std: float = 0.0  # measurement-noise std in the true loop
    w_std: float = 0.0  # torque-disturbance std in the true loop
    w_pole: float = 0.9
    # special form by Cholesky (F0 = f0 I is symmetric) | "special" (dense LU) | "riccati_lu"
    # (the O(N) recursion, the scaling section's comparison)
    solver: str = "cholesky"

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise ValueError(f"scenario.solver: expected one of {SOLVERS}, got {self.solver!r}")
        if self.nd % 2:
            raise ValueError(f"scenario.nd: expected an even number of states, got {self.nd}")

    @property
    def L(self) -> int:
        """Preview rows a step needs (``k + N + 1``)."""
        return self.k + self.N + 1


def reference(sc: Scenario, steps: int | None = None) -> np.ndarray:
    """(steps + L, 2) joint-angle set-points: sinusoids plus a step in each joint."""
    T = (sc.steps if steps is None else steps) + sc.L
    t = np.arange(T) * sc.Ts
    r1 = 0.4 * np.sin(2 * np.pi * 0.5 * t) + 0.3 * (t >= 0.25)
    r2 = -0.3 * np.sin(2 * np.pi * 0.3 * t + 0.4) + 0.2 * (t >= 0.15)
    return np.stack([r1, r2], axis=1)


X_INIT = np.array([0.1, -0.2, 0.3, -0.1])


def disturbance_np(sc: Scenario):
    """NumPy ``(Ad (nd,nd), Dd (nd,nd), Cd (2,nd), Cdm (2,nd))`` of the disturbance model."""
    nd = sc.nd
    Ad = sc.d_pole * np.eye(nd)
    Dd = sc.d_std * np.eye(nd)
    Cd = np.tile(np.eye(2), (1, nd // 2)) / max(nd // 2, 1)
    return Ad, Dd, Cd, Cd.copy()


def theta_np(theta=None) -> dict:
    """Arm parameters as a dict of Python floats (default nominal)."""
    theta = arm_nominal(jnp.float64) if theta is None else theta
    return {f: float(getattr(theta, f)) for f in ARM_FIELDS}


def jax_setup(sc: Scenario, dtype=jnp.float64):
    """``(loop, ctrl, cparams, sim, ref)`` of the JAX closed loop for ``sc`` in ``dtype``."""
    model = arm_model(sc.Ts, "zoh")
    ctrl = make_npgmv(
        model,
        horizon=sc.N,
        delay=sc.k,
        beta=1,
        scheduling="previous",
        estimator="kalman",
        solver=sc.solver,
    )
    plant = arm_plant()
    dist = Disturbance(*(jnp.asarray(M, dtype) for M in disturbance_np(sc)))
    cparams = ctrl.make_params(
        arm_nominal(dtype),
        Pc=error_weighting_static(np.eye(2), dtype),
        Fc=control_weighting_static(sc.f0, m=2, dtype=dtype),
        lam=sc.lam,
        dist=dist,
        Rf=sc.rf,
        q_std=sc.q_std,
        dtype=dtype,
    )
    sim = sim_params(
        plant,
        arm_nominal(dtype),
        X_INIT,
        w_std=sc.w_std,
        w_pole=sc.w_pole,
        v_std=sc.v_std,
        dtype=dtype,
    )
    loop = ClosedLoop(
        plant=plant, controller=ctrl, Ts=sc.Ts, steps=sc.steps, substeps=sc.substeps, record="full"
    )
    ref = jnp.asarray(reference(sc), dtype)
    return loop, ctrl, cparams, sim, ref


def perturbed_thetas(batch: int, seed: int = 0, spread: float = 0.1, dtype=jnp.float64):
    """``batch`` arm parameter sets: masses and inertias scaled by ``U(1 - spread, 1 + spread)``.

    Returns an ``ArmParams`` whose leaves have a leading ``(batch,)`` axis (NumPy-reproducible).
    """
    nom = arm_nominal(jnp.float64)
    rng = np.random.default_rng(seed)
    out = {}
    for f in ARM_FIELDS:
        v = np.full(batch, float(getattr(nom, f)))
        if f in ("m1", "me", "I1", "Ie"):
            v = v * rng.uniform(1 - spread, 1 + spread, batch)
        out[f] = jnp.asarray(v, dtype)
    return type(nom)(**out)


def noise_sequences(sc: Scenario, key, steps: int, dtype=jnp.float64):
    """The noise a JAX :class:`ClosedLoop` rollout draws from ``key`` (for the NumPy reference).

    Returns NumPy ``(v (steps, 2) standard-normal measurement noise, xi (steps, 2) standard-normal
    torque-disturbance innovations, w0 (2,) initial disturbance)``, reproducing
    ``closed_loop.rollout``'s ``fold_in(key, t)`` draws.
    """
    k_w, k_v = jax.random.split(key)
    v = np.stack(
        [
            np.asarray(jax.random.normal(jax.random.fold_in(k_v, t), (2,), dtype))
            for t in range(steps)
        ]
    )
    xi = np.stack(
        [
            np.asarray(jax.random.normal(jax.random.fold_in(k_w, t), (2,), dtype))
            for t in range(steps)
        ]
    )
    w0 = sc.w_std * np.asarray(jax.random.normal(jax.random.fold_in(key, 7), (2,), dtype))
    return v, xi, w0
