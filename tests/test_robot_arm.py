"""The robot-arm study end to end: CLI on a short config, Monte-Carlo summary, findings."""

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from experiments import cli
from experiments.config import validate_config
from experiments.robot_arm import reference_signal, run_study

ROOT = Path(__file__).resolve().parents[1]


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


@pytest.mark.slow
def test_cli_run_sharded_over_four_cpu_devices_equals_unsharded(tmp_path):
    """``npgmv run --shard --devices 4`` (5 Monte-Carlo samples: padded to 8 over 4 forced CPU
    devices) gives the same per-controller summary as the unsharded run (abs 1e-10), and records
    the devices used. Both runs are subprocesses (the device count is fixed when JAX starts)."""
    import os
    import subprocess
    import sys

    _, d = _short_config(tmp_path, samples=5, duration=0.4, drop=("npgmv_constrained",))
    d["plant"]["uncertainty"] = {"m1": {"kind": "uniform_frac", "frac": 0.2}}
    d["scenario"]["mc_chunk"] = 8
    d["output"]["figures"] = False
    d["output"]["trajectories"] = False
    path = tmp_path / "mc.yaml"
    path.write_text(yaml.safe_dump(d))
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    runs = {}
    for name, extra in (("plain", []), ("sharded", ["--shard", "--devices", "4"])):
        out = tmp_path / name
        cmd = [sys.executable, "-m", "experiments.cli", "run", str(path), "--out", str(out)]
        r = subprocess.run(
            cmd + extra, env=env, capture_output=True, text=True, timeout=600, cwd=ROOT
        )
        assert r.returncode == 0, r.stderr[-2000:]
        runs[name] = json.loads((out / "metrics.json").read_text())
    assert runs["sharded"]["execution"]["devices"] == 4
    assert runs["plain"]["execution"]["devices"] == 1
    for key in ("pd", "npgmv", "pd_rate_limited"):
        a, b = runs["plain"]["controllers"][key], runs["sharded"]["controllers"][key]
        assert a["n_samples"] == b["n_samples"] == 5
        for field in ("rms_error", "std_torque", "diverged_fraction"):
            np.testing.assert_allclose(b[field], a[field], rtol=0, atol=1e-10, err_msg=field)


def test_execution_config_errors_name_the_field(tmp_path):
    """Bad ``execution`` values are config errors naming the field; asking for another device
    count once JAX runs is refused with the remedy."""
    from experiments.config import ConfigError
    from experiments.execution import start

    _, d = _short_config(tmp_path)
    d["execution"] = {"distributed": {"coordinator": "nohost", "num_processes": 2, "process_id": 2}}
    with pytest.raises(ConfigError) as e:
        validate_config(d, "run")
    msg = str(e.value)
    assert "execution.distributed.process_id" in msg and "execution.distributed.coordinator" in msg
    d["execution"] = {"host_devices": 0}
    with pytest.raises(ConfigError, match="execution.host_devices"):
        validate_config(d, "run")
    d["execution"] = {"host_devices": 3}
    import jax

    jax.device_count()  # JAX is running in this process (1 CPU device)
    with pytest.raises(ConfigError, match="execution.host_devices: expected JAX not started"):
        start(validate_config(d, "run").execution)
