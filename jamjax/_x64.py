"""float64 in JAX: where jamjax turns it on, and why.

JAX has no per-array precision switch: float64 arrays exist only while ``jax_enable_x64`` is on, and
the flag is process-wide. Importing jamjax leaves it alone. It is turned on, once, by the code that
needs float64: an engine (or body model) built for a float64 system, whose kinetic-energy stop lies
far below float32 round-off of the forces, and the eqn (13) solve, which converges to 1e-6. A float32
system leaves the flag as the user set it.
"""

from __future__ import annotations

import jax


def require_x64() -> None:
    """Turn on ``jax_enable_x64`` for this process if it is off (idempotent)."""
    if not jax.config.jax_enable_x64:
        jax.config.update("jax_enable_x64", True)
