"""Grain morphology from 2D projections: sphericity, roundness and roughness (Section 4 of the paper).

Martin & Cooper (2025) characterise every grain by three descriptors of a 2D projection, following the
automated method of Zheng & Hryciw (Geotechnique 65:494, 2015):

* roughness ``chi_RH`` (eqn 5): RMS of the radial distance of the grain surface from the centroid minus
  that of a LOWESS-fitted surface, here divided by ``D_2D / 2``;
* sphericity ``chi_S`` (eqn 6): ``(D_2D / D_2D,c)**2``, equivalent-circle diameter over the diameter of
  the minimum circumscribing circle;
* roundness ``chi_RD`` (eqns 7-8, Wadell): mean radius of the circles fitted to the corners of the fitted
  surface over the radius of the maximum inscribed circle, clipped to 1.

Inputs are a binary mask (:func:`measure_mask`), a grayscale/binary image file or array of a physical
grain (:func:`measure_image`), or a bonded-particle-model (BPM) grain given by its sphere centres, which
is projected onto the plane of maximum cross-sectional area and rasterised (:func:`measure_grain`).
:func:`measure_library` runs every grain of a library and returns per-grain values with mean and std
(like Tables 3-5); :func:`plot_morphology` draws a figure like Fig. 10.

All lengths inside a :class:`Morphology` are in pixels; image coordinates are ``(x, y) = (column, row)``
with the pixel ``(i, j)`` centred at ``x = j, y = i``.  Every choice the paper leaves open is a field of
:class:`MorphologyParams` (defaults are module constants, documented in ``docs/morphology.md``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

__all__ = [
    "PX_PER_GRAIN",
    "LOWESS_WINDOW_D2D",
    "LOWESS_IT",
    "LOWESS_SPACING_PX",
    "LOWESS_MAX_POINTS",
    "LOWESS_DELTA_PX",
    "ROUGHNESS_NORM",
    "CORNER_WINDOW_D2D",
    "WADELL_CORNER_WINDOW_D2D",
    "WADELL_CORNER_IT",
    "PRESETS",
    "CORNER_TOL_PX",
    "CORNER_FACTOR",
    "MIN_CORNER_POINTS",
    "CORNER_FIT_POINTS",
    "CORNER_LOOKAHEAD",
    "MIN_AREA_PX",
    "MIN_D2D_PX",
    "MorphologyParams",
    "Circle",
    "Morphology",
    "GrainProjection",
    "LibraryMorphology",
    "BPMGrain",
    "library_grains",
    "load_library",
    "load_image",
    "binarize",
    "grain_mask",
    "outer_contour",
    "polygon_area_centroid",
    "min_enclosing_circle",
    "max_inscribed_circle",
    "fit_circle",
    "principal_axes",
    "max_area_axes",
    "rasterize_discs",
    "project_grain",
    "measure_contour",
    "measure_mask",
    "measure_image",
    "measure_grain",
    "measure_library",
    "plot_morphology",
]

# ------------------------------------------------------------------------------------------------
# Choices the paper leaves open (documented in docs/morphology.md)
# ------------------------------------------------------------------------------------------------

#: Default rasterisation of BPM projections: pixels per equivalent-circle diameter D_2D (the paper:
#: "an average resolution of 900 pixels per grain diameter").
PX_PER_GRAIN: float = 900.0
#: LOWESS averaging distance as a fraction of D_2D (the paper: D_2D/2).  It is the arc length covered
#: by the ``frac * n`` nearest contour points used in each local fit: ``frac = 0.5 D_2D / perimeter``.
LOWESS_WINDOW_D2D: float = 0.5
#: Robustifying iterations of statsmodels ``lowess`` for the fitted surface.  0 = plain local-linear
#: fit (our choice).  statsmodels' default, 3, down-weights the corners of straight-sided grains as
#: outliers, so the fitted surface then depends on the pixel staircase: chi_RH of a rounded rectangle
#: varied by 10 % and chi_RD by 0.06 over four rotations with it=3, by 5 % and 0.015 with it=0
#: (docs/morphology.md).
LOWESS_IT: int = 0
#: The contour is resampled uniformly in arc length at this spacing (px) before smoothing ...
LOWESS_SPACING_PX: float = 1.0
#: ... but to at most this many points (the spacing grows beyond ~3000 px of perimeter).
LOWESS_MAX_POINTS: int = 3000
#: statsmodels ``lowess`` ``delta`` in px of arc length (local fits are skipped and interpolated
#: within this distance; 0 = fit at every point).
LOWESS_DELTA_PX: float = 0.0
#: Normaliser of the RMS radial residual: ``"r2d"`` divides by D_2D/2 (matches the magnitudes of
#: Tables 3-5), ``"px"`` leaves it in pixels (then chi_RH depends on the resolution).
ROUGHNESS_NORM_CHOICES = ("r2d", "px")
ROUGHNESS_NORM: str = "r2d"
#: Surface the corners are detected on: None = the fitted surface above (the paper: one surface for
#: roughness and roundness; at D_2D/2 it blunts sharp corners, see docs) or a lighter LOWESS of its
#: own with this window (fraction of D_2D) and ``CORNER_IT`` iterations (the "wadell" preset).
CORNER_WINDOW_D2D: float | None = None
#: Window and iterations of the corner surface of the "wadell" preset.
WADELL_CORNER_WINDOW_D2D: float = 0.1
WADELL_CORNER_IT: int = 0
#: Corner detection: the fitted surface is split recursively at the point of maximum distance from
#: the chord until no point is further than this from its chord (the paper: 0.5 px).
CORNER_TOL_PX: float = 0.5
#: A corner circle of radius r is rejected if any fitted-surface point is closer than
#: ``CORNER_FACTOR * r`` to its centre (the paper: "error tolerance of 2 %").
CORNER_FACTOR: float = 0.98
#: A corner circle is fitted to a run of at least this many consecutive convex key points.
MIN_CORNER_POINTS: int = 3
#: Corner growth goes on past this many consecutive failing spans before it stops (see fit_run).
CORNER_LOOKAHEAD: int = 3
#: A corner circle is fitted to at most this many surface points of its span (evenly thinned).
CORNER_FIT_POINTS: int = 48
#: Connected foreground components smaller than this (px) are treated as specks and ignored.
MIN_AREA_PX: int = 25
#: A grain whose D_2D is below this (px) is refused: the 0.5 px corner threshold and the pixel
#: staircase dominate the descriptors there.
MIN_D2D_PX: float = 40.0


@dataclass(frozen=True)
class MorphologyParams:
    """Settings of the morphology pipeline; defaults are the module constants (the paper's method).

    Parameters
    ----------
    lowess_window_d2d
        LOWESS averaging distance (arc length) of the fitted surface, as a fraction of D_2D.
    lowess_it
        Robustifying iterations of ``statsmodels`` ``lowess`` for the fitted surface.
    lowess_spacing_px, lowess_max_points
        Uniform arc-length resampling of the contour before smoothing (spacing px, max points).
    lowess_delta_px
        ``lowess`` ``delta`` (px of arc length).
    roughness_norm
        ``"r2d"`` (RMS / (D_2D/2)) or ``"px"`` (RMS in px).
    corner_window_d2d, corner_it
        None: corners are detected on the fitted surface (the paper).  A number: on a separate LOWESS
        surface with this window (fraction of D_2D) and ``corner_it`` robustifying iterations.
    corner_tol_px
        Key-point (corner detection) threshold in px.
    corner_factor
        Corner-circle containment factor (0.98 = 2 % tolerance).
    min_corner_points
        Minimum number of consecutive convex key points a corner circle is fitted to.
    min_area_px
        Foreground components smaller than this are ignored as specks.
    min_d2d_px
        Smallest accepted equivalent-circle diameter (px).
    """

    lowess_window_d2d: float = LOWESS_WINDOW_D2D
    lowess_it: int = LOWESS_IT
    lowess_spacing_px: float = LOWESS_SPACING_PX
    lowess_max_points: int = LOWESS_MAX_POINTS
    lowess_delta_px: float = LOWESS_DELTA_PX
    roughness_norm: str = ROUGHNESS_NORM
    corner_window_d2d: float | None = CORNER_WINDOW_D2D
    corner_it: int = WADELL_CORNER_IT
    corner_tol_px: float = CORNER_TOL_PX
    corner_factor: float = CORNER_FACTOR
    min_corner_points: int = MIN_CORNER_POINTS
    min_area_px: int = MIN_AREA_PX
    min_d2d_px: float = MIN_D2D_PX

    def __post_init__(self) -> None:
        for name in ("lowess_window_d2d", "corner_window_d2d"):
            v = getattr(self, name)
            if v is None and name == "corner_window_d2d":
                continue
            if not (isinstance(v, (int, float)) and 0.0 < v <= 2.0):
                raise ValueError(f"{name} must be in (0, 2], got {v!r}")
        for name in ("lowess_it", "corner_it"):
            v = getattr(self, name)
            if not (isinstance(v, (int, np.integer)) and v >= 0):
                raise ValueError(f"{name} must be a non-negative integer, got {v!r}")
        if not (self.lowess_spacing_px > 0.0):
            raise ValueError(f"lowess_spacing_px must be > 0, got {self.lowess_spacing_px}")
        if self.lowess_max_points < 64:
            raise ValueError(f"lowess_max_points must be >= 64, got {self.lowess_max_points}")
        if not (self.lowess_delta_px >= 0.0):
            raise ValueError(f"lowess_delta_px must be >= 0, got {self.lowess_delta_px}")
        if self.roughness_norm not in ROUGHNESS_NORM_CHOICES:
            raise ValueError(f"roughness_norm must be one of {ROUGHNESS_NORM_CHOICES}, got {self.roughness_norm!r}")
        if not (self.corner_tol_px > 0.0):
            raise ValueError(f"corner_tol_px must be > 0, got {self.corner_tol_px}")
        if not (0.0 < self.corner_factor <= 1.0):
            raise ValueError(f"corner_factor must be in (0, 1], got {self.corner_factor}")
        if self.min_corner_points < 3:
            raise ValueError(f"min_corner_points must be >= 3, got {self.min_corner_points}")
        if self.min_area_px < 1:
            raise ValueError(f"min_area_px must be >= 1, got {self.min_area_px}")
        if not (self.min_d2d_px > 0.0):
            raise ValueError(f"min_d2d_px must be > 0, got {self.min_d2d_px}")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> MorphologyParams:
        """Named settings: ``"paper"`` (the defaults: one LOWESS surface at D_2D/2 for roughness and
        roundness, as in the paper) or ``"wadell"`` (the same roughness, but corners detected on a
        light LOWESS surface, window 0.1 D_2D, no robustifying iterations: close to the geometric
        Wadell roundness of analytic shapes, and it resolves individual subparticles as corners)."""
        if name == "paper":
            base: dict[str, Any] = {}
        elif name == "wadell":
            base = {"corner_window_d2d": WADELL_CORNER_WINDOW_D2D, "corner_it": WADELL_CORNER_IT}
        else:
            raise ValueError(f"unknown preset {name!r}; choose 'paper' or 'wadell'")
        base.update(overrides)
        return cls(**base)


PRESETS: tuple[str, ...] = ("paper", "wadell")


@dataclass(frozen=True)
class Circle:
    """A circle in image coordinates (px): centre ``(x, y)`` and radius ``r``."""

    x: float
    y: float
    r: float

    def to_dict(self) -> dict[str, float]:
        return {"x": float(self.x), "y": float(self.y), "r": float(self.r)}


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


# ------------------------------------------------------------------------------------------------
# Images and masks
# ------------------------------------------------------------------------------------------------


def load_image(path: str | Path) -> np.ndarray:
    """Read a grain image file as a 2D grayscale array.

    PNG/JPG/BMP are read with OpenCV, TIFF with tifffile.  Colour images are converted to gray
    (an alpha channel is dropped).

    Parameters
    ----------
    path
        Image file.

    Returns
    -------
    numpy.ndarray
        (rows, columns) array of the file's dtype (bool/uint8/uint16/float).
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"image file not found: {path}")
    suffix = path.suffix.lower()
    if suffix in (".tif", ".tiff"):
        import tifffile

        img = np.asarray(tifffile.imread(str(path)))
        if img.ndim == 3 and img.shape[-1] in (3, 4):
            img = img[..., :3].astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    else:
        import cv2

        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"could not read {path} as an image (PNG/JPG/BMP via OpenCV, TIFF)")
        if img.ndim == 3:
            if img.shape[-1] == 4:
                img = img[..., :3]
            img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
    img = np.squeeze(img)
    if img.ndim != 2:
        raise ValueError(
            f"{path}: expected one 2D (grayscale or colour) image, got shape {img.shape}; "
            "pass a single image, not a stack"
        )
    return img


def binarize(
    image: np.ndarray, *, threshold: float | None = None, foreground: Literal["auto", "dark", "bright"] = "auto"
) -> np.ndarray:
    """Segment a grayscale image into grain (True) and background (False).

    Parameters
    ----------
    image
        (rows, columns) grayscale or boolean array.
    threshold
        Gray level separating the phases; None = Otsu's threshold (midway for a two-level image).
    foreground
        ``"dark"`` (bright-field microscope: dark grain on a bright background), ``"bright"``, or
        ``"auto"``: the phase that covers less of the image border is the grain.

    Returns
    -------
    numpy.ndarray
        Boolean mask, same shape.
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"expected a 2D image, got shape {img.shape}")
    if img.size == 0:
        raise ValueError("image is empty (zero pixels)")
    if foreground not in ("auto", "dark", "bright"):
        raise ValueError(f"foreground must be 'auto', 'dark' or 'bright', got {foreground!r}")
    x = img.astype(np.float64)
    if not np.all(np.isfinite(x)):
        raise ValueError("image contains NaN or infinite values")
    lo, hi = float(x.min()), float(x.max())
    if lo == hi:
        raise ValueError(
            f"image is uniform (every pixel = {lo:g}): there is no grain to segment; "
            "an all-foreground or empty image cannot be measured"
        )
    if threshold is None:
        levels = np.unique(x)
        if levels.size == 2:
            threshold = 0.5 * (levels[0] + levels[1])
        else:
            from skimage.filters import threshold_otsu

            threshold = float(threshold_otsu(x))
    elif not (lo <= threshold < hi):
        raise ValueError(f"threshold {threshold} is outside the image's gray range [{lo:g}, {hi:g})")
    bright = x > threshold
    if foreground == "bright":
        return bright
    if foreground == "dark":
        return ~bright
    border = np.concatenate([bright[0], bright[-1], bright[1:-1, 0], bright[1:-1, -1]])
    frac_bright = border.mean()
    if frac_bright == 0.5:  # tie: the smaller phase is the grain
        return bright if bright.mean() <= 0.5 else ~bright
    return bright if frac_bright < 0.5 else ~bright


def grain_mask(
    mask: np.ndarray, *, select: Literal["single", "largest"] | int = "single", min_area_px: int = MIN_AREA_PX
) -> np.ndarray:
    """The filled mask of one grain.

    Foreground components (8-connected) smaller than ``min_area_px`` are ignored as specks; holes in
    the chosen grain are filled.  The grain must not touch the image border.

    Parameters
    ----------
    mask
        (rows, columns) boolean foreground mask.
    select
        ``"single"``: exactly one grain must be present (else ``ValueError``); ``"largest"``: the
        largest grain; an int ``k``: the k-th largest (0 = largest).
    min_area_px
        Speck size (px).

    Returns
    -------
    numpy.ndarray
        Boolean mask of the chosen, hole-filled grain.
    """
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"expected a 2D mask, got shape {m.shape}")
    if m.size == 0:
        raise ValueError("mask is empty (zero pixels)")
    m = m.astype(bool)
    if m.all():
        raise ValueError(
            "every pixel is foreground: no grain outline in the image (wrong polarity "
            "or threshold? try foreground='dark'/'bright' or a threshold)"
        )
    labels, n = ndimage.label(m, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        raise ValueError("no grain found: the mask has no foreground pixels (empty image)")
    areas = np.bincount(labels.ravel())[1:]
    keep = np.flatnonzero(areas >= min_area_px)
    if keep.size == 0:
        raise ValueError(f"no grain found: all {n} foreground components are smaller than min_area_px={min_area_px} px")
    order = keep[np.argsort(-areas[keep], kind="stable")]
    if select == "single":
        if order.size > 1:
            raise ValueError(
                f"found {order.size} disconnected grains (areas {areas[order][:6].tolist()} px); "
                "pass select='largest' or a rank (0 = largest), or crop the image to one grain"
            )
        lab = order[0] + 1
    elif select == "largest":
        lab = order[0] + 1
    elif isinstance(select, (int, np.integer)) and not isinstance(select, bool):
        if not (0 <= select < order.size):
            raise ValueError(f"select={select} but only {order.size} grains were found")
        lab = order[int(select)] + 1
    else:
        raise ValueError(f"select must be 'single', 'largest' or a non-negative int, got {select!r}")
    g = ndimage.binary_fill_holes(labels == lab)
    if g[0].any() or g[-1].any() or g[:, 0].any() or g[:, -1].any():
        raise ValueError(
            "the grain touches the image border, so its outline is cut off; use an image "
            "with background all around the grain (or check the foreground polarity)"
        )
    return g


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


# ------------------------------------------------------------------------------------------------
# Geometry
# ------------------------------------------------------------------------------------------------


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


# ------------------------------------------------------------------------------------------------
# Fitted surface and roughness
# ------------------------------------------------------------------------------------------------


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


# ------------------------------------------------------------------------------------------------
# Corners and roundness
# ------------------------------------------------------------------------------------------------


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
        if len(pts) > CORNER_FIT_POINTS:  # evenly thinned: the fit is unchanged, 5-10x cheaper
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


# ------------------------------------------------------------------------------------------------
# The pipeline
# ------------------------------------------------------------------------------------------------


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


# ------------------------------------------------------------------------------------------------
# BPM grains: projection onto the plane of maximum cross-sectional area
# ------------------------------------------------------------------------------------------------


class HasOffsets(Protocol):
    """Anything with sphere centres ``offsets`` (n, 3) in subparticle diameters (a BPM grain)."""

    offsets: Any


def _as_offsets(offsets: Any) -> np.ndarray:
    o = np.asarray(getattr(offsets, "offsets", offsets), dtype=np.float64)
    if o.ndim != 2 or o.shape[1] != 3 or len(o) == 0:
        raise ValueError(f"offsets must be an (n, 3) array of sphere centres, got shape {o.shape}")
    if not np.all(np.isfinite(o)):
        raise ValueError("offsets contain NaN or infinite values")
    return o


def principal_axes(offsets: np.ndarray) -> np.ndarray:
    """Principal axes of the sphere centres, by decreasing variance.

    Parameters
    ----------
    offsets
        (n, 3) sphere centres.

    Returns
    -------
    numpy.ndarray
        (3, 3) orthonormal rows ``e1, e2, e3`` (right-handed); projecting onto ``e1, e2`` looks along
        the axis of least extent, which approximates the maximum cross-sectional area.
    """
    o = _as_offsets(offsets)
    c = o - o.mean(axis=0)
    w, v = np.linalg.eigh(c.T @ c)
    ax = v[:, ::-1].T.copy()
    for i in range(3):  # deterministic signs: largest component positive
        if ax[i, np.argmax(np.abs(ax[i]))] < 0:
            ax[i] = -ax[i]
    ax[2] = np.cross(ax[0], ax[1])
    return ax


def _frame_from_normal(nrm: np.ndarray, ref: np.ndarray) -> np.ndarray:
    nrm = nrm / np.linalg.norm(nrm)
    e1 = ref - np.dot(ref, nrm) * nrm
    if np.linalg.norm(e1) < 1e-8:
        e1 = np.eye(3)[int(np.argmin(np.abs(nrm)))]
        e1 = e1 - np.dot(e1, nrm) * nrm
    e1 /= np.linalg.norm(e1)
    return np.vstack([e1, np.cross(nrm, e1), nrm])


def _projected_area(o: np.ndarray, axes: np.ndarray, radius: float, px: float) -> float:
    """Area (sphere-diameter units^2) of the union of discs projected along axes[2], by rasterisation."""
    return float(rasterize_discs(o @ axes[:2].T, radius=radius, px_per_unit=px, pad_px=1).sum()) / px**2


def max_area_axes(
    offsets: np.ndarray, *, n_directions: int = 200, px_per_dsp: float = 6.0, radius: float = 0.5
) -> np.ndarray:
    """Projection frame that maximises the projected area of the union of spheres.

    Candidates: the least principal axis plus ``n_directions`` Fibonacci directions on a hemisphere,
    then a second scan of as many directions in a cone (half-angle ~ the first scan's spacing) about the
    best one; areas by rasterisation at ``px_per_dsp``.

    Parameters
    ----------
    offsets
        (n, 3) sphere centres (subparticle diameters).
    n_directions
        Directions per scan.
    px_per_dsp
        Resolution of the area evaluation (px per subparticle diameter).
    radius
        Sphere radius (0.5 for unit-diameter spheres).

    Returns
    -------
    numpy.ndarray
        (3, 3) rows ``e1, e2, normal``; ``e1`` is the first principal axis projected into the plane.
    """
    o = _as_offsets(offsets)
    o = o - o.mean(axis=0)
    pa = principal_axes(o)
    k = np.arange(n_directions) + 0.5
    z = k / n_directions  # hemisphere z in (0, 1]
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    rho = np.sqrt(1 - z * z)
    dirs = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])
    cands = np.vstack([pa[2], dirs])
    areas = [_projected_area(o, _frame_from_normal(d, pa[0]), radius, px_per_dsp) for d in cands]
    best = cands[int(np.argmax(areas))]
    # second scan in a cone about the best direction
    cone = math.sqrt(4.0 / n_directions)  # ~ spacing of the first scan (rad)
    f = _frame_from_normal(best, pa[0])
    zc = 1 - (k / n_directions) * (1 - math.cos(cone))
    rc = np.sqrt(1 - zc * zc)
    loc = np.column_stack([rc * np.cos(phi), rc * np.sin(phi), zc]) @ f
    cands2 = np.vstack([best, loc])
    areas2 = [_projected_area(o, _frame_from_normal(d, pa[0]), radius, px_per_dsp) for d in cands2]
    return _frame_from_normal(cands2[int(np.argmax(areas2))], pa[0])


def rasterize_discs(centres: np.ndarray, *, radius: float = 0.5, px_per_unit: float, pad_px: int = 4) -> np.ndarray:
    """Rasterise the union of equal discs: a pixel is set when its centre lies in a disc.

    Parameters
    ----------
    centres
        (n, 2) disc centres (units of the sphere diameter, or any length unit).
    radius
        Disc radius (same unit).
    px_per_unit
        Pixels per unit length.
    pad_px
        Background margin around the discs (px).

    Returns
    -------
    numpy.ndarray
        Boolean image; column ``j`` is ``x = x_min + (j - pad) / px_per_unit`` and row ``i`` likewise
        for ``y`` (x_min, y_min: the lower bounds of the discs).
    """
    c = np.asarray(centres, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2 or len(c) == 0:
        raise ValueError(f"centres must be (n, 2), got shape {c.shape}")
    if not (px_per_unit > 0 and radius > 0):
        raise ValueError("px_per_unit and radius must be > 0")
    rp = radius * px_per_unit
    lo = c.min(axis=0) - radius
    cp = (c - lo) * px_per_unit + pad_px  # disc centres in px
    w, h = np.ceil(cp.max(axis=0) + rp).astype(int) + pad_px + 1
    img = np.zeros((h, w), dtype=bool)
    r2 = rp * rp
    for cx, cy in cp:
        j0, j1 = int(math.ceil(cx - rp)), int(math.floor(cx + rp))
        i0, i1 = int(math.ceil(cy - rp)), int(math.floor(cy + rp))
        xs = np.arange(j0, j1 + 1) - cx
        ys = np.arange(i0, i1 + 1) - cy
        img[i0 : i1 + 1, j0 : j1 + 1] |= (ys[:, None] ** 2 + xs[None, :] ** 2) <= r2
    return img


@dataclass
class GrainProjection:
    """A rasterised 2D projection of a BPM grain.

    Attributes
    ----------
    mask
        Boolean image of the projection (union of subparticle discs).
    px_per_dsp
        Pixels per subparticle diameter.
    axes
        (3, 3) rows ``e1, e2, normal`` of the projection frame (body frame of ``offsets``).
    d2d_dsp
        Equivalent-circle diameter of the projection in subparticle diameters (from the mask).
    """

    mask: np.ndarray
    px_per_dsp: float
    axes: np.ndarray
    d2d_dsp: float


def project_grain(
    offsets: Any,
    *,
    px_per_grain: float | None = PX_PER_GRAIN,
    px_per_dsp: float | None = None,
    orientation: Literal["pca", "max_area"] | np.ndarray = "pca",
    sphere_diameter: float = 1.0,
) -> GrainProjection:
    """Project a BPM grain onto its plane of maximum cross-sectional area and rasterise it.

    Parameters
    ----------
    offsets
        (n, 3) sphere centres (or an object with ``.offsets``), in units of the subparticle diameter
        (or of ``sphere_diameter``).
    px_per_grain
        Resolution in px per grain diameter, where the grain diameter is the D_2D of the projection
        (measured on a coarse raster first).  Ignored when ``px_per_dsp`` is given.
    px_per_dsp
        Resolution in px per subparticle diameter.
    orientation
        ``"pca"``: look along the least principal axis of the sphere centres (the plane of the two
        largest); ``"max_area"``: scan directions for the largest projected area
        (:func:`max_area_axes`); or an explicit (3, 3) frame (rows e1, e2, normal).
    sphere_diameter
        Subparticle diameter in the units of ``offsets``.

    Returns
    -------
    GrainProjection
    """
    o = _as_offsets(offsets)
    if not (sphere_diameter > 0):
        raise ValueError(f"sphere_diameter must be > 0, got {sphere_diameter}")
    o = (o - o.mean(axis=0)) / sphere_diameter
    if isinstance(orientation, str):
        if orientation == "pca":
            axes = principal_axes(o)
        elif orientation == "max_area":
            axes = max_area_axes(o)
        else:
            raise ValueError(f"orientation must be 'pca', 'max_area' or a (3, 3) frame, got {orientation!r}")
    else:
        axes = np.asarray(orientation, dtype=np.float64)
        if axes.shape != (3, 3) or not np.allclose(axes @ axes.T, np.eye(3), atol=1e-6):
            raise ValueError("orientation must be an orthonormal (3, 3) frame (rows e1, e2, normal)")
    xy = o @ axes[:2].T
    coarse = 8.0
    d2d = 2.0 * math.sqrt(_projected_area(o, axes, 0.5, coarse) / math.pi)
    if px_per_dsp is None:
        if px_per_grain is None or not (px_per_grain > 0):
            raise ValueError("give a positive px_per_grain or px_per_dsp")
        px_per_dsp = px_per_grain / d2d
    elif not (px_per_dsp > 0):
        raise ValueError(f"px_per_dsp must be > 0, got {px_per_dsp}")
    mask = rasterize_discs(xy, radius=0.5, px_per_unit=px_per_dsp, pad_px=4)
    d2d = 2.0 * math.sqrt(mask.sum() / math.pi) / px_per_dsp
    return GrainProjection(mask=mask, px_per_dsp=float(px_per_dsp), axes=axes, d2d_dsp=d2d)


def measure_grain(
    grain: Any,
    *,
    px_per_grain: float | None = PX_PER_GRAIN,
    px_per_dsp: float | None = None,
    orientation: Literal["pca", "max_area"] | np.ndarray = "pca",
    sphere_diameter: float | None = None,
    params: MorphologyParams | None = None,
    name: str | None = None,
) -> Morphology:
    """Morphology of a BPM grain from its projection onto the plane of maximum cross-section.

    Parameters
    ----------
    grain
        (n, 3) sphere centres, or an object with ``.offsets`` (and optionally ``.d_sp_abs``, the
        subparticle diameter in the units of the offsets, and ``.name``).
    px_per_grain, px_per_dsp, orientation
        See :func:`project_grain`.
    sphere_diameter
        Subparticle diameter in the units of the centres; None: ``grain.d_sp_abs`` if present, else 1
        (centres already in subparticle diameters).
    params
        Pipeline settings.
    name
        Label (default: ``grain.name`` when present).

    Returns
    -------
    Morphology
        With ``px_per_dsp`` set.
    """
    if sphere_diameter is None:
        sphere_diameter = float(getattr(grain, "d_sp_abs", 1.0))
    proj = project_grain(
        grain,
        px_per_grain=px_per_grain,
        px_per_dsp=px_per_dsp,
        orientation=orientation,
        sphere_diameter=sphere_diameter,
    )
    if name is None:
        name = getattr(grain, "name", None)
    return measure_mask(proj.mask, params=params, name=name, px_per_dsp=proj.px_per_dsp)


@dataclass(frozen=True)
class BPMGrain:
    """A BPM grain as this module needs it: sphere centres and the subparticle diameter.

    Attributes
    ----------
    offsets
        (n, 3) body-frame sphere centres (any length unit).
    d_sp_abs
        Subparticle diameter in the same unit.
    name
        Label.
    """

    offsets: np.ndarray
    d_sp_abs: float
    name: str


def library_grains(library: Any) -> list[BPMGrain]:
    """Adapter from any grain library to :class:`BPMGrain` records.

    Accepts an object with a ``.grains`` sequence, or a sequence itself, whose items expose
    ``.offsets`` ((n, 3) sphere centres) and ``.d_sp_abs`` (subparticle diameter, same unit), e.g.
    ``jamjax.grains.GrainLibrary``.  Names come from ``.name`` (else ``.names[i]`` of the library, else
    ``grain_<i>``).

    Parameters
    ----------
    library
        The library.

    Returns
    -------
    list of BPMGrain
    """
    items = getattr(library, "grains", library)
    if isinstance(items, (str, bytes, Path)) or not hasattr(items, "__len__") or not hasattr(items, "__getitem__"):
        raise ValueError(
            f"a library must be a sequence of grains or have a .grains sequence, got {type(library).__name__}"
        )
    if len(items) == 0:
        raise ValueError("the library has no grains")
    names = getattr(library, "names", None)
    out = []
    for i in range(len(items)):
        g = items[i]
        if not hasattr(g, "offsets") or not hasattr(g, "d_sp_abs"):
            raise ValueError(
                f"grain {i} ({type(g).__name__}) has no .offsets and .d_sp_abs; a library grain "
                "must expose body-frame sphere centres and the subparticle diameter"
            )
        d = float(g.d_sp_abs)
        if not (np.isfinite(d) and d > 0):
            raise ValueError(f"grain {i}: d_sp_abs must be a positive number, got {g.d_sp_abs!r}")
        name = getattr(g, "name", None)
        if name is None and names is not None and len(names) == len(items):
            name = names[i]
        out.append(BPMGrain(offsets=_as_offsets(g.offsets), d_sp_abs=d, name=str(name or f"grain_{i}")))
    return out


def load_library(path: str | Path) -> list[BPMGrain]:
    """Read a grain library file with ``jamjax.grains.GrainLibrary.load`` and adapt it
    (:func:`library_grains`).

    Parameters
    ----------
    path
        Library file (e.g. ``lib.npz``).

    Returns
    -------
    list of BPMGrain
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"library file not found: {path}")
    try:
        from jamjax.grains import GrainLibrary
    except ImportError as exc:
        raise ValueError(
            f"reading a grain library needs jamjax.grains.GrainLibrary, which is not available in this install ({exc})"
        ) from exc
    return library_grains(GrainLibrary.load(str(path)))


@dataclass
class LibraryMorphology:
    """Morphology of every grain of a library.

    Attributes
    ----------
    grains
        Per-grain results.
    """

    grains: list[Morphology]

    def summary(self) -> dict[str, Any]:
        """``n_grains``, ``mean`` and ``std`` (population, ddof=0) of each descriptor over the grains,
        and the resolution (``px_per_dsp`` mean/min/max) they were measured at."""
        keys = ("sphericity", "roundness", "roughness", "d2d_px")
        vals = {k: np.array([float(getattr(g, k)) for g in self.grains]) for k in keys}
        out: dict[str, Any] = {
            "n_grains": len(self.grains),
            "mean": {k: float(v.mean()) for k, v in vals.items()},
            "std": {k: float(v.std()) for k, v in vals.items()},
            "n_no_corner_circle": int(sum(g.roundness_status != "ok" for g in self.grains)),
        }
        px = [g.px_per_dsp for g in self.grains if g.px_per_dsp is not None]
        out["px_per_dsp"] = (
            {"mean": float(np.mean(px)), "min": float(np.min(px)), "max": float(np.max(px))} if px else None
        )
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: the summary keys at the top level, per-grain scalars under ``grains``."""
        return {
            **self.summary(),
            "params": asdict(self.grains[0].params) if self.grains else None,
            "grains": [g.to_dict(geometry=False) for g in self.grains],
        }


def measure_library(
    library: Any,
    *,
    px_per_grain: float | None = PX_PER_GRAIN,
    px_per_dsp: float | None = None,
    orientation: Literal["pca", "max_area"] = "pca",
    params: MorphologyParams | None = None,
    progress: bool = False,
) -> LibraryMorphology:
    """Morphology of every grain in a library (like Tables 3-5).

    Parameters
    ----------
    library
        Anything :func:`library_grains` accepts (grains with ``.offsets`` and ``.d_sp_abs``), or a
        sequence of plain (n, 3) arrays of centres in subparticle diameters.
    px_per_grain, px_per_dsp, orientation, params
        See :func:`measure_grain`.
    progress
        Show a progress bar (rich) on stderr.

    Returns
    -------
    LibraryMorphology
    """
    items = getattr(library, "grains", library)
    if hasattr(items, "__len__") and len(items) > 0 and not hasattr(items[0], "offsets"):
        grains: list[Any] = [BPMGrain(_as_offsets(g), 1.0, f"grain_{i}") for i, g in enumerate(items)]
    else:
        grains = library_grains(library)
    it: Any = grains
    if progress:
        from rich.console import Console
        from rich.progress import track

        it = track(grains, description="morphology", console=Console(stderr=True))
    out = [
        measure_grain(g, px_per_grain=px_per_grain, px_per_dsp=px_per_dsp, orientation=orientation, params=params)
        for g in it
    ]
    return LibraryMorphology(out)


# ------------------------------------------------------------------------------------------------
# Figure
# ------------------------------------------------------------------------------------------------


def plot_morphology(m: Morphology, path: str | Path | None = None, *, dpi: int = 120):
    """Draw a figure like Fig. 10: (a) surface and fitted surface with the centroid, (b) minimum
    circumscribing and maximum inscribed circles, (c) key points (convex red, concave gray) and
    corner circles (dashed) on the corner surface.

    Parameters
    ----------
    m
        A :class:`Morphology`.
    path
        PNG file to write (optional).
    dpi
        Resolution of the saved file.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt  # the caller's backend (headless: matplotlib falls back to Agg)
    from matplotlib.patches import Circle as CirclePatch

    fig, axs = plt.subplots(1, 3, figsize=(13, 4.9))
    h, w = m.mask.shape
    x0, y0 = m.mask_origin
    cc, ic = m.circumscribed, m.inscribed
    half = max(cc.r * 1.08, 10.0)
    for ax in axs:
        ax.imshow(
            m.mask,
            cmap="Greys",
            vmin=0,
            vmax=2.5,
            origin="upper",
            extent=(x0 - 0.5, x0 + w - 0.5, y0 + h - 0.5, y0 - 0.5),
        )
        ax.set_xlim(cc.x - half, cc.x + half)
        ax.set_ylim(cc.y + half, cc.y - half)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])

    def close(p: np.ndarray) -> np.ndarray:
        return np.vstack([p, p[:1]])

    c, f, cs = close(m.contour), close(m.fitted), close(m.corner_surface)
    axs[0].plot(c[:, 0], c[:, 1], "-", color="tab:green", lw=1.0, label="surface $s$")
    axs[0].plot(f[:, 0], f[:, 1], "-", color="tab:blue", lw=1.0, label="fitted surface $f$")
    axs[0].plot(*m.centroid, "o", color="tab:blue", ms=4)
    axs[0].legend(loc="lower right", fontsize=8)
    axs[0].set_title(f"(a) roughness $\\chi_{{RH}}$ = {m.roughness:.4f}", fontsize=10)
    axs[1].plot(c[:, 0], c[:, 1], "-", color="k", lw=0.8)
    axs[1].add_patch(CirclePatch((cc.x, cc.y), cc.r, fill=False, color="tab:red", lw=1.5))
    axs[1].add_patch(CirclePatch((ic.x, ic.y), ic.r, fill=False, color="tab:green", lw=1.5))
    axs[1].set_title(f"(b) sphericity $\\chi_S$ = {m.sphericity:.3f}", fontsize=10)
    axs[2].plot(cs[:, 0], cs[:, 1], "-", color="tab:blue", lw=0.8)
    kp = m.corner_surface[m.keypoints]
    axs[2].plot(kp[m.convex, 0], kp[m.convex, 1], ".", color="tab:red", ms=4)
    axs[2].plot(kp[~m.convex, 0], kp[~m.convex, 1], ".", color="tab:gray", ms=4)
    for cr in m.corners:
        axs[2].add_patch(CirclePatch((cr.x, cr.y), cr.r, fill=False, color="k", ls="--", lw=1.0))
    axs[2].add_patch(CirclePatch((ic.x, ic.y), ic.r, fill=False, color="tab:green", lw=1.0))
    extra = "" if m.roundness_status == "ok" else " (no corner circle)"
    axs[2].set_title(f"(c) roundness $\\chi_{{RD}}$ = {m.roundness:.3f}, {len(m.corners)} corners{extra}", fontsize=10)
    res = f"$D_{{2D}}$ = {m.d2d_px:.0f} px"
    if m.px_per_dsp is not None:
        res += f", {m.px_per_dsp:.1f} px/$d_{{sp}}$"
    if m.pixel_size_um is not None:
        res += f", {m.d2d_um:.1f} um"
    fig.suptitle((str(m.name) + ": " if m.name else "") + res, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    if path is not None:
        fig.savefig(str(path), dpi=dpi)
    return fig
