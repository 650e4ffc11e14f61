"""``jamjax grains``: build and inspect BPM grain libraries."""

from __future__ import annotations

import typer

from jamjax.cli._app import app

grains_app = typer.Typer(no_args_is_help=True, help="Build and inspect BPM grain libraries (Section 3).")
app.add_typer(grains_app, name="grains")


@grains_app.command("build")
def grains_build_cmd(
    envelope: str = typer.Option("sphere", "--envelope", help="sphere | path to a jamjax.physical.ct envelope .npz."),
    d_sp: float = typer.Option(0.2, "--d-sp", help="Subparticle diameter / grain diameter, in (0, 1)."),
    surface: str = typer.Option("rough", "--surface", help="rough | smooth (wall smoothing, sphere only)."),
    n_grains: int = typer.Option(1, "--n-grains", help="Grains in the library (one packing seed each)."),
    seed: int = typer.Option(0, "--seed", help="Packing seed of the first grain."),
    packing_n: int | None = typer.Option(None, "--packing-n", help="Subparticles per packing (default: box >= D+1)."),
    out: str = typer.Option(..., "--out", help="Library file to write (.npz)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """Pack subparticles (cached), carve envelopes, optionally smooth, save a GrainLibrary."""
    from pathlib import Path as _Path

    from jamjax import grains as _g

    if not out.endswith(".npz"):
        raise typer.BadParameter(f"--out must end in .npz, got {out!r}")
    try:
        _g.check_dsp(d_sp)
        if surface not in ("rough", "smooth"):
            raise ValueError(f"--surface must be rough or smooth, got {surface!r}")
        if n_grains < 1:
            raise ValueError(f"--n-grains must be >= 1, got {n_grains}")
        if envelope == "sphere":
            envs = [_g.SphereEnvelope()] * n_grains
        else:
            if not _Path(envelope).is_file():
                raise ValueError(f"--envelope must be 'sphere' or an existing envelope file, got {envelope!r}")
            from jamjax.physical.ct import load_envelopes, voxel_envelopes

            envs = voxel_envelopes(load_envelopes(envelope))[:n_grains]
            if len(envs) < n_grains:
                raise ValueError(f"{envelope} holds {len(envs)} envelopes, fewer than --n-grains {n_grains}")
        n_pack = packing_n if packing_n is not None else _g.default_packing_size(d_sp)
        packings = []
        for k in range(n_grains):  # engine runs first (each shows its own jamming bar), cached
            if progress:
                typer.echo(f"packing {k + 1}/{n_grains}: n={n_pack} seed={seed + k}")
            packings.append(_g.subparticle_packing(n_pack, seed=seed + k, progress=progress))
        from rich.progress import track

        grains = [
            _g.build_grain(envs[k], d_sp, surface, seed=seed + k, packing=packings[k], name=f"grain_{k}")
            for k in track(range(n_grains), description=f"building {surface} grains", disable=not progress)
        ]
        lib = _g.GrainLibrary(grains)
        lib.save(out)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    typer.echo(lib.summary().to_string(index=False))
    typer.echo(f"library written to {out}")


@grains_app.command("info")
def grains_info_cmd(
    library: str = typer.Argument(..., help="Grain library (.npz)."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON records instead of a table."),
) -> None:
    """Print one row per grain of a library (subparticles, exposed, inertia, phi_G, volume)."""
    from jamjax.grains import GrainLibrary

    try:
        lib = GrainLibrary.load(library)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    df = lib.summary()
    typer.echo(df.to_json(orient="records", indent=2) if json_out else df.to_string(index=False))
