"""Local worker processes, one per core, pinned: ``execution.processes`` (``--processes``).

``npgmv run``, ``npgmv tune`` and ``npgmv sweep`` with ``processes = P > 1`` start ``P - 1``
worker processes beside the command's own (process 0) and join them with ``jax.distributed`` on
localhost (coordinator ``127.0.0.1:<free port>``, one CPU device per process, ``gloo``
collectives): the same code path as a multi-host run (``execution.distributed``), so a cluster is
a launch option. Every process builds the same study from the same resolved config and seed and
draws the same samples (the same keys per sample). Where JAX already runs in the command's
process (a plant factory made JAX arrays while the config was validated, or a program calls the
CLI), it can no longer join: then all ``P`` ranks are worker processes, rank 0's output on the
command's terminal, and the command waits for them (:attr:`ScaleOut.delegated`).

The one rule for splitting work: whole items of the single process's shape per process,
all-gathered. ``npgmv run`` gives each process whole Monte-Carlo chunks (the r-th of every P
missing ones; experiments/run.py); ``npgmv tune`` every batch of ``search.rollout_batch``
rollouts (search, nominal runs, each refinement step's evaluation, report;
:class:`experiments.tune_eval.RolloutEvaluator`) and ``npgmv sweep`` every search chunk, both
through :func:`share`. Each item is computed by the same compiled program on the same inputs as
in one process, so results are bit-equal to a one-process run. (Sharding a batch's samples over
the processes instead, as the sweep once did, compiles smaller per-device batches whose programs
round differently: ~1e-10 relative.) Every process receives the gathered results; only process 0
writes the report. What is not split is computed by every process: building the study, the
compiles (each process compiles its own programs), the tune's refinement gradient and its
frozen-loop checks. Each process is pinned to its own core (``os.sched_setaffinity`` before JAX
starts its thread pools), because XLA:CPU splits this project's small kernels over all cores and
loses (one pinned process ran 1.4-2x faster than an unpinned one on 2 cores; two pinned processes
with half the batch each reached 3.1x one unpinned process; see README.md, section Performance).

Why ``jax.distributed`` rather than a pool of independent workers: it worked here on CPU with
jax 0.10.2 (the all-gather of the results costs little beside the rollouts, measured in
``npgmv bench``'s scale-out table), it needs no second protocol for results, and it is what a
multi-host run uses.

Resumable chunks: a chunk's file is keyed by its inputs only (its fingerprint leaves
``execution`` out), so a run interrupted with P processes resumes with any other count. Every
process decides from the same files which chunks (and the tune's stage checkpoints) to load;
only process 0 writes them, atomically, and only after an all-gather that every process reaches
after its decision (a file read before a collective is never written before it), so the
decisions agree.

``auto`` picks one process per core when the Monte-Carlo work (:func:`run_work`,
:func:`tune_work`, :func:`sweep_work`) is at least :data:`AUTO_MIN_SAMPLE_STEPS` sample-steps
(each extra process costs its start: importing JAX and compiling its programs, ~3-10 s here for
a run, more for a tune), else 1. A failed worker ends the whole command
(exit status 1) with the tail of its log.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from experiments.execution import without_device_count
from experiments.outdir import PROG

if TYPE_CHECKING:
    from experiments.config import StudyConfig

ROOT = Path(__file__).resolve().parents[1]

# Below this many Monte-Carlo sample-steps (samples x controller runs x steps; at ~60k
# sample-steps/s, about 8 s of rollouts on one process) `auto` runs one process: a worker's start
# (~3-10 s: JAX import, distributed start, its own compiles) would eat the gain.
AUTO_MIN_SAMPLE_STEPS = 500_000

__all__ = [
    "AUTO_MIN_SAMPLE_STEPS",
    "ScaleOut",
    "Workers",
    "cores",
    "jax_started",
    "launched_execution",
    "pin",
    "resolve_processes",
    "run_work",
    "share",
    "sweep_work",
    "tune_work",
]


def cores() -> list[int]:
    """The cores this process may run on (sorted; ``[0 .. cpu_count)`` without affinity)."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return list(range(os.cpu_count() or 1))


def pin(rank: int) -> int | None:
    """Pin the calling thread (and the threads it starts) to core ``rank`` of :func:`cores`
    (modulo their count); returns the core, None where affinity is not supported."""
    cs = cores()
    core = cs[rank % len(cs)]
    try:
        os.sched_setaffinity(0, {core})
    except (AttributeError, OSError):
        return None
    return core


def resolve_processes(execution, sample_steps: int) -> int:
    """The local process count for ``execution.processes`` and a run of ``sample_steps``
    Monte-Carlo sample-steps (0 when there is no Monte-Carlo batch)."""
    p = execution.processes
    if p != "auto":
        return int(p)
    if execution.host_devices is not None or execution.distributed is not None:
        return 1
    n = len(cores())
    return n if n > 1 and sample_steps >= AUTO_MIN_SAMPLE_STEPS else 1


def distributed_execution(config, coordinator: str, num_processes: int, process_id: int):
    """``config`` with the ``execution`` of process ``process_id`` of a local launch."""
    from experiments.config.schema import DistributedConfig, ExecutionConfig

    exe = ExecutionConfig(
        shard=False,  # whole batches per process (run: experiments/run.py; tune, sweep: share)
        distributed=DistributedConfig(
            coordinator=coordinator, num_processes=num_processes, process_id=process_id
        ),
        processes=1,
        pin=False,
    )
    return config.model_copy(update={"execution": exe})


_LAUNCHED: dict[str, Any] = {}


def launched_execution(execution):
    """The ``execution`` the user gave, for the config of a process of a local launch (whose
    ``execution`` :func:`distributed_execution` replaced: a coordinator that is gone after the
    command); ``execution`` itself otherwise. For configs written as results (``best.yaml``)."""
    return _LAUNCHED.get("execution", execution)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Workers:
    """Processes ``1 .. P-1`` of a local launch (this process is 0), watched by a thread; with
    ``first=0`` processes ``0 .. P-1`` (a delegated launch: process 0 a worker too, its output
    on this terminal, in its own session so that Ctrl-C reaches only this process).

    ``Workers(command, config, out, P, resume)`` starts them (each ``python -m
    experiments.launch SPEC``, its output to a log file) and sets :attr:`coordinator`;
    :meth:`finish` waits for them after the work (call ``jax.distributed.shutdown`` first);
    :meth:`stop` ends them (idempotent). A worker that fails ends this process (status 1).
    """

    def __init__(
        self, command: str, config, out: Path, processes: int, resume: bool, first: int = 1
    ):
        from experiments.config import resolve
        from experiments.io import to_jsonable

        self.coordinator = f"127.0.0.1:{_free_port()}"
        self.logs = Path(tempfile.mkdtemp(prefix="npgmv-workers-"))
        self.procs: list[subprocess.Popen] = []
        self._done = threading.Event()
        data = to_jsonable(resolve(config), "keep")
        env = dict(os.environ, XLA_FLAGS=without_device_count(os.environ.get("XLA_FLAGS", "")))
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        self.first = first
        for r in range(first, processes):
            spec = {
                "command": command,
                "config": data,
                "out": str(out),
                "resume": bool(resume),
                "coordinator": self.coordinator,
                "num_processes": processes,
                "process_id": r,
                "progress": r == 0,
            }
            log = None
            if r:
                log = open(self.logs / f"worker-{r}.log", "w", encoding="utf-8")  # noqa: SIM115
            self.procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "experiments.launch", json.dumps(spec)],
                    cwd=ROOT,
                    env=env,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT if log else None,
                    start_new_session=r == 0,
                )
            )
            if log:
                log.close()
        threading.Thread(target=self._watch, daemon=True).start()

    def _tail(self, r: int) -> str:
        try:
            text = (self.logs / f"worker-{r}.log").read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-15:])

    def _watch(self) -> None:
        while not self._done.is_set():
            for r, p in enumerate(self.procs, start=self.first):
                rc = p.poll()
                if rc not in (None, 0) and not self._done.is_set():
                    self.stop()
                    print(
                        f"npgmv: error: worker process {r} failed (exit status {rc}); its log "
                        f"{self.logs / f'worker-{r}.log'} ends:\n{self._tail(r)}",
                        file=sys.stderr,
                        flush=True,
                    )
                    sys.stdout.flush()
                    os._exit(1)
            time.sleep(0.2)

    def wait(self) -> None:
        """Wait for every worker (a delegated launch: the work is theirs)."""
        for p in self.procs:
            p.wait()

    def finish(self, timeout: float = 120.0) -> None:
        """Wait for the workers after the work is done; a worker still running is ended. The
        logs' folder is removed when every worker exited cleanly (kept, and named, otherwise)."""
        t0 = time.monotonic()
        for p in self.procs:
            try:
                p.wait(timeout=max(1.0, timeout - (time.monotonic() - t0)))
            except subprocess.TimeoutExpired:
                pass
        self.stop()
        if all(p.returncode == 0 for p in self.procs):
            shutil.rmtree(self.logs, ignore_errors=True)
        else:
            print(f"npgmv: the workers' logs are kept in {self.logs}", file=sys.stderr)

    def stop(self) -> None:
        # SIGTERM, then SIGKILL after 2 s: JAX's distributed runtime catches SIGTERM (its
        # preemption notice) and the worker goes on; what it finished is written atomically
        self._done.set()
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        t0 = time.monotonic()
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, 2.0 - (time.monotonic() - t0)))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def _worker(spec: dict[str, Any]) -> int:
    """Process ``spec["process_id"]`` of a local launch: pin, join, run the command's work."""
    rank = int(spec["process_id"])
    pin(rank)
    from npgmv_jax.sharding import initialize_distributed

    # joined first: validating the config builds its plant, which may start JAX
    initialize_distributed(spec["coordinator"], int(spec["num_processes"]), rank)
    from experiments.config import validate_config
    from experiments.execution import start, use_precision

    kind = spec["command"]
    config = validate_config(spec["config"], kind)
    _LAUNCHED["execution"] = config.execution
    config = distributed_execution(config, spec["coordinator"], spec["num_processes"], rank)
    start(config.execution)
    use_precision(config.precision)
    out, progress = Path(spec["out"]), bool(spec.get("progress", False))
    if kind == "run":
        from experiments.run import run_study

        run_study(config, out, progress=progress, resume=spec["resume"])
    elif kind == "sweep":
        from experiments.sweep import run_sweep

        run_sweep(config, out, resume=spec["resume"], progress=progress)
    elif kind == "tune":
        from experiments.tune import run_tune

        run_tune(config, out, resume=spec["resume"], progress=progress)
    else:
        raise ValueError(f"command: expected 'run', 'sweep' or 'tune', got {kind!r}")
    import jax

    jax.distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(_worker(json.loads(sys.argv[1])))


# ---------------------------------------------------------------------------------------------
# The CLI's side: how many processes a command gets, and their lifetime


class ScaleOut:
    """The local processes of a command (:mod:`experiments.launch`): pins this process, starts
    the workers and gives the config of process 0; ``close(ok)`` ends them."""

    def __init__(self, command: str, config: StudyConfig, out: Path, resume: bool, work: int):
        exe = config.execution
        P = resolve_processes(exe, work)
        # JAX already runs here (something computed with it while the config was validated, e.g.
        # a plant factory that makes JAX arrays when it is built; or a program that calls the
        # CLI): this process cannot join jax.distributed any more, so every rank, 0 included,
        # runs as a worker process and this one waits for them (delegated)
        self.delegated = P > 1 and jax_started()
        self.config, self.workers, self.P = config, None, P
        self.affinity = None
        want_pin = (P > 1) if exe.pin == "auto" else bool(exe.pin)
        if want_pin and not jax_started():
            try:
                self.affinity = os.sched_getaffinity(0)
            except (AttributeError, OSError):
                self.affinity = None
            pin(0)
        if P > 1:
            _LAUNCHED["execution"] = exe
            self.workers = Workers(
                command, config, out, P, resume, first=0 if self.delegated else 1
            )
            self.config = distributed_execution(config, self.workers.coordinator, P, 0)
            n = len(cores())
            print(
                f"{PROG}: {P} processes, each pinned to its own core (execution.processes)"
                if P <= n
                else f"{PROG}: warning: {P} processes on {n} cores (execution.processes): "
                "some share a core, which is slower than one process per core",
                file=sys.stderr,
            )

    def wait(self) -> int:
        """A delegated launch (:attr:`delegated`): wait for the workers to do the work; 0 when
        every one succeeded (a failed one ends this process with status 1, its log named)."""
        self.workers.wait()
        return 0

    def close(self, ok: bool) -> None:
        if self.workers is not None:
            if ok:
                if not self.delegated:
                    import jax

                    jax.distributed.shutdown()
                self.workers.finish()
            else:  # this process failed or was interrupted: the workers' logs tell nothing
                self.workers.stop()  # (a worker that failed itself ends this process, log kept)
                shutil.rmtree(self.workers.logs, ignore_errors=True)
            self.workers = None
            _LAUNCHED.pop("execution", None)
        if self.affinity is not None:
            try:
                os.sched_setaffinity(0, self.affinity)
            except OSError:
                pass
            self.affinity = None


def jax_started() -> bool:
    if "jax" not in sys.modules:
        return False
    from jax._src import xla_bridge

    return xla_bridge.backends_are_initialized()


def run_work(config) -> int:
    """Monte-Carlo sample-steps of ``npgmv run`` (samples x controller runs x steps; 0 without
    Monte-Carlo), counted without JAX (which must not start before the processes are set)."""
    scn = config.scenario
    if scn.samples <= 1:
        return 0
    jobs = (len(config.controllers) + len(scn.actuator.limited_copies)) * max(
        1, len(config.variants)
    )
    return scn.samples * jobs * scn.steps


def sweep_work(config) -> int:
    """Monte-Carlo sample-steps of a sweep (points x controllers x samples x steps)."""
    from experiments.sweep import evaluated_controllers, grid_points

    S = config.scenario.samples
    return len(grid_points(config)) * len(evaluated_controllers(config)) * S * config.scenario.steps


# ``auto`` starts one process for a tune, whatever its size: measured on the arm's tune
# (configs/tune_robot_arm.yaml, this 2-core machine shared with other work), 2 pinned processes
# took 505 s against 363 s for one (identical results): the refinement's gradient, ~73 % of the
# time, is not split, and every process compiles its own programs. ``--processes 2`` still
# splits the search and every evaluation; see tune_work for the size it would be judged by.
TUNE_AUTO_SPLITS = False


def tune_work(config) -> int:
    """Monte-Carlo sample-steps of ``npgmv tune``, counted without JAX: the search (candidates
    generated plus the start, on the train samples) and each refinement step on the train,
    held-out and validation samples, weighted by the horizon's cost (a step of horizon ``N > 10``
    costs about ``N / 10`` times one of ``N = 10``, whose rate :data:`AUTO_MIN_SAMPLE_STEPS`
    assumes). 0 (``auto``: one process) while :data:`TUNE_AUTO_SPLITS` is False."""
    if not TUNE_AUTO_SPLITS:
        return 0
    s, r, v = config.search, config.refine, config.validation
    steps = round(config.scenario.duration / config.scenario.Ts)
    n = _n_candidates(s.candidates)
    per_step = s.n_train + s.n_heldout + (v.n or 0)
    samples = (n + 1) * s.n_train + r.steps * r.top_k * per_step
    horizon = getattr(config.controllers[config.tune], "horizon", 10) or 10
    return int(samples * steps * max(1.0, horizon / 10))


def _n_candidates(cands) -> int:
    """Candidates a family generates (an estimate for ``auto``: a grid's product of its axes)."""
    if getattr(cands, "kind", "grid") == "random":
        return int(cands.n)
    axes = getattr(cands, "axes", None)
    values = (
        list(axes.values())
        if axes is not None
        else [getattr(cands, f) for f in ("kp", "ki", "kd") if getattr(cands, f, None) is not None]
    )
    n = 1
    for v in values:
        n *= max(1, len(v)) if isinstance(v, tuple | list) else 1
    return n


# ---------------------------------------------------------------------------------------------
# The one rule for splitting work over the processes (npgmv tune's rollout batches, npgmv
# sweep's search chunks)

_SHARING = threading.local()


def share(compute, n: int, done=None) -> list:
    """``[compute(i) for i in range(n)]``, the items split over the processes of a
    ``jax.distributed`` run; every process gets every result.

    The items go in rounds of ``P`` (the process count): in the round starting at item ``g``
    process ``r`` computes item ``g + r`` (in a short last round the spare processes repeat the
    round's first item and their copy is dropped) and the round's results are all-gathered
    (``multihost_utils.process_allgather``). ``compute(i)`` must return a pytree of arrays with the
    same structure and shapes for every ``i`` (e.g. one batch of the single process's batch
    shape: then the results are bit-equal to a one-process run, the same compiled program on the
    same inputs). ``done(i, result)``, if given, is called on every process for every item in
    order as its round finishes (to checkpoint it). Every process must call ``share`` with the
    same ``n``, in the same order as its other collectives. A ``share`` inside another's
    ``compute`` runs its items locally (no nested collectives). One process: a plain loop.
    """
    import jax

    P = jax.process_count()
    results: list = []
    if P == 1 or getattr(_SHARING, "active", False):
        for i in range(n):
            results.append(compute(i))
            if done is not None:
                done(i, results[-1])
        return results
    import numpy as np
    from jax.experimental import multihost_utils

    rank = jax.process_index()
    for g in range(0, n, P):
        group = list(range(g, min(g + P, n)))
        _SHARING.active = True
        try:
            mine = compute(group[rank] if rank < len(group) else group[0])
        finally:
            _SHARING.active = False
        mine = jax.tree_util.tree_map(np.asarray, mine)
        every = multihost_utils.process_allgather(mine, tiled=False)
        for r, i in enumerate(group):
            res = jax.tree_util.tree_map(lambda a, r=r: np.asarray(a[r]), every)
            results.append(res)
            if done is not None:
                done(i, res)
    return results
