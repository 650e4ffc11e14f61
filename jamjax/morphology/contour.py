"""Outline geometry of one grain (Sections 4.1-4.4): the contour and the circles measured on it.

The closed outer contour of a grain mask, polygon area and centroid (D_2D), arc-length resampling, the
maximum inscribed circle (the denominator of roundness, eqn 7) and the least-squares circle fitted to a
corner.  The minimum enclosing circle (sphericity, eqn 6) has a module of its own,
:mod:`jamjax.morphology.enclosing`.  Coordinates are ``(x, y) = (column, row)`` in px, the pixel
``(i, j)`` centred at ``x = j, y = i``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Circle:
    """A circle in image coordinates (px): centre ``(x, y)`` and radius ``r``."""

    x: float
    y: float
    r: float

    def to_dict(self) -> dict[str, float]:
        return {"x": float(self.x), "y": float(self.y), "r": float(self.r)}


def outer_contour(mask: np.ndarray) -> np.ndarray:
    """Closed outer contour of a filled single-grain mask.

    The contour is the 0.5 iso-line of the mask (marching squares, ``skimage.measure.find_contours``
    with the foreground 8-connected): it runs between the centres of foreground and background pixels,
    i.e. along the pixel edges, so its polygon area is close to the pixel count.  This replaces the
    paper's Canny edge + contour step: on a binary image both trace the same boundary, and this one is
    closed and ordered by construction.

    Parameters
    ----------
    mask
        (rows, columns) boolean mask of one grain (see :func:`grain_mask`).

    Returns
    -------
    numpy.ndarray
        (n, 2) vertices ``(x, y)`` in px, not repeating the first vertex, with positive shoelace
        area (counter-clockwise in ``x``-right/``y``-up axes).
    """
    from skimage.measure import find_contours

    m = np.pad(np.asarray(mask, dtype=np.float64), 1)
    cs = find_contours(m, 0.5, fully_connected="high")
    if not cs:
        raise ValueError("no contour found: the mask is empty")
    c = max(cs, key=len)
    if len(c) < 4 or not np.allclose(c[0], c[-1]):
        raise ValueError("the grain outline is not closed (does the grain touch the image border?)")
    pts = c[:-1, ::-1] - 1.0  # (row, col) -> (x, y), undo the padding
    if _signed_area(pts) < 0:
        pts = pts[::-1]
    return np.ascontiguousarray(pts)


def _signed_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def polygon_area_centroid(p: np.ndarray) -> tuple[float, np.ndarray]:
    """Area and area centroid of a simple closed polygon.

    Parameters
    ----------
    p
        (n, 2) vertices (first not repeated).

    Returns
    -------
    (float, numpy.ndarray)
        Absolute area and centroid (2,).
    """
    p = np.asarray(p, dtype=np.float64)
    x, y = p[:, 0], p[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cr = x * y1 - x1 * y
    a = 0.5 * cr.sum()
    if a == 0:
        raise ValueError("degenerate polygon (zero area)")
    cx = ((x + x1) * cr).sum() / (6 * a)
    cy = ((y + y1) * cr).sum() / (6 * a)
    return abs(float(a)), np.array([cx, cy])


def _resample_closed(p: np.ndarray, n: int) -> tuple[np.ndarray, float]:
    """n points uniformly spaced in arc length along the closed polygon p; returns (pts, perimeter)."""
    q = np.vstack([p, p[:1]])
    seg = np.hypot(*np.diff(q, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    L = float(s[-1])
    t = np.arange(n) * (L / n)
    return np.column_stack([np.interp(t, s, q[:, 0]), np.interp(t, s, q[:, 1])]), L


def _points_in_polygon(q: np.ndarray, poly: np.ndarray) -> np.ndarray:
    from matplotlib.path import Path as MplPath

    return MplPath(poly, closed=True).contains_points(np.atleast_2d(q))


def _polygon_mask(contour: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise a polygon (pixel centres inside); returns (mask, origin (x0, y0) of pixel (0, 0))."""
    from skimage.draw import polygon2mask

    lo = np.floor(contour.min(axis=0)) - 2
    hi = np.ceil(contour.max(axis=0)) + 2
    shape = (int(hi[1] - lo[1]) + 1, int(hi[0] - lo[0]) + 1)
    rc = (contour - lo)[:, ::-1]
    return polygon2mask(shape, rc), lo


def max_inscribed_circle(contour: np.ndarray, mask: np.ndarray | None = None) -> Circle:
    """Maximum inscribed circle of a closed outline.

    The centre starts at the maximum of the Euclidean distance transform of the grain mask (``mask``,
    or the polygon rasterised) and is refined (Nelder-Mead) to maximise the distance to ``contour``
    sampled every 0.25 px; the radius is that distance, so it refers to the same outline as the area
    and the enclosing circle.

    Parameters
    ----------
    contour
        (n, 2) closed outline ``(x, y)`` px.
    mask
        (rows, columns) boolean grain mask in the same pixel frame (pixel (i, j) at x = j, y = i);
        None: rasterise ``contour``.

    Returns
    -------
    Circle
    """
    from scipy.optimize import minimize

    contour = np.asarray(contour, dtype=np.float64)
    if mask is None:
        mask, lo = _polygon_mask(contour)
    else:
        lo = np.zeros(2)
    edt = ndimage.distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1]
    i, j = np.unravel_index(int(np.argmax(edt)), edt.shape)
    L = float(np.sum(np.hypot(*np.diff(np.vstack([contour, contour[:1]]), axis=0).T)))
    dense, _ = _resample_closed(contour, max(16, int(np.ceil(L / 0.25))))
    tree = cKDTree(dense)

    def neg(c: np.ndarray) -> float:
        return -float(tree.query(c)[0])

    x0 = np.array([float(j), float(i)]) + lo
    res = minimize(
        neg,
        x0,
        method="Nelder-Mead",
        options={"xatol": 1e-3, "fatol": 1e-4, "initial_simplex": np.array([x0, x0 + [1.0, 0.0], x0 + [0.0, 1.0]])},
    )
    c = res.x if (res.fun <= neg(x0) and _points_in_polygon(res.x, contour)[0]) else x0
    return Circle(float(c[0]), float(c[1]), -neg(c))


def fit_circle(points: np.ndarray) -> tuple[Circle, float]:
    """Least-squares circle through points (``skimage.measure.CircleModel``).

    Parameters
    ----------
    points
        (n, 2) points, n >= 3.

    Returns
    -------
    (Circle, float)
        The circle and the RMS geometric residual (same units); an infinite circle when the points
        are collinear (no finite fit).
    """
    from skimage.measure import CircleModel

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 3:
        raise ValueError("fit_circle needs an (n >= 3, 2) array of points")
    m = p.mean(axis=0)
    model = CircleModel.from_estimate(p - m)
    inf = Circle(float("inf"), float("inf"), float("inf"))
    if not model:
        return inf, float("inf")
    (cx, cy), r = model.center, float(model.radius)
    if not (np.isfinite(cx) and np.isfinite(cy) and np.isfinite(r)) or r <= 0:
        return inf, float("inf")
    res = np.hypot(p[:, 0] - m[0] - cx, p[:, 1] - m[1] - cy) - r
    return Circle(float(cx + m[0]), float(cy + m[1]), r), float(np.sqrt(np.mean(res**2)))
