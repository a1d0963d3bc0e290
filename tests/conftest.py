"""Tests run in float64 (the library never turns it on itself; tests do, like diffrax's)."""

import jax

jax.config.update("jax_enable_x64", True)
