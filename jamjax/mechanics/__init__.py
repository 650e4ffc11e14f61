"""Mechanics of jammed states: stiffness matrix, stability certificate, elastic moduli, state files."""

from __future__ import annotations

from jamjax._lazy import lazy_exports

_EXPORTS = {
    "Packing": "jamjax.mechanics.state",
    "StateFileError": "jamjax.mechanics.state",
    "STATE_VERSION": "jamjax.mechanics.state",
    "packing_from_state": "jamjax.mechanics.state",
    "save_state": "jamjax.mechanics.state",
    "save_packing": "jamjax.mechanics.state",
    "load_state": "jamjax.mechanics.state",
    "SLIDING": "jamjax.mechanics.stiffness",
    "ContactNetwork": "jamjax.mechanics.stiffness",
    "Stiffness": "jamjax.mechanics.stiffness",
    "MechanicsError": "jamjax.mechanics.stiffness",
    "contact_network": "jamjax.mechanics.stiffness",
    "find_rattlers": "jamjax.mechanics.stiffness",
    "stiffness_matrix": "jamjax.mechanics.stiffness",
    "voigt_strain": "jamjax.mechanics.stiffness",
    "certify": "jamjax.mechanics.stability",
    "lane_certificate": "jamjax.mechanics.stability",
    "CERTIFICATE_KEYS": "jamjax.mechanics.stability",
    "spectrum": "jamjax.mechanics.stability",
    "dynamical_matrix": "jamjax.mechanics.stability",
    "Spectrum": "jamjax.mechanics.stability",
    "ElasticModuli": "jamjax.mechanics.moduli",
    "elastic_tensor": "jamjax.mechanics.moduli",
    "isotropic_moduli": "jamjax.mechanics.moduli",
    "moduli": "jamjax.mechanics.moduli",
    "strain_probe": "jamjax.mechanics.moduli",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = list(_EXPORTS)
