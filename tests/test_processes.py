"""Local worker processes (``execution.processes``, ``--processes``; experiments/launch.py).

The multi-process checks run the real ``npgmv`` in subprocesses (``jax.distributed`` must start
before JAX does): a tiny arm study (NPGMV, 0.3 s, 3 Monte-Carlo samples in chunks of 2, the second padded) run
with one process and with two gives the same per-sample statistics to 1e-12 (each process
computes whole chunks from the same samples and keys with the single process's batch shape;
sharding within a chunk instead differed by 4.6e-9 absolute in the N m statistics); a two-process run that lost a chunk resumes with one process, recomputing only that
chunk; a tiny sweep (4 points in 2 groups, chunks of 1 point, 3 samples) under two processes
equals one process to 1e-12 relative (each process computes whole chunks with the single
process's shapes, :func:`experiments.launch.share`; it used to shard each chunk's samples over
the processes, and the smaller per-device batches compiled to programs that rounded differently:
~1e-10 relative). ``npgmv tune``'s check is tests/test_tune_processes.py. Validation of ``--processes`` / ``execution.processes`` exits 2 naming the field.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import subprocess_env

from experiments import cli
from experiments.config import ConfigError, validate_config
from experiments.launch import AUTO_MIN_SAMPLE_STEPS, resolve_processes

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable


def _tiny_run(tmp_path: Path, samples: int = 3) -> Path:
    d = yaml.safe_load((ROOT / "configs" / "robot_arm_smooth.yaml").read_text())
    d["scenario"].update(duration=0.3, samples=samples, mc_chunk=2)
    d["scenario"]["reference"]["waypoints"] = [[[0.0, 0.0], [0.1, 20.0]], [[0.0, 0.0], [0.2, -15]]]
    keep = ("npgmv",)
    d["controllers"] = {k: v for k, v in d["controllers"].items() if k in keep}
    # a short horizon: the test is about processes, not the controller (compiles in seconds)
    d["controllers"]["npgmv"].update(horizon=4, profile=None, scheduling="frozen")
    for f in ("apply_to", "limited_copies"):
        d["scenario"]["actuator"][f] = [x for x in d["scenario"]["actuator"][f] if x in keep]
    d["output"].update(figures=False)
    d["output"]["stability"] = "none"
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def _npgmv(*argv: str, timeout: float = 300, tmpdir: Path | None = None):
    env = subprocess_env()
    env["PYTHONPATH"] = str(ROOT)
    env["JAX_PLATFORMS"] = "cpu"
    if tmpdir is not None:  # the temporary folders the command makes (the workers' logs)
        tmpdir.mkdir(exist_ok=True)
        env["TMPDIR"] = str(tmpdir)
    return subprocess.run(
        [PY, "-m", "experiments.cli", *argv],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _chunks(out: Path) -> dict[str, dict[str, np.ndarray]]:
    res = {}
    for p in sorted((out / "chunks").glob("*.npz")):
        with np.load(p) as z:
            res[p.name] = {k: z[k] for k in z.files if k != "_fingerprint"}
    return res


def _max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    worst = 0.0
    for name in a:
        assert a[name].keys() == b[name].keys(), name
        for k in a[name]:
            x, y = np.asarray(a[name][k], float), np.asarray(b[name][k], float)
            assert x.shape == y.shape, (name, k)
            worst = max(worst, float(np.max(np.abs(x - y), initial=0.0)))
    return worst


@pytest.mark.slow
def test_two_processes_equal_one_and_resume_across_counts(tmp_path):
    cfg = _tiny_run(tmp_path)
    one, two = tmp_path / "one", tmp_path / "two"
    r1 = _npgmv("run", str(cfg), "--out", str(one), "--processes", "1")
    assert r1.returncode == 0, r1.stderr[-3000:]
    r2 = _npgmv("run", str(cfg), "--out", str(two), "--processes", "2")
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert "2 processes" in r2.stderr
    m1 = json.loads((one / "metrics.json").read_text())
    m2 = json.loads((two / "metrics.json").read_text())
    assert m1["execution"]["processes"] == 1 and m2["execution"]["processes"] == 2
    c1, c2 = _chunks(one), _chunks(two)
    assert len(c1) == 2  # ceil(3 / 2) chunks of the one controller
    assert _max_diff(c1, c2) <= 1e-12
    # the samples differ from one another (the comparison is not between constants)
    rms = np.concatenate([c1[n]["rms_error"][:, 0] for n in sorted(c1)])
    assert np.ptp(rms) > 0
    # resume with the other process count: drop a chunk of the 2-process run, resume with 1
    for out, procs in ((two, "1"),):
        victim = sorted((out / "chunks").glob("npgmv-*.npz"))[-1]
        kept = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.npz")}
        victim.unlink()
        r = _npgmv("run", str(cfg), "--out", str(out), "--resume", "--processes", procs)
        assert r.returncode == 0, r.stderr[-3000:]
        now = {p.name: p.stat().st_mtime_ns for p in (out / "chunks").glob("*.npz")}
        assert set(now) == set(kept)  # the dropped chunk is back, nothing else is new
        for name, t in kept.items():
            if name != victim.name:
                assert now[name] == t, f"{name} was recomputed"
    assert _max_diff(_chunks(one), _chunks(two)) <= 1e-12


@pytest.mark.slow
def test_sweep_two_processes_equal_one(tmp_path):
    from tests.test_sweep import tiny_data

    d = tiny_data()
    d["scenario"]["samples"] = 3
    d["chunk_size"] = 1  # 2 chunks per group: one per process (experiments.launch.share)
    d["output"].update(figures=False)
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(yaml.safe_dump(d, sort_keys=False))
    outs = {}
    for procs in ("1", "2"):
        out, tmp = tmp_path / f"p{procs}", tmp_path / f"tmp{procs}"
        r = _npgmv("sweep", str(cfg), "--out", str(out), "--processes", procs, tmpdir=tmp)
        assert r.returncode == 0, r.stderr[-3000:]
        # a clean launch removes its workers' log folder (kept only when a worker failed)
        assert not [p.name for p in tmp.glob("npgmv-workers-*")], procs
        outs[procs] = json.loads((out / "metrics.json").read_text())
    a, b = outs["1"]["points"], outs["2"]["points"]
    assert len(a) == len(b) == 4
    for x, y in zip(a, b, strict=True):
        assert (x["point"], x["controller"]) == (y["point"], y["controller"])
        # whole chunks per process, the single process's shapes: the same bits
        assert abs(x["objective"] - y["objective"]) <= 1e-12 * max(1.0, abs(x["objective"]))
    assert len({round(x["objective"], 12) for x in a}) > 1


def test_validating_the_shipped_configs_does_not_start_jax(tmp_path):
    """``--processes N`` needs JAX not started in the command's process until the workers join:
    loading every shipped config (configs/, examples/), the run's size estimate, and building
    every registered plant (``lti`` with the README's matrices) leave JAX's backend unstarted.
    (The quadruple tank's build and the own-plant example once made JAX arrays there, and
    ``--processes 2`` was refused for them; the size estimate made one for every plant.)"""
    script = r"""
import json, sys
from pathlib import Path
from experiments.config import load_config
from experiments.execution import estimate_run
from experiments.launch import jax_started
from npgmv_jax.plants import get_plant, plant_names
started = []
files = sorted(Path("configs").glob("*.yaml")) + sorted(Path("examples").glob("*/*.yaml"))
for f in files:
    c = load_config(f, "auto")
    if c.kind == "run":
        estimate_run(c)
    if jax_started():
        started.append(str(f))
lti = {"A": [[0, 1], [-2, -0.5]], "B": [[0], [1]], "C": [[1, 0]], "continuous": True}
for name in plant_names():
    spec = get_plant(name)
    spec.build(spec.params(**(lti if name == "lti" else {})))
    if jax_started():
        started.append(name)
print("STARTED " + json.dumps([len(files), started]))
"""
    env = subprocess_env()
    env["PYTHONPATH"] = str(ROOT)
    r = subprocess.run([PY, "-c", script], cwd=ROOT, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    n, started = json.loads(r.stdout.split("STARTED ")[-1])
    assert n >= 10 and started == [], started


def test_processes_validation_names_the_field(tmp_path, capsys):
    cfg = _tiny_run(tmp_path)
    for bad in ("0", "two", "-1"):
        with pytest.raises(SystemExit) as e:
            cli.main(["run", str(cfg), "--out", str(tmp_path / f"o{bad}"), "--processes", bad])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert "execution.processes" in err and "expected 'auto' or an int >= 1" in err, err
        assert not (tmp_path / f"o{bad}").exists()
    with pytest.raises(SystemExit) as e:
        cli.main(["run", str(cfg), "--out", str(tmp_path / "od"), "--processes", "2",
                  "--devices", "2"])  # fmt: skip
    assert e.value.code == 2
    assert "execution.processes" in capsys.readouterr().err


@pytest.mark.slow
def test_processes_2_once_jax_runs_here_delegates_every_rank(tmp_path, capfd):
    """With JAX already running in the command's process (here: the test session; on the command
    line: a plant factory that makes JAX arrays when the config is validated), this process can
    no longer join ``jax.distributed``: every rank, 0 included, runs as a worker process and
    this one waits (``ScaleOut.delegated``). The results equal the one-process run's to 1e-12;
    rank 0's summary reaches this process's terminal. (It used to be refused.)"""
    import jax

    jax.devices()
    cfg = _tiny_run(tmp_path)
    one, two = tmp_path / "one", tmp_path / "two"
    assert cli.main(["run", str(cfg), "--out", str(one), "--processes", "1"]) == 0
    capfd.readouterr()
    assert cli.main(["run", str(cfg), "--out", str(two), "--processes", "2"]) == 0
    out, err = capfd.readouterr()  # file descriptors: the rank-0 worker writes to them too
    assert "2 processes" in err and f"results in {two}" in out, (out, err)
    assert json.loads((two / "metrics.json").read_text())["execution"]["processes"] == 2
    assert _max_diff(_chunks(one), _chunks(two)) <= 1e-12


def test_auto_picks_one_process_for_small_runs(tmp_path):
    d = yaml.safe_load(_tiny_run(tmp_path).read_text())
    exe = validate_config(d, "run").execution
    assert exe.processes == "auto"
    assert resolve_processes(exe, 0) == 1
    assert resolve_processes(exe, AUTO_MIN_SAMPLE_STEPS - 1) == 1
    n = len(os.sched_getaffinity(0))
    assert resolve_processes(exe, AUTO_MIN_SAMPLE_STEPS) == (n if n > 1 else 1)
    d["execution"] = {"processes": 3}
    assert resolve_processes(validate_config(d, "run").execution, 0) == 3
    d["execution"] = {"processes": "auto", "host_devices": 2}
    assert resolve_processes(validate_config(d, "run").execution, 10**9) == 1
    d["execution"] = {"processes": 2, "distributed": None, "pin": "maybe"}
    with pytest.raises(ConfigError, match="execution.pin"):
        validate_config(d, "run")


@pytest.mark.slow
def test_study_benchmark_splits_the_samples_over_pinned_workers(tmp_path):
    """``benchmarks/bench_study.py`` (the study controllers' throughput, 1 vs P processes): the
    two pinned workers together roll out exactly the samples of the one-process measurement (the
    same Monte-Carlo arms and noise keys as ``npgmv run``: mean RMS equal to 1e-12), finite."""
    from benchmarks import bench_study

    cfg = str(_tiny_run(tmp_path, samples=4))
    one = bench_study.measure(ROOT, cfg, "npgmv", samples=4, processes=1, pinned=False, repeats=1)
    two = bench_study.measure(ROOT, cfg, "npgmv", samples=4, processes=2, pinned=True, repeats=1)
    assert one["api"] == two["api"] == "current" and one["finite"] and two["finite"]
    assert one["steps"] == two["steps"] == 30 and one["sps"] > 0 and two["sps"] > 0
    np.testing.assert_allclose(two["mean_rms_rad"], one["mean_rms_rad"], rtol=1e-12, atol=0)
    assert min(one["mean_rms_rad"]) > 0
