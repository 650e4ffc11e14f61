"""``jamjax morph``: sphericity, roundness and roughness of a grain image or a library."""

from __future__ import annotations

import typer

from jamjax.cli._app import app, report_json


@app.command("morph")
def morph_cmd(
    image: str | None = typer.Argument(None, help="Grain image (PNG/TIFF/JPG, grayscale or binary)."),
    library: str | None = typer.Option(None, "--library", help="Grain library file (GrainLibrary.load)."),
    pixel_size: float | None = typer.Option(None, "--pixel-size", help="Image pixel size in um (reports D_2D in um)."),
    preset: str = typer.Option("paper", "--preset", help="paper | wadell (see docs/morphology.md)."),
    select: str = typer.Option("single", "--select", help="single | largest | k (k-th largest grain) in an image."),
    foreground: str = typer.Option("auto", "--foreground", help="auto | dark | bright grain phase in an image."),
    threshold: float | None = typer.Option(None, "--threshold", help="Gray threshold (default: Otsu)."),
    px_per_grain: float = typer.Option(900.0, "--px-per-grain", help="Library: px per grain D_2D (paper: ~900)."),
    px_per_dsp: float | None = typer.Option(None, "--px-per-dsp", help="Library: px per subparticle diameter instead."),
    orientation: str = typer.Option("pca", "--orientation", help="Library: pca | max_area projection plane."),
    figure: str | None = typer.Option(None, "--figure", help="Write a Fig. 10-style overlay PNG here."),
    grain: int = typer.Option(0, "--grain", help="Library: which grain --figure draws."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
    out: str | None = typer.Option(None, "--out", help="Also write the JSON to this file."),
) -> None:
    """Sphericity, roundness and roughness (Section 4) of a grain image or of every grain of a library."""

    from jamjax import morphology as _m

    if (image is None) == (library is None):
        raise typer.BadParameter("give exactly one of IMAGE or --library")
    try:
        params = _m.MorphologyParams.preset(preset)
        if library is None:
            sel: str | int = int(select) if select.lstrip("-").isdigit() else select
            if isinstance(sel, int) and sel < 0:
                raise ValueError(f"--select must be single, largest or a rank >= 0, got {select}")
            res = _m.measure_image(
                image, pixel_size_um=pixel_size, threshold=threshold, foreground=foreground, select=sel, params=params
            )  # type: ignore[arg-type]
            rep = res.to_dict()
            drawn = res
        else:
            if pixel_size is not None:
                raise ValueError("--pixel-size applies to an IMAGE, not to --library")
            if orientation not in ("pca", "max_area"):
                raise ValueError(f"--orientation must be pca or max_area, got {orientation!r}")
            lib = _m.measure_library(
                _m.load_library(library),
                px_per_grain=px_per_grain,
                px_per_dsp=px_per_dsp,
                orientation=orientation,  # type: ignore[arg-type]
                params=params,
                progress=not json_out,
            )
            if not (0 <= grain < len(lib.grains)):
                raise ValueError(f"--grain {grain} is out of range: the library has {len(lib.grains)} grains")
            rep = lib.to_dict()
            rep["library"] = library
            drawn = lib.grains[grain]
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    if figure is not None:
        from pathlib import Path as _Path

        _Path(figure).parent.mkdir(parents=True, exist_ok=True)
        _m.plot_morphology(drawn, figure)
        rep["figure"] = figure
    text = report_json(rep, out)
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
