"""``npgmv run`` end to end on the arm: CLI, Monte-Carlo summary and samples, resume, sharding,
the reference generators, and the earlier study's table (unchanged by the generic builder)."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import subprocess_env

from experiments import cli
from experiments.build import build_study
from experiments.config import plant_of, validate_config
from experiments.reference import reference_signal
from experiments.run import run_study

ROOT = Path(__file__).resolve().parents[1]


def _short_config(tmp_path, samples=1, duration=1.2, drop=(), horizon=None):
    """robot_arm_smooth.yaml, shortened; ``horizon``: the NPGMV controllers' N (no move
    blocking) for tests about the plumbing, where N = 40 would only cost compile time."""
    d = yaml.safe_load((ROOT / "configs" / "robot_arm_smooth.yaml").read_text())
    if horizon is not None:
        for c in d["controllers"].values():
            if c["type"] == "npgmv":
                c.update(horizon=horizon, profile=None)
    d["scenario"]["duration"] = duration
    d["scenario"]["samples"] = samples
    d["scenario"]["mc_chunk"] = 2
    d["scenario"]["reference"]["waypoints"] = [
        [[0.0, 0.0], [0.2, 20.0]],
        [[0.0, 0.0], [0.4, -15.0]],
    ]
    for k in drop:
        d["controllers"].pop(k)
        for f in ("apply_to", "limited_copies"):
            d["scenario"]["actuator"][f] = [x for x in d["scenario"]["actuator"][f] if x != k]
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
    assert set(m["controllers"]) == {"pd", "pd_limited", "npgmv", "npgmv_constrained"}
    for key in ("pd", "npgmv", "npgmv_constrained"):
        c = m["controllers"][key]
        assert len(c["rms_error"]) == 2 and len(c["std_control"]) == 2
        assert set(c["clipped_fraction"]) == {"tau1", "tau2"}
    assert set(m["findings"]) >= {"npgmv_beats_pd_q1", "constrained_cuts_torque_spread"}
    # the constrained row respects its torque rate limits at every sample; the unconstrained
    # one is clipped by the actuator, the PD (no limits) never is
    assert m["controllers"]["npgmv_constrained"]["max_rate"][0] <= 15.0 + 1e-6
    assert m["controllers"]["pd"]["clipped_fraction"]["tau1"] == 0.0
    rows = list(csv.DictReader(open(out / "table.csv")))
    assert {"rms_error_q1_deg", "std_tau1_Nm", "clipped_tau1"} <= set(rows[0])


@pytest.mark.slow
def test_monte_carlo_samples_are_saved_and_differ(tmp_path):
    """Every Monte-Carlo sample's drawn parameters are saved beside its metrics; the samples are
    really different plants (their RMS errors differ) and stay inside the uncertainty ranges."""
    _, d = _short_config(tmp_path, samples=3, drop=("npgmv_constrained",), horizon=5)
    d["plant"]["uncertainty"] = {
        "m1": {"kind": "uniform_frac", "frac": 0.2},
        "d1": {"kind": "uniform", "low": 0.0, "high": 2.0},
    }
    cfg = validate_config(d, "run")
    rep = run_study(cfg, tmp_path / "mc", progress=False)
    c = rep["controllers"]["npgmv"]
    assert c["n_samples"] == 3
    rows = list(csv.DictReader(open(tmp_path / "mc" / "samples.csv")))
    assert len(rows) == 3
    m1 = np.array([float(r["param_m1"]) for r in rows])
    d1 = np.array([float(r["param_d1"]) for r in rows])
    assert np.all((0.8 <= m1) & (m1 <= 1.2)) and np.all((0 <= d1) & (d1 <= 2)) and np.ptp(m1) > 0
    rms = np.array([float(r["npgmv_rms_q1"]) for r in rows])
    assert np.ptp(rms) > 1e-6  # different plants, different errors
    assert (tmp_path / "mc" / "boxplots.png").is_file()
    np.testing.assert_allclose(np.mean(rms), c["rms_error"][0], rtol=1e-12)


@pytest.mark.slow
def test_run_resumes_finished_chunks(tmp_path, monkeypatch):
    """A Monte-Carlo run resumes from its finished chunks (no rollout recomputed) and
    recomputes them when the config changed (fingerprints)."""
    import experiments.run as run_mod

    _, d = _short_config(
        tmp_path, samples=4, duration=0.5, drop=("npgmv_constrained", "pd"), horizon=5
    )
    d["plant"]["uncertainty"] = {"m1": {"kind": "uniform_frac", "frac": 0.2}}
    d["output"]["figures"] = False
    cfg = validate_config(d, "run")
    out = tmp_path / "r"
    first = run_study(cfg, out, progress=False)
    assert len(list((out / "chunks").glob("*.npz"))) == 2  # 4 samples, chunks of 2

    calls = {"n": 0}
    real = run_mod.sample_stats

    def counting(met, plant):
        calls["n"] += 1
        return real(met, plant)

    monkeypatch.setattr(run_mod, "sample_stats", counting)
    again = run_study(cfg, out, progress=False, resume=True)
    assert calls["n"] == 1  # only the nominal run; both chunks read back
    np.testing.assert_array_equal(
        again["controllers"]["npgmv"]["rms_error"], first["controllers"]["npgmv"]["rms_error"]
    )
    changed = validate_config({**d, "seed": 1}, "run")
    run_study(changed, out, progress=False, resume=True)
    assert calls["n"] == 1 + 1 + 2  # nominal + both chunks recomputed


@pytest.mark.slow
def test_the_earlier_arm_study_table_is_unchanged():
    """The generic builder reproduces the arm study of the previous round to the digits the
    README printed (robot_arm_smooth.yaml, nominal arm, seed 0). The constrained row since the
    box QP is solved by the active-set method (docs/algorithm.md §7): its first moves are 1.4e-3
    N m from a 40-digit solve in the median where the interior-point method at the study's
    tolerance 1e-8 left them 0.93 N m off (up to 4.2 N m; 40 recorded problems, cond(M'M) ~
    4e13), which the loop integrates (was 0.64, 0.66, 22.55, 9.63)."""
    cfg = validate_config(
        yaml.safe_load((ROOT / "configs" / "robot_arm_smooth.yaml").read_text()), "run"
    )
    rep = run_study(cfg, None, progress=False)
    table = {
        "pd": (6.80, 7.24, 50.31, 54.13),
        "npgmv": (0.64, 0.66, 27.80, 11.21),
        "npgmv_constrained": (0.63, 0.66, 22.78, 9.72),
    }
    for key, want in table.items():
        c = rep["controllers"][key]
        got = (*c["rms_error"], *c["std_control"])
        np.testing.assert_allclose(got, want, rtol=0, atol=0.005 + 1e-9, err_msg=key)
    assert rep["controllers"]["pd_limited"]["diverged_fraction"] == 1.0


def test_reference_signal_steps_and_smoothing(tmp_path):
    _, d = _short_config(tmp_path)
    d["scenario"]["reference"]["smoothing"] = 0.0
    cfg = validate_config(d, "run")
    ref = reference_signal(cfg.scenario, plant_of(cfg), 100)
    np.testing.assert_allclose(ref[19], [0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(ref[20], [np.radians(20.0), 0.0], atol=1e-15)
    np.testing.assert_allclose(ref[40], np.radians([20.0, -15.0]), atol=1e-15)


def test_point_to_point_and_periodic_references(tmp_path):
    """Minimum-jerk moves reach their targets exactly after ``move_time`` with zero velocity,
    start from the value reached so far, and the periodic reference starts at its offset."""
    _, d = _short_config(tmp_path, duration=3.0)
    d["scenario"]["reference"] = {
        "kind": "point_to_point",
        "points": [[[0.0, 0.0], [0.5, 40.0], [1.0, -20.0]], [[0.0, 10.0], [2.0, 30.0]]],
        "move_time": 0.8,
    }
    cfg = validate_config(d, "run")
    ref = np.degrees(reference_signal(cfg.scenario, plant_of(cfg), 301))
    t = np.arange(301) * 0.01
    # joint 2: at rest at 10 until 2 s, then at 30 from 2.8 s; midway exactly 20 (symmetry)
    np.testing.assert_allclose(ref[t < 2.0 - 1e-9, 1], 10.0, atol=1e-12)
    np.testing.assert_allclose(ref[280:, 1], 30.0, atol=1e-9)
    np.testing.assert_allclose(ref[240, 1], 20.0, atol=1e-9)
    v = np.diff(ref[:, 1]) / 0.01
    # arrives at rest: the last step's velocity is O(Ts^2) small (the peak is 1.875 * 20 / 0.8)
    assert abs(v[279]) < 0.2 and np.max(np.abs(v)) < 1.875 * 20 / 0.8 + 1e-6
    # joint 1: the move at 1.0 s starts from where the first move is at 1.0 s (not from 40)
    q_at_1 = ref[100, 0]
    assert 0.0 < q_at_1 < 40.0
    np.testing.assert_allclose(ref[180:, 0], -20.0, atol=1e-9)
    d["scenario"]["reference"] = {
        "kind": "periodic",
        "amplitude": [30.0, 10.0],
        "period": [2.0, 1.0],
        "offset": [5.0, 0.0],
        "ramp": 1.0,
    }
    cfg = validate_config(d, "run")
    ref = np.degrees(reference_signal(cfg.scenario, plant_of(cfg), 301))
    np.testing.assert_allclose(ref[0], [5.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(ref[150, 0], 5.0 + 30.0 * np.sin(2 * np.pi * 1.5 / 2.0), atol=1e-9)


def test_study_builds_every_controller_with_derived_choices(tmp_path):
    _, d = _short_config(tmp_path)
    study = build_study(validate_config(d, "run"))
    assert set(study.controllers) == {"pd", "npgmv", "npgmv_constrained"}
    info = study.controllers["npgmv"].info
    assert info == {"delay_used": 1, "relative_degree": 0, "discretisation": "zoh"}
    assert study.reference.shape == (120 + study.preview + 1, 2)


@pytest.mark.slow
def test_cli_run_sharded_over_four_cpu_devices_equals_unsharded(tmp_path):
    """``npgmv run --shard --devices 4`` (5 Monte-Carlo samples: padded to 8 over 4 forced CPU
    devices) gives the same per-controller summary as the unsharded run (abs 1e-10), and records
    the devices used. Both runs are subprocesses (the device count is fixed when JAX starts)."""
    import subprocess
    import sys

    _, d = _short_config(tmp_path, samples=5, duration=0.4, drop=("npgmv_constrained",), horizon=5)
    d["plant"]["uncertainty"] = {"m1": {"kind": "uniform_frac", "frac": 0.2}}
    d["scenario"]["mc_chunk"] = 8
    d["output"]["figures"] = False
    d["output"]["trajectories"] = False
    path = tmp_path / "mc.yaml"
    path.write_text(yaml.safe_dump(d))
    env = subprocess_env()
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
    for key in ("pd", "npgmv", "pd_limited"):
        a, b = runs["plain"]["controllers"][key], runs["sharded"]["controllers"][key]
        assert a["n_samples"] == b["n_samples"] == 5
        for field in ("rms_error", "std_control", "diverged_fraction"):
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


def test_precision_is_chosen_at_the_entry_point(tmp_path):
    """A study never flips JAX's precision: asking for float32 while JAX runs float64 (as the
    test suite does) is refused with the remedy."""
    _, d = _short_config(tmp_path)
    d["precision"] = "float32"
    with pytest.raises(ValueError, match="precision: the config asks for float32 but JAX runs"):
        run_study(validate_config(d, "run"), None, progress=False)


def test_qp_failures_are_reported_not_silent(tmp_path, capsys):
    """A controller whose QP does not solve (amplitude limits, which take the interior-point
    method, with one iteration) gets a warning naming it and the count, on stderr, in
    metrics.json and in table.md; a run whose QPs all solve has none."""
    from experiments.report import print_summary

    _, d = _short_config(tmp_path, duration=0.6, horizon=5, drop=("pd", "npgmv"))
    ok = run_study(validate_config(d, "run"), tmp_path / "ok", progress=False)
    assert ok["controllers"]["npgmv_constrained"]["qp_failures"] == 0
    assert "warnings" not in ok
    c = d["controllers"]["npgmv_constrained"]
    c["limits"].update(u_min=[-40.0, -40.0], u_max=[40.0, 40.0])
    c["qp"] = {"iters": 1, "tol": 1e-8}
    rep = run_study(validate_config(d, "run"), tmp_path / "bad", progress=False)
    n = rep["controllers"]["npgmv_constrained"]["qp_failures"]
    assert n > 0
    (w,) = rep["warnings"]
    assert w.startswith(f"npgmv_constrained: the QP did not report success at {n:,} of the 60 ")
    assert "float32" not in w  # the hint is for float32 runs only
    assert json.loads((tmp_path / "bad" / "metrics.json").read_text())["warnings"] == [w]
    assert f"**Warning.** {w}." in (tmp_path / "bad" / "table.md").read_text()
    capsys.readouterr()
    print_summary(rep, tmp_path / "bad")
    assert f"npgmv: warning: {w}" in capsys.readouterr().err
