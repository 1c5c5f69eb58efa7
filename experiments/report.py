"""A study's report: summaries, tables (CSV, Markdown), ``metrics.json``, samples, figures.

Everything is in display units (the plant's channels). Column names carry the unit, e.g.
``rms_error_q1_deg``, ``std_tau1_Nm``. Over Monte-Carlo samples a statistic is reported as the mean
over the non-diverged samples with its std and 5/50/95 percentiles; the diverged fraction is a
column of its own and a diverged controller shows ``diverged`` in the Markdown table, never a
number.
"""

from __future__ import annotations

import io as _pyio
import math
import re
import sys
from pathlib import Path

import numpy as np

from experiments import io

__all__ = ["columns_of", "print_summary", "study_report", "summary", "write_study"]


def _unit_token(unit: str) -> str:
    return re.sub(r"[^A-Za-z0-9]", "", unit) or "1"


def columns_of(plant) -> list[tuple[str, str, int, str]]:
    """``(column, statistic, channel index, label)`` of a study table for ``plant``."""
    cols = []
    for j, c in enumerate(plant.outputs):
        cols.append(
            (
                f"rms_error_{c.name}_{_unit_token(c.shown_unit)}",
                "rms_error",
                j,
                f"RMS err {c.label}",
            )
        )
    for j, c in enumerate(plant.inputs):
        cols.append(
            (f"std_{c.name}_{_unit_token(c.shown_unit)}", "std_control", j, f"std {c.label}")
        )
    return cols


def _pct(g: np.ndarray) -> dict:
    g = g if g.size else np.array([np.nan])
    return {
        "mean": float(np.mean(g)),
        "std": float(np.std(g)),
        "p5": float(np.percentile(g, 5)),
        "p50": float(np.percentile(g, 50)),
        "p95": float(np.percentile(g, 95)),
    }


def summary(st: dict, plant, mc: bool) -> dict:
    """Summary of per-sample statistics ``st`` (see :func:`experiments.run.sample_stats`)."""
    ok = ~st["diverged"].reshape(-1)
    out = {"diverged_fraction": float(np.mean(~ok)), "n_samples": int(ok.size)}
    names = {"rms_error": plant.outputs, "std_control": plant.inputs, "max_rate": plant.inputs}
    for key, chans in names.items():
        good = st[key].reshape(ok.size, -1)[ok]
        out[key] = np.mean(good, axis=0).tolist() if good.size else [math.nan] * len(chans)
        if mc:
            out[f"{key}_percentiles"] = {
                c.name: _pct(good[:, j] if good.size else np.array([])) for j, c in enumerate(chans)
            }
    clip = st["clipped_fraction"].reshape(ok.size, -1)
    out["clipped_fraction"] = {
        c.name: float(np.mean(clip[:, j])) for j, c in enumerate(plant.inputs)
    }
    out["max_violation"] = float(np.max(st["max_violation"]))
    out["qp_failures"] = int(np.sum(st["qp_failures"]))
    return out


def _reference(plant):
    from experiments.findings import REFERENCE_TABLES

    return REFERENCE_TABLES.get(plant.name)


def study_report(
    config, plant, results, findings, info, compile_times, wall, S, seed, steps
) -> dict:
    """The report dictionary (``metrics.json`` plus the table rows and Markdown)."""
    mc = S > 1
    summaries = {}
    for name, res in results.items():
        s = summary(res["samples"], plant, mc)
        if "nominal" in res:
            s["nominal"] = summary(res["nominal"], plant, False)
        summaries[name] = s
    cols = columns_of(plant)
    ref = _reference(plant)
    rows, md_rows = [], []
    for name, s in summaries.items():
        row = {"controller": name}
        md = {"controller": name}
        div = s["diverged_fraction"]
        for col, stat, j, label in cols:
            row[col] = s[stat][j]
            if div >= 1.0:
                md[label] = "diverged"
            elif mc:
                p = s[f"{stat}_percentiles"][
                    plant.outputs[j].name if stat == "rms_error" else plant.inputs[j].name
                ]
                md[label] = f"{p['mean']:.2f} ± {p['std']:.2f}"
            else:
                md[label] = f"{s[stat][j]:.2f}"
        for c in plant.inputs:
            row[f"clipped_{c.name}"] = s["clipped_fraction"][c.name]
            md[f"clipped {c.name}"] = f"{100 * s['clipped_fraction'][c.name]:.1f} %"
        row["diverged_fraction"] = div
        md["diverged"] = f"{100 * div:.0f} %" if mc else ("yes" if div else "no")
        if ref is not None:
            base = name.partition("@")[0]
            vals = ref["rows"].get(base, (None,) * len(ref["columns"]))
            for label, v in zip(ref["columns"], vals, strict=True):
                row[f"paper {label}"] = v
            md["paper (same columns)"] = (
                ", ".join(f"{v:.2f}" for v in vals) if vals[0] is not None else ""
            )
        rows.append(row)
        md_rows.append(md)
    pct_md = None
    if mc:
        prow = []
        for name, s in summaries.items():
            row = {"controller": name}
            for _col, stat, j, label in cols:
                ch = (plant.outputs if stat == "rms_error" else plant.inputs)[j].name
                p = s[f"{stat}_percentiles"][ch]
                row[label] = f"{p['p5']:.2f} / {p['p50']:.2f} / {p['p95']:.2f}"
            prow.append(row)
        pct_md = io.markdown_table(prow)
    report = {
        "study": config.name,
        "plant": plant.name,
        "samples": S,
        "seed": seed,
        "steps": steps,
        "controllers": summaries,
        "findings": findings,
        "finding_threshold": _threshold(),
        "derived": info,
        "compile_and_first_run_s": compile_times,
        "wall_time_s": wall,
        "table_rows": rows,
        "table_markdown": io.markdown_table(md_rows),
    }
    warnings = solver_warnings(summaries, S * steps, config.precision)
    if warnings:
        report["warnings"] = warnings
    if pct_md is not None:
        report["percentile_markdown"] = pct_md
    if ref is not None:
        report["reference_table"] = {
            "source": ref["source"],
            "rows": {k: dict(zip(ref["columns"], v, strict=True)) for k, v in ref["rows"].items()},
        }
    return report


def qp_failure_warning(subject: str, where: str, precision: str) -> str:
    """The one wording of a QP-failure warning (run, tune, sweep): ``subject`` says which steps
    (``"12 of the 600 simulated steps (2.0 %)"``, ``"some steps of start, refined_0"``), then
    what a failed step means, where its counts are (``where``), and in float32 the hint to use
    float64."""
    line = (
        f"the QP did not report success at {subject}: there the move applied is not the QP's "
        f"optimum ({where}; status codes in docs/algorithm.md §7)"
    )
    if precision == "float32":
        line += (
            ". In float32 the QP's normal equations (the conditioning of M squared) lose the "
            "first move of a long horizon: use precision: float64"
        )
    return line


def solver_warnings(summaries: dict, sample_steps: int, precision: str) -> list[str]:
    """One line per controller whose QP did not report success (status 0) at some steps: how
    often, and what the loop applied there. Empty when every QP solved."""
    out = []
    for name, s in summaries.items():
        n = int(s.get("qp_failures", 0))
        if n > 0:
            steps = f"{n:,} of the {sample_steps:,} simulated steps"
            steps += f" ({100 * n / max(sample_steps, 1):.1f} %)"
            where = f"metrics.json: controllers.{name}.qp_failures"
            out.append(f"{name}: " + qp_failure_warning(steps, where, precision))
    return out


def _threshold():
    from experiments.findings import THRESHOLD

    return THRESHOLD


def _findings_md(findings: dict, mc: bool) -> str:
    lines = []
    for f in findings.values():
        frac = f" in {100 * f['fraction_held']:.0f} % of {f['n_samples']} samples" if mc else ""
        lines.append(
            f"- {f['statement']}: **{'held' if f['held'] else 'not held'}**{frac} ({f['evidence']})"
        )
    return "\n".join(lines) or "(no finding set for this plant)"


def _samples_rows(results, drawn_by_variant, plant):
    """One row per (variant, sample): the drawn parameters and each controller's statistics."""
    rows = []
    for var, drawn in drawn_by_variant.items():
        S = len(next(iter(drawn.values()))) if drawn else 0
        for i in range(S):
            row = {"variant": var or "", "sample": i}
            row.update({f"param_{k}": float(np.ravel(v[i])[0]) for k, v in drawn.items()})
            for name, res in results.items():
                base, _, v = name.partition("@")
                if v != (var or ""):
                    continue
                st = res["samples"]
                row[f"{base}_diverged"] = bool(st["diverged"][i])
                for j, c in enumerate(plant.outputs):
                    row[f"{base}_rms_{c.name}"] = float(st["rms_error"][i, j])
            rows.append(row)
    return rows


def write_study(out: Path, config, report, results, trajectories, studies, drawn_by_variant, mc):
    """Write ``metrics.json``, ``table.csv``, ``table.md``, ``samples.csv``, trajectories, figures."""
    plant = next(iter(studies.values())).plant
    io.write_json(
        out / "metrics.json",
        {k: v for k, v in report.items() if k not in ("table_rows", "table_markdown")},
    )
    io.write_csv(out / "table.csv", report["table_rows"])
    ref = report.get("reference_table")
    ref_text = f" The last column is {ref['source']}." if ref else ""
    units = "; ".join(c.label for c in (*plant.outputs, *plant.inputs))
    how = "mean ± std over the non-diverged samples" if mc else "one nominal run"
    io.write_text(
        out / "table.md",
        f"# {config.name}\n\nPlant: {plant.name}. Samples: {report['samples']} ({how}), seed "
        f"{report['seed']}. Channels: {units}.{ref_text}\n\n{report['table_markdown']}\n"
        + (
            f"Percentiles over the non-diverged samples (p5 / p50 / p95):\n\n"
            f"{report['percentile_markdown']}\n"
            if "percentile_markdown" in report
            else ""
        )
        + f"## Findings\n\nA Monte-Carlo finding holds when it holds on at least "
        f"{100 * report['finding_threshold']:.0f} % of the samples.\n\n"
        f"{_findings_md(report['findings'], mc)}\n"
        + "".join(f"\n**Warning.** {w}.\n" for w in report.get("warnings", ())),
    )
    if mc and drawn_by_variant:
        io.write_csv(out / "samples.csv", _samples_rows(results, drawn_by_variant, plant))
    if config.output.trajectories:
        flat = {f"{n}_{k}": v for n, d in trajectories.items() for k, v in d.items()}
        buf = _pyio.BytesIO()
        steps = next(iter(trajectories.values()))["y"].shape[0]
        np.savez_compressed(buf, t=np.arange(steps) * config.scenario.Ts, **flat)
        io.write_bytes(out / "trajectories.npz", buf.getvalue())
    if config.output.figures:
        from experiments import plots

        plots.study_figures(out, config, report, results, trajectories, studies, mc)


def _json_part(report: dict) -> dict:
    skip = ("table_rows", "table_markdown", "percentile_markdown")
    return {k: v for k, v in report.items() if k not in skip}


def print_summary(report: dict, out: Path) -> None:
    """The table and the findings on stdout."""
    print(report["table_markdown"])
    for f in report["findings"].values():
        print(f"- {f['statement']}: {'HELD' if f['held'] else 'NOT HELD'} ({f['evidence']})")
    extra = "".join(
        f", {name} {report[key]:.1f} s"
        for key, name in (("stability_s", "stability"), ("write_s", "files and figures"))
        if key in report
    )
    for w in report.get("warnings", ()):
        print(f"npgmv: warning: {w}", file=sys.stderr)
    print(f"rollouts {report['wall_time_s']:.1f} s{extra}; results in {out}")
