"""One grain out of an image (Section 4.1): read the file, threshold it, keep one hole-filled grain.

The paper photographs sand grains under a bright-field microscope; here any grayscale or binary image
works.  The result is the boolean mask that :mod:`jamjax.morphology.contour` outlines.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from scipy import ndimage

from jamjax.morphology.params import MIN_AREA_PX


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
