"""``npgmv bench``'s profile section: the step's components timed one by one (µs per sample,
wall and CPU, share of the step)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.latency import _STATES
from benchmarks.scenario import Scenario, jax_setup, perturbed_thetas
from benchmarks.timing import _compile, _timed
from npgmv_jax.simulate import plant_step


def profile_section(plan, bar) -> list[dict]:
    """Per-component cost of one control step under vmap (float64, N = ``plan["profile_N"]``,
    default 30), microseconds per
    sample (wall and CPU), from separately jitted pieces fed with realistic inputs."""
    from jax.scipy.linalg import cho_factor, cho_solve

    from npgmv_jax.control import _markov_toeplitz
    from npgmv_jax.predictor import Signals, eval_aug, predict_horizon, sizes_of

    B, N = plan["profile_batch"], plan.get("profile_N", 30)
    sc = Scenario(N=N, steps=40)
    loop, ctrl, cparams, sim, ref = jax_setup(sc, jnp.float64)
    model = ctrl.model
    sz = sizes_of(model, cparams, 1)
    # realistic states: the end of the latency section's closed-loop run (same N, float64),
    # perturbed per sample
    cs_end, x_end = _STATES.get((N, "float64"), (ctrl.init(cparams), sim.x_init))
    rng = np.random.default_rng(5)
    thetas = perturbed_thetas(B, seed=5)
    X = jnp.asarray(np.asarray(x_end) + 0.05 * rng.standard_normal((B, 4)))  # (B, 4)
    csB = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (B,) + a.shape), cs_end)
    xa = csB.est.xhat.at[:, :4].set(X)  # (B, n)
    csB = csB._replace(est=csB.est._replace(xhat=xa))
    plan_du = csB.du0_plan
    n_eval = N + 1 + sc.k + 1
    xs_eval = xa[:, None, :] + jnp.asarray(0.05 * rng.standard_normal((B, n_eval, sz.n)))
    rp = ref[: sc.L]
    sig = Signals(
        rp[sc.k :],
        jnp.zeros((N + 1, 0)),
        jnp.zeros((N + 1, 2)),
        jnp.zeros((N + 1, 2)),
        jnp.zeros((N + 1, 4)),
    )

    def p_of(th):
        return cparams._replace(theta=th)

    pieces = {}
    pieces["full control step"] = (
        lambda th, cs, x: jax.vmap(lambda th, cs, x: ctrl.step(p_of(th), cs, x[:2], rp)[0])(
            th, cs, x
        ),
        (thetas, csB, X),
    )
    pieces[f"model evaluations (structured ZOH), {n_eval} per step"] = (
        lambda th, xs: jax.vmap(
            lambda th, xs: jax.vmap(
                lambda x: eval_aug(model, p_of(th), sz, 1, x, jnp.zeros(2), jnp.zeros(0)).A
            )(xs)
        )(th, xs),
        (thetas, xs_eval),
    )
    pieces["horizon prediction (Dt, Y_P; incl. N+1 model evals)"] = (
        lambda th, x, pl: jax.vmap(
            lambda th, x, pl: predict_horizon(model, p_of(th), sz, 1, x, pl, sig).YP
        )(th, x, pl),
        (thetas, xa, plan_du),
    )
    pred = jax.jit(jax.vmap(lambda th, x, pl: predict_horizon(model, p_of(th), sz, 1, x, pl, sig)))(
        thetas, xa, plan_du
    )
    TF = _markov_toeplitz(cparams.Fc, N + 1, 2)
    lam2 = cparams.lam.reshape(-1) ** 2

    def normal_eq(YP, Dt):  # as the engine builds them for T_u = I (no T_u products)
        return YP.T @ YP + TF + jnp.diag(lam2), YP.T @ Dt.reshape(-1)

    pieces["normal equations as built (Gram + TF + Λ², T_u = I)"] = (
        lambda YP, Dt: jax.vmap(normal_eq)(YP, Dt),
        (pred.YP, pred.Dt),
    )
    pieces["normal equations, Gram only"] = (
        lambda YP, Dt: jax.vmap(lambda Y, d: (Y.T @ Y, Y.T @ d.reshape(-1)))(YP, Dt),
        (pred.YP, pred.Dt),
    )
    Mb = jax.jit(jax.vmap(normal_eq))(pred.YP, pred.Dt)
    pieces["LU solve (jnp.linalg.solve; solver='special')"] = (
        lambda M, b: jax.vmap(jnp.linalg.solve)(M, b),
        Mb,
    )
    pieces["Cholesky solve (same matrix; solver='cholesky', used here)"] = (
        lambda M, b: jax.vmap(lambda M, b: cho_solve(cho_factor(M), b))(M, b),
        Mb,
    )

    from npgmv_jax import estimator as est_mod

    def kalman(th, cs, x):
        def one(th, cs, x):
            aug = eval_aug(model, p_of(th), sz, 1, cs.est.xhat, jnp.zeros(2), jnp.zeros(0))
            x_tt, P_tt, _ = est_mod.correct(
                "kalman", aug, cs.est, x[:2], jnp.zeros(2), jnp.zeros(2), cparams.Rf, sz.n0 + sz.nd
            )
            return est_mod.time_update(aug, x_tt, P_tt, jnp.zeros(2), jnp.zeros(sz.n))

        return jax.vmap(one)(th, cs, x)

    pieces["Kalman correct + time update (incl. 1 model eval)"] = (kalman, (thetas, csB, X))
    pieces["RK4 true plant (2 substeps)"] = (
        lambda th, x: jax.vmap(
            lambda th, x: plant_step(
                loop.plant, th, x, jnp.ones(2), jnp.zeros(2), sc.Ts, sc.substeps
            )
        )(th, x),
        (thetas, X),
    )
    rows = []
    for name, (fn, args) in pieces.items():
        comp, _, t_comp = _compile(fn, *args)
        jax.block_until_ready(comp(*args))
        wall, cpu, _ = _timed(comp, *args, repeats=3)
        rows.append(
            {
                "component": name,
                "N": N,
                "batch": B,
                "us_per_sample": wall / B * 1e6,
                "us_per_sample_cpu": cpu / B * 1e6,
                "compile_s": t_comp,
            }
        )
        bar.update(1)
    full = rows[0]["us_per_sample_cpu"]
    for r in rows:
        r["share_of_step_cpu"] = r["us_per_sample_cpu"] / full
    return rows
