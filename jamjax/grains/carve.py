"""Envelopes, carving and wall smoothing: which subparticles make a grain (Sections 3.3-3.4).

An envelope (:class:`SphereEnvelope`, :class:`VoxelEnvelope` from micro-CT, :class:`SDFEnvelope`)
decides which subparticle centres of a packing lie inside; :func:`carve` tiles the periodic packing so
that an envelope larger than the box is still filled. :func:`smooth_with_wall` is the smooth-grain
treatment (a damped oscillation of a spherical wall), and :func:`monte_carlo_phi` the grain's solid
fraction phi_G where eqn (3) does not apply.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from functools import partial

import numpy as np

from jamjax.grains.packing import V_SP, Packing, check_dsp


# ------------------------------------------------------------------------------------------------
# 2. Envelopes and carving
# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SphereEnvelope:
    """The regular-shaped envelope: a sphere of diameter ``D = 1/d_sp`` subparticle diameters."""

    def scaled(self, d_sp: float) -> _Scaled:
        D = 1.0 / check_dsp(d_sp)
        R = D / 2.0
        return _Scaled(
            lambda x: np.linalg.norm(x, axis=-1) - R,
            np.full(3, R),
            math.pi / 6.0 * D**3,
            dict(kind="sphere", diameter=D),
        )

    def describe(self) -> dict:
        return {"kind": "sphere"}


@dataclasses.dataclass(frozen=True)
class VoxelEnvelope:
    """A voxel mask (e.g. a micro-CT grain, ``jamjax.physical.ct``): ``mask`` (z, y, x) bool, ``voxel_size`` in um.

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

    def scaled(self, d_sp: float) -> _Scaled:
        d = check_dsp(d_sp)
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
        return _Scaled(
            None,
            half,
            n_vox * s**3,
            dict(
                kind="voxel",
                shape=list(m.shape),
                voxel_size_um=self.voxel_size,
                n_voxels=n_vox,
                d_eq_um=self.equivalent_diameter_um,
                diameter=1.0 / d,
                um_per_subparticle=d * self.equivalent_diameter_um,
            ),
            inside_fn=inside,
        )

    def describe(self) -> dict:
        return {
            "kind": "voxel",
            "shape": list(self.mask.shape),
            "voxel_size_um": self.voxel_size,
            "n_voxels": int(self.mask.sum()),
        }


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

    def scaled(self, d_sp: float) -> _Scaled:
        D = 1.0 / check_dsp(d_sp)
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


def carve(
    packing: Packing, envelope: Envelope, d_sp: float, centre: Sequence[float] | None = None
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
        raise ValueError(
            f"no subparticle centre lies inside the envelope {sc.info} at d_sp={d_sp}; "
            "use a smaller d_sp or a larger envelope"
        )
    info = dict(
        sc.info, envelope_volume=sc.volume, images=int(shifts.shape[0]), phi_carved=pts.shape[0] * V_SP / sc.volume
    )
    return pts, info


# ------------------------------------------------------------------------------------------------
# 3. Smoothing: damped oscillation of a spherical wall
# ------------------------------------------------------------------------------------------------
#: the smoothing wall's default swing, a fraction of the grain diameter. The paper gives no schedule; near this
#: one jamjax's smooth grains come closest to Table 4's roundness and its frictionless smooth rows
#: (docs/validation.md)
WALL_FRACTION = 0.2


def wall_amplitude(d_sp: float, fraction: float = WALL_FRACTION) -> float:
    """The wall's swing in subparticle diameters for a grain of ``d_sp``: ``fraction`` of its diameter ``1/d_sp``."""
    d = check_dsp(d_sp)
    if not (isinstance(fraction, (int, float)) and math.isfinite(fraction) and 0.0 <= fraction < 0.5):
        raise ValueError(f"the wall's fraction of the grain diameter must lie in [0, 0.5), got {fraction!r}")
    return fraction / d


def smooth_with_wall(
    points: np.ndarray,
    wall_radius: float,
    *,
    amplitude: float | None = None,
    periods: int = 4,
    decay_per_period: float = 0.25,
    period: float = 60.0,
    relax: float = 100.0,
    damping_time: float = 5.0,
    dt: float = 0.05,
    nu: float = 0.3,
    rebuild_every: int = 50,
) -> np.ndarray:
    """Rearrange the carved subparticles by a spherical wall of stiffness E (Section 3.3).

    Frictionless unit spheres (Hertz, ``ContactParams.from_material(E=1)``) inside a spherical wall of
    radius ``R_w(t) = wall_radius + amplitude * exp(-t/tau) cos(2 pi t / period)`` that pushes with
    the Hertz law of a sphere on a flat of the same material (overlap ``|x| + 1/2 - R_w``,
    ``R_eff = 1/2``). ``amplitude`` is in subparticle diameters; None swings the wall by
    :data:`WALL_FRACTION` of the grain diameter ``2 wall_radius - 1``. The wall starts slack (``+amplitude``),
    squeezes the rough outer shell inward on each inward swing (amplitude decaying by ``decay_per_period``
    per period), then rests at ``wall_radius`` for ``relax`` time units. A background viscous damping
    (time ``damping_time``) removes the energy. Time unit ``sqrt(m / (E d))``; mass 1 per subparticle. Pairs come from a
    ``scipy.spatial.cKDTree`` within 1.5 d, rebuilt every ``rebuild_every`` steps; where a subparticle
    moves more than 0.25 d in that time (a large ``amplitude``), those steps are rerun from the last
    rebuild with half the interval, so the pair list always holds every touching pair.

    Returns the new centres, (n, 3), about the wall centre.
    """
    import jax
    import jax.numpy as jnp

    from jamjax._jaxmd import space
    from jamjax._x64 import require_x64

    require_x64()  # the wall oscillation integrates in float64
    from scipy.spatial import cKDTree

    from jamjax.engine.contact import ContactParams, normal_force, pair_geometry

    x0 = np.asarray(points, dtype=np.float64)
    if x0.ndim != 2 or x0.shape[1] != 3:
        raise ValueError(f"points must be (n, 3), got {x0.shape}")
    if amplitude is None:
        amplitude = WALL_FRACTION * (2.0 * wall_radius - 1.0)
    ok = isinstance(amplitude, (int, float, np.floating)) and math.isfinite(amplitude)
    if not (ok and 0.0 <= amplitude < wall_radius - 0.5):
        raise ValueError(
            f"amplitude must lie in [0, wall_radius - 1/2) = [0, {wall_radius - 0.5:g}), got {amplitude!r}"
        )
    if not (isinstance(rebuild_every, (int, np.integer)) and rebuild_every >= 1):
        raise ValueError(f"rebuild_every must be an integer >= 1, got {rebuild_every!r}")
    law = ContactParams.from_material(E=1.0, nu=nu)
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

    @partial(jax.jit, static_argnums=6)
    def chunk(x, v, t0, i, j, valid, n_steps):
        def body(k, c):
            x, v, f = c
            t = t0 + k * dt
            v = v + 0.5 * dt * f
            x = x + dt * v
            f = forces(x, i, j, valid, t + dt)
            v = (v + 0.5 * dt * f) * math.exp(-dt / damping_time)
            return x, v, f

        f0 = forces(x, i, j, valid, t0)
        return jax.lax.fori_loop(0, n_steps, body, (x, v, f0))[:2]

    x = x0.copy()
    v = np.zeros_like(x)
    cap = None
    step = 0
    every = int(rebuild_every)
    while step < n_total:
        pairs = cKDTree(x).query_pairs(cutoff, output_type="ndarray")
        m = pairs.shape[0]
        if cap is None or m > cap:
            cap = int(m * 1.3) + 16
        idx = np.zeros((cap, 2), dtype=np.int64)
        idx[:m] = pairs
        valid = np.arange(cap) < m
        xn, vn = chunk(
            jnp.asarray(x),
            jnp.asarray(v),
            step * dt,
            jnp.asarray(idx[:, 0]),
            jnp.asarray(idx[:, 1]),
            jnp.asarray(valid),
            every,
        )
        xn = np.asarray(xn)
        if not np.all(np.isfinite(xn)):
            raise ValueError("wall smoothing diverged (non-finite positions); lower dt")
        if np.max(np.linalg.norm(xn - x, axis=1)) > 0.25:
            if every == 1:
                raise ValueError("wall smoothing moved a subparticle more than 0.25 d in one step; lower dt")
            every //= 2
            continue
        x, v = xn, np.asarray(vn)
        step += every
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
