"""Distributions over named plant parameters and Monte-Carlo sampling (docs/algorithm.md §10).

A specification is a plain mapping, as it comes from YAML, from parameter name to a distribution::

    {"m1": {"kind": "uniform_frac", "frac": 0.2},           # nominal * (1 + U(-frac, frac))
     "m2": {"kind": "uniform", "low": 0.8, "high": 1.2},    # U(low, high)
     "l1": {"kind": "normal", "std": 0.01},                 # N(nominal, std^2); "mean" optional;
                                                            #   optional "low"/"high" truncate
     "I1": {"kind": "lognormal", "sigma": 0.1},             # nominal * exp(sigma N(0, 1)) (median)
     "me": {"kind": "choice", "values": [0.5, 1.0, 2.0]},   # one of values; "probs" optional
     "de": {"kind": "fixed"}}                               # nominal (or "value")

Parameters of the nominal that the spec does not mention stay at their nominal values. A
parameter may be a scalar or an array; continuous distributions then sample each element
independently (bounds/stds broadcast against the parameter's shape) and ``choice`` picks one whole
value per sample (``values`` has shape ``(K, *shape)``).

Randomness: each parameter draws from ``fold_in(key, crc32(name))``, so adding or removing one
parameter from the spec does not change the samples of the others, and the same key always gives
the same samples. Noise keys for the rollouts come from a separate fold of the same key.

Validation happens before any sampling; errors name the parameter and the field, e.g.
``uncertainty.m1.frac: expected float in [0, 1), got 1.5``. These are the only rules: the study
configs validate ``plant.uncertainty`` with :func:`validate_spec` too.

Supports. A parameter may have a support (``Support``: e.g. a mass is ``> 0``, a friction
``>= 0``), given per name (``supports=``; :func:`supports_of_model` reads them from a pydantic
model's ``Field(gt=...)`` constraints). A distribution must stay inside it: uniform ends, choice and
fixed values and ``nominal * (1 +- frac)`` inside; a ``normal`` on a parameter with a bounded
support must be truncated inside it (``low``/``high``); ``lognormal`` needs a support within
``(0, inf)`` and a positive median. Degenerate distributions are refused with a pointer to
``kind: fixed`` (``frac``, ``std``, ``sigma`` must be > 0, ``low < high``). Choice probabilities
must be non-negative with a positive sum and are normalised.
"""

from __future__ import annotations

import zlib
from collections.abc import Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from tuning.distributions import (
    DISTRIBUTION_KINDS,
    ParamDistribution,
    Support,
    UncertaintyError,
    _field_values,
    supports_of_model,
    validate_distribution,
    validate_spec,
)

__all__ = [
    "DISTRIBUTION_KINDS",
    "MonteCarloSamples",
    "ParamDistribution",
    "make_samples",
    "noise_keys",
    "sample_params",
    "split_samples",
    "Support",
    "UncertaintyError",
    "supports_of_model",
    "validate_distribution",
    "validate_spec",
]

_NOISE_TAG = 0x6E6F6973  # "nois": fold-in constant separating noise keys from parameter keys


# --------------------------------------------------------------------------------------------
# Sampling
# --------------------------------------------------------------------------------------------


def _as_key(key: Any) -> Array:
    if isinstance(key, int) and not isinstance(key, bool):
        return jax.random.key(key)
    return key


def _name_key(key: Array, name: str) -> Array:
    return jax.random.fold_in(key, zlib.crc32(name.encode()) & 0x7FFFFFFF)


def _sample_one(d: ParamDistribution, nominal: Array, key: Array, n: int) -> Array:
    """Samples (n, *shape) of one parameter, in the nominal's floating dtype."""
    shape = nominal.shape
    dtype = nominal.dtype
    out_shape = (n, *shape)
    f = {k: jnp.asarray(v, dtype=dtype) for k, v in d.fields.items() if k != "values"}
    if d.kind == "fixed":
        value = f.get("value", nominal)
        return jnp.broadcast_to(value, out_shape).astype(dtype)
    if d.kind == "uniform_frac":
        u = jax.random.uniform(key, out_shape, dtype=dtype, minval=-1.0, maxval=1.0)
        return nominal * (1.0 + f["frac"] * u)
    if d.kind == "uniform":
        u = jax.random.uniform(key, out_shape, dtype=dtype)
        return f["low"] + (f["high"] - f["low"]) * u
    if d.kind == "normal":
        mu = f.get("mean", nominal)
        std = f["std"]
        if "low" in f or "high" in f:
            inf = jnp.asarray(jnp.inf, dtype)
            safe = jnp.where(std > 0, std, 1.0)
            lo = (f["low"] - mu) / safe if "low" in f else -inf
            hi = (f["high"] - mu) / safe if "high" in f else inf
            z = jax.random.truncated_normal(
                key, jnp.broadcast_to(lo, shape), jnp.broadcast_to(hi, shape), out_shape, dtype
            )
            x = mu + std * z
            # std = 0: a point mass at the mean, clipped into [low, high]
            return jnp.clip(x, f.get("low", -inf), f.get("high", inf))
        return mu + std * jax.random.normal(key, out_shape, dtype=dtype)
    if d.kind == "lognormal":
        return nominal * jnp.exp(f["sigma"] * jax.random.normal(key, out_shape, dtype=dtype))
    if d.kind == "choice":
        values = jnp.asarray(d.fields["values"], dtype=dtype)
        K = values.shape[0]
        if "probs" in d.fields:
            logits = jnp.log(jnp.asarray(d.fields["probs"], dtype=dtype))
            idx = jax.random.categorical(key, logits, shape=(n,))
        else:
            idx = jax.random.randint(key, (n,), 0, K)
        return jnp.broadcast_to(values[idx], out_shape)
    raise AssertionError(d.kind)  # unreachable: validated


def sample_params(
    nominal: Any,
    spec: Mapping[str, Any],
    key: Any,
    n: int,
    supports: Mapping[str, Support] | None = None,
) -> Any:
    """Draw ``n`` parameter samples.

    Args:
      nominal: NamedTuple (or mapping) of nominal parameters, each a scalar or array of shape
        ``shape_f``; integer fields are sampled as floats of the default dtype, float fields keep
        their dtype (float32 / float64).
      spec: uncertainty specification (validated first; see module docstring).
      key: ``jax.random`` key (typed or raw uint32), or an int seed.
      n: number of samples (>= 1).
      supports: optional per-parameter supports (see :func:`validate_spec`).

    Returns:
      same type as ``nominal`` with every field of shape ``(n, *shape_f)``; the fields not in
      ``spec`` are the nominal broadcast. Reproducible: same (nominal, spec, key, n) -> same
      samples; the first ``n'`` of ``n > n'`` samples are *not* guaranteed to equal the ``n'``
      samples (draw once and :func:`split_samples`).
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"uncertainty.n: expected int >= 1, got {n!r}")
    n = int(n)
    dists = validate_spec(spec, nominal, supports)
    key = _as_key(key)
    values = _field_values(nominal)
    out: dict[str, Array] = {}
    for name, v in values.items():
        arr = jnp.asarray(v)
        if not jnp.issubdtype(arr.dtype, jnp.floating):
            arr = arr.astype(jnp.result_type(float))
        if name in dists:
            out[name] = _sample_one(dists[name], arr, _name_key(key, name), n)
        else:
            out[name] = jnp.broadcast_to(arr, (n, *arr.shape))
    if isinstance(nominal, Mapping):
        return type(nominal)(out) if type(nominal) is not dict else out
    return type(nominal)(**out)


def noise_keys(key: Any, n: int) -> Array:
    """``n`` independent keys for the rollouts' noise, one per sample.

    Args:
      key: ``jax.random`` key or int seed (the same key as for :func:`sample_params` is fine:
        noise keys come from a separate fold-in).
      n: number of samples.

    Returns:
      (n,) typed key array (or (n, 2) uint32 for a raw key).
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"uncertainty.n: expected int >= 1, got {n!r}")
    return jax.random.split(jax.random.fold_in(_as_key(key), _NOISE_TAG), int(n))


class MonteCarloSamples(NamedTuple):
    """Monte-Carlo samples: plant parameters and a noise key per sample."""

    theta: Any  # NamedTuple like the nominal, each field (n, *shape_f)
    noise_key: Array  # (n,) keys (or (n, 2) uint32 raw keys)


def make_samples(
    nominal: Any,
    spec: Mapping[str, Any],
    key: Any,
    n: int,
    supports: Mapping[str, Support] | None = None,
) -> MonteCarloSamples:
    """Parameters and noise keys for ``n`` samples from one key (or seed).

    Returns:
      :class:`MonteCarloSamples` with leading axis ``n`` on every leaf.
    """
    return MonteCarloSamples(sample_params(nominal, spec, key, n, supports), noise_keys(key, n))


def split_samples(samples: Any, n_train: int, n_heldout: int) -> tuple[Any, Any]:
    """Split a pytree of samples (leading axis n) into train and held-out sets.

    The samples are i.i.d., so the first ``n_train`` are the training set and the next
    ``n_heldout`` the held-out set.

    Args:
      samples: pytree, every leaf with leading axis n.
      n_train, n_heldout: sizes, ``n_train >= 1``, ``n_heldout >= 0``, sum <= n.

    Returns:
      ``(train, heldout)`` pytrees with leading axes n_train and n_heldout.
    """
    leaves = jax.tree_util.tree_leaves(samples)
    if not leaves:
        raise ValueError("split_samples: samples has no array leaves")
    sizes = {int(np.shape(x)[0]) if np.ndim(x) else -1 for x in leaves}
    if len(sizes) != 1 or -1 in sizes:
        raise ValueError(f"split_samples: leaves must share one leading axis, got sizes {sizes}")
    (n,) = sizes
    for field, v, lo in (("n_train", n_train, 1), ("n_heldout", n_heldout, 0)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
            raise ValueError(f"split_samples.{field}: expected int >= {lo}, got {v!r}")
    if n_train + n_heldout > n:
        raise ValueError(
            f"split_samples: n_train + n_heldout = {n_train + n_heldout} exceeds the {n} samples"
        )
    train = jax.tree_util.tree_map(lambda x: x[:n_train], samples)
    heldout = jax.tree_util.tree_map(lambda x: x[n_train : n_train + n_heldout], samples)
    return train, heldout
