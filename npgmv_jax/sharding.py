"""Monte-Carlo samples sharded across devices and hosts (``jax.sharding``).

A batched rollout is ``jax.vmap`` of a single-sample rollout over the sample axis (axis 0 of every
batched input). Here that axis is laid out over a one-dimensional device :class:`~jax.sharding.Mesh`
(axis name ``"samples"``): batched inputs get ``NamedSharding(mesh, P("samples"))``, unbatched ones
(``in_axes`` ``None``: shared controller weights, the reference, the noise key) are replicated with
``NamedSharding(mesh, P())``, and the ``vmap``-ed rollout is jitted with those ``in_shardings`` and
sample-sharded ``out_shardings``. Samples are independent, so XLA partitions the computation
without any communication; every device runs ``n / n_devices`` samples.

When the sample count is not a multiple of the device count the batch is padded by repeating the
last sample (so padding is a valid input and cannot produce NaNs or divergence) and the padding is
dropped from the results.

One host::

    f = sharded_batched(loop.rollout, in_axes=(sim_axes, None, None, None))
    res = f(sim_batch, ctrl_params, reference, key)      # NumPy arrays, exactly n samples

Several hosts (one process per host, every process runs the same program): call
:func:`initialize_distributed` first, before any other JAX call, then build the same inputs on
every process (e.g. from the same seed) and call the same function. The mesh then spans all
devices of all processes; each process places only its own shards
(``jax.make_array_from_callback``) and, with ``gather=True``, every process receives the full
results (``multihost_utils.process_allgather``).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

SAMPLE_AXIS = "samples"


def initialize_distributed(
    coordinator: str,
    num_processes: int,
    process_id: int,
    local_device_ids: Sequence[int] | None = None,
    cpu_collectives: str | None = "gloo",
) -> None:
    """Join a multi-process (multi-host) JAX run: ``jax.distributed.initialize``.

    Call it once per process, before any other JAX computation.

    Args:
      coordinator: ``"host:port"`` of process 0 (every process passes the same address).
      num_processes: total number of processes (>= 1).
      process_id: this process's index, ``0 <= process_id < num_processes``.
      local_device_ids: optional devices of this host that this process uses (default all).
      cpu_collectives: on CPU-only clusters the cross-process collective implementation
        (``"gloo"``, needed by the final all-gather); ``None`` leaves JAX's setting alone.
    """
    if not isinstance(coordinator, str) or ":" not in coordinator:
        raise ValueError(f"coordinator: expected 'host:port', got {coordinator!r}")
    if (
        isinstance(num_processes, bool)
        or not isinstance(num_processes, (int, np.integer))
        or num_processes < 1
    ):
        raise ValueError(f"num_processes: expected int >= 1, got {num_processes!r}")
    if (
        isinstance(process_id, bool)
        or not isinstance(process_id, (int, np.integer))
        or not 0 <= process_id < num_processes
    ):
        raise ValueError(f"process_id: expected int in [0, {num_processes}), got {process_id!r}")
    if cpu_collectives is not None:
        jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    # JAX's distributed runtime takes SIGTERM over (its preemption notice: the signal is logged
    # and the process goes on), so a multi-process `npgmv run` ignored SIGTERM; the handler the
    # program had (the CLI's, or the default: end the process) is put back
    main = threading.current_thread() is threading.main_thread()
    old = signal.getsignal(signal.SIGTERM) if main else None
    jax.distributed.initialize(
        coordinator_address=coordinator,
        num_processes=int(num_processes),
        process_id=int(process_id),
        local_device_ids=local_device_ids,
    )
    if old is not None:
        signal.signal(signal.SIGTERM, old)


def sample_mesh(devices: Sequence[Any] | None = None, axis_name: str = SAMPLE_AXIS) -> Mesh:
    """A one-dimensional mesh over ``devices`` (default: every device of every process)."""
    devs = list(jax.devices() if devices is None else devices)
    if not devs:
        raise ValueError("devices: expected at least one device, got none")
    return Mesh(np.asarray(devs), (axis_name,))


def padded_size(n: int, n_devices: int) -> int:
    """Smallest multiple of ``n_devices`` that is ``>= n``."""
    return -(-n // n_devices) * n_devices


def _leaf_axes(in_axes, args):
    """Broadcast a ``vmap``-style ``in_axes`` prefix over ``args``: a tuple of per-arg trees of
    ``0``/``None`` (one value per leaf). Only 0 and None are supported."""
    if not isinstance(in_axes, (tuple, list)):
        in_axes = (in_axes,) * len(args)
    if len(in_axes) != len(args):
        raise ValueError(
            f"in_axes: expected {len(args)} entries (one per argument), got {len(in_axes)}"
        )

    def check(ax):
        if ax not in (0, None) or isinstance(ax, bool):
            raise ValueError(
                f"in_axes: only 0 (sample axis first) or None are supported, got {ax!r}"
            )
        return ax

    def bcast(ax, sub):
        check(ax)
        return jax.tree_util.tree_map(lambda _: ax, sub)

    return tuple(
        jax.tree_util.tree_map(bcast, ax, a, is_leaf=lambda x: x is None)
        for ax, a in zip(in_axes, args, strict=True)
    )


def _batch_size(axes, args) -> int:
    sizes = {
        np.shape(leaf)[0]
        for ax_t, a in zip(axes, args, strict=True)
        for ax, leaf in zip(
            jax.tree_util.tree_leaves(ax_t, is_leaf=lambda x: x is None),
            jax.tree_util.tree_leaves(a),
            strict=True,
        )
        if ax == 0
    }
    if len(sizes) != 1:
        raise ValueError(
            f"in_axes: expected the batched leaves to share one sample count, "
            f"got sizes {sorted(sizes)}"
        )
    return sizes.pop()


def pad_samples(x, n_to: int):
    """Pad axis 0 of ``x`` to ``n_to`` rows by repeating its last row (NumPy array)."""
    x = np.asarray(x)
    n = x.shape[0]
    if n_to < n:
        raise ValueError(f"n_to: expected >= {n}, got {n_to}")
    if n_to == n:
        return x
    return np.concatenate([x, np.repeat(x[-1:], n_to - n, axis=0)], axis=0)


def _place(x, sharding: NamedSharding):
    """Put a host value on ``sharding``: ``device_put`` on one process, per-shard callbacks
    (each process supplies only its addressable shards) across processes."""
    if sharding.is_fully_addressable:
        return jax.device_put(x, sharding)
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def shard_samples(args: tuple, in_axes, mesh: Mesh, axis_name: str = SAMPLE_AXIS):
    """Pad and place the inputs of a batched call on ``mesh``.

    Returns ``(placed_args, in_shardings, n)``: batched leaves padded to a multiple of the device
    count and sharded over ``axis_name``, unbatched leaves replicated, and the true sample count.
    """
    axes = _leaf_axes(in_axes, args)
    n = _batch_size(axes, args)
    n_pad = padded_size(n, mesh.devices.size)
    batched = NamedSharding(mesh, P(axis_name))
    replicated = NamedSharding(mesh, P())

    def one(ax, leaf):
        if ax == 0:
            return _place(pad_samples(leaf, n_pad), batched), batched
        return _place(leaf, replicated), replicated

    placed, shardings = [], []
    for ax_t, a in zip(axes, args, strict=True):
        pairs = jax.tree_util.tree_map(one, ax_t, a, is_leaf=lambda x: x is None)
        is_pair = lambda x: isinstance(x, tuple) and len(x) == 2 and isinstance(x[1], NamedSharding)
        placed.append(jax.tree_util.tree_map(lambda p: p[0], pairs, is_leaf=is_pair))
        shardings.append(jax.tree_util.tree_map(lambda p: p[1], pairs, is_leaf=is_pair))
    return tuple(placed), tuple(shardings), n


def gather_samples(tree, n: int | None = None):
    """Results as NumPy arrays on this process (all samples, every process), padding dropped.

    Across processes this is ``multihost_utils.process_allgather(tree, tiled=True)``.
    """
    leaves = jax.tree_util.tree_leaves(tree)
    if all(getattr(x, "is_fully_addressable", True) for x in leaves):
        out = jax.tree_util.tree_map(np.asarray, tree)
    else:
        out = multihost_utils.process_allgather(tree, tiled=True)
    if n is not None:
        out = jax.tree_util.tree_map(lambda x: np.asarray(x)[:n], out)
    return out


def sharded_batched(
    rollout: Callable,
    in_axes,
    mesh: Mesh | None = None,
    *,
    gather: bool = True,
    axis_name: str = SAMPLE_AXIS,
) -> Callable:
    """``jax.vmap(rollout, in_axes)`` with the sample axis sharded over ``mesh``.

    The sharded counterpart of :func:`npgmv_jax.closed_loop.batched` (same arguments, same
    results to rounding).

    Args:
      rollout: single-sample function (e.g. ``ClosedLoop.rollout``).
      in_axes: ``vmap`` in_axes, one entry per positional argument; each entry ``0`` (sample axis
        first), ``None`` (shared) or a pytree prefix of those.
      mesh: device mesh with the axis ``axis_name`` (default :func:`sample_mesh`: all devices).
      gather: ``True``: return NumPy results with exactly ``n`` samples on every process;
        ``False``: return ``(results, n)``, the results being global sample-sharded ``jax.Array``s
        of the padded length (reduce them in a jitted function, then drop rows ``>= n``).

    Returns:
      ``f(*args)``. The compiled function is cached per input shape and sharding.
    """
    mesh = sample_mesh(axis_name=axis_name) if mesh is None else mesh
    if axis_name not in mesh.axis_names:
        raise ValueError(f"mesh: expected an axis named {axis_name!r}, got {mesh.axis_names}")
    vmapped = jax.vmap(rollout, in_axes=in_axes)
    out_sharding = NamedSharding(mesh, P(axis_name))
    cache: dict = {}

    def f(*args):
        placed, shardings, n = shard_samples(args, in_axes, mesh, axis_name)
        key = jax.tree_util.tree_structure(shardings)
        fn = cache.get(key)
        if fn is None:
            fn = cache[key] = jax.jit(vmapped, in_shardings=shardings, out_shardings=out_sharding)
        out = fn(*placed)
        if gather:
            return gather_samples(out, n)
        return out, n

    return f


def sharded_grid(fn: Callable, mesh: Mesh | None = None, axis_name: str = SAMPLE_AXIS):
    """A candidates x samples grid ``fn(batch, *per_sample)`` with the sample axis sharded.

    ``fn`` maps ``batch`` (a pytree, replicated on every device: e.g. C candidates' weights) and
    ``per_sample`` pytrees (every leaf with leading axis S) to a pytree of ``(C, S, ...)``
    results, like ``vmap(vmap(one, (None, 0, ...)), (0, None, ...))``. The samples are padded to
    a multiple of the device count (repeating the last one) and laid over ``mesh``; every process
    receives the gathered NumPy results with exactly S samples on axis 1.

    Returns ``g(batch, *per_sample)``; its compiled function is cached per input structure.
    """
    mesh = sample_mesh(axis_name=axis_name) if mesh is None else mesh
    replicated = NamedSharding(mesh, P())
    batched = NamedSharding(mesh, P(axis_name))
    out_sharding = NamedSharding(mesh, P(None, axis_name))
    cache: dict = {}

    def g(batch, *per_sample):
        S = _batch_size(
            tuple(jax.tree_util.tree_map(lambda _: 0, a) for a in per_sample), per_sample
        )
        n_pad = padded_size(S, mesh.devices.size)
        placed_b = jax.tree_util.tree_map(lambda x: _place(np.asarray(x), replicated), batch)
        placed_s = tuple(
            jax.tree_util.tree_map(lambda x: _place(pad_samples(x, n_pad), batched), a)
            for a in per_sample
        )
        key = (jax.tree_util.tree_structure(batch), len(per_sample))
        f = cache.get(key)
        if f is None:
            shardings = (
                jax.tree_util.tree_map(lambda _: replicated, batch),
                *(jax.tree_util.tree_map(lambda _: batched, a) for a in per_sample),
            )
            f = cache[key] = jax.jit(fn, in_shardings=shardings, out_shardings=out_sharding)
        out = gather_samples(f(placed_b, *placed_s))
        return jax.tree_util.tree_map(lambda x: np.asarray(x)[:, :S], out)

    return g


def device_count_summary(mesh: Mesh) -> dict:
    """``{"devices": ..., "processes": ..., "local_devices": ...}`` of a mesh (for reports)."""
    devs = list(mesh.devices.flat)
    return {
        "devices": len(devs),
        "processes": len({d.process_index for d in devs}),
        "local_devices": sum(d.process_index == jax.process_index() for d in devs),
    }


__all__ = [
    "SAMPLE_AXIS",
    "device_count_summary",
    "gather_samples",
    "initialize_distributed",
    "pad_samples",
    "padded_size",
    "sample_mesh",
    "shard_samples",
    "sharded_batched",
    "sharded_grid",
]
