"""``npgmv tune`` over local worker processes (``--processes``; experiments/launch.py).

One check, two subprocess launches (``jax.distributed`` must start before JAX does, so the real
``npgmv`` runs in a subprocess): test_tune's tiny tune (5 candidates in 3 search chunks of 2,
3 train / held-out / validation samples, 2 refinement steps) with ``search.rollout_batch = 4``, so
that a search chunk (6 rollouts) is 2 batches and a refinement step's evaluation (9 rollouts) is
3 (the last round of two processes has a spare one). It runs once with one process; then a copy
of that folder loses search chunks 1 and 2, the refinement and the report and is resumed with
two processes. Every batch of rollouts is computed whole by one process with the single
process's batch shape and all-gathered (:func:`experiments.launch.share`), so the resumed run
must reproduce the one-process run bit for bit: the recomputed chunk files, every objective in
``metrics.json``, ``results.csv`` and ``best.yaml`` (but its ``execution``, as given); the kept chunk must not be recomputed
(resume after changing the process count).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from tests.test_processes import _npgmv

SKIP = {"timings_s", "cpu_s", "wall_time_s", "elapsed_s", "wall_time", "execution"}


def _floats(a, b, path="") -> float:
    """Largest absolute difference of two JSON trees' floats; other leaves must be equal."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) - SKIP == set(b) - SKIP, path
        return max([_floats(a[k], b[k], f"{path}.{k}") for k in a if k not in SKIP], default=0.0)
    if isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), path
        return max(
            [_floats(x, y, f"{path}[{i}]") for i, (x, y) in enumerate(zip(a, b, strict=True))],
            default=0.0,
        )
    if isinstance(a, float) and isinstance(b, float):
        return 0.0 if a == b or (a != a and b != b) else abs(a - b)
    assert a == b, (path, a, b)
    return 0.0


def _err(r) -> str:
    """The stderr of a failed command from its first traceback (else its tail)."""
    i = r.stderr.find("Traceback")
    return r.stderr[i : i + 4000] if i >= 0 else r.stderr[-4000:]


def _chunk(p: Path) -> dict[str, np.ndarray]:
    with np.load(p) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.slow
def test_tune_two_processes_equal_one_and_resume_across_counts(tmp_path):
    from tests.test_tune import tiny_data

    d = tiny_data()
    d["search"]["rollout_batch"] = 4
    d["output"]["figures"] = False
    cfg = tmp_path / "tune.yaml"
    cfg.write_text(yaml.safe_dump(d, sort_keys=False))
    one, two = tmp_path / "one", tmp_path / "two"
    r1 = _npgmv("tune", str(cfg), "--out", str(one), "--processes", "1", timeout=900)
    assert r1.returncode == 0, _err(r1)
    m1 = json.loads((one / "metrics.json").read_text())
    assert m1["execution"]["processes"] == 1
    chunks = sorted((one / "search").glob("chunk_*.npz"))
    assert len(chunks) == 3  # 4 grid candidates + the start, chunks of 2
    # a partial run: chunk 0 of the search kept, the rest of the work lost
    shutil.copytree(one, two)
    for name in ("chunk_00001.npz", "chunk_00002.npz"):
        (two / "search" / name).unlink()
    for name in ("refine", "report"):
        shutil.rmtree(two / name)
    for name in ("metrics.json", "results.csv", "best.yaml"):
        (two / name).unlink()
    kept = (two / "search" / "chunk_00000.npz").stat().st_mtime_ns
    r2 = _npgmv("tune", str(cfg), "--out", str(two), "--resume", "--processes", "2", timeout=900)
    assert r2.returncode == 0, _err(r2)
    assert "2 processes" in r2.stderr
    assert (two / "search" / "chunk_00000.npz").stat().st_mtime_ns == kept  # not recomputed
    m2 = json.loads((two / "metrics.json").read_text())
    assert m2["execution"]["processes"] == 2
    for p in chunks:  # the chunks the two processes computed: the same bits
        a, b = _chunk(p), _chunk(two / "search" / p.name)
        assert a.keys() == b.keys()
        for k in a:
            assert np.array_equal(a[k], b[k], equal_nan=a[k].dtype.kind == "f"), (p.name, k)
    assert _floats(m1, m2) <= 1e-12
    assert m1["final"] == m2["final"] and m1["final_weights"] == m2["final_weights"]
    assert (one / "results.csv").read_text() == (two / "results.csv").read_text()
    b1, b2 = (yaml.safe_load((d / "best.yaml").read_text()) for d in (one, two))
    assert b1.pop("execution")["processes"] == 1 and b2.pop("execution")["processes"] == 2
    assert b1 == b2  # and no coordinator of the launch in best.yaml (execution as given)
    # the comparison is not between constants: the refinement moved (its steps differ)
    steps = [s["train"]["objective"] for s in m1["refined"][0]["steps"]]
    assert len(set(steps)) == len(steps) == 3, steps


def test_tune_work_sets_auto(monkeypatch):
    """``auto`` runs a tune in one process (measured slower with two: the refinement's gradient is
    not split); the size rule it would use otherwise: the tiny tune stays below the threshold, the
    smooth arm tune (N = 40: 23 PD candidates + the start on 16 train samples, 6 refinement steps
    on 48 samples, 300 steps each, weighted N / 10 = 4) is above it."""
    from experiments import launch
    from experiments.config import load_config, validate_config
    from experiments.launch import AUTO_MIN_SAMPLE_STEPS, resolve_processes, tune_work
    from tests.test_tune import tiny_data

    tiny = validate_config(tiny_data(), "tune")
    arm = load_config(
        Path(__file__).resolve().parents[1] / "configs" / "tune_robot_arm_smooth.yaml", kind="tune"
    )
    assert resolve_processes(arm.execution, tune_work(arm)) == 1
    monkeypatch.setattr(launch, "TUNE_AUTO_SPLITS", True)
    assert tune_work(tiny) < AUTO_MIN_SAMPLE_STEPS
    assert resolve_processes(tiny.execution, tune_work(tiny)) == 1
    # (23 generated + 1) x 16 + 6 x (16 + 16 + 16) = 672 rollouts of 300 steps, x 4
    assert tune_work(arm) == 672 * 300 * 4
    n = len(os.sched_getaffinity(0))
    assert resolve_processes(arm.execution, tune_work(arm)) == (n if n > 1 else 1)
