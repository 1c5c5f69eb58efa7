"""Compiling and timing for ``npgmv bench``: the compiled metrics-only rollouts (cached per
configuration) and best-of-N wall and CPU timings. Shared by the bench's sections."""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp

from benchmarks.bench_report import FLOP_NOTES, plot_scaling, render_markdown  # noqa: F401
from benchmarks.latency import _STATES, latency_section  # noqa: F401 (monkeypatched in tests)
from benchmarks.scenario import Scenario, jax_setup, perturbed_thetas

# ---------------------------------------------------------------------------------------------
# Plans
# ---------------------------------------------------------------------------------------------

DTYPES = {"float64": jnp.float64, "float32": jnp.float32}


def _timed(fn, *args, repeats=1, min_time=0.5, max_repeats=7):
    """Run ``fn(*args)`` (already compiled) at least ``repeats`` times and until ``min_time``
    seconds have been spent (at most ``max_repeats``); best wall and best CPU seconds."""
    walls, cpus = [], []
    out = None
    while len(walls) < max(repeats, 1) or (sum(walls) < min_time and len(walls) < max_repeats):
        t, c = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(fn(*args))
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return min(walls), min(cpus), out


def _compile(fn, *args):
    """``(compiled, trace+lower seconds, compile seconds)``."""
    t = time.perf_counter()
    low = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    comp = low.compile()
    return comp, t1 - t, time.perf_counter() - t1


_ROLLOUTS: dict = {}


def _lower_rollout(N, dname, B, steps, nd, solver):
    dt = DTYPES[dname]
    sc = Scenario(N=N, nd=nd, steps=steps, solver=solver)
    loop, ctrl, cparams, sim, ref = jax_setup(sc, dt)
    lm = dataclasses.replace(loop, record="metrics")
    thetas = perturbed_thetas(B, seed=B, dtype=dt)
    if B == 1:
        f = lm.rollout
        simB = sim._replace(theta=jax.tree_util.tree_map(lambda a: a[0], thetas))
    else:
        f = jax.vmap(lm.rollout, in_axes=_rollout_axes(sim))
        simB = sim._replace(theta=thetas)
    args = (simB, cparams, ref, jax.random.PRNGKey(0))
    t = time.perf_counter()
    low = jax.jit(f).lower(*args)
    return low, args, time.perf_counter() - t


def precompile_rollouts(keys) -> None:
    """Compile the rollouts of ``keys`` (``(N, dtype, B, steps, nd, solver)``) not yet cached,
    in turn; each is run once after its compile."""
    for k in dict.fromkeys(tuple(k) for k in keys):
        if k in _ROLLOUTS:
            continue
        low, args, t_low = _lower_rollout(*k)
        t = time.perf_counter()
        comp = low.compile()
        t_comp = time.perf_counter() - t
        jax.block_until_ready(comp(*args))
        _ROLLOUTS[k] = (comp, args, t_low + t_comp)


def rollout_compiled(N: int, dname: str, B: int, steps: int, nd: int = 0, solver: str = "cholesky"):
    """Compiled metrics-only rollout of ``B`` samples (cached per configuration).

    ``B = 1`` is the plain jitted single-sample rollout (no ``vmap``: under ``vmap`` every
    ``lax.cond`` becomes a select of both branches); ``B > 1`` is ``jax.vmap`` over the true
    plant parameters (``perturbed_thetas(B, seed=B)``); ``solver`` the controller's
    (:class:`~benchmarks.scenario.Scenario`). Returns ``(compiled, args, compile_s)``
    (``compile_s``: trace, lower and compile seconds).
    """
    key = (N, dname, B, steps, nd, solver)
    precompile_rollouts([key])
    return _ROLLOUTS[key]


def _rollout_axes(sim):
    return (jax.tree_util.tree_map(lambda _: None, sim)._replace(theta=0), None, None, None)


# ---------------------------------------------------------------------------------------------
# Analytic flop count
# ---------------------------------------------------------------------------------------------
