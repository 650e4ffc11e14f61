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
@app.command("calibrate")
def calibrate_cmd(
    target_phi: float = typer.Option(..., "--target-phi", help="Desired jamming fraction phi_J, in (0, 1)."),
    sphericity: float | None = typer.Option(None, "--sphericity", help="chi_S in (0, 1]."),
    roundness: float | None = typer.Option(None, "--roundness", help="chi_RD in (0, 1.05]."),
    roughness: float | None = typer.Option(None, "--roughness", help="chi_RH >= 0."),
    morphology: str | None = typer.Option(
        None, "--morphology", help="Morphology JSON with sphericity/roundness/roughness (flat or under 'mean')."),
    coefficients: str = typer.Option("refit", "--coefficients", help="eqn (13) coefficients: paper | refit."),
    uncertainty: str = typer.Option("delta", "--uncertainty", help="delta | sample | none."),
    samples: int = typer.Option(1000, "--samples", help="Coefficient draws for --uncertainty sample."),
    seed: int = typer.Option(0, "--seed", help="Seed for --uncertainty sample."),
    target_std: float = typer.Option(0.0, "--target-std", help="1-sigma uncertainty of the target phi_J."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
    out: str | None = typer.Option(None, "--out", help="Also write the JSON report to this file."),
) -> None:
    """Effective friction mu for given grain descriptors and target phi_J, from eqn (13) (Section 7)."""
    import json as _json

    from jamjax import calibrate as _cal

    try:
        d = _cal.resolve_descriptors(sphericity, roundness, roughness, morphology)
        rep = _cal.calibrate_report(d["sphericity"], d["roundness"], d["roughness"], target_phi,
                                    coefficients=coefficients, uncertainty=uncertainty, n_samples=samples,
                                    seed=seed, target_std=target_std)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    rep["descriptor_source"] = d["source"]
    text = _json.dumps(rep, indent=2)
    if out is not None:
        from pathlib import Path as _Path

        _Path(out).parent.mkdir(parents=True, exist_ok=True)
        _Path(out).write_text(text + "\n")
    typer.echo(text if json_out else _cal.format_report(rep))
# --- end calibration ----------------------------------------------------------------------------

# --- physical grains: ct, lab (owner: physical grains) -------------------------------------------
# --- end physical grains ------------------------------------------------------------------------


def main() -> None:  # console-script entry point
    app()


if __name__ == "__main__":
    main()
