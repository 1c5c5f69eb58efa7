"""``npgmv tune``: robust choice and gradient refinement of an NPGMV controller's weights (paper
§6.2 and §9; docs/algorithm.md), guarded by validation samples.

Data flow (:func:`run_tune`): validated ``TuneConfig`` -> the tuned controller, its loop and the
candidate family (:mod:`experiments.tune_problem`; by default §6.2's screened PIDs mapped to NPGMV
weights) -> every kept candidate on the train samples (:mod:`experiments.tune_eval`: one compiled
rollout, chunked and resumable) -> robust objective per candidate -> ranking -> the screen's hit
rate (screened-out candidates on the nominal plant) -> gradient refinement of the best ones with
the validation guard (:mod:`experiments.tune_refine`) -> the stages on train, held-out and
validation samples, the final choice and the report (:mod:`experiments.tune_report`).

Outputs in ``--out DIR``: ``results.csv`` (one row per ranked candidate, then one per
screened-out candidate with the reason), ``best.yaml`` (the study as a run config with the final
weights; its ``description`` says which stage they are), ``metrics.json``, ``ranking.png``,
``pareto.png``, ``refinement.png`` (train, held-out and validation objective per step, vetoed
steps marked), and the resumable work under ``search/``, ``report/``, ``refine/``.

``metrics.json`` (an interface others read):

- ``start``, ``search_best``, ``refined[k]``: ``{train, heldout, validation}`` each
  ``{objective, n_diverged, n_samples, mean_rms_error, mean_u_std, mean_max_rate, mean_cost}``
  (``None`` for an absent set); ``refined[k].steps``: every refinement step on every set (train
  objective and divergences, held-out, validation, ``rho`` with ``validation.rho_max``,
  ``accepted``, ``veto_reason``, ``params``);
- ``candidates``: ``{family, n_generated, n_screened_out, n_kept, screen_hit_rate, dropped:
  {reason: count}}`` (family ``pid``: ``hit_rate`` with the confusion counts, ``start_screen``);
- ``final`` (stage name), ``final_rule`` (:data:`experiments.tune_report.FINAL_RULE`),
  ``final_weights``, ``divergences`` (``{stage or step: {set: n_diverged}}``),
  ``heldout_improvement`` and ``validation_improvement`` (start -> final, absolute and relative);
- ``objective``, ``validation`` (the config, the margin points), ``stability``, ``timings_s``,
  ``wall_time_s``, ``rollout_traces``.

Several processes (``execution.processes``, ``--processes``; :mod:`experiments.launch`): every
process builds the same problem and runs the same stages; every batch of rollouts (search,
nominal runs, each refinement step's evaluation, the report) is computed by one of them and
all-gathered (:class:`experiments.tune_eval.RolloutEvaluator`), so the results are those of one
process, bit for bit; only process 0 writes files and reports. The refinement's gradient (a few
tail samples in forward mode) and the frozen-loop checks are computed by every process.

Resumption (``--resume``): the search, the report evaluations (chunk files of
:func:`tuning.search.run_search`), the stability screen and each finished refinement are
checkpointed atomically under ``DIR``; the rollout-relevant config is folded into every
fingerprint, so a resume with a changed config is refused. A refinement interrupted midway
restarts from its first step.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np

from experiments import io
from experiments.config import TuneConfig, load_config, resolve
from experiments.tune_eval import (
    _log,
    _sha,
    candidate_summary,
    draw_samples,
    evaluate_weights,
    make_evaluate,
    nominal_runs,
    objective_spec,
    rollout_cost,
    search,
    spectral_radii,
    stability_screen,
)
from experiments.tune_problem import Candidate, TuneProblem, build_problem
from experiments.tune_refine import (
    make_losses,
    margin_thetas,
    refine_keys,
    refine_top,
    refined_weights,
)
from experiments.tune_report import (
    best_run_config,
    candidates_block,
    evaluate_stages,
    figures,
    final_choice,
    known_summaries,
    metrics_dict,
    result_rows,
    stage_weights,
    validated_order,
    weights_config,
)
from tuning.refine import forward_mode
from tuning.search import rank_candidates, write_results_csv
from tuning.weights import GainBasis, Weights, apply_scales, gain_weights

__all__ = [
    "Candidate",
    "GainBasis",
    "TuneProblem",
    "Weights",
    "apply_scales",
    "best_run_config",
    "build_problem",
    "candidate_summary",
    "draw_samples",
    "evaluate_weights",
    "forward_mode",
    "gain_weights",
    "make_evaluate",
    "make_losses",
    "objective_spec",
    "refine_keys",
    "refined_weights",
    "rollout_cost",
    "run_tune",
    "search",
    "weights_config",
]


def _descriptors(problem: TuneProblem) -> dict[str, np.ndarray]:
    cols: dict[str, np.ndarray] = {}
    if all(c.gains is not None for c in problem.candidates):
        for f in ("kp", "ki", "kd"):
            cols[f] = np.stack([c.gains[f] for c in problem.candidates])
    for k, name in (("error", "error_scale"), ("control", "f0_scale"), ("lambda", "lambda_scale")):
        col = np.stack([c.scales[k] for c in problem.candidates])
        if problem.family.name != "pid" or np.any(col != 1.0):
            cols[name] = col
    return cols


def _rank(problem: TuneProblem, res) -> tuple[list[dict], list[int]]:
    kind, opts, penalty = objective_spec(problem.config.search.objective)
    rows = rank_candidates(
        res, kind, cost_key="cost", diverged_key="diverged", penalty=penalty,
        candidates=_descriptors(problem), summary_keys=("rms_error", "u_std", "max_rate", "cost"),
        **opts,
    )  # fmt: skip
    order = [r["index"] for r in rows if problem.rankable[r["index"]]]
    return rows, order


def _stability(problem: TuneProblem, out: Path, resume: bool):
    if not problem.config.search.stability:
        return None
    path = out / "stability.json"
    tag = _sha(
        {
            "problem": problem.tag,
            "weights": _sha(jax.tree_util.tree_map(np.asarray, problem.weights)),
        }
    )
    if resume and path.is_file() and io.read_json(path).get("tag") == tag:
        return {k: np.asarray(v, float) for k, v in io.read_json(path)["values"].items()}
    stab = stability_screen(problem)
    if jax.process_index() == 0:  # several processes: process 0 writes
        io.write_json(path, {"tag": tag, "values": stab})
    return stab


def _margins(problem: TuneProblem, names, weights) -> tuple[list | None, dict]:
    """Spectral radius of every stage at the margin points (``validation.rho_max`` set)."""
    if problem.config.validation.rho_max is None:
        return None, {}
    labels, thetas = margin_thetas(problem)
    out = {}
    for i, n in enumerate(names):
        rho = spectral_radii(problem, jax.tree_util.tree_map(lambda a, i=i: a[i], weights), thetas)
        out[n] = {"max": float(np.nanmax(rho)), "points": rho.tolist()}
    return labels, out


def _final(problem, summary, names, best, refined):
    final, rule = final_choice(summary, names, problem.config.validation.tolerance)
    if final in ("start", "search_best"):
        idx = 0 if final == "start" else best
        return final, rule, problem.candidates[idx], None, problem.candidates[idx].label
    r = refined[names.index(final) - 2]
    cand = problem.candidates[r["index"]]
    label = f"{cand.label}, refined to step {r['selected_iteration']} ({r['message']})"
    return final, rule, cand, r["params"], label


def _write_best(out: Path, problem, final, cand, extra, label) -> dict:
    wcfg = weights_config(problem, cand, extra)
    what = {
        "start": "the config's own weights (no stage of the tune beat them)",
        "search_best": f"the weights of the best search candidate ({label})",
    }.get(final, f"the refined weights of search candidate {label}")
    best_cfg = best_run_config(
        problem, wcfg, name=f"{problem.config.name}_tuned",
        description=f"{problem.config.name}: controllers.{problem.key}.weights hold {what}, "
        f"chosen by `npgmv tune` as stage {final!r}",
    )  # fmt: skip
    from experiments.launch import launched_execution  # not a local launch's coordinator

    best_cfg = best_cfg.model_copy(update={"execution": launched_execution(best_cfg.execution)})
    io.write_yaml(out / "best.yaml", resolve(best_cfg))
    load_config(out / "best.yaml", kind="run")  # what `npgmv run` will read
    return resolve(best_cfg)["controllers"][problem.key]["weights"]  # as validated (normalised)


def _log_stages(summary, names, final, wall, out, precision: str) -> None:
    from experiments.report import qp_failure_warning

    failed = []
    for n in names:
        parts = []
        for s, v in summary[n].items():
            if v is not None:
                q = int(v.get("qp_failures", 0))
                qp = f", QP not solved at {q:,} steps" if q else ""
                parts.append(f"{s} {v['objective']:.4g} ({v['n_diverged']} diverged{qp})")
                failed += [n] if q and n not in failed else []
        _log(f"{n}: " + ", ".join(parts))
    if failed:
        where = "metrics.json: qp_failures of each stage's sample sets"
        subject = f"some steps of {', '.join(failed)}"
        _log("warning: " + qp_failure_warning(subject, where, precision))
    _log(f"final: {final}; wall time {wall:.1f} s; results in {out}")


def run_tune(config: TuneConfig, out_dir, resume: bool = False, progress: bool = True) -> dict:
    """Run ``npgmv tune`` (module docstring). Returns the metrics dictionary."""
    from experiments.run import _check_precision

    t_start = time.perf_counter()
    _check_precision(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    cpu: dict[str, float] = {}  # this process's CPU seconds per stage
    c0 = [time.process_time()]

    def lap(name, t0):
        timings[name] = time.perf_counter() - t0
        now = time.process_time()
        cpu[name[:-2] + "_cpu_s"], c0[0] = now - c0[0], now

    t0 = time.perf_counter()
    problem = build_problem(config)
    lap("build_s", t0)
    fam = problem.family
    _log(
        f"{fam.name} family: {fam.n_generated} generated, {len(problem.candidates) - 1} kept "
        f"(+ start) x {config.search.n_train} train samples ({config.search.n_heldout} held "
        f"out, {config.validation.n} validation), {problem.steps} steps per rollout"
    )
    # The frozen-loop screen needs nothing from the search: it runs in a thread beside it, so its
    # compile and NumPy work overlap the search's rollouts (the thread is not waited for when the
    # search is interrupted). ``stability_s`` is the time waited for it after the search.
    pool = ThreadPoolExecutor(1, thread_name_prefix="npgmv-stability")
    try:
        stab_job = pool.submit(_stability, problem, out, resume)
        t0 = time.perf_counter()
        res = search(problem, out / "search", resume, progress=progress)
        rows, order = _rank(problem, res)
        order, search_choice = validated_order(problem, res, order, out / "validate_top", resume)
        if search_choice:
            _log(
                f"search best by held-out and validation among the train top "
                f"{config.search.validate_top} and the start: candidate {order[0]}"
            )
        lap("search_s", t0)
        t0 = time.perf_counter()
        nominal = nominal_runs(problem)
        cblock = candidates_block(problem, nominal)
        lap("nominal_runs_s", t0)
        t0 = time.perf_counter()
        stab = stab_job.result()
        lap("stability_s", t0)
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
    t0 = time.perf_counter()
    refined = refine_top(problem, order, out / "refine", resume)
    lap("refine_s", t0)
    t0 = time.perf_counter()
    best = order[0]
    names, weights = stage_weights(problem, best, refined)
    known = known_summaries(problem, res, best, refined)
    summary = evaluate_stages(problem, names, weights, out, resume, known)
    if jax.process_index() != 0:  # a worker process of a local launch: process 0 reports
        return {"summary": summary, "timings_s": timings}
    margin_labels, margins = _margins(problem, names, weights)
    lap("report_s", t0)
    final, rule, cand, extra, label = _final(problem, summary, names, best, refined)
    write_results_csv(out / "results.csv", result_rows(problem, rows, stab, summary, best, nominal))
    wcfg = _write_best(out, problem, final, cand, extra, label)
    stability = {"available": stab is not None, "margins": margins}
    if stab is not None:
        stability.update(
            start={k: float(v[0]) for k, v in stab.items()},
            search_best={k: float(v[best]) for k, v in stab.items()},
        )
    ctx = {
        "summary": summary, "refined": refined, "best": best, "final": final,
        "final_label": label, "rule": rule, "final_weights": wcfg, "candidates": cblock,
        "stability": stability, "timings": timings, "margin_labels": margin_labels,
        "search_choice": search_choice,
    }  # fmt: skip
    metrics = metrics_dict(problem, ctx)
    metrics["execution"] = {"processes": jax.process_count(), "cpu_s": cpu}
    metrics["wall_time_s"] = time.perf_counter() - t_start
    io.write_json(out / "metrics.json", metrics)
    if config.output.figures:
        final_k = names.index(final) - 2 if final.startswith("refined_") else 0
        figures(out, problem, rows, refined, final_k)
    _log_stages(summary, names, final, metrics["wall_time_s"], out, config.precision)
    return metrics
