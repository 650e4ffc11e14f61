"""ASTM D7481 reduction (jamjax.physical.lab): Table 1 of the paper, uncertainty propagation, Canny bed height."""

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jamjax.physical import lab

TABLE1 = Path(__file__).resolve().parents[2] / "shared" / "data" / "lab_astm_d7481_table1.csv"


@pytest.fixture(scope="module")
def table1():
    if not TABLE1.is_file():
        pytest.skip(f"{TABLE1} not available")
    return pd.read_csv(TABLE1)


def test_table1_average_density_and_phi(table1):
    s = lab.combine_trials(table1.mass_g, table1.density_g_cm3, table1.density_uncertainty_g_cm3)
    assert s.n == 5
    assert round(s.mean_mass_g, 4) == 28.5388  # Table 1 "Average" mass
    assert round(s.mean_density_g_cm3, 3) == 1.567  # Table 1 / Section 2
    assert round(s.mean_unc_g_cm3, 3) == 0.033  # mean of the per-trial uncertainties
    assert round(s.phi, 3) == 0.591  # phi_J with rho_s = 2.65
    # the scatter of the five densities is smaller than the quoted uncertainty (hand-computed 0.0244)
    assert s.std_density_g_cm3 == pytest.approx(0.02441, abs=2e-4)


def test_table1_round_trip_through_heights(table1):
    """Heights implied by Table 1 reduce back to its densities; each is ~21-25 mm (< 35.10 mm cylinder)."""
    for m, r in zip(table1.mass_g, table1.density_g_cm3):
        h = lab.height_from_density(m, lab.PAPER_CYLINDER_DIAMETER_MM, r)
        assert 20.0 < h < 35.10
        b = lab.bulk_density(m, lab.PAPER_CYLINDER_DIAMETER_MM, h)
        assert b.density_g_cm3 == pytest.approx(r, rel=1e-12)
        assert b.phi == pytest.approx(r / 2.65, rel=1e-12)


def test_bulk_density_analytic_and_uncertainty():
    # m = pi g into D = 20 mm, H = 10 mm: V = pi * 1 * 1 = pi cm^3 -> rho = 1 g/cm^3 exactly
    b = lab.bulk_density(
        math.pi, 20.0, 10.0, mass_unc_g=0.0, diameter_unc_mm=0.1, height_unc_mm=0.05, solid_density_g_cm3=2.0
    )
    assert b.volume_cm3 == pytest.approx(math.pi)
    assert b.density_g_cm3 == pytest.approx(1.0)
    assert b.phi == pytest.approx(0.5)
    # relative: 2 * 0.1 / 20 = 1 %, 0.05 / 10 = 0.5 %
    assert b.density_unc_g_cm3 == pytest.approx(math.hypot(0.01, 0.005))
    assert b.phi_unc == pytest.approx(0.5 * math.hypot(0.01, 0.005))
    # the propagation agrees with a Monte Carlo of the formula
    rng = np.random.default_rng(0)
    d = 20 + 0.1 * rng.standard_normal(200_000)
    h = 10 + 0.05 * rng.standard_normal(200_000)
    rho = math.pi / (math.pi * (d / 10) ** 2 * (h / 10) / 4)
    assert rho.std() == pytest.approx(b.density_unc_g_cm3, rel=0.02)


@pytest.mark.parametrize(
    "kw",
    [dict(mass_g=0), dict(diameter_mm=-1), dict(height_mm=float("nan")), dict(height_mm=1.0), dict(mass_unc_g=-0.1)],
)
def test_bulk_density_bad_input(kw):
    args = dict(mass_g=28.0, diameter_mm=31.2, height_mm=24.0) | kw
    with pytest.raises(ValueError):
        lab.bulk_density(**args)


@pytest.mark.parametrize("seed,amp", [(0, 8.0), (1, 0.0), (2, 20.0)])
def test_bed_height_from_synthetic_side_image(seed, amp):
    img, truth = lab.synthetic_side_image(surface_row=140.0 + 5 * seed, amplitude_px=amp, seed=seed)
    bh = lab.bed_height_from_image(img, lab.PAPER_PX_PER_MM)
    assert bh.bottom_row == pytest.approx(truth["bottom_row"], abs=1.5)
    assert bh.upper_row == pytest.approx(truth["upper_row"], abs=1.5)
    assert bh.lower_row == pytest.approx(truth["lower_row"], abs=2.0)
    h_true = (truth["bottom_row"] - 0.5 * (truth["upper_row"] + truth["lower_row"])) / lab.PAPER_PX_PER_MM
    assert bh.height_mm == pytest.approx(h_true, abs=2.0 / lab.PAPER_PX_PER_MM)
    assert bh.height_unc_mm >= 1.0 / lab.PAPER_PX_PER_MM


def test_bed_height_given_bottom_and_errors(tmp_path):
    img, truth = lab.synthetic_side_image()
    bh = lab.bed_height_from_image(img, 10.0, bottom_row=truth["bottom_row"])
    assert bh.bottom_row == truth["bottom_row"]
    with pytest.raises(ValueError, match="constant"):
        lab.bed_height_from_image(np.full((50, 50), 7, np.uint8), 10.0)
    with pytest.raises(ValueError, match="does not exist"):
        lab.bed_height_from_image(tmp_path / "nope.png", 10.0)
    with pytest.raises(ValueError):
        lab.bed_height_from_image(img, 10.0, columns=(5, 4))
    # an image with no bed: no column has a surface edge
    flat = np.full((100, 80), 200, np.uint8)
    flat[90:] = 20
    with pytest.raises(ValueError, match="no edge"):
        lab.bed_height_from_image(flat, 10.0)


def test_bed_height_figure(tmp_path):
    import struct

    img, _ = lab.synthetic_side_image()
    bh = lab.bed_height_from_image(img, lab.PAPER_PX_PER_MM)
    p = lab.bed_height_figure(tmp_path / "f" / "bed.png", img, bh)
    head = p.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    w, h = struct.unpack(">II", head[16:24])
    assert 400 <= w <= 1500 and 400 <= h <= 1500
    with pytest.raises(ValueError, match=".png"):
        lab.bed_height_figure(tmp_path / "bed.jpg", img, bh)
