"""The compression engine (Sections 3.2, 5): frictional Hertz spheres and rigid clumps jammed isostatically.

* :mod:`~jamjax.engine.units`: SI <-> reduced units, the paper's constants;
* :mod:`~jamjax.engine.contact`: the contact law of eqns (1)-(2) per pair, :class:`ContactParams`;
* :mod:`~jamjax.engine.config`: :class:`System`, :class:`Protocol` (its presets), :class:`Effects`;
* :mod:`~jamjax.engine.bodies`: the :class:`BodyModel` contract and :class:`SphereModel`;
  :mod:`~jamjax.engine.clumps`: :class:`ClumpModel`, rigid grains;
* :mod:`~jamjax.engine.pairs`: forces over a neighbour list, the kernel choice;
  :mod:`~jamjax.engine.native`: the C++ pair kernel (XLA FFI);
* :mod:`~jamjax.engine.controller`: the pressure controller;
* :mod:`~jamjax.engine.engine`: :class:`Engine`, :func:`jam`, :func:`jam_sweep`;
  :mod:`~jamjax.engine.result`: :class:`JamResult`;
* :mod:`~jamjax.engine.parallel`: jobs spread over worker processes (every core busy);
  :mod:`~jamjax.engine.devices`: a batch spread over devices;
* :mod:`~jamjax.engine.sensitivity`: gradients over short horizons through the engine;
* :mod:`~jamjax.engine.io`, :mod:`~jamjax.engine.figures`: packings to files, a jam's history plotted.

Names are imported on first use, so ``import jamjax.engine`` stays cheap.
"""

from __future__ import annotations

from jamjax._lazy import lazy_exports

_EXPORTS = {
    "System": "jamjax.engine.config",
    "Protocol": "jamjax.engine.config",
    "Effects": "jamjax.engine.config",
    "FLOAT32_KE_FLOOR": "jamjax.engine.config",
    "ContactParams": "jamjax.engine.contact",
    "PaperSI": "jamjax.engine.units",
    "ReducedUnits": "jamjax.engine.units",
    "PAPER": "jamjax.engine.units",
    "BodyModel": "jamjax.engine.bodies",
    "SphereModel": "jamjax.engine.bodies",
    "random_insertion": "jamjax.engine.bodies",
    "ClumpModel": "jamjax.engine.clumps",
    "contact_forces": "jamjax.engine.pairs",
    "Engine": "jamjax.engine.engine",
    "JamState": "jamjax.engine.engine",
    "StepParams": "jamjax.engine.engine",
    "jam": "jamjax.engine.engine",
    "jam_sweep": "jamjax.engine.engine",
    "JamResult": "jamjax.engine.result",
    "horizon_sensitivity": "jamjax.engine.sensitivity",
    "rollout": "jamjax.engine.sensitivity",
    "Sensitivity": "jamjax.engine.sensitivity",
    "LaneState": "jamjax.engine.sensitivity",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = list(_EXPORTS)
