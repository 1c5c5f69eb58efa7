"""The user-facing layer: config schema and its messages, overrides, CLI, atomic writers, plots."""

import copy
import datetime as dt
import json
import math
import os
import re
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from experiments import cli, io, plots
from experiments.config import (
    ConfigError,
    NPGMVConfig,
    PIDWeight,
    RunConfig,
    SweepConfig,
    TFWeight,
    TuneConfig,
    apply_overrides,
    broadcast,
    format_path,
    load_config,
    load_yaml,
    parse_path,
    resolve,
    validate_config,
)

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
SHIPPED = sorted(p.name for p in CONFIGS.glob("*.yaml"))


@pytest.fixture
def base() -> dict:
    """The default study as plain data (fresh copy per test)."""
    data = yaml.safe_load((CONFIGS / "robot_arm_smooth.yaml").read_text())
    # the tests below were written for a horizon of 10 with a move every sample
    for key in ("npgmv", "npgmv_constrained"):
        data["controllers"][key]["horizon"] = 10
        data["controllers"][key]["profile"] = None
    return data


def bad(data, message, kind="run") -> ConfigError:
    """Validation of ``data`` fails with exactly ``message`` among its problems."""
    with pytest.raises(ConfigError, match=re.escape(message)) as info:
        validate_config(data, kind)
    text = str(info.value)
    assert (
        "Traceback" not in text and "pydantic" not in text.lower() and "errors.pydantic" not in text
    )
    return info.value


# --- shipped configs -----------------------------------------------------------------------


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_configs_load_and_round_trip(name):
    config = load_config(CONFIGS / name, kind="auto")
    assert config.kind == yaml.safe_load((CONFIGS / name).read_text()).get("kind", "run")
    # resolve -> validate gives the same (frozen) config back, and plain YAML-able data
    data = resolve(config)
    assert validate_config(data, config.kind) == config
    assert validate_config(yaml.safe_load(yaml.safe_dump(data)), config.kind) == config


def test_the_arm_study_config():
    config = load_config(CONFIGS / "robot_arm_smooth.yaml")
    assert isinstance(config, RunConfig)
    assert set(config.controllers) == {"pd", "npgmv", "npgmv_constrained"}
    npgmv, constrained = config.controllers["npgmv"], config.controllers["npgmv_constrained"]
    assert isinstance(npgmv, NPGMVConfig) and not npgmv.limits.active
    assert constrained.limits.active and broadcast(constrained.limits.du_max, 2) == (15.0, 15.0)
    assert (npgmv.horizon, npgmv.delay, npgmv.beta) == (40, 1, 1)


def test_mc_config_has_uncertainty():
    config = load_config(CONFIGS / "robot_arm_mc.yaml")
    assert config.scenario.samples == 256
    unc = config.plant.uncertainty
    assert {k: unc[k]["frac"] for k in ("m1", "me", "I1", "Ie")} == dict.fromkeys(
        ("m1", "me", "I1", "Ie"), 0.2
    )
    assert (unc["d1"]["low"], unc["d1"]["high"]) == (0.0, 2.0)


def test_defaults_are_filled_and_config_is_frozen(base):
    minimal = {"plant": {"kind": "two_link_arm"}, "controllers": {"c": {"type": "npgmv"}}}
    config = validate_config(minimal)
    data = resolve(config)
    assert data["scenario"]["Ts"] == 0.01 and data["controllers"]["c"]["horizon"] == 10
    assert data["controllers"]["c"]["limits"]["du_max"] == [math.inf]
    assert data["plant"]["params"] == base["plant"]["params"]  # Slotine & Li's data by default
    assert isinstance(config.controllers["c"].weights.error, TFWeight)
    with pytest.raises(ValidationError):
        config.seed = 3
    assert broadcast(2.0, 2) == (2.0, 2.0) and broadcast((1.0,), 2) == (1.0, 1.0)


# --- one message per problem ---------------------------------------------------------------


def test_unknown_key(base):
    base["controllers"]["npgmv"]["foo"] = 1
    bad(base, "controllers.npgmv.foo: unknown key")
    base["controllers"]["npgmv"].pop("foo")
    base["controllers"]["npgmv"]["horizn"] = 3
    bad(base, "controllers.npgmv.horizn: unknown key (did you mean 'horizon'?)")


def test_wrong_type(base):
    base["scenario"]["Ts"] = "abc"
    bad(base, "scenario.Ts: expected float > 0, got 'abc'")
    base["scenario"]["Ts"] = 0.01
    base["output"]["figures"] = "yes"
    bad(base, "output.figures: expected true or false, got 'yes'")


def test_out_of_range(base):
    base["controllers"]["npgmv"]["horizon"] = -3
    bad(base, "controllers.npgmv.horizon: expected int >= 0, got -3")
    base["controllers"]["npgmv"]["horizon"] = 10
    base["controllers"]["npgmv"]["beta"] = 2
    bad(base, "controllers.npgmv.beta: expected 0 or 1, got 2")
    base["controllers"]["npgmv"]["beta"] = 1
    base["scenario"]["disturbance"]["pole"] = 1.0
    bad(base, "scenario.disturbance.pole: expected float in [0, 1), got 1.0")


def test_missing_field(base):
    base["plant"] = {"kind": "python"}
    bad(base, "plant.factory: field required for kind: python")
    base["plant"] = {"kind": "two_link_arm", "params": {"m1": -1.0}}
    bad(base, "plant.params.m1: expected float > 0, got -1.0")
    del base["controllers"]["pd"]["type"]
    bad(base, "controllers.pd.type: field required")


def test_discriminated_paths_name_the_user_fields(base):
    npgmv = base["controllers"]["npgmv"]
    npgmv["weights"]["error"] = [{"kp": 1.0}, {"num": [1.0, "x"]}]
    npgmv["scheduling"] = {"iterate": 0}
    base["controllers"]["lqr"] = {"type": "lqr"}
    err = bad(base, "controllers.npgmv.weights.error[1].num[1]: expected finite float, got 'x'")
    lines = str(err)
    assert "controllers.npgmv.scheduling.iterate: expected int >= 1, got 0" in lines
    assert "controllers.lqr.type: expected one of 'pid', 'pd', 'npgmv', got 'lqr'" in lines
    npgmv["weights"]["error"] = [{"kp": 1.0}, {"num": [1.0, -0.5], "den": [1.0, -1.0]}]
    npgmv["scheduling"] = {"iterate": 2}
    del base["controllers"]["lqr"]
    config = validate_config(base)
    error = config.controllers["npgmv"].weights.error
    assert isinstance(error[0], PIDWeight) and isinstance(error[1], TFWeight)


def test_all_problems_reported_together_with_lines(tmp_path, base):
    base["scenario"]["Ts"] = "abc"
    base["controllers"]["npgmv"]["horizon"] = -3
    base["controllers"]["npgmv"]["foo"] = 1
    base["plant"]["params"]["m1"] = -1.0
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(base, sort_keys=False))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    err = info.value
    assert len(err.problems) == 4
    lines = str(err).splitlines()
    assert len(lines) == 4 and all(line.startswith(f"{path}:") for line in lines)
    text = path.read_text().splitlines()
    for p in err.problems:  # each line number points at the offending (or enclosing) key
        key = p.loc[-1]
        assert text[p.line - 1].lstrip().startswith(f"{key}:"), (p, text[p.line - 1])


def test_bad_profile_coverage(base):
    base["controllers"]["npgmv"]["profile"] = [[1, 3], [2, 2]]
    bad(base, "controllers.npgmv.profile: covers 7 samples, expected N + 1 = 11")
    base["controllers"]["npgmv"]["profile"] = [[1, 0]]
    bad(base, "controllers.npgmv.profile[0].repetitions: expected int >= 1, got 0")
    base["controllers"]["npgmv"]["profile"] = [[1, 3], [2, 2], [4, 1]]
    base["controllers"]["npgmv"]["weights"]["lambda"] = [0.1] * 5
    bad(
        base,
        "controllers.npgmv.weights.lambda: expected a scalar or 6 values (one per move, nv), got 5",
    )
    base["controllers"]["npgmv"]["weights"]["lambda"] = [0.1] * 6
    assert validate_config(base).controllers["npgmv"].n_moves == 6


def test_lower_limit_above_upper(base):
    limits = base["controllers"]["npgmv_constrained"]["limits"]
    limits["du_min"] = [50.0, -30.0]
    bad(base, "controllers.npgmv_constrained.limits.du_min[0]: expected <= du_max (15), got 50.0")
    limits["du_min"] = -30.0
    limits["u_min"], limits["u_max"] = 10.0, 5.0
    bad(base, "controllers.npgmv_constrained.limits.u_min: expected <= u_max (5), got 10.0")
    limits["u_min"], limits["u_max"] = None, ".inf"
    lim = validate_config(base).controllers["npgmv_constrained"].limits
    assert lim.u_min == (-math.inf,) and lim.u_max == (math.inf,)


def test_per_joint_lengths_and_cross_field_checks(base):
    base["controllers"]["pd"]["kp"] = [1.0, 2.0, 3.0]
    bad(base, "controllers.pd.kp: expected a scalar or 2 values (one per input: tau1, tau2), got 3")
    base["controllers"]["pd"]["kp"] = 200.0
    base["scenario"]["reference"]["waypoints"][1][3] = [60.0, 0.0]
    bad(base, "scenario.reference.waypoints[1][3][0]: expected time <= duration (8 s), got 60.0")
    base["scenario"]["reference"]["waypoints"][1][3] = [0.2, 0.0]
    bad(
        base,
        "scenario.reference.waypoints[1][3][0]: expected time >= 3.5 (times must not decrease)",
    )
    base["scenario"]["reference"]["waypoints"][1][3] = [6.0, 0.0]
    base["controllers"]["npgmv"]["weights"]["control"]["dynamic"] = {
        "num": [0.5],
        "den": [1.0, -0.5],
    }
    bad(
        base,
        "controllers.npgmv.weights.control.dynamic.num[0]: expected 0 (F1 must contain at least",
    )


def test_uncertainty_specs(base):
    base["plant"]["uncertainty"] = {"zz": {"kind": "uniform", "low": 0.0, "high": 1.0}}
    bad(base, "plant.uncertainty.zz: invalid key: expected a numeric parameter of two_link_arm: m1")
    base["plant"]["uncertainty"] = {"me": {"kind": "unif"}}
    bad(base, "plant.uncertainty.me.kind: expected one of ['uniform_frac', 'uniform'")
    base["plant"]["uncertainty"] = {"I1": {"kind": "uniform", "low": -1.0, "high": 1.0}}
    bad(base, "plant.uncertainty.I1.low: expected a value > 0 (I1's support), got -1")
    base["plant"]["uncertainty"] = {"d1": {"kind": "uniform_frac", "frac": 0.2}}
    bad(base, "plant.uncertainty.d1: uniform_frac of a zero nominal value has no effect")
    base["plant"]["uncertainty"] = {"m1": {"kind": "uniform", "low": 2.0, "high": 1.0}}
    bad(base, "plant.uncertainty.m1.high: expected high > low, got low=2.0, high=1.0")
    # the issue-12 reproducers: refused at check time now, with the sampler's own rules
    base["plant"]["uncertainty"] = {"d1": {"kind": "uniform", "low": 1.0, "high": 1.0}}
    bad(
        base,
        "plant.uncertainty.d1.high: expected high > low, got low=1.0, high=1.0 (use kind: fixed",
    )
    base["plant"]["uncertainty"] = {"me": {"kind": "normal", "std": 5.0}}
    bad(base, "plant.uncertainty.me.kind: a normal distribution can leave me's support (> 0)")
    base["plant"]["uncertainty"] = {"me": {"kind": "choice", "values": [1.5, 2.0], "probs": [1, 1]}}
    assert validate_config(base).plant.uncertainty["me"]["probs"] == [1, 1]  # normalised when drawn


def test_kind_mismatch_and_top_level(base):
    bad(base, "kind: expected 'tune', got 'run' (a run config: use `npgmv run`)", kind="tune")
    # another command's config gives that one problem, not the other schema's "unknown key"s
    tune = yaml.safe_load((ROOT / "configs" / "tune_robot_arm.yaml").read_text())
    err = bad(tune, "kind: expected 'sweep', got 'tune' (a tune config: use `npgmv tune`)", "sweep")
    assert [p.path for p in err.problems] == ["kind"]
    with pytest.raises(ConfigError, match="expected a mapping of settings at the top level"):
        validate_config([1, 2])


def test_tune_config(base):
    base.update(kind="tune", tune="npgmv")
    # PID-gain axes need a PID error weighting on the tuned controller
    base["controllers"]["npgmv"]["weights"]["error"] = {"kp": 100.0, "ki": 0.0, "kd": 0.0}
    base["search"] = {
        "candidates": {
            "kind": "random",
            "n": 32,
            "axes": {"kp": {"low": 10.0, "high": 400.0, "log": True}},
        },
        "objective": {"kind": "cvar", "alpha": 0.2},
        "n_train": 16,
        "n_heldout": 8,
    }
    config = validate_config(base, "tune")
    assert isinstance(config, TuneConfig) and config.search.candidates.n == 32
    base["tune"] = "pd"
    bad(base, "tune: expected an npgmv controller, got 'pd' of type 'pd'", kind="tune")
    base["tune"] = "npgmv"
    base["search"]["objective"]["alpha"] = 0.0
    bad(base, "search.objective.alpha: expected float in (0, 1], got 0.0", kind="tune")


def test_sweep_paths_are_validated(base):
    base["kind"] = "sweep"
    base["grid"] = {"controllers.npgmv.horizon": [5, 20], "scenario.samples": [1, 4]}
    config = validate_config(base, "sweep")
    assert isinstance(config, SweepConfig) and config.base().controllers["npgmv"].horizon == 10
    base["grid"] = {"controllers.npgmv.horizonn": [5, 20]}
    bad(
        base,
        "grid['controllers.npgmv.horizonn']: controllers.npgmv.horizonn: unknown key",
        kind="sweep",
    )
    base["grid"] = {"controllers.npgmv.horizon": [5, -1]}
    bad(
        base,
        "grid['controllers.npgmv.horizon'][1]: "
        "controllers.npgmv.horizon: expected int >= 0, got -1",
        kind="sweep",
    )
    base["grid"] = {"grid.x": [1]}
    bad(base, "grid['grid.x']: expected a path into the study", kind="sweep")
    base["grid"] = {"a..b": [1]}
    bad(base, "grid['a..b']: expected a dotted field path", kind="sweep")


def test_yaml_problems_have_lines(tmp_path):
    with pytest.raises(ConfigError, match=r"x\.yaml:3: invalid YAML"):
        load_yaml("a: 1\nb: [1, 2\nc: 3\n", "x.yaml")
    with pytest.raises(ConfigError, match=r"x\.yaml:2: a: duplicate key \(first on line 1\)"):
        load_yaml("a: 1\na: 2\n", "x.yaml")
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.yaml")
    data, positions = load_yaml("x:\n  Ts: 1e-3\n  l: [.inf, -.inf]\n")
    assert data == {"x": {"Ts": 1e-3, "l": [math.inf, -math.inf]}} and positions[("x", "Ts")] == 2


# --- overrides -----------------------------------------------------------------------------


def test_overrides_return_a_new_validated_config():
    config = load_config(CONFIGS / "robot_arm.yaml")
    new = apply_overrides(
        config,
        {
            "controllers.npgmv.horizon": 20,
            "controllers.npgmv.profile": None,
            "controllers.pd.kp[1]": 25.0,
            "seed": 7,
        },
    )
    assert new.controllers["npgmv"].horizon == 20 and new.controllers["pd"].kp == (100.0, 25.0)
    assert new.seed == 7 and config.controllers["npgmv"].horizon == 40 and config.seed == 0
    with pytest.raises(
        ConfigError, match=re.escape("controllers.npgmv.horizon: expected int >= 0, got -2")
    ):
        apply_overrides(config, {"controllers.npgmv.horizon": -2})
    with pytest.raises(ConfigError, match=re.escape("controllers.npgmv.foo: unknown key")):
        apply_overrides(config, {"controllers.npgmv.foo": 1})
    with pytest.raises(ConfigError, match=re.escape("scenario.Ts: cannot set 'x' inside 0.01")):
        apply_overrides(config, {"scenario.Ts.x": 1})
    with pytest.raises(ConfigError, match=re.escape("controllers.pd.kp[5]: index out of range")):
        apply_overrides(config, {"controllers.pd.kp[5]": 1.0})
    with pytest.raises(
        ConfigError, match=re.escape("controllers: cannot index it with [0]: it is a mapping")
    ):  # (it reached pydantic as an int key: "keys should be strings")
        apply_overrides(config, {"controllers[0].horizon": 3})
    # cross-field checks run again: a profile no longer covers the new horizon
    profiled = apply_overrides(
        config,
        {"controllers.npgmv.profile": [[1, 3], [2, 2], [4, 1]], "controllers.npgmv.horizon": 10},
    )
    with pytest.raises(
        ConfigError,
        match=re.escape("controllers.npgmv.profile: covers 11 samples, expected N + 1 = 21"),
    ):
        apply_overrides(profiled, {"controllers.npgmv.horizon": 20})


def test_paths_round_trip():
    for loc in [("a",), ("controllers", "npgmv", "weights", "error", 1, "kp"), ("grid", "x.y")]:
        assert parse_path(format_path(loc)) == loc
    assert parse_path("a.b.0.c") == ("a", "b", 0, "c")
    for wrong in ["", "a..b", "a.", ".a"]:
        with pytest.raises(ValueError):
            parse_path(wrong)


# --- CLI -----------------------------------------------------------------------------------


def run_cli(argv, capsys):
    """Run the CLI in-process; return (exit status, stdout, stderr)."""
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def bad_file(tmp_path, base):
    base["controllers"]["npgmv"]["horizon"] = -3
    base["scenario"]["Ts"] = "abc"
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(base, sort_keys=False))
    return path


@pytest.mark.parametrize("command", ["run", "tune", "sweep", "check"])
def test_cli_config_error_exits_2_without_traceback(command, bad_file, capsys, base):
    code, out, err = run_cli([command, str(bad_file)], capsys)
    assert code == 2 and "Traceback" not in err
    if command in ("run", "check"):
        assert "controllers.npgmv.horizon: expected int >= 0, got -3" in err
        assert "scenario.Ts: expected float > 0, got 'abc'" in err
    assert all(line.startswith("npgmv: error: ") for line in err.strip().splitlines())


def test_cli_missing_file_invalid_yaml_and_bad_override(tmp_path, capsys):
    code, _, err = run_cli(["run", str(tmp_path / "nope.yaml")], capsys)
    assert code == 2 and "nope.yaml: no such file" in err
    broken = tmp_path / "broken.yaml"
    broken.write_text("scenario:\n  Ts: 0.01\n  x: [1, 2\n  y: 3\n")
    code, _, err = run_cli(["run", str(broken)], capsys)
    assert code == 2 and re.search(r"broken\.yaml:4: invalid YAML", err) and "Traceback" not in err
    code, _, err = run_cli(["run", str(CONFIGS / "robot_arm.yaml"), "--samples", "0"], capsys)
    assert code == 2 and "overrides: scenario.samples: expected int >= 1, got 0" in err
    code, _, err = run_cli(
        ["run", str(CONFIGS / "robot_arm.yaml"), "--set", "controllers.npgmv.foo=1"], capsys
    )
    assert code == 2 and "controllers.npgmv.foo: unknown key" in err


def test_cli_missing_module_exits_1(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "experiments.run", None)
    code, _, err = run_cli(
        ["run", str(CONFIGS / "robot_arm.yaml"), "--out", str(tmp_path / "o")], capsys
    )
    assert code == 1 and "needs experiments.run, which is not available" in err
    assert "Traceback" not in err and not (tmp_path / "o").exists()


def test_cli_dispatches_validated_overrides(monkeypatch, capsys, tmp_path):
    calls = []
    fake = types.ModuleType("experiments.run")
    fake.run_study = lambda config, out, samples, seed: calls.append(
        (config, Path(out), samples, seed)
    )
    monkeypatch.setitem(sys.modules, "experiments.run", fake)
    out = tmp_path / "out"
    argv = [
        "run",
        str(CONFIGS / "robot_arm_mc.yaml"),
        "--out",
        str(out),
        "--samples",
        "8",
        "--seed",
        "3",
        "--set",
        "controllers.npgmv.horizon=12",
        "--set",
        "controllers.npgmv.profile=null",
    ]
    code, _, _ = run_cli(argv, capsys)
    assert code == 0 and len(calls) == 1
    config, where, samples, seed = calls[0]
    assert (where, samples, seed) == (out, 8, 3)
    assert (
        config.scenario.samples == 8
        and config.seed == 3
        and config.controllers["npgmv"].horizon == 12
    )
    assert validate_config(yaml.safe_load((out / "config.yaml").read_text())) == config


def test_cli_resume_checks_the_config(monkeypatch, capsys, tmp_path):
    fake = types.ModuleType("experiments.tune")
    fake.run_tune = lambda config, out, resume: None
    monkeypatch.setitem(sys.modules, "experiments.tune", fake)
    data = yaml.safe_load((CONFIGS / "robot_arm.yaml").read_text())
    data["kind"] = "tune"
    cfg = tmp_path / "tune.yaml"
    cfg.write_text(yaml.safe_dump(data))
    out = tmp_path / "t"
    assert run_cli(["tune", str(cfg), "--resume"], capsys)[0] == 2  # --resume needs --out
    assert run_cli(["tune", str(cfg), "--out", str(out)], capsys)[0] == 0
    code, _, err = run_cli(["tune", str(cfg), "--out", str(out)], capsys)
    assert code == 2 and "pass --resume" in err
    assert run_cli(["tune", str(cfg), "--out", str(out), "--resume"], capsys)[0] == 0
    code, _, err = run_cli(
        ["tune", str(cfg), "--out", str(out), "--resume", "--set", "seed=5"], capsys
    )
    assert code == 2 and "the config differs" in err and "seed" in err


def test_cli_check_prints_resolved_config(capsys):
    code, out, _ = run_cli(["check", str(CONFIGS / "robot_arm.yaml")], capsys)
    assert code == 0 and "valid run config" in out
    assert yaml.safe_load(out)["controllers"]["npgmv"]["horizon"] == 40


def test_cli_subprocess_exit_status(bad_file):
    proc = subprocess.run(
        [sys.executable, "-m", "experiments.cli", "run", str(bad_file)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    assert (
        "npgmv: error: " in proc.stderr
        and "controllers.npgmv.horizon: expected int >= 0, got -3" in proc.stderr
    )
    assert "Traceback" not in proc.stderr


# --- atomic writers ------------------------------------------------------------------------


def test_writers_leave_no_temp_files(tmp_path):
    rows = [
        {"name": "pd", "rms": 1.5, "bad": math.nan},
        {"name": "npgmv", "rms": 0.25, "extra": [1, 2]},
    ]
    io.write_json(tmp_path / "a.json", {"x": np.arange(3), "y": np.float32(0.5), "z": math.inf})
    io.write_yaml(tmp_path / "a.yaml", {"lim": -math.inf, "v": np.array([1.0, 2.0])})
    io.write_csv(tmp_path / "a.csv", rows)
    io.write_markdown_table(tmp_path / "a.md", rows, title="Table 1")
    io.write_text(tmp_path / "a.txt", "hello\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "a.csv",
        "a.json",
        "a.md",
        "a.txt",
        "a.yaml",
    ]
    assert yaml.safe_load((tmp_path / "a.yaml").read_text()) == {"lim": -math.inf, "v": [1.0, 2.0]}
    csv_lines = (tmp_path / "a.csv").read_text().splitlines()
    assert csv_lines == ["name,rms,bad,extra", "pd,1.5,nan,", 'npgmv,0.25,,"[1, 2]"']
    md = (tmp_path / "a.md").read_text()
    assert (
        "| name | rms | bad | extra |" in md
        and "|---|---:|---:|---|" in md
        and "| pd | 1.5 | nan |  |" in md
    )


def test_writers_never_leave_a_partial_file(tmp_path, monkeypatch):
    target = tmp_path / "result.json"
    io.write_json(target, {"old": 1})
    # a failure while serialising
    with pytest.raises(TypeError, match=r"\.b: cannot serialise an object of type object"):
        io.write_json(target, {"a": 1, "b": object()})

    # a failure during the write itself (after bytes went to the temp file, before the rename)
    def fail(fd):
        raise OSError("disk full")

    monkeypatch.setattr(os, "fsync", fail)
    with pytest.raises(OSError, match="disk full"):
        io.write_json(target, {"new": list(range(1000))})
    with pytest.raises(OSError, match="disk full"):
        io.write_text(tmp_path / "fresh.txt", "x" * 10_000)
    monkeypatch.undo()

    # a failing row generator
    def rows():
        yield {"a": 1}
        raise RuntimeError("simulation failed")

    with pytest.raises(RuntimeError):
        io.write_csv(tmp_path / "rows.csv", rows())
    assert json.loads(target.read_text()) == {"old": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]


def test_json_handles_arrays_and_nonfinite(tmp_path):
    import jax.numpy as jnp

    obj = {
        "np": np.array([[1.0, np.nan], [np.inf, -np.inf]]),
        "jax": jnp.arange(3.0),
        "i": np.int64(4),
        "b": np.bool_(True),
        "t": (1, 2),
        "p": Path("x/y"),
        3: "int key",
    }
    io.write_json(tmp_path / "s.json", obj)
    text = (tmp_path / "s.json").read_text()
    json.loads(text)  # strict JSON: no NaN tokens
    assert "NaN" in text and "NaN," not in text.replace('"NaN",', "")
    back = io.read_json(tmp_path / "s.json")
    assert (
        back["np"][0][0] == 1.0
        and math.isnan(back["np"][0][1])
        and back["np"][1] == [math.inf, -math.inf]
    )
    assert back["jax"] == [0.0, 1.0, 2.0] and back["i"] == 4 and back["b"] is True
    assert back["t"] == [1, 2] and back["p"] == "x/y" and back["3"] == "int key"
    io.write_json(tmp_path / "n.json", [math.nan, 1.0], nonfinite="null")
    assert json.loads((tmp_path / "n.json").read_text()) == [None, 1.0]


def test_make_run_dir_never_overwrites(tmp_path):
    now = dt.datetime(2024, 5, 1, 12, 0, 0)
    a = io.make_run_dir(tmp_path, "robot arm/x", now=now)
    (a / "keep.txt").write_text("keep")
    b = io.make_run_dir(tmp_path, "robot arm/x", now=now)
    assert a != b and a.name == "robot-arm-x-20240501-120000" and b.name.endswith("-2")
    assert (a / "keep.txt").read_text() == "keep" and list(b.iterdir()) == []


# --- plots ---------------------------------------------------------------------------------


def is_png(path: Path) -> bool:
    data = Path(path).read_bytes()
    return data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000


def test_plots_write_png(tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(300) * 0.01
    ref = np.stack([30 * (t > 0.5), -40 * (t > 1.0)], axis=1)
    q = {
        k: ref + rng.normal(0, s, ref.shape)
        for k, s in [("pd", 2.0), ("npgmv", 1.0), ("npgmv_constrained", 0.5)]
    }
    tau = {k: np.cumsum(rng.normal(0, 1, ref.shape), axis=0) for k in q}
    tau["npgmv"][200:205] += 100.0  # the largest change
    files = [
        plots.plot_tracking(t, ref, q, tau, tmp_path / "tracking.png"),
        plots.plot_zoom(t, tau, None, tmp_path / "zoom.png"),
        plots.plot_zoom(t, tau, (1.0, 1.5), tmp_path / "zoom_fixed"),
    ]
    stats = {
        k: {
            "rms_err_q1": rng.gamma(2, 1, 32),
            "std_tau1": np.r_[rng.gamma(2, 1, 30), np.nan, np.inf],
        }
        for k in q
    }
    files.append(
        plots.plot_mc_boxplots(
            stats, tmp_path / "mc.png", units={"rms_err_q1": "deg"}, diverged={"pd": 2}
        )
    )
    scores = np.r_[rng.gamma(2, 1, 29), np.nan]
    labels = [f"c{i}" for i in range(30)]
    files.append(plots.plot_ranking(scores, labels, tmp_path / "ranking.png", top=10))
    files.append(
        plots.plot_pareto(rng.gamma(2, 1, 30), rng.gamma(2, 1, 30), labels, tmp_path / "pareto.png")
    )
    files.append(
        plots.plot_refinement(np.exp(-np.arange(50) / 10), [1.0, 0.5, 0.4], tmp_path / "refine.png")
    )
    files.append(
        plots.plot_sweep(
            [0, 5, 10, 20], rng.gamma(2, 1, (4, 16)), tmp_path / "sweep.png", param_name="horizon"
        )
    )
    files.append(
        plots.plot_sweep(
            ["[[1, 11]]", "[[1, 3], [2, 4]]"],
            {"npgmv": [1.0, 2.0], "pd": [2.0, 2.0]},
            tmp_path / "sweep_cat.png",
            formats=("pdf",),
        )
    )
    written = [p for group in files for p in group]
    assert all(is_png(p) for p in written if p.suffix == ".png")
    assert (tmp_path / "zoom_fixed.png").exists() and (
        tmp_path / "sweep_cat.pdf"
    ).stat().st_size > 1000
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp files left


def test_auto_zoom_window_finds_the_largest_torque_change():
    t = np.arange(1000) * 0.01
    tau = {"a": np.zeros((1000, 2)), "b": np.zeros((1000, 2))}
    tau["b"][620:, 1] = 50.0
    t0, t1 = plots.auto_zoom_window(t, tau, width=0.5)
    assert t0 <= 6.2 <= t1 and t1 - t0 == pytest.approx(0.5, abs=0.02)
    assert plots.pareto_front([1, 2, 3, 0.5], [3, 1, 2, 4]).tolist() == [3, 0, 1]


def test_copy_of_base_is_untouched(base):
    snapshot = copy.deepcopy(base)
    validate_config(base)
    assert base == snapshot  # validation never mutates the input data


def test_log_axis_choice_for_ranking_sweep_and_refinement_plots(tmp_path):
    """Positive values spanning > 100x (a divergence penalty of 1000 beside costs ~5) get a log
    axis; a narrow or non-positive range stays linear; an explicit choice wins; NaN is ignored."""
    assert plots._wants_log([5.0, 4.8, 1000.0, np.nan], None)
    assert not plots._wants_log([5.0, 4.8, 6.0], None)
    assert not plots._wants_log([-1.0, 500.0], None)
    assert plots._wants_log([5.0, 6.0], True) and not plots._wants_log([1.0, 1e4], False)
    out = plots.plot_ranking([5.0, 4.8, 1000.0], ["a", "b", "c"], tmp_path / "rank.png")
    out += plots.plot_sweep([1, 2, 3], [5.0, 1000.0, 4.0], tmp_path / "sweep.png")
    assert all(is_png(p) for p in out)


def test_sweep_plot_rings_the_points_with_diverged_samples(monkeypatch, tmp_path):
    """A point whose objective carries the divergence penalty is ringed and named in the legend
    (per series; a (P, S) objective at its median); the other points are not."""
    figs = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, *a, **k: figs.append(fig) or [])
    plots.plot_sweep(
        [5, 10, 20],
        {"a": [1000.0, 5.0, 4.0], "b": [1000.0, 1000.0, 6.0]},
        tmp_path / "s.png",
        diverged={"a": [1.0, 0.0, 0.0], "b": [0.5, 0.25, 0.0]},
    )
    objective = np.array([[3.0, 5.0, np.inf], [2.0, 4.0, 6.0]])  # (P, S), one sample diverged
    plots.plot_sweep([1, 2], objective, tmp_path / "t.png", diverged=[1 / 3, 0.0])
    plots.plot_sweep([1, 2], [1.0, 2.0], tmp_path / "u.png")  # no divergence data: no ring
    rings = []
    for fig in figs:
        ax = fig.axes[0]
        rings.append([ln for ln in ax.lines if ln.get_marker() == "o" and ln.get_mfc() == "none"])
        labels = [t.get_text() for t in ax.get_legend().get_texts()] if ax.get_legend() else []
        assert ("samples diverged (penalty included)" in labels) == bool(rings[-1])
    assert [ln.get_xdata().tolist() for ln in rings[0]] == [[5], [5, 10]]
    assert rings[0][1].get_ydata().tolist() == [1000.0, 1000.0]
    assert [ln.get_xdata().tolist() for ln in rings[1]] == [[1]]
    assert rings[1][0].get_ydata().tolist() == [4.0]  # the median of the finite samples
    assert rings[2] == []


def test_generated_schema_reference_is_up_to_date():
    """docs/config.md is generated from the models (``npgmv schema``), never written by hand."""
    from experiments.config.docs import schema_markdown

    text = schema_markdown()
    assert (ROOT / "docs" / "config.md").read_text() == text, (
        "run: npgmv schema --out docs/config.md"
    )
    for field in ("`measurement_noise`", "`limited_copies`", "`relative_degree`", "`dpi`"):
        assert field in text


def test_generated_api_reference_is_up_to_date():
    """docs/api.md is generated from the docstrings (``npgmv api --out docs/api.md``)."""
    from experiments.apidoc import api_markdown

    text = api_markdown()
    assert (ROOT / "docs" / "api.md").read_text() == text, "run: npgmv api --out docs/api.md"
    for name in ("make_npgmv", "ClosedLoop", "from_ode", "register_plant", "build_study"):
        assert f"`{name}" in text or f"{name}(" in text, name


def test_cli_version_plants_schema(capsys):
    from experiments.cli import main

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.startswith("npgmv ")
    assert main(["plants"]) == 0
    out = capsys.readouterr().out
    for kind in ("two_link_arm", "quadruple_tank", "lti", "lagged_pendulum", "kind: python"):
        assert kind in out
    assert main(["schema"]) == 0
    assert capsys.readouterr().out == (ROOT / "docs" / "config.md").read_text()


def test_run_help_lists_the_plants(capsys):
    from experiments.cli import main

    with pytest.raises(SystemExit) as e:
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "two_link_arm" in out and "quadruple_tank" in out


def test_tracking_draws_a_diverged_run_up_to_its_divergence(tmp_path, monkeypatch):
    """A diverged controller's line ends at its first bad step (the frozen values after it are not
    drawn), ends in a cross, and its legend says when; the others are drawn whole."""
    figs = []
    monkeypatch.setattr(plots, "save_figure", lambda fig, *a, **k: figs.append(fig) or [])
    t = np.arange(300) * 0.01
    ref = np.zeros((300, 2))
    q = {"pd": np.ones((300, 2)), "npgmv": np.zeros((300, 2))}
    plots.plot_tracking(t, ref, q, q, tmp_path / "tr.png", diverged_at={"pd": 120, "npgmv": -1})
    (fig,) = figs
    for ax in fig.axes:
        lines = {ln.get_label(): ln for ln in ax.get_lines()}
        assert len(lines["pd (diverged at 1.20 s)"].get_xdata()) == 120
        assert len(lines["npgmv"].get_xdata()) == 300
        crosses = [ln for ln in ax.get_lines() if ln.get_marker() == "x"]
        assert len(crosses) == 1 and float(crosses[0].get_xdata()[0]) == pytest.approx(1.19)
