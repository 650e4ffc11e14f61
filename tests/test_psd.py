"""Grain size by eqn (4), PSD, RMSE, greedy PSD matching and the 30-grain sampling check (jamjax.physical.psd)."""

import math

import numpy as np
import pytest

from jamjax.physical import psd


def _ball(d):
    n = int(math.ceil(d)) + 2
    c = (n - 1) / 2
    z, y, x = np.mgrid[:n, :n, :n] - c
    return (z**2 + y**2 + x**2) <= (d / 2) ** 2


def test_feret_of_voxel_bodies():
    assert psd.feret_diameter_mask(np.ones((1, 1, 1), bool)) == pytest.approx(1.0)
    n = 5
    assert psd.feret_diameter_mask(np.ones((n, n, n), bool), 2.0) == pytest.approx(
        2.0 * math.sqrt(n**2 + 2 * (n - 1) ** 2)
    )
    assert psd.feret_diameter_mask(_ball(20.0)) == pytest.approx(20.0, abs=1.0)
    # union of spheres: centre distance + sphere diameter
    assert psd.feret_diameter_points(np.array([[0, 0, 0], [3.0, 4.0, 0]]), 1.0) == pytest.approx(6.0)


def test_projected_areas_of_a_cube():
    cube = np.ones((6, 6, 6), bool)
    assert psd.projected_area_mask(cube, (1, 0, 0)) == 36.0
    # viewed along a face diagonal the shadow is 6 x 6 sqrt(2)
    assert psd.projected_area_mask(cube, (0, 1, 1), subsample=4) == pytest.approx(36 * math.sqrt(2), rel=0.04)
    area, _ = psd.max_projected_area_mask(cube, n_directions=64)
    # the largest shadow of a cube is along the body diagonal: sqrt(3) a^2 (within the direction grid)
    assert 36 * math.sqrt(2) * 0.97 < area < 36 * math.sqrt(3) * 1.04


def test_eqn4_paper_examples():
    # Fig. 8a: regular grain D_2D = 10, L_2D = 10 (subparticle diameters), physical Feret 1000 um
    assert psd.grain_diameter_eqn4(10.0, 1000.0, 10.0) == pytest.approx(1000.0)
    # Fig. 8b: irregular grain D_2D = 11, L_2D = 14
    assert psd.grain_diameter_eqn4(11.0, 420.0, 14.0) == pytest.approx(330.0)
    with pytest.raises(ValueError):
        psd.grain_diameter_eqn4(11.0, 420.0, 0.0)


def test_envelope_size_of_a_sphere():
    class Env:
        mask = _ball(20.0)
        voxel_size_um = 13.0

    g = psd.envelope_grain_size(Env())
    # the shadow of the union of voxel cubes is up to ~1 voxel wider than the volume-equivalent sphere
    assert 260.0 <= g.d_g_um <= 260.0 + 1.5 * 13.0
    assert g.d_eq_um == pytest.approx(260.0, rel=0.03)
    assert g.feret_um == pytest.approx(260.0, abs=13.0)


def test_bpm_grain_size_small_clumps():
    # one subparticle: D_2D = L_2D = d_sp, so D_G = L_G
    assert psd.bpm_grain_size(np.zeros((1, 3)), 1.0, 300.0, px_per_dsp=40) == pytest.approx(300.0, rel=0.01)
    # two touching spheres: max shadow = two discs, D_2D = sqrt(2) d_sp, L_2D = 2 d_sp
    two = np.array([[0, 0, 0], [0.5, 0, 0]])
    assert psd.bpm_grain_size(two, 0.5, 300.0, px_per_dsp=40) == pytest.approx(300 * math.sqrt(2) / 2, rel=0.01)


def test_percent_finer_bases():
    d = [1.0, 2.0]
    assert psd.percent_finer(d, [1.5], basis="number")[0] == pytest.approx(50.0)
    assert psd.percent_finer(d, [1.5], basis="mass")[0] == pytest.approx(100 / 9)
    assert psd.percent_finer(d, [0.5, 2.0])[[0, 1]].tolist() == [0.0, 100.0]
    with pytest.raises(ValueError):
        psd.percent_finer([1.0, -1.0], [1.0])


def test_read_psd_csv_cumulative_and_frequency(tmp_path):
    (tmp_path / "c.csv").write_text("Size_um,Percent_Finer\n300,60\n100,0\n200,20\n400,100\n")
    ref = psd.read_psd_csv(tmp_path / "c.csv")
    assert ref.size_um.tolist() == [100, 200, 300, 400] and ref.percent_finer.tolist() == [0, 20, 60, 100]
    (tmp_path / "f.csv").write_text("size,frequency\n100,0\n200,1\n300,2\n400,2\n")
    f = psd.read_psd_csv(tmp_path / "f.csv")
    np.testing.assert_allclose(f.percent_finer, [0, 20, 60, 100])
    back = psd.read_psd_csv(psd.write_psd_csv(tmp_path / "w.csv", f))
    np.testing.assert_allclose(back.percent_finer, f.percent_finer)
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="size column"):
        psd.read_psd_csv(tmp_path / "bad.csv")
    (tmp_path / "dec.csv").write_text("size_um,percent_finer\n1,50\n2,40\n")
    with pytest.raises(ValueError, match="non-decreasing"):
        psd.read_psd_csv(tmp_path / "dec.csv")


def test_rmse_zero_for_exact_distribution():
    # a number-basis library whose sizes sit exactly at the reference's quantiles
    ref = psd.ExperimentalPSD(np.array([1.0, 2.0, 3.0, 4.0]), np.array([0.0, 25.0, 75.0, 100.0]))
    sizes = [2.0, 3.0, 3.0, 4.0]
    assert psd.psd_rmse(sizes, ref, basis="number") == pytest.approx(0.0)
    # all grains at the largest size: finer = 0 at 1, 2, 3 -> errors (0, 25, 75, 0)
    assert psd.psd_rmse([4.0] * 4, ref, basis="number") == pytest.approx(math.sqrt((25**2 + 75**2) / 4))


def test_greedy_match_removes_contaminants():
    rng = np.random.default_rng(0)
    ref = psd.lognormal_psd(340.0, 0.25)
    good = 340.0 * np.exp(0.25 * rng.standard_normal(300))
    bad = rng.uniform(650.0, 800.0, 60)  # oversize grains (merged grains in a segmentation)
    sizes = np.concatenate([good, bad])
    assert psd.psd_rmse(sizes, ref) > 10.0
    m = psd.greedy_psd_match(sizes, ref)
    assert m.converged and m.rmse < 3.0
    assert m.rmse == pytest.approx(psd.psd_rmse(sizes[m.kept], ref))
    assert len(m.kept) + len(m.removed) == len(sizes)
    # the contaminants go first (the later removals trim the sampling noise of the good grains)
    assert np.mean(m.removed[:60] >= 300) > 0.9
    assert set(range(300, 360)) <= set(m.removed.tolist())
    assert len(m.kept) >= 150  # (212 here: mass-basis sampling noise of 300 good grains is trimmed too)
    # the check of Section 3.5: samples of 30 grains
    chk = psd.sampling_check(sizes[m.kept], ref, n=30, trials=400, seed=1)
    chk2 = psd.sampling_check(sizes[m.kept], ref, n=30, trials=400, seed=1)
    assert np.array_equal(chk.rmse, chk2.rmse)
    big = psd.sampling_check(sizes[m.kept], ref, n=300, trials=400, seed=1)
    assert np.median(big.rmse) < np.median(chk.rmse)
    assert big.fraction_below >= chk.fraction_below


def test_greedy_stops_at_min_grains():
    ref = psd.lognormal_psd(340.0, 0.25)
    m = psd.greedy_psd_match(np.full(40, 900.0), ref, min_grains=30)
    assert not m.converged and len(m.kept) == 30


def test_paper_standin_psd():
    ref = psd.paper_standin_psd()
    assert ref.size_um[0] == pytest.approx(152.0) and ref.size_um[-1] == pytest.approx(777.0)
    assert np.interp(math.sqrt(152 * 777), ref.size_um, ref.percent_finer) == pytest.approx(50.0, abs=1.0)


def test_plot_psd(tmp_path):
    ref = psd.lognormal_psd(340.0, 0.25)
    p = psd.plot_psd(tmp_path / "psd.png", [ref], {"lib": [300.0, 340.0, 400.0]})
    assert p.stat().st_size > 5000
