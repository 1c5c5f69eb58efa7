"""ClosedLoop with the controller protocol: per-sample status counts, per-channel clip fractions,
divergence on controller status, and finite gradients through diverging samples.

A two-input LTI true plant (``x+ = A x + B u + w``, ``y = x``) and an NPGMV controller whose
model is only valid for ``|x0| <= 3`` (its matrices are NaN outside, as the arm's fast ZOH is for
fast motions): a sample whose plant has a reversed input channel runs away and the controller's
solve breaks down on finite data, the case where reverse-mode gradients used to turn NaN. Every
assertion states its tolerance (float64).
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npgmv_jax.baselines import make_pid
from npgmv_jax.closed_loop import DIVERGE_ON, STATUS_NAMES, ClosedLoop, guarded_call, sim_params
from npgmv_jax.control import STATUS_BITS, make_npgmv
from npgmv_jax.model import SDMatrices, StateDependentModel, error_weighting_static
from npgmv_jax.protocols import LoopController, StepDiagnostics
from npgmv_jax.simulate import DiscretePlant

A = np.array([[0.9, 0.1], [0.0, 0.8]])
B = np.eye(2)
STEPS = 60


class LTI(NamedTuple):
    A: Any  # (2, 2)
    B: Any  # (2, 2)


def _matrices(x0, u0, p, theta):
    Z = jnp.zeros((2, 2), x0.dtype)
    I2 = jnp.eye(2, dtype=x0.dtype)
    A0 = jnp.where(jnp.max(jnp.abs(x0)) > 3.0, jnp.nan, theta.A)
    return SDMatrices(A0, theta.B, I2, Z, I2, Z, 0.1 * I2)


MODEL = StateDependentModel(n0=2, m=2, r=2, rm=2, nw0=2, matrices=_matrices, name="valid |x|<=3")
PLANT = DiscretePlant(
    nx=2,
    m=2,
    ny=2,
    step=lambda x, u, w, th: th.A @ x + th.B @ u + w,
    output=lambda x, th: x,
    nw=2,
)
CTRL = make_npgmv(MODEL, horizon=4, delay=0, beta=1)


TH_C = LTI(jnp.asarray(A), jnp.asarray(B))
PARAMS = CTRL.make_params(TH_C, Pc=error_weighting_static(np.eye(2)), lam=0.5, Rf=1e-4)


def _ref(T=STEPS + 10):
    t = np.arange(T)
    return jnp.asarray(np.stack([np.where(t > 5, 1.0, 0.0), np.where(t > 20, -0.5, 0.0)], 1))


def _sim(Bs, **kw):
    return sim_params(PLANT, LTI(jnp.asarray(A), jnp.asarray(Bs)), **kw)


# ---------------------------------------------------------------------------------------------
# Protocol
# ---------------------------------------------------------------------------------------------


def test_controllers_satisfy_the_loop_protocol():
    """NPGMV and the PID baseline are ``LoopController``s, their diagnostics ``StepDiagnostics``;
    an object without ``step``/``correct_applied`` is refused naming what it lacks."""
    pid = make_pid(1.0, 2)
    for c, p in ((CTRL, PARAMS), (pid, pid.make_params(kp=0.5))):
        assert isinstance(c, LoopController)
        _, _, d = c.step(p, c.init(p), jnp.zeros(2), jnp.zeros((c.preview_length, 2)))
        assert isinstance(d, StepDiagnostics) and int(d.status) == 0
    assert pid.correct_applied is None

    class Bare:
        preview_length = 1

        def init(self, params):
            return ()

    with pytest.raises(
        ValueError, match=r"closed_loop.controller: .*missing \['correct_applied', 'step'\]"
    ):
        ClosedLoop(PLANT, Bare(), 1.0, 10)
    with pytest.raises(ValueError, match=r"closed_loop.diverge_on: expected int bit mask >= 0"):
        ClosedLoop(PLANT, CTRL, 1.0, 10, diverge_on=-1)


# ---------------------------------------------------------------------------------------------
# Status counts, clip fractions, divergence on status
# ---------------------------------------------------------------------------------------------

LOOP_RIDE = ClosedLoop(PLANT, CTRL, 1.0, STEPS, record="full", diverge_on=0, warmup=3)
LOOP_DEF = ClosedLoop(PLANT, CTRL, 1.0, STEPS, record="full", warmup=3)
ROLL_RIDE = jax.jit(LOOP_RIDE.rollout)
ROLL_DEF = jax.jit(LOOP_DEF.rollout)
J = 40  # reference row set to NaN


def test_status_counts_and_divergence_on_a_bad_reference():
    """A NaN reference row j = 40 lies in the preview windows of steps j-L+1 .. j (L = 5):

    - ``diverge_on=0``: the loop rides through (control held), ``status_counts`` has exactly
      L ``reference_nonfinite`` steps and nothing else, matching the trajectory's status;
    - default ``diverge_on``: the sample diverges at j-L+1 and the count includes that step (1).
    """
    L = CTRL.preview_length
    ref = _ref().at[J, 1].set(jnp.nan)
    sim = _sim(B)
    key = jax.random.PRNGKey(0)
    res = ROLL_RIDE(sim, PARAMS, ref, key)
    counts = dict(zip(STATUS_NAMES, np.asarray(res.metrics.status_counts).tolist(), strict=True))
    assert counts == {n: (L if n == "reference_nonfinite" else 0) for n in STATUS_NAMES}
    st = np.asarray(res.trajectory.status)
    assert set(np.flatnonzero(st)) == set(range(J - L + 1, J + 1))
    assert not bool(res.metrics.diverged)
    assert np.all(np.isfinite(np.asarray(res.trajectory.u)))
    res_d = ROLL_DEF(sim, PARAMS, ref, key)
    assert bool(res_d.metrics.diverged) and int(res_d.metrics.diverged_at) == J - L + 1
    assert int(res_d.metrics.status_counts[STATUS_NAMES.index("reference_nonfinite")]) == 1
    assert DIVERGE_ON & STATUS_BITS["reference_nonfinite"]


def test_clip_fraction_per_channel_matches_the_trajectory():
    """``clip_fraction`` (m,) = fraction of counted steps (t >= warmup) where the actuator limits
    changed that channel's command, recomputed from the full trajectory (atol 1e-15);
    ``clip_fraction_any`` likewise for any channel; channel 0 (tight limit) clips more."""
    sim = _sim(B, u_min=[-0.3, -5.0], u_max=[0.3, 5.0], du_max=[1.0, 0.2])
    res = ROLL_RIDE(sim, PARAMS, _ref(), jax.random.PRNGKey(1))
    tr = res.trajectory
    changed = np.asarray(tr.u) != np.asarray(tr.u_cmd)
    counted = np.arange(STEPS) >= LOOP_RIDE.warmup
    frac = changed[counted].mean(axis=0)
    np.testing.assert_allclose(np.asarray(res.metrics.clip_fraction), frac, rtol=0, atol=1e-15)
    assert abs(float(res.metrics.clip_fraction_any) - changed[counted].any(1).mean()) < 1e-15
    assert frac[0] > frac[1] > 0.0, frac


# ---------------------------------------------------------------------------------------------
# Gradients through diverging samples
# ---------------------------------------------------------------------------------------------

BS = np.stack([B, 1.1 * B, np.diag([-1.0, 1.0])])  # the last sample: input channel 0 reversed


def _batch_cost(loop, lam, sims):
    keys = jax.random.split(jax.random.PRNGKey(2), sims.x_init.shape[0])
    res = jax.vmap(loop.rollout, in_axes=(0, None, None, 0))(
        sims, PARAMS._replace(lam=lam), _ref(), keys
    )
    met = res.metrics
    per = jnp.where(
        met.diverged, 0.0, jnp.sum(met.rms_error, axis=-1) + 0.1 * jnp.sum(met.u_std, -1)
    )
    return jnp.sum(per), met


def _stack(trees):
    return jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)


SIMS = _stack([_sim(b, w_std=0.05, v_std=0.01) for b in BS])
SIMS_OK = _stack([_sim(b, w_std=0.05, v_std=0.01) for b in BS[:2]])
LOOP_G = ClosedLoop(PLANT, CTRL, 1.0, STEPS)
LOOP_G_UNSAFE = ClosedLoop(PLANT, CTRL, 1.0, STEPS, safe_gradients=False)
COST = jax.jit(lambda lam, sims: _batch_cost(LOOP_G, lam, sims))
GRAD = jax.jit(jax.grad(lambda lam, sims: _batch_cost(LOOP_G, lam, sims)[0]))
GRAD_UNSAFE = jax.jit(jax.grad(lambda lam, sims: _batch_cost(LOOP_G_UNSAFE, lam, sims)[0]))


def _jvp(loop):
    cost = lambda lam, sims: _batch_cost(loop, lam, sims)[0]
    return jax.jit(lambda lam, sims, d: jax.jvp(lambda l_: cost(l_, sims), (lam,), (d,))[1])


JVP, JVP_UNSAFE = _jvp(LOOP_G), _jvp(LOOP_G_UNSAFE)


def test_gradient_through_a_diverging_sample_is_finite_and_exact():
    """Sample 2 (reversed input) diverges: its controller's model breaks down (solve NaN on finite
    data, ``solve_nonfinite``). Reverse-mode ``jax.grad`` of the batch cost w.r.t. the shared
    ``lam``:

    - is finite and equals the gradient of the batch without sample 2 (rtol 1e-12);
    - equals central finite differences of the batch cost along a random direction (rel 1e-6);
    - without the safe-value wrapping (``safe_gradients=False``) it is NaN (so the test can fail);
    - forward mode gives the same directional derivative with and without the wrapping.
    """
    lam = PARAMS.lam
    cost, met = COST(lam, SIMS)
    assert np.asarray(met.diverged).tolist() == [False, False, True]
    assert int(met.status_counts[2, STATUS_NAMES.index("solve_nonfinite")]) == 1
    g = np.asarray(GRAD(lam, SIMS))
    assert np.all(np.isfinite(g)) and np.max(np.abs(g)) > 1e-6
    g_ok = np.asarray(GRAD(lam, SIMS_OK))
    np.testing.assert_allclose(g, g_ok, rtol=1e-12, atol=1e-15)
    d = jnp.asarray(np.random.default_rng(4).standard_normal(lam.shape))
    h = 1e-6
    fd = (float(COST(lam + h * d, SIMS)[0]) - float(COST(lam - h * d, SIMS)[0])) / (2 * h)
    ad = float(np.sum(g * np.asarray(d)))
    assert abs(ad - fd) <= 1e-6 * abs(fd), (ad, fd)
    assert not np.all(np.isfinite(np.asarray(GRAD_UNSAFE(lam, SIMS))))
    # forward mode (jax.jvp) is NaN-free with or without the wrapping (the freezing selects
    # discard bad tangents) and gives the same directional derivative (rel 1e-10)
    for f in (JVP, JVP_UNSAFE):
        t = float(f(lam, SIMS, d))
        assert abs(t - ad) <= 1e-10 * abs(ad), (t, ad)


def test_guarded_call_derivatives():
    """``guarded_call``: the primal is ``f(x)`` itself; where it is bad the derivative is 0 and
    finite (forward and reverse), elsewhere it is ``f'(x)`` (exact)."""
    f = lambda x: jnp.exp(1000.0 * x)  # inf for x > 0.71
    ok = lambda y: jnp.isfinite(y)
    g = lambda x: guarded_call(f, (x,), (jnp.zeros_like(x),), ok)
    x = jnp.asarray([0.0, 1e-3, 1.0])
    np.testing.assert_array_equal(np.asarray(g(x)), np.asarray(f(x)))
    safe = lambda x: jnp.sum(jnp.where(jnp.isfinite(g(x)), g(x), 0.0))
    gr = np.asarray(jax.grad(safe)(x))
    np.testing.assert_allclose(gr[:2], 1000.0 * np.exp(1000.0 * np.asarray(x[:2])), rtol=1e-15)
    assert gr[2] == 0.0
    _, t = jax.jvp(g, (x,), (jnp.ones(3),))
    assert np.asarray(t)[2] == 0.0 and np.isfinite(np.asarray(t)).all()
    bare = lambda x: jnp.sum(jnp.where(jnp.isfinite(f(x)), f(x), 0.0))
    assert not np.isfinite(np.asarray(jax.grad(bare)(x))[2])  # the leak guarded_call removes
