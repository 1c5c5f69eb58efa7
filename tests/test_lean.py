"""The lean compiled step (npgmv_jax/control/lean.py) against ``jax.jit(ctrl.step)``.

Reference: the jitted ``ctrl.step`` itself, run on the same inputs along a closed loop; the
lean step must give the same controls, states and health status (it computes the same
function, only the argument and result layout differ: 1e-13 allows for XLA compiling the two
programs differently).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_max_abs_diff

from benchmarks.scenario import Scenario, jax_setup
from npgmv_jax.control.lean import Packer, compile_step
from npgmv_jax.control.types import Diagnostics, NPGMVState


@pytest.fixture(scope="module")
def arm():
    sc = Scenario(N=4, steps=12)
    loop, ctrl, cparams, sim, ref = jax_setup(sc, jnp.float64)
    return sc, ctrl, cparams, ref


def _obs(t):
    return jnp.asarray([0.1 * np.sin(0.3 * t), -0.2 + 0.01 * t])


def test_lean_step_equals_jitted_step_along_a_loop(arm):
    sc, ctrl, params, ref = arm
    state = ctrl.init(params)
    step = jax.jit(ctrl.step)
    fast = compile_step(ctrl, params, state, _obs(0), ref[: sc.L])
    packed = fast.pack(state)
    for t in range(8):
        rp = ref[t : t + sc.L]
        u, state, diag = step(params, state, _obs(t), rp)
        u_l, packed, status = fast(packed, _obs(t), rp)
        assert float(jnp.max(jnp.abs(u - u_l))) <= 1e-13 * max(1.0, float(jnp.max(jnp.abs(u))))
        assert int(status) == int(diag.status)
        assert tree_max_abs_diff(fast.unpack(packed), state) <= 1e-12
    assert isinstance(fast.unpack(packed), NPGMVState)


def test_lean_step_full_diagnostics_and_set_params(arm):
    sc, ctrl, params, ref = arm
    state = ctrl.init(params)
    rp = ref[: sc.L]
    fast = compile_step(ctrl, params, state, _obs(1), rp, diagnostics=True)
    u_l, _, diag_l = fast(fast.pack(state), _obs(1), rp)
    assert isinstance(diag_l, Diagnostics)
    u, _, diag = jax.jit(ctrl.step)(params, state, _obs(1), rp)
    assert tree_max_abs_diff(diag_l, diag) <= 1e-12
    # new params of the same shapes: no recompilation, the new params' step
    params2 = params._replace(lam=params.lam * 3.0)
    fast.set_params(params2)
    u2_l, _, _ = fast(fast.pack(state), _obs(1), rp)
    u2, _, _ = jax.jit(ctrl.step)(params2, state, _obs(1), rp)
    assert float(jnp.max(jnp.abs(u2_l - u2))) <= 1e-12 * max(1.0, float(jnp.max(jnp.abs(u2))))
    assert float(jnp.max(jnp.abs(u2 - u))) > 1e-6  # the params change the control


def test_lean_step_refuses_signals_it_was_not_compiled_for(arm):
    sc, ctrl, params, ref = arm
    state = ctrl.init(params)
    fast = compile_step(ctrl, params, state, _obs(0), ref[: sc.L])
    from npgmv_jax.predictor import Signals

    z = jnp.zeros((sc.L, 2))
    with pytest.raises(ValueError, match="signals"):
        fast(fast.pack(state), _obs(0), ref[: sc.L], Signals(z, None, z, z, None))


def test_packer_round_trip_mixed_dtypes():
    tree = {
        "a": jnp.arange(6.0).reshape(2, 3),
        "b": (jnp.asarray(3, jnp.int32), jnp.zeros(0)),
        "c": jnp.asarray([1.5, -2.0], jnp.float32),
        "d": None,
    }
    p = Packer(tree)
    bufs = p.pack(tree)
    assert len(bufs) == 3  # float32, float64, int32
    back = jax.jit(p.unpack)(bufs)
    assert back["d"] is None
    for x, y in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(back), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
