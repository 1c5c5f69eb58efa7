"""Robust objectives vs direct NumPy computation; CVaR gradient vs finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tuning.objectives import (
    DEFAULT_PENALTY,
    RolloutMetrics,
    cvar,
    mean,
    mean_plus_kstd,
    metrics_cost,
    robust_objective,
    rollout_metrics,
    worst_case,
)

TOL = dict(rtol=1e-12, atol=1e-12)

# 3 candidates x 5 samples, distinct values
COSTS = np.array(
    [
        [3.0, 1.0, 4.0, 1.5, 5.0],
        [2.0, 7.0, 1.0, 8.0, 2.5],
        [0.5, 0.25, 0.75, 0.125, 0.375],
    ]
)


def np_cvar_ru(c: np.ndarray, alpha: float) -> float:
    """Rockafellar–Uryasev: min_t t + E[(c - t)+] / (1 - alpha); optimum at a sample value."""
    if alpha == 1.0:
        return float(np.max(c))
    return float(min(t + np.mean(np.maximum(c - t, 0.0)) / (1 - alpha) for t in c))


def test_mean_std_worst_vs_numpy():
    np.testing.assert_allclose(mean(COSTS), COSTS.mean(-1), **TOL)
    np.testing.assert_allclose(
        mean_plus_kstd(COSTS, kappa=2.0), COSTS.mean(-1) + 2.0 * COSTS.std(-1), **TOL
    )
    np.testing.assert_allclose(worst_case(COSTS), COSTS.max(-1), **TOL)


@pytest.mark.parametrize("alpha", [0.0, 0.1, 0.2, 0.5, 0.6, 0.73, 0.8, 0.95, 0.999, 1.0])
def test_cvar_vs_rockafellar_uryasev(alpha):
    got = np.asarray(cvar(COSTS, alpha=alpha))
    want = [np_cvar_ru(c, alpha) for c in COSTS]
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


def test_cvar_edge_cases():
    # alpha = 0 -> mean; alpha = 1 -> max; alpha = 1 - j/S -> mean of the j largest
    np.testing.assert_allclose(cvar(COSTS, alpha=0.0), COSTS.mean(-1), **TOL)
    np.testing.assert_allclose(cvar(COSTS, alpha=1.0), COSTS.max(-1), **TOL)
    S = COSTS.shape[-1]
    srt = np.sort(COSTS, -1)
    for j in range(1, S + 1):
        np.testing.assert_allclose(
            cvar(COSTS, alpha=1 - j / S), srt[:, -j:].mean(-1), rtol=1e-10, atol=1e-12
        )
    # continuity at alpha -> 1 (within 1e-6 of the max for 1 - alpha = 1e-9)
    np.testing.assert_allclose(cvar(COSTS, alpha=1 - 1e-9), COSTS.max(-1), rtol=1e-6)
    # one sample: every objective is that sample
    one = np.array([[2.5]])
    for a in (0.0, 0.5, 1.0):
        np.testing.assert_allclose(cvar(one, alpha=a), [2.5], **TOL)
    # traced alpha (under jit) agrees with the static one, including alpha = 1
    f = jax.jit(lambda a: cvar(COSTS, alpha=a))
    for a in (0.0, 0.37, 1.0):
        np.testing.assert_allclose(f(jnp.asarray(a)), cvar(COSTS, alpha=a), **TOL)


def test_diverged_penalty_and_count():
    div = np.zeros_like(COSTS, dtype=bool)
    div[0, 1] = True
    div[1, [0, 3]] = True
    costs = COSTS.copy()
    costs[2, 4] = np.nan  # non-finite cost counts as diverged
    P = 100.0
    pen = np.where(div | ~np.isfinite(costs), P, costs)
    for kind, opts, ref in [
        ("mean", {}, pen.mean(-1)),
        ("mean_plus_kstd", {"kappa": 0.5}, pen.mean(-1) + 0.5 * pen.std(-1)),
        ("cvar", {"alpha": 0.7}, [np_cvar_ru(c, 0.7) for c in pen]),
        ("worst_case", {}, pen.max(-1)),
    ]:
        ov = robust_objective(costs, div, kind, penalty=P, **opts)
        np.testing.assert_allclose(ov.value, ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(ov.n_diverged, [1, 2, 1])
        np.testing.assert_allclose(ov.frac_diverged, [0.2, 0.4, 0.2], **TOL)
    # no mask given: only the NaN is penalised, with the default penalty
    ov = robust_objective(costs, None, "worst_case")
    np.testing.assert_allclose(ov.value, [5.0, 8.0, DEFAULT_PENALTY], **TOL)
    np.testing.assert_array_equal(ov.n_diverged, [0, 0, 1])


def test_validation_messages():
    with pytest.raises(ValueError, match=r"objective\.alpha: expected float in \[0, 1\], got 1.5"):
        cvar(COSTS, alpha=1.5)
    with pytest.raises(ValueError, match=r"objective\.kind: expected one of"):
        robust_objective(COSTS, None, "median")
    with pytest.raises(ValueError, match=r"objective\.alpha: not an option of kind 'mean'"):
        robust_objective(COSTS, None, "mean", alpha=0.5)
    with pytest.raises(ValueError, match=r"objective\.penalty: expected a finite float"):
        robust_objective(COSTS, None, "mean", penalty=float("inf"))
    with pytest.raises(ValueError, match=r"objective\.diverged: expected a bool mask"):
        mean(COSTS, np.zeros(COSTS.shape))


def _fd_grad(f, x, h=1e-6):
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = h
        g[idx] = (f(x + e) - f(x - e)) / (2 * h)
    return g


@pytest.mark.parametrize("alpha", [0.0, 0.3, 0.5, 0.9])
def test_cvar_gradient_vs_finite_differences(alpha):
    # away from ties (distinct costs, boundary between samples), CVaR is locally linear
    c = COSTS[1]
    div = np.array([False, True, False, False, False])
    f = lambda x: float(cvar(x, div, alpha=alpha, penalty=50.0))
    g = np.asarray(jax.grad(lambda x: cvar(x, div, alpha=alpha, penalty=50.0))(jnp.asarray(c)))
    np.testing.assert_allclose(g, _fd_grad(f, c), rtol=1e-7, atol=1e-8)
    assert g[1] == 0.0  # the penalised sample has no gradient


def test_grads_of_other_objectives_vs_finite_differences():
    c = COSTS[0]
    for fn in (
        lambda x: mean(x),
        lambda x: mean_plus_kstd(x, kappa=1.5),
        lambda x: worst_case(x),
    ):
        g = np.asarray(jax.grad(fn)(jnp.asarray(c)))
        fd = _fd_grad(lambda x, fn=fn: float(fn(x)), c)
        np.testing.assert_allclose(g, fd, rtol=1e-7, atol=1e-8)
    # std at zero spread: finite (sub)gradient, no NaN
    g = jax.grad(lambda x: mean_plus_kstd(x, kappa=1.0))(jnp.ones(4))
    np.testing.assert_allclose(g, np.full(4, 0.25), **TOL)
    # NaN in a penalised sample does not leak into the gradient
    x = jnp.array([1.0, jnp.nan, 2.0])
    g = jax.grad(lambda x: mean(x, penalty=10.0))(x)
    np.testing.assert_allclose(g, [1 / 3, 0.0, 1 / 3], **TOL)


def test_rollout_metrics_vs_numpy():
    rng = np.random.default_rng(0)
    T, r, m = 7, 2, 3
    y, ref, u = rng.normal(size=(T, r)), rng.normal(size=(T, r)), rng.normal(size=(T, m))
    u_prev = rng.normal(size=m)
    met = jax.jit(rollout_metrics)(y, ref, u)
    np.testing.assert_allclose(met.rms_error, np.sqrt(np.mean((ref - y) ** 2, 0)), **TOL)
    np.testing.assert_allclose(met.u_std, u.std(0), **TOL)
    np.testing.assert_allclose(met.max_rate, np.abs(np.diff(u, axis=0)).max(0), **TOL)
    met_p = jax.jit(rollout_metrics)(y, ref, u, u_prev=u_prev)
    du = np.diff(np.vstack([u_prev, u]), axis=0)
    np.testing.assert_allclose(met_p.max_rate, np.abs(du).max(0), **TOL)
    # leading batch axes = vmap
    yb, rb, ub = (np.stack([a, 2 * a]) for a in (y, ref, u))
    mb = jax.jit(rollout_metrics)(yb, rb, ub)
    mv = jax.jit(jax.vmap(rollout_metrics))(yb, rb, ub)
    for a, b in zip(mb, mv, strict=True):
        np.testing.assert_allclose(a, b, **TOL)
    # weighted cost
    w_e, w_s, w_d = np.array([1.0, 2.0]), 0.5, np.array([0.1, 0.2, 0.3])
    cost = metrics_cost(met, rms_error=w_e, u_std=w_s, max_rate=w_d)
    want = (w_e * met.rms_error).sum() + (w_s * met.u_std).sum() + (w_d * met.max_rate).sum()
    np.testing.assert_allclose(cost, want, **TOL)
    # zero error: finite gradient (safe sqrt)
    g = jax.jit(jax.grad(lambda yy: metrics_cost(rollout_metrics(yy, ref, u))))(jnp.asarray(ref))
    assert np.all(np.isfinite(np.asarray(g)))
    assert isinstance(met, RolloutMetrics)
    with pytest.raises(ValueError, match=r"metrics_cost\.u_std: expected a finite weight >= 0"):
        metrics_cost(met, u_std=-1.0)
    with pytest.raises(ValueError, match=r"rollout_metrics\.u: expected shape"):
        rollout_metrics(y, ref, u[:-1])


def test_float32_preserved():
    c = jnp.asarray(COSTS, dtype=jnp.float32)
    for kind, opts in [
        ("mean", {}),
        ("mean_plus_kstd", {}),
        ("cvar", {"alpha": 0.5}),
        ("worst_case", {}),
    ]:
        assert robust_objective(c, None, kind, **opts).value.dtype == jnp.float32
