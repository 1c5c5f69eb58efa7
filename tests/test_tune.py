"""``npgmv tune`` (experiments.tune and its modules) on a tiny arm problem (20-step rollouts, 5
candidates, 3 + 3 samples; float64 from conftest).

Checks: the batched search equals a loop of single rollouts (1e-10); chunked equals unchunked
(1e-10) and an interrupted search resumed equals the uninterrupted one (exactly); the refinement's
forward-mode gradient equals central finite differences (1e-4 relative) and the refinement lowers
the train objective; PID-derived (docs/algorithm.md) and scaled candidates written back to a run
config rebuild the same weightings (transfer functions to 1e-9), for the ``scales`` and the ``pid``
family; ``npgmv tune`` end to end and resumed, and on a tiny §6.2 config (family ``pid``: the
screened-out candidates counted in ``results.csv``, the screen's hit rate against independent
nominal rollouts); the final choice follows its rule; the guard's veto rule; the margin points;
the config rules of the new blocks.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

from experiments import io
from experiments.build import build_controller, theta_of
from experiments.cli import main
from experiments.config import apply_overrides, load_config, plant_of, resolve, validate_config
from experiments.tune import (
    Weights,
    best_run_config,
    build_problem,
    make_losses,
    refine_keys,
    refined_weights,
    search,
    weights_config,
)
from experiments.tune_report import final_choice

ROOT = Path(__file__).resolve().parents[1]


def tiny_data() -> dict:
    data = yaml.safe_load((ROOT / "configs" / "tune_robot_arm_scales.yaml").read_text())
    data["precision"] = "float64"  # run_tune / run_sweep set jax_enable_x64 from it
    data["name"] = "tiny_tune"
    scn = data["scenario"]
    scn.update(duration=0.2, substeps=1)
    scn["reference"]["waypoints"] = [[[0.0, 0.0], [0.05, 20.0]], [[0.0, 0.0], [0.1, -20.0]]]
    c = data["controllers"]["npgmv"]
    # N = 2: with euler (relative degree 2) and k = 1, N = 1 would leave no move any effect
    c.update(horizon=2, scheduling="frozen", discretisation="euler")
    del data["controllers"]["npgmv_constrained"]
    scn["actuator"]["apply_to"] = ["npgmv"]
    c["weights"]["error"] = {"kp": 100.0, "kd": 0.5}
    data["search"].update(
        candidates={"kind": "grid", "axes": {"kd": [1.0, [2.0, 0.5]], "lambda_scale": [1.0, 3.0]}},
        chunk_size=2,
        n_train=3,
        n_heldout=3,
        stability=False,
        objective={
            "kind": "mean",
            "diverged_penalty": 1000.0,
            "terms": {"tracking": 1.0, "effort": 0.05},
        },
    )
    data["refine"].update(steps=2, learning_rate=0.05, top_k=1, schedule="constant")
    data["validation"] = {"n": 3, "veto": False}  # recorded, never vetoes (tests below veto)
    data["output"].update(dpi=50)
    return data


def pid_data() -> dict:
    """The tiny problem with §6.2's family: F0: auto, random PD gains screened with the loop
    delay (``strict``: it drops 5 of these 8), a wider validation uncertainty."""
    data = tiny_data()
    data["controllers"]["npgmv"]["weights"] = {
        "error": {"kp": [200.0, 100.0], "kd": [20.0, 10.0]},
        "control": {"F0": "auto"},
        "lambda": 0.0,
    }
    data["search"]["candidates"] = {
        "family": "pid",
        "kind": "random",
        "n": 8,
        "kp": {"low": 20.0, "high": 400.0},
        "kd": {"low": 0.5, "high": 40.0},
        "screen": "strict",
    }
    data["search"]["rollout_batch"] = 4
    data["refine"]["steps"] = 1
    data["validation"] = {
        "n": 2,
        "uncertainty": {"me": {"kind": "uniform", "low": 0.8, "high": 2.8}},
        "rho_max": 2.0,
    }
    return data


@pytest.fixture(scope="module")
def problem():
    return build_problem(validate_config(tiny_data(), "tune"))


def single_rollouts(problem, samples):
    """Independent reference: one jitted rollout per (candidate, sample) pair."""
    merge = lambda w: problem.base_params._replace(Pc=w.Pc, Fc=w.Fc, lam=w.lam)
    f = jax.jit(
        lambda w, th, k: (
            problem.loop.rollout(
                problem.sim._replace(theta=th), merge(w), jnp.asarray(problem.ref), k
            ).metrics
        )
    )
    C = len(problem.candidates)
    S = samples.noise_key.shape[0]
    out = {k: np.zeros((C, S, 2)) for k in ("rms_error", "u_std", "max_rate")}
    div = np.zeros((C, S), bool)
    for c in range(C):
        w = jax.tree_util.tree_map(lambda a, c=c: a[c], problem.weights)
        for s in range(S):
            m = f(
                w, jax.tree_util.tree_map(lambda a, s=s: a[s], samples.theta), samples.noise_key[s]
            )
            out["rms_error"][c, s] = np.degrees(np.asarray(m.rms_error))
            out["u_std"][c, s] = np.asarray(m.u_std)
            out["max_rate"][c, s] = np.asarray(m.max_rate)
            div[c, s] = bool(m.diverged)
    return out, div


def close(a, b, tol):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return a.shape == b.shape and np.all(np.abs(a - b) <= tol * (1.0 + np.abs(b)))


def test_candidates_and_samples(problem):
    # start first, then the 2 x 2 grid; a per-joint value sets each joint on its own
    assert [c.source for c in problem.candidates] == ["start"] + ["grid"] * 4
    np.testing.assert_array_equal(problem.candidates[3].gains["kd"], [2.0, 0.5])
    w3 = jax.tree_util.tree_map(lambda a: a[3], problem.weights)
    Ts = problem.config.scenario.Ts
    np.testing.assert_allclose(np.diag(w3.Pc.Ep), [100 + 2.0 / Ts, 100 + 0.5 / Ts], rtol=1e-14)
    np.testing.assert_allclose(w3.lam, 0.1 * np.ones((3, 2)), rtol=1e-15)
    # the gain basis of the refinement reproduces every candidate of the family
    for i in range(len(problem.candidates)):
        wi = jax.tree_util.tree_map(lambda a, i=i: a[i], problem.weights)
        assert_same_weights(refined_weights(problem, i, {}), wi, tol=1e-12)
    # train and held-out samples differ, and are reproducible from the seed
    assert not np.allclose(problem.train.theta.m1, problem.heldout.theta.m1)
    again = build_problem(validate_config(tiny_data(), "tune"))
    np.testing.assert_array_equal(again.train.theta.d1, problem.train.theta.d1)


def test_batched_search_equals_looped(problem):
    C = len(problem.candidates)
    res = search(problem, None, chunk_size=C, progress=False)
    ref, div = single_rollouts(problem, problem.train)
    for k_res, k_ref in (
        ("rms_error", "rms_error"),
        ("u_std", "u_std"),
        ("max_rate", "max_rate"),
    ):
        assert close(res[k_res], ref[k_ref], 1e-10), k_res
    np.testing.assert_array_equal(res["diverged"], div)
    assert not div.any()  # the tiny problem is benign: every rollout is compared in full


class Interrupt(Exception):
    pass


def test_chunked_equals_unchunked_and_resume(problem, tmp_path):
    C = len(problem.candidates)
    full = search(problem, None, chunk_size=C, progress=False)
    chunked = search(problem, tmp_path / "a", chunk_size=2, progress=False)
    for k in ("rms_error", "u_std", "max_rate", "cost"):
        assert close(chunked[k], full[k], 1e-10), k

    real = problem.evaluator.grid
    calls = []

    def flaky(batch, samples):
        calls.append(1)
        if len(calls) > 1:
            raise Interrupt
        return real(batch, samples)

    with pytest.raises(Interrupt):
        search(problem, tmp_path / "b", chunk_size=2, progress=False, evaluate=flaky)
    manifest = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert manifest["completed"] == [0]
    calls.clear()
    counted = lambda b, s: (calls.append(1), real(b, s))[1]
    resumed = search(problem, tmp_path / "b", True, chunk_size=2, progress=False, evaluate=counted)
    assert len(calls) == 2  # chunks 1 and 2 of 3: chunk 0 was loaded, not recomputed
    for k in chunked:
        np.testing.assert_array_equal(resumed[k], chunked[k])
    # a resume with a changed scenario is refused (the config is in the fingerprint's tag)
    other = build_problem(apply_overrides(problem.config, {"scenario.measurement_noise": 0.1}))
    with pytest.raises(ValueError, match="changed: .*tag"):
        search(other, tmp_path / "b", True, chunk_size=2, progress=False)


def test_refinement_gradient_matches_central_differences(problem):
    loss_train, _, p0 = make_losses(problem, 0)
    assert set(p0) == {"kp", "kd", "lambda"}  # F0 = 0: nothing to scale there
    p = {
        "kp": jnp.array([1.3, 0.7]),
        "kd": jnp.array([0.9, 1.2]),
        "lambda": jnp.array([0.8, 1.5]),
    }
    vg = jax.jit(jax.value_and_grad(loss_train))
    _, g = vg(p)
    h = 1e-5
    for key in p:
        for j in range(2):
            up = {k: v.at[j].multiply(1 + h) if k == key else v for k, v in p.items()}
            dn = {k: v.at[j].multiply(1 - h) if k == key else v for k, v in p.items()}
            fd = (float(vg(up)[0]) - float(vg(dn)[0])) / (2 * h * float(p[key][j]))
            assert abs(float(g[key][j]) - fd) <= 1e-4 * abs(fd), (key, j, float(g[key][j]), fd)
    # (that the refinement lowers the train objective: see the end-to-end test)


def rational(A, B, C, D, z):
    """Transfer function C (zI - A)^-1 B + D at the points z (complex)."""
    A, B, C, D = (np.asarray(x, float) for x in (A, B, C, D))
    out = []
    for zi in z:
        n = A.shape[0]
        out.append(D + (C @ np.linalg.solve(zi * np.eye(n) - A, B) if n else 0.0))
    return np.array(out)


Z = np.exp(1j * np.array([0.1, 0.7, 2.0]))


def assert_same_weights(got, want, tol=1e-9):
    """Same transfer functions of Pc and Fc and the same Lambda (``tol`` relative)."""
    for a, b in ((got.Pc, want.Pc), (got.Fc, want.Fc)):
        ga, wa = rational(*a, Z), rational(*b, Z)
        assert np.max(np.abs(ga - wa)) <= tol * (1.0 + np.max(np.abs(wa)))
    np.testing.assert_allclose(np.asarray(got.lam), np.asarray(want.lam), rtol=1e-12)


@pytest.mark.parametrize("variant", ["pid_auto", "pid_explicit", "tf"])
def test_candidates_written_back_rebuild_the_same_weights(variant, tmp_path):
    data = tiny_data()
    w = data["controllers"]["npgmv"]["weights"]
    axes = {
        "kp": {"low": [50.0, 30.0], "high": [300.0, 200.0], "log": True},
        "kd": {"low": 1.0, "high": 10.0},
        "f0_scale": {"low": 0.5, "high": 2.0},
    }
    if variant == "tf":
        w.update(
            error={"num": [100.0, -20.0], "den": [1.0, -0.5]},
            control={
                "F0": [0.02, 0.05],
                "scale": 2.0,
                "dynamic": {"num": [0.0, 0.01], "den": [1.0, -0.3]},
            },
        )
        axes = {
            "error_scale": {"low": [0.5, 0.2], "high": [2.0, 3.0]},
            "f0_scale": {"low": [0.5, 0.2], "high": [2.0, 3.0]},
        }
    else:
        w.update(
            error={"kp": [150.0, 80.0], "ki": 5.0, "kd": [5.0, 2.0], "td": 0.02},
            control={
                "F0": "auto" if variant == "pid_auto" else [0.02, 0.05],
                "scale": 1.0,
                "dynamic": None,
            },
        )
    w["lambda"] = 0.05
    data["search"]["candidates"] = {"kind": "random", "n": 1, "axes": axes}
    config = validate_config(data, "tune")
    problem = build_problem(config)
    theta = theta_of(plant_of(config))
    gains = {"error"} if variant == "tf" else {"kp", "ki", "kd"}
    for i, cand in enumerate(problem.candidates):
        keys = refine_keys(problem, i)
        assert set(keys) == gains | {"control", "lambda"}
        scalar = problem.auto_f0
        extra = {k: jnp.asarray(1.2 if (k == "control" and scalar) else [1.1, 0.9]) for k in keys}
        want = refined_weights(problem, i, extra)
        run = best_run_config(problem, weights_config(problem, cand, extra))
        path = tmp_path / f"best{i}.yaml"
        io.write_yaml(path, resolve(run))
        loaded = load_config(path, kind="run")
        assert loaded == run
        b = build_controller(
            "npgmv", loaded.controllers["npgmv"], loaded.scenario, plant_of(loaded), theta
        )
        params, info = b.params, b.info
        assert info["delay_used"] == problem.info["delay_used"]
        assert_same_weights(Weights(params.Pc, params.Fc, params.lam), want)
    # the start candidate is the config's own weighting, as `npgmv run` builds it
    w0 = jax.tree_util.tree_map(lambda a: a[0], problem.weights)
    base = problem.base_params
    assert_same_weights(w0, Weights(base.Pc, base.Fc, base.lam))


def test_bad_candidate_axes_are_config_errors():
    from experiments.config import ConfigError

    data = tiny_data()
    data["search"]["candidates"] = {"kind": "grid", "axes": {"f0_scale": [0.5, 2.0]}}
    with pytest.raises(ConfigError, match="search.candidates.axes.f0_scale: .*F0 = 0"):
        build_problem(validate_config(data, "tune"))


def test_cli_tune_end_to_end_and_resume(tmp_path, capsys):
    data = tiny_data()
    data["search"]["stability"] = True
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "out"
    assert main(["tune", str(cfg), "--out", str(out)]) == 0
    for name in (
        "results.csv",
        "best.yaml",
        "metrics.json",
        "ranking.png",
        "pareto.png",
        "refinement.png",
        "config.yaml",
    ):
        assert (out / name).is_file(), name
    m = json.loads((out / "metrics.json").read_text())
    for key in (
        "start",
        "search_best",
        "refined",
        "final",
        "final_weights",
        "n_candidates",
        "n_train",
        "n_heldout",
        "wall_time_s",
        "heldout_improvement",
        "stability",
    ):
        assert key in m, key
    for side in ("start", "search_best"):
        assert set(m[side]["train"]) >= {"objective", "n_diverged"} and m[side]["heldout"]
        assert m[side]["train"]["qp_failures"] == 0  # counted (this controller has no QP)
    assert (m["n_candidates"], m["n_train"], m["n_heldout"]) == (5, 3, 3)
    hist = m["refined"][0]["history"]["train"]
    assert len(hist) == 3 and m["refined"][0]["status"] == "completed"
    assert min(hist[1:]) < hist[0] - 1e-6  # the refinement lowers the train objective
    assert m["stability"]["available"] and 0 < m["stability"]["start"]["spectral_radius"] < 2
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 5 and "spectral_radius" in rows[0] and "heldout_objective" in rows[0]
    # best.yaml is a run config with the final weights in the tuned controller
    best = load_config(out / "best.yaml", kind="run")
    weights = resolve(best)["controllers"]["npgmv"]["weights"]
    assert weights == m["final_weights"]
    # the search best's train objective is the start's or lower; refinement did not raise it
    assert m["search_best"]["train"]["objective"] <= m["start"]["train"]["objective"]
    assert m["refined"][0]["train"]["objective"] <= m["search_best"]["train"]["objective"] + 1e-12
    # the final stage is the rule's minimum over the stages (held-out and validation, not train)
    stages = {"start": m["start"], "search_best": m["search_best"], "refined_0": m["refined"][0]}
    key = lambda n: (
        stages[n]["validation"]["n_diverged"],
        stages[n]["heldout"]["objective"],
        stages[n]["validation"]["objective"],
        list(stages).index(n),
    )
    assert m["final"] == min(stages, key=key)
    # the search best: the best by the same rule among the train ranking's head and the start
    among = m["search_best"]["chosen_among"]
    assert among[0]["index"] == 0 and len(among) >= 2
    v0 = among[0]["validation"]["objective"]
    rule = lambda c: (  # noqa: E731
        c["validation"]["n_diverged"],
        c["validation"]["objective"] > v0,
        c["heldout"]["objective"],
        c["validation"]["objective"],
    )
    assert m["search_best"]["index"] == min(among, key=rule)["index"]
    assert {c["train_rank"] for c in among[1:]} <= set(range(1, 5))
    for n, st in stages.items():  # every stage on every set, divergences counted
        assert {s: st[s]["n_diverged"] for s in ("train", "heldout", "validation")} == m[
            "divergences"
        ][n]
    # resuming a finished run recomputes nothing and reproduces the results
    before = (out / "results.csv").read_text()
    assert main(["tune", str(cfg), "--out", str(out), "--resume"]) == 0
    assert (out / "results.csv").read_text() == before
    m2 = json.loads((out / "metrics.json").read_text())
    assert m2["final_weights"] == m["final_weights"]
    assert copy.deepcopy(m2["refined"][0]["history"]) == m["refined"][0]["history"]


@pytest.mark.parametrize("pid_form", ["auto", "velocity"])
def test_single_pid_entry_with_per_joint_gains_builds_per_joint_pc(pid_form):
    """One PID entry with per-joint gain lists (explicit F0): joint j's Pc is the PID of gain j
    (not joint 1's for both), as an independent transfer function ``kp + ki Ts/(1 - z^-1) +
    kd (1 - z^-1)/(Ts + td (1 - z^-1))`` evaluated on the unit circle (rel. 1e-9), times
    ``(1 - z^-1)`` for ``pid_form: velocity``; the tune start candidate is the same weighting."""
    data = tiny_data()
    w = data["controllers"]["npgmv"]["weights"]
    kp, ki, kd, td = [150.0, 80.0], [5.0, 2.0], [5.0, 2.0], 0.02
    w.update(
        error={"kp": kp, "ki": ki, "kd": kd, "td": td},
        control={"F0": [0.02, 0.05], "scale": 1.0, "dynamic": None},
        pid_form=pid_form,
    )
    config = validate_config(data, "tune")
    ccfg = config.controllers["npgmv"]
    Ts = config.scenario.Ts
    theta = theta_of(plant_of(config))
    params = build_controller("npgmv", ccfg, config.scenario, plant_of(config), theta).params
    got = rational(*params.Pc, Z)  # (len(Z), 2, 2)
    zi = 1.0 / Z
    for j in range(2):
        want = kp[j] + ki[j] * Ts / (1 - zi) + kd[j] * (1 - zi) / (Ts + td * (1 - zi))
        if pid_form == "velocity":
            want = want * (1 - zi)
        np.testing.assert_allclose(got[:, j, j], want, rtol=1e-9)
        assert np.max(np.abs(got[:, j, 1 - j])) == 0.0
    problem = build_problem(config)
    w0 = jax.tree_util.tree_map(lambda a: a[0], problem.weights)
    base = problem.base_params
    assert_same_weights(w0, Weights(base.Pc, base.Fc, base.lam))


# ---------------------------------------------------------------------------------------------
# The §6.2 family


@pytest.fixture(scope="module")
def pid_problem():
    return build_problem(validate_config(pid_data(), "tune"))


def test_pid_family_weights_written_back_rebuild_the_refined_weights(pid_problem, tmp_path):
    """weights -> best.yaml -> weights for the pid family: a kept candidate with refined gains
    (kp, kd per joint) and control scale, written as weights.error (the PID) with F0: auto and
    rebuilt by `npgmv run`'s builder, has the weights the refinement evaluated (1e-9): the row
    scale c(g) of the N > 0 costing is recomputed by the builder from the written gains."""
    problem = pid_problem
    assert problem.family.name == "pid" and problem.candidates[0].label == "start"
    theta = theta_of(plant_of(problem.config))
    for i in (0, len(problem.candidates) - 1):
        keys = refine_keys(problem, i)
        assert set(keys) == {"kp", "kd", "control"}  # lambda = 0: nothing to scale there
        extra = {"kp": jnp.asarray([1.15, 0.85]), "kd": jnp.asarray([0.9, 1.2]), "control": 1.3}
        want = refined_weights(problem, i, extra)
        # at the candidate itself the map reproduces the stacked weights
        assert_same_weights(refined_weights(problem, i, {}), problem.weights_of(i), tol=1e-10)
        run = best_run_config(problem, weights_config(problem, problem.candidates[i], extra))
        path = tmp_path / f"best{i}.yaml"
        io.write_yaml(path, resolve(run))
        loaded = load_config(path, kind="run")
        w = resolve(loaded)["controllers"]["npgmv"]["weights"]
        assert w["control"]["F0"] == "auto"
        b = build_controller(
            "npgmv", loaded.controllers["npgmv"], loaded.scenario, plant_of(loaded), theta
        )
        assert_same_weights(Weights(b.params.Pc, b.params.Fc, b.params.lam), want)


def nominal_bounded_reference(problem, weights):
    """Independent reference: one jitted rollout per candidate on the nominal plant."""
    merge = lambda w: problem.base_params._replace(Pc=w.Pc, Fc=w.Fc, lam=w.lam)
    th = jax.tree_util.tree_map(lambda a: a[0], problem.nominal.theta)
    key = problem.nominal.noise_key[0]
    f = jax.jit(
        lambda w: (
            problem.loop.rollout(
                problem.sim._replace(theta=th), merge(w), jnp.asarray(problem.ref), key
            ).metrics.diverged
        )
    )
    return [not bool(f(w)) for w in weights]


def test_cli_tune_pid_family_end_to_end(tmp_path):
    """`npgmv tune` on a tiny §6.2 config: the screened-out candidates are rows of results.csv
    (with their reason) and counted in metrics.json; the screen's hit rate equals the agreement of
    'passed' with 'bounded' in independent nominal rollouts; every stage on every set."""
    import csv

    from experiments.tune_eval import _record_weights

    data = pid_data()
    cfg = tmp_path / "pid.yaml"
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "out"
    assert main(["tune", str(cfg), "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    c = m["candidates"]
    assert c["family"] == "pid" and c["n_generated"] == 8
    rows = list(csv.DictReader((out / "results.csv").open()))
    dropped = [r for r in rows if r["screened_out"] == "True"]
    ranked = [r for r in rows if r["screened_out"] == "False"]
    assert len(dropped) == c["n_screened_out"] >= 1  # the wide ranges make the screen drop some
    assert len(ranked) == m["n_candidates"] == 1 + c["n_kept"] == 1 + 8 - c["n_screened_out"]
    assert all(r["screen_reason"] and r["rank"] == "" for r in dropped)
    assert sum(c["dropped"].values()) == c["n_screened_out"]
    # the hit rate against nominal rollouts computed here, one jitted rollout per candidate
    problem = build_problem(validate_config(data, "tune"))
    fam = problem.family
    ws = {  # the start (record 0) is not counted; a candidate without weights is not simulated
        j: problem.weights_of(fam.kept_index[j])
        if j in fam.kept_index
        else _record_weights(problem, fam.records[j])
        for j in range(1, len(fam.records))
    }
    gen = [j for j, w in ws.items() if w is not None]
    assert sum(j not in fam.kept_index for j in gen) >= 3  # screened-out ones were simulated
    ws = [ws[j] for j in gen]
    bounded = nominal_bounded_reference(problem, ws)
    passed = [not fam.records[j]["reason"] for j in gen]
    agree = np.mean([p == b for p, b in zip(passed, bounded, strict=True)])
    assert c["screen_hit_rate"] == pytest.approx(agree, abs=1e-12)
    assert c["hit_rate"]["kept_bounded"] == sum(
        p and b for p, b in zip(passed, bounded, strict=True)
    )
    by_label = {r["label"]: r["nominal_bounded"] == "True" for r in dropped}
    for j, b in zip(gen, bounded, strict=True):
        if j not in fam.kept_index:
            assert by_label[fam.records[j]["label"]] == b
    # the interface: divergences of the start on each set, every stage and refinement step
    for s in ("train", "heldout", "validation"):
        assert m["start"][s]["n_diverged"] == 0
        assert m["start"][s]["n_samples"] == {"train": 3, "heldout": 3, "validation": 2}[s]
    steps = m["refined"][0]["steps"]
    assert [st["iteration"] for st in steps] == list(range(len(steps)))
    for st in steps:
        assert {"train", "heldout", "validation", "rho", "accepted"} <= set(st)
        assert st["rho"] > 0
    assert m["stability"]["margins"]["start"]["max"] > 0
    assert m["validation"]["margin_points"] == ["nominal", "me=low", "me=high"]
    best = load_config(out / "best.yaml", kind="run")
    assert (
        m["final"] in best.description
        and resolve(best)["controllers"]["npgmv"]["weights"] == m["final_weights"]
    )
    if m["final"].startswith("refined"):
        assert "refined weights" in best.description
    assert (out / "refinement.png").is_file()


def test_stage_log_warns_of_qp_failures(capsys):
    """A stage whose rollouts had QP failures says so on its line and in one warning naming
    it; stages without (or summaries written before the count existed) do not."""
    from experiments.tune import _log_stages

    ok = {"objective": 1.0, "n_diverged": 0, "qp_failures": 0}
    summary = {
        "start": {"train": ok, "heldout": {"objective": 1.5, "n_diverged": 0}},
        "refined_0": {
            "train": ok,
            "heldout": {"objective": 1.2, "n_diverged": 1, "qp_failures": 1234},
        },
    }
    _log_stages(summary, ["start", "refined_0"], "start", 1.0, "out", "float64")
    err = capsys.readouterr().err
    assert "start: train 1 (0 diverged), heldout 1.5 (0 diverged)\n" in err
    assert "heldout 1.2 (1 diverged, QP not solved at 1,234 steps)" in err
    (warn,) = [ln for ln in err.splitlines() if "warning:" in ln]
    assert "some steps of refined_0:" in warn and "float32" not in warn
    _log_stages(summary, ["start", "refined_0"], "start", 1.0, "out", "float32")
    assert "use precision: float64" in capsys.readouterr().err
    _log_stages({"start": {"train": ok}}, ["start"], "start", 1.0, "out", "float64")
    assert "warning" not in capsys.readouterr().err


def test_final_choice_rule():
    """Fewest validation divergences first, then a validation objective no worse than the
    start's (within the tolerance), then the held-out objective; never train alone."""
    s = lambda tr, ho, vo, vd: {  # noqa: E731
        "train": {"objective": tr},
        "heldout": {"objective": ho},
        "validation": {"objective": vo, "n_diverged": vd},
    }
    summary = {"start": s(9, 5, 5, 0), "search_best": s(1, 4, 6, 1), "refined_0": s(0.5, 4.5, 9, 0)}
    names = list(summary)
    # search_best diverged on validation; refined_0 has the lower held-out objective but a
    # validation objective 80 % above the start's
    assert final_choice(summary, names)[0] == "start"
    assert final_choice(summary, names, tolerance=0.8)[0] == "refined_0"
    summary["refined_0"]["validation"]["objective"] = 5.0  # no worse than the start's
    assert final_choice(summary, names)[0] == "refined_0"
    summary["refined_0"]["validation"]["n_diverged"] = 2
    assert final_choice(summary, names)[0] == "start"
    only_train = {
        n: {"train": v["train"], "heldout": None, "validation": None} for n, v in summary.items()
    }
    assert final_choice(only_train, names) == ("refined_0", "train objective")


def test_step_guard_veto_rule():
    """The veto of a refinement step: validation objective above the last accepted one by more
    than the tolerance, more validation divergences, or the spectral radius above rho_max."""
    from types import SimpleNamespace

    from experiments.tune_refine import StepGuard

    g = StepGuard.__new__(StepGuard)
    rec = lambda v, d, rho=0.9: {"validation": {"objective": v, "n_diverged": d}, "rho": rho}  # noqa: E731
    g.vcfg = SimpleNamespace(tolerance=0.1, rho_max=None, veto=True)
    g.accepted = rec(10.0, 1)
    assert g._veto_reason(rec(10.9, 1)) == ""  # within the tolerance
    assert "validation objective" in g._veto_reason(rec(11.1, 1))
    assert "divergences" in g._veto_reason(rec(5.0, 2))
    g.vcfg.rho_max = 1.0
    assert g._veto_reason(rec(5.0, 0, 0.99)) == ""
    assert "spectral radius" in g._veto_reason(rec(5.0, 0, 1.01))
    g.accepted = rec(10.0, 1, 1.2)  # already above rho_max: a step may not push it further
    assert g._veto_reason(rec(5.0, 0, 1.1)) == ""
    assert "spectral radius" in g._veto_reason(rec(5.0, 0, 1.3))


def test_margin_points_are_the_distribution_extremes():
    """The nominal arm and each uncertain parameter at its low/high extreme, others nominal."""
    from experiments.build import nominal_values
    from experiments.tune_eval import margin_points

    config = validate_config(tiny_data(), "tune")
    plant = plant_of(config)
    nom = nominal_values(plant)
    spec = {
        "me": {"kind": "uniform_frac", "frac": 0.25},
        "d1": {"kind": "uniform", "low": 0.5, "high": 3.0},
        "de": {"kind": "fixed"},
    }
    labels, theta = margin_points(plant, nom, spec)
    assert labels == ["nominal", "me=low", "me=high", "d1=low", "d1=high"]
    want = [
        dict(nom),
        {**nom, "me": 1.5},
        {**nom, "me": 2.5},
        {**nom, "d1": 0.5},
        {**nom, "d1": 3.0},
    ]
    for p, w in enumerate(want):
        ref = plant.theta({k: jnp.asarray(v) for k, v in w.items()})
        got = jax.tree_util.tree_map(lambda a, p=p: a[p], theta)
        for a, b in zip(
            jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(ref), strict=True
        ):
            np.testing.assert_allclose(a, b, rtol=1e-14)


def test_family_config_rules():
    from experiments.config import ConfigError

    data = tiny_data()  # explicit F0: the pid family needs F0: auto
    data["search"]["candidates"] = {"family": "pid", "kp": {"low": 10.0, "high": 100.0}}
    with pytest.raises(ConfigError, match="search.candidates.family: family pid maps PIDs"):
        validate_config(data, "tune")
    data = pid_data()
    data["search"]["candidates"]["rate_limit_screen"] = True
    data["scenario"]["actuator"]["apply_to"] = []
    with pytest.raises(ConfigError, match="search.candidates.rate_limit_screen: needs"):
        validate_config(data, "tune")
    data = pid_data()
    data["search"]["candidates"]["kd"] = [1.0, 2.0, 3.0]  # random: one fixed value
    with pytest.raises(ConfigError, match="search.candidates.kd: expected a scalar or 2 values"):
        validate_config(data, "tune")
    data["search"]["candidates"].update(kind="grid", kd={"low": 1.0, "high": 2.0})
    with pytest.raises(ConfigError, match="kd: expected a list of values for kind: grid"):
        validate_config(data, "tune")
    data = pid_data()
    data["validation"]["uncertainty"] = {"me": {"kind": "uniform", "low": -1.0, "high": 2.0}}
    with pytest.raises(ConfigError, match=r"validation.uncertainty.me.low: expected a value > 0"):
        validate_config(data, "tune")
    data = pid_data()
    data["search"]["candidates"]["family"] = "pdi"
    with pytest.raises(ConfigError, match="search.candidates.family: expected one of 'scales'"):
        validate_config(data, "tune")


def test_tail_loss_equals_the_full_objective_and_its_gradient(problem):
    """The refinement's gradient from the CVaR tail alone: at a point, the tail samples found by
    the step evaluation with the objective's weights give the CVaR over all train samples and its
    forward-mode gradient (1e-10)."""
    from experiments.tune_refine import StepGuard, make_tail_loss

    config = apply_overrides(
        problem.config, {"search.objective.kind": "cvar", "search.objective.alpha": 0.5}
    )
    cp = build_problem(config)
    full, _, p0 = make_losses(cp, 2)
    tail, _ = make_tail_loss(cp, 2)
    guard = StepGuard(cp, 2)
    p = {k: v * (1.1 if k == "kd" else 0.9) for k, v in p0.items()}
    guard(0, p)
    data = guard.batch(0, p)
    assert data[2].shape == (2,)  # S = 3, alpha 0.5: the worst sample and half of the middle one
    v_full, g_full = jax.value_and_grad(full)(p)
    v_tail, g_tail = jax.value_and_grad(tail)(p, data)
    assert float(v_tail) == pytest.approx(float(v_full), rel=1e-10)
    assert float(v_full) == pytest.approx(guard.records[0]["train"]["objective"], rel=1e-10)
    for k in p:
        np.testing.assert_allclose(g_tail[k], g_full[k], rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("axes", ["gains", "scales"])
def test_gpc_family_written_back_rebuilds_the_same_weights(axes, tmp_path):
    """Family gpc_weights (F0 = 0): drawn PID gains as Pc = K, or the config's Pc scaled, with
    Lambda scales; written back (F0 = 0 explicitly, even from an F0: auto start) and rebuilt by
    the run builder with the refinement's multipliers applied (1e-9)."""
    data = pid_data()  # the start has F0: auto; the family's candidates have F0 = 0
    data["controllers"]["npgmv"]["weights"]["lambda"] = 0.1
    fam = {"family": "gpc_weights", "kind": "random", "n": 2}
    if axes == "gains":
        fam.update(kp={"low": 50.0, "high": 300.0}, kd={"low": 1.0, "high": 5.0})
    else:
        data["controllers"]["npgmv"]["weights"] = {
            "error": {"num": [100.0, -20.0], "den": [1.0, -0.5]},
            "control": {"F0": [0.0, 0.0]},
            "lambda": 0.1,
        }
        fam.update(error_scale={"low": 0.5, "high": 2.0})
    fam["lambda_scale"] = {"low": 0.5, "high": 2.0}
    data["search"]["candidates"] = fam
    problem = build_problem(validate_config(data, "tune"))
    theta = theta_of(plant_of(problem.config))
    assert [c.source for c in problem.candidates] == ["start", "gpc_weights", "gpc_weights"]
    for i in (1, 2):
        w = problem.weights_of(i)
        assert not np.any(np.asarray(w.Fc.F0)) and not np.any(np.asarray(w.Fc.Cf))
        keys = refine_keys(problem, i)
        assert set(keys) == ({"kp", "kd"} if axes == "gains" else {"error"}) | {"lambda"}
        extra = {k: jnp.asarray([1.1, 0.8]) for k in keys}
        want = refined_weights(problem, i, extra)
        run = best_run_config(problem, weights_config(problem, problem.candidates[i], extra))
        b = build_controller("npgmv", run.controllers["npgmv"], run.scenario, plant_of(run), theta)
        assert_same_weights(Weights(b.params.Pc, b.params.Fc, b.params.lam), want)
