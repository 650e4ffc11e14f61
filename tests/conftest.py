"""Shared test set-up.

The tests compare float64 arithmetic directly (jnp arrays built in the tests themselves), so they turn
on JAX's x64 before any test runs; that jamjax turns it on by itself where it needs it is checked in
``test_architecture.py`` in a fresh process.
"""

import jax

jax.config.update("jax_enable_x64", True)
