"""Mechanical snapshots of jammed states: :class:`Packing`, and the state file that stores one.

A :class:`Packing` is what the mechanics needs of one lane of an engine state, in plain numpy: the
contact spheres (absolute centres in the periodic box, radii), the bodies they belong to (spheres are
their own bodies; a rigid grain owns its exposed subparticles), body masses and inertia, the contact
law's coefficients (:class:`jamjax.engine.contact.ContactParams`, E = 1) and, with friction, the
tangential springs keyed by contact-sphere pair. :func:`packing_from_state` takes it from an
:class:`~jamjax.engine.Engine` state; :func:`save_state` / :func:`load_state` keep it in a file.

State file (``np.savez_compressed``, no pickles), version :data:`STATE_VERSION`; lengths in
(sub)particle diameters, stress in E::

    version        int          1
    positions      (N, 3) f8    contact-sphere centres, absolute, inside [0, box)
    radii          (N,) f8      contact-sphere radii
    box            (3,) f8      periodic box side lengths
    -- optional (defaults: System() material, frictionless)
    nu             f8           Poisson's ratio (k_n, k_t follow, LAMMPS conventions)
    mu             f8           Coulomb friction coefficient
    spring_pairs   (M, 2) i8    contact-sphere pairs (i, j) carrying a tangential spring
    springs        (M, 3) f8    spring vector of each pair: the tangential force on i is
                                -sqrt(delta R_eff) k_t (spring projected on the tangent plane),
                                capped at mu f_n; on j the opposite
    mass           (B,) f8      body masses (spheres: (2 r)^3, a diameter-1 sphere has mass 1)
    solid_volume   f8           solid volume of the bodies (phi = solid_volume / box volume)
    -- grains (rigid clumps; all five keys together)
    body           (N,) i8      body (grain) of each contact sphere
    centres        (G, 3) f8    grain centres of mass, absolute
    orientations   (G, 4) f8    unit quaternions [w, x, y, z], body -> world
    offsets        (N, 3) f8    body-frame offset of each contact sphere from its grain's centre
    inertia        (G, 3) f8    principal moments of inertia (body frame)

A file holding only ``positions``, ``radii`` and ``box`` is a frictionless sphere packing with the
default material. Anything else wrong (a missing key, NaN, wrong shapes, positions outside the box,
grain positions that disagree with centres + rotated offsets) raises :class:`StateFileError`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from jamjax._io import atomic_open
from jamjax.engine.config import System

__all__ = [
    "Packing",
    "StateFileError",
    "STATE_VERSION",
    "packing_from_state",
    "save_state",
    "save_packing",
    "load_state",
    "quat_matrix",
]

#: The version written into state files; :func:`load_state` reads this version only.
STATE_VERSION = 1

_GRAIN_KEYS = ("body", "centres", "orientations", "offsets", "inertia")
_KNOWN = {"version", "positions", "radii", "box", "nu", "mu", "spring_pairs", "springs", "mass", "solid_volume",
          *_GRAIN_KEYS}  # fmt: skip


class StateFileError(ValueError):
    """A state file (or the arrays given for a packing) that cannot be read as one: the message says why."""


def quat_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions ``[w, x, y, z]`` (body -> world)."""
    q = np.asarray(q, float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


@dataclasses.dataclass(frozen=True, eq=False)
class Packing:
    """One packing, as the mechanics sees it (numpy arrays; build with :func:`packing_from_state`,
    :func:`load_state` or directly, then :meth:`checked`).

    ``body is None`` means spheres (each contact sphere is its own body, with ``mass`` per sphere and
    the inertia of a solid sphere). Grains carry ``body``, ``centres``, ``orientations``, ``offsets``
    and principal ``inertia``. ``spring_pairs``/``springs`` hold the tangential springs (frictional
    states); ``mu = 0`` (or no springs at mu > 0) is read accordingly.
    """

    positions: np.ndarray  #: (N, 3) contact-sphere centres, absolute, in [0, box)
    radii: np.ndarray  #: (N,)
    box: np.ndarray  #: (3,)
    nu: float = System.nu  #: Poisson's ratio (default: the engine's System())
    mu: float = 0.0  #: friction coefficient
    spring_pairs: np.ndarray | None = None  #: (M, 2) int
    springs: np.ndarray | None = None  #: (M, 3)
    mass: np.ndarray | None = None  #: (B,) body masses
    solid_volume: float | None = None
    body: np.ndarray | None = None  #: (N,) body of each contact sphere (grains)
    centres: np.ndarray | None = None  #: (G, 3)
    orientations: np.ndarray | None = None  #: (G, 4)
    offsets: np.ndarray | None = None  #: (N, 3) body frame
    inertia: np.ndarray | None = None  #: (G, 3) principal moments

    # --- derived ---------------------------------------------------------------------------------
    @property
    def grains(self) -> bool:
        return self.body is not None

    @property
    def n_spheres(self) -> int:
        return int(self.positions.shape[0])

    @property
    def n_bodies(self) -> int:
        return int(self.centres.shape[0]) if self.grains else self.n_spheres

    @property
    def friction(self) -> bool:
        """Whether contacts carry tangential springs (mu > 0)."""
        return self.mu > 0

    @property
    def body_of(self) -> np.ndarray:
        """(N,) body index of each contact sphere."""
        return self.body if self.grains else np.arange(self.n_spheres)

    @property
    def body_mass(self) -> np.ndarray:
        if self.mass is not None:
            return self.mass
        return (2.0 * self.radii) ** 3

    @property
    def volume(self) -> float:
        return float(np.prod(self.box))

    @property
    def phi(self) -> float | None:
        sv = self.solid_volume
        if sv is None and not self.grains:
            sv = float(np.sum(4.0 / 3.0 * math.pi * self.radii**3))
        return None if sv is None else float(sv / self.volume)

    def world_offsets(self) -> np.ndarray:
        """(N, 3) world-frame offset of each contact sphere from its body's centre (zeros for spheres)."""
        if not self.grains:
            return np.zeros_like(self.positions)
        R = quat_matrix(self.orientations)[self.body]
        return np.einsum("nab,nb->na", R, self.offsets)

    def world_inertia(self) -> np.ndarray:
        """(B, 3, 3) inertia tensors in the world frame."""
        if not self.grains:
            m = self.body_mass
            return (0.4 * m * self.radii**2)[:, None, None] * np.eye(3)
        R = quat_matrix(self.orientations)
        return np.einsum("gab,gb,gcb->gac", R, self.inertia, R)

    def contact_params(self):
        """The contact law's coefficients (E = 1, no damping: the mechanics of a state at rest)."""
        from jamjax.engine.contact import ContactParams

        return ContactParams.from_material(nu=self.nu, mu=self.mu)

    def replace(self, **changes) -> Packing:
        return dataclasses.replace(self, **changes).checked()

    def checked(self) -> Packing:
        """This packing, its arrays validated and normalised (raises :class:`StateFileError`)."""
        return _check(self)


# ----------------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------------
def _need(cond: bool, msg: str) -> None:
    if not cond:
        raise StateFileError(msg)


def _array(name: str, x, shape: tuple, dtype=float) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise StateFileError(f"{name} must be numeric ({exc})") from exc
    ok = a.ndim == len(shape) and all(s is None or s == t for s, t in zip(shape, a.shape))
    want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
    _need(ok, f"{name} must have shape {want}, got {a.shape}")
    if a.dtype.kind == "f":
        _need(bool(np.all(np.isfinite(a))), f"{name} holds NaN or infinite values")
    return a


def _scalar(name: str, x) -> float:
    a = np.asarray(x)
    _need(a.shape == () and a.dtype.kind in "fiu", f"{name} must be a number, got {a.dtype} of shape {a.shape}")
    v = float(a)
    _need(math.isfinite(v), f"{name} must be finite, got {v}")
    return v


def _check(p: Packing) -> Packing:
    box = _array("box", p.box, (3,))
    _need(bool(np.all(box > 0)), f"box side lengths must be positive, got {box.tolist()}")
    pos = _array("positions", p.positions, (None, 3))
    n = pos.shape[0]
    _need(n >= 2, f"a packing needs at least 2 spheres, got {n}")
    radii = _array("radii", p.radii, (n,))
    _need(bool(np.all(radii > 0)), "radii must be positive")
    tol = 1e-9 * box
    outside = np.any((pos < -tol) | (pos > box + tol), axis=1)
    if np.any(outside):
        k = int(np.argmax(outside))
        raise StateFileError(
            f"{int(outside.sum())} positions lie outside the box [0, {box.tolist()}) (e.g. sphere {k} at "
            f"{pos[k].tolist()}): positions must be absolute and inside the periodic box"
        )
    pos = pos - box * np.floor(pos / box)
    pos = np.where(pos >= box, 0.0, pos)
    nu, mu = _scalar("nu", p.nu), _scalar("mu", p.mu)
    _need(-1.0 < nu < 0.5, f"Poisson's ratio nu must lie in (-1, 0.5), got {nu}")
    _need(mu >= 0, f"mu must be >= 0, got {mu}")
    changes: dict[str, Any] = dict(positions=pos, radii=radii, box=box, nu=nu, mu=mu)
    if (p.spring_pairs is None) != (p.springs is None):
        raise StateFileError("spring_pairs and springs go together: give both or neither")
    if p.spring_pairs is not None:
        pairs = _array("spring_pairs", p.spring_pairs, (None, 2), dtype=np.int64)
        springs = _array("springs", p.springs, (pairs.shape[0], 3))
        _need(bool(np.all((pairs >= 0) & (pairs < n))), f"spring_pairs must index spheres 0..{n - 1}")
        _need(bool(np.all(pairs[:, 0] != pairs[:, 1])), "spring_pairs must join two different spheres")
        changes.update(spring_pairs=pairs, springs=springs)
    grain_given = [getattr(p, k) is not None for k in _GRAIN_KEYS]
    if any(grain_given) and not all(grain_given):
        missing = [k for k, g in zip(_GRAIN_KEYS, grain_given) if not g]
        raise StateFileError(f"a grain state needs {', '.join(_GRAIN_KEYS)}; missing: {', '.join(missing)}")
    n_bodies = n
    if all(grain_given):
        body = _array("body", p.body, (n,), dtype=np.int64)
        centres = _array("centres", p.centres, (None, 3))
        g = centres.shape[0]
        n_bodies = g
        _need(bool(np.all((body >= 0) & (body < g))), f"body must index grains 0..{g - 1}")
        _need(len(np.unique(body)) == g, "every grain needs at least one contact sphere")
        q = _array("orientations", p.orientations, (g, 4))
        norm = np.linalg.norm(q, axis=1)
        _need(bool(np.all(np.abs(norm - 1.0) < 1e-6)), "orientations must be unit quaternions [w, x, y, z]")
        q = q / norm[:, None]
        off = _array("offsets", p.offsets, (n, 3))
        inertia = _array("inertia", p.inertia, (g, 3))
        _need(bool(np.all(inertia > 0)), "principal moments of inertia must be positive")
        # the contact spheres must sit where the grains put them (to rounding)
        placed = centres[body] + np.einsum("nab,nb->na", quat_matrix(q)[body], off)
        d = placed - pos
        d -= box * np.round(d / box)
        err = float(np.max(np.linalg.norm(d, axis=1)))
        _need(err < 1e-6 * max(1.0, float(np.max(radii))), f"positions disagree with centres + rotated offsets "
              f"by up to {err:.3g}: the grain keys do not describe these spheres")  # fmt: skip
        changes.update(body=body, centres=centres, orientations=q, offsets=off, inertia=inertia)
    if p.mass is not None:
        m = _array("mass", p.mass, (n_bodies,))
        _need(bool(np.all(m > 0)), "masses must be positive")
        changes["mass"] = m
    elif all(grain_given):
        raise StateFileError("a grain state needs the grain masses (mass)")
    if p.solid_volume is not None:
        sv = _scalar("solid_volume", p.solid_volume)
        _need(sv > 0, "solid_volume must be positive")
        changes["solid_volume"] = sv
    return dataclasses.replace(p, **changes)


# ----------------------------------------------------------------------------------------------
# engine states
# ----------------------------------------------------------------------------------------------
def packing_from_state(engine, state, lane: int = 0) -> Packing:
    """The :class:`Packing` of lane ``lane`` of an engine state (spheres or :class:`ClumpModel` grains).

    ``state`` is a :class:`~jamjax.engine.JamState` or a :class:`~jamjax.engine.Snapshot` (one lane, as
    a finished job leaves it). The contact coefficients are the lane's own (its mu); the tangential
    springs are read from the lane's neighbour-list slots (the pair ``(i, j)`` of a slot carries the
    spring of the force on i).
    """
    import jax

    from jamjax.engine.bodies import SphereModel
    from jamjax.engine.clumps import ClumpModel

    B = int(np.asarray(state.box).shape[0])
    if not (isinstance(lane, (int, np.integer)) and 0 <= lane < B):
        raise ValueError(f"lane must be an integer in 0..{B - 1}, got {lane!r}")
    model = engine.model
    if not isinstance(model, (SphereModel, ClumpModel)):
        raise TypeError(f"no mechanics for body model {type(model).__name__} (spheres and ClumpModel grains)")
    box = np.asarray(state.box[lane], float)
    dof = jax.tree_util.tree_map(lambda x: x[lane], state.dof)
    mu = float(np.asarray(state.params.contact.mu)[lane])
    nu = engine.system.nu
    if hasattr(state, "nbrs"):
        idx, volume = np.asarray(state.nbrs.idx[lane]), np.asarray(state.volume)[lane]
    elif getattr(state, "idx", None) is not None and getattr(state, "volume", None) is not None:
        idx, volume = np.asarray(state.idx[lane]), np.asarray(state.volume)[lane]
    else:
        raise TypeError(f"{type(state).__name__} has no neighbour list: give an engine state or a Snapshot")
    hist = None if state.hist is None else np.asarray(state.hist[lane], float)
    n_slots = model.n_contact
    if isinstance(model, SphereModel):
        s = np.asarray(dof.s, float)
        keep = np.ones(n_slots, bool)
        common = dict(radii=engine.system.radius_array(), mass=engine.system.mass_array(),
                      solid_volume=engine.system.solid_volume)  # fmt: skip
        pos = s * box
    elif isinstance(model, ClumpModel):
        keep = np.asarray(dof.active, bool)
        s_c = np.asarray(model.contact_positions(dof, state.box[lane]), float)
        pos = (s_c * box)[keep]
        body = (np.arange(n_slots) // model.P)[keep]
        common = dict(
            radii=np.asarray(model.radius, float)[keep],
            mass=np.asarray(dof.mass, float),
            solid_volume=float(volume),
            body=body,
            centres=(np.asarray(dof.s, float) % 1.0) * box,
            orientations=np.asarray(dof.q, float),
            offsets=np.asarray(dof.off, float)[keep],
            inertia=np.asarray(dof.inertia, float),
        )
    else:
        raise TypeError(f"no mechanics for body model {type(model).__name__} (spheres and ClumpModel grains)")
    pairs = springs = None
    if hist is not None and mu > 0:
        packed = np.cumsum(keep) - 1  # slot -> index among the kept contact spheres
        i, j = idx[0], idx[1]
        real = (i < n_slots) & (j < n_slots)
        real[real] &= keep[i[real]] & keep[j[real]]
        loaded = real & (np.linalg.norm(hist, axis=1) > 0)
        pairs = np.stack([packed[i[loaded]], packed[j[loaded]]], axis=1).astype(np.int64)
        springs = hist[loaded]
    pos = pos - box * np.floor(pos / box)
    return Packing(positions=pos, box=box, nu=nu, mu=mu, spring_pairs=pairs, springs=springs, **common).checked()


# ----------------------------------------------------------------------------------------------
# files
# ----------------------------------------------------------------------------------------------
def save_packing(path: str | os.PathLike, packing: Packing) -> Path:
    """Write ``packing`` as a state file (format in the module docstring); atomic."""
    p = packing.checked()
    arrays: dict[str, Any] = dict(
        version=np.int64(STATE_VERSION), positions=p.positions, radii=p.radii, box=p.box,
        nu=np.float64(p.nu), mu=np.float64(p.mu), mass=p.body_mass,
    )  # fmt: skip
    if p.solid_volume is not None:
        arrays["solid_volume"] = np.float64(p.solid_volume)
    if p.spring_pairs is not None:
        arrays.update(spring_pairs=p.spring_pairs.astype(np.int64), springs=p.springs)
    if p.grains:
        arrays.update({k: getattr(p, k) for k in _GRAIN_KEYS})
    path = Path(path)
    with atomic_open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return path


def save_state(path: str | os.PathLike, engine, state, lane: int = 0) -> Path:
    """Write lane ``lane`` of an engine state as a state file (:func:`packing_from_state`, then
    :func:`save_packing`)."""
    return save_packing(path, packing_from_state(engine, state, lane))


def load_state(path: str | os.PathLike) -> Packing:
    """Read a state file into a :class:`Packing`; :class:`StateFileError` says what is wrong with a bad one."""
    path = Path(path)
    if not path.is_file():
        raise StateFileError(f"state file not found: {path}")
    try:
        z = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise StateFileError(f"{path} is not a readable .npz state file ({exc})") from exc
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise StateFileError(f"{path} is a single .npy array, not an .npz state file")
    with z:
        keys = set(z.files)
        missing = [k for k in ("positions", "radii", "box") if k not in keys]
        if missing:
            raise StateFileError(f"{path} lacks the key(s) {', '.join(missing)} (a state file needs positions, "
                                 f"radii and box)")  # fmt: skip
        unknown = sorted(keys - _KNOWN)
        if unknown:
            raise StateFileError(f"{path} holds unknown key(s) {', '.join(unknown)}")
        if "version" in keys:
            v = z["version"]
            if v.shape != () or v.dtype.kind not in "iu" or int(v) != STATE_VERSION:
                raise StateFileError(f"{path} is state file version {v!r}; this jamjax reads version {STATE_VERSION}")
        try:
            kw = {k: z[k] for k in keys - {"version"}}
        except (ValueError, OSError, zipfile.BadZipFile) as exc:
            raise StateFileError(f"{path}: an array could not be read ({exc})") from exc
    for k in ("nu", "mu", "solid_volume"):
        if k in kw:
            kw[k] = _scalar(k, kw[k])
    try:
        return Packing(**kw).checked()
    except StateFileError as exc:
        raise StateFileError(f"{path}: {exc}") from exc
