"""BPM grains as 2D images (Section 4.1): project the sphere centres, rasterise, measure.

A bonded-particle-model grain is a clump of equal spheres.  It is viewed along the normal of its plane of
maximum cross-sectional area (the least principal axis, or a scan of directions), the union of the
projected discs is rasterised at about 900 px per grain diameter like the paper's images, and the mask
goes through :func:`jamjax.morphology.descriptors.measure_mask`.  :func:`measure_library` does every grain
of a library and summarises them like Tables 3-5.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from jamjax.morphology.descriptors import Morphology, measure_mask
from jamjax.morphology.params import PX_PER_GRAIN, MorphologyParams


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
        from jamjax._progress import track

        it = track(grains, "morphology")
    out = [
        measure_grain(g, px_per_grain=px_per_grain, px_per_dsp=px_per_dsp, orientation=orientation, params=params)
        for g in it
    ]
    return LibraryMorphology(out)
