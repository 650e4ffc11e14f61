"""A jammed (or any) engine state handed to LAMMPS: one lane of a jamjax state as input files.

:func:`export_engine_state` writes what a user needs to continue a jamjax jam in LAMMPS, e.g. on an
MPI cluster: rigid grains through :func:`jamjax.lammps.export.export_state` (``units si``, ``fix
rigid/small`` or bonded ``bpm/rotational`` grains, positions, orientations and velocities as jamjax
had them), spheres as a ``units lj`` data file and input script (jamjax's reduced units, the same
contact law, drag and time step as the engine, :func:`jamjax.lammps.run.sphere_commands`).
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
import numpy as np

from jamjax._io import write_atomic
from jamjax.engine.clumps import ClumpModel

__all__ = ["export_engine_state"]


def export_engine_state(stem: str | os.PathLike, engine, state, lane: int = 0, *, mode: str = "rigid",
                        run_steps: int = 1000) -> tuple[Path, Path]:  # fmt: skip
    """Write lane ``lane`` of ``state`` (an :class:`~jamjax.engine.Engine`'s) as ``<stem>.data`` + ``<stem>.in``.

    Grains (a :class:`~jamjax.engine.clumps.ClumpModel` engine) go through
    :func:`~jamjax.lammps.export.export_state` in ``mode`` ``"rigid"`` or ``"bpm"``; spheres are written
    in LAMMPS ``units lj`` (jamjax's reduced units), ``mode`` must then be ``"rigid"`` (the default).
    The input script runs ``run_steps`` increments at the engine's time step. Returns the two paths.
    """
    B = int(np.asarray(state.box).shape[0])
    if not (isinstance(lane, (int, np.integer)) and 0 <= lane < B):
        raise ValueError(f"lane must be in [0, {B}), got {lane!r}")
    dof = jax.tree_util.tree_map(lambda x: np.asarray(x[lane], np.float64), state.dof)
    box = np.asarray(state.box[lane], np.float64)
    mu = float(np.asarray(state.params.contact.mu)[lane])
    model = engine.model
    stem = Path(stem)
    if isinstance(model, ClumpModel):
        from jamjax.lammps.export import export_state

        grains = model.selection[int(np.asarray(state.realization)[lane])]
        return export_state(
            stem, grains, dof.s * box, dof.q, box, vcm=dof.v, angmom=dof.L, mode=mode, mu=mu,
            p_over_E=engine.protocol.p_target, nu=engine.system.nu, dt_frac=engine.protocol.dt_frac,
            run_steps=run_steps,
        )  # fmt: skip
    if mode != "rigid":
        raise ValueError(f"spheres are exported as spheres; mode {mode!r} applies to grains only")
    from jamjax.lammps.run import sphere_commands, write_sphere_data

    if not isinstance(run_steps, (int, np.integer)) or run_steps < 0:
        raise ValueError(f"run_steps must be an integer >= 0, got {run_steps!r}")
    n = dof.s.shape[0]
    w = dof.w if getattr(dof, "w", None) is not None else np.zeros((n, 3))
    data = write_sphere_data(stem.with_name(stem.name + ".data"), {"s": dof.s, "v": dof.v, "w": w, "box": box})
    cmds = sphere_commands(data.name, engine, mu) + [f"timestep {engine.dt!r}", "thermo 1000", f"run {int(run_steps)}"]
    header = (f"# jamjax sphere state (lane {lane}, mu = {mu:g}, p/E target {engine.protocol.p_target:g}); "
              "units lj = jamjax reduced units: length = sphere diameter, stress = E")  # fmt: skip
    inp = write_atomic(stem.with_name(stem.name + ".in"), "\n".join([header, *cmds]) + "\n")
    return data, inp
