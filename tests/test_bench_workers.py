"""``npgmv bench``'s worker processes (``benchmarks.scaleout.spawn``): the latency section and the
scale-out measurement.

The latency section (benchmarks/latency.py) times the full and the lean step each in its own
closed loop, advanced in turn in blocks, unpinned here and pinned in a fresh worker process
pinned before JAX starts. One short row (N = 4, 60 samples: more than one block of each loop) checks the bookkeeping that
a figure depends on: the worker really ran on the one core asked for, both loops ran every
sample (the lean step's controls equal the full step's at the same sample, in both processes;
the worker's loop ends with the same tracking error as this process's), and every figure of the
table is there and positive. The scale-out measurement (benchmarks/scaleout.py) with two pinned
workers gives each its own core and half the batch.
"""

from __future__ import annotations

import os

import pytest

from benchmarks import latency


@pytest.mark.slow
def test_latency_row_pins_its_worker_and_compares_the_same_loop():
    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no CPU affinity on this platform")
    core = sorted(os.sched_getaffinity(0))[-1]
    calls = 60
    assert calls > latency.BLOCK  # the loops take turns at least once
    row = latency.latency_row(4, "float64", calls, True, core)
    assert row["pinned_cores"] == [core]
    assert row["calls"] == calls - 1
    for pre in ("", "pinned_"):
        assert row[f"{pre}lean_max_abs_u_diff"] <= 1e-9
    # the worker ran the same closed loop to its end: the same final tracking error
    err, err_pinned = row["final_abs_error"], row["pinned_final_abs_error"]
    assert err > 0.0 and abs(err - err_pinned) <= 1e-9 * max(1.0, err)
    for k in (
        "latency_median_us", "pinned_median_us", "lean_median_us", "lean_pinned_median_us",
        "dispatch_floor_median_us", "dispatch_floor_lean_pinned_median_us",
    ):  # fmt: skip
        assert row[k] > 0.0, k
    # the profile section starts from the unpinned loop's final state
    assert (4, "float64") in latency._STATES


@pytest.mark.slow
def test_scaleout_workers_split_the_batch_over_their_own_cores():
    from benchmarks.scaleout import measure
    from experiments.execution import cpu_count

    if cpu_count() < 2:
        pytest.skip("needs two cores")
    r = measure(4, "float64", 9, 5, processes=2, pinned=True, repeats=1)
    cores = [w["cores"] for w in r["workers"]]
    assert all(len(c) == 1 for c in cores) and cores[0] != cores[1]
    assert [w["samples"] for w in r["workers"]] == [4, 5]  # batch * i // P cuts
    assert all(w["finite"] for w in r["workers"]) and r["sps"] > 0
