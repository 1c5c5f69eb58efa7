"""XLA's default CPU emitters against the CLI's ``--xla_cpu_use_fusion_emitters=false``, side by side.

The CLI adds that flag (:func:`experiments.execution.use_fast_compile`) because it compiles the
arm's rollouts faster at the same run time; this benchmark is the measurement behind it. Each
round starts one fresh process per setting (XLA reads its flags once per process), alternating
the order, and each process compiles and times the same programs:

- the bench scenario's metrics-only rollout (:func:`benchmarks.timing.rollout_compiled`) for
  ``CASES`` (N, dtype, batch, steps);
- the default study's constrained NPGMV (configs/robot_arm.yaml, N = 40, move blocking, QP) as a
  batched rollout of ``STUDY_BATCH`` samples.

Per program it reports the compile seconds (trace, lower, compile) and the best of the timed
runs, per setting the median over rounds, and the ratios (flag / default). Run::

    python -m benchmarks.bench_compile_flags [--rounds 3] [--out DIR]

It writes ``compile_flags.json`` (every round's figures) and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

FLAG = "--xla_cpu_use_fusion_emitters=false"
CASES = ((10, "float64", 64, 300), (10, "float64", 1024, 100), (10, "float32", 512, 100),
         (30, "float64", 64, 100))  # fmt: skip
STUDY_BATCH = 16
STUDY_STEPS = 200


def _child() -> dict:
    """Compile and time every program in this process (flags as inherited)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    from benchmarks.timing import _timed, rollout_compiled

    out = {}
    for N, dname, B, steps in CASES:
        comp, args, compile_s = rollout_compiled(N, dname, B, steps)
        wall, _, _ = _timed(comp, *args, repeats=3)
        out[f"N{N}/{dname}/B{B}"] = {"compile_s": compile_s, "run_s": wall,
                                     "sps": B * steps / wall}  # fmt: skip
    out["study_constrained"] = _study()
    return out


def _study() -> dict:
    import jax
    import jax.numpy as jnp

    from benchmarks.timing import _timed
    from experiments.build import build_study, closed_loop, draw_samples, sim_params_for
    from experiments.config import load_config

    config = load_config(Path(__file__).resolve().parents[1] / "configs" / "robot_arm.yaml")
    key = "npgmv_constrained"
    study = build_study(config, keys=[key])
    b, scn = study.controllers[key], config.scenario
    loop = closed_loop(study.plant, b.ctrl, scn, STUDY_STEPS, "metrics")
    sim = sim_params_for(study.plant, scn, study.theta_nom, key in scn.actuator.apply_to)
    samples, _ = draw_samples(config, STUDY_BATCH, jax.random.PRNGKey(1))
    thetas, keys = samples.theta, samples.noise_key
    ref = jnp.asarray(study.reference)

    def one(theta, k):
        return loop.rollout(sim._replace(theta=theta), b.params, ref, k).metrics.rms_error

    t = time.perf_counter()
    comp = jax.jit(jax.vmap(one)).lower(thetas, keys).compile()
    compile_s = time.perf_counter() - t
    wall, _, _ = _timed(comp, thetas, keys, repeats=2)
    return {"compile_s": compile_s, "run_s": wall, "sps": STUDY_BATCH * STUDY_STEPS / wall}


def _run(flag: bool) -> dict:
    env = dict(os.environ, NPGMV_XLA_FAST_COMPILE="0")
    flags = [f for f in env.get("XLA_FLAGS", "").split() if not f.startswith(FLAG.split("=")[0])]
    env["XLA_FLAGS"] = " ".join(flags + ([FLAG] if flag else []))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # every compile is a real one
    root = Path(__file__).resolve().parents[1]
    p = subprocess.run([sys.executable, "-m", "benchmarks.bench_compile_flags", "--child"],
                       env=env, cwd=root, capture_output=True, text=True, check=False)  # fmt: skip
    if p.returncode != 0:
        raise RuntimeError(f"child failed ({p.returncode}):\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _median(xs):
    xs = sorted(xs)
    n = len(xs)
    return xs[n // 2] if n % 2 else 0.5 * (xs[n // 2 - 1] + xs[n // 2])


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default="runs/bench_compile_flags")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(_child()))
        return {}
    rounds = []
    for r in range(args.rounds):
        order = (False, True) if r % 2 == 0 else (True, False)
        res = {}
        for flag in order:
            print(f"round {r + 1}/{args.rounds}: {'flag' if flag else 'default'} ...",
                  file=sys.stderr, flush=True)  # fmt: skip
            res["flag" if flag else "default"] = _run(flag)
        rounds.append(res)
    table = {}
    for prog in rounds[0]["default"]:
        row = {}
        for setting in ("default", "flag"):
            for f in ("compile_s", "run_s"):
                row[f"{setting}_{f}"] = _median([rd[setting][prog][f] for rd in rounds])
        row["compile_ratio"] = row["flag_compile_s"] / row["default_compile_s"]
        row["run_ratio"] = row["flag_run_s"] / row["default_run_s"]
        row["run_ratio_per_round"] = [rd["flag"][prog]["run_s"] / rd["default"][prog]["run_s"]
                                      for rd in rounds]  # fmt: skip
        table[prog] = row
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {"flag": FLAG, "rounds": rounds, "table": table, "loadavg_end": os.getloadavg()}
    tmp = out / "compile_flags.json.tmp"
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(out / "compile_flags.json")
    print("| program | compile s default | compile s flag | ratio | run s default | run s flag "
          "| ratio (per round) |\n|---|---|---|---|---|---|---|")  # fmt: skip
    for prog, r in table.items():
        per = ", ".join(f"{x:.2f}" for x in r["run_ratio_per_round"])
        print(f"| {prog} | {r['default_compile_s']:.2f} | {r['flag_compile_s']:.2f} | "
              f"{r['compile_ratio']:.2f} | {r['default_run_s']:.4f} | {r['flag_run_s']:.4f} | "
              f"{r['run_ratio']:.2f} ({per}) |")  # fmt: skip
    return result


if __name__ == "__main__":
    main()
