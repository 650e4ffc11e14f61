"""Settings of the morphology pipeline (Section 4): every choice the paper leaves open.

The module constants are the defaults (the paper's method where it states one, our choice where it does
not, each explained in ``docs/morphology.md``); :class:`MorphologyParams` bundles them for one run and
:meth:`MorphologyParams.preset` names the two supported combinations.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: Default rasterisation of BPM projections: pixels per equivalent-circle diameter D_2D (the paper:
#: "an average resolution of 900 pixels per grain diameter").
PX_PER_GRAIN: float = 900.0
#: LOWESS averaging distance as a fraction of D_2D (the paper: D_2D/2).  It is the arc length covered
#: by the ``frac * n`` nearest contour points used in each local fit: ``frac = 0.5 D_2D / perimeter``.
LOWESS_WINDOW_D2D: float = 0.5
#: Robustifying iterations of statsmodels ``lowess`` for the fitted surface.  0 = plain local-linear
#: fit (our choice).  statsmodels' default, 3, down-weights the corners of straight-sided grains as
#: outliers, so the fitted surface then follows the pixel staircase and chi_RH and chi_RD change with
#: the grain's rotation (the comparison is in docs/morphology.md).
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
