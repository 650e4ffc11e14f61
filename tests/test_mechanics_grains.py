"""Mechanics of rigid grains (ClumpModel states, 6 degrees of freedom per grain): the certificate, the
stiffness against the engine's forces and torques, the moduli against the engine's strain probe, single
sphere grains against spheres, and grain state files."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jamjax.engine import Engine, Protocol, System
from jamjax.engine.clumps import ClumpModel, quat_exp, quat_multiply, quat_rotate
from jamjax.grains import Grain
from jamjax.mechanics import (
    Packing,
    StateFileError,
    certify,
    contact_network,
    elastic_tensor,
    load_state,
    packing_from_state,
    save_state,
    stiffness_matrix,
    strain_probe,
)

G = 12
JAM = Protocol(phi_init=0.2, rate=5e-4, ke_per_mass=1e-14, gain=1e-5)


def tetramer() -> Grain:
    """Four unit subparticles on a regular tetrahedron of edge 0.55 (overlapping): an aspherical grain."""
    pts = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]) * 0.55 / np.sqrt(8)
    return Grain.from_points(pts, d_sp=0.5, phi_G=1.0, exposed=np.ones(4, bool))


def grain_engine(mu: float) -> Engine:
    system = System(n=G, mu=mu)
    return Engine(system, JAM, model=ClumpModel(system, [[tetramer()] * G]), kernel="jax")


@pytest.fixture(scope="module")
def jammed_grains():
    """``(engine, state, packing)``: 12 frictionless tetramers jammed at p/E = 1e-5."""
    eng = grain_engine(0.0)
    res, st = eng.run(1, seed=2)
    assert res.converged[0]
    return eng, st, packing_from_state(eng, st, 0)


@pytest.fixture(scope="module")
def frictional_grains(jammed_grains):
    """The same grains in a frictional engine (mu = 0.5): a state at rest with unloaded springs, so in
    equilibrium, made with the engine's public calls (init, allocate)."""
    eng0, st0, _ = jammed_grains
    eng = grain_engine(0.5)
    st = eng.init(1, seed=2)
    s_c = jax.vmap(eng.model.contact_positions)(st0.dof, st0.box)
    nbrs, hist = eng.allocate(s_c, st0.box, np.asarray(st0.volume), dof_batch=st0.dof)
    st = dataclasses.replace(st, dof=st0.dof, box=st0.box, nbrs=nbrs, hist=hist, s_ref=s_c, box_ref=st0.box)
    return eng, st, packing_from_state(eng, st, 0)


def test_jammed_grains_are_stable(jammed_grains):
    eng, st, p = jammed_grains
    assert p.grains and p.n_bodies == G and p.n_spheres == 4 * G
    c = certify(eng, st, 0)
    assert c["stable"] and c["zero_modes"] == 0 and c["lowest_eigenvalue"] > 0
    assert c["z_iso"] == 12.0 and c["dof"] == 6 * (G - c["n_rattlers"])
    S = stiffness_matrix(p)
    assert S.asymmetry() < 1e-6  # frictionless: symmetric up to the torques left at the stop
    np.testing.assert_allclose(S.stress[:3], np.asarray(st.pressure[0]), rtol=1e-6)


def test_frictional_grains_are_stable_with_more_constraints(frictional_grains):
    eng, st, p = frictional_grains
    c = certify(eng, st, 0)
    assert c["stable"] and c["friction"] and c["z_iso"] == 4.0
    S = stiffness_matrix(p, sliding="stuck")
    assert S.asymmetry() < 1e-6  # unloaded springs: symmetric (up to the residual torques)


def test_grain_dense_and_sparse_assembly_agree(jammed_grains, frictional_grains):
    for _, _, p in (jammed_grains, frictional_grains):
        d, s = stiffness_matrix(p, method="dense"), stiffness_matrix(p, method="sparse")
        scale = np.abs(d.dense()).max()
        assert np.abs(d.dense() - s.dense()).max() <= 1e-12 * scale
        np.testing.assert_allclose(d.Xi, s.Xi, atol=1e-12 * scale)


def _grain_forces(eng, st, du, dth, contact, hist=None):
    """The engine's grain forces and torques after one step that moves the grains by ``du`` and turns
    them by ``dth`` (world frame; velocities = increment / dt), damping and drag off."""
    box = st.box[0]
    dof = jax.tree_util.tree_map(lambda a: a[0], st.dof)
    P = jax.tree_util.tree_map(lambda a: a[0], st.params)
    P = dataclasses.replace(P, contact=contact)
    dt = float(P.dt)
    q = quat_multiply(quat_exp(jnp.asarray(dth)), dof.q)
    q = q / jnp.linalg.norm(q, axis=1, keepdims=True)
    w = jnp.asarray(dth) / dt
    conj = q * jnp.array([1.0, -1.0, -1.0, -1.0])
    L = quat_rotate(q, dof.inertia * quat_rotate(conj, w))  # L = R I R^T w
    dof = dataclasses.replace(dof, s=dof.s + jnp.asarray(du) / box, v=jnp.asarray(du) / dt, q=q, L=L)
    h = None if st.hist is None else (st.hist[0] if hist is None else hist)
    (F, T), *_ = eng.forces(dof, box, st.nbrs.idx[0], h, params=P, drag=False)
    return np.concatenate([np.asarray(F), np.asarray(T)], axis=1).reshape(-1)


@pytest.mark.parametrize("friction", [False, True])
def test_grain_stiffness_matches_finite_differences_of_the_engine(jammed_grains, frictional_grains, friction):
    """Translations and rotations of rigid grains against the engine's own forces and torques; with
    friction the springs are set to random tangential vectors, some over the Coulomb cap (``slip``)."""
    eng, st, p = frictional_grains if friction else jammed_grains
    contact = jax.tree_util.tree_map(lambda a: a[0], st.params).contact.replace(gamma_n=0.0, gamma_t=0.0)
    hist = None
    sliding = "stuck"
    if friction:
        sliding = "slip"
        net = contact_network(p)
        rng = np.random.default_rng(4)
        springs = rng.normal(size=(net.m, 3)) * rng.choice([1e-5, 1e-3], size=(net.m, 1))
        p = p.replace(spring_pairs=np.stack([net.i, net.j], 1), springs=springs)
        # the same springs in the engine's slots (contact spheres are the active slots, all active here)
        idx = np.asarray(st.nbrs.idx[0])
        h = np.zeros((idx.shape[1], 3))
        lookup = {(a, b): k for k, (a, b) in enumerate(zip(net.i, net.j))}
        for s_, (a, b) in enumerate(idx.T):
            k = lookup.get((min(a, b), max(a, b)))
            if k is not None:
                h[s_] = springs[k] * (1.0 if a < b else -1.0)
        hist = jnp.asarray(h)
    S = stiffness_matrix(p, sliding=sliding, reduced=False)
    if friction:
        assert 0 < S.network.mobilised.sum() < S.network.m
    K = S.dense()
    rng = np.random.default_rng(0)
    h = 1e-7
    for _ in range(3):
        v = rng.normal(size=(G, 6))
        fp = _grain_forces(eng, st, h * v[:, :3], h * v[:, 3:], contact, hist)
        fm = _grain_forces(eng, st, -h * v[:, :3], -h * v[:, 3:], contact, hist)
        Kv = K @ v.reshape(-1)
        assert np.abs(Kv + (fp - fm) / (2 * h)).max() <= 2e-5 * np.abs(Kv).max()


def _probe(eng, st, e=1e-6, **kw):
    strains = [(e, e, e), (-e, -e, -e), (e, -e, 0.0), (-e, e, 0.0)]
    s = strain_probe(eng, st, 0, strains=strains, increments=20000, **kw)["stress"]
    d = s[:, 0] - s[:, 1]
    return -(s[0].mean() - s[1].mean()) / (6 * e), -(d[2] - d[3]) / (8 * e)


@pytest.mark.slow
def test_grain_moduli_match_the_engine_strain_probe(jammed_grains, frictional_grains):
    for (eng, st, p), kw in ((jammed_grains, {}), (frictional_grains, dict(mu=10.0))):
        m = elastic_tensor(p.replace(mu=10.0) if kw else p, sliding="stuck")
        B, Gp = _probe(eng, st, **kw)
        assert B == pytest.approx(m.bulk_modulus, rel=0.05)
        assert Gp == pytest.approx(m.pure_shear_xy, rel=0.05)
    assert elastic_tensor(frictional_grains[2]).shear_modulus > elastic_tensor(jammed_grains[2]).shear_modulus


def _crystal(mu: float) -> Packing:
    r = 1.0 - 1e-3
    a = np.sqrt(2.0) * r
    basis = np.array([[0, 0, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [0.5, 0.5, 0]])
    g = np.stack(np.meshgrid(*[np.arange(3)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    pos = ((g + basis[None]) * a).reshape(-1, 3)
    return Packing(positions=pos, radii=np.full(len(pos), 0.5), box=np.full(3, 3 * a), mu=mu).checked()


@pytest.mark.parametrize("mu", [0.0, 0.5])
def test_single_sphere_grains_are_spheres(mu):
    """A grain of one subparticle at its centre is a sphere: the same stiffness and moduli; without
    friction its three rotations are trivial and are dropped."""
    sph = _crystal(mu)
    n = sph.n_spheres
    q = np.random.default_rng(0).normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    grain = Packing(
        positions=sph.positions, radii=sph.radii, box=sph.box, mu=mu, body=np.arange(n), centres=sph.positions,
        orientations=q, offsets=np.zeros((n, 3)), inertia=np.full((n, 3), 0.1), mass=np.ones(n),
    ).checked()  # fmt: skip
    Ss, Sg = stiffness_matrix(sph, sliding="stuck"), stiffness_matrix(grain, sliding="stuck")
    assert Sg.trivial_rotations == (0 if mu > 0 else 3 * n)
    np.testing.assert_allclose(Sg.dense(), Ss.dense(), atol=1e-12 * np.abs(Ss.dense()).max())
    mg, ms = elastic_tensor(grain, sliding="stuck"), elastic_tensor(sph, sliding="stuck")
    np.testing.assert_allclose(mg.C, ms.C, rtol=1e-9, atol=1e-12 * ms.C[0, 0])


def test_grain_state_file_round_trip(jammed_grains, tmp_path):
    eng, st, p = jammed_grains
    path = save_state(tmp_path / "grains.npz", eng, st, 0)
    q = load_state(path)
    assert q.grains and q.n_bodies == G
    for k in ("positions", "radii", "box", "body", "centres", "orientations", "offsets", "inertia", "mass"):
        np.testing.assert_allclose(getattr(q, k), getattr(p, k), err_msg=k)
    assert certify(q)["stable"]
    with np.load(path) as z:
        d = dict(z)
    d["offsets"] = d["offsets"] * 1.1  # grains that do not place their spheres where the file says
    np.savez(tmp_path / "bad.npz", **d)
    with pytest.raises(StateFileError, match="centres"):
        load_state(tmp_path / "bad.npz")
    d = dict(np.load(path))
    del d["inertia"]
    np.savez(tmp_path / "bad2.npz", **d)
    with pytest.raises(StateFileError, match="missing: inertia"):
        load_state(tmp_path / "bad2.npz")
