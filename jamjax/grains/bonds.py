"""The bond network inside a BPM grain (Section 3.4): mean coordination 12 over the shortest pairs.

LAMMPS's ``bond_style bpm/rotational`` export (:mod:`jamjax.lammps`) writes these bonds; the rigid
clumps the engine jams do not need them.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from jamjax.grains.library import Grain

__all__ = ["bpm_bonds", "packing_bonds"]


def bpm_bonds(offsets: np.ndarray | Grain, coordination: float = 12.0) -> np.ndarray:
    """Bonded pairs ``(n_bonds, 2)`` (i < j, sorted by length) with mean coordination ``coordination``.

    The ``round(coordination * n / 2)`` shortest pairs are bonded, which is the same as bonding every
    pair closer than a cutoff chosen so that the mean coordination is 12 (ties at the cutoff are
    broken by index order). Raises ``ValueError`` when the grain has too few pairs (a grain of
    ``n`` subparticles has at most ``n - 1`` bonds per subparticle).
    """
    from scipy.spatial import cKDTree

    x = np.asarray(getattr(offsets, "offsets", offsets), dtype=np.float64)
    n = x.shape[0]
    if not (math.isfinite(coordination) and coordination > 0):
        raise ValueError(f"coordination must be positive, got {coordination}")
    n_bonds = int(round(coordination * n / 2.0))
    if n_bonds > n * (n - 1) // 2:
        raise ValueError(f"a grain of {n} subparticles cannot reach mean coordination {coordination} (at most {n - 1})")
    tree = cKDTree(x)
    r = 1.5
    while True:
        pairs = tree.query_pairs(r, output_type="ndarray")
        if pairs.shape[0] >= n_bonds or r > 4.0 * (n ** (1.0 / 3.0) + 1.0):
            break
        r *= 1.25
    d = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    order = np.lexsort((pairs[:, 1], pairs[:, 0], d))[:n_bonds]
    return pairs[order]


def packing_bonds(grains, coordination: float = 12.0) -> np.ndarray:
    """The :func:`bpm_bonds` of every grain of a packing, as pairs of atom indices ``(n_bonds, 2)`` into the
    grains' subparticles laid end to end (grain 0's first, then grain 1's, ...)."""
    out, start = [], 0
    for g in grains:
        out.append(bpm_bonds(g, coordination) + start)
        start += g.n
    return np.concatenate(out) if out else np.zeros((0, 2), int)
