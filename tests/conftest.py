"""Tests run in float64: accuracy claims are about the algorithm, not round-off."""

import jax

jax.config.update("jax_enable_x64", True)
