"""Compression engine: protocol, batching, neighbour-list recovery, effects, hard cases (small scenes)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scenes import FAST, SEED

from jamjax.engine import Effects, Engine, Protocol, System, jam, jam_sweep, random_insertion
from jamjax.engine.contact import pair_keys, sort_pairs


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
def jammed(jammed64):
    return jammed64


def test_jams_to_target(jammed):
    eng, res, st = jammed
    sc = eng.protocol
    assert res.converged == [True, True], res.reason
    for phi, p, ke, z in zip(res.phi_J, res.pressure_over_E, res.ke_per_mass, res.contacts_per_particle):
        assert 0.55 < phi < 0.66
        assert np.all(np.abs(np.asarray(p) / sc.p_target - 1) <= sc.band)  # every axis at p*
        assert ke <= sc.ke_per_mass
        assert 3.5 < z < 7.0
    # phi_J is eqn (9) for spheres: solid volume over box volume
    box = np.asarray(st.box)
    np.testing.assert_allclose(res.phi_J, eng.system.solid_volume / np.prod(box, axis=1), rtol=1e-12)
    np.testing.assert_allclose(eng.phi(st), res.phi_J, rtol=1e-15)


def test_no_contact_missing_from_list(jammed):
    eng, res, st = jammed
    for b in range(2):
        touch = touching_pairs(st, eng, b)
        assert touch and touch <= listed_pairs(st, b)
        assert len(touch) == int(st.contacts[b])


def test_same_seed_same_phi(jammed):
    eng, res, _ = jammed
    again, _ = eng.run(2, seed=SEED)
    assert again.phi_J == res.phi_J and again.steps == res.steps
    assert res.phi_J[0] != res.phi_J[1]  # realizations differ


def test_realization_does_not_depend_on_its_batch(jammed):
    """Realization 0 run alone jams as it does beside realization 1: no state leaks between the
    realizations of a batch (through the shared rebuild decision, the increment clock or the
    frozen-realization selects). Same steps, phi_J to 1e-9: what a batch can change is rounding (the
    pair order after a rebuild, vmapped reductions), which a long jam of a large packing amplifies
    chaotically (docs/accuracy.md: at 1000 spheres, below the realization spread)."""
    eng, res, _ = jammed
    alone, _ = eng.run(1, seed=SEED)
    assert alone.steps[0] == res.steps[0]
    assert abs(alone.phi_J[0] - res.phi_J[0]) < 1e-9


def test_result_json_keys(jammed):
    _, res, _ = jammed
    d = json.loads(json.dumps(res.to_dict()))
    for key in ("phi_J", "phi_J_mean", "phi_J_std", "pressure_over_E", "steps", "wall_s", "converged", "mu", "kernel"):
        assert key in d
    assert d["mu"] == 0.2 and d["kernel"] in ("native", "jax") and d["engine"]["kernel"] == d["kernel"]
    assert len(d["phi_J"]) == 2 and d["phi_J_mean"] == pytest.approx(np.mean(res.phi_J))


def _jax_md_sizes(eng, s, box):
    """What jax-md's own (op-by-op) allocation gives: ``(cell size, cell capacity, pair capacity)``."""
    nb = eng.neighbor_fn.allocate(jnp.asarray(s, eng.dtype), box=jnp.full(3, box, eng.dtype))
    return float(nb.cell_size), nb.cell_list_capacity, nb.max_occupancy


@pytest.mark.parametrize("per_side", [0, 3, 7])
def test_close_pairs_are_the_brute_force_pairs(per_side):
    """The numpy cell list that sizes the lists finds every pair closer than the cutoff (minimum image)
    exactly once, on the smallest grid (3 cells a side: the neighbour cells wrap) and without one."""
    from jamjax.engine.engine import _close_pairs

    frac = np.random.default_rng(per_side).random((300, 3))
    box, r = 8.0, 8.0 / max(per_side, 2) * 0.99
    i, j, filling = _close_pairs(frac, box, r, per_side)
    d = frac[:, None] - frac[None]
    d -= np.round(d)
    near = np.linalg.norm(d, axis=-1) * box < r
    expect = set(zip(*np.nonzero(np.triu(near, 1))))
    assert len(i) == len(expect) and set(zip(i.tolist(), j.tolist())) == expect and np.all(i < j)
    if per_side:
        cells = np.minimum((frac * per_side).astype(int), per_side - 1)
        assert filling == np.unique(cells, axis=0, return_counts=True)[1].max()


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_list_sizes_are_those_of_jax_mds_allocation(jammed, dtype):
    """The engine counts cells and pairs in numpy instead of jax-md's eager allocation, by its rules: a
    jammed state (dense, many cells full) and a dilute insertion get jax-md's capacities exactly."""
    eng, res, st = jammed
    if dtype == "float32":
        eng = Engine(eng.system.replace(dtype="float32"), eng.protocol.replace(ke_per_mass=1e-12))
    dilute = eng.init(1, seed=4)
    for s, box in (
        (np.asarray(st.dof.s[0]), float(st.box[0, 0])),
        (np.asarray(dilute.dof.s[0]), float(dilute.box[0, 0])),
    ):
        cell, cap, occ = eng._list_sizes(eng.capacity_multiplier, s.astype(dtype), box)
        assert cap is not None and occ > 0  # a cell list, and pairs to count
        assert (float(cell), cap, occ) == _jax_md_sizes(eng, s, box)


def test_list_slots_are_in_pair_order_whatever_grid_found_them():
    """Lists of one state built on other cell grids and capacities (a lane inherits the batch's dense
    lists, a job run alone starts from dilute ones) hold the same pairs in the same slots, sorted by
    pair with the padding last: the pair forces are summed in one order whichever list a job has.
    jax-md's own slot order follows the grid."""
    eng = Engine(System(n=1000, mu=0.2), Protocol.default())
    st = eng.init(1, seed=0)  # dilute: room for several grids of cells at least the cutoff wide
    s, box, n = np.asarray(st.dof.s), st.box, eng.model.n_contact
    mult = eng.capacity_multiplier
    cell, cap, occ = eng._list_sizes(mult, s[0], float(box[0, 0]))
    assert 1 / cell >= 12
    slots, raw = [], []
    for c, k, o in ((cell, cap, occ), (1.5 * cell, 4 * cap, occ + 50), (2.5 * cell, 12 * cap, occ + 17)):
        template = eng._template(mult, s, c, k, o)
        nb = eng._lanes_update(template, jnp.asarray(s), box)
        assert not bool(nb.did_buffer_overflow)
        idx = np.asarray(nb.idx[0])
        real = int(np.sum(idx[0] < n))
        assert np.all(idx[:, real:] == n)  # padding last
        keys = np.asarray(pair_keys(jnp.asarray(idx[:, :real]), n))
        assert np.all(np.diff(keys) > 0)  # ascending, each pair once
        slots.append(idx[:, :real])
        jax_md = np.asarray(jax.vmap(lambda nb, x, b: nb.update(x, box=b))(template, jnp.asarray(s), box).idx[0])
        raw.append(jax_md[:, jax_md[0] < n])
    assert slots[0].shape[1] > 100
    assert all(np.array_equal(other, slots[0]) for other in slots[1:])
    assert not all(np.array_equal(other, raw[0]) for other in raw[1:])  # what the sort takes away


def test_sort_pairs_orders_by_pair_for_any_system_size():
    """Slots in (min, max) pair order, padding last, without pair keys: 100,000 contact spheres, whose
    keys would not fit 32 bits."""
    n = 100_000
    rng = np.random.default_rng(0)
    pairs = np.unique(np.sort(rng.integers(0, n, (400, 2)), axis=1), axis=0)
    pairs = pairs[pairs[:, 0] < pairs[:, 1]]
    idx = np.concatenate([pairs[rng.permutation(len(pairs))].T, np.full((2, 37), n)], axis=1)
    idx = idx[:, rng.permutation(idx.shape[1])].astype(np.int32)  # padding scattered, as jax-md never does
    out = np.asarray(sort_pairs(jnp.asarray(idx), n))
    assert np.array_equal(out[:, : len(pairs)], pairs.T) and np.all(out[:, len(pairs) :] == n)


def test_history_survives_forced_rebuild_bit_for_bit(jammed):
    eng, res, st = jammed
    s_c = st.dof.s
    nbrs, hist = eng.allocate(s_c, st.box, st.volume, hist=st.hist, old_idx=st.nbrs.idx, capacity_multiplier=2.0)
    assert nbrs.idx.shape[2] != st.nbrs.idx.shape[2]  # a genuinely different slot layout
    n = eng.system.n
    for b in range(2):
        ko, kn = np.asarray(pair_keys(st.nbrs.idx[b], n)), np.asarray(pair_keys(nbrs.idx[b], n))
        old = {k: np.asarray(st.hist[b, m]) for m, k in enumerate(ko) if k < n * n}
        new = {k: np.asarray(hist[b, m]) for m, k in enumerate(kn) if k < n * n}
        carried = [k for k in old if np.any(old[k] != 0)]
        assert len(carried) > 20
        for k in carried:
            assert np.array_equal(old[k], new[k])  # bit-for-bit


def test_frictionless_scene_compiles_no_friction_state():
    sc = System(n=64, mu=0.0)
    assert sc.effects == Effects(friction=False, rotation=False, damping=True)
    eng = Engine(sc, FAST)
    st = eng.init(1, seed=SEED)
    assert st.hist is None and st.dof.w is None
    general = Engine(sc, FAST, effects=Effects(friction=True, rotation=True, damping=True))
    st_g = general.init(1, seed=SEED)
    assert st_g.hist is not None and st_g.dof.w is not None

    def n_leaves(s):
        return len(jax.tree_util.tree_leaves(s))

    assert n_leaves(st) < n_leaves(st_g)
    # same physics: run both 1500 steps from the same insertion
    a, _, _ = eng.advance(st, 1500)
    b, _, _ = general.advance(st_g, 1500)
    np.testing.assert_allclose(np.asarray(a.dof.s), np.asarray(b.dof.s), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(a.pressure), np.asarray(b.pressure), rtol=1e-9, atol=1e-20)
    assert float(jnp.abs(b.dof.w).max()) == 0.0


def test_overflow_recovery_and_hard_scene():
    """List sized for phi 0.35 overflows during compression; mu = 10, float32, E/p = 1e7."""
    sc = System(n=64, mu=10.0, dtype="float32")
    eng = Engine(sc, FAST.replace(p_target=1e-7, ke_per_mass=1e-12, max_steps=1500), chunk=500,
                 capacity_multiplier=1.0, phi_alloc=0.35)  # fmt: skip
    res, st = eng.run(1, seed=SEED)
    assert res.reallocations >= 1
    assert touching_pairs(st, eng) <= listed_pairs(st)
    for leaf in jax.tree_util.tree_leaves(st):
        if jnp.issubdtype(leaf.dtype, jnp.floating):
            assert bool(jnp.all(jnp.isfinite(leaf)))
    assert st.dof.s.dtype == jnp.float32
    assert res.converged == [False] and "step budget" in res.reason[0]  # a clear "not jammed"


def test_huge_initial_overlaps_stay_finite():
    eng = Engine(System(n=64, mu=0.5), FAST.replace(max_steps=300), chunk=300)
    pos, L = random_insertion(np.full(64, 0.5), 0.3, np.random.default_rng(0))
    L_dense = L * (0.3 / 1.2) ** (1 / 3)  # phi 1.2: every sphere deeply overlapped
    st = eng.state_from_arrays(pos * L_dense, L_dense)
    res, st = eng.run(state=st)
    assert np.all(np.isfinite(np.asarray(st.dof.s))) and np.all(np.isfinite(np.asarray(st.pressure)))
    assert np.all(np.asarray(st.box) > L_dense)  # the controller expands an over-pressured box


def test_a_dense_insertion_finishes_without_overlaps():
    """At the densest allowed start the last spheres need far more random tries than the first."""
    from scipy.spatial import cKDTree

    s, box = random_insertion(np.full(400, 0.5), 0.35, np.random.default_rng([0, 0]))
    x = s * box
    assert cKDTree(x, boxsize=box).query_pairs(1.0 - 1e-9) == set()
    assert np.prod(box) == pytest.approx(400 * np.pi / 6 / 0.35)


@pytest.mark.parametrize(
    "bad",
    [dict(n=1), dict(mu=-0.1), dict(mu=float("nan")), dict(dtype="float16"), dict(radii=(0.5, -1.0), n=2),
     dict(nu=0.5), dict(n=True)],
)  # fmt: skip
def test_system_rejects_bad_input(bad):
    with pytest.raises(ValueError):
        System(**bad)


@pytest.mark.parametrize(
    "bad",
    [dict(p_target=0.0), dict(phi_init=0.7), dict(rate=0.5), dict(gain=-1.0), dict(schedule="fast"),
     dict(inertial=0.0), dict(inertial=float("inf")), dict(read_every=0), dict(max_steps=0)],
)  # fmt: skip
def test_protocol_rejects_bad_input(bad):
    with pytest.raises(ValueError):
        Protocol(**bad)


def test_float32_refuses_a_stop_it_cannot_resolve():
    with pytest.raises(ValueError, match="float32"):
        Engine(System(n=64, dtype="float32"), Protocol(ke_per_mass=1e-29))


def test_presets_have_one_home():
    """Protocol() is the default the CLI runs; the grain and paper presets differ only where they say."""
    from jamjax.engine.units import ReducedUnits

    assert Protocol() == Protocol.default()
    assert Protocol.default_grains() == Protocol(rate=1e-5)
    paper = Protocol.paper()
    assert (paper.rate, paper.phi_init, paper.read_every) == (1e-6, 0.1, 5)
    assert paper.ke_per_mass == ReducedUnits().paper_ke_per_mass()
    assert Protocol.paper(rate=2e-6).rate == 2e-6


def test_box_too_small_is_a_clear_error():
    with pytest.raises(ValueError, match="too few"):
        Engine(System(n=4), Protocol(phi_init=0.3)).init(1)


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
    for schedule in ("adaptive", "fixed"):
        sc = FAST.replace(schedule=schedule, inertial=1e-2, read_every=1, max_steps=6000)
        eng = Engine(System(n=64, mu=0.2), sc, chunk=500)
        rows = []

        def record(k, st, rows=rows):
            rows.append((np.asarray(st.strain[0]), np.asarray(st.pressure[0])))

        eng.run(1, seed=SEED, callback=record)
        pr = np.array([p.mean() / sc.p_target for _, p in rows])
        strain = np.array([np.abs(e).max() for e, _ in rows])
        seen[schedule] = (pr, strain, eng)
    pr, strain, eng = seen["adaptive"]
    cap = np.minimum(eng.protocol.rate, eng.rate_q / np.sqrt(np.maximum(pr, 1e-12)))
    assert np.all(strain <= cap * (1 + 1e-9))
    assert np.any(pr > 0.05) and np.any(strain > 0)  # the bound was exercised under pressure
    # the same pressures allow larger strains under the fixed protocol (its cap is `rate` only)
    pr_f, strain_f, _ = seen["fixed"]
    assert strain_f.max() > strain.max()
    # rate_q is the strain per increment with inertial number `inertial` at p*
    sc = eng.protocol
    rho = eng.model.total_mass() / eng.system.solid_volume
    I = eng.rate_q / eng.dt * 1.0 * np.sqrt(rho / sc.p_target)
    np.testing.assert_allclose(I, sc.inertial, rtol=1e-12)


def test_adaptive_protocol_jams():
    sc = FAST.replace(schedule="adaptive", inertial=1e-2, rate=2e-4)
    res = jam(System(n=64, mu=0.2), sc, realizations=1, seed=SEED)
    assert res.converged == [True], res.reason
    assert 0.55 < res.phi_J[0] < 0.66


def test_summary_of_a_jam_that_ran_out_of_steps_has_no_phi_J_headline():
    res = jam(System(n=64, mu=0.2), FAST.replace(max_steps=50), realizations=1, seed=SEED)
    assert res.converged == [False]
    head, row = res.summary().splitlines()[:2]
    assert head.startswith("NOT JAMMED: 0 of 1") and "phi_J =" not in head
    assert "phi_J" not in row and "not jammed" in row


def test_one_compile_serves_every_mu():
    """mu is a traced value: jamming at three frictions reuses the engine's one compiled chunk."""
    eng = Engine(System(n=64, mu=1.0), FAST.replace(max_steps=400), chunk=200)
    for mu in (0.1, 0.3, 0.7):
        (res,), st = eng.run_sweep([mu], 1, seed=SEED)
        assert res.mu == mu and float(st.params.contact.mu[0]) == mu
    assert eng.compilations == 1


def test_sweep_is_paired_and_matches_single_jams():
    """jam_sweep: every mu starts from the same insertions; a lane jams as the same jam run alone
    (same steps, phi_J to 1e-9: only rounding can differ, as between batch sizes)."""
    sweep = jam_sweep(System(n=64), mus=[0.2, 0.5], protocol=FAST, realizations=1, seed=SEED)
    assert [r.mu for r in sweep] == [0.2, 0.5] and all(r.converged == [True] for r in sweep)
    assert sweep[0].phi_J != sweep[1].phi_J  # mu matters
    alone = jam(System(n=64, mu=0.5), FAST, realizations=1, seed=SEED)
    assert alone.steps == sweep[1].steps
    assert abs(alone.phi_J[0] - sweep[1].phi_J[0]) < 1e-9
    with pytest.raises(ValueError, match="distinct"):
        jam_sweep(System(n=64), mus=[0.2, 0.2], protocol=FAST)


def test_sweep_needs_friction_compiled_in():
    eng = Engine(System(n=64, mu=0.0), FAST)
    with pytest.raises(ValueError, match="compiled without"):
        eng.init(1, mus=[0.0, 0.3])


def test_state_from_arrays_round_trip(jammed):
    """A packing given as absolute positions and a box gives back the same forces and pressure."""
    eng, res, st = jammed
    x = np.asarray(st.dof.s) * np.asarray(st.box)[:, None, :]
    again = eng.state_from_arrays(x, np.asarray(st.box), mu=0.2)
    np.testing.assert_allclose(eng.phi(again), res.phi_J, rtol=1e-12)
    # at rest and without the springs the pressure is the normal contact virial only: close to p*
    p = np.asarray(again.pressure) / eng.protocol.p_target
    assert np.all(np.abs(p - 1) < 0.2)
    for bad, msg in (
        (dict(positions=x[0, :10], box=np.ones(3)), "N = 64"),
        (dict(positions=np.full((64, 3), np.nan), box=np.ones(3)), "finite"),
        (dict(positions=x[0], box=-np.ones(3)), "positive"),
    ):
        with pytest.raises(ValueError, match=msg):
            eng.state_from_arrays(**bad)


def test_cli_json_stdout_is_only_the_result(tmp_path):
    """stdout carries only the JSON (the progress bar goes to stderr): `jamjax jam --json > f` is valid."""
    import subprocess
    import sys

    cmd = [sys.executable, "-c", "from jamjax.cli import main; main()", "jam", "--n", "64", "--mu", "0.1",
           "--mu", "0.3", "-r", "1", "--phi-init", "0.3", "--rate", "5e-4", "--ke-stop", "1e-14",
           "--max-steps", "600", "--json", "--history", str(tmp_path / "h.png"),
           "--xyz", str(tmp_path / "p.xyz")]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 3, r.stderr  # a 600-step budget does not jam: exit 3
    d = json.loads(r.stdout)  # the whole of stdout parses
    assert d["mu"] == [0.1, 0.3] and len(d["sweep"]) == 2 and d["converged"] == [False, False]
    assert [row["mu"] for row in d["sweep"]] == [0.1, 0.3]
    assert (tmp_path / "h.png").read_bytes()[:4] == b"\x89PNG"
    frames = (tmp_path / "p.xyz").read_text().split("\n")
    assert frames[0] == "64" and frames.count("64") == 2  # one frame per lane


def test_lane_refill_runs_every_job_and_keeps_the_lane_full(jammed):
    """Three realizations on two lanes: the lane whose job jams first takes the third. Every job gives
    what it gives without refill, bit for bit (the first two as in the fixture's batch, the third,
    refilled late into the batch's dense lists, as run alone from its own dilute ones, and a batch
    member is the same alone), and
    the batch ran about the sum of the jobs' increments over the lanes instead of waiting for the slowest."""
    eng, res, _ = jammed
    refill, _ = eng.run(3, seed=SEED, lanes=2)
    assert refill.converged == [True] * 3 and refill.realizations_index == [0, 1, 2]
    assert refill.phi_J[:2] == res.phi_J and refill.steps[:2] == res.steps
    (alone,), _ = eng.run_jobs([(None, 2)], seed=SEED)
    assert refill.steps[2] == alone.steps[0] and refill.phi_J[2] == alone.phi_J[0]
    (member,), _ = eng.run_jobs([(None, 1)], seed=SEED)  # a member of the fixture's batch, alone
    assert member.steps[0] == res.steps[1] and member.phi_J[0] == res.phi_J[1]
    busy = refill.engine["batch_steps"]
    first = min(refill.steps[:2])
    assert busy == max(first + refill.steps[2], max(refill.steps[:2]))  # the lane freed first ran job 2
    assert refill.engine["lanes"] == 2
    with pytest.raises(ValueError, match="lanes"):
        eng.run(2, seed=SEED, lanes=3)
