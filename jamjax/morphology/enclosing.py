"""Minimum enclosing circle of a grain outline: the denominator of sphericity (Section 4.3, eqn 6)."""

from __future__ import annotations

import numpy as np

from jamjax.morphology.contour import Circle


def min_enclosing_circle(points: np.ndarray) -> Circle:
    """Minimum enclosing circle of a point set (``cv2.minEnclosingCircle``), verified.

    The points are shifted to their mean before the float32 call (precision) and the result is
    checked to enclose every point within ``1e-5`` of its radius (older OpenCV releases returned wrong
    circles for some inputs; a failed check raises instead of returning a wrong sphericity).

    Parameters
    ----------
    points
        (n, 2) points.

    Returns
    -------
    Circle
        Centre and radius (same units as the points).
    """
    import cv2

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) == 0:
        raise ValueError(f"expected (n, 2) points, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("points contain NaN or infinite values")
    m = p.mean(axis=0)
    (cx, cy), r = cv2.minEnclosingCircle(np.ascontiguousarray(p - m, dtype=np.float32))
    c = np.array([cx, cy], dtype=np.float64)
    dmax = float(np.max(np.hypot(*(p - m - c).T)))
    scale = max(float(np.ptp(p, axis=0).max()), 1e-300)
    if dmax > r + 1e-5 * scale:
        raise ValueError(
            f"cv2.minEnclosingCircle returned a circle (r={r:g}) that misses a point "
            f"at distance {dmax:g}; upgrade OpenCV"
        )
    return Circle(float(c[0] + m[0]), float(c[1] + m[1]), float(max(r, dmax)))
