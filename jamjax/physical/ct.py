"""Micro-CT stacks to grain envelopes (Martin & Cooper 2025, Section 3.1).

Pipeline (the paper's, with scikit-image): threshold the greyscale stack (Otsu by default), Euclidean
distance transform of the material mask, local maxima of the distance with a minimum separation
(the paper: 9 voxels = 117 um at 13 um voxels), watershed of ``-distance`` from those markers inside the
mask, then each labelled grain is cut out as a *voxel envelope*: a cropped boolean mask with its voxel
size and origin. Grains cut by the volume border (touching any face of the stack) are dropped and
counted, as are fragments below ``min_grain_voxels``.

Envelope file format (``save_envelopes`` / ``load_envelopes``; one compressed ``.npz``)::

    format         str   "jamjax-envelopes-v1"
    voxel_size_um  float isotropic voxel edge length (um)
    n              int   number of envelopes
    labels         (n,) int64   watershed label of each grain in the source segmentation
    origins        (n, 3) int64 (z, y, x) index of mask[0, 0, 0] in the source stack
    mask_00000 ... (nz, ny, nx) bool, one per grain, axes (z, y, x); True = material

Memory (dtypes chosen to bound it): stack as read (uint8/uint16), float32 pre-smoothed image (freed
after thresholding), bool mask, float32 distance computed block-wise (exact, see ``distance_transform``),
int32 markers and labels. The peak is inside ``skimage.segmentation.watershed``, which copies the
image to float64 and pads all inputs; ``docs/physical-grains.md`` gives the measured bytes/voxel.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

#: Minimum separation of distance-transform peaks used by the paper (9 voxels at 13 um).
PAPER_MIN_SEPARATION_UM: float = 117.0
#: Voxel size of the paper's micro-CT stack (um).
PAPER_VOXEL_UM: float = 13.0
#: Gaussian pre-smoothing (voxels) before thresholding; the paper does not state one. 0 disables it.
DEFAULT_PRESMOOTH_SIGMA_VOX: float = 1.0
#: Labelled regions with fewer voxels are dropped as debris/noise (and counted).
DEFAULT_MIN_GRAIN_VOXELS: int = 27
#: Background components (pores) smaller than this inside the material mask are filled.
DEFAULT_MAX_PORE_VOXELS: int = 64
#: Block edge and halo (voxels) of the block-wise distance transform.
EDT_BLOCK_VOX: int = 128
EDT_HALO_VOX: int = 32
#: Stacks with at least this many voxels show a progress bar by default.
PROGRESS_AUTO_VOXELS: int = 20_000_000
ENVELOPE_FORMAT: str = "jamjax-envelopes-v1"

_TIFF_SUFFIXES = (".tif", ".tiff")
_UM_UNITS = {"um", "micron", "microns", "µm", "micrometer", "micrometre", "\\u00B5m"}


# ------------------------------------------------------------------------------------------------
# Stack input/output
# ------------------------------------------------------------------------------------------------
@dataclass
class CTStack:
    """A greyscale CT volume.

    Attributes
    ----------
    data : ndarray, shape (nz, ny, nx)
        Grey values (any real dtype; uint8/uint16 as read).
    voxel_size_um : float
        Isotropic voxel edge length in micrometres.
    source : str
        Where it was read from ("" for in-memory stacks).
    """

    data: np.ndarray
    voxel_size_um: float
    source: str = ""


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _check_voxel_size(voxel_size_um: float | None) -> float:
    if voxel_size_um is None:
        raise ValueError("voxel size unknown: pass voxel_size_um (CLI: --voxel-um), e.g. 13 for the paper")
    v = float(voxel_size_um)
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"voxel size must be a positive number of micrometres, got {voxel_size_um!r}")
    return v


def _voxel_size_from_tiff(path: Path) -> float | None:
    """Best-effort voxel size (um) from ImageJ/TIFF resolution tags; None if absent or ambiguous."""
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            tags = page.tags
            xres = tags.get("XResolution")
            if xres is None:
                return None
            num, den = xres.value
            if num == 0 or den == 0:
                return None
            px_per_unit = num / den
            ij = tif.imagej_metadata or {}
            unit = str(ij.get("unit", "")).strip().lower()
            if unit in _UM_UNITS:
                return 1.0 / px_per_unit
            if unit in ("mm", "millimeter", "millimetre"):
                return 1e3 / px_per_unit
            runit = tags.get("ResolutionUnit")
            if runit is not None and int(runit.value) == 3:  # centimetre
                return 1e4 / px_per_unit
    except Exception:  # unreadable metadata is not an error: the caller may pass the size
        return None
    return None


def _check_volume(data: np.ndarray, source: str) -> np.ndarray:
    if data.dtype == bool:
        data = data.astype(np.uint8)
    if not (np.issubdtype(data.dtype, np.integer) or np.issubdtype(data.dtype, np.floating)):
        raise ValueError(f"{source}: grey values must be real numbers, got dtype {data.dtype}")
    if data.ndim == 4 and data.shape[-1] in (3, 4):
        raise ValueError(f"{source}: colour (RGB/RGBA) stack of shape {data.shape}; convert to greyscale")
    if data.ndim > 3:
        squeezed = np.squeeze(data)
        if squeezed.ndim == 3:
            data = squeezed
    if data.ndim != 3:
        raise ValueError(
            f"{source}: need a 3D stack (z, y, x), got shape {data.shape}; for 2D slices pass their folder"
        )
    if min(data.shape) < 2:
        raise ValueError(f"{source}: stack of shape {data.shape} is too thin (need >= 2 voxels per axis)")
    if np.issubdtype(data.dtype, np.floating) and not np.all(np.isfinite(data)):
        raise ValueError(f"{source}: stack contains NaN or infinite values")
    if data.min() == data.max():
        raise ValueError(f"{source}: constant image (all voxels = {data.flat[0]}): nothing to segment")
    return data


def read_stack(path: str | Path, voxel_size_um: float | None = None, *, progress: bool = False) -> CTStack:
    """Read a CT stack: one 3D (multi-page) TIFF, or a folder of 2D TIFF slices.

    Parameters
    ----------
    path : str or Path
        A ``.tif``/``.tiff`` file holding a 3D stack, or a folder of 2D slices (sorted naturally, so
        ``slice_2.tif`` comes before ``slice_10.tif``).
    voxel_size_um : float, optional
        Isotropic voxel size (um). If omitted it is taken from ImageJ/TIFF resolution metadata
        (unit um/mm or centimetre resolution unit); otherwise a ``ValueError`` asks for it.
    progress : bool
        Show a rich progress bar while reading slices.

    Returns
    -------
    CTStack
        ``data`` of shape (nz, ny, nx) in the file's dtype.

    Raises
    ------
    ValueError
        Missing/unreadable file, no TIFFs in the folder, slices of different shapes, a stack that is
        not 3D, a constant image, or an unknown voxel size.
    """
    import tifffile

    p = Path(path)
    if not p.exists():
        raise ValueError(f"CT stack {p} does not exist")
    if p.is_dir():
        files = sorted(
            (f for f in p.iterdir() if f.suffix.lower() in _TIFF_SUFFIXES and f.is_file()),
            key=lambda f: _natural_key(f.name),
        )
        if not files:
            raise ValueError(f"folder {p} holds no .tif/.tiff slices")
        slices = []
        with _progress(progress) as prog:
            task = prog.add_task("reading slices", total=len(files)) if prog else None
            for f in files:
                try:
                    s = tifffile.imread(f)
                except Exception as exc:
                    raise ValueError(f"cannot read TIFF slice {f}: {exc}") from exc
                s = np.squeeze(s)
                if s.ndim != 2:
                    raise ValueError(f"slice {f} has shape {s.shape}; every file in a slice folder must be 2D")
                if slices and s.shape != slices[0].shape:
                    raise ValueError(f"slice {f} has shape {s.shape}, the first slice {slices[0].shape}")
                slices.append(s)
                if prog:
                    prog.advance(task)
        data = np.stack(slices)
        meta_vox = _voxel_size_from_tiff(files[0]) if voxel_size_um is None else None
    else:
        if p.suffix.lower() not in _TIFF_SUFFIXES:
            raise ValueError(f"{p}: expected a .tif/.tiff file or a folder of them")
        try:
            data = tifffile.imread(p)
        except Exception as exc:
            raise ValueError(f"cannot read TIFF stack {p}: {exc}") from exc
        meta_vox = _voxel_size_from_tiff(p) if voxel_size_um is None else None
    data = _check_volume(np.asarray(data), str(p))
    vox = _check_voxel_size(voxel_size_um if voxel_size_um is not None else meta_vox)
    return CTStack(data=data, voxel_size_um=vox, source=str(p))


def write_stack(path: str | Path, data: np.ndarray, voxel_size_um: float) -> Path:
    """Write a 3D stack as an ImageJ TIFF with its voxel size (um) in the resolution tags.

    ``read_stack`` recovers the voxel size from this file without ``voxel_size_um``.
    """
    import tifffile

    vox = _check_voxel_size(voxel_size_um)
    data = np.asarray(data)
    if data.ndim != 3:
        raise ValueError(f"write_stack needs a 3D array (z, y, x), got shape {data.shape}")
    if data.dtype not in (np.uint8, np.uint16, np.float32):
        raise ValueError(f"ImageJ TIFF supports uint8, uint16, float32; got {data.dtype} (cast first)")
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tifffile.imwrite(
        p, data, imagej=True, resolution=(1.0 / vox, 1.0 / vox), metadata={"spacing": vox, "unit": "um", "axes": "ZYX"}
    )
    return p


# ------------------------------------------------------------------------------------------------
# Envelopes
# ------------------------------------------------------------------------------------------------
@dataclass
class Envelope:
    """A grain envelope: the voxels of one segmented grain.

    Attributes
    ----------
    mask : ndarray of bool, shape (nz, ny, nx)
        Cropped material mask, axes (z, y, x), True inside the grain.
    voxel_size_um : float
        Isotropic voxel edge (um).
    origin : tuple of 3 int
        (z, y, x) index of ``mask[0, 0, 0]`` in the source stack.
    label : int
        Watershed label in the source segmentation (0 if none).
    """

    mask: np.ndarray
    voxel_size_um: float
    origin: tuple[int, int, int] = (0, 0, 0)
    label: int = 0

    def __post_init__(self) -> None:
        m = np.asarray(self.mask)
        if m.ndim != 3:
            raise ValueError(f"envelope mask must be 3D (z, y, x), got shape {m.shape}")
        if m.dtype != bool:
            m = m.astype(bool)
        if not m.any():
            raise ValueError("envelope mask is empty")
        self.mask = m
        self.voxel_size_um = _check_voxel_size(self.voxel_size_um)
        self.origin = tuple(int(o) for o in self.origin)  # type: ignore[assignment]

    @property
    def n_voxels(self) -> int:
        """Number of material voxels."""
        return int(np.count_nonzero(self.mask))

    @property
    def volume_um3(self) -> float:
        """Voxel-count volume (um^3)."""
        return self.n_voxels * self.voxel_size_um**3

    @property
    def equivalent_diameter_um(self) -> float:
        """Diameter of the sphere of equal volume (um)."""
        return float((6.0 * self.volume_um3 / math.pi) ** (1.0 / 3.0))

    @property
    def centroid_um(self) -> np.ndarray:
        """Centroid (z, y, x) in um, in the source stack frame (voxel centres at integer indices)."""
        idx = np.argwhere(self.mask).mean(axis=0) + np.asarray(self.origin)
        return idx * self.voxel_size_um


def voxel_envelopes(envelopes: Sequence[Envelope]) -> list:
    """Convert envelopes to :class:`jamjax.grains.VoxelEnvelope` (the carving input of the clumps stage).

    ``VoxelEnvelope(mask, voxel_size)`` receives the boolean mask and the voxel size in micrometres.
    Raises ``ValueError`` when :mod:`jamjax.grains` is not available yet.
    """
    try:
        from jamjax.grains import VoxelEnvelope
    except ImportError as exc:  # the clumps stage is developed separately
        raise ValueError(f"jamjax.grains.VoxelEnvelope is not available ({exc}); cannot carve envelopes") from exc
    return [VoxelEnvelope(mask=e.mask, voxel_size=e.voxel_size_um) for e in envelopes]


def bpm_library(
    envelopes: Sequence[Envelope],
    d_sp: float,
    out: str | Path | None = None,
    *,
    packing=None,
    seed: int = 0,
    progress: bool = False,
):
    """Carve CT envelopes into rigid BPM grains (Section 3.5): one grain per envelope, all carved from one
    jammed subparticle packing (``packing``; default: the engine's cached packing sized for ``d_sp``),
    each envelope scaled so that its equivalent-sphere diameter is ``1 / d_sp`` subparticle diameters.

    Returns the :class:`jamjax.grains.GrainLibrary` (saved to ``out`` when given).
    """
    from jamjax import grains as _g

    envs = list(envelopes)
    if not envs:
        raise ValueError("no envelopes to carve")
    vox = voxel_envelopes(envs)
    if packing is None:
        packing = _g.subparticle_packing(_g.default_packing_size(float(d_sp)), seed=seed, progress=progress)
    lib = _g.build_library(
        n_grains=len(vox), envelope=vox, d_sp=d_sp, surface="rough", seed=seed, packing=packing, progress=progress
    )
    if out is not None:
        lib.save(out)
    return lib


def save_envelopes(path: str | Path, envelopes: Sequence[Envelope]) -> Path:
    """Save envelopes to one compressed ``.npz`` (format in the module docstring).

    All envelopes must share one voxel size.
    """
    if len(envelopes) == 0:
        raise ValueError("no envelopes to save")
    vox = {round(e.voxel_size_um, 12) for e in envelopes}
    if len(vox) != 1:
        raise ValueError(f"envelopes have different voxel sizes {sorted(vox)}; save them separately")
    p = Path(path)
    if p.suffix != ".npz":
        p = p.with_suffix(".npz")
    p.parent.mkdir(parents=True, exist_ok=True)
    arrays = {f"mask_{i:05d}": e.mask for i, e in enumerate(envelopes)}
    np.savez_compressed(
        p,
        format=np.array(ENVELOPE_FORMAT),
        voxel_size_um=np.float64(envelopes[0].voxel_size_um),
        n=np.int64(len(envelopes)),
        labels=np.array([e.label for e in envelopes], dtype=np.int64),
        origins=np.array([e.origin for e in envelopes], dtype=np.int64).reshape(-1, 3),
        **arrays,
    )
    return p


def load_envelopes(path: str | Path) -> list[Envelope]:
    """Load envelopes written by :func:`save_envelopes`."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"envelope file {p} does not exist")
    with np.load(p, allow_pickle=False) as z:
        if "format" not in z or str(z["format"]) != ENVELOPE_FORMAT:
            raise ValueError(f"{p} is not a {ENVELOPE_FORMAT} file (missing/other 'format' entry)")
        n = int(z["n"])
        vox = float(z["voxel_size_um"])
        labels, origins = z["labels"], z["origins"]
        return [
            Envelope(mask=z[f"mask_{i:05d}"], voxel_size_um=vox, origin=tuple(origins[i]), label=int(labels[i]))
            for i in range(n)
        ]


# ------------------------------------------------------------------------------------------------
# Segmentation
# ------------------------------------------------------------------------------------------------
class _NoProgress:
    def __enter__(self):
        return None

    def __exit__(self, *exc):
        return False


def _progress(enabled: bool):
    if not enabled:
        return _NoProgress()
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
    )


def _blocks(shape: Sequence[int], block: int) -> Iterator[tuple[slice, ...]]:
    ranges = [range(0, n, block) for n in shape]
    for z in ranges[0]:
        for y in ranges[1]:
            for x in ranges[2]:
                yield tuple(slice(s, min(s + block, n)) for s, n in zip((z, y, x), shape))


def distance_transform(
    mask: np.ndarray, *, block: int = EDT_BLOCK_VOX, halo: int = EDT_HALO_VOX, progress=None
) -> np.ndarray:
    """Exact Euclidean distance transform (voxels) of a 3D bool mask, as float32, block by block.

    Each block is transformed with a halo of ``halo`` voxels. A core value ``d <= halo`` is exact
    (its nearest background voxel lies inside the haloed block); a block whose core exceeds the halo
    is recomputed with the halo doubled, so the result always equals
    ``scipy.ndimage.distance_transform_edt(mask)`` (distance to the nearest False voxel inside the
    array). Temporary memory is ~70 bytes per haloed block voxel instead of ~70 per stack voxel.

    Parameters
    ----------
    mask : ndarray of bool, shape (nz, ny, nx)
    block, halo : int
        Block edge and initial halo in voxels.
    progress : rich Progress or None

    Returns
    -------
    ndarray of float32, shape of ``mask``
    """
    from scipy import ndimage as ndi

    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 3:
        raise ValueError(f"distance_transform needs a 3D mask, got shape {mask.shape}")
    if block < 1 or halo < 1:
        raise ValueError("block and halo must be >= 1 voxel")
    out = np.zeros(mask.shape, dtype=np.float32)
    if all(n <= block + 2 * halo for n in mask.shape):
        out[...] = ndi.distance_transform_edt(mask)
        return out
    blocks = list(_blocks(mask.shape, block))
    task = progress.add_task("distance transform", total=len(blocks)) if progress else None
    for core in blocks:
        if mask[core].any():
            h = halo
            while True:
                ext = tuple(slice(max(c.start - h, 0), min(c.stop + h, n)) for c, n in zip(core, mask.shape))
                d = ndi.distance_transform_edt(mask[ext])
                inner = tuple(slice(c.start - e.start, c.stop - e.start) for c, e in zip(core, ext))
                dc = d[inner]
                whole = all(e.start == 0 and e.stop == n for e, n in zip(ext, mask.shape))
                if dc.max() <= h or whole:
                    out[core] = dc
                    break
                h *= 2
        if progress:
            progress.advance(task)
    return out


def otsu_threshold(image: np.ndarray, *, nbins: int = 256, slab: int = 32) -> float:
    """Otsu threshold of a 3D image from a histogram accumulated slab by slab (no full copy).

    Integer images with a range below ``nbins`` use one bin per grey level.
    """
    from skimage.filters import threshold_otsu

    lo, hi = float(image.min()), float(image.max())
    if lo == hi:
        raise ValueError("constant image: no threshold separates material from pores")
    if np.issubdtype(image.dtype, np.integer) and hi - lo + 1 <= nbins:
        edges = np.arange(lo - 0.5, hi + 1.5)
    else:
        edges = np.linspace(lo, hi, nbins + 1)
    counts = np.zeros(len(edges) - 1, dtype=np.int64)
    for z in range(0, image.shape[0], slab):
        counts += np.histogram(image[z : z + slab], bins=edges)[0]
    centers = 0.5 * (edges[:-1] + edges[1:])
    return float(threshold_otsu(hist=(counts, centers)))


@dataclass
class Segmentation:
    """Result of :func:`segment_stack`.

    Attributes
    ----------
    envelopes : list of Envelope
        Kept grains (not cut by the border, at least ``min_grain_voxels`` voxels).
    voxel_size_um : float
    threshold : float
        Grey-value threshold applied (to the pre-smoothed image).
    n_markers : int
        Distance-transform peaks = watershed labels.
    n_border : int
        Labels touching a face of the stack (cut grains), dropped.
    n_small : int
        Interior labels with fewer than ``min_grain_voxels`` voxels, dropped.
    labels : ndarray of int32 or None
        Watershed labels (0 = pore), full stack shape, all labels including dropped ones.
    params : dict
        The parameters used (for provenance).
    """

    envelopes: list[Envelope]
    voxel_size_um: float
    threshold: float
    n_markers: int
    n_border: int
    n_small: int
    labels: np.ndarray | None = None
    params: dict = field(default_factory=dict)

    @property
    def diameters_um(self) -> np.ndarray:
        """Sphere-volume equivalent diameter (um) of each kept grain."""
        return np.array([e.equivalent_diameter_um for e in self.envelopes])

    def summary(self) -> dict:
        """JSON-ready summary: counts and each grain's equivalent diameter (um)."""
        d = self.diameters_um
        return {
            "n_grains": len(self.envelopes),
            "n_markers": self.n_markers,
            "n_dropped_border": self.n_border,
            "n_dropped_small": self.n_small,
            "voxel_size_um": self.voxel_size_um,
            "threshold": self.threshold,
            "equivalent_diameter_um": [round(float(x), 3) for x in d],
            "mean_equivalent_diameter_um": float(d.mean()) if len(d) else None,
            "params": self.params,
        }


def segment_stack(
    stack: np.ndarray | CTStack,
    voxel_size_um: float | None = None,
    *,
    threshold: str | float = "otsu",
    grains_bright: bool = True,
    presmooth_sigma_vox: float = DEFAULT_PRESMOOTH_SIGMA_VOX,
    min_separation_um: float = PAPER_MIN_SEPARATION_UM,
    min_grain_voxels: int = DEFAULT_MIN_GRAIN_VOXELS,
    max_pore_voxels: int = DEFAULT_MAX_PORE_VOXELS,
    drop_border: bool = True,
    fill_holes: bool = True,
    keep_labels: bool = True,
    progress: bool | None = None,
) -> Segmentation:
    """Segment a CT stack into grain envelopes (Section 3.1: threshold, distance, peaks, watershed).

    Parameters
    ----------
    stack : ndarray (nz, ny, nx) or CTStack
        Greyscale volume.
    voxel_size_um : float, optional
        Voxel edge (um); taken from ``stack`` when it is a CTStack.
    threshold : "otsu" or float
        Otsu's threshold of the pre-smoothed image, or a grey value (in the stack's units).
    grains_bright : bool
        Material is brighter than pores (usual for CT); False inverts the comparison.
    presmooth_sigma_vox : float
        Gaussian sigma (voxels) applied before thresholding, against noise; 0 disables it.
    min_separation_um : float
        Minimum distance between distance-transform peaks (um); paper 117 um (9 voxels at 13 um).
        Converted to ``max(1, round(min_separation_um / voxel_size_um))`` voxels, Euclidean.
    min_grain_voxels : int
        Interior labels smaller than this are dropped and counted in ``n_small``.
    max_pore_voxels : int
        Enclosed pore components up to this size are filled in the material mask before the
        distance transform (0 disables).
    drop_border : bool
        Drop labels touching a face of the stack (cut by the field of view).
    fill_holes : bool
        Fill enclosed cavities of each envelope mask.
    keep_labels : bool
        Return the int32 label volume (4 bytes/voxel).
    progress : bool, optional
        Rich progress bar on stderr; default on for stacks of >= ``PROGRESS_AUTO_VOXELS`` voxels.

    Returns
    -------
    Segmentation
    """
    from scipy import ndimage as ndi
    from skimage.feature import peak_local_max
    from skimage.segmentation import watershed

    if isinstance(stack, CTStack):
        voxel_size_um = stack.voxel_size_um if voxel_size_um is None else voxel_size_um
        data = stack.data
    else:
        data = np.asarray(stack)
    vox = _check_voxel_size(voxel_size_um)
    data = _check_volume(data, "stack")
    if not (math.isfinite(min_separation_um) and min_separation_um > 0):
        raise ValueError(f"min_separation_um must be > 0, got {min_separation_um}")
    if presmooth_sigma_vox < 0 or not math.isfinite(presmooth_sigma_vox):
        raise ValueError(f"presmooth_sigma_vox must be >= 0, got {presmooth_sigma_vox}")
    if min_grain_voxels < 1:
        raise ValueError(f"min_grain_voxels must be >= 1, got {min_grain_voxels}")
    min_sep_vox = max(1, int(round(min_separation_um / vox)))
    if progress is None:
        progress = data.size >= PROGRESS_AUTO_VOXELS
    params = {
        "threshold": threshold,
        "grains_bright": grains_bright,
        "presmooth_sigma_vox": presmooth_sigma_vox,
        "min_separation_um": min_separation_um,
        "min_separation_vox": min_sep_vox,
        "min_grain_voxels": min_grain_voxels,
        "max_pore_voxels": max_pore_voxels,
        "drop_border": drop_border,
        "fill_holes": fill_holes,
    }

    with _progress(bool(progress)) as prog:
        stage = prog.add_task("segmenting", total=6) if prog else None

        def step(desc: str) -> None:
            if prog:
                prog.update(stage, description=desc)
                prog.advance(stage)

        # 1. threshold
        if presmooth_sigma_vox > 0:
            img = ndi.gaussian_filter(data, presmooth_sigma_vox, output=np.float32)
        else:
            img = data
        if isinstance(threshold, str):
            if threshold.lower() != "otsu":
                raise ValueError(f"threshold must be 'otsu' or a grey value, got {threshold!r}")
            t = otsu_threshold(img)
        else:
            t = float(threshold)
            if not math.isfinite(t):
                raise ValueError(f"threshold must be finite, got {threshold!r}")
        fg = img > t if grains_bright else img < t
        del img
        if not fg.any() or fg.all():
            raise ValueError(
                f"threshold {t:g} leaves {'no' if not fg.any() else 'only'} material voxels; "
                "check the threshold / grains_bright"
            )
        step("filling pores")
        if max_pore_voxels > 0:
            pores, npores = ndi.label(~fg, output=np.int32)
            if npores > 1:
                sizes = np.bincount(pores.ravel())
                small = sizes <= max_pore_voxels
                small[0] = False
                fg |= small[pores]
            del pores

        # crop to the bounding box of the material, remembering which faces are the stack's faces
        nz = [np.flatnonzero(fg.any(axis=tuple(a for a in range(3) if a != ax))) for ax in range(3)]
        crop = tuple(slice(int(i[0]), int(i[-1]) + 1) for i in nz)
        fgc = fg[crop]
        step("distance transform")
        dist = distance_transform(fgc, progress=prog)
        step("peaks")
        coords = peak_local_max(dist, min_distance=min_sep_vox, threshold_abs=0.5, exclude_border=False, p_norm=2)
        markers = np.zeros(fgc.shape, dtype=np.int32)
        markers[tuple(coords.T)] = np.arange(1, len(coords) + 1, dtype=np.int32)
        step("watershed")
        np.negative(dist, out=dist)
        lab_c = watershed(dist, markers, mask=fgc).astype(np.int32, copy=False)
        del dist, markers
        step("extracting envelopes")
        objects = ndi.find_objects(lab_c)
        envelopes: list[Envelope] = []
        n_border = n_small = 0
        offs = [c.start for c in crop]
        task = prog.add_task("envelopes", total=len(objects)) if prog else None
        for k, sl in enumerate(objects, start=1):
            if prog:
                prog.advance(task)
            if sl is None:
                continue
            glob = [slice(s.start + o, s.stop + o) for s, o in zip(sl, offs)]
            on_border = any(g.start == 0 or g.stop == n for g, n in zip(glob, data.shape))
            if drop_border and on_border:
                n_border += 1
                continue
            m = lab_c[sl] == k
            if fill_holes:
                m = ndi.binary_fill_holes(m)
            if np.count_nonzero(m) < min_grain_voxels:
                n_small += 1
                continue
            envelopes.append(Envelope(mask=m, voxel_size_um=vox, origin=tuple(g.start for g in glob), label=k))
        labels = None
        if keep_labels:
            labels = np.zeros(data.shape, dtype=np.int32)
            labels[crop] = lab_c
        del lab_c
        step("done")
    return Segmentation(
        envelopes=envelopes,
        voxel_size_um=vox,
        threshold=t,
        n_markers=len(coords),
        n_border=n_border,
        n_small=n_small,
        labels=labels,
        params=params,
    )


# ------------------------------------------------------------------------------------------------
# CT stack -> PSD-matched envelope library (Sections 3.1 and 3.5)
# ------------------------------------------------------------------------------------------------
def envelope_library(
    segmentation: Segmentation,
    reference,
    out_dir: str | Path,
    *,
    basis: str = "mass",
    target_rmse: float | None = None,
    sample_size: int | None = None,
    sample_trials: int = 1000,
    n_directions: int | None = None,
    seed: int = 0,
    min_grains: int = 10,
    extra_curves: dict | None = None,
) -> dict:
    """Sizes (eqn 4), greedy PSD match and 30-grain check of segmented envelopes; writes the outputs.

    Writes to ``out_dir``: ``envelopes_all.npz`` (every kept envelope), ``envelopes_selected.npz``
    (the PSD-matched subset, the input of the clumps stage's carving), ``psd.png`` (Fig. 1-like),
    ``library.json`` (the report returned here).

    Carving the selected envelopes into BPM grains (:func:`bpm_library`, ``jamjax.grains.build_grain`` at
    d_sp = 0.100 and 0.083) is a separate, slower step (``--d-sp`` in the CLI); ``report["bpm_library"]``
    says whether it was done.

    Parameters
    ----------
    segmentation : Segmentation
    reference : jamjax.physical.psd.ExperimentalPSD
        Target PSD (e.g. the laboratory curve read with :func:`jamjax.physical.psd.read_psd_csv`).
    basis : "mass" or "number"
        Basis of the library's cumulative curve.
    target_rmse, sample_size : float, int
        Defaults: the paper's 3 % and 30 grains (5 % check).
    min_grains : int
        The greedy removal keeps at least this many grains (capped at n - 1); samples are drawn with
        replacement, so a library may be smaller than ``sample_size``.
    """
    from jamjax.physical import psd as _psd

    envs = segmentation.envelopes
    if len(envs) < 2:
        raise ValueError(f"only {len(envs)} grain(s) segmented: need at least 2 for a PSD")
    target_rmse = _psd.PAPER_TARGET_RMSE if target_rmse is None else float(target_rmse)
    sample_size = _psd.PAPER_SAMPLE_SIZE if sample_size is None else int(sample_size)
    ndir = _psd.DEFAULT_N_DIRECTIONS if n_directions is None else int(n_directions)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sizes = [_psd.envelope_grain_size(e, ndir) for e in envs]
    d_g = np.array([s.d_g_um for s in sizes])
    match = _psd.greedy_psd_match(
        d_g, reference, target_rmse=target_rmse, basis=basis, min_grains=max(1, min(int(min_grains), len(d_g) - 1))
    )
    kept = match.kept
    check = _psd.sampling_check(d_g[kept], reference, n=sample_size, trials=sample_trials, basis=basis, seed=seed)
    save_envelopes(out / "envelopes_all.npz", envs)
    save_envelopes(out / "envelopes_selected.npz", [envs[i] for i in kept])
    curves = {"all envelopes": d_g, "PSD-matched": d_g[kept]}
    curves.update(extra_curves or {})
    _psd.plot_psd(out / "psd.png", [reference], curves, basis=basis, title="PSD: reference vs CT envelopes (eqn 4)")
    bpm = "not carved: rerun with --d-sp (jamjax.physical.ct.bpm_library) to carve envelopes_selected.npz"
    kept_set = set(kept.tolist())
    report = {
        "n_envelopes": len(envs),
        "n_selected": int(len(kept)),
        "voxel_size_um": segmentation.voxel_size_um,
        "basis": basis,
        "reference": reference.name,
        "rmse_initial_pct": match.rmse_initial,
        "rmse_final_pct": match.rmse,
        "target_rmse_pct": target_rmse,
        "converged": match.converged,
        "sampling_check": check.summary(),
        "selected_index": kept.tolist(),
        "grains": [
            {
                "label": e.label,
                "origin": list(e.origin),
                "d_g_um": s.d_g_um,
                "d_2d_um": s.d_2d_um,
                "feret_um": s.feret_um,
                "d_eq_um": s.d_eq_um,
                "selected": i in kept_set,
            }
            for i, (e, s) in enumerate(zip(envs, sizes))
        ],
        "segmentation": {k: v for k, v in segmentation.summary().items() if k != "equivalent_diameter_um"},
        "bpm_library": bpm,
        "files": {
            "envelopes_all": str(out / "envelopes_all.npz"),
            "envelopes_selected": str(out / "envelopes_selected.npz"),
            "psd_plot": str(out / "psd.png"),
        },
    }
    import json

    (out / "library.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    return report
