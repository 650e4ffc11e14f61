"""jamjax: differentiable jamming of granular materials (Martin & Cooper, Soft Matter 2025).

The public API, by room (each a subpackage; names are imported on first use, so ``import jamjax``
is cheap and has no side effects):

* :mod:`jamjax.engine`: the compression engine;
* :mod:`jamjax.grains`: BPM grains carved from subparticle packings, grain libraries;
* :mod:`jamjax.morphology`: sphericity, roundness, roughness;
* :mod:`jamjax.calibration`: the dataset, the regressions and the effective friction;
* :mod:`jamjax.physical`: micro-CT, PSD matching, lab bulk density;
* :mod:`jamjax.lammps`: export to LAMMPS and the side-by-side runner;
* :mod:`jamjax.workflows`: studies and provenance.
"""

from __future__ import annotations

from jamjax._lazy import lazy_exports

__version__ = "0.1.0"

_EXPORTS = {
    "System": "jamjax.engine",
    "Protocol": "jamjax.engine",
    "Engine": "jamjax.engine",
    "JamResult": "jamjax.engine",
    "jam": "jamjax.engine",
    "jam_sweep": "jamjax.engine",
    "ReducedUnits": "jamjax.engine",
    "Grain": "jamjax.grains",
    "GrainLibrary": "jamjax.grains",
    "build_grain": "jamjax.grains",
    "build_library": "jamjax.grains",
    "jam_library": "jamjax.grains",
    "jam_library_sweep": "jamjax.grains",
    "measure_image": "jamjax.morphology",
    "measure_library": "jamjax.morphology",
    "calibrate": "jamjax.calibration",
    "load_dataset": "jamjax.calibration",
    "run_study": "jamjax.workflows",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = [*_EXPORTS, "__version__"]
