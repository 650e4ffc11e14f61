"""The sand-to-mu workflow (``jamjax.workflows.sand_to_mu``, ``jamjax calibrate-grains``).

The search on mu is checked on stand-in simulators (exact numbers, no engine). The whole path runs once
per module on the smallest real setup: a 48^3 synthetic stack (``jamjax ct synth``), its PSD-matched
library at d_sp 0.25 carved from a pre-seeded lattice packing (no packing jam), the quick protocol with
6 grains and 2 realizations. A sweep of that setup gives the reachable target (the midpoint of
phi_J(0) and phi_J(mu_max)), so the loop must converge to it; phi_J 0.9 must come back unreachable
with the simulated range; the CLI then resumes over the recorded jams (no new jam) and refuses a folder
made with other arguments.
"""

from __future__ import annotations

import json
import math
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from jamjax.cli import app
from jamjax.workflows import sand_to_mu as s2m

SHARED_TABLE1 = Path(__file__).resolve().parents[2] / "shared" / "data" / "lab_astm_d7481_table1.csv"
#: Table 1 of the paper (five as-poured silica sand trials), the layout of lab_astm_d7481_table1.csv
TABLE1_CSV = (
    "trial,mass_g,density_g_cm3,density_uncertainty_g_cm3\n1,29.2085,1.532,0.032\n2,30.2597,1.577,0.053\n"
    "3,29.4492,1.586,0.033\n4,25.9499,1.588,0.030\n5,27.8265,1.551,0.019\n"
)
D_SP = 0.25
PACKING_N = 256  # an fcc lattice of 4^3 cells: seeded into the cache, so no packing is jammed here
SEG = {"min_separation_um": 78.0, "ref_d50_um": 230.0, "ref_sigma_ln": 0.15}  # suits the synthetic grains
TOL = 0.02
runner = CliRunner()


def _cli_args(stack, out, *extra):
    return [
        "calibrate-grains", stack, "--d-sp", D_SP, "--quick", "--packing-n", PACKING_N,
        "--min-separation-um", SEG["min_separation_um"], "--ref-d50-um", SEG["ref_d50_um"],
        "--ref-sigma-ln", SEG["ref_sigma_ln"], "--out", out, "--no-progress", *extra,
    ]  # fmt: skip


def invoke(args):
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    return r


# ------------------------------------------------------------------------------------------------
# The search on stand-in simulators
# ------------------------------------------------------------------------------------------------
def _stand_in(phi0=0.60, slope=-0.2, noise=(0.004, -0.004, 0.002), calls=None):
    """A jam function: phi_J = phi0 + slope mu per realization, each with a fixed offset (paired)."""

    def jam(mu):
        if calls is not None:
            calls.append(mu)
        phis = [phi0 + slope * mu + e for e in noise]
        good = np.array(phis)
        sd = float(good.std(ddof=1))
        n = len(phis)
        return {"mu": mu, "phi_J": phis, "converged": [True] * n, "n_converged": n, "n_total": n,
                "phi": float(good.mean()), "phi_std": sd, "phi_se": sd / math.sqrt(n)}  # fmt: skip

    return jam


def test_search_converges_and_propagates_the_uncertainty():
    calls = []
    out = s2m.search_mu(_stand_in(calls=calls), 0.55, 0.002, 0.05, target_std=0.01, max_jams=8)
    assert out["status"] == "converged", out["message"]
    assert abs(out["phi"] - 0.55) <= 0.002 and out["mu"] in calls
    # the paired slope is exact for a linear simulator; mu_std = sqrt(std^2 + se^2) / |slope|
    assert out["slope"]["dphi_dmu"] == pytest.approx(-0.2)
    se = out["phi_se"]
    assert out["mu_std"] == pytest.approx(math.sqrt(0.01**2 + se**2) / 0.2)
    assert out["mu_linear"] == pytest.approx((0.60 + 0.002 / 3 - 0.55) / 0.2)
    assert len(calls) == len(set(calls)) <= 5  # no mu jammed twice; a straight line needs few jams
    assert [j["mu"] for j in out["jams"]] == calls


def test_search_converged_at_the_start_jams_a_neighbour_for_the_slope():
    calls = []
    out = s2m.search_mu(_stand_in(calls=calls), 0.58, 0.005, 0.1, max_jams=1)
    assert out["status"] == "converged" and out["mu"] == 0.1
    assert calls == pytest.approx([0.1, 0.1 + s2m.SLOPE_STEP])  # toward more friction (phi above target)
    assert out["jams"][1]["step"] == "slope" and out["slope"]["dphi_dmu"] == pytest.approx(-0.2)


@pytest.mark.parametrize(("target", "side"), [(0.9, "low"), (0.2, "high")])
def test_search_unreachable_reports_both_ends_never_a_clamped_mu(target, side):
    calls = []
    out = s2m.search_mu(_stand_in(calls=calls), target, 0.01, 0.3, mu_max=1.0, max_jams=8)
    assert out["status"] == "unreachable" and out["side"] == side
    assert out["mu"] is None and out["mu_std"] is None
    assert {0.0, 1.0} <= set(calls)
    rng = out["phi_range"]
    assert rng["phi_at_mu0"] == pytest.approx(0.60 + 0.002 / 3)
    assert rng["phi_at_mu_max"] == pytest.approx(0.40 + 0.002 / 3)
    assert "d_sp" in out["message"] if side == "low" else "mu_max" in out["message"]


def test_search_stops_at_the_jam_budget_and_on_a_jam_where_nothing_jammed():
    out = s2m.search_mu(_stand_in(), 0.45, 0.001, 0.0, max_jams=2)
    assert out["status"] == "not_converged" and len(out["jams"]) == 2 and out["mu"] is None
    # a larger budget over the same records replays them and goes on (the search is deterministic)
    rec = {}
    jam = _stand_in()

    def recorded(mu):
        rec.setdefault(mu, jam(mu))
        return rec[mu]

    first = s2m.search_mu(recorded, 0.45, 0.001, 0.0, max_jams=2)
    again = s2m.search_mu(recorded, 0.45, 0.001, 0.0, max_jams=8)
    assert [j["mu"] for j in again["jams"][:2]] == [j["mu"] for j in first["jams"]]
    assert again["status"] == "converged"

    def dud(mu):
        return {"mu": mu, "phi_J": [0.3], "converged": [False], "n_converged": 0, "n_total": 1, "phi": None}

    out = s2m.search_mu(dud, 0.5, 0.01, 0.2)
    assert out["status"] == "not_jammed" and "mu = 0.2" in out["message"]


@pytest.fixture(scope="module")
def table1(tmp_path_factory):
    p = tmp_path_factory.mktemp("lab") / "table1.csv"
    p.write_text(TABLE1_CSV)
    if SHARED_TABLE1.is_file():  # the shipped transcription says the same
        assert SHARED_TABLE1.read_text().split() == TABLE1_CSV.split()
    return p


def test_target_from_the_lab_trials_of_table1(table1):
    t = s2m.Target.from_lab_trials(table1)
    assert t.phi == pytest.approx(1.5668 / 2.65) and round(t.phi, 3) == 0.591  # Section 2's phi_J
    assert t.std == pytest.approx(0.0334 / 2.65)  # the mean of the trials' uncertainties (Table 1)
    for bad in (0.0, 1.2, float("nan")):
        with pytest.raises(ValueError, match="target"):
            s2m.Target(bad)


# ------------------------------------------------------------------------------------------------
# The whole path on a tiny stack
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from jamjax._cache import cache_dir
    from jamjax.grains import lattice_packing, packing_cache_path

    root = tmp_path_factory.mktemp("sand")
    native = cache_dir("native")  # the compiled pair kernel: shared, so the engine does not rebuild it
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("JAMJAX_CACHE", str(root / "cache"))
        if native.is_dir():
            cache_dir().mkdir(parents=True)
            cache_dir("native").symlink_to(native, target_is_directory=True)
        pk = lattice_packing(4, "fcc", jitter=0.05, seed=0)
        pk.save(packing_cache_path(PACKING_N, seed=0, protocol=s2m._packing_protocol(quick=True)))
        stack = root / "stack.tif"
        r = invoke(["ct", "synth", stack, "--shape", 48, 48, 48, "--json"])
        assert r.exit_code == 0, r.output
        settings = s2m.SandSettings.make(D_SP, quick=True, packing_n=PACKING_N, **SEG)
        run = s2m.SandToMu(stack, settings, root / "run", log=None).prepare()
        sweep = run.sweep([0.0, settings.mu_max])
        try:
            yield {"root": root, "stack": stack, "run": run, "sweep": sweep, "settings": settings}
        finally:
            run.close()


def test_library_and_morphology_are_built_and_cached(setup):
    run = setup["run"]
    folder = run.folder
    lib = run.library_report
    assert lib["d_sp"] == D_SP and lib["n_grains"] == len(run.library) >= 2
    assert lib["packing"]["n"] == PACKING_N
    assert lib["psd_match"]["n_selected"] <= lib["psd_match"]["n_envelopes"]
    for f in ("manifest.json", "bpm_library.npz", "bpm_library.json", "morphology.json", "library/psd.png"):
        assert (folder / f).is_file(), f
    S, RD, RH = run.descriptors
    assert 0 < S <= 1 and 0 < RD <= 1.05 and RH > 0  # carved grains are rough
    again = s2m.SandToMu(setup["stack"], setup["settings"], folder, log=None).prepare()
    assert again.descriptors == (S, RD, RH) and len(again.records) == len(run.records)


def test_sweep_pairs_the_realizations(setup):
    lo, hi = setup["sweep"]
    assert lo["realizations_index"] == hi["realizations_index"] and lo["n_total"] == setup["settings"].realizations
    assert all(lo["converged"]) and all(hi["converged"])
    assert lo["phi"] > hi["phi"] + 2 * TOL  # friction loosens: the midpoint is a reachable target
    # one compile for every mu (a neighbour-list reallocation, new shapes, would add one)
    assert setup["run"]._jam_fn.engine.compilations == 1 + sum(r["reallocations"] for r in setup["sweep"])


def test_converges_to_a_target_it_can_reach(setup):
    run = setup["run"]
    lo, hi = setup["sweep"]
    target = s2m.Target(0.5 * (lo["phi"] + hi["phi"]))
    rep = run.calibrate(target, tol=TOL, max_jams=10)
    assert rep["status"] == "converged", rep["message"]
    assert abs(rep["phi"] - target.phi) <= TOL and 0 < rep["mu"] < setup["settings"].mu_max
    assert rep["mu"] in [j["mu"] for j in rep["jams"]]  # a simulated mu, not an extrapolated one
    assert rep["mu_std"] is None or rep["mu_std"] > 0
    assert rep["eqn13"]["refit"]["target_phi"] == rep["eqn13"]["paper"]["target_phi"] == target.phi
    assert rep["eqn13"]["refit"]["coefficients"]["name"] == "refit"
    assert rep["eqn13"]["paper"]["coefficients"]["name"] == "paper"
    recorded = s2m.read_jams(run.folder)
    assert {j["mu"] for j in rep["jams"]} <= set(recorded)
    assert json.loads((run.folder / "report.json").read_text())["mu"] == rep["mu"]
    head = Path(rep["figure"]).read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and struct.unpack(">II", head[16:24])[0] > 400
    assert run._jam_fn.engine.compilations == 1 + sum(r["reallocations"] for r in recorded.values())
    setup["converged"] = (target, rep)


def test_an_interrupted_search_resumes_from_its_recorded_jams(setup, monkeypatch):
    run = setup["run"]
    lo, hi = setup["sweep"]
    before = s2m.read_jams(run.folder)
    # a reachable target as far as possible from every recorded phi_J: the search must jam again
    grid = np.linspace(hi["phi"] + TOL, lo["phi"] - TOL, 41)
    target = s2m.Target(float(max(grid, key=lambda p: min(abs(p - r["phi"]) for r in before.values()))))
    real = run.jam

    def killed_after_one(mu):  # the process dies right after its first new jam is recorded
        known = s2m._mu_key(mu) in run.records
        rec = real(mu)
        if not known:
            raise KeyboardInterrupt
        return rec

    monkeypatch.setattr(run, "jam", killed_after_one)
    with pytest.raises(KeyboardInterrupt):
        run.calibrate(target, tol=TOL, max_jams=10)
    monkeypatch.undo()
    mid = s2m.read_jams(run.folder)
    (done,) = set(mid) - set(before)  # exactly the finished jam was kept, whole
    lines = []
    monkeypatch.setattr(run, "_say", lines.append)
    rep = run.calibrate(target, tol=TOL, max_jams=10)
    assert rep["status"] == "converged", rep["message"]
    assert done in [j["mu"] for j in rep["jams"]]  # replayed, not jammed again
    assert rep["new_jams"] == len(s2m.read_jams(run.folder)) - len(mid)
    # progress: each new jam announced with the time so far and, from the recorded jams' times, the rest
    eta = [ln for ln in lines if ln.startswith("jam at mu")]
    assert len(eta) == rep["new_jams"] and all("elapsed" in ln and "per jam" in ln for ln in eta), lines


def test_unreachable_target_reports_the_simulated_range(setup):
    run = setup["run"]
    lo, hi = setup["sweep"]
    rep = run.calibrate(s2m.Target(0.9, 0.01))
    assert rep["status"] == "unreachable" and rep["side"] == "low" and rep["mu"] is None
    assert rep["phi_range"]["phi_at_mu0"] == lo["phi"] and rep["phi_range"]["phi_at_mu_max"] == hi["phi"]
    assert rep["new_jams"] == 0  # both ends were recorded by the sweep
    assert "finer d_sp" in rep["message"]


def test_cli_resumes_and_refuses_other_arguments(setup, table1):
    folder, stack = setup["run"].folder, setup["stack"]
    n_before = len(s2m.read_jams(folder))
    r = invoke(_cli_args(stack, folder, "--target-phi", 0.9, "--target-std", 0.01, "--json"))
    assert r.exit_code == 4, r.output
    rep = json.loads(r.stdout)  # stdout is the JSON alone
    assert rep["status"] == "unreachable" and rep["new_jams"] == 0
    if "converged" in setup:  # the same target again: the search replays the recorded jams
        target, first = setup["converged"]
        r = invoke(_cli_args(stack, folder, "--target-phi", repr(target.phi), "--tol", TOL, "--max-jams", 10))
        assert r.exit_code == 0, r.output
        assert f"mu = {first['mu']:g} +- " in r.stdout and "0 new jams" in r.stdout
    assert len(s2m.read_jams(folder)) == n_before
    r = invoke(_cli_args(stack, folder, "--target-phi", 0.5, "--grains", 7))
    assert r.exit_code == 2 and "other arguments" in r.output and "n_grains" in r.output
    r = invoke(_cli_args(stack, folder, "--target-phi", 0.5, "--lab-trials", table1))
    assert r.exit_code == 2 and "exactly one of" in r.output


def test_a_folder_of_another_stack_is_refused_and_bad_records_are_named(setup, tmp_path):
    other = tmp_path / "other.tif"
    data = bytearray(setup["stack"].read_bytes())
    data[-1] ^= 0xFF
    other.write_bytes(bytes(data))
    with pytest.raises(s2m.FolderMismatch, match="stack"):
        s2m.SandToMu(other, setup["settings"], setup["run"].folder, log=None)
    bad = tmp_path / "bad"
    shutil.copytree(setup["run"].folder, bad)
    (bad / "jams.jsonl").write_text('{"mu": 0.1}\n')
    with pytest.raises(ValueError, match="jams.jsonl:1"):
        s2m.read_jams(bad)


def test_jams_as_executor_tasks_match_the_worker_jams(setup, tmp_path):
    """With an executor (here the local one: the Dask path is tests/test_executors.py's) each realization
    is one task. The jams are the same insertions at the same mu, but one lane per task instead of a
    vmapped pair rounds differently and a jam amplifies it: each realization lands nearer its own
    recorded phi_J at mu = 0 than at mu_max, not on it."""
    from jamjax.workflows.executors import LocalExecutor

    lo, hi = setup["sweep"]
    folder = tmp_path / "run"
    shutil.copytree(setup["run"].folder, folder)
    (folder / "jams.jsonl").unlink()
    with s2m.SandToMu(setup["stack"], setup["settings"], folder, executor=LocalExecutor(), log=None) as run:
        rec = run.jam(0.0)
        assert run._jam_fn.engine is not None and run.new_jams == 1
    assert rec["realizations_index"] == lo["realizations_index"] and rec["n_converged"] == lo["n_converged"]
    assert rec["workers"] == 1 and rec["mu"] == 0.0
    assert all(abs(p - a) < abs(p - b) for p, a, b in zip(rec["phi_J"], lo["phi_J"], hi["phi_J"]))
    assert s2m.read_jams(folder)[0.0]["phi_J"] == rec["phi_J"]
    with pytest.raises(TypeError, match="Executor"):
        s2m.SandToMu(setup["stack"], setup["settings"], folder, executor="dask", log=None)


@pytest.mark.parametrize(
    ("extra", "says"),
    [
        (["--scheduler", "tcp://127.0.0.1:8786"], "needs --executor dask"),
        (["--executor", "dask", "--scheduler", "tcp://127.0.0.1:8786", "--workers", "2"], "--workers"),
        (["--executor", "ray"], "ray"),
        (["--executor", "dask", "--scheduler", "not an address"], "scheduler address"),
    ],
)
def test_cli_executor_options_are_checked_before_any_work(tmp_path, extra, says):
    stack = tmp_path / "stack.tif"
    stack.write_bytes(b"not read: the options fail first")
    r = invoke(["calibrate-grains", stack, "--d-sp", 0.2, "--target-phi", 0.59, "--out", tmp_path / "o", *extra])
    flat = " ".join(r.output.replace("│", " ").split())  # the error panel wraps its lines
    assert r.exit_code == 2 and says in flat, r.output
    assert not (tmp_path / "o").exists()
