"""The quadruple-tank study on a short scenario: variants (P-, P+) keyed ``ctrl@variant``, the
plant analysis (transmission zeros) per operating point, the N = 0 stable-inverse condition in
the stability facts, and the findings it predicts; and the shipped sweep's arm blocks in sync."""

from pathlib import Path

import numpy as np
import pytest
import yaml

from experiments.config import validate_config, variant_configs
from experiments.run import run_study

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tank_report():
    d = yaml.safe_load((ROOT / "configs" / "quadruple_tank.yaml").read_text())
    keep = ("pi", "mv_n0", "npgmv_n0")
    d["controllers"] = {k: v for k, v in d["controllers"].items() if k in keep}
    d["scenario"]["actuator"]["apply_to"] = list(keep)
    d["scenario"]["duration"] = 600.0
    d["scenario"]["reference"]["waypoints"] = [[[0.0, 0.0], [50.0, 1.0]], [[0.0, 0.0]]]
    d["output"] = {"figures": False, "trajectories": False}  # stability: n0 (the default)
    return run_study(validate_config(d), None, progress=False)


@pytest.mark.slow
def test_variants_keyed_and_analysed(tank_report):
    rep = tank_report
    assert set(rep["controllers"]) == {
        f"{c}@{v}" for c in ("pi", "mv_n0", "npgmv_n0") for v in ("P-", "P+")
    }
    pa = rep["plant_analysis"]
    assert pa["P-"]["minimum_phase_continuous"] and not pa["P+"]["minimum_phase_continuous"]
    zd = max(z if isinstance(z, float) else z[0] for z in pa["P+"]["zeros_discrete"])
    np.testing.assert_allclose(zd, np.exp(0.012759 * 5.0), rtol=1e-3)  # the NMP zero, sampled


@pytest.mark.slow
def test_n0_stability_condition_predicts_the_runs(tank_report):
    rep = tank_report
    st = rep["stability"]
    mv, w = st["mv_n0@P+"]["inverse_condition"], st["npgmv_n0@P+"]["inverse_condition"]
    assert not mv["stable"] and mv["radius"] > 1.05  # the sampled NMP zero is a closed-loop root
    assert w["stable"] and w["radius"] < 1.0
    # (that these roots are the frozen loop's own, linearised at rest: tests/test_stability.py)
    f = rep["findings"]
    assert f["n0_stability_condition_predicts"]["held"]
    assert f["weighted_n0_stable_at_p_plus"]["held"]
    assert rep["controllers"]["mv_n0@P+"]["diverged_fraction"] == 1.0
    assert rep["controllers"]["npgmv_n0@P+"]["diverged_fraction"] == 0.0
    assert "pi_loses_performance_at_p_plus" in f


def test_variant_overrides_are_validated():
    d = yaml.safe_load((ROOT / "configs" / "quadruple_tank.yaml").read_text())
    cfgs = variant_configs(validate_config(d))
    assert set(cfgs) == {"P-", "P+"}
    assert cfgs["P+"].plant.params["operating_point"] == "P+"
    assert cfgs["P+"].controllers["pi"].kp == (0.75, -0.06)
    d["variants"]["P+"]["controllers.pi.kq"] = 1.0
    from experiments.config import ConfigError

    with pytest.raises(ConfigError, match=r"variants\['P\+'\]: controllers\.pi\.kq: unknown key"):
        validate_config(d)


def test_pd_sweep_uses_the_arm_study_blocks():
    """configs/sweep_pd_robot_arm.yaml tunes the PD of configs/robot_arm.yaml on the same
    scenario, plant and controllers (only the sample count differs), and the study's PD is the
    sweep's grid point it found best (recorded in the study config)."""
    arm = yaml.safe_load((ROOT / "configs" / "robot_arm.yaml").read_text())
    sw = yaml.safe_load((ROOT / "configs" / "sweep_pd_robot_arm.yaml").read_text())
    for block in ("plant", "controllers"):
        assert sw[block] == arm[block], block
    a, b = dict(arm["scenario"]), dict(sw["scenario"])
    assert a.pop("samples") == 1 and b.pop("samples") == 16 and a == b
    pd = arm["controllers"]["pd"]
    assert (
        pd["kp"] in sw["grid"]["controllers.pd.kp"] and pd["kd"] in sw["grid"]["controllers.pd.kd"]
    )
