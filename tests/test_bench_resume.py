"""``npgmv bench --resume``: finished sections survive an interrupted run (benchmarks/run.py).

The sections are replaced by cheap fakes (the real ones take minutes); what is checked is the
bookkeeping: each finished section is written to ``bench_partial.json`` at once, a resumed run
keeps those (same plan) and runs only the rest, and a different plan starts afresh.
"""

from __future__ import annotations

import json

import pytest

from benchmarks import run as br


@pytest.fixture
def fake_sections(monkeypatch):
    calls: list[str] = []
    state = {"fail": None}

    def make(name, value):
        def fn(*a, **k):
            calls.append(name)
            if state["fail"] == name:
                raise RuntimeError(f"interrupted in {name}")
            return value

        return fn

    thr = [{"N": 10, "dtype": "float64", "batch": 1, "sps": 1.0}]
    monkeypatch.setattr(br, "peak_matmul", make("peak", {"float64": {"gflops": 1.0}}))
    monkeypatch.setattr(br, "latency_section", make("latency", []))
    monkeypatch.setattr(br, "compare_section", make("compare", []))
    monkeypatch.setattr(br, "throughput_section", make("throughput", thr))
    monkeypatch.setattr(br.bc, "run", make("constrained", {"rows": []}))
    monkeypatch.setattr(br, "profile_section", make("profile", []))
    monkeypatch.setattr(br, "scaling_section", make("scaling", {"vs_N": [], "vs_state": []}))
    monkeypatch.setattr(br, "memory_section", make("memory", {"peak_rss_mib": 1.0}))
    monkeypatch.setattr(br, "scaleout_section", make("scaleout", []))
    monkeypatch.setattr(br, "render_scaleout", lambda res: "")
    monkeypatch.setattr(br, "render_markdown", lambda res: "# bench\n")
    monkeypatch.setattr(br.bc, "render_markdown", lambda res, **k: "# constrained\n")
    monkeypatch.setattr(br, "plot_scaling", lambda res, path: None)
    return calls, state


def test_interrupted_bench_resumes_from_finished_sections(fake_sections, tmp_path):
    calls, state = fake_sections
    state["fail"] = "throughput"
    with pytest.raises(RuntimeError, match="interrupted in throughput"):
        br.main(tmp_path, quick=True)
    part = json.loads((tmp_path / br.PARTIAL).read_text())
    assert sorted(part["sections"]) == ["compare", "latency", "peak"]
    assert not (tmp_path / "bench.json").exists()
    calls.clear()
    state["fail"] = None
    res = br.main(tmp_path, quick=True, resume=True)
    assert calls == ["throughput", "constrained", "profile", "scaling", "memory", "scaleout"]
    assert res["resumed_sections"] == ["compare", "latency", "peak"]
    saved = json.loads((tmp_path / "bench.json").read_text())
    assert saved["peak"] == {"float64": {"gflops": 1.0}} and saved["memory"]["peak_rss_mib"] == 1.0
    # a different plan (full instead of quick) does not reuse the quick sections
    calls.clear()
    br.main(tmp_path, quick=False, resume=True)
    assert calls[0] == "peak" and len(calls) == 9


def test_study_benchmark_checks_its_options_and_resumes(tmp_path, monkeypatch, capsys):
    """``benchmarks/bench_study.py``: a bad option exits 2 naming it (no traceback); the rows are
    written after every measurement, and ``--resume`` measures only the rows not yet there."""
    from benchmarks import bench_study

    for argv, name in (
        (["--samples", "0"], "--samples"),
        (["--layouts", "0,7"], "--layouts"),
        (["--base", str(tmp_path)], "--base"),
        (["--config", "nope.yaml"], "--config"),
    ):
        with pytest.raises(SystemExit) as e:
            bench_study.main(argv + ["--out", str(tmp_path / "o")])
        assert e.value.code == 2 and name in capsys.readouterr().err
    calls = []

    def row(sps):
        return {"sps": sps, "wall_s": 1.0, "compile_s": 0.1, "steps": 800,
                "mean_rms_rad": [0.01, 0.02], "finite": True, "api": "current"}  # fmt: skip

    def interrupted(root, cfg, controller, samples, processes, pinned, repeats=3):
        calls.append(pinned)
        if len(calls) == 2:
            raise KeyboardInterrupt  # interrupted after one finished measurement
        return row(1000.0)

    monkeypatch.setattr(bench_study, "measure", interrupted)
    argv = ["--controllers", "npgmv", "--layouts", "0,1", "--samples", "4", "--out", str(tmp_path)]
    with pytest.raises(KeyboardInterrupt):
        bench_study.main(argv)
    kept = json.loads((tmp_path / "bench_study.json").read_text())["rows"]
    assert [(r["layout"], r["sps"]) for r in kept] == [("1 process, unpinned", 1000.0)]
    resumed = []

    def rest(root, cfg, controller, samples, processes, pinned, repeats=3):
        resumed.append(pinned)
        return row(5.0)

    monkeypatch.setattr(bench_study, "measure", rest)
    res = bench_study.main(argv + ["--resume"])
    assert resumed == [True]  # only the pinned layout was measured again
    assert [(r["layout"], r["sps"]) for r in res["rows"]] == [
        ("1 process, unpinned", 1000.0),
        ("1 process, pinned", 5.0),
    ]
