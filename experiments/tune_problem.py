"""What ``npgmv tune`` evaluates, built once from the config: the tuned controller and its loop
(from :mod:`experiments.build`), the sample sets, and the candidate family.

Candidate families (``search.candidates``; candidate 0, ``start``, is always the config's own
weights as ``npgmv run`` builds them):

- ``scales`` (``kind: grid | random`` over ``axes``): ``kp``, ``ki``, ``kd`` (the PID gains of a
  PID error weighting; with ``F0: auto`` each candidate is the PID-derived weighting of its gains,
  :func:`tuning.pid.pid_start_weights`, as the run builder makes it) and ``error_scale``,
  ``f0_scale``, ``lambda_scale`` (per-channel multipliers of ``Pc``, ``Fc``, ``Lambda``; with
  ``F0: auto`` the control scale is one scalar, multiplying ``control.scale``). A grid is the
  Cartesian product of the axes' values; a random family draws ``n`` candidates from ``numpy``'s
  generator seeded by the config's ``seed`` and the axis name.
- ``pid`` (paper §6.2, :func:`tuning.candidates.pid_candidates`): PID gains per output, each
  screened on the frozen nominal linearisation of the tuned controller's model (through term
  exposed; ``delay_free``, ``strict`` with the controller's delay ``k``, optionally the actuator
  rate limit), the survivors mapped to ``Pc`` and ``Fc`` (PID-derived, horizon-aware scaling).
  Needs ``F0: auto``. The screened-out candidates are kept as records (reason, screen values) for
  ``results.csv`` and the hit rate, never simulated in the Monte-Carlo search.
- ``gpc_weights`` (:func:`tuning.candidates.gpc_candidates`): ``F0 = 0`` with ``Pc = K`` of drawn
  PID gains or the config's ``Pc`` times per-channel scales, and ``Lambda`` times scales.

Candidates of different realisations (state dimensions) are padded to common ones
(:func:`tuning.weights.stack_weights`: decoupled zero states, the same transfer functions).

Samples: ``n_train + n_heldout`` draws of ``plant.uncertainty`` from the config's ``seed`` (the
first ``n_train`` rank and refine, the others are only evaluated), ``validation.n`` draws of the
validation uncertainty (default ``plant.uncertainty``) from a separate fold of the seed, and the
nominal plant with one noise key (the screen's hit rate). The tuned controller keeps the nominal
model.
"""

from __future__ import annotations

import itertools
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments.build import (
    _pid_entries,
    build_study,
    closed_loop,
    pid_form_of,
    sim_params_for,
    to_model,
)
from experiments.config import ConfigError, GridCandidates, Problem, TuneConfig, parse_path, resolve
from experiments.config.studies import GainRange, GPCCandidates, PIDCandidates, _gain_values
from experiments.tune_eval import RolloutEvaluator, _dtype_name, _sha, draw_samples
from tuning.uncertainty import MonteCarloSamples, noise_keys, split_samples
from tuning.weights import Weights, apply_scales, stack_weights, weight_sizes

__all__ = ["Candidate", "TuneProblem", "build_problem"]

_VERSION = "tune-2"
GAIN_AXES = ("kp", "ki", "kd")
SCALE_KEYS = ("error", "control", "lambda")
_AXIS_SCALE = {"error_scale": "error", "f0_scale": "control", "lambda_scale": "lambda"}
_VALIDATION_TAG = 0x76616C69  # "vali": fold-in constant of the validation samples
_NOMINAL_TAG = 0x6E6F6D69  # "nomi": the nominal rollouts' noise key


@dataclass(frozen=True)
class Candidate:
    """What a candidate is, in config terms (its weights are built from this)."""

    label: str
    source: str  # "start" | "grid" | "random" | "pid" | "gpc_weights"
    gains: dict[str, np.ndarray] | None  # {"kp", "ki", "kd", "td": (m,)} of a PID Pc
    scales: dict[str, np.ndarray]  # {"error", "control", "lambda": (m,)} multipliers
    control: str = "explicit"  # "derived" (F0: auto), "explicit" (config's Fc x scales), "zero"
    form: str = "absolute"  # the PID Pc's form with an explicit / zero Fc


@dataclass
class Family:
    """The candidate family as generated: records of every candidate (kept or dropped)."""

    name: str
    n_generated: int  # candidates generated, the start not counted
    records: list  # per generated candidate (start first when screened): label, kept, reason, ...
    kept_index: dict  # record position -> candidate index of the kept ones
    start_record: dict | None = None  # the start's screen verdict (family pid)


@dataclass
class TuneProblem:
    """Everything a tune run evaluates, built once from the config (:func:`build_problem`)."""

    config: TuneConfig
    key: str  # the tuned controller's key
    plant: Any  # npgmv_jax.plants.Plant
    ctrl: Any  # the NPGMV Controller (static options)
    base_params: Any  # NPGMVParams of the config's weights
    info: dict  # the builder's derived choices (delay used, relative degree, F0)
    loop: Any  # ClosedLoop (metrics only)
    sim: Any  # SimParams of the nominal true plant (theta replaced per sample)
    theta_true: Any  # nominal true-plant parameters
    ref: np.ndarray  # (steps + L + 1, r) reference, model units
    steps: int
    train: MonteCarloSamples
    heldout: MonteCarloSamples | None
    validation: MonteCarloSamples | None
    nominal: MonteCarloSamples  # the nominal plant, one noise key
    candidates: list[Candidate]
    weights: Weights  # stacked (C, ...), padded to ``sizes``
    sizes: tuple[int, int]  # state dimensions of Pc and Fc in the stack
    auto_f0: bool
    family: Family
    tag: str  # fingerprint of the rollout-relevant config
    static_key: str  # cache key of the compiled rollouts
    evaluator: RolloutEvaluator = None
    rankable: np.ndarray = None  # (C,) False: the start screened out with keep_start: false
    counters: dict = field(default_factory=dict)
    cache: dict = field(default_factory=dict)  # gain maps, compiled weight maps

    @property
    def m(self) -> int:
        """Number of channels (inputs = outputs for the PID-derived weights)."""
        return self.plant.m

    @property
    def out_scale(self) -> np.ndarray:
        """Display scale of each output (RMS errors are reported in display units)."""
        return np.array([abs(c.scale) for c in self.plant.outputs])

    @property
    def merge(self):
        """``weights -> NPGMVParams`` (the config's params with ``Pc, Fc, lam`` replaced)."""
        base = self.base_params
        return lambda w: base._replace(Pc=w.Pc, Fc=w.Fc, lam=w.lam)

    @property
    def model(self):
        """The NPGMV's model (through term exposed where the builder exposed it)."""
        return self.ctrl.model

    def weights_of(self, i: int) -> Weights:
        return jax.tree_util.tree_map(lambda a: a[i], self.weights)


def _chan(v, m: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, float), (m,)).copy()


def _problem(path: str, message: str) -> ConfigError:
    return ConfigError([Problem(parse_path(path), message)])


def _fmt(v: np.ndarray) -> str:
    v = np.asarray(v, float)
    return f"{v[0]:.3g}" if np.all(v == v[0]) else "[" + ",".join(f"{x:.3g}" for x in v) + "]"


# ---------------------------------------------------------------------------------------------
# Family "scales"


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


def _label(row: Mapping[str, np.ndarray]) -> str:
    short = {"kp": "kp", "ki": "ki", "kd": "kd", "error_scale": "e", "f0_scale": "f"}
    short["lambda_scale"] = "l"
    return " ".join(f"{short[a]}={_fmt(v)}" for a, v in row.items()) or "start"


def _check_axes(config: TuneConfig, auto_f0: bool, base_params, M: int) -> None:
    """Candidate axes that cannot change anything, or that the config cannot express."""
    key, cands = config.tune, config.search.candidates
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
                    "expected one value for every input: with F0: auto the scale "
                    "multiplies control.scale, a scalar",
                )
    if "lambda_scale" in axes and not np.any(np.asarray(base_params.lam)):
        raise _problem(
            where.format("lambda_scale"),
            f"controllers.{key}.weights.lambda is 0: scaling it changes nothing",
        )


def _derived_weights(ctx, gains: Mapping, control_scale: float, lam) -> Weights:
    """The PID-derived weights of ``gains`` as the run builder makes them (``F0: auto``)."""
    from tuning.pid import PIDGains, pid_start_weights

    g = PIDGains(*(np.asarray(gains[f], float) for f in ("kp", "ki", "kd", "td")))
    pw = pid_start_weights(
        ctx["model"], ctx["theta"], g, Ts=ctx["Ts"], beta=ctx["beta"], horizon=ctx["horizon"],
        profile=ctx["profile"], form=ctx["form"], scaling=ctx["scaling"],
    )  # fmt: skip
    Fc = pw.Fc._replace(Cf=pw.Fc.Cf * control_scale, F0=pw.Fc.F0 * control_scale)
    return Weights(pw.Pc, Fc, jnp.asarray(lam, pw.Fc.F0.dtype))


def _scales_family(config, ctx, base_w: Weights, auto_f0: bool):
    """Candidates and weights of the ``scales`` family (the start not included)."""
    from tuning.pid import PIDGains, pid_error_weighting

    M, ccfg = ctx["m"], ctx["ccfg"]
    rows, source = _axis_rows(config, M)
    base_gains = ctx["gains"]
    cands, ws, records = [], [], []
    for row in rows:
        scales = {k: np.ones(M) for k in SCALE_KEYS}
        for axis, skey in _AXIS_SCALE.items():
            if axis in row:
                scales[skey] = row[axis].copy()
        gains = None
        if base_gains is not None:  # a PID error weighting: the error scale folds into the gains
            gains = {f: base_gains[f].copy() for f in base_gains}
            for a in GAIN_AXES:
                gains[a] = (row[a].copy() if a in row else gains[a]) * scales["error"]
            scales["error"] = np.ones(M)
        label = _label(row)
        try:
            if gains is not None and auto_f0:
                lam = np.asarray(base_w.lam) * scales["lambda"][None, :]
                w = _derived_weights(
                    ctx, gains, ccfg.weights.control.scale * scales["control"][0], lam
                )
                kind = "derived"
            elif gains is not None:
                g = PIDGains(*(gains[f] for f in ("kp", "ki", "kd", "td")))
                Pc = pid_error_weighting(g, ctx["Ts"], form=ctx["explicit_form"])
                w = apply_scales(Weights(Pc, base_w.Fc, base_w.lam), scales, False)
                kind = "explicit"
            else:
                w, kind = apply_scales(base_w, scales, False), "explicit"
        except ValueError as err:
            records.append(
                {"label": label, "kept": False, "reason": f"weights: {err}", "code": "weights"}
            )
            continue
        records.append({"label": label, "kept": True, "reason": "", "code": ""})
        cands.append(Candidate(label, source, gains, scales, kind, ctx["explicit_form"]))
        ws.append(w)
    return cands, ws, records, len(rows)


# ---------------------------------------------------------------------------------------------
# Families "pid" and "gpc_weights"


def _gain_spec(v, kind: str, m: int):
    """A config :data:`Gain` as :mod:`tuning.candidates` takes it: ``(lo, hi)`` arrays (a range),
    an (m,) array (a fixed value) or a list of (m,) arrays (grid values)."""
    if isinstance(v, GainRange):
        return (_chan(v.low, m), _chan(v.high, m))
    vals = _gain_values(v, kind)
    if kind == "grid":
        return [_chan(x, m) for x in vals]
    return _chan(vals[0], m)


def _pid_family(config, cfg: PIDCandidates, ctx, study):
    """Candidates and weights of the ``pid`` family (paper §6.2)."""
    from tuning.candidates import pid_candidates
    from tuning.pid import PIDGains

    M, scn, key = ctx["m"], config.scenario, config.tune
    rate = None
    if cfg.rate_limit_screen:
        rate = to_model(study.plant.inputs, scn.actuator.rate_limit, spread=True)
    g0 = ctx["gains"]
    spec = {f: _gain_spec(getattr(cfg, f), cfg.kind, M) for f in GAIN_AXES}
    cs = pid_candidates(
        model=ctx["model"], theta=ctx["theta"], Ts=ctx["Ts"], beta=ctx["beta"],
        horizon=ctx["horizon"], delay=int(study.controllers[key].info["delay_used"]),
        profile=ctx["profile"], kind=cfg.kind, n=cfg.n, seed=config.seed, **spec,
        tf=cfg.td if cfg.kind == "random" else [cfg.td], log=cfg.log,
        per_channel=cfg.per_channel, start=PIDGains(g0["kp"], g0["ki"], g0["kd"], g0["td"]),
        form=ctx["form"], scaling=ctx["scaling"], screen=cfg.screen, zeta_min=cfg.zeta_min,
        rate_limit=rate, reference=np.asarray(study.reference[: study.steps]),
        amplitude_factor=cfg.amplitude_factor, keep_start=True, dtype=ctx["dtype"],
    )  # fmt: skip
    scale = ctx["ccfg"].weights.control.scale
    cands, ws, kept_index = [], [], {}
    kept = [i for i, r in enumerate(cs.records) if r["kept"]]
    for k, i in enumerate(kept):
        rec = cs.records[i]
        if i == 0:
            continue  # the start: the builder's own weights (added by build_problem)
        w = _take(cs.weights, k)
        Fc = w.Fc._replace(Cf=w.Fc.Cf * scale, F0=w.Fc.F0 * scale)
        gains = {f: np.asarray(rec[f if f != "td" else "tf"], float) for f in (*GAIN_AXES, "td")}
        scales = {s: np.ones(M) for s in SCALE_KEYS}
        cands.append(Candidate(rec["label"], "pid", gains, scales, "derived"))
        ws.append(Weights(w.Pc, Fc, ctx["lam"]))
        kept_index[i] = len(cands)  # candidate index after the start
    start_rec = cs.records[0]
    kept_index[0] = 0
    fam = Family("pid", cs.n_generated - 1, cs.records, kept_index, start_rec)
    return cands, ws, fam, not start_rec["reason"] or cfg.keep_start


def _gpc_family(config, cfg: GPCCandidates, ctx, base_w: Weights):
    """Candidates and weights of the ``gpc_weights`` family (``F0 = 0``)."""
    from tuning.candidates import gpc_candidates

    M, m = ctx["m"], ctx["m"]
    spec = {}
    for f in ("kp", "ki", "kd", "error_scale", "lambda_scale"):
        v = getattr(cfg, f)
        if v is not None and (cfg.kp is not None or f not in ("ki", "kd")):
            spec[f] = _gain_spec(v, cfg.kind, M)
    if cfg.kp is not None:
        spec["tf"] = cfg.td if cfg.kind == "random" else [cfg.td]
    cs = gpc_candidates(
        m=m, nv=int(np.shape(base_w.lam)[0]), Ts=ctx["Ts"], Pc=base_w.Pc, lam=np.asarray(base_w.lam),
        kind=cfg.kind, n=cfg.n, seed=config.seed, log=cfg.log, per_channel=cfg.per_channel,
        include_base=False, dtype=ctx["dtype"], **spec,
    )  # fmt: skip
    cands, ws = [], []
    for k, label in enumerate(cs.labels):
        d = {name: np.asarray(v[k], float) for name, v in cs.descriptors.items()}
        gains = None
        if cfg.kp is not None:
            gains = {f: d.get(f, np.zeros(M)) for f in GAIN_AXES}
            gains["td"] = d.get("tf", np.zeros(M))
        scales = {"error": d.get("error_scale", np.ones(M)), "control": np.ones(M)}
        scales["lambda"] = d.get("lambda_scale", np.ones(M))
        cands.append(Candidate(label, "gpc_weights", gains, scales, "zero"))
        ws.append(_take(cs.weights, k))
    fam = Family("gpc_weights", cs.n_generated, cs.records, {i: i + 1 for i in range(len(cands))})
    return cands, ws, fam


def _take(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


# ---------------------------------------------------------------------------------------------
# The problem


def _context(config, study, b, auto_f0: bool) -> dict:
    ccfg = config.controllers[config.tune]
    scn = config.scenario
    plant = study.plant
    entries = _pid_entries(ccfg.weights, plant.r)
    gains = None
    if entries is not None:
        gains = dict(
            zip(("kp", "ki", "kd", "td"), (np.asarray(x, float) for x in entries), strict=True)
        )
    profile = [list(row) for row in ccfg.profile] if ccfg.profile is not None else None
    return {
        "ccfg": ccfg, "m": plant.m, "Ts": scn.Ts, "beta": ccfg.beta, "horizon": ccfg.horizon,
        "profile": profile, "form": pid_form_of(ccfg.weights, True),
        "explicit_form": "velocity" if ccfg.weights.pid_form == "velocity" else "absolute",
        "scaling": ccfg.weights.control.horizon_scaling, "model": b.ctrl.model,
        "theta": study.theta_nom, "gains": gains, "lam": b.params.lam,
        "dtype": b.params.lam.dtype, "auto_f0": auto_f0,
    }  # fmt: skip


def _candidates(config, study, b, ctx):
    """``(candidates, weights list, family)``: the start first, then the declared family."""
    auto_f0 = ctx["auto_f0"]
    M = ctx["m"]
    base_w = Weights(b.params.Pc, b.params.Fc, b.params.lam)
    ones = {k: np.ones(M) for k in SCALE_KEYS}
    control0 = "derived" if auto_f0 else "explicit"
    start = Candidate("start", "start", ctx["gains"], dict(ones), control0, ctx["explicit_form"])
    cfg = config.search.candidates
    start_ok = True
    if isinstance(cfg, PIDCandidates):
        cands, ws, fam, start_ok = _pid_family(config, cfg, ctx, study)
    elif isinstance(cfg, GPCCandidates):
        cands, ws, fam = _gpc_family(config, cfg, ctx, base_w)
    else:
        _check_axes(config, auto_f0, b.params, M)
        cands, ws, records, n_rows = _scales_family(config, ctx, base_w, auto_f0)
        kept = [i for i, r in enumerate(records) if r["kept"]]
        fam = Family("scales", n_rows, records, {i: k + 1 for k, i in enumerate(kept)})
    return [start, *cands], [base_w, *ws], fam, start_ok


def _sample_sets(config):
    n_tr, n_ho = config.search.n_train, config.search.n_heldout
    samples = draw_samples(config, n_tr + n_ho)
    train, heldout = split_samples(samples, n_tr, n_ho)
    validation = None
    vcfg = config.validation
    if vcfg.n > 0:
        vconfig = config
        if vcfg.uncertainty is not None:
            plant = config.plant.model_copy(update={"uncertainty": dict(vcfg.uncertainty)})
            vconfig = config.model_copy(update={"plant": plant})
        key = jax.random.fold_in(jax.random.PRNGKey(config.seed), _VALIDATION_TAG)
        validation = draw_samples(vconfig, vcfg.n, key)
    return train, heldout if n_ho else None, validation


def _fingerprints(config, key, info, limited) -> tuple[str, str]:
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
    tag = _sha(
        {
            **static,
            "uncertainty": data["plant"]["uncertainty"],
            "validation": data["validation"],
            "seed": config.seed,
            "weights": data["controllers"][key]["weights"],
            "n_train": config.search.n_train,
            "n_heldout": config.search.n_heldout,
        }
    )
    return "rollout:" + _sha(static), tag


def build_problem(config: TuneConfig) -> TuneProblem:
    """Build the tuned controller, the loop, the samples and the stacked candidate weights.

    Raises :class:`~experiments.config.ConfigError` for a candidate declaration that cannot work
    (e.g. scaling a zero weighting), ``ValueError`` when no candidate of a family survives.
    """
    key = config.tune
    scn = config.scenario
    study = build_study(config, keys=[key])
    plant = study.plant
    b = study.controllers[key]
    auto_f0 = config.controllers[key].weights.control.F0 == "auto"
    ctx = _context(config, study, b, auto_f0)
    cands, ws, family, start_ok = _candidates(config, study, b, ctx)
    sizes = tuple(max(s) for s in zip(*(weight_sizes(w) for w in ws), strict=True))
    weights = stack_weights(ws, sizes)
    limited = key in scn.actuator.apply_to
    loop = closed_loop(plant, b.ctrl, scn, study.steps, "metrics")
    sim = sim_params_for(plant, scn, study.theta_nom, limited)
    train, heldout, validation = _sample_sets(config)
    nkey = jax.random.fold_in(jax.random.PRNGKey(config.seed), _NOMINAL_TAG)
    theta1 = jax.tree_util.tree_map(lambda a: jnp.asarray(a)[None], study.theta_nom)
    nominal = MonteCarloSamples(theta1, noise_keys(nkey, 1))
    static_key, tag = _fingerprints(config, key, b.info, limited)
    problem = TuneProblem(
        config, key, plant, b.ctrl, b.params, b.info, loop, sim, study.theta_nom,
        study.reference, study.steps, train, heldout, validation, nominal, cands, weights,
        sizes, auto_f0, family, tag, static_key,
    )  # fmt: skip
    problem.evaluator = RolloutEvaluator(
        loop, sim, study.reference, problem.merge, problem.out_scale,
        config.search.rollout_batch, f"{static_key}|{sizes}",
    )  # fmt: skip
    problem.counters["rollout"] = problem.evaluator.counter
    problem.rankable = np.array([start_ok] + [True] * (len(cands) - 1))
    return problem
