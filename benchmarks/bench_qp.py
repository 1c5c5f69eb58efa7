"""Benchmark: the npgmv_jax interior-point QP vs qpax on typical constrained NPGMV problems.

Problem family (one per batch element): nV = 20 moves (m = 2 inputs, N + 1 = 10 samples, a move
every sample, beta = 0), cost ||M V + b||^2 with a special-form M (not symmetric), rows built by
``constraint_rows`` without deduplication: 40 box rows (20 on u, 20 on the moves V) and 20 rate
rows (Δu). About a third of the rows are active at the solution.

Solvers timed (jit + vmap, after a warm-up call; median of repeats):
- ``ipm``: ``npgmv_jax.qp.solve_qp``, cold start;
- ``ipm_warm``: the same, warm-started from the solution of a perturbed problem (x and y);
- ``qpax``: ``qpax.solve_qp`` (explicit PDIP backend) on the doubled one-sided rows, tolerance
  ``--qpax-tol`` (1e-8) and ``--iters`` (30) iterations at most;
- ``qpax_fixed``: qpax with exactly ``--qpax-iters`` (12) iterations, about the least that reaches
  1e-9 in x on this family. qpax's own test uses absolute KKT residuals with slacks floored at
  sqrt(eps) ~ 1.5e-8, so at ``tol <= 1e-7`` it almost never reports convergence and runs to
  ``max_iter``; at 1e-5 it stops early but only 1e-3 accurate in x.

Timings are the minimum over repeats (the least disturbed by other load on a shared machine).

Accuracy of each against OSQP (eps 1e-10, polished) on the first 16 problems is reported too.

    python benchmarks/bench_qp.py --out bench_qp.json [--batches 1 64 1024] [--float32]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from npgmv_jax.constraints import constraint_rows, make_limits
from npgmv_jax.profiles import connection_matrix
from npgmv_jax.qp import solve_qp, solve_qp_qpax

M_IN, N1 = 2, 10  # inputs, samples N + 1 (nV = 20)


def make_problems(n: int, seed: int = 0):
    """``n`` problems: (H, g, G, lo, hi) stacked, plus a perturbed copy of g for warm starts."""
    rng = np.random.default_rng(seed)
    T = connection_matrix(None, M_IN, horizon=N1 - 1)
    lim = make_limits(
        M_IN, 0, u_min=-1.0, u_max=1.0, du_min=-0.3, du_max=0.3, v_min=-1.2, v_max=1.2
    )
    nV = T.shape[1]
    mask = np.kron(np.tril(np.ones((N1, N1))), np.ones((M_IN, M_IN)))
    F = np.kron(0.3 * np.eye(N1) + 0.1 * np.eye(N1, k=-1), np.eye(M_IN))
    out = {k: [] for k in ("H", "g", "g2", "G", "lo", "hi")}
    for _ in range(n):
        Y = 0.5 * rng.standard_normal((N1 * M_IN, N1 * M_IN)) * mask
        M = T.T @ (Y.T @ Y + F) @ T + 0.01 * np.eye(nV)
        b = T.T @ (Y.T @ (3.0 * rng.standard_normal(N1 * M_IN)))
        u_prev = 0.3 * rng.standard_normal(M_IN)
        hard, _ = constraint_rows(lim, T, 0, u_prev, M_IN, dedupe=False)
        out["H"].append(M.T @ M)
        out["g"].append(M.T @ b)
        out["g2"].append(M.T @ (b + 0.05 * np.abs(b).mean() * rng.standard_normal(nV)))
        out["G"].append(np.asarray(hard.G))
        out["lo"].append(np.asarray(hard.lo))
        out["hi"].append(np.asarray(hard.hi))
    return {k: np.stack(v) for k, v in out.items()}


def osqp_reference(H, g, G, lo, hi):
    import osqp
    import scipy.sparse as sp

    prob = osqp.OSQP()
    prob.setup(
        sp.csc_matrix(np.triu(H)), g, sp.csc_matrix(G), lo, hi, eps_abs=1e-10, eps_rel=1e-10,
        polishing=True, max_iter=200_000, verbose=False,
    )  # fmt: skip
    return prob.solve(raise_error=False).x


def timeit(fn, args, repeats):
    jax.block_until_ready(fn(*args))  # compile + warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return min(times), statistics.median(times)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="path of the JSON results")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    ap.add_argument("--float32", action="store_true", help="run in float32 (default float64)")
    ap.add_argument("--qpax-tol", type=float, default=1e-8)
    ap.add_argument("--iters", type=int, default=30)
    ap.add_argument("--qpax-iters", type=int, default=12)
    args = ap.parse_args(argv)
    if not args.float32:
        jax.config.update("jax_enable_x64", True)
    dtype = jnp.float32 if args.float32 else jnp.float64

    nmax = max(args.batches)
    P = make_problems(max(nmax, 16))
    cast = {k: jnp.asarray(v, dtype) for k, v in P.items()}

    ipm = jax.jit(jax.vmap(lambda H, g, G, lo, hi: solve_qp(H, g, G, lo, hi, iters=args.iters)))
    ipm_warm = jax.jit(
        jax.vmap(lambda H, g, G, lo, hi, x, y: solve_qp(H, g, G, lo, hi, x, y, iters=args.iters))
    )
    qpx = jax.jit(
        jax.vmap(lambda H, g, G, lo, hi: solve_qp_qpax(H, g, G, lo, hi, iters=args.iters,
                                                        tol=args.qpax_tol))
    )  # fmt: skip
    qpx_fixed = jax.jit(
        jax.vmap(lambda H, g, G, lo, hi: solve_qp_qpax(H, g, G, lo, hi, iters=args.qpax_iters,
                                                        tol=1e-30))
    )  # fmt: skip
    names = ("ipm", "ipm_warm", "qpax", "qpax_fixed")

    # warm-start data: solutions of the unperturbed problems; timed problems use g2
    x0, info0 = ipm(*(cast[k] for k in ("H", "g", "G", "lo", "hi")))

    # accuracy against OSQP on 16 problems (of the perturbed family, as timed)
    k16 = slice(0, 16)
    sub = [cast[k][k16] for k in ("H", "g2", "G", "lo", "hi")]
    xa, ia = ipm(*sub)
    xw, iw = ipm_warm(*sub, x0[k16], info0.y[k16])
    xq, cq, itq = qpx(*sub)
    xf, _, itf = qpx_fixed(*sub)
    acc = {name: [] for name in names}
    for i in range(16):
        H, g, G, lo, hi = (P[k][i] for k in ("H", "g2", "G", "lo", "hi"))
        xo = osqp_reference(H, g, G, lo, hi)
        fo = 0.5 * xo @ H @ xo + g @ xo
        for name, x in (
            ("ipm", xa[i]),
            ("ipm_warm", xw[i]),
            ("qpax", xq[i]),
            ("qpax_fixed", xf[i]),
        ):
            x = np.asarray(x, np.float64)
            f = 0.5 * x @ H @ x + g @ x
            Gx = G @ x
            viol = float(np.max(np.maximum(np.maximum(lo - Gx, Gx - hi), 0.0)))
            acc[name].append((abs(f - fo) / (1 + abs(fo)), float(np.abs(x - xo).max()), viol))
    active = float(np.mean(np.abs(np.asarray(ia.y)) > 1e-6 * np.abs(np.asarray(ia.y)).max()))
    accuracy = {
        name: {
            "max_rel_objective_error": max(a[0] for a in v),
            "max_abs_x_error": max(a[1] for a in v),
            "max_row_violation": max(a[2] for a in v),
        }
        for name, v in acc.items()
    }
    accuracy["ipm"]["iterations_max"] = int(ia.iterations.max())
    accuracy["ipm_warm"]["iterations_max"] = int(iw.iterations.max())
    accuracy["qpax"]["iterations_max"] = int(itq.max())
    accuracy["qpax"]["converged_fraction"] = float(np.mean(np.asarray(cq)))
    accuracy["qpax_fixed"]["iterations_max"] = int(itf.max())
    accuracy["active_row_fraction"] = active

    results = []
    for B in args.batches:
        sl = slice(0, B)
        data = [cast[k][sl] for k in ("H", "g2", "G", "lo", "hi")]
        reps = 50 if B <= 64 else 7
        row = {"batch": B}
        for name, fn, a in (
            ("ipm", ipm, data),
            ("ipm_warm", ipm_warm, data + [x0[sl], info0.y[sl]]),
            ("qpax", qpx, data),
            ("qpax_fixed", qpx_fixed, data),
        ):
            t, t_med = timeit(fn, a, reps)
            row[name] = {"seconds": t, "seconds_median": t_med, "steps_per_s": B / t}
        results.append(row)
        cols = "  ".join(f"{n} {row[n]['steps_per_s']:9.0f}" for n in names)
        print(f"batch {B:5d} (steps/s): {cols}")
    print("accuracy vs OSQP (16 problems):")
    for name in names:
        print(f"  {name:9s}", {k: f"{v:.2e}" for k, v in accuracy[name].items()})
    report = {
        "problem": {"nV": M_IN * N1, "rows": 60, "box_rows": 40, "rate_rows": 20},
        "dtype": str(jnp.dtype(dtype)),
        "iters": args.iters,
        "qpax_tol": args.qpax_tol,
        "qpax_fixed_iters": args.qpax_iters,
        "device": str(jax.devices()[0]),
        "platform": platform.platform(),
        "jax": jax.__version__,
        "results": results,
        "accuracy_vs_osqp": accuracy,
    }
    with open(args.out, "w") as f:
        json.dump(report, f, indent=2)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
