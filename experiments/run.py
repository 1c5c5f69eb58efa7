"""``npgmv run``: every controller of a study on its scenario, nominal and Monte-Carlo.

Data flow: validated config -> :func:`experiments.build.build_study` (per plant variant) ->
batched closed-loop rollouts -> per-sample statistics in display units -> findings
(:mod:`experiments.findings`) -> report (:mod:`experiments.report`: ``metrics.json``, tables,
figures, ``samples.csv``).

The controllers in ``scenario.actuator.apply_to`` get the actuator limits at the plant input; the
ones in ``limited_copies`` are run once more with them, as ``<key>_limited``. With
``variants`` (named sets of config overrides, e.g. operating points) every controller runs on every
variant, keyed ``<key>@<variant>``.

Monte-Carlo samples are evaluated in chunks of ``scenario.mc_chunk``; each finished chunk is
written atomically under ``DIR/chunks/`` with a fingerprint of everything it depends on, so an
interrupted run resumes (``resume=True``) from the chunks already done, and a resume with a changed
config recomputes instead of mixing results.

Several processes (``execution.processes``, launched by ``npgmv run``; see
:mod:`experiments.launch`) run this same function: each computes whole chunks (process r the
r-th of every P missing ones, with the single process's batch shape, hence bit-equal results)
and the chunks are all-gathered; every process reads the same chunk files when resuming (a chunk's
fingerprint leaves ``execution`` out, so the process count may change between runs); only process
0 writes chunks and the report.

Entry point: :func:`run_study`.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import io
from experiments.build import build_study, closed_loop, draw_samples, sim_params_for
from experiments.config import resolve, variant_configs

__all__ = ["run_study", "sample_stats"]

_VERSION = "run-2"


def sample_stats(metrics, plant) -> dict[str, np.ndarray]:
    """Per-sample statistics (leading axis S) of rollout metrics, in display units."""
    out_scale = np.array([c.scale for c in plant.outputs])
    in_scale = np.array([c.scale for c in plant.inputs])
    clip = np.asarray(metrics.clip_fraction, float)
    if clip.ndim == 1:  # a scalar per sample: the same for every input
        clip = np.repeat(clip[:, None], plant.m, axis=1)
    return {
        "rms_error": np.asarray(metrics.rms_error, float) * np.abs(out_scale),
        "std_control": np.asarray(metrics.u_std, float) * np.abs(in_scale),
        "max_rate": np.asarray(metrics.max_rate, float) * np.abs(in_scale),
        "clipped_fraction": clip,
        "diverged": np.asarray(metrics.diverged, bool),
        "diverged_at": np.asarray(metrics.diverged_at, int),
        "max_violation": np.asarray(metrics.max_violation, float),
        "qp_failures": np.asarray(metrics.qp_failures, int),
    }


def _frozen_radius(study, b) -> dict:
    from npgmv_jax.stability import linearise_closed_loop, spectral_radius

    scn = study.config.scenario
    try:
        loop = closed_loop(study.plant, b.ctrl, scn, study.steps, "metrics")
        x0 = sim_params_for(study.plant, scn, study.theta_nom, False).x_init
        fl = linearise_closed_loop(loop, b.params, study.theta_nom, x_plant=x0)
        return {"frozen_spectral_radius": float(spectral_radius(fl))}
    except Exception as e:  # noqa: BLE001 - a diagnostic, recorded as data
        return {"frozen_spectral_radius_error": f"{type(e).__name__}: {e}"}


def _inverse_condition(b) -> dict:
    from npgmv_jax.stability import controller_inverse_condition

    try:
        ic = controller_inverse_condition(b.ctrl, b.params)
    except Exception as e:  # noqa: BLE001 - a diagnostic, recorded as data
        return {"inverse_condition_error": f"{type(e).__name__}: {e}"}
    zeros = [[float(z.real), float(z.imag)] for z in ic.zeros]
    return {
        "inverse_condition": {"zeros": zeros, "radius": float(ic.radius), "stable": bool(ic.stable)}
    }


def stability_diagnostics(studies, full: bool = True) -> dict:
    """Design-time stability facts of each NPGMV controller at the nominal operating point.

    ``inverse_condition`` (``N = 0``, ``W1 = I``): the transmission zeros of ``Fck - Y0' Pc W'``,
    the closed-loop roots of the N = 0 law (paper (90)), their radius and whether all lie inside
    the unit circle. With ``full``, every NPGMV controller's ``frozen_spectral_radius``: of the
    frozen (linearised) closed loop of the true plant at rest and the controller (paper §6; < 1
    is stable; one linearisation each). Failures are recorded as text, never raised.
    """
    out = {}
    for v, study in studies.items():
        for key, b in study.controllers.items():
            n0 = b.type == "npgmv" and b.ctrl.horizon == 0 and b.ctrl.input_subsystem.is_identity
            if b.type != "npgmv" or not (full or n0):
                continue
            d = _frozen_radius(study, b) if full else {}
            if n0:
                d.update(_inverse_condition(b))
            out[key if v is None else f"{key}@{v}"] = d
    return out


def _n0_prediction(stability: dict, results: dict) -> dict | None:
    """Finding: the stable-inverse condition predicts every N = 0 controller's nominal outcome."""
    from experiments.findings import finding

    rows = []
    for name, d in stability.items():
        if "inverse_condition" not in d or name not in results:
            continue
        res = results[name].get("nominal", results[name]["samples"])
        bounded = not bool(np.asarray(res["diverged"]).reshape(-1)[0])
        rows.append(
            (name, d["inverse_condition"]["stable"], bounded, d["inverse_condition"]["radius"])
        )
    if not rows:
        return None
    ev = "; ".join(
        f"{n}: radius {rad:.4f} ({'stable' if p else 'unstable'}), run {'bounded' if b else 'diverged'}"
        for n, p, b, rad in rows
    )
    return finding(
        "the stable-inverse condition of the N = 0 law (paper (90)) predicts each N = 0 "
        "controller's nominal outcome",
        [p == b for _, p, b, _ in rows],
        ev,
    )


def _fingerprint(obj: Any) -> str:
    text = json.dumps(io.to_jsonable(obj, "string"), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _check_precision(config) -> None:
    active = "float64" if jax.config.jax_enable_x64 else "float32"
    if active != config.precision:
        raise ValueError(
            f"precision: the config asks for {config.precision} but JAX runs in {active}; set it "
            "once at the entry point (experiments.execution.use_precision(config.precision)) "
            "before anything is built"
        )


class _Chunks:
    """Atomically written, fingerprinted chunk results under ``out/chunks/`` (resumable)."""

    def __init__(self, out: Path | None, resume: bool):
        self.dir = None if out is None else out / "chunks"
        self.resume = resume

    def path(self, name: str, i: int) -> Path | None:
        return None if self.dir is None else self.dir / f"{name.replace('@', '_at_')}-{i:05d}.npz"

    def load(self, name: str, i: int, fp: str):
        p = self.path(name, i)
        if not (self.resume and p is not None and p.is_file()):
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                if str(z["_fingerprint"]) != fp:
                    return None
                return {k: z[k] for k in z.files if k != "_fingerprint"}
        except (OSError, ValueError, KeyError):
            return None  # unreadable: recompute

    def save(self, name: str, i: int, fp: str, arrays: dict) -> None:
        p = self.path(name, i)
        if p is None or jax.process_index() != 0:  # several processes: process 0 writes
            return
        import io as _pyio

        buf = _pyio.BytesIO()
        np.savez(buf, _fingerprint=np.asarray(fp), **arrays)
        io.write_bytes(p, buf.getvalue())


def _mc_stats(study, name, b, limited, thetas, keys, scn, exe, chunks, fp, bar, timer=None):
    from experiments.execution import batched_rollout

    plant = study.plant
    loop = closed_loop(plant, b.ctrl, scn, study.steps, "metrics")
    base = sim_params_for(plant, scn, study.theta_nom, limited)
    axes = jax.tree_util.tree_map(lambda _: None, base)._replace(
        theta=jax.tree_util.tree_map(lambda _: 0, base.theta)
    )
    # several processes without sharding (a local launch, experiments/launch.py): each process
    # runs whole chunks on its own device, with the single process's batch shape (so the same
    # compiled program and bit-equal results), and the finished chunks are all-gathered
    P = jax.process_count() if not exe["shard"] else 1
    f = batched_rollout(loop.rollout, (axes, None, None, 0), exe["shard"])
    S, C = keys.shape[0], scn.mc_chunk
    ref = jnp.asarray(study.reference)
    starts = list(range(0, S, C))
    parts: list = [None] * len(starts)
    for i in range(len(starts)):  # decided by every process from the same files, up front
        parts[i] = chunks.load(name, i, fp)
        if parts[i] is not None:
            bar.update(1)
            if timer is not None:
                timer.done(name, 0.0, computed=False)
    todo = [i for i, p in enumerate(parts) if p is None]
    rank = jax.process_index() if P > 1 else 0
    for g in range(0, len(todo), P):
        group = todo[g : g + P]
        t_chunk = time.perf_counter()
        mine = group[rank] if rank < len(group) else group[0]  # spare processes repeat one
        idx = np.arange(starts[mine], starts[mine] + C) % S  # pad the last chunk (one shape)
        sim_c = base._replace(theta=jax.tree_util.tree_map(lambda a, ix=idx: a[ix], thetas))
        met = f(sim_c, b.params, ref, keys[idx]).metrics
        stats = sample_stats(met, plant)
        if P > 1:
            from jax.experimental import multihost_utils

            every = multihost_utils.process_allgather(stats, tiled=False)
            per = [{k: np.asarray(v[r]) for k, v in every.items()} for r in range(len(group))]
        else:
            per = [stats]
        for i, st in zip(group, per, strict=True):
            n_real = min(C, S - starts[i])
            parts[i] = {k: v[:n_real] for k, v in st.items()}
            chunks.save(name, i, fp, parts[i])
            bar.update(1)
        if timer is not None:  # the measured time left (experiments.execution.ChunkTimer)
            dt = (time.perf_counter() - t_chunk) / len(group)
            for _ in group:
                timer.done(name, dt)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def run_study(
    config,
    out_dir=None,
    samples: int | None = None,
    seed: int | None = None,
    progress: bool = True,
    resume: bool = False,
) -> dict:
    """Run the study; write its report to ``out_dir`` (None: nothing written). Returns the
    report dictionary (``metrics.json``'s content). ``samples``/``seed`` default to the config's.
    """
    from tqdm.auto import tqdm

    from experiments import report as rep
    from experiments.execution import start
    from experiments.findings import evaluate_findings

    t_start = time.perf_counter()
    exe = start(config.execution)
    _check_precision(config)
    out = None if out_dir is None else Path(out_dir)
    scn = config.scenario
    S = scn.samples if samples is None else int(samples)
    seed = config.seed if seed is None else int(seed)
    mc = S > 1
    vcfgs = variant_configs(config)
    variants = list(vcfgs)
    k_theta, k_noise = jax.random.split(jax.random.PRNGKey(seed))
    nominal_key = jax.random.fold_in(k_noise, 0)
    chunks = _Chunks(out, resume)
    skip = ("output", "execution", "name", "description")
    relevant = {k: d for k, d in resolve(config).items() if k not in skip}
    results: dict[str, dict] = {}
    trajectories: dict[str, dict] = {}
    drawn_by_variant: dict[str, dict] = {}
    compile_times: dict[str, float] = {}
    info: dict[str, Any] = {}
    studies = {v: build_study(c) for v, c in vcfgs.items()}
    jobs = []
    for v, study in studies.items():
        suffix = "" if v is None else f"@{v}"
        act = study.config.scenario.actuator
        for key, b in study.controllers.items():
            jobs.append((key + suffix, v, key, b, key in act.apply_to))
            if key in act.limited_copies:
                jobs.append((f"{key}_limited{suffix}", v, key, b, True))
            if b.info:
                info[key + suffix] = b.info
    n_chunks = math.ceil(S / scn.mc_chunk) if mc else 0
    bar = tqdm(
        total=len(jobs) * (1 + n_chunks), desc=config.name, disable=not progress, unit="batch"
    )
    mc_data = {}
    from experiments.execution import ChunkTimer

    timer = ChunkTimer(len(jobs) * n_chunks, scn.mc_chunk) if progress and mc else None
    if mc:
        from tuning.uncertainty import noise_keys

        keys = noise_keys(k_noise, S)
        for v in variants:
            drawn_samples, drawn = draw_samples(vcfgs[v], S, k_theta)
            mc_data[v] = (drawn_samples.theta, drawn)
            drawn_by_variant[v or ""] = drawn
    for name, v, _key, b, limited in jobs:
        study = studies[v]
        plant, scn = study.plant, study.config.scenario
        loop = closed_loop(plant, b.ctrl, scn, study.steps, "full")
        t0 = time.perf_counter()
        sim = sim_params_for(plant, scn, study.theta_nom, limited)
        res = jax.jit(loop.rollout)(sim, b.params, jnp.asarray(study.reference), nominal_key)
        jax.block_until_ready(res)
        compile_times[name] = time.perf_counter() - t0
        bar.update(1)
        tr = res.trajectory
        trajectories[name] = {
            "y": np.asarray(tr.y),
            "u": np.asarray(tr.u),
            "r": np.asarray(tr.r),
            "diverged_at": np.asarray(res.metrics.diverged_at, int),  # first bad step, -1: none
        }
        nominal = sample_stats(jax.tree_util.tree_map(lambda a: a[None], res.metrics), plant)
        if not mc:
            results[name] = {"samples": nominal}
            continue
        thetas, _ = mc_data[v]
        fp = _fingerprint({"v": _VERSION, "config": relevant, "S": S, "seed": seed, "name": name})
        st = _mc_stats(study, name, b, limited, thetas, keys, scn, exe, chunks, fp, bar, timer)
        results[name] = {"samples": st, "nominal": nominal}
    bar.close()
    plant0 = studies[variants[0]].plant
    stats = {n: r["samples"] for n, r in results.items()}
    findings = evaluate_findings(config.findings, {v: s.plant for v, s in studies.items()}, stats)
    wall = time.perf_counter() - t_start
    steps = studies[variants[0]].steps
    report = rep.study_report(
        config, plant0, results, findings, info, compile_times, wall, S, seed, steps
    )
    report["execution"] = exe
    analysis = {}
    for v, study in studies.items():
        if study.plant.analysis is not None:
            analysis[v or "nominal"] = study.plant.analysis(Ts=study.config.scenario.Ts)
    if analysis:
        report["plant_analysis"] = analysis
    if config.output.stability != "none" and exe["process_id"] == 0:
        t0 = time.perf_counter()
        report["stability"] = stability_diagnostics(studies, full=config.output.stability == "full")
        report["stability_s"] = time.perf_counter() - t0
        n0 = _n0_prediction(report["stability"], results)
        if n0 is not None:
            report["findings"]["n0_stability_condition_predicts"] = n0
    if exe["process_id"] != 0 or out is None:
        return report
    t0 = time.perf_counter()
    rep.write_study(out, config, report, results, trajectories, studies, drawn_by_variant, mc)
    report["write_s"] = time.perf_counter() - t0
    report["total_s"] = time.perf_counter() - t_start
    io.write_json(out / "metrics.json", rep._json_part(report))
    rep.print_summary(report, out)
    return report
