"""The markdown report and the scaling figure of ``npgmv bench`` (:mod:`benchmarks.run`).

``render_markdown(res)`` turns the sections of ``bench.json`` into ``bench.md`` (one table per
section, with the notes that say how each figure was measured); ``plot_scaling(res, path)``
draws cost per sample-step against N and the state size beside the analytic flop count.
"""

from __future__ import annotations

from pathlib import Path

from benchmarks import bench_constrained as bc

__all__ = ["FLOP_NOTES", "plot_scaling", "render_markdown"]

FLOP_NOTES = """Flop count (multiply-add = 2; n0 = 4, m = r = 2, n = n0 + nd + m, nf = n0 + nd,
N1 = N + 1, nV = N1 m), of the algorithm as the engine runs it:
- `model_eval_zoh`: N1 + k + 1 evaluations of the arm matrices with the structured ZOH
  (2x2 products of 12 flops: G, 6 Paterson-Stockmeyer, 2, 8 masked-doubling, 2; + ~120);
  `essential` drops the 4 masked doublings (not needed at these speeds);
- `kalman`: Joseph-form update and covariance time update, ~8 nf^3 + 8 nf^2 rm;
- `k_step`: 2 k (n^2 + n m);
- `yp_recursion`: per horizon step [A; Cpa; C] times [X | xf | xb]: 2 N1 (n + 2r) n (nV + 2)
  (`essential`: half of the X part, the upper column blocks of X are zero);
- `normal_equations`: Gram Y_P'Y_P, Y_P'Dt and the residual: 2 N1 r nV^2 + 4 N1 r nV + 2 nV^2
  (`essential`: the triangular, symmetric Gram only, N1 r nV^2 / 3);
- `cholesky_solve`: nV^3 / 3 + 2 nV^2;  `rk4_plant`: 4 substeps right-hand sides of ~70 flops."""


def _fmt(x, nd=0):
    if x is None:
        return "-"
    if isinstance(x, float):
        if x != 0 and (abs(x) < 1e-3 or abs(x) >= 1e7):
            return f"{x:.2e}"
        return f"{x:,.{nd}f}"
    return str(x)


def _table(headers, rows) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def _pair(r, a, b, digits=0):
    return f"{_fmt(r.get(a), digits)} / {_fmt(r.get(b), digits)}"


def _latency_cells(r) -> list:
    """One row of the latency table (missing entries shown as -)."""
    ratio = None
    if r.get("pinned_median_us") and r.get("lean_pinned_median_us"):
        ratio = r["pinned_median_us"] / r["lean_pinned_median_us"]
    return [
        r["N"],
        r["dtype"],
        _pair(r, "compile_s", "lean_compile_s", 2),
        _pair(r, "latency_median_us", "pinned_median_us"),
        _pair(r, "latency_p90_us", "pinned_p90_us"),
        _pair(r, "lean_median_us", "lean_pinned_median_us"),
        _pair(r, "lean_p90_us", "lean_pinned_p90_us"),
        _pair(r, "dispatch_floor_median_us", "dispatch_floor_pinned_median_us"),
        _pair(r, "dispatch_floor_lean_median_us", "dispatch_floor_lean_pinned_median_us"),
        _fmt(ratio, 2),
    ]


def render_markdown(res: dict) -> str:
    md = [f"# npgmv bench ({'quick' if res['quick'] else 'full'})", ""]
    m = res["machine"]
    md.append(
        f"Machine: {m['platform']}, {m['cpu_count']} CPUs, backend {m['backend']}, jax "
        f"{m['jax']}, load average at start {m['loadavg_start'][0]:.1f} / at end "
        f"{res['loadavg_end'][0]:.1f}. Total run {res['total_s']:.0f} s. Throughput is "
        "sample-steps/s (one controller step + one RK4 plant sample); `cpu` columns use "
        "process CPU time (less sensitive to other load)."
    )
    pk = res["peak"]
    md += [
        "",
        "## Peak (jitted matmul)",
        "",
        _table(
            ["dtype", "n", "GFLOP/s (wall)", "GFLOP/s (per CPU-s)"],
            [
                [d, v["n"], _fmt(v["gflops"], 1), _fmt(v["gflops_per_cpu_second"], 1)]
                for d, v in pk.items()
            ],
        ),
    ]
    md += ["", "## Single control step at batch 1 (`jax.jit(ctrl.step)` and the lean step)", ""]
    md += [_table(
        [
            "N",
            "dtype",
            "compile s (full / lean)",
            "full median µs (unpinned / pinned)",
            "full p90 µs (unpinned / pinned)",
            "lean median µs (unpinned / pinned)",
            "lean p90 µs (unpinned / pinned)",
            "dispatch floor µs full (unpinned / pinned)",
            "dispatch floor µs lean (unpinned / pinned)",
            "full / lean (pinned)",
        ],
        [_latency_cells(r) for r in res["latency"]],
    )]  # fmt: skip
    load = res["latency"][0].get("loadavg") if res["latency"] else None
    md += [
        "",
        "Timed inside closed loops driven from Python (the compiled step, then a jitted RK4 "
        "plant sample), one loop per step, the two advanced in turn in blocks of 50 samples; "
        "unpinned in the bench's process, pinned in a fresh process pinned to one core before "
        "JAX starts (`benchmarks/latency.py` says why). `full`: "
        "`jax.jit(ctrl.step).lower(...).compile()` with the full pytrees; `lean`: "
        "`npgmv_jax.control.lean.compile_step` (packed params and state, only u, the state and "
        "the health status out; same controls, checked). The dispatch floor is a compiled "
        "no-op with the same argument and result buffers"
        + (f"; load average {load[0]:.1f} at the last row." if load else "."),
    ]
    rows = []
    for r in res["compare"]:
        d = r["max_abs_diff"]
        thr = [t for t in res["throughput"] if t["N"] == r["N"] and t["dtype"] == "float64"]
        best = max(thr, key=lambda t: t["sps"]) if thr else None
        rows.append(
            [
                r["N"],
                f"{r['samples']}x{r['steps']}",
                _fmt(r["numpy_sps"], 0),
                _fmt(r["pyloop_sps"], 0),
                _fmt(r["scan_sps"], 0),
                _fmt(r["scan_sps"] / r["numpy_sps"], 1),
                _fmt(r["scan_sps"] / r["pyloop_sps"], 1),
                _fmt(r["pyloop_sps"] / r["numpy_sps"], 1),
                (
                    f"{_fmt(best['sps'] / r['numpy_sps'], 1)} (batch {best['batch']})"
                    if best
                    else "-"
                ),
                _fmt(r.get("numpy_expm_lu_sps", float("nan")), 0),
                (
                    _fmt(best["sps"] / r["numpy_expm_lu_sps"], 1)
                    if best and "numpy_expm_lu_sps" in r
                    else "-"
                ),
                f"{max(d['y_numpy_vs_scan'], d['y_pyloop_vs_scan']):.1e} / "
                f"{max(d['u_numpy_vs_scan'], d['u_pyloop_vs_scan']):.1e}",
            ]
        )
    md += [
        "",
        "## Three implementations, same work (float64)",
        "",
        "(a) NumPy (`benchmarks/numpy_ref.py`), (b) jitted single-sample step from a Python "
        "loop, (c) `lax.scan` rollout (vmap over the samples). Outputs checked equal before "
        "timing (max |Δy| / max |Δu| over the check run; u up to ~200 N m). NumPy and (b) "
        "loop over samples, so their throughput does not depend on the batch: `best vmap / a` "
        "is the best batched throughput of the next table over NumPy's. (a) runs the same "
        "algorithms as the JAX step (structured 2x2 ZOH, Cholesky); (a') is the NumPy a user "
        "writes first (`scipy.linalg.expm` of the 6x6 ZOH block, LU), checked equal too.",
        "",
        _table(
            [
                "N",
                "samples x steps",
                "(a) NumPy sps",
                "(b) py-loop sps",
                "(c) scan sps",
                "c/a",
                "c/b",
                "b/a",
                "best vmap / a",
                "(a') NumPy expm+LU sps",
                "best vmap / a'",
                "max |Δy| / |Δu|",
            ],
            rows,
        ),
    ]
    rows = []
    best = {}
    for r in res["throughput"]:
        fl = res["flops"][str(r["N"])]
        gf = fl["total"] * r["sps"] / 1e9
        gf_e = fl["essential_total"] * r["sps"] / 1e9
        frac = gf / res["peak"][r["dtype"]]["gflops"]
        rows.append(
            [
                r["N"],
                r["dtype"],
                r["batch"],
                r["steps"],
                _fmt(r["compile_s"], 1),
                _fmt(r["sps"], 0),
                _fmt(r["sps_cpu"], 0),
                _fmt(gf, 2),
                f"{100 * frac:.2f}%",
                _fmt(gf_e, 2),
            ]
        )
        key = (r["N"], r["dtype"])
        best[key] = max(best.get(key, 0.0), r["sps"])
    md += [
        "",
        "## Closed-loop throughput (vmap of the rollout, metrics only)",
        "",
        _table(
            [
                "N",
                "dtype",
                "batch",
                "steps",
                "compile s",
                "sample-steps/s",
                "sps (CPU time)",
                "GFLOP/s",
                "of peak",
                "essential GFLOP/s",
            ],
            rows,
        ),
    ]
    md += [
        "",
        "Batch 1 is the plain jitted rollout (no vmap). GFLOP/s = analytic flops of the "
        "algorithm as the engine runs it x throughput; `essential` counts only the work a "
        "structure-aware implementation needs (see the flop table); peak = the jitted "
        "matmul above.",
    ]
    fl_rows = []
    for N, fl in res["flops"].items():
        t = fl["terms"]
        fl_rows.append(
            [N]
            + [_fmt(float(t[k]), 0) for k in t]
            + [
                _fmt(float(fl["total"]), 0),
                _fmt(float(fl["essential_total"]), 0),
            ]
        )
    md += [
        "",
        "## Analytic flops per sample-step (see `benchmarks.run.flop_count`)",
        "",
        _table(
            ["N"] + list(next(iter(res["flops"].values()))["terms"]) + ["total", "essential"],
            fl_rows,
        ),
    ]
    md += ["", FLOP_NOTES]
    if "constrained" in res:
        md += ["", bc.render_markdown(res["constrained"], level=2)]
    md += [
        "",
        f"## Profile of one control step under vmap (float64, N = {res['profile'][0].get('N', 30)}, batch "
        f"{res['profile'][0]['batch']})",
        "",
        _table(
            ["component", "µs/sample (wall)", "µs/sample (CPU)", "share of step (CPU)"],
            [
                [
                    r["component"],
                    _fmt(r["us_per_sample"], 1),
                    _fmt(r["us_per_sample_cpu"], 1),
                    f"{100 * r['share_of_step_cpu']:.0f}%",
                ]
                for r in res["profile"]
            ],
        ),
    ]
    sc = res["scaling"]
    md += [
        "",
        "## Scaling (float64, µs per sample-step)",
        "",
        _table(
            [
                "case",
                "solver",
                "N",
                "nd",
                "n (augmented)",
                "batch x steps",
                "µs (wall)",
                "µs (CPU)",
                "analytic flops",
                "compile s",
            ],
            [
                [
                    k,
                    r.get("solver", "cholesky"),
                    r["N"],
                    r["nd"],
                    r["n"],
                    f"{r['batch']}x{r['steps']}",
                    _fmt(r["us_per_sample_step"], 1),
                    _fmt(r["us_per_sample_step_cpu"], 1),
                    "-" if r.get("flops") is None else _fmt(float(r["flops"]), 0),
                    _fmt(r["compile_s"], 1),
                ]
                for k in ("vs_N", "vs_state")
                for r in sc[k]
            ],
        ),
    ]
    if sc.get("riccati_speedup_vs_N"):
        md += [
            "",
            "Dense special form (Cholesky) over the O(N) Riccati recursion (`riccati_lu`), the "
            "same closed loop: "
            + ", ".join(f"N = {N}: {v:.2f}x" for N, v in sc["riccati_speedup_vs_N"].items())
            + " (> 1: Riccati faster; `solver: auto` picks it from "
            "`npgmv_jax.control.solvers.RICCATI_MIN_N`); per-sample RMS errors of the two loops "
            "checked equal (largest relative difference "
            + ", ".join(
                f"N = {N}: {v:.1e}" for N, v in sc.get("riccati_max_rel_rms_diff", {}).items()
            )
            + "). Analytic flops: the dense algorithm's.",
        ]
    mem = res["memory"]
    if "error" in mem:
        md += ["", "## Memory", "", f"memory probe failed: {mem['error'][-300:]}"]
    else:
        x = mem["xla"]
        md += [
            "",
            f"## Memory ({mem['batch']}-sample metrics-only run, N = {mem['N']}, "
            f"{mem['steps']} steps, subprocess)",
            "",
            _table(
                [
                    "peak RSS MiB",
                    "after import MiB",
                    "after setup MiB",
                    "after compile MiB",
                    "run increment MiB",
                    "XLA temp MiB",
                    "XLA args+out MiB",
                    "run s",
                ],
                [
                    [
                        _fmt(mem["peak_rss_bytes"] / 2**20, 0),
                        _fmt(mem["rss_after_import_bytes"] / 2**20, 0),
                        _fmt(mem["rss_after_setup_bytes"] / 2**20, 0),
                        _fmt(mem["rss_after_compile_bytes"] / 2**20, 0),
                        _fmt(mem["run_increment_bytes"] / 2**20, 1),
                        _fmt(x["temp_size_in_bytes"] / 2**20, 1),
                        _fmt((x["argument_size_in_bytes"] + x["output_size_in_bytes"]) / 2**20, 2),
                        _fmt(mem["run_wall_s"], 1),
                    ]
                ],
            ),
        ]
    md.append("")
    return "\n".join(md)


def plot_scaling(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = res["scaling"]
    kinds = [("vs_N", "N", "horizon N"), ("vs_state", "n", "augmented state size n")]
    kinds = [k for k in kinds if sc.get(k[0])]  # (the quick plan has no state-size scaling)
    fig, axs = plt.subplots(1, len(kinds) + 1, figsize=(4.4 * (len(kinds) + 1), 3.8))
    for ax, (kind, xk, xl) in zip(axs, kinds, strict=False):
        for solver, mark in (("cholesky", "o"), ("riccati_lu", "^")):
            rows = [r for r in sc[kind] if r.get("solver", "cholesky") == solver]
            if not rows:
                continue
            x = [r[xk] for r in rows]
            lab = "dense" if solver == "cholesky" else "Riccati"
            ax.plot(x, [r["us_per_sample_step"] for r in rows], f"{mark}-", label=f"{lab}, wall")
            ax.plot(
                x, [r["us_per_sample_step_cpu"] for r in rows], f"{mark}--", label=f"{lab}, CPU"
            )
        rows = [r for r in sc[kind] if r.get("flops") is not None]
        ax.set_xlabel(xl)
        ax.set_ylabel("µs per sample-step")
        ax.set_title(f"cost {kind.replace('_', ' ')} (batch {rows[0]['batch']})")
        ax2 = ax.twinx()
        ax2.plot([r[xk] for r in rows], [r["flops"] / 1e3 for r in rows], "k:")
        ax2.set_ylabel("analytic kflop / sample-step (dense, dotted)")
        ax.legend(loc="upper left", fontsize=8)
    ax = axs[-1]
    for N, dname in sorted({(r["N"], r["dtype"]) for r in res["throughput"]}):
        rows = [r for r in res["throughput"] if r["N"] == N and r["dtype"] == dname]
        ax.plot([r["batch"] for r in rows], [r["sps"] for r in rows], "o-", label=f"N={N} {dname}")
    for r in res["compare"]:
        ax.axhline(r["numpy_sps"], ls=":", color="gray")
        ax.text(1, r["numpy_sps"], f" NumPy N={r['N']}", fontsize=7, va="bottom")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("batch (Monte-Carlo samples)")
    ax.set_ylabel("sample-steps/s")
    ax.set_title("throughput vs batch")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
