"""Candidate families (tuning.candidates): the registry, the "pid" family (§6.2: generated,
screened, mapped to PID-derived NPGMV weights) and the "gpc_weights" family (F0 = 0)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import tree_allclose

from npgmv_jax import make_npgmv
from npgmv_jax.model import error_weighting_static
from npgmv_jax.plants.arm import arm_model, arm_nominal
from npgmv_jax.transforms import expose_through_term
from tuning.candidates import (
    CandidateSet,
    family_names,
    get_family,
    make_candidates,
    register_family,
)
from tuning.pid import PIDGains, apply_weights, pid_error_weighting, pid_gains, pid_start_weights
from tuning.screen import pid_loop_matrix

TS = 0.01


@functools.cache
def _arm():
    theta = arm_nominal()
    return expose_through_term(arm_model(TS, "zoh"), 1, theta), theta


def test_registry():
    assert {"pid", "gpc_weights"} <= set(family_names())
    with pytest.raises(ValueError, match="family: expected one of"):
        get_family("nope")
    with pytest.raises(ValueError, match="already registered"):
        register_family("pid", lambda **kw: None)
    fn = lambda **kw: "x"
    assert register_family("test_dummy_family", fn) is fn
    assert make_candidates("test_dummy_family") == "x"
    with pytest.raises(ValueError, match="fn: expected a callable"):
        register_family("test_other", 3)


def test_pid_family_delay_free_screen_counts_and_weights():
    """Uniform kp draws in (-150, 300) on the exposed arm: the delay-free screen drops exactly the
    PDs with a negative kp on some joint (positive position feedback on a double integrator;
    PDs with kp, kd > 0 all stabilise the delay-free loop), every drop is counted under its code,
    the start is first, and every kept candidate's weights are pid_start_weights of its gains
    (1e-12)."""
    model, theta = _arm()
    start = pid_gains([200.0, 100.0], 0.0, [20.0, 10.0], m=2)
    kw = dict(model=model, theta=theta, Ts=TS, beta=1, horizon=0, delay=2, n=10, seed=3)
    cs = make_candidates("pid", kp=(-150.0, 300.0), kd=(1.0, 30.0), log=False, start=start, **kw)
    assert isinstance(cs, CandidateSet) and cs.family == "pid"
    assert cs.n_generated == 11 and cs.labels[0] == "start"
    assert cs.n_screened_out == 11 - len(cs.labels) == sum(cs.dropped.values())
    assert cs.n_screened_out > 0 and set(cs.dropped) == {"unstable_delay_free"}
    from tuning.pid import frozen_matrices

    mats = frozen_matrices(model, theta)
    for rec in cs.records:
        assert rec["kept"] == (rec["rho_delay_free"] < 1.0) == (min(rec["kp"]) > 0)
        assert rec["kept"] or rec["code"] == "unstable_delay_free"
    for j, _ in enumerate(cs.labels):
        g = PIDGains(*(cs.descriptors[f][j] for f in PIDGains._fields))
        rho = np.max(np.abs(np.linalg.eigvals(pid_loop_matrix(mats, g, TS, delay=0))))
        assert rho < 1.0
        ref = pid_start_weights(model, theta, g, Ts=TS, beta=1, horizon=0, derivative=True)
        got = jax.tree_util.tree_map(lambda x, j=j: x[j], cs.weights)
        assert tree_allclose(tuple(got), tuple(ref), rtol=1e-12)
    again = make_candidates("pid", kp=(-150.0, 300.0), kd=(1.0, 30.0), log=False, start=start, **kw)
    np.testing.assert_array_equal(again.descriptors["kp"], cs.descriptors["kp"])


def test_pid_family_strict_screen_horizon_and_vmap():
    """Log-uniform per-channel draws, N = 40 with the study's profile, the strict screen (delay 2,
    two operating points): lightly damped / unstable candidates are dropped and counted; the
    stacked weights (C, ...) plug into the controller under jax.vmap (one step, finite)."""
    model, theta = _arm()
    prof = ((1, 5), (4, 9))
    cs = make_candidates(
        "pid", model=model, theta=theta, Ts=TS, beta=1, horizon=40, profile=prof, delay=2,
        n=8, seed=0, kp=(20.0, 3000.0), kd=(0.5, 60.0), screen="strict",
        points=[np.array([0.0, np.radians(20.0), 0.0, 0.0])],
    )  # fmt: skip
    C = len(cs.labels)
    assert cs.n_generated == 8 and 0 < C < 8
    assert sum(cs.dropped.values()) == cs.n_screened_out == 8 - C
    assert set(cs.dropped) <= {"unstable_with_delay", "lightly_damped"}
    assert cs.weights.Fc.F0.shape == (C, 2, 2) and cs.weights.lam.shape == (C, 14, 2)
    ctrl = make_npgmv(model, horizon=40, delay=2, beta=1, profile=prof)
    params = ctrl.make_params(theta, Rf=1e-6)
    step = jax.vmap(
        lambda w: ctrl.step(
            apply_weights(params, w), ctrl.init(apply_weights(params, w)), jnp.zeros(2),
            jnp.full((ctrl.preview_length, 2), 0.1),
        )[0]
    )  # fmt: skip
    u = np.asarray(jax.jit(step)(cs.weights))
    assert u.shape == (C, 2) and np.all(np.isfinite(u))


def test_pid_family_grid_and_validation():
    model, theta = _arm()
    kw = dict(model=model, theta=theta, Ts=TS, beta=0, horizon=0, delay=2, kind="grid")
    cs = make_candidates("pid", kp=[50.0, [100.0, 50.0]], kd=[5.0, 10.0, 20.0], **kw)
    assert cs.n_generated == 6 and cs.n_screened_out == 0
    np.testing.assert_array_equal(cs.descriptors["kp"][3], [100.0, 50.0])  # kd varies fastest
    with pytest.raises(ValueError, match="screen: expected"):
        make_candidates("pid", kp=[50.0], screen="magic", **kw)
    with pytest.raises(ValueError, match="all 1 candidates were dropped"):
        make_candidates("pid", kp=[-50.0], kd=[5.0], **kw)
    with pytest.raises(ValueError, match="n: expected an int"):
        make_candidates("pid", **{**kw, "kind": "random"}, n=0)


def test_gpc_family_scales_and_screen_fn():
    """Fc = 0 throughout; Pc rows and Lambda columns scaled by the drawn per-channel scales; the
    base first; a screen_fn drop is counted; kp draws give Pc = K (pid_error_weighting)."""
    base = error_weighting_static(np.diag([100.0, 50.0]))
    cs = make_candidates(
        "gpc_weights", m=2, nv=3, Pc=base, lam=0.1, n=5, seed=1,
        error_scale=(0.5, 2.0), lambda_scale=(0.5, 4.0),
    )  # fmt: skip
    assert cs.n_generated == 6 and cs.labels[0] == "start" and cs.n_screened_out == 0
    assert np.all(np.asarray(cs.weights.Fc.F0) == 0)
    for j in range(6):
        e = cs.descriptors["error_scale"][j] if j else np.ones(2)
        lsc = cs.descriptors["lambda_scale"][j] if j else np.ones(2)
        np.testing.assert_allclose(cs.weights.Pc.Ep[j], np.diag([100.0, 50.0]) * e[:, None], 1e-14)
        np.testing.assert_allclose(cs.weights.lam[j], 0.1 * np.broadcast_to(lsc, (3, 2)), 1e-14)
    assert np.all(
        (cs.descriptors["error_scale"][1:] >= 0.5) & (cs.descriptors["error_scale"][1:] <= 2)
    )

    def drop_big(W):
        big = np.asarray(W.Pc.Ep)[:, 0, 0] > 150.0
        return ~big, ["screen: too big" if b else "" for b in big]

    cs2 = make_candidates(
        "gpc_weights", m=2, nv=3, Pc=base, lam=0.1, n=5, seed=1,
        error_scale=(0.5, 2.0), lambda_scale=(0.5, 4.0), screen_fn=drop_big,
    )  # fmt: skip
    assert cs2.n_screened_out == int(np.sum(cs.descriptors["error_scale"][1:, 0] > 1.5))
    assert cs2.dropped.get("screen", 0) == cs2.n_screened_out
    g = make_candidates(
        "gpc_weights", m=2, nv=3, Ts=TS, kp=(30.0, 300.0), kd=(0.2, 5.0), n=3, seed=0
    )
    ref = pid_error_weighting(
        PIDGains(*(g.descriptors[f][1] for f in PIDGains._fields)), TS, form="absolute"
    )
    assert tree_allclose(jax.tree_util.tree_map(lambda x: x[1], g.weights.Pc), ref, rtol=1e-12)
    with pytest.raises(ValueError, match="Pc: expected a base"):
        make_candidates("gpc_weights", m=2, nv=3)


def test_pid_family_delay_free_rate_limit_screen():
    """screen="delay_free" with a rate limit: the describing-function test of the delay-free loop
    drops the PIDs whose predicted oscillation amplitude a* is below 0.5 x the linear loop's
    command peak under the reference (recorded per candidate), counted as "rate_limit"."""
    model, theta = _arm()
    t = np.arange(300)
    raw = np.radians(np.stack([30.0 * (t >= 30), -40.0 * (t >= 50)], axis=1))
    ref = np.zeros_like(raw)
    for i in range(1, t.size):  # first-order smoothing, 0.2 s
        ref[i] = 0.951 * ref[i - 1] + 0.049 * raw[i]
    cs = make_candidates(
        "pid", model=model, theta=theta, Ts=TS, beta=1, horizon=0, delay=2, n=8, seed=2,
        kp=(20.0, 3000.0), kd=(0.5, 100.0), rate_limit=15.0, reference=ref,
    )  # fmt: skip
    assert "delay_free_rate" in cs.screen and 0 < cs.n_screened_out < 8
    assert cs.dropped == {"rate_limit": cs.n_screened_out}
    for rec in cs.records:
        assert rec["kept"] == (rec["rate_amplitude"] >= 0.5 * rec["command_peak"])
