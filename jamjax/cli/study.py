"""``jamjax study``: resumable studies of grain type x d_sp x mu.

Exit codes: 0 every case of the study is recorded; 3 cases remain (``--max-cases``, or cases that were not
run): rerun the same command to resume; 2 a bad command line (an unknown preset or grain type, a missing
file, irregular grains without ``--envelopes``, an ``--out`` folder holding a study with other settings, an
unknown ``--executor``, a malformed ``--scheduler`` or one without ``--executor dask``), with the usage; 1 a
runtime failure (an unreadable study folder, an engine failure, Dask not installed, a scheduler that does
not answer), with its message on stderr and no traceback; 130 interrupted (finished cases are kept).
stdout holds only the result (the summary, or the JSON with ``--json``); the progress bar and the
per-case log lines go to stderr.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import re
import sys
from enum import StrEnum
from pathlib import Path

import typer

from jamjax.cli._app import app, fail, log, positive


class Preset(StrEnum):
    """``jamjax.workflows.study.PRESETS``."""

    quick = "quick"
    paper = "paper"


class ExecutorKind(StrEnum):
    """``jamjax.workflows.executors.EXECUTORS``: where the cases run."""

    local = "local"
    dask = "dask"


@dataclasses.dataclass(frozen=True)
class SchedulerAddress:
    """A Dask scheduler address: ``tcp://host:port`` (or another Dask protocol: ``tls://``, ``ucx://``, ...), or
    ``host:port`` (tcp)."""

    # not a str subclass: typer would take a str subclass (a sequence) for a list option
    address: str

    def __str__(self) -> str:
        return self.address


_ADDRESS = re.compile(r"(?:[A-Za-z][A-Za-z0-9+.-]*://)?(?:\[[0-9A-Fa-f:.]+\]|[^\s/:\[\]]+)(?::\d{1,5})?")


def _scheduler(value: str) -> SchedulerAddress:
    """``--scheduler``: an address of the form Dask takes (checked here: exit 2, not a connection timeout)."""
    value = value.strip()
    if not _ADDRESS.fullmatch(value):
        raise typer.BadParameter(f"{value!r} is not a scheduler address (tcp://host:port)")
    return SchedulerAddress(value)


class GrainType(StrEnum):
    """Grain types of Table 2 (``jamjax.workflows.study.GRAIN_TYPES``)."""

    regular_rough = "regular_rough"
    regular_smooth = "regular_smooth"
    irregular = "irregular"


_TYPES = "|".join(t.value for t in GrainType)


def _types(value: list[str] | None) -> list[GrainType]:
    """``--types`` repeated and/or comma-separated, each one of :class:`GrainType`; [] when not given."""
    if not value:
        return []  # not None: typer at its floor (0.15.4) takes len() of what a list option's callback returns
    names = [t.strip() for v in value for t in v.split(",") if t.strip()]
    bad = [t for t in names if t not in GrainType.__members__]
    if bad:
        raise typer.BadParameter(f"{', '.join(map(repr, bad))} not one of {_TYPES.replace('|', ', ')}")
    return list(dict.fromkeys(GrainType(t) for t in names))


def _defaults() -> dict[str, str]:
    """What each preset uses where an option is left out (shown in --help)."""
    from jamjax.workflows.study import PAPER_REALIZATIONS, TABLE2, preset

    q, p = preset("quick"), preset("paper")

    def both(f, fmt="g"):
        a, b = format(f(q), fmt), format(f(p), fmt)
        return a if a == b else f"quick {a}; paper {b}"

    def listed(values) -> str:
        return ", ".join(f"{v:g}" for v in sorted(set(values)))

    return {
        "types": "quick regular_rough; paper all three",
        "d_sp": f"quick {listed(c.d_sp for c in q.cases)}; paper Table 2 ({listed(TABLE2['regular_rough'])})",
        "mu": f"quick {listed(c.mu for c in q.cases)}; paper {listed(c.mu for c in p.cases)} (Table 2)",
        "realizations": f"quick {q.cases[0].realizations}; paper {PAPER_REALIZATIONS['regular_rough']} regular, "
        f"{PAPER_REALIZATIONS['irregular']} irregular",
        "grains": both(lambda s: s.settings.n_grains),
        "rate": both(lambda s: s.settings.jam.rate),
        "ke_stop": both(lambda s: s.settings.jam.ke_per_mass, ".3g"),
        "phi_init": both(lambda s: s.settings.jam.phi_init),
        "damping_time": both(lambda s: s.settings.jam.damping_time),
        "max_steps": both(lambda s: s.settings.jam.max_steps, ","),
        "nu": both(lambda s: s.settings.nu),
    }


_D = _defaults()


def _check_folder(folder: Path, spec) -> None:
    """An --out folder that holds a study with other settings is a bad --out (exit 2); unreadable: exit 1."""
    manifest = folder / "study.json"
    if not manifest.is_file():
        return
    try:
        old = json.loads(manifest.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        fail(f"{manifest} is not a readable study manifest: {exc}")
    from jamjax.workflows.study import recorded_settings

    new = json.loads(json.dumps(spec.settings.to_dict()))
    theirs = recorded_settings(old) if isinstance(old, dict) else {}
    if theirs != new:
        diff = {k: (theirs.get(k), v) for k, v in new.items() if theirs.get(k) != v}
        raise typer.BadParameter(
            f"{folder} holds a study run with other settings (old, new: {diff}); use another folder or the same "
            "options",
            param_hint="--out",
        )


@app.command("study")
def study_cmd(
    preset: Preset = typer.Option(
        Preset.quick, "--preset", help="quick (minutes) or paper (Table 2 in full, the paper's protocol)."
    ),
    out: Path | None = typer.Option(
        None,
        "--out",
        file_okay=False,
        help="Study folder; rerun the same command to resume.",
        show_default="out/study_<preset>",
    ),
    types: list[str] | None = typer.Option(
        None,
        "--types",
        metavar=f"<{_TYPES}>",
        callback=_types,
        help="Grain types (repeat the option, or a comma list).",
        show_default=_D["types"],
    ),
    d_sp: list[float] | None = typer.Option(
        None, "--d-sp", help="Subparticle diameters / grain diameter (repeat the option).", show_default=_D["d_sp"]
    ),
    mu: list[float] | None = typer.Option(
        None, "--mu", help="Friction coefficients (repeat the option).", show_default=_D["mu"]
    ),
    realizations: int | None = typer.Option(
        None, "--realizations", "-r", min=1, help="Realizations per case.", show_default=_D["realizations"]
    ),
    grains: int | None = typer.Option(
        None, "--grains", min=2, help="Grains per realization.", show_default=_D["grains"]
    ),
    rate: float | None = typer.Option(
        None, "--rate", callback=positive, help="Max strain per increment.", show_default=_D["rate"]
    ),
    ke_stop: float | None = typer.Option(
        None, "--ke-stop", callback=positive, help="KE/mass stop, reduced units.", show_default=_D["ke_stop"]
    ),
    phi_init: float | None = typer.Option(
        None, "--phi-init", help="Packing fraction of the dilute start.", show_default=_D["phi_init"]
    ),
    damping_time: float | None = typer.Option(
        None,
        "--damping-time",
        callback=positive,
        help="Background drag time constant, in Hertz contact times (the paper has none; some is needed for "
        "rattlers to come to rest).",
        show_default=_D["damping_time"],
    ),
    max_steps: int | None = typer.Option(
        None, "--max-steps", min=1, help="Step budget per case.", show_default=_D["max_steps"]
    ),
    nu: float | None = typer.Option(
        None,
        "--nu",
        min=-0.99,
        max=0.49,
        help="Poisson's ratio of the contact law; sets the tangential stiffness, k_t/k_n = 3(1-nu)/(2-nu) "
        "(the paper does not state it).",
        show_default=_D["nu"],
    ),
    packing_n: int | None = typer.Option(
        None,
        "--packing-n",
        min=2,
        help="Subparticles of the packing each regular grain is carved from.",
        show_default="the smallest box one grain wide (jamjax.grains.default_packing_size)",
    ),
    packing_p: float | None = typer.Option(
        None,
        "--packing-p",
        callback=positive,
        help="p/E that packing is jammed to.",
        show_default="the paper's 1e-5",
    ),
    wall_fraction: float | None = typer.Option(
        None,
        "--wall-fraction",
        min=0.0,
        help="Amplitude of the smoothing wall's oscillation, a fraction of the grain diameter (regular_smooth "
        "grains; the paper gives no schedule).",
        show_default="0.2 (jamjax.grains.WALL_FRACTION)",
    ),
    wall_amplitude: float | None = typer.Option(
        None,
        "--wall-amplitude",
        min=0.0,
        help="The same amplitude in subparticle diameters, one value for every d_sp (replaces --wall-fraction).",
        show_default="--wall-fraction of the grain diameter",
    ),
    seed: int = typer.Option(0, "--seed", help="Insertion and grain-building seed."),
    envelopes: Path | None = typer.Option(
        None,
        "--envelopes",
        exists=True,
        dir_okay=False,
        help="CT envelopes (.npz of `jamjax ct library`) for irregular grains.",
        show_default="none (irregular cases need it)",
    ),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Rerun recorded cases that did not jam."),
    max_cases: int | None = typer.Option(
        None, "--max-cases", min=1, help="Run at most this many new cases.", show_default="all that remain"
    ),
    executor: ExecutorKind = typer.Option(
        ExecutorKind.local,
        "--executor",
        help="Where the cases run: local (this process, one after the other) or dask (one task per case on a "
        "Dask cluster; pip install 'jamjax[dask]').",
    ),
    scheduler: SchedulerAddress | None = typer.Option(
        None,
        "--scheduler",
        metavar="ADDRESS",
        parser=_scheduler,
        help="With --executor dask: the scheduler of a running cluster (tcp://host:8786).",
        show_default="a local cluster, one worker per core",
    ),
    plot_only: bool = typer.Option(False, "--plot-only", help="Only (re)draw the figures from the results."),
    plot: bool = typer.Option(True, "--plot/--no-plot", help="Draw Figs. 12-14, 16 analogues."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show the progress bar (stderr)."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Run a resumable study (grain type x d_sp x mu x realizations); results.csv loads with the dataset.

    stdout holds only the result (the summary, or the JSON with --json); progress and log lines go to stderr.
    --executor dask runs each case as a task on a Dask cluster (local, or --scheduler ADDRESS); the results
    merge into the same files here.
    Exit codes: 0 all cases done, 3 cases remain (rerun to resume), 2 bad parameters, 1 any other failure.
    """
    from jamjax.workflows import study as _study

    tl = [t.value for t in types] if types else None
    overrides = dict(n_grains=grains, rate=rate, ke_per_mass=ke_stop, phi_init=phi_init, damping_time=damping_time,
                     max_steps=max_steps, seed=seed, nu=nu, packing_n=packing_n, packing_p=packing_p,
                     wall_fraction=wall_fraction, wall_amplitude=wall_amplitude)  # fmt: skip
    try:
        spec = _study.preset(preset.value, grain_types=tl, d_sps=d_sp or None, mus=mu or None,
                             realizations=realizations, **overrides)  # fmt: skip
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    if not plot_only and envelopes is None and any(c.grain_type == "irregular" for c in spec.cases):
        raise typer.BadParameter(
            "the study has irregular cases, which need CT envelopes (the envelopes_selected.npz of "
            "`jamjax ct library`); or leave them out with --types regular_rough --types regular_smooth",
            param_hint="--envelopes",
        )
    if wall_amplitude is not None and wall_fraction is not None:
        raise typer.BadParameter("give the wall's amplitude one way", param_hint="--wall-amplitude, --wall-fraction")
    for value, hint in ((wall_amplitude, "--wall-amplitude"), (wall_fraction, "--wall-fraction")):
        if value is not None and not any(c.grain_type == "regular_smooth" for c in spec.cases):
            raise typer.BadParameter("only regular_smooth grains are smoothed by a wall", param_hint=hint)
    if scheduler is not None and executor != ExecutorKind.dask:
        raise typer.BadParameter("a scheduler address needs --executor dask", param_hint="--scheduler")
    folder = out if out is not None else Path("out") / f"study_{preset.value}"
    _check_folder(folder, spec)
    from jamjax.workflows.executors import make_executor

    try:
        # a Dask cluster starts (or is connected to) only when there is a case to run
        ex = make_executor(executor.value, scheduler and scheduler.address) if not plot_only else None
    except ImportError as exc:
        fail(exc)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--scheduler") from exc
    try:
        with contextlib.redirect_stdout(sys.stderr), ex or contextlib.nullcontext():  # prints are log lines
            rep = _study.run_and_plot(
                preset.value,
                folder,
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
                log=log,
                executor=ex,
                **overrides,
            )
    except KeyboardInterrupt:
        typer.echo("interrupted: finished cases are saved; rerun the same command to resume", err=True)
        raise typer.Exit(130) from None
    except (ValueError, RuntimeError, OSError) as exc:  # the options were checked above: the run itself failed
        fail(exc)
    if json_out:
        typer.echo(json.dumps(rep, indent=2))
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
        if not json_out:
            log(f"{rep['remaining']} cases remain: rerun the same command to resume")
        raise typer.Exit(3)
