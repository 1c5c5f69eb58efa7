"""The Markdown report of :mod:`benchmarks.bench_constrained` (``render_markdown(res)``: the
batched table, the checks, the multiplier warm start and the unbatched latency table)."""

from __future__ import annotations

from pathlib import Path


def _f(x, nd=0):
    return f"{x:,.{nd}f}"


def render_markdown(res: dict, level: int = 1) -> str:
    """The report of one :func:`benchmarks.bench_constrained.run` result (``level``: heading)."""
    from benchmarks.bench_constrained import COMPACT, EQ_TOL

    h = "#" * level
    c, pool = res["controllers"], res["pool"]
    probs = [r["problems"] for r in res["batched"]]
    md = [
        f"{h} Constrained vs unconstrained NPGMV control step, batched (float64)",
        "",
        f"Robot-arm controllers of `{Path(res['config']).name}`: N = {c['horizon']}, k = "
        f"{c['delay']}, profile {c['profile']} ({c['moves']} moves x {c['inputs']} joints), "
        f"torque rate limit "
        f"±{c['rate_limit']:g} N m per sample in the QP (iters {c['qp_options'].get('iters')}, "
        f"tol {c['qp_options'].get('tol')}). Inputs: states of {pool['seeds']} nominal closed "
        f"loops x {pool['steps']} steps ({pool['size']} problems); the QP was needed on "
        f"{pool['qp_needed']} ({100 * pool['qp_needed_share']:.1f}%) of them (mean "
        f"{pool['qp_iterations_mean_active']:.1f}, max {pool['qp_iterations_max']} "
        f"interior-point iterations). Median of {res['plan']['repeats']} repeats, "
        f"all cases timed in turn; `{res['machine']['backend']}`, "
        f"{res['machine']['cpu_count']} CPUs, load {res['machine']['loadavg'][0]:.1f}.",
        "",
        "| batch | constrained steps/s | unconstrained steps/s | unconstrained / constrained "
        f"| constrained, QP compacted ({res.get('compact', COMPACT):g} of the batch) steps/s "
        "| cost ratio compacted / unconstrained "
        "| QP needed | unconstrained first move > limit | QP iters mean / max | QP status "
        "| compile s (con / unc) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["batched"]:
        p = r["problems"]
        stat = ", ".join(f"{k}: {v}" for k, v in p["qp_status_counts"].items())
        md.append(
            f"| {r['batch']} | {_f(r['constrained']['steps_per_s'])} | "
            f"{_f(r['unconstrained']['steps_per_s'])} | "
            f"{r['ratio_unconstrained_over_constrained']:.1f} | "
            + (
                f"{_f(r['constrained_compact']['steps_per_s'])} | {r['cost_ratio_compact']:.2f} | "
                if "constrained_compact" in r
                else "– | – | "
            )
            + f"{p['qp_needed']} / "
            f"{p['problems']} ({100 * p['qp_needed_share']:.0f}%) | "
            f"{p['unconstrained_first_move_breaks_limit']} | "
            f"{p['qp_iterations_mean_active']:.1f} / {p['qp_iterations_max']} | {stat} | "
            f"{r['compile_s']['constrained']:.1f} / {r['compile_s']['unconstrained']:.1f} |"
        )
    md += [
        "",
        "`jax.jit(jax.vmap(ctrl.step))` over different (state, observation, reference "
        "window) triples; batch 1 is a problem where the limit binds. Under `vmap` the "
        "`lax.cond` that skips the QP becomes a select (both branches run) and the QP's "
        "`while_loop` runs until the slowest lane converges, so every lane pays for the QP; "
        "the QP iterations are those of the lanes that needed it. QP status 0 = solved (or not "
        "needed). `QP needed`: the special-form solution broke a rate row somewhere in the "
        "plan; `first move > limit`: the unconstrained controller's applied move would.",
        "",
        f"Checks (every batch): constrained == unconstrained to {EQ_TOL:g} N m where no "
        f"limit is active (max |Δu| {max(p['max_abs_u_diff_inactive'] for p in probs):.1e}; "
        f"where one is: up to {max(p['max_abs_u_diff_active'] for p in probs):.1f} N m), the "
        f"QP run wherever the unconstrained first move breaks the limit, max hard violation "
        f"{max(p['max_hard_violation'] for p in probs):.1e}, max constrained rate "
        f"{max(p['max_rate_constrained'] for p in probs):.6f} N m per sample.",
        "",
        (
            "Multiplier warm start (`qp_options` `warm_multipliers`), the recorded loops again: "
            f"{res['warm_multipliers']['qp_iterations_total_warm_multipliers']} QP iterations "
            f"against {res['warm_multipliers']['qp_iterations_total_moves_only']} with the "
            f"moves only ({res['warm_multipliers']['qp_steps_warm_multipliers']} / "
            f"{res['warm_multipliers']['qp_steps_moves_only']} steps needing the QP), applied "
            f"controls within {res['warm_multipliers']['max_abs_u_prev_diff']:.1e} N m."
            if "warm_multipliers" in res
            else ""
        ),
        "",
        "| unbatched `jax.jit(ctrl.step)` | median µs | min µs | QP iterations | compile s |",
        "|---|---|---|---|---|",
    ]
    for r in res["unbatched"]:
        md.append(
            f"| {r['case']} | {_f(r['median_us'])} | {_f(r['min_us'])} | "
            f"{r['qp_iterations']} | {r['compile_s']:.1f} |"
        )
    md.append("")
    return "\n".join(md)
