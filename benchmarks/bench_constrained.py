"""Batched constrained NPGMV control-step throughput beside the unconstrained step (robot arm).

The two controllers are the study's ``npgmv`` and ``npgmv_constrained`` from
``configs/robot_arm_smooth.yaml`` (the earlier study: N = 40, profile ``[[1, 5], [4, 9]]`` = 14
moves, torque rate limit ±15 N m per sample in the constrained one's QP), built by
``experiments.build.build_study``,
float64. They differ only in the limits, so the unconstrained step is the constrained step minus
the QP.

Inputs: controller states, observations and reference windows recorded along nominal closed
loops of the study's scenario (the constrained controller, actuator rate limit at the plant
input, the controller told the limited torque; ``SEEDS`` noise seeds of the full
``scenario.duration``, driven from Python by the compiled unbatched step). The recorded pool
therefore holds the realistic share of samples where the rate limit binds, which is reported
(``qp_iterations > 0``: the special-form solution broke a rate row of the plan and the QP was
solved). Batches are drawn from the pool by a fixed permutation.

Timed, side by side in one run (each repeat times every case once, in turn, a short case called
back to back for about 20 ms; median over repeats):

- ``jax.jit(jax.vmap(ctrl.step))`` over B different (state, observation, reference window)
  triples for B = 1, 64, 1024, both controllers, the shared params unbatched. Batch 1 is a state
  where the rate limit binds. Under ``vmap`` the ``lax.cond`` that skips the QP when the
  special-form solution is feasible becomes a select of both branches, and the QP's
  ``lax.while_loop`` runs until the slowest lane has converged: every lane pays for the QP.
- the constrained step with the QP only on the lanes that need it (``qp_options`` ``compact``,
  the controller's default ``COMPACT`` = ``npgmv_jax.control.options.DEFAULT_COMPACT``;
  ``qp.solve_qp_lanes``: the lanes whose special-form solution breaks a row are gathered into a
  sub-batch of ``ceil(COMPACT * B)`` lanes, more passes if more need it, the last one in
  ``ceil(3/4 ceil(COMPACT * B))`` lanes when the lanes left fit), for the plan's
  ``compact_batches`` (quick: 64 only), checked against the constrained step with the QP on
  every lane (``compact=None``: the "constrained" column) to ``COMPACT_RTOL``. The share of
  lanes that need the QP is reported per batch.
- the multiplier warm start (``qp_options`` ``warm_multipliers``): the recorded closed loops
  are driven again by the unbatched step with the shifted multipliers carried in the state;
  the total QP iterations and the largest control difference against the moves-only warm start
  are reported (``warm_multipliers``).
- (both constrained cases) the rate rows of this incremental plan are simple bounds on the moves
  (``G = I``, a NumPy constant from ``constraint_rows``), so the QP takes its box path
  (``qp.bounds_rows``: no products with ``G``, Newton matrix ``H`` + a diagonal).
- ``jax.jit(ctrl.step)`` without ``vmap`` on one state (latency): the constrained step on a
  state where the limit binds and on one where it does not (there the ``lax.cond`` skips the QP),
  and the unconstrained step.

Checks on every timed batch (raise ``RuntimeError``): where the QP was not needed the
constrained control equals the unconstrained one to 1e-10 N m; the QP ran wherever the
unconstrained first move breaks the rate limit; every QP status is 0 (solved); the hard-row
violation is at most 1e-8 and the applied rate at most the limit + 1e-8.

Quick mode (``npgmv bench --quick``) takes fewer repeats, one recorded loop (800 problems) and
no multiplier warm-start loops (reported by the full plan only); the run is compile-bound (5-7
compiles of the N = 40 step, about 8 s each on two CPU cores).

Outputs in ``out`` (default ``bench_out/``): ``bench_constrained.json`` and
``bench_constrained.md`` (printed).

    python -m benchmarks.bench_constrained [--out DIR] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.bench_constrained_report import render_markdown  # noqa: F401 (re-exported)

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "robot_arm_smooth.yaml"
NAMES = ("npgmv_constrained", "npgmv")  # constrained first
BATCHES = (1, 64, 1024)
SEEDS = 2  # noise seeds of the recorded closed loops (pool = SEEDS x steps states)
FULL = dict(
    repeats=15, latency_calls=200, compact_batches=(64, 1024), seeds=SEEDS, warm_multipliers=True
)
# quick: batches 1 and 64 only (the compaction and the cost ratio at 64: four compiles fewer)
# (and one recorded loop, no multiplier warm-start loops: a compile and two loops fewer)
QUICK = dict(
    repeats=5,
    latency_calls=50,
    compact_batches=(64,),
    batches=(1, 64),
    seeds=1,
    warm_multipliers=False,
)
EQ_TOL = 1e-10  # constrained == unconstrained where no limit is active [N m]
COMPACT = 0.25  # QP capacity as a fraction of the batch (the compacted case)
# compacted vs uncompacted constrained step: the QP objective ||M V + b|| to COMPACT_RTOL
# relative. Not the controls to 1e-8: a lane that falls back to the interior-point method
# (qp_box) stops at the study's tolerance (1e-8), which on these N = 40 problems (cond(M'M) ~ 4e13)
# fixes the controls only to ~1e-3 .. 1 N m, at a point that depends on the rounding of the batch
# it runs in. The active-set lanes agree to rounding (0.0 N m measured; 7.7e-3 N m when every lane
# took the interior-point method); reported as compact_max_abs_u_diff.
COMPACT_RTOL = 1e-3
VIOL_TOL = 1e-8  # hard-row violation accepted at a QP solution [N m]


def with_qp(ctrl, **changes):
    """``ctrl`` with its static QP options changed (``qp_compact``, ``qp_warm_multipliers``, ...):
    the same controller bound to a copy of its spec (its params still fit)."""
    import dataclasses

    from npgmv_jax.control.factory import _bind

    spec = dataclasses.replace(ctrl.spec, **changes)
    make_params, init, step, correct_applied = _bind(spec)
    return dataclasses.replace(
        ctrl, spec=spec, make_params=make_params, init=init, step=step,
        correct_applied=correct_applied,
    )  # fmt: skip


def _compile(fn, *args):
    """``(compiled, seconds)``: trace, lower and compile ``jax.jit(fn)`` for ``args``."""
    t = time.perf_counter()
    comp = jax.jit(fn).lower(*args).compile()
    return comp, time.perf_counter() - t


def _compile_all(items) -> list[tuple]:
    """``[(compiled, seconds)]`` of ``[(fn, args)]`` (:func:`_compile` of each)."""
    return [_compile(fn, *args) for fn, args in items]


def setup(config_path=CONFIG):
    """Both controllers, their params, the scenario and the reference (float64)."""
    from experiments.build import build_study
    from experiments.config import load_config

    config = load_config(config_path)
    if config.precision != "float64":
        raise ValueError(f"precision: expected float64 in {config_path}, got {config.precision!r}")
    study = build_study(config, keys=list(NAMES))
    theta = study.theta_nom
    built = {name: (study.controllers[name].ctrl, study.controllers[name].params) for name in NAMES}
    c_con = built["npgmv_constrained"][0]
    if c_con.constraints is None:
        raise ValueError("controllers.npgmv_constrained: expected finite limits, got none")
    if built["npgmv"][0].constraints is not None:
        raise ValueError("controllers.npgmv: expected no limits, got some")
    steps = study.steps
    ref = jnp.asarray(study.reference, jnp.float64)
    return config, theta, built, ref, steps


def record_states(config, theta, ctrl, params, ref, steps, step_c, seeds=SEEDS):
    """Controller inputs along nominal closed loops of the study's scenario (``seeds`` noise
    seeds), driven from Python with the compiled unbatched step ``step_c`` (the one timed for
    latency: no extra compile of a ``lax.scan`` rollout).

    Returns ``((states, observations, windows), qp_iterations, seconds)``, leading axis
    ``seeds * steps`` (the inputs of each step, before it ran).
    """
    from experiments.build import sim_params_for
    from experiments.config import plant_of
    from npgmv_jax.control import preview_window
    from npgmv_jax.plants.arm import arm_plant
    from npgmv_jax.simulate import plant_step

    scn = config.scenario
    plant = arm_plant()
    sim = sim_params_for(plant_of(config), scn, theta, limited=True)
    inform = scn.actuator.inform_controller
    Lp, m, D = ctrl.preview_length, plant.m, scn.io_delay
    dt = sim.x_init.dtype

    def observe(x, t, k_v):
        zm = plant.output(x, sim.theta) + sim.v_std * jax.random.normal(
            jax.random.fold_in(k_v, t), (plant.ny,), dt
        )
        return zm, preview_window(ref, t, Lp)

    @jax.jit
    def advance(c, u_cmd, cs, t, key):
        """Actuator limits, anti-windup, io delay, RK4 plant, disturbance; next inputs."""
        k_w, k_v, _ = jax.random.split(key, 3)
        u = jnp.clip(u_cmd, c["u"] - sim.du_max, c["u"] + sim.du_max)
        u = jnp.clip(u, sim.u_min, sim.u_max)
        if inform:
            cs = ctrl.correct_applied(params, cs, u)
        if D:
            u_plant, dbuf = c["dbuf"][0], jnp.concatenate([c["dbuf"][1:], u[None]])
        else:
            u_plant, dbuf = u, c["dbuf"]
        x = plant_step(
            plant, sim.theta, c["x"], u_plant, c["w"] + sim.w_const, scn.Ts, scn.substeps
        )
        a = sim.w_pole
        w = a * c["w"] + jnp.sqrt(1 - a**2) * sim.w_std * jax.random.normal(
            jax.random.fold_in(k_w, t), (plant.nw,), dt
        )
        return dict(x=x, w=w, u=u, dbuf=dbuf), cs, observe(x, t + 1, k_v)

    t0 = time.perf_counter()
    rec, its = [], []
    for key in jax.random.split(jax.random.PRNGKey(config.seed), seeds):
        _, k_v, k_0 = jax.random.split(key, 3)
        c = dict(
            x=sim.x_init,
            w=sim.w_std * jax.random.normal(k_0, (plant.nw,), dt),
            u=jnp.zeros(m, dt),
            dbuf=jnp.zeros((D, m), dt),
        )
        cs = ctrl.init(params)
        zm, rp = jax.jit(observe)(sim.x_init, 0, k_v)
        for t in range(steps):
            rec.append(jax.device_get((cs, zm, rp)))
            u_cmd, cs, d = step_c(params, cs, zm, rp)
            its.append(d.qp_iterations)
            c, cs, (zm, rp) = advance(c, u_cmd, cs, t, key)
        x_end = np.asarray(c["x"])
        if not np.all(np.isfinite(x_end)) or np.max(np.abs(x_end[:2])) > 3:
            raise RuntimeError(f"the recorded closed loop diverged: final state {x_end}")
    pool = jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack(a)), *rec)
    return pool, np.asarray(jax.device_get(its)), time.perf_counter() - t0


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda a: a[np.asarray(idx)], tree)


def _timed_side_by_side(cases: dict, repeats: int, min_s: float = 0.02) -> dict:
    """Median / min wall seconds per call of each compiled ``(fn, args)``. Every repeat runs all
    cases in turn; a case whose call is shorter than ``min_s`` is called back to back enough
    times to last about ``min_s`` per repeat (the mean per call is recorded)."""
    inner = {}
    for k, (fn, args) in cases.items():
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        inner[k] = max(1, int(min_s / max(time.perf_counter() - t, 1e-6)))
    times = {k: [] for k in cases}
    for _ in range(repeats):
        for k, (fn, args) in cases.items():
            t = time.perf_counter()
            for _ in range(inner[k]):
                out = fn(*args)
            jax.block_until_ready(out)
            times[k].append((time.perf_counter() - t) / inner[k])
    return {k: (float(np.median(v)), float(np.min(v))) for k, v in times.items()}


def _problem_stats(u_con, u_unc, diag, u_prev, du_max) -> dict:
    """Share of problems needing the QP, iterations, statuses and the equality checks."""
    its = np.asarray(diag.qp_iterations)
    status = np.asarray(diag.qp_status)
    viol = np.asarray(diag.max_violation)
    u_con, u_unc, u_prev = (np.asarray(a) for a in (u_con, u_unc, u_prev))
    active = its > 0
    unc_breaks = np.any(np.abs(u_unc - u_prev) > du_max + VIOL_TOL, axis=-1)
    inactive_diff = float(np.max(np.abs(u_con - u_unc)[~active])) if np.any(~active) else 0.0
    a_its = its[active]
    vals, counts = np.unique(status, return_counts=True)
    return {
        "problems": int(its.size),
        "qp_needed": int(active.sum()),
        "qp_needed_share": float(active.mean()),
        "unconstrained_first_move_breaks_limit": int(unc_breaks.sum()),
        # the QP must run wherever the unconstrained first move breaks the limit (it may also
        # run where only a later move of the plan does)
        "qp_needed_where_first_move_breaks": bool(np.all(active[unc_breaks])),
        "qp_iterations_mean_active": float(a_its.mean()) if a_its.size else 0.0,
        "qp_iterations_max": int(its.max()) if its.size else 0,
        "qp_status_counts": {str(int(v)): int(c) for v, c in zip(vals, counts, strict=True)},
        "max_hard_violation": float(viol.max()),
        "max_abs_u_diff_inactive": inactive_diff,
        "max_abs_u_diff_active": (
            float(np.max(np.abs(u_con - u_unc)[active])) if np.any(active) else 0.0
        ),
        "max_rate_constrained": float(np.max(np.abs(u_con - u_prev))),
    }


def _check(stats: dict, where: str, du_max: float):
    errs = []
    if stats["max_abs_u_diff_inactive"] > EQ_TOL:
        errs.append(
            f"constrained != unconstrained where no limit is active: max |du| "
            f"{stats['max_abs_u_diff_inactive']:.2e} > {EQ_TOL}"
        )
    if not stats["qp_needed_where_first_move_breaks"]:
        errs.append("the QP was skipped on a problem whose unconstrained move breaks the limit")
    if set(stats["qp_status_counts"]) - {"0"}:
        errs.append(f"QP statuses other than 0 (solved): {stats['qp_status_counts']}")
    if stats["max_hard_violation"] > VIOL_TOL:
        errs.append(f"hard-row violation {stats['max_hard_violation']:.2e} > {VIOL_TOL}")
    if stats["max_rate_constrained"] > du_max + VIOL_TOL:
        errs.append(f"constrained torque rate {stats['max_rate_constrained']:.6f} > {du_max}")
    if errs:
        raise RuntimeError(f"bench_constrained ({where}): " + "; ".join(errs))


def run(quick: bool = False, batches=BATCHES, config_path=CONFIG, progress=None) -> dict:
    """Measure; returns the results dictionary (see the module docstring)."""
    jax.config.update("jax_enable_x64", True)
    plan = QUICK if quick else FULL
    if batches is BATCHES:
        batches = plan.get("batches", BATCHES)
    note = progress or (lambda s: None)
    t_start = time.perf_counter()
    config, theta, built, ref, steps = setup(config_path)
    from benchmarks.numpy_ref import limit_blas_threads

    limit_blas_threads(1)  # as in ``npgmv bench`` (jaxlib's CPU LAPACK kernels use SciPy's)
    (c_con, p_con), (c_unc, p_unc) = built["npgmv_constrained"], built["npgmv"]
    # the same dense solver in both (solver "auto" gives the unconstrained N = 40 step the O(N)
    # Riccati recursion, bench_riccati measures that): the ratio is the cost of the QP alone
    c_unc = with_qp(c_unc, solver=c_con.solver)
    du_max = float(np.max(np.asarray(c_con.constraints.du_max)))
    # the unbatched steps first: the constrained one also drives the recorded closed loops
    unbatched = {}
    init_args = (c_con.init(p_con), jnp.zeros(2), ref[: c_con.preview_length])
    note("compile unbatched steps")
    pairs = (("constrained", c_con, p_con), ("unconstrained", c_unc, p_unc))
    for (key, _, _), compiled in zip(
        pairs,
        _compile_all([(ctrl.step, (params, *init_args)) for _, ctrl, params in pairs]),
        strict=True,
    ):
        unbatched[key] = compiled
    note("record states")
    seeds = plan.get("seeds", SEEDS)
    pool, pool_its, rec_s = record_states(
        config, theta, c_con, p_con, ref, steps, unbatched["constrained"][0], seeds
    )
    warm_y = None
    if plan.get("warm_multipliers", True):
        # the same loops with the multiplier warm start (the moves-only loops are the reference)
        note("record states, warm multipliers")
        c_wy = with_qp(c_con, qp_warm_multipliers=True)
        step_wy, _ = _compile(c_wy.step, p_con, c_wy.init(p_con), *init_args[1:])
        pool_wy, its_wy, _ = record_states(config, theta, c_wy, p_con, ref, steps, step_wy, seeds)
        warm_y = {
            "qp_iterations_total_moves_only": int(pool_its.sum()),
            "qp_iterations_total_warm_multipliers": int(its_wy.sum()),
            "qp_steps_moves_only": int((pool_its > 0).sum()),
            "qp_steps_warm_multipliers": int((its_wy > 0).sum()),
            "max_abs_u_prev_diff": float(
                np.max(np.abs(np.asarray(pool_wy[0].u_prev) - np.asarray(pool[0].u_prev)))
            ),
        }
    P = int(pool_its.shape[0])
    active = pool_its > 0  # the QP was needed (recorded along the loops)
    if not active.any() or active.all():
        raise RuntimeError(
            f"pool: expected both active and inactive problems, got "
            f"{int(active.sum())} of {P} active"
        )
    rng = np.random.default_rng(0)
    perm = rng.permutation(P)
    i_active = int(perm[np.argmax(active[perm])])
    i_inactive = int(perm[np.argmax(~active[perm])])
    pool_stats = {
        "qp_needed": int(active.sum()),
        "qp_needed_share": float(active.mean()),
        "qp_iterations_mean_active": float(pool_its[active].mean()),
        "qp_iterations_max": int(pool_its.max()),
    }

    def vstep(step):
        return jax.vmap(step, in_axes=(None, 0, 0, 0))

    step_every_lane = with_qp(c_con, qp_compact=None).step
    step_compact = with_qp(c_con, qp_compact=COMPACT).step

    rows, cases, meta = [], {}, {}
    for B in batches:
        if B > P:
            raise ValueError(f"batches: expected <= pool size {P}, got {B}")
        idx = [i_active] if B == 1 else perm[:B]
        args = _take(pool, idx)
        todo = [
            ("constrained", step_every_lane, p_con),
            ("unconstrained", c_unc.step, p_unc),
        ]
        if B in plan["compact_batches"]:
            todo.append(("constrained_compact", step_compact, p_con))
        note(f"compile B={B} " + ", ".join(t[0] for t in todo))
        compiled = _compile_all([(vstep(step), (params, *args)) for _, step, params in todo])
        for (name, _, params), (comp, t_c) in zip(todo, compiled, strict=True):
            out = jax.block_until_ready(comp(params, *args))
            cases[(B, name)] = (comp, (params, *args))
            meta[(B, name)] = (t_c, out)
        (uc, _, dc), (uu, _, _) = meta[(B, "constrained")][1], meta[(B, "unconstrained")][1]
        st = _problem_stats(uc, uu, dc, args[0].u_prev, du_max)
        _check(st, f"batch {B}", du_max)
        names = ["constrained", "unconstrained"]
        compact_diff = res_diff = None
        if B in plan["compact_batches"]:
            out = meta[(B, "constrained_compact")][1]
            names.append("constrained_compact")
            compact_diff = float(np.max(np.abs(np.asarray(out[0]) - np.asarray(uc))))
            r0, r1 = np.asarray(dc.residual), np.asarray(out[2].residual)
            res_diff = float(np.max(np.abs(r1 - r0) / (1.0 + np.abs(r0))))
            _check(
                _problem_stats(out[0], uu, out[2], args[0].u_prev, du_max),
                f"batch {B}, compacted",
                du_max,
            )
            if not res_diff <= COMPACT_RTOL:
                raise RuntimeError(
                    f"bench_constrained (batch {B}): compacted QP != uncompacted: objective "
                    f"residual {res_diff:.2e} relative > {COMPACT_RTOL}"
                )
        rows.append(
            {
                "batch": B,
                "vmapped": True,
                "problems": st,
                "compile_s": {n: meta[(B, n)][0] for n in names},
                "compact_capacity": COMPACT if "constrained_compact" in names else None,
                "compact_max_abs_u_diff": compact_diff,
                "compact_max_rel_residual_diff": res_diff if compact_diff is not None else None,
            }
        )

    # unbatched latency: constrained on an active / an inactive state, unconstrained
    lat_cases = {}
    for label, key, params, i in (
        ("constrained, limit active", "constrained", p_con, i_active),
        ("constrained, no limit active", "constrained", p_con, i_inactive),
        ("unconstrained", "unconstrained", p_unc, i_active),
    ):
        args = _take(pool, i)
        comp, t_c = unbatched[key]
        _, _, d = jax.block_until_ready(comp(params, *args))
        lat_cases[label] = (comp, (params, *args), t_c, int(d.qp_iterations), int(d.qp_status))

    note("time")
    timed = _timed_side_by_side(cases, plan["repeats"])
    for r in rows:
        B = r["batch"]
        for n in r["compile_s"]:
            med, best = timed[(B, n)]
            r[n] = {
                "median_s": med,
                "min_s": best,
                "steps_per_s": B / med,
                "steps_per_s_best": B / best,
            }
        r["ratio_unconstrained_over_constrained"] = (
            r["unconstrained"]["steps_per_s"] / r["constrained"]["steps_per_s"]
        )
        if "constrained_compact" in r:  # cost of a constrained step / an unconstrained one
            r["cost_ratio_compact"] = (
                r["unconstrained"]["steps_per_s"] / r["constrained_compact"]["steps_per_s"]
            )
            r["cost_ratio_compact_best"] = (
                r["constrained_compact"]["min_s"] / r["unconstrained"]["min_s"]
            )
    lat_timed = _timed_side_by_side(
        {k: v[:2] for k, v in lat_cases.items()}, plan["latency_calls"], min_s=0.0
    )
    latency = [
        {
            "case": k,
            "median_us": lat_timed[k][0] * 1e6,
            "min_us": lat_timed[k][1] * 1e6,
            "compile_s": v[2],
            "qp_iterations": v[3],
            "qp_status": v[4],
        }
        for k, v in lat_cases.items()
    ]
    return {
        "quick": bool(quick),
        "plan": dict(plan),
        "config": str(config_path),
        "controllers": {
            "horizon": c_con.horizon,
            "delay": c_con.delay,
            "profile": [list(p) for p in c_con.profile],
            "moves": int(c_con.nv),
            "inputs": int(c_con.model.m),
            "rate_limit": du_max,
            "qp_options": dict(config.controllers["npgmv_constrained"].qp),
        },
        "dtype": "float64",
        "compact": COMPACT,
        **({"warm_multipliers": warm_y} if warm_y is not None else {}),
        "pool": {"seeds": seeds, "steps": steps, "size": P, "record_s": rec_s, **pool_stats},
        "batched": rows,
        "unbatched": latency,
        "machine": {
            "platform": platform.platform(),
            "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()],
            "cpu_count": os.cpu_count(),
            "jax": jax.__version__,
            "loadavg": list(os.getloadavg()),
        },
        "total_s": time.perf_counter() - t_start,
    }


def main(out=None, quick: bool = False, echo: bool = True) -> dict:
    """Run the benchmark; write ``bench_constrained.json`` and ``bench_constrained.md``."""
    out = Path(out or "bench_out")
    out.mkdir(parents=True, exist_ok=True)
    res = run(quick=quick)
    md = render_markdown(res)
    (out / "bench_constrained.json").write_text(json.dumps(res, indent=2, default=float))
    (out / "bench_constrained.md").write_text(md)
    if echo:
        print(md)
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="output folder (default bench_out/)")
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    a = ap.parse_args()
    main(a.out, a.quick)
