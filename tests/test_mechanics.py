"""Mechanics of jammed sphere packings: the stiffness matrix against the Hertz energy and the engine's
own forces, the stability certificate, and the elastic moduli against a crystal's closed form and a
finite-strain probe run in the engine."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.sparse as sp

from jamjax.engine import Engine, Protocol, System
from jamjax.engine.contact import hertz_energy, pair_geometry
from jamjax.mechanics import (
    MechanicsError,
    Packing,
    certify,
    contact_network,
    elastic_tensor,
    find_rattlers,
    packing_from_state,
    spectrum,
    stiffness_matrix,
    strain_probe,
)
from jamjax.mechanics.stiffness import ContactNetwork, _block_fn, _contact_data, _pad

JAM = Protocol(phi_init=0.3, rate=5e-4, ke_per_mass=1e-14, gain=3e-5)


@pytest.fixture(scope="module")
def frictionless():
    """``(engine, state, packing)``: 64 frictionless spheres jammed at p/E = 1e-5 (pure-JAX kernel)."""
    eng = Engine(System(n=64, mu=0.0), JAM, kernel="jax")
    res, st = eng.run(1, seed=1)
    assert res.converged[0]
    return eng, st, packing_from_state(eng, st, 0)


@pytest.fixture(scope="module")
def frictional(jammed64):
    """``(engine, state, packing)`` of lane 0 of the session's jammed 64 spheres at mu = 0.2."""
    eng, res, st = jammed64
    assert res.converged[0]
    return eng, st, packing_from_state(eng, st, 0)


# ----------------------------------------------------------------------------------------------
# a perfect crystal: the affine answer is exact
# ----------------------------------------------------------------------------------------------
def fcc(cells: int = 3, overlap: float = 1e-3, mu: float = 0.0) -> Packing:
    """An fcc lattice of diameter-1 spheres whose nearest neighbours overlap by ``overlap``."""
    r = 1.0 - overlap
    a = np.sqrt(2.0) * r
    basis = np.array([[0, 0, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [0.5, 0.5, 0]])
    g = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    pos = ((g + basis[None]) * a).reshape(-1, 3)
    return Packing(positions=pos, radii=np.full(len(pos), 0.5), box=np.full(3, cells * a), mu=mu).checked()


@pytest.mark.parametrize("mu", [0.0, 0.5])
def test_fcc_crystal_moduli_match_the_closed_form(mu):
    """Every site of a Bravais lattice is a centre of inversion: the forces of an affine strain cancel
    on every sphere (and, with cubic symmetry, so do the torques), so the affine answer is exact.

    Twelve neighbours at ``r = 1 - delta`` along ``(+-1, +-1, 0)/sqrt 2`` and permutations, volume
    ``v = r^3 / sqrt 2`` per sphere, contact force ``f = k_n sqrt(R) delta^(3/2)``, normal stiffness
    ``k = (3/2) k_n sqrt(R delta)`` and stuck tangential stiffness ``k_t' = k_t sqrt(R delta)``
    (``R = 1/4``). With ``s = (1/2v) sum f r n n`` (so ``p = 2 sqrt 2 f / r^2``) strained affinely
    (``dr = r n.e.n``, ``dn`` transverse, ``dv = v tr e``; the springs take ``r (e n)_t``) and the lattice
    sums ``sum n_a^4 = 2``, ``sum n_a^2 n_b^2 = 1``, ``sum n_a n_b = 4 delta_ab``, the stress-strain
    coefficients ``C = -ds/de`` are::

        C11 = (k r^2 - f r + k_t' r^2) / v
        C12 = (k r^2 + 5 f r - k_t' r^2) / (2 v)
        C44 = (k r^2 - 3 f r + k_t' r^2) / (2 v)

    and ``B = (C11 + 2 C12) / 3 = sqrt 2 (2 k + 4 f / r) / (3 r)``, which is also ``-V dp/dV`` of the
    pressure above.
    """
    delta = 1e-3
    p = fcc(3, delta, mu)
    prm = p.contact_params()
    kn, kt = float(prm.kn), float(prm.kt)
    R, r = 0.25, 1.0 - delta
    f = kn * np.sqrt(R) * delta**1.5
    k = 1.5 * kn * np.sqrt(R * delta)
    ktp = kt * np.sqrt(R * delta) if mu > 0 else 0.0
    v = r**3 / np.sqrt(2.0)
    C11 = (k * r * r - f * r + ktp * r * r) / v
    C12 = (k * r * r + 5 * f * r - ktp * r * r) / (2 * v)
    C44 = (k * r * r - 3 * f * r + ktp * r * r) / (2 * v)
    want = np.zeros((6, 6))
    want[:3, :3] = C12
    want[np.arange(3), np.arange(3)] = C11
    want[np.arange(3, 6), np.arange(3, 6)] = C44
    m = elastic_tensor(p, sliding="stuck")
    np.testing.assert_allclose(m.C, want, rtol=1e-9, atol=1e-12 * C11)
    np.testing.assert_allclose(m.C, m.C_affine, atol=1e-12 * C11)  # no non-affine relaxation
    assert m.pressure == pytest.approx(2 * np.sqrt(2) * f / r**2, rel=1e-10)
    assert m.bulk_modulus == pytest.approx(np.sqrt(2) * (2 * k + 4 * f / r) / (3 * r), rel=1e-9)
    c = certify(p)
    assert c["stable"] and c["zero_modes"] == 0 and c["rattlers"] == []
    assert c["z"] == 12.0 and c["z_iso"] == (4.0 if mu > 0 else 6.0)


def test_a_rattler_in_a_crystal_hole_is_found_and_the_crystal_stays_stable():
    p = fcc(3, 1e-3)
    a = p.box[0] / 3
    hole = np.array([0.5, 0.0, 0.0]) * a  # octahedral site, radius ~0.21 of free room
    q = Packing(positions=np.vstack([p.positions, hole]), radii=np.append(p.radii, 0.1), box=p.box).checked()
    c = certify(q)
    assert c["rattlers"] == [len(p.positions)] and c["stable"]
    assert c["z"] == 12.0 and c["backbone"] == len(p.positions)


def test_rattlers_are_removed_iteratively():
    """Bodies 0-5 touch one another (5 contacts each); 6 touches 0, 1, 2 and 7; 7 touches 3, 4 and 6.
    Body 7 has 3 < d + 1 contacts; once it is gone body 6 has 3 too: both are rattlers."""
    core = [(a, b) for a in range(6) for b in range(a + 1, 6)]
    pairs = np.array(core + [(0, 6), (1, 6), (2, 6), (6, 7), (3, 7), (4, 7)])
    i, j = pairs.min(1), pairs.max(1)
    m = len(i)
    z3 = np.zeros((m, 3))
    net = ContactNetwork(i=i, j=j, bi=i, bj=j, r0=z3, oi=z3, oj=z3, Ri=np.ones(m), Rj=np.ones(m), spring=z3,
                         fn=np.ones(m), ft=z3, mobilised=np.zeros(m, bool), n_bodies=8)  # fmt: skip
    rattler, kept = find_rattlers(net, 4)
    assert np.flatnonzero(rattler).tolist() == [6, 7]
    assert kept.sum() == len(core) and not np.any(kept & (rattler[i] | rattler[j]))
    rattler, _ = find_rattlers(net, 3)
    assert not rattler.any()


# ----------------------------------------------------------------------------------------------
# the stiffness matrix
# ----------------------------------------------------------------------------------------------
def test_frictionless_stiffness_is_the_hessian_of_the_hertz_energy(frictionless):
    eng, st, p = frictionless
    S = stiffness_matrix(p, reduced=False, method="dense")
    idx = np.asarray(st.nbrs.idx[0])
    n = p.n_spheres
    idx = idx[:, idx[0] < n]
    box = jnp.asarray(p.box)
    x0 = jnp.asarray(p.positions)
    prm = p.contact_params()

    def energy(x):
        d = x[idx[0]] - x[idx[1]]
        d = d - box * jnp.round((x0[idx[0]] - x0[idx[1]]) / box)  # the nearest image at rest
        g = pair_geometry(d, 0.5, 0.5)
        return jnp.sum(hertz_energy(g, prm))

    H = np.asarray(jax.hessian(energy)(x0)).reshape(3 * n, 3 * n)
    K = S.dense()
    assert np.abs(K - H).max() <= 1e-9 * np.abs(H).max()
    assert S.asymmetry() < 1e-14


def test_dense_and_sparse_assembly_agree(frictionless, frictional):
    for _, _, p in (frictionless, frictional):
        d = stiffness_matrix(p, method="dense")
        s = stiffness_matrix(p, method="sparse")
        scale = np.abs(d.dense()).max()
        assert np.abs(d.dense() - s.dense()).max() <= 1e-12 * scale
        for a, b in ((d.Xi, s.Xi), (d.Sx, s.Sx), (d.Se, s.Se), (d.virial, s.virial)):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-14 * scale)
    # small contact sets compile the blocks without XLA's backend optimisations: the same numbers
    p = frictionless[2]
    net = contact_network(p)
    data = _contact_data(net, np.ones(net.m, bool), _pad(net.m))
    prm = p.contact_params()
    args = (data, float(prm.kn), float(prm.kt), float(prm.mu))
    plain, optimised = (_block_fn(False, False, "free", o)(*args) for o in (False, True))
    for a, b in zip(plain, optimised):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-14 * np.abs(b).max())


def test_stress_is_the_engines_pressure(frictionless, frictional):
    for _, st, p in (frictionless, frictional):
        S = stiffness_matrix(p)
        np.testing.assert_allclose(S.stress[:3], np.asarray(st.pressure[0]), rtol=1e-6)


def _engine_forces(eng, st, lane, du, dth, contact):
    """The engine's generalised contact forces after one step that moves the spheres by ``du`` and
    turns them by ``dth`` (velocities = displacement / dt), damping and drag off."""
    box = st.box[lane]
    dof = jax.tree_util.tree_map(lambda a: a[lane], st.dof)
    P = jax.tree_util.tree_map(lambda a: a[lane], st.params)
    P = dataclasses.replace(P, contact=contact)
    dt = float(P.dt)
    dof = dataclasses.replace(
        dof, s=dof.s + jnp.asarray(du) / box, v=jnp.asarray(du) / dt, w=None if dof.w is None else jnp.asarray(dth) / dt
    )
    hist = None if st.hist is None else st.hist[lane]
    (F, T), *_ = eng.forces(dof, box, st.nbrs.idx[lane], hist, params=P, drag=False)
    return np.asarray(F), None if T is None else np.asarray(T)


@pytest.mark.parametrize("sliding", ["stuck", "slip"])
def test_frictional_stiffness_matches_finite_differences_of_the_engine_forces(frictional, sliding):
    """The stiffness is the linearised force map of one engine step: compared along random directions
    with central differences of :meth:`Engine.forces` (its own kernel). ``stuck``: the cap lifted (mu
    huge); ``slip``: every spring stretched over the cap, so that the engine caps every contact."""
    eng, st, p = frictional
    P0 = jax.tree_util.tree_map(lambda a: a[0], st.params).contact.replace(gamma_n=0.0, gamma_t=0.0)
    if sliding == "stuck":
        contact = P0.replace(mu=1e6)
        pk, st2 = p.replace(mu=1e6), st
    else:
        scale = 3.0
        contact = P0
        st2 = dataclasses.replace(st, hist=st.hist * scale)
        pk = p.replace(springs=p.springs * scale)
    S = stiffness_matrix(pk, sliding=sliding, reduced=False)
    if sliding == "slip":
        assert S.network.mobilised.mean() > 0.5
    K = S.dense()
    n = p.n_spheres
    rng = np.random.default_rng(0)
    h = 1e-7
    for _ in range(3):
        v = rng.normal(size=(n, 6))
        Fp, Tp = _engine_forces(eng, st2, 0, h * v[:, :3], h * v[:, 3:], contact)
        Fm, Tm = _engine_forces(eng, st2, 0, -h * v[:, :3], -h * v[:, 3:], contact)
        fd = -np.concatenate([(Fp - Fm), (Tp - Tm)], axis=1).reshape(-1) / (2 * h)
        Kv = K @ v.reshape(-1)
        assert np.abs(Kv - fd).max() <= 2e-5 * np.abs(Kv).max()


def test_frictional_stiffness_is_not_symmetric(frictional):
    """Unloaded springs and no sliding: K is symmetric. Loaded springs make it asymmetric in proportion to
    the tangential forces; at the Coulomb cap the slip rule adds the non-associated mu dF_n coupling."""
    _, _, p = frictional
    bare = stiffness_matrix(p.replace(springs=p.springs * 0.0), sliding="stuck")
    assert bare.asymmetry() < 1e-12
    full = stiffness_matrix(p, sliding="stuck")
    half = stiffness_matrix(p.replace(springs=p.springs * 0.5), sliding="stuck")
    assert full.asymmetry() > 1e-4
    assert half.asymmetry() == pytest.approx(0.5 * full.asymmetry(), rel=0.05)
    over = p.replace(springs=p.springs * 3.0)  # most contacts at the cap
    slip = stiffness_matrix(over, sliding="slip")
    stuck = stiffness_matrix(over, sliding="stuck")
    assert slip.network.mobilised.sum() > 0 and slip.asymmetry() > stuck.asymmetry()


def test_free_sliding_at_vanishing_friction_is_the_frictionless_stiffness(frictionless):
    """With mu -> 0 every loaded spring is at the cap; sliding freely, a contact keeps only its normal
    stiffness (the smooth frictionless limit of Henkes et al.), while stuck springs stay stiff."""
    _, _, p = frictionless
    n = p.n_spheres
    K0 = stiffness_matrix(p, reduced=False).dense()
    net = contact_network(p)
    springs = 1e-4 * np.random.default_rng(1).normal(size=(net.m, 3))
    tiny = p.replace(mu=1e-12, spring_pairs=np.stack([net.i, net.j], 1), springs=springs)
    free = stiffness_matrix(tiny, sliding="free", reduced=False)
    assert free.network.mobilised.all()
    stuck = stiffness_matrix(tiny, sliding="stuck", reduced=False).dense()
    tr = (np.arange(n)[:, None] * 6 + np.arange(3)).ravel()
    assert np.abs(free.dense()[np.ix_(tr, tr)] - K0).max() <= 1e-9 * np.abs(K0).max()
    assert np.abs(stuck[np.ix_(tr, tr)] - K0).max() > 0.1 * np.abs(K0).max()


# ----------------------------------------------------------------------------------------------
# the certificate
# ----------------------------------------------------------------------------------------------
def _brute_contacts(p: Packing) -> np.ndarray:
    d = p.positions[:, None] - p.positions[None]
    d -= p.box * np.round(d / p.box)
    touch = np.linalg.norm(d, axis=-1) < p.radii[:, None] + p.radii[None]
    np.fill_diagonal(touch, False)
    return touch


def test_jammed_packing_is_stable_and_its_rattlers_are_loose(frictionless):
    eng, st, p = frictionless
    c = certify(eng, st, 0)
    assert c["stable"] and c["zero_modes"] == 0 and c["negative_modes"] == 0
    assert c["lowest_eigenvalue"] > 0 and c["z_iso"] == 6.0 and c["z"] >= 6.0
    touch = _brute_contacts(p)
    rattler = np.zeros(p.n_spheres, bool)
    rattler[c["rattlers"]] = True
    backbone = touch[np.ix_(~rattler, ~rattler)].sum(1)
    assert np.all(backbone >= 4)  # every body kept is held by at least d + 1 contacts
    assert c["z"] == pytest.approx(backbone.mean())
    if rattler.any():  # each rattler had fewer than d + 1 contacts when it was removed
        assert np.all(touch[rattler].sum(1) < 4 + touch[np.ix_(rattler, rattler)].sum(1))


def test_frictional_packing_is_stable(frictional):
    eng, st, p = frictional
    c = certify(eng, st, 0)
    assert c["stable"] and c["friction"] and c["z_iso"] == 4.0 and c["z"] >= 4.0
    assert c["lowest_singular_value"] > 0 and c["lowest_eigenvalue"] > 0
    # the same positions without friction are hypostatic (z < 6): floppy
    c0 = certify(p.replace(mu=0.0, spring_pairs=None, springs=None))
    assert not c0["stable"] and c0["zero_modes"] > 0


def test_dilute_state_is_not_stable(frictionless):
    eng, _, _ = frictionless
    dilute = eng.init(1, seed=3)
    c = certify(eng, dilute, 0)
    assert not c["stable"] and "rattler" in c["reason"]
    assert c["zero_modes"] == 3 * 64 - 3
    with pytest.raises(MechanicsError, match="not mechanically stable"):
        elastic_tensor(eng, dilute, 0)


def test_decompressed_packing_has_zero_modes(frictionless):
    """Expanded by a third of the mean overlap, the jammed packing loses contacts and becomes floppy."""
    _, _, p = frictionless
    net = contact_network(p)
    s = 1.0 + 0.3 * float(np.mean(net.Ri + net.Rj - np.linalg.norm(net.r0, axis=1)))
    q = p.replace(positions=(p.positions * s) % (p.box * s), box=p.box * s)
    c = certify(q)
    assert not c["stable"] and c["zero_modes"] > 0 and c["backbone"] > 0


def test_eigsh_agrees_with_the_dense_spectrum(frictionless, frictional):
    for _, _, p in (frictionless, frictional):
        S = stiffness_matrix(p, method="sparse")
        dense = spectrum(None, stiffness=S, solver="dense")
        part = spectrum(None, stiffness=S, solver="eigsh", k=6)
        assert dense.complete and not part.complete
        np.testing.assert_allclose(part.eigenvalues[:6], dense.eigenvalues[:6], rtol=1e-7)
        if S.friction:
            np.testing.assert_allclose(part.singular_values[:4], dense.singular_values[:4], rtol=1e-7)
            doubled = spectrum(None, stiffness=S, solver="eigsh", k=6, singular="doubled")
            np.testing.assert_allclose(doubled.singular_values[:4], dense.singular_values[:4], rtol=1e-7)
            with pytest.raises(ValueError, match="singular must be one of"):
                spectrum(None, stiffness=S, solver="eigsh", singular="qr")
        c_dense, c_eigsh = certify(p, solver="dense"), certify(p, solver="eigsh")
        assert c_dense["stable"] == c_eigsh["stable"] and c_dense["zero_modes"] == c_eigsh["zero_modes"]


# ----------------------------------------------------------------------------------------------
# moduli against the engine itself
# ----------------------------------------------------------------------------------------------
def _probe_moduli(eng, st, e=1e-6, **kw):
    """Bulk modulus and xy pure-shear modulus by central differences of the engine's relaxed stress."""
    strains = [(e, e, e), (-e, -e, -e), (e, -e, 0.0), (-e, e, 0.0)]
    r = strain_probe(eng, st, 0, strains=strains, increments=20000, **kw)
    s = r["stress"]
    B = -(s[0].mean() - s[1].mean()) / (2 * 3 * e)
    d = s[:, 0] - s[:, 1]
    G = -(d[2] - d[3]) / (2 * 4 * e)
    return B, G


@pytest.mark.slow
def test_frictionless_moduli_match_the_engine_strain_probe(frictionless):
    eng, st, p = frictionless
    m = elastic_tensor(p)
    B, G = _probe_moduli(eng, st)
    assert B == pytest.approx(m.bulk_modulus, rel=0.05)
    assert G == pytest.approx(m.pure_shear_xy, rel=0.05)
    assert m.shear_modulus < m.shear_modulus_affine and m.bulk_modulus < m.bulk_modulus_affine
    assert 0 < m.shear_modulus < m.bulk_modulus  # near jamming G << B


@pytest.mark.slow
def test_frictional_moduli_match_the_engine_strain_probe(frictional):
    """With the friction of the probe raised (mu = 10) no contact slides: the linear response of the stuck
    springs, which the ``stuck`` stiffness describes (the affine part of the strain loads the springs)."""
    eng, st, p = frictional
    m = elastic_tensor(p.replace(mu=10.0), sliding="stuck")
    B, G = _probe_moduli(eng, st, mu=10.0)
    assert B == pytest.approx(m.bulk_modulus, rel=0.05)
    assert G == pytest.approx(m.pure_shear_xy, rel=0.05)


def test_sliding_contacts_soften_a_frictional_packing(frictional):
    """Contacts at the Coulomb cap that slide (free: no tangential stiffness; slip: the force stays on
    the cap) make the packing softer in shear than the same contacts stuck."""
    _, _, p = frictional
    stuck, slip, free = (elastic_tensor(p, sliding=s) for s in ("stuck", "slip", "free"))
    assert free.certificate["mobilised"] > 0
    assert stuck.shear_modulus > slip.shear_modulus > free.shear_modulus > 0


def _matrix_with_trivial_and_zero_modes(n=90, zero_cols=(70, 71, 72), seed=0):
    """A sparse non-symmetric D with D V = V^T D = 0 (V: three orthonormal 'translations' on the first 60
    coordinates) and exact zero columns (bodies held only by sliding contacts) outside V's support."""
    rng = np.random.default_rng(seed)
    A = sp.random(n, n, density=0.08, random_state=seed) + sp.identity(n)
    A = (A + 0.3 * sp.random(n, n, density=0.08, random_state=seed + 1).T).toarray()
    A[A != 0] += 0.2 * rng.standard_normal(np.count_nonzero(A))
    V = np.zeros((n, 3))
    V[:60] = np.linalg.qr(rng.standard_normal((60, 3)))[0]
    P = np.eye(n) - V @ V.T
    D = P @ A @ P
    D[:, list(zero_cols)] = 0.0
    return sp.csr_matrix(D), V


def test_sparse_singular_values_agree_with_lapack_with_exact_zero_modes():
    """The bordered solve (and its doubled-matrix fallback) against the SVD on the complement of V, for a
    matrix with three exact zero modes besides the trivial ones."""
    from jamjax.mechanics.stability import _dense_spectrum, lowest_singular_values

    D, V = _matrix_with_trivial_and_zero_modes()
    scale = float(np.mean(D.diagonal()))
    np.testing.assert_allclose(D @ V, 0.0, atol=1e-12)
    _, exact = _dense_spectrum(D.toarray(), V, symmetric=False)
    assert np.count_nonzero(exact < 1e-10 * scale) == 3
    for method in ("bordered", "doubled"):
        got = lowest_singular_values(D, V, 8, scale, method=method)
        assert got.shape == (8,) and np.all(np.isfinite(got))
        assert np.all(got[:3] < 1e-10 * scale), (method, got[:3])
        np.testing.assert_allclose(got[3:], exact[3:8], rtol=1e-8, err_msg=method)
    with pytest.raises(ValueError, match="method must be one of"):
        lowest_singular_values(D, V, 8, scale, method="qr")
