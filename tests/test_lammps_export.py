"""Tests of jamjax.lammps.export: BPM bonds, bond coefficients, quaternions, molecule/data/input files.

The LAMMPS run test is optional: it needs the ``lammps`` extra (``pip install lammps mpich``) and
is skipped when the module is not installed.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from jamjax.grains import Grain, SphereEnvelope, build_grain, lattice_packing
from jamjax.lammps.export import (
    body_atoms,
    bond_coefficients,
    bpm_bonds,
    export_state,
    export_units,
    packing_positions,
    quat_to_matrix,
    write_molecule,
    write_packing,
)


@pytest.fixture(scope="module")
def grain() -> Grain:
    return build_grain(SphereEnvelope(), 0.2, packing=lattice_packing(5, "fcc", jitter=0.05, seed=1))


def _cubic_packing(grain: Grain, seed: int = 0):
    G = 8
    com = np.array([[i, j, k] for i in range(2) for j in range(2) for k in range(2)], float) * 6.5 + 3.0
    q = np.random.default_rng(seed).normal(size=(G, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return [grain] * G, com, q, np.full(3, 13.0)


# --- bonds ---------------------------------------------------------------------------------------------
def test_bonds_mean_coordination_12(grain):
    b = bpm_bonds(grain)
    assert b.shape == (6 * grain.n, 2)
    assert 2 * b.shape[0] / grain.n == pytest.approx(12.0)
    assert np.all(b[:, 0] < b[:, 1]) and b.max() < grain.n
    assert len({tuple(p) for p in b}) == b.shape[0]  # no duplicate bond
    # the shortest pairs: every fcc nearest-neighbour pair (distance ~1) is bonded, and no bond is
    # longer than the third fcc shell (sqrt 3) plus the jitter
    L = np.linalg.norm(grain.offsets[b[:, 0]] - grain.offsets[b[:, 1]], axis=1)
    d = np.linalg.norm(grain.offsets[:, None] - grain.offsets[None], axis=-1)
    n_nn = int(np.sum(np.triu(d < 1.2, 1)))
    assert np.sum(L < 1.2) == n_nn
    assert L.max() < math.sqrt(3) + 0.2
    with pytest.raises(ValueError, match="coordination"):
        bpm_bonds(np.zeros((5, 3)) + np.arange(5)[:, None])  # 5 subparticles: at most 4 bonds each


def test_bond_coefficients_beam_relations():
    c = bond_coefficients(E=2.0, nu=0.25, length=1.0, radius=0.5)
    A, I = math.pi / 4, math.pi / 64
    G = 2.0 / 2.5
    assert (c.kr, c.ks, c.kt, c.kb) == pytest.approx((2.0 * A, G * A, G * 2 * I, 2.0 * I))
    assert len(c.line().split()) == 12
    with pytest.raises(ValueError):
        bond_coefficients(E=-1.0)


# --- geometry ----------------------------------------------------------------------------------------
def test_quaternion_convention_w_first():
    np.testing.assert_allclose(quat_to_matrix(np.array([1.0, 0, 0, 0])), np.eye(3), atol=1e-15)
    t = 0.7
    Rz = quat_to_matrix(np.array([math.cos(t / 2), 0, 0, math.sin(t / 2)]))
    np.testing.assert_allclose(Rz @ [1.0, 0, 0], [math.cos(t), math.sin(t), 0], atol=1e-14)
    with pytest.raises(ValueError):
        quat_to_matrix(np.zeros(4))
    with pytest.raises(ValueError):
        quat_to_matrix(np.ones(3))


def test_packing_positions_rigid_and_centred(grain):
    grains, com, q, box = _cubic_packing(grain)
    pos, body = packing_positions(grains, com, q, box)
    assert pos.shape == (8 * grain.n, 3) and np.all((pos >= 0) & (pos < box))
    for k in range(8):
        p = pos[body == k]
        p = p - box * np.round((p - com[k]) / box)  # unwrap about the COM
        np.testing.assert_allclose(p.mean(axis=0), com[k], atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(p - com[k], axis=1), np.linalg.norm(grain.offsets, axis=1), atol=1e-9)
    with pytest.raises(ValueError, match="com"):
        packing_positions(grains, com[:3], q, box)
    with pytest.raises(ValueError, match="quat"):
        packing_positions(grains, com, q[:, :3], box)


@pytest.fixture(scope="module")
def rod() -> Grain:
    """An elongated grain (5 x 3 x 2 block of subparticles): distinct principal moments, so a body
    written in the wrong orientation or with a wrong atom shows in its inertia tensor."""
    g = np.stack(np.meshgrid(np.arange(5.0), np.arange(3.0), np.arange(2.0), indexing="ij"), -1).reshape(-1, 3)
    g += np.random.default_rng(3).uniform(-0.05, 0.05, g.shape)
    return Grain.from_points(g, 0.2, phi_G=0.6)


def _straddling_packing(grain: Grain, rod: Grain):
    """Five bodies in a box of 13: across the x face, the y face, the z face, a corner (x, y and z at
    once) and one whose given centre lies a box length outside (it must wrap to the box centre)."""
    com = np.array(
        [
            [0.4, 6.5, 6.5],
            [6.5, 12.8, 6.5],
            [6.5, 6.5, 0.2],
            [12.9, 0.3, 12.7],
            [6.5 - 13.0, 6.5, 6.5 + 26.0],
        ]
    )
    q = np.random.default_rng(7).normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return [rod, grain, rod, grain, rod], com, q, np.full(3, 13.0)


def test_body_atoms_image_flags_keep_bodies_whole(grain, rod):
    grains, com, q, box = _straddling_packing(grain, rod)
    a = body_atoms(grains, com, q, box)
    assert np.all((a.x >= 0) & (a.x < box)) and a.image.dtype == np.int64
    # the first four bodies each cross their face(s): some of their atoms carry a non-zero image flag
    # on exactly the axes of that face
    for k, axes in enumerate([[0], [1], [2], [0, 1, 2]]):
        im = a.image[a.body == k]
        assert sorted(np.flatnonzero(np.any(im != 0, axis=0))) == axes
    R = quat_to_matrix(q)
    for k, g in enumerate(grains):
        u = (a.x + a.image * box)[a.body == k]
        np.testing.assert_allclose(u, a.com[k] + g.offsets @ R[k].T, atol=1e-12)
    np.testing.assert_allclose(a.com[4], [6.5, 6.5, 6.5], atol=1e-12)
    np.testing.assert_allclose((a.com - com) / box, np.round((a.com - com) / box), atol=1e-12)
    with pytest.raises(ValueError, match="finite"):
        body_atoms(grains, com + np.nan, q, box)
    # rounding at the faces: every wrapped coordinate lands in [0, box), its image undoing the wrap
    from jamjax.lammps.export import _wrap

    x = np.array([-1e-17, -13.0, 13.0 - 1e-15, 26.0 - 1e-15, 13.0, 40.5, -0.5])
    w, k = _wrap(x, 13.0)
    assert np.all((w >= 0) & (w < 13.0))
    np.testing.assert_allclose(w + 13.0 * k, x, rtol=0, atol=1e-14)


# --- files -------------------------------------------------------------------------------------------
def _section(lines: list[str], name: str) -> list[list[str]]:
    i = lines.index(name) + 2
    out = []
    while i < len(lines) and lines[i].strip():
        out.append(lines[i].split())
        i += 1
    return out


def test_molecule_file(grain, tmp_path):
    p = write_molecule(grain, tmp_path / "g.mol", grain_diameter_m=2.0)
    lines = p.read_text().splitlines()
    assert f"{grain.n} atoms" in lines and f"{6 * grain.n} bonds" in lines
    coords = np.array([r[1:] for r in _section(lines, "Coords")], float)
    L = 0.2 * 2.0  # subparticle diameter in metres
    np.testing.assert_allclose(coords, grain.offsets * L, rtol=1e-10, atol=1e-12)
    diam = np.array([r[1] for r in _section(lines, "Diameters")], float)
    mass = np.array([r[1] for r in _section(lines, "Masses")], float)
    np.testing.assert_allclose(diam, L)
    np.testing.assert_allclose(mass, 1.0 * math.pi / 6 * L**3)  # rho_sp = 1 kg/m^3
    assert len(_section(lines, "Bonds")) == 6 * grain.n


@pytest.mark.parametrize("mode", ["rigid", "bpm"])
def test_data_and_input_files(grain, tmp_path, mode):
    grains, com, q, box = _cubic_packing(grain)
    data, inp = write_packing(grains, com, q, box, tmp_path / "pack", mode=mode, mu=0.2)
    lines = data.read_text().splitlines()
    assert f"{8 * grain.n} atoms" in lines
    assert f"0 {13.0 * 0.2:.12g} xlo xhi" in lines
    atoms = np.array(_section(lines, "Atoms # bpm/sphere"), float)
    assert sorted(set(atoms[:, 1].astype(int))) == list(range(1, 9))  # molecule ID = grain
    pos, _ = packing_positions(grains, com, q, box)
    np.testing.assert_allclose(atoms[:, 5:8], pos * 0.2, atol=1e-10)
    script = inp.read_text()
    assert "units si" in script and "gran/hertz/history" in script
    # the ghost halo: at least what the integrator needs (a bond's partner, or a body's own atoms from
    # any one of them), and shorter than a whole grain plus the pair cutoff, the halo that always works
    ghost = float(next(ln for ln in script.splitlines() if ln.startswith("comm_modify")).split()[-1])
    assert ghost < (2.0 * np.max(np.linalg.norm(grain.offsets, axis=1)) + 1.3) * 0.2
    if mode == "bpm":
        assert f"{48 * grain.n} bonds" in lines and "bond_style bpm/rotational" in script
        for c in (12.0, 18.0):  # denser bond networks reach further
            data, inp = write_packing(grains, com, q, box, tmp_path / f"c{c:g}", mode=mode, mu=0.2, coordination=c)
            lines, script = data.read_text().splitlines(), inp.read_text()
            ghost = float(next(ln for ln in script.splitlines() if ln.startswith("comm_modify")).split()[-1])
            bonds = np.array(_section(lines, "Bonds"), int)[:, 2:] - 1
            assert ghost >= np.max(np.linalg.norm(atoms[bonds[:, 0], 5:8] - atoms[bonds[:, 1], 5:8], axis=1))
    else:
        assert "rigid/small molecule" in script and "Bonds" not in lines
        x = atoms[atoms[:, 1] == 1, 5:8]
        assert ghost >= 0.5 * np.max(np.linalg.norm(x[:, None] - x[None], axis=-1))
    with pytest.raises(ValueError, match="mode"):
        write_packing(grains, com, q, box, tmp_path / "x", mode="soft")


def _read_data(path):
    """Box sides, atom rows (id mol type diameter density x y z ix iy iz) and, when present,
    velocity rows (id vx vy vz wx wy wz) of a data file written by write_packing."""
    lines = path.read_text().splitlines()
    box = np.array([float(ln.split()[1]) for ln in lines if ln.endswith(("xlo xhi", "ylo yhi", "zlo zhi"))])
    atoms = _section(lines, "Atoms # bpm/sphere")
    assert {len(r) for r in atoms} == {11}, "Atoms rows must end with the 3 image flags ix iy iz"
    atoms = np.array(atoms, float)
    vel = np.array(_section(lines, "Velocities"), float) if "Velocities" in lines else None
    return box, atoms, vel


def _bodies_from_data(box, atoms):
    """Per molecule: mass, COM and space-frame inertia tensor about the COM from the unwrapped atoms
    (each atom a sphere of the written diameter and density, spin inertia 0.1 m d^2, as LAMMPS)."""
    x = atoms[:, 5:8] + atoms[:, 8:11] * box
    d, rho = atoms[:, 3], atoms[:, 4]
    m = rho * math.pi / 6 * d**3
    out = []
    for mol in np.unique(atoms[:, 1]):
        s = atoms[:, 1] == mol
        M = m[s].sum()
        c = (m[s, None] * x[s]).sum(0) / M
        r = x[s] - c
        I = np.einsum("i,ij->", m[s], r * r) * np.eye(3) - np.einsum("i,ij,ik->jk", m[s], r, r)
        I += np.sum(0.1 * m[s] * d[s] ** 2) * np.eye(3)
        out.append((M, c, I))
    return out


@pytest.mark.parametrize("mode", ["rigid", "bpm"])
def test_data_file_bodies_whole_across_faces(grain, rod, tmp_path, mode):
    """Unwrapping the written atoms with their image flags gives every body's centre and inertia
    tensor, even for bodies that straddle a face, an edge or a corner of the box."""
    grains, com, q, box = _straddling_packing(grain, rod)
    data, _ = write_packing(grains, com, q, box, tmp_path / "pack", mode=mode)
    box_si, atoms, vel = _read_data(data)
    assert vel is None  # no velocities given: none written (LAMMPS starts them at 0)
    u = export_units(0.2)
    L, m = u.length_m, u.mass_kg
    np.testing.assert_allclose(box_si, box * L, rtol=1e-12)
    x = atoms[:, 5:8]
    assert np.all((x >= 0) & (x < box_si))
    R = quat_to_matrix(q)
    bodies = _bodies_from_data(box_si, atoms)
    assert len(bodies) == len(grains)
    for k, (g, (M, c, I)) in enumerate(zip(grains, bodies)):
        assert M == pytest.approx(g.mass * m, rel=1e-11)
        # the centre is jamjax's, wrapped into the box (body 4 was given a box length outside)
        dc = c - com[k] * L
        np.testing.assert_allclose(dc, box_si * np.round(dc / box_si), atol=1e-10 * L)
        assert np.all((c >= 0) & (c < box_si))
        I_jam = R[k] @ np.diag(g.inertia) @ R[k].T * m * L**2
        np.testing.assert_allclose(I, I_jam, rtol=0, atol=1e-10 * np.abs(I_jam).max())


def test_grain_data_of_the_lammps_driver_shares_the_placement(grain, rod, tmp_path):
    """jamjax.lammps.run.write_grain_data (reduced units) places atoms as body_atoms does, and its
    rigid infile gives each body the centre its atoms unwrap about, with image flags 0 0 0."""
    from jamjax.lammps.run import write_grain_data

    grains, com, q, box = _straddling_packing(grain, rod)
    data, infile, offs = write_grain_data(tmp_path / "g", grains, com, q, box)
    box_r, atoms, _ = _read_data(data)
    np.testing.assert_allclose(box_r, box, rtol=1e-15)
    a = body_atoms(grains, com, q, box)
    np.testing.assert_allclose(atoms[:, 5:8], a.x, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(atoms[:, 8:11], a.image)
    np.testing.assert_allclose(offs, np.concatenate([g.offsets for g in grains]), rtol=0, atol=0)
    rows = np.array([ln.split() for ln in infile.read_text().splitlines()[2:]], float)
    assert rows.shape == (len(grains), 20) and np.all(rows[:, 17:] == 0)
    for k, (M, c, _) in enumerate(_bodies_from_data(box_r, atoms)):
        assert M == pytest.approx(grains[k].mass, rel=1e-12)  # unit masses (density 6/pi, diameter 1)
        np.testing.assert_allclose(rows[k, 2:5], c, rtol=0, atol=1e-12)
        np.testing.assert_allclose(rows[k, 2:5], a.com[k], rtol=0, atol=1e-12)


def _two_grain_state(grain: Grain, rod: Grain):
    """A hand-made engine-like state: a rod across the x face, a round grain given one box length
    outside, float32 orientations (unit only to float32 precision), COM velocities and angular
    momenta in reduced units."""
    com = np.array([[0.3, 4.0, 5.0], [5.0 + 10.0, 6.0, 4.5]])
    q = np.array([[0.9, 0.1, -0.3, 0.2], [0.2, 0.7, 0.1, -0.4]])
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    vcm = np.array([[1e-3, -2e-3, 5e-4], [0.0, 3e-3, -1e-3]])
    angmom = np.array([[0.05, -0.02, 0.03], [-0.01, 0.0, 0.04]])
    return [rod, grain], com, q, np.array([10.0, 11.0, 12.0]), vcm, angmom


def test_export_state_two_grains(grain, rod, tmp_path):
    grains, com, q, box, vcm, angmom = _two_grain_state(grain, rod)
    data, inp = export_state(
        tmp_path / "out" / "state", grains, com, q, box, vcm=vcm, angmom=angmom, mu=0.2, p_over_E=2e-5
    )
    assert data == tmp_path / "out" / "state.data" and inp == tmp_path / "out" / "state.in"
    box_si, atoms, vel = _read_data(data)
    u = export_units(0.2)
    L, m, t0 = u.length_m, u.mass_kg, u.time_s
    np.testing.assert_allclose(box_si, box * L, rtol=1e-12)
    assert vel is not None and vel.shape == (atoms.shape[0], 7)
    np.testing.assert_array_equal(vel[:, 0], atoms[:, 0])
    qn = q.astype(np.float64) / np.linalg.norm(q.astype(np.float64), axis=1, keepdims=True)
    R = quat_to_matrix(qn)
    x = atoms[:, 5:8] + atoms[:, 8:11] * box_si
    for k, (g, (M, c, I)) in enumerate(zip(grains, _bodies_from_data(box_si, atoms))):
        dc = c - com[k] * L
        np.testing.assert_allclose(dc, box_si * np.round(dc / box_si), atol=1e-10 * L)
        np.testing.assert_allclose(I, R[k] @ np.diag(g.inertia) @ R[k].T * m * L**2, atol=1e-10 * I.max())
        s = atoms[:, 1] == k + 1
        ma = atoms[s, 4] * math.pi / 6 * atoms[s, 3] ** 3
        v, w = vel[s, 1:4], vel[s, 4:7]
        # the atoms move as one rigid body: COM velocity and angular momentum (orbital + spins) are
        # the state's, and every atom spins at the body's omega
        v_si, L_si = vcm[k] * L / t0, angmom[k] * m * L**2 / t0
        np.testing.assert_allclose((ma[:, None] * v).sum(0) / M, v_si, rtol=0, atol=1e-9 * np.abs(v_si).max())
        spin = (0.1 * ma * atoms[s, 3] ** 2)[:, None] * w
        Lb = np.cross(x[s] - c, ma[:, None] * v).sum(0) + spin.sum(0)
        np.testing.assert_allclose(Lb, L_si, rtol=0, atol=1e-9 * np.abs(L_si).max())
        np.testing.assert_allclose(w, np.broadcast_to(w[0], w.shape), rtol=1e-10)
    script = inp.read_text()
    assert "fix integ all rigid/small molecule" in script and "read_data state.data" in script
    assert "p/E ~ 2e-05" in script and script.rstrip().endswith("run 1000")
    assert " 0.2 1\n" in script  # mu on the pair_style line
    # bpm mode of the same state: bonds, same atoms
    data_b, inp_b = export_state(tmp_path / "b", grains, com, q, box, mode="bpm")
    assert f"{6 * (grain.n + rod.n)} bonds" in data_b.read_text() and "bpm/rotational" in inp_b.read_text()
    np.testing.assert_allclose(_read_data(data_b)[1], atoms, rtol=1e-12)
    assert _read_data(data_b)[2] is None  # no velocities given
    with pytest.raises(ValueError, match="unit quaternions"):
        export_state(tmp_path / "x", grains, com, q * 1.01, box)
    with pytest.raises(ValueError, match="vcm"):
        export_state(tmp_path / "x", grains, com, q, box, vcm=vcm[:1])
    with pytest.raises(ValueError, match="angmom"):
        export_state(tmp_path / "x", grains, com, q, box, angmom=angmom * np.nan)
    with pytest.raises(ValueError, match="box"):
        export_state(tmp_path / "x", grains, com, q, [10.0, -1.0, 3.0])


# --- optional: run the export in LAMMPS ------------------------------------------------------------
_RUN = textwrap.dedent("""
    import json, sys, numpy as np
    from lammps import lammps
    inp, steps = sys.argv[1], int(sys.argv[2])
    L = lammps(cmdargs=["-log", "none", "-screen", "none"])
    L.file(inp)  # ends with "run N"
    nloc = L.extract_setting("nlocal")
    ids = np.array(L.numpy.extract_atom("id")).ravel()[:nloc]
    x = np.array(L.numpy.extract_atom("x"))[:nloc][np.argsort(ids)]
    print(json.dumps(dict(natoms=L.get_natoms(), step=L.get_thermo("step"), nbonds=L.extract_global("nbonds"),
                          x=x.tolist())))
""")


def _lammps(script: str, cwd, *args: str) -> dict:
    """Run ``script`` (which prints one JSON line last) in a fresh Python with LAMMPS; skip the test
    when the module or its shared libraries are missing."""
    if importlib.util.find_spec("lammps") is None:
        pytest.skip("LAMMPS python module not installed (optional extra: pip install lammps mpich)")
    env = dict(os.environ)
    env["LD_LIBRARY_PATH"] = os.path.join(sys.prefix, "lib") + os.pathsep + env.get("LD_LIBRARY_PATH", "")
    r = subprocess.run(
        [sys.executable, "-c", script, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=120
    )
    if r.returncode != 0 and ("libmpi" in r.stderr or "liblammps" in r.stderr):
        pytest.skip(f"LAMMPS shared library not loadable: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.lammps
@pytest.mark.parametrize("mode", ["rigid", "bpm"])
def test_lammps_runs_and_holds_the_packing(grain, tmp_path, mode):
    grains, com, q, box = _cubic_packing(grain)
    # grain 1 placed on top of grain 0 with a jammed-like overlap of 1e-3 d: real pair forces
    pos0, body = packing_positions(grains, com, q, box)
    a = pos0[body == 0] - com[0]
    b = pos0[body == 1] - com[1]
    lo, hi = 3.0, 7.0
    for _ in range(60):  # bisection on the COM distance along z for min subparticle gap 1 - 1e-3
        mid = 0.5 * (lo + hi)
        gap = np.min(np.linalg.norm(a[:, None] - (b + [0, 0, mid])[None], axis=-1))
        lo, hi = (mid, hi) if gap < 1 - 1e-3 else (lo, mid)
    com[1] = com[0] + [0, 0, hi]
    data, inp = write_packing(grains, com, q, box, tmp_path / "pack", mode=mode, mu=0.2, run_steps=200)
    out = _lammps(_RUN, tmp_path, inp.name, "200")
    assert out["natoms"] == 8 * grain.n and out["step"] == 200
    assert out["nbonds"] == (48 * grain.n if mode == "bpm" else 0)
    x = np.array(out["x"])
    pos, _ = packing_positions(grains, com, q, box)
    L = 0.2
    dx = x - pos * L
    dx -= box * L * np.round(dx / (box * L))
    # 200 steps of 0.02 t0 under a contact force ~ 2e-5 E d^2 on a grain of ~90 masses: the grains
    # move ~1e-6 d (0.5 F/M t^2); 1e-4 d bounds it with room and still catches a blow-up or a
    # mis-assigned body
    assert np.max(np.abs(dx)) < 1e-4 * L
    assert np.max(np.abs(dx)) > 1e-8 * L  # the contact did push (isolated rigid grains move exactly 0)


# the exported script with 0 steps, then per-body (rigid) or per-bond (bpm) properties as LAMMPS has them
_LOCAL = textwrap.dedent("""
    import json, sys, numpy as np
    from lammps import lammps, LMP_STYLE_LOCAL, LMP_TYPE_ARRAY
    inp, extra = sys.argv[1], json.loads(sys.argv[2])
    L = lammps(cmdargs=["-log", "none", "-screen", "none"])
    L.file(inp)  # ends with "run 0"
    for c in extra:
        L.command(c)
    a = np.array(L.numpy.extract_compute("loc", LMP_STYLE_LOCAL, LMP_TYPE_ARRAY), float)
    print(json.dumps(dict(natoms=L.get_natoms(), nbonds=L.extract_global("nbonds"), a=a.tolist())))
""")


@pytest.mark.lammps
def test_lammps_rigid_bodies_across_faces(grain, rod, tmp_path):
    """fix rigid/small rebuilds each body from the data file: its mass, centre and principal moments
    are jamjax's for bodies across a face, an edge-free corner and a wrapped centre alike."""
    grains, com, q, box = _straddling_packing(grain, rod)
    _, inp = write_packing(grains, com, q, box, tmp_path / "pack", mode="rigid", run_steps=0)
    cmd = ["compute loc all rigid/local integ mol mass x y z inertiax inertiay inertiaz", "run 0"]
    out = _lammps(_LOCAL, tmp_path, inp.name, json.dumps(cmd))
    a = np.array(out["a"])
    assert a.shape == (len(grains), 8)
    a = a[np.argsort(a[:, 0])]
    assert list(a[:, 0]) == [1, 2, 3, 4, 5]
    u = export_units(0.2)
    L, m = u.length_m, u.mass_kg
    c = body_atoms(grains, com, q, box).com * L
    for k, g in enumerate(grains):
        assert a[k, 1] == pytest.approx(g.mass * m, rel=1e-10)
        np.testing.assert_allclose(a[k, 2:5], c[k], rtol=0, atol=1e-9 * L, err_msg=f"body {k + 1} centre")
        np.testing.assert_allclose(
            np.sort(a[k, 5:8]), np.sort(g.inertia) * m * L**2, rtol=1e-8, err_msg=f"body {k + 1} inertia"
        )


@pytest.mark.lammps
def test_lammps_bpm_bonds_across_faces(grain, rod, tmp_path):
    """In bpm mode every bond LAMMPS builds, including those across a face, has jamjax's length."""
    grains, com, q, box = _straddling_packing(grain, rod)
    _, inp = write_packing(grains, com, q, box, tmp_path / "pack", mode="bpm", run_steps=0)
    cmd = ["compute loc all bond/local dist dx", "run 0"]  # two columns: extracted as an array
    out = _lammps(_LOCAL, tmp_path, inp.name, json.dumps(cmd))
    want = np.concatenate(
        [np.linalg.norm(g.offsets[b[:, 0]] - g.offsets[b[:, 1]], axis=1) for g in grains for b in [bpm_bonds(g)]]
    )
    assert out["nbonds"] == want.size and out["natoms"] == sum(g.n for g in grains)
    got = np.array(out["a"])
    assert got.shape == (want.size, 2) and np.all(np.abs(got[:, 1]) <= got[:, 0])
    got = got[:, 0]
    np.testing.assert_allclose(np.sort(got), np.sort(want) * 0.2, rtol=1e-9)


@pytest.mark.lammps
def test_lammps_export_state_continues_the_motion(grain, rod, tmp_path):
    """LAMMPS reads export_state's files back as jamjax's bodies: centres, COM velocities and
    angular momenta (from the Velocities section, summed by fix rigid/small) per body."""
    grains, com, q, box, vcm, angmom = _two_grain_state(grain, rod)
    _, inp = export_state(tmp_path / "state", grains, com, q, box, vcm=vcm, angmom=angmom, run_steps=0)
    cmd = ["compute loc all rigid/local integ mol x y z vx vy vz angmomx angmomy angmomz", "run 0"]
    a = np.array(_lammps(_LOCAL, tmp_path, inp.name, json.dumps(cmd))["a"])
    a = a[np.argsort(a[:, 0])]
    u = export_units(0.2)
    L, m, t0 = u.length_m, u.mass_kg, u.time_s
    c = body_atoms(grains, com, q.astype(np.float64), box).com * L
    np.testing.assert_allclose(a[:, 1:4], c, rtol=0, atol=1e-9 * L)
    np.testing.assert_allclose(a[:, 4:7], vcm * L / t0, rtol=1e-8, atol=1e-9 * np.abs(vcm).max() * L / t0)
    Ls = angmom * m * L**2 / t0
    np.testing.assert_allclose(a[:, 7:10], Ls, rtol=1e-8, atol=1e-9 * np.abs(Ls).max())


_TWO_ATOMS = textwrap.dedent("""\
    two bonded bpm/sphere atoms, spinning against each other about the x axis (twist) or y (bend)

    2 atoms
    1 atom types
    1 bonds
    1 bond types

    -5 5 xlo xhi
    -5 5 ylo yhi
    -5 5 zlo zhi

    Atoms # bpm/sphere

    1 1 1 1.0 1.0 -0.5 0 0
    2 1 1 1.0 1.0 0.5 0 0

    Velocities

    1 0 0 0 {w}
    2 0 0 0 {mw}

    Bonds

    1 1 1 2
""")

_BREAK = textwrap.dedent("""
    import json, sys, numpy as np
    from lammps import lammps, LMP_STYLE_ATOM, LMP_TYPE_VECTOR
    L = lammps(cmdargs=["-log", "none", "-screen", "none"])
    for c in ["units lj", "atom_style bpm/sphere", "boundary f f f", "newton on off", "comm_modify vel yes",
              "read_data " + sys.argv[1], "pair_style zero 1.0", "pair_coeff * *",
              "special_bonds lj 0 1 1 coul 1 1 1", "bond_style bpm/rotational break yes smooth no",
              "bond_coeff 1 " + sys.argv[2], "fix integ all nve/bpm/sphere", "timestep 0.001",
              "compute nb all nbond/atom", "run 200"]:
        L.command(c)
    nb = np.array(L.numpy.extract_compute("nb", LMP_STYLE_ATOM, LMP_TYPE_VECTOR))
    print(json.dumps(dict(intact=bool(nb.sum() > 0))))
""")


@pytest.mark.lammps
def test_lammps_bond_coeff_order(tmp_path):
    """BondCoefficients.line() puts tct (twist) before tcb (bending), as LAMMPS reads them: a bond
    with a tiny tct breaks under twist and survives bending, one with a tiny tcb the other way."""
    import dataclasses

    base = dataclasses.replace(bond_coefficients(E=1.0, nu=0.3), fcr=1e9, fcs=1e9, tct=1e9, tcb=1e9)
    for spin, w, mw in (("twist", "1 0 0", "-1 0 0"), ("bend", "0 1 0", "0 -1 0")):
        (tmp_path / f"{spin}.data").write_text(_TWO_ATOMS.format(w=w, mw=mw))
    intact = {}
    for weak in ("tct", "tcb"):
        line = dataclasses.replace(base, **{weak: 1e-3}).line()
        for spin in ("twist", "bend"):
            intact[weak, spin] = _lammps(_BREAK, tmp_path, f"{spin}.data", line)["intact"]
    assert intact == {
        ("tct", "twist"): False,
        ("tct", "bend"): True,
        ("tcb", "twist"): True,
        ("tcb", "bend"): False,
    }
