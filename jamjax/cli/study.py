"""``jamjax study``: resumable studies of grain type x d_sp x mu."""

from __future__ import annotations

import typer

from jamjax.cli._app import app


@app.command("study")
def study_cmd(
    preset: str = typer.Option("quick", "--preset", help="quick (minutes) | paper (Table 2 in full, paper protocol)."),
    out: str | None = typer.Option(None, "--out", help="Study folder (default out/study_<preset>); rerun to resume."),
    types: str | None = typer.Option(None, "--types", help="Comma list: regular_rough,regular_smooth,irregular."),
    d_sp: list[float] | None = typer.Option(None, "--d-sp", help="Subparticle diameters (repeat the option)."),
    mu: list[float] | None = typer.Option(None, "--mu", help="Friction coefficients (repeat the option)."),
    realizations: int | None = typer.Option(None, "--realizations", "-r", help="Realizations per case."),
    grains: int | None = typer.Option(None, "--grains", help="Grains per realization (paper 50, quick 12)."),
    rate: float | None = typer.Option(None, "--rate", help="Max strain per increment."),
    ke_stop: float | None = typer.Option(None, "--ke-stop", help="KE/mass stop, reduced."),
    phi_init: float | None = typer.Option(None, "--phi-init", help="Packing fraction of the dilute start."),
    max_steps: int | None = typer.Option(None, "--max-steps", help="Step budget per case."),
    seed: int | None = typer.Option(None, "--seed", help="Insertion and grain-building seed."),
    envelopes: str | None = typer.Option(None, "--envelopes", help="CT envelopes (.npz) for irregular grains."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Rerun recorded cases that did not jam."),
    max_cases: int | None = typer.Option(None, "--max-cases", help="Run at most this many new cases."),
    plot_only: bool = typer.Option(False, "--plot-only", help="Only (re)draw the figures from the results."),
    plot: bool = typer.Option(True, "--plot/--no-plot", help="Draw Figs. 12-14, 16 analogues."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Run a resumable study (grain type x d_sp x mu x realizations); results.csv loads with the dataset."""
    import json as _json

    from jamjax.workflows import study as _study

    try:
        tl = [t.strip() for t in types.split(",") if t.strip()] if types else None
        if max_cases is not None and max_cases < 1:
            raise ValueError(f"--max-cases must be >= 1, got {max_cases}")
        rep = _study.run_and_plot(
            preset,
            out,
            grain_types=tl,
            d_sps=d_sp or None,
            mus=mu or None,
            realizations=realizations,
            envelopes=envelopes,
            retry_failed=retry_failed,
            max_cases=max_cases,
            plot=plot,
            run=not plot_only,
            progress=progress,
            log=None if json_out else typer.echo,
            n_grains=grains,
            rate=rate,
            ke_per_mass=ke_stop,
            phi_init=phi_init,
            max_steps=max_steps,
            seed=seed,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    except KeyboardInterrupt:
        typer.echo("interrupted: finished cases are saved; rerun the same command to resume", err=True)
        raise typer.Exit(130) from None
    if json_out:
        typer.echo(_json.dumps(rep, indent=2))
    else:
        typer.echo(
            f"{rep['done']}/{rep['cases']} cases done ({rep['ok']} jammed) in {rep['folder']}; "
            f"results: {rep['results']}"
        )
        for r in rep["rows"]:
            typer.echo(
                f"  {r['grain_type']:15s} d_sp {r['d_sp']:.3f} mu {r['mu']:.2f}: phi_J {r['phi_j']:.4f}"
                + (f" +- {r['phi_j_std']:.4f}" if r["phi_j_std"] is not None else "")
                + f"  (S {r['sphericity']:.3f}, RD {r['roundness']:.3f}, RH {r['roughness']:.3f})"
            )
        for k, v in rep["figures"].items():
            typer.echo(f"  {k}: {v}")
    if rep["remaining"]:
        raise typer.Exit(3)
