#!/usr/bin/env bash
# A prepared GPU check of `npgmv bench`'s throughput (about 5 minutes at most): the batched arm
# rollout at N = 10 and 30, float32 and float64, batches up to 65536, on the default JAX device.
# Writes device_check.json (and the log) under $OUT if set, else under ./device_check_out.
# Usage (repository root, on the GPU machine):  bash benchmarks/device_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
DEST="${OUT:-device_check_out}"
mkdir -p "$DEST"
PY="${PYTHON:-python}"
if [ -x .venv/bin/python ] && [ -z "${PYTHON:-}" ]; then PY=.venv/bin/python; fi
timeout 280 "$PY" - "$DEST" <<'PYEOF' 2>&1 | tee "$DEST/device_check.log"
import json, sys, time
import jax
jax.config.update("jax_enable_x64", True)
from benchmarks import run as br

out = {"machine": br.machine_info(), "rows": []}
t_start = time.perf_counter()
out["peak"] = br.peak_matmul(4096)
for N in (10, 30):
    for dname in ("float32", "float64"):
        for B in (1024, 8192, 65536):
            if time.perf_counter() - t_start > 200:
                out["stopped_early"] = "time budget (200 s) spent"
                break
            steps = 200
            comp, args, t_c = br.rollout_compiled(N, dname, B, steps)
            wall, cpu, res = br._timed(comp, *args, repeats=2)
            row = {"N": N, "dtype": dname, "batch": B, "steps": steps, "compile_s": t_c,
                   "wall_s": wall, "sps": B * steps / wall,
                   "diverged": int(sum(map(bool, jax.device_get(res.metrics.diverged))))}
            fl = br.flop_count(N)["total"]
            row["fraction_of_peak"] = fl * row["sps"] / 1e9 / out["peak"][dname]["gflops"]
            out["rows"].append(row)
            print(json.dumps(row), flush=True)
out["total_s"] = time.perf_counter() - t_start
with open(f"{sys.argv[1]}/device_check.json", "w") as f:
    json.dump(out, f, indent=2, default=float)
print("wrote", f"{sys.argv[1]}/device_check.json")
PYEOF
