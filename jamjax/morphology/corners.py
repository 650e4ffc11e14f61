"""Corners of the fitted surface and their circles: the numerator of roundness (Section 4.4, eqns 7-8).

After Zheng & Hryciw (2015): the closed surface is split into key points at ``corner_tol_px``, runs of
convex key points are grown into corner circles, and a circle is kept only if no surface point lies
inside ``corner_factor`` times its radius.  :func:`jamjax.morphology.descriptors.measure_contour` divides
the mean corner radius by the maximum inscribed radius.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import cKDTree

from jamjax.morphology.contour import Circle, fit_circle
from jamjax.morphology.params import CORNER_FIT_POINTS, CORNER_LOOKAHEAD


def _keypoints(f: np.ndarray, centre: np.ndarray, tol: float) -> np.ndarray:
    """Recursive max-deviation split of the closed curve f into key points (sorted indices)."""
    n = len(f)
    i0 = int(np.argmax(np.hypot(*(f - centre).T)))
    i1 = int(np.argmax(np.hypot(*(f - f[i0]).T)))
    keys = {i0, i1}
    stack = [(i0, i1), (i1, i0)]
    while stack:
        a, b = stack.pop()
        m = (b - a) % n
        if m < 2:
            continue
        idx = (a + np.arange(1, m)) % n
        ab = f[b] - f[a]
        lab = math.hypot(ab[0], ab[1])
        rel = f[idx] - f[a]
        if lab == 0:
            d = np.hypot(*rel.T)
        else:
            d = np.abs(ab[0] * rel[:, 1] - ab[1] * rel[:, 0]) / lab
        j = int(np.argmax(d))
        if d[j] > tol:
            k = int(idx[j])
            keys.add(k)
            stack.append((a, k))
            stack.append((k, b))
    return np.array(sorted(keys), dtype=np.int64)


def _convexity(f: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Turn (cross product) at each key point; > 0 is convex for a positively oriented curve."""
    p = f[keys]
    a = p - np.roll(p, 1, axis=0)
    b = np.roll(p, -1, axis=0) - p
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    ang = np.arctan2(cross, (a * b).sum(axis=1))
    return cross > 0, ang


class _CornerFitter:
    def __init__(self, f: np.ndarray, factor: float, min_pts: int):
        self.f = f
        self.n = len(f)
        self.tree = cKDTree(f)
        from matplotlib.path import Path as MplPath

        self.path = MplPath(f, closed=True)
        self.factor = factor
        self.min_pts = min_pts

    def span(self, a: int, b: int) -> np.ndarray:
        """Fitted-surface points from index a to b inclusive (cyclic); a == b means the whole curve."""
        m = (b - a) % self.n
        if m == 0:
            m = self.n - 1
        return self.f[(a + np.arange(m + 1)) % self.n]

    def try_fit(self, a: int, b: int) -> tuple[Circle, float] | None:
        pts = self.span(a, b)
        if len(pts) < 3:
            return None
        if len(pts) > CORNER_FIT_POINTS:  # evenly thinned: the same circle, far cheaper
            pts = pts[np.linspace(0, len(pts) - 1, CORNER_FIT_POINTS).round().astype(np.int64)]
        c, rms = fit_circle(pts)
        if not np.isfinite(c.r) or c.r <= 0:
            return None
        centre = np.array([c.x, c.y])
        if not self.path.contains_point(centre):
            return None
        dmin = float(self.tree.query(centre)[0])
        if dmin < self.factor * c.r:
            return None
        return c, rms

    def fit_run(self, run: list[int]) -> list[Circle]:
        """Greedy along the run (after Zheng & Hryciw): from the first key point, grow the span while
        its circle passes the tests (tolerating up to ``CORNER_LOOKAHEAD`` failing spans in a row, so
        one pixel-noise failure does not split an arc), keep the longest span that passed, and restart
        at the key point where it ended; a start point with no passing circle is skipped."""
        out: list[Circle] = []
        i, n = 0, len(run)
        while n - i >= self.min_pts:
            best = None
            j = i + self.min_pts - 1
            misses = 0
            while j < n:
                got = self.try_fit(run[i], run[j])
                if got is None:
                    if best is not None:
                        misses += 1
                        if misses > CORNER_LOOKAHEAD:
                            break
                else:
                    best, misses = (got[0], j), 0
                j += 1
                if best is None and j - i >= self.min_pts + 2:
                    break  # no circle on the shortest spans from here: move the start on
            if best is None:
                i += 1
                continue
            out.append(best[0])
            i = best[1]
        return out


def _corner_circles(
    f: np.ndarray, keys: np.ndarray, convex: np.ndarray, turn: np.ndarray, factor: float, min_pts: int
) -> list[Circle]:
    fitter = _CornerFitter(f, factor, min_pts)
    nk = len(keys)
    if convex.all():
        whole = fitter.try_fit(int(keys[0]), int(keys[0]))
        if whole is not None:
            return [whole[0]]
        s = int(np.argmin(np.abs(turn)))  # break the cycle at the flattest key point
        run = [int(keys[(s + i) % nk]) for i in range(nk + 1)]
        return fitter.fit_run(run)
    if not convex.any():
        return []
    s = int(np.flatnonzero(~convex)[0])  # start the cyclic scan on a concave key point
    circles: list[Circle] = []
    run: list[int] = []
    for i in range(1, nk + 1):
        k = (s + i) % nk
        if convex[k]:
            run.append(int(keys[k]))
        else:
            circles += fitter.fit_run(run)
            run = []
    return circles
