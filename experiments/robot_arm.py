"""The two-link robot-arm study (paper §8, Table 1, Figs 6-7; spec §11), nominal and Monte-Carlo.

Data flow: validated config -> (true arm, reference, noise) + controllers -> batched closed-loop
rollouts -> metrics -> Table 1 (ours beside the paper's), findings, figures.

Three controllers (config keys ``pd``, ``npgmv``, ``npgmv_constrained``) run on the same scenario;
the scenario's actuator limits act at the plant input of the controllers listed in
``scenario.actuator.apply_to`` (the paper applies the torque rate limits to both predictive
controllers, the constrained one also takes them into account in its QP). The PD loop is run once
more with those limits (``pd_rate_limited``) to check the paper's finding that it then loses
stability.

Entry point: :func:`run_study` (``npgmv run CONFIG``).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from experiments import io
from npgmv_jax.baselines import make_pid
from npgmv_jax.closed_loop import ClosedLoop, sim_params
from npgmv_jax.control import make_npgmv
from npgmv_jax.model import (
    ControlWeighting,
    control_weighting_static,
    error_weighting_tf,
    pid_tf,
    tf_to_ss,
)
from npgmv_jax.plants.arm import ArmParams, arm_model, arm_plant

# The paper's Table 1 (RMS error in deg, std of torque in N m)
PAPER_TABLE = {
    "pd": (12.20, 4.21, 240.45, 146.90),
    "npgmv": (8.10, 6.90, 517.48, 313.59),
    "npgmv_constrained": (12.75, 1.27, 206.23, 243.84),
}
M = 2  # joints


# --------------------------------------------------------------------------------------------
# Building blocks from the config


def _chan(v, m=M) -> np.ndarray:
    return np.broadcast_to(np.asarray(v, float), (m,)).copy()


def arm_theta(params_cfg, dtype=None) -> ArmParams:
    """``ArmParams`` from the config's ``plant.params`` (``de`` given in degrees)."""
    d = dict(params_cfg.model_dump() if hasattr(params_cfg, "model_dump") else params_cfg)
    d["de"] = math.radians(d["de"])
    dt = dtype or jnp.zeros(()).dtype
    return ArmParams(**{k: jnp.asarray(d[k], dt) for k in ArmParams._fields})


def reference_signal(scn, n_rows: int) -> np.ndarray:
    """(n_rows, 2) reference in rad: waypoint steps (or ramps), first-order smoothed."""
    t = np.arange(n_rows) * scn.Ts
    raw = np.zeros((n_rows, M))
    for j, points in enumerate(scn.reference.waypoints):
        pts = sorted(points)
        ts = np.array([p[0] for p in pts])
        vs = np.radians([p[1] for p in pts])
        if scn.reference.interpolation == "linear":
            raw[:, j] = np.interp(t, ts, vs)
        else:
            idx = np.searchsorted(ts, t, side="right") - 1
            raw[:, j] = np.where(idx >= 0, vs[np.clip(idx, 0, None)], vs[0])
    tau = scn.reference.smoothing
    if tau <= 0:
        return raw
    a = math.exp(-scn.Ts / tau)
    out = np.empty_like(raw)
    out[0] = np.radians([sorted(p)[0][1] for p in scn.reference.waypoints])
    for i in range(1, n_rows):
        out[i] = a * out[i - 1] + (1 - a) * raw[i]
    return out


def _joint_value(v, j):
    """Entry ``j`` of a per-joint value (a scalar applies to every joint)."""
    a = np.ravel(np.asarray(v, float))
    return float(a[0] if a.size == 1 else a[j])


def pid_form_of(ccfg, auto_f0: bool):
    """The ``tuning.pid`` form of ``weights.pid_form``. With ``F0: auto``: ``None`` (the spec §9
    default: velocity for beta = 1) unless ``position``/``velocity`` is given (beta = 0 always
    ``None``). With an explicit ``F0``: ``"velocity"`` only if asked for, else ``"absolute"``."""
    pf = ccfg.weights.pid_form
    if not auto_f0:
        return "velocity" if pf == "velocity" else "absolute"
    if pf == "auto" or ccfg.beta == 0:
        return None
    return "absolute" if pf == "position" else "velocity"


def _error_weighting(weights, Ts):
    """Per-joint transfer functions of ``Pc`` from ``weights.error`` (one entry for every joint,
    or one per joint; a PID entry's gains may themselves be per joint). A PID enters as
    ``Pc = K`` (``pid_form`` ``position`` or ``auto``) or ``(1 - z^-1) K`` (``velocity``)."""
    entries = weights.error if isinstance(weights.error, tuple) else (weights.error,) * M
    if len(entries) == 1:
        entries = entries * M
    velocity = getattr(weights, "pid_form", "auto") == "velocity"
    nums, dens = [], []
    for j, e in enumerate(entries):
        if hasattr(e, "num"):
            nums.append(list(e.num))
            dens.append(list(e.den))
        else:
            n, d = pid_tf(
                _joint_value(e.kp, j),
                _joint_value(e.ki, j),
                _joint_value(e.kd, j),
                Ts,
                _joint_value(e.td, j),
            )
            if velocity:
                n = np.convolve(np.asarray(n, float), [1.0, -1.0]).tolist()
            nums.append(n)
            dens.append(d)
    return nums, dens, entries


def _pid_entries_per_joint(weights):
    """(kp, ki, kd, td) arrays (m,) when the error weighting is a PID (one or per joint)."""
    entries = weights.error if isinstance(weights.error, tuple) else (weights.error,)
    if any(hasattr(e, "num") for e in entries):
        return None
    if len(entries) == 1:
        entries = entries * M
    return tuple(
        np.array([_joint_value(getattr(e, f), j) for j, e in enumerate(entries)])
        for f in ("kp", "ki", "kd", "td")
    )


def _control_weighting(control, m=M):
    """``Fc = scale * (F0 + F1(z^-1))`` with explicit F0 (per joint) and optional dynamics."""
    F0 = _chan(control.F0) * control.scale
    if control.dynamic is None:
        return control_weighting_static(F0, m=m)
    dyn = control.dynamic if isinstance(control.dynamic, tuple) else (control.dynamic,) * m
    nums, dens = [], []
    for j, tf in enumerate(dyn):
        num = control.scale * np.asarray(tf.num, float)
        den = np.asarray(tf.den, float)
        L = max(len(num), len(den))
        num = np.pad(num, (0, L - len(num))) + F0[j] * np.pad(den, (0, L - len(den))) / den[0]
        nums.append(num.tolist())
        dens.append(den.tolist())
    parts = [tf_to_ss(n, d) for n, d in zip(nums, dens, strict=True)]
    from npgmv_jax.model import _block_diag

    return ControlWeighting(*(jnp.asarray(_block_diag([p[i] for p in parts])) for i in range(4)))


def build_npgmv(ccfg, scn, theta_nom):
    """An NPGMV controller and its params from a controller config. Returns ``(ctrl, params,
    info)``; ``info`` records the derived choices (delay used, relative degree, F0)."""
    from npgmv_jax.transforms import expose_through_term
    from tuning.pid import nominal_through_term, pid_gains, pid_weights

    Ts = scn.Ts
    model = arm_model(Ts, ccfg.discretisation)
    w = ccfg.weights
    auto_f0 = isinstance(w.control.F0, str)
    rd = ccfg.relative_degree
    if rd == "auto":
        d = ({"zoh": 1, "euler": 2}[ccfg.discretisation]) if auto_f0 else 0
    else:
        d = int(rd)
    if d:
        model = expose_through_term(model, d, theta_nom)
    delay = ccfg.delay + d
    info: dict[str, Any] = {"delay_used": delay, "relative_degree": d}
    profile = [list(r) for r in ccfg.profile] if ccfg.profile is not None else None
    from npgmv_jax.profiles import validate_profile

    nv = sum(r for _, r in validate_profile(profile, ccfg.horizon))
    lam = np.asarray(w.lam, float)
    if lam.ndim == 0:
        lam = np.full((nv, M), float(lam))
    elif lam.ndim == 1:
        lam = np.repeat(lam[:, None], M, axis=1)
    if auto_f0:
        gains = _pid_entries_per_joint(w)
        if gains is None:
            raise ValueError(
                "weights.control.F0: 'auto' needs a PID error weighting "
                "(weights.error: {kp, ki, kd, td})"
            )
        E0 = nominal_through_term(model, theta_nom)
        form = pid_form_of(ccfg, auto_f0=True)
        pw = pid_weights(
            pid_gains(*gains, m=M),
            Ts=Ts,
            E0=E0,
            beta=ccfg.beta,
            form=form,
            horizon=ccfg.horizon,
            nv=nv,
        )
        Pc = pw.Pc
        Fc = ControlWeighting(*(x * w.control.scale if i >= 2 else x for i, x in enumerate(pw.Fc)))
        info["F0"] = np.asarray(Fc.F0).tolist()
    else:
        nums, dens, _ = _error_weighting(w, Ts)
        Pc = error_weighting_tf(nums, dens, M)
        Fc = _control_weighting(w.control)
    constraints = None
    lim = ccfg.limits
    limits_deg = dict(
        u_min=lim.u_min,
        u_max=lim.u_max,
        du_min=lim.du_min,
        du_max=lim.du_max,
        y_min=lim.y_min,
        y_max=lim.y_max,
    )
    if any(np.any(np.isfinite(np.asarray(v, float))) for v in limits_deg.values()):
        from npgmv_jax.constraints import make_limits

        constraints = make_limits(
            u_min=_chan(lim.u_min),
            u_max=_chan(lim.u_max),
            du_min=_chan(lim.du_min),
            du_max=_chan(lim.du_max),
            y_min=np.radians(_chan(lim.y_min)),
            y_max=np.radians(_chan(lim.y_max)),
            slack_l2=lim.soft_penalty,
            m=M,
            r=M,
        )
    sched = ccfg.scheduling
    if not isinstance(sched, str):
        sched = ("iterate", sched.iterate)
    ctrl = make_npgmv(
        model,
        horizon=ccfg.horizon,
        delay=delay,
        beta=ccfg.beta,
        profile=profile,
        scheduling=sched,
        estimator=ccfg.estimator,
        solver=ccfg.solver,
        newton_iters=ccfg.newton_iters,
        constraints=constraints,
        qp_options={"iters": ccfg.qp.iters, "tol": ccfg.qp.tol},
    )
    q_std = ccfg.noise.process_std
    q_std = _chan(scn.torque_disturbance.std if q_std is None else q_std)
    q_std = np.maximum(q_std, 1e-3)  # a strictly positive process noise keeps P well posed
    meas = ccfg.noise.measurement_std_deg
    meas = _chan(scn.measurement_noise_deg if meas is None else meas)
    Rf = np.diag(np.maximum(np.radians(meas), 1e-6) ** 2)
    params = ctrl.make_params(theta_nom, Pc=Pc, Fc=Fc, lam=lam, Rf=Rf, q_std=q_std)
    return ctrl, params, info


def build_pd(ccfg, scn, rate_limit=None, amplitude_limit=None):
    rl = ccfg.rate_limit if rate_limit is None else rate_limit
    al = ccfg.amplitude_limit if amplitude_limit is None else amplitude_limit
    pd = make_pid(
        scn.Ts,
        M,
        du_max=None if rl is None else _chan(rl),
        u_min=None if al is None else -_chan(al),
        u_max=None if al is None else _chan(al),
        derivative_on=ccfg.derivative,
    )
    return pd, pd.make_params(kp=_chan(ccfg.kp), kd=_chan(ccfg.kd), tf=ccfg.derivative_filter)


def _uncertainty_spec(plant_cfg, nominal: ArmParams):
    """Config uncertainty -> (spec dict for tuning.uncertainty, nominal with medians applied)."""
    spec = {}
    nom = nominal._asdict()
    for name, dist in plant_cfg.uncertainty.items():
        if dist is None:
            continue
        d = {k: v for k, v in dist.model_dump().items() if v is not None}
        if name == "de":  # degrees in the config
            for key in ("low", "high", "mean", "std", "value", "median"):
                if key in d:
                    d[key] = math.radians(d[key])
            if "values" in d:
                d["values"] = [math.radians(v) for v in d["values"]]
        if d["kind"] == "lognormal" and "median" in d:
            nom[name] = jnp.asarray(d.pop("median"), nom[name].dtype)
        if d["kind"] == "fixed" and "value" in d:
            nom[name] = jnp.asarray(d.pop("value"), nom[name].dtype)
        if d["kind"] == "normal" and "mean" in d:
            nom[name] = jnp.asarray(d.pop("mean"), nom[name].dtype)
        spec[name] = d
    return spec, ArmParams(**nom)


# --------------------------------------------------------------------------------------------
# The study


def _loop_for(ctrl, scn, steps, record, inform):
    qb = scn.divergence.max_abs_q_rad
    return ClosedLoop(
        arm_plant(),
        ctrl,
        scn.Ts,
        steps,
        substeps=scn.substeps,
        io_delay=scn.io_delay,
        x_bound=(qb, qb, 1e4, 1e4),
        u_bound=scn.divergence.max_abs_tau,
        record=record,
        inform_controller=inform,
    )


def _sim_for(scn, theta, limited: bool):
    act = scn.actuator
    rl = np.inf if (act.rate_limit is None or not limited) else _chan(act.rate_limit)
    al = np.inf if (act.amplitude_limit is None or not limited) else _chan(act.amplitude_limit)
    q0 = np.radians(_chan(scn.q0_deg))
    return sim_params(
        arm_plant(),
        theta,
        x_init=np.concatenate([q0, np.zeros(M)]),
        w_std=_chan(scn.torque_disturbance.std),
        w_pole=scn.torque_disturbance.pole,
        v_std=np.radians(_chan(scn.measurement_noise_deg)),
        u_min=-al,
        u_max=al,
        du_max=rl,
    )


def _stats(metrics) -> dict:
    """Per-sample statistics in report units: RMS error [deg], std torque [N m]."""
    return {
        "rms_error": np.degrees(np.asarray(metrics.rms_error)),
        "std_torque": np.asarray(metrics.u_std),
        "max_rate": np.asarray(metrics.max_rate),
        "diverged": np.asarray(metrics.diverged),
        "diverged_at": np.asarray(metrics.diverged_at),
        "max_violation": np.asarray(metrics.max_violation),
        "qp_failures": np.asarray(metrics.qp_failures),
    }


def _summary(stats: dict, mc: bool) -> dict:
    ok = ~stats["diverged"].reshape(-1)
    out = {"diverged_fraction": float(np.mean(~ok)), "n_samples": int(ok.size)}
    for key in ("rms_error", "std_torque", "max_rate"):
        vals = stats[key].reshape(ok.size, -1)
        good = vals[ok]
        out[key] = np.mean(good, axis=0).tolist() if good.size else [float("nan")] * M
        if mc:
            pct = {}
            for j in range(vals.shape[1]):
                g = good[:, j] if good.size else np.array([np.nan])
                pct[f"joint{j + 1}"] = {
                    "mean": float(np.mean(g)),
                    "std": float(np.std(g)),
                    "p5": float(np.percentile(g, 5)),
                    "p50": float(np.percentile(g, 50)),
                    "p95": float(np.percentile(g, 95)),
                }
            out[f"{key}_percentiles"] = pct
    out["max_violation"] = float(np.max(stats["max_violation"]))
    out["qp_failures"] = int(np.sum(stats["qp_failures"]))
    return out


def run_study(
    config, out_dir, samples: int | None = None, seed: int | None = None, progress: bool = True
) -> dict:
    """Run the robot-arm study; write ``metrics.json``, ``table.csv``, ``table.md`` and figures
    to ``out_dir``. Returns the metrics dictionary. ``samples``/``seed`` default to the config's.
    """
    from tqdm.auto import tqdm

    from experiments.execution import batched_rollout, start

    t_start = time.perf_counter()
    exe = start(config.execution)  # devices / hosts, before JAX starts its backends
    jax.config.update("jax_enable_x64", config.precision == "float64")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scn = config.scenario
    S = scn.samples if samples is None else int(samples)
    seed = config.seed if seed is None else int(seed)
    mc = S > 1
    steps = int(round(scn.duration / scn.Ts))
    theta_nom = arm_theta(config.plant.params)
    ctrl_cfgs = dict(config.controllers)
    built: dict[str, tuple] = {}
    info: dict[str, Any] = {}
    for key, ccfg in ctrl_cfgs.items():
        if ccfg.type == "pd":
            built[key] = build_pd(ccfg, scn)
        else:
            ctrl, params, inf = build_npgmv(ccfg, scn, theta_nom)
            built[key] = (ctrl, params)
            info[key] = inf
    # the PD loop with the predictive controllers' actuator limits (paper's finding)
    pd_keys = [k for k, c in ctrl_cfgs.items() if c.type == "pd"]
    if pd_keys and scn.actuator.rate_limit is not None:
        built["pd_rate_limited"] = built[pd_keys[0]]
    limited = set(scn.actuator.apply_to) | {"pd_rate_limited"}
    L = max(getattr(c, "preview_length", 1) for c, _ in built.values())
    ref = reference_signal(scn, steps + L + 1)
    key0 = jax.random.PRNGKey(seed)
    k_theta, k_noise = jax.random.split(key0)
    nominal_key = jax.random.fold_in(k_noise, 0)

    # Monte-Carlo plant samples (true plant only; the controllers keep the nominal model)
    if mc:
        from tuning.uncertainty import noise_keys, sample_params

        spec, nom_true = _uncertainty_spec(config.plant, theta_nom)
        thetas = (
            sample_params(nom_true, spec, k_theta, S)
            if spec
            else jax.tree_util.tree_map(
                lambda a: jnp.broadcast_to(a, (S,) + jnp.shape(a)), nom_true
            )
        )
        keys = noise_keys(k_noise, S)
    results: dict[str, dict] = {}
    trajectories: dict[str, Any] = {}
    compile_times: dict[str, float] = {}
    names = list(built)
    bar = tqdm(
        total=len(names) * (1 + (math.ceil(S / scn.mc_chunk) if mc else 0)),
        desc="robot-arm study",
        disable=not progress,
        unit="batch",
    )
    for name in names:
        ctrl, cparams = built[name]
        is_lim = name in limited
        inform = scn.actuator.inform_controller
        # nominal run with full trajectories (figures)
        loop = _loop_for(ctrl, scn, steps, "full", inform)
        t0 = time.perf_counter()
        res = jax.jit(loop.rollout)(_sim_for(scn, theta_nom, is_lim), cparams, ref, nominal_key)
        jax.block_until_ready(res)
        compile_times[name] = time.perf_counter() - t0
        bar.update(1)
        traj = res.trajectory
        trajectories[name] = {
            "q": np.asarray(traj.y),
            "tau": np.asarray(traj.u),
            "r": np.asarray(traj.r),
        }
        nominal_stats = _stats(jax.tree_util.tree_map(lambda a: a[None], res.metrics))
        if not mc:
            results[name] = _summary(nominal_stats, False)
            continue
        loop_m = _loop_for(ctrl, scn, steps, "metrics", inform)
        base = _sim_for(scn, theta_nom, is_lim)
        sim_b = base._replace(theta=thetas)
        axes = jax.tree_util.tree_map(lambda _: None, base)._replace(
            theta=jax.tree_util.tree_map(lambda _: 0, base.theta)
        )
        f = batched_rollout(loop_m.rollout, (axes, None, None, 0), exe["shard"])
        chunks = []
        C = scn.mc_chunk
        for s0 in range(0, S, C):
            idx = np.arange(s0, s0 + C) % S  # pad the last chunk (one compiled shape)
            sim_c = sim_b._replace(theta=jax.tree_util.tree_map(lambda a, i=idx: a[i], thetas))
            m = f(sim_c, cparams, ref, keys[idx]).metrics
            n_real = min(C, S - s0)
            chunks.append(jax.tree_util.tree_map(lambda a, n=n_real: np.asarray(a)[:n], m))
            bar.update(1)
        metrics = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *chunks)
        st = _stats(metrics)
        results[name] = _summary(st, True)
        results[name]["nominal"] = _summary(nominal_stats, False)
        results[name]["_samples"] = st
    bar.close()
    findings = _findings(results)
    wall = time.perf_counter() - t_start
    report = _report(config, results, findings, info, compile_times, wall, S, seed, steps)
    report["execution"] = exe
    if exe["process_id"] != 0:  # multi-host: every process has all results; process 0 writes
        return report
    _write_outputs(out, config, report, results, trajectories, ref[:steps], scn, mc)
    print(report["table_markdown"])
    for f_ in findings.values():
        print(f"- {f_['statement']}: {'HELD' if f_['held'] else 'NOT HELD'} ({f_['evidence']})")
    print(f"wall time {wall:.1f} s; results in {out}")
    return report


def _findings(results: dict) -> dict:
    out = {}
    if "pd" in results and "npgmv" in results:
        a, b = results["npgmv"]["rms_error"][0], results["pd"]["rms_error"][0]
        out["npgmv_beats_pd_q1"] = {
            "statement": "NPGMV tracks q1 with a lower RMS error than PD",
            "held": bool(a < b),
            "evidence": f"RMS q1 {a:.3f} vs {b:.3f} deg",
        }
    if "pd_rate_limited" in results:
        fr = results["pd_rate_limited"]["diverged_fraction"]
        out["pd_unstable_with_rate_limits"] = {
            "statement": "the PD loop loses stability with the predictive controllers' rate limits",
            "held": bool(fr > 0.5),
            "evidence": f"diverged fraction {fr:.2f}",
        }
    if "npgmv" in results and "npgmv_constrained" in results:
        su = float(np.sum(results["npgmv"]["std_torque"]))
        sc = float(np.sum(results["npgmv_constrained"]["std_torque"]))
        out["constrained_cuts_torque_spread"] = {
            "statement": "constrained NPGMV cuts the torque spread of unconstrained NPGMV",
            "held": bool(sc < su),
            "evidence": f"sum of torque std {sc:.2f} vs {su:.2f} N m",
        }
        fr = results["npgmv_constrained"]["diverged_fraction"]
        out["constrained_stable"] = {
            "statement": "constrained NPGMV stays stable with the rate limits",
            "held": bool(fr == 0.0),
            "evidence": f"diverged fraction {fr:.2f}",
        }
    return out


def _report(config, results, findings, info, compile_times, wall, S, seed, steps) -> dict:
    rows = []
    for name, res in results.items():
        paper = PAPER_TABLE.get(name, (None,) * 4)
        rows.append(
            {
                "controller": name,
                "rms_error_q1_deg": res["rms_error"][0],
                "rms_error_q2_deg": res["rms_error"][1],
                "std_tau1_Nm": res["std_torque"][0],
                "std_tau2_Nm": res["std_torque"][1],
                "diverged_fraction": res["diverged_fraction"],
                "paper_rms_q1": paper[0],
                "paper_rms_q2": paper[1],
                "paper_std_tau1": paper[2],
                "paper_std_tau2": paper[3],
            }
        )
    md = io.markdown_table(rows, floatfmt=".2f")
    metrics = {
        name: {k: v for k, v in res.items() if not k.startswith("_")}
        for name, res in results.items()
    }
    return {
        "study": config.name,
        "samples": S,
        "seed": seed,
        "steps": steps,
        "controllers": metrics,
        "findings": findings,
        "derived": info,
        "compile_and_first_run_s": compile_times,
        "wall_time_s": wall,
        "paper_table": {
            k: dict(zip(("rms_q1", "rms_q2", "std_tau1", "std_tau2"), v, strict=True))
            for k, v in PAPER_TABLE.items()
        },
        "table_rows": rows,
        "table_markdown": md,
    }


def _write_outputs(out: Path, config, report, results, trajectories, ref, scn, mc):
    io.write_json(
        out / "metrics.json",
        {k: v for k, v in report.items() if k not in ("table_rows", "table_markdown")},
    )
    io.write_csv(out / "table.csv", report["table_rows"])
    findings_md = "\n".join(
        f"- {f['statement']}: **{'held' if f['held'] else 'not held'}** ({f['evidence']})"
        for f in report["findings"].values()
    )
    io.write_text(
        out / "table.md",
        f"# {config.name}: Table 1 (ours beside the paper's)\n\n"
        f"Samples: {report['samples']}, seed {report['seed']}. RMS error in degrees, "
        f"torque standard deviation in N m. The paper's scenario is not published; "
        f"ours is documented in config.yaml.\n\n{report['table_markdown']}\n\n"
        f"## Findings\n\n{findings_md}\n",
    )
    if config.output.trajectories:
        flat = {f"{n}_{k}": v for n, d in trajectories.items() for k, v in d.items()}
        import io as _pyio

        buf = _pyio.BytesIO()
        np.savez_compressed(buf, t=np.arange(len(ref)) * scn.Ts, **flat)
        io.write_bytes(out / "trajectories.npz", buf.getvalue())
    if not config.output.figures:
        return
    from experiments import plots

    t = np.arange(len(ref)) * scn.Ts
    fmt = list(config.output.formats)
    shown = [n for n in ("pd", "npgmv", "npgmv_constrained") if n in trajectories]
    plots.plot_tracking(
        t,
        np.degrees(ref),
        {n: np.degrees(trajectories[n]["q"]) for n in shown},
        {n: trajectories[n]["tau"] for n in shown},
        out / "tracking.png",
        title="Joint angles and torques (cf. paper Fig. 6)",
        formats=fmt,
        dpi=config.output.dpi,
    )
    zoom = [n for n in ("npgmv", "npgmv_constrained") if n in trajectories]
    if zoom:
        plots.plot_zoom(
            t,
            {n: trajectories[n]["tau"] for n in zoom},
            None,
            out / "zoom.png",
            formats=fmt,
            dpi=config.output.dpi,
        )
    if mc:
        stats = {}
        for n, res in results.items():
            s = res["_samples"]
            ok = ~s["diverged"]
            stats[n] = {
                "RMS error q1 [deg]": s["rms_error"][ok, 0],
                "RMS error q2 [deg]": s["rms_error"][ok, 1],
                "std tau1 [N m]": s["std_torque"][ok, 0],
                "std tau2 [N m]": s["std_torque"][ok, 1],
            }
        plots.plot_mc_boxplots(stats, out / "boxplots.png", formats=fmt, dpi=config.output.dpi)
