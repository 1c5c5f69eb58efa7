"""Sharded Monte-Carlo rollouts (npgmv_jax/sharding.py) equal the unsharded batched rollout.

Four host-platform CPU devices need ``XLA_FLAGS=--xla_force_host_platform_device_count=4`` before
jax is imported, so the multi-device checks run in a subprocess: one Python process checks a
sample count divisible by the device count (8) and one that is not (6, padded to 8), with two
compiles in all (the unsharded reference at 8 samples, whose first 6 rows are the reference for
6, and the sharded function, whose padded shape is 8 in both cases). Tolerance: 1e-12 absolute
(the same per-sample computation, only its placement differs). A two-process run through
``jax.distributed`` (coordinator on localhost, two CPU devices per process) checks the multi-host
path the same way (``slow``).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import subprocess_env

from npgmv_jax.sharding import _leaf_axes, pad_samples, padded_size, sample_mesh, sharded_batched

ROOT = Path(__file__).resolve().parents[1]

# Shared by the subprocesses: a small batched arm rollout (N = 2, 6 steps, perturbed plants).
# inputs(n) are the first n of 8 samples, so a reference for 8 samples covers every n <= 8.
SETUP = textwrap.dedent("""
    import dataclasses, json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    import numpy as np
    from benchmarks.scenario import Scenario, jax_setup, perturbed_thetas
    from npgmv_jax.closed_loop import batched
    from npgmv_jax.sharding import sample_mesh, sharded_batched, device_count_summary

    sc = Scenario(N=2, k=1, steps=6, substeps=1, v_std=1e-3, w_std=0.2)
    loop, ctrl, cparams, sim, ref = jax_setup(sc)
    loop = dataclasses.replace(loop, record="full")
    axes = (jax.tree_util.tree_map(lambda _: None, sim)._replace(theta=0, x_init=0), None, None,
            None)

    def inputs(n, n_all=8):
        th = jax.tree_util.tree_map(lambda a: a[:n], perturbed_thetas(n_all, seed=n_all))
        x0 = np.tile(np.asarray(sim.x_init), (n, 1)) * np.linspace(0.5, 1.5, n_all)[:n, None]
        return (sim._replace(theta=th, x_init=x0), cparams, ref, jax.random.PRNGKey(1))

    def max_diff(a, b):
        la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
        assert len(la) == len(lb)
        out = 0.0
        for x, y in zip(la, lb):
            x, y = np.asarray(x, float), np.asarray(y, float)
            assert x.shape == y.shape, (x.shape, y.shape)
            if x.size:
                out = max(out, float(np.max(np.abs(x - y))))
        return out
""")

SINGLE_HOST = SETUP + textwrap.dedent("""
    from npgmv_jax.sharding import gather_samples
    mesh = sample_mesh()
    f_sh = sharded_batched(loop.rollout, axes, mesh, gather=False)
    un_all = jax.tree_util.tree_map(np.asarray, batched(loop.rollout, axes)(*inputs(8)))
    report = {"devices": device_count_summary(mesh), "cases": {}}
    for n in (8, 6):
        out_sh, n_back = f_sh(*inputs(n))
        sh = gather_samples(out_sh, n_back)
        un = jax.tree_util.tree_map(lambda a: a[:n], un_all)
        full = jax.tree_util.tree_map(np.asarray, out_sh)
        pad = jax.tree_util.tree_map(lambda a: a[n:], full)
        last = jax.tree_util.tree_map(lambda a: np.broadcast_to(a[n - 1:n], a[n:].shape), full)
        leaf = jax.tree_util.tree_leaves(out_sh)[0]
        report["cases"][n] = {
            "max_diff": max_diff(un, sh), "n_back": int(n_back),
            "rows": int(np.asarray(sh.trajectory.u).shape[0]),
            "padded_rows": int(leaf.shape[0]), "pad_diff": max_diff(pad, last),
            "n_shards": len(leaf.addressable_shards), "spec": str(leaf.sharding.spec),
            "diverged": bool(np.any(np.asarray(sh.metrics.diverged))),
            "u_spread": float(np.ptp(np.asarray(sh.metrics.u_std)[:, 0])),
        }
    print("RESULT " + json.dumps(report))
""")

MULTI_HOST = (
    textwrap.dedent("""
    import sys
    from npgmv_jax.sharding import initialize_distributed
    initialize_distributed(sys.argv[1], 2, int(sys.argv[2]))
""")
    + SETUP
    + textwrap.dedent("""
    mesh = sample_mesh()
    args = inputs(6)
    sh = sharded_batched(loop.rollout, axes, mesh)(*args)
    report = {"devices": device_count_summary(mesh),
              "rows": int(np.asarray(sh.trajectory.u).shape[0])}
    if jax.process_index() == 0:  # the unsharded reference, on this process's first device
        dev = jax.local_devices()[0]
        un = batched(loop.rollout, axes)(*jax.device_put(args, dev))
        report["max_diff"] = max_diff(jax.tree_util.tree_map(np.asarray, un), sh)
    print("RESULT " + json.dumps(report))
""")
)


def _env(n_devices: int) -> dict:
    env = subprocess_env()
    env["XLA_FLAGS"] += f" --xla_force_host_platform_device_count={n_devices}"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _result(stdout: str) -> dict:
    lines = [ln for ln in stdout.splitlines() if ln.startswith("RESULT ")]
    assert lines, f"no RESULT line in the subprocess output:\n{stdout}"
    return json.loads(lines[-1][len("RESULT ") :])


def test_sharded_equals_unsharded_on_4_devices():
    """8 samples (a multiple of 4) and 6 (padded to 8 by repeating the last sample) on four
    devices equal the unsharded ``batched`` rollout; the padding is dropped."""
    proc = subprocess.run(
        [sys.executable, "-c", SINGLE_HOST],
        env=_env(4),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    rep = _result(proc.stdout)
    assert rep["devices"] == {"devices": 4, "processes": 1, "local_devices": 4}
    assert sorted(int(n) for n in rep["cases"]) == [6, 8]
    for n, case in rep["cases"].items():
        n = int(n)
        assert case["max_diff"] <= 1e-12, (n, case)
        assert case["rows"] == n and case["n_back"] == n  # padding dropped
        assert case["padded_rows"] == padded_size(n, 4) == 8
        assert case["pad_diff"] <= 1e-12, (n, case)  # padding rows = the last sample's results
        assert case["n_shards"] == 4 and "samples" in case["spec"]
        assert not case["diverged"] and case["u_spread"] > 0.0  # samples really differ


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_via_jax_distributed():
    """Two processes x two CPU devices: the global 4-device sharded rollout of 6 samples (padded
    to 8) equals the unsharded batched rollout (computed by process 0 only, one compile fewer),
    and every process gets all 6 samples back."""
    coord = f"127.0.0.1:{_free_port()}"
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", MULTI_HOST, coord, str(i)],
            env=_env(2),
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=600)
            outs.append((p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for i, (rc, out, err) in enumerate(outs):
        assert rc == 0, err[-4000:]
        rep = _result(out)
        assert rep["devices"] == {"devices": 4, "processes": 2, "local_devices": 2}
        assert rep["rows"] == 6
        if i == 0:
            assert rep["max_diff"] <= 1e-12, rep


# ------------------------------------------------------------------ in-process unit tests


def test_pad_samples_repeats_last_row():
    x = np.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(
        pad_samples(x, 5), np.array([[0, 1], [2, 3], [4, 5], [4, 5], [4, 5]], float)
    )
    assert pad_samples(x, 3) is not None and pad_samples(x, 3).shape == (3, 2)
    with pytest.raises(ValueError, match="n_to"):
        pad_samples(x, 2)
    assert [padded_size(n, 4) for n in (1, 4, 5, 8, 9)] == [4, 4, 8, 8, 12]


def test_in_axes_validation():
    with pytest.raises(ValueError, match="in_axes"):
        _leaf_axes((0, 1), (np.zeros(3), np.zeros(3)))
    with pytest.raises(ValueError, match="one per argument"):
        _leaf_axes((0,), (np.zeros(3), np.zeros(3)))


def test_single_device_mesh_matches_vmap():
    """On whatever devices this process has, sharded_batched equals jax.vmap (1e-12)."""
    f = lambda a, b: {"s": a * b + 1.0, "v": a[None] * np.ones(3)}
    a = np.linspace(0.0, 1.0, 5)
    got = sharded_batched(f, (0, None), sample_mesh())(a, 2.0)
    want = jax.vmap(f, in_axes=(0, None))(a, 2.0)
    for k in ("s", "v"):
        np.testing.assert_allclose(got[k], np.asarray(want[k]), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="share one sample count"):
        sharded_batched(f, (0, 0), sample_mesh())(a, np.zeros(4))


def test_sigterm_handler_survives_jax_distributed():
    """``initialize_distributed`` puts the program's SIGTERM handler back: JAX's distributed
    runtime takes SIGTERM over (it logs a "preemption" notice and the process goes on), so a
    multi-process ``npgmv run`` ignored SIGTERM until this (measured: still rolling out 20 s
    after it)."""
    script = textwrap.dedent(
        """
        import os, signal, socket, time
        import jax
        from npgmv_jax.sharding import initialize_distributed
        got = []
        signal.signal(signal.SIGTERM, lambda s, f: got.append(s))
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        initialize_distributed(f"127.0.0.1:{port}", 1, 0)
        jax.numpy.ones(2).sum().block_until_ready()
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.3)
        print("HANDLED", bool(got))
        jax.distributed.shutdown()
        """
    )
    env = subprocess_env(JAX_PLATFORMS="cpu", PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    r = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True)
    assert r.returncode == 0 and "HANDLED True" in r.stdout, r.stderr[-2000:]
