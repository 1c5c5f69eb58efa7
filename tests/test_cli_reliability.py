"""The CLI's process and file behaviour (issue 12, items 1-4 and 7): unusable output folders,
non-empty folders, SIGINT/SIGTERM, runs too big for the machine.

The command's work is replaced by a recording fake where only the CLI is under test; the
interruption tests run the real ``npgmv run`` / ``npgmv tune`` in a subprocess (slow).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
import yaml
from helpers import subprocess_env

from experiments import cli, execution, io

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


def run_cli(argv, capsys):
    """``(exit code, stdout, stderr)`` of ``npgmv argv`` in this process."""
    try:
        code = cli.main(argv)
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def fake_run(monkeypatch):
    """``experiments.run.run_study`` replaced by a recorder (nothing is built or compiled)."""
    calls = []
    fake = types.ModuleType("experiments.run")

    def run_study(config, out, samples=None, seed=None, resume=False):
        calls.append({"config": config, "out": Path(out), "resume": resume})
        (Path(out) / "metrics.json").write_text("{}")
        return None

    fake.run_study = run_study
    monkeypatch.setitem(sys.modules, "experiments.run", fake)
    return calls


def one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert "Traceback" not in err and len(lines) == 1, err
    assert lines[0].startswith("npgmv: error: "), err
    return lines[0]


# ---------------------------------------------------------------------------------------------
# Items 1, 2: output folders


def test_unusable_out_folders_exit_2_before_anything_runs(tmp_path, capsys, fake_run):
    afile = tmp_path / "afile"
    afile.write_text("x")
    cfg = str(CONFIGS / "robot_arm.yaml")
    cases = {
        "/proc/npgmv-x": "cannot write there",
        str(afile / "sub"): "cannot write there (Not a directory)",
        str(afile): "exists and is not a folder",
    }
    for out, msg in cases.items():
        code, _, err = run_cli(["run", cfg, "--out", out], capsys)
        line = one_error_line(err)
        assert code == 2 and msg in line and out in line, line
    assert fake_run == []  # nothing was run (so nothing compiled)


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_out_folder_exits_2(tmp_path, capsys, fake_run):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        code, _, err = run_cli(["run", str(CONFIGS / "robot_arm.yaml"), "--out", str(ro)], capsys)
    finally:
        ro.chmod(0o700)
    assert code == 2 and "cannot write there (Permission denied)" in one_error_line(err)


def test_bench_out_existing_file_exits_2(tmp_path, capsys, monkeypatch):
    calls = []
    fake = types.ModuleType("benchmarks.run")
    fake.main = lambda out, quick, resume: calls.append((out, quick, resume))
    monkeypatch.setitem(sys.modules, "benchmarks.run", fake)
    afile = tmp_path / "afile"
    afile.write_text("x")
    code, _, err = run_cli(["bench", "--quick", "--out", str(afile)], capsys)
    assert code == 2 and "exists and is not a folder" in one_error_line(err) and calls == []
    assert run_cli(["bench", "--quick", "--out", str(tmp_path / "b")], capsys)[0] == 0
    (tmp_path / "b" / "bench_partial.json").write_text("{}")
    code, _, err = run_cli(["bench", "--quick", "--out", str(tmp_path / "b")], capsys)
    assert code == 2 and "is not empty" in one_error_line(err)
    assert run_cli(["bench", "--quick", "--out", str(tmp_path / "b"), "--resume"], capsys)[0] == 0
    assert calls[-1][2] is True


def test_proc_out_in_a_subprocess_is_one_line_and_exit_2():
    """The reproducer as typed: ``npgmv run configs/robot_arm.yaml --out /proc/x``."""
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "experiments.cli",
            "run",
            "configs/robot_arm.yaml",
            "--out",
            "/proc/x",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert r.returncode == 2, r.stderr
    assert "/proc/x: cannot write there" in one_error_line(r.stderr)


# ---------------------------------------------------------------------------------------------
# Item 4: a non-empty --out


def test_non_empty_out_is_refused_unless_resume_or_force(tmp_path, capsys, fake_run):
    cfg = str(CONFIGS / "robot_arm.yaml")
    out = tmp_path / "o"
    assert run_cli(["run", cfg, "--out", str(out)], capsys)[0] == 0
    assert fake_run[-1]["resume"] is False and (out / "config.yaml").is_file()
    # reused silently before: now refused, the folder untouched
    before = (out / "config.yaml").read_text()
    code, _, err = run_cli(["run", cfg, "--out", str(out), "--samples", "64"], capsys)
    line = one_error_line(err)
    assert code == 2 and "is not empty" in line and "--resume" in line and "--force" in line
    assert (out / "config.yaml").read_text() == before and len(fake_run) == 1
    # --resume with another config: refused, naming the field
    code, _, err = run_cli(["run", cfg, "--out", str(out), "--resume", "--samples", "64"], capsys)
    assert code == 2 and "the config differs" in err and "scenario.samples" in err
    # --resume with the same config: run_study(resume=True)
    assert run_cli(["run", cfg, "--out", str(out), "--resume"], capsys)[0] == 0
    assert fake_run[-1]["resume"] is True
    # --force: the old results are gone, the new config is written
    (out / "chunks").mkdir()
    (out / "chunks" / "old.npz").write_bytes(b"old")
    assert run_cli(["run", cfg, "--out", str(out), "--force", "--samples", "64"], capsys)[0] == 0
    assert not (out / "chunks").exists()
    assert yaml.safe_load((out / "config.yaml").read_text())["scenario"]["samples"] == 64
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o.cleared")]
    # both at once: argparse refuses (exit 2)
    code, _, err = run_cli(["run", cfg, "--out", str(out), "--force", "--resume"], capsys)
    assert code == 2 and "not allowed with argument" in err


def test_force_clears_only_npgmv_result_folders(tmp_path, capsys, fake_run, monkeypatch):
    cfg = str(CONFIGS / "robot_arm.yaml")
    mine = tmp_path / "thesis"
    mine.mkdir()
    (mine / "chapter1.tex").write_text("precious")
    code, _, err = run_cli(["run", cfg, "--out", str(mine), "--force"], capsys)
    assert code == 2 and "does not look like an npgmv run result" in one_error_line(err)
    assert (mine / "chapter1.tex").read_text() == "precious"
    # a result folder holding the config being run
    res = tmp_path / "res"
    assert run_cli(["run", cfg, "--out", str(res)], capsys)[0] == 0
    inner = res / "best.yaml"
    inner.write_text((CONFIGS / "robot_arm.yaml").read_text())
    code, _, err = run_cli(["run", str(inner), "--out", str(res), "--force"], capsys)
    assert code == 2 and "holds the config file" in one_error_line(err) and inner.is_file()
    # the current folder (or one above it)
    monkeypatch.chdir(res)
    code, _, err = run_cli(["run", cfg, "--out", str(res), "--force"], capsys)
    assert code == 2 and "the current folder" in one_error_line(err)
    monkeypatch.chdir(tmp_path)
    link = tmp_path / "link"
    link.symlink_to(res)
    code, _, err = run_cli(["run", cfg, "--out", str(link), "--force"], capsys)
    assert code == 2 and "symbolic link" in one_error_line(err) and (res / "config.yaml").exists()


def test_tune_and_sweep_take_force(tmp_path, capsys, monkeypatch):
    seen = []
    for mod, attr in (("experiments.tune", "run_tune"), ("experiments.sweep", "run_sweep")):
        fake = types.ModuleType(mod)
        setattr(fake, attr, lambda config, out, resume: seen.append(resume))
        fake.grid_points = lambda config: [{}]  # what launch.sweep_work reads of a sweep
        fake.evaluated_controllers = lambda config: ["npgmv"]
        monkeypatch.setitem(sys.modules, mod, fake)
    for command, name in (("tune", "tune_robot_arm.yaml"), ("sweep", "sweep_robot_arm.yaml")):
        out = tmp_path / command
        argv = [command, str(CONFIGS / name), "--out", str(out)]
        assert run_cli(argv, capsys)[0] == 0
        (out / "search").mkdir()
        assert run_cli(argv, capsys)[0] == 2
        assert run_cli([*argv, "--force"], capsys)[0] == 0 and not (out / "search").exists()
    assert seen == [False, False, False, False]


# ---------------------------------------------------------------------------------------------
# Item 7: memory and time before (and while) a run


def test_huge_sample_count_is_refused_before_anything_runs(tmp_path, capsys, fake_run, monkeypatch):
    """``--samples 10000000``: refused with the estimate and the number that fits, no folder left;
    the same study with fewer samples runs (with the work size said)."""
    monkeypatch.setattr(execution, "available_memory", lambda: 16 * execution.GIB)
    out = tmp_path / "big"
    # one process: with auto the count depends on whether JAX already ran in this test process
    argv = ["run", str(CONFIGS / "robot_arm_mc.yaml"), "--out", str(out), "--processes", "1"]
    from experiments import launch

    started = []
    real_scale_out = launch.ScaleOut
    monkeypatch.setattr(
        launch, "ScaleOut", lambda *a, **k: started.append(a) or real_scale_out(*a, **k)
    )
    code, _, err = run_cli([*argv, "--samples", "10000000"], capsys)
    assert started == []  # refused before any worker process could start
    line = one_error_line(err)
    assert code == 2 and "10000000 samples need about" in line and "16.0 GiB available" in line
    assert "samples.csv" in line and not out.exists() and fake_run == []
    fit = int(line.split("use at most about ")[1].split()[0])
    assert 100_000 < fit < 10_000_000
    code, _, err = run_cli([*argv, "--samples", str(fit // 2)], capsys)
    assert code == 0 and len(fake_run) == 1 and "sample-steps" in err


def test_memory_model_matches_the_samples_csv_it_predicts(tmp_path):
    """The largest term of the estimate, samples.csv built in memory, against tracemalloc's peak
    for the arm study's rows (within a factor 2 either way), and its size on disk (1.5x)."""
    import tracemalloc

    from experiments.config import load_config, plant_of
    from experiments.report import _samples_rows

    config = load_config(CONFIGS / "robot_arm_mc.yaml")
    S = 3000
    est = execution.estimate_run(config, S)
    plant = plant_of(config)
    rng = np.random.default_rng(0)
    drawn = {
        k: rng.random(S) for k in ("m1", "l1", "me", "de", "I1", "lc1", "Ie", "lce", "d1", "d2")
    }
    stats = {"rms_error": rng.random((S, 2)), "diverged": np.zeros(S, bool)}
    names = ("pd", "pd_limited", "npgmv", "npgmv_constrained")
    assert est["jobs"] == len(names)
    results = {n: {"samples": stats} for n in names}
    tracemalloc.start()
    try:
        io.write_csv(tmp_path / "samples.csv", _samples_rows(results, {"": drawn}, plant))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    model = est["parts"]["samples.csv"]
    assert 0.5 < model / peak < 2.0, (model, peak)
    disk = (tmp_path / "samples.csv").stat().st_size
    assert 1 / 1.5 < est["disk"] / disk < 1.5, (est["disk"], disk)


def test_chunk_timer_says_the_measured_time_left_once_per_job():
    import io as pyio

    buf = pyio.StringIO()
    t = execution.ChunkTimer(total_chunks=2 * 1000, chunk_size=64, warn_after=60.0, stream=buf)
    assert t.done("npgmv", 30.0) is None  # the first chunk compiles: not used
    eta = t.done("npgmv", 0.5)
    assert eta == pytest.approx(0.5 * 1998)
    t.done("npgmv", 0.5)
    assert buf.getvalue().count("npgmv: estimate:") == 1
    assert "0.50 s per 64-sample chunk of npgmv" in buf.getvalue() and "17 min" in buf.getvalue()
    t.done("pd", 10.0, computed=False)  # read back from a resumed run: no time
    assert buf.getvalue().count("npgmv: estimate:") == 1
    assert execution.fmt_seconds(15 * 3600) == "15.0 h"


# ---------------------------------------------------------------------------------------------
# Item 3: SIGINT / SIGTERM


def _mc_config(tmp_path) -> Path:
    """A short Monte-Carlo study (two controllers, 4 chunks each) from robot_arm_smooth.yaml."""
    d = yaml.safe_load((CONFIGS / "robot_arm_smooth.yaml").read_text())
    d["scenario"].update(duration=0.5, samples=8, mc_chunk=2)
    d["scenario"]["reference"]["waypoints"] = [
        [[0.0, 0.0], [0.1, 20.0]],
        [[0.0, 0.0], [0.2, -15.0]],
    ]
    d["controllers"].pop("npgmv_constrained")
    for f in ("apply_to", "limited_copies"):
        d["scenario"]["actuator"][f] = [
            x for x in d["scenario"]["actuator"][f] if x != "npgmv_constrained"
        ]
    d["scenario"]["actuator"]["limited_copies"] = []
    d["plant"]["uncertainty"] = {"m1": {"kind": "uniform_frac", "frac": 0.2}}
    d["output"].update(figures=False, trajectories=False)
    path = tmp_path / "mc.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def _start(argv, tmp_path) -> tuple[subprocess.Popen, Path]:
    """``npgmv argv`` in a subprocess with SIGINT at its default (a background pytest inherits
    "ignore SIGINT", which the CLI deliberately keeps)."""
    log = tmp_path / f"log-{time.time_ns()}.txt"
    boot = "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    boot += "os.execv(sys.executable, [sys.executable, '-m', 'experiments.cli', *sys.argv[1:]])"
    proc = subprocess.Popen(
        [sys.executable, "-c", boot, *argv],
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        cwd=ROOT,
        env=subprocess_env(),
    )
    return proc, log


def _wait_for(cond, proc, timeout=600):
    t0 = time.time()
    while not cond():
        assert proc.poll() is None, "the command ended before the interruption"
        assert time.time() - t0 < timeout
        time.sleep(0.05)


def _interrupt(proc, log, sig, expect):
    proc.send_signal(sig)
    rc = proc.wait(timeout=120)
    text = log.read_text()
    assert rc == expect, text[-3000:]
    for bad in ("Traceback", "Segmentation", "Fatal Python error", "Exception ignored"):
        assert bad not in text, text[-3000:]
    return text


@pytest.mark.slow
def test_sigint_during_run_keeps_the_chunks_and_resumes_to_the_same_result(tmp_path):
    from experiments.config import load_config
    from experiments.run import run_study

    cfg = _mc_config(tmp_path)
    out = tmp_path / "run"
    proc, log = _start(["run", str(cfg), "--out", str(out)], tmp_path)
    chunks = out / "chunks"
    _wait_for(lambda: chunks.is_dir() and any(chunks.glob("*.npz")), proc)
    text = _interrupt(proc, log, signal.SIGINT, 130)
    assert "npgmv: error: interrupted (SIGINT): the finished work is kept in" in text
    hint = text.split("continue with: ")[1].splitlines()[0]
    assert hint.endswith(f"--out {out} --resume") and str(cfg) in hint
    done = sorted(chunks.glob("*.npz"))
    assert 1 <= len(done) < 8 and not (out / "metrics.json").exists()
    for p in done:  # whole files (written atomically), no temporary left
        with np.load(p) as z:
            assert "_fingerprint" in z.files
    assert not [p for p in out.rglob(".*.tmp")]
    # the resume (as printed) finishes the job; same numbers as an uninterrupted run
    argv = hint.split()[1:]
    assert cli.main(argv) == 0
    resumed = io.read_json(out / "metrics.json")["controllers"]
    fresh = run_study(load_config(cfg), tmp_path / "fresh", progress=False)["controllers"]
    for key in ("pd", "npgmv"):
        for field in ("rms_error", "std_control", "diverged_fraction"):
            np.testing.assert_array_equal(resumed[key][field], fresh[key][field], err_msg=field)


@pytest.mark.slow
def test_sigterm_during_compile_exits_143(tmp_path):
    cfg = _mc_config(tmp_path)
    out = tmp_path / "term"
    proc, log = _start(["run", str(cfg), "--out", str(out)], tmp_path)
    _wait_for(lambda: "results in" in log.read_text(), proc)
    time.sleep(1.0)  # inside the first compilation
    text = _interrupt(proc, log, signal.SIGTERM, 143)
    assert "npgmv: error: interrupted (SIGTERM)" in text and "--resume" in text


def _tiny_tune(tmp_path) -> Path:
    """tests/test_tune.py's tiny tune, with 7 random candidates in chunks of 2 (a search long
    enough to be interrupted between chunks)."""
    from tests.test_tune import tiny_data

    data = tiny_data()
    axes = yaml.safe_load((CONFIGS / "tune_robot_arm_scales.yaml").read_text())["search"]
    data["search"].update(
        candidates={"kind": "random", "n": 7, "axes": axes["candidates"]["axes"]}, n_heldout=2
    )
    data["output"].update(figures=False)
    path = tmp_path / "tune.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


@pytest.mark.slow
def test_sigint_during_tune_keeps_the_search_chunks_and_resumes(tmp_path):
    from experiments.config import load_config
    from experiments.tune import run_tune

    cfg = _tiny_tune(tmp_path)
    out = tmp_path / "tune"
    proc, log = _start(["tune", str(cfg), "--out", str(out)], tmp_path)
    search = out / "search"
    _wait_for(lambda: search.is_dir() and any(p.is_file() for p in search.rglob("*")), proc)
    text = _interrupt(proc, log, signal.SIGINT, 130)
    hint = text.split("continue with: ")[1].splitlines()[0]
    assert not (out / "metrics.json").exists()
    assert cli.main(hint.split()[1:]) == 0
    resumed = io.read_json(out / "metrics.json")
    fresh = run_tune(load_config(cfg, "tune"), tmp_path / "fresh", progress=False)
    assert resumed["final_weights"] == io.to_jsonable(fresh["final_weights"])
    for side in ("start", "search_best"):
        assert resumed[side]["train"]["objective"] == fresh[side]["train"]["objective"]


def test_an_interrupt_dropped_in_a_gc_callback_is_raised_again(tmp_path):
    """Python runs a signal handler wherever the main thread is, also in a gc callback (JAX has
    one), where the exception is dropped ("Exception ignored"); the run then went on to the end.
    The CLI's watcher raises it again until it reaches the top."""
    script = tmp_path / "gc_drop.py"
    script.write_text(
        "import gc, os, signal, sys, time\n"
        "from experiments.signals import SignalGuard as _Signals, Interrupted\n"
        "s = _Signals(); s.install()\n"
        "fired = []\n"
        "def cb(phase, info):\n"
        "    if not fired:\n"
        "        fired.append(1)\n"
        "        os.kill(os.getpid(), signal.SIGTERM)\n"
        "        time.sleep(0.05)  # the handler runs here, inside the callback\n"
        "gc.callbacks.append(cb)\n"
        "t0 = time.time()\n"
        "try:\n"
        "    gc.collect()\n"
        "    print('after the gc callback', flush=True)\n"
        "    while time.time() - t0 < 20: time.sleep(0.01)\n"
        "    print('NOT INTERRUPTED')\n"
        "except Interrupted as e:\n"
        "    s.handled()\n"
        "    print(f'interrupted by {e.signum} after {time.time() - t0:.2f} s')\n"
    )
    r = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert "after the gc callback" in r.stdout, r.stdout + r.stderr  # it was dropped there
    assert f"interrupted by {int(signal.SIGTERM)}" in r.stdout, r.stdout + r.stderr
    assert "Exception ignored" not in r.stderr and float(r.stdout.split()[-2]) < 5.0


def test_resume_hint_keeps_the_options_and_replaces_out():
    cli._RUN.out = Path("/r/x y")
    try:
        hint = cli._resume_hint(["run", "c.yaml", "--out=/r/old", "--samples", "64", "--force"])
    finally:
        cli._RUN.__init__()
    assert hint == "npgmv run c.yaml --samples 64 --out '/r/x y' --resume"
