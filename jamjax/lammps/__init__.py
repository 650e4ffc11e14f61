"""LAMMPS, the optional extra: export grains and packings to LAMMPS input, and run the same jam in LAMMPS.

:mod:`~jamjax.lammps.export` needs nothing beyond jamjax; :mod:`~jamjax.lammps.run` needs the ``lammps``
Python module (``pip install 'jamjax[lammps]'``) and imports it only when called.
"""

from __future__ import annotations

from jamjax.lammps.export import (
    BondCoefficients,
    bond_coefficients,
    export_units,
    packing_positions,
    quat_to_matrix,
    write_molecule,
    write_packing,
)

__all__ = [
    "BondCoefficients",
    "bond_coefficients",
    "quat_to_matrix",
    "write_molecule",
    "write_packing",
    "packing_positions",
    "export_units",
]
