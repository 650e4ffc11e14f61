"""Export of grains and jammed packings to LAMMPS (Martin & Cooper 2025, Section 3.4).

The bond network inside a grain is :func:`jamjax.grains.bpm_bonds`.

* :func:`bond_coefficients`: ``bond_style bpm/rotational`` coefficients from ``E`` and ``nu``.
* :func:`write_molecule`: one grain as a LAMMPS molecule file (template for ``fix pour``/``create_atoms``).
* :func:`write_packing`: a jammed packing of grains (library grains per body, COM positions,
  quaternions ``[w, x, y, z]``, periodic box) as a LAMMPS data file plus an input script using either
  ``fix rigid/small`` (``mode="rigid"``, the model jamjax jams) or ``bond_style bpm/rotational`` with
  ``fix nve/bpm/sphere`` (``mode="bpm"``, deformable grains for high-pressure compaction).
* :func:`export_state`: the same from a jamjax grain state in plain arrays (reduced units, optional
  COM velocities and angular momenta), to continue a jam in LAMMPS.
* :func:`body_atoms`: where each subparticle goes in the periodic box and the image flags that keep
  its body whole across the faces (``fix rigid/small`` rebuilds bodies from them); the data files of
  :mod:`jamjax.lammps.run` use it too.

Units: the files use LAMMPS ``units si``. jamjax lengths (subparticle diameters), stresses (E) and
masses (subparticle masses) convert through :class:`jamjax.engine.units.ReducedUnits` with the subparticle
diameter ``d_sp * grain_diameter_m`` metres (default grain diameter 1 m, the jamjax convention),
``E = 10 GPa`` and ``rho_sp = 1 kg/m^3`` (0.001 g/cm^3, Section 3.2). ``docs/grains.md`` tabulates
the conversion and documents what the paper does not give (the bond-coefficient relationships).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from jamjax.engine.units import PAPER, ReducedUnits
from jamjax.grains import Grain, bpm_bonds, packing_bonds

__all__ = [
    "BondCoefficients",
    "bond_coefficients",
    "quat_to_matrix",
    "write_molecule",
    "write_packing",
    "export_state",
    "BodyAtoms",
    "body_atoms",
    "packing_positions",
    "export_units",
    "rigid_extent",
    "ghost_cutoff",
]


# ------------------------------------------------------------------------------------------------
# Bond coefficients
# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class BondCoefficients:
    """``bond_style bpm/rotational`` coefficients, in the units they are given (SI in exports)."""

    kr: float  #: radial stiffness, force/distance
    ks: float  #: shear stiffness, force/distance
    kt: float  #: twist stiffness, force*distance/radian
    kb: float  #: bending stiffness, force*distance/radian
    fcr: float = 1e300  #: critical radial force (unbreakable: grains are effectively rigid)
    fcs: float = 1e300
    tct: float = 1e300
    tcb: float = 1e300
    gamma_n: float = 0.0  #: damping, force/velocity
    gamma_s: float = 0.0
    gamma_r: float = 0.0
    gamma_t: float = 0.0

    def line(self) -> str:
        v = dataclasses.astuple(self)
        return " ".join(f"{x:.10g}" for x in v)


def bond_coefficients(
    E: float = 1.0, nu: float = PAPER.nu, length: float = 1.0, radius: float = 0.5, damping: float = 0.0
) -> BondCoefficients:
    """Bond stiffnesses of a cylindrical elastic beam joining two subparticles.

    The paper takes the microscale bond properties from the relationships of its ref. 54 (Martin
    & Cooper 2024, Comput. Part. Mech. 11, 1463) but does not print them; jamjax uses the
    standard beam (parallel-bond) relations for a cylinder of radius ``radius`` (default: the
    subparticle radius) and length ``length`` (default: one diameter), with ``G = E / (2 (1 + nu))``::

        A = pi r^2,  I = pi r^4 / 4,  J = 2 I
        k_r = E A / L,  k_s = G A / L,  k_t = G J / L,  k_b = E I / L

    Grains are effectively rigid in the paper, so the bonds are made unbreakable (critical forces
    1e300) and the exact stiffness only sets how rigid. ``damping`` (force/velocity; default 0) sets
    ``gamma_n = gamma_s`` and ``gamma_r = gamma_t = damping r^2``. Arguments are in any consistent
    units (reduced: E = 1, length in d).
    """
    for name, v in (("E", E), ("length", length), ("radius", radius)):
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name} must be positive, got {v}")
    if not (-1.0 < nu < 0.5):
        raise ValueError(f"nu must lie in (-1, 0.5), got {nu}")
    G = E / (2.0 * (1.0 + nu))
    A = math.pi * radius**2
    Ib = math.pi * radius**4 / 4.0
    return BondCoefficients(
        kr=E * A / length,
        ks=G * A / length,
        kt=G * 2.0 * Ib / length,
        kb=E * Ib / length,
        gamma_n=damping,
        gamma_s=damping,
        gamma_r=damping * radius**2,
        gamma_t=damping * radius**2,
    )


# ------------------------------------------------------------------------------------------------
# Geometry
# ------------------------------------------------------------------------------------------------
def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions ``[w, x, y, z]`` (body -> lab)."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 4:
        raise ValueError(f"quaternions must have 4 components [w, x, y, z], got shape {q.shape}")
    nrm = np.linalg.norm(q, axis=-1)
    if not np.all(np.isfinite(nrm)) or np.any(nrm < 1e-12):
        raise ValueError("quaternions must be finite and non-zero")
    return Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_matrix().reshape(q.shape[:-1] + (3, 3))


def rigid_extent(grains: Sequence[Grain], quat: np.ndarray) -> float:
    """The ghost cutoff ``fix rigid/small`` needs for ``grains`` at orientations ``quat``, in subparticle
    diameters: the largest distance from a body's owning atom to its other atoms. LAMMPS makes the owner
    the atom nearest the centre of the body's bounding box in the box frame (so the extent depends on the
    orientation) and stops at set-up when the ghost cutoff is shorter than this extent."""
    R = quat_to_matrix(np.asarray(quat, float).reshape(-1, 4))
    if len(R) != len(grains):
        raise ValueError(f"{len(grains)} grains but {len(R)} orientations")
    reach = 0.0
    for g, Rk in zip(grains, R):
        r = np.asarray(g.offsets, float) @ Rk.T
        owner = r[np.argmin(np.linalg.norm(r - 0.5 * (r.min(0) + r.max(0)), axis=1))]
        reach = max(reach, float(np.max(np.linalg.norm(r - owner, axis=1))))
    return reach


def ghost_cutoff(
    grains: Sequence[Grain], quat: np.ndarray, *, bonded: bool, skin: float, coordination: float = 12.0
) -> float:
    """``comm_modify cutoff`` for a packing of ``grains``, in subparticle diameters. Rigid bodies need
    :func:`rigid_extent` (LAMMPS widens the halo to the pair cutoff plus ``skin`` by itself); bonded
    atoms need ghosts only as far as their :func:`~jamjax.grains.bpm_bonds` partners (at mean
    ``coordination``) and contacts. A wider halo only adds ghosts to exchange every step."""
    if bonded:
        bond = lambda g: g.offsets[bpm_bonds(g, coordination)]  # noqa: E731
        reach = max(float(np.max(np.linalg.norm(np.diff(bond(g), axis=1), axis=-1))) for g in grains)
        return max(reach, 1.0) + skin + 0.1
    return rigid_extent(grains, quat) + 0.1


def _check_packing(grains: Sequence[Grain], com: np.ndarray, quat: np.ndarray, box: np.ndarray):
    grains = list(grains)
    com = np.asarray(com, dtype=np.float64)
    quat = np.asarray(quat, dtype=np.float64)
    box = np.asarray(box, dtype=np.float64).reshape(-1)
    G = len(grains)
    if G == 0:
        raise ValueError("no grains to export")
    if com.shape != (G, 3):
        raise ValueError(f"com must be ({G}, 3) for {G} grains, got {com.shape}")
    if not np.all(np.isfinite(com)):
        raise ValueError("grain centres (com) must be finite")
    if quat.shape != (G, 4):
        raise ValueError(f"quat must be ({G}, 4) [w, x, y, z] for {G} grains, got {quat.shape}")
    if box.size == 1:
        box = np.repeat(box, 3)
    if box.shape != (3,) or not np.all(np.isfinite(box)) or np.any(box <= 0):
        raise ValueError(f"box must be 3 positive side lengths, got {box}")
    for i, g in enumerate(grains):
        if not isinstance(g, Grain):
            raise ValueError(f"grain {i} is a {type(g).__name__}, not a jamjax.grains.Grain")
    return grains, com, quat, box


def _wrap(x: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``x`` wrapped into ``[0, box)`` and the integer image ``k`` with ``x = wrapped + k box``."""
    k = np.floor(x / box)
    w = x - k * box
    # floor and the subtraction round: a coordinate just below 0 can come out as box itself (fold it
    # onto 0, one image up) and one just below a multiple of box as a tiny negative (clamp it to 0)
    hi = w >= box
    w = np.where(hi, w - box, w)
    w = np.where(w < 0, 0.0, w)
    return w, (k + hi).astype(np.int64)


class BodyAtoms(NamedTuple):
    """Subparticles of a packing as a LAMMPS data file stores them (see :func:`body_atoms`)."""

    x: np.ndarray  #: (n, 3) positions wrapped into ``[0, box)``
    image: np.ndarray  #: (n, 3) int64 image flags: ``x + image * box`` is each body whole about ``com``
    body: np.ndarray  #: (n,) body index of each subparticle (grain order, then subparticle order)
    com: np.ndarray  #: (G, 3) body centres wrapped into ``[0, box)`` (image flag 0)
    r: np.ndarray  #: (n, 3) lab-frame offsets from the body centre, ``R(q) offsets``


def body_atoms(grains: Sequence[Grain], com: np.ndarray, quat: np.ndarray, box: np.ndarray) -> BodyAtoms:
    """Every subparticle of a packing with the image flags that keep each body whole.

    Each body's centre is wrapped into ``[0, box)`` first; its subparticles are placed about that
    centre (``com + R(q) offsets``, not wrapped: the body is contiguous), then each is wrapped into
    the box and given the image flag that undoes the wrap. ``fix rigid/small`` rebuilds a body by
    unwrapping its atoms with their image flags, so a body that straddles a periodic face comes out
    whole only with these flags in the data file; bonded (BPM) atoms need none but take no harm.
    Lengths in any unit (jamjax: subparticle diameters); the caller scales the result.
    """
    grains, com, quat, box = _check_packing(grains, com, quat, box)
    R = quat_to_matrix(quat)
    c, _ = _wrap(com, box)
    r = np.concatenate([g.offsets @ R[i].T for i, g in enumerate(grains)])
    body = np.concatenate([np.full(g.n, i) for i, g in enumerate(grains)])
    x, image = _wrap(c[body] + r, box)
    return BodyAtoms(x=x, image=image, body=body, com=c, r=r)


def packing_positions(grains: Sequence[Grain], com: np.ndarray, quat: np.ndarray, box: np.ndarray):
    """Lab-frame subparticle centres (wrapped into ``[0, box)``) and body index per subparticle.

    The image flags that keep each body whole are :func:`body_atoms`' ``image``."""
    a = body_atoms(grains, com, quat, box)
    return a.x, a.body


def export_units(d_sp: float, grain_diameter_m: float = 1.0) -> ReducedUnits:
    """The :class:`ReducedUnits` of an export: subparticle diameter ``d_sp * grain_diameter_m`` m."""
    return ReducedUnits(diameter_m=float(d_sp) * float(grain_diameter_m))


# ------------------------------------------------------------------------------------------------
# Files
# ------------------------------------------------------------------------------------------------
def write_molecule(
    grain: Grain, path: str | Path, *, grain_diameter_m: float = 1.0, bonds: bool = True, coordination: float = 12.0
) -> Path:
    """Write ``grain`` as a LAMMPS molecule file (SI units; sections Coords, Types, Diameters,
    Masses and, with ``bonds``, Bonds of type 1; LAMMPS generates the special lists)."""
    u = export_units(grain.d_sp, grain_diameter_m)
    L, m = u.length_m, u.mass_kg
    x = grain.offsets * L
    lines = [
        f"# jamjax grain {grain.name or ''} d_sp={grain.d_sp:g} n={grain.n} (units si, subparticle diameter {L:.6g} m)",
        "",
        f"{grain.n} atoms",
    ]
    b = bpm_bonds(grain, coordination) if bonds else np.zeros((0, 2), int)
    if bonds:
        lines.append(f"{b.shape[0]} bonds")
    lines += ["", "Coords", ""]
    lines += [f"{i + 1} {p[0]:.12g} {p[1]:.12g} {p[2]:.12g}" for i, p in enumerate(x)]
    lines += ["", "Types", ""] + [f"{i + 1} 1" for i in range(grain.n)]
    lines += ["", "Diameters", ""] + [f"{i + 1} {L:.12g}" for i in range(grain.n)]
    lines += ["", "Masses", ""] + [f"{i + 1} {m:.12g}" for i in range(grain.n)]
    if bonds:
        lines += ["", "Bonds", ""] + [f"{k + 1} 1 {i + 1} {j + 1}" for k, (i, j) in enumerate(b)]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _body_velocities(grains: list[Grain], quat: np.ndarray, vcm, angmom) -> tuple[np.ndarray, np.ndarray] | None:
    """Per-body COM velocities and angular velocities ``omega = R I^-1 R^T L`` (reduced units), or
    None when neither ``vcm`` nor ``angmom`` is given."""
    if vcm is None and angmom is None:
        return None
    G = len(grains)
    out = []
    for name, a in (("vcm", vcm), ("angmom", angmom)):
        a = np.zeros((G, 3)) if a is None else np.asarray(a, dtype=np.float64)
        if a.shape != (G, 3):
            raise ValueError(f"{name} must be ({G}, 3) for {G} grains, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name} must be finite")
        out.append(a)
    v, Lm = out
    R = quat_to_matrix(quat)
    inertia = np.array([np.asarray(g.inertia, dtype=np.float64) for g in grains])
    w = np.einsum("gij,gj->gi", R, np.einsum("gji,gj->gi", R, Lm) / inertia)
    return v, w


def write_packing(
    grains: Sequence[Grain],
    com: np.ndarray,
    quat: np.ndarray,
    box: np.ndarray,
    stem: str | Path,
    *,
    mode: str = "rigid",
    mu: float = 0.0,
    grain_diameter_m: float = 1.0,
    gamma_si: float = PAPER.gamma_si,
    nu: float = PAPER.nu,
    E_pa: float = PAPER.E_pa,
    dt_frac: float = 0.02,
    run_steps: int = 1000,
    coordination: float = 12.0,
    vcm: np.ndarray | None = None,
    angmom: np.ndarray | None = None,
    p_over_E: float = PAPER.p_over_E,
) -> tuple[Path, Path]:
    """Write ``<stem>.data`` and ``<stem>.in`` for a jammed packing of rigid grains.

    Parameters
    ----------
    grains: the library grain of each body (G of them; repeats allowed).
    com: (G, 3) centres of mass, subparticle diameters. quat: (G, 4) ``[w, x, y, z]`` body -> lab.
    box: (3,) periodic box sides, subparticle diameters (origin at 0).
    mode: ``"rigid"`` (``fix rigid/small molecule``, no bonds) or ``"bpm"`` (mean-coordination-12
        ``bpm/rotational`` bonds, ``fix nve/bpm/sphere``).
    mu: intergranular friction of ``pair_style gran/hertz/history`` (the law of :mod:`jamjax.engine.contact`).
    dt_frac: time step in units of ``t0 = sqrt(m_sp / (E d))``.
    run_steps: steps of the holding run the script ends with (edit to compact further).
    vcm, angmom: optional (G, 3) COM velocities (``d / t0``) and space-frame angular momenta
        (``m d^2 / t0``); given, the data file gets a ``Velocities`` section (see :func:`export_state`).
    p_over_E: the packing's pressure, for the script's comment only.

    Returns the data-file and input-script paths. Atom style ``bpm/sphere`` (molecule ID = body)
    serves both modes. Each ``Atoms`` row is ``id mol type diameter density x y z ix iy iz``: the
    image flags of :func:`body_atoms` keep every body whole across the periodic faces.
    """
    if mode not in ("rigid", "bpm"):
        raise ValueError(f"mode must be 'rigid' or 'bpm', got {mode!r}")
    if not (math.isfinite(mu) and mu >= 0):
        raise ValueError(f"mu must be >= 0, got {mu}")
    if not (isinstance(run_steps, (int, np.integer)) and run_steps >= 0):
        raise ValueError(f"run_steps must be an integer >= 0, got {run_steps!r}")
    grains, com, quat, box = _check_packing(grains, com, quat, box)
    dsp = {round(g.d_sp, 12) for g in grains}
    if len(dsp) != 1:
        raise ValueError(f"all grains of a packing must share one d_sp, got {sorted(dsp)}")
    vel = _body_velocities(grains, quat, vcm, angmom)
    u = ReducedUnits(diameter_m=grains[0].d_sp * grain_diameter_m, E_pa=E_pa)
    L = u.length_m
    atoms = body_atoms(grains, com, quat, box)
    pos = atoms.x * L
    n = pos.shape[0]
    rho = u.rho_kg_m3
    bonds_arr = packing_bonds(grains, coordination) if mode == "bpm" else np.zeros((0, 2), int)

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    data, inp = stem.with_name(stem.name + ".data"), stem.with_name(stem.name + ".in")  # a stem may hold dots
    hdr = [
        f"LAMMPS data file from jamjax: {len(grains)} grains, {n} subparticles, d_sp={grains[0].d_sp:g}, "
        f"units si (subparticle diameter {L:.6g} m)",
        "",
        f"{n} atoms",
        "1 atom types",
    ]
    if mode == "bpm":
        hdr += [f"{bonds_arr.shape[0]} bonds", "1 bond types"]
    hdr += [
        "",
        f"0 {box[0] * L:.12g} xlo xhi",
        f"0 {box[1] * L:.12g} ylo yhi",
        f"0 {box[2] * L:.12g} zlo zhi",
        "",
        "Atoms # bpm/sphere",
        "",
    ]
    rows = [
        f"{i + 1} {atoms.body[i] + 1} 1 {L:.12g} {rho:.12g} {p[0]:.12g} {p[1]:.12g} {p[2]:.12g} {im[0]} {im[1]} {im[2]}"
        for i, (p, im) in enumerate(zip(pos, atoms.image))
    ]
    text = hdr + rows
    if vel is not None:
        # an atom of a body moving with (v, omega) has velocity v + omega x r and spins at omega, so
        # fix rigid/small sums them back to the body's v and L (its inertia includes each sphere's
        # own 0.1 m d^2, as jamjax's does)
        v, w = vel
        va = (v[atoms.body] + np.cross(w[atoms.body], atoms.r)) * u.velocity_m_s
        wa = w[atoms.body] / u.time_s
        text += ["", "Velocities", ""]
        text += [f"{i + 1} " + " ".join(f"{c:.12g}" for c in (*a, *b)) for i, (a, b) in enumerate(zip(va, wa))]
    if mode == "bpm":
        text += ["", "Bonds", ""] + [f"{k + 1} 1 {i + 1} {j + 1}" for k, (i, j) in enumerate(bonds_arr)]
    data.write_text("\n".join(text) + "\n")

    from jamjax.engine.contact import ContactParams

    law = ContactParams.from_material(E=1.0, nu=nu, mu=mu)
    kn, kt = law.kn * E_pa, law.kt * E_pa  # pressure units for gran/hertz/history
    dt = dt_frac * u.time_s
    ghost = ghost_cutoff(grains, quat, bonded=mode == "bpm", skin=0.3, coordination=coordination) * L
    s = [
        f"# jamjax export: {len(grains)} grains ({mode}), units si; see docs/grains.md",
        "units si",
        "atom_style bpm/sphere",
        "dimension 3",
        "boundary p p p",
        "newton on off" if mode == "bpm" else "newton on",
        f"comm_modify vel yes cutoff {ghost:.10g}",
        f"read_data {data.name}" + (" extra/special/per/atom 64" if mode == "bpm" else ""),
        "",
        f"pair_style gran/hertz/history {kn:.10g} {kt:.10g} {gamma_si:.10g} {gamma_si / 2:.10g} {mu:.10g} 1",
        "pair_coeff * *",
        f"neighbor {0.3 * L:.10g} bin",
        "neigh_modify delay 0 every 1 check yes exclude molecule/intra all",
    ]
    if mode == "bpm":
        bc = bond_coefficients(E=E_pa, nu=nu, length=L, radius=L / 2.0)
        s += [
            "special_bonds lj 0 1 1 coul 1 1 1",
            "bond_style bpm/rotational break no smooth no",
            # BondCoefficients.line() order: kr ks kt kb fcr fcs tct tcb gamma_n gamma_s gamma_r
            # gamma_t, the order in which BondBPMRotational::coeff() (src/BPM/bond_bpm_rotational.cpp)
            # reads its 12 values: the critical twist torque tct before the critical bending torque
            # tcb, whereas the bond_style doc page lists tau_b,c before tau_t,c. Harmless while both
            # are 1e300, but a breakable export must follow the source;
            # test_lammps_bond_coeff_order checks it against the LAMMPS binary.
            f"bond_coeff 1 {bc.line()}",
            "fix integ all nve/bpm/sphere",
        ]
    else:
        s += ["fix integ all rigid/small molecule"]
    s += [
        f"timestep {dt:.10g}",
        "compute tsph all temp/sphere",
        "compute kea all ke",
        "compute pr all pressure NULL virial",
        "thermo_style custom step temp c_kea c_pr c_pr[1] c_pr[2] c_pr[3] vol",
        "thermo_modify temp tsph",
        "thermo 100",
        f"# pressure in Pa; the jammed state was at p/E ~ {p_over_E:g} (p ~ {p_over_E * E_pa:.3g} Pa)",
        "# continue to high-pressure compaction e.g. with: fix comp all deform 1 x erate -1e-3 y erate -1e-3 "
        "z erate -1e-3 remap x",
        f"run {int(run_steps)}",
    ]
    inp.write_text("\n".join(s) + "\n")
    return data, inp


def export_state(
    stem: str | Path,
    grains: Sequence[Grain],
    com: np.ndarray,
    quat: np.ndarray,
    box: np.ndarray | float,
    *,
    vcm: np.ndarray | None = None,
    angmom: np.ndarray | None = None,
    mode: str = "rigid",
    mu: float = 0.0,
    p_over_E: float = PAPER.p_over_E,
    grain_diameter_m: float = 1.0,
    gamma_si: float = PAPER.gamma_si,
    nu: float = PAPER.nu,
    E_pa: float = PAPER.E_pa,
    dt_frac: float = 0.02,
    run_steps: int = 1000,
    coordination: float = 12.0,
) -> tuple[Path, Path]:
    """Write a jamjax grain state as ``<stem>.data`` + ``<stem>.in``, to continue it in LAMMPS.

    This is what a jam needs to go on on an MPI cluster (``mpirun lmp -in <stem>.in``): the bodies
    where jamjax left them, moving as jamjax had them moving, under the same contact law. It takes
    plain arrays (nothing of the engine), all in jamjax's reduced units: length = subparticle
    diameter ``d``, mass = subparticle mass ``m``, stress = ``E``, time ``t0 = sqrt(m / (E d))``.

    Parameters
    ----------
    stem: output path without suffix; ``.data`` and ``.in`` are added (folders are created).
    grains: the :class:`~jamjax.grains.Grain` of each of the G bodies, in body order (repeats
        allowed; all of one ``d_sp``). Its ``offsets`` are the body frame (principal axes, COM at 0).
    com: (G, 3) absolute centre-of-mass positions, ``d``, origin at the box corner (e.g. fractional
        positions times ``box``). Any periodic image may be given: each centre is wrapped into the
        box, the body's atoms placed whole about it and given image flags (:func:`body_atoms`).
    quat: (G, 4) orientations ``[w, x, y, z]`` (scalar first), rotating body frame -> lab frame.
        Must be unit quaternions to within 1e-5 (float32 states pass); they are renormalised.
    box: (3,) periodic box side lengths, ``d`` (or one number for a cube); the box is ``[0, box)``.
    vcm: optional (G, 3) centre-of-mass velocities, ``d / t0`` (default 0).
    angmom: optional (G, 3) space-frame angular momenta about the COM, ``m d^2 / t0`` (default
        0); the angular velocity is ``R I^-1 R^T L`` with the grain's principal moments ``inertia``.
        With either given, the data file carries a ``Velocities`` section (per atom ``v + omega x
        r`` and spin ``omega``), which ``fix rigid/small`` sums back to each body's ``vcm`` and
        ``angmom`` and ``fix nve/bpm/sphere`` integrates as it stands.
    mode: ``"rigid"`` (``fix rigid/small molecule``: the model jamjax jams) or ``"bpm"``
        (``bond_style bpm/rotational`` bonds of coordination ``coordination``, deformable grains).
    mu: intergranular friction; p_over_E: the state's pressure / E (written as a comment only).
    grain_diameter_m, E_pa, nu, gamma_si, dt_frac, run_steps: as :func:`write_packing`.

    The files are LAMMPS ``units si``: lengths are scaled by the subparticle diameter
    ``d_sp * grain_diameter_m`` metres, masses by ``m = rho_sp pi d^3 / 6`` (``rho_sp = 1 kg/m^3``),
    stresses by ``E_pa``, times by ``t0`` (:func:`export_units`, ``docs/grains.md``).
    Returns the data-file and input-script paths.
    """
    quat = np.asarray(quat, dtype=np.float64)
    if quat.ndim == 2 and quat.shape[1] == 4:
        nrm = np.linalg.norm(quat, axis=1)
        bad = np.flatnonzero(~(np.abs(nrm - 1.0) <= 1e-5))
        if bad.size:
            raise ValueError(
                f"quat must be unit quaternions [w, x, y, z]; body {int(bad[0])} has norm {nrm[bad[0]]!r} "
                "(normalise the state's orientations before exporting)"
            )
        quat = quat / nrm[:, None]
    return write_packing(
        grains,
        com,
        quat,
        box,
        stem,
        mode=mode,
        mu=mu,
        grain_diameter_m=grain_diameter_m,
        gamma_si=gamma_si,
        nu=nu,
        E_pa=E_pa,
        dt_frac=dt_frac,
        run_steps=run_steps,
        coordination=coordination,
        vcm=vcm,
        angmom=angmom,
        p_over_E=p_over_E,
    )
