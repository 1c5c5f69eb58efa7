"""``npgmv sweep``: the robust objective of controllers over a grid of config values.

Data flow: validated ``SweepConfig`` -> grid points (``{dotted path: value}``, ``mode: product``
or ``zip``), each applied to the study with :func:`experiments.config.apply_overrides` (so every
point is a validated ``RunConfig``) -> per evaluated controller, groups of points that share every
*static* setting -> one compiled, batched rollout per group (``jax.vmap`` over the stacked traced
parameters of its points and over the Monte-Carlo samples, :func:`tuning.search.run_search`,
chunked and resumable) -> robust objective per point -> ``results.csv``, ``metrics.json``,
``sweep.png``, ``pareto.png``.

Traced and static fields. What a point changes in a controller's ``params`` pytree is traced: for
an NPGMV controller its ``weights`` (``Pc``, ``Fc``, ``Lambda``: error weighting values, F0,
lambda, ...), for a PD controller ``kp``, ``kd`` and ``derivative_filter``. Everything else
(``horizon``, ``profile``, ``delay``, discretisation, scheduling, limits, the scenario, the plant,
the seed) is static: it changes shapes or the compiled program, so points that differ there go to
different groups, each compiled once. A traced field that changes the *structure* of the weights
(e.g. the order of an error-weighting filter, ``F0: auto`` against a value) also splits the group.
Identical parameter sets inside a group are simulated once.

Samples: ``scenario.samples`` draws of ``plant.uncertainty`` (with a noise key each) from the
point's ``seed``; ``samples: 1`` is the nominal arm. The points of a group share them (the same
static settings give the same samples), so their objectives are paired comparisons.

Per rollout the cost and per point the robust objective are those of ``npgmv tune``
(:func:`experiments.tune_eval.rollout_cost`, ``objective`` as in ``search.objective``).

On disk (``DIR``): ``groups/g<NNN>_<controller>/`` holds each group's chunk files and manifest; a
``--resume`` loads the finished chunks (a changed config is refused by the CLI and by the
fingerprints of ``run_search``).

Entry point: :func:`run_sweep`.
"""

from __future__ import annotations

import itertools
import json
import math
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import io
from experiments.build import (
    Weights,
    build_controller,
    closed_loop,
    sim_params_for,
    theta_of,
)
from experiments.config import (
    ConfigError,
    Problem,
    RunConfig,
    SweepConfig,
    apply_overrides,
    parse_path,
    plant_of,
    resolve,
)
from experiments.reference import reference_signal
from experiments.tune_eval import (
    _sha,
    candidate_summary,
    draw_samples,
    make_evaluate,
    objective_spec,
    rollout_cost,
)
from tuning.search import run_search
from tuning.uncertainty import MonteCarloSamples, noise_keys

__all__ = ["Group", "build_groups", "evaluated_controllers", "grid_points", "run_sweep"]

_VERSION = "sweep-2"
TRACED = {
    "npgmv": ("weights",),
    "pd": ("kp", "ki", "kd", "derivative_filter"),
    "pid": ("kp", "ki", "kd", "derivative_filter"),
}
"""Controller fields whose values are traced (stacked and vmapped), by controller type."""


def _log(msg: str) -> None:
    print(f"npgmv sweep: {msg}", file=sys.stderr, flush=True)


def grid_points(config: SweepConfig) -> list[dict[str, Any]]:
    """The grid's points, each ``{path: value}`` (``product``: last path varies fastest)."""
    paths = list(config.grid)
    values = [list(config.grid[p]) for p in paths]
    combos = itertools.product(*values) if config.mode == "product" else zip(*values, strict=True)
    return [dict(zip(paths, combo, strict=True)) for combo in combos]


def evaluated_controllers(config: SweepConfig) -> list[str]:
    """``evaluate``, else the controllers the grid's paths name, else every controller."""
    if config.evaluate:
        return list(dict.fromkeys(config.evaluate))
    named = []
    for path in config.grid:
        loc = parse_path(path)
        if len(loc) >= 2 and loc[0] == "controllers" and loc[1] in config.controllers:
            named.append(loc[1])
    return list(dict.fromkeys(named)) or list(config.controllers)


def _point_configs(config: SweepConfig, points) -> list[RunConfig]:
    base = config.base()
    out, problems = [], []
    for i, pt in enumerate(points):
        try:
            out.append(apply_overrides(base, pt))
        except ConfigError as e:
            shown = ", ".join(f"{k}={v!r}" for k, v in pt.items())
            problems.extend(Problem(("grid",), f"point {i} ({shown}): {p}") for p in e.problems)
    if problems:
        raise ConfigError(problems)
    return out


def _samples_for(cfg: RunConfig) -> MonteCarloSamples:
    S = cfg.scenario.samples
    if S > 1:
        return draw_samples(cfg, S)
    nom = theta_of(plant_of(cfg))
    theta = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], nom)
    return MonteCarloSamples(theta, noise_keys(jax.random.PRNGKey(cfg.seed), 1))


@dataclass
class Group:
    """Points of one controller sharing every static setting: one compiled rollout."""

    id: int
    controller: str
    static: dict  # the static settings (plain data)
    key: str  # hash of ``static`` and of the traced parameters' structure
    points: list[int] = field(default_factory=list)  # point indices
    member: list[int] = field(default_factory=list)  # per point: index into ``traced``
    traced: list[Any] = field(default_factory=list)  # unique traced parameter pytrees
    build: tuple | None = None  # (loop, sim, ref, merge, samples, plant) of the first point
    hashes: dict = field(default_factory=dict)  # traced-parameter hash -> index into ``traced``


def _structure(tree) -> str:
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return str(treedef) + str([(np.shape(x), str(np.asarray(x).dtype)) for x in leaves])


def build_groups(configs: list[RunConfig], controllers: list[str]) -> list[Group]:
    """Build every point's controllers and group them by static settings (see module doc)."""
    groups: dict[str, Group] = {}
    dtype = str(jnp.zeros(()).dtype)
    for i, cfg in enumerate(configs):
        data = resolve(cfg)
        scn = cfg.scenario
        plant = plant_of(cfg)
        theta_nom = theta_of(plant)
        for key in controllers:
            ccfg = cfg.controllers[key]
            cdata = {
                k: v for k, v in data["controllers"][key].items() if k not in TRACED[ccfg.type]
            }
            limited = key in scn.actuator.apply_to
            static = {
                "controller": cdata,
                "scenario": data["scenario"],
                "plant": data["plant"],
                "seed": data["seed"],
                "limited": limited,
                "dtype": dtype,
                "version": _VERSION,
            }
            b = build_controller(key, ccfg, scn, plant, theta_nom)
            ctrl, params = b.ctrl, b.params
            if b.type == "npgmv":
                static["relative_degree"] = b.info["relative_degree"]
                traced = Weights(params.Pc, params.Fc, params.lam)
            else:
                traced = params
            gkey = _sha({"key": key, "static": static, "structure": _structure(traced)})
            g = groups.get(gkey)
            if g is None:
                g = groups[gkey] = Group(len(groups), key, static, gkey)
                steps = scn.steps
                ref = reference_signal(scn, plant, steps + getattr(ctrl, "preview_length", 1) + 1)
                loop = closed_loop(plant, ctrl, scn, steps, "metrics")
                sim = sim_params_for(plant, scn, theta_nom, limited)
                if b.type == "npgmv":
                    merge = (lambda base: lambda w: base._replace(Pc=w.Pc, Fc=w.Fc, lam=w.lam))(
                        params
                    )
                else:
                    merge = lambda p: p
                g.build = (loop, sim, ref, merge, _samples_for(cfg), plant)
            h = _sha(jax.tree_util.tree_map(np.asarray, traced))
            if h not in g.hashes:
                g.hashes[h] = len(g.traced)
                g.traced.append(traced)
            g.points.append(i)
            g.member.append(g.hashes[h])
    return list(groups.values())


def _varying_static(groups: list[Group], points: list[dict], paths) -> None:
    """Record, per group, the swept values it holds fixed (for the report)."""
    for g in groups:
        fixed = {}
        for p in paths:
            vals = {json.dumps(io.to_jsonable(points[i][p], "string")) for i in g.points}
            if len(vals) == 1:
                fixed[p] = points[g.points[0]][p]
        g.static["swept_fixed"] = fixed


def _safe(path: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", path).strip("_") or "param"


def _short(path: str) -> str:
    loc = parse_path(path)
    return str(loc[-1]) if loc else path


def _value_key(v) -> str:
    return json.dumps(io.to_jsonable(v, "string"), sort_keys=True)


def run_sweep(config: SweepConfig, out_dir, resume: bool = False, progress: bool = True) -> dict:
    """Run ``npgmv sweep`` (see the module docstring); returns the metrics dictionary."""
    t_start = time.perf_counter()
    from experiments.run import _check_precision

    _check_precision(config)
    out = Path(out_dir)
    points = grid_points(config)
    paths = list(config.grid)
    controllers = evaluated_controllers(config)
    configs = _point_configs(config, points)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    groups = build_groups(configs, controllers)
    _varying_static(groups, points, paths)
    build_s = time.perf_counter() - t0
    ocfg = config.objective
    terms = ocfg.terms
    _log(f"{len(points)} points x {len(controllers)} controller(s) in {len(groups)} group(s)")

    multi = jax.process_count() > 1
    from experiments.launch import share

    per_row: dict[tuple[int, str], dict] = {}
    group_info = []
    for g in groups:
        loop, sim, ref, merge, samples, plant = g.build
        scale = np.array([abs(c.scale) for c in plant.outputs])
        evaluate, counter = make_evaluate(
            loop, sim, ref, merge, cache_key="sweep-rollout:" + g.key, out_scale=scale
        )
        traces0 = counter["traces"]
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *g.traced)
        C = len(g.traced)
        t0 = time.perf_counter()
        res = run_search(
            evaluate,
            stacked,
            samples,
            chunk_size=min(config.chunk_size, C),
            out_dir=out / "groups" / f"g{g.id:03d}_{g.controller}",
            # several processes (experiments/launch.py) share the checkpoints: each may find the
            # others' manifest, so they all continue it (the CLI has checked the folder)
            resume=resume or multi,
            progress=progress,
            tag=f"{_VERSION}|{g.key}",
            share=share,  # several processes: whole chunks each (experiments/launch.py)
        )
        res["cost"] = rollout_cost(res, terms)
        wall = time.perf_counter() - t0
        summaries = [candidate_summary(res, c, ocfg, plant.m) for c in range(C)]
        for i, c in zip(g.points, g.member, strict=True):
            per_row[(i, g.controller)] = {"group": g.id, **summaries[c]}
        group_info.append(
            {
                "id": g.id,
                "controller": g.controller,
                "n_points": len(g.points),
                "n_unique": C,
                "n_samples": int(jax.tree_util.tree_leaves(samples)[0].shape[0]),
                "fixed": g.static["swept_fixed"],
                "traces": counter["traces"] - traces0,
                "wall_time_s": wall,
            }
        )
        _log(
            f"group {g.id} ({g.controller}, {g.static['swept_fixed'] or 'all static equal'}): "
            f"{len(g.points)} points, {C} distinct, {wall:.1f} s"
        )

    rows = []
    for i, pt in enumerate(points):
        for key in controllers:
            s = per_row[(i, key)]
            row = {"point": i, "controller": key}
            for p in paths:
                row[p] = pt[p]
            row.update(
                {
                    "group": s["group"],
                    "objective": s["objective"],
                    "n_diverged": s["n_diverged"],
                    "frac_diverged": s["n_diverged"] / s["n_samples"],
                }
            )
            for k in ("rms_error", "u_std", "max_rate"):
                for j, v in enumerate(s[f"mean_{k}"]):
                    row[f"mean_{k}[{j}]"] = v
            row["mean_cost"] = s["mean_cost"]
            row["qp_failures"] = s.get("qp_failures", 0)  # steps whose QP did not solve
            rows.append(row)
    if jax.process_index() != 0:  # a worker process of a local launch: process 0 reports
        return {"points": rows}
    io.write_csv(out / "results.csv", rows)

    best = {}
    for key in controllers:
        mine = [r for r in rows if r["controller"] == key]
        b = min(
            mine,
            key=lambda r: (
                r["objective"] if math.isfinite(r["objective"]) else math.inf,
                r["point"],
            ),
        )
        best[key] = {
            "point": b["point"],
            "overrides": points[b["point"]],
            "objective": b["objective"],
            "n_diverged": b["n_diverged"],
        }
    kind, opts, penalty = objective_spec(ocfg)
    wall = time.perf_counter() - t_start
    metrics = {
        "study": config.name,
        "mode": config.mode,
        "grid": {p: list(v) for p, v in config.grid.items()},
        "controllers": controllers,
        "n_points": len(points),
        "n_groups": len(groups),
        "samples": config.scenario.samples,
        "chunk_size": config.chunk_size,
        "dtype": str(jnp.zeros(()).dtype),
        "objective": {
            "kind": ocfg.kind,
            "alpha": ocfg.alpha,
            "kappa": ocfg.kappa,
            "diverged_penalty": ocfg.diverged_penalty,
            "terms": resolve(config)["objective"]["terms"],
        },
        "groups": group_info,
        "best": best,
        "points": [
            {
                "point": r["point"],
                "controller": r["controller"],
                "objective": r["objective"],
                "n_diverged": r["n_diverged"],
            }
            for r in rows
        ],
        "timings_s": {"build_s": build_s},
        "wall_time_s": wall,
    }
    io.write_json(out / "metrics.json", metrics)
    if config.output.figures:
        _figures(out, config, points, rows, controllers)
    for key, b in best.items():
        _log(
            f"best {key}: point {b['point']} {b['overrides']}: objective {b['objective']:.4g} "
            f"({b['n_diverged']} diverged)"
        )
    failed = [r for r in rows if r["qp_failures"]]
    if failed:
        names = ", ".join(sorted({r["controller"] for r in failed}))
        from experiments.report import qp_failure_warning

        subject = f"some steps of {len(failed)} of the {len(rows)} point runs ({names})"
        _log(
            "warning: " + qp_failure_warning(subject, "results.csv: qp_failures", config.precision)
        )
    _log(f"wall time {wall:.1f} s; results in {out}")
    return metrics


def _figures(out: Path, config: SweepConfig, points, rows, controllers) -> None:
    from experiments import plots

    fmt = [f for f in config.output.formats if f != "png"]
    dpi = config.output.dpi
    paths = list(config.grid)
    by = {(r["point"], r["controller"]): r for r in rows}
    for k, p in enumerate(paths):
        xs = list(config.grid[p]) if config.mode == "product" else [pt[p] for pt in points]
        xkeys = [_value_key(v) for v in xs]
        others = [q for q in paths if q != p] if config.mode == "product" else []
        series: dict[str, np.ndarray] = {}
        diverged: dict[str, np.ndarray] = {}
        for key in controllers:
            combos = {}
            for i, pt in enumerate(points):
                ok = tuple(_value_key(pt[q]) for q in others)
                combos.setdefault(ok, {})
                xk = _value_key(pt[p]) if config.mode == "product" else str(i)
                combos[ok][xk] = (by[(i, key)]["objective"], by[(i, key)]["frac_diverged"])
            for ok, vals in combos.items():
                parts = ([key] if len(controllers) > 1 else []) + [
                    f"{_short(q)}={json.loads(v)}" for q, v in zip(others, ok, strict=True)
                ]
                label = ", ".join(parts)
                keys = xkeys if config.mode == "product" else [str(i) for i in range(len(xs))]
                got = [vals.get(x, (np.nan, 0.0)) for x in keys]
                series[label] = np.array([g[0] for g in got], float)
                diverged[label] = np.array([g[1] for g in got], float)
        name = "sweep.png" if k == 0 else f"sweep_{_safe(p)}.png"
        try:
            logx = all(isinstance(v, (int, float)) and v > 0 for v in xs) and (
                max(xs) / min(xs) >= 20
            )
        except TypeError:
            logx = False
        plots.plot_sweep(
            xs,
            series if any(series) else next(iter(series.values())),
            out / name,
            param_name=p,
            objective_name=f"objective ({config.objective.kind})",
            logx=logx,
            diverged=diverged if any(series) else next(iter(diverged.values())),
            formats=fmt,
            dpi=dpi,
        )

    def total(r, stat):
        return sum(v for k, v in r.items() if k.startswith(f"mean_{stat}["))

    track = np.array([total(r, "rms_error") for r in rows])
    effort = np.array([total(r, "u_std") for r in rows])
    labels = [
        (f"{r['controller']} " if len(controllers) > 1 else "")
        + ", ".join(f"{_short(p)}={points[r['point']][p]}" for p in paths)
        for r in rows
    ]
    plots.plot_pareto(
        track,
        effort,
        labels,
        out / "pareto.png",
        xlabel="tracking: sum of RMS errors, display units (mean, non-diverged samples)",
        ylabel="effort: sum of control std, display units (mean, non-diverged samples)",
        formats=fmt,
        dpi=dpi,
    )
