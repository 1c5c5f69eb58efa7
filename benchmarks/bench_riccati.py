"""Dense Cholesky special form against the O(N) Riccati solve, across the horizon N (robot arm).

Default (``--mode step``): the *wired* control step, ``jax.jit(jax.vmap(ctrl.step))`` (batch 1:
``jax.jit(ctrl.step)``) of ``make_npgmv(..., solver=s)`` for ``s`` in ``STEP_SOLVERS`` (dense
``special`` LU, dense ``cholesky``, ``riccati`` and ``riccati_lu``), side by side in one process,
N in ``STEP_HORIZONS``, batch 1 and 64, pinned to one core and unpinned; the controls of every
solver are checked equal to ``special``'s (``CHECK_TOL`` relative). This is the measurement behind
``npgmv_jax.control.solvers.auto_solver``. ``--mode parts`` runs the older comparison below (the
prediction and solve parts outside the step).

The two unconstrained solves of the NPGMV special form with ``W1 = I`` and a static symmetric
``F0`` (the ``cholesky`` solver's case), each *with the horizon prediction it needs* and the
diagnostics the step reports (predicted weighted error and output at the optimum, residual):

- dense: ``predict_horizon`` (``Dt``, ``Y_P``, ``y_free``, ``Gy``), ``M = T'(Y'Y + I⊗F0)T + Λ²``,
  ``b = T'Y'Dt``, Cholesky solve, ``||M V + b||``, ``Dt + Y_P ΔU0`` and ``y_free + Gy ΔU0``
  (what ``npgmv_jax.control`` computes for ``solver="cholesky"``);
- riccati: ``predict_matrices`` (per-step matrices only) and ``solve_special_riccati`` (backward
  sweep, forward pass, adjoint residual).

Also timed: the solve part alone (from a precomputed ``Prediction`` / ``HorizonMatrices``).

Model: the study's arm controller model (zoh, Ts = 0.01 s), beta = 1, ``Pc = 100 I`` (static),
``F0 = 0``, Λ = 0.1, ``T_u = I`` (and, at the study's N = 40, its profile [[1, 5], [4, 9]]),
float64. Inputs: ``B`` different states ``x(t+k|t)`` and scheduling guesses (the matrices are
state dependent, so every lane differs), params shared; batch 1 without ``vmap``.

Every case is timed side by side in one process, in two CPU affinity settings switched in place
(``os.sched_setaffinity`` on every thread of the process: pinned to one core, then the original
mask): each repeat runs every case once in turn (a short case back to back for about 20 ms);
median over repeats, wall and process CPU time. The two solutions are checked equal (``CHECK_TOL`` relative) on every case.
The "pinned" figures are those of a running JAX process whose threads were pinned afterwards:
at batch 1 that measured slower than not pinning (``benchmarks/latency.py``: XLA sized its CPU
thread pools for every core when it started), so read them as a side-by-side comparison of
the solvers under one condition, not as the latency of a pinned process (``npgmv bench``'s
latency section measures that in a process pinned from its start).

    python -m benchmarks.bench_riccati [--out DIR] [--quick] [--horizons 5,10,20]

Outputs ``bench_riccati.json`` in ``--out`` (default ``bench_out/``) and a printed table.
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

from benchmarks.latency import pin_threads

HORIZONS = (5, 10, 20, 30, 40, 60)
QUICK_HORIZONS = (5, 10, 20, 40)
BATCHES = (1, 64)
FULL = dict(repeats=9)
QUICK = dict(repeats=3)
STUDY_PROFILE = ((1, 5), (4, 9))  # N + 1 = 41
# Riccati = dense check, relative to the largest move. Not 1e-10: at long horizons the dense
# normal equations lose accuracy (cond(M) ~ 5e6 at N = 40, 6e7 at N = 60 on the arm: the dense
# solution is then ~1e-10 .. 1e-9 relative from the QR least-squares one, the Riccati one ~1e-13).
CHECK_TOL = 1e-8


def _problem(N: int, profile=None):
    from npgmv_jax.control import NPGMVParams
    from npgmv_jax.model import control_weighting_static, error_weighting_static, no_disturbance
    from npgmv_jax.plants.arm import arm_model, arm_nominal
    from npgmv_jax.predictor import sizes_of
    from npgmv_jax.profiles import connection_matrix, validate_profile

    model = arm_model(0.01)
    prof = validate_profile([list(r) for r in profile], N) if profile else None
    T = connection_matrix(prof, 2, incremental=True) if prof else np.eye((N + 1) * 2)
    nv = T.shape[1] // 2
    params = NPGMVParams(
        arm_nominal(jnp.float64),
        error_weighting_static(100.0 * np.eye(2), jnp.float64),
        control_weighting_static(np.zeros((2, 2)), dtype=jnp.float64),
        jnp.full((nv, 2), 0.1),
        no_disturbance(2, 2, jnp.float64),
        1e-6 * jnp.eye(2),
        jnp.ones(2),
    )
    return model, params, sizes_of(model, params, 1), T


def _inputs(N: int, B: int, seed: int = 0):
    from npgmv_jax.predictor import Signals

    rng = np.random.default_rng(seed)
    N1 = N + 1
    r = np.radians([30.0, -40.0]) + 0.1 * rng.standard_normal((max(B, 1), N1, 2))
    sig = Signals(
        r=jnp.asarray(r),
        p=jnp.zeros((max(B, 1), N1, 0)),
        d=jnp.zeros((max(B, 1), N1, 2)),
        dm=jnp.zeros((max(B, 1), N1, 2)),
        d0=jnp.zeros((max(B, 1), N1, 4)),
    )
    x = np.concatenate(
        [rng.uniform(-1, 1, (max(B, 1), 2)), rng.normal(0, 2, (max(B, 1), 2))], axis=1
    )
    x = jnp.asarray(np.concatenate([x, rng.normal(0, 5, (max(B, 1), 2))], axis=1))
    du0 = jnp.asarray(rng.normal(0, 1, (max(B, 1), N1, 2)))
    return x, du0, sig


def _solvers(model, params, sz, T):
    from jax.scipy.linalg import cho_factor, cho_solve

    from npgmv_jax.predictor import predict_horizon, predict_matrices
    from npgmv_jax.riccati import move_plan, solve_special_riccati

    plan = move_plan(T, model.m)
    Tj = jnp.asarray(T)
    ident = T.shape[0] == T.shape[1]
    lam2 = params.lam.reshape(-1) ** 2
    F0 = params.Fc.F0

    def dense_solve(pred):
        N1 = pred.Dt.shape[0]
        YT = pred.YP if ident else pred.YP @ Tj
        dt = pred.Dt.reshape(-1)
        TF = jnp.kron(jnp.eye(N1, dtype=F0.dtype), F0)
        M = YT.T @ YT + (TF if ident else Tj.T @ TF @ Tj) + jnp.diag(lam2)
        b = YT.T @ dt
        V = -cho_solve(cho_factor(M), b)
        res = jnp.linalg.norm(M @ V + b)
        dU = V if ident else Tj @ V
        ep = pred.Dt + (pred.YP @ dU).reshape(N1, -1)
        y = pred.y_free + (pred.Gy @ dU).reshape(N1, -1)
        return V, ep, y, res

    def riccati_solve(hm, x):
        s = solve_special_riccati(hm, x, params.lam, params.Fc, jnp.zeros(0), plan, symmetric=True)
        return s.V, s.ep, s.y, s.residual

    def dense(x, du0, sig):
        return dense_solve(predict_horizon(model, params, sz, 1, x, du0, sig))

    def riccati(x, du0, sig):
        return riccati_solve(predict_matrices(model, params, sz, 1, x, du0, sig), x)

    def pred_dense(x, du0, sig):
        return predict_horizon(model, params, sz, 1, x, du0, sig)

    def pred_ric(x, du0, sig):
        return predict_matrices(model, params, sz, 1, x, du0, sig), x

    return dict(dense=dense, riccati=riccati), (pred_dense, dense_solve, pred_ric, riccati_solve)


def _compile(fn, B, *args):
    f = fn if B == 1 else jax.vmap(fn)
    t = time.perf_counter()
    comp = jax.jit(f).lower(*args).compile()
    return comp, time.perf_counter() - t


def _cases(N, B, profile=None):
    """Compiled cases for one (N, B): full (prediction + solve) and solve-only, both methods."""
    model, params, sz, T = _problem(N, profile)
    x, du0, sig = _inputs(N, B)
    if B == 1:
        x, du0 = x[0], du0[0]
        sig = jax.tree_util.tree_map(lambda a: a[0], sig)
    full, (pred_d, solve_d, pred_r, solve_r) = _solvers(model, params, sz, T)
    cases, compile_s = {}, {}
    for name, fn in full.items():
        cases[name], compile_s[name] = _compile(fn, B, x, du0, sig)
        cases[name] = (cases[name], (x, du0, sig))
    # solve only, from the precomputed prediction
    vm = (lambda f: f) if B == 1 else jax.vmap
    pred = jax.jit(vm(pred_d))(x, du0, sig)
    hm_x = jax.jit(vm(pred_r))(x, du0, sig)
    c, compile_s["dense_solve"] = _compile(solve_d, B, pred)
    cases["dense_solve"] = (c, (pred,))
    c, compile_s["riccati_solve"] = _compile(solve_r, B, *hm_x)
    cases["riccati_solve"] = (c, hm_x)
    # equality check on this case's inputs
    Vd = np.asarray(cases["dense"][0](x, du0, sig)[0])
    Vr = np.asarray(cases["riccati"][0](x, du0, sig)[0])
    scale = max(1.0, float(np.max(np.abs(Vd))))
    err = float(np.max(np.abs(Vd - Vr)))
    if not err <= CHECK_TOL * scale:
        raise RuntimeError(
            f"N = {N}, B = {B}: Riccati != dense: {err:.3e} > {CHECK_TOL} * {scale:.3g}"
        )
    return cases, compile_s, err / scale


def _timed(cases: dict, repeats: int, min_s: float = 0.02) -> dict:
    """``{case: (median wall s, median process CPU s)}`` per call, cases in turn each repeat.

    The process CPU time (all threads of this process) is the steadier figure on a machine
    shared with other processes: time slices lost to them do not count.
    """
    inner = {}
    for k, (fn, args) in cases.items():
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        inner[k] = max(1, int(min_s / max(time.perf_counter() - t, 1e-6)))
    wall, cpu = {k: [] for k in cases}, {k: [] for k in cases}
    for _ in range(repeats):
        for k, (fn, args) in cases.items():
            t, c = time.perf_counter(), time.process_time()
            for _ in range(inner[k]):
                out = fn(*args)
            jax.block_until_ready(out)
            wall[k].append((time.perf_counter() - t) / inner[k])
            cpu[k].append((time.process_time() - c) / inner[k])
    return {k: (float(np.median(wall[k])), float(np.median(cpu[k]))) for k in cases}


def run(quick: bool = False, horizons=None, batches=BATCHES, progress=print) -> dict:
    """Measure; returns the results dictionary (see the module docstring)."""
    jax.config.update("jax_enable_x64", True)
    from benchmarks.numpy_ref import limit_blas_threads

    limit_blas_threads(1)  # as in ``npgmv bench`` (jaxlib's CPU LAPACK kernels use SciPy's)
    horizons = tuple(horizons or (QUICK_HORIZONS if quick else HORIZONS))
    reps = (QUICK if quick else FULL)["repeats"]
    mask = os.sched_getaffinity(0)
    core = {min(mask)}
    all_cases, meta = {}, {}
    specs = [(N, B, None) for N in horizons for B in batches]
    if 40 in horizons:
        specs += [(40, B, STUDY_PROFILE) for B in batches]
    for N, B, prof in specs:
        key = f"N{N}_B{B}" + ("_study_profile" if prof else "")
        progress(f"compile {key}")
        cases, comp, rel_err = _cases(N, B, prof)
        meta[key] = dict(N=N, batch=B, profile=prof, compile_s=comp, rel_err=rel_err)
        for name, c in cases.items():
            all_cases[(key, name)] = c
    out = {k: dict(v) for k, v in meta.items()}
    for label, cpus in (("pinned", core), ("unpinned", mask)):
        pin_threads(cpus)
        progress(f"timing {label} ({len(cpus)} cpus)")
        # the cases of one (N, B) side by side; (N, B) groups one after the other
        for key in meta:
            group = {name: c for (k, name), c in all_cases.items() if k == key}
            t = _timed(group, reps)
            for name, (sec, cpu) in t.items():
                out[key][f"{label}_{name}_us"] = sec * 1e6
                out[key][f"{label}_{name}_cpu_us"] = cpu * 1e6
            for sfx, j in (("", 0), ("_cpu", 1)):
                out[key][f"{label}_speedup{sfx}"] = t["dense"][j] / t["riccati"][j]
                out[key][f"{label}_solve_speedup{sfx}"] = (
                    t["dense_solve"][j] / t["riccati_solve"][j]
                )
    pin_threads(mask)
    crossover = {}
    for label in ("pinned", "unpinned"):
        for sfx in ("", "_cpu"):
            for B in batches:
                faster = [
                    meta[k]["N"]
                    for k in meta
                    if meta[k]["batch"] == B
                    and not meta[k]["profile"]
                    and out[k][f"{label}_speedup{sfx}"] > 1
                ]
                crossover[f"{label}{sfx}_B{B}"] = min(faster) if faster else None
    return dict(
        machine=dict(
            platform=platform.platform(),
            cpus=len(mask),
            jax=jax.__version__,
            backend=jax.default_backend(),
        ),
        dtype="float64",
        repeats=reps,
        cases=out,
        smallest_N_where_riccati_is_faster=crossover,
    )


def render(res: dict) -> str:
    lines = [
        "| case | pinned dense µs | pinned riccati µs | speedup | solve-only speedup | "
        "unpinned dense µs | unpinned riccati µs | speedup | solve-only speedup |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key, c in res["cases"].items():
        row = [key]
        for lab in ("pinned", "unpinned"):
            row += [
                f"{c[f'{lab}_dense_us']:.1f}",
                f"{c[f'{lab}_riccati_us']:.1f}",
                f"{c[f'{lab}_speedup']:.2f}",
                f"{c[f'{lab}_solve_speedup']:.2f}",
            ]
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    lines.append(f"smallest N where Riccati is faster: {res['smallest_N_where_riccati_is_faster']}")
    lines.append("")
    lines.append("process CPU time per call (µs), dense / riccati (speedup):")
    for key, c in res["cases"].items():
        cells = [
            f"{lab} {c[f'{lab}_dense_cpu_us']:.0f} / {c[f'{lab}_riccati_cpu_us']:.0f} "
            f"({c[f'{lab}_speedup_cpu']:.2f})"
            for lab in ("pinned", "unpinned")
        ]
        lines.append(f"- {key}: " + "; ".join(cells))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# The wired step

STEP_HORIZONS = (10, 20, 40, 60)
STEP_SOLVERS = ("special", "cholesky", "riccati", "riccati_lu")


def _step_case(N: int, B: int, solver: str, profile=None, seed: int = 0):
    """``(compiled step, args, controller)`` for one solver at (N, B): B different controller
    states (random estimates, previous plans and observations), the arm's reference windows."""
    from npgmv_jax.control import make_npgmv
    from npgmv_jax.model import error_weighting_static
    from npgmv_jax.plants.arm import arm_model, arm_nominal

    model = arm_model(0.01)
    prof = [list(r) for r in profile] if profile else None
    ctrl = make_npgmv(model, horizon=N, delay=1, beta=1, profile=prof, solver=solver)
    params = ctrl.make_params(
        arm_nominal(jnp.float64), Pc=error_weighting_static(100.0 * np.eye(2)), lam=0.1, Rf=1e-6
    )
    rng = np.random.default_rng(seed)
    L, nb = ctrl.preview_length, max(B, 1)
    states = []
    for _ in range(nb):
        s = ctrl.init(params, x0_hat=jnp.asarray(rng.uniform(-0.5, 0.5, 4) * [1, 1, 4, 4]))
        plan = jnp.asarray(rng.normal(0, 1, s.du0_plan.shape))
        states.append(s._replace(du0_plan=plan))
    state = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *states)
    obs = jnp.asarray(rng.uniform(-0.5, 0.5, (nb, 2)))
    r = np.radians([30.0, -40.0]) + 0.1 * rng.standard_normal((nb, 1, 2))
    ref = jnp.asarray(np.broadcast_to(r, (nb, L, 2)).copy())
    if B == 1:
        args = jax.tree_util.tree_map(lambda a: a[0], (state, obs, ref))
        fn = ctrl.step
    else:
        args = (state, obs, ref)
        fn = jax.vmap(ctrl.step, in_axes=(None, 0, 0, 0))
    comp, t_c = _compile(lambda p, *a: fn(p, *a), 1, params, *args)
    return comp, (params, *args), t_c


def run_step(quick: bool = False, horizons=None, batches=BATCHES, progress=print) -> dict:
    """The wired step, dense against Riccati; returns the results dictionary."""
    jax.config.update("jax_enable_x64", True)
    from benchmarks.numpy_ref import limit_blas_threads

    limit_blas_threads(1)
    horizons = tuple(horizons or STEP_HORIZONS)
    reps = (QUICK if quick else FULL)["repeats"]
    mask = os.sched_getaffinity(0)
    core = {min(mask)}
    groups, meta = {}, {}
    specs = [(N, B, None) for N in horizons for B in batches]
    if 40 in horizons:
        specs += [(40, B, STUDY_PROFILE) for B in batches]
    for N, B, prof in specs:
        key = f"N{N}_B{B}" + ("_study_profile" if prof else "")
        cases, comp = {}, {}
        for solver in STEP_SOLVERS:
            progress(f"compile {key} {solver}")
            c, args, comp[solver] = _step_case(N, B, solver, prof)
            cases[solver] = (c, args)
        u_ref = np.asarray(cases["special"][0](*cases["special"][1])[0])
        scale = max(1.0, float(np.max(np.abs(u_ref))))
        errs = {}
        for solver, (c, args) in cases.items():
            u, _, d = c(*args)
            errs[solver] = float(np.max(np.abs(np.asarray(u) - u_ref))) / scale
            if not errs[solver] <= CHECK_TOL:
                raise RuntimeError(f"{key}: {solver} != special: {errs[solver]:.3e} relative")
        groups[key] = cases
        meta[key] = dict(N=N, batch=B, profile=prof, compile_s=comp, rel_err_vs_special=errs)
    out = {k: dict(v) for k, v in meta.items()}
    for label, cpus in (("pinned", core), ("unpinned", mask)):
        pin_threads(cpus)
        progress(f"timing {label} ({len(cpus)} cpus)")
        for key, cases in groups.items():
            t = _timed(cases, reps)
            for name, (sec, cpu) in t.items():
                out[key][f"{label}_{name}_us"] = sec * 1e6
                out[key][f"{label}_{name}_cpu_us"] = cpu * 1e6
            for name in STEP_SOLVERS:
                out[key][f"{label}_speedup_{name}"] = t["special"][0] / t[name][0]
    pin_threads(mask)
    crossover = {}
    for label in ("pinned", "unpinned"):
        for solver in ("riccati", "riccati_lu"):
            for B in batches:
                faster = [
                    meta[k]["N"]
                    for k in meta
                    if meta[k]["batch"] == B
                    and not meta[k]["profile"]
                    and out[k][f"{label}_speedup_{solver}"] > 1
                ]
                crossover[f"{label}_{solver}_B{B}"] = min(faster) if faster else None
    return dict(
        mode="step",
        machine=dict(
            platform=platform.platform(),
            cpus=len(mask),
            jax=jax.__version__,
            backend=jax.default_backend(),
            loadavg=list(os.getloadavg()),
        ),
        dtype="float64",
        repeats=reps,
        solvers=list(STEP_SOLVERS),
        cases=out,
        smallest_N_where_faster_than_special=crossover,
    )


def render_step(res: dict) -> str:
    sol = res["solvers"]
    lines = [
        "wired step µs (median wall) and speedup over special, " + ", ".join(sol),
        "",
        "| case | affinity | "
        + " | ".join(f"{s} µs" for s in sol)
        + " | "
        + " | ".join(f"{s} speedup" for s in sol[1:])
        + " |",
        "|---|---|" + "---|" * (2 * len(sol) - 1),
    ]
    for key, c in res["cases"].items():
        for lab in ("pinned", "unpinned"):
            row = [key, lab] + [f"{c[f'{lab}_{s}_us']:.1f}" for s in sol]
            row += [f"{c[f'{lab}_speedup_{s}']:.2f}" for s in sol[1:]]
            lines.append("| " + " | ".join(row) + " |")
    lines += ["", f"smallest N where faster: {res['smallest_N_where_faster_than_special']}"]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_out")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--horizons", default=None, help="comma-separated N values")
    ap.add_argument("--batches", default=None, help="comma-separated batch sizes (default 1,64)")
    ap.add_argument("--mode", choices=("step", "parts"), default="step")
    a = ap.parse_args(argv)
    hz = tuple(int(s) for s in a.horizons.split(",")) if a.horizons else None
    bs = tuple(int(s) for s in a.batches.split(",")) if a.batches else BATCHES
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.mode == "step":
        res = run_step(quick=a.quick, horizons=hz, batches=bs)
        (out / "bench_riccati_step.json").write_text(json.dumps(res, indent=2))
        print(render_step(res))
    else:
        res = run(quick=a.quick, horizons=hz, batches=bs)
        (out / "bench_riccati.json").write_text(json.dumps(res, indent=2))
        print(render(res))
    return res


if __name__ == "__main__":
    main()
