"""Gradient refinement: lowers quadratic / Rosenbrock losses, gradients vs finite differences;
the validation guard (a worsening validation loss stops the loop at the last accepted point);
forward mode (with aux outputs) against reverse mode; the traced exact PID-derived weight map
against :func:`tuning.pid.pid_start_weights` and its derivative against central differences."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tuning.refine import StepCheck, forward_mode, log_scaled, make_schedule, refine

TARGET = {"lam": jnp.asarray([0.5, 2.0]), "f0": jnp.asarray(3.0)}


def quad(p):
    """Quadratic in log space, minimum at TARGET."""
    return sum(jnp.sum((jnp.log(p[k]) - jnp.log(TARGET[k])) ** 2) for k in TARGET)


def rosen(p):
    x, y = p["x"], p["y"]
    return (1.0 - x) ** 2 + 10.0 * (y - x**2) ** 2


def _no_grad(f):
    """Wrap f so that any attempt to differentiate it raises."""
    g = jax.custom_jvp(f)

    @g.defjvp
    def _(primals, tangents):
        raise AssertionError("held-out loss was differentiated")

    return g


def test_quadratic_converges_and_heldout_is_not_differentiated():
    p0 = {"lam": jnp.asarray([1.0, 1.0]), "f0": jnp.asarray(1.0)}
    traces = []

    def loss_train(p):
        traces.append(1)
        return quad(p)

    held = _no_grad(lambda p: 2.0 * quad(p))
    res = refine(loss_train, held, p0, steps=300, learning_rate=0.05)
    assert res.status == "completed" and res.n_iterations == 301
    assert len(traces) == 1  # the update step was traced (compiled) once
    np.testing.assert_allclose(res.best_params["lam"], TARGET["lam"], rtol=1e-3)
    np.testing.assert_allclose(res.best_params["f0"], TARGET["f0"], rtol=1e-3)
    # held-out recorded at the same points as train (here exactly twice the train loss)
    np.testing.assert_allclose(res.heldout_loss, 2.0 * res.train_loss, rtol=1e-12, atol=1e-15)
    assert res.best_train_loss == res.train_loss.min()
    assert res.best_iteration == int(np.argmin(res.train_loss))
    np.testing.assert_allclose(res.best_heldout_loss, res.heldout_loss[res.best_iteration])


def test_rosenbrock_lowered_with_schedules():
    p0 = {"x": jnp.asarray(0.3), "y": jnp.asarray(2.0)}
    l0 = float(rosen(p0))
    for lr in (
        0.05,
        {"kind": "constant", "value": 0.05},
        {"kind": "cosine", "init_value": 0.1},
        {"kind": "exponential", "init_value": 0.1, "decay_rate": 0.1},
    ):
        res = refine(rosen, None, p0, steps=400, learning_rate=lr)
        assert res.best_train_loss < 1e-2 * l0, (lr, res.best_train_loss)
        assert np.all(np.isnan(res.heldout_loss))
    sched = make_schedule({"kind": "cosine", "init_value": 0.1}, 400)
    np.testing.assert_allclose(res.learning_rate[:1], [0.1], rtol=1e-12)
    np.testing.assert_allclose(float(sched(200)), 0.05, rtol=1e-12)
    # sgd without log scaling also works
    res = refine(rosen, None, p0, steps=300, learning_rate=0.01, optimizer="sgd", log_scale=False)
    assert res.best_train_loss < 0.1 * l0


def test_gradient_matches_finite_differences():
    z = {"x": jnp.asarray(np.log(0.7)), "y": jnp.asarray(np.log(1.3))}
    f = log_scaled(rosen)
    g = jax.grad(f)(z)
    h = 1e-6
    for k in z:
        zp = {**z, k: z[k] + h}
        zm = {**z, k: z[k] - h}
        fd = (float(f(zp)) - float(f(zm))) / (2 * h)
        np.testing.assert_allclose(float(g[k]), fd, rtol=1e-7)
    # refine's recorded gradient norm at the start equals the FD gradient norm
    res = refine(rosen, None, {"x": jnp.asarray(0.7), "y": jnp.asarray(1.3)}, steps=0)
    norm = float(optax.tree.norm(g))
    np.testing.assert_allclose(res.grad_norm[0], norm, rtol=1e-12)


def test_non_finite_stops_gracefully():
    # loss becomes NaN once x > 2: a large step from x = 1.5 hits it
    loss = lambda p: jnp.where(p["x"] > 2.0, jnp.nan, (p["x"] - 10.0) ** 2)
    res = refine(
        loss,
        None,
        {"x": jnp.asarray(1.5)},
        steps=50,
        learning_rate=0.2,
        optimizer="sgd",
        log_scale=False,
    )
    assert res.status == "non_finite"
    assert "non-finite training loss" in res.message
    assert np.isnan(res.train_loss[-1]) and res.n_iterations < 51
    assert np.isfinite(res.best_train_loss) and float(res.best_params["x"]) <= 2.0
    assert float(res.final_params["x"]) > 2.0  # the point where it broke, not updated past it


def test_validation():
    p0 = {"x": jnp.asarray(-1.0)}
    with pytest.raises(ValueError, match=r"refine\.params0: log_scale needs every leaf > 0"):
        refine(lambda p: p["x"] ** 2, None, p0, steps=1)
    ok = {"x": jnp.asarray(1.0)}
    with pytest.raises(ValueError, match=r"refine\.learning_rate\.kind: expected one of"):
        refine(lambda p: p["x"] ** 2, None, ok, steps=1, learning_rate={"kind": "linear"})
    with pytest.raises(ValueError, match=r"refine\.learning_rate\.decay_rate: required"):
        refine(
            lambda p: p["x"] ** 2,
            None,
            ok,
            steps=1,
            learning_rate={"kind": "exponential", "init_value": 0.1},
        )
    with pytest.raises(ValueError, match=r"refine\.learning_rate: expected a float > 0"):
        refine(lambda p: p["x"] ** 2, None, ok, steps=1, learning_rate=-1.0)
    with pytest.raises(ValueError, match=r"refine\.optimizer: expected one of"):
        refine(lambda p: p["x"] ** 2, None, ok, steps=1, optimizer="lbfgs")


def test_veto_stops_at_the_last_accepted_point():
    """A synthetic validation loss that falls for three steps, then rises: the refinement stops at
    the first rising step (vetoed, not applied) and returns the point before it."""
    p0 = {"lam": jnp.asarray([1.0, 1.0]), "f0": jnp.asarray(1.0)}
    seen, last = [], []
    values = [5.0, 4.0, 3.0, 2.5, 2.6, 1.0]  # worsens at iteration 4

    def validate(i, p):
        seen.append((i, {k: np.asarray(v) for k, v in p.items()}))
        ok = not last or values[i] <= last[-1]
        if ok:
            last.append(values[i])
        return StepCheck(values[i], ok, "worse")

    res = refine(
        quad, None, p0, steps=20, learning_rate=0.05, validate=validate, select="last_accepted"
    )
    assert res.status == "vetoed" and "vetoed at iteration 4 (worse)" in res.message
    assert res.n_iterations == 5 and len(seen) == 5  # iterations 0..4 evaluated, none after
    assert res.best_iteration == 3 and res.accepted.tolist() == [True] * 4 + [False]
    np.testing.assert_allclose(res.validation, [5.0, 4.0, 3.0, 2.5, 2.6])
    for k in p0:  # the returned point is the one validated at iteration 3
        np.testing.assert_array_equal(np.asarray(res.best_params[k]), seen[3][1][k])
    assert res.train_loss[3] < res.train_loss[0]  # it did refine before the veto
    # without a veto the same loop runs to the end; "best_train" picks the lowest train loss
    res2 = refine(quad, None, p0, steps=20, learning_rate=0.05,
                  validate=lambda i, p: StepCheck(0.0, True))  # fmt: skip
    assert res2.status == "completed" and res2.n_iterations == 21
    assert res2.best_iteration == int(np.argmin(res2.train_loss))
    # the start is never vetoed
    res3 = refine(quad, None, p0, steps=3, learning_rate=0.05,
                  validate=lambda i, p: StepCheck(1.0, i == 0 or i < 2, "no"))  # fmt: skip
    assert res3.status == "vetoed" and res3.best_iteration == 1 and res3.n_iterations == 3


def test_forward_mode_with_aux_equals_reverse_mode():
    def f(p):
        y = jnp.sum(jnp.sin(p["a"]) * p["b"]) + jnp.exp(p["b"][0])
        return y, {"n": jnp.sum(p["a"] > 0.5).astype(jnp.int32)}

    p = {"a": jnp.asarray([0.3, 0.9, 1.4]), "b": jnp.asarray([0.5, -0.2, 2.0])}
    (v, aux), g = jax.jit(jax.value_and_grad(forward_mode(f, p, has_aux=True), has_aux=True))(p)
    (v_ref, aux_ref), g_ref = jax.value_and_grad(f, has_aux=True)(p)
    assert float(v) == pytest.approx(float(v_ref), rel=1e-14) and int(aux["n"]) == 2
    for k in p:
        np.testing.assert_allclose(g[k], g_ref[k], rtol=1e-12)
    # refine records the aux per iteration
    res = refine(lambda q: (quad(q), {"n": jnp.asarray(3)}), None,
                 {"lam": jnp.ones(2), "f0": jnp.asarray(1.0)}, steps=2, has_aux=True)  # fmt: skip
    assert res.aux == [{"n": 3}] * 3


@pytest.mark.parametrize("scaling", ["gain", "hessian", "spread"])
def test_pid_gain_map_equals_pid_start_weights(scaling):
    """The traced map (tuning.weights.pid_gain_weights) against the NumPy construction of the
    run builder (tuning.pid.pid_start_weights) on the arm (ZOH, through term exposed, N = 40 with
    the study's profile), at the start's gains and at gains 30 % off (rel. 1e-9); for "gain" its
    derivative dF0/dkp against central differences of pid_start_weights (rel. 1e-5)."""
    from npgmv_jax.plants.arm import arm_model, arm_nominal
    from npgmv_jax.transforms import expose_through_term
    from tuning.pid import PIDGains, frozen_matrices, pid_row_scale, pid_start_weights
    from tuning.weights import pid_gain_map, pid_gain_weights

    theta = arm_nominal()
    model = expose_through_term(arm_model(0.01, "zoh"), 1, theta)
    mats = frozen_matrices(model, theta)
    prof = [[1, 5], [4, 9]]
    kw = dict(Ts=0.01, beta=1, horizon=40, profile=prof)
    g0 = PIDGains(
        np.array([200.0, 100.0]), np.array([2.0, 1.0]), np.array([20.0, 10.0]), np.full(2, 0.02)
    )
    c0 = pid_row_scale(g0, plant=mats, scaling="gain", **kw) if scaling == "gain" else None
    gm = pid_gain_map(mats, g0.tf, scaling=scaling, c0=c0, **kw)
    f = jax.jit(lambda g: pid_gain_weights(gm, g, 1.5))
    for s in (1.0, 1.3, 0.7):
        g = g0._replace(kp=g0.kp * np.array([s, 1 / s]), kd=g0.kd * s)
        want = pid_start_weights(model, theta, g, scaling=scaling, **kw)
        Pc, Fc = f({"kp": g.kp, "ki": g.ki, "kd": g.kd})
        for a, b in zip((*Pc, *Fc), (*want.Pc, *want.Fc), strict=True):
            b = np.asarray(b) * (1.5 if b is want.Fc.F0 or b is want.Fc.Cf else 1.0)
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-9, atol=1e-9 * np.max(np.abs(b)))
    if scaling != "gain":
        return
    J = jax.jacfwd(lambda kp: pid_gain_weights(gm, {"kp": kp, "ki": g0.ki, "kd": g0.kd})[1].F0)(
        jnp.asarray(g0.kp)
    )
    for j in range(2):
        e = np.zeros(2)
        e[j] = 1e-4 * g0.kp[j]
        up = pid_start_weights(model, theta, g0._replace(kp=g0.kp + e), scaling="gain", **kw).Fc.F0
        dn = pid_start_weights(model, theta, g0._replace(kp=g0.kp - e), scaling="gain", **kw).Fc.F0
        fd = (np.asarray(up) - np.asarray(dn)) / (2 * e[j])
        np.testing.assert_allclose(
            np.asarray(J[:, :, j]), fd, rtol=1e-5, atol=1e-5 * np.max(np.abs(fd))
        )
