"""Synthetic micro-CT stacks of sand-like grains, with ground truth, for demos and tests.

Grains are star-shaped bodies ``r(u) = R0 (1 + delta(u))`` whose radial perturbation ``delta`` is a
random real spherical-harmonic series (degrees 2..``lmax``, power-law spectrum ``l**-slope``, RMS over
the sphere = ``roughness``), scaled so that each grain's volume matches a diameter drawn from a
truncated log-normal distribution. Grains are *poured*: dropped one by one at a random (x, y) inside a
vertical cylinder and stopped at first contact (ballistic deposition on a height map, exact on the voxel
grid), so they never overlap but touch (face-adjacent voxels with ``gap_vox = 0``), which is what makes
the watershed step meaningful. The pile starts below the stack and ends above it, so grains at the
bottom and top faces are cut by the field of view, as in a real scan of a sub-volume of a tube.

The grey image: pores 0.15, material 0.75, optional tube wall, Gaussian blur (point-spread), additive
Gaussian noise, clipped and stored as uint8.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Grey levels (fraction of full scale) of pores and material before blur and noise.
PORE_LEVEL: float = 0.15
MATERIAL_LEVEL: float = 0.75
#: Lower clip of the radial perturbation (keeps r > 0 and the body star-shaped).
MIN_RADIAL_FACTOR: float = 0.4


def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = math.pi * (1 + 5**0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _real_sph_harm(l: int, m: int, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    from scipy.special import sph_harm_y

    y = sph_harm_y(l, abs(m), theta, phi)
    if m > 0:
        return math.sqrt(2) * (-1) ** m * y.real
    if m < 0:
        return math.sqrt(2) * (-1) ** m * y.imag
    return y.real


_GRID = (90, 180)
_BASIS_CACHE: dict = {}


def _basis(lmax: int):
    """Real spherical harmonics (degrees 2..lmax) at the centres of a (theta, phi) grid."""
    if lmax not in _BASIS_CACHE:
        nt, nphi = _GRID
        theta = (np.arange(nt) + 0.5) / nt * math.pi
        phi = (np.arange(nphi) + 0.5) / nphi * 2 * math.pi - math.pi
        th, ph = (g.ravel() for g in np.meshgrid(theta, phi, indexing="ij"))
        keys = [(l, m) for l in range(2, lmax + 1) for m in range(-l, l + 1)]
        basis = np.stack([_real_sph_harm(l, m, th, ph) for l, m in keys], axis=1)
        _BASIS_CACHE[lmax] = (keys, basis)
    return _BASIS_CACHE[lmax]


@dataclass
class GrainShape:
    """Random star-shaped surface ``r(u) = R0 * max(MIN_RADIAL_FACTOR, 1 + delta(u))``.

    Attributes
    ----------
    coeffs : dict
        ``{(l, m): a_lm}`` real spherical-harmonic coefficients of ``delta``.
    """

    coeffs: dict

    @classmethod
    def random(
        cls, rng: np.random.Generator, *, lmax: int = 6, roughness: float = 0.15, slope: float = 1.5
    ) -> GrainShape:
        """Draw coefficients with E[RMS(delta)] = ``roughness`` and variance ~ ``l**(-2 slope)``."""
        if lmax < 2:
            raise ValueError(f"lmax must be >= 2, got {lmax}")
        if roughness < 0:
            raise ValueError(f"roughness must be >= 0, got {roughness}")
        ls = np.arange(2, lmax + 1)
        norm = math.sqrt(4 * math.pi * roughness**2 / float(np.sum((2 * ls + 1) * ls ** (-2.0 * slope))))
        coeffs = {(int(l), m): float(rng.normal(0.0, norm * l ** (-slope))) for l in ls for m in range(-l, l + 1)}
        return cls(coeffs)

    def factor(self, u: np.ndarray) -> np.ndarray:
        """Radial factor ``r/R0`` for unit vectors ``u`` of shape (n, 3) in (z, y, x) order.

        ``delta`` is evaluated on a fixed (theta, phi) grid of ``_GRID`` points (cached basis) and
        looked up at the nearest grid direction: 1.4 degree resolution, far below a voxel at the
        grain sizes used here.
        """
        delta_grid = self._delta_grid()
        nt, nphi = _GRID
        uz = np.clip(u[:, 0], -1, 1)
        it = np.minimum((np.arccos(uz) / math.pi * nt).astype(np.int64), nt - 1)
        ip = ((np.arctan2(u[:, 1], u[:, 2]) + math.pi) / (2 * math.pi) * nphi).astype(np.int64) % nphi
        return np.maximum(MIN_RADIAL_FACTOR, 1.0 + delta_grid[it * nphi + ip])

    def _delta_grid(self) -> np.ndarray:
        if getattr(self, "_grid_cache", None) is None:
            lmax = max(l for l, _ in self.coeffs)
            keys, basis = _basis(lmax)
            a = np.array([self.coeffs.get(k, 0.0) for k in keys])
            self._grid_cache = basis @ a
        return self._grid_cache

    def render(self, diameter_vox: float, offset: np.ndarray | None = None) -> np.ndarray:
        """Voxelise the grain with sphere-equivalent diameter ``diameter_vox``.

        Returns a bool mask (z, y, x) cropped to the grain; the voxel count matches the target volume
        to within the voxelisation error (~ surface/volume).
        """
        nt, nphi = _GRID
        f = np.maximum(MIN_RADIAL_FACTOR, 1.0 + self._delta_grid())
        w = np.repeat(np.sin((np.arange(nt) + 0.5) / nt * math.pi), nphi)  # solid-angle weights
        r_eq = 0.5 * diameter_vox
        r0 = r_eq / float(np.sum(w * f**3) / np.sum(w)) ** (1 / 3)
        half = int(math.ceil(r0 * f.max() * 1.05)) + 1
        off = np.zeros(3) if offset is None else np.asarray(offset, float)
        ax = np.arange(-half, half + 1, dtype=float)
        g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3) - off
        d = np.linalg.norm(g, axis=1)
        u = g / np.maximum(d, 1e-12)[:, None]
        inside = d <= r0 * self.factor(u)
        m = inside.reshape(2 * half + 1, 2 * half + 1, 2 * half + 1)
        nzs = [np.flatnonzero(m.any(axis=tuple(a for a in range(3) if a != k))) for k in range(3)]
        return m[tuple(slice(i[0], i[-1] + 1) for i in nzs)]


@dataclass
class SyntheticStack:
    """A synthetic CT stack with its ground truth.

    Attributes
    ----------
    image : ndarray of uint8, shape (nz, ny, nx)
    labels : ndarray of int32, shape (nz, ny, nx)
        Ground-truth grain labels 1..n (0 = pore/outside); only grains with voxels in the stack.
    diameters_um : ndarray, shape (n,)
        Sphere-volume equivalent diameter of each whole grain (um), from its full voxel count.
    cut : ndarray of bool, shape (n,)
        Grain extends beyond the stack (cut by the field of view).
    voxel_size_um : float
    cylinder_radius_vox : float
    packing_fraction : float
        Material voxels / cylinder voxels inside the stack.
    """

    image: np.ndarray
    labels: np.ndarray
    diameters_um: np.ndarray
    cut: np.ndarray
    voxel_size_um: float
    cylinder_radius_vox: float
    packing_fraction: float

    @property
    def interior_diameters_um(self) -> np.ndarray:
        """Diameters (um) of the grains fully inside the stack."""
        return self.diameters_um[~self.cut]


def sample_lognormal_diameters(
    rng: np.random.Generator, n: int, d50_um: float, sigma_ln: float, d_min_um: float, d_max_um: float
) -> np.ndarray:
    """Draw ``n`` diameters (um) from a log-normal (median ``d50_um``, log-std ``sigma_ln``) truncated
    to ``[d_min_um, d_max_um]`` (by rejection)."""
    if not (0 < d_min_um <= d50_um <= d_max_um):
        raise ValueError(f"need 0 < d_min <= d50 <= d_max, got {d_min_um}, {d50_um}, {d_max_um}")
    if sigma_ln < 0:
        raise ValueError(f"sigma_ln must be >= 0, got {sigma_ln}")
    out = np.empty(0)
    while len(out) < n:
        d = d50_um * np.exp(sigma_ln * rng.standard_normal(2 * n + 10))
        out = np.concatenate([out, d[(d >= d_min_um) & (d <= d_max_um)]])
    return out[:n]


def synthetic_stack(
    shape: tuple[int, int, int] = (80, 80, 80),
    *,
    voxel_size_um: float = 13.0,
    d50_um: float = 182.0,
    sigma_ln: float = 0.2,
    d_range_um: tuple[float, float] | None = None,
    cylinder_radius_vox: float | None = None,
    n_grains: int | None = None,
    roughness: float = 0.12,
    lmax: int = 6,
    slope: float = 1.5,
    gap_vox: int = 0,
    blur_sigma_vox: float = 1.0,
    noise_std: float = 0.05,
    wall_vox: int = 0,
    wall_level: float = 0.35,
    n_candidates: int = 16,
    max_failures: int = 20,
    seed: int = 0,
) -> SyntheticStack:
    """Generate a poured pack of irregular grains in a cylinder, imaged as a CT stack.

    Parameters
    ----------
    shape : (nz, ny, nx)
        Stack shape in voxels.
    voxel_size_um : float
        Voxel edge (um).
    d50_um, sigma_ln : float
        Median (um) and log standard deviation of the grain-diameter (sphere-volume) distribution.
    d_range_um : (d_min, d_max), optional
        Truncation of that distribution; default ``d50 * exp(+-2 sigma_ln)``.
    cylinder_radius_vox : float, optional
        Inner radius of the container; default fills the slice minus the wall and one voxel.
    n_grains : int, optional
        Stop after this many grains; default pours until the pile overflows the stack top.
    roughness, lmax, slope : float, int, float
        Shape perturbation (see :class:`GrainShape`); 0 roughness gives spheres.
    gap_vox : int
        Minimum vertical gap between a falling grain and the pile (0 = touching).
    blur_sigma_vox, noise_std : float
        Gaussian point-spread sigma (voxels) and noise std (fraction of full scale).
    wall_vox, wall_level : int, float
        Thickness (voxels) and grey level of a tube wall just outside the cylinder (0 = none).
    n_candidates : int
        Drop positions tried per grain; the lowest landing is kept (more = denser, flatter pile).
    max_failures : int
        Consecutive grains that fit nowhere before pouring stops.
    seed : int
        Random seed (the output is a deterministic function of all arguments).

    Returns
    -------
    SyntheticStack
    """
    from scipy import ndimage as ndi

    nz, ny, nx = (int(s) for s in shape)
    if min(nz, ny, nx) < 8:
        raise ValueError(f"stack shape {shape} too small (need >= 8 voxels per axis)")
    if voxel_size_um <= 0:
        raise ValueError(f"voxel_size_um must be > 0, got {voxel_size_um}")
    rng = np.random.default_rng(seed)
    if d_range_um is None:
        d_range_um = (d50_um * math.exp(-2 * sigma_ln), d50_um * math.exp(2 * sigma_ln))
    d_min, d_max = d_range_um
    rmax_in_slice = 0.5 * min(ny, nx) - wall_vox - 1
    rc = rmax_in_slice if cylinder_radius_vox is None else float(cylinder_radius_vox)
    if rc > rmax_in_slice + 1e-9:
        raise ValueError(f"cylinder radius {rc} vox (+ wall {wall_vox}) does not fit in a {ny}x{nx} slice")
    dmax_vox = d_max / voxel_size_um
    if dmax_vox * 1.6 > 2 * rc:
        raise ValueError(f"largest grain ({dmax_vox:.1f} vox) does not fit the cylinder (radius {rc:.1f} vox)")
    pad = int(math.ceil(0.5 * dmax_vox * (1 + 4 * roughness))) + 2
    dom = np.zeros((nz + 2 * pad, ny, nx), dtype=np.int32)
    top = np.full((ny, nx), -(10**6), dtype=np.int64)
    cy, cx = 0.5 * (ny - 1), 0.5 * (nx - 1)
    yy, xx = np.mgrid[0:ny, 0:nx]
    in_cyl = (yy - cy) ** 2 + (xx - cx) ** 2 <= rc**2
    in_core = (yy - cy) ** 2 + (xx - cx) ** 2 <= max(rc - 0.5 * d50_um / voxel_size_um, 1.0) ** 2
    diameters, total_vox = [], []
    failures = 0
    label = 0
    surface_goal = pad + nz  # stop when the pile covers the stack top everywhere in the cylinder
    while failures < max_failures and (n_grains is None or label < n_grains):
        if n_grains is None and label and np.percentile(top[in_core], 2) >= surface_goal:
            break
        d_um = sample_lognormal_diameters(rng, 1, d50_um, sigma_ln, d_min, d_max)[0]
        shape_ = GrainShape.random(rng, lmax=lmax, roughness=roughness, slope=slope)
        m = shape_.render(d_um / voxel_size_um, offset=rng.random(3) - 0.5)
        bz, by, bx = m.shape
        cols = m.any(axis=0)
        low = np.argmax(m, axis=0)
        high = bz - 1 - np.argmax(m[::-1], axis=0)
        # drop at n_candidates random positions fully inside the cylinder; keep the lowest landing
        r_fp = 0.5 * math.hypot(by, bx)
        best = None
        for _ in range(n_candidates):
            rr = (rc - r_fp) * math.sqrt(rng.random()) if rc > r_fp else 0.0
            ang = 2 * math.pi * rng.random()
            y0 = int(round(cy + rr * math.sin(ang) - 0.5 * (by - 1)))
            x0 = int(round(cx + rr * math.cos(ang) - 0.5 * (bx - 1)))
            if y0 < 0 or x0 < 0 or y0 + by > ny or x0 + bx > nx:
                continue
            if not np.all(in_cyl[y0 : y0 + by, x0 : x0 + bx][cols]):
                continue
            t = top[y0 : y0 + by, x0 : x0 + bx]
            z0 = int(max(0, np.max((t + 1 + gap_vox - low)[cols])))
            if z0 + bz <= dom.shape[0] and (best is None or z0 < best[0]):
                best = (z0, y0, x0)
        if best is None:
            failures += 1
            continue
        z0, y0, x0 = best
        t = top[y0 : y0 + by, x0 : x0 + bx]
        failures = 0
        label += 1
        region = dom[z0 : z0 + bz, y0 : y0 + by, x0 : x0 + bx]
        assert not np.any(region[m]), "deposition produced an overlap"
        region[m] = label
        t[cols] = np.maximum(t[cols], (z0 + high)[cols])
        diameters.append(d_um)
        total_vox.append(int(m.sum()))
    if label == 0:
        raise ValueError("no grain could be placed: enlarge the stack or reduce the grain size")
    lab = dom[pad : pad + nz]
    counts = np.bincount(lab.ravel(), minlength=label + 1)
    present = np.flatnonzero(counts[1:] > 0) + 1
    remap = np.zeros(label + 1, dtype=np.int32)
    remap[present] = np.arange(1, len(present) + 1, dtype=np.int32)
    lab = remap[lab]
    tot = np.asarray(total_vox)[present - 1]
    cut = counts[present] < tot
    d_true = (6 * tot / math.pi) ** (1 / 3) * voxel_size_um
    # grey image
    img = np.full((nz, ny, nx), PORE_LEVEL, dtype=np.float32)
    if wall_vox > 0:
        r2 = (yy - cy) ** 2 + (xx - cx) ** 2
        ring = (r2 > rc**2) & (r2 <= (rc + wall_vox) ** 2)
        img[:, ring] = wall_level
    img[lab > 0] = MATERIAL_LEVEL
    if blur_sigma_vox > 0:
        img = ndi.gaussian_filter(img, blur_sigma_vox)
    if noise_std > 0:
        img += rng.normal(0.0, noise_std, img.shape).astype(np.float32)
    image = np.clip(np.round(img * 255), 0, 255).astype(np.uint8)
    phi = float(np.count_nonzero(lab) / (in_cyl.sum() * nz))
    return SyntheticStack(
        image=image,
        labels=lab,
        diameters_um=d_true,
        cut=cut,
        voxel_size_um=float(voxel_size_um),
        cylinder_radius_vox=rc,
        packing_fraction=phi,
    )
