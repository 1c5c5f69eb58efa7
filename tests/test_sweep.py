"""``npgmv sweep`` (experiments.sweep) on a tiny arm problem (20-step rollouts, 2 samples).

Checks: a horizon x lambda grid splits into one group per horizon (shapes change), each compiled
once, the lambdas batched; a point's objective equals a direct simulation of that point's config
(1e-10); invalid combinations are config errors naming the point; a resumed sweep recomputes
nothing; ``npgmv sweep`` end to end.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import yaml

import experiments.sweep as sweep_mod
from experiments.build import build_study, closed_loop, sim_params_for
from experiments.cli import main
from experiments.config import ConfigError, apply_overrides, validate_config
from experiments.sweep import grid_points, run_sweep
from experiments.tune import draw_samples, objective_spec, rollout_cost
from tuning.objectives import robust_objective

ROOT = Path(__file__).resolve().parents[1]


def tiny_data() -> dict:
    data = yaml.safe_load((ROOT / "configs" / "sweep_robot_arm.yaml").read_text())
    data["precision"] = "float64"  # run_tune / run_sweep set jax_enable_x64 from it
    data["name"] = "tiny_sweep"
    scn = data["scenario"]
    scn.update(duration=0.2, substeps=1, samples=2)
    scn["reference"]["waypoints"] = [[[0.0, 0.0], [0.05, 20.0]], [[0.0, 0.0], [0.1, -20.0]]]
    c = data["controllers"]["npgmv"]
    c.update(scheduling="frozen", discretisation="euler")
    del data["controllers"]["npgmv_constrained"]
    scn["actuator"]["apply_to"] = ["npgmv"]
    data["grid"] = {
        "controllers.npgmv.horizon": [1, 2],
        "controllers.npgmv.weights.lambda": [0.1, 1.0],
    }
    data["output"].update(dpi=50)
    return data


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    config = validate_config(tiny_data(), "sweep")
    return config, out, run_sweep(config, out, progress=False)


def test_groups_by_shape_and_compiles_once_per_group(swept):
    config, out, m = swept
    assert m["n_points"] == 4 and m["n_groups"] == 2
    for g in m["groups"]:
        # one group per horizon, its two lambdas batched in one rollout, traced once
        assert g["n_points"] == 2 and g["n_unique"] == 2 and g["traces"] == 1
        assert set(g["fixed"]) == {"controllers.npgmv.horizon"}
    assert {g["fixed"]["controllers.npgmv.horizon"] for g in m["groups"]} == {1, 2}
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 and "objective" in rows[0]
    assert all(np.isfinite(p["objective"]) for p in m["points"])


def test_point_equals_direct_simulation(swept):
    config, out, m = swept
    i = 3  # horizon 2, lambda 1.0: the second point of its group (merged into its rollout)
    assert grid_points(config)[i] == {
        "controllers.npgmv.horizon": 2,
        "controllers.npgmv.weights.lambda": 1.0,
    }
    cfg = apply_overrides(config.base(), grid_points(config)[i])
    scn = cfg.scenario
    study = build_study(cfg, keys=["npgmv"])
    ctrl, params = study.controllers["npgmv"].ctrl, study.controllers["npgmv"].params
    loop = closed_loop(study.plant, ctrl, scn, study.steps, "metrics")
    sim = sim_params_for(study.plant, scn, study.theta_nom, True)
    ref = jnp.asarray(study.reference)
    smp = draw_samples(cfg, scn.samples)
    f = jax.jit(lambda th, k: loop.rollout(sim._replace(theta=th), params, ref, k).metrics)
    res = {"rms_error": [], "u_std": [], "max_rate": [], "diverged": []}
    for s in range(scn.samples):
        met = f(jax.tree_util.tree_map(lambda a, s=s: a[s], smp.theta), smp.noise_key[s])
        res["rms_error"].append(np.degrees(np.asarray(met.rms_error)))
        res["u_std"].append(np.asarray(met.u_std))
        res["max_rate"].append(np.asarray(met.max_rate))
        res["diverged"].append(bool(met.diverged))
    res = {k: np.asarray(v) for k, v in res.items()}
    kind, opts, penalty = objective_spec(config.objective)
    cost = rollout_cost(res, config.objective.terms)
    want = float(robust_objective(cost, res["diverged"], kind, penalty=penalty, **opts).value)
    got = next(p["objective"] for p in m["points"] if p["point"] == i)
    assert abs(got - want) <= 1e-10 * (1 + abs(want))


def test_invalid_combination_names_the_point(tmp_path):
    data = tiny_data()
    # three move weights fit horizon 2 (the base) but not horizon 1: each value alone is valid
    data["controllers"]["npgmv"]["horizon"] = 2
    data["grid"] = {
        "controllers.npgmv.horizon": [1, 2],
        "controllers.npgmv.weights.lambda": [[0.1, 0.2, 0.3]],
    }
    config = validate_config(data, "sweep")
    with pytest.raises(ConfigError, match=r"point 0 \(controllers.npgmv.horizon=1, .*lambda"):
        run_sweep(config, tmp_path / "never", progress=False)
    assert not (tmp_path / "never").exists()


def test_resume_recomputes_nothing(swept, monkeypatch):
    config, out, m = swept
    before = (out / "results.csv").read_text()

    def boom(*a, **k):
        raise AssertionError("a resumed finished sweep must not simulate")

    real = sweep_mod.make_evaluate
    monkeypatch.setattr(
        sweep_mod, "make_evaluate", lambda *a, **k: (lambda b, s: boom(), real(*a, **k)[1])
    )
    m2 = run_sweep(config, out, resume=True, progress=False)
    assert (out / "results.csv").read_text() == before
    assert [p["objective"] for p in m2["points"]] == [p["objective"] for p in m["points"]]


def test_cli_sweep_end_to_end(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(tiny_data(), sort_keys=False))
    out = tmp_path / "out"
    assert main(["sweep", str(cfg), "--out", str(out)]) == 0
    for name in ("results.csv", "metrics.json", "sweep.png", "pareto.png", "config.yaml"):
        assert (out / name).is_file(), name
    assert (out / "sweep_controllers.npgmv.weights.lambda.png").is_file()
    m = json.loads((out / "metrics.json").read_text())
    for key in ("n_points", "n_groups", "groups", "best", "points", "objective", "wall_time_s"):
        assert key in m, key
    assert m["best"]["npgmv"]["point"] in range(4)


def test_evaluate_names_existing_controllers():
    data = tiny_data()
    data["evaluate"] = ["npgmv", "nope"]
    with pytest.raises(ConfigError, match=r"evaluate\[1\]: expected one of the controllers"):
        validate_config(data, "sweep")


def test_qp_failures_are_counted_per_point_and_warned(tmp_path, capsys):
    """A point whose QP does not solve (amplitude limits, which take the interior-point method,
    with one iteration) has its failed steps in results.csv and a warning naming the
    controller; the same point with the default budget has none."""
    import csv

    data = tiny_data()
    raw = yaml.safe_load((ROOT / "configs" / "sweep_robot_arm.yaml").read_text())
    c = raw["controllers"]["npgmv_constrained"]
    c.update(scheduling="frozen", discretisation="euler", horizon=2, profile=None)
    c["limits"].update(u_min=[-30.0, -30.0], u_max=[30.0, 30.0])
    data["controllers"] = {"npgmv_constrained": c}
    data["scenario"]["actuator"]["apply_to"] = ["npgmv_constrained"]
    data["grid"] = {"controllers.npgmv_constrained.qp.iters": [1, 30]}
    data["evaluate"] = ["npgmv_constrained"]
    out = tmp_path / "out"
    run_sweep(validate_config(data, "sweep"), out, progress=False)
    rows = list(csv.DictReader(open(out / "results.csv")))
    fails = {int(r["controllers.npgmv_constrained.qp.iters"]): int(r["qp_failures"]) for r in rows}
    assert fails[1] > 0 and fails[30] == 0
    (warn,) = [ln for ln in capsys.readouterr().err.splitlines() if "warning:" in ln]
    assert "some steps of 1 of the 2 point runs (npgmv_constrained)" in warn
