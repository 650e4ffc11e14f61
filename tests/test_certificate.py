"""The stability certificate that every jam result carries, and `jamjax jam --save-state` read back by
`jamjax moduli`."""

import json
import re

import numpy as np
import pytest
from scenes import FAST, SEED
from typer.testing import CliRunner

from jamjax.cli import app
from jamjax.mechanics import CERTIFICATE_KEYS, certify, lane_certificate, load_state, packing_from_state

runner = CliRunner()


def test_every_jammed_realization_carries_its_certificate(jammed64):
    """The session's two frictional jams: certified stable, and the certificate is that of certify()."""
    eng, res, st = jammed64
    assert res.certificate is not None and len(res.certificate) == 2
    for b, c in enumerate(res.certificate):
        assert set(c) == set(CERTIFICATE_KEYS)
        assert c["stable"] is True and c["reason"] is None and c["zero_modes"] == 0
        assert c["lowest_eigenvalue"] > 0 and c["lowest_singular_value"] > 0
        assert c["z_iso"] == 4.0 and c["z"] > c["z_iso"]  # frictional spheres: d + 1
        ref = certify(eng, st, b)
        assert c["rattlers"] == ref["rattlers"] and c["z"] == pytest.approx(ref["z"], rel=1e-12)
        assert c["lowest_eigenvalue"] == pytest.approx(ref["lowest_eigenvalue"], rel=1e-6)
    assert res.stable == [True, True] and res.certified_fraction == 1.0
    d = res.to_dict()
    assert d["stable"] == [True, True] and d["certified_fraction"] == 1.0
    assert d["z"] == [c["z"] for c in res.certificate] and d["z_iso"] == [4.0, 4.0]
    assert d["rattlers"] == [c["rattlers"] for c in res.certificate]
    json.dumps(d)  # JSON-ready
    text = res.summary()
    assert "certified stable: 2 of 2" in text and text.count("stable: ") >= 2


def test_a_dilute_state_is_reported_not_stable(jammed64):
    """An insertion that has not moved: the kinetic-energy stop has not accepted it, nor does the
    certificate (no rigid backbone)."""
    eng, _, _ = jammed64
    st0 = eng.init(1, seed=SEED)
    (res,) = eng.results(st0)
    c = res.certificate[0]
    assert res.converged == [False] and c["stable"] is False and "no rigid backbone" in c["reason"]
    assert c["n_rattlers"] == 64 and res.certified_fraction == 0.0
    assert "NOT STABLE" in res.summary()


def test_the_certificate_can_be_skipped(jammed64):
    from jamjax.engine import Engine

    eng, _, st = jammed64
    off = Engine(eng.system, eng.protocol, certify=False)
    assert off.lane_certificate(st, 0) is None
    with pytest.raises(TypeError, match="certify"):
        Engine(eng.system, eng.protocol, certify="no")


def test_the_certificate_sets_x64_only_while_it_runs(jammed64):
    """The x64 flag is process-wide (a float32 engine runs without it): the certificate, computed in
    float64, turns it on for its own computation only."""
    import jax

    eng, _, st = jammed64
    with jax.enable_x64(False):
        c = lane_certificate(eng, st, 0)
        assert not jax.config.jax_enable_x64
    assert c["stable"] is True


def test_a_body_model_without_mechanics_gets_no_certificate_and_says_why(jammed64):
    eng, _, st = jammed64

    class Other:
        model = object()
        system = eng.system

    c = lane_certificate(Other(), st, 0)
    assert c["stable"] is None and "no mechanics for body model" in c["reason"]


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """`jamjax jam --save-state` of two 64-sphere realizations at mu = 0.2 (the tests' fast protocol)."""
    out = tmp_path_factory.mktemp("saved")
    args = ["jam", "--n", "64", "--mu", "0.2", "-r", "2", "--seed", str(SEED), "--phi-init", str(FAST.phi_init),
            "--rate", str(FAST.rate), "--ke-stop", str(FAST.ke_per_mass), "--gain", str(FAST.gain),
            "--max-steps", str(FAST.max_steps), "--no-progress", "--json",
            "--save-state", str(out / "jam.npz")]  # fmt: skip
    r = runner.invoke(app, args)
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    return r, out


def test_cli_save_state_writes_one_file_per_realization_that_moduli_reads(saved):
    r, out = saved
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    names = [out / "jam_mu0.2_r0.npz", out / "jam_mu0.2_r1.npz"]
    assert d["states"] == [str(p) for p in names] and all(p.is_file() for p in names)
    assert d["stable"] == [True, True] and d["certified_fraction"] == 1.0
    for k, path in enumerate(names):
        p = load_state(path)
        assert p.mu == 0.2 and p.n_spheres == 64 and p.spring_pairs is not None and len(p.spring_pairs) > 0
        assert p.phi == pytest.approx(d["phi_J"][k], rel=1e-12)
        m = runner.invoke(app, ["moduli", str(path), "--json"])
        assert m.exit_code == 0, m.output
        rep = json.loads(m.stdout)
        c = d["certificate"][k]
        assert rep["stable"] is True and rep["rattlers"] == c["rattlers"] and rep["z"] == pytest.approx(c["z"])
        assert rep["pressure"] == pytest.approx(float(np.mean(d["pressure_over_E"][k])), rel=1e-6)
        assert 0 < rep["shear_modulus"] < rep["bulk_modulus"]


def test_a_saved_state_is_the_jammed_packing(jammed64, saved):
    """Same system, protocol and seed as the session's jam: the file holds the same packing."""
    eng, _, st = jammed64
    _, out = saved
    ref = packing_from_state(eng, st, 0)
    p = load_state(out / "jam_mu0.2_r0.npz")
    assert np.allclose(p.positions, ref.positions, atol=1e-9) and np.allclose(p.box, ref.box, rtol=1e-12)
    assert np.array_equal(np.sort(p.spring_pairs, axis=0), np.sort(ref.spring_pairs, axis=0))


def test_cli_save_state_needs_an_npz_name(tmp_path):
    r = runner.invoke(app, ["jam", "--n", "64", "--no-progress", "--save-state", str(tmp_path / "jam.txt")])
    flat = " ".join(re.sub("[│╭╮╰╯─]", " ", r.output).split())
    assert r.exit_code == 2 and "must name a .npz file" in flat
    assert not list(tmp_path.iterdir())
