"""``jamjax calibrate``: the friction that makes grains of a given morphology jam at a target phi_J.

Exit codes: 0 calibrated (also when the target is out of reach: the report says so); 2 a bad command line
(an unknown choice, a missing file, a descriptor or target out of range, options that do not go together,
``--verify`` of an unreachable target), with the usage; 3 ``--verify`` ran but no realization jammed at
some mu (the report so far is still printed); 1 any other failure (an unreadable morphology or library
file, an engine failure, a file that cannot be written), with its message on stderr and no traceback.
stdout holds only the result (the text, or the JSON with ``--json``); progress bars go to stderr.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path

import typer

from jamjax.cli._app import app, fail, nonnegative, positive, report_json


class Coefficients(StrEnum):
    """Which eqn (13): the paper's printed coefficients or the refit on the shipped 71 rows."""

    paper = "paper"
    refit = "refit"


class Uncertainty(StrEnum):
    """How mu_std is computed (``jamjax.calibration.calibrate``)."""

    delta = "delta"
    sample = "sample"
    bootstrap = "bootstrap"
    none = "none"


class _NotJammed(Exception):
    """No realization of a --verify simulation jammed: exit 3."""


def _figure(value: Path | None) -> Path | None:
    from jamjax.calibration.figure import check_figure_path

    if value is None:
        return None
    try:
        return check_figure_path(value)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc


def _jammed_only(jam_fn):
    """``jam_fn`` that raises :class:`_NotJammed` when no realization converged (instead of a ValueError)."""

    def f(mu: float):
        res = jam_fn(mu)
        conv = getattr(res, "converged", None)
        if conv is not None and not any(bool(c) for c in conv):
            raise _NotJammed(
                f"no realization jammed at mu = {mu:.4g} ({len(conv)} run): phi_J cannot be measured there"
            )
        return res

    f.description = getattr(jam_fn, "description", "simulator")  # type: ignore[attr-defined]
    return f


def _simulator(library: Path | None, grains: int, n: int, realizations: int, seed: int, progress: bool):
    """The jam function of --verify; a bad size exits 2, an unreadable library or engine failure exits 1."""
    from jamjax import calibration as _cal

    lib = None
    if library is not None:
        from jamjax.grains import GrainLibrary

        try:
            lib = GrainLibrary.load(library)
        except (ValueError, OSError) as exc:  # the file exists but is not a readable library
            fail(exc)
    try:
        if lib is None:
            return _cal.sphere_jam_function(n, realizations, seed, progress=progress)
        from jamjax.grains import library_jam_function

        return library_jam_function(lib, n_grains=grains, realizations=realizations, seed=seed, progress=progress)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    except (RuntimeError, OSError) as exc:
        fail(exc)


@app.command("calibrate")
def calibrate_cmd(
    target_phi: float = typer.Option(..., "--target-phi", help="Desired jamming fraction phi_J, in (0, 1)."),
    target_std: float = typer.Option(
        0.0, "--target-std", callback=nonnegative, help="1-sigma uncertainty of the target phi_J (added to mu_std)."
    ),
    sphericity: float | None = typer.Option(
        None, "--sphericity", help="chi_S in (0, 1].", show_default="from --morphology"
    ),
    roundness: float | None = typer.Option(
        None, "--roundness", help="chi_RD in (0, 1.05].", show_default="from --morphology"
    ),
    roughness: float | None = typer.Option(None, "--roughness", help="chi_RH >= 0.", show_default="from --morphology"),
    morphology: Path | None = typer.Option(
        None,
        "--morphology",
        exists=True,
        dir_okay=False,
        help="Morphology JSON with sphericity/roundness/roughness (flat or under 'mean', as `jamjax morph --json`).",
        show_default="none: give --sphericity, --roundness and --roughness",
    ),
    coefficients: Coefficients = typer.Option(Coefficients.refit, "--coefficients", help="eqn (13) coefficients."),
    uncertainty: Uncertainty = typer.Option(
        Uncertainty.delta, "--uncertainty", help="How mu_std is computed (docs/calibration.md)."
    ),
    samples: int = typer.Option(1000, "--samples", min=10, help="Draws for --uncertainty sample / bootstrap."),
    seed: int = typer.Option(
        0,
        "--seed",
        help="Seed of the --uncertainty sample/bootstrap draws and of the --verify insertions (the same at every mu).",
    ),
    verify: bool = typer.Option(False, "--verify", help="Jam at the calibrated mu and report the phi_J reached."),
    iterate: bool = typer.Option(
        False, "--iterate", help="With --verify: secant on mu until |phi_sim - target| <= --tol."
    ),
    tol: float = typer.Option(5e-3, "--tol", callback=positive, help="Tolerance on the simulated phi_J (--verify)."),
    max_iter: int = typer.Option(8, "--max-iter", min=2, help="Most simulations for --iterate."),
    n: int = typer.Option(200, "--n", min=2, help="Spheres per realization for --verify (without --library)."),
    realizations: int = typer.Option(2, "--realizations", "-r", min=1, help="Realizations per --verify simulation."),
    grains: int = typer.Option(50, "--grains", min=1, help="Grains per realization for --verify --library."),
    library: Path | None = typer.Option(
        None,
        "--library",
        exists=True,
        dir_okay=False,
        help="Grain library (.npz) that --verify jams as rigid clumps.",
        show_default="none: --verify jams monodisperse spheres",
    ),
    figure: Path | None = typer.Option(
        None,
        "--figure",
        dir_okay=False,
        callback=_figure,
        help="PNG of eqn (13) phi_J(mu) with the target, the solution mu +- mu_std and the --verify points.",
        show_default="no figure",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show --verify progress bars (stderr)."),
    json_out: bool = typer.Option(False, "--json", help="Print the JSON instead of the text."),
    out: Path | None = typer.Option(
        None, "--out", dir_okay=False, help="Also write the JSON report here.", show_default="not written"
    ),
) -> None:
    """Effective friction mu for given grain descriptors and target phi_J, from eqn (13) (Section 7).

    stdout holds only the result (the text, or the JSON with --json); progress goes to stderr.
    Exit codes: 0 done, 2 bad parameters, 3 a --verify run where nothing jammed, 1 any other failure.
    """
    from jamjax import calibration as _cal

    if iterate and not verify:
        raise typer.BadParameter("--iterate refines mu against the simulator: add --verify", param_hint="--iterate")
    if library is not None and not verify:
        raise typer.BadParameter("--library is the simulator of --verify: add --verify", param_hint="--library")
    if morphology is not None:
        try:
            _cal.load_morphology_json(morphology)
        except ValueError as exc:  # the file's content, not the command line
            fail(exc)
    try:
        d = _cal.resolve_descriptors(sphericity, roundness, roughness, morphology)
        rep = _cal.calibrate_report(
            d["sphericity"],
            d["roundness"],
            d["roughness"],
            target_phi,
            coefficients=coefficients.value,
            uncertainty=uncertainty.value,
            n_samples=samples,
            seed=seed,
            target_std=target_std,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    rep["descriptor_source"] = d["source"]
    if verify and not rep["reachable"]:
        lo, hi = rep["phi_range"]
        raise typer.BadParameter(
            f"the target {target_phi:g} is not reachable by eqn (13) for these descriptors (phi_J over mu >= 0: "
            f"[{'-inf' if lo is None else f'{lo:.4f}'}, {'inf' if hi is None else f'{hi:.4f}'}]); nothing to simulate",
            param_hint="--verify",
        )
    jam_fn = _simulator(library, grains, n, realizations, seed, progress) if verify else None
    if not json_out:
        typer.echo(_cal.format_report(rep))

    not_jammed = None
    if verify:
        done: list[dict] = []

        def show(r: dict) -> None:
            done.append(r)
            if not json_out:
                std = "" if r["phi_std"] is None else f" +- {r['phi_std']:.4f}"
                typer.echo(
                    f"  sim {r['iteration']}: mu = {r['mu']:.4g} ({r['step']}) -> phi_J = {r['phi']:.4f}"
                    f"{std} ({r['n_converged']}/{r['n_total']} jammed), phi - target = {r['residual']:+.4f}"
                )

        checked = _jammed_only(jam_fn)
        if not json_out:
            typer.echo(f"verify: {checked.description}")
        try:
            rep["verify"] = _cal.verify(rep, checked, tol=tol, iterate=iterate, max_iter=max_iter, callback=show)
        except _NotJammed as exc:
            not_jammed = str(exc)
            rep["verify"] = {"error": not_jammed, "target_phi": target_phi, "tol": tol, "iterations": done}
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from exc
        except (RuntimeError, OSError) as exc:
            fail(exc)
        v = rep["verify"]
        if not json_out and not_jammed is None:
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
    try:
        if figure is not None:
            rep["figure"] = str(_cal.plot_calibration(rep, figure))
        text = report_json(rep, out)
    except OSError as exc:
        fail(exc)
    if json_out:
        typer.echo(text)
    else:
        if figure is not None:
            typer.echo(f"figure written to {rep['figure']}")
        if out is not None:
            typer.echo(f"report written to {out}")
    if not_jammed is not None:
        typer.echo(f"not jammed: {not_jammed}", err=True)
        raise typer.Exit(3)
