"""Evaluation for ``npgmv tune``: rollout costs, robust objectives, the batched rollouts, the
search, and the frozen-loop checks (stability screen, margin points, the PID screen's hit rate).

One compiled rollout serves every evaluation of a tune (:class:`RolloutEvaluator`): a jitted
``vmap`` over a fixed number ``search.rollout_batch`` of ``(weights, theta, noise key)`` triples;
any set of rollouts (candidates x train samples in the search, stages x held-out samples in the
report, one refinement step on held-out and validation samples, every PID candidate on the
nominal plant) is cut into batches of that size (the last one padded), so the rollout compiles
once whatever the shapes. With several processes (``execution.processes``, ``jax.distributed``)
the batches are split over them (:func:`experiments.launch.share`: whole batches of that size,
all-gathered), so every evaluation gives the same bits as in one process.

Per rollout cost (``search.objective.terms``, the plant's display units)::

    cost = tracking * sum_j RMS(r_j - y_j) + effort * sum_j std(u_j)
           + rate * sum_j max|du_j| + violation * max constraint violation

and per candidate the robust objective over samples (:func:`tuning.objectives.robust_objective`),
a diverged sample costing ``diverged_penalty`` and being counted.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from collections.abc import Callable, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import io
from experiments.build import draw_samples as _draw
from tuning.objectives import robust_objective
from tuning.search import run_search
from tuning.uncertainty import MonteCarloSamples

__all__ = [
    "RolloutEvaluator",
    "candidate_summary",
    "draw_samples",
    "evaluate_weights",
    "make_evaluate",
    "margin_points",
    "objective_spec",
    "objective_values",
    "rollout_cost",
    "search",
    "spectral_radii",
    "stability_screen",
]


# ---------------------------------------------------------------------------------------------
# Small helpers


def _sha(obj: Any) -> str:
    text = json.dumps(io.to_jsonable(obj, "string"), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _dtype_name() -> str:
    return str(jnp.zeros(()).dtype)


def _log(msg: str) -> None:
    print(f"npgmv tune: {msg}", file=sys.stderr, flush=True)


def _take(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def _host(tree):
    """The leaves as NumPy arrays: the evaluator gathers its batches on the host, because an
    eager ``jnp`` gather compiles an XLA program for every new leaf shape (~40 of them in a tune,
    measured 1.5 s of compile for the gathers alone)."""
    return jax.tree_util.tree_map(np.asarray, tree)


# ---------------------------------------------------------------------------------------------
# Objective


def objective_spec(ocfg) -> tuple[str, dict, float]:
    """``(kind, options, penalty)`` for :func:`tuning.objectives.robust_objective` from an
    :class:`~experiments.config.ObjectiveConfig`. The config's ``alpha`` is the tail fraction
    (``cvar`` = mean of the worst ``alpha`` of the samples); tuning's is the confidence level,
    ``1 - alpha``."""
    kind = {"mean": "mean", "mean_std": "mean_plus_kstd", "cvar": "cvar", "worst": "worst_case"}[
        ocfg.kind
    ]
    opts: dict[str, float] = {}
    if kind == "mean_plus_kstd":
        opts["kappa"] = float(ocfg.kappa)
    if kind == "cvar":
        opts["alpha"] = 1.0 - float(ocfg.alpha)
    return kind, opts, float(ocfg.diverged_penalty)


def _metrics_dict(met, out_scale) -> dict:
    """Rollout metrics as a flat dict (RMS error in the outputs' display units)."""
    return {
        "rms_error": met.rms_error * jnp.asarray(out_scale, met.rms_error.dtype),
        "u_std": met.u_std,
        "max_rate": met.max_rate,
        "max_violation": met.max_violation,
        "diverged": met.diverged,
        "diverged_at": met.diverged_at,
        "qp_failures": met.qp_failures,
    }


def rollout_cost(res: Mapping[str, Any], terms) -> Any:
    """Per-rollout cost (..., ) from metrics (..., m): see the module docstring. Works on NumPy
    and traced arrays; non-finite where the rollout diverged (penalised by the objective)."""
    xp = jnp if any(isinstance(v, jax.Array) for v in res.values()) else np
    cost = terms.tracking * xp.sum(res["rms_error"], axis=-1)
    if terms.effort:
        cost = cost + terms.effort * xp.sum(res["u_std"], axis=-1)
    if terms.rate:
        cost = cost + terms.rate * xp.sum(res["max_rate"], axis=-1)
    if terms.violation:
        cost = cost + terms.violation * res["max_violation"]
    return cost


def objective_values(costs, diverged, ocfg) -> tuple[np.ndarray, np.ndarray]:
    """Robust objective (C,) and diverged counts (C,) of costs and flags (C, S)."""
    kind, opts, penalty = objective_spec(ocfg)
    ov = robust_objective(
        jnp.asarray(costs), jnp.asarray(diverged, bool), kind, penalty=penalty, **opts
    )
    return np.asarray(ov.value, float), np.asarray(ov.n_diverged, int)


def candidate_summary(res: Mapping[str, np.ndarray], i: int, ocfg, M: int) -> dict:
    """Objective and mean metrics of candidate row ``i`` of an evaluation (C, S, ...)."""
    value, n_div = objective_values(res["cost"][i : i + 1], res["diverged"][i : i + 1], ocfg)
    ok = ~np.asarray(res["diverged"][i], bool)
    out = {"objective": float(value[0]), "n_diverged": int(n_div[0]), "n_samples": int(ok.size)}
    for k in ("rms_error", "u_std", "max_rate"):
        a = np.asarray(res[k][i], float)
        out[f"mean_{k}"] = a[ok].mean(axis=0).tolist() if ok.any() else [math.nan] * M
    out["mean_cost"] = float(np.asarray(res["cost"][i])[ok].mean()) if ok.any() else math.nan
    if "qp_failures" in res:  # steps whose QP did not report success, summed over the samples
        out["qp_failures"] = int(np.sum(np.asarray(res["qp_failures"][i])))
    return out


# ---------------------------------------------------------------------------------------------
# Samples


def draw_samples(config, n: int, key=None) -> MonteCarloSamples:
    """``n`` Monte-Carlo samples of the true plant (``plant.uncertainty``) and noise keys, from the
    config's seed (or ``key``; the same config always gives the same samples)."""
    key = jax.random.PRNGKey(config.seed) if key is None else key
    return _draw(config, n, key)[0]


# ---------------------------------------------------------------------------------------------
# Compiled rollouts (cached by the static configuration, so a resume or a test in the same
# process does not compile the same rollout twice)

_COMPILED: dict[str, tuple[Callable, dict]] = {}
_COMPILED_MAX = 32


def _cached(key: str, make: Callable[[dict], Callable]) -> tuple[Callable, dict]:
    hit = _COMPILED.get(key)
    if hit is None:
        counter = {"traces": 0}
        hit = (make(counter), counter)
        if len(_COMPILED) >= _COMPILED_MAX:
            _COMPILED.pop(next(iter(_COMPILED)))
        _COMPILED[key] = hit
    return hit


def make_evaluate(
    loop, sim, ref, merge: Callable[[Any], Any], cache_key: str | None = None, out_scale=None
):
    """``evaluate(traced_batch, samples) -> {metric: (C, S, ...)}``: one jitted
    ``vmap(candidates) o vmap(samples)`` of ``loop.rollout`` with ``merge(traced) -> ctrl params``
    (used by ``npgmv sweep``; the tune uses :class:`RolloutEvaluator`). It runs on this process's
    device; across several processes (``execution.processes``) the sweep gives each process whole
    chunks (``run_search(share=experiments.launch.share)``).

    Returns ``(evaluate, counter)``; ``counter["traces"]`` counts how often the rollout was traced
    (once per distinct batch shape). With ``cache_key`` the compiled function is reused across
    calls; the key must determine ``loop``, ``sim``, ``ref`` and ``merge`` completely.
    """
    scale = np.ones(np.shape(ref)[-1]) if out_scale is None else np.asarray(out_scale)

    def make(counter):
        ref_j = jnp.asarray(ref)

        def one(traced, theta, key):
            counter["traces"] += 1
            params = merge(traced)
            met = loop.rollout(sim._replace(theta=theta), params, ref_j, key).metrics
            return _metrics_dict(met, scale)

        grid = jax.vmap(jax.vmap(one, in_axes=(None, 0, 0)), in_axes=(0, None, None))
        f = jax.jit(grid)
        return lambda batch, samples: f(batch, samples.theta, samples.noise_key)

    if cache_key is None:
        counter = {"traces": 0}
        return make(counter), counter
    return _cached(cache_key, make)


class RolloutEvaluator:
    """Rollouts of ``(weights, theta, noise key)`` triples in compiled batches of ``batch``.

    ``pairs(weights (n, ...), theta (n, ...), keys (n, 2)) -> {metric: (n, ...)}`` (NumPy) and
    ``grid(weights (C, ...), samples) -> {metric: (C, S, ...)}`` (every candidate on every sample;
    the ``evaluate`` of :func:`tuning.search.run_search`). ``counter["traces"]``: how often the
    rollout was traced (once, unless the weights' shapes change).
    """

    def __init__(self, loop, sim, ref, merge, out_scale, batch: int, cache_key: str | None):
        self.batch = int(batch)

        def make(counter):
            ref_j = jnp.asarray(ref)
            scale = np.asarray(out_scale, float)

            def one(w, theta, key):
                counter["traces"] += 1
                met = loop.rollout(sim._replace(theta=theta), merge(w), ref_j, key).metrics
                return _metrics_dict(met, scale)

            return jax.jit(jax.vmap(one))

        if cache_key is None:
            self.counter = {"traces": 0}
            self._f = make(self.counter)
        else:
            self._f, self.counter = _cached(f"{cache_key}|flat{self.batch}", make)

    def pairs(self, weights, theta, keys) -> dict[str, np.ndarray]:
        n = int(np.shape(keys)[0])
        if n == 0:
            raise ValueError("pairs: expected at least one rollout, got none")
        from experiments.launch import share

        B = self.batch
        starts = list(range(0, n, B))
        weights, theta, keys = _host(weights), _host(theta), np.asarray(keys)

        def batch(j: int) -> dict[str, np.ndarray]:
            idx = np.minimum(np.arange(starts[j], starts[j] + B), n - 1)
            res = self._f(_take(weights, idx), _take(theta, idx), keys[idx])
            return {name: np.asarray(v) for name, v in res.items()}

        # several processes (execution.processes): each computes whole batches of this shape,
        # all-gathered (experiments.launch.share), so the results are bit-equal to one process's
        parts = share(batch, len(starts))
        return {
            name: np.concatenate(
                [p[name][: min(B, n - a)] for p, a in zip(parts, starts, strict=True)]
            )
            for name in parts[0]
        }

    def grid(self, weights, samples) -> dict[str, np.ndarray]:
        C = int(jax.tree_util.tree_leaves(weights)[0].shape[0])
        S = int(samples.noise_key.shape[0])
        ci, si = np.repeat(np.arange(C), S), np.tile(np.arange(S), C)
        res = self.pairs(
            _take(_host(weights), ci), _take(_host(samples.theta), si),
            np.asarray(samples.noise_key)[si],
        )  # fmt: skip
        return {k: v.reshape(C, S, *v.shape[1:]) for k, v in res.items()}

    def on(self, w, samples) -> dict[str, np.ndarray]:
        """One candidate ``w`` (no leading axis) on every sample: ``{metric: (1, S, ...)}``."""
        S = int(samples.noise_key.shape[0])
        ws = jax.tree_util.tree_map(lambda a: np.broadcast_to(a, (S, *np.shape(a))), _host(w))
        res = self.pairs(ws, samples.theta, samples.noise_key)
        return {k: v[None] for k, v in res.items()}


def evaluate_weights(
    problem,
    weights,
    samples,
    *,
    out_dir=None,
    resume=False,
    chunk_size: int | None = None,
    progress: bool = False,
    tag: str = "",
) -> dict[str, np.ndarray]:
    """Metrics and cost (C, S, ...) of stacked ``weights`` on ``samples`` (via ``run_search``:
    chunked, resumable under ``out_dir``)."""
    C = jax.tree_util.tree_leaves(weights)[0].shape[0]
    cs = C if chunk_size is None else min(int(chunk_size), C)
    res = run_search(
        problem.evaluator.grid,
        weights,
        samples,
        chunk_size=cs,
        out_dir=out_dir,
        resume=resume,
        progress=progress,
        tag=f"{problem.tag}|{tag}",
    )
    res["cost"] = rollout_cost(res, problem.config.search.objective.terms)
    return res


def search(
    problem,
    out_dir=None,
    resume: bool = False,
    *,
    chunk_size: int | None = None,
    progress: bool = True,
    evaluate: Callable | None = None,
) -> dict[str, np.ndarray]:
    """Every candidate on every train sample (``run_search``, chunked, resumable).

    Returns the metrics (C, S, ...) plus ``cost`` (C, S). ``evaluate`` replaces the compiled
    rollout (tests use it to interrupt a search).
    """
    if evaluate is None:
        evaluate = problem.evaluator.grid
        problem.counters["rollout"] = problem.evaluator.counter
    cs = problem.config.search.chunk_size if chunk_size is None else chunk_size
    res = run_search(
        evaluate,
        problem.weights,
        problem.train,
        chunk_size=int(cs),
        out_dir=out_dir,
        resume=resume,
        progress=progress,
        tag=problem.tag + "|search",
    )
    res["cost"] = rollout_cost(res, problem.config.search.objective.terms)
    return res


# ---------------------------------------------------------------------------------------------
# Frozen loops: the stability screen of every candidate, the margin points of the guard


def _linearise(problem, name: str):
    """``f(weights, thetas (P, ...)) -> FrozenLoop (P, ...)``: the frozen loop of one candidate
    at every plant parameter point, jit-compiled once (cached)."""
    from npgmv_jax.stability import linearise_closed_loop

    merge, loop, x0 = problem.merge, problem.loop, problem.sim.x_init

    def make(counter):
        def at(w, theta):
            counter["traces"] += 1
            return linearise_closed_loop(loop, merge(w), theta, x_plant=x0)

        return jax.jit(jax.vmap(at, in_axes=(None, 0)))

    f, counter = _cached(f"{name}:{problem.static_key}", make)
    problem.counters[name] = counter
    return f


def spectral_radii(problem, w, thetas) -> np.ndarray:
    """Spectral radius (P,) of candidate ``w``'s frozen loop at each plant point of ``thetas``
    (reachable modes, :func:`npgmv_jax.stability.spectral_radius`; NaN where it fails)."""
    from npgmv_jax.stability import spectral_radius

    loops = _host(_linearise(problem, "frozen_loop")(w, thetas))
    P = int(jax.tree_util.tree_leaves(thetas)[0].shape[0])
    out = np.full(P, np.nan)
    for p in range(P):
        try:
            out[p] = spectral_radius(_take(loops, p))
        except (ValueError, np.linalg.LinAlgError):
            pass
    return out


def stability_screen(problem, chunk: int = 16) -> dict[str, np.ndarray]:
    """Spectral radius and small-gain margin of every candidate's frozen loop on the nominal true
    plant at rest (recorded in ``results.csv``, not used for ranking)."""
    from npgmv_jax.stability import small_gain_margin, spectral_radius

    f = _linearise(problem, "frozen_loop")
    theta1 = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], problem.theta_true)
    C = len(problem.candidates)
    rho, sg = np.full(C, np.nan), np.full(C, np.nan)
    weights = _host(problem.weights)
    for i in range(C):
        li = _take(_host(f(_take(weights, i), theta1)), 0)
        try:
            rho[i] = spectral_radius(li)
            sg[i] = small_gain_margin(li)
        except (ValueError, np.linalg.LinAlgError):
            pass
    return {"spectral_radius": rho, "small_gain_margin": sg}


def _extremes(dist, nominal) -> tuple[np.ndarray, np.ndarray] | None:
    """The low and high extreme of a validated distribution (None for ``fixed``): the ends of a
    uniform, of ``nominal (1 +- frac)``, of a truncated normal (else mean +- 3 std), of
    ``nominal exp(+-3 sigma)``, and the smallest / largest choice."""
    f, nom = dist.fields, np.asarray(nominal, float)
    if dist.kind == "uniform_frac":
        return nom * (1 - f["frac"]), nom * (1 + f["frac"])
    if dist.kind == "uniform":
        return f["low"], f["high"]
    if dist.kind == "normal":
        mean = f.get("mean", nom)
        return f.get("low", mean - 3 * f["std"]), f.get("high", mean + 3 * f["std"])
    if dist.kind == "lognormal":
        return nom * np.exp(-3 * f["sigma"]), nom * np.exp(3 * f["sigma"])
    if dist.kind == "choice":
        return f["values"].min(axis=0), f["values"].max(axis=0)
    return None


def margin_points(plant, nominal: Mapping[str, Any], spec: Mapping, supports=None):
    """``(labels, theta (P, ...))``: the nominal plant and each parameter of the uncertainty
    ``spec`` at its low and high extreme (:func:`_extremes`), the others nominal."""
    from tuning.uncertainty import validate_spec

    dists = validate_spec(spec, dict(nominal), supports)
    rows, labels = [dict(nominal)], ["nominal"]
    for name, d in dists.items():
        ends = _extremes(d, nominal[name])
        if ends is None:
            continue
        for side, v in zip(("low", "high"), ends, strict=True):
            rows.append({**nominal, name: v})
            labels.append(f"{name}={side}")
    dt = jnp.zeros(()).dtype
    stacked = {
        k: jnp.asarray(np.stack([np.asarray(r[k], float) for r in rows]), dt) for k in nominal
    }
    return labels, jax.vmap(plant.theta)(stacked)


def _record_weights(problem, rec):
    """The PID-derived weights of a screened-out ``pid`` record (None if they do not exist)."""
    from tuning.pid import PIDGains, pid_start_weights
    from tuning.weights import Weights

    ccfg = problem.config.controllers[problem.key]
    profile = [list(r) for r in ccfg.profile] if ccfg.profile is not None else None
    g = PIDGains(*(np.asarray(rec[f], float) for f in ("kp", "ki", "kd", "tf")))
    try:
        pw = pid_start_weights(
            problem.model, problem.theta_true, g, Ts=problem.config.scenario.Ts,
            beta=ccfg.beta, horizon=ccfg.horizon, profile=profile,
            form="velocity" if ccfg.weights.pid_form == "velocity" else "absolute",
            scaling=ccfg.weights.control.horizon_scaling,
        )  # fmt: skip
    except ValueError:
        return None
    s = ccfg.weights.control.scale
    return Weights(pw.Pc, pw.Fc._replace(Cf=pw.Fc.Cf * s, F0=pw.Fc.F0 * s), problem.base_params.lam)


def nominal_runs(problem) -> dict | None:
    """The PID screen's hit rate (family ``pid``): every generated candidate (kept ones from the
    stack, screened-out ones built here) in one rollout on the nominal plant with the scenario's
    limits; ``passed the screen`` against ``bounded`` (:func:`tuning.screen.hit_rate`).

    Returns ``{"by_record": {record: bounded}, "hit": confusion counts and rates, "n_simulated",
    "n_unsimulated"}`` or None for another family."""
    from tuning.screen import hit_rate
    from tuning.weights import pad_weights, stack_weights, weight_sizes

    fam = problem.family
    if fam.name != "pid":
        return None
    idx, ws, passed = [], [], []
    for j, rec in enumerate(fam.records):
        if j in fam.kept_index:
            w = problem.weights_of(fam.kept_index[j])
        else:
            w = _record_weights(problem, rec)
            if w is None:
                continue
        idx.append(j)
        ws.append(w)
        passed.append(not rec["reason"])
    n_p, n_f = problem.sizes
    sizes = [weight_sizes(w) for w in ws]
    if any(a > n_p or b > n_f for a, b in sizes):  # a dropped one larger than the stack
        n_p, n_f = max(n_p, *(a for a, _ in sizes)), max(n_f, *(b for _, b in sizes))
        _log("nominal runs: screened-out candidates need a larger realisation (one more compile)")
    if (n_p, n_f) != problem.sizes:
        ev = RolloutEvaluator(
            problem.loop, problem.sim, problem.ref, problem.merge, problem.out_scale,
            problem.config.search.rollout_batch, f"{problem.static_key}|{(n_p, n_f)}",
        )  # fmt: skip
    else:
        ev = problem.evaluator
    W = stack_weights([pad_weights(w, n_p, n_f) for w in ws], (n_p, n_f))
    n = len(ws)
    nom = problem.nominal
    theta = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a[0], (n, *a.shape[1:])), nom.theta)
    keys = jnp.broadcast_to(nom.noise_key[0], (n, *nom.noise_key.shape[1:]))
    res = ev.pairs(W, theta, keys)
    bounded = ~np.asarray(res["diverged"], bool)
    start = fam.start_record is not None
    gen = [k for k, j in enumerate(idx) if not (start and j == 0)]
    hit = hit_rate(np.asarray(passed)[gen], bounded[gen])
    return {
        "by_record": {j: bool(b) for j, b in zip(idx, bounded, strict=True)},
        "hit": hit,
        "n_simulated": len(gen),
        "n_unsimulated": fam.n_generated - len(gen),
    }
