"""``jamjax jam``: compress dilute random packings of spheres or grains to jamming."""

from __future__ import annotations

import enum
from functools import partial
from pathlib import Path

import typer

from jamjax.cli._app import app, fail, positive, report_json
from jamjax.engine.config import Protocol, System

_S, _P, _G = System(), Protocol.default(), Protocol.default_grains()


class Kernel(enum.StrEnum):
    auto = "auto"
    native = "native"
    jax = "jax"


class ExportMode(enum.StrEnum):
    rigid = "rigid"
    bpm = "bpm"


class Dtype(enum.StrEnum):
    float64 = "float64"
    float32 = "float32"


def _both(field: str) -> str:
    a, b = getattr(_P, field), getattr(_G, field)
    return f"{a:g}" if a == b else f"spheres {a:g}, grains {b:g}"


@app.command("jam")
def jam_cmd(
    n: int | None = typer.Option(
        None, "--n", help="Number of spheres (with --library: see --grains).", show_default=f"{_S.n}; 1000 with --paper"
    ),
    mu: list[float] = typer.Option(
        [_S.mu], "--mu", help="Friction coefficient; several values (--mu 0.1 --mu 0.5) jam a sweep in one call."
    ),
    realizations: int | None = typer.Option(
        None,
        "--realizations",
        "-r",
        help="Realizations per mu, vmapped.",
        show_default="2; grains 5 (10 for many-grain libraries)",
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the random insertions (the same at every mu)."),
    workers: int | None = typer.Option(
        None,
        "--workers",
        min=1,
        help="Worker processes, each with its own engine, sharing the realizations.",
        show_default="one per core on CPU ($JAMJAX_WORKERS overrides), 1 on GPU",
    ),
    lanes: int | None = typer.Option(
        None,
        "--lanes",
        min=1,
        help="Batch width per worker: a lane that finishes takes the next pending job.",
        show_default="all jobs at once with one worker, 1 per worker otherwise",
    ),
    rate: float | None = typer.Option(
        None, "--rate", help="Max strain per increment (paper 1e-6).", show_default=_both("rate")
    ),
    phi_init: float | None = typer.Option(
        None, "--phi-init", help="Packing fraction of the dilute start.", show_default=_both("phi_init")
    ),
    p_target: float = typer.Option(_P.p_target, "--p-target", help="Target isostatic pressure p/E."),
    ke_stop: float | None = typer.Option(
        None, "--ke-stop", help="KE/mass stop, reduced (paper 5.2e-29).", show_default=_both("ke_per_mass")
    ),
    dtype: Dtype = typer.Option(Dtype.float64, "--dtype", help="Precision of positions, velocities and forces."),
    dt_frac: float = typer.Option(_P.dt_frac, "--dt-frac", help="Time step / Hertz contact time at p*."),
    damping_time: float | None = typer.Option(
        None,
        "--damping-time",
        callback=positive,
        help="Background drag time constant, in Hertz contact times (rattlers come to rest).",
        show_default=f"{_P.damping_time:g}",
    ),
    gain: float | None = typer.Option(
        None,
        "--gain",
        help="Pressure controller gain: strain per increment per unit relative pressure error at p*.",
        show_default="automatic (from the contact stiffness and the time step)",
    ),
    max_steps: int = typer.Option(_P.max_steps, "--max-steps", help="Step budget; exhausted -> 'not jammed'."),
    paper: bool = typer.Option(
        False,
        "--paper",
        help="The paper's protocol (Protocol.paper(): rate 1e-6, its KE stop), 1000 spheres, 3 realizations.",
    ),
    library: Path | None = typer.Option(None, "--library", help="Grain library (.npz) to jam as rigid clumps."),
    grains: int = typer.Option(50, "--grains", help="Grains per realization with --library."),
    out: Path | None = typer.Option(None, "--out", help="Write the result JSON here."),
    history: Path | None = typer.Option(
        None, "--history", help="Plot phi, p/p* per axis and KE/mass against step (PNG)."
    ),
    xyz: Path | None = typer.Option(
        None, "--xyz", help="Write the jammed packings as extended XYZ (one frame per realization), for OVITO."
    ),
    export_lammps: Path | None = typer.Option(
        None,
        "--export-lammps",
        help="Write each jammed packing as LAMMPS input (STEM.data + STEM.in; STEM_mu<mu>_r<k> for several), "
        "to continue it in LAMMPS, e.g. on an MPI cluster.",
    ),
    save_state: Path | None = typer.Option(
        None,
        "--save-state",
        help="Write each packing as a state file for `jamjax moduli` (a .npz name; STEM_mu<mu>_r<k>.npz for "
        "several jobs, STEM the name without .npz).",
    ),
    certify: bool = typer.Option(
        True,
        "--certify/--no-certify",
        help="Certify each packing's stability (rattlers, z vs the isostatic count, zero modes); "
        "--no-certify skips it (stable is then null).",
    ),
    export_mode: ExportMode = typer.Option(
        ExportMode.rigid, "--export-mode", help="Grains: rigid bodies (fix rigid/small) or bonded BPM grains."
    ),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar (on stderr)."),
    json_out: bool = typer.Option(False, "--json", help="Print the JSON instead of the summary."),
    kernel: Kernel = typer.Option(
        Kernel.auto,
        "--kernel",
        help="Pair kernel: native (C++ XLA FFI), jax (pure jax.numpy), auto (native where it builds).",
    ),
) -> None:
    """Compress dilute random packings isostatically to p/E and print phi_J (eqn 9).

    stdout holds only the result (the summary, or the JSON with --json); progress goes to stderr.
    Exit codes: 0 jammed, 2 bad parameters, 3 not jammed, 1 any other failure.
    """
    mus = list(dict.fromkeys(float(m) for m in mu))
    if save_state is not None and save_state.suffix != ".npz":
        raise typer.BadParameter(f"--save-state must name a .npz file, got {save_state}")
    try:
        base = Protocol.paper() if paper else (_G if library is not None else _P)
        changes = {k: v for k, v in (("rate", rate), ("phi_init", phi_init), ("ke_per_mass", ke_stop), ("gain", gain),
                                     ("damping_time", damping_time)) if v is not None}  # fmt: skip
        protocol = base.replace(p_target=p_target, dt_frac=dt_frac, max_steps=max_steps, **changes)
        if library is not None:
            from jamjax.grains import GrainLibrary, default_realizations, grain_engine

            try:
                lib = GrainLibrary.load(library)
            except (ValueError, OSError, KeyError) as exc:  # an unreadable file, as in the other commands: exit 1
                fail(f"cannot read the grain library {library}: {exc}")
            R = realizations if realizations is not None else default_realizations(lib)
            system = System(n=grains, mu=max(mus), dtype=dtype.value)
            factory = partial(grain_engine, lib, system, R, seed, protocol, kernel=kernel.value, certify=certify)
        else:
            from jamjax.engine import Engine

            R = realizations if realizations is not None else (3 if paper else 2)
            system = System(n=n if n is not None else (1000 if paper else _S.n), mu=max(mus), dtype=dtype.value)
            factory = partial(Engine, system, protocol, kernel=kernel.value, certify=certify)
        eng = factory()  # here first: a bad option fails before any worker starts
    except (ValueError, TypeError, OSError) as exc:
        raise typer.BadParameter(str(exc)) from exc
    from jamjax.engine.engine import run_jobs_on

    jobs = [(m, r) for m in mus for r in range(R)]
    finals: list | None = [] if (xyz or export_lammps or save_state) else None  # each job's final packing
    try:
        results = run_jobs_on(factory, jobs, seed, lanes, workers, progress, engine=eng, snapshots=finals)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    except (RuntimeError, OSError) as exc:
        fail(exc)
    recs = [r.to_dict() for r in results]
    rec = (
        recs[0]
        if len(recs) == 1
        else {
            "mu": mus,
            "phi_J_mean": [r.phi_J_mean for r in results],
            "phi_J_std": [r.phi_J_std for r in results],
            "converged": [all(r.converged) for r in results],
            "certified_fraction": [r.certified_fraction for r in results],
            "sweep": recs,
        }
    )
    if history is not None:
        from jamjax.engine.figures import plot_history

        rec["history_figure"] = str(plot_history(results, history))
    if xyz is not None:
        from jamjax.engine.io import packing_spheres, write_xyz_frames

        frames = [packing_spheres(snap, eng.model, 0) for snap in finals]
        rec["xyz"] = str(write_xyz_frames(xyz, frames))
    if export_lammps is not None:
        from jamjax.lammps.state import export_engine_state

        def stem(j):
            mu, r = jobs[j]
            return export_lammps if len(jobs) == 1 else export_lammps.with_name(f"{export_lammps.name}_mu{mu:g}_r{r}")

        try:
            rec["lammps"] = [
                [str(p) for p in export_engine_state(stem(j), eng, snap, 0, mode=export_mode.value)]
                for j, snap in enumerate(finals)
            ]
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from exc
    if save_state is not None:
        from jamjax.mechanics.state import save_state as write_state

        def state_path(j):
            if len(jobs) == 1:
                return save_state
            mu, r = jobs[j]
            return save_state.with_name(f"{save_state.stem}_mu{mu:g}_r{r}.npz")

        try:
            rec["states"] = [str(write_state(state_path(j), eng, snap, 0)) for j, snap in enumerate(finals)]
        except OSError as exc:
            fail(exc)
    text = report_json(rec, None if out is None else str(out))
    if json_out:
        typer.echo(text)
    else:
        typer.echo("\n".join(r.summary() for r in results))
        for key, what in (("history_figure", "history plot"), ("xyz", "packings"), ("lammps", "LAMMPS input"),
                          ("states", "state files")):  # fmt: skip
            if key in rec:
                typer.echo(f"{what} written to {rec[key]}")
        if out is not None:
            typer.echo(f"result written to {out}")
    if not all(all(r.converged) for r in results):
        raise typer.Exit(code=3)  # not jammed (2 is a usage error)
