"""A jamming scene: what is simulated, in reduced units, and which effects that calls for.

A :class:`Scene` is a frozen value. :meth:`Scene.paper` fills it from the paper's SI constants
through :mod:`jamjax.engine.units`. The compression step (:mod:`jamjax.engine.engine`) is assembled from
``scene.effects`` before ``jit``: ``mu = 0`` means no tangential history, no tangential force and no
rotational degrees of freedom in the compiled step.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from .contact import ContactLaw
from .units import PAPER, ReducedUnits

__all__ = ["Scene", "Effects", "DEFAULT_SCENE", "DEFAULT_PROTOCOL"]


@dataclasses.dataclass(frozen=True)
class Effects:
    """Physics terms present in the compiled step."""

    friction: bool  #: tangential history spring + Coulomb cap
    rotation: bool  #: angular velocities and torques
    damping: bool  #: contact viscous damping (gamma_n > 0)


@dataclasses.dataclass(frozen=True)
class Scene:
    """Monodisperse (or given-radii) frictional spheres in a periodic box, compressed to jamming.

    All quantities are reduced: lengths in sphere (subparticle) diameters, stresses in E, masses in
    sphere masses. See :mod:`jamjax.engine.units` for the conversion and README "Units".
    """

    n: int = 1000  #: number of spheres
    mu: float = 0.0  #: Coulomb friction coefficient (eqn 2)
    radii: tuple[float, ...] | None = None  #: per-sphere radii; None = all 0.5 (diameter 1)
    nu: float = PAPER.nu  #: Poisson's ratio
    gamma_n: float = ReducedUnits().paper_gamma()  #: LAMMPS gamma_n, reduced; gamma_t = gamma_n/2
    p_target: float = PAPER.p_over_E  #: target isostatic pressure p/E
    ke_per_mass: float = ReducedUnits().paper_ke_per_mass()  #: KE stop per unit mass (paper: 1e-18 J/kg)
    phi_init: float = 0.1  #: packing fraction of the dilute random insertion
    rate: float = 1e-6  #: maximum strain per increment (paper: 1e-6); "adaptive": the dilute cap
    protocol: str = "fixed"  #: "fixed": cap ``rate`` throughout; "adaptive": cap falls as p rises (inertial bound)
    inertial: float = 1e-3  #: "adaptive": inertial number bound at p*; the cap keeps I <= inertial * p*/p
    read_every: int = 5  #: increments between pressure reads (paper: 5)
    band: float = 0.01  #: the pressure may rest within +-band of the target (relative)
    dt_frac: float = 0.02  #: time step as a fraction of the Hertz contact time at p_target
    damping_time: float = 10.0  #: background viscous damping time constant, in contact times
    gain: float | None = None  #: controller strain/increment per unit relative pressure error at p*; None = auto
    skin: float = 0.15  #: neighbour-list skin, diameters
    max_steps: int = 2_000_000  #: step budget; exhausted -> "not jammed"
    seed: int = 0
    dtype: str = "float64"  #: "float64" or "float32" for positions, velocities and forces

    def __post_init__(self) -> None:
        def need(cond: bool, msg: str) -> None:
            if not cond:
                raise ValueError(f"Scene: {msg}")

        need(isinstance(self.n, (int, np.integer)) and self.n >= 2, f"n must be an integer >= 2, got {self.n!r}")
        for name in (
            "mu",
            "gamma_n",
            "p_target",
            "ke_per_mass",
            "phi_init",
            "rate",
            "band",
            "dt_frac",
            "damping_time",
            "skin",
            "nu",
        ):
            v = getattr(self, name)
            need(isinstance(v, (int, float)) and math.isfinite(v), f"{name} must be a finite number, got {v!r}")
        need(self.mu >= 0, f"mu must be >= 0, got {self.mu}")
        need(self.gamma_n >= 0, f"gamma_n must be >= 0, got {self.gamma_n}")
        need(0 < self.p_target < 1e-1, f"p_target (p/E) must be in (0, 0.1), got {self.p_target}")
        need(self.ke_per_mass > 0, f"ke_per_mass must be > 0, got {self.ke_per_mass}")
        need(0 < self.phi_init < 0.5, f"phi_init must be in (0, 0.5) (a dilute start), got {self.phi_init}")
        need(0 < self.rate <= 1e-2, f"rate (strain per increment) must be in (0, 1e-2], got {self.rate}")
        need(self.read_every >= 1, "read_every must be >= 1")
        need(0 < self.band < 0.5, f"band must be in (0, 0.5), got {self.band}")
        need(0 < self.dt_frac <= 0.2, f"dt_frac must be in (0, 0.2] for a stable Verlet step, got {self.dt_frac}")
        need(self.damping_time > 0, "damping_time must be > 0")
        need(
            self.gain is None or (isinstance(self.gain, (int, float)) and math.isfinite(self.gain) and self.gain > 0),
            f"gain must be None or a positive finite number, got {self.gain!r}",
        )
        need(0 < self.skin <= 2.0, f"skin must be in (0, 2] diameters, got {self.skin}")
        need(self.max_steps >= 1, "max_steps must be >= 1")
        need(self.dtype in ("float32", "float64"), f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        need(self.protocol in ("fixed", "adaptive"), f"protocol must be 'fixed' or 'adaptive', got {self.protocol!r}")
        need(
            isinstance(self.inertial, (int, float)) and math.isfinite(self.inertial) and 0 < self.inertial <= 1,
            f"inertial (the inertial-number bound) must be in (0, 1], got {self.inertial!r}",
        )
        if self.radii is not None:
            r = np.asarray(self.radii, dtype=float)
            need(r.shape == (self.n,), f"radii must have n={self.n} entries, got shape {r.shape}")
            need(bool(np.all(np.isfinite(r)) and np.all(r > 0)), "radii must be positive and finite")
        if self.dtype == "float32":
            # float32 positions carry ~1e-7 relative noise: the paper's KE stop is unreachable.
            need(
                self.ke_per_mass >= FLOAT32_KE_FLOOR,
                f"ke_per_mass={self.ke_per_mass:.3g} is below what float32 can resolve "
                f"(>= {FLOAT32_KE_FLOOR:.0e}); use dtype='float64' or a larger ke_per_mass",
            )

    # --- derived values ------------------------------------------------------------------------
    @property
    def effects(self) -> Effects:
        return Effects(friction=self.mu > 0, rotation=self.mu > 0, damping=self.gamma_n > 0)

    @property
    def law(self) -> ContactLaw:
        return ContactLaw.from_material(E=1.0, nu=self.nu, gamma_n=self.gamma_n, mu=self.mu)

    def radius_array(self) -> np.ndarray:
        return np.full(self.n, 0.5) if self.radii is None else np.asarray(self.radii, dtype=float)

    def mass_array(self) -> np.ndarray:
        """Masses in units of the mass of a diameter-1 sphere (density 6/pi)."""
        return (2.0 * self.radius_array()) ** 3

    @property
    def contact_time(self) -> float:
        """Hertz contact duration (reduced time) of two mean spheres at a force ``p_target d^2``.

        Linearised stiffness ``k = 1.5 k_n sqrt(R_eff delta)`` at the overlap where the Hertz force
        equals ``p_target * d^2`` (about the mean contact force of a packing at that pressure);
        ``t_c = pi sqrt(m_eff / k)``.
        """
        r = float(np.mean(self.radius_array()))
        d = 2 * r
        r_eff, m_eff = r / 2.0, d**3 / 2.0
        law = self.law
        f_ref = self.p_target * d * d
        delta = (f_ref / (law.kn * math.sqrt(r_eff))) ** (2.0 / 3.0)
        k = 1.5 * law.kn * math.sqrt(r_eff * delta)
        return math.pi * math.sqrt(m_eff / k)

    @property
    def dt(self) -> float:
        return self.dt_frac * self.contact_time

    def auto_gain(self, solid_volume: float, contact_time: float, phi: float = 0.6) -> float:
        """Controller gain near the target: strain per increment per unit relative pressure error.

        A Hertz packing at ``p*`` has a relative pressure stiffness ``dln p/d eps ~ 1.5 d / delta*``
        (``delta*`` the overlap at a contact force ``2 p* d^2``), and a strain imposed at the box
        reaches the far side after a sound-crossing time. The gain is chosen so that, at unit
        error, the pressure changes by at most 30 % per crossing time; a proportional controller
        with a faster gain overshoots the 1 % band and oscillates (measured: see README "Protocol").
        """
        d = 2.0 * float(np.mean(self.radius_array()))
        law = self.law
        delta = (2.0 * self.p_target * d * d / (law.kn * math.sqrt(d / 4.0))) ** (2.0 / 3.0)
        stiff = 1.5 * d / delta  # dln p / d strain
        rho = phi * 6.0 / math.pi / d**3 * d**3  # mass density (mass of a diameter-d sphere = d^3)
        c = math.sqrt(self.p_target * stiff / rho)
        L = (solid_volume / phi) ** (1.0 / 3.0)
        n_cross = (L / c) / (self.dt_frac * contact_time)
        return 0.3 / (stiff * n_cross)

    @property
    def solid_volume(self) -> float:
        return float(np.sum(4.0 / 3.0 * math.pi * self.radius_array() ** 3))

    @classmethod
    def paper(cls, n: int = 1000, mu: float = 0.0, diameter_m: float = 1.0, **overrides) -> Scene:
        """The paper's protocol (Sections 3.2-3.3, 5) converted to reduced units.

        ``diameter_m`` is the SI sphere diameter (the paper does not state it; 1 m by default).
        """
        u = ReducedUnits(diameter_m=diameter_m)
        base = dict(
            n=n,
            mu=mu,
            gamma_n=u.paper_gamma(),
            ke_per_mass=u.paper_ke_per_mass(),
            p_target=PAPER.p_over_E,
            phi_init=0.1,
            rate=1e-6,
            read_every=5,
        )
        base.update(overrides)
        return cls(**base)


#: float32 cannot resolve a smaller per-mass KE: a held float32 packing (n=64, mu=0.2) stalls at
#: 5e-14 while float64 reaches 3e-31 (measured 2026-12-13, README "Numerics"); 20x margin.
FLOAT32_KE_FLOOR = 1e-12

#: jamjax's default protocol (Scene fields): what ``jamjax jam`` uses unless told otherwise. The paper's
#: dilute start (phi 0.1) at a 50x faster strain cap than the paper's 1e-6 (docs/accuracy.md, item 2b):
#: on 1000 spheres at mu = 0.2, from the same six insertions, it jams at 0.5818 +- 0.0033 against the
#: paper's protocol's 0.5810 +- 0.0030 (LAMMPS reproduces the latter per realization) in 85k-137k steps
#: instead of 1.07M-2M. The earlier default's denser start (phi 0.3) jammed 0.005 denser there
#: (0.5856 +- 0.0024, 4 realizations), 2.7 standard errors. Its KE stop is looser than the paper's
#: (5.2e-29): it is tested only once the box is held at p*. Going on from 1e-16 to 1e-20 left phi_J
#: identical to every digit in 5 of those 6 realizations and moved the sixth by 7e-6, at up to 9x the
#: steps. A time step of 0.05 contact times (``--dt-frac 0.05``) needs 2.7x fewer steps and is as
#: accurate at mu = 0.2 and for grains, but lowered frictionless phi_J by 0.005, so the default stays at
#: 0.02. The adaptive protocol did not beat a fixed cap, from 0.3 or from 0.1 (item 3).
DEFAULT_PROTOCOL = dict(phi_init=0.1, rate=5e-5, ke_per_mass=1e-16, dt_frac=0.02)
#: ``jamjax jam`` with no options: the default protocol on 400 spheres at mu = 0.2, 2 realizations.
DEFAULT_SCENE = dict(n=400, mu=0.2, realizations=2, **DEFAULT_PROTOCOL)
#: Rigid grains (``jamjax jam --library``, :func:`jamjax.engine.clumps.jam_library`): the paper's dilute start
#: phi 0.1, so that clusters form before jamming. Starting denser jams denser: 50 rough d_sp 0.2 grains
#: jam at 0.527 +- 0.006 from phi 0.167 at 5e-5, at 0.498 +- 0.001 from 0.1 at 1e-4, and LAMMPS at the
#: paper's 1e-6 from 0.1 gives 0.488 +- 0.007 on 10 grains (docs/benchmarks.md, time to jam). KE stop
#: as for spheres: 1e-16 gave the same phi_J as 1e-20 for 10 and 50 grains (2 realizations each, equal
#: to 1e-6) in 1-5 % fewer steps.
DEFAULT_GRAIN_PROTOCOL = dict(phi_init=0.1, rate=1e-5, ke_per_mass=1e-16, dt_frac=0.02)
