"""Gradient refinement: lowers quadratic / Rosenbrock losses, gradients vs finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from tuning.refine import log_scaled, make_schedule, refine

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
