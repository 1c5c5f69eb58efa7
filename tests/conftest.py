"""Test configuration: float64 everywhere (numerical tests state their tolerances), and JAX's
persistent compilation cache shared by the whole test run.

Many tests compile the same programs (the arm's controllers in several studies, a CLI run and its
resume in subprocesses, one and two local processes): with the cache, a program compiled once is
loaded by every later test and subprocess (measured: a 21 s arm study run compiles in 5 s on a hit).
The cache lives in ``.pytest_cache/jax-compilation-cache`` (set ``NPGMV_TEST_JAX_CACHE=0`` to run
without it); it changes no result: a hit loads the executable XLA built for the same program.
Subprocesses inherit it through the ``JAX_COMPILATION_CACHE_DIR`` environment variable; a size
limit makes JAX lock the cache (``filelock``) so concurrent workers never read a partial entry.

XLA compiles the test programs with its cheap settings (``--xla_backend_optimization_level=0
--xla_llvm_disable_expensive_passes=true --xla_cpu_use_fusion_emitters=false``): most of a cold
test run is compilation of programs that then run for milliseconds, and these settings compile
the arm's rollout 2.6x faster (measured: 19.4 s -> 7.5 s for the six rollouts of
``test_monte_carlo_samples_are_saved_and_differ``). They change how the program is compiled, not
what it computes (no fast-math: IEEE results, up to the order of floating-point operations that
any compiler change may alter; the tests' tolerances allow for that). Set
``NPGMV_TEST_XLA_FAST_COMPILE=0`` to test with XLA's default optimisation, as users run it; the
benchmarks (``npgmv bench``) always do.
"""

import os
from pathlib import Path

if os.environ.get("NPGMV_TEST_JAX_CACHE", "1") != "0":
    _cache = Path(__file__).resolve().parents[1] / ".pytest_cache" / "jax-compilation-cache"
    _cache.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(_cache))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    # a size limit turns on JAX's file lock around every read and write of the cache, so the
    # test workers and their subprocesses never read an entry another one is still writing
    os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(4 * 1024**3))
else:  # nor the CLI's default cache (experiments.execution.use_compilation_cache) in ~/.cache
    os.environ.setdefault("NPGMV_COMPILATION_CACHE", "0")

_FAST_COMPILE = (
    "--xla_backend_optimization_level=0",
    "--xla_llvm_disable_expensive_passes=true",
    "--xla_cpu_use_fusion_emitters=false",
)
if os.environ.get("NPGMV_TEST_XLA_FAST_COMPILE", "1") != "0":
    from experiments.execution import add_xla_flags  # noqa: E402 (imports jax; XLA not started)

    add_xla_flags(_FAST_COMPILE)  # before jax starts XLA; subprocesses inherit it

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


def _repair_compilation_cache() -> None:
    """Give every cache entry its access-time file (the SIGINT / SIGTERM tests kill their
    subprocesses; :func:`experiments.execution.repair_compilation_cache` says why it matters)."""
    from experiments.execution import repair_compilation_cache

    d = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    if d and os.path.isdir(d):
        repair_compilation_cache(d)


_repair_compilation_cache()


@pytest.fixture(autouse=True)
def _cache_kept_writable():
    yield
    _repair_compilation_cache()


# The test files that take longest (subprocess CLI runs, multi-process runs, tunes, gradients
# through rollouts; measured with --durations) go first: pytest-xdist (--dist loadfile, with
# --no-loadscope-reorder in pyproject.toml: by default it orders files by their number of tests)
# hands out whole files in collection order, so a long file collected last would run alone at
# the end.
_LONG_FIRST = (
    "test_processes.py",
    "test_tune_processes.py",
    "test_tune.py",
    "test_cli_reliability.py",
    "test_run.py",
    "test_corruption.py",
    "test_closed_loop_health.py",
    "test_quadruple_tank_study.py",
    "test_sharding.py",
    "test_plant_registry.py",
    "test_host_devices.py",
    "test_sweep.py",
    "test_qp_compact.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order kept within
