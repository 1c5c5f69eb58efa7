"""``npgmv bench``'s latency section: one control step at batch 1, side by side.

For each horizon N and dtype of the plan, in one process, in a real-time style closed loop
driven from Python (the compiled step, then a jitted RK4 plant sample):

- ``full``: ``jax.jit(ctrl.step).lower(...).compile()``, the step with its full pytrees
  (params, state, diagnostics) in and out;
- ``lean``: :func:`npgmv_jax.control.lean.compile_step` (packed params and state, only
  ``u``, the state and the health status out; the same arithmetic, checked equal here);
- each timed unpinned and pinned to one core (every thread of this process:
  :func:`pin_threads`), the two steps called in turn at every sample of the same loop;
- the dispatch floor of each: a compiled no-op with the same argument and result buffers.
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.scenario import Scenario, jax_setup
from npgmv_jax.control.lean import compile_step
from npgmv_jax.simulate import plant_step

DTYPES = {"float64": jnp.float64, "float32": jnp.float32}
_STATES: dict = {}  # (N, dtype) -> (controller state, plant state) at the end of the loop


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def pin_threads(cores) -> dict | None:
    """Pin every thread of this process to ``cores`` (a set); returns the previous affinities
    (for :func:`restore_threads`), None where affinity is not supported."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    old = {}
    for tid in _threads():
        try:
            old[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, cores)
        except OSError:  # a thread that ended meanwhile
            pass
    return old


def restore_threads(old: dict | None) -> None:
    for tid, cores in (old or {}).items():
        try:
            os.sched_setaffinity(tid, cores)
        except OSError:
            pass


def _loop(sc, loop, sim, ref_np, full, lean, cs, calls):
    """The closed loop, both steps called at each sample (full first); per-call seconds."""
    dt = sim.x_init.dtype
    zeros_w = jnp.zeros(loop.plant.nw, dt)
    plant_c = jax.jit(
        lambda th, x, u, lp=loop, w=zeros_w: plant_step(lp.plant, th, x, u, w, lp.Ts, lp.substeps)
    )
    cparams = full[1]
    x = sim.x_init
    ps = lean.pack(cs) if lean is not None else None
    t_full, t_lean, du = [], [], 0.0
    for t in range(calls):
        rp = jnp.asarray(ref_np[np.minimum(t + np.arange(sc.L), len(ref_np) - 1)])
        zm = jax.block_until_ready(x[:2])
        t0 = time.perf_counter()
        u, cs, _ = jax.block_until_ready(full[0](cparams, cs, zm, rp))
        t_full.append(time.perf_counter() - t0)
        if lean is not None:
            t0 = time.perf_counter()
            u_l, ps, _ = jax.block_until_ready(lean(ps, zm, rp))
            t_lean.append(time.perf_counter() - t0)
            du = max(du, float(jnp.max(jnp.abs(u_l - u))))
        x = plant_c(sim.theta, x, u)
    return np.asarray(t_full[1:]), np.asarray(t_lean[1:]), du, cs, x, rp, zm


def _floor(fn, args, n):
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e6)


def _stats(prefix: str, lat) -> dict:
    us = np.asarray(lat) * 1e6
    if us.size == 0:
        return {}
    return {
        f"{prefix}median_us": float(np.median(us)),
        f"{prefix}p90_us": float(np.percentile(us, 90)),
        f"{prefix}min_us": float(np.min(us)),
    }


def latency_row(N: int, dname: str, calls: int, lean: bool, core: int | None) -> dict:
    """One row (see the module docstring): ``latency_*`` (full, unpinned), ``pinned_*``,
    ``lean_*``, ``lean_pinned_*`` (median / p90 / min µs), the dispatch floors, compile times."""
    from benchmarks.run import _compile

    dt = DTYPES[dname]
    sc = Scenario(N=N, steps=calls)
    loop, ctrl, cparams, sim, ref = jax_setup(sc, dt)
    ref_np = np.asarray(ref)
    cs0 = ctrl.init(cparams)
    args0 = (cparams, cs0, sim.x_init[:2], ref[: sc.L])
    comp, t_low, t_comp = _compile(ctrl.step, *args0)
    jax.block_until_ready(comp(*args0))
    fast, t_lean = None, None
    if lean:
        t = time.perf_counter()
        fast = compile_step(ctrl, *args0)
        t_lean = time.perf_counter() - t
    row = {"N": N, "dtype": dname, "trace_lower_s": t_low, "compile_s": t_comp}
    row["lean_compile_s"] = t_lean
    du_max = 0.0
    for pinned in (False, True):
        if pinned and core is None:
            continue
        old = pin_threads({core}) if pinned else None
        try:
            tf, tl, du, cs, x, rp, zm = _loop(
                sc, loop, sim, ref_np, (comp, cparams), fast, cs0, calls
            )
            ident = jax.jit(lambda p, c, z, r: (z, c, z)).lower(cparams, cs, zm, rp).compile()
            floor = _floor(ident, (cparams, cs, zm, rp), min(calls, 200))
            floor_lean = None
            if fast is not None:
                ps = fast.pack(cs)
                ident_l = jax.jit(lambda p, s, z, r: (z, s, jnp.zeros((), jnp.int32)))
                ident_l = ident_l.lower(fast.params, ps, zm, rp).compile()
                floor_lean = _floor(ident_l, (fast.params, ps, zm, rp), min(calls, 200))
        finally:
            restore_threads(old)
        du_max = max(du_max, du)
        pre = "pinned_" if pinned else ""
        row.update(_stats("pinned_" if pinned else "latency_", tf))
        row.update(_stats(f"lean_{pre}", tl))
        row[f"dispatch_floor_{pre}median_us"] = floor
        row[f"dispatch_floor_lean_{pre}median_us"] = floor_lean
        if not pinned:
            _STATES[(N, dname)] = (cs, x)
            row["calls"] = len(tf)
            row["final_abs_error"] = float(np.max(np.abs(np.asarray(x[:2]) - ref_np[calls - 1])))
    row["lean_max_abs_u_diff"] = du_max if fast is not None else None
    row["pinned_core"] = core
    row["loadavg"] = list(os.getloadavg())
    if fast is not None and not du_max <= 1e-9 * max(1.0, float(np.max(np.abs(ref_np)))):
        raise RuntimeError(f"latency (N={N}, {dname}): lean step != ctrl.step: |du| {du_max:.2e}")
    return row


def latency_section(plan, bar) -> list[dict]:
    """Rows of :func:`latency_row` for ``plan["latency_N"]`` x float64/float32 (the lean step
    for the dtypes in ``plan["latency_lean_dtypes"]``)."""
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    core = cores[-1] if cores else None
    lean_dtypes = plan.get("latency_lean_dtypes", tuple(DTYPES))
    rows = []
    for N in plan["latency_N"]:
        for dname in DTYPES:
            rows.append(latency_row(N, dname, plan["latency_calls"], dname in lean_dtypes, core))
            bar.update(1)
    return rows
