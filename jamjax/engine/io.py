"""Engine states to files: the jammed packing for a viewer (extended XYZ).

:func:`packing_spheres` takes one lane of an engine state to absolute positions, the box and body ids
of its contact spheres; :func:`write_xyz` writes them as one extended-XYZ frame that OVITO and ASE read
(``Lattice``, ``pos``, ``radius``, ``grain_id``). Lengths are in (sub)particle diameters.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jamjax._io import write_atomic

__all__ = ["write_xyz", "write_xyz_frames", "packing_spheres", "SPECIES"]

#: The species name written for every sphere: ASE's dummy element, so that readers do not take the
#: spheres for an element (``S`` reads as sulfur).
SPECIES = "X"


def _need(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _frame(positions, box, grain_id=None, radius=0.5) -> list[str]:
    pos = np.asarray(positions, float)
    _need(pos.ndim == 2 and pos.shape[1] == 3 and len(pos) > 0, f"positions must be (n, 3), got {pos.shape}")
    _need(bool(np.all(np.isfinite(pos))), "positions must be finite")
    box = np.broadcast_to(np.asarray(box, float), (3,))
    gid = np.zeros(len(pos), int) if grain_id is None else np.asarray(grain_id, int)
    rad = np.broadcast_to(np.asarray(radius, float), (len(pos),))
    _need(len(gid) == len(pos), "grain_id needs one entry per sphere")
    lat = " ".join(f"{v:.10g}" for v in np.diag(box).ravel())
    lines = [str(len(pos)), f'Lattice="{lat}" Properties=species:S:1:pos:R:3:radius:R:1:grain_id:I:1 pbc="T T T"']
    lines += [f"{SPECIES} {x:.8g} {y:.8g} {z:.8g} {r:.6g} {g}" for (x, y, z), r, g in zip(pos, rad, gid)]
    return lines


def write_xyz(
    path: str | os.PathLike,
    positions: np.ndarray,
    box: Sequence[float],
    grain_id: np.ndarray | None = None,
    radius: float | np.ndarray = 0.5,
) -> Path:
    """Write one frame of spheres as extended XYZ (``Lattice``, ``pos``, ``radius``, ``grain_id``)."""
    return write_atomic(path, "\n".join(_frame(positions, box, grain_id, radius)) + "\n")


def write_xyz_frames(path: str | os.PathLike, frames: Sequence[tuple]) -> Path:
    """Several frames (``(positions, box, grain_id)`` or with a 4th entry ``radius``) in one extended XYZ file."""
    _need(len(frames) > 0, "no frames to write")
    return write_atomic(path, "".join("\n".join(_frame(*f)) + "\n" for f in frames))


def packing_spheres(state, model, realization: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (n, 3), box (3,) and body ids (n,) of the contact spheres of one realization of an
    engine state (``jam_library(..., return_state=True)`` gives ``(result, state, engine)``; pass
    ``engine.model``). For grains these are the exposed subparticles, padding slots dropped."""
    import jax

    _need(0 <= realization < int(np.asarray(state.box).shape[0]), f"no realization {realization} in the state")
    dof = jax.tree_util.tree_map(lambda x: x[realization], state.dof)
    box = np.broadcast_to(np.asarray(state.box[realization], float).reshape(-1), (3,)).copy()
    s = np.asarray(model.contact_positions(dof, state.box[realization]), float)
    n = s.shape[0]
    per = n // int(getattr(model, "n_bodies", n))
    ids = np.arange(n) // per
    keep = np.asarray(getattr(dof, "active", np.ones(n, bool)), bool).reshape(-1)
    return (s * box)[keep], box, ids[keep]
