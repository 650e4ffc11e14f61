"""Tests of jamjax.morphology against analytic shapes (../shared/notes/morphology.md table).

Every expected value below is the continuum value from the note's table (or a closed form written
next to it); tolerances allow for rasterisation at >= 150 px radius, where errors scale like 1/R.
"""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from skimage.draw import polygon2mask

from jamjax import morphology as M

WADELL = M.MorphologyParams.preset("wadell")


# ---------------------------------------------------------------- analytic shapes -----------------
def rotate(p: np.ndarray, ang: float) -> np.ndarray:
    c, s = math.cos(ang), math.sin(ang)
    return p @ np.array([[c, s], [-s, c]])


def poly_mask(pts: np.ndarray, pad: int = 6, shift: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Rasterise a polygon (pixel centres inside)."""
    pts = np.asarray(pts, float) + np.asarray(shift)
    lo = np.floor(pts.min(0)) - pad
    hi = np.ceil(pts.max(0)) + pad
    shape = (int(hi[1] - lo[1]) + 1, int(hi[0] - lo[0]) + 1)
    return polygon2mask(shape, (pts - lo)[:, ::-1])


def circle(R: float, n: int = 4000) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.c_[R * np.cos(t), R * np.sin(t)]


def ellipse(a: float, b: float, rot: float = 0.0) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    return rotate(np.c_[a * np.cos(t), b * np.sin(t)], rot)


def ngon(n: int, R: float, rot: float = 0.0) -> np.ndarray:
    t = np.arange(n) * 2 * np.pi / n + rot
    return np.c_[R * np.cos(t), R * np.sin(t)]


def rounded_rect(L: float, W: float, rc: float, rot: float = 0.0, n: int = 400) -> np.ndarray:
    pts = []
    for cx, cy, a0 in [(L / 2 - rc, W / 2 - rc, 0.0), (-L / 2 + rc, W / 2 - rc, np.pi / 2),
                       (-L / 2 + rc, -W / 2 + rc, np.pi), (L / 2 - rc, -W / 2 + rc, 1.5 * np.pi)]:
        t = a0 + np.linspace(0, np.pi / 2, n)
        pts.append(np.c_[cx + rc * np.cos(t), cy + rc * np.sin(t)])
    return rotate(np.vstack(pts), rot)


def rough_circle(R: float, eps: float, m: int) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, 8000, endpoint=False)
    r = R * (1 + eps * np.sin(m * t))
    return np.c_[r * np.cos(t), r * np.sin(t)]


@pytest.fixture(scope="module")
def disc():
    return M.measure_mask(poly_mask(circle(150)))


# ---------------------------------------------------------------- circle -------------------------
def test_circle_descriptors(disc):
    assert disc.sphericity == pytest.approx(1.0, abs=0.01)
    assert disc.sphericity <= 1.0  # area and enclosing circle from the same contour
    assert disc.roundness == pytest.approx(1.0, abs=0.02)
    assert disc.roundness_status == "ok"
    assert 0.0 <= disc.roughness < 0.003  # pixel staircase only (~0.25 px RMS / 150 px)
    assert disc.d2d_px == pytest.approx(300.0, rel=0.01)
    assert disc.inscribed.r == pytest.approx(150.0, abs=1.0)
    assert disc.circumscribed.r == pytest.approx(150.0, abs=1.0)
    # centroid: the polygon was centred on pixel coordinates (156, 156) by poly_mask (pad 6 + floor)
    assert disc.centroid[0] == pytest.approx(156.0, abs=0.2)
    assert disc.centroid[1] == pytest.approx(156.0, abs=0.2)


# ---------------------------------------------------------------- sphericity ---------------------
@pytest.mark.parametrize("pts, expected", [
    (ellipse(300, 150), 0.5),
    (ngon(3, 200), (3 / (2 * np.pi)) * np.sin(2 * np.pi / 3)),       # 0.41350
    (ngon(4, 150 * np.sqrt(2)), 2 / np.pi),                          # 0.63662
    (ngon(6, 170), (6 / (2 * np.pi)) * np.sin(2 * np.pi / 6)),       # 0.82699
    (rounded_rect(400, 200, 1e-3), 4 * 400 * 200 / (np.pi * (400 ** 2 + 200 ** 2))),  # 0.50930
    (rounded_rect(300, 100, 50), 0.39405),                          # stadium
    (rounded_rect(300, 150, 30), 0.56279),
])
def test_sphericity_analytic(pts, expected):
    m = M.measure_mask(poly_mask(pts))
    assert m.sphericity == pytest.approx(expected, rel=0.015)


def test_obtuse_triangle_uses_minimum_not_circumcircle():
    # (0,0),(10,0),(5,1) scaled x40: the minimum enclosing circle has the long side as diameter
    m = M.measure_mask(poly_mask(np.array([[0, 0], [10, 0], [5, 1]]) * 40.0))
    assert m.circumscribed.r == pytest.approx(200.0, abs=1.0)
    assert m.sphericity == pytest.approx(0.06366, rel=0.05)
    assert m.sphericity > 0.03  # the circumcircle would give 0.00942


def _brute_mec(p: np.ndarray) -> float:
    """Smallest circle through 2 or 3 of the points that contains them all (O(n^4), small n)."""
    best = np.inf
    for a, b in itertools.combinations(p, 2):
        c, r = (a + b) / 2, np.hypot(*(a - b)) / 2
        if np.all(np.hypot(*(p - c).T) <= r + 1e-9):
            best = min(best, r)
    for a, b, c in itertools.combinations(p, 3):
        (bx, by), (cx, cy) = b - a, c - a
        d = 2 * (bx * cy - by * cx)
        if abs(d) < 1e-12:
            continue
        ux = (cy * (bx * bx + by * by) - by * (cx * cx + cy * cy)) / d
        uy = (bx * (cx * cx + cy * cy) - cx * (bx * bx + by * by)) / d
        r = math.hypot(ux, uy)
        if np.all(np.hypot(*(p - a - [ux, uy]).T) <= r + 1e-9):
            best = min(best, r)
    return best


def test_min_enclosing_circle_matches_brute_force():
    rng = np.random.default_rng(3)
    for k in range(25):
        p = rng.normal(size=(int(rng.integers(3, 14)), 2)) * 50
        if k % 3 == 0:
            p[:, 1] *= 0.05  # thin sets: where a wrong (circum)circle shows
        c = M.min_enclosing_circle(p)
        assert c.r == pytest.approx(_brute_mec(p), rel=1e-4)


# ---------------------------------------------------------------- bad input ----------------------
def test_bad_inputs():
    with pytest.raises(ValueError, match="no foreground|no grain"):
        M.measure_mask(np.zeros((50, 50), bool))
    with pytest.raises(ValueError, match="every pixel"):
        M.measure_mask(np.ones((50, 50), bool))
    with pytest.raises(ValueError, match="uniform"):
        M.measure_image(np.full((50, 50), 7, np.uint8))
    with pytest.raises(ValueError, match="empty"):
        M.measure_mask(np.zeros((0, 0), bool))
    two = np.zeros((200, 400), bool)
    two[50:150, 20:120] = True
    two[50:150, 250:380] = True
    with pytest.raises(ValueError, match="disconnected"):
        M.measure_mask(two)
    m = M.measure_mask(two, select="largest")  # an explicit choice works
    assert m.area_px == pytest.approx(100 * 130, rel=0.02)
    edge = np.zeros((100, 100), bool)
    edge[:60, 20:80] = True
    with pytest.raises(ValueError, match="border"):
        M.measure_mask(edge)
    tiny = np.zeros((40, 40), bool)
    tiny[10:20, 10:20] = True
    with pytest.raises(ValueError, match="too small"):
        M.measure_mask(tiny)
    with pytest.raises(ValueError):
        M.MorphologyParams(lowess_window_d2d=0.0)
    with pytest.raises(ValueError):
        M.MorphologyParams(roughness_norm="diameter")
