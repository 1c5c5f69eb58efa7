"""``npgmv tune``: robust weight search and gradient refinement of an NPGMV controller (§9-10).

Data flow: validated ``TuneConfig`` -> candidate weightings (stacked ``Pc, Fc, Lambda``) x
Monte-Carlo samples of the uncertain arm -> one batched rollout per chunk (``jax.vmap`` over
candidates and over samples, :func:`tuning.search.run_search`, resumable) -> per-rollout cost ->
robust objective per candidate -> ranking, stability screen -> optax refinement of the best
candidates' log-scales -> report (``results.csv``, ``best.yaml``, ``metrics.json``, figures).

Candidates (``search.candidates``; candidate 0 is always the config's own weights, ``start``):

- ``kp``, ``ki``, ``kd``: PID gains of the error weighting (needs ``weights.error`` to be a PID).
  With ``control.F0: auto`` these are the PID-derived weightings of spec §9
  (:func:`tuning.pid.pid_family`: ``Pc = K`` or ``(1 - z^-1) K``, ``F0 = (Ep E0)'``; for a horizon
  ``N > 0`` the scaled starting point ``Pc / sqrt(N + 1)``); with an explicit ``F0`` the gains set
  ``Pc = K`` (:func:`tuning.pid.pid_error_weighting`, the same transfer function as ``npgmv run``
  builds) and ``Fc`` stays the config's.
- ``error_scale``, ``f0_scale``, ``lambda_scale``: per-joint multipliers of ``Pc`` (its output row
  per joint; for a PID, all three gains), of ``Fc`` (``F0`` and its dynamic part; with
  ``F0: auto`` a scalar multiplying ``control.scale``) and of ``Lambda`` (the column per joint).

A grid is the Cartesian product of the axes' values (in the order written); a random search draws
``n`` candidates, each axis uniformly or log-uniformly in its range (a per-joint range draws each
joint independently, a scalar range one value for both joints), from ``numpy``'s generator seeded by
the config's ``seed`` and the axis name (reproducible).

Samples: ``n_train + n_heldout`` draws of ``plant.uncertainty`` (and a noise key each) from the
config's ``seed``; the first ``n_train`` rank and refine, the others are only ever evaluated
(start, the search's best, the refined weights). The tuned controller keeps the nominal model.

Per rollout cost (``search.objective.terms``)::

    cost = tracking * sum_j RMS(r_j - y_j) + effort * sum_j std(u_j)
           + rate * sum_j max|Δu_j| + violation * max constraint violation

(in the plant's display units: degrees and N m for the arm)

and per candidate the robust objective over samples (``mean``, ``mean_std`` = mean + kappa std,
``cvar`` = mean of the worst ``alpha`` fraction, ``worst``), a diverged sample costing
``diverged_penalty`` and being counted (never averaged in silently).

Stability screen (``search.stability``): the frozen (LTI) loop of the nominal true arm at rest with
each candidate's controller, rate limits left out (:mod:`npgmv_jax.stability`): spectral radius of
its reachable modes and the small-gain margin ``1/||S1||_inf``. Recorded, not used for ranking.

Refinement (``refine``): for each of the ``top_k`` best candidates, optax (Adam) on the logs of
positive multipliers of its continuous weighting parameters, per joint: the PID gains ``kp, ki,
kd`` of a PID error weighting (those not zero; ``Pc``, and with ``F0: auto`` ``F0``, are linear in
the gains for a fixed filter constant, :class:`GainBasis`, so this is exact), otherwise the scale
of ``Pc``; then the scales of ``Fc`` and ``Lambda`` where these are not zero. It minimises the
train objective through the differentiable rollouts. The gradient is computed in *forward mode*
(:func:`forward_mode`): a handful of parameters, and forward mode does not turn a diverged
(frozen) sample's non-finite intermediate values into NaN gradients, as reverse mode through
``jnp.where`` does. The held-out objective is recorded at every iteration, never used.
The final weights are those with the lowest *train* objective among the search's best and the
refined candidates; ``best.yaml`` is the study as a run config with them written into the tuned
controller's ``weights`` (per-joint error entries, ``F0`` and ``lambda`` lists).

Resumption (``--resume``): the search, the held-out/report evaluations (chunk files of
:func:`tuning.search.run_search`), the stability screen and each finished refinement are
checkpointed atomically under ``DIR``; the rollout-relevant config (scenario, plant, tuned
controller, seed, sample counts, dtype) is folded into every fingerprint, so a resume with a changed
config is refused. A refinement interrupted midway restarts from its first step.

Entry point: :func:`run_tune`.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import sys
import time
import zlib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from experiments import io
from experiments.build import (
    _pid_entries,
    build_study,
    closed_loop,
    pid_form_of,
    sim_params_for,
)
from experiments.build import draw_samples as _draw
from experiments.config import (
    ConfigError,
    GridCandidates,
    Problem,
    RunConfig,
    TuneConfig,
    resolve,
    validate_config,
)
from npgmv_jax.model import ControlWeighting, ErrorWeighting
from tuning.objectives import robust_objective
from tuning.search import rank_candidates, run_search, write_results_csv
from tuning.uncertainty import MonteCarloSamples, split_samples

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

_VERSION = "tune-1"
_TUNE_ONLY = ("tune", "search", "refine")
GAIN_AXES = ("kp", "ki", "kd")
SCALE_KEYS = ("error", "control", "lambda")
_AXIS_SCALE = {"error_scale": "error", "f0_scale": "control", "lambda_scale": "lambda"}


class Weights(NamedTuple):
    """The traced weightings of one candidate (or a stack with leading axis C on every leaf)."""

    Pc: ErrorWeighting  # error weighting, output rows per joint
    Fc: ControlWeighting  # control weighting F0 + F1(z^-1)
    lam: Any  # (nv, m) move weights Lambda


@dataclass(frozen=True)
class Candidate:
    """What a candidate is, in config terms (its weights are built from this)."""

    label: str
    source: str  # "start" | "grid" | "random"
    gains: dict[str, np.ndarray] | None  # {"kp", "ki", "kd", "td": (m,)} for PID error weightings
    scales: dict[str, np.ndarray]  # {"error", "control", "lambda": (m,)}


@dataclass
class TuneProblem:
    """Everything a tune run evaluates, built once from the config (:func:`build_problem`)."""

    config: TuneConfig
    key: str  # the tuned controller's key
    plant: Any  # npgmv_jax.plants.Plant
    ctrl: Any  # the NPGMV Controller (static options)
    base_params: Any  # NPGMVParams of the config's weights
    info: dict  # build_npgmv's derived choices (delay used, relative degree, F0)
    loop: Any  # ClosedLoop (metrics only)
    sim: Any  # SimParams of the nominal true arm (theta replaced per sample)
    theta_true: Any  # nominal true-arm parameters (uncertainty medians applied)
    ref: np.ndarray  # (steps + L + 1, 2) reference [rad]
    steps: int
    train: MonteCarloSamples
    heldout: MonteCarloSamples | None
    candidates: list[Candidate]
    weights: Weights  # stacked (C, ...)
    auto_f0: bool
    basis: GainBasis | None  # PID error weighting: Pc (and F0: auto) linear in the gains
    tag: str  # fingerprint of the rollout-relevant config
    static_key: str  # cache key of the compiled rollouts
    counters: dict = field(default_factory=dict)

    @property
    def m(self) -> int:
        """Number of channels (inputs = outputs for the PID-derived weights)."""
        return self.plant.m

    @property
    def out_scale(self) -> np.ndarray:
        """Display scale of each output (RMS errors are reported in display units)."""
        return np.array([abs(c.scale) for c in self.plant.outputs])


# ---------------------------------------------------------------------------------------------
# Small helpers


def _chan(v, m: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, float), (m,)).copy()


def _sha(obj: Any) -> str:
    text = json.dumps(io.to_jsonable(obj, "string"), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _dtype_name() -> str:
    return str(jnp.zeros(()).dtype)


def _log(msg: str) -> None:
    print(f"npgmv tune: {msg}", file=sys.stderr, flush=True)


def _problem(path: str, message: str, source: str | None = None) -> ConfigError:
    from experiments.config import parse_path

    return ConfigError([Problem(parse_path(path), message)], source)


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
    """Per-rollout cost (..., ) from metrics (..., 2): see the module docstring. Works on NumPy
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


def _objective_values(costs, diverged, ocfg) -> tuple[np.ndarray, np.ndarray]:
    kind, opts, penalty = objective_spec(ocfg)
    ov = robust_objective(
        jnp.asarray(costs), jnp.asarray(diverged, bool), kind, penalty=penalty, **opts
    )
    return np.asarray(ov.value, float), np.asarray(ov.n_diverged, int)


# ---------------------------------------------------------------------------------------------
# Samples


def draw_samples(config, n: int) -> MonteCarloSamples:
    """``n`` Monte-Carlo samples of the true plant (``plant.uncertainty``) and noise keys, from the
    config's seed (the same config always gives the same samples)."""
    return _draw(config, n, jax.random.PRNGKey(config.seed))[0]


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
    ``vmap(candidates) o vmap(samples)`` of ``loop.rollout`` with ``merge(traced) -> ctrl params``.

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

        f = jax.jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0)), in_axes=(0, None, None)))
        return lambda batch, samples: f(batch, samples.theta, samples.noise_key)

    if cache_key is None:
        counter = {"traces": 0}
        return make(counter), counter
    return _cached(cache_key, make)


def _merge_weights(base_params):
    return lambda w: base_params._replace(Pc=w.Pc, Fc=w.Fc, lam=w.lam)


def evaluate_weights(
    problem: TuneProblem,
    weights: Weights,
    samples,
    *,
    out_dir=None,
    resume=False,
    chunk_size: int | None = None,
    progress: bool = False,
    tag: str = "",
) -> dict[str, np.ndarray]:
    """Metrics and cost (C, S, ...) of stacked ``weights`` on ``samples`` (via ``run_search``)."""
    evaluate, _ = make_evaluate(
        problem.loop,
        problem.sim,
        problem.ref,
        _merge_weights(problem.base_params),
        problem.static_key,
        problem.out_scale,
    )
    C = jax.tree_util.tree_leaves(weights)[0].shape[0]
    cs = C if chunk_size is None else min(int(chunk_size), C)
    res = run_search(
        evaluate,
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


# ---------------------------------------------------------------------------------------------
# Weight scalings (traced) and their config form (YAML)


def apply_scales(w: Weights, scales: Mapping[str, Any], auto_f0: bool) -> Weights:
    """Weights with per-joint scales applied (traceable; one candidate, no leading axis).

    ``scales["error"]`` (m,) multiplies output row j of ``Pc`` (for ``F0: auto`` also column j of
    the PID-derived ``F0 = (Ep E0)'``, which scales with the gains); ``scales["control"]`` (m,) or
    () multiplies row j of ``Fc`` (``F0`` and the dynamic part's ``Cf``); ``scales["lambda"]`` (m,)
    column j of ``Lambda``. Missing keys leave that weighting unchanged.
    """
    Pc, Fc, lam = w
    m = Fc.F0.shape[-1]
    e = scales.get("error")
    if e is not None:
        e = jnp.broadcast_to(jnp.asarray(e, Pc.Ep.dtype), (m,))
        Pc = Pc._replace(Cp=Pc.Cp * e[:, None], Ep=Pc.Ep * e[:, None])
        if auto_f0:
            Cf = Fc.Cf * e[None, :] if Fc.Cf.shape[-1] == m else Fc.Cf  # Cf = F0 (absolute form)
            Fc = Fc._replace(Cf=Cf, F0=Fc.F0 * e[None, :])
    c = scales.get("control")
    if c is not None:
        c = jnp.broadcast_to(jnp.asarray(c, Fc.F0.dtype), (m,))
        Fc = Fc._replace(Cf=Fc.Cf * c[:, None], F0=Fc.F0 * c[:, None])
    lam_s = scales.get("lambda")
    if lam_s is not None:
        lam = lam * jnp.broadcast_to(jnp.asarray(lam_s, lam.dtype), (m,))[None, :]
    return Weights(Pc, Fc, lam)


def _effective_gains(wcfg, r: int) -> dict[str, np.ndarray]:
    """Per-output PID gains as ``npgmv run`` reads them from ``weights.error`` (a scalar gain
    applies to every output; a list gives one gain per output)."""
    kp, ki, kd, td = _pid_entries(wcfg, r)
    return {"kp": kp, "ki": ki, "kd": kd, "td": td}


def weights_config(
    problem: TuneProblem, cand: Candidate, extra: Mapping[str, Any] | None = None
) -> dict:
    """The tuned controller's ``weights`` mapping (plain data for YAML) realising ``cand`` with
    the further scales ``extra`` (refinement): per-joint error entries, ``F0`` and ``lambda``."""
    ccfg = problem.config.controllers[problem.key]
    M = problem.m
    wd = copy.deepcopy(resolve(problem.config)["controllers"][problem.key]["weights"])
    extra = {k: _chan(np.asarray(v, float), M) for k, v in (extra or {}).items()}
    s = {k: np.asarray(cand.scales[k], float) * extra.get(k, 1.0) for k in SCALE_KEYS}
    e, c, lsc = s["error"], s["control"], s["lambda"]
    g = cand.gains
    if g is not None:
        gs = {f: g[f] * e * extra.get(f, 1.0) for f in GAIN_AXES}
        wd["error"] = [
            {
                "kp": float(gs["kp"][j]),
                "ki": float(gs["ki"][j]),
                "kd": float(gs["kd"][j]),
                "td": float(g["td"][j]),
            }
            for j in range(M)
        ]
    else:
        entries = wd["error"] if isinstance(wd["error"], list) else [wd["error"]]
        if len(entries) == 1:
            entries = entries * M
        wd["error"] = [
            {"num": [float(x * e[j]) for x in ent["num"]], "den": [float(x) for x in ent["den"]]}
            for j, ent in enumerate(entries)
        ]
    ctl = wd["control"]
    if problem.auto_f0:
        if not np.allclose(c, c[0], rtol=0, atol=0):
            raise ValueError(f"weights_config: F0: auto has one scale, got per-joint {c.tolist()}")
        ctl["scale"] = float(ctl["scale"] * c[0])
    else:
        f0 = _chan(ccfg.weights.control.F0, M)
        ctl["F0"] = [float(f0[j] * c[j]) for j in range(M)]
        dyn = ctl.get("dynamic")
        if dyn is not None:
            dyn = dyn if isinstance(dyn, list) else [dyn] * M
            ctl["dynamic"] = [
                {"num": [float(x * c[j]) for x in d["num"]], "den": [float(x) for x in d["den"]]}
                for j, d in enumerate(dyn)
            ]
    lam = _lambda_array(ccfg.weights.lam, ctrl_nv(problem.base_params), M) * lsc[None, :]
    wd["lambda"] = [[float(x) for x in row] for row in lam]
    return wd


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


def best_run_config(
    problem: TuneProblem,
    weights_cfg: Mapping,
    *,
    name: str | None = None,
    description: str | None = None,
) -> RunConfig:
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
# Candidates


def _axis_rows(config: TuneConfig, M: int) -> tuple[list[dict[str, np.ndarray]], str]:
    cands = config.search.candidates
    if isinstance(cands, GridCandidates):
        axes = list(cands.axes)
        vals = [[_chan(v, M) for v in cands.axes[a]] for a in axes]
        return [dict(zip(axes, combo, strict=True)) for combo in itertools.product(*vals)], "grid"
    rows: list[dict[str, np.ndarray]] = [{} for _ in range(cands.n)]
    for axis, rng in cands.axes.items():
        per_joint = len(rng.low) > 1 or len(rng.high) > 1
        lo, hi = _chan(rng.low, M), _chan(rng.high, M)
        gen = np.random.default_rng([int(config.seed), zlib.crc32(axis.encode())])
        u = gen.random((cands.n, M if per_joint else 1))
        u = np.broadcast_to(u, (cands.n, M))
        vals = np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo))) if rng.log else lo + u * (hi - lo)
        for i in range(cands.n):
            rows[i][axis] = vals[i].copy()
    return rows, "random"


def _fmt(v: np.ndarray) -> str:
    v = np.asarray(v, float)
    return f"{v[0]:.3g}" if np.all(v == v[0]) else "[" + ",".join(f"{x:.3g}" for x in v) + "]"


def _label(row: Mapping[str, np.ndarray]) -> str:
    short = {
        "kp": "kp",
        "ki": "ki",
        "kd": "kd",
        "error_scale": "e",
        "f0_scale": "f",
        "lambda_scale": "l",
    }
    return " ".join(f"{short[a]}={_fmt(v)}" for a, v in row.items()) or "start"


def _check_axes(config: TuneConfig, auto_f0: bool, base_params, M: int) -> None:
    """Candidate axes that cannot change anything, or that the config cannot express."""
    key = config.tune
    cands = config.search.candidates
    axes = cands.axes
    where = "search.candidates.axes.{}"
    if "f0_scale" in axes:
        Fc = base_params.Fc
        if not auto_f0 and not np.any(np.asarray(Fc.F0)) and not np.any(np.asarray(Fc.Cf)):
            raise _problem(
                where.format("f0_scale"),
                f"controllers.{key}.weights.control has F0 = 0 and no dynamic part: "
                "scaling it changes nothing (give F0 a value, or use another axis)",
            )
        if auto_f0:
            if isinstance(cands, GridCandidates):
                per_joint = any(not np.all(_chan(v, M) == _chan(v, M)[0]) for v in axes["f0_scale"])
            else:
                rng = axes["f0_scale"]
                per_joint = len(rng.low) > 1 or len(rng.high) > 1
            if per_joint:
                raise _problem(
                    where.format("f0_scale"),
                    "expected one value for both joints: with F0: auto the scale "
                    "multiplies control.scale, a scalar",
                )
    if "lambda_scale" in axes and not np.any(np.asarray(base_params.lam)):
        raise _problem(
            where.format("lambda_scale"),
            f"controllers.{key}.weights.lambda is 0: scaling it changes nothing",
        )


class GainBasis(NamedTuple):
    """The PID-weighted ``Pc`` (and, with ``F0: auto``, ``F0``) is linear in the gains for a fixed
    structure and filter constant: ``Bp(g) = sum_f Bp_f diag(g_f)``, ``Ep(g) = sum_f Ep_f
    diag(g_f)``, ``F0(g) = sum_f F0_f diag(g_f)`` (``f`` in kp, ki, kd; ``*_f`` at unit gain f on
    every joint). Lets the refinement differentiate with respect to the gains themselves."""

    Ap: Any  # (np, np)
    Cp: Any  # (m, np)
    Bp: dict  # gain -> (np, m)
    Ep: dict  # gain -> (m, m)
    F0: dict | None  # gain -> (m, m) before control.scale (F0: auto), else None
    absolute: bool  # F0: auto with Fc = F0 / (1 - z^-1) (then Cf = F0)


@dataclass(frozen=True)
class _PIDSetup:
    """How the PID-weighted candidates are realised (shared by the family and the basis)."""

    Ts: float
    auto_f0: bool
    beta: int
    form: str | None
    horizon: int
    nv: int
    E0: np.ndarray | None
    integral: bool
    derivative: bool
    control_scale: float
    dtype: Any
    explicit_form: str = "absolute"  # Pc = K, or (1 - z^-1) K for pid_form "velocity" (explicit F0)
    m: int = 1  # channels

    def weights(self, gains):
        """``PIDWeighting`` (auto) or ``ErrorWeighting`` (explicit F0) of one candidate."""
        from tuning.pid import pid_error_weighting, pid_weights

        if self.auto_f0:
            return pid_weights(
                gains,
                Ts=self.Ts,
                E0=self.E0,
                beta=self.beta,
                form=self.form,
                horizon=self.horizon,
                nv=self.nv,
                integral=self.integral,
                derivative=self.derivative,
                dtype=self.dtype,
            )
        return pid_error_weighting(
            gains,
            self.Ts,
            form=self.explicit_form,
            integral=self.integral,
            derivative=self.derivative,
            dtype=self.dtype,
        )


def _pid_setup(ccfg, scn, plant, theta_nom, info, auto_f0, nv, cands, dtype) -> _PIDSetup:
    E0, form = None, None
    if auto_f0:
        from npgmv_jax.transforms import expose_through_term
        from tuning.pid import nominal_through_term

        model = plant.controller_model(scn.Ts, info["discretisation"]).model
        d = int(info["relative_degree"])
        if d:
            model = expose_through_term(model, d, theta_nom)
        E0 = nominal_through_term(model, theta_nom)
        form = pid_form_of(ccfg.weights, True)
    ki = np.stack([c.gains["ki"] for c in cands])
    kd = np.stack([c.gains["kd"] for c in cands])
    return _PIDSetup(
        scn.Ts,
        auto_f0,
        ccfg.beta,
        form,
        ccfg.horizon,
        nv,
        E0,
        bool(np.any(ki != 0)),
        bool(np.any(kd != 0)),
        float(ccfg.weights.control.scale),
        dtype,
        pid_form_of(ccfg.weights, False),
        plant.m,
    )


def _gain_basis(setup: _PIDSetup, td: np.ndarray) -> GainBasis:
    from tuning.pid import PIDGains

    fields = ["kp"] + (["ki"] if setup.integral else []) + (["kd"] if setup.derivative else [])
    Bp, Ep, F0 = {}, {}, {} if setup.auto_f0 else None
    Ap = Cp = None
    absolute = False
    for f in fields:
        M = setup.m
        unit = {g: np.zeros(M) for g in ("kp", "ki", "kd")}
        unit[f] = np.ones(M)
        w = setup.weights(PIDGains(unit["kp"], unit["ki"], unit["kd"], np.asarray(td, float)))
        Pc = w.Pc if setup.auto_f0 else w
        Ap, Cp = Pc.Ap, Pc.Cp
        Bp[f], Ep[f] = Pc.Bp, Pc.Ep
        if setup.auto_f0:
            F0[f] = w.Fc.F0
            absolute = w.Fc.Cf.shape[-1] == M
    return GainBasis(Ap, Cp, Bp, Ep, F0, absolute)


def gain_weights(
    basis: GainBasis, gains: Mapping[str, Any], Fc: ControlWeighting, control_scale
) -> tuple[ErrorWeighting, ControlWeighting]:
    """``Pc`` (and, with ``F0: auto``, ``Fc`` times ``control_scale``) at per-joint ``gains``
    (traceable); ``Fc`` is returned unchanged for an explicit ``F0``."""
    Bp = sum(basis.Bp[f] * jnp.asarray(gains[f])[None, :] for f in basis.Bp)
    Ep = sum(basis.Ep[f] * jnp.asarray(gains[f])[None, :] for f in basis.Ep)
    Pc = ErrorWeighting(basis.Ap, Bp, basis.Cp, Ep)
    if basis.F0 is not None:
        F0 = sum(basis.F0[f] * jnp.asarray(gains[f])[None, :] for f in basis.F0) * control_scale
        Fc = Fc._replace(F0=F0, Cf=F0 if basis.absolute else Fc.Cf)
    return Pc, Fc


def _candidate_weights(
    setup: _PIDSetup | None, base_params, auto_f0, cands: list[Candidate]
) -> Weights:
    """Stacked weights (C, ...) of the candidates (see the module docstring)."""
    C = len(cands)
    bc = lambda a: jnp.broadcast_to(a, (C, *jnp.shape(a)))
    if setup is None:
        stack = jax.tree_util.tree_map(bc, Weights(base_params.Pc, base_params.Fc, base_params.lam))
    else:
        from tuning.pid import PIDGains, pid_family

        G = PIDGains(*(np.stack([c.gains[f] for c in cands]) for f in ("kp", "ki", "kd", "td")))
        if setup.auto_f0:
            fam = pid_family(
                G,
                Ts=setup.Ts,
                E0=setup.E0,
                beta=setup.beta,
                form=setup.form,
                horizon=setup.horizon,
                nv=setup.nv,
                integral=setup.integral,
                derivative=setup.derivative,
                dtype=setup.dtype,
            )
            s = setup.control_scale
            Fc = fam.Fc._replace(Cf=fam.Fc.Cf * s, F0=fam.Fc.F0 * s)
            stack = Weights(fam.Pc, Fc, bc(base_params.lam))
        else:
            pcs = [setup.weights(PIDGains(*(x[i] for x in G))) for i in range(C)]
            Pc = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *pcs)
            stack = Weights(Pc, jax.tree_util.tree_map(bc, base_params.Fc), bc(base_params.lam))
    scales = {
        k: jnp.asarray(np.stack([c.scales[k] for c in cands]), base_params.lam.dtype)
        for k in SCALE_KEYS
    }
    return jax.vmap(lambda w, s: apply_scales(w, s, auto_f0))(stack, scales)


def ctrl_nv(base_params) -> int:
    return int(base_params.lam.shape[0])


def build_problem(config: TuneConfig) -> TuneProblem:
    """Build the tuned controller, the loop, the samples and the stacked candidate weights.

    Raises :class:`~experiments.config.ConfigError` for a candidate declaration that cannot work
    (e.g. scaling a zero weighting).
    """
    key = config.tune
    ccfg = config.controllers[key]
    scn = config.scenario
    study = build_study(config, keys=[key])
    plant, theta_nom = study.plant, study.theta_nom
    b = study.controllers[key]
    ctrl, base_params, info = b.ctrl, b.params, b.info
    M = plant.m
    auto_f0 = ccfg.weights.control.F0 == "auto"
    _check_axes(config, auto_f0, base_params, M)
    steps = study.steps
    ref = study.reference
    limited = key in scn.actuator.apply_to
    loop = closed_loop(plant, ctrl, scn, steps, "metrics")
    theta_true = theta_nom
    sim = sim_params_for(plant, scn, theta_true, limited)

    # candidates: the config's weights first, then the declared family. A PID error weighting
    # is carried as gains (the error scale folded into them), anything else as scales.
    err = ccfg.weights.error
    is_pid = all(hasattr(e, "kp") for e in (err if isinstance(err, tuple) else (err,)))
    rows, source = _axis_rows(config, M)
    base_gains = _effective_gains(ccfg.weights, plant.r) if is_pid else None
    ones = {k: np.ones(M) for k in SCALE_KEYS}
    cands = [Candidate("start", "start", base_gains, dict(ones))]
    for row in rows:
        gains = None
        scales = dict(ones)
        for axis, skey in _AXIS_SCALE.items():
            if axis in row:
                scales[skey] = row[axis].copy()
        if is_pid:
            gains = {f: base_gains[f].copy() for f in base_gains}
            for a in GAIN_AXES:
                if a in row:
                    gains[a] = row[a].copy()
            for a in GAIN_AXES:
                gains[a] = gains[a] * scales["error"]
            scales["error"] = np.ones(M)
        cands.append(Candidate(_label(row), source, gains, scales))
    dt = base_params.lam.dtype
    setup = basis = None
    if is_pid:
        nv = ctrl_nv(base_params)
        setup = _pid_setup(ccfg, scn, plant, theta_nom, info, auto_f0, nv, cands, dt)
        basis = _gain_basis(setup, base_gains["td"])
    weights = _candidate_weights(setup, base_params, auto_f0, cands)

    n_tr, n_ho = config.search.n_train, config.search.n_heldout
    samples = draw_samples(config, n_tr + n_ho)
    train, heldout = split_samples(samples, n_tr, n_ho)
    if n_ho == 0:
        heldout = None
    data = resolve(config)
    ccfg_static = {k: v for k, v in data["controllers"][key].items() if k != "weights"}
    static = {
        "scenario": data["scenario"],
        "plant": data["plant"]["params"],
        "controller": ccfg_static,
        "relative_degree": info["relative_degree"],
        "limited": limited,
        "dtype": _dtype_name(),
        "version": _VERSION,
    }
    static_key = "rollout:" + _sha(static)
    weights_data = data["controllers"][key]["weights"]
    tag = _sha(
        {
            **static,
            "uncertainty": data["plant"]["uncertainty"],
            "seed": config.seed,
            "weights": weights_data,
            "n_train": n_tr,
            "n_heldout": n_ho,
        }
    )
    return TuneProblem(
        config,
        key,
        plant,
        ctrl,
        base_params,
        info,
        loop,
        sim,
        theta_true,
        ref,
        steps,
        train,
        heldout,
        cands,
        weights,
        auto_f0,
        basis,
        tag,
        static_key,
    )


# ---------------------------------------------------------------------------------------------
# Search


def search(
    problem: TuneProblem,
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
        evaluate, counter = make_evaluate(
            problem.loop,
            problem.sim,
            problem.ref,
            _merge_weights(problem.base_params),
            problem.static_key,
            problem.out_scale,
        )
        problem.counters["search"] = counter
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


def _descriptors(problem: TuneProblem) -> dict[str, np.ndarray]:
    cols: dict[str, np.ndarray] = {}
    c0 = problem.candidates[0]
    if c0.gains is not None:
        for f in ("kp", "ki", "kd"):
            cols[f] = np.stack([c.gains[f] for c in problem.candidates])
    for k, name in (("error", "error_scale"), ("control", "f0_scale"), ("lambda", "lambda_scale")):
        cols[name] = np.stack([c.scales[k] for c in problem.candidates])
    return cols


# ---------------------------------------------------------------------------------------------
# Stability screen


def stability_screen(problem: TuneProblem, chunk: int = 16) -> dict[str, np.ndarray] | None:
    """Spectral radius and small-gain margin of every candidate's frozen loop (or ``None`` when
    :mod:`npgmv_jax.stability` is not available)."""
    try:
        from npgmv_jax.stability import linearise_closed_loop, small_gain_margin, spectral_radius
    except ImportError as e:  # pragma: no cover - depends on the installed modules
        _log(f"stability screen skipped: {e}")
        return None
    merge = _merge_weights(problem.base_params)
    loop, theta = problem.loop, problem.theta_true

    def make(counter):
        def one(w):
            counter["traces"] += 1
            return linearise_closed_loop(loop, merge(w), theta, x_plant=problem.sim.x_init)

        return jax.jit(jax.vmap(one))

    unc = resolve(problem.config)["plant"]["uncertainty"]
    f, _ = _cached("stability:" + problem.static_key + _sha(unc), make)
    C = len(problem.candidates)
    rho, sg = np.full(C, np.nan), np.full(C, np.nan)
    cs = min(chunk, C)
    for a in range(0, C, cs):
        idx = np.minimum(np.arange(a, a + cs), C - 1)
        loops = f(jax.tree_util.tree_map(lambda x, idx=idx: x[idx], problem.weights))
        for j, i in enumerate(range(a, min(a + cs, C))):
            li = jax.tree_util.tree_map(lambda x, j=j: x[j], loops)
            try:
                rho[i] = spectral_radius(li)
                sg[i] = small_gain_margin(li)
            except (ValueError, np.linalg.LinAlgError):
                pass
    return {"spectral_radius": rho, "small_gain_margin": sg}


# ---------------------------------------------------------------------------------------------
# Refinement


def forward_mode(f: Callable[[Any], Any], template: Any) -> Callable[[Any], Any]:
    """``f`` (pytree -> scalar) with its reverse-mode derivative computed by forward mode
    (``jax.jacfwd`` over the flattened pytree, shaped like ``template``).

    Cheap for a few parameters, memory O(1) in the rollout length, and a diverged (frozen)
    sample contributes an exact zero instead of the NaN that reverse mode makes of the non-finite
    intermediate values behind ``jnp.where``.
    """
    _, unravel = ravel_pytree(template)

    def fv(v):
        return f(unravel(v))

    @jax.custom_vjp
    def g(p):
        return f(p)

    def g_fwd(p):
        v, _ = ravel_pytree(p)
        jac, val = jax.jacfwd(lambda u: (lambda y: (y, y))(fv(u)), has_aux=True)(v)
        return val, jac

    def g_bwd(jac, ct):
        return (unravel(ct * jac),)

    g.defvjp(g_fwd, g_bwd)
    return g


def refine_keys(problem: TuneProblem, index: int) -> tuple[str, ...]:
    """The parameters refined for candidate ``index``: its non-zero PID gains ``kp, ki, kd``
    (a PID error weighting) or the ``error`` scale (otherwise), then ``control`` and ``lambda``
    where that weighting is not zero."""
    cand = problem.candidates[index]
    w = jax.tree_util.tree_map(lambda a: a[index], problem.weights)
    if cand.gains is not None and problem.basis is not None:
        keys = [f for f in GAIN_AXES if f in problem.basis.Bp and np.any(cand.gains[f] != 0)]
    else:
        keys = ["error"]
    if np.any(np.asarray(w.Fc.F0)) or np.any(np.asarray(w.Fc.Cf)):
        keys.append("control")
    if np.any(np.asarray(w.lam)):
        keys.append("lambda")
    return tuple(keys)


def refined_weights(problem: TuneProblem, index: int, params: Mapping[str, Any]) -> Weights:
    """Candidate ``index``'s weights with the refinement ``params`` (positive multipliers, see
    :func:`refine_keys`) applied; traceable in ``params``."""
    wc = jax.tree_util.tree_map(lambda a: a[index], problem.weights)
    cand = problem.candidates[index]
    if cand.gains is not None and problem.basis is not None:
        g = {
            f: jnp.asarray(cand.gains[f], wc.lam.dtype) * params.get(f, 1.0)
            for f in problem.basis.Bp
        }
        cs = problem.config.controllers[problem.key].weights.control.scale
        Pc, Fc = gain_weights(
            problem.basis, g, wc.Fc, cs * jnp.asarray(cand.scales["control"], wc.lam.dtype)[:, None]
        )
        rest = {k: params[k] for k in ("control", "lambda") if k in params}
        return apply_scales(Weights(Pc, Fc, wc.lam), rest, False)
    return apply_scales(wc, params, problem.auto_f0)


def make_losses(problem: TuneProblem, index: int) -> tuple[Callable, Callable | None, dict]:
    """``(loss_train, loss_heldout, params0)`` of the refinement of candidate ``index``: the
    robust objective over the train (held-out) samples as a function of the positive multipliers
    ``params = {key: (m,)}`` (:func:`refine_keys`; ``control`` is a scalar with ``F0: auto``),
    all 1 at the candidate. ``loss_train`` differentiates in forward mode (:func:`forward_mode`).
    """
    ocfg = problem.config.search.objective
    kind, opts, penalty = objective_spec(ocfg)
    terms = ocfg.terms
    loop, sim, ref = problem.loop, problem.sim, jnp.asarray(problem.ref)
    merge = _merge_weights(problem.base_params)
    dt = problem.base_params.lam.dtype

    def objective(params, samples):
        p = merge(refined_weights(problem, index, params))
        met = jax.vmap(lambda th, k: loop.rollout(sim._replace(theta=th), p, ref, k).metrics)(
            samples.theta, samples.noise_key
        )
        res = _metrics_dict(met, problem.out_scale)
        cost = rollout_cost(res, terms)
        return robust_objective(cost, res["diverged"], kind, penalty=penalty, **opts).value

    params0 = {
        k: (jnp.ones((), dt) if (k == "control" and problem.auto_f0) else jnp.ones(problem.m, dt))
        for k in refine_keys(problem, index)
    }
    train, heldout = problem.train, problem.heldout
    loss_train = forward_mode(lambda p: objective(p, train), params0)
    loss_heldout = None if heldout is None else (lambda p: objective(p, heldout))
    return loss_train, loss_heldout, params0


def _schedule(rcfg):
    lr = float(rcfg.learning_rate)
    if rcfg.schedule == "cosine":
        return {"kind": "cosine", "init_value": lr, "decay_steps": max(rcfg.steps, 1)}
    if rcfg.schedule == "exponential":
        return {
            "kind": "exponential",
            "init_value": lr,
            "decay_rate": 0.1,
            "transition_steps": max(rcfg.steps, 1),
        }
    return lr


def _refine_one(problem: TuneProblem, index: int, path: Path | None, resume: bool) -> dict:
    """Refine candidate ``index``; the result (JSON) is checkpointed at ``path``."""
    from tuning.refine import refine

    rcfg = problem.config.refine
    w0 = jax.tree_util.tree_map(lambda a: a[index], problem.weights)
    tag = _sha(
        {
            "problem": problem.tag,
            "index": index,
            "refine": resolve(problem.config)["refine"],
            "objective": resolve(problem.config)["search"]["objective"],
            "keys": refine_keys(problem, index),
            "w0": _sha(jax.tree_util.tree_map(np.asarray, w0)),
        }
    )
    if path is not None and resume and path.is_file():
        old = io.read_json(path)
        if old.get("tag") == tag:
            return old
    loss_train, loss_heldout, params0 = make_losses(problem, index)
    t0 = time.perf_counter()
    r = refine(
        loss_train,
        loss_heldout,
        params0,
        steps=rcfg.steps,
        learning_rate=_schedule(rcfg),
        optimizer="adam",
        log_scale=True,
    )
    out = {
        "tag": tag,
        "index": index,
        "label": problem.candidates[index].label,
        "status": r.status,
        "message": r.message,
        "iterations": r.n_iterations,
        "best_iteration": r.best_iteration,
        "best_train": r.best_train_loss,
        "best_heldout": r.best_heldout_loss,
        "history": {
            "train": r.train_loss.tolist(),
            "heldout": r.heldout_loss.tolist(),
            "grad_norm": r.grad_norm.tolist(),
            "learning_rate": r.learning_rate.tolist(),
        },
        "scales": {k: np.asarray(v, float).tolist() for k, v in r.best_params.items()},
        "wall_time_s": time.perf_counter() - t0,
    }
    if path is not None:
        io.write_json(path, out)
    return out


# ---------------------------------------------------------------------------------------------
# The command


def candidate_summary(res: Mapping[str, np.ndarray], i: int, ocfg, M: int) -> dict:
    """Objective and mean metrics of candidate row ``i`` of an evaluation."""
    value, n_div = _objective_values(res["cost"][i : i + 1], res["diverged"][i : i + 1], ocfg)
    ok = ~np.asarray(res["diverged"][i], bool)
    out = {"objective": float(value[0]), "n_diverged": int(n_div[0]), "n_samples": int(ok.size)}
    for k in ("rms_error", "u_std", "max_rate"):
        a = np.asarray(res[k][i], float)
        out[f"mean_{k}"] = a[ok].mean(axis=0).tolist() if ok.any() else [math.nan] * M
    out["mean_cost"] = float(np.asarray(res["cost"][i])[ok].mean()) if ok.any() else math.nan
    return out


def run_tune(config: TuneConfig, out_dir, resume: bool = False, progress: bool = True) -> dict:
    """Run ``npgmv tune``: search, screen, refine, report (see the module docstring).

    Writes ``results.csv``, ``best.yaml``, ``metrics.json``, ``ranking.png``, ``pareto.png`` and
    ``refinement.png`` to ``out_dir`` (plus the resumable work under ``search/``, ``report/``,
    ``refine/``). Returns the metrics dictionary.
    """
    t_start = time.perf_counter()
    from experiments.run import _check_precision

    _check_precision(config)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    ocfg = config.search.objective
    kind, opts, penalty = objective_spec(ocfg)

    t0 = time.perf_counter()
    problem = build_problem(config)
    C = len(problem.candidates)
    timings["build_s"] = time.perf_counter() - t0
    _log(
        f"{C} candidates x {config.search.n_train} train samples "
        f"({config.search.n_heldout} held out), {problem.steps} steps per rollout"
    )

    # (c, d) the batched search and the ranking
    t0 = time.perf_counter()
    res = search(problem, out / "search", resume, progress=progress)
    timings["search_s"] = time.perf_counter() - t0
    desc = _descriptors(problem)
    rows = rank_candidates(
        res,
        kind,
        cost_key="cost",
        diverged_key="diverged",
        penalty=penalty,
        candidates=desc,
        summary_keys=("rms_error", "u_std", "max_rate", "cost"),
        **opts,
    )
    order = [r["index"] for r in rows]
    train_obj = np.empty(C)
    for r in rows:
        train_obj[r["index"]] = r["objective"]

    # (e) stability screen
    stab = None
    if config.search.stability:
        t0 = time.perf_counter()
        spath = out / "stability.json"
        stag = _sha(
            {
                "problem": problem.tag,
                "weights": _sha(jax.tree_util.tree_map(np.asarray, problem.weights)),
            }
        )
        if resume and spath.is_file() and io.read_json(spath).get("tag") == stag:
            stab = {k: np.asarray(v, float) for k, v in io.read_json(spath)["values"].items()}
        else:
            stab = stability_screen(problem, chunk=config.search.chunk_size)
            if stab is not None:
                io.write_json(spath, {"tag": stag, "values": stab})
        timings["stability_s"] = time.perf_counter() - t0

    # (f) refinement of the top-k candidates
    top = order[: min(config.refine.top_k, C)]
    refined: list[dict] = []
    if config.refine.steps > 0:
        t0 = time.perf_counter()
        for rank, idx in enumerate(top):
            _log(
                f"refining candidate {idx} ({problem.candidates[idx].label}), "
                f"{config.refine.steps} steps"
            )
            r = _refine_one(problem, idx, out / "refine" / f"refine_{rank:02d}.json", resume)
            _log(f"  {r['message']}; train {r['history']['train'][0]:.4g} -> {r['best_train']:.4g}")
            refined.append(r)
        timings["refine_s"] = time.perf_counter() - t0

    # report set: start, the search's best, the refined candidates (train and held out)
    t0 = time.perf_counter()
    best = order[0]
    names = ["start", "search_best"] + [f"refined_{k}" for k in range(len(refined))]
    ws = [
        jax.tree_util.tree_map(lambda a: a[0], problem.weights),
        jax.tree_util.tree_map(lambda a, i=best: a[i], problem.weights),
    ]
    for r in refined:
        dt = problem.base_params.lam.dtype
        sc = {k: jnp.asarray(v, dt) for k, v in r["scales"].items()}
        ws.append(refined_weights(problem, r["index"], sc))
    report_w = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *ws)
    report_chunk = min(config.search.chunk_size, len(ws))  # one compile for train and held out
    rep_train = evaluate_weights(
        problem,
        report_w,
        problem.train,
        out_dir=out / "report" / "train",
        resume=resume,
        chunk_size=report_chunk,
        tag="report-train",
    )
    rep_ho = None
    if problem.heldout is not None:
        rep_ho = evaluate_weights(
            problem,
            report_w,
            problem.heldout,
            out_dir=out / "report" / "heldout",
            resume=resume,
            chunk_size=report_chunk,
            tag="report-heldout",
        )
    timings["report_s"] = time.perf_counter() - t0
    summary = {}
    for i, n in enumerate(names):
        summary[n] = {
            "train": candidate_summary(rep_train, i, ocfg, problem.m),
            "heldout": candidate_summary(rep_ho, i, ocfg, problem.m)
            if rep_ho is not None
            else None,
        }
    # the final choice: lowest train objective (never the held-out one)
    final = min(names[1:], key=lambda n: (summary[n]["train"]["objective"], names.index(n)))
    fidx = names.index(final)
    if final == "search_best":
        fcand, fextra = problem.candidates[best], None
    else:
        r = refined[fidx - 2]
        fcand, fextra = problem.candidates[r["index"]], r["scales"]

    # outputs
    ho_cols = {}
    if rep_ho is not None:
        ho_cols = {0: summary["start"]["heldout"], best: summary["search_best"]["heldout"]}
    for r in rows:
        i = r["index"]
        r["label"] = problem.candidates[i].label
        r["source"] = problem.candidates[i].source
        if stab is not None:
            r["spectral_radius"] = float(stab["spectral_radius"][i])
            r["small_gain_margin"] = float(stab["small_gain_margin"][i])
            r["frozen_stable"] = bool(stab["spectral_radius"][i] < 1.0)
        h = ho_cols.get(i)
        r["heldout_objective"] = h["objective"] if h else None
        r["heldout_n_diverged"] = h["n_diverged"] if h else None
    lead = [
        "rank",
        "index",
        "label",
        "source",
        "objective",
        "n_diverged",
        "frac_diverged",
        "heldout_objective",
        "heldout_n_diverged",
    ]
    rows = [
        {**{k: r.get(k) for k in lead}, **{k: v for k, v in r.items() if k not in lead}}
        for r in rows
    ]
    write_results_csv(out / "results.csv", rows)

    wcfg = weights_config(problem, fcand, fextra)
    best_cfg = best_run_config(
        problem,
        wcfg,
        name=f"{config.name}_tuned",
        description=(
            f"{config.name} with the weights of controllers.{problem.key} tuned by "
            f"`npgmv tune` ({final}: {fcand.label})"
        ),
    )
    io.write_yaml(out / "best.yaml", resolve(best_cfg))
    wcfg = resolve(best_cfg)["controllers"][problem.key]["weights"]  # as validated (normalised)
    from experiments.config import load_config

    load_config(out / "best.yaml", kind="run")  # what `npgmv run` will read

    def side(n):
        s = summary[n]
        d = {"train": s["train"], "heldout": s["heldout"]}
        return d

    wall = time.perf_counter() - t_start
    ho0 = summary["start"]["heldout"]["objective"] if rep_ho is not None else math.nan
    hof = summary[final]["heldout"]["objective"] if rep_ho is not None else math.nan
    metrics = {
        "study": config.name,
        "tuned": problem.key,
        "dtype": _dtype_name(),
        "n_candidates": C,
        "n_train": config.search.n_train,
        "n_heldout": config.search.n_heldout,
        "steps": problem.steps,
        "duration_s": config.scenario.duration,
        "objective": {
            "kind": ocfg.kind,
            "alpha": ocfg.alpha,
            "kappa": ocfg.kappa,
            "diverged_penalty": ocfg.diverged_penalty,
            "terms": resolve(config)["search"]["objective"]["terms"],
        },
        "start": {
            **side("start"),
            "label": "start",
            "weights": resolve(config)["controllers"][problem.key]["weights"],
        },
        "search_best": {
            **side("search_best"),
            "index": int(best),
            "label": problem.candidates[best].label,
            "weights": weights_config(problem, problem.candidates[best]),
        },
        "refined": [
            {
                **side(f"refined_{k}"),
                "index": r["index"],
                "label": r["label"],
                "status": r["status"],
                "message": r["message"],
                "iterations": r["iterations"],
                "best_iteration": r["best_iteration"],
                "scales": r["scales"],
                "history": r["history"],
            }
            for k, r in enumerate(refined)
        ],
        "final": final,
        "final_label": fcand.label,
        "final_weights": wcfg,
        "heldout_improvement": {
            "start": ho0,
            "final": hof,
            "absolute": ho0 - hof,
            "relative": (ho0 - hof) / ho0 if ho0 and math.isfinite(ho0) else math.nan,
        },
        "stability": (
            {
                "available": stab is not None,
                "start": {k: float(v[0]) for k, v in stab.items()},
                "search_best": {k: float(v[best]) for k, v in stab.items()},
            }
            if stab is not None
            else {"available": False}
        ),
        "rollout_traces": {k: c["traces"] for k, c in problem.counters.items()},
        "timings_s": timings,
        "wall_time_s": wall,
    }
    io.write_json(out / "metrics.json", metrics)
    if config.output.figures:
        _figures(out, config, problem, rows, refined, fidx - 2 if final != "search_best" else 0)
    hob = summary["search_best"]["heldout"]["objective"] if rep_ho is not None else math.nan
    _log(
        f"start: train {summary['start']['train']['objective']:.4g}, held-out {ho0:.4g}; "
        f"search best [{problem.candidates[best].label}]: train "
        f"{summary['search_best']['train']['objective']:.4g}, held-out {hob:.4g}"
    )
    for k in range(len(refined)):
        s = summary[f"refined_{k}"]
        _log(
            f"refined {k}: train {s['train']['objective']:.4g}, held-out "
            f"{s['heldout']['objective'] if s['heldout'] else math.nan:.4g}"
        )
    _log(f"final: {final}; wall time {wall:.1f} s; results in {out}")
    metrics["wall_time_s"] = time.perf_counter() - t_start
    return metrics


def _figures(out: Path, config, problem: TuneProblem, rows, refined, ref_k: int) -> None:
    from experiments import plots

    fmt = [f for f in config.output.formats if f != "png"]
    dpi = config.output.dpi
    C = len(problem.candidates)
    M = problem.m
    by_idx = {r["index"]: r for r in rows}
    scores = np.array([by_idx[i]["objective"] for i in range(C)])
    labels = [f"{i}: {problem.candidates[i].label}" for i in range(C)]
    plots.plot_ranking(
        scores,
        labels,
        out / "ranking.png",
        top=20,
        xlabel=f"train objective ({config.search.objective.kind})",
        formats=fmt,
        dpi=dpi,
    )
    track = np.array(
        [sum(by_idx[i].get(f"mean_rms_error[{j}]", np.nan) for j in range(M)) for i in range(C)]
    )
    effort = np.array(
        [sum(by_idx[i].get(f"mean_u_std[{j}]", np.nan) for j in range(M)) for i in range(C)]
    )
    plots.plot_pareto(
        track,
        effort,
        [str(i) for i in range(C)],
        out / "pareto.png",
        xlabel="tracking: sum of RMS errors ["
        + ", ".join(c.shown_unit for c in problem.plant.outputs)
        + "] (mean, non-diverged samples)",
        ylabel="effort: sum of control std ["
        + ", ".join(c.shown_unit for c in problem.plant.inputs)
        + "] (mean, non-diverged samples)",
        formats=fmt,
        dpi=dpi,
    )
    if refined:
        r = refined[max(ref_k, 0)]
        ho = r["history"]["heldout"]
        plots.plot_refinement(
            r["history"]["train"],
            None if all(not math.isfinite(x) for x in ho) else ho,
            out / "refinement.png",
            steps_heldout=np.arange(len(ho)),
            ylabel=f"objective ({config.search.objective.kind})",
            title=f"refinement of candidate {r['index']} (train and held-out objective)",
            formats=fmt,
            dpi=dpi,
        )
