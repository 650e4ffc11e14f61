"""``jamjax jam``: compress dilute random packings of spheres or grains to jamming."""

from __future__ import annotations

import typer

from jamjax.cli._app import app, report_json

# light (numpy only): the jam help states the real defaults
from jamjax.engine.config import DEFAULT_GRAIN_PROTOCOL as _DG
from jamjax.engine.config import DEFAULT_SCENE as _DS


@app.command("jam")
def jam_cmd(
    n: int | None = typer.Option(None, "--n", help=f"Number of spheres (default scene: {_DS['n']})."),
    mu: float | None = typer.Option(None, "--mu", help=f"Friction coefficient (default scene: {_DS['mu']:g})."),
    realizations: int | None = typer.Option(
        None, "--realizations", "-r", help=f"Realizations, vmapped (default {_DS['realizations']})."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the random insertions."),
    rate: float | None = typer.Option(
        None, "--rate", help=f"Max strain per increment (paper 1e-6; default {_DS['rate']:g}, grains {_DG['rate']:g})."
    ),
    phi_init: float | None = typer.Option(
        None,
        "--phi-init",
        help=f"Packing fraction of the dilute start (paper 0.1; default {_DS['phi_init']:g}, "
        f"grains {_DG['phi_init']:g}).",
    ),
    p_target: float = typer.Option(1e-5, "--p-target", help="Target isostatic pressure p/E."),
    ke_stop: float | None = typer.Option(
        None,
        "--ke-stop",
        help=f"KE/mass stop, reduced (paper 5.2e-29; default {_DS['ke_per_mass']:g}, grains {_DG['ke_per_mass']:g}).",
    ),
    dtype: str = typer.Option("float64", "--dtype", help="float64 | float32."),
    dt_frac: float | None = typer.Option(
        None, "--dt-frac", help="Time step / Hertz contact time at p* (default 0.02, as --paper)."
    ),
    max_steps: int = typer.Option(2_000_000, "--max-steps", help="Step budget; exhausted -> 'not jammed'."),
    paper: bool = typer.Option(False, "--paper", help="The paper's protocol: phi_init 0.1, rate 1e-6 (slow)."),
    library: str | None = typer.Option(None, "--library", help="Grain library (.npz) to jam as rigid clumps."),
    grains: int = typer.Option(50, "--grains", help="Grains per realization with --library."),
    out: str | None = typer.Option(None, "--out", help="Write the result JSON here."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    json_out: bool = typer.Option(False, "--json", help="Print the JSON instead of the summary."),
    kernel: str = typer.Option(
        "auto",
        "--kernel",
        help="Pair kernel: native (C++ XLA FFI, fast) | jax (pure jax.numpy) | auto "
        "(native where it builds, else jax with a warning).",
    ),
) -> None:
    """Compress dilute random packings isostatically to p/E and print phi_J (eqn 9)."""
    d = dict(_DS)
    if (
        library is not None
    ):  # grains: DEFAULT_GRAIN_PROTOCOL (dilute start); 5 realizations (10 for many-grain libraries)
        from jamjax.grains import GrainLibrary

        try:
            lib_obj = GrainLibrary.load(library)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from exc
        d.update(_DG, realizations=5 if len(lib_obj) == 1 else 10)
        library = lib_obj
    if paper:
        from jamjax.engine.units import ReducedUnits

        d.update(
            n=1000,
            phi_init=0.1,
            rate=1e-6,
            realizations=3,
            ke_per_mass=ReducedUnits().paper_ke_per_mass(),
            dt_frac=0.02,
        )
    for key, val in (
        ("n", n),
        ("mu", mu),
        ("realizations", realizations),
        ("rate", rate),
        ("phi_init", phi_init),
        ("ke_per_mass", ke_stop),
        ("dt_frac", dt_frac),
    ):
        if val is not None:
            d[key] = val
    R = int(d.pop("realizations"))
    try:
        if library is not None:
            from jamjax.engine.clumps import jam_library

            res = jam_library(
                library,
                n_grains=grains,
                mu=d["mu"],
                realizations=R,
                seed=seed,
                rate=d["rate"],
                phi_init=d["phi_init"],
                p_target=p_target,
                ke_per_mass=d["ke_per_mass"],
                dtype=dtype,
                max_steps=max_steps,
                dt_frac=float(d["dt_frac"]),
                progress=progress,
                kernel=kernel,
            )
        else:
            from jamjax.engine.config import Scene
            from jamjax.engine.engine import jam

            scene = Scene(
                n=int(d["n"]),
                mu=float(d["mu"]),
                rate=float(d["rate"]),
                phi_init=float(d["phi_init"]),
                p_target=p_target,
                ke_per_mass=float(d["ke_per_mass"]),
                seed=seed,
                dtype=dtype,
                max_steps=max_steps,
                dt_frac=float(d["dt_frac"]),
            )
            res = jam(scene, realizations=R, progress=progress, kernel=kernel)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    rec = res.to_dict()
    text = report_json(rec, out)
    if json_out:
        typer.echo(text)
    else:
        typer.echo(res.summary())
        if out is not None:
            typer.echo(f"result written to {out}")
    if not all(rec["converged"]):
        raise typer.Exit(code=3)  # not jammed (2 is a usage error)
