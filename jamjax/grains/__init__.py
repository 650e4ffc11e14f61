"""BPM grains as rigid clumps of subparticles (Martin & Cooper 2025, Sections 3.3-3.5, eqn (3)).

The flow is ``packing -> carve (envelope) -> [smooth] -> Grain -> GrainLibrary``:

1. :func:`subparticle_packing`: a periodic packing of frictionless monodisperse spheres jammed by
   :class:`jamjax.engine.engine.Engine` (``mu = 0``), cached on disk under ``$JAMJAX_CACHE/packings``
   (default ``./cache/packings``), one file per ``(n, seed)``.
2. Envelopes (:class:`SphereEnvelope`, :class:`VoxelEnvelope`, :class:`SDFEnvelope`) decide which
   subparticle centres lie inside; carving tiles the periodic box so an envelope larger than the
   box is still filled (the tiled images then repeat with the box period).
3. Smooth grains (``surface="smooth"``): :func:`smooth_with_wall`, a damped oscillation of a
   spherical wall of stiffness ``E`` around the carved subparticles (Section 3.3, after Clemmer et
   al. 2024), then ``phi_G`` by Monte Carlo (10^6 points in the envelope sphere).
4. :class:`Grain`: body-frame offsets about the centre of mass in the principal frame, mass,
   principal inertia (computed here, not with jax-md's ``point_union_shape``), ``phi_G``, the
   exposed subparticles and provenance; :class:`GrainLibrary` saves/loads them to one ``.npz``.

Units: lengths in subparticle diameters, masses in subparticle masses (each subparticle has mass 1
and diameter 1, overlaps are not subtracted), as everywhere in :mod:`jamjax.engine.units`.
``d_sp`` is the ratio subparticle diameter / grain diameter (Table 2), so a sphere grain has
diameter ``D = 1 / d_sp`` subparticle diameters. ``docs/grains.md`` documents every rule.
"""

from __future__ import annotations

from jamjax._lazy import lazy_exports
from jamjax.grains.bonds import bpm_bonds, packing_bonds
from jamjax.grains.carve import (
    WALL_FRACTION,
    Envelope,
    SDFEnvelope,
    SphereEnvelope,
    VoxelEnvelope,
    carve,
    monte_carlo_phi,
    smooth_with_wall,
    wall_amplitude,
)
from jamjax.grains.library import LIBRARY_FORMAT, Grain, GrainLibrary, build_grain, build_library, exposed_mask
from jamjax.grains.packing import (
    V_SP,
    Packing,
    check_dsp,
    default_packing_size,
    lattice_packing,
    packing_cache_path,
    packing_protocol,
    subparticle_packing,
)

# jamming a library needs the engine (jax-md): imported on first use, so carving and loading stay light
_JAM = ["select_grains", "default_realizations", "library_engine", "grain_engine", "jam_library", "jam_library_sweep",
        "library_jam_function"]  # fmt: skip
__getattr__, _dir = lazy_exports(__name__, dict.fromkeys(_JAM, "jamjax.grains.jam"))

__all__ = [
    "Packing",
    "subparticle_packing",
    "default_packing_size",
    "lattice_packing",
    "check_dsp",
    "packing_protocol",
    "packing_cache_path",
    "V_SP",
    "SphereEnvelope",
    "VoxelEnvelope",
    "SDFEnvelope",
    "Envelope",
    "carve",
    "smooth_with_wall",
    "wall_amplitude",
    "WALL_FRACTION",
    "monte_carlo_phi",
    "exposed_mask",
    "Grain",
    "GrainLibrary",
    "build_grain",
    "build_library",
    "LIBRARY_FORMAT",
    "bpm_bonds",
    "packing_bonds",
    *_JAM,
]
