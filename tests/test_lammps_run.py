"""Tests of jamjax.lammps.run: the ported controller rule, and (optional, marker ``lammps``) full
LAMMPS jams of a tiny sphere scene and a tiny grain packing.

The LAMMPS tests are skipped when the ``lammps`` module (extra ``lammps``: ``pip install lammps
mpich``) is missing or cannot load its library.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math

import numpy as np
import pytest

from jamjax.engine import Protocol, System
from jamjax.lammps.run import PressureController

P = 1e-5


def _ctl(rule="jamjax", **kw):
    base = dict(p_target=P, rate=1e-4, band=0.01, gain=1e-6, ke_stop=1.0, rule=rule)
    base.update(kw)
    return PressureController(**base)


# --- the controller rule (no LAMMPS needed) -----------------------------------------------------------
def test_jamjax_rule_gain_schedule_and_cap():
    c = _ctl()
    assert c.initial_strain() == [1e-4] * 3  # jamjax starts every axis at the cap
    # far below target the scheduled gain is large: the strain sits at the cap; far above, the gain is
    # small (stiff packing) and the box expands slowly
    s = c.update([0.0, 1e-9, 3 * P])
    assert s[:2] == [1e-4, 1e-4]
    assert s[2] == pytest.approx(1e-6 * 3 ** (-5 / 6) * (1 - 3), rel=1e-12)
    # near the target: strain = g (1 - p/p*) with g = gain (p/p*)^(-5/6), below the cap
    s = c.update([0.9 * P, 0.98 * P, 1.002 * P])
    assert s[0] == pytest.approx(1e-6 * 0.9 ** (-5 / 6) * 0.1, rel=1e-12)
    assert s[1] == pytest.approx(1e-6 * 0.98 ** (-5 / 6) * 0.02, rel=1e-12)
    assert s[2] == 0.0  # within band/2: no strain on that axis
    assert not c.hold


def test_jamjax_rule_hold_hysteresis_and_stop():
    c = _ctl()
    c.update([0.9 * P] * 3)
    assert not c.hold
    # every axis within band/2: held
    assert c.update([1.004 * P, 0.996 * P, P]) == [0.0] * 3 and c.hold
    # still held while every axis stays within the band (between band/2 and band)
    assert c.update([1.008 * P, 0.993 * P, P]) == [0.0] * 3 and c.hold
    assert c.jammed([1.008 * P, 0.993 * P, P], ke=0.5)
    assert not c.jammed([1.008 * P, 0.993 * P, P], ke=2.0)  # KE above the stop
    # one axis leaves the band: released, only that axis moves
    s = c.update([1.02 * P, 0.993 * P, P])
    assert not c.hold and s[0] < 0 and s[1] > 0 and s[2] == 0.0
    assert not c.jammed([1.0 * P] * 3, ke=0.0)  # in band but not held (a read must hold it first)


def test_paper_rule_fixed_increments_with_dead_band():
    c = _ctl("paper")
    assert c.update([0.5 * P, 1.5 * P, 1.005 * P]) == [1e-4, -1e-4, 0.0]
    assert c.update([0.989 * P, 1.011 * P, 0.999 * P]) == [1e-4, -1e-4, 0.0]
    assert c.jammed([1.005 * P, 0.995 * P, P], ke=0.1) and not c.jammed([1.02 * P, P, P], ke=0.1)


def test_controller_rejects_bad_input():
    with pytest.raises(ValueError, match="rule"):
        _ctl("pid")
    with pytest.raises(ValueError, match="gain"):
        _ctl(gain=-1.0)
    with pytest.raises(ValueError, match="rate"):
        _ctl(rate=float("nan"))
    with pytest.raises(ValueError, match="pressures"):
        _ctl().update([P, P, float("nan")])
    with pytest.raises(ValueError, match="pressures"):
        _ctl().update([P, P])


def test_starting_state_is_jamjax_insertion():
    from jamjax.engine import Engine
    from jamjax.lammps.run import sphere_start

    sc, pr = System(n=20), Protocol(phi_init=0.2)
    st = sphere_start(sc, pr, 1, seed=3)
    eng_state = Engine(sc, pr).init(2, seed=3)
    np.testing.assert_array_equal(st["s"], np.asarray(eng_state.dof.s[1]))  # what the engine inserts
    np.testing.assert_array_equal(st["box"], np.asarray(eng_state.box[1]))
    assert not np.array_equal(sphere_start(sc, pr, 0, seed=3)["s"], st["s"])  # realizations differ
    with pytest.raises(ValueError, match="realization"):
        sphere_start(sc, pr, -1)
    with pytest.raises(ValueError, match="float64"):
        sphere_start(System(n=20, dtype="float32"), Protocol(ke_per_mass=1e-10), 0)


# --- LAMMPS (optional) ------------------------------------------------------------------------------------
def _need_lammps():
    if importlib.util.find_spec("lammps") is None:
        pytest.skip("LAMMPS python module not installed (optional extra: pip install lammps mpich)")
    from jamjax.lammps.run import lammps_available

    mod, why = lammps_available()
    if mod is None:
        pytest.skip(f"LAMMPS not usable: {why}")


# fast protocol: 64 spheres from phi 0.3 at 5e-4 strain per increment, loose KE stop
_FAST = Protocol(phi_init=0.3, rate=5e-4, ke_per_mass=1e-12, max_steps=100_000)


@pytest.mark.lammps
def test_lammps_sphere_jam_matches_jamjax():
    _need_lammps()
    from jamjax.engine.engine import jam
    from jamjax.lammps.run import jam_spheres

    sy, sc = System(n=64, mu=0.2), _FAST
    lm = jam_spheres(sy, sc, 0, seed=1)
    assert lm.converged and lm.reason == "jammed", lm.reason
    # LAMMPS stopped by the same rule: every axis within the 1 % band, KE below the stop
    assert np.all(np.abs(np.asarray(lm.pressure_over_E) / sc.p_target - 1) <= sc.band)
    assert lm.ke_per_mass <= sc.ke_per_mass
    assert lm.n_atoms == 64 and lm.steps < sc.max_steps
    jj = jam(sy, sc, realizations=1, seed=1)
    assert jj.converged[0]
    # same starting state and protocol: phi_J agrees within 0.01, the realization spread of 64 spheres.
    # A wrong unit, drag or controller in either code shifts it by more (frictionless contacts would).
    assert abs(lm.phi_J - jj.phi_J[0]) < 0.01, (lm.phi_J, jj.phi_J[0])
    assert 0.55 < lm.phi_J < 0.66


@pytest.mark.lammps
def test_lammps_jam_prints_progress_lines_to_a_log(monkeypatch, capsys):
    _need_lammps()
    from jamjax.lammps import run

    # pytest's captured stderr is not a terminal, as a log file: plain lines, not a live bar
    monkeypatch.setattr(run, "LOG_EVERY_S", 0.0)
    res = run.jam_spheres(System(n=64, mu=0.2), dataclasses.replace(_FAST, max_steps=200), 0, seed=1, progress=True)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("LAMMPS spheres r0: step ")]
    assert len(lines) >= 10, lines
    steps = [int(ln.split("step ")[1].split(",")[0].replace(",", "")) for ln in lines]
    phis = [float(ln.split("phi ")[1].split(",")[0]) for ln in lines]
    assert steps == sorted(steps) and steps[-1] <= res.steps == 200
    assert phis == sorted(phis) and phis[-1] > 0.3  # compressing from phi_init 0.3, nothing jammed yet


@pytest.mark.lammps
def test_lammps_grain_jam_keeps_grains_rigid():
    _need_lammps()
    from jamjax.grains import GrainLibrary, SphereEnvelope, build_grain, lattice_packing
    from jamjax.lammps.run import jam_grains

    g = build_grain(SphereEnvelope(), 0.2, packing=lattice_packing(5, "fcc", jitter=0.05, seed=1))
    lib = GrainLibrary([g])
    sc = Protocol(phi_init=0.1, rate=5e-4, ke_per_mass=1e-14, max_steps=4000)
    res, ex = jam_grains(lib, System(n=4, mu=0.2), sc, 0, return_positions=True)
    assert res.n_bodies == 4 and res.n_atoms == 4 * g.n
    assert res.phi_J > 0.1 * 1.5  # compressed (4,000 increments at <= 5e-4)
    assert np.all(np.isfinite(res.pressure_over_E)) and math.isfinite(res.ke_per_mass)
    assert max(res.pressure_over_E) > 0  # grains came into contact
    # each grain rigid: its atoms keep the library's intra-grain distances
    x, mol, off = ex["x"], ex["molecule"], ex["offsets"]
    for m in np.unique(mol):
        a, o = x[mol == m], off[mol == m]
        da = np.linalg.norm(a[:, None] - a[None], axis=-1)
        do = np.linalg.norm(o[:, None] - o[None], axis=-1)
        assert np.max(np.abs(da - do)) < 1e-9
    # the bodies carry the whole grain's mass and inertia (infile), not those of the exposed atoms
    np.testing.assert_allclose(ex["body_mass"], g.mass, rtol=1e-12)
    np.testing.assert_allclose(np.sort(ex["body_inertia"], axis=1), np.tile(np.sort(g.inertia), (4, 1)), rtol=1e-9)


@pytest.mark.lammps
def test_lammps_bonded_grains_compress_whole_and_need_their_substeps():
    """The paper's bonded grains: the same start compressed, finite, every atom kept; at the engine's own time
    step (one LAMMPS step per increment) the stiff bonds blow up, which LAMMPS reports as an error."""
    _need_lammps()
    from jamjax.grains import GrainLibrary, SphereEnvelope, build_grain, lattice_packing
    from jamjax.lammps.run import jam_grains

    g = build_grain(SphereEnvelope(), 0.2, packing=lattice_packing(5, "fcc", jitter=0.05, seed=1))
    lib = GrainLibrary([g])
    sc = Protocol(phi_init=0.1, rate=5e-4, ke_per_mass=1e-14, max_steps=1500)
    res = jam_grains(lib, System(n=4, mu=0.2), sc, 0, bonded=True)
    assert res.n_bodies == 4 and res.n_atoms == 4 * g.n and res.steps == 1500
    assert res.phi_J > 0.1 * 1.5  # compressed like the rigid grains (1,500 increments at <= 5e-4)
    assert np.all(np.isfinite(res.pressure_over_E)) and math.isfinite(res.ke_per_mass)
    # before the grains touch, the box carries them rigidly: the same box as rigid grains, and no ringing
    # (remapped atom by atom, the bonds would ring at KE/mass ~1e-6 here)
    dilute = Protocol(phi_init=0.1, rate=5e-4, ke_per_mass=1e-14, max_steps=300)
    b, r = (jam_grains(lib, System(n=4, mu=0.2), dilute, 0, bonded=k) for k in (True, False))
    assert max(map(abs, r.pressure_over_E)) == 0.0 and r.ke_per_mass == 0.0  # no contact yet
    assert abs(b.phi_J - r.phi_J) < 1e-12 and b.ke_per_mass < 1e-12
    with pytest.raises(Exception, match="[Bb]ond atoms|[Ll]ost atoms|[Oo]ut of range"):
        jam_grains(lib, System(n=4, mu=0.2), sc, 0, bonded=True, substeps=1)
    for bad in (dict(substeps=0), dict(substeps=2.5), dict(return_positions=True)):
        with pytest.raises(ValueError):
            jam_grains(lib, System(n=4, mu=0.2), sc, 0, bonded=True, **bad)


@pytest.mark.lammps
def test_lammps_grain_drag_is_jamjax_drag():
    """Free grains with initial v and L lose both as exp(-t / tau_drag), as jamjax's body drag does."""
    _need_lammps()
    import tempfile
    from pathlib import Path

    from lammps import LMP_STYLE_LOCAL, LMP_TYPE_ARRAY

    from jamjax.grains import GrainLibrary, SphereEnvelope, build_grain, lattice_packing, library_engine
    from jamjax.lammps.run import grain_commands, grain_start, load_lammps, write_grain_data

    g = build_grain(SphereEnvelope(), 0.2, packing=lattice_packing(5, "fcc", jitter=0.05, seed=1))
    pr = Protocol(phi_init=0.02)  # dilute: no contacts
    model, eng = library_engine(GrainLibrary([g]), System(n=3, mu=0.2), 1, 0, pr)
    st = grain_start(model, 0, 0, pr.phi_init)
    v0 = np.array([[1e-3, -2e-3, 5e-4]] * 3)
    L0 = np.array([[0.05, -0.02, 0.03]] * 3)
    n = 400
    with tempfile.TemporaryDirectory() as tmp:
        data, infile, _ = write_grain_data(
            Path(tmp) / "s", st["grains"], st["com"], st["quat"], st["box"], vcm=v0, angmom=L0
        )
        lmp = load_lammps().lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite"])
        try:
            for c in grain_commands(data, infile, st["grains"], eng) + [
                "compute rl all rigid/local integ vx vy vz angmomx angmomy angmomz",
                "thermo_style custom step",
                "thermo 1000000",
                f"run {n}",
            ]:
                lmp.command(c)
            out = np.array(lmp.numpy.extract_compute("rl", LMP_STYLE_LOCAL, LMP_TYPE_ARRAY), float)
        finally:
            lmp.close()
    decay = math.exp(-n * eng.dt / eng.tau_drag)
    assert decay < 0.6
    # the drag acts on half-step velocities (as in jamjax): the discrete decay differs from the
    # exponential by ~2e-4 after 400 steps; a drag off by the interior atoms' share (23 %) or by the
    # sphere term of the inertia (~4 %) would miss by far more
    np.testing.assert_allclose(out[:, :3], v0 * decay, rtol=1e-3)
    np.testing.assert_allclose(out[:, 3:], L0 * decay, rtol=1e-3)


def test_missing_lammps_module_says_how_to_install(monkeypatch):
    import sys

    import jamjax.lammps.run as lr

    monkeypatch.setattr(lr, "_LAMMPS", None)
    monkeypatch.setitem(sys.modules, "lammps", None)  # `import lammps` raises ImportError
    with pytest.raises(ImportError, match="pip install lammps mpich"):
        lr.load_lammps()
    mod, why = lr.lammps_available()
    assert mod is None and "lammps" in why
