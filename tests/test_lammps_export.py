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
    bond_coefficients,
    bpm_bonds,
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
    if mode == "bpm":
        assert f"{48 * grain.n} bonds" in lines and "bond_style bpm/rotational" in script
    else:
        assert "rigid/small molecule" in script and "Bonds" not in lines
    with pytest.raises(ValueError, match="mode"):
        write_packing(grains, com, q, box, tmp_path / "x", mode="soft")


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


@pytest.mark.lammps
@pytest.mark.parametrize("mode", ["rigid", "bpm"])
def test_lammps_runs_and_holds_the_packing(grain, tmp_path, mode):
    if importlib.util.find_spec("lammps") is None:
        pytest.skip("LAMMPS python module not installed (optional extra: pip install lammps mpich)")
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
    env = dict(os.environ)
    env["LD_LIBRARY_PATH"] = os.path.join(sys.prefix, "lib") + os.pathsep + env.get("LD_LIBRARY_PATH", "")
    r = subprocess.run(
        [sys.executable, "-c", _RUN, inp.name, "200"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    if r.returncode != 0 and ("libmpi" in r.stderr or "liblammps" in r.stderr):
        pytest.skip(f"LAMMPS shared library not loadable: {r.stderr.strip().splitlines()[-1]}")
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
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
