"""Subparticle packings that grains are carved from (Section 3.3).

:func:`subparticle_packing` jams a periodic packing of frictionless monodisperse spheres with the
engine and caches it on disk; :func:`lattice_packing` gives a regular one for tests and quick work.
Lengths are in subparticle diameters.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from jamjax._io import atomic_open

V_SP: float = math.pi / 6.0  #: volume of one subparticle (diameter 1)
PACKING_FORMAT: str = "jamjax-packing-v1"


def check_dsp(d_sp: Any) -> float:
    """``d_sp`` (subparticle diameter / grain diameter) as a float in (0, 1), or a ``ValueError``."""
    try:
        d = float(d_sp)
    except (TypeError, ValueError):
        raise ValueError(f"d_sp must be a number in (0, 1), got {d_sp!r}") from None
    if not (math.isfinite(d) and 0.0 < d < 1.0):
        raise ValueError(f"d_sp (subparticle diameter / grain diameter) must lie in (0, 1), got {d_sp!r}")
    return d


# ------------------------------------------------------------------------------------------------
# 1. Subparticle packing
# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Packing:
    """A periodic packing of unit-diameter spheres.

    Attributes
    ----------
    positions: (n, 3) centres in subparticle diameters, inside ``[0, box)``.
    box: (3,) periodic box sides in subparticle diameters.
    phi: packing fraction ``n V_sp / prod(box)`` (eqn (3): the grain's ``phi_G`` when carved).
    converged: whether the engine reported jamming.
    meta: how it was made (engine scene parameters, seed, ...).
    """

    positions: np.ndarray
    box: np.ndarray
    phi: float
    converged: bool = True
    meta: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        p = np.asarray(self.positions, dtype=np.float64)
        b = np.asarray(self.box, dtype=np.float64).reshape(-1)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
            raise ValueError(f"packing positions must be a non-empty (n, 3) array, got shape {p.shape}")
        if b.shape != (3,) or not np.all(np.isfinite(b)) or np.any(b <= 0):
            raise ValueError(f"packing box must be 3 positive side lengths, got {self.box!r}")
        if not np.all(np.isfinite(p)):
            raise ValueError("packing positions contain NaN or infinite values")
        object.__setattr__(self, "positions", np.mod(p, b))
        object.__setattr__(self, "box", b)

    @property
    def n(self) -> int:
        return int(self.positions.shape[0])

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        with atomic_open(path, "wb") as fh:
            np.savez_compressed(
                fh,
                format=np.array(PACKING_FORMAT),
                positions=self.positions,
                box=self.box,
                phi=np.float64(self.phi),
                converged=np.bool_(self.converged),
                meta=np.array(json.dumps(self.meta)),
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> Packing:
        with np.load(path, allow_pickle=False) as z:
            if str(z["format"]) != PACKING_FORMAT:
                raise ValueError(f"{path} is not a {PACKING_FORMAT} file")
            return cls(
                positions=z["positions"],
                box=z["box"],
                phi=float(z["phi"]),
                converged=bool(z["converged"]),
                meta=json.loads(str(z["meta"])),
            )


def _cache_dir() -> Path:
    return Path(os.environ.get("JAMJAX_CACHE", "cache")) / "packings"


def default_packing_size(d_sp: float, phi: float = 0.64, minimum: int = 500) -> int:
    """Subparticles of a packing whose box is at least one grain diameter plus one subparticle wide.

    Smaller boxes still work (carving tiles periodic images) but repeat their structure inside the
    grain; this is the smallest size without repetition, and at least ``minimum``.
    """
    check_dsp(d_sp)
    side = 1.0 / d_sp + 1.0
    return max(int(minimum), int(math.ceil(phi * side**3 / V_SP)))


def subparticle_packing(
    n: int,
    seed: int = 0,
    *,
    cache: bool = True,
    progress: bool = False,
    rate: float = 1e-4,
    phi_init: float = 0.3,
    **scene_kw: Any,
) -> Packing:
    """A jammed periodic packing of ``n`` frictionless unit spheres (Section 3.3), cached per (n, seed).

    Built with ``Engine(Scene(n, mu=0, phi_init, rate, seed, **scene_kw)).run(1)`` (the engine's
    isostatic compression to ``p/E = 1e-5``). The cache file is
    ``$JAMJAX_CACHE/packings/n{n}_seed{seed}.npz`` (default ``./cache/packings``); it is reused
    whatever ``rate``/``scene_kw`` were asked for, so delete it to rebuild with other settings.
    Raises ``ValueError`` if the engine does not jam.
    """
    if not (isinstance(n, (int, np.integer)) and n >= 2):
        raise ValueError(f"a packing needs n >= 2 subparticles, got {n!r}")
    path = _cache_dir() / f"n{int(n)}_seed{int(seed)}.npz"
    if cache and path.is_file():
        return Packing.load(path)
    from jamjax.engine.config import Scene
    from jamjax.engine.engine import Engine

    scene = Scene(n=int(n), mu=0.0, phi_init=phi_init, rate=rate, seed=int(seed), **scene_kw)
    res, st = Engine(scene).run(1, progress=progress)
    box = np.asarray(st.box[0], dtype=np.float64).reshape(-1)
    if box.size == 1:
        box = np.repeat(box, 3)
    pos = np.asarray(st.dof.s[0], dtype=np.float64) * box
    converged = bool(np.asarray(res.converged)[0])
    if not converged:
        raise ValueError(
            f"the subparticle packing (n={n}, seed={seed}) did not jam within "
            f"max_steps={scene.max_steps}; raise max_steps or the rate"
        )
    pk = Packing(
        positions=pos,
        box=box,
        phi=float(np.asarray(res.phi_J)[0]),
        converged=converged,
        meta=dict(
            n=int(n),
            seed=int(seed),
            rate=rate,
            phi_init=phi_init,
            p_target=scene.p_target,
            engine="jamjax.engine.engine.Engine",
            **{k: v for k, v in scene_kw.items() if isinstance(v, (int, float, str))},
        ),
    )
    if cache:
        pk.save(path)
    return pk


def lattice_packing(cells: int = 6, kind: str = "fcc", jitter: float = 0.0, seed: int = 0) -> Packing:
    """A periodic lattice of touching unit spheres (``fcc``: phi = pi/(3 sqrt 2); ``sc``: pi/6).

    For tests and quick experiments without the engine; ``jitter`` displaces every centre uniformly
    in ``[-jitter, jitter]^3`` (overlaps allowed, it is only a point set).
    """
    if kind == "sc":
        basis, a = np.zeros((1, 3)), 1.0
    elif kind == "fcc":
        basis, a = np.array([[0, 0, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [0.5, 0.5, 0]]), math.sqrt(2.0)
    else:
        raise ValueError(f"lattice kind must be 'fcc' or 'sc', got {kind!r}")
    g = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    pos = ((g + basis[None]) * a).reshape(-1, 3)
    if jitter:
        pos = pos + np.random.default_rng(seed).uniform(-jitter, jitter, pos.shape)
    box = np.full(3, cells * a)
    return Packing(
        positions=pos,
        box=box,
        phi=pos.shape[0] * V_SP / float(np.prod(box)),
        meta=dict(lattice=kind, cells=cells, jitter=jitter, seed=seed),
    )
