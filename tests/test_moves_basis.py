"""The dense solvers' prediction in the moves (``npgmv_jax.control.solvers.moves_basis``).

With move blocking (``T_u != I``) the dense solvers (``special``, ``cholesky``, ``gpc`` and every
constrained step) take the horizon sensitivities with respect to the moves ``V`` directly
(``predict_horizon(..., moves=T_u)``: ``Y_P T_u``, ``Gy T_u``) instead of forming ``Y_P`` and
multiplying by ``T_u``. Reference: the same controller with that path switched off (the entry's
``moves_basis=False``: the full ``Y_P``, then ``Y_P T_u``), stepped over the same short closed
loop; controls, states and diagnostics equal to 1e-10 (float64). The prediction itself is tested
in tests/test_predictor.py against the full one times ``T_u``.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_theta, sd_test_model, tree_max_abs_diff

from npgmv_jax.constraints import make_limits
from npgmv_jax.control import make_npgmv
from npgmv_jax.control import solvers as SV
from npgmv_jax.model import control_weighting_static, control_weighting_tf

N0, M, R, RM, NW0 = 3, 2, 2, 2, 1
MODEL = sd_test_model(N0, M, R, RM, NW0)
THETA = random_theta(np.random.default_rng(2), N0, M, R, RM, NW0, g=0.4, radius=0.9)
N = 6
PROFILE = [[1, 3], [2, 2]]  # 5 moves over N + 1 = 7 samples
LIMITS = make_limits(M, R, u_min=-1.0, u_max=1.0, du_min=-0.2, du_max=0.2, y_min=-0.4, y_max=0.6)

CASES = {
    "special, dynamic Fc": dict(solver="special", Fc="tf"),
    "cholesky": dict(solver="cholesky", Fc="psd"),
    "gpc": dict(solver="gpc", Fc=None),
    "special + limits (hard and soft)": dict(solver="special", Fc="tf", limits=True),
    "gpc + limits": dict(solver="gpc", Fc=None, limits=True),
}


def _fc(kind):
    if kind == "tf":  # Fc = F0 / (1 - 0.5 z^-1): F1 dynamics, non-symmetric M
        return control_weighting_tf([[0.3], [0.2]], [[1.0, -0.5], [1.0, -0.5]], M)
    if kind == "psd":
        return control_weighting_static(np.array([[0.3, 0.05], [0.05, 0.2]]))
    return None


def _loop(case, beta, basis: bool, steps=8):
    """Controls, final state and diagnostics of a short loop with moves_basis on or off."""
    saved = SV.SOLVERS[case["solver"]]
    SV.SOLVERS[case["solver"]] = dataclasses.replace(saved, moves_basis=basis)
    try:
        ctrl = make_npgmv(
            MODEL, horizon=N, delay=1, beta=beta, profile=PROFILE, estimator="state",
            solver=case["solver"], constraints=LIMITS if case.get("limits") else None,
            qp_options={"iters": 40, "tol": 1e-10},
        )  # fmt: skip
        assert SV.moves_basis(ctrl.spec) is basis
        params = ctrl.make_params(THETA, Fc=_fc(case["Fc"]), lam=0.3)
        rng = np.random.default_rng(7)
        step = jax.jit(ctrl.step)
        state = ctrl.init(params)
        out = []
        for t in range(steps):
            obs = jnp.asarray(0.2 * rng.standard_normal(N0))
            ref = jnp.asarray(np.sin(0.4 * t) * np.ones((ctrl.preview_length, R)))
            u, state, diag = step(params, state, obs, ref)
            out.append((u, diag))
        return out, state
    finally:
        SV.SOLVERS[case["solver"]] = saved


@pytest.mark.parametrize("beta", [0, 1])
@pytest.mark.parametrize("name", list(CASES))
def test_step_in_the_moves_equals_the_full_prediction(name, beta):
    case = CASES[name]
    got, s_got = _loop(case, beta, True)
    ref, s_ref = _loop(case, beta, False)
    err = max(tree_max_abs_diff(got, ref), tree_max_abs_diff(s_got, s_ref))
    assert err < 1e-10, err
    u = np.stack([np.asarray(g[0]) for g in got])
    assert np.max(np.abs(u)) > 1e-3  # the loop moves
    if case.get("limits"):  # some limit is active in the loop: the QP path is exercised
        assert any(int(g[1].qp_iterations) > 0 for g in got)
