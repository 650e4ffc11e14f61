"""Grain morphology (Section 4): sphericity, roundness and roughness of a grain image or of BPM grains.

A newcomer can read the modules in pipeline order:

* :mod:`~jamjax.morphology.params`: the settings, every choice the paper leaves open, and the presets;
* :mod:`~jamjax.morphology.image`: read an image, threshold it, keep one hole-filled grain (4.1);
* :mod:`~jamjax.morphology.contour`: the grain outline, its area and centroid, inscribed and fitted circles;
* :mod:`~jamjax.morphology.enclosing`: the minimum enclosing circle (sphericity, 4.3);
* :mod:`~jamjax.morphology.corners`: key points and corner circles (roundness, 4.4);
* :mod:`~jamjax.morphology.descriptors`: the pipeline, LOWESS roughness (4.2), the :class:`Morphology` result;
* :mod:`~jamjax.morphology.bpm`: BPM grains projected and rasterised (4.1), whole libraries (Tables 3-5);
* :mod:`~jamjax.morphology.figure`: a Fig. 10-style overlay.

The names below are the public API; import them from ``jamjax.morphology``.
"""

from __future__ import annotations

from jamjax.morphology.bpm import (
    BPMGrain,
    GrainProjection,
    LibraryMorphology,
    library_grains,
    load_library,
    max_area_axes,
    measure_grain,
    measure_library,
    principal_axes,
    project_grain,
    rasterize_discs,
)
from jamjax.morphology.contour import (
    Circle,
    fit_circle,
    max_inscribed_circle,
    outer_contour,
    polygon_area_centroid,
)
from jamjax.morphology.descriptors import (
    Morphology,
    measure_contour,
    measure_image,
    measure_mask,
)
from jamjax.morphology.enclosing import (
    ENCLOSING_TOL_PX,
    ENCLOSING_TOL_REL,
    enclosing_circle_defect,
    min_enclosing_circle,
    welzl_circle,
)
from jamjax.morphology.figure import (
    plot_morphology,
)
from jamjax.morphology.image import (
    binarize,
    grain_mask,
    load_image,
)
from jamjax.morphology.params import (
    CORNER_FACTOR,
    CORNER_FIT_POINTS,
    CORNER_LOOKAHEAD,
    CORNER_TOL_PX,
    CORNER_WINDOW_D2D,
    LOWESS_DELTA_PX,
    LOWESS_IT,
    LOWESS_MAX_POINTS,
    LOWESS_SPACING_PX,
    LOWESS_WINDOW_D2D,
    MIN_AREA_PX,
    MIN_CORNER_POINTS,
    MIN_D2D_PX,
    PRESETS,
    PX_PER_GRAIN,
    ROUGHNESS_NORM,
    WADELL_CORNER_IT,
    WADELL_CORNER_WINDOW_D2D,
    MorphologyParams,
)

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
    "ENCLOSING_TOL_PX",
    "ENCLOSING_TOL_REL",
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
    "welzl_circle",
    "enclosing_circle_defect",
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
