"""Forced host devices (issue 12, item 14): ``--devices N`` starts N used devices plus idle
spares, so that jaxlib's batched LAPACK kernels, which split their batch over XLA:CPU's intra-op
pool and block until it is done, cannot occupy every pool thread (the hang at 0 % CPU of
``npgmv run configs/robot_arm_mc.yaml --shard --devices 2``; see experiments/execution.py).

Each check runs in a subprocess: the device count is fixed when JAX starts.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from helpers import subprocess_env

ROOT = Path(__file__).resolve().parents[1]

_SETUP = """
import json, sys
from experiments.config import validate_config
from experiments.execution import forced_device_count, start, study_devices
import yaml
d = yaml.safe_load(open("configs/robot_arm.yaml"))
d["execution"] = {"shard": True, "host_devices": int(sys.argv[1])}
exe = start(validate_config(d, "run").execution)
import jax
"""

_REPORT = (
    _SETUP
    + """
print(json.dumps({"local": jax.local_device_count(), "forced": forced_device_count(int(sys.argv[1])),
                  "used": [x.id for x in study_devices()], "reported": exe["devices"]}))
"""
)

# Independent batched LU solves (jnp.linalg.solve, 40 x 40, 32 per device) at the top level of a
# program sharded over the study's devices: the thunk executor runs them on the intra-op pool and
# each splits its batch over the same pool. With only the 2 used devices started on a 2-core
# machine this hung in 3 of 5 tries (20 s timeout; 0.3 s when it runs).
_LAPACK = (
    _SETUP
    + """
import numpy as np, jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec as P
from npgmv_jax.sharding import sample_mesh
jax.config.update("jax_enable_x64", True)
mesh = sample_mesh(study_devices())
sh = NamedSharding(mesh, P("samples"))
n, K, B = 40, 2, 128
f = jax.jit(jax.vmap(lambda a, b: sum(jnp.linalg.solve(a + k * jnp.eye(n), b) for k in range(K))),
            in_shardings=(sh, sh), out_shardings=sh)
rng = np.random.default_rng(0)
a = rng.normal(size=(B, n, n)) + 4 * np.eye(n)
b = rng.normal(size=(B, n))
for _ in range(50):
    x = np.asarray(f(jax.device_put(a, sh), jax.device_put(b, sh)))
ref = sum(np.linalg.solve(a + k * np.eye(n), b[..., None])[..., 0] for k in range(K))
print("max error", float(np.max(np.abs(x - ref))))
"""
)


def _python(code: str, *args: str, timeout: float):
    env = subprocess_env()
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env={**env, "PYTHONPATH": str(ROOT)},
        timeout=timeout,
    )


def test_host_devices_start_spares_and_the_study_uses_n():
    import json

    from experiments.execution import cpu_count, forced_device_count

    assert forced_device_count(2) == 8 + cpu_count()
    r = _python(_REPORT, "2", timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["local"] == got["forced"] == forced_device_count(2)
    assert got["used"] == [0, 1] and got["reported"] == 2


@pytest.mark.slow
def test_batched_lapack_over_two_devices_does_not_hang():
    """The plain-JAX reproducer over the study's devices finishes (and solves correctly)."""
    for _ in range(3):
        try:
            r = _python(_LAPACK, "2", timeout=120)
        except subprocess.TimeoutExpired:
            pytest.fail("the sharded batched solves hung (intra-op pool deadlock)")
        assert r.returncode == 0, r.stderr[-2000:]
        assert float(r.stdout.split()[-1]) < 1e-9
