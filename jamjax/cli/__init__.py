"""Command-line interface: ``jamjax <command>``, one module per verb group.

Each command imports its stage when it runs, so ``jamjax --help`` does not pay for jax-md.
"""

from __future__ import annotations

from jamjax.cli import calibrate, grains, jam, moduli, morph, physical, sand, study  # noqa: F401  (they register commands)
from jamjax.cli._app import app

__all__ = ["app", "main"]


def main() -> None:
    """Console-script entry point."""
    app()
