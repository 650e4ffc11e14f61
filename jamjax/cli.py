"""Command-line interface: ``jamjax <command>``.

Each command imports its stage lazily so that ``jamjax --help`` stays fast (``import jax_md`` ~10 s).
Commands print human-readable text and write/print JSON with ``--out`` / ``--json``.
"""
from __future__ import annotations

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="jamjax: jam granular packings, measure grain morphology, calibrate friction.")

# --- engine: jam (owner: engine) -------------------------------------------------------------
# --- end engine ---------------------------------------------------------------------------------

# --- morphology: morph (owner: morphology) -------------------------------------------------------
# --- end morphology -----------------------------------------------------------------------------

# --- calibration: calibrate (owner: calibration) -------------------------------------------------
# --- end calibration ----------------------------------------------------------------------------

# --- physical grains: ct, lab (owner: physical grains) -------------------------------------------
# --- end physical grains ------------------------------------------------------------------------


def main() -> None:  # console-script entry point
    app()


if __name__ == "__main__":
    main()
