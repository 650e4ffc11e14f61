"""Tests of jamjax.grains: mass properties, carving, phi_G, exposed rule, library round trip, errors.

No test runs the jamming engine (tens of seconds even for 300 spheres); carving is exercised on
lattice point sets whose packing fraction is known exactly.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from jamjax.grains import (
    V_SP,
    WALL_FRACTION,
    Grain,
    GrainLibrary,
    Packing,
    SDFEnvelope,
    SphereEnvelope,
    VoxelEnvelope,
    build_grain,
    build_library,
    carve,
    exposed_mask,
    lattice_packing,
    monte_carlo_phi,
    smooth_with_wall,
    wall_amplitude,
)


def _random_rotation(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return q


# --- mass, centre, inertia against analytic values ---------------------------------------------
def test_single_sphere_mass_properties():
    g = Grain.from_points(np.array([[3.0, -2.0, 7.0]]), d_sp=0.5, phi_G=1.0)
    assert g.mass == 1.0
    np.testing.assert_allclose(g.offsets, 0.0, atol=1e-15)
    # solid sphere of mass 1, diameter 1: I = (2/5) m r^2 = 0.1
    np.testing.assert_allclose(g.inertia, [0.1, 0.1, 0.1], rtol=1e-12)
    assert g.exposed.tolist() == [True]
    assert g.volume == pytest.approx(math.pi / 6)


def test_dimer_mass_properties_in_any_frame():
    R = _random_rotation(1)
    pts = np.array([[0.0, 0.0, -0.5], [0.0, 0.0, 0.5]]) @ R.T + np.array([1.0, 2.0, 3.0])
    g = Grain.from_points(pts, d_sp=0.5, phi_G=0.5)
    assert g.mass == 2.0
    np.testing.assert_allclose(g.offsets.mean(axis=0), 0.0, atol=1e-12)
    # axial: 2 * 0.1; transverse: 2 * 0.1 + 2 * 1 * 0.5^2 (parallel axis)
    np.testing.assert_allclose(g.inertia, [0.2, 0.7, 0.7], rtol=1e-12)
    # principal frame: the dimer axis is body x (smallest moment first)
    np.testing.assert_allclose(np.abs(g.offsets), [[0.5, 0, 0], [0.5, 0, 0]], atol=1e-12)
    assert g.exposed.all()


def test_principal_frame_diagonalises_inertia_and_preserves_shape():
    pts = np.random.default_rng(3).normal(size=(40, 3)) * [3.0, 2.0, 1.0]
    g = Grain.from_points(pts, d_sp=0.2, phi_G=0.6)
    r = g.offsets
    I = np.sum(r * r) * np.eye(3) - r.T @ r + 0.1 * g.n * np.eye(3)
    np.testing.assert_allclose(I, np.diag(g.inertia), atol=1e-9 * g.inertia.max())
    assert np.all(np.diff(g.inertia) >= 0)
    # rigid motion: pairwise distances unchanged
    d0 = np.linalg.norm(pts[:, None] - pts[None], axis=-1)
    d1 = np.linalg.norm(r[:, None] - r[None], axis=-1)
    np.testing.assert_allclose(d0, d1, atol=1e-10)


# --- exposed rule --------------------------------------------------------------------------------
def test_exposed_cube_lattice_interior_hidden():
    g = np.stack(np.meshgrid(*[np.arange(3.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    ex = exposed_mask(g)
    centre = np.flatnonzero(np.all(g == 1.0, axis=1))[0]
    assert not ex[centre]
    assert ex.sum() == 26  # every surface site (faces, edges, corners) can be touched
    # removing the z = 0 face neighbour opens a window: a probe at (1, 1, 0) sits exactly one
    # diameter from the centre and from the four edge neighbours around the hole
    holed = np.delete(g, np.flatnonzero(np.all(g == [1, 1, 0], axis=1)), axis=0)
    c = np.flatnonzero(np.all(holed == 1.0, axis=1))[0]
    assert exposed_mask(holed)[c]
    # shrink the lattice spacing to 0.9: the window is now too small for a probe within 5%
    assert not exposed_mask(holed * 0.9)[c]


def test_exposed_exact_rule_contains_every_sampled_direction():
    """Brute force: probes along 4000 directions; any subparticle a sampled probe can touch must be
    exposed by the exact cap test, and the exact test finds at most a few more (narrow windows)."""
    from jamjax.grains import lattice_packing as lp

    pts, _ = carve(lp(5, "fcc", jitter=0.12, seed=9), SphereEnvelope(), 0.2)
    i = np.arange(4000) + 0.5
    z = 1 - 2 * i / 4000
    ang = np.pi * (3 - np.sqrt(5)) * i
    u = np.stack([np.sqrt(1 - z * z) * np.cos(ang), np.sqrt(1 - z * z) * np.sin(ang), z], 1)
    sampled = np.zeros(len(pts), bool)
    for k in range(len(pts)):
        probes = pts[k] + u
        d2 = np.sum((probes[:, None] - np.delete(pts, k, 0)[None]) ** 2, -1)
        sampled[k] = np.any(np.all(d2 >= 0.95**2, axis=1))
    exact = exposed_mask(pts)
    assert np.all(exact[sampled])
    assert exact.sum() - sampled.sum() <= max(2, 0.05 * exact.sum())
    assert 0 < exact.sum() < len(pts)


# --- carving and phi_G ------------------------------------------------------------------------------
def test_carved_sphere_phi_matches_packing_fraction():
    pk = lattice_packing(6, "fcc", jitter=0.05, seed=2)  # phi = 0.7405, box 8.49 < D = 10: tiling
    g = build_grain(SphereEnvelope(), 0.1, packing=pk)
    assert g.phi_G == pytest.approx(pk.phi)
    env = g.provenance["envelope"]
    assert env["images"] > 1
    # counting estimate n V_sp / V_envelope: shot noise of the boundary shell, a few %
    assert env["phi_carved"] == pytest.approx(pk.phi, rel=0.04)
    assert g.volume == pytest.approx(math.pi / 6 * 10**3, rel=0.04)
    assert np.max(np.linalg.norm(g.offsets, axis=1)) < 5.0 + 0.3
    assert 0 < g.n_exposed < g.n


def test_sdf_sphere_equals_sphere_envelope_and_voxel_ball_scaling():
    pk = lattice_packing(5, "fcc", jitter=0.05, seed=4)
    a, _ = carve(pk, SphereEnvelope(), 0.2)
    b, _ = carve(pk, SDFEnvelope(lambda x: np.linalg.norm(x, axis=-1) - 0.5), 0.2)
    np.testing.assert_allclose(np.sort(a, axis=0), np.sort(b, axis=0))
    # a voxel ball of radius 15 voxels: equivalent diameter ~30 voxels -> 5 subparticle diameters
    z, y, x = np.mgrid[-16:17, -16:17, -16:17]
    mask = x**2 + y**2 + z**2 <= 15**2
    env = VoxelEnvelope(mask, voxel_size=13.0)
    d_eq = (6 * mask.sum() / math.pi) ** (1 / 3) * 13.0
    assert env.equivalent_diameter_um == pytest.approx(d_eq)
    c, info = carve(pk, env, 0.2)
    assert info["um_per_subparticle"] == pytest.approx(0.2 * d_eq)
    assert np.max(np.linalg.norm(c, axis=1)) < 2.5 + 0.2
    assert abs(len(c) - len(a)) <= 0.1 * len(a)


def test_rough_grain_monte_carlo_phi_agrees_with_eqn3():
    # the Monte Carlo region used for smooth grains (radius D/2 - 1/2) measures the bulk fraction
    pk = lattice_packing(6, "fcc", jitter=0.05, seed=2)
    g = build_grain(SphereEnvelope(), 0.1, packing=pk)
    assert monte_carlo_phi(g.offsets, 4.5, n_points=200_000) == pytest.approx(pk.phi, abs=0.02)


def test_smoothing_rounds_the_surface_and_keeps_subparticles_inside():
    pk = lattice_packing(5, "fcc", jitter=0.08, seed=3)
    rough = build_grain(SphereEnvelope(), 0.2, "rough", packing=pk)
    smooth = build_grain(SphereEnvelope(), 0.2, "smooth", packing=pk, mc_points=200_000)
    assert smooth.n == rough.n
    # wall at D/2 + 1/2 = 3: centres end within D/2 (Hertz wall overlaps are tiny)
    assert np.max(np.linalg.norm(smooth.offsets, axis=1)) < 2.5 + 0.02
    # no subparticle pair left strongly overlapping after the squeeze
    d = np.linalg.norm(smooth.offsets[:, None] - smooth.offsets[None], axis=-1) + 10 * np.eye(smooth.n)
    assert d.min() > 0.95
    # outer surface (support function h(u) = max_i x_i.u + 1/2) closer to a sphere
    u = np.random.default_rng(0).normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    h = lambda g: (g.offsets @ u.T).max(0) + 0.5  # noqa: E731
    assert np.std(h(smooth)) < 0.9 * np.std(h(rough))
    assert smooth.provenance["surface"] == "smooth" and 0.4 < smooth.phi_G < 0.8


def test_a_stronger_wall_smooths_more_and_keeps_every_touching_pair():
    # an amplitude of 2 d moves subparticles faster than the default pair-list interval allows: the
    # interval halves instead of the run failing, and the grain ends smoother than at the default
    pk = lattice_packing(5, "fcc", jitter=0.08, seed=3)
    pts = build_grain(SphereEnvelope(), 0.2, "rough", packing=pk).offsets
    u = np.random.default_rng(0).normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    h = lambda x: (x @ u.T).max(0) + 0.5  # noqa: E731
    weak, strong = (smooth_with_wall(pts, 3.0, amplitude=a) for a in (0.5, 2.0))
    assert np.std(h(strong)) < np.std(h(weak))
    assert np.max(np.linalg.norm(strong, axis=1)) < 2.5 + 0.02
    d = np.linalg.norm(strong[:, None] - strong[None], axis=-1) + 10 * np.eye(len(strong))
    assert d.min() > 0.95  # no pair missed by the pair list ends overlapping
    for bad in (dict(amplitude=-0.1), dict(amplitude=2.5), dict(amplitude=float("nan")), dict(rebuild_every=0)):
        with pytest.raises(ValueError):
            smooth_with_wall(pts, 3.0, **bad)


def test_the_default_wall_swings_by_a_fifth_of_the_grain_diameter():
    # the wall of radius D/2 + 1/2 = 3 holds a grain of D = 5: a fifth is 1 subparticle diameter, whichever
    # way it is asked for, and the library records the swing it ran
    pk = lattice_packing(5, "fcc", jitter=0.08, seed=3)
    pts = build_grain(SphereEnvelope(), 0.2, "rough", packing=pk).offsets
    assert WALL_FRACTION == 0.2 and wall_amplitude(0.2) == 1.0 and wall_amplitude(0.1, 0.1) == pytest.approx(1.0)
    np.testing.assert_array_equal(smooth_with_wall(pts, 3.0), smooth_with_wall(pts, 3.0, amplitude=1.0))
    g = build_grain(SphereEnvelope(), 0.2, "smooth", packing=pk, mc_points=1000)
    assert g.provenance["smooth"] == {"amplitude": 1.0}
    for bad in (-0.1, 0.5, float("nan")):
        with pytest.raises(ValueError, match="fraction"):
            wall_amplitude(0.2, bad)


def test_monte_carlo_phi_of_a_single_sphere():
    # one unit sphere at the centre of a sphere of radius 1: phi = (1/2)^3 = 0.125
    phi = monte_carlo_phi(np.zeros((1, 3)), 1.0, n_points=200_000, seed=1)
    assert phi == pytest.approx(0.125, abs=4 * math.sqrt(0.125 * 0.875 / 200_000))


# --- library -------------------------------------------------------------------------------------------
def test_library_save_load_round_trip(tmp_path):
    pk = lattice_packing(5, "fcc", jitter=0.05, seed=5)
    lib = build_library(3, d_sp=0.25, packing=pk, seed=7)
    assert len(lib) == 3
    p = lib.save(tmp_path / "lib.npz")
    back = GrainLibrary.load(p)
    assert len(back) == 3
    for a, b in zip(lib, back):
        np.testing.assert_array_equal(a.offsets, b.offsets)
        np.testing.assert_array_equal(a.exposed, b.exposed)
        np.testing.assert_array_equal(a.inertia, b.inertia)
        assert (a.d_sp, a.mass, a.phi_G, a.volume) == (b.d_sp, b.mass, b.phi_G, b.volume)
        assert a.provenance == b.provenance
    df = back.summary()
    assert list(df["n"]) == [g.n for g in lib]
    assert df["volume"].to_numpy() == pytest.approx(df["n"].to_numpy() * V_SP / df["phi_G"].to_numpy())
    assert isinstance(back[1:], GrainLibrary) and len(back[1:]) == 2
    # different carving centres give different grains
    assert not all(a.n == lib[0].n for a in lib[1:]) or not np.allclose(lib[0].offsets, lib[1].offsets)
    # the fingerprint follows the geometry through the file, and a last-bit move of one subparticle changes it
    assert back.fingerprint == lib.fingerprint and len(lib.fingerprint) == 12
    offsets = lib[0].offsets.copy()
    offsets[0, 0] = np.nextafter(offsets[0, 0], np.inf)
    moved = dataclasses.replace(lib[0], offsets=offsets)
    assert GrainLibrary([moved, *lib[1:]]).fingerprint != lib.fingerprint
    assert back[1:].fingerprint != lib.fingerprint


def test_load_rejects_foreign_file(tmp_path):
    p = tmp_path / "x.npz"
    np.savez(p, a=np.zeros(3))
    with pytest.raises(ValueError, match="grain library"):
        GrainLibrary.load(p)
    with pytest.raises(ValueError, match="not found"):
        GrainLibrary.load(tmp_path / "missing.npz")


# --- bad input ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("d_sp", [1.0, 1.5, 0.0, -0.1, float("nan")])
def test_bad_dsp(d_sp):
    pk = lattice_packing(3, "sc")
    with pytest.raises(ValueError, match="d_sp"):
        build_grain("sphere", d_sp, packing=pk)


def test_envelope_with_no_subparticle_inside():
    pk = Packing(positions=np.array([[0.0, 0.0, 0.0]]), box=np.array([50.0, 50.0, 50.0]), phi=0.01)
    with pytest.raises(ValueError, match="no subparticle"):
        build_grain("sphere", 0.5, packing=pk)  # centred at (25, 25, 25), radius 1


@pytest.mark.parametrize("mask", [np.zeros((4, 4, 4), bool), np.ones((4, 4), bool), np.ones((2, 2, 2, 2), bool)])
def test_bad_voxel_masks(mask):
    with pytest.raises(ValueError, match="empty|3D"):
        VoxelEnvelope(mask, voxel_size=13.0)


def test_other_bad_inputs():
    pk = lattice_packing(3, "sc")
    with pytest.raises(ValueError, match="surface"):
        build_grain("sphere", 0.3, surface="bumpy", packing=pk)
    with pytest.raises(ValueError, match="smooth"):
        build_grain(VoxelEnvelope(np.ones((3, 3, 3), bool)), 0.3, surface="smooth", packing=pk)
    with pytest.raises(ValueError, match="voxel_size"):
        VoxelEnvelope(np.ones((3, 3, 3), bool), voxel_size=0.0)
    with pytest.raises(ValueError, match="at least one"):
        GrainLibrary([])


def test_packing_cache_key_ignores_the_step_budget(tmp_path, monkeypatch):
    """A budget only decides whether a packing run ends jammed, so a packing made with one budget is the
    one another would make; every setting that shapes the packing still keys it."""
    from jamjax.grains import packing_cache_path, packing_protocol

    monkeypatch.setenv("JAMJAX_CACHE", str(tmp_path / "cache"))
    base = packing_cache_path(500, protocol=packing_protocol())
    assert packing_cache_path(500, protocol=packing_protocol(max_steps=10)) == base
    assert packing_cache_path(500, protocol=packing_protocol(rate=2e-4)) != base
    assert packing_cache_path(500, protocol=packing_protocol(p_target=1e-4)) != base
    assert packing_cache_path(501, protocol=packing_protocol()) != base


# --- CLI -----------------------------------------------------------------------------------------------
def test_cli_build_and_info(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from jamjax.cli import app

    # a pre-seeded packing cache: the CLI reuses it instead of running the engine
    monkeypatch.setenv("JAMJAX_CACHE", str(tmp_path / "cache"))
    pk = lattice_packing(5, "fcc", jitter=0.05, seed=0)
    from jamjax.grains import packing_cache_path

    pk.save(packing_cache_path(pk.n, seed=0))
    out = tmp_path / "lib.npz"
    run = CliRunner().invoke
    r = run(
        app,
        [
            "grains",
            "build",
            "--envelope",
            "sphere",
            "--d-sp",
            "0.25",
            "--surface",
            "rough",
            "--n-grains",
            "1",
            "--seed",
            "0",
            "--packing-n",
            str(pk.n),
            "--out",
            str(out),
            "--no-progress",
        ],
    )
    assert r.exit_code == 0, r.output
    lib = GrainLibrary.load(out)
    assert len(lib) == 1 and lib[0].phi_G == pytest.approx(pk.phi)
    r = run(app, ["grains", "info", str(out), "--json"])
    assert r.exit_code == 0 and '"n":' in r.output
    for bad in (["--d-sp", "1.5"], ["--surface", "bumpy"], ["--out", str(tmp_path / "x.txt")]):
        args = ["grains", "build", "--d-sp", "0.25", "--out", str(tmp_path / "y.npz"), "--no-progress"]
        r = run(app, args + bad)
        assert r.exit_code == 2, r.output
    r = run(app, ["grains", "info", str(tmp_path / "missing.npz")])
    assert r.exit_code == 2


def test_build_library_progress_bar_is_on_stderr(capsys):
    pk = lattice_packing(5, "fcc", jitter=0.05, seed=0)
    lib = build_library(2, "sphere", d_sp=0.25, packing=pk, progress=True)
    out, err = capsys.readouterr()
    assert len(lib) == 2 and out == "" and "building grains" in err
