"""What is jammed and how: the physical :class:`System` and the compression :class:`Protocol`.

Both are frozen values in reduced units (:mod:`jamjax.engine.units`: lengths in subparticle
diameters, stresses in E, masses in subparticle masses). They are kept apart because they vary
independently: the same grains are jammed fast to explore and slowly to compare with the paper, and
one protocol serves every friction of a sweep.

* :class:`System`: the bodies (``n`` spheres, or ``n`` grains of a library), their radii, the
  material (``nu``, the LAMMPS damping ``gamma_n``), the friction ``mu`` and the floating-point
  ``dtype``. ``System()`` is the default scene that ``jamjax jam`` runs.
* :class:`Protocol`: the dilute start, the strain cap and its schedule, the pressure target and
  band, the kinetic-energy stop, the time step, the background drag and the step budget (the paper's
  Sections 3.2 and 5). Every preset has one home: :meth:`Protocol.default` (what ``Protocol()``
  gives, and what ``jamjax jam`` runs), :meth:`Protocol.default_grains` and :meth:`Protocol.paper`.
  docs/accuracy.md explains how the defaults were chosen; docs/reports holds the measurements.
* :class:`Effects`: which physics terms the compiled step contains. It is *structure*, fixed before
  ``jit``; the *values* (mu, stiffnesses, damping, time step, strain cap) are traced parameters
  (:class:`jamjax.engine.contact.ContactParams`, :class:`jamjax.engine.engine.StepParams`), so one
  compile serves every value of mu > 0.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING, Literal

import numpy as np

from .units import PAPER, ReducedUnits

if TYPE_CHECKING:  # config stays free of jax, so that the CLI's help can read the defaults cheaply
    from .contact import ContactParams

__all__ = ["System", "Protocol", "Effects", "FLOAT32_KE_FLOOR", "contact_time", "sphere_gain"]

#: The smallest kinetic-energy stop (per unit mass, reduced) that float32 can resolve: float32 forces of
#: order p* d^2 carry round-off that keeps a held packing's kinetic energy above this level
#: (scripts/float32_floor.py measures where it stalls; docs/reports/benchmarks.md), with a margin.
FLOAT32_KE_FLOOR = 1e-12


def _need(cls: str, cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(f"{cls}: {msg}")


def _finite(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)


@dataclasses.dataclass(frozen=True)
class Effects:
    """Physics terms present in the compiled step (static structure, chosen before ``jit``)."""

    friction: bool  #: tangential history spring + Coulomb cap
    rotation: bool  #: angular velocities and torques
    damping: bool  #: contact viscous damping (gamma_n > 0)

    def __or__(self, other: Effects) -> Effects:
        """The effects both need (a batch mixing systems compiles the union)."""
        return Effects(*(a or b for a, b in zip(dataclasses.astuple(self), dataclasses.astuple(other))))


@dataclasses.dataclass(frozen=True)
class System:
    """Monodisperse (or given-radii) frictional Hertz spheres, or the grains of a library.

    For a grain library (:func:`jamjax.grains.jam_library`) ``n`` is the number of grains and
    ``radii`` is unused (subparticles have diameter 1).
    """

    n: int = 400  #: number of bodies
    mu: float = 0.2  #: Coulomb friction coefficient (eqn 2)
    radii: tuple[float, ...] | None = None  #: per-sphere radii; None = all 0.5 (diameter 1)
    nu: float = PAPER.nu  #: Poisson's ratio (the paper does not state it)
    gamma_n: float = ReducedUnits().paper_gamma()  #: LAMMPS gamma_n, reduced; gamma_t = gamma_n/2
    dtype: Literal["float64", "float32"] = "float64"  #: positions, velocities and forces

    def __post_init__(self) -> None:
        need = lambda c, m: _need("System", c, m)  # noqa: E731
        need(
            isinstance(self.n, (int, np.integer)) and not isinstance(self.n, bool) and self.n >= 2,
            f"n must be an integer >= 2, got {self.n!r}",
        )
        for name in ("mu", "nu", "gamma_n"):
            need(_finite(getattr(self, name)), f"{name} must be a finite number, got {getattr(self, name)!r}")
        need(self.mu >= 0, f"mu must be >= 0, got {self.mu}")
        need(self.gamma_n >= 0, f"gamma_n must be >= 0, got {self.gamma_n}")
        need(-1.0 < self.nu < 0.5, f"Poisson's ratio nu must lie in (-1, 0.5), got {self.nu}")
        need(self.dtype in ("float32", "float64"), f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.radii is not None:
            r = np.asarray(self.radii, dtype=float)
            need(r.shape == (self.n,), f"radii must have n={self.n} entries, got shape {r.shape}")
            need(bool(np.all(np.isfinite(r)) and np.all(r > 0)), "radii must be positive and finite")
            object.__setattr__(self, "radii", tuple(float(x) for x in r))

    @property
    def effects(self) -> Effects:
        """mu = 0 compiles no history, no tangential force and no rotation; gamma_n = 0 no damping."""
        return Effects(friction=self.mu > 0, rotation=self.mu > 0, damping=self.gamma_n > 0)

    def contact_params(self, mu: float | None = None) -> ContactParams:
        """The contact law's coefficients (E = 1), at this system's mu or at ``mu``."""
        from .contact import ContactParams

        return ContactParams.from_material(nu=self.nu, gamma_n=self.gamma_n, mu=self.mu if mu is None else mu)

    def radius_array(self) -> np.ndarray:
        return np.full(self.n, 0.5) if self.radii is None else np.asarray(self.radii, dtype=float)

    def mass_array(self) -> np.ndarray:
        """Masses in units of the mass of a diameter-1 sphere (density 6/pi)."""
        return (2.0 * self.radius_array()) ** 3

    @property
    def solid_volume(self) -> float:
        return float(np.sum(4.0 / 3.0 * math.pi * self.radius_array() ** 3))

    def replace(self, **changes) -> System:
        return dataclasses.replace(self, **changes)


@dataclasses.dataclass(frozen=True)
class Protocol:
    """How a dilute random insertion is compressed to jamming (reduced units).

    Per axis, the strain per increment is ``clip(g(p) (1 - p/p*), -rate, rate)``, read every
    ``read_every`` increments from that axis's contact-virial pressure; once every axis is within
    half the band the box is held still until one leaves the band; a realization has jammed when it
    is held, every axis is within the band and the kinetic energy per unit mass is below
    ``ke_per_mass`` (docs/engine.md).
    """

    phi_init: float = 0.1  #: packing fraction of the dilute random insertion (paper 0.1)
    rate: float = 5e-5  #: maximum strain per increment (paper 1e-6)
    schedule: Literal["fixed", "adaptive"] = "fixed"  #: "adaptive": the cap falls as p rises (inertial bound)
    inertial: float = 1e-3  #: "adaptive": inertial number bound at p*; the cap keeps I <= inertial * p*/p
    read_every: int = 5  #: increments between pressure reads (paper 5)
    band: float = 0.01  #: the pressure may rest within +-band of the target (relative)
    p_target: float = PAPER.p_over_E  #: target isostatic pressure p/E
    ke_per_mass: float = 1e-16  #: KE stop per unit mass (paper: 1e-18 J/kg, 5.2e-29 reduced)
    dt_frac: float = 0.02  #: time step as a fraction of the Hertz contact time at p_target
    damping_time: float = 10.0  #: background viscous drag time constant, in contact times
    gain: float | None = None  #: controller strain/increment per unit relative pressure error at p*; None = auto
    skin: float = 0.15  #: neighbour-list skin, diameters
    max_steps: int = 2_000_000  #: step budget; exhausted -> "not jammed"

    def __post_init__(self) -> None:
        need = lambda c, m: _need("Protocol", c, m)  # noqa: E731
        for name in (
            "phi_init",
            "rate",
            "inertial",
            "band",
            "p_target",
            "ke_per_mass",
            "dt_frac",
            "damping_time",
            "skin",
        ):
            need(_finite(getattr(self, name)), f"{name} must be a finite number, got {getattr(self, name)!r}")
        need(0 < self.phi_init < 0.5, f"phi_init must be in (0, 0.5) (a dilute start), got {self.phi_init}")
        need(0 < self.rate <= 1e-2, f"rate (strain per increment) must be in (0, 1e-2], got {self.rate}")
        need(self.schedule in ("fixed", "adaptive"), f"schedule must be 'fixed' or 'adaptive', got {self.schedule!r}")
        need(0 < self.inertial <= 1, f"inertial (the inertial-number bound) must be in (0, 1], got {self.inertial!r}")
        need(isinstance(self.read_every, (int, np.integer)) and self.read_every >= 1, "read_every must be an int >= 1")
        need(0 < self.band < 0.5, f"band must be in (0, 0.5), got {self.band}")
        need(0 < self.p_target < 1e-1, f"p_target (p/E) must be in (0, 0.1), got {self.p_target}")
        need(self.ke_per_mass > 0, f"ke_per_mass must be > 0, got {self.ke_per_mass}")
        need(0 < self.dt_frac <= 0.2, f"dt_frac must be in (0, 0.2] for a stable Verlet step, got {self.dt_frac}")
        need(self.damping_time > 0, "damping_time must be > 0")
        need(
            self.gain is None or (_finite(self.gain) and self.gain > 0),
            f"gain must be None or a positive finite number, got {self.gain!r}",
        )
        need(0 < self.skin <= 2.0, f"skin must be in (0, 2] diameters, got {self.skin}")
        need(isinstance(self.max_steps, (int, np.integer)) and self.max_steps >= 1, "max_steps must be an int >= 1")

    # --- presets: each has one home -------------------------------------------------------------
    @classmethod
    def default(cls, **overrides) -> Protocol:
        """jamjax's default for spheres: the paper's dilute start at a 50x faster strain cap and a KE stop
        tested only once the box is held at p* (docs/accuracy.md). ``Protocol()`` is the same."""
        return cls(**overrides)

    @classmethod
    def default_grains(cls, **overrides) -> Protocol:
        """The default for rigid grains: the dilute start at a 5x slower cap than for spheres, so that
        clusters form before jamming as in the paper (docs/accuracy.md)."""
        return cls(**{"rate": 1e-5, **overrides})

    @classmethod
    def paper(cls, diameter_m: float = 1.0, **overrides) -> Protocol:
        """The paper's protocol (Sections 3.2-3.3, 5) converted to reduced units.

        ``diameter_m`` is the SI subparticle diameter (the paper does not state it; 1 m by default),
        which sets the reduced value of the paper's KE stop of 1e-18 J/kg.
        """
        u = ReducedUnits(diameter_m=diameter_m)
        return cls(
            **{
                "phi_init": 0.1,
                "rate": 1e-6,
                "read_every": 5,
                "p_target": PAPER.p_over_E,
                "ke_per_mass": u.paper_ke_per_mass(),
                **overrides,
            }
        )

    def replace(self, **changes) -> Protocol:
        return dataclasses.replace(self, **changes)

    def check_dtype(self, dtype: str) -> None:
        """Refuse a KE stop that ``dtype`` cannot resolve (float32 round-off keeps the KE above it)."""
        if dtype == "float32" and self.ke_per_mass < FLOAT32_KE_FLOOR:
            raise ValueError(
                f"ke_per_mass={self.ke_per_mass:.3g} is below what float32 can resolve "
                f"(>= {FLOAT32_KE_FLOOR:.0e}); use dtype='float64' or a larger ke_per_mass"
            )


def contact_time(kn: float, p_target: float, radius: float, force_scale: float = 1.0, mass_scale: float = 1.0) -> float:
    """Hertz contact duration (reduced time) of two bodies touching through spheres of ``radius``.

    The contact is linearised at the overlap where the Hertz force equals ``force_scale p* d^2``
    (``d = 2 radius``; about the mean contact force of a packing at that pressure):
    ``k = 1.5 k_n sqrt(R_eff delta)`` and ``t_c = pi sqrt(m_eff / k)`` with ``R_eff = radius / 2`` and
    ``m_eff = mass_scale * d^3 / 2`` (``mass_scale`` = 1 for two equal spheres).
    """
    d = 2.0 * radius
    r_eff = radius / 2.0
    f_ref = force_scale * p_target * d * d
    delta = (f_ref / (kn * math.sqrt(r_eff))) ** (2.0 / 3.0)
    k = 1.5 * kn * math.sqrt(r_eff * delta)
    return math.pi * math.sqrt(mass_scale * d**3 / 2.0 / k)


def sphere_gain(kn: float, p_target: float, diameter: float, solid_volume: float, dt: float, phi: float = 0.6) -> float:
    """Controller gain near the target: strain per increment per unit relative pressure error.

    A Hertz packing at ``p*`` has a relative pressure stiffness ``dln p/d eps ~ 1.5 d / delta*``
    (``delta*`` the overlap at a contact force ``2 p* d^2``), and a strain imposed at the box reaches
    the far side after a sound-crossing time. The gain is chosen so that, at unit error, the pressure
    changes by at most 30 % per crossing time: a faster proportional controller overshoots the 1 %
    band and oscillates (docs/engine.md).
    """
    d = diameter
    delta = (2.0 * p_target * d * d / (kn * math.sqrt(d / 4.0))) ** (2.0 / 3.0)
    stiff = 1.5 * d / delta  # dln p / d strain
    rho = phi * 6.0 / math.pi / d**3 * d**3  # mass density (the mass of a diameter-d sphere is d^3)
    c = math.sqrt(p_target * stiff / rho)
    L = (solid_volume / phi) ** (1.0 / 3.0)
    n_cross = (L / c) / dt  # increments per sound crossing of the box
    return 0.3 / (stiff * n_cross)
