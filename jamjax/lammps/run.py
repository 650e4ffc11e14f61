"""Isostatic jams in LAMMPS, driven from Python with jamjax's own pressure controller (optional module).

This is the LAMMPS half of the side-by-side benchmark (``scripts/bench_vs_lammps.py --jam``). It jams
the *same* starting state that :class:`jamjax.engine.engine.Engine` inserts (the same random positions,
orientations and box) under the *same* protocol, so that a difference in phi_J or time is the
engine's, not the set-up's:

* **spheres** (:func:`jam_spheres`): ``atom_style sphere``, ``pair_style gran/hertz/history`` with the
  system's contact law, ``fix nve/sphere``, and jamjax's background drag as ``fix viscous`` (force
  ``-m v / tau``) plus ``fix viscous/sphere`` (torque ``-I w / tau``, friction only);
* **rigid grains** (:func:`jam_grains`): one molecule per grain whose atoms are *all* its subparticles
  (unit mass, diameter 1), ``fix rigid/small molecule`` with an ``infile`` giving each body the
  library grain's mass, COM and inertia tensor (the values LAMMPS would compute from those atoms),
  intra-grain pairs excluded from the neighbour list (``neigh_modify exclude molecule/intra all``),
  and jamjax's body drag (``-M v / tau``, ``-I w / tau``, as :class:`jamjax.engine.clumps.ClumpModel`) as
  per-atom ``fix viscous`` + ``fix viscous/sphere``, which sum to exactly that on a rigid body of unit
  subparticles. jamjax itself keeps only the exposed subparticles as contact spheres; interior ones
  never touch anything, so both codes compute the same forces, but LAMMPS carries the interior atoms
  (their share is in ``docs/benchmarks.md``) through its neighbour lists and rigid-body bookkeeping.
  Exposed-only atoms would need per-atom masses whose sum, centroid and second moments match the
  grain, or the rigid fix's constraint virial (which the pressure needs) comes out wrong;
* **bonded grains** (``jam_grains(..., bonded=True)``, the paper's model, Section 3.4): the same atoms
  held by ``bond_style bpm/rotational`` bonds (:func:`jamjax.grains.bpm_bonds`) and integrated by
  ``fix nve/bpm/sphere``, each increment as :data:`BOND_SUBSTEPS` steps of a shorter time step. The
  KE stop tests the grains' rigid-body motions (as for rigid grains), not the bonds' vibrations, which
  settle at a floor above the stop. The box moves them by their centres (``remap none`` and a ``fix
  external`` callback) rather than atom by atom.

Both use ``units lj`` with jamjax's reduced units (length = subparticle diameter, stress = E, mass =
subparticle mass, density 6/pi), the engine's time step, neighbour skin and KE stop.

**Driving the box.** The compression runs in chunks of ``read_every`` increments (``run 5 pre no post
no``). After each chunk Python reads the per-axis pressures (``compute pressure``: contact virial, plus
the kinetic term for spheres as jamjax has it; for grains the virial only, which includes the rigid
fix's constraint virial, so the branch vectors are centre to centre as in jamjax) and the kinetic
energy, applies the controller rule and sets the strain of the next chunk. The box itself follows
``fix deform 1 x variable ... remap x`` whose variable is ``L_c (1 - e)^(step - k_c)``: per increment
the box shrinks by the factor ``1 - e`` exactly as jamjax's ``box *= 1 - strain``.

**Controller rules** (:class:`PressureController`):

* ``"jamjax"`` (default): the rule of ``Engine._step``, ported line for line: per axis the strain per
  increment is ``clip(g (1 - p/p*), -rate, rate)`` with the gain scheduled as ``g = gain *
  max(p/p*, 1e-3)^(-5/6)`` (``gain`` = the engine's, from the Hertz stiffness and the sound-crossing
  time), zero for an axis already within half the band, and a hold: once every axis is within
  ``band/2`` the box is held still until an axis leaves the band. Jammed = held, every axis within
  the band, and KE <= ``ke_per_mass x total mass``.
* ``"paper"``: what the paper's text (Section 3.3) states and no more: fixed increments of the nominal
  strain ``rate`` ("1e-4 % strain per increment"), their direction per axis set by the pressures read
  every 5 increments ("used to guide the incremental domain compression in each coordinate
  direction"): compress at ``+rate`` below ``p* (1 - band)``, expand at ``-rate`` above ``p* (1 +
  band)``, no increment inside the band. The paper gives no gain, band or hold, so this is a
  bang-bang rule with a dead band (the +-1 % band of the notes); the stop is the same. It holds the
  pressure in the band, but its reversals at the band edges keep feeding kinetic energy, so it may
  never reach the KE stop (the measurement is in ``docs/benchmarks.md``). So the benchmark drives
  LAMMPS with the jamjax rule at the paper's protocol too; ``"paper"`` is kept for the record.

The one difference from jamjax's loop: jamjax tests the stop after every increment, this driver after
every chunk (every ``read_every`` increments), so a LAMMPS jam can run up to ``read_every - 1``
increments longer.

``lammps`` is imported lazily; without it (or without a loadable ``libmpi``) :func:`load_lammps` raises
an ``ImportError`` that says how to install it (``pip install lammps mpich``, the ``lammps`` extra).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from jamjax._io import write_atomic

from ..engine.config import Protocol, System
from ..engine.controller import jammed as _jammed
from ..engine.controller import paper_rule, pressure_control

__all__ = [
    "load_lammps",
    "lammps_available",
    "PressureController",
    "LammpsJamResult",
    "jam_spheres",
    "jam_grains",
    "sphere_start",
    "grain_start",
    "sphere_commands",
    "grain_commands",
    "bonded_grain_stable",
    "bonded_ke_floor",
    "BOND_SUBSTEPS",
    "write_sphere_data",
    "write_grain_data",
    "CONTROLLERS",
]

CONTROLLERS = ("jamjax", "paper")
#: LAMMPS steps per increment for bonded grains: velocity Verlet at the engine's time step (set by the soft
#: contacts at p*) is unstable for the beam bonds' fastest modes (:func:`bonded_grain_stable` finds the
#: fewest substeps that hold; the paper-tables report records it), and this leaves a margin above that
BOND_SUBSTEPS = 8
_CMDARGS = ["-log", "none", "-screen", "none", "-nocite"]
_LAMMPS: Any = None


# ----------------------------------------------------------------------------------------------
# loading LAMMPS
# ----------------------------------------------------------------------------------------------
def load_lammps():
    """The ``lammps`` python module, checked to create an instance; ``ImportError`` with a fix if not.

    ``import lammps`` succeeds even when ``liblammps`` cannot load its MPI library; that only shows
    when an instance is made. If ``libmpi`` is not on the loader path but ships in this environment
    (``<prefix>/lib``, where the ``mpich`` wheel puts it), it is preloaded once, so that
    ``LD_LIBRARY_PATH`` need not be set.
    """
    global _LAMMPS
    if _LAMMPS is not None:
        return _LAMMPS
    hint = (
        "install the optional LAMMPS python module with `pip install lammps mpich` (the `lammps` "
        "extra of jamjax) and, if libmpi is not found, run with LD_LIBRARY_PATH=<venv>/lib"
    )
    try:
        import lammps
    except ImportError as exc:
        raise ImportError(f"jamjax.lammps.run needs the `lammps` python module ({exc}); {hint}") from exc

    def probe():
        lammps.lammps(cmdargs=list(_CMDARGS)).close()

    try:
        probe()
    except OSError as first:
        import ctypes

        lib = Path(sys.prefix) / "lib"
        loaded = False
        for name in ("libmpi.so.12", "libmpi.so"):
            if (lib / name).exists():
                try:
                    ctypes.CDLL(str(lib / name), mode=ctypes.RTLD_GLOBAL)
                    loaded = True
                    break
                except OSError:
                    continue
        try:
            if not loaded:
                raise first
            probe()
        except OSError as exc:
            raise ImportError(
                f"the `lammps` module is installed but its library cannot be loaded "
                f"({type(exc).__name__}: {exc}); {hint}"
            ) from exc
    _LAMMPS = lammps
    return lammps


def lammps_available() -> tuple[Any, str | None]:
    """``(module, None)`` when LAMMPS can be used, else ``(None, why)``."""
    try:
        return load_lammps(), None
    except ImportError as exc:
        return None, str(exc)


# ----------------------------------------------------------------------------------------------
# the controller (Engine._step's rule, or the paper's literal one)
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class PressureController:
    """Per-axis strain per increment from the per-axis pressures, read every ``read_every`` increments.

    ``update(p)`` takes the three p/E values read at a read step and returns the strain per
    increment (> 0 compresses) for the increments up to the next read; ``jammed(p, ke)`` is the stop.
    """

    p_target: float
    rate: float
    band: float
    gain: float
    ke_stop: float  #: absolute kinetic energy stop (ke_per_mass x total mass)
    rule: str = "jamjax"
    hold: bool = False

    def __post_init__(self):
        if self.rule not in CONTROLLERS:
            raise ValueError(f"controller rule must be one of {CONTROLLERS}, got {self.rule!r}")
        for name in ("p_target", "rate", "band", "gain", "ke_stop"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v > 0):
                raise ValueError(f"PressureController.{name} must be a positive finite number, got {v!r}")

    @classmethod
    def from_engine(cls, engine, rule: str = "jamjax", realization: int = 0) -> PressureController:
        """The controller of a jamjax :class:`~jamjax.engine.Engine` (its protocol, gain, KE stop)."""
        pr = engine.protocol
        return cls(
            p_target=pr.p_target,
            rate=pr.rate,
            band=pr.band,
            gain=float(engine.gain),
            ke_stop=pr.ke_per_mass * engine.model.total_mass(realization),
            rule=rule,
        )

    def initial_strain(self) -> list:
        """jamjax starts every axis at the rate cap (``JamState.strain = rate``)."""
        return [float(self.rate)] * 3

    def update(self, p: Sequence[float]) -> list:
        """Strain per increment of each axis until the next read: the engine's rule
        (:func:`jamjax.engine.controller.pressure_control`) on one lane, or the paper's."""
        if len(p) != 3 or not all(math.isfinite(x) for x in p):
            raise ValueError(f"pressures must be 3 finite numbers, got {list(p)}")
        pr = np.asarray(p, float)[None] / self.p_target
        if self.rule == "paper":
            return paper_rule(pr[0], self.rate, self.band).tolist()
        strain, hold = pressure_control(pr, np.array([self.hold]), np.zeros((1, 3)), np.array([True]), self.gain,
                                        self.rate, self.band)  # fmt: skip
        self.hold = bool(hold[0])
        return strain[0].tolist()

    def jammed(self, p: Sequence[float], ke: float) -> bool:
        pr = np.asarray(p, float)[None] / self.p_target
        held = self.hold if self.rule == "jamjax" else True
        return bool(_jammed(pr, np.array([held]), np.array([ke]), self.ke_stop, self.band)[0])


# ----------------------------------------------------------------------------------------------
# result
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class LammpsJamResult:
    """One LAMMPS jam (one realization)."""

    phi_J: float  #: solid volume / box volume at the stop (eqn 9)
    steps: int  #: increments run
    wall_s: float  #: wall time of the compression loop (set-up excluded; it is listed in setup_s)
    setup_s: float
    pressure_over_E: list  #: per-axis p/E at the stop
    ke_per_mass: float  #: kinetic energy / total mass at the stop (bonded grains: of their rigid-body motions)
    converged: bool
    reason: str
    controller: str
    realization: int
    n_atoms: int
    n_bodies: int
    lammps_version: int
    system: dict
    protocol: dict
    engine: dict  #: dt, drag, gain and contact time the LAMMPS run used (the jamjax engine's)
    box: list  #: final box sides
    first_hold_step: int | None = None  #: first read at which every axis was left still (p* reached)
    phi_at_first_hold: float | None = None
    hold_releases: int = 0  #: times an axis left the band after the box was held (jamjax rule)
    ke_atoms_per_mass: float | None = None  #: bonded grains: every atom's KE / total mass at the stop

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["us_per_atom_step"] = 1e6 * self.wall_s / (self.steps * self.n_atoms) if self.steps else None
        return d


# ----------------------------------------------------------------------------------------------
# starting states (exactly what jamjax's Engine.init inserts)
# ----------------------------------------------------------------------------------------------
def _check(system: System, protocol: Protocol | None) -> Protocol:
    if not isinstance(system, System):
        raise ValueError(f"system must be a jamjax System, got {type(system).__name__}")
    if system.dtype != "float64":
        raise ValueError("LAMMPS runs in float64; use a System with dtype='float64'")
    return Protocol.default() if protocol is None else protocol


def sphere_start(system: System, protocol: Protocol | None = None, realization: int = 0, seed: int = 0) -> dict:
    """Fractional positions and box of realization ``realization`` as ``Engine(system, protocol).init``
    inserts them (seed ``[seed, realization]``)."""
    from ..engine.bodies import random_insertion

    protocol = _check(system, protocol)
    if not (isinstance(realization, (int, np.integer)) and realization >= 0):
        raise ValueError(f"realization must be an integer >= 0, got {realization!r}")
    s, box = random_insertion(system.radius_array(), protocol.phi_init, np.random.default_rng([seed, realization]))
    n = system.n
    return {"s": s, "v": np.zeros((n, 3)), "w": np.zeros((n, 3)), "box": box}


def grain_start(model, realization: int = 0, seed: int = 0, phi_init: float = 0.1) -> dict:
    """Grains, COM positions (absolute), quaternions and box of realization ``realization`` of a
    ClumpModel, as the engine inserts them."""
    if not (isinstance(realization, (int, np.integer)) and 0 <= realization < model.realizations):
        raise ValueError(f"realization must be in [0, {model.realizations}), got {realization!r}")
    dof, box = model.insert(realization, seed, phi_init)
    return {
        "grains": list(model.selection[realization]),
        "com": np.asarray(dof.s) * np.asarray(box),
        "quat": np.asarray(dof.q),
        "box": np.asarray(box, float),
    }


# ----------------------------------------------------------------------------------------------
# data files (units lj = jamjax reduced units)
# ----------------------------------------------------------------------------------------------
def _fmt(row) -> str:
    return " ".join(f"{float(c):.17g}" for c in row)


def write_sphere_data(path: Path, state: dict) -> Path:
    """LAMMPS data file, atom_style sphere, diameter 1 and mass 1 (density 6/pi), box [0, L).

    ``state``: ``s`` fractional positions (N, 3), ``v`` and ``w`` velocities (N, 3), ``box`` (3,).
    """
    L = [float(v) for v in state["box"]]
    x = np.asarray(state["s"], float) * np.asarray(L)
    if not np.all(np.isfinite(x)):
        raise ValueError("sphere positions must be finite")
    n = x.shape[0]
    rho = 6.0 / math.pi
    lines = [
        "jamjax state (units lj = jamjax reduced units)",
        "",
        f"{n} atoms",
        "1 atom types",
        "",
        f"0 {L[0]:.17g} xlo xhi",
        f"0 {L[1]:.17g} ylo yhi",
        f"0 {L[2]:.17g} zlo zhi",
        "",
        "Atoms # sphere",
        "",
    ]
    lines += [f"{i + 1} 1 1.0 {rho:.17g} {_fmt(p)}" for i, p in enumerate(x)]
    lines += ["", "Velocities", ""]
    lines += [f"{i + 1} {_fmt(v)} {_fmt(w)}" for i, (v, w) in enumerate(zip(state["v"], state["w"]))]
    path = Path(path)
    return write_atomic(path, "\n".join(lines) + "\n")


def write_grain_data(
    stem: Path,
    grains: Sequence,
    com: np.ndarray,
    quat: np.ndarray,
    box: np.ndarray,
    vcm: np.ndarray | None = None,
    angmom: np.ndarray | None = None,
    bonds: bool = False,
) -> tuple[Path, Path, np.ndarray]:
    """``<stem>.data`` (atom_style bpm/sphere, molecule = grain, every subparticle an atom of mass 1; with
    ``bonds``, a ``Bonds`` section of :func:`jamjax.grains.packing_bonds`, bond type 1)
    and ``<stem>.rigid`` (fix rigid/small infile: each body's mass, COM and space-frame inertia tensor
    from the library grain; the same values LAMMPS would compute from the atoms).

    Atoms are placed by :func:`jamjax.lammps.export.body_atoms`, the placement of the SI export too:
    each COM wrapped into the box, the atoms whole about it, wrapped with the image flags that undo
    the wrap (written as ``ix iy iz``), so every body stays whole across the periodic faces and the
    infile's COM (image 0 0 0) is the one the atoms unwrap about. ``vcm`` and ``angmom`` (G, 3) are
    optional initial COM velocities and space-frame angular momenta (default 0, as jamjax starts).
    Returns the two paths and the body-frame offsets of the atoms written (``(n_atoms, 3)``, in atom
    order).
    """
    from .export import body_atoms, quat_to_matrix

    G = len(grains)
    vcm = np.zeros((G, 3)) if vcm is None else np.asarray(vcm, float)
    angmom = np.zeros((G, 3)) if angmom is None else np.asarray(angmom, float)
    if vcm.shape != (G, 3) or angmom.shape != (G, 3):
        raise ValueError(f"vcm and angmom must be ({G}, 3) for {G} grains")
    if not (np.all(np.isfinite(vcm)) and np.all(np.isfinite(angmom))):
        raise ValueError("grain velocities and angular momenta must be finite")
    placed = body_atoms(grains, com, quat, box)  # checks com, quat and box
    box = np.asarray(box, float).reshape(-1) * np.ones(3)
    R = quat_to_matrix(np.asarray(quat, float))
    rho = 6.0 / math.pi
    atoms = [
        f"{i + 1} {k + 1} 1 1.0 {rho:.17g} {_fmt(p)} {im[0]} {im[1]} {im[2]}"
        for i, (k, p, im) in enumerate(zip(placed.body, placed.x, placed.image))
    ]
    offs, bodies = [], []
    for k, g in enumerate(grains):
        offs.append(np.asarray(g.offsets, float))
        I = R[k] @ np.diag(np.asarray(g.inertia, float)) @ R[k].T
        bodies.append(
            f"{k + 1} {float(g.mass):.17g} {_fmt(placed.com[k])} {I[0, 0]:.17g} {I[1, 1]:.17g} {I[2, 2]:.17g} "
            f"{I[0, 1]:.17g} {I[0, 2]:.17g} {I[1, 2]:.17g} {_fmt(vcm[k])} {_fmt(angmom[k])} 0 0 0"
        )
    stem = Path(stem)
    data, infile = stem.with_name(stem.name + ".data"), stem.with_name(stem.name + ".rigid")
    hdr = [
        "jamjax grain packing (units lj = jamjax reduced units)",
        "",
        f"{len(atoms)} atoms",
        "1 atom types",
        "",
        f"0 {box[0]:.17g} xlo xhi",
        f"0 {box[1]:.17g} ylo yhi",
        f"0 {box[2]:.17g} zlo zhi",
        "",
        "Atoms # bpm/sphere",
        "",
    ]
    text = hdr + atoms
    if bonds:
        from ..grains import packing_bonds

        b = packing_bonds(grains)
        text[3:3] = [f"{len(b)} bonds", "1 bond types"]
        text += ["", "Bonds", ""] + [f"{k + 1} 1 {i + 1} {j + 1}" for k, (i, j) in enumerate(b)]
    data.write_text("\n".join(text) + "\n")
    infile.write_text(
        "# jamjax grains: ID mass xcm ycm zcm ixx iyy izz ixy ixz iyz vxcm vycm vzcm lx ly lz "
        "ixcm iycm izcm\n" + f"{len(bodies)}\n" + "\n".join(bodies) + "\n"
    )
    return data, infile, np.concatenate(offs)


# ----------------------------------------------------------------------------------------------
# the driver
# ----------------------------------------------------------------------------------------------
def _law_line(law) -> str:
    return f"pair_style gran/hertz/history {law.kn!r} {law.kt!r} {law.gamma_n!r} {law.gamma_t!r} {law.mu!r} 1"


_BOX_VARS = [
    "variable Lc{a} internal 1.0",
    "variable e{a} internal 0.0",
    "variable L0{a} internal 1.0",
    "variable dL{a} equal v_Lc{a}*(1.0-v_e{a})^(step-v_kc)-v_L0{a}",
    "variable r{a} equal 0.0",
]


def _box_commands(box, remap: str = "x") -> list[str]:
    cmds = ["variable kc internal 0"]
    for a in "xyz":
        cmds += [c.format(a=a) for c in _BOX_VARS]
    cmds.append("fix comp all deform 1 " + " ".join(f"{a} variable v_dL{a} v_r{a}" for a in "xyz") + f" remap {remap}")
    return cmds


def _sum_by(group: np.ndarray, a: np.ndarray, size: int) -> np.ndarray:
    """Sums of the rows of ``a`` ``(n, ...)`` over each of ``size`` groups (``group`` ``(n,)``: each row's)."""
    flat = a.reshape(len(a), -1)
    sums = [np.bincount(group, flat[:, k], minlength=size) for k in range(flat.shape[1])]
    return np.stack(sums, axis=1).reshape((size,) + a.shape[1:])


def _images(lmp, n: int) -> np.ndarray:
    """The periodic image flags ``(n, 3)`` of the first ``n`` atoms."""
    img = np.asarray(lmp.numpy.extract_atom("image")[:n]).ravel().astype(np.int64)
    # LAMMPS packs image flags as 10-bit fields (x low, then y, then z), offset 512
    return np.stack([(img & 1023) - 512, ((img >> 10) & 1023) - 512, (img >> 20) - 512], axis=1)


def _grain_kinetic(lmp) -> float:
    """Kinetic energy of the bonded grains' rigid-body motions: per molecule, ``M V^2 / 2`` of its centre
    plus ``w . L / 2`` of its rotation (``L`` its angular momentum about the centre, atoms' spins
    included; ``w = I^-1 L``), for unit-mass atoms of diameter 1. This is the quantity ``ke/rigid`` +
    ``erotate/rigid`` give for rigid grains; what it leaves out is the atoms' motion relative to their
    grain, the bonds' vibrations, which never decay below a floor (``docs/validation.md``)."""
    n = lmp.extract_setting("nlocal")
    lo, hi = (np.asarray(b, float) for b in lmp.extract_box()[:2])
    x = np.asarray(lmp.numpy.extract_atom("x")[:n], float) + _images(lmp, n) * (hi - lo)
    v = np.asarray(lmp.numpy.extract_atom("v")[:n], float)
    w = np.asarray(lmp.numpy.extract_atom("omega")[:n], float)
    _, mol = np.unique(np.asarray(lmp.numpy.extract_atom("molecule")[:n]).ravel(), return_inverse=True)
    count = np.bincount(mol).astype(float)
    m = count.size
    V = _sum_by(mol, v, m) / count[:, None]
    r = x - (_sum_by(mol, x, m) / count[:, None])[mol]
    L = _sum_by(mol, np.cross(r, v) + 0.1 * w, m)  # a unit sphere of diameter 1 has I = m d^2 / 10
    inertia = _sum_by(mol, np.einsum("ni,ni->n", r, r)[:, None, None] * np.eye(3) - r[:, :, None] * r[:, None, :], m)
    inertia += 0.1 * count[:, None, None] * np.eye(3)
    omega = np.linalg.solve(inertia, L[:, :, None])[:, :, 0]
    return float(0.5 * np.sum(count * np.sum(V * V, axis=1)) + 0.5 * np.sum(omega * L))


def _grain_remap(lmp, drive: dict, fix_id: str = "comremap") -> None:
    """Carry each grain's atoms with the grain's centre as the box deforms (``fix deform ... remap none``):
    a ``fix external`` callback that, in each step, translates every molecule by the affine displacement of
    its centre of mass from this step's box to the box ``fix deform`` sets at the step's end
    (``drive``: the ``lc``, ``e``, ``kc`` the driver gave the box variables), so forces always see atoms
    and box that agree. This is what ``fix rigid/small`` gets from ``remap x``; bonded grains remapped atom
    by atom would instead be strained themselves by every box increment, and their stiff bonds would ring."""

    def remap(_caller, step, nlocal, _tag, x, f):
        f[:] = 0.0
        if "lc" not in drive:
            return
        lo, hi = (np.asarray(v, float) for v in lmp.extract_box()[:2])
        L0, L = hi - lo, drive["lc"] * (1.0 - drive["e"]) ** (step - drive["kc"])
        if np.array_equal(L, L0):
            return
        mol = np.asarray(lmp.numpy.extract_atom("molecule")[:nlocal]).ravel().astype(np.int64)
        im = _images(lmp, nlocal)
        xu = x + im * L0  # unit masses: a molecule's centre is the mean of its atoms
        count = np.bincount(mol)
        com = _sum_by(mol, xu, count.size)[mol] / count[mol, None]
        # each grain's centre moves affinely about the box centre (fix deform keeps it), and an atom
        # wrapped across a face (image n) also follows that face: its wrapped position moves by n (L0 - L)
        x += (com - 0.5 * (lo + hi)) * (L / L0 - 1.0) + im * (L0 - L)

    lmp.command(f"fix {fix_id} all external pf/callback 1 1")
    lmp.set_fix_external_callback(fix_id, remap)


def _setup(lmp, cmds: list[str], before_run=None) -> None:
    """Issue the set-up ``cmds`` (which define computes ``pv``, ``ket``, ``ker``), the thermo output
    that :func:`_run_jam` reads, and a ``run 0`` so that the computes are current (``before_run(lmp)``
    first, when given)."""
    for c in cmds + [
        "thermo_style custom step c_pv[1] c_pv[2] c_pv[3] c_ket c_ker",
        "thermo 1000000000",
    ]:
        lmp.command(c)
    if before_run is not None:
        before_run(lmp)
    lmp.command("run 0 post no")


def _run_jam(
    lmp,
    controller: PressureController,
    box0: np.ndarray,
    read_every: int,
    max_steps: int,
    solid_volume: float,
    total_mass: float,
    progress: bool,
    label: str,
    substeps: int = 1,
    drive: dict | None = None,
    kinetic=None,
) -> dict:
    """The compression loop: chunks of ``read_every`` increments, controller between chunks. With
    ``substeps`` k > 1 each increment is k LAMMPS steps of dt/k, the box strained by ``1 - (1 - e)^(1/k)``
    per step (so by ``e`` per increment, at the engine's rate in time); steps are counted in increments.
    The stop tests ``kinetic(lmp)`` when given, else the computes ``ket`` + ``ker``."""
    from lammps import LMP_STYLE_GLOBAL, LMP_TYPE_SCALAR, LMP_TYPE_VECTOR

    def read():
        pv = lmp.extract_compute("pv", LMP_STYLE_GLOBAL, LMP_TYPE_VECTOR)
        ke = lmp.extract_compute("ket", LMP_STYLE_GLOBAL, LMP_TYPE_SCALAR) + lmp.extract_compute(
            "ker", LMP_STYLE_GLOBAL, LMP_TYPE_SCALAR
        )
        return [pv[0], pv[1], pv[2]], (ke if kinetic is None else kinetic(lmp)), ke

    setvar = lmp.set_internal_variable
    for k, a in enumerate("xyz"):
        setvar(f"L0{a}", float(box0[k]))
    box = [float(x) for x in box0]
    strain = controller.initial_strain()
    applied = None  # the strain the fix deform variables currently encode
    step, done, reason = 0, False, ""
    first_hold = None
    releases = 0  # hold -> moving transitions (an axis left the band after the box was held)
    p, ke, ke_atoms = [0.0, 0.0, 0.0], 0.0, 0.0
    bar = None
    if progress:
        from rich.progress import BarColumn, TextColumn, TimeElapsedColumn

        from jamjax._progress import progress_bar

        bar = progress_bar(
            TextColumn(f"[bold]LAMMPS {label}"),
            BarColumn(),
            TextColumn("step {task.completed:,}"),
            TextColumn("phi {task.fields[phi]:.4f}"),
            TextColumn("p/p* {task.fields[pr]:.3f}"),
            TextColumn("KE/mass {task.fields[ke]:.2e}"),
            TimeElapsedColumn(),
        )
        bar.__enter__()
        task = bar.add_task("jam", total=max_steps, phi=0.0, pr=0.0, ke=0.0)
    t0 = time.perf_counter()
    try:
        while step < max_steps:
            # jamjax reads after increments 0, 5, 10, ...: a first chunk of one increment, then read_every
            n = 1 if step == 0 else min(read_every, max_steps - step)
            if strain != applied:  # box(step) = L_c (1 - e)^(step - k_c) from the current box on
                setvar("kc", float(step * substeps))
                for k, a in enumerate("xyz"):
                    setvar(f"Lc{a}", box[k])
                    setvar(f"e{a}", strain[k] if substeps == 1 else 1.0 - (1.0 - strain[k]) ** (1.0 / substeps))
                applied = list(strain)
                lc, kc = list(box), step
                if drive is not None:  # what the box variables now say, for _grain_remap
                    drive.update(lc=np.asarray(lc), kc=float(step * substeps),
                                 e=np.array([lmp.extract_variable(f"e{a}") for a in "xyz"], float))  # fmt: skip
            lmp.command(f"run {n * substeps} pre no post no")
            step += n
            box = [lc[k] * (1.0 - strain[k]) ** (step - kc) for k in range(3)]
            p, ke, ke_atoms = read()
            if not (all(math.isfinite(x) for x in p) and math.isfinite(ke) and math.isfinite(ke_atoms)):
                raise RuntimeError(f"LAMMPS {label}: non-finite pressure or kinetic energy at step {step}")
            if (step - 1) % read_every == 0:
                was_held = controller.hold
                strain = controller.update(p)
                releases += was_held and not controller.hold
                if first_hold is None and not any(strain):  # box first held still (p* reached)
                    first_hold = (step, solid_volume / (box[0] * box[1] * box[2]))
                if controller.jammed(p, ke):
                    done = True
                    break
            if bar is not None:
                phi, pr = solid_volume / (box[0] * box[1] * box[2]), sum(p) / 3.0 / controller.p_target
                bar.update(task, completed=step, phi=phi, pr=pr, ke=ke / total_mass)
    finally:
        if bar is not None:
            bar.__exit__(None, None, None)
    wall = time.perf_counter() - t0
    lo, hi = lmp.extract_box()[:2]
    box_lmp = np.asarray(hi) - np.asarray(lo)
    if not np.allclose(box_lmp, box, rtol=1e-9, atol=0.0):
        raise RuntimeError(f"LAMMPS {label}: box {box_lmp} differs from the driven box {box}")
    p = np.asarray(p, float)
    if not done:
        aerr = float(np.max(np.abs(p / controller.p_target - 1)))
        why = []
        if aerr > controller.band:
            why.append(f"pressure off target by {100 * aerr:.1f}%")
        if ke > controller.ke_stop:
            why.append(f"KE/mass {ke / total_mass:.2e} above stop {controller.ke_stop / total_mass:.2e}")
        reason = f"not jammed: step budget {max_steps} exhausted ({'; '.join(why) or 'box not held'})"
    else:
        reason = "jammed"
    return dict(
        phi_J=solid_volume / float(np.prod(box_lmp)),
        steps=step,
        wall_s=wall,
        pressure_over_E=p.tolist(),
        ke_per_mass=ke / total_mass,
        ke_atoms_per_mass=None if kinetic is None else ke_atoms / total_mass,
        converged=done,
        reason=reason,
        box=box_lmp.tolist(),
        first_hold_step=first_hold[0] if first_hold else None,
        phi_at_first_hold=first_hold[1] if first_hold else None,
        hold_releases=int(releases),
    )


def jam_spheres(
    system: System,
    protocol: Protocol | None = None,
    realization: int = 0,
    *,
    seed: int = 0,
    controller: str = "jamjax",
    progress: bool = False,
    state: dict | None = None,
    workdir: Path | None = None,
) -> LammpsJamResult:
    """Jam realization ``realization`` of a sphere ``system`` under ``protocol`` in LAMMPS (1 MPI rank).

    The starting state is the one jamjax inserts (:func:`sphere_start`) unless ``state`` is given
    (``s`` fractional, ``v``, ``w``, ``box``). Monodisperse spheres only (``system.radii`` None).
    """
    protocol = _check(system, protocol)
    if system.radii is not None:
        raise ValueError("jam_spheres supports monodisperse systems (radii=None) only")
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    lammps = load_lammps()
    from ..engine.engine import Engine

    eng = Engine(system, protocol, kernel="jax")  # only its time step, drag and gain are used
    st = sphere_start(system, protocol, realization, seed) if state is None else state
    ctl = PressureController.from_engine(eng, controller)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        data = write_sphere_data(Path(tmp) / "start.data", st)
        lmp = lammps.lammps(cmdargs=list(_CMDARGS))
        try:
            _setup(
                lmp,
                sphere_commands(data, eng)
                + _box_commands(st["box"])
                + [
                    f"timestep {eng.dt!r}",
                    "compute tt all temp",
                    "compute pv all pressure tt",
                    "compute ket all ke",
                    "compute ker all erotate/sphere",
                ],
            )
            setup = time.perf_counter() - t0
            out = _run_jam(
                lmp,
                ctl,
                np.asarray(st["box"], float),
                protocol.read_every,
                protocol.max_steps,
                system.solid_volume,
                float(np.sum(system.mass_array())),
                progress,
                f"spheres r{realization}",
            )
            ver = lmp.version()
            natoms = lmp.get_natoms()
        finally:
            lmp.close()
    return LammpsJamResult(
        **out,
        setup_s=setup,
        controller=controller,
        realization=int(realization),
        n_atoms=natoms,
        n_bodies=system.n,
        lammps_version=ver,
        **_provenance(eng),
    )


def sphere_commands(data: Path, engine, mu: float | None = None) -> list[str]:
    """LAMMPS set-up of a jamjax sphere system: the data file, eqns (1)-(2) as ``gran/hertz/history``
    (at the system's mu, or ``mu``), the neighbour skin, ``nve/sphere`` and jamjax's background drag
    (no box motion, computes or run)."""
    cmds = [
        "units lj",
        "atom_style sphere",
        "dimension 3",
        "boundary p p p",
        "comm_modify vel yes",
        f"read_data {data}",
        _law_line(engine.system.contact_params(mu)),
        "pair_coeff * *",
        f"neighbor {engine.protocol.skin!r} bin",
        "neigh_modify delay 0 every 1 check yes",
        "fix integ all nve/sphere",
        # jamjax's drag (mass 1, inertia 0.4 m r^2 = 0.1): f -= m v / tau, torque -= I w / tau
        f"fix drag all viscous {1.0 / engine.tau_drag!r}",
    ]
    if engine.model.rotation:
        cmds.append(f"fix dragw all viscous/sphere {0.1 / engine.tau_drag!r}")
    return cmds


def grain_commands(
    data: Path, infile: Path, grains: Sequence, engine, substeps: int | None = None, quat: np.ndarray | None = None
) -> list[str]:
    """LAMMPS set-up of a packing of ``grains`` at orientations ``quat`` (no box driving, no output):
    data file, contact law, neighbour list without intra-grain pairs, ``fix rigid/small`` (the ghost
    cutoff of :func:`jamjax.lammps.export.ghost_cutoff`) and jamjax's drag. With ``substeps``,
    the grains are bonded instead (a data file with bonds): ``bond_style bpm/rotational`` with the
    unbreakable beam bonds of :func:`jamjax.lammps.export.bond_coefficients` (E, nu of the system),
    ``fix nve/bpm/sphere`` and a time step of the engine's over ``substeps``."""
    from .export import bond_coefficients, ghost_cutoff

    sc = engine.protocol
    bonded = substeps is not None
    if not bonded and quat is None:
        raise ValueError("rigid grains need their orientations (quat) for the ghost cutoff")
    ghost = ghost_cutoff(grains, quat, bonded=bonded, skin=sc.skin)
    if bonded:
        bc = bond_coefficients(E=1.0, nu=engine.system.nu, length=1.0, radius=0.5)
        integrate = [
            "special_bonds lj 0 1 1 coul 1 1 1",
            "bond_style bpm/rotational break no smooth no",
            f"bond_coeff 1 {bc.line()}",
            "fix integ all nve/bpm/sphere",
        ]
    else:
        integrate = [f"fix integ all rigid/small molecule infile {infile}"]
    return [
        "units lj",
        "atom_style bpm/sphere",
        "atom_modify map array",
        "dimension 3",
        "boundary p p p",
        "newton on off" if bonded else "newton on",
        f"comm_modify vel yes cutoff {ghost!r}",
        f"read_data {data}" + (" extra/special/per/atom 64" if bonded else ""),
        _law_line(engine.system.contact_params()),
        "pair_coeff * *",
        f"neighbor {sc.skin!r} bin",
        # bonded too: a grain's unbonded neighbours do not touch, as within a rigid grain
        "neigh_modify delay 0 every 1 check yes exclude molecule/intra all",
        *integrate,
        # jamjax's drag on each body, F -= M v / tau and T -= I w / tau, as per-atom drag on the
        # unit-mass subparticles: sum_i -(v + w x r_i)/tau = -M v/tau (COM = centroid) and
        # sum_i -r_i x (w x r_i)/tau - 0.1 w/tau = -I w/tau (I has 0.1 m d^2 per sphere).
        # (fix rigid/small's own `langevin 0 0 tau` would do the same but corrupts the rigid-body
        # virial in the LAMMPS release tested; docs/benchmarks.md has the measurement.)
        f"fix drag all viscous {1.0 / engine.tau_drag!r}",
        f"fix dragw all viscous/sphere {0.1 / engine.tau_drag!r}",
        f"timestep {engine.dt / (substeps or 1)!r}",
    ]


@contextlib.contextmanager
def _lone_bonded_grain(grain, engine, substeps: int, speed: float, drag: bool):
    """A LAMMPS instance holding one bonded ``grain`` alone in a periodic box, its subparticles at random
    velocities of rms ``speed``, with the engine's drag or none."""
    if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    lammps = load_lammps()
    side = 2.0 * float(np.max(np.linalg.norm(grain.offsets, axis=1))) + 4.0
    st = {"grains": [grain], "com": np.full((1, 3), side / 2), "quat": np.array([[1.0, 0, 0, 0]]),
          "box": np.full(3, side)}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        data, infile, _ = write_grain_data(Path(tmp) / "g", st["grains"], st["com"], st["quat"], st["box"], bonds=True)
        lmp = lammps.lammps(cmdargs=list(_CMDARGS))
        try:
            cmds = grain_commands(data, infile, st["grains"], engine, substeps)
            cmds = [c for c in cmds if drag or "viscous" not in c]
            for c in cmds + [f"velocity all create {speed**2 / 3.0!r} 1 loop geom", "thermo 1000000000"]:
                lmp.command(c)
            yield lmp
        finally:
            lmp.close()


def bonded_grain_stable(grain, engine, substeps: int, increments: int = 200, speed: float = 1e-3) -> bool:
    """Whether one bonded ``grain`` (alone, no contacts, no drag) stays whole for ``increments`` of the
    ``engine``'s time step run as ``substeps`` LAMMPS steps each, its subparticles started at random
    velocities of rms ``speed`` (d per unit time): the time-step check behind :data:`BOND_SUBSTEPS`."""
    with _lone_bonded_grain(grain, engine, substeps, speed, drag=False) as lmp:
        try:
            lmp.command(f"run {increments * substeps}")
        except Exception as exc:  # LAMMPS stops with "Bond atoms missing" when the bonds blow apart
            if "atoms" in str(exc).lower() or "out of range" in str(exc).lower():
                return False
            raise
        ke = lmp.get_thermo("ke")
        return bool(math.isfinite(ke) and lmp.get_natoms() == grain.n and ke < 100 * speed**2)


def bonded_ke_floor(grain, engine, substeps: int, tau: float = 50.0, speed: float = 1e-3) -> dict:
    """The kinetic energy per unit mass one bonded ``grain`` keeps under the ``engine``'s drag, alone, from
    random velocities of rms ``speed``, after ``tau`` drag times (the drag alone takes a vibration's energy
    down by ``e^-tau``): ``atoms`` (every atom's, the bonds' vibrations included) and ``grain`` (its
    rigid-body motion, :func:`_grain_kinetic`), each the mean over the last quarter of the run."""
    from lammps import LMP_STYLE_GLOBAL, LMP_TYPE_SCALAR

    if not (math.isfinite(tau) and tau > 0):
        raise ValueError(f"tau must be positive, got {tau!r}")
    chunk = max(1, int(round(tau * engine.tau_drag / engine.dt / 20)))
    with _lone_bonded_grain(grain, engine, substeps, speed, drag=True) as lmp:
        for c in ("compute ket all ke", "compute ker all erotate/sphere"):
            lmp.command(c)
        atoms, rigid = [], []
        for k in range(20):
            lmp.command(f"run {chunk * substeps}" + (" pre no post no" if k else ""))
            ke = sum(lmp.extract_compute(c, LMP_STYLE_GLOBAL, LMP_TYPE_SCALAR) for c in ("ket", "ker"))
            atoms.append(ke / grain.n)
            rigid.append(_grain_kinetic(lmp) / grain.n)
    return {"atoms": float(np.mean(atoms[15:])), "grain": float(np.mean(rigid[15:])), "tau": tau,
            "start": 0.5 * speed**2}  # fmt: skip


def jam_grains(
    library,
    system: System,
    protocol: Protocol | None = None,
    realization: int = 0,
    *,
    seed: int = 0,
    controller: str = "jamjax",
    progress: bool = False,
    workdir: Path | None = None,
    return_positions: bool = False,
    bonded: bool = False,
    substeps: int = BOND_SUBSTEPS,
):
    """Jam realization ``realization`` of ``system.n`` rigid grains from ``library`` in LAMMPS.

    The grains, their centres, orientations and box are those :func:`jamjax.grains.jam_library` with
    the same system, protocol and seed would start realization ``realization`` from. ``return_positions`` also returns a
    dict with the final atom positions (unwrapped, id order), molecule IDs and the atoms' body-frame
    offsets, for rigidity checks.

    ``bonded`` jams the paper's model instead (Section 3.4): each grain's subparticles held together by
    ``bpm/rotational`` bonds (mean coordination 12) rather than ``fix rigid/small``. The bonds are far
    stiffer than the contacts at p*, so each increment runs as ``substeps`` LAMMPS steps of the engine's
    time step over ``substeps``; the protocol (strain per increment, reads, stop, step budget) is counted in
    increments as for rigid grains. The KE stop tests the grains' rigid-body kinetic energy
    (:func:`_grain_kinetic`, what the stop tests for rigid grains): the bonds' own vibrations (every atom's
    KE, in ``ke_atoms_per_mass``) settle at a floor that a lone bonded grain under the drag also keeps,
    above the stop (:func:`bonded_ke_floor`).
    """
    if protocol is None:
        protocol = Protocol.default_grains()
    _check(system, protocol)
    if controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {CONTROLLERS}, got {controller!r}")
    if not (isinstance(realization, (int, np.integer)) and realization >= 0):
        raise ValueError(f"realization must be an integer >= 0, got {realization!r}")
    if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    if return_positions and bonded:
        raise ValueError("return_positions reads the rigid bodies; bonded grains have none")
    lammps = load_lammps()
    from ..grains.jam import library_engine

    model, eng = library_engine(library, system, realization + 1, seed, protocol, kernel="jax")
    st = grain_start(model, realization, seed, protocol.phi_init)
    total_mass = model.total_mass(realization)
    ctl = PressureController.from_engine(eng, controller, realization)
    t0 = time.perf_counter()
    extra = None
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        data, infile, offs = write_grain_data(
            Path(tmp) / "start", st["grains"], st["com"], st["quat"], st["box"], bonds=bonded
        )
        drive: dict = {}  # the box variables' values, which the bonded grains' remap follows
        ke = ["compute ket all ke", "compute ker all erotate/sphere"] if bonded else [
            "compute ket all ke/rigid integ", "compute ker all erotate/rigid integ"]  # fmt: skip
        lmp = lammps.lammps(cmdargs=list(_CMDARGS))
        try:
            _setup(
                lmp,
                grain_commands(data, infile, st["grains"], eng, substeps if bonded else None, st["quat"])
                + _box_commands(st["box"], remap="none" if bonded else "x")
                + ["compute pv all pressure NULL virial", *ke],
                partial(_grain_remap, drive=drive) if bonded else None,
            )
            setup = time.perf_counter() - t0
            out = _run_jam(
                lmp,
                ctl,
                st["box"],
                protocol.read_every,
                protocol.max_steps,
                model.solid_volume(realization),
                total_mass,
                progress,
                f"{'bonded' if bonded else 'rigid'} grains r{realization}",
                substeps if bonded else 1,
                drive,
                _grain_kinetic if bonded else None,
            )
            ver = lmp.version()
            natoms = lmp.get_natoms()
            if return_positions:
                # fix deform remaps atoms affinely after each increment; the next increment's
                # set_xv puts them back on their bodies. Stop deforming and take one increment so
                # that the positions read are the bodies' own.
                lmp.command("unfix comp")
                lmp.command("compute rl all rigid/local integ mass inertiax inertiay inertiaz")
                lmp.command("run 1 post no")
                from lammps import LMP_STYLE_LOCAL, LMP_TYPE_ARRAY

                rl = np.array(lmp.numpy.extract_compute("rl", LMP_STYLE_LOCAL, LMP_TYPE_ARRAY), float)
                nloc = lmp.extract_setting("nlocal")
                ids = np.array(lmp.numpy.extract_atom("id")).ravel()[:nloc]
                order = np.argsort(ids)
                x = np.array(lmp.numpy.extract_atom("x"))[:nloc][order]
                im = _images(lmp, nloc)[order]
                mol = np.array(lmp.numpy.extract_atom("molecule")).ravel()[:nloc][order]
                extra = {
                    "x": x + im * np.asarray(out["box"]),
                    "molecule": mol,
                    "offsets": offs,
                    "body_mass": rl[:, 0],
                    "body_inertia": rl[:, 1:4],
                }
        finally:
            lmp.close()
    res = LammpsJamResult(
        **out,
        setup_s=setup,
        controller=controller,
        realization=int(realization),
        n_atoms=natoms,
        n_bodies=system.n,
        lammps_version=ver,
        **_provenance(eng),
    )
    return (res, extra) if return_positions else res


def _provenance(eng) -> dict:
    return dict(
        system=dataclasses.asdict(eng.system),
        protocol=dataclasses.asdict(eng.protocol),
        engine=dict(dt=eng.dt, tau_drag=eng.tau_drag, gain=float(eng.gain), contact_time=eng.contact_time),
    )
