"""BPM grains as rigid clumps of subparticles (Martin & Cooper 2025, Sections 3.3-3.5, eqn (3)).

The flow is ``packing -> carve (envelope) -> [smooth] -> Grain -> GrainLibrary``:

1. :func:`subparticle_packing`: a periodic packing of frictionless monodisperse spheres jammed by
   :class:`jamjax.compress.Engine` (``mu = 0``), cached on disk under ``$JAMJAX_CACHE/packings``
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
and diameter 1, overlaps are not subtracted), as everywhere in :mod:`jamjax.units`.
``d_sp`` is the ratio subparticle diameter / grain diameter (Table 2), so a sphere grain has
diameter ``D = 1 / d_sp`` subparticle diameters. ``docs/grains.md`` documents every rule.
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import numpy as np

__all__ = ["Packing", "subparticle_packing", "default_packing_size", "lattice_packing",
           "SphereEnvelope", "VoxelEnvelope", "SDFEnvelope", "carve", "smooth_with_wall",
           "monte_carlo_phi", "exposed_mask", "Grain", "GrainLibrary", "build_grain", "build_library",
           "LIBRARY_FORMAT", "V_SP"]

V_SP: float = math.pi / 6.0  #: volume of one subparticle (diameter 1)
LIBRARY_FORMAT: str = "jamjax-grains-v1"
PACKING_FORMAT: str = "jamjax-packing-v1"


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
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, format=np.array(PACKING_FORMAT), positions=self.positions, box=self.box,
                                phi=np.float64(self.phi), converged=np.bool_(self.converged),
                                meta=np.array(json.dumps(self.meta)))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "Packing":
        with np.load(path, allow_pickle=False) as z:
            if str(z["format"]) != PACKING_FORMAT:
                raise ValueError(f"{path} is not a {PACKING_FORMAT} file")
            return cls(positions=z["positions"], box=z["box"], phi=float(z["phi"]),
                       converged=bool(z["converged"]), meta=json.loads(str(z["meta"])))


def _cache_dir() -> Path:
    return Path(os.environ.get("JAMJAX_CACHE", "cache")) / "packings"


def default_packing_size(d_sp: float, phi: float = 0.64, minimum: int = 500) -> int:
    """Subparticles of a packing whose box is at least one grain diameter plus one subparticle wide.

    Smaller boxes still work (carving tiles periodic images) but repeat their structure inside the
    grain; this is the smallest size without repetition, and at least ``minimum``.
    """
    _check_dsp(d_sp)
    side = 1.0 / d_sp + 1.0
    return max(int(minimum), int(math.ceil(phi * side**3 / V_SP)))


def subparticle_packing(n: int, seed: int = 0, *, cache: bool = True, progress: bool = False,
                        rate: float = 1e-4, phi_init: float = 0.3, **scene_kw: Any) -> Packing:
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
    from jamjax.compress import Engine
    from jamjax.scene import Scene

    scene = Scene(n=int(n), mu=0.0, phi_init=phi_init, rate=rate, seed=int(seed), **scene_kw)
    res, st = Engine(scene).run(1, progress=progress)
    box = np.asarray(st.box[0], dtype=np.float64).reshape(-1)
    if box.size == 1:
        box = np.repeat(box, 3)
    pos = np.asarray(st.dof.s[0], dtype=np.float64) * box
    converged = bool(np.asarray(res.converged)[0])
    if not converged:
        raise ValueError(f"the subparticle packing (n={n}, seed={seed}) did not jam within "
                         f"max_steps={scene.max_steps}; raise max_steps or the rate")
    pk = Packing(positions=pos, box=box, phi=float(np.asarray(res.phi_J)[0]), converged=converged,
                 meta=dict(n=int(n), seed=int(seed), rate=rate, phi_init=phi_init, p_target=scene.p_target,
                           engine="jamjax.compress.Engine", **{k: v for k, v in scene_kw.items()
                                                               if isinstance(v, (int, float, str))}))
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
        basis, a = np.array([[0, 0, 0], [0, .5, .5], [.5, 0, .5], [.5, .5, 0]]), math.sqrt(2.0)
    else:
        raise ValueError(f"lattice kind must be 'fcc' or 'sc', got {kind!r}")
    g = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    pos = ((g + basis[None]) * a).reshape(-1, 3)
    if jitter:
        pos = pos + np.random.default_rng(seed).uniform(-jitter, jitter, pos.shape)
    box = np.full(3, cells * a)
    return Packing(positions=pos, box=box, phi=pos.shape[0] * V_SP / float(np.prod(box)),
                   meta=dict(lattice=kind, cells=cells, jitter=jitter, seed=seed))


# ------------------------------------------------------------------------------------------------
# 2. Envelopes and carving
# ------------------------------------------------------------------------------------------------
def _check_dsp(d_sp: Any) -> float:
    try:
        d = float(d_sp)
    except (TypeError, ValueError):
        raise ValueError(f"d_sp must be a number in (0, 1), got {d_sp!r}") from None
    if not (math.isfinite(d) and 0.0 < d < 1.0):
        raise ValueError(f"d_sp (subparticle diameter / grain diameter) must lie in (0, 1), got {d_sp!r}")
    return d


@dataclasses.dataclass(frozen=True)
class SphereEnvelope:
    """The regular-shaped envelope: a sphere of diameter ``D = 1/d_sp`` subparticle diameters."""

    def scaled(self, d_sp: float) -> "_Scaled":
        D = 1.0 / _check_dsp(d_sp)
        R = D / 2.0
        return _Scaled(lambda x: np.linalg.norm(x, axis=-1) - R, np.full(3, R), math.pi / 6.0 * D**3,
                       dict(kind="sphere", diameter=D))

    def describe(self) -> dict:
        return {"kind": "sphere"}


@dataclasses.dataclass(frozen=True)
class VoxelEnvelope:
    """A voxel mask (e.g. a micro-CT grain, ``jamjax.ct``): ``mask`` (z, y, x) bool, ``voxel_size`` in um.

    **Grain diameter** of a mask: the equivalent-sphere diameter of its volume,
    ``D_eq = (6 V / pi)^(1/3)`` with ``V = n_voxels * voxel_size^3`` (um). Carving scales the mask so
    that ``D_eq = 1/d_sp`` subparticle diameters, i.e. one subparticle diameter is
    ``d_sp * D_eq`` um, and centres it on the mask's voxel centroid. A point is inside when the voxel
    containing it is set (nearest-voxel lookup, voxel centres at integer indices). Axes map as
    (z, y, x) -> body (x, y, z) = (mask axis 2, 1, 0), so offsets keep the image's x, y, z.
    """

    mask: np.ndarray
    voxel_size: float = 1.0

    def __post_init__(self) -> None:
        m = np.asarray(self.mask)
        if m.ndim != 3:
            raise ValueError(f"a voxel envelope mask must be 3D (z, y, x), got {m.ndim}D shape {m.shape}")
        m = m.astype(bool)
        if not m.any():
            raise ValueError("the voxel envelope mask is empty (no voxel set)")
        vs = float(self.voxel_size)
        if not (math.isfinite(vs) and vs > 0):
            raise ValueError(f"voxel_size must be a positive length in um, got {self.voxel_size!r}")
        object.__setattr__(self, "mask", m)
        object.__setattr__(self, "voxel_size", vs)

    @property
    def equivalent_diameter_um(self) -> float:
        """Equivalent-sphere diameter of the mask volume, um."""
        return (6.0 * self.mask.sum() * self.voxel_size**3 / math.pi) ** (1.0 / 3.0)

    def scaled(self, d_sp: float) -> "_Scaled":
        d = _check_dsp(d_sp)
        m = self.mask
        n_vox = int(m.sum())
        d_eq_vox = (6.0 * n_vox / math.pi) ** (1.0 / 3.0)  # in voxels
        s = (1.0 / d) / d_eq_vox  # subparticle diameters per voxel
        idx = np.argwhere(m)[:, ::-1].astype(np.float64)  # (x, y, z) voxel indices
        centroid = idx.mean(axis=0)
        mxyz = np.transpose(m, (2, 1, 0))  # indexed [x, y, z]
        shape = np.array(mxyz.shape)

        def inside(x: np.ndarray) -> np.ndarray:
            v = np.rint(x / s + centroid).astype(np.int64)
            ok = np.all((v >= 0) & (v < shape), axis=-1)
            out = np.zeros(x.shape[:-1], dtype=bool)
            vv = v[ok]
            out[ok] = mxyz[vv[:, 0], vv[:, 1], vv[:, 2]]
            return out

        lo = (-0.5 - centroid) * s
        hi = (shape - 0.5 - centroid) * s
        half = np.maximum(np.abs(lo), np.abs(hi))
        return _Scaled(None, half, n_vox * s**3,
                       dict(kind="voxel", shape=list(m.shape), voxel_size_um=self.voxel_size,
                            n_voxels=n_vox, d_eq_um=self.equivalent_diameter_um,
                            diameter=1.0 / d, um_per_subparticle=d * self.equivalent_diameter_um),
                       inside_fn=inside)

    def describe(self) -> dict:
        return {"kind": "voxel", "shape": list(self.mask.shape), "voxel_size_um": self.voxel_size,
                "n_voxels": int(self.mask.sum())}


@dataclasses.dataclass(frozen=True)
class SDFEnvelope:
    """Any shape given by a signed-distance-like function ``fn(x) -> (...)``, negative inside.

    ``fn`` receives points (..., 3) in **grain diameters** about the envelope's origin and the grain
    diameter is 1 by definition (so ``fn = lambda x: |x| - 0.5`` is the sphere envelope);
    ``half_extent`` bounds the shape, in grain diameters. The envelope volume (for ``volume``
    diagnostics) is estimated by Monte Carlo in the bounding box.
    """

    fn: Callable[[np.ndarray], np.ndarray]
    half_extent: float | Sequence[float] = 0.5
    name: str = "sdf"

    def __post_init__(self) -> None:
        if not callable(self.fn):
            raise ValueError("SDFEnvelope.fn must be callable: points (..., 3) -> signed distance")
        h = np.broadcast_to(np.asarray(self.half_extent, dtype=np.float64), (3,))
        if not (np.all(np.isfinite(h)) and np.all(h > 0)):
            raise ValueError(f"half_extent must be positive, got {self.half_extent!r}")

    def scaled(self, d_sp: float) -> "_Scaled":
        D = 1.0 / _check_dsp(d_sp)
        h = np.broadcast_to(np.asarray(self.half_extent, dtype=np.float64), (3,)) * D

        def sdf(x: np.ndarray) -> np.ndarray:
            return np.asarray(self.fn(np.asarray(x) / D), dtype=np.float64) * D

        pts = np.random.default_rng(12345).uniform(-h, h, (200_000, 3))
        vol = float(np.mean(sdf(pts) < 0) * np.prod(2 * h))
        return _Scaled(sdf, h, vol, dict(kind="sdf", name=self.name, diameter=D))

    def describe(self) -> dict:
        return {"kind": "sdf", "name": self.name}


@dataclasses.dataclass(frozen=True)
class _Scaled:
    sdf: Callable[[np.ndarray], np.ndarray] | None
    half_extent: np.ndarray
    volume: float
    info: dict
    inside_fn: Callable[[np.ndarray], np.ndarray] | None = None

    def inside(self, x: np.ndarray) -> np.ndarray:
        if self.inside_fn is not None:
            return self.inside_fn(x)
        return np.asarray(self.sdf(x)) < 0


Envelope = SphereEnvelope | VoxelEnvelope | SDFEnvelope


def carve(packing: Packing, envelope: Envelope, d_sp: float, centre: Sequence[float] | None = None
          ) -> tuple[np.ndarray, dict]:
    """Subparticle centres inside ``envelope`` scaled for ``d_sp``, relative to the envelope centre.

    The envelope is centred at ``centre`` (default: the box centre) and the packing is tiled with its
    periodic images so envelopes larger than the box are filled. Returns ``(points, info)``; raises
    ``ValueError`` when no centre lies inside.
    """
    sc = envelope.scaled(d_sp)
    box = packing.box
    c = box / 2.0 if centre is None else np.asarray(centre, dtype=np.float64)
    lo = np.floor((c - sc.half_extent - 1.0) / box).astype(int)
    hi = np.floor((c + sc.half_extent + 1.0) / box).astype(int)
    shifts = np.stack(np.meshgrid(*[np.arange(a, b + 1) for a, b in zip(lo, hi)], indexing="ij"), -1)
    shifts = shifts.reshape(-1, 3) * box
    pts = (packing.positions[None, :, :] + shifts[:, None, :]).reshape(-1, 3) - c
    sel = np.all(np.abs(pts) <= sc.half_extent + 1e-9, axis=1)
    pts = pts[sel]
    keep = sc.inside(pts)
    pts = pts[keep]
    if pts.shape[0] == 0:
        raise ValueError(f"no subparticle centre lies inside the envelope {sc.info} at d_sp={d_sp}; "
                         "use a smaller d_sp or a larger envelope")
    info = dict(sc.info, envelope_volume=sc.volume, images=int(shifts.shape[0]),
                phi_carved=pts.shape[0] * V_SP / sc.volume)
    return pts, info


# ------------------------------------------------------------------------------------------------
# 3. Smoothing: damped oscillation of a spherical wall
# ------------------------------------------------------------------------------------------------
def smooth_with_wall(points: np.ndarray, wall_radius: float, *, amplitude: float = 0.5,
                     periods: int = 4, decay_per_period: float = 0.25, period: float = 60.0,
                     relax: float = 100.0, damping_time: float = 5.0, dt: float = 0.05,
                     nu: float = 0.3, rebuild_every: int = 50) -> np.ndarray:
    """Rearrange the carved subparticles by a spherical wall of stiffness E (Section 3.3).

    Frictionless unit spheres (Hertz, ``ContactLaw.from_material(E=1)``) inside a spherical wall of
    radius ``R_w(t) = wall_radius + amplitude * exp(-t/tau) cos(2 pi t / period)`` that pushes with
    the Hertz law of a sphere on a flat of the same material (overlap ``|x| + 1/2 - R_w``,
    ``R_eff = 1/2``). The wall starts slack (``+amplitude``), squeezes the rough outer shell inward
    on each inward swing (amplitude decaying by ``decay_per_period`` per period), then rests at
    ``wall_radius`` for ``relax`` time units. A background viscous damping (time ``damping_time``)
    removes the energy. Time unit ``sqrt(m / (E d))``; mass 1 per subparticle. Pairs come from a
    ``scipy.spatial.cKDTree`` within 1.5 d, rebuilt every ``rebuild_every`` steps (no subparticle
    moves 0.25 d in that time at these rates; checked and raised otherwise).

    Returns the new centres, (n, 3), about the wall centre.
    """
    import jax
    import jax.numpy as jnp
    from jax_md import space
    from scipy.spatial import cKDTree

    from jamjax.contact import ContactLaw, normal_force, pair_geometry

    x0 = np.asarray(points, dtype=np.float64)
    if x0.ndim != 2 or x0.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {x0.shape}")
    law = ContactLaw.from_material(E=1.0, nu=nu)
    displacement, _ = space.free()
    tau = period / math.log(1.0 / decay_per_period)
    n_osc = int(round(periods * period / dt))
    n_total = n_osc + int(round(relax / dt))
    cutoff = 1.5

    def forces(x, i, j, valid, t):
        dr = jax.vmap(displacement)(x[i], x[j])
        g = pair_geometry(dr, 0.5, 0.5, valid)
        fn = normal_force(g, jnp.zeros_like(g.delta), 0.5, law)
        fij = fn[:, None] * g.n
        f = jnp.zeros_like(x).at[i].add(fij).at[j].add(-fij)
        rw = wall_radius + amplitude * jnp.exp(-t / tau) * jnp.cos(2 * jnp.pi * t / period)
        rw = jnp.where(t < periods * period, rw, wall_radius)
        r = jnp.linalg.norm(x, axis=1)
        inward = -x / jnp.maximum(r, 1e-12)[:, None]
        dw = jnp.maximum(r + 0.5 - rw, 0.0)
        fw = law.kn * jnp.sqrt(dw * 0.5) * dw  # Hertz sphere (R = 1/2) on a flat wall
        return f + fw[:, None] * inward

    @jax.jit
    def chunk(x, v, t0, i, j, valid):
        def body(k, c):
            x, v, f = c
            t = t0 + k * dt
            v = v + 0.5 * dt * f
            x = x + dt * v
            f = forces(x, i, j, valid, t + dt)
            v = (v + 0.5 * dt * f) * math.exp(-dt / damping_time)
            return x, v, f
        f0 = forces(x, i, j, valid, t0)
        return jax.lax.fori_loop(0, rebuild_every, body, (x, v, f0))[:2]

    x = x0.copy()
    v = np.zeros_like(x)
    cap = None
    step = 0
    while step < n_total:
        pairs = cKDTree(x).query_pairs(cutoff, output_type="ndarray")
        m = pairs.shape[0]
        if cap is None or m > cap:
            cap = int(m * 1.3) + 16
        idx = np.zeros((cap, 2), dtype=np.int64)
        idx[:m] = pairs
        valid = np.arange(cap) < m
        xn, vn = chunk(jnp.asarray(x), jnp.asarray(v), step * dt, jnp.asarray(idx[:, 0]),
                       jnp.asarray(idx[:, 1]), jnp.asarray(valid))
        xn = np.asarray(xn)
        if not np.all(np.isfinite(xn)):
            raise ValueError("wall smoothing diverged (non-finite positions); lower dt")
        if np.max(np.linalg.norm(xn - x, axis=1)) > 0.25:
            raise ValueError("wall smoothing moved a subparticle more than 0.25 d between pair rebuilds; "
                             "lower dt or rebuild_every")
        x, v = xn, np.asarray(vn)
        step += rebuild_every
    return x


def monte_carlo_phi(points: np.ndarray, radius: float, n_points: int = 1_000_000, seed: int = 0) -> float:
    """Solid fraction of unit spheres at ``points`` inside a sphere of ``radius`` (Monte Carlo).

    ``n_points`` uniform points in the sphere; a point is solid when within 1/2 of a centre
    (``scipy.spatial.cKDTree``). Standard error about ``sqrt(phi (1 - phi) / n_points)``.
    """
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n_points, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    q = u * (radius * rng.uniform(size=(n_points, 1)) ** (1.0 / 3.0))
    d, _ = cKDTree(np.asarray(points)).query(q, k=1, distance_upper_bound=0.5)
    return float(np.mean(d <= 0.5))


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
    def from_points(cls, points: np.ndarray, d_sp: float, phi_G: float, provenance: dict | None = None,
                    exposed: np.ndarray | None = None, **exposed_kw: Any) -> "Grain":
        """Grain from subparticle centres (any frame): computes COM, principal frame, inertia, exposed."""
        x = np.asarray(points, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != 3 or x.shape[0] == 0:
            raise ValueError(f"points must be a non-empty (n, 3) array, got shape {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError("points contain NaN or infinite values")
        d = _check_dsp(d_sp)
        if not (math.isfinite(phi_G) and 0 < phi_G <= 1):
            raise ValueError(f"phi_G must lie in (0, 1], got {phi_G}")
        m, com, w, V = _mass_properties(x)
        off = (x - com) @ V
        ex = exposed_mask(off, **exposed_kw) if exposed is None else np.asarray(exposed, dtype=bool)
        if ex.shape != (x.shape[0],):
            raise ValueError(f"exposed must be a ({x.shape[0]},) bool array, got shape {ex.shape}")
        return cls(offsets=off, d_sp=d, mass=m, inertia=w, exposed=ex, phi_G=float(phi_G),
                   volume=float(x.shape[0] * V_SP / phi_G), provenance=dict(provenance or {}))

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
        return dict(name=self.name, n=self.n, n_exposed=self.n_exposed, d_sp=self.d_sp, mass=self.mass,
                    I1=float(self.inertia[0]), I2=float(self.inertia[1]), I3=float(self.inertia[2]),
                    phi_G=self.phi_G, volume=self.volume,
                    surface=self.provenance.get("surface"),
                    envelope=(self.provenance.get("envelope") or {}).get("kind"),
                    seed=self.provenance.get("seed"))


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

    def summary(self):
        """One row per grain (pandas DataFrame)."""
        import pandas as pd

        return pd.DataFrame([g.summary() for g in self.grains])

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        gs = self.grains
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as fh:
            np.savez_compressed(
                fh, format=np.array(LIBRARY_FORMAT), n_grains=np.int64(len(gs)),
                counts=np.array([g.n for g in gs], dtype=np.int64),
                offsets=np.concatenate([g.offsets for g in gs]).astype(np.float64),
                exposed=np.concatenate([g.exposed for g in gs]).astype(bool),
                d_sp=np.array([g.d_sp for g in gs]), mass=np.array([g.mass for g in gs]),
                phi_G=np.array([g.phi_G for g in gs]), volume=np.array([g.volume for g in gs]),
                inertia=np.stack([np.asarray(g.inertia, dtype=np.float64) for g in gs]),
                provenance=np.array(json.dumps([g.provenance for g in gs], default=_json_default)))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "GrainLibrary":
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"grain library file not found: {path}")
        try:
            z = np.load(path, allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - any unreadable file
            raise ValueError(f"{path} is not a readable .npz grain library ({exc})") from exc
        with z:
            if "format" not in z or str(z["format"]) != LIBRARY_FORMAT:
                raise ValueError(f"{path} is not a {LIBRARY_FORMAT} grain library")
            counts = z["counts"]
            splits = np.cumsum(counts)[:-1]
            offs = np.split(z["offsets"], splits)
            exps = np.split(z["exposed"], splits)
            prov = json.loads(str(z["provenance"]))
            gs = [Grain(offsets=offs[i], d_sp=float(z["d_sp"][i]), mass=float(z["mass"][i]),
                        inertia=np.array(z["inertia"][i]), exposed=exps[i].astype(bool),
                        phi_G=float(z["phi_G"][i]), volume=float(z["volume"][i]), provenance=prov[i])
                  for i in range(int(z["n_grains"]))]
        return cls(gs)


def _json_default(o: Any):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"cannot store {type(o).__name__} in grain provenance")


def build_grain(envelope: Envelope | str = "sphere", d_sp: float = 0.2, surface: str = "rough",
                seed: int = 0, packing: Packing | None = None, *, centre: Sequence[float] | None = None,
                mc_points: int = 1_000_000, progress: bool = False, name: str | None = None,
                smooth_kw: dict | None = None) -> Grain:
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
    d = _check_dsp(d_sp)
    if isinstance(envelope, str):
        if envelope != "sphere":
            raise ValueError(f"envelope name must be 'sphere' (or pass an envelope object), got {envelope!r}")
        envelope = SphereEnvelope()
    if not isinstance(envelope, (SphereEnvelope, VoxelEnvelope, SDFEnvelope)):
        raise ValueError(f"envelope must be a SphereEnvelope, VoxelEnvelope or SDFEnvelope, got "
                         f"{type(envelope).__name__}")
    if surface not in ("rough", "smooth"):
        raise ValueError(f"surface must be 'rough' or 'smooth', got {surface!r}")
    if surface == "smooth" and not isinstance(envelope, SphereEnvelope):
        raise ValueError("surface='smooth' (spherical-wall smoothing) applies to the sphere envelope only")
    if packing is None:
        packing = subparticle_packing(default_packing_size(d), seed=seed, progress=progress)
    pts, info = carve(packing, envelope, d, centre=centre)
    prov = dict(envelope=dict(envelope.describe(), **info), d_sp=d, surface=surface, seed=int(seed),
                packing=dict(packing.meta, n=packing.n, box=packing.box.tolist(), phi=packing.phi),
                phi_rule="eqn3_packing_fraction")
    if name is not None:
        prov["name"] = name
    if surface == "rough":
        phi_G = packing.phi
    else:
        D = 1.0 / d
        pts = smooth_with_wall(pts, D / 2.0 + 0.5, **(smooth_kw or {}))
        com = pts.mean(axis=0)
        phi_G = monte_carlo_phi(pts - com, D / 2.0 - 0.5, n_points=mc_points, seed=seed)
        prov.update(phi_rule="monte_carlo_sphere_D/2-1/2", mc_points=int(mc_points),
                    wall_radius=D / 2.0 + 0.5, smooth=dict(smooth_kw or {}))
    return Grain.from_points(pts, d, phi_G, provenance=prov)


def build_library(n_grains: int = 1, envelope: Envelope | Sequence[Envelope] | str = "sphere",
                  d_sp: float = 0.2, surface: str = "rough", seed: int = 0,
                  packing: Packing | None = None, progress: bool = False, **kw: Any) -> GrainLibrary:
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
    from rich.progress import track

    grains = [build_grain(envs[k], d_sp, surface, seed=seed + k, packing=packs[k], centre=centres[k],
                          name=f"grain_{k}", **kw)
              for k in track(range(int(n_grains)), description="building grains", disable=not progress)]
    return GrainLibrary(grains)
