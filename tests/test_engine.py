"""Compression engine: protocol, batching, neighbour-list recovery, effects, hard cases (small scenes)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jamjax.engine.config import Effects, Scene
from jamjax.engine.contact import pair_keys
from jamjax.engine.engine import Engine, jam, random_insertion

# A small fast scene: the controller gain is raised above the automatic (conservative) value.
FAST = dict(n=64, phi_init=0.3, rate=5e-4, ke_per_mass=1e-14, gain=3e-5, max_steps=60000, seed=1)


def touching_pairs(st, eng, b=0):
    """Brute-force set of touching pairs (i < j) of realization b, all pairs, numpy."""
    x = np.asarray(st.dof.s[b]) * np.asarray(st.box[b])
    L = np.asarray(st.box[b])
    d = x[:, None, :] - x[None, :, :]
    d -= np.round(d / L) * L
    r = np.asarray(eng.model.radius)
    gap = np.linalg.norm(d, axis=-1) - (r[:, None] + r[None, :])
    i, j = np.nonzero(np.triu(gap < 0, 1))
    return set(zip(i.tolist(), j.tolist()))


def listed_pairs(st, b=0, n=64):
    idx = np.asarray(st.nbrs.idx[b])
    keep = idx[0] < n
    return set(zip(np.minimum(idx[0], idx[1])[keep].tolist(), np.maximum(idx[0], idx[1])[keep].tolist()))


@pytest.fixture(scope="module")
def jammed():
    eng = Engine(Scene(mu=0.2, **FAST), chunk=1000)
    res, st = eng.run(2)
    return eng, res, st


def test_jams_to_target(jammed):
    eng, res, st = jammed
    sc = eng.scene
    assert res.converged == [True, True], res.reason
    for phi, p, ke, z in zip(res.phi_J, res.pressure_over_E, res.ke_per_mass, res.contacts_per_particle):
        assert 0.55 < phi < 0.66
        assert np.all(np.abs(np.asarray(p) / sc.p_target - 1) <= sc.band)  # every axis at p*
        assert ke <= sc.ke_per_mass
        assert 3.5 < z < 7.0
    # phi_J is eqn (9) for spheres: solid volume over box volume
    box = np.asarray(st.box)
    np.testing.assert_allclose(res.phi_J, sc.solid_volume / np.prod(box, axis=1), rtol=1e-12)


def test_no_contact_missing_from_list(jammed):
    eng, res, st = jammed
    for b in range(2):
        touch = touching_pairs(st, eng, b)
        assert touch and touch <= listed_pairs(st, b)
        assert len(touch) == int(st.contacts[b])


def test_same_seed_same_phi(jammed):
    eng, res, _ = jammed
    again, _ = eng.run(2)
    assert again.phi_J == res.phi_J and again.steps == res.steps
    assert res.phi_J[0] != res.phi_J[1]  # realizations differ


def test_realization_does_not_depend_on_its_batch(jammed):
    """Realization 0 run alone jams as it does beside realization 1: no state leaks between the
    realizations of a batch (through the shared rebuild decision, the increment clock or the
    frozen-realization selects). Same steps, phi_J to 1e-9: what a batch can change is rounding (the
    pair order after a rebuild, vmapped reductions), which a long jam of a large packing amplifies
    chaotically (docs/accuracy.md: up to 1e-3 in phi_J at 1000 spheres, below the realization spread)."""
    eng, res, _ = jammed
    alone, _ = eng.run(1)
    assert alone.steps[0] == res.steps[0]
    assert abs(alone.phi_J[0] - res.phi_J[0]) < 1e-9


def test_result_json_keys(jammed):
    _, res, _ = jammed
    d = json.loads(json.dumps(res.to_dict()))
    for key in ("phi_J", "phi_J_mean", "phi_J_std", "pressure_over_E", "steps", "wall_s", "converged"):
        assert key in d
    assert len(d["phi_J"]) == 2 and d["phi_J_mean"] == pytest.approx(np.mean(res.phi_J))


def test_history_survives_forced_rebuild_bit_for_bit(jammed):
    eng, res, st = jammed
    s_c = st.dof.s
    nbrs, hist = eng.allocate(s_c, st.box, hist=st.hist, old_idx=st.nbrs.idx, capacity_multiplier=2.0)
    assert nbrs.idx.shape[2] != st.nbrs.idx.shape[2]  # a genuinely different slot layout
    n = eng.scene.n
    for b in range(2):
        ko, kn = np.asarray(pair_keys(st.nbrs.idx[b], n)), np.asarray(pair_keys(nbrs.idx[b], n))
        old = {k: np.asarray(st.hist[b, m]) for m, k in enumerate(ko) if k < n * n}
        new = {k: np.asarray(hist[b, m]) for m, k in enumerate(kn) if k < n * n}
        carried = [k for k in old if np.any(old[k] != 0)]
        assert len(carried) > 20
        for k in carried:
            assert np.array_equal(old[k], new[k])  # bit-for-bit


def test_frictionless_scene_compiles_no_friction_state():
    sc = Scene(mu=0.0, **FAST)
    assert sc.effects == Effects(friction=False, rotation=False, damping=True)
    eng = Engine(sc)
    st = eng.init(1)
    assert st.hist is None and st.dof.w is None
    general = Engine(sc, effects=Effects(friction=True, rotation=True, damping=True))
    st_g = general.init(1)
    assert st_g.hist is not None and st_g.dof.w is not None

    def n_leaves(s):
        return len(jax.tree_util.tree_leaves(s))

    assert n_leaves(st) < n_leaves(st_g)
    # same physics: run both 1500 steps from the same insertion
    a, _ = eng._chunk_fn(st, jnp.asarray(0, jnp.int32), jnp.asarray(1500, jnp.int32))
    b, _ = general._chunk_fn(st_g, jnp.asarray(0, jnp.int32), jnp.asarray(1500, jnp.int32))
    np.testing.assert_allclose(np.asarray(a.dof.s), np.asarray(b.dof.s), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(a.pressure), np.asarray(b.pressure), rtol=1e-9, atol=1e-20)
    assert float(jnp.abs(b.dof.w).max()) == 0.0


def test_overflow_recovery_and_hard_scene():
    """List sized for phi 0.35 overflows during compression; mu = 10, float32, E/p = 1e7."""
    sc = Scene(mu=10.0, dtype="float32", p_target=1e-7, **{**FAST, "ke_per_mass": 1e-12, "max_steps": 1500})
    eng = Engine(sc, chunk=500, capacity_multiplier=1.0, phi_alloc=0.35)
    res, st = eng.run(1)
    assert res.reallocations >= 1
    assert touching_pairs(st, eng) <= listed_pairs(st)
    for leaf in jax.tree_util.tree_leaves(st):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf)))
    assert st.dof.s.dtype == jnp.float32
    assert res.converged == [False] and "step budget" in res.reason[0]  # a clear "not jammed"


def test_huge_initial_overlaps_stay_finite():
    sc = Scene(mu=0.5, **{**FAST, "max_steps": 300})
    eng = Engine(sc, chunk=300)
    pos, L = random_insertion(np.full(64, 0.5), 0.3, np.random.default_rng(0))
    L_dense = L * (0.3 / 1.2) ** (1 / 3)  # phi 1.2: every sphere deeply overlapped
    dof = jax.tree_util.tree_map(lambda x: x[None], eng.model.init_dof(pos))
    st = eng.init(1, dof_batch=dof, box_batch=np.full((1, 3), L_dense))
    res, st = eng.run(state=st)
    assert np.all(np.isfinite(np.asarray(st.dof.s))) and np.all(np.isfinite(np.asarray(st.pressure)))
    assert np.all(np.asarray(st.box) > L_dense)  # the controller expands an over-pressured box


@pytest.mark.parametrize(
    "bad",
    [
        dict(n=1),
        dict(mu=-0.1),
        dict(mu=float("nan")),
        dict(p_target=0.0),
        dict(phi_init=0.7),
        dict(dtype="float16"),
        dict(rate=0.5),
        dict(radii=(0.5, -1.0), n=2),
        dict(dtype="float32", ke_per_mass=1e-29),
        dict(gain=-1.0),
        dict(protocol="fast"),
        dict(inertial=0.0),
        dict(inertial=float("inf")),
    ],
)
def test_scene_rejects_bad_input(bad):
    with pytest.raises(ValueError):
        Scene(**bad)


def test_box_too_small_is_a_clear_error():
    with pytest.raises(ValueError, match="too few"):
        Engine(Scene(n=4, phi_init=0.3)).init(1)


def test_cli_jam_json(tmp_path):
    from typer.testing import CliRunner

    from jamjax.cli import app

    out = tmp_path / "r.json"
    r = CliRunner().invoke(
        app,
        [
            "jam",
            "--n",
            "64",
            "--mu",
            "0.1",
            "--realizations",
            "1",
            "--rate",
            "5e-4",
            "--ke-stop",
            "1e-14",
            "--max-steps",
            "500",
            "--no-progress",
            "--out",
            str(out),
        ],
    )
    assert r.exit_code == 3, r.output  # budget too small: "not jammed", not a wrong phi_J
    d = json.loads(out.read_text())
    assert d["converged"] == [False] and "not jammed" in d["reason"][0]
    assert "NOT JAMMED: 0 of 1" in r.output and "phi_J =" not in r.output  # no phi_J headline
    bad = CliRunner().invoke(app, ["jam", "--n", "1", "--no-progress"])
    assert bad.exit_code == 2 and "n must be" in bad.output


def test_adaptive_cap_bounds_the_inertial_number():
    """Adaptive protocol: every strain the controller sets obeys cap = min(rate, rate_q sqrt(p*/p)),
    so the inertial number stays <= inertial * p*/p; the fixed protocol goes up to `rate` instead."""
    seen = {}
    for protocol in ("adaptive", "fixed"):
        sc = Scene(mu=0.2, protocol=protocol, inertial=1e-2, read_every=1, **{**FAST, "max_steps": 6000})
        eng = Engine(sc, chunk=500)
        rows = []

        def record(k, st, rows=rows):
            rows.append((np.asarray(st.strain[0]), np.asarray(st.pressure[0])))

        eng.run(1, callback=record)
        pr = np.array([p.mean() / sc.p_target for _, p in rows])
        strain = np.array([np.abs(e).max() for e, _ in rows])
        seen[protocol] = (pr, strain, eng)
    pr, strain, eng = seen["adaptive"]
    cap = np.minimum(eng.scene.rate, eng.rate_q / np.sqrt(np.maximum(pr, 1e-12)))
    assert np.all(strain <= cap * (1 + 1e-9))
    assert np.any(pr > 0.05) and np.any(strain > 0)  # the bound was exercised under pressure
    # the same pressures allow larger strains under the fixed protocol (its cap is `rate` only)
    pr_f, strain_f, _ = seen["fixed"]
    assert strain_f.max() > strain.max()
    # rate_q is the strain per increment with inertial number `inertial` at p*
    sc = eng.scene
    rho = eng.model.total_mass / sc.solid_volume
    I = eng.rate_q / eng.dt * 1.0 * np.sqrt(rho / sc.p_target)
    np.testing.assert_allclose(I, sc.inertial, rtol=1e-12)


def test_adaptive_protocol_jams():
    sc = Scene(mu=0.2, protocol="adaptive", inertial=1e-2, **{**FAST, "rate": 2e-4})
    res = jam(sc, realizations=1)
    assert res.converged == [True], res.reason
    assert 0.55 < res.phi_J[0] < 0.66


def test_summary_of_a_jam_that_ran_out_of_steps_has_no_phi_J_headline():
    res = jam(Scene(mu=0.2, **{**FAST, "max_steps": 50}), realizations=1)
    assert res.converged == [False]
    head, row = res.summary().splitlines()[:2]
    assert head.startswith("NOT JAMMED: 0 of 1") and "phi_J =" not in head
    assert "phi_J" not in row and "not jammed" in row
