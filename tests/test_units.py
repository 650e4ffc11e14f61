import math

import pytest

from jamjax.engine.units import PAPER, ReducedUnits


@pytest.mark.parametrize("kind", ["length", "mass", "time", "force", "energy", "stress", "velocity", "gamma"])
@pytest.mark.parametrize("d", [1.0, 1e-4])
def test_round_trip(kind, d):
    u = ReducedUnits(diameter_m=d)
    for v in (1e-12, 0.37, 5e3):
        assert math.isclose(u.to_si(u.to_reduced(v, kind), kind), v, rel_tol=1e-12)


def test_units_are_consistent():
    u = ReducedUnits(diameter_m=2e-3)
    # mass of one subparticle, E d^2 as force, E d^3 as energy, t0 = sqrt(m / (E d))
    assert math.isclose(u.mass_kg, PAPER.rho_sp_kg_m3 * math.pi * (2e-3) ** 3 / 6)
    assert math.isclose(u.force_n, PAPER.E_pa * (2e-3) ** 2)
    assert math.isclose(u.energy_j, u.force_n * 2e-3)
    assert math.isclose(u.time_s, math.sqrt(u.mass_kg / (PAPER.E_pa * 2e-3)))
    assert math.isclose(u.velocity_m_s, 2e-3 / u.time_s)
    # the paper's KE stop (1e-18 J/kg) is a per-mass energy: reduced = SI / velocity_unit^2
    assert math.isclose(u.paper_ke_per_mass(), 1e-18 / u.velocity_m_s**2)


def test_bad_units():
    with pytest.raises(ValueError):
        ReducedUnits(diameter_m=0.0)
    with pytest.raises(ValueError):
        ReducedUnits().to_reduced(1.0, "furlong")
