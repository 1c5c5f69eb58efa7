"""Reporting for ``npgmv tune``: the stages on every sample set, the final choice, the weights
written back as a run config, ``results.csv``, ``metrics.json`` and the figures.

Stages: ``start`` (the config's weights), ``search_best`` (the best ranked candidate) and
``refined_k`` (the point each refinement stopped at), each evaluated on the train, held-out and
validation samples (objective and divergences per set).

Final choice (:func:`final_choice`, never on the train samples alone): among the stages, the one
with the fewest validation divergences, then one whose validation objective is no worse than the
start's (within ``validation.tolerance``: the refinement's veto, applied to the search best too),
then the lowest held-out objective, then the lowest validation objective (then the earlier
stage). A set that is absent (``n_heldout: 0``,
``validation.n: 0``) drops out of the key; with neither, the train objective decides (and
``metrics.json`` says so).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments.config import RunConfig, resolve, validate_config
from experiments.tune_eval import candidate_summary, evaluate_weights
from experiments.tune_refine import GAIN_AXES, refined_weights
from tuning.weights import stack_weights

__all__ = [
    "FINAL_RULE",
    "best_run_config",
    "candidates_block",
    "evaluate_stages",
    "final_choice",
    "validated_order",
    "result_rows",
    "weights_config",
]

_TUNE_ONLY = ("tune", "search", "refine", "validation")
SETS = ("train", "heldout", "validation")
FINAL_RULE = (
    "fewest validation divergences, then a validation objective no worse than the start's "
    "(within validation.tolerance), then the lowest held-out objective, then the lowest "
    "validation objective (absent sets skipped; train objective only without held-out and "
    "validation samples)"
)


def _chan(v, m: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, float), (m,)).copy()


# ---------------------------------------------------------------------------------------------
# Weights <-> config


def _lambda_array(lam_cfg, nv: int, M: int) -> np.ndarray:
    """``Lambda`` (nv, m) in float64 from the config value, broadcast as ``npgmv run`` does."""
    if isinstance(lam_cfg, tuple) and any(isinstance(x, tuple) for x in lam_cfg):
        return np.stack([np.broadcast_to(np.asarray(x, float), (M,)) for x in lam_cfg])
    lam = np.asarray(lam_cfg, float)
    if lam.ndim == 0:
        return np.full((nv, M), float(lam))
    if lam.ndim == 1:
        return np.repeat(lam[:, None], M, axis=1)
    return np.broadcast_to(lam, (nv, M)).copy()


def _pid_entries_data(gains, extra, M) -> list[dict]:
    gs = {f: np.asarray(gains[f], float) * extra.get(f, 1.0) for f in GAIN_AXES}
    td = np.asarray(gains["td"], float)
    if not np.allclose(td, td[0], rtol=0, atol=0):
        raise ValueError(f"weights_config: td is one value per config, got {td.tolist()}")
    return [{**{f: float(gs[f][j]) for f in GAIN_AXES}, "td": float(td[j])} for j in range(M)]


def _control_data(problem, cand, c, ctl) -> dict:
    ccfg = problem.config.controllers[problem.key]
    M = problem.m
    if cand.control == "derived":
        if not np.allclose(c, c[0], rtol=0, atol=0):
            raise ValueError(f"weights_config: F0: auto has one scale, got per-input {c.tolist()}")
        return {**ctl, "F0": "auto", "scale": float(ctl["scale"] * c[0])}
    if cand.control == "zero":
        return {**ctl, "F0": [0.0] * M, "scale": 1.0, "dynamic": None}
    f0 = _chan(ccfg.weights.control.F0, M)
    out = {**ctl, "F0": [float(f0[j] * c[j]) for j in range(M)]}
    dyn = ctl.get("dynamic")
    if dyn is not None:
        dyn = dyn if isinstance(dyn, list) else [dyn] * M
        out["dynamic"] = [
            {"num": [float(x * c[j]) for x in d["num"]], "den": [float(x) for x in d["den"]]}
            for j, d in enumerate(dyn)
        ]
    return out


def weights_config(problem, cand, extra=None) -> dict:
    """The tuned controller's ``weights`` mapping (plain data for YAML) realising ``cand`` with
    the refinement multipliers ``extra``: per-output error entries (PID gains or transfer
    functions), the control weighting (``F0: auto`` with its scale, explicit ``F0``, or zero for
    a GPC candidate) and ``lambda`` as an (nv, m) list."""
    ccfg = problem.config.controllers[problem.key]
    M = problem.m
    wd = copy.deepcopy(resolve(problem.config)["controllers"][problem.key]["weights"])
    extra = {k: _chan(np.asarray(v, float), M) for k, v in (extra or {}).items()}
    s = {k: np.asarray(cand.scales[k], float) * extra.get(k, 1.0) for k in cand.scales}
    if cand.gains is not None:
        wd["error"] = _pid_entries_data(cand.gains, extra, M)
        if cand.control == "zero" and wd.get("pid_form") == "velocity":
            wd["pid_form"] = "auto"
    else:
        entries = wd["error"] if isinstance(wd["error"], list) else [wd["error"]]
        if len(entries) == 1:
            entries = entries * M
        e = s["error"]
        wd["error"] = [
            {"num": [float(x * e[j]) for x in ent["num"]], "den": [float(x) for x in ent["den"]]}
            for j, ent in enumerate(entries)
        ]
    wd["control"] = _control_data(problem, cand, s["control"], wd["control"])
    nv = int(problem.base_params.lam.shape[0])
    lam = _lambda_array(ccfg.weights.lam, nv, M) * s["lambda"][None, :]
    wd["lambda"] = [[float(x) for x in row] for row in lam]
    return wd


def best_run_config(problem, weights_cfg, *, name=None, description=None) -> RunConfig:
    """The study as a validated ``RunConfig`` with ``weights_cfg`` in the tuned controller."""
    data = resolve(problem.config)
    for k in _TUNE_ONLY:
        data.pop(k, None)
    data["kind"] = "run"
    if name is not None:
        data["name"] = name
    if description is not None:
        data["description"] = description
    data["controllers"][problem.key]["weights"] = copy.deepcopy(dict(weights_cfg))
    return validate_config(data, "run")


# ---------------------------------------------------------------------------------------------
# Stages and the final choice


def stage_weights(problem, best: int, refined: list[dict]):
    """``(names, stacked weights)`` of the stages: start, search_best, refined_k."""
    names = ["start", "search_best"] + [f"refined_{k}" for k in range(len(refined))]
    ws = [problem.weights_of(0), problem.weights_of(best)]
    dt = problem.base_params.lam.dtype
    for r in refined:
        p = {k: jnp.asarray(v, dt) for k, v in r["params"].items()}
        ws.append(refined_weights(problem, r["index"], p))
    return names, stack_weights(ws, problem.sizes)


def known_summaries(problem, res, best: int, refined: list[dict]) -> dict:
    """The stage summaries already evaluated, by the same compiled rollout: the start's and the
    search best's on the train samples (the search), the search best's on every set (step 0 of
    its refinement) and each refined stage's (the step it stopped at)."""
    ocfg = problem.config.search.objective
    known = {
        "start": {"train": candidate_summary(res, 0, ocfg, problem.m)},
        "search_best": {"train": candidate_summary(res, best, ocfg, problem.m)},
    }
    for k, r in enumerate(refined):
        by_it = {st["iteration"]: st for st in r["steps"]}
        sel = by_it.get(r["selected_iteration"], {})
        known[f"refined_{k}"] = {s: sel[s] for s in SETS if s in sel}
        if r["index"] == best and 0 in by_it:
            known["search_best"].update({s: by_it[0][s] for s in SETS if s in by_it[0]})
    return known


def evaluate_stages(problem, names, weights, out: Path, resume: bool, known=None) -> dict:
    """``{stage: {set: summary or None}}`` on the train, held-out and validation samples: the
    ``known`` ones (:func:`known_summaries`) reused, the others evaluated (one compiled rollout;
    resumable under ``out/report``)."""
    ocfg = problem.config.search.objective
    known = known or {}
    summary = {n: {} for n in names}
    for sname in SETS:
        samples = getattr(problem, sname)
        todo = [i for i, n in enumerate(names) if sname not in known.get(n, {})]
        res = None
        if samples is not None and todo:
            sel = jnp.asarray(todo)
            sub = jax.tree_util.tree_map(lambda a, sel=sel: a[sel], weights)
            res = evaluate_weights(
                problem, sub, samples, out_dir=out / "report" / sname, resume=resume,
                chunk_size=len(todo), tag=f"report-{sname}-{todo}",
            )  # fmt: skip
        for i, n in enumerate(names):
            if samples is None:
                summary[n][sname] = None
            elif i in todo:
                summary[n][sname] = candidate_summary(res, todo.index(i), ocfg, problem.m)
            else:
                summary[n][sname] = known[n][sname]
    return summary


def _choice_key(summary: dict, names: list[str], tolerance: float):
    """The sort key of :data:`FINAL_RULE` over ``summary`` (``names[0]``: the reference start)."""
    v0 = (summary[names[0]].get("validation") or {}).get("objective")

    def key(n):
        s = summary[n]
        k = []
        if s.get("validation"):
            k.append(s["validation"]["n_diverged"])
            if v0 is not None and math.isfinite(v0):
                k.append(bool(s["validation"]["objective"] > v0 + tolerance * abs(v0)))
        if s.get("heldout"):
            k.append(s["heldout"]["objective"])
        if s.get("validation"):
            k.append(s["validation"]["objective"])
        if not k:
            k.append(s["train"]["objective"])
        return (*k, names.index(n))

    return key


def final_choice(summary: dict, names: list[str], tolerance: float = 0.0) -> tuple[str, str]:
    """``(stage, rule)``: the final stage by :data:`FINAL_RULE` (module docstring); ``names[0]``
    is the start, whose validation objective a stage may not exceed by more than ``tolerance``
    (relative: ``validation.tolerance``, the refinement veto's)."""
    s0 = summary[names[0]]
    rule = FINAL_RULE if (s0.get("heldout") or s0.get("validation")) else "train objective"
    return min(names, key=_choice_key(summary, names, tolerance)), rule


def validated_order(problem, res, order, out: Path, resume: bool) -> tuple[list[int], list[dict]]:
    """The search ranking with its head re-ranked on held-out and validation samples: the
    ``search.validate_top`` best candidates by the train objective and the start, evaluated on
    every set (resumable under ``out``), ordered by :data:`FINAL_RULE`; the rest keep their train
    order. Returns ``(order, records)``: the new order (its first entry is the search best, which
    the refinement starts from) and one record per re-ranked candidate."""
    k = problem.config.search.validate_top
    if k == 0 or (problem.heldout is None and problem.validation is None):
        return list(order), []
    ocfg = problem.config.search.objective
    top = [int(i) for i in order[:k]]
    cands = [0] + [i for i in top if i != 0]
    names = [f"c{i}" for i in cands]
    known = {
        n: {"train": candidate_summary(res, i, ocfg, problem.m)}
        for n, i in zip(names, cands, strict=True)
    }
    weights = stack_weights([problem.weights_of(i) for i in cands], problem.sizes)
    summary = evaluate_stages(problem, names, weights, out, resume, known)
    key = _choice_key(summary, names, problem.config.validation.tolerance)
    choosable = [n for n, i in zip(names, cands, strict=True) if i != 0 or problem.rankable[0]]
    ranked = [cands[names.index(n)] for n in sorted(choosable, key=key)]
    records = [
        {"index": i, "label": problem.candidates[i].label, "train_rank": _rank_of(order, i)}
        | {s: summary[n][s] and {f: summary[n][s][f] for f in ("objective", "n_diverged")}
           for s in SETS}
        for n, i in zip(names, cands, strict=True)
    ]  # fmt: skip
    return ranked + [int(i) for i in order if int(i) not in ranked], records


def _rank_of(order, i: int) -> int | None:
    hits = [r for r, j in enumerate(order) if int(j) == i]
    return hits[0] + 1 if hits else None


# ---------------------------------------------------------------------------------------------
# results.csv and the candidates block


_LEAD = ("rank", "index", "label", "source", "objective", "n_diverged", "frac_diverged")


def result_rows(problem, rows, stab, summary, best, nominal) -> list[dict]:
    """``results.csv`` rows: the ranked candidates (with their screen verdict, frozen-loop values,
    held-out numbers where evaluated, nominal run), then every screened-out candidate (reason,
    screen values, nominal run; not simulated in the search)."""
    fam = problem.family
    by_cand = {k: i for i, k in fam.kept_index.items()}
    ho = {0: summary["start"].get("heldout"), best: summary["search_best"].get("heldout")}
    out = []
    for r in rows:
        i = r["index"]
        r["label"] = problem.candidates[i].label
        r["source"] = problem.candidates[i].source
        rec = fam.records[by_cand[i]] if i in by_cand else {}
        r["screened_out"] = False
        r["screen_reason"] = rec.get("reason", "")
        r.update({k: v for k, v in rec.items() if k.startswith(("rho_", "zeta", "rate_"))})
        if stab is not None:
            r["spectral_radius"] = float(stab["spectral_radius"][i])
            r["small_gain_margin"] = float(stab["small_gain_margin"][i])
            r["frozen_stable"] = bool(stab["spectral_radius"][i] < 1.0)
        h = ho.get(i)
        r["heldout_objective"] = h["objective"] if h else None
        r["heldout_n_diverged"] = h["n_diverged"] if h else None
        if nominal is not None and by_cand.get(i) in nominal["by_record"]:
            r["nominal_bounded"] = nominal["by_record"][by_cand[i]]
        out.append(r)
    for j, rec in enumerate(fam.records):
        if j in fam.kept_index:
            continue
        row = {"label": rec["label"], "source": fam.name, "screened_out": True}
        row["screen_reason"] = rec.get("reason", "")
        row["screen_code"] = rec.get("code", "")
        row.update({k: v for k, v in rec.items() if k.startswith(("rho_", "zeta", "rate_"))})
        row.update({f: rec[f] for f in ("kp", "ki", "kd") if f in rec})
        if nominal is not None and j in nominal["by_record"]:
            row["nominal_bounded"] = nominal["by_record"][j]
        out.append(row)
    lead = [*_LEAD, "heldout_objective", "heldout_n_diverged", "screened_out", "screen_reason"]
    return [
        {**{k: r.get(k) for k in lead}, **{k: v for k, v in r.items() if k not in lead}}
        for r in out
    ]


def candidates_block(problem, nominal) -> dict:
    """``metrics.json``'s ``candidates``: the family, how many were generated and screened out
    (by reason), and the screen's hit rate against the nominal runs (family ``pid``)."""
    fam = problem.family
    gen = [r for j, r in enumerate(fam.records) if not (fam.start_record is not None and j == 0)]
    dropped: dict[str, int] = {}
    for r in gen:
        if not r["kept"]:
            dropped[r.get("code") or "screen"] = dropped.get(r.get("code") or "screen", 0) + 1
    out = {
        "family": fam.name,
        "n_generated": fam.n_generated,
        "n_screened_out": sum(dropped.values()),
        "n_kept": len(problem.candidates) - 1,
        "screen_hit_rate": None,
        "dropped": dropped,
    }
    if fam.start_record is not None:
        out["start_screen"] = fam.start_record.get("reason") or "passed"
    if nominal is not None:
        out["screen_hit_rate"] = nominal["hit"]["hit_rate"]
        out["hit_rate"] = nominal["hit"]
        out["hit_rate_definition"] = (
            "agreement of 'passed the screen' with 'bounded on the nominal plant' (one rollout "
            "each, the scenario's limits and noise) over the generated candidates whose weights "
            "exist; the start not counted"
        )
    return out


def _jsonable_weights(w) -> Any:
    return jax.tree_util.tree_map(lambda a: np.asarray(a, float).tolist(), w)


# ---------------------------------------------------------------------------------------------
# metrics.json


def _stage(summary, name) -> dict:
    return {s: summary[name].get(s) for s in SETS}


def _improvement(summary, final: str, sname: str) -> dict:
    a = summary["start"].get(sname)
    b = summary[final].get(sname)
    if a is None or b is None:
        return {"start": None, "final": None, "absolute": None, "relative": None}
    x, y = a["objective"], b["objective"]
    return {
        "start": x,
        "final": y,
        "absolute": x - y,
        "relative": (x - y) / x if x and math.isfinite(x) else math.nan,
    }


def divergence_table(summary, refined) -> dict:
    """``{stage: {set: n_diverged}}`` for the stages and every refinement step."""
    out = {n: {s: (v or {}).get("n_diverged") for s, v in summary[n].items()} for n in summary}
    for k, r in enumerate(refined):
        for st in r["steps"]:
            out[f"refined_{k}.step_{st['iteration']}"] = {
                s: (st.get(s) or {}).get("n_diverged") for s in SETS
            }
    return out


def metrics_dict(problem, ctx: dict) -> dict:
    """The ``metrics.json`` mapping (module docstring of :mod:`experiments.tune`)."""
    config, summary, refined = problem.config, ctx["summary"], ctx["refined"]
    best, final = ctx["best"], ctx["final"]
    ocfg = config.search.objective
    data = resolve(config)
    return {
        "study": config.name,
        "tuned": problem.key,
        "dtype": str(jnp.zeros(()).dtype),
        "n_candidates": len(problem.candidates),
        "n_train": config.search.n_train,
        "n_heldout": config.search.n_heldout,
        "n_validation": config.validation.n,
        "steps": problem.steps,
        "duration_s": config.scenario.duration,
        "objective": {
            "kind": ocfg.kind,
            "alpha": ocfg.alpha,
            "kappa": ocfg.kappa,
            "diverged_penalty": ocfg.diverged_penalty,
            "terms": data["search"]["objective"]["terms"],
        },  # fmt: skip
        "validation": {**data["validation"], "margin_points": ctx.get("margin_labels")},
        "candidates": ctx["candidates"],
        "start": {
            **_stage(summary, "start"),
            "label": "start",
            "weights": data["controllers"][problem.key]["weights"],
        },  # fmt: skip
        "search_best": {
            **_stage(summary, "search_best"),
            "index": int(best),
            "label": problem.candidates[best].label,
            "weights": weights_config(problem, problem.candidates[best]),
            "chosen_among": ctx.get("search_choice") or [],  # validate_top: the re-ranked head
        },
        "refined": [
            {
                **_stage(summary, f"refined_{k}"),
                **{
                    key: r[key]
                    for key in (
                        "index",
                        "label",
                        "status",
                        "message",
                        "iterations",
                        "selected_iteration",
                        "selection",
                        "n_vetoed",
                        "params",
                        "history",
                        "steps",
                    )
                },
            }  # fmt: skip
            for k, r in enumerate(refined)
        ],
        "final": final,
        "final_label": ctx["final_label"],
        "final_rule": ctx["rule"],
        "final_weights": ctx["final_weights"],
        "divergences": divergence_table(summary, refined),
        "heldout_improvement": _improvement(summary, final, "heldout"),
        "validation_improvement": _improvement(summary, final, "validation"),
        "stability": ctx["stability"],
        "rollout_traces": {k: c["traces"] for k, c in problem.counters.items()},
        "timings_s": ctx["timings"],
    }


# ---------------------------------------------------------------------------------------------
# Figures


def refinement_figure(path, r: dict, ylabel: str, formats, dpi) -> None:
    """Train, held-out and validation objective per refinement step; vetoed steps marked."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    from experiments.plots import save_figure

    fig = Figure(figsize=(6.5, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    steps = r["steps"]
    it = np.array([s["iteration"] for s in steps])
    styles = {"train": ("tab:blue", "-", "o"), "heldout": ("tab:orange", "--", "s"),
              "validation": ("tab:green", ":", "^")}  # fmt: skip
    vals = []
    for sname, (color, ls, mk) in styles.items():
        y = np.array([(s.get(sname) or {}).get("objective", np.nan) for s in steps], float)
        if np.all(np.isnan(y)):
            continue
        vals.append(y)
        ax.plot(
            it,
            y,
            color=color,
            ls=ls,
            marker=mk,
            ms=4,
            lw=1.3,
            label=sname.replace("heldout", "held-out"),
        )
    vetoed = [k for k, s in enumerate(steps) if not s["accepted"]]
    if vetoed and vals:
        top = np.nanmax(np.concatenate(vals))
        ax.plot(it[vetoed], [top] * len(vetoed), "rx", ms=9, mew=2, ls="none", label="vetoed step")
    sel = r.get("selected_iteration", -1)
    if sel is not None and sel >= 0:
        ax.axvline(sel, color="0.5", lw=1, ls="-.", label=f"selected (step {sel})")
    finite = np.concatenate(vals) if vals else np.array([1.0])
    finite = finite[np.isfinite(finite) & (finite > 0)]
    if finite.size and finite.max() / finite.min() > 30:
        ax.set_yscale("log")
    ax.set_xlabel("refinement step")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # steps are whole
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    ax.set_title(f"refinement of candidate {r['index']} ({r['status']})", fontsize="medium")
    fig.tight_layout()
    save_figure(fig, path, formats, dpi)


def figures(out: Path, problem, rows, refined, final_k: int) -> None:
    """``ranking.png``, ``pareto.png`` and (after a refinement) ``refinement.png``."""
    from experiments import plots

    config = problem.config
    fmt = [f for f in config.output.formats if f != "png"]
    dpi = config.output.dpi
    M = problem.m
    ranked = [r for r in rows if r.get("rank") is not None]
    scores = np.array([r["objective"] for r in ranked])
    labels = [f"{r['index']}: {r['label']}" for r in ranked]
    kind = config.search.objective.kind
    plots.plot_ranking(
        scores, labels, out / "ranking.png", top=20, xlabel=f"train objective ({kind})",
        formats=fmt, dpi=dpi,
    )  # fmt: skip
    track = np.array([sum(r.get(f"mean_rms_error[{j}]", np.nan) for j in range(M)) for r in ranked])
    effort = np.array([sum(r.get(f"mean_u_std[{j}]", np.nan) for j in range(M)) for r in ranked])
    units = lambda chans: ", ".join(c.shown_unit for c in chans)  # noqa: E731
    plots.plot_pareto(
        track, effort, [str(r["index"]) for r in ranked], out / "pareto.png",
        xlabel=f"tracking: sum of RMS errors [{units(problem.plant.outputs)}] (mean, "
        "non-diverged train samples)",
        ylabel=f"effort: sum of control std [{units(problem.plant.inputs)}] (mean, "
        "non-diverged train samples)",
        formats=fmt, dpi=dpi,
    )  # fmt: skip
    if refined:
        refinement_figure(
            out / "refinement.png", refined[max(final_k, 0)], f"objective ({kind})", fmt, dpi
        )
