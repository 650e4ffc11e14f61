"""``jamjax grains``: build and inspect BPM grain libraries.

Exit codes: 0 done; 2 a bad command line (an unknown choice, a missing file, d_sp outside (0, 1), an
``--out`` that is not ``.npz``, options that do not go together, an envelope with no subparticle inside),
reported with the usage; 1 a runtime failure (an unreadable library or envelope file, a packing run
that fails, a file that cannot be written), with its message on stderr and no traceback.
stdout holds only the result (the table); progress bars and log lines go to stderr.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import typer

from jamjax.cli._app import app, fail, log

grains_app = typer.Typer(no_args_is_help=True, help="Build and inspect BPM grain libraries (Section 3).")
app.add_typer(grains_app, name="grains")


class Surface(StrEnum):
    """Grain surface (``jamjax.grains.build_grain``): carved as is, or wall-smoothed (sphere envelope only)."""

    rough = "rough"
    smooth = "smooth"


def _npz_out(value: Path) -> Path:
    if value.suffix != ".npz":
        raise typer.BadParameter(f"the library is a .npz file: the name must end in .npz, got {str(value)!r}")
    return value


def _load_envelopes(envelope: str, n_grains: int) -> list:
    from jamjax.physical.ct import load_envelopes, voxel_envelopes

    if not Path(envelope).is_file():
        raise typer.BadParameter(
            f"must be 'sphere' or an existing envelope file (.npz of `jamjax ct`), got {envelope!r}",
            param_hint="--envelope",
        )
    try:
        envs = voxel_envelopes(load_envelopes(envelope))
    except Exception as exc:  # np.load of a foreign file raises several kinds: the file, not the command line
        fail(f"cannot read the envelope file {envelope}: {exc}")
    if len(envs) < n_grains:
        raise typer.BadParameter(
            f"{envelope} holds {len(envs)} envelopes, fewer than --n-grains {n_grains}", param_hint="--n-grains"
        )
    return envs[:n_grains]


@grains_app.command("build")
def grains_build_cmd(
    envelope: str = typer.Option(
        "sphere", "--envelope", help="sphere, or an envelope file (.npz written by `jamjax ct segment/library`)."
    ),
    d_sp: float = typer.Option(0.2, "--d-sp", help="Subparticle diameter / grain diameter, in (0, 1) (Table 2)."),
    surface: Surface = typer.Option(
        Surface.rough, "--surface", help="rough: carved as is; smooth: wall-smoothed (sphere envelope only)."
    ),
    n_grains: int = typer.Option(
        1,
        "--n-grains",
        min=1,
        help="Grains in the library (distinct shapes, one packing seed each); not the grains per "
        "realization of `jamjax jam --grains`.",
    ),
    seed: int = typer.Option(0, "--seed", help="Packing seed of the first grain (grain k uses seed + k)."),
    packing_n: int | None = typer.Option(
        None,
        "--packing-n",
        min=2,
        help="Subparticles per packing.",
        show_default="from --d-sp: the smallest box >= D + 1 subparticle diameters, at least 500",
    ),
    out: Path = typer.Option(..., "--out", dir_okay=False, callback=_npz_out, help="Library file to write (.npz)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars and log lines (stderr)."),
) -> None:
    """Pack subparticles (cached), carve envelopes, optionally smooth, save a GrainLibrary."""
    from jamjax import grains as _g

    try:
        _g.check_dsp(d_sp)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--d-sp") from exc
    if envelope == "sphere":
        envs = [_g.SphereEnvelope()] * n_grains
    else:
        if surface is Surface.smooth:
            raise typer.BadParameter("wall smoothing applies to the sphere envelope only", param_hint="--surface")
        envs = _load_envelopes(envelope, n_grains)
    n_pack = packing_n if packing_n is not None else _g.default_packing_size(d_sp)
    try:
        packings = []
        for k in range(n_grains):  # engine runs first (each shows its own jamming bar), cached
            if progress:
                log(f"packing {k + 1}/{n_grains}: n={n_pack} seed={seed + k}")
            packings.append(_g.subparticle_packing(n_pack, seed=seed + k, progress=progress))
    except ValueError as exc:  # e.g. too few subparticles for a periodic box: --packing-n
        raise typer.BadParameter(str(exc), param_hint="--packing-n") from exc
    except (RuntimeError, OSError) as exc:
        fail(exc)
    from jamjax._progress import track

    steps = track(range(n_grains), f"building {surface} grains", enabled=progress)
    try:
        grains = [
            _g.build_grain(envs[k], d_sp, surface.value, seed=seed + k, packing=packings[k], name=f"grain_{k}")
            for k in steps
        ]
        lib = _g.GrainLibrary(grains)
    except ValueError as exc:  # e.g. an envelope with no subparticle inside at this d_sp
        raise typer.BadParameter(str(exc)) from exc
    try:
        lib.save(out)
    except OSError as exc:
        fail(exc)
    typer.echo(lib.summary().to_string(index=False))
    typer.echo(f"library written to {out}")


@grains_app.command("info")
def grains_info_cmd(
    library: Path = typer.Argument(..., exists=True, dir_okay=False, help="Grain library (.npz)."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON records instead of the table."),
) -> None:
    """Print one row per grain of a library (subparticles, exposed, inertia, phi_G, volume)."""
    from jamjax.grains import GrainLibrary

    try:
        lib = GrainLibrary.load(library)
    except (ValueError, OSError) as exc:  # the file exists but is not a readable library
        fail(exc)
    df = lib.summary()
    typer.echo(df.to_json(orient="records", indent=2) if json_out else df.to_string(index=False))
