"""``jamjax calibrate``: the friction that makes grains of a given morphology jam at a target phi_J."""

from __future__ import annotations

import typer

from jamjax.cli._app import app, report_json


@app.command("calibrate")
def calibrate_cmd(
    target_phi: float = typer.Option(..., "--target-phi", help="Desired jamming fraction phi_J, in (0, 1)."),
    sphericity: float | None = typer.Option(None, "--sphericity", help="chi_S in (0, 1]."),
    roundness: float | None = typer.Option(None, "--roundness", help="chi_RD in (0, 1.05]."),
    roughness: float | None = typer.Option(None, "--roughness", help="chi_RH >= 0."),
    morphology: str | None = typer.Option(
        None, "--morphology", help="Morphology JSON with sphericity/roundness/roughness (flat or under 'mean')."
    ),
    coefficients: str = typer.Option("refit", "--coefficients", help="eqn (13) coefficients: paper | refit."),
    uncertainty: str = typer.Option("delta", "--uncertainty", help="delta | sample | bootstrap | none."),
    samples: int = typer.Option(1000, "--samples", help="Draws for --uncertainty sample / bootstrap."),
    seed: int = typer.Option(0, "--seed", help="Seed for --uncertainty sample / bootstrap."),
    target_std: float = typer.Option(0.0, "--target-std", help="1-sigma uncertainty of the target phi_J."),
    verify: bool = typer.Option(False, "--verify", help="Jam at the calibrated mu and report the phi_J reached."),
    iterate: bool = typer.Option(
        False, "--iterate", help="With --verify: secant on mu until |phi_sim - target| <= --tol."
    ),
    tol: float = typer.Option(5e-3, "--tol", help="Tolerance on the simulated phi_J (--verify / --iterate)."),
    max_iter: int = typer.Option(8, "--max-iter", help="Most simulations for --iterate."),
    n_particles: int = typer.Option(200, "--n", help="Spheres per realization for --verify."),
    realizations: int = typer.Option(2, "--realizations", "-r", help="Realizations per simulation for --verify."),
    grains: int = typer.Option(50, "--grains", help="Grains per realization for --verify --library."),
    jam_seed: int = typer.Option(0, "--jam-seed", help="Seed of the jamming runs (same at every mu)."),
    library: str | None = typer.Option(
        None, "--library", help="Grain library (.npz) to jam with --verify (rigid clumps) instead of spheres."
    ),
    json_out: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
    out: str | None = typer.Option(None, "--out", help="Also write the JSON report to this file."),
) -> None:
    """Effective friction mu for given grain descriptors and target phi_J, from eqn (13) (Section 7)."""

    from jamjax import calibration as _cal
    from jamjax.grains import library_jam_function

    if iterate and not verify:
        raise typer.BadParameter("--iterate needs --verify")
    try:
        d = _cal.resolve_descriptors(sphericity, roundness, roughness, morphology)
        jam_fn = None
        if verify:  # build the simulator first so that a bad --library fails before any output
            jam_fn = (
                library_jam_function(library, n_grains=grains, realizations=realizations, seed=jam_seed, progress=True)
                if library is not None
                else _cal.sphere_jam_function(n_particles, realizations, jam_seed, progress=True)
            )
        rep = _cal.calibrate_report(
            d["sphericity"],
            d["roundness"],
            d["roughness"],
            target_phi,
            coefficients=coefficients,
            uncertainty=uncertainty,
            n_samples=samples,
            seed=seed,
            target_std=target_std,
        )
        rep["descriptor_source"] = d["source"]
        if not json_out:
            typer.echo(_cal.format_report(rep))
        if verify:
            if not rep["reachable"]:
                raise ValueError("--verify: the target is not reachable by eqn (13); nothing to simulate")

            def show(r):
                if not json_out:
                    std = "" if r["phi_std"] is None else f" +- {r['phi_std']:.4f}"
                    typer.echo(
                        f"  sim {r['iteration']}: mu = {r['mu']:.4g} ({r['step']}) -> phi_J = {r['phi']:.4f}"
                        f"{std} ({r['n_converged']}/{r['n_total']} jammed), phi - target = {r['residual']:+.4f}"
                    )

            if not json_out:
                typer.echo(f"verify: {jam_fn.description if hasattr(jam_fn, 'description') else 'simulator'}")
            rep["verify"] = _cal.verify(rep, jam_fn, tol=tol, iterate=iterate, max_iter=max_iter, callback=show)
            if not json_out:
                v = rep["verify"]
                typer.echo(
                    f"verify: phi_J at the eqn (13) mu = {v['phi_sim']:.4f} (target {v['target_phi']:g}, "
                    f"{'within' if v['within_tol'] else 'outside'} tol {tol:g})"
                )
                if iterate:
                    typer.echo(
                        f"iterate: {v['message']}; best mu = {v['mu_sim']:.4g} -> phi_J = {v['phi_sim_at_mu_sim']:.4f}"
                    )
                for w in v["warnings"]:
                    typer.echo(f"warning: {w}")
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    text = report_json(rep, out)
    if json_out:
        typer.echo(text)
