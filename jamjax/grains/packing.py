"""Subparticle packings that grains are carved from (Section 3.3).

:func:`subparticle_packing` jams a periodic packing of frictionless monodisperse spheres with the
engine and caches it on disk; :func:`lattice_packing` gives a regular one for tests and quick work.
Lengths are in subparticle diameters.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from jamjax._cache import cache_dir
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


def packing_protocol(**overrides):
    """The protocol subparticle packings are jammed with: the paper's target and KE stop from a denser
    start (phi 0.3) at a 100x faster cap than the paper's, frictionless (Section 3.3 leaves it open).
    The step budget is twice the paper protocol's: the packings of the finest grains (thousands of
    subparticles) keep rearranging at the target pressure long after they first reach it, and only
    then settle to the KE stop."""
    from jamjax.engine.config import Protocol

    return Protocol.paper(**{"phi_init": 0.3, "rate": 1e-4, "max_steps": 4_000_000, **overrides})


def packing_cache_path(n: int, seed: int = 0, protocol=None, dtype: str = "float64") -> Path:
    """Where :func:`subparticle_packing` keeps the packing it would make with these arguments."""
    from jamjax.engine import System

    protocol = packing_protocol() if protocol is None else protocol
    return _cache_path(int(n), int(seed), System(n=int(n), mu=0.0, dtype=dtype), protocol)


def _cache_path(n: int, seed: int, system, protocol) -> Path:
    """Cache file of a packing, keyed by everything that determines it (system, protocol, seed, code)."""
    import dataclasses

    from jamjax import __version__

    # not the step budget: it decides whether the run ends in a packing, not which packing
    pr = {k: v for k, v in dataclasses.asdict(protocol).items() if k != "max_steps"}
    what = {"n": n, "seed": seed, "system": dataclasses.asdict(system), "protocol": pr,
            "format": PACKING_FORMAT, "jamjax": __version__}  # fmt: skip
    key = json.dumps(what, sort_keys=True)
    return cache_dir("packings") / f"n{n}_seed{seed}_{hashlib.sha256(key.encode()).hexdigest()[:12]}.npz"


def default_packing_size(d_sp: float, phi: float = 0.64, minimum: int = 500) -> int:
    """Subparticles of a packing whose box is at least one grain diameter plus one subparticle wide.

    Smaller boxes still work (carving tiles periodic images) but repeat their structure inside the
    grain; this is the smallest size without repetition, and at least ``minimum``.
    """
    check_dsp(d_sp)
    side = 1.0 / d_sp + 1.0
    return max(int(minimum), int(math.ceil(phi * side**3 / V_SP)))


def subparticle_packing(
    n: int, seed: int = 0, *, cache: bool = True, progress: bool = False, protocol=None, dtype: str = "float64"
) -> Packing:
    """A jammed periodic packing of ``n`` frictionless unit spheres (Section 3.3), cached on disk.

    Built by the engine (``System(n, mu=0)``, :func:`packing_protocol` unless ``protocol`` is given),
    isostatically compressed to the protocol's ``p/E``. The cache file lives in
    ``$JAMJAX_CACHE/packings`` (:func:`jamjax._cache.cache_dir`) under a name keyed by n, seed, the
    system, the protocol, the file format and the jamjax version, so a packing made otherwise is never
    reused by mistake. Raises ``ValueError`` if the engine does not jam.
    """
    if not (isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 2):
        raise ValueError(f"a packing needs n >= 2 subparticles, got {n!r}")
    from jamjax.engine import Engine, System

    system = System(n=int(n), mu=0.0, dtype=dtype)
    protocol = packing_protocol() if protocol is None else protocol
    path = _cache_path(int(n), int(seed), system, protocol)
    if cache and path.is_file():
        return Packing.load(path)
    res, st = Engine(system, protocol).run(1, seed=int(seed), progress=progress)
    box = np.asarray(st.box[0], dtype=np.float64).reshape(-1)
    pos = np.asarray(st.dof.s[0], dtype=np.float64) * box
    if not res.converged[0]:
        raise ValueError(
            f"the subparticle packing (n={n}, seed={seed}) did not jam within "
            f"max_steps={protocol.max_steps}; raise max_steps or the rate"
        )
    pk = Packing(
        positions=pos,
        box=box,
        phi=float(res.phi_J[0]),
        converged=True,
        meta=dict(n=int(n), seed=int(seed), protocol=res.protocol, system=res.system, kernel=res.kernel),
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
