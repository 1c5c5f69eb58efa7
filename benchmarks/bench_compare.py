"""``npgmv bench``'s comparison section: the same closed loop by (a) NumPy
(``benchmarks/numpy_ref.py``, and the NumPy a user writes first), (b) the jitted step from a
Python loop and (c) the ``lax.scan`` rollout, outputs checked equal before timing."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import numpy_ref as nr
from benchmarks.scenario import X_INIT, Scenario, jax_setup, theta_np
from benchmarks.timing import _timed, rollout_compiled
from npgmv_jax.closed_loop import ClosedLoop
from npgmv_jax.control import preview_window
from npgmv_jax.simulate import plant_step


def _loop_step_fn(loop: ClosedLoop):
    """One closed-loop sample-step (controller + limits + RK4 plant + noise) as one function,
    the body of ``ClosedLoop.rollout`` without the metrics: ``(c, t) -> c``."""
    plant, ctrl = loop.plant, loop.controller

    def step(cparams, sim, ref, key, c, t):
        k_w, k_v = jax.random.split(key)
        dt = sim.x_init.dtype
        x = c["x"]
        zm = plant.output(x, sim.theta) + sim.v_std * jax.random.normal(
            jax.random.fold_in(k_v, t), (plant.ny,), dt
        )
        u_cmd, cs, _ = ctrl.step(cparams, c["cs"], zm, preview_window(ref, t, ctrl.preview_length))
        u_lim = jnp.clip(u_cmd, c["u_prev"] - sim.du_max, c["u_prev"] + sim.du_max)
        u_lim = jnp.clip(u_lim, sim.u_min, sim.u_max)
        x_next = plant_step(
            plant, sim.theta, x, u_lim, c["w"] + sim.w_const, loop.Ts, loop.substeps
        )
        a = sim.w_pole
        w = a * c["w"] + jnp.sqrt(1 - a**2) * sim.w_std * jax.random.normal(
            jax.random.fold_in(k_w, t), (plant.nw,), dt
        )
        return dict(x=x_next, cs=cs, w=w, u_prev=u_lim), u_lim, x[:2]

    return step


def _python_loop(loop, cparams, sim, ref, key, steps, step_c):
    """Closed loop driven from Python, one jitted sample-step per call."""
    dt = sim.x_init.dtype
    nw = loop.plant.nw
    w0 = sim.w_std * jax.random.normal(jax.random.fold_in(key, 7), (nw,), dt)
    c = dict(
        x=sim.x_init, cs=loop.controller.init(cparams), w=w0, u_prev=jnp.zeros(loop.plant.m, dt)
    )
    us, ys = [], []
    for t in range(steps):
        c, u, y = step_c(cparams, sim, ref, key, c, jnp.asarray(t, jnp.int32))
        us.append(u)
        ys.append(y)
    return np.asarray(jnp.stack(us)), np.asarray(jnp.stack(ys))


def compare_section(plan, bar) -> list[dict]:
    """Outputs of NumPy, the Python-looped jitted step and the scan rollout checked equal
    (float64, 1e-8), then the three timed on the same work."""
    rows = []
    nr.limit_blas_threads(1)
    for N in plan["compare_N"]:
        sc = Scenario(N=N, steps=plan["eq_steps"])
        loop, ctrl, cparams, sim, ref = jax_setup(sc, jnp.float64)
        key = jax.random.PRNGKey(0)
        # (c) scan rollout, batch 1, full record
        roll = jax.jit(loop.rollout)
        tr = jax.block_until_ready(roll(sim, cparams, ref, key)).trajectory
        u_c, y_c = np.asarray(tr.u), np.asarray(tr.y)
        # (b) jitted single-sample step from Python
        step_c = jax.jit(_loop_step_fn(loop))
        u_b, y_b = _python_loop(loop, cparams, sim, ref, key, sc.steps, step_c)
        # (a) NumPy
        ctrl_np = nr.from_scenario(sc, theta_np())  # same algorithms as the JAX step
        # the variant a user writes first: scipy.linalg.expm of the 6x6 ZOH block and an LU solve
        ctrl_np_x = nr.from_scenario(sc, theta_np(), zoh="expm", solver="lu")
        out_a = nr.rollout(
            ctrl_np, theta_np(), X_INIT, np.asarray(ref), sc.steps, sc.Ts, sc.substeps
        )
        u_a, y_a = out_a["u"], out_a["y"]
        out_x = nr.rollout(
            ctrl_np_x, theta_np(), X_INIT, np.asarray(ref), sc.steps, sc.Ts, sc.substeps
        )
        u_scale = max(1.0, float(np.max(np.abs(u_c))))
        diffs = {
            "y_numpy_vs_scan": float(np.max(np.abs(y_a - y_c))),
            "y_pyloop_vs_scan": float(np.max(np.abs(y_b - y_c))),
            "u_numpy_vs_scan": float(np.max(np.abs(u_a - u_c))),
            "u_pyloop_vs_scan": float(np.max(np.abs(u_b - u_c))),
            "y_numpy_expm_vs_scan": float(np.max(np.abs(out_x["y"] - y_c))),
            "u_numpy_expm_vs_scan": float(np.max(np.abs(out_x["u"] - u_c))),
        }
        ok = (
            diffs["y_numpy_vs_scan"] <= 1e-8
            and diffs["y_pyloop_vs_scan"] <= 1e-8
            and diffs["u_numpy_vs_scan"] <= 1e-8 * u_scale
            and diffs["u_pyloop_vs_scan"] <= 1e-8 * u_scale
            and diffs["y_numpy_expm_vs_scan"] <= 1e-8
            and diffs["u_numpy_expm_vs_scan"] <= 1e-8 * u_scale
        )
        if not ok:
            raise RuntimeError(f"implementations disagree (N={N}): {diffs}")
        # timing on the same work: impl_samples x impl_steps (the scan's compile excluded)
        S, ns = plan["impl_steps"], plan["impl_samples"]
        comp, args, _ = rollout_compiled(N, "float64", ns, S)
        sc_wall, sc_cpu, _ = _timed(comp, *args, repeats=plan["repeats"])
        sim_t, _, ref_t, _ = args
        loop_t = dataclasses.replace(loop, steps=S)
        if ns == 1:
            th_list = [sim_t.theta]
        else:
            th_list = [jax.tree_util.tree_map(lambda a, i=i: a[i], sim_t.theta) for i in range(ns)]
        th_np = [theta_np(th) for th in th_list]
        # the timed reference is longer than the check run's: compile the step for it first, so
        # (b) is not charged a recompilation
        _python_loop(loop_t, cparams, sim._replace(theta=th_list[0]), ref_t, key, 1, step_c)
        np_wall, np_cpu, py_wall, py_cpu = np.inf, np.inf, np.inf, np.inf
        npx_wall = np.inf
        for _ in range(plan["impl_repeats"]):  # best of a few: less sensitive to other load
            t, c = time.perf_counter(), time.process_time()
            nr.rollout_batch(ctrl_np, th_np, X_INIT, np.asarray(ref_t), S, sc.Ts, sc.substeps)
            np_wall = min(np_wall, time.perf_counter() - t)
            np_cpu = min(np_cpu, time.process_time() - c)
            t = time.perf_counter()
            nr.rollout_batch(ctrl_np_x, th_np, X_INIT, np.asarray(ref_t), S, sc.Ts, sc.substeps)
            npx_wall = min(npx_wall, time.perf_counter() - t)
            t, c = time.perf_counter(), time.process_time()
            for th in th_list:
                _python_loop(loop_t, cparams, sim._replace(theta=th), ref_t, key, S, step_c)
            py_wall = min(py_wall, time.perf_counter() - t)
            py_cpu = min(py_cpu, time.process_time() - c)
        work = ns * S
        rows.append(
            {
                "N": N,
                "dtype": "float64",
                "check_steps": sc.steps,
                "max_abs_diff": diffs,
                "u_scale": u_scale,
                "equal_1e-8": ok,
                "samples": ns,
                "steps": S,
                "numpy_sps": work / np_wall,
                "numpy_expm_lu_sps": work / npx_wall,
                "pyloop_sps": work / py_wall,
                "scan_sps": work / sc_wall,
                "numpy_sps_cpu": work / np_cpu,
                "pyloop_sps_cpu": work / py_cpu,
                "scan_sps_cpu": work / sc_cpu,
            }
        )
        bar.update(1)
    return rows
