"""A jamjax engine state exported to LAMMPS input (jamjax.lammps.state, ``jamjax jam --export-lammps``):
grains whole across faces with their jamjax centres, spheres at their positions; optionally read back
by LAMMPS itself (marker ``lammps``)."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

from jamjax.engine import Protocol
from jamjax.lammps.export import export_units
from jamjax.lammps.state import export_engine_state


def _section(lines, name):
    i = lines.index(name) + 2
    rows = []
    while i < len(lines) and lines[i].strip():
        rows.append(lines[i].split())
        i += 1
    return rows


@pytest.fixture(scope="module")
def grain_jam():
    from jamjax.grains import GrainLibrary, build_grain, jam_library, lattice_packing

    p = lattice_packing(cells=6, kind="fcc", jitter=0.05, seed=0)
    g = build_grain("sphere", d_sp=0.2, packing=p, centre=[4.0, 4.0, 4.0])
    res, st, eng = jam_library(
        GrainLibrary([g]), n_grains=8, mu=0.3, realizations=2, return_state=True,
        protocol=Protocol(rate=5e-4, phi_init=0.12, ke_per_mass=1e-14, max_steps=1500, gain=3e-4),
    )  # fmt: skip
    return res, st, eng


def test_grain_state_bodies_are_the_engine_bodies(grain_jam, tmp_path):
    """Unwrapping the exported atoms with their image flags puts every body's centre of mass where the
    engine has it (modulo the box): the grains cross faces in a compressed box, and stay whole."""
    _, st, eng = grain_jam
    data, inp = export_engine_state(tmp_path / "g", eng, st, lane=1)
    lines = data.read_text().splitlines()
    u = export_units(0.2)
    box = np.asarray(st.box[1]) * u.length_m
    atoms = np.array(_section(lines, "Atoms # bpm/sphere"), float)
    x = atoms[:, 5:8] + atoms[:, 8:11] * box
    com_engine = np.asarray(st.dof.s[1]) * box
    crossing = 0
    for k, mol in enumerate(np.unique(atoms[:, 1])):
        xs = x[atoms[:, 1] == mol]
        c = xs.mean(axis=0)  # equal-mass subparticles: the centroid is the centre of mass
        d = (c - com_engine[k]) / box
        np.testing.assert_allclose(d - np.round(d), 0.0, atol=1e-9)
        crossing += int(np.any(np.abs(atoms[atoms[:, 1] == mol, 8:11]) > 0))
    assert crossing > 0  # some body did straddle a face (else the test would not test the flags)
    assert "Velocities" in lines  # the engine's velocities and angular momenta travel with it
    script = inp.read_text()
    assert "rigid/small" in script and "0.3" in script.split("pair_style")[1].splitlines()[0]  # lane mu


def test_sphere_state_positions_and_script(jammed64, tmp_path):
    eng, res, st = jammed64
    data, inp = export_engine_state(tmp_path / "s", eng, st, lane=0, run_steps=0)
    lines = data.read_text().splitlines()
    rows = np.array(_section(lines, "Atoms # sphere"), float)
    assert rows.shape[0] == 64
    x = np.asarray(st.dof.s[0]) * np.asarray(st.box[0])
    np.testing.assert_allclose(rows[np.argsort(rows[:, 0]), 4:7], x, rtol=1e-12, atol=1e-12)
    script = inp.read_text()
    assert "units lj" in script and f"timestep {eng.dt!r}" in script and "run 0" in script
    with pytest.raises(ValueError, match="lane"):
        export_engine_state(tmp_path / "x", eng, st, lane=5)
    with pytest.raises(ValueError, match="grains only"):
        export_engine_state(tmp_path / "x", eng, st, mode="bpm")


@pytest.mark.lammps
def test_lammps_reads_the_sphere_state_at_the_engine_pressure(jammed64, tmp_path):
    """LAMMPS, reading the exported jammed spheres (springs start at zero there), measures the pressure
    the engine measures for the same positions and velocities without springs."""
    if importlib.util.find_spec("lammps") is None:
        pytest.skip("LAMMPS python module not installed (optional extra)")
    from jamjax.lammps.run import lammps_available, load_lammps

    if lammps_available()[0] is None:
        pytest.skip("LAMMPS not usable")
    eng, res, st = jammed64
    data, inp = export_engine_state(tmp_path / "s", eng, st, lane=0, run_steps=0)
    lmp = load_lammps().lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"])
    import os

    cwd = os.getcwd()
    try:
        os.chdir(tmp_path)
        for line in inp.read_text().splitlines():
            if line and not line.startswith("#") and not line.startswith("run"):
                lmp.command(line)
        from lammps import LMP_STYLE_GLOBAL, LMP_TYPE_VECTOR

        lmp.command("compute tt all temp")
        lmp.command("compute pv all pressure tt")
        lmp.command("thermo_style custom step c_pv[1]")
        lmp.command("run 0")
        pv = lmp.extract_compute("pv", LMP_STYLE_GLOBAL, LMP_TYPE_VECTOR)
        p_lmp = [pv[0], pv[1], pv[2]]
    finally:
        os.chdir(cwd)
        lmp.close()
    x = np.asarray(st.dof.s[0]) * np.asarray(st.box[0])
    fresh = eng.state_from_arrays(x, np.asarray(st.box[0]), velocities=np.asarray(st.dof.v[0]),
                                  angular_velocities=np.asarray(st.dof.w[0]))  # fmt: skip
    p_jj = np.asarray(fresh.pressure[0])
    assert math.isfinite(p_lmp[0]) and np.all(p_jj > 0)
    # not to rounding: jamjax's first evaluation already advances the springs by v_t dt (its incremental
    # law), LAMMPS's set-up pass does not; at a held jammed state that term is tiny
    np.testing.assert_allclose(p_lmp, p_jj, rtol=1e-4)
