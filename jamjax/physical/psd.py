"""Grain size (eqn 4), particle size distributions (PSD) and PSD-matched grain libraries (Section 3.5).

Grain size
    ``D_G = D_2D * (L_G / L_2D)`` (eqn 4): the equivalent-circle diameter ``D_2D`` of the 2D projection of
    maximum area, measured in the units of the reconstruction (voxels, or subparticle diameters for a BPM
    grain), is scaled to micrometres by the ratio of the physical Feret diameter ``L_G`` (um, from the CT
    envelope) to the reconstructed Feret diameter ``L_2D`` (reconstruction units). For a CT envelope the
    reconstruction *is* the voxel mask, so ``D_G = D_2D[vox] * voxel_size``.

PSD
    Cumulative percent finer, on a **mass basis** by default (each grain weighted by ``D_G**3``, i.e. the
    volume of its equivalent sphere, at constant solid density). That is the basis of the laser-
    diffraction PSD of Fig. 1 (Horiba LA-960 reports volume distributions); ``basis="number"`` counts
    grains instead. The paper does not say which basis its BPM curves use.

RMSE
    Root mean square of ``F_lib(s_j) - F_ref(s_j)`` in percentage points over the reference sizes
    ``s_j`` (after trimming the flat 0 %/100 % tails, see :func:`rmse_points`).

Matching
    :func:`greedy_psd_match` removes, one at a time, the grain whose removal lowers the RMSE most, until
    RMSE < 3 % (the paper: 638 -> 154 grains); :func:`sampling_check` draws random samples of 30 grains
    with replacement and reports how often their RMSE is below 5 %.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: Facts about the laboratory PSD stated in Section 2 (Fig. 1's data is not published as numbers).
PAPER_PSD_RANGE_UM: tuple[float, float] = (152.0, 777.0)
PAPER_PSD_MEAN_UM: float = 343.0
#: Matching targets of Section 3.5 (percentage points of cumulative % finer).
PAPER_TARGET_RMSE: float = 3.0
PAPER_SAMPLE_SIZE: int = 30
PAPER_SAMPLE_RMSE: float = 5.0
#: Projection directions searched for the maximum projected area.
DEFAULT_N_DIRECTIONS: int = 64
#: Sub-samples per voxel edge when rasterising oblique projections of a voxel mask.
PROJECTION_SUBSAMPLE: int = 2


# ------------------------------------------------------------------------------------------------
# Feret diameter
# ------------------------------------------------------------------------------------------------
def _max_pairwise_distance(points: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError
    from scipy.spatial.distance import pdist

    pts = np.asarray(points, dtype=float)
    if len(pts) < 2:
        return 0.0
    cand = pts
    if len(pts) > 8:
        try:
            cand = pts[ConvexHull(pts).vertices]
        except (QhullError, ValueError):  # flat/degenerate set: fall back to all points
            cand = pts
    if len(cand) > 20000:
        raise ValueError(f"too many hull points ({len(cand)}) for a pairwise Feret search")
    return float(pdist(cand).max())


def feret_diameter_points(points: np.ndarray, sphere_diameter: float = 0.0) -> float:
    """Maximum Feret (caliper) diameter of a point set, or of a union of equal spheres.

    Parameters
    ----------
    points : ndarray, shape (n, 3) (or (n, 2))
        Point coordinates (any length unit), e.g. subparticle centres of a BPM grain.
    sphere_diameter : float
        If > 0, the points are centres of spheres of this diameter: the Feret diameter of their union
        is exactly ``max |p_i - p_j| + sphere_diameter``.

    Returns
    -------
    float
        In the unit of ``points``.
    """
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3) or len(pts) == 0:
        raise ValueError(f"points must have shape (n, 3) or (n, 2) with n >= 1, got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain NaN/inf")
    if sphere_diameter < 0:
        raise ValueError(f"sphere_diameter must be >= 0, got {sphere_diameter}")
    return _max_pairwise_distance(pts) + float(sphere_diameter)


def boundary_face_centres(mask: np.ndarray) -> np.ndarray:
    """Centres of the voxel faces between material and non-material voxels, shape (n, 3), (z, y, x).

    Voxel centres sit at integer indices; these are the vertices of the 0.5 iso-surface of the mask
    (what marching cubes on the binary mask gives), so their hull is the voxel body's outline.
    """
    m = np.pad(np.asarray(mask, dtype=bool), 1)
    out = []
    for ax in range(3):
        for step in (1, -1):
            nb = np.roll(m, -step, axis=ax)
            idx = np.argwhere(m & ~nb).astype(float)
            idx[:, ax] += 0.5 * step
            out.append(idx)
    pts = np.concatenate(out) - 1.0
    return pts


def feret_diameter_mask(mask: np.ndarray, voxel_size: float = 1.0) -> float:
    """Maximum Feret diameter of a 3D voxel mask (in ``voxel_size`` units).

    Measured between centres of boundary voxel faces (the 0.5 iso-surface): a single voxel gives 1,
    an ``n x n x n`` cube gives ``sqrt(n**2 + 2 (n - 1)**2)``, a digitised sphere of diameter ``D``
    gives ``D`` within about one voxel.
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 3:
        raise ValueError(f"mask must be 3D (z, y, x), got shape {m.shape}")
    if not m.any():
        raise ValueError("mask is empty")
    return _max_pairwise_distance(boundary_face_centres(m)) * float(voxel_size)


# ------------------------------------------------------------------------------------------------
# Projected area, equivalent circle diameter
# ------------------------------------------------------------------------------------------------
def projection_directions(n: int = DEFAULT_N_DIRECTIONS) -> np.ndarray:
    """Unit view directions (n + 3, 3), (z, y, x): the 3 axes plus a Fibonacci half-sphere of n."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    i = np.arange(n) + 0.5
    z = 1 - i / max(n, 1)  # upper half sphere, z in (0, 1]
    r = np.sqrt(np.clip(1 - z * z, 0, None))
    phi = math.pi * (1 + 5**0.5) * i
    fib = np.stack([z, r * np.sin(phi), r * np.cos(phi)], axis=1) if n else np.zeros((0, 3))
    return np.concatenate([np.eye(3), fib])


def _plane_basis(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(direction, dtype=float)
    nrm = np.linalg.norm(d)
    if d.shape != (3,) or not np.isfinite(nrm) or nrm == 0:
        raise ValueError(f"direction must be a non-zero 3-vector, got {direction!r}")
    d = d / nrm
    a = np.eye(3)[np.argmin(np.abs(d))]
    u = np.cross(d, a)
    u /= np.linalg.norm(u)
    return u, np.cross(d, u)


def _raster_area(a: np.ndarray, b: np.ndarray, px: float, fill: bool = True) -> float:
    from scipy import ndimage as ndi

    ia = np.floor(a / px).astype(np.int64)
    ib = np.floor(b / px).astype(np.int64)
    ia -= ia.min()
    ib -= ib.min()
    img = np.zeros((ia.max() + 1, ib.max() + 1), dtype=bool)
    img[ia, ib] = True
    if fill:
        img = ndi.binary_fill_holes(img)
    return float(img.sum()) * px * px


def projected_area_mask(mask: np.ndarray, direction: Sequence[float], subsample: int = PROJECTION_SUBSAMPLE) -> float:
    """Area (voxel**2) of the parallel projection of a voxel mask (union of unit cubes) along
    ``direction`` (z, y, x).

    Axis-aligned directions are exact (count of occupied columns). Oblique ones rasterise
    ``subsample**3`` points per voxel on a ``1/subsample`` pixel grid, fill enclosed holes, and are
    accurate to a fraction of a pixel along the outline.
    """
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 3 or not m.any():
        raise ValueError(f"mask must be a non-empty 3D array, got shape {m.shape}")
    d = np.asarray(direction, dtype=float)
    u, v = _plane_basis(d)
    ax = np.flatnonzero(np.isclose(np.abs(d / np.linalg.norm(d)), 1.0))
    if len(ax) == 1:
        return float(m.any(axis=int(ax[0])).sum())
    s = int(subsample)
    if s < 1:
        raise ValueError(f"subsample must be >= 1, got {subsample}")
    off = (np.arange(s) + 0.5) / s - 0.5
    sub = np.stack(np.meshgrid(off, off, off, indexing="ij"), axis=-1).reshape(-1, 3)
    pts = (np.argwhere(m)[:, None, :] + sub[None]).reshape(-1, 3)
    return _raster_area(pts @ u, pts @ v, 1.0 / s)


def max_projected_area_mask(mask: np.ndarray, n_directions: int = DEFAULT_N_DIRECTIONS) -> tuple[float, np.ndarray]:
    """Largest projected area (voxel**2) of a mask over :func:`projection_directions`; returns
    ``(area, direction)``."""
    best = (-1.0, None)
    for d in projection_directions(n_directions):
        a = projected_area_mask(mask, d)
        if a > best[0]:
            best = (a, d)
    return best[0], best[1]


def equivalent_circle_diameter(area: float | np.ndarray) -> float | np.ndarray:
    """Diameter of the circle of equal area, ``sqrt(4 A / pi)``."""
    a = np.asarray(area, dtype=float)
    if np.any(a < 0) or not np.all(np.isfinite(a)):
        raise ValueError("area must be finite and >= 0")
    out = np.sqrt(4.0 * a / math.pi)
    return float(out) if out.ndim == 0 else out


def grain_diameter_eqn4(
    d_2d: float | np.ndarray, feret_physical_um: float | np.ndarray, feret_reconstructed: float | np.ndarray
) -> float | np.ndarray:
    """Eqn (4): ``D_G = D_2D * L_G / L_2D`` (um).

    Parameters
    ----------
    d_2d : float or array
        Equivalent-circle diameter of the maximum-area projection, reconstruction units.
    feret_physical_um : float or array
        Feret diameter ``L_G`` of the physical grain (um, from the CT envelope).
    feret_reconstructed : float or array
        Feret diameter ``L_2D`` of the reconstructed grain, same units as ``d_2d``.
    """
    d, lg, l2 = (np.asarray(x, dtype=float) for x in (d_2d, feret_physical_um, feret_reconstructed))
    if np.any(l2 <= 0) or np.any(lg <= 0) or np.any(d < 0):
        raise ValueError("Feret diameters must be > 0 and D_2D >= 0")
    out = d * lg / l2
    return float(out) if out.ndim == 0 else out


@dataclass
class GrainSize:
    """Sizes of one grain (all um).

    Attributes
    ----------
    d_g_um : float
        Eqn (4) diameter.
    d_2d_um : float
        Equivalent-circle diameter of the maximum-area projection in um (before the Feret scaling).
    feret_um : float
        Physical Feret diameter ``L_G``.
    d_eq_um : float
        Sphere-volume equivalent diameter (voxel count).
    """

    d_g_um: float
    d_2d_um: float
    feret_um: float
    d_eq_um: float


def envelope_grain_size(envelope, n_directions: int = DEFAULT_N_DIRECTIONS) -> GrainSize:
    """Eqn (4) size of a CT envelope (:class:`jamjax.physical.ct.Envelope`, or any object with ``mask`` and
    ``voxel_size_um``). The envelope is its own reconstruction, so ``L_G / L_2D`` is the voxel size."""
    mask, vox = envelope.mask, float(envelope.voxel_size_um)
    area, _ = max_projected_area_mask(mask, n_directions)
    d2d_vox = equivalent_circle_diameter(area)
    l2d = feret_diameter_mask(mask)
    lg = l2d * vox
    n = int(np.count_nonzero(mask))
    return GrainSize(
        d_g_um=grain_diameter_eqn4(d2d_vox, lg, l2d),
        d_2d_um=d2d_vox * vox,
        feret_um=lg,
        d_eq_um=float((6 * n / math.pi) ** (1 / 3) * vox),
    )


def bpm_grain_size(centres: np.ndarray, d_sp: float, feret_physical_um: float, px_per_dsp: float = 8.0) -> float:
    """Eqn (4) size (um) of a carved BPM grain: ``D_2D`` and ``L_2D`` from its subparticles.

    ``D_2D`` is the equivalent-circle diameter of the projection on the plane of maximum area, from
    :func:`jamjax.morphology.project_grain` (``orientation="max_area"``); ``L_2D`` the Feret diameter of
    the union of subparticle spheres, ``max |c_i - c_j| + d_sp``.

    Parameters
    ----------
    centres : ndarray (n, 3)
        Subparticle centres (any unit, e.g. subparticle diameters).
    d_sp : float
        Subparticle diameter, same unit.
    feret_physical_um : float
        Feret diameter of the source envelope (um), e.g. ``feret_diameter_mask(mask, voxel_size)``.
    px_per_dsp : float
        Raster resolution of the projection (pixels per subparticle diameter).
    """
    from jamjax.morphology import project_grain

    c = np.asarray(centres, dtype=float)
    if c.ndim != 2 or c.shape[1] != 3 or len(c) == 0:
        raise ValueError(f"centres must have shape (n, 3), got {c.shape}")
    if not (d_sp > 0):
        raise ValueError(f"d_sp must be > 0, got {d_sp}")
    proj = project_grain(c, orientation="max_area", px_per_dsp=px_per_dsp, sphere_diameter=d_sp)
    return grain_diameter_eqn4(proj.d2d_dsp * d_sp, feret_physical_um, feret_diameter_points(c, d_sp))


def grain_sizes(envelopes: Sequence, n_directions: int = DEFAULT_N_DIRECTIONS) -> np.ndarray:
    """Eqn (4) diameters ``D_G`` (um) of a sequence of envelopes, shape (n,)."""
    return np.array([envelope_grain_size(e, n_directions).d_g_um for e in envelopes])


# ------------------------------------------------------------------------------------------------
# PSD
# ------------------------------------------------------------------------------------------------
@dataclass
class ExperimentalPSD:
    """A reference PSD: cumulative percent finer at increasing sizes.

    Attributes
    ----------
    size_um : ndarray (m,)
        Strictly increasing sizes (um).
    percent_finer : ndarray (m,)
        Non-decreasing cumulative % finer in [0, 100] at those sizes.
    name : str
    """

    size_um: np.ndarray
    percent_finer: np.ndarray
    name: str = "reference"

    def __post_init__(self) -> None:
        s = np.asarray(self.size_um, dtype=float)
        f = np.asarray(self.percent_finer, dtype=float)
        if s.ndim != 1 or s.shape != f.shape or len(s) < 2:
            raise ValueError(f"PSD needs two equal-length 1D columns with >= 2 rows, got {s.shape}, {f.shape}")
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(f))):
            raise ValueError("PSD contains NaN/inf")
        if np.any(s <= 0) or np.any(np.diff(s) <= 0):
            raise ValueError("PSD sizes must be positive and strictly increasing")
        if np.any(f < -1e-9) or np.any(f > 100 + 1e-6) or np.any(np.diff(f) < -1e-9):
            raise ValueError("PSD percent finer must be non-decreasing within [0, 100]")
        self.size_um, self.percent_finer = s, np.clip(f, 0, 100)


_SIZE_COLS = ("size_um", "size", "diameter_um", "diameter", "d_um", "particle_size_um", "x_um")
_FINER_COLS = (
    "percent_finer",
    "finer",
    "pct_finer",
    "%finer",
    "cumulative",
    "cumulative_percent",
    "undersize",
    "undersize_percent",
    "passing",
    "percent_passing",
)
_FREQ_COLS = ("frequency", "frequency_percent", "freq", "q", "q3", "percent", "volume_percent")


def read_psd_csv(path: str | Path, name: str | None = None) -> ExperimentalPSD:
    """Read a PSD from CSV: a size column (um) and either cumulative % finer or a frequency column.

    Accepted column names (case-insensitive): size ``size_um, size, diameter_um, diameter, ...``;
    cumulative ``percent_finer, finer, cumulative, undersize, passing, ...``; frequency
    ``frequency, frequency_percent, q, q3, volume_percent, ...``. A frequency column is taken as the
    amount in the channel *ending* at that size (Horiba "undersize" convention), cumulated and
    normalised to 100 %. Rows are sorted by size.
    """
    import pandas as pd

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"PSD file {p} does not exist")
    try:
        df = pd.read_csv(p)
    except Exception as exc:
        raise ValueError(f"cannot read PSD CSV {p}: {exc}") from exc
    cols = {c.strip().lower(): c for c in df.columns}
    size_c = next((cols[c] for c in _SIZE_COLS if c in cols), None)
    finer_c = next((cols[c] for c in _FINER_COLS if c in cols), None)
    freq_c = next((cols[c] for c in _FREQ_COLS if c in cols), None)
    if size_c is None or (finer_c is None and freq_c is None):
        raise ValueError(
            f"{p}: need a size column ({', '.join(_SIZE_COLS)}) and a cumulative "
            f"({', '.join(_FINER_COLS)}) or frequency ({', '.join(_FREQ_COLS)}) column; "
            f"found {list(df.columns)}"
        )
    try:
        df = df.sort_values(size_c)
        size = df[size_c].to_numpy(dtype=float)
        if finer_c is not None:
            finer = df[finer_c].to_numpy(dtype=float)
        else:
            q = df[freq_c].to_numpy(dtype=float)
            if np.any(q < 0) or q.sum() <= 0:
                raise ValueError(f"{p}: frequencies must be >= 0 with a positive sum")
            finer = 100.0 * np.cumsum(q) / q.sum()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{p}: non-numeric PSD values ({exc})") from exc
    return ExperimentalPSD(size, finer, name or p.stem)


def write_psd_csv(path: str | Path, psd: ExperimentalPSD) -> Path:
    """Write ``size_um, percent_finer`` columns (readable by :func:`read_psd_csv`)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "w") as fh:
        fh.write("size_um,percent_finer\n")
        for s, f in zip(psd.size_um, psd.percent_finer):
            fh.write(f"{s:.6g},{f:.6g}\n")
    return p


def lognormal_psd(
    d50_um: float, sigma_ln: float, sizes_um: np.ndarray | None = None, name: str = "log-normal"
) -> ExperimentalPSD:
    """Cumulative % finer of a log-normal distribution (median ``d50_um``, log-std ``sigma_ln``)
    at ``sizes_um`` (default 30 sizes log-spaced over ``d50 exp(+-3 sigma)``)."""
    from scipy.stats import norm

    if d50_um <= 0 or sigma_ln <= 0:
        raise ValueError("d50_um and sigma_ln must be > 0")
    if sizes_um is None:
        sizes_um = d50_um * np.exp(np.linspace(-3 * sigma_ln, 3 * sigma_ln, 30))
    s = np.asarray(sizes_um, dtype=float)
    return ExperimentalPSD(s, 100 * norm.cdf((np.log(s) - math.log(d50_um)) / sigma_ln), name)


def paper_standin_psd() -> ExperimentalPSD:
    """A *stand-in* for the laboratory PSD of Fig. 1, built only from the facts stated in Section 2.

    Mass-basis log-normal whose +-3 sigma range is the reported 152-777 um (so ``sigma_ln =
    ln(777/152)/6 = 0.272``) and whose median is their geometric mean, 343.7 um (the paper's mean size
    is 343 um). The measured curve is not published as numbers; pass the real one with
    :func:`read_psd_csv` when you have it.
    """
    lo, hi = PAPER_PSD_RANGE_UM
    return lognormal_psd(
        math.sqrt(lo * hi),
        math.log(hi / lo) / 6.0,
        np.exp(np.linspace(math.log(lo), math.log(hi), 30)),
        name="stand-in lab PSD (log-normal, 152-777 um)",
    )


def _weights(sizes: np.ndarray, basis: str, weights: np.ndarray | None) -> np.ndarray:
    if weights is not None:
        w = np.asarray(weights, dtype=float)
        if w.shape != sizes.shape or np.any(w < 0) or not np.all(np.isfinite(w)):
            raise ValueError("weights must be finite, >= 0 and match sizes")
        return w
    if basis == "mass":
        return sizes**3
    if basis == "number":
        return np.ones_like(sizes)
    raise ValueError(f"basis must be 'mass' or 'number', got {basis!r}")


def _check_sizes(sizes) -> np.ndarray:
    d = np.asarray(sizes, dtype=float).ravel()
    if len(d) == 0:
        raise ValueError("no grain sizes given")
    if not np.all(np.isfinite(d)) or np.any(d <= 0):
        raise ValueError("grain sizes must be finite and > 0")
    return d


def percent_finer(
    sizes: Sequence[float], at_um: Sequence[float], basis: str = "mass", weights: Sequence[float] | None = None
) -> np.ndarray:
    """Cumulative % finer of a set of grains: ``100 * sum(w_i [D_i <= s]) / sum(w_i)`` at sizes ``s``.

    Parameters
    ----------
    sizes : (n,) grain diameters (um)
    at_um : (m,) sizes at which to evaluate (um)
    basis : "mass" (w = D**3) or "number" (w = 1); ignored if ``weights`` is given
    weights : (n,), optional explicit weights (e.g. envelope volumes)
    """
    d = _check_sizes(sizes)
    w = _weights(d, basis, None if weights is None else np.asarray(weights, float))
    if w.sum() <= 0:
        raise ValueError("weights sum to zero")
    s = np.asarray(at_um, dtype=float)
    return 100.0 * ((d[:, None] <= s[None, :]) * w[:, None]).sum(axis=0) / w.sum()


def rmse_points(ref: ExperimentalPSD) -> np.ndarray:
    """Indices of reference points used for the RMSE: from the last 0 % point to the first 100 % point
    (flat tails where every distribution agrees would dilute the error)."""
    f = ref.percent_finer
    zero = np.flatnonzero(f <= 0.0)
    full = np.flatnonzero(f >= 100.0)
    i0 = int(zero[-1]) if len(zero) else 0
    i1 = int(full[0]) if len(full) else len(f) - 1
    return np.arange(i0, i1 + 1)


def psd_rmse(
    sizes: Sequence[float], ref: ExperimentalPSD, basis: str = "mass", weights: Sequence[float] | None = None
) -> float:
    """RMSE (percentage points) between the grains' cumulative % finer and ``ref`` at the reference
    sizes selected by :func:`rmse_points`."""
    idx = rmse_points(ref)
    f = percent_finer(sizes, ref.size_um[idx], basis, weights)
    return float(np.sqrt(np.mean((f - ref.percent_finer[idx]) ** 2)))


@dataclass
class PSDMatch:
    """Result of :func:`greedy_psd_match`.

    Attributes
    ----------
    kept : ndarray of int
        Indices (into the input sizes) of the grains kept, increasing.
    removed : ndarray of int
        Indices removed, in removal order.
    rmse : float
        Final RMSE (percentage points).
    rmse_initial : float
    history : ndarray
        RMSE after 0, 1, 2, ... removals.
    converged : bool
        ``rmse < target_rmse``.
    target_rmse : float
    """

    kept: np.ndarray
    removed: np.ndarray
    rmse: float
    rmse_initial: float
    history: np.ndarray
    converged: bool
    target_rmse: float = PAPER_TARGET_RMSE
    basis: str = "mass"
    extra: dict = field(default_factory=dict)


def greedy_psd_match(
    sizes: Sequence[float],
    ref: ExperimentalPSD,
    target_rmse: float = PAPER_TARGET_RMSE,
    basis: str = "mass",
    weights: Sequence[float] | None = None,
    min_grains: int = PAPER_SAMPLE_SIZE,
) -> PSDMatch:
    """Greedy removal of grains until the library PSD matches ``ref`` (Section 3.5).

    At each step the grain whose removal gives the lowest RMSE is removed (even if that RMSE is higher
    than the current one: a local minimum does not stop the search), until RMSE < ``target_rmse`` or
    only ``min_grains`` remain (then ``converged`` is False). O(n^2 m) for n grains, m sizes.
    """
    d = _check_sizes(sizes)
    w = _weights(d, basis, None if weights is None else np.asarray(weights, float))
    if not (target_rmse > 0):
        raise ValueError(f"target_rmse must be > 0, got {target_rmse}")
    if min_grains < 1:
        raise ValueError(f"min_grains must be >= 1, got {min_grains}")
    idx = rmse_points(ref)
    s, fref = ref.size_um[idx], ref.percent_finer[idx]
    a = (d[:, None] <= s[None, :]).astype(float)
    wa = a * w[:, None]
    wsum_s = wa.sum(axis=0)
    wtot = w.sum()
    active = np.ones(len(d), dtype=bool)

    def rmse_of(ws, wt):
        return float(np.sqrt(np.mean((100 * ws / wt - fref) ** 2)))

    cur = rmse_of(wsum_s, wtot)
    history = [cur]
    removed = []
    while cur >= target_rmse and active.sum() > min_grains:
        rem_w = wtot - w
        with np.errstate(divide="ignore", invalid="ignore"):
            f = 100 * (wsum_s[None, :] - wa) / rem_w[:, None]
        r = np.sqrt(np.mean((f - fref[None, :]) ** 2, axis=1))
        r[~active | (rem_w <= 0)] = np.inf
        i = int(np.argmin(r))
        if not np.isfinite(r[i]):
            break
        active[i] = False
        removed.append(i)
        wsum_s = wsum_s - wa[i]
        wtot -= w[i]
        cur = float(r[i])
        history.append(cur)
    return PSDMatch(
        kept=np.flatnonzero(active),
        removed=np.array(removed, dtype=int),
        rmse=cur,
        rmse_initial=history[0],
        history=np.array(history),
        converged=cur < target_rmse,
        target_rmse=float(target_rmse),
        basis=basis,
    )


@dataclass
class SamplingCheck:
    """Random samples (with replacement) of a library vs a reference PSD.

    Attributes
    ----------
    n, trials : int
    threshold : float
        RMSE limit (percentage points).
    rmse : ndarray (trials,)
    fraction_below : float
        Fraction of samples with RMSE < threshold.
    """

    n: int
    trials: int
    threshold: float
    rmse: np.ndarray
    fraction_below: float

    def summary(self) -> dict:
        """JSON-ready summary."""
        return {
            "n": self.n,
            "trials": self.trials,
            "threshold": self.threshold,
            "fraction_below": self.fraction_below,
            "rmse_median": float(np.median(self.rmse)),
            "rmse_p95": float(np.percentile(self.rmse, 95)),
            "rmse_max": float(self.rmse.max()),
        }


def sampling_check(
    sizes: Sequence[float],
    ref: ExperimentalPSD,
    n: int = PAPER_SAMPLE_SIZE,
    trials: int = 1000,
    threshold: float = PAPER_SAMPLE_RMSE,
    basis: str = "mass",
    seed: int = 0,
) -> SamplingCheck:
    """Draw ``trials`` samples of ``n`` grains with replacement and compute each sample's RMSE vs ``ref``
    (the paper: 30 grains "consistently matched ... with an RMSE of less than 5 %")."""
    d = _check_sizes(sizes)
    if n < 1 or trials < 1:
        raise ValueError("n and trials must be >= 1")
    rng = np.random.default_rng(seed)
    idx = rmse_points(ref)
    s, fref = ref.size_um[idx], ref.percent_finer[idx]
    samp = d[rng.integers(0, len(d), size=(trials, n))]
    w = _weights(samp, basis, None)
    f = 100 * ((samp[:, :, None] <= s[None, None, :]) * w[:, :, None]).sum(axis=1) / w.sum(axis=1)[:, None]
    r = np.sqrt(np.mean((f - fref[None, :]) ** 2, axis=1))
    return SamplingCheck(
        n=n, trials=trials, threshold=float(threshold), rmse=r, fraction_below=float(np.mean(r < threshold))
    )


def plot_psd(
    path: str | Path,
    references: Sequence[ExperimentalPSD],
    libraries: Mapping[str, Sequence[float]],
    basis: str = "mass",
    title: str = "Particle size distribution",
) -> Path:
    """PSD plot like Fig. 1: cumulative % finer vs size (log axis), reference curves and grain sets.

    Parameters
    ----------
    path : output PNG
    references : reference PSDs (lines with markers)
    libraries : ``{label: sizes_um}``; each drawn as its cumulative step curve
    basis : "mass" or "number" for the libraries
    """
    import matplotlib.pyplot as plt  # the caller's backend (headless: matplotlib falls back to Agg)

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    lo, hi = np.inf, 0.0
    for ref in references:
        ax.semilogx(ref.size_um, ref.percent_finer, "-", lw=2, label=ref.name)
        lo, hi = min(lo, ref.size_um.min()), max(hi, ref.size_um.max())
    for label, sz in libraries.items():
        d = np.sort(_check_sizes(sz))
        lo, hi = min(lo, d.min()), max(hi, d.max())
        grid = np.exp(np.linspace(math.log(d.min() * 0.8), math.log(d.max() * 1.25), 400))
        ax.semilogx(grid, percent_finer(d, grid, basis), "-", drawstyle="steps-post", label=f"{label} (n = {len(d)})")
    ax.set_xlim(lo * 0.7, hi * 1.4)
    ax.set_ylim(0, 100)
    ax.set_xlabel("grain size (um)")
    ax.set_ylabel(f"cumulative % finer (by {'mass' if basis == 'mass' else 'number'})")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=150)
    plt.close(fig)
    return p
