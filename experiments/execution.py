"""Devices, hosts and resources of a study's batched Monte-Carlo rollouts (``execution`` block).

``execution.host_devices`` (CPU) and ``execution.distributed`` must act before JAX starts its
backends; :func:`start` applies them (or says clearly that it is too late) and reports the
devices the samples will be laid over. :func:`batched_rollout` returns the vmapped rollout, jitted
plainly or sharded over the study's devices (:mod:`npgmv_jax.sharding`), with NumPy results
either way. :func:`estimate_run` sizes a run's memory before anything is compiled (``npgmv run``
refuses what cannot fit); :class:`ChunkTimer` gives the measured time left once chunks run.

Forced host devices and the intra-op pool (why ``host_devices = N`` starts more than N): XLA:CPU
runs the thunks of every device's program on one intra-op thread pool of ``max(CPU count, device
count)`` threads, and jaxlib 0.10's batched LAPACK kernels (``lapack_dgetrf_ffi`` behind
``jnp.linalg.solve``, ``dpotrf`` behind Cholesky) split a large enough batch over that same pool
and block until the parts are done (``ParallelBatchMap``: ``BlockingCounter::Wait``). When every
pool thread is such a blocked kernel, the parts are never run: the process hangs at 0 % CPU.
``npgmv run --shard --devices 2`` on a 2-core machine did that in its first 64-sample NPGMV chunk
(two devices, two pool threads, each device's LU of its 32 samples blocking one; 4-sample
batches are not split, so 8-sample chunks ran). The remedy here: ``N`` devices are used but
``4 N + CPU count`` are started (:func:`forced_device_count`), so the pool has room for three
blocked kernels per device besides the CPU count. A plain-JAX reproducer (independent batched
solves, 2 forced devices, 2 cores) hung in 3 of 5 tries with 2 devices and in none with 10;
``--xla_cpu_enable_concurrency_optimized_scheduler=false`` does not help. The same pool also
serves an unsharded program: one that has several large batched LAPACK calls ready at once can
hang on a 2-core machine with one device (the arm's rollouts do not).
"""

from __future__ import annotations

import importlib.util
import os
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from experiments.config import ConfigError, Problem

_COUNT_FLAG = "--xla_force_host_platform_device_count"


def without_device_count(flags: str) -> str:
    """``XLA_FLAGS`` without its forced host device count (kept: every other XLA flag), for a
    process that must choose its own device count (a worker process, a test's subprocess)."""
    return re.sub(rf"{_COUNT_FLAG}=\d+", "", flags).strip()


FAST_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
"""XLA flags the CLI sets for its own process and its workers (:func:`use_fast_compile`)."""
FAST_COMPILE_JAXLIB = ((0, 6), (0, 11))
"""jaxlib versions ``[low, high)`` that know :data:`FAST_COMPILE_FLAGS`. An unknown XLA flag
aborts the process (``Unknown flags in XLA_FLAGS``): jaxlib 0.4.30 and 0.5.0 do not know this
one, 0.6.0-0.10.2 do (checked), and XLA is retiring its legacy CPU emitters, so a newer jaxlib
gets XLA's defaults until it is checked."""


def use_fast_compile() -> list[str]:
    """Add :data:`FAST_COMPILE_FLAGS` to ``XLA_FLAGS`` before JAX starts; returns the flags added.

    ``--xla_cpu_use_fusion_emitters=false`` makes XLA:CPU emit this project's many small fusions
    with its older emitters: the arm's rollouts compile ~1.5x faster with the same run time
    (measured side by side: benchmarks/bench_compile_flags.py, README.md section Performance), and a study, tune or bench spends a large part
    of its wall time compiling. Nothing is added when ``NPGMV_XLA_FAST_COMPILE=0``, when JAX's
    backends already run (XLA has read its flags), when the jaxlib installed is outside
    :data:`FAST_COMPILE_JAXLIB`, or for a flag ``XLA_FLAGS`` already sets (the user's choice).
    Worker processes inherit ``XLA_FLAGS``."""
    from importlib import metadata

    if os.environ.get("NPGMV_XLA_FAST_COMPILE", "1") == "0":
        return []
    if "jax" in sys.modules:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return []
    try:
        version = tuple(int(p) for p in metadata.version("jaxlib").split(".")[:2])
    except (metadata.PackageNotFoundError, ValueError):
        return []
    low, high = FAST_COMPILE_JAXLIB
    if not low <= version < high:
        return []
    return add_xla_flags(FAST_COMPILE_FLAGS)


def add_xla_flags(flags) -> list[str]:
    """Append each of ``flags`` (``--name=value``) to ``XLA_FLAGS`` unless ``XLA_FLAGS`` already
    sets that name (with any value: the user's choice wins); returns the flags added. Effective
    only before JAX starts its backends (XLA reads its flags once)."""
    have = os.environ.get("XLA_FLAGS", "").split()
    names = {f.split("=")[0] for f in have}
    added = [f for f in flags if f.split("=")[0] not in names]
    if added:
        os.environ["XLA_FLAGS"] = " ".join(have + added)
    return added


CACHE_MAX_BYTES = 2 * 1024**3
"""Size limit of the CLI's compilation cache (JAX evicts the least recently used entries; a size
limit also makes JAX lock the cache, so concurrent worker processes never read a partial entry)."""


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/npgmv-jax/xla`` (``~/.cache/npgmv-jax/xla`` without it)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join("~", ".cache")
    return Path(base).expanduser() / "npgmv-jax" / "xla"


def repair_compilation_cache(folder) -> int:
    """Give every entry of JAX's persistent compilation cache in ``folder`` its access-time file;
    returns how many were missing. A process killed between JAX writing an entry and its
    ``-atime`` file (an interrupted run) leaves an entry that makes every later write to the cache
    fail (JAX's eviction scan reads each entry's atime), so later runs would compile everything."""
    import time

    n = 0
    for entry in Path(folder).glob("*-cache"):
        atime = entry.with_name(entry.name[: -len("-cache")] + "-atime")
        if not atime.exists():
            try:
                atime.write_bytes(time.time_ns().to_bytes(8, "little"))
                n += 1
            except OSError:
                pass
    return n


def use_compilation_cache() -> str | None:
    """Turn on JAX's persistent compilation cache for this process and its workers; returns the
    folder (None: off).

    A repeated ``npgmv run`` / ``tune`` / ``sweep`` of the same controllers then loads the programs
    XLA compiled before instead of compiling them again (a hit gives the same executable: results
    do not change). The folder is ``JAX_COMPILATION_CACHE_DIR`` when set (the user's), else
    :func:`default_cache_dir`; off with ``NPGMV_COMPILATION_CACHE=0`` or where the folder cannot
    be written, and off where the ``filelock`` package is missing (JAX locks a size-limited cache
    with it). Programs that compile in under a second are not stored."""
    if os.environ.get("NPGMV_COMPILATION_CACHE", "1") == "0":
        return None
    if importlib.util.find_spec("filelock") is None:
        # JAX needs it to lock a size-limited cache; without it every read and write of the
        # cache fails with a warning (a dependency of this package: only a broken install)
        return None
    folder = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    path = Path(folder) if folder else default_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    if not os.access(path, os.W_OK | os.X_OK):
        return None
    repair_compilation_cache(path)
    settings = {
        "JAX_COMPILATION_CACHE_DIR": str(path),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1.0",
        "JAX_COMPILATION_CACHE_MAX_SIZE": str(CACHE_MAX_BYTES),
    }
    for name, value in settings.items():
        os.environ.setdefault(name, value)  # before JAX is imported: its config reads them
    if "jax" in sys.modules:  # imported already (an embedding program): set its config too
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
        jax.config.update(
            "jax_persistent_cache_min_compile_time_secs",
            float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
        )
        jax.config.update(
            "jax_compilation_cache_max_size", int(os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"])
        )
    return os.environ["JAX_COMPILATION_CACHE_DIR"]


_USED: dict[str, int] = {}  # {"per_process": N} when host devices were started with spares


def cpu_count() -> int:
    """CPUs this process may run on (the affinity mask; ``os.cpu_count()`` elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def forced_device_count(n: int) -> int:
    """Host devices started for ``host_devices = n``: ``n`` used plus idle spares, so that the
    intra-op pool (one thread per device at least) stays larger than what ``n`` devices' blocked
    LAPACK kernels can occupy (see the module doc)."""
    return 4 * n + cpu_count()


def start(execution) -> dict[str, Any]:
    """Apply ``execution`` (an :class:`experiments.config.ExecutionConfig`) before JAX starts.

    Returns ``{"shard", "devices", "processes", "process_id"}``. Raises
    :class:`~experiments.config.ConfigError` naming the field when JAX already runs with another
    device count or the distributed start fails.
    """
    from jax._src import xla_bridge

    n = execution.host_devices
    if n is not None:
        if xla_bridge.backends_are_initialized():
            import jax

            have = jax.local_device_count()
            if have == forced_device_count(n):
                _USED["per_process"] = n
            elif have != n:
                raise ConfigError(
                    [
                        Problem(
                            ("execution", "host_devices"),
                            f"expected JAX not started yet (it runs with {have} device(s)); "
                            f"set XLA_FLAGS={_COUNT_FLAG}={n} before starting Python, got {n}",
                        )
                    ]
                )
        else:
            flags = without_device_count(os.environ.get("XLA_FLAGS", ""))
            os.environ["XLA_FLAGS"] = f"{flags} {_COUNT_FLAG}={forced_device_count(n)}".strip()
            _USED["per_process"] = n
    dist = execution.distributed
    if dist is not None:
        import jax

        from npgmv_jax.sharding import initialize_distributed

        if not jax.distributed.is_initialized():
            try:
                initialize_distributed(dist.coordinator, dist.num_processes, dist.process_id)
            except Exception as e:  # noqa: BLE001 - reported as a config problem
                raise ConfigError(
                    [
                        Problem(
                            ("execution", "distributed"),
                            f"expected a reachable coordinator {dist.coordinator!r} "
                            f"({type(e).__name__}: {e})",
                        )
                    ]
                ) from None
    import jax

    return {
        "shard": bool(execution.shard),
        "devices": len(study_devices()) if execution.shard else 1,
        "processes": jax.process_count(),
        "process_id": jax.process_index(),
    }


def study_devices() -> list:
    """The devices a sharded study uses: every device, or with spare host devices started
    (:func:`forced_device_count`) the first ``host_devices`` of each process."""
    import jax

    n = _USED.get("per_process")
    if n is None or jax.local_device_count() != forced_device_count(n):
        return list(jax.devices())
    return [
        d
        for p in range(jax.process_count())
        for d in sorted(jax.local_devices(process_index=p), key=lambda d: d.id)[:n]
    ]


def batched_rollout(rollout, in_axes, shard: bool):
    """``f(*args)`` -> NumPy results of ``jax.vmap(rollout, in_axes)`` over the sample axis:
    jitted on the default device, or (``shard``) sharded over all devices of all processes."""
    import jax

    if shard:
        from npgmv_jax.sharding import sample_mesh, sharded_batched

        return sharded_batched(rollout, in_axes, sample_mesh(study_devices()), gather=True)
    f = jax.jit(jax.vmap(rollout, in_axes=in_axes))

    def run(*args):
        return jax.tree_util.tree_map(np.asarray, f(*args))

    return run


def use_precision(precision: str) -> None:
    """Set JAX's float precision once, at the entry point, before anything is built.

    ``"float64"`` enables ``jax_enable_x64``; ``"float32"`` disables it. Library code never flips
    it; a study checks that the active precision is the one its config asks for.
    """
    import jax

    if precision not in ("float64", "float32"):
        raise ValueError(f"precision: expected 'float64' or 'float32', got {precision!r}")
    jax.config.update("jax_enable_x64", precision == "float64")


# ---------------------------------------------------------------------------------------------
# Resources: memory before the run, time left while it runs

GIB = 1024**3

# Bytes per sample of the terms of :func:`estimate_run` (measured on the arm study, 24 columns of
# samples.csv: ``report._samples_rows`` + ``io.write_csv`` peak at 3.5 KB per row under
# tracemalloc, ~146 B per cell, and write ~16 B per cell to disk).
_CSV_CELL_BYTES = 150
_CSV_CELL_DISK = 16
_PROCESS_BYTES = 1 * GIB  # JAX, the compiled programs, the nominal trajectories


def available_memory() -> int | None:
    """Bytes this process may still allocate: ``MemAvailable`` of ``/proc/meminfo``, capped by
    a cgroup memory limit; None where neither can be read (not Linux)."""
    avail = None
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    for limit_f, usage_f in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        (
            "/sys/fs/cgroup/memory/memory.limit_in_bytes",
            "/sys/fs/cgroup/memory/memory.usage_in_bytes",
        ),
    ):
        try:
            with open(limit_f, encoding="ascii") as f:
                text = f.read().strip()
            if text == "max":
                continue
            with open(usage_f, encoding="ascii") as f:
                left = int(text) - int(f.read().strip())
        except (OSError, ValueError):
            continue
        if left < 2**60:  # cgroup v1 writes a huge number for "no limit"
            avail = left if avail is None else min(avail, left)
    return avail


def _theta_size(plant, params: dict) -> int:
    """Numbers in one sample's model-unit ``theta`` (abstract evaluation, nothing compiled)."""
    import jax

    try:  # abstract inputs: no array is made, so JAX's backend does not start (the local
        # worker processes must join before it does)
        vals = {k: jax.ShapeDtypeStruct(np.shape(v), np.float32) for k, v in params.items()}
        shapes = jax.eval_shape(plant.theta, vals)
        return sum(int(np.prod(s.shape)) for s in jax.tree_util.tree_leaves(shapes))
    except Exception:  # noqa: BLE001 - an estimate: fall back to one number per parameter
        return len(params)


def estimate_run(config, samples: int | None = None) -> dict[str, Any]:
    """Rough memory (bytes) and disk use of ``npgmv run`` with ``samples`` Monte-Carlo samples.

    A model, not a measurement, counting what grows with the sample count S: each job's
    per-sample statistics (kept per chunk, then concatenated: twice), the drawn parameters and
    ``theta`` of all S samples (drawn up front, NumPy and JAX copies), ``samples.csv`` (built in
    memory as one dict per row before it is written), the figures' copies of the statistics; plus
    one chunk's working set (the largest controller's ``((N+1) m)^2`` horizon matrices, a few
    copies per sample) and a fixed 1 GiB for JAX and the compiled programs.

    Returns ``{"samples", "jobs", "steps", "parts": {name: bytes}, "total", "disk"}``.
    """
    from experiments.build import numeric_params
    from experiments.config import plant_of, variant_configs

    scn = config.scenario
    S = scn.samples if samples is None else int(samples)
    variants = list(variant_configs(config).values())
    plant = plant_of(variants[0])
    p, m = len(plant.outputs), len(plant.inputs)
    params = numeric_params(dict(config.plant.params))
    n_par, n_theta = len(params), _theta_size(plant, params)
    per_variant = len(config.controllers) + len(scn.actuator.limited_copies)
    jobs = per_variant * len(variants)
    mc = S > 1
    stats = 8 * (p + 3 * m) + 1 + 3 * 8  # rms p, std/rate/clip m each, diverged, 3 counters
    cols = 2 + n_par + per_variant * (1 + p)
    rows = S * len(variants) if mc else 0
    horizon = max((getattr(c, "horizon", 0) for c in config.controllers.values()), default=0)
    chunk = min(S, scn.mc_chunk) if mc else 1
    parts = {
        "per-sample statistics": 2 * jobs * S * stats if mc else 0,
        "drawn parameters": 3 * 8 * (n_par + n_theta) * S * len(variants) + 16 * S if mc else 0,
        "samples.csv": rows * cols * _CSV_CELL_BYTES,
        "figures": 4 * 8 * jobs * S * (p + m) if mc and config.output.figures else 0,
        "one chunk": 4 * 8 * chunk * ((horizon + 1) * m) ** 2 * per_variant,
        "JAX and the compiled programs": _PROCESS_BYTES,
    }
    return {
        "samples": S,
        "jobs": jobs,
        "steps": scn.steps,
        "parts": parts,
        "total": sum(parts.values()),
        "disk": rows * cols * _CSV_CELL_DISK,
    }


def fmt_bytes(n: float) -> str:
    """``1.5 GiB``, ``320 MiB``, ``12 KiB``."""
    for unit, size in (("GiB", GIB), ("MiB", 1024**2), ("KiB", 1024)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{int(n)} B"


def fmt_seconds(s: float) -> str:
    """``45 s``, ``12 min``, ``3.5 h``, ``2.1 days``."""
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.0f} min"
    if s < 2 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.1f} days"


def resource_problems(est: dict, available: int | None, free_disk: int | None):
    """``(errors, warnings)``: one line each; errors when the estimate cannot fit (memory above
    90 % of ``available``, or output above the free disk), warnings above half the memory."""
    errors, warnings = [], []
    total, S = est["total"], est["samples"]
    big = sorted(est["parts"].items(), key=lambda kv: -kv[1])[:3]
    detail = ", ".join(f"{k} {fmt_bytes(v)}" for k, v in big if v)
    if available is not None and total > 0.9 * available:
        fixed = est["parts"]["JAX and the compiled programs"] + est["parts"]["one chunk"]
        per_sample = max(1.0, (total - fixed) / max(S, 1))
        fit = int(max(0, 0.9 * available - fixed) / per_sample)
        errors.append(
            f"{S} samples need about {fmt_bytes(total)} of memory ({detail}), but this machine "
            f"has {fmt_bytes(available)} available: use at most about {fit} samples here "
            "(--samples), or split the study into several runs with different seeds"
        )
    elif available is not None and total > 0.5 * available:
        warnings.append(
            f"{S} samples need about {fmt_bytes(total)} of memory ({detail}); "
            f"{fmt_bytes(available)} is available"
        )
    if free_disk is not None and est["disk"] > free_disk:
        errors.append(
            f"samples.csv for {S} samples needs about {fmt_bytes(est['disk'])} of disk, but the "
            f"output folder's disk has {fmt_bytes(free_disk)} free"
        )
    return errors, warnings


class ChunkTimer:
    """The measured time left of a run's Monte-Carlo chunks, said once per job when it is long.

    ``done(name, seconds, computed)`` after every chunk (``computed=False``: read back from a
    resumed run). A job's first computed chunk includes its compilation and is not used; from its
    second one on, the time left is (chunks left) x (the last chunk's time), the jobs not started
    yet assumed to cost the same. Said on ``stream`` when above ``warn_after`` seconds.
    """

    def __init__(self, total_chunks: int, chunk_size: int, warn_after: float = 60.0, stream=None):
        import sys

        self.left = total_chunks
        self.chunk_size = chunk_size
        self.warn_after = warn_after
        self.stream = stream if stream is not None else sys.stderr
        self.computed: dict[str, int] = {}
        self.said: set[str] = set()

    def done(self, name: str, seconds: float, computed: bool = True) -> float | None:
        """Record a chunk; return the estimated seconds left (None before a timed chunk)."""
        self.left -= 1
        if not computed:
            return None
        k = self.computed[name] = self.computed.get(name, 0) + 1
        if k < 2:
            return None
        eta = self.left * seconds
        if eta > self.warn_after and name not in self.said:
            self.said.add(name)
            print(
                f"npgmv: estimate: {seconds:.2f} s per {self.chunk_size}-sample chunk of {name} "
                f"(measured): about {fmt_seconds(eta)} left for {self.left} chunk(s), the other "
                "controllers assumed alike; finished chunks are kept: stop with Ctrl-C and "
                "continue with --resume",
                file=self.stream,
                flush=True,
            )
        return eta
