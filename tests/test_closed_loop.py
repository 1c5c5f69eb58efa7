"""Closed-loop rollouts on the two-link arm: batching, tracking, integral action, divergence."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from npgmv_jax.baselines import make_pid
from npgmv_jax.closed_loop import ClosedLoop, sim_params
from npgmv_jax.control import make_npgmv
from npgmv_jax.model import error_weighting_static, error_weighting_tf, pid_tf
from npgmv_jax.plants.arm import arm_model, arm_nominal, arm_plant

TS = 0.01
PLANT = arm_plant()
MODEL = arm_model(TS, "zoh")
TH = arm_nominal()


def _ref(T, slow=False):
    t = np.arange(T + 60) * TS
    if slow:
        return np.stack([np.deg2rad(20) * np.sin(0.5 * t), np.deg2rad(10) * np.sin(0.3 * t)], 1)
    return np.stack(
        [np.where(t > 0.3, np.deg2rad(30), 0.0), np.where(t > 1.0, np.deg2rad(-20), 0.0)], 1
    )


CTRL = make_npgmv(MODEL, horizon=10, delay=0, beta=1)
PARAMS = CTRL.make_params(
    TH, Pc=error_weighting_static(100.0 * np.eye(2)), lam=0.1, Rf=np.deg2rad(0.1) ** 2, q_std=2.0
)
LOOP = ClosedLoop(PLANT, CTRL, TS, 150, substeps=2)
ROLL = jax.jit(LOOP.rollout)


def _perturbed(scale):
    return TH._replace(m1=TH.m1 * scale, me=TH.me * (2 - scale), d1=TH.d1 + 0.5 * (scale - 1))


def test_vmap_rollout_equals_loop():
    """Batched over 4 true-plant samples and noise keys = a Python loop over them (1e-10)."""
    scales = np.array([0.8, 0.95, 1.1, 1.2])
    sims = [
        sim_params(PLANT, _perturbed(s), w_std=1.0, w_pole=0.9, v_std=np.deg2rad(0.05))
        for s in scales
    ]
    keys = jax.random.split(jax.random.PRNGKey(3), len(scales))
    sim_b = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *sims)
    ref = _ref(150)
    batched = jax.jit(jax.vmap(LOOP.rollout, in_axes=(0, None, None, 0)))(sim_b, PARAMS, ref, keys)
    for i, sim in enumerate(sims):
        single = ROLL(sim, PARAMS, ref, keys[i])
        for a, b in zip(
            jax.tree_util.tree_leaves(single.metrics),
            jax.tree_util.tree_leaves(batched.metrics),
            strict=True,
        ):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b)[i], rtol=1e-10, atol=1e-12)
    rms = np.asarray(batched.metrics.rms_error)
    assert not np.allclose(rms[0], rms[-1])  # different samples differ
    assert not np.any(np.asarray(batched.metrics.diverged))


def test_identical_samples_identical_outputs():
    sim = sim_params(PLANT, TH, w_std=1.0, w_pole=0.9, v_std=np.deg2rad(0.05))
    sim_b = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), sim)
    key = jax.random.PRNGKey(0)
    out = jax.jit(jax.vmap(LOOP.rollout, in_axes=(0, None, None, None)))(
        sim_b, PARAMS, _ref(150), key
    )
    for leaf in jax.tree_util.tree_leaves(out.metrics):
        leaf = np.asarray(leaf)
        np.testing.assert_array_equal(leaf[0], leaf[1])


def test_pd_tracks_slow_reference():
    """Noise-free PD on the nominal arm: RMS error of a slow sinusoid below 0.5 deg."""
    pd = make_pid(TS, 2)
    pp = pd.make_params(kp=[600.0, 300.0], kd=[50.0, 25.0])
    loop = ClosedLoop(PLANT, pd, TS, 600, substeps=2, warmup=100)
    res = jax.jit(loop.rollout)(
        sim_params(PLANT, TH), pp, _ref(600, slow=True), jax.random.PRNGKey(0)
    )
    rms_deg = np.rad2deg(np.asarray(res.metrics.rms_error))
    assert not bool(res.metrics.diverged)
    assert np.all(rms_deg < 0.2), rms_deg


def test_npgmv_beats_pd_on_steps():
    """The paper's main finding on this scenario: NPGMV has lower RMS error on q1 than PD."""
    sim = sim_params(PLANT, TH, w_std=2.0, w_pole=0.95, v_std=np.deg2rad(0.05))
    key = jax.random.PRNGKey(1)
    ref = _ref(300)
    loop = ClosedLoop(PLANT, CTRL, TS, 300, substeps=2)
    r_np = jax.jit(loop.rollout)(sim, PARAMS, ref, key).metrics
    pd = make_pid(TS, 2)
    pp = pd.make_params(kp=[600.0, 300.0], kd=[50.0, 25.0])
    r_pd = jax.jit(ClosedLoop(PLANT, pd, TS, 300, substeps=2).rollout)(sim, pp, ref, key).metrics
    assert not bool(r_np.diverged) and not bool(r_pd.diverged)
    assert float(r_np.rms_error[0]) < float(r_pd.rms_error[0])


@pytest.mark.slow
def test_integral_action_removes_constant_disturbance_offset():
    """beta = 1 with an integrating Pc and state feedback: zero steady-state error under a
    constant load torque; a static Pc leaves an offset (shows the test can fail)."""
    T = 400
    sim = sim_params(PLANT, TH, w_const=[15.0, -8.0])
    ref = np.tile(np.deg2rad([[20.0, -10.0]]), (T + 60, 1))
    key = jax.random.PRNGKey(0)
    num, den = pid_tf(100.0, 1000.0, 0.0, TS)
    finals = {}
    for name, Pc in (
        ("integral", error_weighting_tf(num, den, 2)),
        ("static", error_weighting_static(100.0 * np.eye(2))),
    ):
        ctrl = make_npgmv(MODEL, horizon=10, delay=0, beta=1, estimator="state")
        p = ctrl.make_params(TH, Pc=Pc, lam=0.1)
        loop = ClosedLoop(
            PLANT, ctrl, TS, T, substeps=2, record="full", observe=lambda x, th, zm: x
        )
        res = jax.jit(loop.rollout)(sim, p, ref, key)
        assert not bool(res.metrics.diverged)
        y = np.asarray(res.trajectory.y)
        finals[name] = np.abs(y[-1] - ref[T - 1])
    assert np.all(finals["integral"] < 1e-9), finals
    assert np.all(finals["static"] > 1e-4), finals


def test_divergence_flagged_not_averaged():
    """An absurd controller drives the arm out of bounds: flagged with its step, state frozen."""
    ctrl = make_npgmv(MODEL, horizon=2, delay=0, beta=0)
    p = ctrl.make_params(TH, Pc=error_weighting_static(1e6 * np.eye(2)), lam=0.0)
    loop = ClosedLoop(PLANT, ctrl, TS, 200, substeps=1, x_bound=50.0)
    res = jax.jit(loop.rollout)(
        sim_params(PLANT, TH, x_init=[0.1, 0.1, 0, 0]), p, _ref(200), jax.random.PRNGKey(0)
    )
    m = res.metrics
    assert bool(m.diverged)
    assert 0 <= int(m.diverged_at) < 200
    assert np.all(np.isfinite(np.asarray(m.rms_error)))
