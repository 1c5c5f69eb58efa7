"""Gradient refinement of the best candidates in ``npgmv tune``, with the validation guard.

Parameters (:func:`refine_keys`): positive multipliers, per channel, of a candidate's continuous
weighting parameters, optimised in log space by optax (Adam, :func:`tuning.refine.refine`):

- a PID error weighting: its non-zero gains ``kp, ki, kd``. With ``F0: auto`` (families ``pid``
  and ``scales`` with gain axes) the weights are the exact PID-derived map of the gains
  (:func:`tuning.weights.pid_gain_weights`: ``Pc`` and ``F0 = (Ep E0)'`` linear in the gains, the
  horizon row scale ``c(g)`` solved inside the trace), so ``weights.error`` (the refined PID) with
  ``F0: auto`` rebuilds exactly the refined weights; with an explicit ``F0`` only ``Pc`` moves
  (:func:`tuning.weights.error_gain_basis`);
- otherwise the scale of ``Pc`` (``error``);
- then ``control`` (the scale of ``Fc``; one scalar with ``F0: auto``) and ``lambda`` (the columns
  of ``Lambda``) where these are not zero.

Every step is first evaluated on the train, held-out and validation samples in one batched
rollout (:class:`StepGuard`: objective and divergences on each set, and with
``validation.rho_max`` the frozen-loop spectral radius at the margin points). The gradient of the
train objective is then computed in forward mode (:func:`tuning.refine.forward_mode`) on the
samples that carry it (:func:`tail_weights`): for ``cvar`` only the samples in the tail, with the
objective's weights (``CVaR = sum_i w_i c_(i)`` over the sorted costs, ``w_i > 0`` only in the
tail), for ``worst`` the worst sample, for ``mean`` and ``mean_std`` all of them. The value and
the gradient are those of the objective over all train samples (the tail is found at the same
point); the tail of ``alpha S`` samples costs a fraction ``alpha`` of the full forward-mode pass. With ``validation.veto`` a step is vetoed, and the
refinement stops at the last accepted point, when its validation objective exceeds the last
accepted step's by more than ``validation.tolerance`` (relative), when it has more validation
divergences, or when its spectral radius exceeds ``rho_max`` (and the last accepted one's).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import io
from experiments.config import resolve
from experiments.tune_eval import (
    _log,
    _metrics_dict,
    _sha,
    candidate_summary,
    margin_points,
    objective_spec,
    rollout_cost,
    spectral_radii,
)
from tuning.objectives import apply_divergence_penalty, robust_objective
from tuning.refine import StepCheck, forward_mode, refine
from tuning.weights import (
    Weights,
    apply_scales,
    error_gain_basis,
    gain_weights,
    pad_weights,
    pid_gain_map,
    pid_gain_weights,
)

__all__ = [
    "StepGuard",
    "make_losses",
    "make_tail_loss",
    "tail_weights",
    "refine_candidate",
    "refine_keys",
    "refined_weights",
]

GAIN_AXES = ("kp", "ki", "kd")


def _structure(gains) -> tuple[bool, bool]:
    return bool(np.any(gains["ki"] != 0)), bool(np.any(gains["kd"] != 0))


def gain_map(problem, index: int):
    """The traced weight map of candidate ``index``'s PID (cached): a
    :class:`~tuning.weights.PIDGainMap` (``F0: auto``) or a :class:`~tuning.weights.GainBasis`."""
    key = ("gain_map", index)
    if key not in problem.cache:
        with jax.ensure_compile_time_eval():  # built on concrete values, even inside a trace
            problem.cache[key] = _gain_map(problem, index)
    return problem.cache[key]


def _gain_map(problem, index: int):
    cand = problem.candidates[index]
    ccfg = problem.config.controllers[problem.key]
    integral, derivative = _structure(cand.gains)
    Ts = problem.config.scenario.Ts
    dt = problem.base_params.lam.dtype
    if cand.control == "derived":
        from tuning.pid import PIDGains, frozen_matrices, pid_row_scale

        mats = frozen_matrices(problem.model, problem.theta_true)
        profile = [list(r) for r in ccfg.profile] if ccfg.profile is not None else None
        form = "velocity" if ccfg.weights.pid_form == "velocity" else "absolute"
        scaling = ccfg.weights.control.horizon_scaling
        c0 = None
        if scaling == "gain" and ccfg.horizon > 0:
            g = PIDGains(*(np.asarray(cand.gains[f], float) for f in (*GAIN_AXES, "td")))
            c0 = pid_row_scale(
                g, Ts=Ts, plant=mats, beta=ccfg.beta, horizon=ccfg.horizon, profile=profile,
                form=form, scaling="gain",
            )  # fmt: skip
        out = pid_gain_map(
            mats, cand.gains["td"], Ts=Ts, beta=ccfg.beta, form=form, horizon=ccfg.horizon,
            profile=profile, scaling=scaling, integral=integral, derivative=derivative, c0=c0,
            dtype=dt,
        )  # fmt: skip
    else:
        out = error_gain_basis(
            cand.gains["td"], Ts=Ts, form=cand.form, integral=integral, derivative=derivative,
            dtype=dt,
        )  # fmt: skip
    return out


def refine_keys(problem, index: int) -> tuple[str, ...]:
    """The parameters refined for candidate ``index`` (module docstring)."""
    cand = problem.candidates[index]
    w = problem.weights_of(index)
    if cand.gains is not None:
        keys = [f for f in GAIN_AXES if np.any(cand.gains[f] != 0)]
    else:
        keys = ["error"]
    if cand.control == "derived" or np.any(np.asarray(w.Fc.F0)) or np.any(np.asarray(w.Fc.Cf)):
        keys.append("control")
    if np.any(np.asarray(w.lam)):
        keys.append("lambda")
    return tuple(keys)


def refined_weights(problem, index: int, params: Mapping[str, Any]) -> Weights:
    """Candidate ``index``'s weights with the refinement ``params`` (positive multipliers,
    :func:`refine_keys`; missing ones are 1) applied, padded to the problem's state sizes;
    traceable in ``params``."""
    wc = problem.weights_of(index)
    cand = problem.candidates[index]
    dt = wc.lam.dtype
    lam = wc.lam * jnp.broadcast_to(jnp.asarray(params.get("lambda", 1.0), dt), (problem.m,))
    if cand.gains is not None:
        g = {f: jnp.asarray(cand.gains[f], dt) * params.get(f, 1.0) for f in GAIN_AXES}
        gm = gain_map(problem, index)
        if cand.control == "derived":
            cs = problem.config.controllers[problem.key].weights.control.scale
            cs = cs * float(cand.scales["control"][0]) * params.get("control", 1.0)
            Pc, Fc = pid_gain_weights(gm, g, cs)
        else:
            Pc, _ = gain_weights(gm, g, wc.Fc)
            Fc = apply_scales(Weights(Pc, wc.Fc, lam), {"control": params.get("control")}, False).Fc
        w = Weights(Pc, Fc, lam)
    else:
        w = apply_scales(wc, params, False)
    return Weights(*pad_weights(w, *problem.sizes))


# QP tolerance of the gradient's rollouts (when the tuned controller has limits and a looser
# qp.tol): the QP's derivative is the KKT system's at the active set the solver found, and at the
# default 1e-8 that set is sometimes not the exact one. Measured on the arm's constrained NPGMV
# (0.6 s loop, 2 samples, qp.iters 30): tol 1e-8 gives 1-54 % error per gradient component
# against central differences, tol 1e-12 within 1.3e-3.
GRADIENT_QP_TOL = 1e-12


def _tightened(problem) -> bool:
    """Whether the gradient's rollouts run the QP to :data:`GRADIENT_QP_TOL` instead of the
    configured (looser) ``qp.tol``: then their loss differs slightly from the evaluations'.
    Compared as the solver will use them (:func:`npgmv_jax.qp.resolve_tol`): in float32 both
    are raised to the same floor, and the gradient keeps the evaluations' controller."""
    from npgmv_jax.qp import resolve_tol

    qp = getattr(problem.config.controllers[problem.key], "qp", None)
    if problem.ctrl.constraints is None or qp is None:
        return False
    dt = jnp.zeros(()).dtype  # the precision this process runs in
    return resolve_tol(qp.tol, dt) > resolve_tol(GRADIENT_QP_TOL, dt)


def _forward_loop(problem):
    """The problem's closed loop for forward-mode derivatives: without the safe-gradient wrapping
    (``ClosedLoop.safe_gradients``), which forward mode does not need (the freezing selects
    discard the tangents of diverging steps) and which, under ``vmap(jacfwd(...))`` of the
    custom-JVP wrapper, failed to lower in jax 0.10 (an MLIR verifier error). A constrained
    controller's QP runs to :data:`GRADIENT_QP_TOL` there (the values and the guard keep the
    configured ``qp.tol``)."""
    loop = dataclasses.replace(problem.loop, safe_gradients=False)
    ccfg = problem.config.controllers[problem.key]
    qp = getattr(ccfg, "qp", None)
    if not _tightened(problem):
        return loop
    if "gradient_ctrl" not in problem.cache:
        from experiments.build import build_controller

        tight = ccfg.model_copy(update={"qp": qp.model_copy(update={"tol": GRADIENT_QP_TOL})})
        b = build_controller(
            problem.key, tight, problem.config.scenario, problem.plant, problem.theta_true
        )
        problem.cache["gradient_ctrl"] = b.ctrl
    return dataclasses.replace(loop, controller=problem.cache["gradient_ctrl"])


def _objective_of(problem, index: int):
    ocfg = problem.config.search.objective
    kind, opts, penalty = objective_spec(ocfg)
    loop, sim, ref = _forward_loop(problem), problem.sim, jnp.asarray(problem.ref)
    merge = problem.merge

    def objective(params, samples):
        p = merge(refined_weights(problem, index, params))
        met = jax.vmap(lambda th, k: loop.rollout(sim._replace(theta=th), p, ref, k).metrics)(
            samples.theta, samples.noise_key
        )
        res = _metrics_dict(met, problem.out_scale)
        cost = rollout_cost(res, ocfg.terms)
        return robust_objective(cost, res["diverged"], kind, penalty=penalty, **opts).value

    return objective


def _params0(problem, index: int) -> dict:
    dt = problem.base_params.lam.dtype
    derived = problem.candidates[index].control == "derived"
    return {
        k: (jnp.ones((), dt) if (k == "control" and derived) else jnp.ones(problem.m, dt))
        for k in refine_keys(problem, index)
    }


def make_losses(problem, index: int) -> tuple[Callable, Callable | None, dict]:
    """``(loss_train, loss_heldout, params0)`` of the refinement of candidate ``index``: the
    robust objective over the train (held-out) samples as a function of the positive multipliers
    ``params = {key: (m,)}`` (:func:`refine_keys`; ``control`` is a scalar with ``F0: auto``),
    all 1 at the candidate. ``loss_train`` differentiates in forward mode."""
    objective = _objective_of(problem, index)
    params0 = _params0(problem, index)
    train, heldout = problem.train, problem.heldout
    loss_train = forward_mode(lambda p: objective(p, train), params0)
    loss_heldout = None if heldout is None else (lambda p: objective(p, heldout))
    return loss_train, loss_heldout, params0


def tail_weights(costs, kind: str, opts: Mapping) -> tuple[np.ndarray, np.ndarray]:
    """``(indices, weights)`` of the samples that carry the robust objective of the penalised
    ``costs`` (S,) (module docstring): ``objective = sum_j weights_j costs[indices_j]`` for
    ``cvar`` and ``worst_case``; all samples with weights ``1/S`` otherwise. The number of samples
    depends only on ``S`` and the objective, not on the costs (one compiled gradient)."""
    c = np.asarray(costs, float)
    S = c.shape[0]
    if kind == "worst_case" or (kind == "cvar" and opts["alpha"] >= 1.0):
        return np.array([int(np.argmax(c))]), np.ones(1)
    if kind != "cvar":
        return np.arange(S), np.full(S, 1.0 / S)
    a = float(opts["alpha"])
    w = np.clip(np.arange(1, S + 1) / S - a, 0.0, 1.0 / S) / (1.0 - a)
    order = np.argsort(c, kind="stable")
    keep = w > 0
    return order[keep], w[keep]


def make_tail_loss(problem, index: int) -> tuple[Callable, dict]:
    """``(loss, params0)``: ``loss(params, (theta, keys, w))`` the train objective from the
    samples given (:func:`tail_weights`), differentiable in forward mode."""
    ocfg = problem.config.search.objective
    kind, opts, penalty = objective_spec(ocfg)
    loop, sim, ref = _forward_loop(problem), problem.sim, jnp.asarray(problem.ref)
    merge = problem.merge

    def loss(params, data):
        theta, keys, w = data
        p = merge(refined_weights(problem, index, params))
        met = jax.vmap(lambda th, k: loop.rollout(sim._replace(theta=th), p, ref, k).metrics)(
            theta, keys
        )
        res = _metrics_dict(met, problem.out_scale)
        cost = rollout_cost(res, ocfg.terms)
        if kind in ("cvar", "worst_case"):
            c, _ = apply_divergence_penalty(cost, res["diverged"], penalty=penalty)
            return jnp.sum(jnp.asarray(w, c.dtype) * c)
        return robust_objective(cost, res["diverged"], kind, penalty=penalty, **opts).value

    params0 = _params0(problem, index)
    return forward_mode(loss, params0), params0


class StepGuard:
    """The refinement's validation callback (:func:`tuning.refine.refine`'s ``validate``) for
    candidate ``index``: every step on the held-out and validation samples (one batched
    evaluation), the spectral radius at the margin points (``rho_max``), and the veto."""

    def __init__(self, problem, index: int):
        self.problem, self.index = problem, index
        self.vcfg = problem.config.validation
        if problem.candidates[index].gains is not None:
            gain_map(problem, index)  # built outside the trace of weights_fn
        self.weights_fn = jax.jit(lambda p: refined_weights(problem, index, p))
        named = (("train", problem.train), ("heldout", problem.heldout))
        named += (("validation", problem.validation),)
        self.names = [n for n, s in named if s is not None]
        sets = [s for _, s in named if s is not None]
        self.sizes = [int(s.noise_key.shape[0]) for s in sets]
        self.samples = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *sets)
        self.points = margin_thetas(problem) if self.vcfg.rho_max is not None else None
        self.records: list[dict] = []
        self.accepted: dict | None = None
        self.data: dict[int, Any] = {}
        self.t0 = time.perf_counter()

    def evaluate(self, w) -> tuple[dict, np.ndarray]:
        """``({set: summary}, penalised train costs (S,))`` of weights ``w``."""
        p = self.problem
        ocfg = p.config.search.objective
        res = p.evaluator.on(w, self.samples)
        res["cost"] = rollout_cost(res, ocfg.terms)
        out, a, train_cost = {}, 0, None
        for name, n in zip(self.names, self.sizes, strict=True):
            part = {k: v[:, a : a + n] for k, v in res.items()}
            out[name] = candidate_summary(part, 0, ocfg, p.m)
            if name == "train":
                c, _ = apply_divergence_penalty(
                    part["cost"][0], part["diverged"][0], penalty=ocfg.diverged_penalty
                )
                train_cost = np.asarray(c)
            a += n
        return out, train_cost

    def batch(self, i: int, params):
        """The train samples carrying iteration ``i``'s objective (:func:`tail_weights`)."""
        return self.data.pop(i)

    def __call__(self, i: int, params) -> StepCheck:
        w = self.weights_fn(params)
        sets, train_cost = self.evaluate(w)
        kind, opts, _ = objective_spec(self.problem.config.search.objective)
        idx, wts = tail_weights(train_cost, kind, opts)
        tr = self.problem.train
        sel = jnp.asarray(idx)
        self.data[i] = (
            jax.tree_util.tree_map(lambda a: a[sel], tr.theta),
            tr.noise_key[sel],
            jnp.asarray(wts, self.problem.base_params.lam.dtype),
        )
        rec: dict[str, Any] = {"iteration": i, **sets}
        rec["params"] = {k: np.asarray(v, float).tolist() for k, v in params.items()}
        if self.points is not None:
            rec["rho"] = float(np.nanmax(spectral_radii(self.problem, w, self.points[1])))
        val = rec.get("validation")
        reason = "" if i == 0 else self._veto_reason(rec)
        accept = not reason or not self.vcfg.veto
        rec["accepted"], rec["veto_reason"] = accept, reason
        if accept:
            self.accepted = rec
        rec["elapsed_s"] = time.perf_counter() - self.t0
        self.records.append(rec)
        _log(f"  step {i}: " + self._line(rec))
        value = val["objective"] if val else math.nan
        return StepCheck(value, accept, reason)

    @staticmethod
    def _line(rec) -> str:
        parts = [
            f"{n} {rec[n]['objective']:.4g} ({rec[n]['n_diverged']} diverged)"
            for n in ("train", "heldout", "validation")
            if rec.get(n)
        ]
        if "rho" in rec:
            parts.append(f"rho {rec['rho']:.4f}")
        return ", ".join(parts) + (
            "" if not rec["veto_reason"] else f"; vetoed: {rec['veto_reason']}"
        )

    def _veto_reason(self, rec) -> str:
        ref, val = self.accepted, rec.get("validation")
        if val is not None:
            v0 = ref["validation"]["objective"]
            if val["objective"] > v0 + self.vcfg.tolerance * abs(v0):
                return (
                    f"validation objective {val['objective']:.4g} > {v0:.4g} (last accepted, "
                    f"tolerance {self.vcfg.tolerance:g})"
                )
            if val["n_diverged"] > ref["validation"]["n_diverged"]:
                return (
                    f"validation divergences {val['n_diverged']} > "
                    f"{ref['validation']['n_diverged']} (last accepted)"
                )
        rho_max = self.vcfg.rho_max
        if rho_max is not None:
            rho = rec["rho"]
            if not math.isfinite(rho) or rho > max(rho_max, ref["rho"]):
                return f"frozen-loop spectral radius {rho:.4g} > rho_max {rho_max:g}"
        return ""


def margin_thetas(problem):
    """``(labels, theta (P, ...))`` of the margin points (cached): the nominal plant and each
    parameter of the validation uncertainty at its extremes."""
    if "margin" not in problem.cache:
        from experiments.build import nominal_values
        from tuning.uncertainty import supports_of_model

        cfg = problem.config
        spec = cfg.validation.uncertainty
        spec = dict(cfg.plant.uncertainty) if spec is None else dict(spec)
        supports = supports_of_model(cfg.plant.spec.params)
        problem.cache["margin"] = margin_points(
            problem.plant, nominal_values(problem.plant), spec, supports
        )
    return problem.cache["margin"]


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


def _refine_tag(problem, index: int) -> str:
    data = resolve(problem.config)
    return _sha(
        {
            "problem": problem.tag,
            "index": index,
            "refine": data["refine"],
            "validation": data["validation"],
            "objective": data["search"]["objective"],
            "keys": refine_keys(problem, index),
            "w0": _sha(jax.tree_util.tree_map(np.asarray, problem.weights_of(index))),
        }
    )


def refine_candidate(problem, index: int, path: Path | None, resume: bool) -> dict:
    """Refine candidate ``index`` (module docstring); the result (JSON) is checkpointed at
    ``path``. Returns the history, the per-step records and the selected point's ``params``."""
    rcfg, vcfg = problem.config.refine, problem.config.validation
    tag = _refine_tag(problem, index)
    if path is not None and resume and path.is_file():
        old = io.read_json(path)
        if old.get("tag") == tag:
            return old
    loss, params0 = make_tail_loss(problem, index)
    guard = StepGuard(problem, index)
    t0 = time.perf_counter()
    r = refine(
        loss, None, params0, steps=rcfg.steps, learning_rate=_schedule(rcfg), optimizer="adam",
        log_scale=True, validate=guard, batch=guard.batch,
        select="last_accepted" if vcfg.veto else "best_train",
    )  # fmt: skip
    steps = guard.records
    out = {
        "tag": tag,
        "index": index,
        "label": problem.candidates[index].label,
        "status": r.status,
        "message": r.message,
        "iterations": r.n_iterations,
        "selected_iteration": r.best_iteration,
        "selection": "last_accepted" if vcfg.veto else "best_train",
        "n_vetoed": sum(1 for s in steps if not s["accepted"]),
        "history": {
            "train": r.train_loss.tolist(),
            "grad_norm": r.grad_norm.tolist(),
            "learning_rate": r.learning_rate.tolist(),
        },
        "steps": steps,
        "params": {k: np.asarray(v, float).tolist() for k, v in r.best_params.items()},
        "wall_time_s": time.perf_counter() - t0,
    }
    if path is not None and jax.process_index() == 0:  # several processes: process 0 writes
        io.write_json(path, out)
    return out


def refine_top(problem, order, out_dir: Path, resume: bool) -> list[dict]:
    """Refine the ``refine.top_k`` best candidates of ``order`` (checkpointed under ``out_dir``)."""
    rcfg = problem.config.refine
    refined = []
    if rcfg.steps == 0:
        return refined
    for rank, idx in enumerate(order[: rcfg.top_k]):
        _log(f"refining candidate {idx} ({problem.candidates[idx].label}), {rcfg.steps} steps")
        r = refine_candidate(problem, idx, out_dir / f"refine_{rank:02d}.json", resume)
        tr = r["history"]["train"]
        # the gradient's own loss on the train samples; with a tightened QP it differs slightly
        # from the step evaluations' "train" (at the configured qp.tol) printed above
        what = f"gradient loss (QP to {GRADIENT_QP_TOL:g})" if _tightened(problem) else "train"
        _log(f"  {r['message']}; {what} {tr[0]:.4g} -> {tr[r['selected_iteration']]:.4g}")
        refined.append(r)
    return refined
