"""State files (save, load, every bad input refused with a clear message) and `jamjax moduli`.

Exit status of `jamjax moduli`: 0 stable (moduli printed), 2 bad input (file missing or malformed),
1 runtime failure (a packing that is not stable: the report is still printed, without moduli).
"""

import json
import re

import numpy as np
import pytest
from typer.testing import CliRunner

from jamjax.cli import app
from jamjax.engine import System
from jamjax.mechanics import (
    STATE_VERSION,
    Packing,
    StateFileError,
    certify,
    elastic_tensor,
    load_state,
    packing_from_state,
    save_packing,
    save_state,
)

runner = CliRunner()


def crystal_arrays(cells: int = 3, overlap: float = 1e-3) -> dict:
    """positions, radii and box of an fcc lattice of diameter-1 spheres overlapping by ``overlap``."""
    a = np.sqrt(2.0) * (1.0 - overlap)
    basis = np.array([[0, 0, 0], [0, 0.5, 0.5], [0.5, 0, 0.5], [0.5, 0.5, 0]])
    g = np.stack(np.meshgrid(*[np.arange(cells)] * 3, indexing="ij"), -1).reshape(-1, 1, 3)
    pos = ((g + basis[None]) * a).reshape(-1, 3)
    return dict(positions=pos, radii=np.full(len(pos), 0.5), box=np.full(3, cells * a))


def invoke(args):
    """Run the CLI; an exception escaping the command (a traceback for the user) fails the test."""
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    return r


def flat(text: str) -> str:
    return " ".join(re.sub("[│╭╮╰╯─]", " ", text).split())


@pytest.fixture(scope="module")
def bare(tmp_path_factory):
    path = tmp_path_factory.mktemp("state") / "crystal.npz"
    np.savez(path, **crystal_arrays())
    return path


def test_a_bare_file_is_a_frictionless_sphere_packing_with_the_default_material(bare):
    p = load_state(bare)
    assert not p.grains and not p.friction and p.mu == 0.0 and p.nu == System().nu
    np.testing.assert_allclose(p.body_mass, 1.0)  # (2 r)^3: a diameter-1 sphere has mass 1
    prm, default = p.contact_params(), System(mu=0.0).contact_params()
    assert float(prm.kn) == pytest.approx(float(default.kn)) and float(prm.kt) == pytest.approx(float(default.kt))
    assert p.phi == pytest.approx(np.pi / (3 * np.sqrt(2)) / (1 - 1e-3) ** 3)


def test_sphere_state_round_trip(jammed64, tmp_path):
    eng, _, st = jammed64
    path = save_state(tmp_path / "jam.npz", eng, st, 1)
    p, q = packing_from_state(eng, st, 1), load_state(path)
    with np.load(path) as z:
        assert int(z["version"]) == STATE_VERSION
        assert z["positions"].shape == (64, 3) and z["radii"].shape == (64,) and z["box"].shape == (3,)
    assert q.mu == pytest.approx(0.2) and q.friction and len(q.springs) > 0
    for k in ("positions", "radii", "box", "spring_pairs", "springs", "mass"):
        np.testing.assert_array_equal(getattr(q, k), getattr(p, k), err_msg=k)
    np.testing.assert_allclose(q.positions, np.asarray(st.dof.s[1]) * np.asarray(st.box[1]), atol=1e-12)
    m1, m2 = elastic_tensor(p), elastic_tensor(q)
    np.testing.assert_array_equal(m1.C, m2.C)
    # the springs are keyed by particle pair, not by slot: listing them the other way round changes nothing
    flipped = q.replace(spring_pairs=q.spring_pairs[:, ::-1], springs=-q.springs)
    np.testing.assert_allclose(elastic_tensor(flipped).C, m1.C, rtol=1e-12, atol=1e-15)


def _bad(**changes) -> dict:
    d = crystal_arrays()
    for k, v in changes.items():
        if v is None:
            d.pop(k)
        else:
            d[k] = v
    return d


N = len(crystal_arrays()["radii"])
BAD = {
    "missing radii": (_bad(radii=None), "lacks the key"),
    "missing box": (_bad(box=None), "lacks the key"),
    "NaN position": (_bad(positions=np.where(np.arange(3 * N).reshape(N, 3) == 7, np.nan, 1.0)), "NaN"),
    "outside the box": (_bad(positions=crystal_arrays()["positions"] + [0.0, 0.0, 5.0]), "outside the box"),
    "negative positions": (_bad(positions=crystal_arrays()["positions"] - 1.0), "outside the box"),
    "radii shape": (_bad(radii=np.full(N - 1, 0.5)), "radii must have shape"),
    "positions shape": (_bad(positions=np.zeros((N, 2))), "positions must have shape"),
    "box shape": (_bad(box=np.ones(2)), "box must have shape"),
    "negative box": (_bad(box=-np.ones(3)), "positive"),
    "zero radius": (_bad(radii=np.zeros(N)), "radii must be positive"),
    "springs alone": (_bad(spring_pairs=np.array([[0, 1]])), "go together"),
    "spring index": (_bad(mu=0.3, spring_pairs=np.array([[0, N]]), springs=np.zeros((1, 3))), "must index"),
    "spring shape": (_bad(mu=0.3, spring_pairs=np.array([[0, 1]]), springs=np.zeros((2, 3))), "springs must have"),
    "self spring": (_bad(mu=0.3, spring_pairs=np.array([[2, 2]]), springs=np.zeros((1, 3))), "two different"),
    "negative mu": (_bad(mu=-0.1), "mu must be"),
    "nu": (_bad(nu=0.7), "Poisson"),
    "version": (_bad(version=np.int64(STATE_VERSION + 1)), "version"),
    "unknown key": (_bad(velocities=np.zeros((N, 3))), "unknown key"),
    "half a grain": (_bad(body=np.zeros(N, int)), "a grain state needs"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_state_files_are_refused_clearly(case, tmp_path):
    arrays, message = BAD[case]
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(StateFileError, match=message):
        load_state(path)
    r = invoke(["moduli", path])
    assert r.exit_code == 2 and message.split()[0] in flat(r.stderr), r.output


def test_unreadable_and_missing_files(tmp_path):
    text = tmp_path / "notes.npz"
    text.write_text("not an archive")
    with pytest.raises(StateFileError, match="not a readable"):
        load_state(text)
    with pytest.raises(StateFileError, match="not found"):
        load_state(tmp_path / "missing.npz")
    r = invoke(["moduli", tmp_path / "missing.npz"])
    assert r.exit_code == 2 and "not found" in flat(r.stderr)


def test_a_packing_that_is_built_in_code_is_checked_too():
    d = crystal_arrays()
    with pytest.raises(StateFileError, match="outside the box"):
        Packing(positions=d["positions"] * 2, radii=d["radii"], box=d["box"]).checked()


# ----------------------------------------------------------------------------------------------
# jamjax moduli
# ----------------------------------------------------------------------------------------------
def test_cli_moduli_of_a_bare_file(bare):
    r = invoke(["moduli", bare, "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    m = elastic_tensor(load_state(bare))
    assert rep["stable"] is True and rep["zero_modes"] == 0 and rep["rattlers"] == [] and rep["z"] == 12.0
    assert rep["bulk_modulus"] == pytest.approx(m.bulk_modulus, rel=1e-12)
    assert rep["shear_modulus"] == pytest.approx(m.shear_modulus, rel=1e-12)
    assert rep["pressure"] == pytest.approx(m.pressure, rel=1e-12) and rep["pressure"] > 0
    assert "stress in E" in rep["units"]
    text = invoke(["moduli", bare])
    assert text.exit_code == 0
    for key in ("pressure", "bulk_modulus", "shear_modulus", "stable", "zero_modes", "rattlers", "z ", "stress in E"):
        assert key in text.stdout, key


def test_cli_moduli_of_a_saved_jam(jammed64, tmp_path):
    eng, _, st = jammed64
    path = save_state(tmp_path / "jam.npz", eng, st, 0)
    out = tmp_path / "report.json"
    r = invoke(["moduli", path, "--json", "--out", out])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert json.loads(out.read_text()) == rep
    c = certify(eng, st, 0)
    assert rep["stable"] and rep["friction"] and rep["sliding"] == "free" and rep["z"] == pytest.approx(c["z"])
    assert rep["rattlers"] == c["rattlers"] and 0 < rep["shear_modulus"] < rep["bulk_modulus"]
    assert rep["pressure"] == pytest.approx(float(np.mean(np.asarray(st.pressure[0]))), rel=1e-6)
    stuck = json.loads(invoke(["moduli", path, "--json", "--sliding", "stuck"]).stdout)
    assert stuck["shear_modulus"] > rep["shear_modulus"]


def test_cli_moduli_of_an_unstable_packing_exits_1_with_the_report(jammed64, tmp_path):
    """The frictional jam's positions read without friction: z < 6, so the packing is floppy."""
    eng, _, st = jammed64
    p = packing_from_state(eng, st, 0)
    path = save_packing(tmp_path / "floppy.npz", Packing(positions=p.positions, radii=p.radii, box=p.box))
    r = invoke(["moduli", path, "--json"])
    assert r.exit_code == 1
    rep = json.loads(r.stdout)
    assert rep["stable"] is False and rep["zero_modes"] > 0 and rep["bulk_modulus"] is None
    assert "not mechanically stable" in flat(r.stderr)


def test_cli_moduli_help_names_the_units():
    r = invoke(["moduli", "--help"])
    assert r.exit_code == 0 and "stress (pressure and moduli) in E" in flat(r.stdout)
