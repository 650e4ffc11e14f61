"""Laboratory bulk density and packing fraction (ASTM D7481-18 Method A; Martin & Cooper 2025, Section 2).

Reduction of one trial
    A sample of mass ``m`` is poured into a cylinder of inner diameter ``D``; the bed height ``H`` is
    measured. Bulk density ``rho = m / V`` with ``V = pi D**2 H / 4`` and packing fraction
    ``phi = rho / rho_s`` (silica: ``rho_s = 2.65 g/cm^3``). Uncertainties are propagated to first order
    for independent errors::

        (s_rho / rho)**2 = (s_m / m)**2 + (2 s_D / D)**2 + (s_H / H)**2,   s_phi = phi * s_rho / rho

    (plus ``(s_rho_s / rho_s)**2`` in ``s_phi`` when a solid-density uncertainty is given).

Bed height from a side image
    The paper images the cylinder from the side and finds edges with OpenCV's Canny operator; the height
    of the uneven top surface is the average of its upper and lower edges. :func:`bed_height_from_image`
    does this: Canny edges, the top-most edge pixel of every column inside the region of interest (the
    surface profile, median-filtered over columns), its highest point (upper edge) and lowest point
    (lower edge), and the container bottom (a given row, or the lowest row whose edges span most of the
    ROI). ``H = (bottom - (upper + lower) / 2) / px_per_mm`` and its uncertainty is the standard deviation
    of a uniform distribution over the band, ``(lower - upper) / sqrt(12) / px_per_mm`` (combined with
    one pixel of edge localisation). :func:`bed_height_figure` draws the edges, the bed top and the
    container bottom over the image, to check what was found.

Averages over trials (Table 1)
    :func:`combine_trials` averages densities and reports both the mean of the per-trial uncertainties
    (the convention that reproduces Table 1's ``1.567 +- 0.033``) and the sample standard deviation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

#: Solid density of silica (g/cm^3), as used in the paper.
SILICA_DENSITY_G_CM3: float = 2.65
#: Inner diameter of the paper's glass cylinder (mm) and the caliper accuracy (mm).
PAPER_CYLINDER_DIAMETER_MM: float = 31.20
PAPER_DIAMETER_UNC_MM: float = 0.2
#: Balance accuracy (g) of the paper's Mettler Toledo LA84E.
PAPER_MASS_UNC_G: float = 0.0001
#: Optical density of the paper's side images (px/mm).
PAPER_PX_PER_MM: float = 64.9
#: Canny hysteresis thresholds (on 8-bit grey values) and Gaussian pre-blur sigma (px).
CANNY_LOW: float = 30.0
CANNY_HIGH: float = 90.0
CANNY_BLUR_SIGMA_PX: float = 1.0
#: Columns of the surface profile median window (px) and fraction of ROI columns a bottom line must span.
PROFILE_MEDIAN_PX: int = 9
BOTTOM_SPAN_FRACTION: float = 0.6


def _pos(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def _nonneg(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


@dataclass(frozen=True)
class BulkDensity:
    """Reduced measurement of one trial.

    Attributes
    ----------
    density_g_cm3, density_unc_g_cm3 : float
        Bulk density and its 1-sigma uncertainty.
    phi, phi_unc : float
        Packing fraction ``rho / rho_s`` and its uncertainty.
    volume_cm3, volume_unc_cm3 : float
        Bed volume and its uncertainty.
    mass_g, diameter_mm, height_mm, solid_density_g_cm3 : float
        Inputs.
    contributions : dict
        Relative variance contributions ``(s_x/x)**2`` (mass, diameter, height) to ``(s_rho/rho)**2``.
    """

    density_g_cm3: float
    density_unc_g_cm3: float
    phi: float
    phi_unc: float
    volume_cm3: float
    volume_unc_cm3: float
    mass_g: float
    diameter_mm: float
    height_mm: float
    solid_density_g_cm3: float
    contributions: dict

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        return asdict(self)


def bulk_density(
    mass_g: float,
    diameter_mm: float,
    height_mm: float,
    *,
    solid_density_g_cm3: float = SILICA_DENSITY_G_CM3,
    mass_unc_g: float = PAPER_MASS_UNC_G,
    diameter_unc_mm: float = PAPER_DIAMETER_UNC_MM,
    height_unc_mm: float = 0.0,
    solid_density_unc_g_cm3: float = 0.0,
) -> BulkDensity:
    """ASTM D7481 Method A reduction of one trial (formulas in the module docstring).

    Parameters
    ----------
    mass_g : float
        Sample mass (g).
    diameter_mm, height_mm : float
        Cylinder inner diameter and bed height (mm).
    solid_density_g_cm3 : float
        Grain solid density (g/cm^3); 2.65 for silica.
    mass_unc_g, diameter_unc_mm, height_unc_mm, solid_density_unc_g_cm3 : float
        1-sigma uncertainties of the inputs (defaults: the paper's balance and caliper accuracies, no
        height or solid-density uncertainty).

    Returns
    -------
    BulkDensity

    Raises
    ------
    ValueError
        Non-positive or non-finite inputs, negative uncertainties, or ``phi > 1`` (density above the solid
        density: the inputs are inconsistent).
    """
    m = _pos("mass_g", mass_g)
    d = _pos("diameter_mm", diameter_mm)
    h = _pos("height_mm", height_mm)
    rs = _pos("solid_density_g_cm3", solid_density_g_cm3)
    sm, sd, sh, srs = (
        _nonneg(n, v)
        for n, v in (
            ("mass_unc_g", mass_unc_g),
            ("diameter_unc_mm", diameter_unc_mm),
            ("height_unc_mm", height_unc_mm),
            ("solid_density_unc_g_cm3", solid_density_unc_g_cm3),
        )
    )
    vol = math.pi * (0.1 * d) ** 2 * (0.1 * h) / 4.0  # cm^3
    rho = m / vol
    phi = rho / rs
    if phi > 1.0:
        raise ValueError(
            f"density {rho:.4g} g/cm^3 exceeds the solid density {rs:g}: check mass, diameter and height (mm)"
        )
    contrib = {"mass": (sm / m) ** 2, "diameter": (2 * sd / d) ** 2, "height": (sh / h) ** 2}
    rel_rho = math.sqrt(sum(contrib.values()))
    rel_vol = math.sqrt(contrib["diameter"] + contrib["height"])
    rel_phi = math.sqrt(rel_rho**2 + (srs / rs) ** 2)
    return BulkDensity(
        density_g_cm3=rho,
        density_unc_g_cm3=rho * rel_rho,
        phi=phi,
        phi_unc=phi * rel_phi,
        volume_cm3=vol,
        volume_unc_cm3=vol * rel_vol,
        mass_g=m,
        diameter_mm=d,
        height_mm=h,
        solid_density_g_cm3=rs,
        contributions=contrib,
    )


def height_from_density(mass_g: float, diameter_mm: float, density_g_cm3: float) -> float:
    """Bed height (mm) implied by a mass, diameter and bulk density (inverse of :func:`bulk_density`)."""
    m, d, rho = _pos("mass_g", mass_g), _pos("diameter_mm", diameter_mm), _pos("density_g_cm3", density_g_cm3)
    return 10.0 * m / rho / (math.pi * (0.1 * d) ** 2 / 4.0)


@dataclass(frozen=True)
class TrialSummary:
    """Average over trials (like Table 1's last row).

    Attributes
    ----------
    n : int
    mean_mass_g, mean_density_g_cm3 : float
    mean_unc_g_cm3 : float
        Mean of the per-trial uncertainties (Table 1's convention: 0.033).
    std_density_g_cm3 : float
        Sample standard deviation of the trial densities (ddof = 1).
    phi, phi_unc : float
        ``mean_density / rho_s`` and ``mean_unc / rho_s``.
    solid_density_g_cm3 : float
    """

    n: int
    mean_mass_g: float
    mean_density_g_cm3: float
    mean_unc_g_cm3: float
    std_density_g_cm3: float
    phi: float
    phi_unc: float
    solid_density_g_cm3: float

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        return asdict(self)


def combine_trials(
    masses_g: Sequence[float],
    densities_g_cm3: Sequence[float],
    uncertainties_g_cm3: Sequence[float] | None = None,
    *,
    solid_density_g_cm3: float = SILICA_DENSITY_G_CM3,
) -> TrialSummary:
    """Average replicate trials: mean mass, mean density, mean uncertainty, sample std and phi."""
    m = np.asarray(masses_g, dtype=float)
    r = np.asarray(densities_g_cm3, dtype=float)
    if m.ndim != 1 or m.shape != r.shape or len(m) == 0:
        raise ValueError(f"need equal-length 1D masses and densities, got {m.shape} and {r.shape}")
    if not (np.all(np.isfinite(m)) and np.all(np.isfinite(r)) and np.all(m > 0) and np.all(r > 0)):
        raise ValueError("masses and densities must be positive and finite")
    u = np.zeros_like(r) if uncertainties_g_cm3 is None else np.asarray(uncertainties_g_cm3, dtype=float)
    if u.shape != r.shape or not np.all(np.isfinite(u)) or np.any(u < 0):
        raise ValueError("uncertainties must be finite, >= 0 and one per trial")
    rs = _pos("solid_density_g_cm3", solid_density_g_cm3)
    mean_r = float(r.mean())
    return TrialSummary(
        n=len(r),
        mean_mass_g=float(m.mean()),
        mean_density_g_cm3=mean_r,
        mean_unc_g_cm3=float(u.mean()),
        std_density_g_cm3=float(r.std(ddof=1)) if len(r) > 1 else 0.0,
        phi=mean_r / rs,
        phi_unc=float(u.mean()) / rs,
        solid_density_g_cm3=rs,
    )


def read_trials_csv(path: str | Path) -> dict[str, np.ndarray]:
    """Read a trials table with columns ``mass_g``, ``density_g_cm3`` and optionally
    ``density_uncertainty_g_cm3`` (the layout of ``lab_astm_d7481_table1.csv``)."""
    import pandas as pd

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"trials file {p} does not exist")
    try:
        df = pd.read_csv(p)
    except Exception as exc:
        raise ValueError(f"cannot read trials CSV {p}: {exc}") from exc
    for c in ("mass_g", "density_g_cm3"):
        if c not in df.columns:
            raise ValueError(f"{p}: missing column {c!r} (found {list(df.columns)})")
    out = {"mass_g": df["mass_g"].to_numpy(float), "density_g_cm3": df["density_g_cm3"].to_numpy(float)}
    if "density_uncertainty_g_cm3" in df.columns:
        out["density_uncertainty_g_cm3"] = df["density_uncertainty_g_cm3"].to_numpy(float)
    return out


# ------------------------------------------------------------------------------------------------
# Bed height from a side image (Canny edges)
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BedHeight:
    """Bed height found in a side image (rows grow downwards; heights measured from the bottom).

    Attributes
    ----------
    height_mm, height_unc_mm : float
        ``(bottom_row - (upper_row + lower_row) / 2) / px_per_mm`` and its uncertainty.
    upper_mm, lower_mm : float
        Heights of the upper and lower edges of the top surface above the bottom (mm).
    bottom_row, upper_row, lower_row : float
        Image rows (px) of the container bottom and of the surface edges.
    px_per_mm : float
    columns : (int, int)
        ROI columns ``[c0, c1)`` used.
    """

    height_mm: float
    height_unc_mm: float
    upper_mm: float
    lower_mm: float
    bottom_row: float
    upper_row: float
    lower_row: float
    px_per_mm: float
    columns: tuple[int, int]

    def to_dict(self) -> dict:
        """JSON-ready dict."""
        d = asdict(self)
        d["columns"] = list(self.columns)
        return d


def load_grey_image(path: str | Path) -> np.ndarray:
    """Read an image file as a 2D uint8 grey image (OpenCV), with a clear error if unreadable."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"image {p} does not exist")
    img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ValueError(f"cannot read image {p} (OpenCV could not decode it)")
    return img


def _to_uint8(image: np.ndarray) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[-1] in (3, 4):
        import cv2

        img = cv2.cvtColor(img[..., :3].astype(np.uint8) if img.dtype != np.uint8 else img[..., :3], cv2.COLOR_RGB2GRAY)
    if img.ndim != 2:
        raise ValueError(f"side image must be 2D grey (or RGB), got shape {img.shape}")
    if img.dtype == np.uint8:
        out = img
    else:
        if not np.all(np.isfinite(img)):
            raise ValueError("side image contains NaN/inf")
        lo, hi = float(img.min()), float(img.max())
        if hi == lo:
            raise ValueError("side image is constant: no edges to find")
        out = np.round(255 * (img.astype(float) - lo) / (hi - lo)).astype(np.uint8)
    if out.min() == out.max():
        raise ValueError("side image is constant: no edges to find")
    return out


def canny_edges(
    image: np.ndarray, *, low: float = CANNY_LOW, high: float = CANNY_HIGH, blur_sigma_px: float = CANNY_BLUR_SIGMA_PX
) -> np.ndarray:
    """Boolean Canny edge map (OpenCV) of a grey image, after an optional Gaussian blur."""
    import cv2

    img = _to_uint8(image)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    if not (0 <= low <= high):
        raise ValueError(f"need 0 <= low <= high Canny thresholds, got {low}, {high}")
    return cv2.Canny(img, low, high) > 0


def bed_height_from_image(
    image: np.ndarray | str | Path,
    px_per_mm: float,
    *,
    columns: tuple[int, int] | None = None,
    bottom_row: float | None = None,
    low: float = CANNY_LOW,
    high: float = CANNY_HIGH,
    blur_sigma_px: float = CANNY_BLUR_SIGMA_PX,
    median_px: int = PROFILE_MEDIAN_PX,
    bottom_span_fraction: float = BOTTOM_SPAN_FRACTION,
) -> BedHeight:
    """Bed height from a side image of the cylinder (procedure in the module docstring).

    Parameters
    ----------
    image : ndarray or path
        Side view, rows downwards; the bed is the textured region above the container bottom.
    px_per_mm : float
        Calibration (the paper: 64.9 px/mm).
    columns : (c0, c1), optional
        Columns inside the glass to use (default: the middle 80 % of the image width, which avoids the
        glass walls' edges).
    bottom_row : float, optional
        Row of the inner container bottom; default: the lowest row whose Canny edges cover at least
        ``bottom_span_fraction`` of the ROI columns (the base line).
    low, high, blur_sigma_px : float
        Canny thresholds and pre-blur.
    median_px : int
        Median window (columns) applied to the surface profile (removes single-column spikes).
    bottom_span_fraction : float
        See ``bottom_row``.

    Raises
    ------
    ValueError
        Unreadable/constant image, bad ROI, no edges in some ROI column, or no bottom line found.
    """
    from scipy.ndimage import binary_dilation, median_filter

    ppm = _pos("px_per_mm", px_per_mm)
    img = load_grey_image(image) if isinstance(image, (str, Path)) else _to_uint8(image)
    nrow, ncol = img.shape
    if columns is None:
        c0, c1 = int(round(0.1 * ncol)), int(round(0.9 * ncol))
    else:
        c0, c1 = (int(c) for c in columns)
    if not (0 <= c0 < c1 <= ncol) or c1 - c0 < 3:
        raise ValueError(f"columns {columns} must satisfy 0 <= c0 < c1 <= {ncol} with >= 3 columns")
    edges = canny_edges(img, low=low, high=high, blur_sigma_px=blur_sigma_px)[:, c0:c1]
    if bottom_row is None:
        # a horizontal line can wobble by a pixel: count a column as covered within +-1 row
        thick = binary_dilation(edges, structure=np.ones((3, 1), bool))
        span = thick.mean(axis=1)
        rows = np.flatnonzero(span >= bottom_span_fraction)
        if len(rows) == 0:
            raise ValueError("no container bottom line found in the side image; pass bottom_row")
        b = float(rows[-1]) - 1.0  # undo the dilation (+1 row)
        # refine: mean row of the edge pixels of that line within +-2 rows
        band = edges[max(int(b) - 2, 0) : int(b) + 3]
        r_idx, _ = np.nonzero(band)
        b = float(r_idx.mean() + max(int(b) - 2, 0)) if len(r_idx) else b
    else:
        b = float(bottom_row)
        if not (0 <= b < nrow):
            raise ValueError(f"bottom_row {bottom_row} is outside the image (0..{nrow - 1})")
    above = edges[: max(int(math.floor(b)) - 1, 0)]
    if above.shape[0] == 0:
        raise ValueError("no image rows above the container bottom")
    has = above.any(axis=0)
    if not np.all(has):
        raise ValueError(
            f"{int((~has).sum())} ROI columns have no edge above the bottom: narrow `columns` "
            "to the bed or lower the Canny thresholds"
        )
    top = np.argmax(above, axis=0).astype(float)  # first edge row from the top in each column
    if median_px > 1:
        top = median_filter(top, size=int(median_px), mode="nearest")
    upper, lower = float(top.min()), float(top.max())
    mid = 0.5 * (upper + lower)
    h = (b - mid) / ppm
    if h <= 0:
        raise ValueError("surface found below the container bottom: check bottom_row / image orientation")
    unc = math.hypot((lower - upper) / math.sqrt(12.0), 1.0) / ppm
    return BedHeight(
        height_mm=h,
        height_unc_mm=unc,
        upper_mm=(b - upper) / ppm,
        lower_mm=(b - lower) / ppm,
        bottom_row=b,
        upper_row=upper,
        lower_row=lower,
        px_per_mm=ppm,
        columns=(c0, c1),
    )


def synthetic_side_image(
    *,
    height_px: int = 400,
    width_px: int = 300,
    bottom_row: int = 350,
    surface_row: float = 150.0,
    amplitude_px: float = 8.0,
    wavelength_px: float = 60.0,
    grain_px: float = 3.0,
    seed: int = 0,
) -> tuple[np.ndarray, dict]:
    """A synthetic side view of a poured bed for tests: uniform background above an uneven surface
    ``surface_row + amplitude * sin(2 pi x / wavelength)``, a speckled (granular) bed down to
    ``bottom_row``, a dark uniform base below it. Returns ``(uint8 image, truth)`` where truth holds
    the rows of the surface's upper and lower edges and of the bottom."""
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(seed)
    rows = np.arange(height_px)[:, None]
    x = np.arange(width_px)[None, :]
    surf = surface_row + amplitude_px * np.sin(2 * math.pi * x / wavelength_px)
    speck = gaussian_filter(rng.random((height_px, width_px)), grain_px / 2)
    speck = (speck - speck.min()) / (speck.max() - speck.min())
    img = np.full((height_px, width_px), 200.0)
    bed = (rows >= surf) & (rows < bottom_row)
    img = np.where(bed, 60 + 120 * speck, img)
    img = np.where(rows >= bottom_row, 20.0, img)
    truth = {"upper_row": float(surf.min()), "lower_row": float(surf.max()), "bottom_row": float(bottom_row)}
    return np.clip(np.round(img), 0, 255).astype(np.uint8), truth


def bed_height_figure(
    path: str | Path,
    image: np.ndarray | str | Path,
    bed: BedHeight,
    *,
    low: float = CANNY_LOW,
    high: float = CANNY_HIGH,
    blur_sigma_px: float = CANNY_BLUR_SIGMA_PX,
) -> Path:
    """PNG of the side image with its Canny edges (red) and what :func:`bed_height_from_image` found.

    Drawn over the image: the container bottom (cyan), the upper and lower edges of the top surface
    (dashed yellow), their mean (orange: the bed top that ``H`` is measured to) and the ROI columns
    (dotted white). Titled with ``H`` and its uncertainty in mm. Pass the Canny parameters that found
    ``bed`` so the edges drawn are the edges used.
    """
    from jamjax.physical import _plot

    img = load_grey_image(image) if isinstance(image, (str, Path)) else _to_uint8(image)
    edges = canny_edges(img, low=low, high=high, blur_sigma_px=blur_sigma_px)
    nrow, ncol = img.shape
    rgb = np.repeat((img.astype(float) / 255.0)[..., None], 3, axis=-1)
    rgb[edges] = (1.0, 0.1, 0.1)
    fig = _plot.agg_figure(_plot.FIGURE_WIDTH_IN, _plot.figure_height_in(nrow, ncol))
    ax = fig.subplots()
    ax.imshow(rgb, interpolation="nearest")
    c0, c1 = bed.columns
    mid = 0.5 * (bed.upper_row + bed.lower_row)
    ax.hlines(bed.bottom_row, 0, ncol - 1, colors="cyan", lw=1.5, label=f"container bottom (row {bed.bottom_row:.1f})")
    ax.hlines(
        [bed.upper_row, bed.lower_row],
        c0,
        c1 - 1,
        colors="yellow",
        lw=1.0,
        linestyles="--",
        label="upper / lower surface edge",
    )
    ax.hlines(mid, c0, c1 - 1, colors="orange", lw=1.5, label=f"bed top (row {mid:.1f})")
    ax.vlines([c0, c1 - 1], 0, nrow - 1, colors="white", lw=0.8, linestyles=":", label="columns used")
    ax.set_xlim(-0.5, ncol - 0.5)
    ax.set_ylim(nrow - 0.5, -0.5)
    ax.set_xlabel("column (px)")
    ax.set_ylabel("row (px)")
    ax.legend(loc="lower right", fontsize=7, framealpha=0.7)
    ax.set_title(
        f"bed height H = {bed.height_mm:.3f} ± {bed.height_unc_mm:.3f} mm ({bed.px_per_mm:g} px/mm)\nred: Canny edges",
        fontsize=9,
    )
    fig.tight_layout()
    return _plot.save_png(fig, path)
