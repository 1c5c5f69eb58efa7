"""The CLI's XLA compile flag (experiments.execution.use_fast_compile): added only where it is
known, never over the user's own choice, never after JAX started."""

import subprocess
import sys
from importlib import metadata

import pytest
from jax._src import xla_bridge

from experiments import execution
from experiments.execution import FAST_COMPILE_FLAGS, use_fast_compile

FLAG = FAST_COMPILE_FLAGS[0]


@pytest.fixture
def fresh(monkeypatch):
    """As before JAX starts: no backends, jaxlib 0.10.2, no XLA_FLAGS, no opt-out."""
    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
    monkeypatch.setattr(metadata, "version", lambda name: "0.10.2")
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.delenv("NPGMV_XLA_FAST_COMPILE", raising=False)
    return monkeypatch


def test_added_to_empty_and_kept_beside_other_flags(fresh):
    import os

    assert use_fast_compile() == [FLAG]
    assert os.environ["XLA_FLAGS"] == FLAG
    fresh.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=3")
    assert use_fast_compile() == [FLAG]
    assert os.environ["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=3", FLAG]
    assert use_fast_compile() == []  # already there: not twice
    assert os.environ["XLA_FLAGS"].split().count(FLAG) == 1


def test_the_users_own_setting_wins(fresh):
    import os

    fresh.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert use_fast_compile() == []
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_use_fusion_emitters=true"


@pytest.mark.parametrize("version", ["0.4.30", "0.5.0", "0.11.0", "1.0.0", "dev"])
def test_not_for_a_jaxlib_that_may_not_know_it(fresh, version):
    import os

    fresh.setattr(metadata, "version", lambda name: version)
    assert use_fast_compile() == []
    assert "XLA_FLAGS" not in os.environ


@pytest.mark.parametrize("version", ["0.6.0", "0.9.2", "0.10.2"])
def test_for_the_checked_versions(fresh, version):
    fresh.setattr(metadata, "version", lambda name: version)
    assert use_fast_compile() == [FLAG]


def test_opt_out_and_too_late(fresh):
    import os

    fresh.setenv("NPGMV_XLA_FAST_COMPILE", "0")
    assert use_fast_compile() == []
    fresh.delenv("NPGMV_XLA_FAST_COMPILE")
    fresh.setattr(xla_bridge, "backends_are_initialized", lambda: True)
    assert use_fast_compile() == []
    assert "XLA_FLAGS" not in os.environ


@pytest.mark.parametrize("command", ["check", "tune"])
def test_the_cli_sets_it_for_the_work_commands_only(command):
    """In a fresh process: `npgmv check` leaves XLA_FLAGS alone; `npgmv tune` (its work replaced
    by a stub that starts JAX) adds the flag before JAX starts, where the jaxlib knows it."""
    code = (
        "import os, sys\n"
        "os.environ.pop('XLA_FLAGS', None); os.environ.pop('NPGMV_XLA_FAST_COMPILE', None)\n"
        "os.environ['NPGMV_COMPILATION_CACHE'] = '0'\n"
        "from experiments import cli\n"
        "def fake(args):\n"
        "    import jax, jax.numpy as jnp\n"
        "    jnp.ones(2).block_until_ready()\n"
        "    return 0\n"
        "cli._cmd_tune.__code__ = fake.__code__\n"
        "cli.main(sys.argv[1:], hard_exit=False)\n"
        "print('FLAGS=' + os.environ.get('XLA_FLAGS', ''))\n"
    )
    p = subprocess.run(
        [sys.executable, "-c", code, command, "configs/tune_robot_arm.yaml"],
        capture_output=True, text=True, check=False,
        cwd=execution.__file__.rsplit("/experiments/", 1)[0],
    )  # fmt: skip
    installed = metadata.version("jaxlib")
    low, high = execution.FAST_COMPILE_JAXLIB
    known = low <= tuple(int(x) for x in installed.split(".")[:2]) < high
    assert p.returncode == 0, p.stderr[-2000:]
    flags = [ln for ln in p.stdout.splitlines() if ln.startswith("FLAGS=")]
    assert flags == [f"FLAGS={FLAG}" if (known and command == "tune") else "FLAGS="], p.stdout


# ---------------------------------------------------------------------------------------------
# The CLI's persistent compilation cache (experiments.execution.use_compilation_cache)


@pytest.fixture
def cache_env(monkeypatch, tmp_path):
    """No cache settings in the environment, XDG_CACHE_HOME in tmp_path; JAX's config restored."""
    import jax

    for name in ("JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
                 "JAX_COMPILATION_CACHE_MAX_SIZE", "NPGMV_COMPILATION_CACHE"):  # fmt: skip
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    saved = {k: getattr(jax.config, k) for k in ("jax_compilation_cache_dir",
             "jax_persistent_cache_min_compile_time_secs", "jax_compilation_cache_max_size")}  # fmt: skip
    yield monkeypatch
    for k, v in saved.items():
        jax.config.update(k, v)


def test_cache_default_folder_and_settings(cache_env, tmp_path):
    import os

    import jax

    from experiments.execution import CACHE_MAX_BYTES, use_compilation_cache

    folder = use_compilation_cache()
    assert folder == str(tmp_path / "xdg" / "npgmv-jax" / "xla")
    assert os.path.isdir(folder)
    assert os.environ["JAX_COMPILATION_CACHE_DIR"] == folder
    assert jax.config.jax_compilation_cache_dir == folder  # JAX was imported: its config too
    assert jax.config.jax_compilation_cache_max_size == CACHE_MAX_BYTES


def test_cache_the_users_folder_wins_and_opt_out(cache_env, tmp_path):
    import os

    from experiments.execution import use_compilation_cache

    mine = tmp_path / "mine"
    cache_env.setenv("JAX_COMPILATION_CACHE_DIR", str(mine))
    assert use_compilation_cache() == str(mine) and mine.is_dir()
    cache_env.delenv("JAX_COMPILATION_CACHE_DIR")
    cache_env.setenv("NPGMV_COMPILATION_CACHE", "0")
    assert use_compilation_cache() is None
    assert "JAX_COMPILATION_CACHE_DIR" not in os.environ


def test_cache_unwritable_folder_is_off(cache_env, tmp_path):
    from experiments.execution import use_compilation_cache

    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    cache_env.setenv("JAX_COMPILATION_CACHE_DIR", str(blocker / "sub"))
    assert use_compilation_cache() is None


def test_cache_repair_gives_entries_their_atime(tmp_path):
    from experiments.execution import repair_compilation_cache

    (tmp_path / "jit_a-123-cache").write_bytes(b"x")
    (tmp_path / "jit_b-456-cache").write_bytes(b"y")
    (tmp_path / "jit_b-456-atime").write_bytes(b"\0" * 8)
    assert repair_compilation_cache(tmp_path) == 1
    assert (tmp_path / "jit_a-123-atime").stat().st_size == 8
    assert repair_compilation_cache(tmp_path) == 0


def _tiny_run(tmp_path):
    import yaml

    root = execution.__file__.rsplit("/experiments/", 1)[0]
    d = yaml.safe_load(open(f"{root}/configs/robot_arm_smooth.yaml").read())
    d["scenario"].update(duration=0.3, samples=1)
    d["scenario"]["reference"]["waypoints"] = [[[0.0, 0.0], [0.1, 20.0]], [[0.0, 0.0], [0.2, -15]]]
    d["controllers"] = {"npgmv": d["controllers"]["npgmv"]}
    d["controllers"]["npgmv"].update(horizon=4, profile=None, scheduling="frozen")
    for f in ("apply_to", "limited_copies"):
        d["scenario"]["actuator"][f] = [x for x in d["scenario"]["actuator"][f] if x == "npgmv"]
    d["output"].update(figures=False, stability="none")
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(d))
    return root, path


def test_a_cli_run_fills_the_cache_and_a_repeat_hits_it(tmp_path):
    """Two `npgmv run` of a tiny study in fresh processes with the default cache folder (in
    XDG_CACHE_HOME): the first stores compiled programs, the second stores none (it loaded them)
    and gives the same numbers."""
    import json

    from helpers import subprocess_env

    root, config = _tiny_run(tmp_path)
    env = {k: v for k, v in subprocess_env().items() if not k.startswith("JAX_")}
    env.pop("NPGMV_COMPILATION_CACHE", None)
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    # the tiny program compiles in about a second with the tests' cheap XLA settings: store it
    # whatever its compile time (a setting of the user's wins over the CLI's 1 s)
    env["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    cache = tmp_path / "xdg" / "npgmv-jax" / "xla"
    outs = []
    for i in range(2):
        before = set(cache.glob("*-cache")) if cache.exists() else set()
        p = subprocess.run(
            [sys.executable, "-m", "experiments.cli", "run", str(config),
             "--out", str(tmp_path / f"out{i}")],
            env=env, cwd=root, capture_output=True, text=True, check=False,
        )  # fmt: skip
        assert p.returncode == 0, p.stderr[-2000:]
        new = set(cache.glob("*-cache")) - before
        outs.append((new, json.loads((tmp_path / f"out{i}" / "metrics.json").read_text())))
    assert outs[0][0], "the first run stored no compiled program"
    assert not outs[1][0], f"the repeat compiled again: {sorted(p.name for p in outs[1][0])}"
    assert outs[0][1]["controllers"] == outs[1][1]["controllers"]


def test_cache_is_off_without_filelock(cache_env, tmp_path):
    """JAX locks a size-limited cache with ``filelock``; without it every cache read and write
    fails with a warning, so the CLI leaves the cache off instead (a broken install: filelock is
    a dependency)."""
    import importlib.util
    import os

    from experiments import execution

    real = importlib.util.find_spec
    cache_env.setattr(
        execution.importlib.util,
        "find_spec",
        lambda name, *a: None if name == "filelock" else real(name, *a),
    )
    assert execution.use_compilation_cache() is None
    assert "JAX_COMPILATION_CACHE_DIR" not in os.environ
    cache_env.undo()
    assert importlib.util.find_spec("filelock") is not None  # installed with the package
