"""``jamjax calibrate-grains``: from a micro-CT stack of sand to the friction its BPM grains must use.

One command for the whole path of :mod:`jamjax.workflows.sand_to_mu` (Sections 2, 3.1, 3.5, 4, 5, 7):
segment the stack, build the PSD-matched irregular library at ``--d-sp``, measure its morphology, solve
eqn (13) for a first mu, then jam the library and iterate on mu until the simulated phi_J lies within
the target's uncertainty. The target is ``--target-phi`` (``--target-std``) or the ASTM D7481 trials of
``--lab-trials``. Everything lands in ``--out`` and a rerun with the same arguments continues there.

Exit codes: 0 a mu was found; 4 no mu in [0, --mu-max] reaches the target (the report gives the simulated
range and what would change it); 5 not converged within --max-jams (rerun with more: the jams are kept);
3 no realization jammed at some mu; 2 a bad command line, or an --out folder made with other arguments;
1 any other failure (an unreadable stack, nothing segmented, an engine failure), message on stderr.
stdout holds only the result (the text, or the JSON with ``--json``); progress goes to stderr.
"""

from __future__ import annotations

import contextlib
from enum import StrEnum
from pathlib import Path

import typer

from jamjax.cli._app import app, fail, nonnegative, positive, report_json
from jamjax.cli.physical import _BRIGHT, _MINV, _RESAMPLE, _SEP, _SMOOTH, _THR, _VOXEL, Basis
from jamjax.cli.study import ExecutorKind, SchedulerAddress, _scheduler


class ProtocolName(StrEnum):
    """The compression of the jams (:func:`jamjax.workflows.sand_to_mu.protocol_preset`)."""

    default = "default"
    fast = "fast"
    quick = "quick"
    paper = "paper"


def _png(value: Path | None) -> Path | None:
    if value is not None and value.suffix.lower() != ".png":
        raise typer.BadParameter(f"the figure is a PNG: the file name must end in .png, got {str(value)!r}")
    return value


def _at_least(n: int):
    def check(value: int | None) -> int | None:
        if value is not None and value < n:
            raise typer.BadParameter(f"must be >= {n}, got {value}")
        return value

    return check


def _logger(enabled: bool):
    """Log lines on stderr through rich (plain text: a message's brackets are not markup)."""
    if not enabled:
        return None
    from rich.console import Console

    console = Console(stderr=True)
    return lambda msg: console.print(msg, markup=False, highlight=False)


@app.command("calibrate-grains")
def calibrate_grains_cmd(
    stack: Path = typer.Argument(
        ..., exists=True, readable=True, help="Micro-CT stack: a 3D TIFF or a folder of 2D TIFF slices."
    ),
    d_sp: float = typer.Option(
        ..., "--d-sp", callback=positive, help="Subparticle / grain diameter of the BPM grains (paper 0.1, 0.083)."
    ),
    target_phi: float | None = typer.Option(
        None, "--target-phi", show_default="from --lab-trials", help="Target jamming fraction phi_J, in (0, 1)."
    ),
    target_std: float | None = typer.Option(
        None, "--target-std", callback=nonnegative, show_default="0", help="1-sigma uncertainty of --target-phi."
    ),
    lab_trials: Path | None = typer.Option(
        None,
        "--lab-trials",
        exists=True,
        dir_okay=False,
        show_default="none",
        help="ASTM D7481 trials CSV (mass_g, density_g_cm3[, density_uncertainty_g_cm3]): the target is their "
        "mean density / solid density, its std the mean trial uncertainty (Section 2, Table 1).",
    ),
    solid_density: float = typer.Option(
        2.65, "--solid-density-g-cm3", callback=positive, help="Grain solid density for --lab-trials; silica 2.65."
    ),
    voxel_um: float | None = _VOXEL,
    resample: bool = _RESAMPLE,
    min_separation_um: float = _SEP,
    threshold: str = _THR,
    bright: bool = _BRIGHT,
    presmooth_vox: float = _SMOOTH,
    min_voxels: int = _MINV,
    psd_csv: Path | None = typer.Option(
        None,
        "--psd",
        exists=True,
        dir_okay=False,
        show_default="the paper stand-in log-normal, 152-777 um as +-3 sigma",
        help="Reference PSD CSV (size + % finer or frequency) the library is matched to.",
    ),
    ref_d50_um: float | None = typer.Option(
        None, "--ref-d50-um", callback=positive, show_default="none", help="Log-normal reference PSD: median (um)."
    ),
    ref_sigma_ln: float | None = typer.Option(
        None, "--ref-sigma-ln", callback=positive, show_default="0.2 with --ref-d50-um", help="Its log-normal sigma."
    ),
    basis: Basis = typer.Option(Basis.mass, "--basis", help="Basis of the cumulative PSDs."),
    target_rmse_pct: float = typer.Option(
        3.0, "--target-rmse-pct", callback=positive, help="The PSD match stops below this RMSE (%); paper 3."
    ),
    grains: int | None = typer.Option(
        None, "--grains", callback=_at_least(2), show_default="50; --quick 6", help="Grains per realization."
    ),
    realizations: int | None = typer.Option(
        None,
        "--realizations",
        "-r",
        callback=_at_least(1),
        show_default="10 (the paper's irregular grains); --quick 2",
        help="Realizations per mu: the same insertions at every mu.",
    ),
    protocol: ProtocolName | None = typer.Option(
        None,
        "--protocol",
        show_default="default; --quick quick",
        help="Compression: default (Protocol.default_grains), fast (10x its strain cap), quick, paper.",
    ),
    packing_n: int | None = typer.Option(
        None,
        "--packing-n",
        callback=_at_least(2),
        show_default="sized for --d-sp; --quick 300",
        help="Subparticles of the packing the grains are carved from.",
    ),
    px_per_grain: float = typer.Option(
        900.0, "--px-per-grain", callback=positive, help="Morphology: px per grain D_2D (paper ~900)."
    ),
    mu_max: float = typer.Option(
        1.0, "--mu-max", callback=positive, help="Largest friction tried (70 of eqn (13)'s 71 rows have mu <= 1)."
    ),
    tol: float | None = typer.Option(
        None,
        "--tol",
        callback=positive,
        show_default="the target's std, or 0.005 without one",
        help="Done when |simulated phi_J - target| <= this.",
    ),
    max_jams: int = typer.Option(8, "--max-jams", min=1, help="Most search jams (each one mu's realizations)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the grain selections, insertions and packing."),
    workers: int | None = typer.Option(
        None,
        "--workers",
        callback=_at_least(1),
        show_default="$JAMJAX_WORKERS, else one per core",
        help="Worker processes the realizations spread over (with --executor dask and no --scheduler: the "
        "local cluster's workers).",
    ),
    executor: ExecutorKind = typer.Option(
        ExecutorKind.local,
        "--executor",
        help="Where the realizations of each mu run: local (worker processes on this machine) or dask (one "
        "task per realization on a Dask cluster; pip install 'jamjax[dask]').",
    ),
    scheduler: SchedulerAddress | None = typer.Option(
        None,
        "--scheduler",
        metavar="ADDRESS",
        parser=_scheduler,
        help="With --executor dask: the scheduler of a running cluster (tcp://host:8786).",
        show_default="a local cluster, --workers workers or one per core",
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        file_okay=False,
        show_default="out/calibrate-grains/<stack>_dsp<d_sp>[_quick]",
        help="Folder of the library, the jams and the report; a rerun with the same arguments continues there.",
    ),
    figure: Path | None = typer.Option(
        None,
        "--figure",
        callback=_png,
        show_default="<out>/sand_to_mu.png only",
        help="Also write the figure (phi_J vs mu, target band, eqn (13)) here.",
    ),
    quick: bool = typer.Option(
        False,
        "--quick",
        help="Small and fast: 6 grains, 2 realizations, the quick protocol, a 300-subparticle packing "
        "(checks the machinery in minutes; its mu belongs to that protocol).",
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress lines and bars on stderr."),
    json_out: bool = typer.Option(False, "--json", help="Print the JSON report instead of the text."),
) -> None:
    """Stack -> PSD-matched BPM library -> morphology -> eqn (13) -> jam and iterate on mu -> the friction.

    stdout holds only the result; progress goes to stderr. Exit codes: 0 found, 4 unreachable,
    5 not converged within --max-jams, 3 nothing jammed, 2 bad parameters, 1 other failures.
    """
    from jamjax.physical.ct import VoxelSizeError
    from jamjax.workflows import sand_to_mu as s2m

    if (target_phi is None) == (lab_trials is None):
        raise typer.BadParameter("give exactly one of --target-phi and --lab-trials", param_hint="--target-phi")
    if lab_trials is not None and target_std is not None:
        raise typer.BadParameter("--lab-trials has its own uncertainty: drop --target-std", param_hint="--target-std")
    if d_sp >= 1:
        raise typer.BadParameter(f"--d-sp is the subparticle / grain diameter ratio, below 1; got {d_sp}")
    if psd_csv is not None and ref_d50_um is not None:
        raise typer.BadParameter("give --psd or --ref-d50-um, not both")
    if ref_sigma_ln is not None and ref_d50_um is None:
        raise typer.BadParameter("--ref-sigma-ln needs --ref-d50-um")
    if scheduler is not None and executor != ExecutorKind.dask:
        raise typer.BadParameter("a scheduler address needs --executor dask", param_hint="--scheduler")
    if scheduler is not None and workers is not None:
        raise typer.BadParameter(
            "--workers sizes a local cluster: leave it out with --scheduler", param_hint="--workers"
        )
    try:
        if lab_trials is not None:
            target = s2m.Target.from_lab_trials(lab_trials, solid_density)
        else:
            target = s2m.Target(float(target_phi), 0.0 if target_std is None else float(target_std), "command line")
    except ValueError as exc:
        if lab_trials is not None:  # the table's content
            fail(exc)
        raise typer.BadParameter(str(exc), param_hint="--target-phi") from exc
    try:
        settings = s2m.SandSettings.make(
            d_sp,
            quick=quick,
            psd_csv=psd_csv,
            ref_d50_um=ref_d50_um,
            ref_sigma_ln=ref_sigma_ln,
            voxel_um=voxel_um,
            resample_isotropic=resample,
            min_separation_um=min_separation_um,
            threshold=threshold,
            grains_bright=bright,
            presmooth_sigma_vox=presmooth_vox,
            min_grain_voxels=min_voxels,
            basis=basis.value,
            target_rmse_pct=target_rmse_pct,
            n_grains=grains,
            realizations=realizations,
            protocol=None if protocol is None else protocol.value,
            packing_n=packing_n,
            px_per_grain=px_per_grain,
            mu_max=mu_max,
            seed=seed,
        )
    except ValueError as exc:
        if psd_csv is not None and "PSD" in str(exc):  # a malformed reference file
            fail(exc)
        raise typer.BadParameter(str(exc)) from exc
    if out is None:
        out = Path("out") / "calibrate-grains" / f"{stack.stem}_dsp{d_sp:g}{'_quick' if quick else ''}"
    log = _logger(progress)
    ex = None
    if executor == ExecutorKind.dask:
        from jamjax.workflows.executors import make_executor

        try:  # the cluster starts (or is connected to) at the first jam that is not recorded
            kw = {} if scheduler is not None or workers is None else {"n_workers": workers}
            ex = make_executor("dask", scheduler and scheduler.address, **kw)
        except ImportError as exc:
            fail(exc)
    try:
        run = s2m.SandToMu(stack, settings, out, workers=workers, executor=ex, progress=progress, log=log)
    except s2m.FolderMismatch as exc:
        raise typer.BadParameter(str(exc), param_hint="--out") from exc
    except (ValueError, OSError) as exc:
        fail(exc)
    if log is not None:
        where = f" on {ex!r}" if ex is not None else ""
        log(f"calibrate-grains: working in {out} ({len(run.records)} jams recorded there){where}")
    try:
        with run, ex or contextlib.nullcontext():
            rep = run.calibrate(target, tol=tol, max_jams=max_jams, figure=figure)
        text = report_json(rep, None)
    except VoxelSizeError as exc:
        raise typer.BadParameter(str(exc), param_hint="--voxel-um") from exc
    except (ValueError, RuntimeError, OSError) as exc:
        fail(exc)
    typer.echo(text if json_out else s2m.format_sand_report(rep) + f"\nfigure: {rep['figure']}")
    code = s2m.STATUS_EXIT[rep["status"]]
    if code:
        typer.echo(f"{rep['status'].replace('_', ' ')}: {rep['message']}", err=True)
        raise typer.Exit(code)
