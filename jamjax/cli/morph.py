"""``jamjax morph``: sphericity, roundness and roughness of a grain image or a library (Section 4).

Exit codes: 0 measured; 2 a bad command line (an unknown choice, a missing file, options that do not go
together), reported by typer with the usage; 1 an input that cannot be measured (an unreadable image,
several grains, a grain touching the border, ...), with the reason on stderr.
"""

from __future__ import annotations

import math
from enum import StrEnum
from pathlib import Path

import typer

from jamjax.cli._app import app, report_json


class Preset(StrEnum):
    """``MorphologyParams.preset`` names (``jamjax.morphology.PRESETS``)."""

    paper = "paper"
    wadell = "wadell"


class Foreground(StrEnum):
    """Which phase of a thresholded image is the grain (``binarize``)."""

    auto = "auto"
    dark = "dark"
    bright = "bright"


class Orientation(StrEnum):
    """Projection plane of a BPM grain (``project_grain``)."""

    pca = "pca"
    max_area = "max_area"


def _positive(value: float | None, flag: str) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise typer.BadParameter(f"must be a positive number, got {value}", param_hint=flag)


def _selection(select: str) -> str | int:
    if select in ("single", "largest"):
        return select
    if select.isdigit():
        return int(select)
    raise typer.BadParameter(f"must be single, largest or a rank k >= 0, got {select!r}", param_hint="--select")


@app.command("morph")
def morph_cmd(
    image: Path | None = typer.Argument(
        None, exists=True, dir_okay=False, help="Grain image (PNG/TIFF/JPG/BMP, grayscale or binary)."
    ),
    library: Path | None = typer.Option(
        None, "--library", exists=True, dir_okay=False, help="Grain library file (GrainLibrary.load)."
    ),
    pixel_um: float | None = typer.Option(
        None, "--pixel-um", help="Image pixel size in um per px (D_2D is then reported in um too)."
    ),
    preset: Preset = typer.Option(Preset.paper, "--preset", help="Pipeline settings (see docs/morphology.md)."),
    select: str = typer.Option("single", "--select", help="Image: single | largest | k (the k-th largest grain)."),
    foreground: Foreground = typer.Option(Foreground.auto, "--foreground", help="Image: the grain's phase."),
    threshold: float | None = typer.Option(None, "--threshold", help="Image: gray threshold (default: Otsu)."),
    px_per_grain: float = typer.Option(900.0, "--px-per-grain", help="Library: px per grain D_2D (paper: ~900)."),
    px_per_dsp: float | None = typer.Option(
        None, "--px-per-dsp", help="Library: px per subparticle diameter instead of --px-per-grain."
    ),
    orientation: Orientation = typer.Option(Orientation.pca, "--orientation", help="Library: projection plane."),
    figure: Path | None = typer.Option(None, "--figure", dir_okay=False, help="Write a Fig. 10-style PNG here."),
    grain: int = typer.Option(0, "--grain", min=0, help="Library: which grain --figure draws."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
    out: Path | None = typer.Option(None, "--out", dir_okay=False, help="Also write the JSON to this file."),
) -> None:
    """Sphericity, roundness and roughness (Section 4) of a grain image or of every grain of a library."""

    if (image is None) == (library is None):
        raise typer.BadParameter("give exactly one of IMAGE or --library")
    if library is not None and pixel_um is not None:
        raise typer.BadParameter("applies to an IMAGE, not to --library", param_hint="--pixel-um")
    _positive(pixel_um, "--pixel-um")
    _positive(px_per_grain, "--px-per-grain")
    _positive(px_per_dsp, "--px-per-dsp")
    sel = _selection(select)

    from jamjax import morphology as _m

    params = _m.MorphologyParams.preset(preset.value)
    try:
        if library is None:
            res = _m.measure_image(
                image,  # type: ignore[arg-type]
                pixel_size_um=pixel_um,
                threshold=threshold,
                foreground=foreground.value,  # type: ignore[arg-type]
                select=sel,  # type: ignore[arg-type]
                params=params,
            )
            rep = res.to_dict()
            drawn = res
        else:
            grains = _m.load_library(library)
            if grain >= len(grains):
                raise typer.BadParameter(
                    f"{grain} is out of range: the library has {len(grains)} grains", param_hint="--grain"
                )
            lib = _m.measure_library(
                grains,
                px_per_grain=px_per_grain,
                px_per_dsp=px_per_dsp,
                orientation=orientation.value,  # type: ignore[arg-type]
                params=params,
                progress=not json_out,
            )
            rep = lib.to_dict()
            rep["library"] = str(library)
            drawn = lib.grains[grain]
        if figure is not None:
            figure.parent.mkdir(parents=True, exist_ok=True)
            _m.plot_morphology(drawn, figure)
            rep["figure"] = str(figure)
        text = report_json(rep, None if out is None else str(out))
    except (ValueError, OSError) as exc:  # the input, not the command line: exit 1 with the reason
        typer.echo(f"Error: {exc}", err=True)
        raise typer.Exit(1) from None
    if json_out:
        typer.echo(text)
    elif library is None:
        typer.echo(
            f"{image}: sphericity {rep['sphericity']:.4f}  roundness {rep['roundness']:.4f}  "
            f"roughness {rep['roughness']:.4f}  D_2D {rep['d2d_px']:.1f} px"
            + (f" = {rep['d2d_um']:.1f} um" if rep["d2d_um"] is not None else "")
            + ("" if rep["roundness_status"] == "ok" else "  (no corner circle fitted: roundness 0)")
        )
    else:
        mu, sd = rep["mean"], rep["std"]
        typer.echo(f"{library}: {rep['n_grains']} grains at {rep['px_per_dsp']['mean']:.1f} px/d_sp")
        for k in ("sphericity", "roundness", "roughness", "d2d_px"):
            typer.echo(f"  {k:10s} {mu[k]:.4f} +- {sd[k]:.4f}")
