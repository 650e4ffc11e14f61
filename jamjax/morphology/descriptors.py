"""The three descriptors of one grain outline (Section 4): roughness, sphericity, roundness.

:func:`measure_contour` runs the pipeline on a closed outline and returns a :class:`Morphology`;
:func:`measure_mask` and :func:`measure_image` get the outline from a mask or an image first.

* roughness ``chi_RH`` (Section 4.2, eqn 5): RMS of the radial distance of the surface from the
  centroid minus that of a LOWESS-fitted surface, here divided by ``D_2D / 2``;
* sphericity ``chi_S`` (Section 4.3, eqn 6): ``(D_2D / D_2D,c)**2``, equivalent-circle diameter over the
  diameter of the minimum circumscribing circle;
* roundness ``chi_RD`` (Section 4.4, eqns 7-8, Wadell): mean radius of the circles fitted to the corners
  of the fitted surface over the radius of the maximum inscribed circle, clipped to 1.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from jamjax.morphology.contour import (
    Circle,
    _polygon_mask,
    _resample_closed,
    _signed_area,
    max_inscribed_circle,
    outer_contour,
    polygon_area_centroid,
)
from jamjax.morphology.corners import _convexity, _corner_circles, _keypoints
from jamjax.morphology.enclosing import min_enclosing_circle
from jamjax.morphology.image import binarize, grain_mask, load_image
from jamjax.morphology.params import MorphologyParams


@dataclass
class Morphology:
    """Morphology of one grain projection.  Lengths in px, coordinates ``(x, y) = (column, row)``.

    Attributes
    ----------
    sphericity, roundness, roughness
        chi_S, chi_RD (clipped to 1), chi_RH (normalised as ``params.roughness_norm`` says).
    d2d_px
        Equivalent-circle diameter D_2D = 2 sqrt(area / pi).
    area_px, perimeter_px
        Area and perimeter of the outer contour polygon.
    centroid
        Area centroid ``(x, y)`` of the contour polygon.
    circumscribed, inscribed
        Minimum enclosing circle of the contour and maximum inscribed circle.
    corners
        Accepted corner circles on the fitted surface.
    roundness_status
        ``"ok"``; or ``"no_corner_circle"`` when no corner circle passed the tests, in which case
        ``roundness`` is 0.0 (a corner sharper than the method can resolve).
    roundness_raw
        mean corner radius / inscribed radius before clipping (0.0 when no corner circle).
    roughness_px
        RMS radial residual in px (before normalisation).
    contour, fitted, corner_surface
        (n, 2) resampled contour, fitted surface and the surface corners were detected on (the
        fitted surface unless ``params.corner_window_d2d`` is set), px, same order.
    keypoints, convex
        Indices into ``corner_surface`` of the key points and whether each is convex.
    mask, mask_origin
        The filled grain mask that was measured (bool, rows x columns) and the ``(x, y)`` of its
        pixel (0, 0) in the coordinates above.
    pixel_size_um
        Pixel size (um per px) when known; then ``d2d_um`` is given too.
    px_per_dsp
        Pixels per subparticle diameter for a rasterised BPM grain, else None.
    name
        Grain name or image path, when known.
    params
        The :class:`MorphologyParams` used.
    """

    sphericity: float
    roundness: float
    roughness: float
    d2d_px: float
    area_px: float
    perimeter_px: float
    centroid: tuple[float, float]
    circumscribed: Circle
    inscribed: Circle
    corners: list[Circle]
    roundness_status: str
    roundness_raw: float
    roughness_px: float
    contour: np.ndarray = field(repr=False)
    fitted: np.ndarray = field(repr=False)
    corner_surface: np.ndarray = field(repr=False)
    keypoints: np.ndarray = field(repr=False)
    convex: np.ndarray = field(repr=False)
    mask: np.ndarray = field(repr=False)
    mask_origin: tuple[float, float] = (0.0, 0.0)
    pixel_size_um: float | None = None
    px_per_dsp: float | None = None
    name: str | None = None
    params: MorphologyParams = field(default_factory=MorphologyParams, repr=False)

    @property
    def d2d_um(self) -> float | None:
        """D_2D in micrometres when the pixel size is known."""
        return None if self.pixel_size_um is None else self.d2d_px * self.pixel_size_um

    def to_dict(self, *, geometry: bool = True) -> dict[str, Any]:
        """JSON-ready summary (no arrays).  ``geometry=False`` keeps only the scalars."""
        out: dict[str, Any] = {
            "name": self.name,
            "sphericity": float(self.sphericity),
            "roundness": float(self.roundness),
            "roughness": float(self.roughness),
            "d2d_px": float(self.d2d_px),
            "d2d_um": None if self.d2d_um is None else float(self.d2d_um),
            "pixel_size_um": self.pixel_size_um,
            "px_per_dsp": None if self.px_per_dsp is None else float(self.px_per_dsp),
            "roundness_status": self.roundness_status,
            "roundness_raw": float(self.roundness_raw),
            "roughness_px": float(self.roughness_px),
            "n_corners": len(self.corners),
        }
        if geometry:
            out.update(
                {
                    "area_px": float(self.area_px),
                    "perimeter_px": float(self.perimeter_px),
                    "centroid": [float(self.centroid[0]), float(self.centroid[1])],
                    "circumscribed": self.circumscribed.to_dict(),
                    "inscribed": self.inscribed.to_dict(),
                    "corners": [c.to_dict() for c in self.corners],
                    "params": asdict(self.params),
                }
            )
        return out


def _periodic_lowess(y: np.ndarray, spacing: float, window: float, it: int, delta: float) -> np.ndarray:
    """LOWESS of y (uniformly spaced by ``spacing`` along a closed curve), periodic."""
    from statsmodels.nonparametric.smoothers_lowess import lowess

    n = len(y)
    k = int(np.clip(round(window / spacing), 3, n))
    pad = min(k, n)
    s = np.arange(-pad, n + pad) * spacing
    yy = np.concatenate([y[-pad:], y, y[:pad]])
    frac = (k + 0.5) / len(yy)
    fit = lowess(yy, s, frac=frac, it=int(it), delta=float(delta), is_sorted=True, return_sorted=False)
    return np.asarray(fit[pad : pad + n], dtype=np.float64)


def measure_contour(
    contour: np.ndarray,
    *,
    mask: np.ndarray | None = None,
    pixel_size_um: float | None = None,
    params: MorphologyParams | None = None,
    name: str | None = None,
    px_per_dsp: float | None = None,
) -> Morphology:
    """Sphericity, roundness and roughness of a grain given by its closed outline.

    Steps: the polygon gives the area, D_2D, centroid and perimeter; the outline, resampled uniformly in
    arc length (starting at its first vertex), gives the radial distance from the centroid, smoothed
    in contour order by a periodic LOWESS (the fitted surface) and chi_RH; the minimum enclosing circle
    of the outline gives chi_S; the maximum inscribed circle and the corner circles on the fitted (or
    corner) surface give chi_RD.

    Parameters
    ----------
    contour
        (n, 2) vertices ``(x, y)`` in px of a simple closed polygon (first vertex not repeated; either
        orientation).
    mask
        The grain mask in the same pixel frame, if known (speeds the inscribed circle; drawn in the
        figure); None: the polygon is rasterised.
    pixel_size_um
        Pixel size in um (optional, only reported: D_2D in um).
    params
        Pipeline settings (defaults: the paper's, :class:`MorphologyParams`).
    name
        Label stored in the result.
    px_per_dsp
        Pixels per subparticle diameter (BPM grains), stored in the result.

    Returns
    -------
    Morphology
    """
    params = params or MorphologyParams()
    if not isinstance(params, MorphologyParams):
        raise ValueError(f"params must be a MorphologyParams, got {type(params).__name__}")
    if pixel_size_um is not None and not (np.isfinite(pixel_size_um) and pixel_size_um > 0):
        raise ValueError(f"pixel_size_um must be a positive number, got {pixel_size_um}")
    contour = np.asarray(contour, dtype=np.float64)
    if contour.ndim != 2 or contour.shape[1] != 2 or len(contour) < 8:
        raise ValueError(f"contour must be an (n >= 8, 2) array of (x, y) vertices, got shape {contour.shape}")
    if not np.all(np.isfinite(contour)):
        raise ValueError("contour contains NaN or infinite values")
    if np.allclose(contour[0], contour[-1]):
        contour = contour[:-1]
    if _signed_area(contour) < 0:
        contour = contour[::-1]
    area, centroid = polygon_area_centroid(contour)
    d2d = 2.0 * math.sqrt(area / math.pi)
    if d2d < params.min_d2d_px:
        raise ValueError(
            f"the grain is too small: D_2D = {d2d:.1f} px < min_d2d_px = {params.min_d2d_px} "
            "px; use a higher resolution (the 0.5 px corner threshold needs ~100s of px)"
        )
    if mask is None:
        mask_, lo = _polygon_mask(contour)
        contour_m = contour - lo  # work in the frame of the rasterised mask
    else:
        mask_, lo, contour_m = np.asarray(mask, dtype=bool), np.zeros(2), contour
    centroid = centroid - lo

    # contour resampled uniformly in arc length
    L0 = float(np.sum(np.hypot(*np.diff(np.vstack([contour_m, contour_m[:1]]), axis=0).T)))
    n = int(min(params.lowess_max_points, max(64, round(L0 / params.lowess_spacing_px))))
    pts, perimeter = _resample_closed(contour_m, n)
    spacing = perimeter / n
    rel = pts - centroid
    ys = np.hypot(rel[:, 0], rel[:, 1])
    if np.any(ys == 0):
        raise ValueError("the centroid lies on the grain outline; the radial description is undefined")
    yf = _periodic_lowess(ys, spacing, params.lowess_window_d2d * d2d, params.lowess_it, params.lowess_delta_px)
    fitted = centroid + rel * (yf / ys)[:, None]
    rough_px = float(np.sqrt(np.mean((ys - yf) ** 2)))
    roughness = rough_px / (0.5 * d2d) if params.roughness_norm == "r2d" else rough_px

    # sphericity: minimum enclosing circle of the same outline
    circ = min_enclosing_circle(contour_m)
    sphericity = float(area / (math.pi * circ.r**2))

    # roundness
    ins = max_inscribed_circle(contour_m, mask_)
    if params.corner_window_d2d is None:
        surf = fitted
    else:
        yc = _periodic_lowess(ys, spacing, params.corner_window_d2d * d2d, params.corner_it, params.lowess_delta_px)
        surf = centroid + rel * (yc / ys)[:, None]
    if _signed_area(surf) <= 0:
        raise ValueError(
            "the smoothed surface is degenerate (self-intersecting); is the grain outline "
            "strongly re-entrant? try a smaller lowess_window_d2d / corner_window_d2d"
        )
    keys = _keypoints(surf, centroid, params.corner_tol_px)
    convex, turn = _convexity(surf, keys)
    corners = _corner_circles(surf, keys, convex, turn, params.corner_factor, params.min_corner_points)
    if corners:
        raw = float(np.mean([c.r for c in corners]) / ins.r)
        roundness, status = min(raw, 1.0), "ok"
    else:
        raw, roundness, status = 0.0, 0.0, "no_corner_circle"
    sh = lambda c: Circle(c.x + lo[0], c.y + lo[1], c.r)  # noqa: E731  back to the caller's frame
    return Morphology(
        sphericity=sphericity,
        roundness=roundness,
        roughness=float(roughness),
        d2d_px=d2d,
        area_px=area,
        perimeter_px=perimeter,
        centroid=(float(centroid[0] + lo[0]), float(centroid[1] + lo[1])),
        circumscribed=sh(circ),
        inscribed=sh(ins),
        corners=[sh(c) for c in corners],
        roundness_status=status,
        roundness_raw=raw,
        roughness_px=rough_px,
        contour=pts + lo,
        fitted=fitted + lo,
        corner_surface=surf + lo,
        keypoints=keys,
        convex=convex,
        mask=mask_,
        mask_origin=(float(lo[0]), float(lo[1])),
        pixel_size_um=None if pixel_size_um is None else float(pixel_size_um),
        px_per_dsp=px_per_dsp,
        name=name,
        params=params,
    )


def measure_mask(
    mask: np.ndarray,
    *,
    pixel_size_um: float | None = None,
    select: Literal["single", "largest"] | int = "single",
    params: MorphologyParams | None = None,
    name: str | None = None,
    px_per_dsp: float | None = None,
) -> Morphology:
    """Sphericity, roundness and roughness of the grain in a binary mask.

    One hole-filled grain is taken (:func:`grain_mask`), its outer contour traced
    (:func:`outer_contour`) and measured (:func:`measure_contour`).

    Parameters
    ----------
    mask
        (rows, columns) boolean (or 0/1) mask, True on the grain.
    pixel_size_um
        Pixel size in um (optional, only reported: D_2D in um).
    select
        Which grain when several are present (see :func:`grain_mask`).
    params
        Pipeline settings (defaults: the paper's).
    name
        Label stored in the result.
    px_per_dsp
        Pixels per subparticle diameter (BPM grains), stored in the result.

    Returns
    -------
    Morphology
    """
    params = params or MorphologyParams()
    if not isinstance(params, MorphologyParams):
        raise ValueError(f"params must be a MorphologyParams, got {type(params).__name__}")
    g = grain_mask(mask, select=select, min_area_px=params.min_area_px)
    return measure_contour(
        outer_contour(g), mask=g, pixel_size_um=pixel_size_um, params=params, name=name, px_per_dsp=px_per_dsp
    )


def measure_image(
    image: str | Path | np.ndarray,
    *,
    pixel_size_um: float | None = None,
    threshold: float | None = None,
    foreground: Literal["auto", "dark", "bright"] = "auto",
    select: Literal["single", "largest"] | int = "single",
    params: MorphologyParams | None = None,
) -> Morphology:
    """Morphology of a physical grain from its (microscope) image.

    Parameters
    ----------
    image
        Image file (PNG/TIFF/JPG) or (rows, columns) grayscale/boolean array.
    pixel_size_um
        Pixel size in um (optional).
    threshold, foreground
        Segmentation (see :func:`binarize`).
    select
        Which grain when several are present (see :func:`grain_mask`).
    params
        Pipeline settings.

    Returns
    -------
    Morphology
    """
    name = None
    if isinstance(image, (str, Path)):
        name = str(image)
        image = load_image(image)
    mask = binarize(np.asarray(image), threshold=threshold, foreground=foreground)
    return measure_mask(mask, pixel_size_um=pixel_size_um, select=select, params=params, name=name)
