"""Grain morphology (Section 4): sphericity, roundness and roughness of a grain image or of BPM grains.

Image I/O and segmentation of one grain, contour geometry, the three descriptors and a Fig. 10-style
overlay; BPM grains are projected onto a plane and rasterised first.
"""
from __future__ import annotations

from jamjax.morphology.measure import PX_PER_GRAIN, LOWESS_WINDOW_D2D, LOWESS_IT, LOWESS_SPACING_PX, LOWESS_MAX_POINTS, LOWESS_DELTA_PX, ROUGHNESS_NORM, CORNER_WINDOW_D2D, WADELL_CORNER_WINDOW_D2D, WADELL_CORNER_IT, PRESETS, CORNER_TOL_PX, CORNER_FACTOR, MIN_CORNER_POINTS, CORNER_FIT_POINTS, CORNER_LOOKAHEAD, MIN_AREA_PX, MIN_D2D_PX, MorphologyParams, Circle, Morphology, GrainProjection, LibraryMorphology, BPMGrain, library_grains, load_library, load_image, binarize, grain_mask, outer_contour, polygon_area_centroid, min_enclosing_circle, max_inscribed_circle, fit_circle, principal_axes, max_area_axes, rasterize_discs, project_grain, measure_contour, measure_mask, measure_image, measure_grain, measure_library, plot_morphology

__all__ = ["PX_PER_GRAIN", "LOWESS_WINDOW_D2D", "LOWESS_IT", "LOWESS_SPACING_PX", "LOWESS_MAX_POINTS", "LOWESS_DELTA_PX", "ROUGHNESS_NORM", "CORNER_WINDOW_D2D", "WADELL_CORNER_WINDOW_D2D", "WADELL_CORNER_IT", "PRESETS", "CORNER_TOL_PX", "CORNER_FACTOR", "MIN_CORNER_POINTS", "CORNER_FIT_POINTS", "CORNER_LOOKAHEAD", "MIN_AREA_PX", "MIN_D2D_PX", "MorphologyParams", "Circle", "Morphology", "GrainProjection", "LibraryMorphology", "BPMGrain", "library_grains", "load_library", "load_image", "binarize", "grain_mask", "outer_contour", "polygon_area_centroid", "min_enclosing_circle", "max_inscribed_circle", "fit_circle", "principal_axes", "max_area_axes", "rasterize_discs", "project_grain", "measure_contour", "measure_mask", "measure_image", "measure_grain", "measure_library", "plot_morphology"]
