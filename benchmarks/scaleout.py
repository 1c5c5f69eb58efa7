"""Pinned vs unpinned, one vs P processes: the batched arm rollout measured in worker processes.

Every configuration runs in fresh Python processes (the core a process may use and the number of
processes are fixed when JAX starts), all at once when there are several, each timing its part of
the batch after a barrier (files in a shared folder), so the figures of one call are side by side:

- ``unpinned``: one process on every core (XLA:CPU's intra-op pool splits each kernel);
- ``pinned``: one process pinned to one core (``os.sched_setaffinity`` before JAX starts);
- ``P pinned``: P independent processes, each pinned to its own core and given ``batch / P``
  samples (what ``execution.processes`` does for ``npgmv run``, less the final gather);
- ``P pinned, jax.distributed``: the same P processes joined by ``jax.distributed`` on localhost,
  the batch sharded over their devices and gathered to every process (the launch path of
  ``npgmv run --processes P``; its cost over the independent processes is the all-gather).

Throughput is ``batch x steps / wall`` with the wall of the slowest process (best of a few
repeats, after the compile). Entry points: :func:`measure` (one configuration),
:func:`scaleout_section` (the table of ``npgmv bench``). Run as
``python -m benchmarks.scaleout JSON`` it is one worker.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from experiments.execution import without_device_count

ROOT = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _barrier(folder: Path, name: str, n: int, timeout: float = 600.0) -> None:
    (folder / f"ready-{name}").write_text("1")
    t0 = time.monotonic()
    while len(list(folder.glob("ready-*"))) < n:
        if time.monotonic() - t0 > timeout:
            raise TimeoutError(f"barrier: {n} workers expected")
        time.sleep(0.01)


def _worker(spec: dict) -> dict:
    """One process of :func:`measure`: pin, start JAX, compile, wait for the others, time."""
    if spec.get("core") is not None:
        os.sched_setaffinity(0, {int(spec["core"])})
    t_start = time.perf_counter()
    import jax

    jax.config.update("jax_enable_x64", True)
    dist = spec.get("distributed")
    if dist:
        from npgmv_jax.sharding import initialize_distributed

        initialize_distributed(dist["coordinator"], dist["num_processes"], dist["process_id"])
    import dataclasses

    import numpy as np

    from benchmarks.scenario import Scenario, jax_setup, perturbed_thetas

    dt = {"float64": jax.numpy.float64, "float32": jax.numpy.float32}[spec["dtype"]]
    sc = Scenario(N=spec["N"], steps=spec["steps"])
    loop, _, cparams, sim, ref = jax_setup(sc, dt)
    lm = dataclasses.replace(loop, record="metrics")
    axes = (jax.tree_util.tree_map(lambda _: None, sim)._replace(theta=0), None, None, None)
    B, lo, hi = spec["batch"], spec["lo"], spec["hi"]
    thetas = perturbed_thetas(B, seed=B, dtype=dt)
    key = jax.random.PRNGKey(0)
    if dist:  # every process passes the whole batch; each places only its shards
        from npgmv_jax.sharding import sharded_batched

        f = sharded_batched(lm.rollout, axes)
        args = (sim._replace(theta=thetas), cparams, ref, key)
        run = lambda: f(*args).metrics.rms_error  # noqa: E731 - gathered NumPy
    else:
        part = jax.tree_util.tree_map(lambda a: a[lo:hi], thetas)
        f = jax.jit(jax.vmap(lm.rollout, in_axes=axes))
        args = (sim._replace(theta=part), cparams, ref, key)
        run = lambda: np.asarray(f(*args).metrics.rms_error)  # noqa: E731
    t0 = time.perf_counter()
    out = run()
    compile_s = time.perf_counter() - t0
    _barrier(Path(spec["folder"]), str(spec["rank"]), spec["n"])
    walls = []
    t_all = time.perf_counter()
    while len(walls) < spec["repeats"] or (time.perf_counter() - t_all < 1.0 and len(walls) < 5):
        t = time.perf_counter()
        out = run()
        walls.append(time.perf_counter() - t)
    return {
        "wall_s": min(walls),
        "compile_s": compile_s,
        "startup_s": t0 - t_start,
        "samples": int(np.shape(out)[0]),
        "finite": bool(np.all(np.isfinite(out))),
        "cores": sorted(os.sched_getaffinity(0)),
    }


def spawn(module: str, spec: dict) -> subprocess.Popen:
    """``python -m module JSON(spec)`` in this checkout (a fresh process: its core and JAX's
    start are its own), the XLA flags without a forced host device count, CPU only; its output
    piped (read it with :func:`collect`)."""
    env = dict(os.environ, XLA_FLAGS=without_device_count(os.environ.get("XLA_FLAGS", "")))
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("JAX_PLATFORMS", "cpu")
    return subprocess.Popen(
        [sys.executable, "-m", module, json.dumps(spec)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def collect(procs, tag: str, timeout: float) -> list[dict]:
    """The JSON each worker process printed on its last ``"<tag> "`` line, in order; a worker
    that failed or printed none raises (its stderr's tail); every worker is killed on the way
    out."""
    workers = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=timeout)
            lines = [ln for ln in out.splitlines() if ln.startswith(tag + " ")]
            if p.returncode != 0 or not lines:
                raise RuntimeError(f"{tag.lower()} worker failed ({p.returncode}): {err[-3000:]}")
            workers.append(json.loads(lines[-1][len(tag) + 1 :]))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    return workers


def measure(
    N: int,
    dtype: str,
    batch: int,
    steps: int,
    processes: int = 1,
    pinned: bool = True,
    distributed: bool = False,
    repeats: int = 2,
    timeout: float = 600.0,
) -> dict:
    """Throughput of ``batch`` samples x ``steps`` over ``processes`` fresh worker processes.

    Returns ``{"processes", "pinned", "distributed", "batch", "sps", "wall_s", "compile_s",
    "startup_s", "workers": [...]}`` (``sps`` = batch x steps / the slowest worker's wall).
    """
    from experiments.execution import cpu_count

    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if processes > max(1, cpu_count()):
        raise ValueError(f"processes: expected <= {cpu_count()} (the cores here), got {processes}")
    cuts = [batch * i // processes for i in range(processes + 1)]
    coord = f"127.0.0.1:{_free_port()}" if distributed else None
    with tempfile.TemporaryDirectory(prefix="npgmv-scaleout-") as folder:
        procs = []
        for r in range(processes):
            spec = {
                "N": N,
                "dtype": dtype,
                "batch": batch,
                "steps": steps,
                "lo": cuts[r],
                "hi": cuts[r + 1],
                "core": cores[r % len(cores)] if (pinned and cores) else None,
                "rank": r,
                "n": processes,
                "folder": folder,
                "repeats": repeats,
                "distributed": (
                    {"coordinator": coord, "num_processes": processes, "process_id": r}
                    if distributed
                    else None
                ),
            }
            procs.append(spawn("benchmarks.scaleout", spec))
        workers = collect(procs, "SCALEOUT", timeout)
    wall = max(w["wall_s"] for w in workers)
    return {
        "N": N,
        "dtype": dtype,
        "processes": processes,
        "pinned": pinned,
        "distributed": distributed,
        "batch": batch,
        "steps": steps,
        "sps": batch * steps / wall,
        "wall_s": wall,
        "compile_s": max(w["compile_s"] for w in workers),
        "startup_s": max(w["startup_s"] for w in workers),
        "workers": workers,
    }


_KINDS = {  # letter -> (processes: 1 or P, pinned, distributed, label)
    "u": (False, False, False, "1 process, unpinned"),
    "p": (False, True, False, "1 process, pinned"),
    "P": (True, True, False, "P processes, pinned"),
    "D": (True, True, True, "P processes, pinned, jax.distributed"),
}


def _n_kinds(kinds: str) -> int:
    """Configurations measured for a case's ``kinds`` on this machine (P = 1: no "P", "D")."""
    from experiments.execution import cpu_count

    return sum(1 for k in kinds if not (_KINDS[k][0] and cpu_count() < 2))


def scaleout_section(plan: dict, bar=None) -> list[dict]:
    """The rows of ``npgmv bench``'s scale-out table: for each ``(N, dtype, batch, kinds)`` of
    ``plan["scaleout_cases"]`` the configurations named by ``kinds`` (letters of ``_KINDS``:
    ``u`` one unpinned process, ``p`` one pinned, ``P`` one pinned process per core with
    ``batch / P`` samples each, ``D`` the same joined by ``jax.distributed``)."""
    from experiments.execution import cpu_count

    P = cpu_count()
    rows = []
    for N, dtype, batch, kinds in plan["scaleout_cases"]:
        for k in kinds:
            many, pinned, dist, label = _KINDS[k]
            if many and P < 2:
                continue
            r = measure(N, dtype, batch, plan["scaleout_steps"], P if many else 1, pinned, dist)
            r["label"] = label
            rows.append(r)
            if bar is not None:
                bar.update(1)
    return rows


def summary(res: dict) -> dict:
    """``bench.json``'s ``summary``: the best N = 10 float64 throughput of any section, the faster
    NumPy implementation of the comparison, their ratio and the fraction of peak."""
    cands = [
        (r["sps"], f"throughput batch {r['batch']}")
        for r in res.get("throughput", [])
        if r["N"] == 10 and r["dtype"] == "float64"
    ] + [
        (r["sps"], f"scale-out {r.get('label', '')} batch {r['batch']}")
        for r in res.get("scaleout", [])
        if r["N"] == 10 and r["dtype"] == "float64"
    ]
    best, where = max(cands) if cands else (None, None)
    np_best = max(
        (
            max(r["numpy_sps"], r.get("numpy_expm_lu_sps", 0.0))
            for r in res.get("compare", [])
            if r.get("N", 10) == 10 and "numpy_sps" in r
        ),
        default=None,
    )
    out = {
        "best_sps_n10_float64": best,
        "best_sps_n10_float64_from": where,
        "numpy_best_sps": np_best,
        "ratio_vs_numpy": best / np_best if best and np_best else None,
    }
    fl = res.get("flops", {}).get("10")
    peak = res.get("peak", {}).get("float64", {}).get("gflops")
    if best and fl and peak:
        out["fraction_of_peak_float64"] = fl["total"] * best / 1e9 / peak
    return out


def render_scaleout(res: dict) -> str:
    """Markdown: the scale-out table and the summary (appended to ``bench.md``)."""
    rows = res.get("scaleout", [])
    md = ["", "## Scale-out: pinned processes (fresh processes, timed at once)", ""]
    if rows:
        md += [
            "| N | dtype | batch | configuration | processes | sample-steps/s | vs 1 unpinned "
            "| fraction of peak | compile s | start s |",
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        base = {}
        for r in rows:
            if not r["pinned"] and r["processes"] == 1:
                base[(r["N"], r["dtype"], r["batch"])] = r["sps"]
        for r in rows:
            b = base.get((r["N"], r["dtype"], r["batch"]))
            fl = res.get("flops", {}).get(str(r["N"]))
            pk = res.get("peak", {}).get(r["dtype"], {}).get("gflops")
            frac = f"{fl['total'] * r['sps'] / 1e9 / pk:.1%}" if fl and pk else "-"
            ratio = f"{r['sps'] / b:.2f}x" if b else "-"
            md.append(
                f"| {r['N']} | {r['dtype']} | {r['batch']} | {r.get('label', '')} | "
                f"{r['processes']} | {r['sps']:,.0f} | "
                f"{ratio} | {frac} | "
                f"{r['compile_s']:.1f} | {r['startup_s']:.1f} |"
            )
    sm = res.get("summary", {})
    if sm.get("best_sps_n10_float64"):
        md += [
            "",
            f"Best N = 10 float64: {sm['best_sps_n10_float64']:,.0f} sample-steps/s "
            f"({sm['best_sps_n10_float64_from']}); NumPy (faster of two): "
            + (f"{sm['numpy_best_sps']:,.0f}" if sm.get("numpy_best_sps") else "-")
            + (f"; ratio {sm['ratio_vs_numpy']:.0f}x" if sm.get("ratio_vs_numpy") else "")
            + (
                f"; {sm['fraction_of_peak_float64']:.1%} of the float64 peak"
                if sm.get("fraction_of_peak_float64")
                else ""
            ),
        ]
    return "\n".join(md) + "\n"


if __name__ == "__main__":
    print("SCALEOUT " + json.dumps(_worker(json.loads(sys.argv[1]))), flush=True)
