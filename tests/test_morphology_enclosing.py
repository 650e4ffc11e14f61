"""The minimum enclosing circle behind sphericity (jamjax.morphology.enclosing).

The exact Welzl circle against brute force, the check that refuses a wrong OpenCV circle, the fallback
when OpenCV is made to return one, and closed-form circles of a square and two triangles.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from skimage.draw import polygon2mask

from jamjax import morphology as M
from jamjax.morphology import enclosing


def _brute_mec(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Smallest circle on 2 or 3 of the points that contains them all (O(n^4), small n)."""
    p = np.asarray(p, float)
    if len(np.unique(p, axis=0)) == 1:
        return p[0], 0.0
    tol = 1e-9 * max(np.ptp(p, axis=0).max(), 1.0)
    best = (None, np.inf)
    for a, b in itertools.combinations(p, 2):
        c, r = (a + b) / 2, np.hypot(*(a - b)) / 2
        if r < best[1] and np.all(np.hypot(*(p - c).T) <= r + tol):
            best = (c, r)
    for a, b, c in itertools.combinations(p, 3):
        (bx, by), (cx, cy) = b - a, c - a
        d = 2 * (bx * cy - by * cx)
        if abs(d) < 1e-12:
            continue
        ux = (cy * (bx * bx + by * by) - by * (cx * cx + cy * cy)) / d
        uy = (bx * (cx * cx + cy * cy) - cx * (bx * bx + by * by)) / d
        r = math.hypot(ux, uy)
        if r < best[1] and np.all(np.hypot(*(p - a - [ux, uy]).T) <= r + tol):
            best = (a + [ux, uy], r)
    return best


def _point_sets():
    rng = np.random.default_rng(7)
    for k in range(60):
        n = int(rng.integers(1, 15))
        p = rng.normal(size=(n, 2)) * 50 + rng.uniform(-500, 500, 2)
        if k % 4 == 1:
            p[:, 1] *= 0.02  # thin sets: the circumcircle of three of them is far too large
        elif k % 4 == 2:  # co-circular with jitter: many points nearly on the circle
            t = rng.uniform(0, 2 * np.pi, n)
            p = 80 * np.c_[np.cos(t), np.sin(t)] + rng.normal(scale=1e-3, size=(n, 2))
        elif k % 4 == 3 and n > 2:
            p[-1] = p[0]  # a duplicate point
        yield p
    yield np.c_[np.linspace(0, 10, 7), 2 * np.linspace(0, 10, 7)]  # collinear (flat hull)
    yield np.array([[3.0, 4.0]])  # one point


def test_opencv_circle_matches_brute_force():
    rng = np.random.default_rng(3)
    for k in range(25):
        p = rng.normal(size=(int(rng.integers(3, 14)), 2)) * 50
        if k % 3 == 0:
            p[:, 1] *= 0.05  # thin sets: where a wrong (circum)circle shows
        c = M.min_enclosing_circle(p)
        assert c.r == pytest.approx(_brute_mec(p)[1], rel=1e-4)


@pytest.mark.parametrize("seed", [0, 1])
def test_welzl_matches_brute_force(seed):
    for p in _point_sets():
        c0, r0 = _brute_mec(p)
        w = M.welzl_circle(p, seed=seed)
        assert w.r == pytest.approx(r0, rel=1e-9, abs=1e-9)
        assert np.hypot(w.x - c0[0], w.y - c0[1]) <= 1e-6 * max(r0, 1.0)
        assert M.enclosing_circle_defect(p, w) is None


def test_welzl_large_set_needs_no_recursion():
    t = np.linspace(0, 2 * np.pi, 200_000, endpoint=False)
    p = np.c_[300 * np.cos(t), 120 * np.sin(t)] + np.random.default_rng(0).normal(scale=0.2, size=(t.size, 2))
    w = M.welzl_circle(p)
    d = np.hypot(p[:, 0] - w.x, p[:, 1] - w.y)
    assert d.max() <= w.r + 1e-9
    assert w.r == pytest.approx(300, abs=1.5)
    assert M.enclosing_circle_defect(p, w) is None


# ---------------------------------------------------------------- closed forms --------------------
SQUARE = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0], [0.0, 100.0]])
EQUILATERAL = 120.0 * np.array([[0.0, 0.0], [1.0, 0.0], [0.5, math.sqrt(3) / 2]])
OBTUSE = 40.0 * np.array([[0.0, 0.0], [10.0, 0.0], [5.0, 1.0]])


def _edges(v: np.ndarray, n: int = 50) -> np.ndarray:
    """The polygon outline sampled densely (vertices included), like a contour."""
    t = np.linspace(0, 1, n, endpoint=False)[:, None]
    return np.vstack([a + t * (b - a) for a, b in zip(v, np.roll(v, -1, axis=0))])


@pytest.mark.parametrize(
    "verts, centre, radius",
    [
        (SQUARE, (50.0, 50.0), 50.0 * math.sqrt(2)),
        (EQUILATERAL, (60.0, 120.0 * math.sqrt(3) / 6), 120.0 / math.sqrt(3)),
        (OBTUSE, (200.0, 0.0), 200.0),  # the longest side is the diameter, not the circumcircle (r 520)
    ],
)
@pytest.mark.parametrize("how", ["opencv", "welzl"])
def test_known_shapes(verts, centre, radius, how):
    # an accepted OpenCV circle is minimal within the check's band; Welzl's is exact
    f, tol = (M.min_enclosing_circle, M.ENCLOSING_TOL_PX) if how == "opencv" else (M.welzl_circle, 1e-9)
    for p in (verts, _edges(verts)):
        c = f(p)
        assert radius - 1e-9 <= c.r <= radius + tol
        assert (c.x, c.y) == pytest.approx(centre, abs=1e-3)


def test_defect_check():
    ok = M.welzl_circle(OBTUSE)
    assert M.enclosing_circle_defect(OBTUSE, ok) is None
    big = M.Circle(ok.x, ok.y, 1.1 * ok.r)
    assert "too large" in M.enclosing_circle_defect(OBTUSE, big)
    small = M.Circle(ok.x, ok.y, 0.99 * ok.r)
    assert "outside" in M.enclosing_circle_defect(OBTUSE, small)
    # the circumcircle passes through all three vertices, but they lie within a half-turn of its centre
    circum = M.Circle(200.0, -480.0, 520.0)
    assert np.allclose(np.hypot(*(OBTUSE - [200.0, -480.0]).T), 520.0)
    assert "half-turn" in M.enclosing_circle_defect(OBTUSE, circum)
    # off centre, just large enough to enclose: pinned by points on one side only
    sq = M.welzl_circle(SQUARE)
    off = (sq.x + 3.0, sq.y + 1.0)
    r_off = float(np.hypot(*(SQUARE - off).T).max())
    assert M.enclosing_circle_defect(SQUARE, M.Circle(*off, r_off)) is not None
    assert M.enclosing_circle_defect(SQUARE, sq) is None
    assert M.enclosing_circle_defect(SQUARE, M.Circle(sq.x + 1e-4, sq.y, sq.r + 1e-4)) is None  # within tol


# ---------------------------------------------------------------- fallback -------------------------
def _wrong_opencv(kind: str):
    """A stand-in for cv2.minEnclosingCircle that returns a wrong circle of the given kind."""
    import cv2

    true = cv2.minEnclosingCircle

    def wrong(pts):
        (cx, cy), r = true(pts)
        if kind == "too_large":
            return (cx, cy), 1.1 * r
        if kind == "too_small":
            return (cx, cy), 0.95 * r
        # off centre by 5 % of r, radius grown to enclose every point
        cx, cy = cx + 0.05 * r, cy - 0.03 * r
        d = np.hypot(pts[:, 0].astype(float) - cx, pts[:, 1].astype(float) - cy)
        return (cx, cy), float(d.max())

    return wrong


@pytest.fixture(scope="module")
def ellipse_mask():
    t = np.linspace(0, 2 * np.pi, 4000, endpoint=False)
    c, s = math.cos(0.3), math.sin(0.3)
    pts = np.c_[200 * np.cos(t), 90 * np.sin(t)] @ np.array([[c, s], [-s, c]]) + 210
    return polygon2mask((420, 420), pts[:, ::-1])


@pytest.mark.parametrize("kind", ["too_large", "too_small", "off_centre"])
def test_fallback_corrects_a_wrong_opencv_circle(monkeypatch, ellipse_mask, kind):
    import cv2

    contour = M.outer_contour(ellipse_mask)
    right = M.min_enclosing_circle(contour)
    ref = M.measure_mask(ellipse_mask)
    calls = []
    welzl = enclosing.welzl_circle
    monkeypatch.setattr(enclosing, "welzl_circle", lambda p, **kw: calls.append(len(p)) or welzl(p, **kw))
    monkeypatch.setattr(cv2, "minEnclosingCircle", _wrong_opencv(kind))
    got = M.min_enclosing_circle(contour)
    assert calls, "the wrong circle was accepted"
    assert got.r == pytest.approx(right.r, abs=1e-3)
    assert (got.x, got.y) == pytest.approx((right.x, right.y), abs=1e-2)
    m = M.measure_mask(ellipse_mask)
    assert m.sphericity == pytest.approx(ref.sphericity, rel=1e-5)
    assert m.circumscribed.r == pytest.approx(ref.circumscribed.r, abs=1e-3)


def test_fallback_on_the_circumcircle_of_an_obtuse_triangle(monkeypatch):
    import cv2

    mask = polygon2mask((60, 420), (OBTUSE + [6, 6])[:, ::-1])
    ref = M.measure_mask(mask)

    def circumcircle(pts):  # the classic wrong answer: the circle through the three corners
        p = pts.astype(float)
        a, b = p[np.argmin(p[:, 0])], p[np.argmax(p[:, 0])]
        top = p[np.argmax(p[:, 1])]
        c, r = enclosing._circle3(a, b, top)
        d = np.hypot(*(p - c).T).max()
        return (float(c[0]), float(c[1])), float(max(r, d))

    monkeypatch.setattr(cv2, "minEnclosingCircle", circumcircle)
    m = M.measure_mask(mask)
    assert m.circumscribed.r == pytest.approx(200.0, abs=1.0)
    assert m.sphericity == pytest.approx(ref.sphericity, rel=1e-5)
    assert m.sphericity == pytest.approx(0.06366, rel=0.05)
