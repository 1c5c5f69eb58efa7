"""``npgmv tune`` (experiments.tune) on a tiny arm problem (20-step rollouts, 5 candidates, 3 + 3
samples; float64 from conftest).

Checks: the batched search equals a loop of single rollouts (1e-10); chunked equals unchunked
(1e-10) and an interrupted search resumed equals the uninterrupted one (exactly); the refinement's
forward-mode gradient equals central finite differences (1e-4 relative) and the refinement lowers
the train objective; PID-derived (spec §9) and scaled candidates written back to a run config
rebuild the same weightings (transfer functions to 1e-9); ``npgmv tune`` end to end, and resumed.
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
from experiments.cli import main
from experiments.config import apply_overrides, load_config, resolve, validate_config
from experiments.build import build_controller, theta_of
from experiments.config import plant_of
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

ROOT = Path(__file__).resolve().parents[1]


def tiny_data() -> dict:
    data = yaml.safe_load((ROOT / "configs" / "tune_robot_arm.yaml").read_text())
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
    data["output"].update(dpi=50)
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

    from experiments.tune import _merge_weights, make_evaluate

    real, _ = make_evaluate(
        problem.loop,
        problem.sim,
        problem.ref,
        _merge_weights(problem.base_params),
        problem.static_key,
    )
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
    final = m["search_best"] if m["final"] == "search_best" else m["refined"][0]
    assert final["train"]["objective"] <= m["search_best"]["train"]["objective"] + 1e-12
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
