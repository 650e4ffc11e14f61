"""scripts/paper_tables.py: the factor tables (levels of one changed setting beside the paper), on synthetic
study records whose answers are known by construction."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from scenes import script_module


@pytest.fixture(scope="module")
def pt():
    with script_module("paper_tables") as mod:
        yield mod


def _study(d: Path, rows, seed: int = 0, ke: float = 1e-16, realizations: int = 3, **settings) -> Path:
    """A study folder: rows of (grain type, d_sp, mu, per-realization phi_J[, sphericity])."""
    d.mkdir(parents=True)
    jam = dict(phi_init=0.1, rate=1e-5, ke_per_mass=ke, p_target=1e-5, dt_frac=0.02, max_steps=1000)
    cases = [dict(grain_type=g, d_sp=ds, mu=mu, realizations=realizations) for g, ds, mu, *_ in rows]
    (d / "study.json").write_text(json.dumps(dict(name="t", settings=dict(n_grains=4, jam=jam, seed=seed, **settings),
                                                  cases=cases)))  # fmt: skip
    recs = [dict(key=f"{g}/{ds}/{mu}", grain_type=g, d_sp=ds, mu=mu, realizations=realizations, status="ok",
                 phi_J=list(phis), converged=[True] * len(phis), n_jammed=len(phis),
                 phi_j=sum(phis) / len(phis), phi_j_std=0.01,
                 morphology=dict(sphericity=(rest or [0.8])[0], roundness=0.6, roughness=0.04),
                 details=dict(subparticles=[4 * 70] * len(phis)), wall_s=1.0, finished="2026-01-01T00:00:00")
            for g, ds, mu, phis, *rest in rows]  # fmt: skip
    (d / "cases.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    return d


def _level(root: Path, level: str, rows: list[tuple[str, float, float, float, float]]) -> None:
    """A level of the seed factor: rows of (grain type, d_sp, mu, phi_J, sphericity), two realizations each."""
    _study(root / "factors" / "seed" / level, [(g, ds, mu, (phi, phi), sph) for g, ds, mu, phi, sph in rows],
           seed=int(level), realizations=2)  # fmt: skip


def test_factor_table_spread_and_correlation(pt, tmp_path):
    paper = {("regular_rough", 0.2, 0.0): dict(phi_j=0.62, sphericity=0.88, roundness=0.62, roughness=0.055)}
    # phi_J rises with sphericity over the three levels: correlation +1; mean 0.60, std 0.01
    for lv, (phi, s) in {"1": (0.59, 0.80), "2": (0.60, 0.82), "3": (0.61, 0.84)}.items():
        _level(tmp_path, lv, [("regular_rough", 0.2, 0.0, phi, s)] + ([("regular_smooth", 0.2, 0.0, 0.6, 0.9)]
                                                                      if lv == "1" else []))  # fmt: skip
    text = "\n".join(pt.factor_sections(tmp_path, paper))
    assert "### Factor: seed (rough grain, d_sp 0.2)" in text
    assert "smooth grain" not in text  # run at one level only: no table
    assert "| 2 | 0.820 | 0.600 | 0.040 | 70 | – | 0.600 ± 0.010 (-0.020) |" in text  # no phi_G recorded
    assert "over 3 levels phi_J 0.600 ± 0.010 (std), 0.590 to 0.610; the paper 0.620, -0.020 from the mean" in text
    assert "chi_S +1.00" in text
    assert "--seed 3 --out out/study_seed3" in text


def test_no_factors_no_section(pt, tmp_path):
    assert pt.factor_sections(tmp_path, {}) == []


def test_factor_levels_paired_to_the_main_studys_run(pt, tmp_path):
    """A factor run on the main study's grain and insertions (its seed) is compared realization by
    realization with the level that is the main study; a level of another seed is not."""
    data = tmp_path / "data"
    main = _study(tmp_path / "main", [("regular_rough", 0.2, 0.0, (0.60, 0.62, 0.61))])
    pt.copy_study(main, data)
    pt.copy_factor(f"ke/1e-16={main}", data)
    low = _study(tmp_path / "low", [("regular_rough", 0.2, 0.0, (0.61, 0.64, 0.62))], ke=1e-20)
    pt.copy_factor(f"ke/1e-20={low}", data)
    other = _study(tmp_path / "other", [("regular_rough", 0.2, 0.0, (0.70, 0.70, 0.70))], seed=3, ke=1e-24)
    pt.copy_factor(f"ke/1e-24={other}", data)
    text = "\n".join(pt.factor_sections(data, {}))
    # differences 0.01, 0.02, 0.01: mean 0.0133, s.e. std(ddof 1) / sqrt(3) = 0.00577 / 1.732
    assert "* mu 0, ke 1e-20 − 1e-16 (paired by realization): +0.0133 ± 0.0033 (s.e., 3 pairs)." in text
    assert "1e-24 − 1e-16" not in text  # another seed: other insertions, nothing to pair
    box = json.loads((main / "study.json").read_text())
    box["settings"]["n_grains"] = 12  # another box: other insertions too
    (tmp_path / "box").mkdir()
    (tmp_path / "box" / "study.json").write_text(json.dumps(box))
    (tmp_path / "box" / "cases.jsonl").write_text((low / "cases.jsonl").read_text())
    pt.copy_factor(f"ke/1e-12={tmp_path / 'box'}", data)
    assert "1e-12 − 1e-16" not in "\n".join(pt.factor_sections(data, {}))
    rows = [ln for ln in text.splitlines() if ln.startswith("| 1e-")]
    assert [r.split(" | ")[0] for r in rows] == ["| 1e-24", "| 1e-20", "| 1e-16"]  # levels by value
    assert "correlation with" not in text  # one grain shape: no spread of descriptors to correlate with


def test_more_studies_add_rows_at_the_main_protocol(pt, tmp_path):
    data = tmp_path / "data"
    pt.copy_study(_study(tmp_path / "study_t34", [("regular_rough", 0.2, 0.0, (0.60, 0.62, 0.61))]), data)
    pt.copy_study(_study(tmp_path / "study_d0.1", [("regular_rough", 0.1, 0.0, (0.58, 0.59, 0.60))]), data, more=True)
    records, manifests = pt.all_records(data)
    assert {(r["d_sp"], r["mu"]) for r in records.values()} == {(0.2, 0.0), (0.1, 0.0)}
    assert len(manifests) == 2
    with pytest.raises(SystemExit, match="another protocol"):
        pt.copy_study(_study(tmp_path / "fast", [("regular_rough", 0.1, 0.2, (0.5, 0.5, 0.5))], ke=1e-12), data,
                      more=True)  # fmt: skip


def test_a_level_given_twice_merges_its_studies(pt, tmp_path):
    """Two studies at one level (the rough and the smooth grain run apart) make one level; a study of other
    settings at that level is refused."""
    data, merged = tmp_path / "data", set()
    rough = _study(tmp_path / "rough", [("regular_rough", 0.2, 0.0, (0.60, 0.61, 0.62))], ke=1e-20)
    smooth = _study(tmp_path / "smooth", [("regular_smooth", 0.2, 0.0, (0.63, 0.64, 0.65))], ke=1e-20)
    pt.copy_factor(f"ke/1e-20={rough}", data, merged)
    pt.copy_factor(f"ke/1e-20={smooth}", data, merged)
    records, _ = pt.all_records(data / "factors" / "ke" / "1e-20")
    assert {r["grain_type"] for r in records.values()} == {"regular_rough", "regular_smooth"}
    manifest = json.loads((data / "factors" / "ke" / "1e-20" / "study.json").read_text())
    assert {c["grain_type"] for c in manifest["cases"]} == {"regular_rough", "regular_smooth"}
    other = _study(tmp_path / "other", [("regular_smooth", 0.1, 0.0, (0.6, 0.6, 0.6))], ke=1e-24)
    with pytest.raises(SystemExit, match="other settings"):
        pt.copy_factor(f"ke/1e-20={other}", data, merged)


def test_a_level_of_another_contact_law_or_packing_is_not_the_reference(pt, tmp_path):
    """Levels of nu (the tangential stiffness) or of the grain's packing run the main study's protocol and seed,
    so they pair with the main study's level; they are not that level themselves."""
    data = tmp_path / "data"
    main = _study(tmp_path / "main", [("regular_rough", 0.2, 0.0, (0.60, 0.62, 0.61))])
    pt.copy_study(main, data)
    soft = _study(tmp_path / "nu0", [("regular_rough", 0.2, 0.0, (0.61, 0.63, 0.62))], nu=0.0)
    pt.copy_factor(f"nu/0={soft}", data)  # given first: it must not become the reference
    pt.copy_factor(f"nu/0.3={main}", data)
    text = "\n".join(pt.factor_sections(data, {}))
    assert "* mu 0, nu 0 − 0.3 (paired by realization): +0.0100 ± 0.0000 (s.e., 3 pairs)." in text
    assert "--nu 0 --out out/study_nu0" in text and "--packing" not in text
    big = json.loads((_study(tmp_path / "pk", [("regular_rough", 0.2, 0.0, (0.6,) * 3)], packing_n=2000)
                      / "study.json").read_text())  # fmt: skip
    assert not pt._same_run(big, json.loads((main / "study.json").read_text()))
    assert "--packing-n 2000" in pt.study_command(big)
    assert " -r 3 --grains 4 --rate" in pt.study_command(big)  # the box, when not the paper's 50


def _lammps(data: Path, key: str, rows, model: str = "rigid") -> None:
    """LAMMPS records of (realization, phi_J, converged) for a case key."""
    with open(data / f"lammps_{model}.jsonl", "a") as fh:
        for r, phi, ok in rows:
            fh.write(json.dumps(dict(key=key, realization=r, phi_J=phi, converged=ok, steps=1000 + r, wall_s=2.0,
                                     study="main", lammps_version=20240829)) + "\n")  # fmt: skip


def pt_lammps_path(data: Path) -> Path:
    return data / "lammps_rigid.jsonl"


def test_lammps_beside_jamjax_paired_by_realization(pt, tmp_path):
    data = tmp_path / "data"
    pt.copy_study(_study(tmp_path / "main", [("regular_rough", 0.2, 0.0, (0.60, 0.62, 0.61))]), data)
    assert pt.lammps_path(data) == pt_lammps_path(data)
    records, _ = pt.all_records(data)
    (key,) = records
    assert pt.lammps_section(data, records) == []  # no LAMMPS records: no section
    # realization 2 did not jam in LAMMPS; realization 0 was run twice (the last record counts)
    _lammps(data, key, [(0, 0.50, True), (0, 0.61, True), (1, 0.64, True), (2, 0.55, False)])
    text = "\n".join(pt.lammps_section(data, records))
    # pairs: 0.61 - 0.60, 0.64 - 0.62: mean +0.015, s.e. std(0.01, 0.02) / sqrt 2 = 0.005
    assert "| rough | 0.2 | 0 | 0.6100 (3) | 0.6250 (2 of 3) | +0.0150 ± 0.0050 (2) | 1,001 | 2 |" in text
    assert "Over the 2 pairs: LAMMPS − jamjax +0.0150 (largest |difference| 0.0200)." in text
    assert "--lammps out/main\n" in text and "### LAMMPS `fix rigid/small`" in text and "bonded `bpm" not in text
    _lammps(data, key, [(0, 0.59, True), (1, 0.60, True), (2, 0.63, True)], model="bonded")
    text = "\n".join(pt.lammps_section(data, records))
    # bonded pairs: -0.01, -0.02, +0.02: mean -0.0033
    assert "### LAMMPS bonded `bpm/rotational`" in text and "| 0.6067 (3 of 3) | -0.0033 ± 0.0120 (3) |" in text
    # bonded - rigid, both LAMMPS: 0.59 - 0.61 and 0.60 - 0.64 (realization 2 did not jam as rigid)
    assert f"{key}: bonded − rigid, both in LAMMPS, paired by realization: -0.0300 ± 0.0100 (2 pairs; " in text
    assert "largest |difference| 0.0400)" in text
    assert "--lammps out/main --bonded" in text


def test_lammps_rows_run_resume_and_refuse(pt, tmp_path):
    """--lammps jams the study's cases on its own library and insertions, one record per realization, and a
    rerun runs only what is missing."""
    import importlib.util

    from jamjax.lammps.run import lammps_available

    if importlib.util.find_spec("lammps") is None or lammps_available()[0] is None:
        pytest.skip("LAMMPS python module not installed (optional extra: pip install lammps mpich)")
    from jamjax.grains import GrainLibrary, SphereEnvelope, build_grain, lattice_packing
    from jamjax.workflows.study import Case

    main = _study(tmp_path / "main", [("regular_rough", 0.2, 0.2, (0.3, 0.3))], realizations=2)
    manifest = json.loads((main / "study.json").read_text())
    manifest["settings"]["jam"] = dict(phi_init=0.1, rate=5e-4, ke_per_mass=1e-14, max_steps=600)
    (main / "study.json").write_text(json.dumps(manifest))
    g = build_grain(SphereEnvelope(), 0.2, packing=lattice_packing(5, "fcc", jitter=0.05, seed=1))
    (main / "libraries").mkdir()
    GrainLibrary([g]).save(main / "libraries" / f"{Case('regular_rough', 0.2, 0.2, 2).library_key}.npz")
    data = tmp_path / "data"
    pt.copy_study(main, data)
    assert pt.run_lammps(main, data, progress=False, realizations=1) == 1
    assert pt.run_lammps(main, data, progress=False, first=1, realizations=5) == 1  # realization 1 alone
    assert pt.run_lammps(main, data, progress=False) == 0  # none missing
    recs = pt.lammps_records(data)
    assert sorted(recs) == [("regular_rough/d_sp=0.200/mu=0.200", 0), ("regular_rough/d_sp=0.200/mu=0.200", 1)]
    for r in recs.values():  # 600 increments at <= 5e-4 from phi 0.1: compressed, not jammed, finite
        assert 0.1 < r["phi_J"] < 0.74 and not r["converged"] and r["steps"] == 600
    assert pt.run_lammps(main, data, progress=False) == 0
    only = [("regular_rough", 0.2, 0.2)]
    assert pt.run_lammps(main, data, only, realizations=1, progress=False, bonded=True) == 1  # the paper's grains
    (rec,) = pt.lammps_records(data, "bonded").values()
    assert 0.1 < rec["phi_J"] < 0.74 and rec["steps"] == 600 and rec["n_atoms"] == 4 * g.n
    sub = json.loads((data / "bond_substeps.json").read_text())
    (v,) = sub.values()
    assert v["stable"]["1"] is False and 1 < v["fewest_stable"] <= v["used"]  # the engine's own step blows up
    f = v["ke_floor"]  # the lone grain's KE under the drag, its rigid-body part and all its atoms'
    assert v["ke_stop"] == 1e-14 and 0.0 <= f["grain"] <= f["atoms"] < f["start"]
    text = "\n".join(pt.lammps_section(data, pt.all_records(data)[0]))
    assert "in its rigid-body motion" in text and f"keeps KE/mass {f['atoms']:.1e} in its atoms" in text
    with pytest.raises(SystemExit, match="no case"):
        pt.run_lammps(main, data, only=[("regular_smooth", 0.2)], progress=False)
    (main / "libraries" / f"{Case('regular_rough', 0.2, 0.2, 2).library_key}.npz").unlink()
    (data / "lammps_rigid.jsonl").unlink()
    with pytest.raises(SystemExit, match="no record of"):  # a lost library is rebuilt only against a record
        pt.run_lammps(main, data, progress=False)


def test_lammps_rebuilds_a_lost_library_only_as_the_recorded_grain(pt, tmp_path, monkeypatch):
    import jamjax.grains as grains
    from jamjax.workflows.study import Case, StudySettings, build_case_library, case_morphology

    monkeypatch.setattr(grains, "subparticle_packing", lambda n, seed=0, protocol=None, progress=False:
                        grains.lattice_packing(6, "fcc", jitter=0.05, seed=seed))  # fmt: skip
    case = Case("regular_rough", 0.25, 0.2, 3)
    study = _study(tmp_path / "s", [("regular_rough", 0.25, 0.2, (0.5,) * 3)], packing_n=900, px_per_grain=120.0)
    manifest = json.loads((study / "study.json").read_text())
    st = StudySettings(n_grains=4, packing_n=900, px_per_grain=120.0)
    lib = build_case_library(case, st, tmp_path / "elsewhere")  # the grain the study jammed, as its record says
    rec = dict(key=case.key, status="ok", morphology=case_morphology(case, st, tmp_path / "elsewhere", lib),
               details=dict(subparticles=[4 * lib[0].n] * 3))  # fmt: skip
    with pytest.raises(SystemExit, match="no record of"):
        pt.rebuilt_library(study, manifest, case)
    (study / "cases.jsonl").write_text(json.dumps(rec) + "\n")
    assert pt.rebuilt_library(study, manifest, case).fingerprint == lib.fingerprint
    for f in (study / "libraries").iterdir():
        f.unlink()
    rec["morphology"]["roundness"] += 1e-12
    (study / "cases.jsonl").write_text(json.dumps(rec) + "\n")
    with pytest.raises(SystemExit, match="roundness.*recorded.*rebuilt"):
        pt.rebuilt_library(study, manifest, case)


def test_only_names_a_grain_a_d_sp_and_perhaps_a_mu(pt):
    assert pt._only("rough/0.2") == ("regular_rough", 0.2)
    assert pt._only("regular_smooth/0.143/0.4") == ("regular_smooth", 0.143, 0.4)
    for bad in ("rough", "rough/x", "rough/0.2/0.4/1", "irregular/0.1"):
        with pytest.raises(SystemExit):
            pt._only(bad)


def test_lammps_records_of_a_factor_level_get_their_own_tables(pt, tmp_path):
    data = tmp_path / "data"
    main = _study(tmp_path / "main", [("regular_rough", 0.2, 0.2, (0.50, 0.52, 0.51))])
    fast = _study(tmp_path / "fast", [("regular_rough", 0.2, 0.2, (0.48, 0.50, 0.49))])
    pt.copy_study(main, data)
    pt.copy_factor(f"rate/1e-5={main}", data)
    pt.copy_factor(f"rate/1e-4={fast}", data)
    level = data / "factors" / "rate" / "1e-4"
    (key,) = pt.all_records(level)[0]
    _lammps(level, key, [(0, 0.49, True), (1, 0.50, True)], model="bonded")
    text = "\n".join(pt.factor_sections(data, {}))
    assert "### LAMMPS bonded `bpm/rotational` at rate 1e-4" in text
    assert "| rough | 0.2 | 0.2 | 0.4900 (3) | 0.4950 (2 of 2) | +0.0050 ± 0.0050 (2) |" in text
    assert "--lammps out/main=rate/1e-4 --bonded" in text
    with pytest.raises(SystemExit):  # a level not given with --factor first
        pt.main(["--data", str(data), "--report", str(tmp_path / "r.md"), "--lammps", f"{fast}=seed/9"])


def test_a_level_with_another_phi_G_is_also_given_at_the_references(pt):
    # eqn (9): at a fixed packing phi_J scales as 1/phi_G; 0.66 * 0.6 / 0.66 = 0.600, 0.55 * 0.6 / 0.66 = 0.500
    table = {"0.5": ({}, {0.0: 0.58, 0.2: 0.49}, 0.66), "2": ({}, {0.0: 0.66, 0.2: 0.55}, 0.60)}
    (line,) = pt.rescaled_lines(table, "0.5", [0.0, 0.2])
    assert "phi_G 0.6000 against 0.6600 at 0.5" in line
    assert "mu 0 0.600 (from 0.660; 0.5: 0.580)" in line and "mu 0.2 0.500 (from 0.550; 0.5: 0.490)" in line
    assert pt.rescaled_lines({**table, "2": ({}, {0.0: 0.66}, 0.6602)}, "0.5", [0.0]) == []  # the same grain
    assert pt.rescaled_lines(table, None, [0.0]) == []  # no reference level


def test_numeric_levels_sort_by_value_whatever_their_spelling(pt):
    names = ["2", "0.5", "1e-6", "10", "1.43", "paper"]
    assert sorted(names, key=pt._level_key) == ["1e-6", "0.5", "1.43", "2", "10", "paper"]


def test_the_default_walls_rows_come_from_whichever_study_built_that_grain(pt, tmp_path):
    """The default wall swings by a fifth of the grain diameter: 1 subparticle diameter at d_sp 0.2, 1.6 at
    0.125. A study gets a row in that table where its wall, as an amplitude or as a fraction, is that swing."""
    data = tmp_path / "data"
    smooth = lambda d, phis: ("regular_smooth", d, 0.0, phis)  # noqa: E731
    pt.copy_study(_study(tmp_path / "main", [smooth(0.2, (0.60, 0.60, 0.60))]), data)  # the old 0.5 wall
    pt.copy_factor(f"wall/1={_study(tmp_path / 'w1', [smooth(0.2, (0.62, 0.62, 0.62))], wall_amplitude=1.0)}", data)
    pt.copy_factor(f"wall/2={_study(tmp_path / 'w2', [smooth(0.125, (0.70,) * 3)], wall_amplitude=2.0)}", data)
    fifth = _study(tmp_path / "f", [smooth(0.125, (0.61, 0.61, 0.61))], wall_fraction=0.2, wall_amplitude=None)
    pt.copy_factor(f"wall/0.2D={fifth}", data)
    paper = {("regular_smooth", 0.2, 0.0): dict(phi_j=0.620, phi_j_std=0.0, n_realizations=5, sphericity=0.9,
                                                roundness=0.8, roughness=0.04)}  # fmt: skip
    text = "\n".join(pt.default_wall_section(data, paper))
    rows = [ln for ln in text.splitlines() if ln.startswith("| 0.")]
    assert [r.split(" | ")[:4] for r in rows] == [["| 0.2", "0", "1", "wall/1"], ["| 0.125", "0", "1.6", "wall/0.2D"]]
    assert "| 0.620 ± 0.000 (5) | 0.620 ± 0.010 (3) | +0.000 ± 0.006 |" in rows[0]
    assert "0.700 ±" not in text and "0.600 ±" not in text  # another wall: not the default's grain
    assert "--wall-fraction" not in pt.study_command(json.loads((fifth / "study.json").read_text()))
    assert "--wall-amplitude 0.5 " in pt.study_command(json.loads((data / "study.json").read_text()))
    rough = _study(tmp_path / "r", [("regular_rough", 0.2, 0.0, (0.6,) * 3)])
    assert "--wall" not in pt.study_command(json.loads((rough / "study.json").read_text()))
