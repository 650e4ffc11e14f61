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

import jamjax._progress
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


class _FakeAtoms:
    """What :func:`jamjax.lammps.run._grain_kinetic` reads from a LAMMPS instance, from numpy arrays."""

    def __init__(self, box, **atoms):
        self.box, self.atoms = box, atoms
        self.numpy = self

    def extract_setting(self, name):
        assert name == "nlocal"
        return len(self.atoms["x"])

    def extract_box(self):
        return [0.0, 0.0, 0.0], list(self.box)

    def extract_atom(self, name):
        return self.atoms[name]


def test_grain_kinetic_is_the_rigid_body_part_of_the_atoms_motion():
    from jamjax.lammps.run import _grain_kinetic

    rng = np.random.default_rng(3)
    box = np.array([6.0, 7.0, 8.0])
    grains = [rng.normal(size=(9, 3)), rng.normal(size=(14, 3))]
    com = np.array([[0.2, 3.0, 4.0], [5.9, 6.8, 0.1]])  # both straddle faces of the periodic box
    V, W = rng.normal(size=(2, 3)), rng.normal(size=(2, 3))
    x, v, w, mol = [], [], [], []
    expect = 0.0
    for k, r in enumerate(grains):
        r = r - r.mean(axis=0)
        x.append(com[k] + r)
        v.append(V[k] + np.cross(W[k], r))
        w.append(np.tile(W[k], (len(r), 1)))  # the atoms spin with their grain
        mol += [10 * k + 7] * len(r)  # any molecule IDs
        inertia = (np.sum(r * r) + 0.1 * len(r)) * np.eye(3) - r.T @ r
        expect += 0.5 * len(r) * V[k] @ V[k] + 0.5 * W[k] @ inertia @ W[k]
    x, v, w = np.concatenate(x), np.concatenate(v), np.concatenate(w)
    im = np.floor(x / box).astype(np.int64)  # wrapped into the box, with their image flags
    packed = (im[:, 0] + 512) | ((im[:, 1] + 512) << 10) | ((im[:, 2] + 512) << 20)

    def ke(v, w):
        return _grain_kinetic(_FakeAtoms(box, x=x - im * box, v=v, omega=w, molecule=np.array(mol), image=packed))

    assert ke(v, w) == pytest.approx(expect, rel=1e-12)
    # a vibration about the grain (no momentum, no angular momentum) is no rigid-body motion: it adds nothing
    dv = rng.normal(size=v.shape)
    for k in range(2):
        sel = np.array(mol) == 10 * k + 7
        r = x[sel] - x[sel].mean(axis=0)
        d = dv[sel] - dv[sel].mean(axis=0)
        inertia = np.sum(r * r) * np.eye(3) - r.T @ r
        d -= np.cross(np.linalg.solve(inertia, np.sum(np.cross(r, d), axis=0)), r)  # remove its rotation
        dv[sel] = d
    assert ke(v + dv, w) == pytest.approx(expect, rel=1e-9)
    assert ke(v + dv, w) < 0.5 * np.sum((v + dv) ** 2) + 0.05 * np.sum(w * w)  # the atoms' KE holds more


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


def test_rigid_extent_is_measured_from_the_atom_nearest_the_bounding_box_centre():
    from pathlib import Path
    from types import SimpleNamespace

    from jamjax.lammps.export import rigid_extent
    from jamjax.lammps.run import grain_commands

    # a bent chain: the bounding-box centre (1, 0.5, 0) is nearest atom (1, 0, 0), sqrt(2) from the far end
    chain = SimpleNamespace(offsets=np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [2, 1, 0]]))
    ident = np.array([[1.0, 0, 0, 0]])
    assert rigid_extent([chain], ident) == pytest.approx(math.sqrt(2.0))
    # a quarter turn about z moves the box's centre but not the distances: the same extent
    q = np.array([[math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]])
    assert rigid_extent([chain], q) == pytest.approx(math.sqrt(2.0))
    # the largest over the grains
    line = SimpleNamespace(offsets=np.array([[0.0, 0, 0], [0, 0, 3], [0, 0, 6]]))
    assert rigid_extent([chain, line], np.repeat(ident, 2, axis=0)) == pytest.approx(3.0)
    with pytest.raises(ValueError, match="orientations"):
        rigid_extent([chain, line], ident)
    with pytest.raises(ValueError, match="orientations"):  # rigid grains cannot size their halo without them
        grain_commands(Path("s.data"), Path("s.rigid"), [chain], SimpleNamespace(protocol=None))


@pytest.mark.lammps
def test_lammps_rigid_extent_is_the_one_lammps_measures(tmp_path):
    """fix rigid/small logs the largest distance from a body's owner to its atoms; the ghost cutoff the
    jams set is computed without LAMMPS and must agree with it (a shorter one stops LAMMPS)."""
    _need_lammps()
    from jamjax.grains import GrainLibrary, SphereEnvelope, build_grain, lattice_packing, library_engine
    from jamjax.lammps.export import rigid_extent
    from jamjax.lammps.run import grain_commands, grain_start, load_lammps, write_grain_data

    g = build_grain(SphereEnvelope(), 0.3, packing=lattice_packing(5, "fcc", jitter=0.05, seed=2))
    pr = Protocol(phi_init=0.05)
    model, eng = library_engine(GrainLibrary([g]), System(n=5, mu=0.2), 1, 0, pr)
    st = grain_start(model, 0, 0, pr.phi_init)
    data, infile, _ = write_grain_data(tmp_path / "s", st["grains"], st["com"], st["quat"], st["box"])
    log = tmp_path / "log.lammps"
    lmp = load_lammps().lammps(cmdargs=["-log", str(log), "-screen", "none", "-nocite"])
    try:
        cmds = grain_commands(data, infile, st["grains"], eng, quat=st["quat"])
        for c in cmds + ["thermo_style custom step", "run 0 post no"]:
            lmp.command(c)
    finally:
        lmp.close()
    line = next(x for x in log.read_text().splitlines() if "max distance from body owner" in x)
    assert float(line.split("=")[0]) == pytest.approx(rigid_extent(st["grains"], st["quat"]), rel=1e-6)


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
    monkeypatch.setattr(jamjax._progress, "LOG_EVERY_S", 0.0)
    res = run.jam_spheres(System(n=64, mu=0.2), dataclasses.replace(_FAST, max_steps=200), 0, seed=1, progress=True)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("LAMMPS spheres r0 ")]
    assert len(lines) >= 10, lines
    steps = [int(ln.split("step ")[1].split()[0].replace(",", "")) for ln in lines]
    phis = [float(ln.split("phi ")[1].split()[0]) for ln in lines]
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
    assert abs(b.phi_J - r.phi_J) < 1e-12 and b.ke_atoms_per_mass < 1e-12
    assert 0.0 <= b.ke_per_mass <= b.ke_atoms_per_mass and r.ke_atoms_per_mass is None
    with pytest.raises(Exception, match="[Bb]ond atoms|[Ll]ost atoms|[Oo]ut of range"):
        jam_grains(lib, System(n=4, mu=0.2), sc, 0, bonded=True, substeps=1)
    for bad in (dict(substeps=0), dict(substeps=2.5), dict(return_positions=True)):
        with pytest.raises(ValueError):
            jam_grains(lib, System(n=4, mu=0.2), sc, 0, bonded=True, **bad)


@pytest.mark.lammps
def test_lammps_bonded_ke_floor_splits_the_grains_motion_from_the_bonds():
    _need_lammps()
    from jamjax.engine.engine import Engine
    from jamjax.grains import SphereEnvelope, build_grain, lattice_packing
    from jamjax.lammps.run import bonded_ke_floor

    g = build_grain(SphereEnvelope(), 0.2, packing=lattice_packing(5, "fcc", jitter=0.05, seed=1))
    eng = Engine(System(n=4, mu=0.2), Protocol(phi_init=0.1), kernel="jax")
    f = bonded_ke_floor(g, eng, 8, tau=8.0)
    # the drag takes both down from the start; the grain's rigid-body motion is a part of the atoms'
    assert 0.0 < f["grain"] <= f["atoms"] < 1e-2 * f["start"]
    with pytest.raises(ValueError):
        bonded_ke_floor(g, eng, 8, tau=0.0)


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
            for c in grain_commands(data, infile, st["grains"], eng, quat=st["quat"]) + [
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
