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

import dataclasses
import hashlib
import json
import math
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jamjax._io import atomic_open
from jamjax.grains.carve import (
    Envelope,
    SDFEnvelope,
    SphereEnvelope,
    VoxelEnvelope,
    carve,
    monte_carlo_phi,
    smooth_with_wall,
    wall_amplitude,
)
from jamjax.grains.packing import V_SP, Packing, check_dsp, default_packing_size, subparticle_packing

LIBRARY_FORMAT: str = "jamjax-grains-v1"


# ------------------------------------------------------------------------------------------------
# 4. Grain and library
# ------------------------------------------------------------------------------------------------
def _caps_cover_sphere(C: np.ndarray, cos_a: np.ndarray, eps: float = 1e-9) -> bool:
    """Whether the spherical caps ``{u : u . C_j > cos_a_j}`` cover the whole unit sphere.

    Exact test: the uncovered set, if non-empty, has a boundary made of cap circles, so it contains
    either an intersection point of two circles or (for a circle meeting no other) any point of a
    circle; each candidate is checked against every cap (boundary counts as uncovered).
    """
    if np.any(cos_a <= -1.0):
        return True
    keep = cos_a < 1.0
    C, cos_a = C[keep], cos_a[keep]
    k = C.shape[0]
    if k == 0:
        return False
    # one point on each circle
    helper = np.where(np.abs(C[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    w = np.cross(C, helper)
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    sin_a = np.sqrt(np.maximum(1.0 - cos_a**2, 0.0))
    cands = [cos_a[:, None] * C + sin_a[:, None] * w]
    if k > 1:
        ia, ib = np.triu_indices(k, 1)
        a, b, ca, cb = C[ia], C[ib], cos_a[ia], cos_a[ib]
        kk = np.sum(a * b, axis=1)
        den = 1.0 - kk * kk
        ok = den > 1e-12
        a, b, ca, cb, kk, den = a[ok], b[ok], ca[ok], cb[ok], kk[ok], den[ok]
        al = (ca - kk * cb) / den
        be = (cb - kk * ca) / den
        q = 1.0 - (al * al + be * be + 2.0 * al * be * kk)
        ok = q >= 0.0
        base = al[ok, None] * a[ok] + be[ok, None] * b[ok]
        g = np.sqrt(q[ok] / den[ok])[:, None] * np.cross(a[ok], b[ok])
        cands += [base + g, base - g]
    U = np.concatenate(cands)
    free = np.all(U @ C.T <= cos_a[None, :] + eps, axis=1)
    return not bool(np.any(free))


def exposed_mask(offsets: np.ndarray, tolerance: float = 0.05) -> np.ndarray:
    """Subparticles an outside unit sphere could touch.

    Rule: subparticle ``i`` is exposed when a probe sphere of diameter 1 can touch it (centre at
    ``x_i + u``, ``|u| = 1``) while overlapping no other subparticle of the grain by more than
    ``tolerance`` (centre distances ``>= 1 - tolerance``). Each neighbour ``j`` forbids a spherical
    cap of directions ``u . c_ij > (1 + d_ij^2 - (1 - tolerance)^2) / (2 d_ij)``; ``i`` is exposed when
    the caps leave any direction free, decided exactly by :func:`_caps_cover_sphere` (no direction
    sampling). The tolerance (5% of d, far above contact overlaps ~(p/E)^(2/3) ~ 5e-4 d at the
    jamming pressure) errs on the side of marking too many exposed, which only costs time. Internal
    cavities that fit a whole probe would count as exposed (none occur in jammed packings).
    """
    from scipy.spatial import cKDTree

    x = np.asarray(offsets, dtype=np.float64)
    n = x.shape[0]
    if not (math.isfinite(tolerance) and 0.0 <= tolerance < 1.0):
        raise ValueError(f"tolerance must lie in [0, 1), got {tolerance}")
    s2 = (1.0 - tolerance) ** 2
    out = np.ones(n, dtype=bool)
    if n == 1:
        return out
    neigh = cKDTree(x).query_ball_point(x, r=2.0 - tolerance)
    for i in range(n):
        nb = np.array([j for j in neigh[i] if j != i], dtype=np.int64)
        if nb.size == 0:
            continue
        dv = x[nb] - x[i]
        d = np.linalg.norm(dv, axis=1)
        if np.any(d < 1e-12):
            out[i] = False  # a coincident subparticle blocks every direction
            continue
        out[i] = not _caps_cover_sphere(dv / d[:, None], (1.0 + d * d - s2) / (2.0 * d))
    return out


def _mass_properties(points: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Mass, COM, principal moments (ascending) and rotation (columns = principal axes, det +1)."""
    x = np.asarray(points, dtype=np.float64)
    m = float(x.shape[0])
    com = x.mean(axis=0)
    r = x - com
    own = 0.1 * 1.0 * 1.0  # solid sphere: (2/5) m (d/2)^2 = 0.1 m d^2
    I = np.sum(np.sum(r * r, axis=1)) * np.eye(3) - r.T @ r + m * own * np.eye(3)
    w, V = np.linalg.eigh(I)
    if np.linalg.det(V) < 0:
        V[:, 2] *= -1.0
    return m, com, w, V


@dataclasses.dataclass(frozen=True)
class Grain:
    """A rigid BPM grain (clump of unit subparticles) in its principal body frame.

    Attributes
    ----------
    offsets: (n, 3) float64 subparticle centres, subparticle diameters, COM at the origin, axes along
        the principal axes of inertia (inertia tensor diagonal, moments ascending).
    d_sp: subparticle diameter / grain diameter (Table 2).
    mass: number of subparticles (each of mass 1; overlaps not subtracted).
    inertia: (3,) principal moments ``sum m (|r|^2 - r_k^2) + 0.1 m d^2`` per subparticle.
    exposed: (n,) bool, subparticles an outside subparticle could touch (:func:`exposed_mask`).
    phi_G: grain solid fraction (eqn (3) for rough grains, Monte Carlo for smooth ones).
    volume: ``n pi/6 / phi_G``, the envelope volume in subparticle diameters^3 (eqn (9)).
    provenance: envelope, d_sp, surface, seed and how the packing was made.
    """

    offsets: np.ndarray
    d_sp: float
    mass: float
    inertia: np.ndarray
    exposed: np.ndarray
    phi_G: float
    volume: float
    provenance: dict

    @classmethod
    def from_points(
        cls,
        points: np.ndarray,
        d_sp: float,
        phi_G: float,
        provenance: dict | None = None,
        exposed: np.ndarray | None = None,
        **exposed_kw: Any,
    ) -> Grain:
        """Grain from subparticle centres (any frame): computes COM, principal frame, inertia, exposed."""
        x = np.asarray(points, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0:
            raise ValueError(f"points must be a non-empty (n, 3) array, got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("points contain NaN or infinite values")
        d = check_dsp(d_sp)
        if not (math.isfinite(phi_G) and 0 < phi_G <= 1):
            raise ValueError(f"phi_G must lie in (0, 1], got {phi_G}")
        m, com, w, V = _mass_properties(x)
        off = (x - com) @ V
        ex = exposed_mask(off, **exposed_kw) if exposed is None else np.asarray(exposed, dtype=bool)
        if ex.shape != (x.shape[0],):
            raise ValueError(f"exposed must be a ({x.shape[0]},) bool array, got shape {ex.shape}")
        return cls(
            offsets=off,
            d_sp=d,
            mass=m,
            inertia=w,
            exposed=ex,
            phi_G=float(phi_G),
            volume=float(x.shape[0] * V_SP / phi_G),
            provenance=dict(provenance or {}),
        )

    @property
    def n(self) -> int:
        """Number of subparticles."""
        return int(self.offsets.shape[0])

    @property
    def n_exposed(self) -> int:
        return int(np.count_nonzero(self.exposed))

    @property
    def d_sp_abs(self) -> float:
        """Subparticle diameter in the units of ``offsets`` (1: offsets are in subparticle diameters)."""
        return 1.0

    @property
    def name(self) -> str | None:
        return self.provenance.get("name")

    def summary(self) -> dict:
        return dict(
            name=self.name,
            n=self.n,
            n_exposed=self.n_exposed,
            d_sp=self.d_sp,
            mass=self.mass,
            I1=float(self.inertia[0]),
            I2=float(self.inertia[1]),
            I3=float(self.inertia[2]),
            phi_G=self.phi_G,
            volume=self.volume,
            surface=self.provenance.get("surface"),
            envelope=(self.provenance.get("envelope") or {}).get("kind"),
            seed=self.provenance.get("seed"),
        )


class GrainLibrary:
    """An ordered collection of :class:`Grain` (sequence protocol) saved as one ``.npz``.

    File format ``jamjax-grains-v1`` (``np.savez_compressed``, no pickles)::

        format       str       "jamjax-grains-v1"
        n_grains     int       G
        counts       (G,) i8   subparticles per grain
        offsets      (sum n, 3) f8   all grains' offsets, concatenated in order
        exposed      (sum n,) bool
        d_sp, mass, phi_G, volume   (G,) f8
        inertia      (G, 3) f8
        provenance   str       JSON list of G provenance dicts
    """

    def __init__(self, grains: Sequence[Grain]):
        gs = list(grains)
        for i, g in enumerate(gs):
            if not isinstance(g, Grain):
                raise ValueError(f"GrainLibrary item {i} is a {type(g).__name__}, not a Grain")
        if not gs:
            raise ValueError("a GrainLibrary needs at least one grain")
        self.grains: list[Grain] = gs

    def __len__(self) -> int:
        return len(self.grains)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return GrainLibrary(self.grains[i])
        return self.grains[i]

    def __iter__(self) -> Iterator[Grain]:
        return iter(self.grains)

    def __repr__(self) -> str:
        return f"GrainLibrary({len(self)} grains, {sum(g.n for g in self)} subparticles)"

    @property
    def names(self) -> list[str]:
        return [g.name or f"grain_{i}" for i, g in enumerate(self.grains)]

    @property
    def fingerprint(self) -> str:
        """12 hex digits of a SHA-256 over every grain's geometry and mass properties (not the
        provenance): equal for the same grains whatever file or machine they came through, different
        for a library rebuilt elsewhere, whose packing jam (chaotic) ends in other subparticle positions."""
        h = hashlib.sha256()
        for g in self.grains:
            for a in (g.offsets, g.exposed, g.inertia, [g.d_sp, g.mass, g.phi_G, g.volume]):
                arr = np.ascontiguousarray(a, dtype=bool if np.asarray(a).dtype == bool else np.float64)
                h.update(str(arr.shape).encode())
                h.update(arr.tobytes())
        return h.hexdigest()[:12]

    def summary(self):
        """One row per grain (pandas DataFrame)."""
        import pandas as pd

        return pd.DataFrame([g.summary() for g in self.grains])

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        gs = self.grains
        with atomic_open(path, "wb") as fh:
            np.savez_compressed(
                fh,
                format=np.array(LIBRARY_FORMAT),
                n_grains=np.int64(len(gs)),
                counts=np.array([g.n for g in gs], dtype=np.int64),
                offsets=np.concatenate([g.offsets for g in gs]).astype(np.float64),
                exposed=np.concatenate([g.exposed for g in gs]).astype(bool),
                d_sp=np.array([g.d_sp for g in gs]),
                mass=np.array([g.mass for g in gs]),
                phi_G=np.array([g.phi_G for g in gs]),
                volume=np.array([g.volume for g in gs]),
                inertia=np.stack([np.asarray(g.inertia, dtype=np.float64) for g in gs]),
                provenance=np.array(json.dumps([g.provenance for g in gs], default=_json_default)),
            )
        return path

    @classmethod
    def load(cls, path: str | Path) -> GrainLibrary:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"grain library file not found: {path}")
        try:
            z = np.load(path, allow_pickle=False)
        except Exception as exc:
            raise ValueError(f"{path} is not a readable .npz grain library ({exc})") from exc
        with z:
            if "format" not in z or str(z["format"]) != LIBRARY_FORMAT:
                raise ValueError(f"{path} is not a {LIBRARY_FORMAT} grain library")
            counts = z["counts"]
            splits = np.cumsum(counts)[:-1]
            offs = np.split(z["offsets"], splits)
            exps = np.split(z["exposed"], splits)
            prov = json.loads(str(z["provenance"]))
            gs = [
                Grain(
                    offsets=offs[i],
                    d_sp=float(z["d_sp"][i]),
                    mass=float(z["mass"][i]),
                    inertia=np.array(z["inertia"][i]),
                    exposed=exps[i].astype(bool),
                    phi_G=float(z["phi_G"][i]),
                    volume=float(z["volume"][i]),
                    provenance=prov[i],
                )
                for i in range(int(z["n_grains"]))
            ]
        return cls(gs)


def _json_default(o: Any):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"cannot store {type(o).__name__} in grain provenance")


def build_grain(
    envelope: Envelope | str = "sphere",
    d_sp: float = 0.2,
    surface: str = "rough",
    seed: int = 0,
    packing: Packing | None = None,
    *,
    centre: Sequence[float] | None = None,
    mc_points: int = 1_000_000,
    progress: bool = False,
    name: str | None = None,
    smooth_kw: dict | None = None,
) -> Grain:
    """Build one BPM grain: carve ``envelope`` out of a jammed packing, optionally smooth it.

    Parameters
    ----------
    envelope: an envelope, or ``"sphere"``.
    d_sp: subparticle diameter / grain diameter, in (0, 1).
    surface: ``"rough"`` (carved as is; ``phi_G`` = packing fraction, eqn (3)) or ``"smooth"``
        (spherical envelopes only: wall smoothing then ``phi_G`` by Monte Carlo with ``mc_points``).
    seed: packing seed (and carving position when ``centre`` is None and seed > 0).
    packing: a :class:`Packing`; default ``subparticle_packing(default_packing_size(d_sp), seed)``.
    centre: where the envelope sits in the box (default: box centre).
    """
    d = check_dsp(d_sp)
    if isinstance(envelope, str):
        if envelope != "sphere":
            raise ValueError(f"envelope name must be 'sphere' (or pass an envelope object), got {envelope!r}")
        envelope = SphereEnvelope()
    if not isinstance(envelope, (SphereEnvelope, VoxelEnvelope, SDFEnvelope)):
        raise ValueError(
            f"envelope must be a SphereEnvelope, VoxelEnvelope or SDFEnvelope, got {type(envelope).__name__}"
        )
    if surface not in ("rough", "smooth"):
        raise ValueError(f"surface must be 'rough' or 'smooth', got {surface!r}")
    if surface == "smooth" and not isinstance(envelope, SphereEnvelope):
        raise ValueError("surface='smooth' (spherical-wall smoothing) applies to the sphere envelope only")
    if packing is None:
        packing = subparticle_packing(default_packing_size(d), seed=seed, progress=progress)
    pts, info = carve(packing, envelope, d, centre=centre)
    prov = dict(
        envelope=dict(envelope.describe(), **info),
        d_sp=d,
        surface=surface,
        seed=int(seed),
        packing=dict(packing.meta, n=packing.n, box=packing.box.tolist(), phi=packing.phi),
        phi_rule="eqn3_packing_fraction",
    )
    if name is not None:
        prov["name"] = name
    if surface == "rough":
        phi_G = packing.phi
    else:
        D = 1.0 / d
        smooth_kw = {"amplitude": wall_amplitude(d), **(smooth_kw or {})}  # the wall recorded as it ran
        pts = smooth_with_wall(pts, D / 2.0 + 0.5, **smooth_kw)
        com = pts.mean(axis=0)
        phi_G = monte_carlo_phi(pts - com, D / 2.0 - 0.5, n_points=mc_points, seed=seed)
        prov.update(
            phi_rule="monte_carlo_sphere_D/2-1/2",
            mc_points=int(mc_points),
            wall_radius=D / 2.0 + 0.5,
            smooth=dict(smooth_kw),
        )
    return Grain.from_points(pts, d, phi_G, provenance=prov)


def build_library(
    n_grains: int = 1,
    envelope: Envelope | Sequence[Envelope] | str = "sphere",
    d_sp: float = 0.2,
    surface: str = "rough",
    seed: int = 0,
    packing: Packing | None = None,
    progress: bool = False,
    **kw: Any,
) -> GrainLibrary:
    """``n_grains`` grains; grain ``k`` uses packing seed ``seed + k`` (or, with one given ``packing``,
    a different random carving centre per grain). A sequence of envelopes gives one grain each."""
    if not (isinstance(n_grains, (int, np.integer)) and n_grains >= 1):
        raise ValueError(f"n_grains must be an integer >= 1, got {n_grains!r}")
    envs = list(envelope) if isinstance(envelope, (list, tuple)) else [envelope] * int(n_grains)
    if len(envs) != n_grains:
        raise ValueError(f"got {len(envs)} envelopes for n_grains={n_grains}")
    rng = np.random.default_rng(seed)
    if packing is None:  # engine runs first (each shows its own bar; rich allows one live display)
        n_pack = default_packing_size(d_sp)
        packs = [subparticle_packing(n_pack, seed=seed + k, progress=progress) for k in range(int(n_grains))]
        centres = [None] * int(n_grains)
    else:
        packs = [packing] * int(n_grains)
        centres = [rng.uniform(0, 1, 3) * packing.box if n_grains > 1 else None for _ in range(int(n_grains))]
    from jamjax._progress import track

    steps = track(range(int(n_grains)), "building grains", enabled=progress)  # on stderr: stdout keeps the result
    grains = [
        build_grain(envs[k], d_sp, surface, seed=seed + k, packing=packs[k], centre=centres[k], name=f"grain_{k}", **kw)
        for k in steps
    ]
    return GrainLibrary(grains)
