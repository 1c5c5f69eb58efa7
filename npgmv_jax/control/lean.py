"""A lean, ahead-of-time compiled control step for batch-1 (real-time) use.

``jax.jit(ctrl.step)`` takes and returns the full pytrees (params: ~25 leaves, state: ~11,
diagnostics: ~13). At batch 1 on a CPU every leaf is one buffer the runtime handles per call,
so a jitted function that does *nothing* with those pytrees already costs ~60-150 µs on a
2-core machine (``benchmarks/run.py`` reports it as the dispatch floor), more than the control
arithmetic of a short horizon. :func:`compile_step` removes that floor without changing the
arithmetic:

- the params and the state travel as a few flat buffers (one per dtype:
  :class:`Packer`), unpacked inside the compiled function by static slices (free: they fuse
  into their consumers);
- only what the caller asks for comes back (``u``, the packed state, the int32 health
  ``status``; the full :class:`~npgmv_jax.control.types.Diagnostics` on request), so XLA drops
  the diagnostics nobody reads;
- the function is lowered and compiled once, ahead of time (``jax.jit(...).lower(...)
  .compile()``): a call never traces, never looks up a cache.

The step computed is ``ctrl.step`` itself: the same outputs to rounding (tests/test_lean.py).
Usage::

    fast = compile_step(ctrl, params, state, zm, r_preview)
    s = fast.pack(state)
    u, s, status = fast(s, zm, r_preview)       # s: the packed state
    state = fast.unpack(s)                       # back to NPGMVState when needed
    fast.set_params(new_params)                  # same shapes: no recompilation

For the lowest latency, run the real-time loop in a process pinned to one core *before* JAX
starts (``taskset -c 1 python loop.py``, or ``os.sched_setaffinity(0, {1})`` as the program's
first statement): XLA sizes its CPU thread pools from the cores the process may use when it
starts. ``npgmv bench`` measured the arm's N = 10 lean step at 93 µs median in such a process
against 128 µs unpinned; pinning the threads of a process whose JAX already runs was slower
than not pinning (README, section Performance).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..predictor import fused_small_products


class Packer:
    """Packs a pytree into one flat buffer per dtype and back (static layout).

    Args:
      example: a pytree of arrays (or ``ShapeDtypeStruct``) fixing the structure, shapes and
        dtypes; ``None`` leaves are kept as ``None``.
    """

    def __init__(self, example):
        leaves, self.treedef = jax.tree_util.tree_flatten(example)
        self.shapes = [tuple(np.shape(x)) for x in leaves]
        self.dtypes = [jnp.dtype(getattr(x, "dtype", None) or jnp.result_type(x)) for x in leaves]
        self.groups = sorted({d.name for d in self.dtypes})
        self.slots = []  # (group index, offset, size) of each leaf
        ends = dict.fromkeys(self.groups, 0)
        for shape, dt in zip(self.shapes, self.dtypes, strict=True):
            size = int(np.prod(shape, dtype=np.int64))
            self.slots.append((self.groups.index(dt.name), ends[dt.name], size))
            ends[dt.name] += size
        self.sizes = tuple(ends[g] for g in self.groups)

    def pack(self, tree) -> tuple:
        """``tree`` -> tuple of 1-D buffers (one per dtype, in ``self.groups`` order)."""
        leaves = self.treedef.flatten_up_to(tree)
        parts: list[list] = [[] for _ in self.groups]
        for x, (g, _, _), dt in zip(leaves, self.slots, self.dtypes, strict=True):
            parts[g].append(jnp.asarray(x, dt).reshape(-1))
        return tuple(
            jnp.concatenate(p) if p else jnp.zeros(0, self.groups[i]) for i, p in enumerate(parts)
        )

    def unpack(self, bufs):
        """Tuple of 1-D buffers -> the pytree (static slices; jittable)."""
        leaves = [
            jax.lax.slice(bufs[g], (off,), (off + size,)).reshape(shape)
            for (g, off, size), shape in zip(self.slots, self.shapes, strict=True)
        ]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


class LeanStep:
    """The compiled lean step (built by :func:`compile_step`; see the module docstring).

    ``__call__(packed_state, observation, r_preview[, signals])`` returns ``(u (m,),
    packed_state, status ())`` or, with ``diagnostics=True``, ``(u, packed_state,
    Diagnostics)``.
    """

    def __init__(self, ctrl, params, state, observation, r_preview, signals, diagnostics):
        self.ctrl = ctrl
        self.diagnostics = bool(diagnostics)
        self.params_packer = Packer(params)
        self.state_packer = Packer(state)
        self._with_signals = signals is not None
        step, pp, sp, full = ctrl.step, self.params_packer, self.state_packer, self.diagnostics

        def lean(p_bufs, s_bufs, observation, r_preview, signals=None):
            u, new_state, diag = step(
                pp.unpack(p_bufs), sp.unpack(s_bufs), observation, r_preview, signals
            )
            return u, sp.pack(new_state), diag if full else diag.status

        self.params = pp.pack(params)
        args = (self.params, sp.pack(state), observation, r_preview)
        if self._with_signals:
            args = args + (signals,)
        with fused_small_products():  # batch 1: the fused form is faster (predictor)
            lowered = jax.jit(lean).lower(*args)
        self.compiled = lowered.compile()

    def pack(self, state) -> tuple:
        """:class:`NPGMVState` -> packed state (tuple of 1-D buffers)."""
        return self.state_packer.pack(state)

    def unpack(self, packed):
        """Packed state -> :class:`NPGMVState`."""
        return self.state_packer.unpack(packed)

    def set_params(self, params) -> None:
        """Swap the params (same shapes and dtypes as at compile time; no recompilation)."""
        self.params = self.params_packer.pack(params)

    def __call__(self, packed_state, observation, r_preview, signals=None) -> Any:
        if (signals is not None) != self._with_signals:
            raise ValueError(
                "signals: the step was compiled "
                + ("with" if self._with_signals else "without")
                + f" signals, got {'None' if signals is None else type(signals).__name__}"
            )
        if self._with_signals:
            return self.compiled(self.params, packed_state, observation, r_preview, signals)
        return self.compiled(self.params, packed_state, observation, r_preview)


def compile_step(
    ctrl, params, state, observation, r_preview, signals=None, *, diagnostics: bool = False
) -> LeanStep:
    """Ahead-of-time compiled ``ctrl.step`` with packed params and state (batch-1 latency).

    Args:
      ctrl: a :class:`~npgmv_jax.control.types.Controller` (``make_npgmv`` / ``make_gpc``).
      params, state, observation, r_preview, signals: example arguments of ``ctrl.step``
        (shapes and dtypes fix the compiled function; ``signals`` None: compiled without).
      diagnostics: False (default): return only the health ``status`` (the other diagnostics
        are not computed); True: the full :class:`Diagnostics`.

    Returns:
      a :class:`LeanStep`. The argument checks of ``ctrl.step`` run once, here.
    """
    return LeanStep(ctrl, params, state, observation, r_preview, signals, diagnostics)
