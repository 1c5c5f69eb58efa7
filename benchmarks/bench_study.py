"""The study's controllers: Monte-Carlo throughput of their closed loops, side by side.

For each controller of a study config (default: ``npgmv`` and ``npgmv_constrained`` of
``configs/robot_arm_smooth.yaml`` — N = 40, 14 moves, the unconstrained Riccati step and the
rate-constrained QP step) the metrics-only rollout over ``--samples`` Monte-Carlo arms is timed
in fresh worker processes (compile excluded, best of ``--repeats``), in three layouts:

- ``1 process, unpinned``: one process on every core (how the code before the pinned-process
  layout ran a study);
- ``1 process, pinned``: one process on one core;
- ``P processes, pinned``: one process per core, each with ``samples / P`` arms, all timed at
  once after a barrier (what ``npgmv run`` does for a large Monte-Carlo run,
  ``execution.processes: auto``), throughput with the slowest worker's wall.

``--base PATH`` runs the same measurement on another checkout of this project (e.g. a worktree
of an older commit, ``git worktree add ../base <commit>``) in the same run, alternating with this
one, so the ratio is side by side. The worker knows the current API and the two-link-arm API of
the earlier rounds (``experiments.robot_arm``, up to commit e69bf80).

    python -m benchmarks.bench_study [--config configs/robot_arm_smooth.yaml] [--samples 64]
        [--base ../base] [--rounds 2] [--out bench_study] [--resume]

Prints a line per measurement and a table; writes ``bench_study.json`` (after every measurement,
atomically: ``--resume`` keeps the rows of an interrupted run with the same settings) and
``bench_study.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LAYOUTS = (  # (label, processes: "1" or "P", pinned)
    ("1 process, unpinned", "1", False),
    ("1 process, pinned", "1", True),
    ("P processes, pinned", "P", True),
)


def _rollout_current(config: str, name: str, lo: int, hi: int, samples: int):
    """Today's API: the study's own builders (what ``npgmv run`` times per chunk)."""
    import jax

    from experiments.build import build_study, closed_loop, draw_samples, sim_params_for
    from experiments.config import load_config
    from tuning.uncertainty import noise_keys

    cfg = load_config(config)
    study = build_study(cfg, keys=[name])
    k_theta, k_noise = jax.random.split(jax.random.PRNGKey(cfg.seed))  # as experiments.run
    drawn, _ = draw_samples(cfg, samples, k_theta)
    b = study.controllers[name]
    limited = name in set(cfg.scenario.actuator.apply_to)
    loop = closed_loop(study.plant, b.ctrl, cfg.scenario, study.steps, "metrics")
    base = sim_params_for(study.plant, cfg.scenario, study.theta_nom, limited)
    part = jax.tree_util.tree_map(lambda a: a[lo:hi], drawn.theta)
    keys = noise_keys(k_noise, samples)[lo:hi]
    return loop, base, part, b.params, study.reference, keys, study.steps


def _rollout_e69bf80(config: str, name: str, lo: int, hi: int, samples: int):
    """The two-link-arm API of the earlier rounds (``experiments.robot_arm``)."""
    import jax

    from experiments import robot_arm as ra
    from experiments.config import load_config
    from tuning.uncertainty import noise_keys, sample_params

    cfg = load_config(config)
    scn = cfg.scenario
    steps = int(round(scn.duration / scn.Ts))
    theta_nom = ra.arm_theta(cfg.plant.params)
    spec, nom_true = ra._uncertainty_spec(cfg.plant, theta_nom)
    k_theta, k_noise = jax.random.split(jax.random.PRNGKey(cfg.seed))
    thetas = sample_params(nom_true, spec, k_theta, samples)
    keys = noise_keys(k_noise, samples)[lo:hi]
    ctrl, cparams, _ = ra.build_npgmv(cfg.controllers[name], scn, theta_nom)
    ref = ra.reference_signal(scn, steps + ctrl.preview_length + 1)
    loop = ra._loop_for(ctrl, scn, steps, "metrics", scn.actuator.inform_controller)
    limited = name in set(scn.actuator.apply_to)
    base = ra._sim_for(scn, theta_nom, limited)
    part = jax.tree_util.tree_map(lambda a: a[lo:hi], thetas)
    return loop, base, part, cparams, ref, keys, steps


def _worker(spec: dict) -> dict:
    """One worker process: pin, build, compile, wait for the others, time."""
    if spec["core"] is not None:
        os.sched_setaffinity(0, {int(spec["core"])})
    import importlib.util

    if importlib.util.find_spec("experiments.execution") is not None:
        from experiments import execution

        if hasattr(execution, "use_fast_compile"):  # the CLI's compile settings, where known
            execution.use_fast_compile()
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    old = importlib.util.find_spec("experiments.robot_arm") is not None
    build = _rollout_e69bf80 if old else _rollout_current
    loop, base, part, cparams, ref, keys, steps = build(
        spec["config"], spec["controller"], spec["lo"], spec["hi"], spec["samples"]
    )
    axes = jax.tree_util.tree_map(lambda _: None, base)._replace(
        theta=jax.tree_util.tree_map(lambda _: 0, base.theta)
    )
    f = jax.jit(jax.vmap(loop.rollout, in_axes=(axes, None, None, 0)))
    sim = base._replace(theta=part)
    ref = jnp.asarray(ref)

    def run():
        return np.asarray(f(sim, cparams, ref, keys).metrics.rms_error)

    t0 = time.perf_counter()
    out = run()
    compile_s = time.perf_counter() - t0
    # barrier and timing as in benchmarks/scaleout.py's worker, written out here: this worker may
    # run against another checkout's packages, where that module is missing or different
    folder = Path(spec["folder"])
    (folder / f"ready-{spec['rank']}").write_text("1")
    while len(list(folder.glob("ready-*"))) < spec["n"]:
        time.sleep(0.01)
    walls = []
    for _ in range(spec["repeats"]):
        t = time.perf_counter()
        out = run()
        walls.append(time.perf_counter() - t)
    return {
        "wall_s": min(walls),
        "compile_s": compile_s,
        "samples": int(out.shape[0]),
        "steps": int(steps),
        "mean_rms": [float(v) for v in np.mean(out, axis=0)],
        "finite": bool(np.all(np.isfinite(out))),
        "api": "e69bf80" if old else "current",
    }


def measure(checkout: Path, config: str, controller: str, samples: int, processes: int,
            pinned: bool, repeats: int = 3, timeout: float = 900.0) -> dict:  # fmt: skip
    """Throughput (sample-steps/s) of ``controller``'s rollout over ``samples`` arms in
    ``processes`` fresh workers run from ``checkout`` (its own packages first on the path)."""
    from benchmarks.scaleout import collect  # here: a worker runs in the other checkout

    cores = sorted(os.sched_getaffinity(0))
    cuts = [samples * i // processes for i in range(processes + 1)]
    env = dict(os.environ, PYTHONPATH=str(checkout), JAX_PLATFORMS="cpu")
    with tempfile.TemporaryDirectory(prefix="npgmv-bench-study-") as folder:
        procs = []
        for r in range(processes):
            spec = {
                "config": config, "controller": controller, "samples": samples,
                "lo": cuts[r], "hi": cuts[r + 1], "rank": r, "n": processes,
                "core": cores[r % len(cores)] if pinned else None,
                "folder": folder, "repeats": repeats,
            }  # fmt: skip
            procs.append(
                subprocess.Popen(
                    [sys.executable, str(Path(__file__).resolve()), "--worker", json.dumps(spec)],
                    cwd=checkout,
                    env=env,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )  # fmt: skip
            )
        workers = collect(procs, "STUDY", timeout)
    wall = max(w["wall_s"] for w in workers)
    steps = workers[0]["steps"]
    n = sum(w["samples"] for w in workers)
    rms = [sum(w["mean_rms"][j] * w["samples"] for w in workers) / n for j in range(2)]
    return {
        "sps": samples * steps / wall,
        "wall_s": wall,
        "compile_s": max(w["compile_s"] for w in workers),
        "steps": steps,
        "mean_rms_rad": rms,
        "finite": all(w["finite"] for w in workers),
        "api": workers[0]["api"],
    }


def _render(rows: list[dict], base: bool) -> str:
    md = [
        "| controller | layout | code | sample-steps/s | vs this code, 1 unpinned | "
        + ("vs base, same layout | vs base, 1 unpinned | " if base else "")
        + "mean RMS q1, q2 [rad] |",
        "|---|---|---|---|---|" + ("---|---|" if base else "") + "---|",
    ]
    best = {}
    for r in rows:  # the best of the rounds per (controller, layout, code)
        k = (r["controller"], r["layout"], r["code"])
        if k not in best or r["sps"] > best[k]["sps"]:
            best[k] = r
    for (c, lay, code), r in best.items():
        ref = best.get((c, LAYOUTS[0][0], "this"))
        cells = [c, lay, code, f"{r['sps']:,.0f}", f"{r['sps'] / ref['sps']:.2f}x" if ref else "-"]
        if base:
            same = best.get((c, lay, "base"))
            b1 = best.get((c, LAYOUTS[0][0], "base"))
            cells += [f"{r['sps'] / same['sps']:.2f}x" if same else "-",
                      f"{r['sps'] / b1['sps']:.2f}x" if b1 else "-"]  # fmt: skip
        cells.append(", ".join(f"{v:.4f}" for v in r["mean_rms_rad"]))
        md.append("| " + " | ".join(cells) + " |")
    return "\n".join(md) + "\n"


def _args(argv):
    """The command line, checked: one clear error naming the option (argparse exits 2)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/robot_arm_smooth.yaml")
    ap.add_argument("--base-config", default=None, help="the config for --base (default: --config)")
    ap.add_argument("--controllers", default="npgmv,npgmv_constrained")
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=1, help="alternating rounds (this / base)")
    ap.add_argument("--base", type=Path, default=None, help="another checkout, timed alternately")
    ap.add_argument("--layouts", default="0,1,2", help="indices into the layouts (see docstring)")
    ap.add_argument("--out", type=Path, default=Path("bench_study"))
    ap.add_argument("--resume", action="store_true", help="keep the rows already in --out")
    args = ap.parse_args(argv)
    from experiments.execution import cpu_count

    args.P = max(1, cpu_count())
    for name in ("samples", "repeats", "rounds"):
        if getattr(args, name) < 1:
            ap.error(f"--{name}: expected an int >= 1, got {getattr(args, name)}")
    if args.samples < args.P:
        ap.error(f"--samples: expected >= {args.P} (one per process), got {args.samples}")
    if not all(i.strip() in ("0", "1", "2") for i in args.layouts.split(",")):
        ap.error(f"--layouts: expected indices 0, 1, 2 separated by commas, got {args.layouts!r}")
    if args.base is not None and not (args.base / "npgmv_jax").is_dir():
        ap.error(f"--base: expected a checkout of this project (with npgmv_jax/), got {args.base}")
    for opt, cfg in (("--config", args.config), ("--base-config", args.base_config)):
        root = args.base if opt == "--base-config" else ROOT
        if cfg is not None and not (root / cfg).is_file() and not Path(cfg).is_file():
            ap.error(f"{opt}: expected a study config file, got {cfg!r}")
    return args


def main(argv=None) -> dict:
    """Measure every (round, controller, layout, code); the rows are written after each one
    (atomically) so an interrupted run keeps them, and ``--resume`` skips the rows present."""
    from experiments.io import read_json, write_json, write_text

    args = _args(argv)
    P = args.P
    codes = [("this", ROOT, args.config)]
    if args.base is not None:
        codes.append(("base", args.base.resolve(), args.base_config or args.config))
    layouts = [LAYOUTS[int(i)] for i in args.layouts.split(",")]
    path = args.out / "bench_study.json"
    res = {"config": args.config, "samples": args.samples, "processes": P, "rows": [],
           "base": str(args.base) if args.base else None}  # fmt: skip
    if args.resume and path.is_file():
        old = read_json(path)
        if {k: old.get(k) for k in ("config", "samples", "processes", "base")} == {
            k: res[k] for k in ("config", "samples", "processes", "base")
        }:
            res["rows"] = old["rows"]
    rows = res["rows"]
    done = {(r["round"], r["controller"], r["layout"], r["code"]) for r in rows}
    args.out.mkdir(parents=True, exist_ok=True)
    for rnd in range(args.rounds):
        for c in args.controllers.split(","):
            for label, procs, pinned in layouts:
                for code, root, cfg in codes if rnd % 2 == 0 else codes[::-1]:
                    if (rnd, c, label, code) in done:
                        continue
                    n = P if procs == "P" else 1
                    r = measure(root, cfg, c, args.samples, n, pinned, args.repeats)
                    r.update(controller=c, layout=label, code=code, processes=n, round=rnd)
                    rows.append(r)
                    write_json(path, res)
                    print(f"round {rnd} {c:20s} {label:22s} {code:5s} {r['sps']:>10,.0f} sps "
                          f"(compile {r['compile_s']:.1f} s, RMS {r['mean_rms_rad']})",
                          flush=True)  # fmt: skip
    md = _render(rows, args.base is not None)
    print(md)
    write_json(path, res)
    write_text(args.out / "bench_study.md", md)
    return res


if __name__ == "__main__":
    if len(sys.argv) > 2 and sys.argv[1] == "--worker":
        print("STUDY " + json.dumps(_worker(json.loads(sys.argv[2]))), flush=True)
    else:
        main()
