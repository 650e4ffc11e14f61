"""The compression engine (Sections 3.2, 5): frictional Hertz spheres and rigid clumps jammed isostatically."""

from __future__ import annotations

from jamjax._lazy import lazy_exports

_EXPORTS = {
    "PaperSI": "jamjax.engine.units",
    "ReducedUnits": "jamjax.engine.units",
    "PAPER": "jamjax.engine.units",
    "ContactLaw": "jamjax.engine.contact",
    "PairGeometry": "jamjax.engine.contact",
    "pair_geometry": "jamjax.engine.contact",
    "normal_force": "jamjax.engine.contact",
    "tangential_force": "jamjax.engine.contact",
    "hertz_energy": "jamjax.engine.contact",
    "remap_history": "jamjax.engine.contact",
    "pair_keys": "jamjax.engine.contact",
    "Scene": "jamjax.engine.config",
    "Effects": "jamjax.engine.config",
    "DEFAULT_SCENE": "jamjax.engine.config",
    "DEFAULT_PROTOCOL": "jamjax.engine.config",
    "DEFAULT_GRAIN_PROTOCOL": "jamjax.engine.config",
    "FLOAT32_KE_FLOOR": "jamjax.engine.config",
    "JamState": "jamjax.engine.engine",
    "JamResult": "jamjax.engine.engine",
    "SphereModel": "jamjax.engine.engine",
    "Engine": "jamjax.engine.engine",
    "jam": "jamjax.engine.engine",
    "random_insertion": "jamjax.engine.engine",
    "contact_forces": "jamjax.engine.engine",
    "ClumpModel": "jamjax.engine.clumps",
    "ClumpDof": "jamjax.engine.clumps",
    "jam_library": "jamjax.engine.clumps",
    "library_jam_function": "jamjax.engine.clumps",
    "select_grains": "jamjax.engine.clumps",
    "quat_rotate": "jamjax.engine.clumps",
    "quat_multiply": "jamjax.engine.clumps",
    "random_quaternions": "jamjax.engine.clumps",
    "BATCH_AXIS": "jamjax.engine.devices",
    "BatchPlacement": "jamjax.engine.devices",
    "devices_for_batch": "jamjax.engine.devices",
    "forced_host_env": "jamjax.engine.devices",
    "spread": "jamjax.engine.devices",
    "shard_rows": "jamjax.engine.devices",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = list(_EXPORTS)
