"""Test configuration: float64 everywhere (numerical tests state their tolerances)."""

import jax

jax.config.update("jax_enable_x64", True)
