"""Devices and hosts of a study's batched Monte-Carlo rollouts (the ``execution`` config block).

``execution.host_devices`` (CPU) and ``execution.distributed`` must act before JAX starts its
backends; :func:`start` applies them (or says clearly that it is too late) and reports the
devices the samples will be laid over. :func:`batched_rollout` returns the vmapped rollout, jitted
plainly or sharded over every device (:mod:`npgmv_jax.sharding`), with NumPy results either way.
"""

from __future__ import annotations

import os
import re
from typing import Any

import numpy as np

from experiments.config import ConfigError, Problem

_COUNT_FLAG = "--xla_force_host_platform_device_count"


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
            if have != n:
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
            flags = re.sub(rf"{_COUNT_FLAG}=\d+", "", os.environ.get("XLA_FLAGS", "")).strip()
            os.environ["XLA_FLAGS"] = f"{flags} {_COUNT_FLAG}={n}".strip()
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
        "devices": jax.device_count() if execution.shard else 1,
        "processes": jax.process_count(),
        "process_id": jax.process_index(),
    }


def batched_rollout(rollout, in_axes, shard: bool):
    """``f(*args)`` -> NumPy results of ``jax.vmap(rollout, in_axes)`` over the sample axis:
    jitted on the default device, or (``shard``) sharded over all devices of all processes."""
    import jax

    if shard:
        from npgmv_jax.sharding import sharded_batched

        return sharded_batched(rollout, in_axes, gather=True)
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
