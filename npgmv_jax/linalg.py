"""Small fixed-cost linear algebra for the hot path (jit/vmap/grad friendly).

``jax.scipy.linalg.expm`` picks its Padé order with ``lax.switch`` and squares with data-dependent
``lax.cond``; under ``vmap`` every branch runs, which made the ZOH model ~70 % of a batched control
step (benchmarks/run.py profile). :func:`expm_fixed` does a fixed amount of work instead: a
degree-12 Taylor polynomial (Paterson-Stockmeyer, 5 matrix products, no solve) of ``A / 2^s`` with
``s = clip(ceil(log2(||A||_1 / 0.25)), 0, max_squarings)`` and ``max_squarings`` masked squarings.
Truncation error for ``||A / 2^s||_1 <= 0.25`` is below ``0.25^13 / 13! ~ 2e-18`` (relative).
Beyond ``||A||_1 > 0.25 * 2^max_squarings`` the result is NaN (like JAX's own expm past its
squaring budget), so a rollout flags the sample as diverged instead of returning garbage.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

_COEF = [1.0 / math.factorial(i) for i in range(13)]


def expm_fixed(A, max_squarings: int = 6):
    """Matrix exponential of a small square matrix ``A`` (n, n) with a fixed operation count.

    Differentiable (forward and reverse), vmappable, float32/float64. Accurate to a few ulps for
    ``||A||_1 <= 0.25 * 2^max_squarings``; NaN beyond.
    """
    A = jnp.asarray(A)
    n = A.shape[-1]
    eye = jnp.eye(n, dtype=A.dtype)
    norm = jnp.max(jnp.sum(jnp.abs(A), axis=-2), axis=-1)
    s = jnp.ceil(jnp.log2(jnp.maximum(norm, 1e-300) / 0.25))
    s = jnp.clip(s, 0, max_squarings)
    X = A / (2.0**s)[..., None, None]
    X2 = X @ X
    X3 = X2 @ X
    X4 = X2 @ X2
    c = _COEF

    def block(k):
        return c[k] * eye + c[k + 1] * X + c[k + 2] * X2 + c[k + 3] * X3

    P = block(8) + c[12] * X4
    P = block(4) + X4 @ P
    R = block(0) + X4 @ P
    for i in range(max_squarings):
        R = jnp.where((i < s)[..., None, None], R @ R, R)
    ok = norm <= 0.25 * 2.0**max_squarings
    return jnp.where(ok[..., None, None], R, jnp.nan)
