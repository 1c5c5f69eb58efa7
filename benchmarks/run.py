"""``npgmv bench``: performance and scale of the robot-arm NPGMV closed loop (issue 6).

Measured in one run, side by side (so ratios are meaningful on a shared, noisy machine):

1. machine peak: a large jitted matmul (float64 and float32), the roofline reference;
2. single control step at batch 1 (:mod:`benchmarks.latency`): ``jax.jit(ctrl.step)`` and the
   lean step (:func:`npgmv_jax.control.lean.compile_step`), unpinned and pinned to one core,
   compile time, latency median / p90 and dispatch floors, N = 10, 30, float64 and float32;
3. three implementations of the same closed loop, outputs checked equal (float64, 1e-8) before
   anything is timed: (a) plain NumPy (:mod:`benchmarks.numpy_ref`), (b) the jitted single-sample
   step (controller + RK4 plant) called from a Python loop, (c) the batched ``lax.scan`` rollout;
4. closed-loop throughput in sample-steps/s at several batch sizes (``jax.vmap`` of the rollout,
   metrics only), with wall-clock and process-CPU time (CPU time is less sensitive to other
   processes on the machine);
5. an analytic flop count per sample-step (see :func:`flop_count`) and the achieved GFLOP/s as a
   fraction of the measured peak;
6. a component profile of one control step under ``vmap`` (model evaluation / ZOH ``expm``,
   horizon prediction, normal equations, LU, Kalman filter, RK4);
7. cost vs horizon N for the dense special form (Cholesky) and the O(N) Riccati recursion
   (``riccati_lu``) side by side, and vs state size (disturbance-model states) and batch
   (``scaling.png``);
8. peak memory (``ru_maxrss``) of an 8192-sample (quick: 1024) metrics-only run, in a subprocess;
9. the batched constrained control step (QP, torque rate limits) beside the unconstrained one on
   the study's N = 40 robot-arm controllers (:mod:`benchmarks.bench_constrained`);
10. scale-out (:mod:`benchmarks.scaleout`): one unpinned process, one pinned, one pinned process
    per core (half the batch each on 2 cores) and those joined by ``jax.distributed``, float64
    and float32, with the fraction of the float64/float32 peak; ``summary`` in ``bench.json``:
    ``best_sps_n10_float64`` (the best N = 10 float64 figure of any section), ``numpy_best_sps``
    (the faster of the two NumPy implementations) and ``ratio_vs_numpy``.

Outputs: ``bench.json``, ``bench.md`` (Markdown tables, printed), ``scaling.png`` and
``bench_constrained.json`` / ``.md`` in ``out`` (default ``bench_out/``). ``quick=True`` shrinks
steps, batches and repeats, and drops some compile-heavy cases (the latency rows at N = 10 only,
the lean step in float64 only, the three-implementation check at N = 10 only, five throughput
cases, scaling at N = 10 and 30 and no state-size scaling, the constrained step at batch 64, the
memory probe at batch 1024), and uses JAX's
persistent compilation cache (:func:`enable_compile_cache`; the throughput cases at batch 512 are
the scale-out workers' programs, which then load them instead of compiling): most of its time is XLA
compilation (~30 compiles of 2-9 s on a quiet machine, several times that on a loaded one). The full plan
is long on a CPU: 8192 samples x 1000 steps at N = 30 is ~1 hour per dtype at the ~2.5k
sample-steps/s measured on two cores; run it on an accelerator or trim ``FULL``.

NumPy's and SciPy's OpenBLAS are set to one thread (:func:`numpy_ref.limit_blas_threads`): with
matrices of at most ((N+1) m)^2 a threaded BLAS only adds synchronisation. jaxlib's CPU LAPACK
kernels (the batched LU and Cholesky) go through SciPy's LAPACK, so this applies to them too.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from benchmarks import bench_constrained as bc
from benchmarks import numpy_ref as nr
from benchmarks.bench_compare import compare_section
from benchmarks.bench_profile import profile_section
from benchmarks.bench_report import FLOP_NOTES, plot_scaling, render_markdown  # noqa: F401
from benchmarks.latency import _STATES, latency_section  # noqa: F401 (monkeypatched in tests)
from benchmarks.scaleout import _n_kinds, render_scaleout, scaleout_section, summary
from benchmarks.scenario import Scenario, jax_setup, perturbed_thetas
from benchmarks.timing import (  # noqa: F401 - re-exported (device_check.sh, latency.py)
    DTYPES,
    _compile,
    _rollout_axes,
    _timed,
    precompile_rollouts,
    rollout_compiled,
)

# ---------------------------------------------------------------------------------------------
# Plans
# ---------------------------------------------------------------------------------------------

FULL = dict(
    steps=1000,
    batches=(1, 64, 1024, 8192),
    # N = 30 at batch 8192 x 1000 steps runs > 30 min per dtype on 2 cores (out of cache):
    # batch 8192 is timed at N = 10 only
    max_batch={30: 1024},
    latency_calls=1000,
    eq_steps=50,
    impl_steps=1000,
    impl_samples=2,
    impl_repeats=1,
    scale_N=(10, 20, 30, 50),
    scale_nd=(0, 2, 4, 8),
    # the dense special form (Cholesky) and the O(N) Riccati recursion across N (vs_N only)
    scale_solvers=("cholesky", "riccati_lu"),
    scale_batch=1024,
    scale_steps=200,
    profile_batch=1024,
    mem_samples=8192,
    mem_steps=1000,
    peak_n=2048,
    repeats=1,  # batch 8192 x 1000 steps at N = 30 takes ~15 min; best-of-several is for quick
    throughput_configs=((10, "float64"), (30, "float64"), (10, "float32"), (30, "float32")),
    latency_N=(10, 30),
    latency_lean_dtypes=("float64", "float32"),
    compare_N=(10, 30),
    # (N, dtype, batch, configurations): "u" one unpinned process, "p" one pinned, "P" one pinned
    # process per core, "D" the same joined by jax.distributed (benchmarks/scaleout.py)
    scaleout_cases=((10, "float64", 1024, "upPD"), (10, "float32", 1024, "upP")),
    scaleout_steps=200,
)
QUICK = dict(
    steps=50,
    # quick: explicit (N, dtype, batch) cases. Batch 512 is the scale-out's per-process half of
    # 1024: its compiled program goes to the persistent cache, so the pinned workers load it
    # instead of compiling it twice at once (float32 likewise).
    throughput_cases=(
        (10, "float64", 1),
        (10, "float64", 64),
        (10, "float64", 512),
        (30, "float64", 64),
        (10, "float32", 512),
    ),
    latency_calls=200,
    eq_steps=50,
    impl_steps=50,
    impl_samples=1,
    impl_repeats=3,
    scale_N=(10, 30),  # the dense ones shared with the throughput cases (batch 64)
    scale_solvers=("cholesky", "riccati_lu"),
    scale_nd=(),  # quick: no state-size scaling (one compile of ~10 s each)
    scale_batch=64,
    scale_steps=50,
    profile_batch=256,
    # quick: the scale-out's one-process program (batch 1024 x 50 steps), so its unpinned
    # worker loads it from the persistent cache
    mem_samples=1024,
    mem_steps=50,
    peak_n=1024,
    repeats=1,
    latency_N=(10,),  # quick: the horizon only
    latency_lean_dtypes=("float64",),  # quick: the lean step in float64 only
    compare_N=(10,),  # quick: fewer compiles (room for the constrained step)
    constrained_batches=(64,),  # quick: the batch of the compaction and the cost ratio
    scaleout_cases=((10, "float64", 1024, "upP"), (10, "float32", 1024, "P")),
    scaleout_steps=50,
)


def throughput_cases(plan) -> list[tuple[int, str, int]]:
    """The ``(N, dtype, batch)`` cases of the throughput section: the plan's explicit
    ``throughput_cases``, else ``throughput_configs`` x ``batches`` (up to ``max_batch[N]``)."""
    if "throughput_cases" in plan:
        return [tuple(c) for c in plan["throughput_cases"]]
    cap = plan.get("max_batch", {})
    return [
        (N, d, B)
        for N, d in plan["throughput_configs"]
        for B in plan["batches"]
        if B <= cap.get(N, B)
    ]


def flop_count(N: int, nd: int = 0, k: int = 1, substeps: int = 2, squarings: int = 4):
    """Flops per sample-step (a multiply-add = 2 flops) of the benchmark loop as the engine runs it.

    Sizes: ``n0 = 4`` plant states, ``m = r = rm = re = 2``, ``nd`` disturbance states,
    ``n = n0 + nd + m`` augmented states (integrator, ``np = 0``), ``nf = n0 + nd`` filtered,
    ``N1 = N + 1``, ``nV = N1 m`` moves (``T_u = I``: no connection-matrix products are run).

    Terms (``essential`` drops the work a structure-aware implementation avoids):

    - model evaluation, ``N1 + k + 1`` per step (filter, k-step, horizon): ``H, C, H^-1``,
      ``G = H^-1 C`` and the structured ZOH (``npgmv_jax.plants.arm.arm_zoh``): 2x2 products
      (12 flops each): ``G`` (1), the degree-16 Paterson-Stockmeyer ``phi2`` (6), ``phi1`` and
      ``exp`` (2), ``squarings`` masked doublings of 2 products each (all executed;
      ``essential``: none, the arm needs ``s = 0`` here) and ``phi H^-1`` (2), plus ~120 flops of
      entries, scaling and assembly;
    - Kalman measurement update (Joseph form) and time update: ``~8 nf^3 + 8 nf^2 rm``;
    - k-step prediction: ``2 k (n^2 + n m)``;
    - ``Y_P`` recursion: per horizon step one product ``[A; Cpa; C] (n+re+r, n)`` by
      ``[X | xf | xb] (n, nV+2)``: ``2 N1 (n + 2r) n (nV + 2)`` (only the first i+1 column blocks
      of ``X`` are non-zero, so ``essential`` halves the ``X`` part);
    - normal equations: the Gram ``Y_P' Y_P`` (``2 N1 re nV^2``), ``Y_P' Dt`` and the residual
      (``~4 N1 re nV + 2 nV^2``); ``essential`` exploits the triangular ``Y_P`` and the symmetric
      result (``N1 re nV^2 / 3``);
    - Cholesky solve: ``nV^3 / 3 + 2 nV^2``;
    - true plant: RK4, ``4 substeps`` right-hand sides of ~70 flops.
    """
    n0, m, r = 4, 2, 2
    n, nf, N1 = n0 + nd + m, n0 + nd, N + 1
    nV = N1 * m
    n_eval = N1 + k + 1
    mm2 = 12
    zoh = (1 + 6 + 2 + 2 * squarings + 2) * mm2 + 120
    zoh_ess = (1 + 6 + 2 + 2) * mm2 + 120
    yp_X = 2 * N1 * (n + 2 * r) * n * nV
    yp_vec = 2 * N1 * (n + 2 * r) * n * 2
    terms = {
        "model_eval_zoh": n_eval * zoh,
        "kalman": 8 * nf**3 + 8 * nf**2 * r + 4 * n**2,
        "k_step": 2 * k * (n**2 + n * m),
        "yp_recursion": yp_X + yp_vec,
        "normal_equations": 2 * N1 * r * nV**2 + 4 * N1 * r * nV + 2 * nV**2,
        "cholesky_solve": nV**3 / 3 + 2 * nV**2,
        "rk4_plant": 4 * substeps * 70,
    }
    essential = dict(terms)
    essential["model_eval_zoh"] = n_eval * zoh_ess
    essential["yp_recursion"] = yp_X / 2 + yp_vec
    essential["normal_equations"] = N1 * r * nV**2 / 3 + 4 * N1 * r * nV + 2 * nV**2
    total = sum(terms.values())
    return {
        "terms": terms,
        "total": total,
        "essential_total": sum(essential.values()),
        "sizes": {"n": n, "nf": nf, "N1": N1, "nV": nV, "model_evals": n_eval},
    }


# ---------------------------------------------------------------------------------------------
# Sections
# ---------------------------------------------------------------------------------------------


def machine_info() -> dict:
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "numpy": np.__version__,
        "backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu_count": os.cpu_count(),
        "loadavg_start": list(os.getloadavg()),
    }


def peak_matmul(n: int) -> dict:
    """Achieved GFLOP/s of a jitted n x n matmul, float64 and float32 (best of 3)."""
    out = {}
    for name, dt in DTYPES.items():
        a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n)), dt)
        f = jax.jit(lambda x: x @ x)
        jax.block_until_ready(f(a))
        wall, cpu, _ = _timed(f, a, repeats=3)
        out[name] = {
            "n": n,
            "seconds": wall,
            "gflops": 2 * n**3 / wall / 1e9,
            "gflops_per_cpu_second": 2 * n**3 / cpu / 1e9,
        }
    return out


def _rollout_keys(plan) -> list[tuple]:
    """Every rollout the throughput and scaling sections time (all compiled before the
    throughput section's timings)."""
    keys = [(N, d, B, plan["steps"], 0, "cholesky") for N, d, B in throughput_cases(plan)]
    B, S = plan["scale_batch"], plan["scale_steps"]
    keys += [
        (N, "float64", B, S, 0, s)
        for s in plan.get("scale_solvers", ("cholesky",))
        for N in plan["scale_N"]
    ]
    keys += [(10, "float64", B, S, nd, "cholesky") for nd in plan["scale_nd"]]
    return keys


def throughput_section(plan, bar) -> list[dict]:
    precompile_rollouts(_rollout_keys(plan))
    rows = []
    for N, dname, B in throughput_cases(plan):
        comp, args, t_c = rollout_compiled(N, dname, B, plan["steps"])
        wall, cpu, res = _timed(comp, *args, repeats=plan["repeats"])
        rows.append(
            {
                "N": N,
                "dtype": dname,
                "batch": B,
                "steps": plan["steps"],
                "vmapped": B > 1,
                "compile_s": t_c,
                "wall_s": wall,
                "cpu_s": cpu,
                "sps": B * plan["steps"] / wall,
                "sps_cpu": B * plan["steps"] / cpu,
                "diverged": int(np.sum(np.asarray(res.metrics.diverged))),
            }
        )
        bar.update(1)
    return rows


# dense vs Riccati closed loops, per-sample RMS error (measured 4e-15 at N = 10, 1.6e-12 at
# N = 30 over 50 steps; the dense normal equations lose digits as N grows)
SCALE_SOLVER_RTOL = 1e-8


def scaling_section(plan, bar) -> dict:
    """Cost per sample-step vs N (nd = 0) for each of the plan's ``scale_solvers`` (the dense
    special form by Cholesky, the bench's default, and the O(N) Riccati recursion
    ``riccati_lu``), and vs the state size (N = 10, dense), float64."""
    B, S = plan["scale_batch"], plan["scale_steps"]
    out = {"vs_N": [], "vs_state": []}
    solvers = plan.get("scale_solvers", ("cholesky",))
    cases = [("vs_N", N, 0, s) for s in solvers for N in plan["scale_N"]] + [
        ("vs_state", 10, nd, "cholesky") for nd in plan["scale_nd"]
    ]
    rms = {}
    for kind, N, nd, solver in cases:
        comp, args, t_c = rollout_compiled(N, "float64", B, S, nd, solver)
        wall, cpu, res = _timed(comp, *args, repeats=plan["repeats"])
        if kind == "vs_N":
            rms[(solver, N)] = np.asarray(res.metrics.rms_error)
        fl = flop_count(N, nd, Scenario.k, Scenario.substeps)
        out[kind].append(
            {
                "N": N,
                "nd": nd,
                "n": fl["sizes"]["n"],
                "solver": solver,
                "batch": B,
                "steps": S,
                "us_per_sample_step": wall / (B * S) * 1e6,
                "us_per_sample_step_cpu": cpu / (B * S) * 1e6,
                # the analytic count is the dense algorithm's (flop_count)
                "flops": fl["total"] if solver == "cholesky" else None,
                "compile_s": t_c,
            }
        )
        bar.update(1)
    # the solvers run the same closed loop: their per-sample RMS errors agree (relative)
    diff = {}
    for (solver, N), v in rms.items():
        if solver != "cholesky" and ("cholesky", N) in rms:
            ref = rms[("cholesky", N)]
            diff[str(N)] = float(np.max(np.abs(v - ref) / np.maximum(np.abs(ref), 1e-300)))
            if not diff[str(N)] <= SCALE_SOLVER_RTOL:
                raise RuntimeError(
                    f"scaling (N={N}): {solver} != cholesky: RMS errors differ by "
                    f"{diff[str(N)]:.2e} relative > {SCALE_SOLVER_RTOL}"
                )
    out["riccati_max_rel_rms_diff"] = diff
    by = {(r["solver"], r["N"]): r["us_per_sample_step"] for r in out["vs_N"]}
    out["riccati_speedup_vs_N"] = {
        str(N): by[("cholesky", N)] / by[("riccati_lu", N)]
        for N in plan["scale_N"]
        if ("cholesky", N) in by and ("riccati_lu", N) in by
    }
    return out


MEMORY_PROBE = "--memory-probe"


def _memory_probe(N: int, B: int, steps: int) -> dict:
    """Runs in a fresh process: peak RSS of a B-sample metrics-only rollout."""

    def rss():
        """Peak resident set of this process image (VmHWM). ``ru_maxrss`` is not used: Linux
        carries the parent's high-water mark across fork + exec into it."""
        try:
            with open("/proc/self/status") as f:
                for line in f:
                    if line.startswith("VmHWM:"):
                        return int(line.split()[1]) * 1024
        except OSError:
            pass
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB

    jnp.zeros(1).block_until_ready()
    r_imp = rss()
    sc = Scenario(N=N, steps=steps)
    loop, ctrl, cparams, sim, ref = jax_setup(sc, jnp.float64)
    lm = dataclasses.replace(loop, record="metrics")
    simB = sim._replace(theta=perturbed_thetas(B, seed=2))
    key = jax.random.PRNGKey(0)
    jax.block_until_ready(simB)
    r_setup = rss()
    comp = (
        jax.jit(jax.vmap(lm.rollout, in_axes=_rollout_axes(sim)))
        .lower(simB, cparams, ref, key)
        .compile()
    )
    r_comp = rss()
    t = time.perf_counter()
    res = jax.block_until_ready(comp(simB, cparams, ref, key))
    wall = time.perf_counter() - t
    r_run = rss()
    ma = comp.memory_analysis()
    xla = {}
    for f in (
        "argument_size_in_bytes",
        "output_size_in_bytes",
        "temp_size_in_bytes",
        "generated_code_size_in_bytes",
    ):
        xla[f] = int(getattr(ma, f, -1)) if ma is not None else -1
    return {
        "N": N,
        "batch": B,
        "steps": steps,
        "peak_rss_bytes": r_run,
        "rss_after_import_bytes": r_imp,
        "rss_after_setup_bytes": r_setup,
        "rss_after_compile_bytes": r_comp,
        "run_increment_bytes": r_run - r_comp,
        "xla": xla,
        "run_wall_s": wall,
        "diverged": int(np.sum(np.asarray(res.metrics.diverged))),
    }


def memory_section(plan) -> dict:
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.run",
        MEMORY_PROBE,
        "10",
        str(plan["mem_samples"]),
        str(plan["mem_steps"]),
    ]
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ)
    env["PYTHONPATH"] = str(root) + os.pathsep + env.get("PYTHONPATH", "")
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=root, env=env, timeout=3600)
    if proc.returncode != 0:
        return {"error": proc.stderr[-2000:]}
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("MEMORY ")][-1]
    return json.loads(line[len("MEMORY ") :])


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------


PARTIAL = "bench_partial.json"


def enable_compile_cache(out: Path) -> str:
    """JAX's persistent compilation cache for this run and its worker processes (they inherit
    the environment): ``$JAX_COMPILATION_CACHE_DIR`` if set, else ``out/jax_cache``. The quick
    bench uses it: identical programs (the scale-out's unpinned and pinned workers) compile
    once, and a second run reuses every compile (its ``compile s`` columns are then cache
    loads)."""
    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR") or str(out / "jax_cache")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = folder
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.2")
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )
    return folder


def main(out=None, quick: bool = False, resume: bool = False) -> dict:
    """Run the benchmark; write ``bench.json``, ``bench.md``, ``scaling.png`` to ``out``.

    Every finished section is written at once (atomically) to ``out/bench_partial.json``; with
    ``resume`` the sections found there (same plan) are kept and only the rest are run, so an
    interrupted full run (about 40 min on 2 cores) loses at most the section it was in. (A
    resumed run's profile section uses initial controller states if the latency section, which
    records realistic ones, was not re-run.)
    """
    from experiments.io import atomic_write

    jax.config.update("jax_enable_x64", True)  # float64 runs need it; float32 is by dtype
    out = Path(out or "bench_out")
    out.mkdir(parents=True, exist_ok=True)
    plan = QUICK if quick else FULL
    cache_dir = enable_compile_cache(out) if quick else None
    t_start = time.perf_counter()
    nr.limit_blas_threads(1)
    plan_json = {k: list(v) if isinstance(v, tuple) else v for k, v in plan.items()}
    done: dict = {}
    part = out / PARTIAL
    if resume and part.is_file():
        old = json.loads(part.read_text())
        if old.get("plan") == json.loads(json.dumps(plan_json)) and old.get("quick") == quick:
            done = old.get("sections", {})
    res = {"quick": bool(quick), "plan": plan_json, "machine": machine_info()}
    res["compile_cache"] = cache_dir
    sections: dict = {}
    total = (
        1
        + 2 * len(plan["latency_N"])
        + len(plan["compare_N"])
        + len(throughput_cases(plan))
        + 9
        + len(plan["scale_N"]) * len(plan.get("scale_solvers", ("cholesky",)))
        + len(plan["scale_nd"])
        + 1
        + 1
        + sum(_n_kinds(c[3]) for c in plan["scaleout_cases"])
    )
    with tqdm(total=total, desc="npgmv bench", file=sys.stderr, dynamic_ncols=True) as bar:

        def section(name, fn):
            if name in done:
                res[name] = sections[name] = done[name]
                return
            bar.set_postfix_str(name)
            res[name] = sections[name] = json.loads(json.dumps(fn(), default=float))
            atomic_write(
                part,
                json.dumps({"quick": bool(quick), "plan": plan_json, "sections": sections}),
            )

        def counted(fn, n=1):
            def run():
                r = fn()
                bar.update(n)
                return r

            return run

        section("peak", counted(lambda: peak_matmul(plan["peak_n"])))
        section("latency", lambda: latency_section(plan, bar))
        section("compare", lambda: compare_section(plan, bar))
        section("throughput", lambda: throughput_section(plan, bar))
        section(
            "constrained",
            counted(
                lambda: bc.run(quick=quick, batches=plan.get("constrained_batches", bc.BATCHES))
            ),
        )
        section("profile", lambda: profile_section(plan, bar))
        section("scaling", lambda: scaling_section(plan, bar))
        section("memory", counted(lambda: memory_section(plan)))
        section("scaleout", lambda: scaleout_section(plan, bar))
    res["resumed_sections"] = sorted(done)
    res["flops"] = {
        str(N): flop_count(N)
        for N in sorted({r["N"] for r in res["throughput"]} | set(plan["scale_N"]))
    }
    res["summary"] = summary(res)
    res["total_s"] = time.perf_counter() - t_start
    res["loadavg_end"] = list(os.getloadavg())
    md = render_markdown(res) + render_scaleout(res)
    atomic_write(out / "bench.json", json.dumps(res, indent=2, default=float))
    atomic_write(out / "bench.md", md)
    atomic_write(
        out / "bench_constrained.json", json.dumps(res["constrained"], indent=2, default=float)
    )
    atomic_write(out / "bench_constrained.md", bc.render_markdown(res["constrained"]))
    plot_scaling(res, out / "scaling.png")
    print(md)
    return res


def _cli(argv=None):
    """``python -m benchmarks.run [--out DIR] [--quick] [--resume | --force]``: the same as
    ``npgmv bench`` (its output-folder checks, its handling of SIGINT/SIGTERM)."""
    from experiments.cli import main as npgmv

    return npgmv(["bench", *(sys.argv[1:] if argv is None else argv)], hard_exit=argv is None)


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == MEMORY_PROBE:
        N, B, S = (int(a) for a in sys.argv[2:5])
        jax.config.update("jax_enable_x64", True)
        print("MEMORY " + json.dumps(_memory_probe(N, B, S)))
    else:
        sys.exit(_cli())
