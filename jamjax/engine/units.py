"""Units: the paper's SI values and the reduced units the simulator works in.

This is the one place where SI meets reduced units. Inside the simulator:

* length in **subparticle diameters** ``d`` (a sphere scene: sphere diameters),
* stress in **Young's modulus** ``E`` (so the target pressure is simply ``p/E``),
* mass in **subparticle masses** ``m = rho_sp * pi d^3 / 6``,
* hence force in ``E d^2``, energy in ``E d^3``, time in ``t0 = sqrt(m / (E d))``,
  velocity in ``d / t0`` and LAMMPS's granular damping ``gamma`` (SI unit 1/(m s), the
  ``gamma_n`` of ``pair_style gran/hertz/history``) in ``1 / (d t0)``.

The paper (Martin & Cooper 2025, Sections 3.2-3.3 and 5) gives E = 10 GPa, rho_sp = 0.001 g/cm^3,
gamma = 0.001 (printed "N m s^-1"; in LAMMPS's si units the coefficient is per length per time),
p/E = 1e-5 and the kinetic-energy stop ``n_gp rho_sp V_sp 1e-18 J``, i.e. a kinetic energy per unit
mass of 1e-18 m^2/s^2. It does not state Poisson's ratio (we use nu = 0.3) nor the SI length of a
subparticle: the paper measures lengths in grain diameters (d_sp = subparticle / grain diameter), so
we take the grain diameter as 1 m, i.e. a subparticle diameter of ``d_sp`` metres (1 m for a
sphere scene). Both are parameters here, so another reading reproduces exactly through
:class:`ReducedUnits`.
"""

from __future__ import annotations

import dataclasses
import math

__all__ = ["PaperSI", "ReducedUnits", "PAPER"]


@dataclasses.dataclass(frozen=True)
class PaperSI:
    """The paper's material and protocol constants, in SI units."""

    E_pa: float = 10e9  #: Young's modulus (Pa)
    nu: float = 0.3  #: Poisson's ratio (not stated in the paper; our choice)
    rho_sp_kg_m3: float = 1.0  #: subparticle density, 0.001 g/cm^3 = 1 kg/m^3
    gamma_si: float = 1e-3  #: LAMMPS gamma_n, 1/(m s); gamma_t = gamma_n / 2
    p_over_E: float = 1e-5  #: target isostatic pressure / E
    ke_per_mass_si: float = 1e-18  #: kinetic-energy stop per unit mass, J/kg = m^2/s^2


PAPER = PaperSI()


@dataclasses.dataclass(frozen=True)
class ReducedUnits:
    """Conversion factors between SI and jamjax reduced units.

    Parameters
    ----------
    diameter_m:
        SI diameter of one subparticle (the length unit), metres.
    E_pa:
        Young's modulus (the stress unit), Pa.
    rho_kg_m3:
        Subparticle density, kg/m^3 (with ``diameter_m`` it fixes the mass unit).
    """

    diameter_m: float = 1.0
    E_pa: float = PAPER.E_pa
    rho_kg_m3: float = PAPER.rho_sp_kg_m3

    def __post_init__(self) -> None:
        for name in ("diameter_m", "E_pa", "rho_kg_m3"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ReducedUnits.{name} must be a positive finite number, got {v!r}")

    # --- unit sizes (SI value of one reduced unit) --------------------------------------------
    @property
    def length_m(self) -> float:
        return self.diameter_m

    @property
    def mass_kg(self) -> float:
        return self.rho_kg_m3 * math.pi * self.diameter_m**3 / 6.0

    @property
    def stress_pa(self) -> float:
        return self.E_pa

    @property
    def force_n(self) -> float:
        return self.E_pa * self.diameter_m**2

    @property
    def energy_j(self) -> float:
        return self.E_pa * self.diameter_m**3

    @property
    def time_s(self) -> float:
        return math.sqrt(self.mass_kg / (self.E_pa * self.diameter_m))

    @property
    def velocity_m_s(self) -> float:
        return self.length_m / self.time_s

    @property
    def gamma_si(self) -> float:
        """SI value (1/(m s)) of one reduced unit of LAMMPS's gamma_n."""
        return 1.0 / (self.length_m * self.time_s)

    # --- conversions ------------------------------------------------------------------------
    def to_reduced(self, value: float, kind: str) -> float:
        """Convert an SI ``value`` of the given ``kind`` to reduced units."""
        return value / self._unit(kind)

    def to_si(self, value: float, kind: str) -> float:
        """Convert a reduced ``value`` of the given ``kind`` to SI units."""
        return value * self._unit(kind)

    _KINDS = {
        "length": "length_m",
        "mass": "mass_kg",
        "stress": "stress_pa",
        "force": "force_n",
        "energy": "energy_j",
        "time": "time_s",
        "velocity": "velocity_m_s",
        "gamma": "gamma_si",
        "energy_per_mass": None,
    }

    def _unit(self, kind: str) -> float:
        if kind not in self._KINDS:
            raise ValueError(f"unknown quantity kind {kind!r}; use one of {sorted(self._KINDS)}")
        if kind == "energy_per_mass":
            return self.velocity_m_s**2
        return getattr(self, self._KINDS[kind])

    # --- the paper's protocol constants in these units ----------------------------------------
    def paper_gamma(self, paper: PaperSI = PAPER) -> float:
        """The paper's gamma_n in reduced units (about 7e-9 for 1 m subparticles: negligible)."""
        return self.to_reduced(paper.gamma_si, "gamma")

    def paper_ke_per_mass(self, paper: PaperSI = PAPER) -> float:
        """The paper's kinetic-energy stop per unit mass, reduced (5.2e-29 for 1 m subparticles)."""
        return self.to_reduced(paper.ke_per_mass_si, "energy_per_mass")
