"""``npgmv bench``'s latency section: one control step at batch 1, side by side.

For each horizon N and dtype of the plan, in a real-time style closed loop driven from Python
(the compiled step, then a jitted RK4 plant sample):

- ``full``: ``jax.jit(ctrl.step).lower(...).compile()``, the step with its full pytrees
  (params, state, diagnostics) in and out;
- ``lean``: :func:`npgmv_jax.control.lean.compile_step` (packed params and state, only
  ``u``, the state and the health status out; the same arithmetic, checked equal here);
- each step in its own closed loop, the two loops advanced in turn in blocks of
  :data:`BLOCK` samples (side by side in time; calling both steps at every sample made each
  slower: the other one's buffers and the thread pool's state in between, measured 5-25 %);
- unpinned in this process, and pinned to one core in a fresh worker process pinned before JAX
  starts (``python -m benchmarks.latency SPEC``). Pinning the threads of a process whose JAX
  is already running (:func:`pin_threads`) measured slower than not pinning at all (lean step
  N = 10: 135-147 µs against 86-92 µs unpinned and 87-91 µs in a process pinned from its
  start, same host, same hour): XLA sized its CPU thread pools for every core when it started;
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


BLOCK = 50  # samples per turn of each closed loop


def _loops(sc, loop, sim, ref_np, full, lean, cs, calls):
    """The two closed loops (full step, lean step), advanced in turn in blocks of ``BLOCK``
    samples from the same start. Returns the per-call seconds of each (after the first call),
    the largest ``|u_full - u_lean|`` at the same sample, and the full loop's final controller
    state, plant state, ``r_preview`` and observation."""
    dt = sim.x_init.dtype
    zeros_w = jnp.zeros(loop.plant.nw, dt)
    plant_c = jax.jit(
        lambda th, x, u, lp=loop, w=zeros_w: plant_step(lp.plant, th, x, u, w, lp.Ts, lp.substeps)
    )
    comp, cparams = full
    steps = {"full": lambda s, zm, rp: comp(cparams, s, zm, rp)}
    states = {"full": [cs, sim.x_init]}
    if lean is not None:
        steps["lean"] = lambda s, zm, rp: lean(s, zm, rp)
        states["lean"] = [lean.pack(cs), sim.x_init]
    times = {k: [] for k in steps}
    us = {k: np.zeros((calls, 2)) for k in steps}
    rp = zm = None
    for t0_block in range(0, calls, BLOCK):
        for name, fn in steps.items():
            s, x = states[name]
            for t in range(t0_block, min(t0_block + BLOCK, calls)):
                rp = jnp.asarray(ref_np[np.minimum(t + np.arange(sc.L), len(ref_np) - 1)])
                zm = jax.block_until_ready(x[:2])
                t0 = time.perf_counter()
                u, s, _ = jax.block_until_ready(fn(s, zm, rp))
                times[name].append(time.perf_counter() - t0)
                us[name][t] = np.asarray(u)
                x = plant_c(sim.theta, x, u)
            states[name] = [s, x]
    du = float(np.max(np.abs(us["full"] - us["lean"]))) if lean is not None else 0.0
    t_lean = np.asarray(times["lean"][1:]) if lean is not None else np.zeros(0)
    cs_end, x_end = states["full"]
    return np.asarray(times["full"][1:]), t_lean, du, cs_end, x_end, rp, zm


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


def _measure(N: int, dname: str, calls: int, lean: bool, pre: str) -> tuple[dict, tuple]:
    """Compile both steps, run the closed loops and the dispatch floors in this process.
    Returns the row's entries for this process (``pre`` "" unpinned, "pinned_" pinned) and the
    full loop's final ``(controller state, plant state)``."""
    from benchmarks.timing import _compile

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
    tf, tl, du, cs, x, rp, zm = _loops(sc, loop, sim, ref_np, (comp, cparams), fast, cs0, calls)
    if fast is not None and not du <= 1e-9 * max(1.0, float(np.max(np.abs(ref_np)))):
        raise RuntimeError(f"latency (N={N}, {dname}): lean step != ctrl.step: |du| {du:.2e}")
    ident = jax.jit(lambda p, c, z, r: (z, c, z)).lower(cparams, cs, zm, rp).compile()
    row = {
        f"{pre}trace_lower_s": t_low,
        f"{pre}compile_s": t_comp,
        f"{pre}lean_compile_s": t_lean,
        f"{pre}lean_max_abs_u_diff": du if fast is not None else None,
        f"{pre}final_abs_error": float(np.max(np.abs(np.asarray(x[:2]) - ref_np[calls - 1]))),
        f"dispatch_floor_{pre}median_us": _floor(ident, (cparams, cs, zm, rp), min(calls, 200)),
        f"dispatch_floor_lean_{pre}median_us": None,
    }
    if fast is not None:
        ps = fast.pack(cs)
        ident_l = jax.jit(lambda p, s, z, r: (z, s, jnp.zeros((), jnp.int32)))
        ident_l = ident_l.lower(fast.params, ps, zm, rp).compile()
        row[f"dispatch_floor_lean_{pre}median_us"] = _floor(
            ident_l, (fast.params, ps, zm, rp), min(calls, 200)
        )
    row.update(_stats("pinned_" if pre else "latency_", tf))
    row.update(_stats(f"lean_{pre}", tl))
    return row, (cs, x)


def _pinned_worker(spec: dict) -> dict:
    """``python -m benchmarks.latency SPEC``: pin to ``spec["core"]`` before JAX starts, then
    :func:`_measure` with the ``pinned_`` entries."""
    pin_threads({int(spec["core"])})  # before JAX's CPU client (and its thread pools) starts
    jax.config.update("jax_enable_x64", True)
    row, _ = _measure(spec["N"], spec["dtype"], spec["calls"], spec["lean"], "pinned_")
    row["pinned_cores"] = sorted(os.sched_getaffinity(0))
    return row


def _run_pinned(N: int, dname: str, calls: int, lean: bool, core: int) -> dict:
    """The pinned half of a row, measured in a fresh worker process (module docstring)."""
    from benchmarks.scaleout import collect, spawn

    spec = {"N": N, "dtype": dname, "calls": calls, "lean": lean, "core": core}
    proc = spawn("benchmarks.latency", spec)
    return collect([proc], "LATENCY", timeout=600.0)[0]


def latency_row(N: int, dname: str, calls: int, lean: bool, core: int | None) -> dict:
    """One row (see the module docstring): ``latency_*`` (full, unpinned), ``pinned_*``,
    ``lean_*``, ``lean_pinned_*`` (median / p90 / min µs), the dispatch floors, compile times
    (the pinned ones measured in a worker process pinned to ``core``; none when ``core`` is
    None)."""
    row = {"N": N, "dtype": dname}
    unpinned, (cs, x) = _measure(N, dname, calls, lean, "")
    row.update(unpinned)
    row["calls"] = calls - 1
    _STATES[(N, dname)] = (cs, x)
    du_max = unpinned["lean_max_abs_u_diff"] or 0.0
    if core is not None:
        pinned = _run_pinned(N, dname, calls, lean, core)
        row.update(pinned)
        du_max = max(du_max, pinned.get("pinned_lean_max_abs_u_diff") or 0.0)
    row["lean_max_abs_u_diff"] = du_max if lean else None
    row["pinned_core"] = core
    row["loadavg"] = list(os.getloadavg())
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


if __name__ == "__main__":
    import json
    import sys

    print("LATENCY " + json.dumps(_pinned_worker(json.loads(sys.argv[1]))), flush=True)
