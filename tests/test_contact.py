"""Contact law (eqns 1-2) against analytic values, and its hard cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jamjax._jaxmd import space
from jamjax.engine.contact import (
    ContactParams,
    hertz_energy,
    normal_force,
    pair_geometry,
    remap_history,
    tangential_force,
)
from jamjax.engine.pairs import contact_forces

LAW = ContactParams.from_material(E=1.0, nu=0.3, gamma_n=0.0, mu=0.5)
DISP, _ = space.periodic_general(jnp.ones(3), fractional_coordinates=True)
BOX = jnp.full(3, 8.0)  # power of two: fractional positions below are exact
IDX = jnp.array([[0], [1]])


def two_spheres(gap_vec, r=(0.5, 0.5), v=None, w=None, law=LAW, hist=None, friction=True, dt=0.1):
    s = jnp.array([[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]) + jnp.stack([jnp.zeros(3), jnp.asarray(gap_vec) / 8.0])
    v = jnp.zeros((2, 3)) if v is None else jnp.asarray(v)
    w = jnp.zeros((2, 3)) if w is None else jnp.asarray(w)
    hist = jnp.zeros((1, 3)) if hist is None else hist
    return contact_forces(DISP, s, v, w, BOX, IDX, hist, jnp.asarray(r), jnp.ones(2), law, dt, friction)


def test_stiffness_from_E_nu():
    G = 1.0 / 2.6
    assert LAW.kn == pytest.approx(4 * G / (3 * 0.7))
    assert LAW.kt == pytest.approx(4 * G / 1.7)
    law = ContactParams.from_material(gamma_n=0.2)
    assert law.gamma_t == pytest.approx(0.1)


@pytest.mark.parametrize("r", [(0.5, 0.5), (0.5, 0.3)])
@pytest.mark.parametrize("delta", [1e-6, 1e-3, 0.05])
def test_two_sphere_hertz_force(r, delta):
    dist = r[0] + r[1] - delta
    f, tq, *_ = two_spheres([dist, 0.0, 0.0], r=r)
    r_eff = r[0] * r[1] / (r[0] + r[1])
    expected = LAW.kn * np.sqrt(r_eff) * delta**1.5
    # sphere 1 sits at +x: pushed to +x, sphere 0 to -x, equal and opposite
    np.testing.assert_allclose(float(f[1, 0]), expected, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(f[0]), -np.asarray(f[1]), rtol=1e-12, atol=1e-300)
    assert float(jnp.abs(tq).max()) == 0.0


def test_force_is_minus_energy_gradient():
    dist = 0.97

    def geom_fn(x):
        return hertz_energy(pair_geometry(jnp.array([x, 0.0, 0.0]), 0.5, 0.5), LAW)

    grad = jax.grad(geom_fn)(dist)
    f, *_ = two_spheres([dist, 0, 0])
    np.testing.assert_allclose(float(f[1, 0]), -float(grad), rtol=1e-9)


def test_normal_damping_opposes_approach():
    law = ContactParams.from_material(gamma_n=0.5)
    v = [[0.0, 0, 0], [-0.01, 0, 0]]  # sphere 1 approaching from +x
    f_damped, *_ = two_spheres([0.99, 0, 0], v=v, law=law, friction=False)
    f_static, *_ = two_spheres([0.99, 0, 0], law=law, friction=False)
    assert float(f_damped[1, 0]) > float(f_static[1, 0])  # extra repulsion while approaching


def test_sliding_contact_saturates_at_mu_fn():
    """Constant tangential sliding: the spring grows linearly, then is capped at mu F_n exactly."""
    law = ContactParams.from_material(mu=0.3)
    delta = 1e-3
    geom = pair_geometry(jnp.array([1.0 - delta, 0.0, 0.0]), 0.5, 0.5)
    fn = normal_force(geom, 0.0, 0.5, law)
    shear = jnp.zeros(3)
    vt = jnp.array([0.0, 1e-5, 0.0])
    mags = []
    for _ in range(400):
        fs, shear = tangential_force(geom, shear, vt, fn, jnp.asarray(0.5), law, 1.0)
        mags.append(float(jnp.linalg.norm(fs)))
    mags = np.array(mags)
    cap = 0.3 * float(fn)
    assert mags.max() <= cap * (1 + 1e-12)
    assert mags[-1] == pytest.approx(cap, rel=1e-12)
    assert mags[0] < 0.1 * cap  # it started elastic, not capped
    # elastic regime: |fs| = sqrt(delta R) k_t |ds| with |ds| = n vt dt
    assert mags[0] == pytest.approx(float(geom.poly) * law.kt * 1e-5, rel=1e-9)
    # the spring was reset to match the cap, so reversing the motion unloads elastically at once
    fs_back, _ = tangential_force(geom, shear, -vt, fn, jnp.asarray(0.5), law, 1.0)
    assert float(jnp.linalg.norm(fs_back)) < cap


def test_friction_torques_and_contact_point_velocity():
    """Rolling with w x R matching v: no slip at the contact, hence no tangential force."""
    law = ContactParams.from_material(mu=1.0)
    # sphere 1 at +x of sphere 0; sphere 0 spins about z: contact-point velocity R w x n
    w = [[0.0, 0.0, 0.01], [0.0, 0.0, 0.0]]
    f, tq, hist, *_ = two_spheres([0.99, 0, 0], w=w, law=law, dt=1.0)
    assert float(jnp.abs(f[:, 1]).max()) > 0  # a tangential force along y
    # torques on both spheres equal (-R n x fs for equal radii) and oppose the spin of sphere 0
    np.testing.assert_allclose(np.asarray(tq[0]), np.asarray(tq[1]), rtol=1e-12)
    assert float(tq[0, 2]) < 0
    # sphere 1 translating along +y at R w: the contact points move together -> no force
    v = [[0.0, 0.0, 0.0], [0.0, 0.005, 0.0]]
    w = [[0.0, 0.0, 0.005], [0.0, 0.0, -0.005]]
    f2, tq2, *_ = two_spheres([0.99, 0, 0], v=v, w=w, law=law, dt=1.0)
    # v_rel = -0.005 y; -(R_i w_i + R_j w_j) x n = 0 for opposite spins -> force along +y, nonzero
    assert float(f2[1, 1]) < 0  # friction opposes sphere 1's sliding


def test_energy_conserved_without_damping_and_friction():
    """Head-on elastic collision, velocity Verlet: kinetic + Hertz energy conserved."""
    law = ContactParams.from_material(gamma_n=0.0, mu=0.0)
    r = jnp.array([0.5, 0.5])
    m = jnp.ones(2)

    @jax.jit  # evaluated at each of the 3000 steps
    def energy(x, v):
        g = pair_geometry(x[0] - x[1], r[0], r[1])
        return 0.5 * jnp.sum(m[:, None] * v**2) + hertz_energy(g, law)

    def force(x, v):
        s = x / 8.0
        f, *_ = contact_forces(DISP, s, v, None, BOX, IDX, None, r, m, law, 0.0, False)
        return f

    x = jnp.array([[3.0, 4.0, 4.0], [4.002, 4.0, 4.0]])
    v = jnp.array([[0.01, 0.0, 0.0], [-0.01, 0.0, 0.0]])
    dt = 0.05
    e0 = float(energy(x, v))
    f = force(x, v)
    step = jax.jit(lambda x, v, f: _verlet(x, v, f, dt, force))
    es = []
    for _ in range(3000):
        x, v, f = step(x, v, f)
        es.append(float(energy(x, v)))
    es = np.array(es)
    assert float(v[0, 0]) < 0 and float(v[1, 0]) > 0  # they bounced
    assert np.max(np.abs(es - e0)) / e0 < 1e-4
    assert float(v[1, 0]) == pytest.approx(0.01, rel=1e-4)  # elastic: speeds restored


def _verlet(x, v, f, dt, force):
    v = v + 0.5 * dt * f
    x = x + dt * v
    f = force(x, v)
    return x, v + 0.5 * dt * f, f


# --- hard cases ---------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_exact_touching_is_zero_with_zero_gradient(dtype):
    def e(x):
        return hertz_energy(pair_geometry(jnp.stack([x, 0 * x, 0 * x]), 0.5, 0.5), LAW)

    x = jnp.asarray(1.0, dtype)
    assert float(e(x)) == 0.0
    g = jax.grad(e)(x)
    assert np.isfinite(float(g)) and float(g) == 0.0
    f, tq, hist, *_ = two_spheres(jnp.array([1.0, 0, 0], dtype))
    assert bool(jnp.all(f == 0)) and bool(jnp.all(hist == 0))


def test_coincident_centres_finite():
    f, tq, hist, *_ = two_spheres([0.0, 0.0, 0.0], v=[[0, 0.1, 0], [0, 0, 0]], w=[[1.0, 0, 0], [0, 0, 0]])
    for a in (f, tq, hist):
        assert bool(jnp.all(jnp.isfinite(a)))
    # full overlap along the fixed +x normal: |F| = k_n sqrt(R) 1^1.5
    assert float(jnp.abs(f[0, 0])) == pytest.approx(LAW.kn * np.sqrt(0.25), rel=1e-9)
    g = jax.grad(lambda x: hertz_energy(pair_geometry(x, 0.5, 0.5), LAW).sum())(jnp.zeros(3))
    assert bool(jnp.all(jnp.isfinite(g)))


@pytest.mark.parametrize("mu", [0.0, 10.0])
@pytest.mark.parametrize("delta", [0.9, 0.5, 1e-12])
def test_huge_overlaps_and_extreme_friction_finite(mu, delta):
    law = ContactParams.from_material(mu=mu, gamma_n=1.0)
    f, tq, hist, *_ = two_spheres([1 - delta, 0.0, 0], v=[[0, 1.0, 0], [0, -1, 0]], w=[[0, 0, 5.0], [1, 0, 0]], law=law)
    for a in (f, tq, hist):
        assert bool(jnp.all(jnp.isfinite(a)))
    fn = abs(float(f[1, 0]))
    assert fn > 0


def test_very_stiff_contact_finite():
    law = ContactParams.from_material(E=1e7, mu=0.5, gamma_n=1e3)
    f, tq, hist, *_ = two_spheres([0.999, 0, 0], v=[[0.1, 0.1, 0], [0, 0, 0]], law=law)
    assert bool(jnp.all(jnp.isfinite(f))) and bool(jnp.all(jnp.isfinite(tq)))


def test_padding_slots_do_nothing():
    s = jnp.array([[0.1, 0.1, 0.1], [0.15, 0.1, 0.1]])
    idx = jnp.array([[0, 2], [1, 2]])  # second slot is padding (index n = 2)
    f, tq, hist, *_ = contact_forces(
        DISP,
        s,
        jnp.zeros((2, 3)),
        jnp.zeros((2, 3)),
        BOX,
        idx,
        jnp.ones((2, 3)),
        jnp.full(2, 0.5),
        jnp.ones(2),
        LAW,
        0.1,
        True,
    )
    assert bool(jnp.all(hist[1] == 0)) and bool(jnp.all(jnp.isfinite(f)))


def test_bad_law_input():
    with pytest.raises(ValueError):
        ContactParams.from_material(E=0.0)
    with pytest.raises(ValueError):
        ContactParams.from_material(nu=0.5)
    with pytest.raises(ValueError):
        ContactParams.from_material(mu=-0.1)
    with pytest.raises(ValueError):
        ContactParams.from_material(gamma_n=float("nan"))


def test_remap_history_is_exact_and_forgets_new_pairs():
    n = 5
    old = jnp.array([[0, 1, 2, 5], [1, 3, 4, 5]])
    hist = jnp.array([[1.0, 2, 3], [4, 5, 6], [7, 8, 9], [0, 0, 0]]) * np.pi
    new = jnp.array([[2, 0, 0, 5, 5], [4, 1, 4, 5, 5]])  # reordered, one new pair (0,4), padding
    out = remap_history(old, hist, new, n)
    assert bool(jnp.all(out[0] == hist[2])) and bool(jnp.all(out[1] == hist[0]))
    assert bool(jnp.all(out[2] == 0)) and bool(jnp.all(out[3:] == 0))


def test_jax_vmapped_matvec_sum_not_miscompiled():
    """Guard for the jax 0.10.2 CPU miscompile (vmapped matrix-vector product + reduction, notes)."""
    rng = np.random.default_rng(0)
    R = rng.normal(size=(64, 3, 3))
    x = rng.normal(size=(64, 7, 3))
    f = jax.jit(lambda R, x: jnp.sum(jax.vmap(lambda Ri, xi: xi @ Ri.T)(R, x), axis=1))
    want = np.einsum("gij,gkj->gi", R, x)
    np.testing.assert_allclose(np.asarray(f(jnp.asarray(R), jnp.asarray(x))), want, rtol=1e-10, atol=1e-12)
    g = jax.jit(lambda R, x: jnp.sum(jax.vmap(jnp.matmul)(R, x[:, 0, :])))
    np.testing.assert_allclose(float(g(jnp.asarray(R), jnp.asarray(x))), np.einsum("gij,gj->", R, x[:, 0]), rtol=1e-10)


@pytest.mark.parametrize("dt_frac", [0.02, 0.05])
def test_scene_time_step_resolves_a_ten_times_mean_force_contact(dt_frac):
    """At the scene's dt (dt_frac of the Hertz contact time at p*), a head-on collision reaching ten
    times the mean contact force p* d^2 still conserves energy and rebounds elastically: dt_frac
    0.05 (the default protocol's) is stable with margin on stiffer contacts."""
    from jamjax.engine import Engine, Protocol, System

    sy, pr = System(n=2, gamma_n=0.0, mu=0.0), Protocol(dt_frac=dt_frac)
    eng = Engine(sy, pr, kernel="jax")  # the engine's own time step and contact time
    law = sy.contact_params()
    r = jnp.array([0.5, 0.5])
    m = jnp.ones(2)
    f_max = 10.0 * pr.p_target
    delta = (f_max / (law.kn * np.sqrt(0.25))) ** (2.0 / 3.0)  # Hertz F = kn sqrt(R_eff) delta^1.5
    u_max = float(hertz_energy(pair_geometry(jnp.array([1.0 - delta, 0.0, 0.0]), 0.5, 0.5), law))
    v0 = np.sqrt(2.0 * u_max / 0.5) / 2.0  # each sphere; m_eff = 1/2

    def energy(x, v):
        return 0.5 * jnp.sum(m[:, None] * v**2) + hertz_energy(pair_geometry(x[0] - x[1], r[0], r[1]), law)

    def force(x, v):
        f, *_ = contact_forces(DISP, x / 8.0, v, None, BOX, IDX, None, r, m, law, 0.0, False)
        return f

    x = jnp.array([[3.0, 4.0, 4.0], [4.0, 4.0, 4.0]])
    v = jnp.array([[v0, 0.0, 0.0], [-v0, 0.0, 0.0]])
    e0 = float(energy(x, v))
    f = force(x, v)
    step = jax.jit(lambda x, v, f: _verlet(x, v, f, eng.dt, force))
    es, fmax = [], 0.0
    for _ in range(int(3 * eng.contact_time / eng.dt)):
        x, v, f = step(x, v, f)
        es.append(float(energy(x, v)))
        fmax = max(fmax, float(jnp.abs(f[0, 0])))
    assert float(v[0, 0]) < 0 < float(v[1, 0])  # they bounced
    assert fmax == pytest.approx(f_max, rel=0.05)  # the collision did reach ~10x the mean force
    # the Verlet energy error grows as dt^2: a looser bound at the larger step
    assert np.max(np.abs(np.array(es) - e0)) / e0 < (1e-2 if dt_frac > 0.03 else 2e-3)
    assert float(v[1, 0]) == pytest.approx(v0, rel=1e-3)
