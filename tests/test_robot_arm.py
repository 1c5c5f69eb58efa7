"""The robot-arm study end to end: CLI on a short config, Monte-Carlo summary, findings."""

import json

import numpy as np
import pytest
import yaml

from experiments import cli
from experiments.config import validate_config
from experiments.robot_arm import reference_signal, run_study


def _short_config(tmp_path, samples=1, duration=1.2, drop=()):
    d = yaml.safe_load(open("configs/robot_arm.yaml"))
    d["scenario"]["duration"] = duration
    d["scenario"]["samples"] = samples
    d["scenario"]["mc_chunk"] = 2
    d["scenario"]["reference"]["waypoints"] = [
        [[0.0, 0.0], [0.2, 20.0]],
        [[0.0, 0.0], [0.4, -15.0]],
    ]
    for k in drop:
        d["controllers"].pop(k)
    path = tmp_path / "short.yaml"
    path.write_text(yaml.safe_dump(d))
    return path, d


@pytest.mark.slow
def test_cli_run_end_to_end(tmp_path):
    path, _ = _short_config(tmp_path)
    out = tmp_path / "run"
    rc = cli.main(["run", str(path), "--out", str(out)])
    assert rc in (0, None)
    for f in ("config.yaml", "metrics.json", "table.csv", "table.md", "tracking.png", "zoom.png"):
        assert (out / f).is_file() and (out / f).stat().st_size > 0, f
    m = json.loads((out / "metrics.json").read_text())
    for key in ("pd", "npgmv", "npgmv_constrained"):
        c = m["controllers"][key]
        assert len(c["rms_error"]) == 2 and len(c["std_torque"]) == 2
        assert 0.0 <= c["diverged_fraction"] <= 1.0
    assert set(m["findings"]) >= {"npgmv_beats_pd_q1", "constrained_cuts_torque_spread"}
    # the constrained row respects its torque rate limits at every sample
    lim = 15.0
    assert m["controllers"]["npgmv_constrained"]["max_rate"][0] <= lim + 1e-6


@pytest.mark.slow
def test_monte_carlo_summary(tmp_path):
    _, d = _short_config(tmp_path, samples=3, drop=("npgmv_constrained",))
    d["plant"]["uncertainty"] = {
        "m1": {"kind": "uniform_frac", "frac": 0.2},
        "d1": {"kind": "uniform", "low": 0.0, "high": 2.0},
    }
    d["output"]["figures"] = True
    cfg = validate_config(d, "run")
    rep = run_study(cfg, tmp_path / "mc", progress=False)
    c = rep["controllers"]["npgmv"]
    assert c["n_samples"] == 3
    pct = c["rms_error_percentiles"]["joint1"]
    assert pct["p5"] <= pct["p50"] <= pct["p95"]
    assert (tmp_path / "mc" / "boxplots.png").is_file()


def test_reference_signal_steps_and_smoothing(tmp_path):
    _, d = _short_config(tmp_path)
    d["scenario"]["reference"]["smoothing"] = 0.0
    cfg = validate_config(d, "run")
    ref = reference_signal(cfg.scenario, 100)
    np.testing.assert_allclose(ref[19], [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(ref[20], [np.radians(20.0), 0.0], atol=1e-15)
    np.testing.assert_allclose(ref[40], np.radians([20.0, -15.0]), atol=1e-15)
