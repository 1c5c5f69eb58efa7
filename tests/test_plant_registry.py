"""Any plant through ``run``, ``tune`` and ``sweep``: a plant registered from this test module,
and user plants from YAML (``plant: {kind: python, factory: ...}``) with each error class."""

from __future__ import annotations

import json
import math
import textwrap
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict, Field

from experiments import cli
from experiments.config import ConfigError, plant_of, validate_config
from npgmv_jax.model import SDMatrices, StateDependentModel
from npgmv_jax.plants import Channel, ControllerModel, Plant, PlantSpec, plant_names, register_plant
from npgmv_jax.simulate import ContinuousPlant

# ---------------------------------------------------------------------------------------------
# A tiny nonlinear SISO plant, x' = -a x - c x^3 + k (u + w), y = x (model units: m; shown: cm)


class TinyParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    a: float = Field(1.0, gt=0, description="linear damping [1/s]")
    c: float = Field(0.5, ge=0, description="cubic damping [1/(m^2 s)]")
    k: float = Field(2.0, gt=0, description="input gain [m/s per N]")


def _theta(v):
    return {name: jnp.asarray(v[name]) for name in ("a", "c", "k")}


def _rhs(x, u, w, th):
    return -th["a"] * x - th["c"] * x**3 + th["k"] * (u + w)


def _model(Ts: float, disc: str) -> ControllerModel:
    def matrices(x0, u0, p, th):
        # exact SD form: -a x - c x^3 = (-a - c x^2) x, Euler at Ts
        A0 = jnp.eye(1) + Ts * jnp.reshape(-th["a"] - th["c"] * x0[0] ** 2, (1, 1))
        B0 = Ts * jnp.reshape(th["k"], (1, 1))
        C0 = jnp.eye(1, dtype=A0.dtype)
        Z = jnp.zeros((1, 1), A0.dtype)
        return SDMatrices(A0, B0, C0, Z, C0, Z, B0)

    return ControllerModel(StateDependentModel(1, 1, 1, 1, 1, matrices, name="tiny"), None, 1)


def _build(p: TinyParams) -> Plant:
    return Plant(
        name="tiny_test_plant",
        inputs=(Channel("F", "N"),),
        outputs=(Channel("x", "m", "cm", scale=100.0),),
        disturbances=(Channel("w", "N"),),
        theta=_theta,
        nominal=p.model_dump(),
        true_plant=lambda Ts: ContinuousPlant(1, 1, 1, _rhs, lambda x, th: x, nw=1),
        controller_model=_model,
        discretisations=("euler",),
        x_bound=10.0,
        u_bound=1e3,
        description="a test plant",
    )


TINY = PlantSpec("tiny_test_plant", TinyParams, _build, "a test plant")


@pytest.fixture(scope="module", autouse=True)
def registered():
    register_plant(TINY, replace=True)
    assert "tiny_test_plant" in plant_names()
    return TINY


def tiny_study(kind: str = "run") -> dict:
    return {
        "kind": kind,
        "name": f"tiny_{kind}",
        "seed": 0,
        "plant": {
            "kind": "tiny_test_plant",
            "params": {"a": 1.0, "c": 0.5},
            "uncertainty": {"a": {"kind": "uniform_frac", "frac": 0.3}},
        },
        "scenario": {
            "Ts": 0.05,
            "duration": 1.5,
            "substeps": 2,
            "reference": {"kind": "waypoints", "waypoints": [[[0.0, 0.0], [0.1, 20.0]]]},
            "disturbance": {"std": 0.05, "pole": 0.5},
            "measurement_noise": 0.01,
            "samples": 2,
            "io_delay": 1,
            "mc_chunk": 2,
        },
        "controllers": {
            "pi": {"type": "pid", "kp": 2.0, "ki": 4.0},
            "npgmv": {
                "type": "npgmv",
                "horizon": 4,
                "weights": {"error": {"num": [10.0]}, "control": {"F0": 0.0}, "lambda": 0.1},
            },
        },
        "output": {"figures": False, "trajectories": False},
    }


def test_registered_plant_validates_its_own_channels():
    data = tiny_study()
    data["controllers"]["pi"]["kp"] = [1.0, 2.0]
    with pytest.raises(ConfigError, match=r"controllers\.pi\.kp: expected a scalar or 1 values"):
        validate_config(data)
    data = tiny_study()
    data["plant"]["params"]["k"] = -1.0
    with pytest.raises(ConfigError, match=r"plant\.params\.k: expected float > 0, got -1\.0"):
        validate_config(data)
    data = tiny_study()
    data["controllers"]["npgmv"]["discretisation"] = "zoh"
    with pytest.raises(ConfigError, match=r"discretisation: expected one of 'euler', got 'zoh'"):
        validate_config(data)


def test_registered_plant_runs(tmp_path):
    rep = __import__("experiments.run", fromlist=["run_study"]).run_study(
        validate_config(tiny_study()), tmp_path / "run", progress=False
    )
    for key in ("pi", "npgmv"):
        c = rep["controllers"][key]
        assert c["n_samples"] == 2 and c["diverged_fraction"] == 0.0
        # both track the 20 cm step: RMS error well below the step size (display units, cm)
        assert 0.0 < c["rms_error"][0] < 10.0, (key, c["rms_error"])
    rows = (tmp_path / "run" / "table.md").read_text()
    assert "RMS err x [cm]" in rows and "std F [N]" in rows


def test_registered_plant_tunes_and_sweeps(tmp_path):
    data = tiny_study("tune")
    data["tune"] = "npgmv"
    data["search"] = {
        "candidates": {"kind": "grid", "axes": {"error_scale": [0.3, 1.0, 3.0]}},
        "n_train": 2,
        "n_heldout": 2,
        "chunk_size": 4,
    }
    data["refine"] = {"steps": 1, "learning_rate": 0.05}
    assert cli.main(["tune", _write(tmp_path / "t.yaml", data), "--out", str(tmp_path / "t")]) == 0
    m = json.loads((tmp_path / "t" / "metrics.json").read_text())
    assert m["n_candidates"] == 4 and math.isfinite(m["search_best"]["train"]["objective"])
    best = validate_config(
        __import__("yaml").safe_load((tmp_path / "t" / "best.yaml").read_text()), "run"
    )
    assert best.plant.kind == "tiny_test_plant"
    data = tiny_study("sweep")
    data["grid"] = {"controllers.npgmv.horizon": [2, 4]}
    assert cli.main(["sweep", _write(tmp_path / "s.yaml", data), "--out", str(tmp_path / "s")]) == 0
    m = json.loads((tmp_path / "s" / "metrics.json").read_text())
    assert m["n_points"] == 2 and m["n_groups"] == 2


def _write(path: Path, data: dict) -> str:
    import yaml

    path.write_text(yaml.safe_dump(data))
    return str(path)


# ---------------------------------------------------------------------------------------------
# User plants from YAML


def _factory_file(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "userplant.py"
    path.write_text(textwrap.dedent(body))
    return path


def _tiny_factory(folder: Path) -> Path:
    """``userplant.py:make`` in ``folder``: the tiny plant of this file as a user factory."""
    return _factory_file(
        folder,
        """
        import sys
        sys.path.insert(0, %r)
        from test_plant_registry import PlantSpec, TinyParams, _build

        def make():
            return PlantSpec("user_tiny", TinyParams, _build, "a user plant")
        """  # noqa: UP031
        % str(Path(__file__).parent),
    )


def _python_config(tmp_path: Path, factory: str) -> str:
    data = tiny_study()
    data["plant"] = {"kind": "python", "factory": factory, "params": {"a": 2.0}}
    return _write(tmp_path / "user.yaml", data)


def _run_check(argv, capsys):
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def test_python_factory_from_a_file(tmp_path, capsys):
    _tiny_factory(tmp_path)
    cfg = _python_config(tmp_path, "userplant.py:make")
    code, err = _run_check(["check", cfg], capsys)
    assert code == 0, err
    config = validate_config(__import__("yaml").safe_load(Path(cfg).read_text()), source=cfg)
    assert plant_of(config).m == 1 and config.plant.params["a"] == 2.0


def test_python_factory_file_is_found_wherever_the_config_is_validated_again(tmp_path, monkeypatch):
    """A factory file named relative to its config is stored as an absolute path once found, so
    the configs the commands validate again without the source file (a tune's ``best.yaml``, a
    run's ``config.yaml``, a local worker process, ``--processes`` and other overrides, sweep
    points) name the same file from any working directory (they looked in the working
    directory and failed: ``npgmv tune`` of examples/own_plant from another folder ended with
    "plant.factory: no such file 'plant.py'" after its refinement)."""
    import yaml

    from experiments.config import apply_overrides, resolve

    home = tmp_path / "project"
    home.mkdir()
    _tiny_factory(home)
    cfg = _python_config(home, "userplant.py:make")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    config = validate_config(yaml.safe_load(Path(cfg).read_text()), source=cfg)
    assert config.plant.factory == f"{(home / 'userplant.py').resolve()}:make"
    again = validate_config(resolve(config), "run")  # no source: as best.yaml, workers
    assert again == config and plant_of(again).m == 1
    over = apply_overrides(config, {"execution.processes": 1, "plant.params.a": 3.0})
    assert over.plant.params["a"] == 3.0 and over.plant.factory == config.plant.factory


@pytest.mark.parametrize(
    "factory, body, message",
    [
        (
            "no_such_module_xyz:make",
            None,
            "plant.factory: cannot import module 'no_such_module_xyz'",
        ),
        ("userplant.py:nothing", "def make():\n    return 1\n", "has no function 'nothing'"),
        (
            "userplant.py:make",
            "def make():\n    return 1\n",
            "must return an npgmv_jax.plants.PlantSpec, got int",
        ),
        (
            "userplant.py:make",
            "def make():\n    raise RuntimeError('boom')\n",
            "raised RuntimeError: boom",
        ),
        ("userplant.py:make", "this is not python\n", "importing"),
        ("missing.py:make", None, "plant.factory: no such file 'missing.py'"),
        ("nocolon", None, "plant.factory: expected 'package.module:function'"),
    ],
)
def test_python_factory_errors_exit_2_naming_the_field(tmp_path, capsys, factory, body, message):
    if body is not None:
        _factory_file(tmp_path, body)
    code, err = _run_check(["check", _python_config(tmp_path, factory)], capsys)
    assert code == 2 and message in err and "Traceback" not in err, err
    assert "plant.factory" in err


def test_unknown_kind_names_the_registered_plants(capsys, tmp_path):
    data = tiny_study()
    data["plant"]["kind"] = "tiny_test_plan"
    code, err = _run_check(["check", _write(tmp_path / "k.yaml", data)], capsys)
    assert code == 2 and "plant.kind: expected one of" in err and "'tiny_test_plant'" in err


def test_plant_channels_convert_units():
    p = _build(TinyParams())
    ch = p.outputs[0]
    np.testing.assert_allclose(ch.to_display(0.2), 20.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ch.from_display(20.0), 0.2, rtol=0, atol=1e-15)
    off = Channel("h", "cm", "cm", scale=1.0, offset=12.4)
    assert off.to_display(1.0) == pytest.approx(13.4) and off.to_display(1.0, spread=True) == 1.0
    with pytest.raises(ValueError, match="Channel.scale: expected a finite non-zero float"):
        Channel("z", scale=0.0)
    with pytest.raises(ValueError, match="Plant.inputs: channel names must be unique"):
        Plant(**{**p.__dict__, "inputs": (Channel("F"), Channel("F"))})
    with pytest.raises(ValueError, match="register_plant: a plant named 'tiny_test_plant'"):
        register_plant(PlantSpec("tiny_test_plant", TinyParams, _build))
