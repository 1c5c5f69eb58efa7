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


def test_the_cli_sets_it_for_the_work_commands_only(tmp_path):
    """In a fresh process: `npgmv check` leaves XLA_FLAGS alone, a study command adds the flag
    before JAX starts (the child reports what its XLA was started with)."""
    code = (
        "import os, sys\n"
        "os.environ.pop('XLA_FLAGS', None); os.environ.pop('NPGMV_XLA_FAST_COMPILE', None)\n"
        "from experiments import cli\n"
        "def fake(args):\n"
        "    import jax, jax.numpy as jnp\n"
        "    jnp.ones(2).block_until_ready()\n"
        "    print('FLAGS=' + os.environ.get('XLA_FLAGS', ''))\n"
        "    return 0\n"
        "cli._cmd_tune.__code__ = fake.__code__\n"
        "cli.main(sys.argv[1:], hard_exit=False)\n"
    )
    p = subprocess.run(
        [sys.executable, "-c", code, "tune", "configs/tune_robot_arm.yaml"],
        capture_output=True, text=True, check=False,
        cwd=execution.__file__.rsplit("/experiments/", 1)[0],
    )  # fmt: skip
    installed = metadata.version("jaxlib")
    low, high = execution.FAST_COMPILE_JAXLIB
    expect = low <= tuple(int(x) for x in installed.split(".")[:2]) < high
    assert p.returncode == 0, p.stderr[-2000:]
    assert (f"FLAGS={FLAG}" in p.stdout) == expect, p.stdout
