"""Tests of the study runner (jamjax.workflows.study), its CLI and the notebooks' structure.

No real simulation runs here: case functions are fakes with values known in closed form.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from jamjax.calibration.dataset import N_PAPER_ROWS, load_dataset
from jamjax.engine import Protocol
from jamjax.workflows import study
from jamjax.workflows.study import Case, CaseOutcome, StudySettings, StudySpec

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted(p.stem for p in (ROOT / "notebooks").glob("*.ipynb"))
MORPH = {"sphericity": 0.9, "roundness": 0.8, "roughness": 0.03}


def fake_phis(case: Case) -> list[float]:
    """phi_J per realization: 0.62 - 0.2 mu - 0.1 d_sp, +-0.005 alternating (mean exact, std known)."""
    base = 0.62 - 0.2 * case.mu - 0.1 * case.d_sp
    return [base + (0.005 if b % 2 == 0 else -0.005) for b in range(case.realizations)]


class Recorder:
    """A fake case function that records its calls and can fail on the n-th one."""

    def __init__(self, fail_on: int | None = None):
        self.calls: list[str] = []
        self.fail_on = fail_on

    def __call__(self, case, protocol, folder):
        self.calls.append(case.key)
        if self.fail_on is not None and len(self.calls) == self.fail_on:
            raise RuntimeError("simulated crash")
        phis = fake_phis(case)
        return CaseOutcome(phis, [True] * len(phis), dict(MORPH), {"fake": True})


def small_spec(n_dsp=3, mus=(0.0, 0.2, 0.4), R=2, protocol=None) -> StudySpec:
    dsps = [0.2, 0.1, 0.083, 0.125, 0.143, 0.167][:n_dsp]
    cases = [Case("regular_rough", d, m, R) for d in dsps for m in mus]
    return StudySpec("test", cases, protocol or StudySettings(n_grains=4, jam=Protocol(rate=1e-4)))


# ----------------------------------------------------------------------------------------------
# presets and input checks
# ----------------------------------------------------------------------------------------------
def test_paper_preset_is_table2():
    spec = study.preset("paper")
    # Table 2 by hand: irregular 2 d_sp x 3 mu, rough 6 x 3, smooth 3 x 3 + 3 x 1 (mu = 0 only)
    assert len(spec.cases) == 6 + 18 + 12
    by = {gt: [c for c in spec.cases if c.grain_type == gt] for gt in study.GRAIN_TYPES}
    assert {c.d_sp for c in by["irregular"]} == {0.083, 0.1}
    assert {c.mu for c in by["regular_smooth"] if c.d_sp == 0.143} == {0.0}
    assert {c.mu for c in by["regular_smooth"] if c.d_sp == 0.2} == {0.0, 0.2, 0.4}
    assert {c.realizations for c in by["irregular"]} == {10}
    assert {c.realizations for c in by["regular_rough"] + by["regular_smooth"]} == {5}
    assert spec.settings.n_grains == 50 and spec.settings.jam == Protocol.paper(max_steps=20_000_000)
    sub = study.preset("paper", grain_types=["regular_smooth"], d_sps=[0.1], mus=[0.2])
    assert [c.key for c in sub.cases] == ["regular_smooth/d_sp=0.100/mu=0.200"]


def test_quick_preset():
    spec = study.preset("quick")
    assert [c.key for c in spec.cases] == ["regular_rough/d_sp=0.200/mu=0.000", "regular_rough/d_sp=0.200/mu=0.200"]
    p = spec.settings
    assert (p.n_grains, p.jam.rate, p.jam.ke_per_mass, spec.cases[0].realizations) == (12, 1e-4, 1e-16, 2)
    assert study.preset("quick", n_grains=20, seed=None).settings.n_grains == 20
    assert study.preset("quick", rate=3e-4).settings.jam.rate == 3e-4  # a Protocol field reaches the jam


@pytest.mark.parametrize(
    "make",
    [
        lambda: Case("spheroid", 0.1, 0.0, 2),
        lambda: Case("regular_rough", 1.5, 0.0, 2),
        lambda: Case("regular_rough", 0.1, -0.1, 2),
        lambda: Case("regular_rough", 0.1, float("nan"), 2),
        lambda: Case("regular_rough", 0.1, 0.0, 0),
        lambda: StudySettings(n_grains=1),
        lambda: StudySettings(jam=Protocol(rate=0.0)),
        lambda: StudySettings(jam=Protocol(phi_init=0.7)),
        lambda: study.preset("quick", wobble=1.0),
        lambda: study.preset("nope"),
        lambda: study.preset("paper", d_sps=[0.3]),
        lambda: StudySpec("dup", [Case("regular_rough", 0.1, 0.0, 2)] * 2, StudySettings()),
        lambda: StudySettings(nu=0.5),
        lambda: StudySettings(packing_n=1),
        lambda: StudySettings(packing_p=0.0),
    ],
)
def test_bad_input_raises_valueerror(make):
    with pytest.raises(ValueError):
        make()


def test_irregular_without_envelopes_is_an_error(tmp_path):
    with pytest.raises(ValueError, match="envelopes"):
        study.run_and_plot("paper", tmp_path, grain_types=["irregular"], log=None, progress=False)


# ----------------------------------------------------------------------------------------------
# results and the dataset loader
# ----------------------------------------------------------------------------------------------
def test_results_round_trip_through_dataset_loader(tmp_path):
    spec = small_spec(n_dsp=2, mus=(0.0, 0.4), R=3)
    recs = study.run_study(spec, tmp_path, Recorder(), progress=False)
    assert len(recs) == 4
    df = load_dataset(extra=tmp_path / "results.csv")
    assert len(df) == N_PAPER_ROWS + 4
    ours = df.iloc[N_PAPER_ROWS:].reset_index(drop=True)
    assert set(ours["source"]) == {"jamjax"}
    for case, (_, row) in zip(spec.cases, ours.iterrows()):
        # mean of base+0.005, base-0.005, base+0.005 = base + 0.005/3; std (ddof 1) of that = 0.005*2/sqrt(3)
        base = 0.62 - 0.2 * case.mu - 0.1 * case.d_sp
        assert row["phi_j"] == pytest.approx(base + 0.005 / 3, abs=2e-6)
        assert row["phi_j_std"] == pytest.approx(0.01 / np.sqrt(3), abs=2e-6)
        assert row["n_realizations"] == 3
        assert (row["mu"], row["d_sp"]) == pytest.approx((case.mu, case.d_sp))
        assert (row["sphericity"], row["roundness"], row["roughness"]) == pytest.approx(tuple(MORPH.values()))
    # every record says where its wall time was measured
    for rec in study.read_records(tmp_path).values():
        assert {"cpu_model", "cores", "date", "jax_version"} <= set(rec["machine"])


def test_unjammed_realizations_and_failed_cases(tmp_path):
    spec = small_spec(n_dsp=1, mus=(0.0, 0.2), R=3)

    def fn(case, protocol, folder):
        if case.mu == 0.2:  # nothing jams
            return CaseOutcome([0.3, 0.31, 0.32], [False] * 3, dict(MORPH))
        return CaseOutcome([0.60, 0.50, 0.62], [True, False, True], dict(MORPH))

    recs = study.run_study(spec, tmp_path, fn, progress=False)
    ok, bad = recs[spec.cases[0].key], recs[spec.cases[1].key]
    assert ok["status"] == "ok" and ok["n_jammed"] == 2
    assert ok["phi_j"] == pytest.approx(0.61) and ok["phi_j_std"] == pytest.approx(0.02 / np.sqrt(2))
    assert bad["status"] == "not_jammed" and bad["phi_j"] is None
    rows = pd.read_csv(tmp_path / "results.csv")
    assert len(rows) == 1  # no dataset row for a case that never jammed
    rec = Recorder()
    study.run_study(spec, tmp_path, rec, progress=False)
    assert rec.calls == []  # failed cases are skipped ...
    study.run_study(spec, tmp_path, rec, progress=False, retry_failed=True)
    assert rec.calls == [spec.cases[1].key]  # ... unless asked
    assert len(load_dataset(extra=tmp_path / "results.csv")) == N_PAPER_ROWS + 2


def test_bad_case_outcomes():
    with pytest.raises(ValueError):
        CaseOutcome([0.6, 0.6], [True], dict(MORPH))
    with pytest.raises(ValueError):
        CaseOutcome([0.6], [True], {"sphericity": 0.9, "roundness": 0.8})
    with pytest.raises(ValueError):
        CaseOutcome([0.6], [True], {**MORPH, "roughness": float("nan")})


# ----------------------------------------------------------------------------------------------
# resumability
# ----------------------------------------------------------------------------------------------
def test_resume_after_exception_recomputes_nothing(tmp_path):
    spec = small_spec()
    crash = Recorder(fail_on=4)
    with pytest.raises(RuntimeError, match="simulated crash"):
        study.run_study(spec, tmp_path, crash, progress=False)
    done = study.read_records(tmp_path)
    assert list(done) == crash.calls[:3]  # the three finished cases are saved, the fourth is lost
    assert len(load_dataset(extra=tmp_path / "results.csv")) == N_PAPER_ROWS + 3
    again = Recorder()
    recs = study.run_study(spec, tmp_path, again, progress=False)
    assert again.calls == [c.key for c in spec.cases[3:]]
    assert set(recs) == {c.key for c in spec.cases}
    assert len(load_dataset(extra=tmp_path / "results.csv")) == N_PAPER_ROWS + len(spec.cases)
    third = Recorder()
    study.run_study(spec, tmp_path, third, progress=False)
    assert third.calls == []


def test_protocol_change_is_refused(tmp_path):
    study.run_study(small_spec(n_dsp=1, mus=(0.0,)), tmp_path, Recorder(), progress=False)
    other = small_spec(n_dsp=1, mus=(0.0,), protocol=StudySettings(n_grains=4, jam=Protocol(rate=2e-4)))
    with pytest.raises(ValueError, match="other settings"):
        study.run_study(other, tmp_path, Recorder(), progress=False)
    # adding cases under the same protocol is fine and runs only the new ones
    rec = Recorder()
    study.run_study(small_spec(n_dsp=1, mus=(0.0, 0.2)), tmp_path, rec, progress=False)
    assert rec.calls == ["regular_rough/d_sp=0.200/mu=0.200"]


def test_a_manifest_older_than_a_setting_resumes_at_its_default(tmp_path):
    spec = small_spec(n_dsp=1, mus=(0.0,))
    study.run_study(spec, tmp_path, Recorder(), progress=False)
    manifest = json.loads((tmp_path / "study.json").read_text())
    for k in ("nu", "packing_n", "packing_p"):  # written before these settings existed
        del manifest["settings"][k]
    (tmp_path / "study.json").write_text(json.dumps(manifest))
    rec = Recorder()
    study.run_study(small_spec(n_dsp=1, mus=(0.0, 0.2)), tmp_path, rec, progress=False)
    assert rec.calls == ["regular_rough/d_sp=0.200/mu=0.200"]
    other = small_spec(n_dsp=1, mus=(0.0,), protocol=StudySettings(n_grains=4, jam=Protocol(rate=1e-4), nu=0.1))
    with pytest.raises(ValueError, match="other settings"):  # not the default it ran
        study.run_study(other, tmp_path, Recorder(), progress=False)


def test_the_grain_packings_settings_reach_the_packing(tmp_path, monkeypatch):
    import jamjax.grains as grains

    made = []

    def packing(n, seed=0, protocol=None, progress=False):
        made.append((n, seed, protocol.p_target))
        return grains.lattice_packing(6, "fcc", jitter=0.05, seed=seed)

    monkeypatch.setattr(grains, "subparticle_packing", packing)
    case = Case("regular_rough", 0.25, 0.0, 1)
    lib = study.build_case_library(case, StudySettings(packing_n=900, packing_p=1e-4, seed=3), tmp_path / "a")
    assert made == [(900, 3, 1e-4)] and len(lib) == 1
    study.build_case_library(case, StudySettings(packing_p=1e-6), tmp_path / "b")
    assert made[-1] == (grains.default_packing_size(0.25), 0, 1e-6)  # the default size at another pressure
    with pytest.raises(ValueError, match="regular grains"):
        study.build_case_library(Case("irregular", 0.25, 0.0, 1), StudySettings(packing_n=900), tmp_path / "c", "x")


def test_a_lost_library_is_rebuilt_only_as_the_grain_its_record_jammed(tmp_path, monkeypatch):
    import jamjax.grains as grains

    jitter = {"value": 0.05}  # the packing the grain is carved from; changed below to stand for another build

    def packing(n, seed=0, protocol=None, progress=False):
        return grains.lattice_packing(6, "fcc", jitter=jitter["value"], seed=seed)

    monkeypatch.setattr(grains, "subparticle_packing", packing)
    st = StudySettings(n_grains=4, packing_n=900, px_per_grain=120.0)
    case, folder = Case("regular_rough", 0.25, 0.0, 1), tmp_path / "s"
    lib = study.build_case_library(case, st, folder)
    morph = study.case_morphology(case, st, folder, lib)
    record = {"morphology": json.loads(json.dumps(morph)), "details": {"subparticles": [4 * lib[0].n]}}
    files = sorted((folder / "libraries").iterdir())
    with pytest.raises(ValueError, match="nothing to rebuild"):
        study.rebuild_case_library(case, st, folder, record)
    for f in files:
        f.unlink()
    again = study.rebuild_case_library(case, st, folder, record)
    assert again.fingerprint == lib.fingerprint and sorted((folder / "libraries").iterdir()) == files
    for f in files:
        f.unlink()
    jitter["value"] = 0.06  # another packing: another grain, refused and not left behind
    with pytest.raises(ValueError, match="not the grain the study jammed.*roughness"):
        study.rebuild_case_library(case, st, folder, record)
    assert list((folder / "libraries").iterdir()) == []
    jitter["value"] = 0.05
    fewer = {**record, "details": {"subparticles": [4 * lib[0].n - 4]}}
    with pytest.raises(ValueError, match="subparticles per grain"):
        study.rebuild_case_library(case, st, folder, fewer)


def test_settings_read_back_from_a_manifest():
    st = StudySettings(n_grains=7, wall_amplitude=1.5, packing_p=1e-4).with_overrides(rate=3e-5)
    assert StudySettings.from_dict(json.loads(json.dumps(st.to_dict()))) == st
    old = {"settings": {"n_grains": 7}, "cases": [{"grain_type": "regular_smooth"}]}  # before wall_fraction
    assert StudySettings.from_dict(study.recorded_settings(old)).wall_amplitude == study.LEGACY_WALL_AMPLITUDE
    with pytest.raises(ValueError, match="unknown study settings"):
        StudySettings.from_dict({"n_grain": 7})


def test_the_wall_amplitude_reaches_the_smoothing_of_smooth_grains(tmp_path, monkeypatch):
    import jamjax.grains as grains

    seen = []

    def library(n, envelope, d_sp, surface, seed=0, packing=None, progress=False, **kw):
        seen.append((surface, kw))
        pk = grains.lattice_packing(4)
        return grains.GrainLibrary([grains.build_grain(grains.SphereEnvelope(), 0.3, packing=pk)])

    monkeypatch.setattr(grains, "build_library", library)
    st = StudySettings(wall_amplitude=2.0, wall_fraction=0.1)  # the amplitude replaces the fraction
    study.build_case_library(Case("regular_smooth", 0.25, 0.0, 1), st, tmp_path / "a")
    study.build_case_library(Case("regular_rough", 0.25, 0.0, 1), st, tmp_path / "b")
    study.build_case_library(Case("regular_smooth", 0.25, 0.0, 1), StudySettings(), tmp_path / "c")
    study.build_case_library(Case("regular_smooth", 0.125, 0.0, 1), StudySettings(wall_fraction=0.25), tmp_path / "d")
    # the default: a fifth of the grain diameter (4 subparticle diameters at d_sp 1/4); a quarter of 8 at 1/8
    amp = lambda a: ("smooth", {"smooth_kw": {"amplitude": a}})  # noqa: E731
    assert seen == [amp(2.0), ("rough", {}), amp(0.8), amp(2.0)]
    for bad in (dict(wall_amplitude=float("nan")), dict(wall_fraction=-0.1), dict(wall_fraction=0.5),
                dict(wall_fraction=float("inf"))):  # fmt: skip
        with pytest.raises(ValueError, match="wall_"):
            StudySettings(**bad)


def test_a_manifest_from_before_the_wall_fraction_ran_the_half_subparticle_wall():
    """Studies written before ``wall_fraction`` existed smoothed by half a subparticle diameter at every d_sp;
    their manifests say ``wall_amplitude: null``, which now would mean the fraction."""
    smooth = [dict(grain_type="regular_smooth", d_sp=0.2, mu=0.0, realizations=1)]
    rough = [dict(grain_type="regular_rough", d_sp=0.2, mu=0.0, realizations=1)]
    old = dict(settings=dict(n_grains=4, wall_amplitude=None), cases=smooth)
    assert study.recorded_settings(old)["wall_amplitude"] == study.LEGACY_WALL_AMPLITUDE
    assert study.recorded_settings(dict(old, cases=rough))["wall_amplitude"] is None  # no wall ran
    given = dict(settings=dict(n_grains=4, wall_amplitude=2.0), cases=smooth)
    assert study.recorded_settings(given)["wall_amplitude"] == 2.0
    new = dict(settings=StudySettings(n_grains=4).to_dict(), cases=smooth)
    got = study.recorded_settings(new)
    assert got["wall_amplitude"] is None and got["wall_fraction"] == StudySettings().wall_fraction


def test_results_csv_regenerated_from_records(tmp_path):
    """A kill between the cases.jsonl and results.csv writes leaves the CSV one case behind."""
    spec = small_spec(n_dsp=1, mus=(0.0, 0.2))
    study.run_study(spec, tmp_path, Recorder(), progress=False)
    csv = tmp_path / "results.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join(lines[:-1]) + "\n")  # as if killed before the CSV write
    (tmp_path / ".results.csv.abc.tmp").write_text("half a fi")  # and a temp left by kill -9
    rec = Recorder()
    study.run_study(spec, tmp_path, rec, progress=False)
    assert rec.calls == [] and len(pd.read_csv(csv)) == 2
    assert not list(tmp_path.glob(".*.tmp"))


def test_corrupt_records_file_is_reported(tmp_path):
    (tmp_path / "cases.jsonl").write_text('{"key": "a", "status": "ok"}\n{"key": \n')
    with pytest.raises(ValueError, match="cases.jsonl:2"):
        study.read_records(tmp_path)


_CHILD = """
import sys, time
from jamjax.workflows import study
from jamjax.engine import Protocol
from jamjax.workflows.study import Case, CaseOutcome, StudySettings, StudySpec

calls = open(sys.argv[2], "a", buffering=1)

def fn(case, protocol, folder):
    calls.write(case.key + "\\n")
    time.sleep(float(sys.argv[3]))
    return CaseOutcome([0.6 - case.d_sp / 10, 0.61 - case.d_sp / 10], [True, True],
                       {"sphericity": 0.9, "roundness": 0.8, "roughness": 0.03})

cases = [Case("regular_rough", round(0.05 + 0.01 * i, 3), 0.0, 2) for i in range(int(sys.argv[4]))]
study.run_study(StudySpec("kill", cases, StudySettings(n_grains=4)), sys.argv[1], fn, progress=False)
"""


def _spawn(tmp_path, folder, calls, sleep, n):
    script = tmp_path / "child.py"
    script.write_text(textwrap.dedent(_CHILD))
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return subprocess.Popen(
        [sys.executable, str(script), str(folder), str(calls), str(sleep), str(n)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )


def _check_consistent(folder: Path) -> dict:
    recs = study.read_records(folder)  # parses, or raises
    if recs:
        df = load_dataset(extra=folder / "results.csv")  # validates, or raises
        n_csv = len(df) - N_PAPER_ROWS
        assert len(recs) - 1 <= n_csv <= len(recs)
    return recs


def test_kill_9_mid_run_then_resume(tmp_path):
    folder, calls = tmp_path / "study", tmp_path / "calls.txt"
    n = 40
    # 1) a slow child, killed once 3 cases are recorded: nothing finished is recomputed
    p = _spawn(tmp_path, folder, calls, 0.15, n)
    t0 = time.time()
    while len(study.read_records(folder) if (folder / "cases.jsonl").exists() else {}) < 3:
        assert p.poll() is None, p.stderr.read().decode()
        assert time.time() - t0 < 30, "child too slow"
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    before = _check_consistent(folder)
    # 2) fast children (writes dominate) killed at arbitrary moments once they compute: files stay valid
    rng = np.random.default_rng(0)
    for _ in range(3):
        n_calls = len(calls.read_text().split())
        p = _spawn(tmp_path, folder, calls, 0.002, n)
        t0 = time.time()
        while len(calls.read_text().split()) == n_calls:
            assert p.poll() is None, p.stderr.read().decode()
            assert time.time() - t0 < 30, "child too slow"
            time.sleep(0.005)
        time.sleep(float(rng.uniform(0.0, 0.08)))
        p.send_signal(signal.SIGKILL)
        p.wait()
        now = _check_consistent(folder)
        assert set(before) <= set(now)
        before = now
    assert len(before) < n, "the children finished everything: the kills tested nothing"
    # 3) finish in process: exactly the cases not recorded yet are run
    rec = Recorder()
    all_cases = [Case("regular_rough", round(0.05 + 0.01 * i, 3), 0.0, 2) for i in range(n)]
    done = study.read_records(folder)
    study.run_study(StudySpec("kill", all_cases, StudySettings(n_grains=4)), folder, rec, progress=False)
    assert rec.calls == [c.key for c in all_cases if c.key not in done]
    final = _check_consistent(folder)
    assert set(final) == {c.key for c in all_cases}
    # each kill loses at most the case in flight: total recomputations <= number of kills (4)
    started = calls.read_text().split()
    assert len(started) - len(set(started)) <= 4
    for c in all_cases:  # children's values where they finished the case, the recorder's elsewhere
        want = 0.605 - c.d_sp / 10 if c.key in done else float(np.mean(fake_phis(c)))
        assert final[c.key]["phi_j"] == pytest.approx(want, abs=1e-9)


# ----------------------------------------------------------------------------------------------
# plots, XYZ, packing extraction
# ----------------------------------------------------------------------------------------------
def _png(path) -> bool:
    return Path(path).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and Path(path).stat().st_size > 5000


def test_plots_from_results(tmp_path):
    cases = [
        Case(gt, d, m, 2) for gt in ("regular_rough", "regular_smooth") for d in (0.1, 0.2) for m in (0.0, 0.2, 0.4)
    ] + [Case("irregular", 0.1, m, 2) for m in (0.0, 0.2)]
    study.run_study(StudySpec("plots", cases, StudySettings(n_grains=4)), tmp_path, Recorder(), progress=False)
    figs = study.plot_study(tmp_path)
    assert set(figs) == {"fig12", "fig13", "fig14", "fig16"}
    assert all(_png(p) for p in figs.values()), figs


def test_plots_skip_what_the_results_cannot_show(tmp_path):
    spec = small_spec(n_dsp=1, mus=(0.2,))
    study.run_study(spec, tmp_path, Recorder(), progress=False)
    figs = study.plot_study(tmp_path / "results.csv", tmp_path / "f", paper=False)
    assert figs["fig12"].startswith("skipped") and figs["fig16"].startswith("skipped")
    assert _png(figs["fig13"]) and _png(figs["fig14"])
    with pytest.raises(ValueError, match="does not exist"):
        study.plot_study(tmp_path / "missing.csv")


# ----------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------
def test_cli(tmp_path):
    from typer.testing import CliRunner

    from jamjax.cli import app

    r = CliRunner().invoke(app, ["study", "--preset", "nope", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "nope" in r.output and "quick" in r.output
    r = CliRunner().invoke(app, ["study", "--preset", "quick", "--max-cases", "0", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "max-cases" in r.output
    # --plot-only on a folder made with the quick protocol and fake values
    spec = study.preset("quick")
    study.run_study(spec, tmp_path, Recorder(), progress=False)
    r = CliRunner().invoke(app, ["study", "--preset", "quick", "--out", str(tmp_path), "--plot-only", "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    assert rep["done"] == 2 and rep["remaining"] == 0 and len(rep["rows"]) == 2
    assert _png(rep["figures"]["fig13"])


# ----------------------------------------------------------------------------------------------
# notebooks
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_structure(name):
    import nbformat

    path = ROOT / "notebooks" / f"{name}.ipynb"
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    kinds = [c.cell_type for c in nb.cells]
    assert kinds[0] == "markdown" and kinds.count("code") >= 3 and kinds.count("markdown") >= 3
    for c in nb.cells:
        if c.cell_type == "code":  # committed stripped: outputs are regenerated by scripts/run_notebooks.py
            assert c.outputs == [] and c.execution_count is None
            compile(c.source, f"{name}.ipynb", "exec")  # at least valid Python
    assert "jamjax" in "".join(c.source for c in nb.cells if c.cell_type == "code")
