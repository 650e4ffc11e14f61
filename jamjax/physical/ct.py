"""Micro-CT stacks to grain envelopes (Martin & Cooper 2025, Section 3.1).

Pipeline (the paper's, with scikit-image): threshold the greyscale stack (Otsu by default), Euclidean
distance transform of the material mask, local maxima of the distance with a minimum separation
(the paper: 9 voxels = 117 um at 13 um voxels), watershed of ``-distance`` from those markers inside the
mask, then each labelled grain is cut out as a *voxel envelope*: a cropped boolean mask with its voxel
size and origin. Grains cut by the volume border (touching any face of the stack) are dropped and
counted, as are fragments below ``min_grain_voxels``.

Voxel size: segmentation works on cubic voxels (the distance transform and the peak separation are
isotropic). ``read_stack`` reads the three voxel edges from the file (OME ``PhysicalSize``, ImageJ
``unit``/``spacing`` with the resolution tags, or the TIFF ResolutionUnit) and refuses anisotropic
voxels unless asked to resample them, since a silent resample or an edge taken for all three axes would
change the grain sizes without the user knowing.

Picture: ``segmentation_figure`` draws one z slice (default the middle one) with the kept grains tinted
and every watershed label outlined, so grains dropped at the border or as debris are visible too.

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
import sys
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
#: Voxel edges (z, y, x) that agree within this relative tolerance are one isotropic size.
ISOTROPY_RTOL: float = 1e-3
#: Resolutions (pixels per inch) that image writers store when nothing was measured (screen defaults):
#: read as "no calibration" rather than as a 353 um or 265 um voxel.
_WRITER_DEFAULT_DPI = (72.0, 96.0)
_UNCALIBRATED_UNITS = {"", "pixel", "pixels", "px", "none", "reference frame"}
#: Micrometres per unit, keyed by the lower-cased spellings found in TIFF, ImageJ and OME metadata.
_UM_PER_UNIT: dict[str, float] = {
    **dict.fromkeys(("m", "meter", "metre", "meters", "metres"), 1e6),
    **dict.fromkeys(("cm", "centimeter", "centimetre", "centimeters", "centimetres"), 1e4),
    **dict.fromkeys(("mm", "millimeter", "millimetre", "millimeters", "millimetres"), 1e3),
    **dict.fromkeys(
        ("um", "µm", "μm", "\\u00b5m", "micron", "microns", "micrometer", "micrometre", "micrometers", "micrometres"),
        1.0,
    ),
    **dict.fromkeys(("nm", "nanometer", "nanometre", "nanometers", "nanometres"), 1e-3),
    **dict.fromkeys(("pm", "picometer", "picometre"), 1e-6),
    **dict.fromkeys(("å", "angstrom", "angstroms"), 1e-4),
    **dict.fromkeys(("in", "inch", "inches"), 25_400.0),
    **dict.fromkeys(("ft", "foot", "feet"), 304_800.0),
}
#: TIFF ResolutionUnit codes -> micrometres per unit (1 = NONE: no absolute unit).
_UM_PER_RESUNIT: dict[int, float | None] = {1: None, 2: 25_400.0, 3: 1e4, 4: 1e3, 5: 1.0}


class VoxelSizeError(ValueError):
    """The voxel size is unknown, anisotropic or contradicted by the caller: an option must be given or changed."""


# ------------------------------------------------------------------------------------------------
# Stack input/output
# ------------------------------------------------------------------------------------------------
@dataclass
class CTStack:
    """A greyscale CT volume.

    Attributes
    ----------
    data : ndarray, shape (nz, ny, nx)
        Grey values (any real dtype; uint8/uint16 as read, also after resampling).
    voxel_size_um : float
        Isotropic voxel edge length in micrometres.
    source : str
        Where it was read from ("" for in-memory stacks).
    file_voxel_zyx_um : tuple of 3 (float or None)
        Voxel edges (z, y, x) the file's metadata states (None where it states nothing).
    resampled_from_shape : tuple of 3 int or None
        Shape as stored in the file when ``data`` was resampled to isotropic voxels, else None.
    """

    data: np.ndarray
    voxel_size_um: float
    source: str = ""
    file_voxel_zyx_um: tuple = (None, None, None)
    resampled_from_shape: tuple | None = None


@dataclass(frozen=True)
class FileVoxelSize:
    """Voxel edges stated by a TIFF's metadata (:func:`voxel_size_from_tiff`).

    Attributes
    ----------
    z_um, y_um, x_um : float or None
        Edge lengths in micrometres; None where the file states nothing usable.
    source : str
        Which metadata they came from ("OME-XML PhysicalSizeX/Y/Z", "ImageJ metadata", "TIFF resolution tags",
        or "none").
    notes : tuple of str
        Why an edge is missing (quoted in error messages).
    """

    z_um: float | None
    y_um: float | None
    x_um: float | None
    source: str = "none"
    notes: tuple[str, ...] = ()

    @property
    def zyx_um(self) -> tuple[float | None, float | None, float | None]:
        return (self.z_um, self.y_um, self.x_um)


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _check_voxel_size(voxel_size_um: float | None) -> float:
    if voxel_size_um is None:
        raise VoxelSizeError("voxel size unknown: pass voxel_size_um (CLI: --voxel-um), e.g. 13 for the paper")
    v = float(voxel_size_um)
    if not math.isfinite(v) or v <= 0:
        raise VoxelSizeError(f"voxel size must be a positive number of micrometres, got {voxel_size_um!r}")
    return v


def _um_per_unit(unit, what: str, notes: list[str]) -> float | None:
    """Micrometres per ``unit``; None (with a note) when uncalibrated or not recognised."""
    u = str(unit).strip().lower() if unit is not None else ""
    if u in _UNCALIBRATED_UNITS:
        notes.append(f"{what} unit is {unit!r} (uncalibrated)")
        return None
    if u not in _UM_PER_UNIT:
        notes.append(f"{what} unit {unit!r} is not a length unit jamjax knows ({', '.join(sorted(_UM_PER_UNIT))})")
        return None
    return _UM_PER_UNIT[u]


def _edge_um(value, um_per_unit: float | None, what: str, notes: list[str]) -> float | None:
    if um_per_unit is None or value is None:
        return None
    try:
        v = float(value) * um_per_unit
    except (TypeError, ValueError):
        notes.append(f"{what} = {value!r} is not a number")
        return None
    if not math.isfinite(v) or v <= 0:
        notes.append(f"{what} = {value!r} is not a positive length")
        return None
    return v


def _ome_voxel_size(xml: str) -> FileVoxelSize:
    """PhysicalSizeX/Y/Z (+ units, default um as in the OME schema) of the first Pixels element."""
    from xml.etree import ElementTree

    notes: list[str] = []
    try:
        root = ElementTree.fromstring(xml)
    except ElementTree.ParseError as exc:
        return FileVoxelSize(None, None, None, "none", (f"OME-XML unreadable ({exc})",))
    pixels = next((e for e in root.iter() if e.tag.rsplit("}", 1)[-1] == "Pixels"), None)
    if pixels is None:
        return FileVoxelSize(None, None, None, "none", ("OME-XML has no Pixels element",))
    edges = {}
    for ax in "ZYX":
        value = pixels.get(f"PhysicalSize{ax}")
        if value is None:
            notes.append(f"OME PhysicalSize{ax} absent")
            edges[ax] = None
            continue
        unit = _um_per_unit(pixels.get(f"PhysicalSize{ax}Unit", "µm"), f"OME PhysicalSize{ax}", notes)
        edges[ax] = _edge_um(value, unit, f"OME PhysicalSize{ax}", notes)
    return FileVoxelSize(edges["Z"], edges["Y"], edges["X"], "OME-XML PhysicalSizeX/Y/Z", tuple(notes))


def _tags_voxel_size(tif) -> FileVoxelSize:
    """X/Y from the resolution tags (pixels per unit), z from ImageJ's ``spacing``, units from ImageJ or the tag."""
    page = tif.pages.first
    notes: list[str] = []
    ij = (tif.imagej_metadata or {}) if tif.is_imagej else {}
    tags = page.tags
    # a missing ResolutionUnit tag means inch (TIFF 6.0)
    resunit = int(tags["ResolutionUnit"].value) if "ResolutionUnit" in tags else 2
    tag_um = _UM_PER_RESUNIT.get(resunit)
    xres, yres = page.get_resolution()  # pixels per unit, as stored
    px_per_unit = {
        "x": float(xres) if "XResolution" in tags else None,
        "y": float(yres) if "YResolution" in tags else None,
    }
    ij_unit = ij.get("unit")
    if ij and ij_unit is not None:
        # ImageJ stores X/YResolution as pixels per its own unit and ignores ResolutionUnit unless inch/cm
        xy_um = _um_per_unit(ij_unit, "ImageJ", notes)
        if xy_um is not None and tag_um is not None and tag_um != xy_um:
            notes.append(f"ResolutionUnit ({tags['ResolutionUnit'].value!s}) contradicts the ImageJ unit {ij_unit!r}")
            xy_um = None
        y_um = _um_per_unit(ij["yunit"], "ImageJ yunit", notes) if "yunit" in ij else xy_um
        z_um = _um_per_unit(ij["zunit"], "ImageJ zunit", notes) if "zunit" in ij else xy_um
        source = "ImageJ metadata"
    else:
        # ImageJ without a unit of its own takes inch/cm from ResolutionUnit, for z as well
        xy_um = y_um = tag_um
        z_um = tag_um if ij else None
        source = "TIFF resolution tags"
        if tag_um is None:
            notes.append("ResolutionUnit is NONE and there is no ImageJ unit")
        elif resunit == 2 and px_per_unit["x"] in _WRITER_DEFAULT_DPI and px_per_unit["x"] == px_per_unit["y"]:
            notes.append(f"{px_per_unit['x']:g} dpi is an image writer's default, not a measured voxel size")
            xy_um = y_um = None
    edges = {}
    for ax, unit in (("x", xy_um), ("y", y_um)):
        ppu = px_per_unit[ax]
        if ppu is None:
            notes.append(f"no {ax.upper()}Resolution tag")
            edges[ax] = None
        elif not (math.isfinite(ppu) and ppu > 0):
            notes.append(f"{ax.upper()}Resolution is {ppu:g} pixels per unit")
            edges[ax] = None
        else:
            edges[ax] = _edge_um(1.0 / ppu, unit, f"{ax.upper()}Resolution", notes)
    if "spacing" in ij:
        if z_um is None:
            notes.append("ImageJ spacing has no length unit")
        edges["z"] = _edge_um(ij["spacing"], z_um, "ImageJ spacing", notes)
    else:
        edges["z"] = None
        notes.append("no z spacing (ImageJ 'spacing' absent)" if ij else "no z spacing (a plain TIFF has none)")
    if all(v is None for v in edges.values()):
        source = "none"
    return FileVoxelSize(edges["z"], edges["y"], edges["x"], source, tuple(notes))


def voxel_size_from_tiff(path: str | Path) -> FileVoxelSize:
    """Voxel edges (z, y, x) in um stated by a TIFF file's metadata.

    Read in this order: OME-XML ``PhysicalSizeX/Y/Z`` (with their units) when the file is OME-TIFF and
    states any of them; otherwise the X/YResolution tags (pixels per unit, via ``TiffPage.get_resolution``)
    with the ImageJ ``unit`` (``yunit``/``zunit`` where given) or else the TIFF ResolutionUnit, and the
    ImageJ ``spacing`` for z. Edges the file does not state are None, with the reason in ``notes``
    (uncalibrated ImageJ unit, ResolutionUnit NONE, a 72/96 dpi writer default, no z spacing...).

    Raises ``ValueError`` when the file cannot be opened as a TIFF.
    """
    import tifffile

    p = Path(path)
    try:
        with tifffile.TiffFile(p) as tif:
            return _voxel_size_of(tif)
    except (OSError, tifffile.TiffFileError) as exc:
        raise ValueError(f"cannot read TIFF metadata of {p}: {exc}") from exc


def _voxel_size_of(tif) -> FileVoxelSize:
    if tif.is_ome and tif.ome_metadata:
        ome = _ome_voxel_size(tif.ome_metadata)
        if any(v is not None for v in ome.zyx_um):
            return ome
        tags = _tags_voxel_size(tif)
        return FileVoxelSize(tags.z_um, tags.y_um, tags.x_um, tags.source, ome.notes + tags.notes)
    return _tags_voxel_size(tif)


def _fmt_zyx(zyx) -> str:
    return "(z, y, x) = (" + ", ".join("?" if v is None else f"{v:.6g}" for v in zyx) + ") um"


def _resolve_voxel_size(
    fv: FileVoxelSize, voxel_size_um: float | None, resample: bool, where: str, rtol: float
) -> tuple[float, bool]:
    """The cubic voxel edge to use and whether the stack must be resampled to it (rules in ``read_stack``)."""
    known = [v for v in fv.zyx_um if v is not None]
    anisotropic = len(known) >= 2 and max(known) > min(known) * (1.0 + rtol)
    why = f" ({'; '.join(fv.notes)})" if fv.notes else ""
    stated = f"{where}: the {fv.source} give voxel edges {_fmt_zyx(fv.zyx_um)}"
    if anisotropic:
        if voxel_size_um is not None:
            raise VoxelSizeError(
                f"{stated}, not cubic; voxel_size_um (CLI: --voxel-um) sets one edge for all three axes and "
                "cannot override that. Drop it and pass resample_isotropic=True (CLI: --resample-isotropic) to "
                "resample to cubic voxels of the smallest edge, or correct the file's metadata"
            )
        if len(known) < 3:
            raise VoxelSizeError(
                f"{stated}: not cubic, and an edge is unknown{why}, so the stack cannot be resampled to cubic "
                "voxels either; correct the file's metadata"
            )
        target = min(known)
        if not resample:
            raise VoxelSizeError(
                f"{stated}, not cubic, and segmentation needs cubic voxels. Pass resample_isotropic=True "
                f"(CLI: --resample-isotropic) to resample the stack to {target:.6g} um voxels (trilinear "
                "interpolation), or correct the file's metadata"
            )
        return target, True
    if voxel_size_um is not None:
        v = _check_voxel_size(voxel_size_um)
        if known and abs(v - known[0]) > rtol * known[0]:
            print(f"jamjax: {stated}; using the {v:g} um given instead", file=sys.stderr)
        return v, False
    if not known:
        raise VoxelSizeError(
            f"{where}: voxel size unknown, the file states none{why}: pass voxel_size_um (CLI: --voxel-um), "
            "e.g. 13 for the paper"
        )
    if len(known) < 3:
        raise VoxelSizeError(
            f"{stated}{why}; if the voxels are cubic pass voxel_size_um={known[0]:.6g} (CLI: --voxel-um {known[0]:.6g})"
        )
    return _check_voxel_size(fv.x_um), False


def resample_to_isotropic(data: np.ndarray, voxel_zyx_um: Sequence[float], voxel_size_um: float | None = None):
    """Resample a (z, y, x) stack with voxel edges ``voxel_zyx_um`` to cubic voxels of ``voxel_size_um``.

    Default target: the smallest edge (no axis loses resolution). Output voxel ``j`` along an axis of edge
    ``s`` samples the input at index ``j * voxel_size_um / s`` (first voxel centres coincide), so the
    output spacing is exact and the extent is that of the input, rounded down to a whole voxel. Trilinear
    interpolation (``scipy.ndimage.affine_transform``, order 1): it cannot overshoot the grey range, unlike
    a cubic spline next to sharp grain edges. Integer data are rounded back to their dtype.

    Returns ``(resampled array, voxel_size_um)``.
    """
    from scipy import ndimage as ndi

    data = np.asarray(data)
    zyx = [float(v) for v in voxel_zyx_um]
    if data.ndim != 3 or len(zyx) != 3 or not all(math.isfinite(v) and v > 0 for v in zyx):
        raise ValueError(f"need a 3D stack and three positive voxel edges, got shape {data.shape} and {voxel_zyx_um}")
    t = min(zyx) if voxel_size_um is None else _check_voxel_size(voxel_size_um)
    step = [t / s for s in zyx]  # input index per output index
    shape = tuple(int(math.floor((n - 1) / f + 1e-9)) + 1 for n, f in zip(data.shape, step))
    out = ndi.affine_transform(
        data, step, output_shape=shape, order=1, mode="nearest", output=np.float32, prefilter=False
    )
    if np.issubdtype(data.dtype, np.integer):
        info = np.iinfo(data.dtype)
        out = np.clip(np.rint(out), info.min, info.max).astype(data.dtype)
    elif out.dtype != data.dtype:
        out = out.astype(data.dtype)
    return out, t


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


def read_stack(
    path: str | Path,
    voxel_size_um: float | None = None,
    *,
    resample_isotropic: bool = False,
    isotropy_rtol: float = ISOTROPY_RTOL,
    progress: bool = False,
) -> CTStack:
    """Read a CT stack: one 3D (multi-page) TIFF, or a folder of 2D TIFF slices.

    The voxel edges (z, y, x) come from the file (:func:`voxel_size_from_tiff`: OME ``PhysicalSize``,
    ImageJ ``unit``/``spacing`` with the X/YResolution tags, or the TIFF ResolutionUnit; units converted
    to um). For a folder they are those of the first slice, whose z spacing is usually absent.

    * Edges equal within ``isotropy_rtol``: that is the voxel size.
    * Edges that differ: ``VoxelSizeError`` naming them, unless ``resample_isotropic`` is set, which
      resamples the stack (:func:`resample_to_isotropic`, trilinear) to cubic voxels of the smallest edge and
      says so on stderr. Refusing is the default because resampling changes the grey values near grain
      edges and so the segmented grain sizes; the caller should know it happened.
    * ``voxel_size_um`` given: used as the (cubic) voxel edge, overriding an isotropic size in the file
      (a line on stderr says so when they differ) or standing in for a missing one; it cannot declare
      anisotropic voxels cubic (``VoxelSizeError``).

    Parameters
    ----------
    path : str or Path
        A ``.tif``/``.tiff`` file holding a 3D stack, or a folder of 2D slices (sorted naturally, so
        ``slice_2.tif`` comes before ``slice_10.tif``).
    voxel_size_um : float, optional
        Cubic voxel edge (um); default: from the file's metadata.
    resample_isotropic : bool
        Resample anisotropic voxels to cubic ones instead of refusing them.
    isotropy_rtol : float
        Relative tolerance within which the three edges count as equal.
    progress : bool
        Show a rich progress bar (stderr) while reading slices.

    Returns
    -------
    CTStack
        ``data`` of shape (nz, ny, nx) in the file's dtype (the resampled shape when resampled).

    Raises
    ------
    VoxelSizeError
        Voxel size unknown, anisotropic without ``resample_isotropic``, or ``voxel_size_um`` given for
        anisotropic voxels (a ``ValueError``: the caller must pass or change an option).
    ValueError
        Missing/unreadable file, no TIFFs in the folder, slices of different shapes, a stack that is
        not 3D or a constant image.
    """
    import tifffile

    if not (math.isfinite(isotropy_rtol) and 0 <= isotropy_rtol < 1):
        raise ValueError(f"isotropy_rtol must be in [0, 1), got {isotropy_rtol!r}")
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
        fv = voxel_size_from_tiff(files[0])
    else:
        if p.suffix.lower() not in _TIFF_SUFFIXES:
            raise ValueError(f"{p}: expected a .tif/.tiff file or a folder of them")
        try:
            with tifffile.TiffFile(p) as tif:
                data = tif.asarray()
                fv = _voxel_size_of(tif)
        except Exception as exc:
            raise ValueError(f"cannot read TIFF stack {p}: {exc}") from exc
    data = _check_volume(np.asarray(data), str(p))
    vox, resample = _resolve_voxel_size(fv, voxel_size_um, resample_isotropic, str(p), isotropy_rtol)
    stored_shape = None
    if resample:
        stored_shape = tuple(data.shape)
        data, vox = resample_to_isotropic(data, fv.zyx_um, vox)
        print(
            f"jamjax: {p}: the {fv.source} give voxel edges {_fmt_zyx(fv.zyx_um)}; resampled (trilinear) to cubic "
            f"{vox:.6g} um voxels: shape {stored_shape} -> {tuple(data.shape)}",
            file=sys.stderr,
        )
    return CTStack(
        data=data, voxel_size_um=vox, source=str(p), file_voxel_zyx_um=fv.zyx_um, resampled_from_shape=stored_shape
    )


def write_stack(path: str | Path, data: np.ndarray, voxel_size_um: float) -> Path:
    """Write a 3D stack as an ImageJ TIFF with cubic voxels of ``voxel_size_um``.

    X/YResolution hold pixels per micrometre with ResolutionUnit = micrometre, and the ImageJ description
    holds ``unit=um`` and ``spacing`` (the z edge), the convention ImageJ/Fiji read (ImageJ takes the unit
    from its description and ignores a ResolutionUnit other than inch/cm). :func:`read_stack` recovers
    the voxel size from this file without ``voxel_size_um``.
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
        p,
        data,
        imagej=True,
        resolution=(1.0 / vox, 1.0 / vox),
        resolutionunit=tifffile.RESUNIT.MICROMETER,
        metadata={"spacing": vox, "unit": "um", "axes": "ZYX"},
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
    from rich.progress import BarColumn, TextColumn, TimeElapsedColumn

    from jamjax._progress import progress_bar

    return progress_bar(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeElapsedColumn(),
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
# Picture of a segmentation
# ------------------------------------------------------------------------------------------------
#: Colour of label boundaries in :func:`slice_overlay` (RGB in [0, 1]).
BOUNDARY_RGB: tuple[float, float, float] = (1.0, 0.85, 0.0)


def slice_overlay(
    grey: np.ndarray, labels: np.ndarray, kept_labels: Sequence[int] | None = None, *, alpha: float = 0.35
) -> np.ndarray:
    """RGB picture of one slice: grey values with the kept grains tinted and every label's boundary drawn.

    Parameters
    ----------
    grey : ndarray (ny, nx)
        Grey values; shown stretched between their 0.5th and 99.5th percentiles.
    labels : ndarray of int (ny, nx)
        Watershed labels of the slice (0 = pore).
    kept_labels : sequence of int, optional
        Labels to tint (the kept grains); default every label. Boundaries are drawn for every label, so
        grains dropped as cut by the border or too small show as outlines only.
    alpha : float
        Opacity of the tint.

    Returns
    -------
    ndarray of float (ny, nx, 3) in [0, 1]
    """
    from skimage.color import label2rgb
    from skimage.segmentation import find_boundaries

    g = np.asarray(grey, dtype=float)
    lab = np.asarray(labels)
    if g.ndim != 2 or lab.shape != g.shape:
        raise ValueError(f"need a 2D slice and labels of its shape, got {g.shape} and {lab.shape}")
    lo, hi = np.percentile(g, [0.5, 99.5])
    g = np.clip((g - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(g)
    lab = lab.astype(np.int64, copy=False)
    tinted = lab if kept_labels is None else np.where(np.isin(lab, np.asarray(list(kept_labels), int)), lab, 0)
    if tinted.any():
        rgb = label2rgb(tinted, image=g, alpha=alpha, bg_label=0, bg_color=None, kind="overlay")
    else:
        rgb = np.repeat(g[..., None], 3, axis=-1)
    rgb[find_boundaries(lab, mode="inner")] = BOUNDARY_RGB
    return rgb


def segmentation_figure(
    path: str | Path, image: np.ndarray | CTStack, segmentation: Segmentation, *, z: int | None = None
) -> Path:
    """PNG of one z slice (default the middle one) with the segmentation overlaid (:func:`slice_overlay`).

    Titled with the number of kept grains, the voxel size and the slice; axes in um. ``image`` is the stack
    that was segmented (same shape as ``segmentation.labels``, so segment with ``keep_labels=True``).
    """
    from jamjax.physical import _plot

    data = image.data if isinstance(image, CTStack) else np.asarray(image)
    labels = segmentation.labels
    if labels is None:
        raise ValueError("the segmentation holds no label volume: segment with keep_labels=True to draw it")
    if data.shape != labels.shape:
        raise ValueError(f"stack shape {data.shape} differs from the label volume's {labels.shape}")
    nz, ny, nx = data.shape
    z = nz // 2 if z is None else int(z)
    if not 0 <= z < nz:
        raise ValueError(f"slice z = {z} is outside the stack (0..{nz - 1})")
    vox = segmentation.voxel_size_um
    rgb = slice_overlay(data[z], labels[z], [e.label for e in segmentation.envelopes])
    fig = _plot.agg_figure(_plot.FIGURE_WIDTH_IN, _plot.figure_height_in(ny, nx))
    ax = fig.subplots()
    ax.imshow(rgb, extent=(0.0, nx * vox, ny * vox, 0.0), interpolation="nearest")
    ax.set_xlabel("x (um)")
    ax.set_ylabel("y (um)")
    ax.set_title(
        f"{len(segmentation.envelopes)} grains, voxel {vox:.4g} um; slice z = {z} of {nz} ({z * vox:.0f} um)\n"
        "tinted: kept grains; outlined only: dropped (cut by the border, or small)",
        fontsize=9,
    )
    fig.tight_layout()
    return _plot.save_png(fig, path)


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
