"""Minimum enclosing circle of a grain outline: the denominator of sphericity (Section 4.3, eqn 6).

Sphericity is ``area / (pi R**2)`` with ``R`` the radius of the smallest circle containing the outline,
so a circle that is too large lowers chi_S without any sign.  :func:`min_enclosing_circle` takes OpenCV's
circle only after :func:`enclosing_circle_defect` has found nothing wrong with it: every point inside,
and the circle pinned by points on it, two nearly opposite or three forming a non-obtuse triangle.
Otherwise the circle is computed again, exactly, by :func:`welzl_circle` on the convex hull.
"""

from __future__ import annotations

import math

import numpy as np

from jamjax.morphology.contour import Circle

#: Width (px) of the band inside the circle where a point counts as lying on it, plus
#: ``ENCLOSING_TOL_REL`` times the extent of the points.  It bounds how much too large an accepted
#: circle can be.  OpenCV pads its radius slightly and works in float32, so the band must be wider than
#: that; it is kept far below a pixel because a pixel would be several percent of chi_S on the smallest
#: grains accepted (``MIN_D2D_PX``), and a circle refused by mistake only costs the exact recomputation.
ENCLOSING_TOL_PX: float = 1e-3
ENCLOSING_TOL_REL: float = 1e-6


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0:
        raise ValueError(f"expected (n, 2) points, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or infinite values")
    return p


def _default_tol(p: np.ndarray) -> float:
    return ENCLOSING_TOL_PX + ENCLOSING_TOL_REL * float(np.ptp(p, axis=0).max())


def enclosing_circle_defect(points: np.ndarray, circle: Circle, *, tol: float | None = None) -> str | None:
    """What is wrong with ``circle`` as the minimum enclosing circle of ``points``, or None if nothing.

    Two checks, both within ``tol``:

    * enclosing: no point lies farther than ``r + tol`` from the centre;
    * minimal: the points lying on the circle (farther than ``r - tol``) leave no angular gap wider
      than a half-turn around the centre.  For points on a circle this says that the centre lies in
      their convex hull, i.e. that two of them are (nearly) diametrically opposite or three of them form
      a non-obtuse triangle: exactly the circles that cannot shrink.  A circle that is too large has no
      point, or only one, on it; a circle off centre has its points on one side.

    Parameters
    ----------
    points
        (n, 2) points (px).
    circle
        The candidate circle.
    tol
        Tolerance (px); None: ``ENCLOSING_TOL_PX + ENCLOSING_TOL_REL * extent``.

    Returns
    -------
    str or None
        A sentence saying what fails, or None when the circle passes.
    """
    p = _as_points(points)
    tol = _default_tol(p) if tol is None else float(tol)
    c = np.array([circle.x, circle.y], dtype=np.float64)
    r = float(circle.r)
    if not (np.all(np.isfinite(c)) and math.isfinite(r) and r >= 0):
        return f"the circle is not finite (centre {c.tolist()}, r={r})"
    rel = p - c
    d = np.hypot(rel[:, 0], rel[:, 1])
    dmax = float(d.max())
    if dmax > r + tol:
        return f"a point lies outside the circle (r={r:g}) at distance {dmax:g} from its centre"
    if r <= tol:  # all points within tol of the centre: nothing smaller to find
        return None
    on = d >= r - tol
    if np.count_nonzero(on) < 2:
        return f"fewer than two points lie on the circle (r={r:g}, farthest point at {dmax:g}): it is too large"
    ang = np.sort(np.arctan2(rel[on, 1], rel[on, 0]))
    gaps = np.diff(np.concatenate([ang, ang[:1] + 2.0 * math.pi]))
    gap = float(gaps.max())
    # a centre off the chord of two opposite points by tol opens their gap by about 2 tol / r
    if gap > math.pi + 2.0 * tol / r:
        return (
            f"the points on the circle (r={r:g}) lie within a half-turn (gap {math.degrees(gap):.3f} deg > 180): "
            "a smaller circle encloses them"
        )
    return None


def _circle2(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    return 0.5 * (a + b), 0.5 * math.hypot(a[0] - b[0], a[1] - b[1])


def _circle3(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, float]:
    """Circumcircle of a, b, c; for (nearly) collinear points the circle on the farthest pair."""
    bx, by = b - a
    cx, cy = c - a
    d = 2.0 * (bx * cy - by * cx)
    b2, c2 = bx * bx + by * by, cx * cx + cy * cy
    if abs(d) <= 1e-14 * (b2 + c2):
        return max((_circle2(a, b), _circle2(a, c), _circle2(b, c)), key=lambda t: t[1])
    ux = (cy * b2 - by * c2) / d
    uy = (bx * c2 - cx * b2) / d
    return a + np.array([ux, uy]), math.hypot(ux, uy)


def _hull(p: np.ndarray) -> np.ndarray:
    """Vertices of the convex hull (float64, qhull); the distinct points when the hull is flat."""
    from scipy.spatial import ConvexHull, QhullError

    u = np.unique(p, axis=0)
    if len(u) < 3:
        return u
    try:
        return u[ConvexHull(u).vertices]
    except (QhullError, ValueError):  # collinear points: Welzl handles them directly
        return u


def welzl_circle(points: np.ndarray, *, seed: int = 0) -> Circle:
    """Exact minimum enclosing circle: Welzl's randomised incremental algorithm on the convex hull.

    The iterative form (Welzl 1991, after Megiddo): points are visited in random order; a point outside
    the current circle must lie on the new one, which is rebuilt from the points before it with that
    point (and then a second one) on its boundary.  Expected time is linear in the number of hull
    vertices; there is no recursion.

    Parameters
    ----------
    points
        (n, 2) points.
    seed
        Seed of the visiting order (the circle does not depend on it; the running time does).

    Returns
    -------
    Circle
    """
    p0 = _as_points(points)
    m = p0.mean(axis=0)
    q = p0 - m
    h = _hull(q)
    h = h[np.random.default_rng(seed).permutation(len(h))]
    eps = 1e-10 * max(float(np.ptp(q, axis=0).max()), 1e-300)

    def first_outside(c: np.ndarray, r: float, lo: int, hi: int) -> int:
        if hi <= lo:
            return -1
        s = h[lo:hi] - c
        out = np.flatnonzero(np.hypot(s[:, 0], s[:, 1]) > r + eps)
        return -1 if out.size == 0 else lo + int(out[0])

    c, r = h[0].copy(), 0.0
    i = first_outside(c, r, 1, len(h))
    while i >= 0:
        c, r = h[i].copy(), 0.0  # h[i] lies on the circle of h[:i + 1]
        j = first_outside(c, r, 0, i)
        while j >= 0:
            c, r = _circle2(h[i], h[j])  # h[i] and h[j] on it
            k = first_outside(c, r, 0, j)
            while k >= 0:
                c, r = _circle3(h[i], h[j], h[k])
                k = first_outside(c, r, k + 1, j)
            j = first_outside(c, r, j + 1, i)
        i = first_outside(c, r, i + 1, len(h))
    dmax = float(np.max(np.hypot(*(q - c).T)))  # every input point, not only the hull's
    return Circle(float(c[0] + m[0]), float(c[1] + m[1]), max(r, dmax))


def min_enclosing_circle(points: np.ndarray, *, tol: float | None = None) -> Circle:
    """Minimum enclosing circle of a point set: ``cv2.minEnclosingCircle``, checked, else exact.

    The points are shifted to their mean before the float32 OpenCV call (precision).  The circle is
    accepted when :func:`enclosing_circle_defect` finds nothing wrong with it (every point inside, the
    circle pinned by points on it); then its radius is OpenCV's, raised to the farthest point if that
    lies a little outside.  Otherwise the exact circle of :func:`welzl_circle` is returned.

    Parameters
    ----------
    points
        (n, 2) points (px).
    tol
        Tolerance of the check (px); None: ``ENCLOSING_TOL_PX + ENCLOSING_TOL_REL * extent``.

    Returns
    -------
    Circle
        Centre and radius (same units as the points).
    """
    import cv2

    p = _as_points(points)
    m = p.mean(axis=0)
    q = p - m
    (cx, cy), r = cv2.minEnclosingCircle(np.ascontiguousarray(q, dtype=np.float32))
    c = np.array([cx, cy], dtype=np.float64)
    r = float(r)
    if enclosing_circle_defect(q, Circle(float(c[0]), float(c[1]), r), tol=tol) is not None:
        # cv2.minEnclosingCircle has returned wrong circles in several releases, hence jamjax's own Welzl
        return welzl_circle(p)
    dmax = float(np.max(np.hypot(*(q - c).T)))
    return Circle(float(c[0] + m[0]), float(c[1] + m[1]), max(r, dmax))
