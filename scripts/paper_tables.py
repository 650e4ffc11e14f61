#!/usr/bin/env python
"""The paper's Tables 3-4 row by row: jamjax's regular rough and smooth grains beside the published phi_J.

Reads a ``jamjax study`` folder (its ``study.json`` and ``cases.jsonl``, the authoritative records),
copies both into ``--data`` (committed, so the report regenerates without the study's libraries),
and writes ``--report``: one row per case with the paper's phi_J ± std (Tables 3-4, as the calibration
dataset carries them), jamjax's, their difference with its standard error, and both morphologies.

One factor of the gap is measured here without a new jam: **phi_G**. By eqn (9), phi_J is the grains'
solid volume over the box, and the solid volume of a grain is its subparticles' volume over phi_G; the
dynamics do not involve phi_G (masses and contacts are the subparticles'). A rough grain's phi_G is
the packing fraction of the subparticle packing it was carved from (eqn (3)); the alternative is the
Monte Carlo estimate the paper uses for smooth grains (solid fraction of the carved subparticles within
a sphere of radius D/2 - 1/2, 10^6 points). The column "phi_J, phi_G by MC" is jamjax's phi_J
rescaled by phi_G(eqn 3) / phi_G(MC), computed from the study's library files when they are present
(and stored in ``--data``).

Factors of the gap measured with new jams go in with ``--factor FACTOR/LEVEL=STUDY``: the records of a
study run with one factor changed (e.g. ``seed/3=out/study_seed3``: the grain carved from the packing of
seed 3) are copied into ``--data/factors/FACTOR/LEVEL`` and the report gets one table per factor: each
level's grain (morphology, subparticles) and phi_J per mu against the paper, the spread over the levels,
and how phi_J follows each morphology descriptor over them.

    .venv/bin/python scripts/paper_tables.py --study out/study_t34     # copy the records, write the report
    .venv/bin/python scripts/paper_tables.py --factor seed/1=out/study_seed1 --factor seed/2=out/study_seed2
    .venv/bin/python scripts/paper_tables.py                           # the report from docs/reports/data
    .venv/bin/python scripts/paper_tables.py --smoke                   # a synthetic study, temp folder

LAMMPS beside jamjax (``--lammps STUDY``, the ``lammps`` extra): every case of the study jammed again by
``fix rigid/small`` (:func:`jamjax.lammps.run.jam_grains`) on the study's own grain, insertions and protocol,
one record per realization appended to ``--data/lammps_rigid.jsonl`` (``lammps_bonded.jsonl`` with
``--bonded``: the paper's bonded grains) as it finishes (a killed run resumes where it stopped);
``--lammps STUDY=FACTOR/LEVEL`` keeps them with a factor level's records instead; ``--only GRAIN/D_SP[/MU]``
limits and orders the cases, ``--lammps-realizations`` the realizations. A study whose library files are gone
(they stay in its folder under ``out/``; the records here keep only study.json and cases.jsonl) has each grain
built again from its settings and checked against its record (:func:`rebuilt_library`): a folder holding a
study's two record files runs as it is, and a grain that is not rebuilt identically is refused.

    LD_LIBRARY_PATH=$PWD/.venv/lib .venv/bin/python scripts/paper_tables.py --lammps out/study_t34 --only rough/0.2
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

from jamjax.workflows import bench

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "reports" / "data" / "paper_tables"
REPORT = ROOT / "docs" / "reports" / "paper-tables.md"
MC_POINTS = 1_000_000


def paper_rows() -> dict[tuple[str, float, float], dict]:
    """(grain type, d_sp, mu) -> the paper's row (Tables 3-4 via the calibration dataset)."""
    from jamjax.workflows.study import paper_rows as rows

    df = rows()
    return {(r.grain_type, round(float(r.d_sp), 3), round(float(r.mu), 2)): r._asdict() for r in df.itertuples()}


def paper_row(paper: dict, grain_type: str, d_sp: float, mu: float) -> dict | None:
    """The paper's row of :func:`paper_rows` for a case, or None where the paper has none."""
    return paper.get((grain_type, round(d_sp, 3), round(mu, 2)))


def library_key(case: dict) -> str:
    """The study's name of a case's library file (``libraries/<key>.npz``)."""
    from jamjax.workflows.study import Case

    return Case(case["grain_type"], case["d_sp"], case["mu"], case["realizations"]).library_key


def mc_phi_G(study: Path, cases: list[dict]) -> dict[str, dict]:
    """Library key -> {eqn3, mc} for the rough libraries of ``study`` (smooth grains already use MC)."""
    from jamjax.grains import GrainLibrary, monte_carlo_phi

    out = {}
    for c in cases:
        key = library_key(c)
        path = study / "libraries" / f"{key}.npz"
        if c["grain_type"] != "regular_rough" or key in out or not path.is_file():
            continue
        (g,) = list(GrainLibrary.load(path))
        radius = 0.5 / g.d_sp - 0.5
        out[key] = dict(eqn3=float(g.phi_G), mc=monte_carlo_phi(g.offsets, radius, n_points=MC_POINTS, seed=0),
                        radius=radius, subparticles=int(g.n))  # fmt: skip
    return out


def copy_study(study: Path, data: Path, more: bool = False) -> None:
    """A study's records into ``data`` (the main study: its protocol heads the report) or, with ``more``,
    into ``data/more/<folder name>`` (more rows at the main study's protocol, e.g. another d_sp)."""
    from jamjax.workflows.study import read_records

    records = read_records(study)
    if not records:
        raise SystemExit(f"{study} holds no finished case (cases.jsonl)")
    manifest = json.loads((study / "study.json").read_text())
    dest = data / "more" / study.name if more else data
    if more:
        main = json.loads((data / "study.json").read_text())
        if _protocol(manifest) != _protocol(main):
            raise SystemExit(f"{study} ran another protocol than the main study ({_protocol(manifest)} against "
                             f"{_protocol(main)}): give it as a --factor instead")  # fmt: skip
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(study / "study.json", dest / "study.json")
    shutil.copyfile(study / "cases.jsonl", dest / "cases.jsonl")
    phis = mc_phi_G(study, manifest["cases"])
    old = json.loads((data / "phi_G.json").read_text()) if (data / "phi_G.json").is_file() else {}
    bench.write_text(data / "phi_G.json", json.dumps({**old, **phis}, indent=1) + "\n")


def _protocol(manifest: dict) -> tuple:
    """What a study's rows share with the main study's for one table: the jam protocol, grains per box and
    realizations per case."""
    st = manifest["settings"]
    return (json.dumps(st["jam"], sort_keys=True), st["n_grains"], manifest["cases"][0]["realizations"])


def study_folders(data: Path) -> list[Path]:
    """The main study's records folder, then the extra studies' (``data/more/<name>``) by name."""
    return [data] + sorted(p for p in (data / "more").glob("*") if (p / "cases.jsonl").is_file())


def all_records(data: Path) -> tuple[dict, list[dict]]:
    """The main study's and the extra studies' records (by case key) and their manifests, main first."""
    from jamjax.workflows.study import read_records

    folders = study_folders(data)
    records: dict = {}
    for f in folders:
        records.update(read_records(f))
    return records, [json.loads((f / "study.json").read_text()) for f in folders]


def copy_factor(spec: str, data: Path, merged: set | None = None) -> None:
    """``FACTOR/LEVEL=STUDY``: the study's records into ``data/factors/FACTOR/LEVEL``. A level given twice in
    one call (``merged`` holds the levels copied so far) gets both studies' records, when they ran the same
    settings."""
    merged = set() if merged is None else merged
    from jamjax.workflows.study import read_records

    name, _, folder = spec.partition("=")
    factor, _, level = name.partition("/")
    if not (factor and level and folder):
        raise SystemExit(f"--factor wants FACTOR/LEVEL=STUDY, got {spec!r}")
    study = Path(folder)
    if not read_records(study):
        raise SystemExit(f"{study} holds no finished case (cases.jsonl)")
    dest = data / "factors" / factor / level
    dest.mkdir(parents=True, exist_ok=True)
    if name in merged:  # a second study at this level in this call (e.g. the other grain type): merge them
        have, new = json.loads((dest / "study.json").read_text()), json.loads((study / "study.json").read_text())
        if not _same_run(new, have):
            raise SystemExit(f"{study} ran other settings than the level's other study: not one level of {factor}")
        keys = {json.dumps(c, sort_keys=True) for c in have["cases"]}
        have["cases"] += [c for c in new["cases"] if json.dumps(c, sort_keys=True) not in keys]
        (dest / "study.json").write_text(json.dumps(have, indent=1) + "\n")
        with open(dest / "cases.jsonl", "a") as fh:
            fh.write((study / "cases.jsonl").read_text())
    else:
        for f in ("study.json", "cases.jsonl"):
            shutil.copyfile(study / f, dest / f)
        merged.add(name)


def _level_key(name: str) -> tuple:
    """Numeric levels by value (integers and decimals together), then names."""
    try:
        return (0, float(name), "")
    except ValueError:
        return (1, 0.0, name)


#: the settings besides the protocol that change a study's grains or contacts
GRAIN_SETTINGS = ("seed", "nu", "packing_n", "packing_p", "wall_fraction", "wall_amplitude")
WALL_SETTINGS = ("wall_fraction", "wall_amplitude")


def grain_settings(manifest: dict) -> dict:
    """A study's :data:`GRAIN_SETTINGS` as it ran them, less the wall's where it has no smooth grain."""
    from jamjax.workflows.study import recorded_settings

    st = recorded_settings(manifest)
    smooth = any(c["grain_type"] == "regular_smooth" for c in manifest["cases"])
    return {k: st[k] for k in GRAIN_SETTINGS if smooth or k not in WALL_SETTINGS}


def _same_run(manifest: dict, main: dict) -> bool:
    """Whether a study ran the main study's protocol, grains per box, seed, contact law and grain packing
    (and smoothing wall, where both have smooth grains)."""
    a, b = grain_settings(manifest), grain_settings(main)
    return _protocol(manifest) == _protocol(main) and all(a[k] == b[k] for k in a.keys() & b.keys())


def paired_lines(factor: str, ref: str | None, recs: dict, manifests: dict, gt: str, d: float, mus) -> list[str]:
    """Each level's phi_J minus the reference level's, realization by realization (the same insertions), for
    the levels with the reference's seed and box: ``* mu M, LEVEL − REF: mean ± s.e. (n pairs)``."""
    import numpy as np

    if ref is None:
        return []
    seed, n = manifests[ref]["settings"].get("seed", 0), manifests[ref]["settings"]["n_grains"]
    out = []
    for mu in mus:
        base = next((r for r in recs[ref] if (r["grain_type"], r["d_sp"], r["mu"]) == (gt, d, mu)), None)
        if base is None:
            continue
        for lv, rs in recs.items():
            r = next((x for x in rs if (x["grain_type"], x["d_sp"], x["mu"]) == (gt, d, mu)), None)
            st = manifests[lv]["settings"]
            if lv == ref or r is None or st.get("seed", 0) != seed or st["n_grains"] != n:  # other insertions
                continue
            pairs = [(a, b) for a, b, ca, cb in zip(r["phi_J"], base["phi_J"], r["converged"], base["converged"])
                     if ca and cb]  # fmt: skip
            if len(pairs) < 2:
                continue
            diff = np.array([a - b for a, b in pairs])
            se = float(np.std(diff, ddof=1) / math.sqrt(len(diff)))
            out.append(f"* mu {mu:g}, {factor} {lv} − {ref} (paired by realization): {diff.mean():+.4f} ± "
                       f"{se:.4f} (s.e., {len(diff)} pairs).")  # fmt: skip
    return out


#: LAMMPS's grain models: rigid bodies (``fix rigid/small``, jamjax's model) and bonded BPM grains (the paper's)
LAMMPS_MODELS = {"rigid": "`fix rigid/small`", "bonded": "bonded `bpm/rotational`"}


def lammps_path(data: Path, model: str = "rigid") -> Path:
    """The LAMMPS records of ``data`` for one grain model: one JSON line per (case, realization)."""
    return data / f"lammps_{model}.jsonl"


def lammps_records(data: Path, model: str = "rigid") -> dict[tuple[str, int], dict]:
    """(case key, realization) -> the LAMMPS record (the last one, should a realization be run twice)."""
    path = lammps_path(data, model)
    if not path.is_file():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            out[(r["key"], r["realization"])] = r
    return out


def _only(spec: str) -> tuple:
    """``rough/0.2`` (or ``regular_rough/0.2``) -> ("regular_rough", 0.2); ``rough/0.2/0.4`` adds mu 0.4."""
    gt, *nums = spec.split("/")
    try:
        vals = tuple(round(float(x), 3) for x in nums)
    except ValueError:
        vals = ()
    if len(vals) not in (1, 2) or len(vals) != len(nums):
        raise SystemExit(f"--only wants GRAIN/D_SP[/MU] (e.g. rough/0.2 or rough/0.2/0.4), got {spec!r}")
    gt = gt if gt.startswith("regular_") else f"regular_{gt}"
    if gt not in ("regular_rough", "regular_smooth"):
        raise SystemExit(f"--only: the grain is rough or smooth, got {spec!r}")
    return (gt, *vals)


def run_lammps(
    study: Path, data: Path, only=(), realizations: int | None = None, progress: bool = True, bonded: bool = False,
    first: int = 0,
) -> int:  # fmt: skip
    """Jam the cases of ``study`` (those of ``only``, (grain type, d_sp) pairs; all when empty) in LAMMPS
    ``fix rigid/small`` (or, ``bonded``, as bonded BPM grains), on the study's grain, insertions and protocol;
    returns the jams run. ``first`` and ``realizations``: realizations ``first`` to ``first + realizations - 1``
    of each case (two processes can share a case's realizations).

    Each realization's record is appended to :func:`lammps_path` as it ends, so a killed run loses at most
    the jam in progress, and a rerun skips what is there."""
    import dataclasses

    from jamjax.engine import Protocol, System
    from jamjax.grains import GrainLibrary
    from jamjax.lammps.run import jam_grains, lammps_available
    from jamjax.workflows.provenance import machine_info
    from jamjax.workflows.study import Case, recorded_settings

    _, why = lammps_available()
    if why:
        raise SystemExit(f"--lammps needs LAMMPS: {why}")
    manifest = json.loads((study / "study.json").read_text())
    st = recorded_settings(manifest)
    protocol = Protocol(**st["jam"])
    cases = [Case(**c) for c in manifest["cases"]]
    if only:  # (grain type, d_sp) or (grain type, d_sp, mu), in the order given

        def rank(c):
            full = (c.grain_type, round(c.d_sp, 3), round(c.mu, 3))
            return next((k for k, o in enumerate(only) if tuple(o) == full[: len(o)]), None)

        cases = sorted((c for c in cases if rank(c) is not None), key=lambda c: (rank(c), -c.d_sp, c.grain_type, c.mu))
        if not cases:
            raise SystemExit(f"{study} has no case of {sorted(only)}")
    else:
        cases.sort(key=lambda c: (-c.d_sp, c.grain_type, c.mu))  # the cheapest grains first
    model = "bonded" if bonded else "rigid"
    done = lammps_records(data, model)
    todo = [(c, r) for c in cases for r in range(first, min(c.realizations, first + (realizations or c.realizations)))
            if (c.key, r) not in done]  # fmt: skip
    data.mkdir(parents=True, exist_ok=True)
    print(f"LAMMPS {model}: {len(todo)} jams to run ({len(done)} in {lammps_path(data, model)})", file=sys.stderr)
    libs: dict = {}
    for k, (case, r) in enumerate(todo):
        path = study / "libraries" / f"{case.library_key}.npz"
        if path not in libs:
            libs[path] = GrainLibrary.load(path) if path.is_file() else rebuilt_library(study, manifest, case)
        lib = libs[path]
        system = System(n=st["n_grains"], mu=case.mu, dtype=st["dtype"], nu=st["nu"])
        if bonded:
            check_substeps(data, case.library_key, lib, system, protocol)
        res = jam_grains(lib, system, protocol, r, seed=st["seed"], progress=progress, bonded=bonded)
        rec = dict(key=case.key, grain_type=case.grain_type, d_sp=case.d_sp, mu=case.mu, realization=r,
                   study=study.name, **{f: getattr(res, f) for f in ("phi_J", "converged", "reason", "steps", "wall_s",
                                                                      "n_atoms", "lammps_version")},
                   protocol=dataclasses.asdict(protocol), machine=machine_info())  # fmt: skip
        with open(lammps_path(data, model), "a") as fh:
            fh.write(json.dumps(rec) + "\n")
        print(f"[{k + 1}/{len(todo)}] {case.key} r{r}: phi_J {res.phi_J:.4f} ({res.reason}, {res.steps:,} steps, "
              f"{res.wall_s:.0f} s)", file=sys.stderr)  # fmt: skip
    return len(todo)


def rebuilt_library(study: Path, manifest: dict, case) -> object:
    """The library of ``case`` that ``study`` lacks (its files under ``out/`` are not kept with the records),
    built again from the study's settings and checked against its record
    (:func:`jamjax.workflows.study.rebuild_case_library`)."""
    from jamjax.workflows.study import StudySettings, read_records, rebuild_case_library, recorded_settings

    rec = read_records(study).get(case.key)
    if rec is None:
        raise SystemExit(f"{study} has no record of {case.key}: nothing to check a rebuilt library against")
    print(f"{case.library_key}: no library file in {study}; building it again from the study's settings",
          file=sys.stderr)  # fmt: skip
    try:
        settings = StudySettings.from_dict(recorded_settings(manifest))
        return rebuild_case_library(case, settings, study, rec, progress=True)
    except ValueError as exc:
        raise SystemExit(f"--lammps {study}: {exc}") from None


def check_substeps(data: Path, key: str, library, system, protocol) -> None:
    """The fewest LAMMPS steps per increment at which library ``key``'s bonded grain holds together, and the
    kinetic energy it keeps alone under the drag (its atoms', its rigid-body motion's), kept in
    ``data/bond_substeps.json`` (once per library)."""
    from jamjax.grains import library_engine
    from jamjax.lammps.run import BOND_SUBSTEPS, bonded_grain_stable, bonded_ke_floor
    from jamjax.workflows.provenance import machine_info

    path = data / "bond_substeps.json"
    have = json.loads(path.read_text()) if path.is_file() else {}
    if "ke_floor" in have.get(key, {}):
        return
    _, eng = library_engine(library, system, 1, 0, protocol, kernel="jax")
    if key not in have:
        ks = list(range(1, BOND_SUBSTEPS + 1))
        stable = {k: bonded_grain_stable(library[0], eng, k) for k in ks}
        fewest = next((k for k in ks if all(stable[j] for j in ks if j >= k)), None)
        if fewest is None:
            raise SystemExit(f"the bonded grain of {key} blows apart even at {BOND_SUBSTEPS} substeps per increment")
        have[key] = dict(stable={str(k): v for k, v in stable.items()}, fewest_stable=fewest, used=BOND_SUBSTEPS,
                         dt=eng.dt, machine=machine_info())  # fmt: skip
    have[key].update(ke_floor=bonded_ke_floor(library[0], eng, have[key]["used"]), ke_stop=protocol.ke_per_mass,
                     ke_floor_machine=machine_info())  # fmt: skip
    bench.write_text(path, json.dumps(have, indent=1) + "\n")


def lammps_section(data: Path, records: dict, level: str | None = None) -> list[str]:
    """jamjax's phi_J beside LAMMPS's on the same grain and insertions, paired by realization: one table per
    grain model that has records (rigid bodies, bonded grains). ``level`` (``FACTOR/LEVEL``): the records
    are a factor level's, and the tables are headed as such."""
    import numpy as np

    lines = []
    for model, what in LAMMPS_MODELS.items():
        lam = lammps_records(data, model)
        if not lam:
            continue
        lines += [f"### LAMMPS {what}" + (f" at {level.replace('/', ' ')}" if level else ""), "",
                  "| grain | d_sp | mu | jamjax phi_J (jammed) | LAMMPS phi_J (jammed) | "
                  "LAMMPS − jamjax, paired ± s.e. (pairs) | LAMMPS increments (median) | LAMMPS wall per jam (s) |",
                  "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        diffs = []
        for rec in sorted(records.values(), key=lambda r: (r["grain_type"], -r["d_sp"], r["mu"])):
            mine = sorted((v for (key, _), v in lam.items() if key == rec["key"]), key=lambda v: v["realization"])
            if not mine or rec["status"] != "ok":
                continue
            ok = [v for v in mine if v["converged"]]
            lp = f"{np.mean([v['phi_J'] for v in ok]):.4f} ({len(ok)} of {len(mine)})" if ok else f"none of {len(mine)}"
            pairs = [(v["phi_J"], rec["phi_J"][v["realization"]]) for v in ok if rec["converged"][v["realization"]]]
            d = np.array([a - b for a, b in pairs])
            if len(d) >= 2:
                cell = f"{d.mean():+.4f} ± {np.std(d, ddof=1) / math.sqrt(len(d)):.4f} ({len(d)})"
                diffs.append(d)
            else:
                cell = f"{d[0]:+.4f} (1)" if len(d) else "–"
            ours = np.mean([p for p, c in zip(rec["phi_J"], rec["converged"]) if c])
            lines.append(f"| {rec['grain_type'].replace('regular_', '')} | {rec['d_sp']:g} | {rec['mu']:g} | "
                         f"{ours:.4f} ({rec['n_jammed']}) | {lp} | {cell} | "
                         f"{int(np.median([v['steps'] for v in mine])):,} | "
                         f"{np.mean([v['wall_s'] for v in mine]):.0f} |")  # fmt: skip
        lines.append("")
        if diffs:
            d = np.concatenate(diffs)
            lines += [f"Over the {len(d)} pairs: LAMMPS − jamjax {d.mean():+.4f} (largest |difference| "
                      f"{np.max(np.abs(d)):.4f}).", ""]  # fmt: skip
        rigid = lammps_records(data, "rigid") if model == "bonded" else {}
        both = sorted((k, v["phi_J"] - rigid[k]["phi_J"]) for k, v in lam.items()
                      if k in rigid and v["converged"] and rigid[k]["converged"])  # fmt: skip
        for key in sorted({k for (k, _), _ in both}):  # the grain model alone: both jams LAMMPS's
            d = np.array([x for (k, _), x in both if k == key])
            se = f" ± {np.std(d, ddof=1) / math.sqrt(len(d)):.4f}" if len(d) >= 2 else ""
            lines += [f"{key}: bonded − rigid, both in LAMMPS, paired by realization: {d.mean():+.4f}{se} "
                      f"({len(d)} pairs; largest |difference| {np.max(np.abs(d)):.4f}).", ""]  # fmt: skip
        machines = bench.machines_line([v["machine"] for v in lam.values() if "machine" in v])
        studies = sorted({v["study"] for v in lam.values()})
        version = ", ".join(str(v) for v in sorted({v["lammps_version"] for v in lam.values()}))
        flag = " --bonded" if model == "bonded" else ""
        lines += [f"Measured on {machines or 'unknown'}, LAMMPS version {version}, one MPI rank."
                  " To rerun (appends what is missing; a study folder that is gone: put its `study.json` and "
                  "`cases.jsonl` from these records back in `out/`, and its grains are built again and checked "
                  "against them):", "", "```bash",
                  *(f"LD_LIBRARY_PATH=$PWD/.venv/lib .venv/bin/python scripts/paper_tables.py --lammps out/{s}"
                    + (f"={level}" if level else "") + flag for s in studies), "```", ""]  # fmt: skip
    sub = data / "bond_substeps.json"  # checked before the first bonded jam, kept if that jam never ended
    for key, v in sorted(json.loads(sub.read_text()).items()) if sub.is_file() else []:
        fails = ", ".join(k for k, ok in v["stable"].items() if not ok)
        lines += [f"The bonded {key} grain holds together from {v['fewest_stable']} LAMMPS steps per increment "
                  f"of dt {v['dt']:.3g} (one grain, 200 increments from random velocities, "
                  f"`jamjax.lammps.run.bonded_grain_stable`; at {fails} it blows apart); the bonded jams run "
                  f"{v['used']}.", ""]  # fmt: skip
        if "ke_floor" in v:
            f = v["ke_floor"]
            lines += [f"Alone under the drag for {f['tau']:g} drag times from KE/mass {f['start']:.1e} "
                      f"(`jamjax.lammps.run.bonded_ke_floor`), that grain keeps KE/mass {f['atoms']:.1e} in its atoms "
                      f"(the bonds' vibrations, {f['atoms'] / v['ke_stop']:.0f}x the KE stop {v['ke_stop']:.0e}) and "
                      f"{f['grain']:.1e} in its rigid-body motion: a bonded jam stopped on every atom's KE would never "
                      "end, so the bonded jams stop on the grains' rigid-body KE, the quantity the rigid jams' stop "
                      "tests.", ""]  # fmt: skip
    if not lines or level:
        return lines
    return ["## LAMMPS on the same grains", "",
            "Each case jammed again in LAMMPS (`jamjax.lammps.run.jam_grains`: the same grain, insertions, law, drag, "
            "controller and stop as jamjax's jam of that realization), as rigid bodies (jamjax's model) and, where "
            "run, as the paper's bonded grains (`bpm/rotational`, mean coordination 12, unbreakable beam bonds, "
            "several LAMMPS steps per increment, below; [validation](../validation.md#the-papers-tables-3-4)). "
            "Differences are "
            "paired by realization over the realizations both jammed; a frictionless jam is chaotic, so two codes "
            "part ways from the same start and the pairs there differ by about the spread.", "", *lines]  # fmt: skip


def factor_sections(data: Path, paper: dict) -> list[str]:
    """One table per factor in ``data/factors``: its levels' grains and phi_J against the paper."""
    import numpy as np

    from jamjax.workflows.study import read_records

    root = data / "factors"
    if not root.is_dir():
        return []
    main = json.loads((data / "study.json").read_text()) if (data / "study.json").is_file() else None
    lines = []
    for fdir in sorted(p for p in root.iterdir() if p.is_dir()):
        levels = sorted((p for p in fdir.iterdir() if (p / "cases.jsonl").is_file()), key=lambda p: _level_key(p.name))
        recs = {lv.name: [r for r in read_records(lv).values() if r["status"] == "ok"] for lv in levels}
        manifests = {lv.name: json.loads((lv / "study.json").read_text()) for lv in levels}
        # the level run as the main study (its protocol and seed): the others' differences are paired to it
        # where they jam the same grain from the same insertions (the same seed)
        ref = next((lv for lv, m in manifests.items() if main is not None and _same_run(m, main)), None)
        cases = sorted({(r["grain_type"], r["d_sp"], r["mu"]) for rs in recs.values() for r in rs},
                       key=lambda c: (c[0], -c[1], c[2]))  # fmt: skip
        if not cases:
            continue
        mus = sorted({c[2] for c in cases})
        commands = [study_command(manifests[lv.name], f"out/study_{fdir.name}{lv.name}") for lv in levels]
        spec = " ".join(f"--factor {fdir.name}/{lv.name}=out/study_{fdir.name}{lv.name}" for lv in levels)
        machines = bench.machines_line([r["machine"] for rs in recs.values() for r in rs if "machine" in r])
        lines += [f"Levels of `{fdir.name}` (each a study; then the report), measured on {machines or 'unknown'}:", "",
                  "```bash", *commands, f".venv/bin/python scripts/paper_tables.py {spec}", "```", ""]  # fmt: skip
        per_grain: dict = {}
        for lv, rs in recs.items():
            for r in rs:
                per_grain.setdefault((r["grain_type"], r["d_sp"]), set()).add(lv)
        # a grain run at one level only says nothing about the factor
        grains = sorted((g for g, lvs in per_grain.items() if len(lvs) >= 2), key=lambda g: (g[0], -g[1]))
        for gt, d in grains:
            lines += [f"### Factor: {fdir.name} ({gt.replace('regular_', '')} grain, d_sp {d:g})", "",
                      "| " + fdir.name + " | chi_S | chi_RD | chi_RH | subparticles | phi_G | "
                      + " | ".join(f"phi_J mu {m:g} (− paper)" for m in mus) + " |",
                      "|---" * (6 + len(mus)) + "|"]  # fmt: skip
            table = {}  # level -> (morphology, {mu: phi_J}, phi_G)
            for lv, rs in recs.items():
                mine = {r["mu"]: r for r in rs if (r["grain_type"], r["d_sp"]) == (gt, d)}
                if not mine:
                    continue
                any_r = next(iter(mine.values()))
                m, det = any_r["morphology"], any_r.get("details") or {}
                n_g = manifests[lv]["settings"]["n_grains"]
                sub = det.get("subparticles")
                cells = []
                for mu in mus:
                    r, p = mine.get(mu), paper_row(paper, gt, d, mu)
                    short = r is not None and r["n_jammed"] < r["realizations"]  # the others hit the step budget
                    cells.append("–" if r is None else f"{r['phi_j']:.3f} ± {_fmt(r['phi_j_std'])}"
                                 + (f" ({r['phi_j'] - p['phi_j']:+.3f})" if p else "")
                                 + (f", {r['n_jammed']} of {r['realizations']} jammed" if short else ""))  # fmt: skip
                phi_G = (det.get("phi_G") or [None])[0]
                shape = " | ".join(_fmt(m[k]) for k in ("sphericity", "roundness", "roughness"))
                lines.append(f"| {lv} | {shape} | {sub[0] // n_g if sub else '–'} | {_fmt(phi_G, 4)} | "
                             + " | ".join(cells) + " |")  # fmt: skip
                table[lv] = (m, {mu: r["phi_j"] for mu, r in mine.items()}, phi_G)
            lines.append("")
            for mu in mus:
                p = paper_row(paper, gt, d, mu)
                phis = [t[1][mu] for t in table.values() if mu in t[1]]
                if len(phis) < 2:
                    continue
                mean, std = float(np.mean(phis)), float(np.std(phis, ddof=1))
                vs = f"; the paper {p['phi_j']:.3f}, {mean - p['phi_j']:+.3f} from the mean" if p else ""
                corr = []
                for k, name in (("sphericity", "chi_S"), ("roundness", "chi_RD"), ("roughness", "chi_RH")):
                    xs = [t[0][k] for t in table.values() if mu in t[1]]
                    if np.ptp(xs) > 0:  # max - min: exact, where a std of equal values may round above 0
                        corr.append(f"{name} {np.corrcoef(xs, phis)[0, 1]:+.2f}")
                lines.append(f"* mu {mu:g}: over {len(phis)} levels phi_J {mean:.3f} ± {std:.3f} (std), "
                             f"{min(phis):.3f} to {max(phis):.3f}{vs}"
                             + (f"; correlation with {', '.join(corr)}." if corr else "."))  # fmt: skip
            lines += rescaled_lines(table, ref, mus)
            lines += paired_lines(fdir.name, ref, recs, manifests, gt, d, mus)
            theirs = next((q for q in (paper_row(paper, gt, d, mu) for mu in mus) if q), None)
            if theirs:
                lines.append(f"* the paper's grain: chi_S {theirs['sphericity']:.3f}, chi_RD "
                             f"{theirs['roundness']:.3f}, chi_RH {theirs['roughness']:.3f}.")  # fmt: skip
            lines.append("")
        for lv in levels:  # LAMMPS run on a level's own study (`--lammps STUDY=FACTOR/LEVEL`)
            lines += lammps_section(lv, read_records(lv), f"{fdir.name}/{lv.name}")
    return (["## Factors measured with new jams", ""] + lines) if lines else []


def beside_paper(rec: dict, p: dict | None) -> tuple[str, str, str, float | None]:
    """A case's cells beside the paper's row ``p``: the paper's phi_J, jamjax's, their difference with its
    standard error (both sides' spreads over their realizations), and the difference itself (None
    where either side has none)."""
    ok = rec["status"] == "ok"
    ours = f"{rec['phi_j']:.3f} ± {_fmt(rec['phi_j_std'])} ({rec['n_jammed']})" if ok else "**not jammed**"
    theirs = f"{p['phi_j']:.3f} ± {p['phi_j_std']:.3f} ({int(p['n_realizations'])})" if p else "–"
    if not (ok and p):
        return theirs, ours, "–", None
    d = rec["phi_j"] - p["phi_j"]
    ours_se = (rec["phi_j_std"] or 0) / math.sqrt(rec["n_jammed"])
    se = math.hypot(ours_se, p["phi_j_std"] / math.sqrt(p["n_realizations"]))
    return theirs, ours, f"{d:+.3f} ± {se:.3f}", d


def default_wall_section(data: Path, paper: dict) -> list[str]:
    """The smooth rows at jamjax's default smoothing wall (:data:`jamjax.grains.WALL_FRACTION` of the grain
    diameter), gathered from every study kept in ``data`` (the main one, the extra ones, the factor levels)
    whose wall swung by that amplitude at the row's d_sp: the same grain as the default builds."""
    from jamjax.grains import WALL_FRACTION, wall_amplitude
    from jamjax.workflows.study import read_records, recorded_settings, wall_swing

    folders = [(f, None) for f in study_folders(data)] + [
        (lv, f"{fd.name}/{lv.name}")
        for fd in sorted((data / "factors").glob("*")) if fd.is_dir()
        for lv in sorted(fd.iterdir(), key=lambda p: _level_key(p.name)) if (lv / "cases.jsonl").is_file()
    ]  # fmt: skip
    rows: dict = {}  # (d_sp, mu) -> (record, where, grains per box)
    for folder, where in folders:
        st = recorded_settings(json.loads((folder / "study.json").read_text()))
        for rec in read_records(folder).values():
            if rec["grain_type"] != "regular_smooth" or (rec["d_sp"], rec["mu"]) in rows:
                continue
            swing = wall_swing(rec["d_sp"], st["wall_fraction"], st["wall_amplitude"])
            if math.isclose(swing, wall_amplitude(rec["d_sp"]), rel_tol=1e-9):
                rows[(rec["d_sp"], rec["mu"])] = (rec, where or "the main table", st["n_grains"])
    if not rows:
        return []
    lines = ["## Smooth grains at the default wall", "",
             f"The smooth rows with jamjax's default smoothing wall, a swing of {WALL_FRACTION:g} of the grain "
             "diameter (`jamjax.grains.WALL_FRACTION`; the main table's smooth rows were made with the earlier "
             "default, half a subparticle diameter at every d_sp), each from the study in its *from* column (the main "
             "table or a factor level below) that built that grain at the main table's protocol "
             "([validation](../validation.md#the-papers-tables-3-4)).", "",
             "| d_sp | mu | wall (subparticle diameters) | from | paper phi_J ± std (n) | "
             "jamjax phi_J ± std (jammed) | jamjax − paper ± s.e. | phi_G (MC) | chi_S jamjax / paper | "
             "chi_RD jamjax / paper | chi_RH jamjax / paper | subparticles |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    diffs = []
    for (d, mu), (rec, where, n_grains) in sorted(rows.items(), key=lambda kv: (-kv[0][0], kv[0][1])):
        p = paper_row(paper, "regular_smooth", d, mu)
        theirs, ours, diff, dd = beside_paper(rec, p)
        if dd is not None:
            diffs.append(dd)
        m, det = rec["morphology"], rec.get("details") or {}
        sub = det.get("subparticles")
        phi_G = (det.get("phi_G") or [None])[0]
        pm = {k: (_fmt(p[k]) if p else "–") for k in ("sphericity", "roundness", "roughness")}
        cells = " | ".join(f"{_fmt(m[k])} / {pm[k]}" for k in ("sphericity", "roundness", "roughness"))
        per = sub[0] // n_grains if sub else "–"
        lines.append(f"| {d:g} | {mu:g} | {wall_amplitude(d):.3g} | {where} | {theirs} | {ours} | {diff} | "
                     f"{_fmt(phi_G, 4)} | {cells} | {per} |")  # fmt: skip
    lines.append("")
    if diffs:
        lines += [f"Mean of jamjax − paper over these {len(diffs)} rows: {sum(diffs) / len(diffs):+.3f}.", ""]
    return lines


def rescaled_lines(table: dict, ref: str | None, mus) -> list[str]:
    """For the levels whose grain has another phi_G than the reference level's: by eqn (9) phi_J scales as
    1/phi_G at a fixed packing, so phi_J at the reference's phi_G leaves the change the packing makes."""
    if ref not in table or table[ref][2] is None:
        return []
    out = []
    g0 = table[ref][2]
    for lv, (_, phis, g) in table.items():
        if lv == ref or g is None or abs(g - g0) < 5e-4:
            continue
        parts = [f"mu {mu:g} {phis[mu] * g / g0:.3f} (from {phis[mu]:.3f}; {ref}: {table[ref][1][mu]:.3f})"
                 for mu in mus if mu in phis and mu in table[ref][1]]  # fmt: skip
        if parts:
            out.append(
                f"* {lv}: phi_G {g:.4f} against {g0:.4f} at {ref}; phi_J at {ref}'s phi_G: " + ", ".join(parts) + "."
            )
    return out


def _fmt(x, nd=3):
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def study_command(manifest: dict, out: str = "out/study_t34") -> str:
    """The ``jamjax study`` command line that runs the manifest's cases with its protocol."""
    cases, jam = manifest["cases"], manifest["settings"]["jam"]
    types = ",".join(dict.fromkeys(c["grain_type"] for c in cases))
    d_sp = " ".join(f"--d-sp {d:g}" for d in dict.fromkeys(c["d_sp"] for c in cases))
    mus = " ".join(f"--mu {m:g}" for m in dict.fromkeys(c["mu"] for c in cases))
    r = cases[0]["realizations"]
    from jamjax.engine import Protocol
    from jamjax.workflows.study import StudySettings, recorded_settings

    default = Protocol().damping_time
    drag = jam.get("damping_time", default)
    st, st0, gs = recorded_settings(manifest), StudySettings(), grain_settings(manifest)
    if gs.get("wall_amplitude") is not None:  # the amplitude replaces the fraction
        gs.pop("wall_fraction")
    extra = (f" --damping-time {drag:g}" if drag != default else "") + "".join(
        f" --{k.replace('_', '-')} {v:g}" for k, v in gs.items() if v != getattr(st0, k)
    )
    box = f" --grains {st['n_grains']}" if st["n_grains"] != st0.n_grains else ""
    return (f"jamjax study --preset paper --types {types} {d_sp} {mus} -r {r}{box} --rate {jam['rate']:g} "
            f"--ke-stop {jam['ke_per_mass']:g} --max-steps {jam['max_steps']}{extra} --out {out}")  # fmt: skip


def report(data: Path) -> str:
    records, manifests = all_records(data)
    manifest = manifests[0]
    phis = json.loads((data / "phi_G.json").read_text()) if (data / "phi_G.json").is_file() else {}
    paper = paper_rows()
    jam = manifest["settings"]["jam"]
    finished = sorted(r["finished"][:10] for r in records.values())
    machines = bench.machines_line([r["machine"] for r in records.values() if "machine" in r])
    machines = machines or "not in the records (made before `jamjax study` stamped them)"
    outs = ["out/study_t34"] + [f"out/{p.name}" for p in study_folders(data)[1:]]
    lines = [
        "# Report: the paper's Tables 3-4, row by row",
        "",
        "Generated by `scripts/paper_tables.py`; do not edit by hand. jamjax's regular rough and smooth grains "
        "(one grain shape per library, `jamjax study`) beside the paper's phi_J for the same grain type, d_sp "
        "and mu. How and why: [Validation](../validation.md#the-papers-tables-3-4).",
        "",
        f"Protocol: {manifest['settings']['n_grains']} grains per box, {manifest['cases'][0]['realizations']} "
        f"realizations per case, phi_init {jam['phi_init']:g}, strain cap {jam['rate']:g} per increment, KE stop "
        f"{jam['ke_per_mass']:g} (reduced), p/E {jam['p_target']:g}, dt {jam['dt_frac']:g} contact times, "
        f"step budget {jam['max_steps']:,}. Cases finished {finished[0]} to {finished[-1]}; machines: {machines}.",
        "",
        "To regenerate:",
        "",
        "```bash",
        *(study_command(m, out) for m, out in zip(manifests, outs)),
        ".venv/bin/python scripts/paper_tables.py " + " ".join(f"--study {out}" for out in outs),
        "```",
        "",
        "| grain | d_sp | mu | paper phi_J ± std (n) | jamjax phi_J ± std (jammed) | jamjax − paper ± s.e. | "
        "phi_J, phi_G by MC | chi_S jamjax / paper | chi_RD jamjax / paper | chi_RH jamjax / paper | "
        "subparticles (exposed) | wall (s) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    diffs = []
    for rec in sorted(records.values(), key=lambda r: (r["grain_type"], -r["d_sp"], r["mu"])):
        p = paper_row(paper, rec["grain_type"], rec["d_sp"], rec["mu"])
        theirs, ours, diff, d = beside_paper(rec, p)
        mc = "–"
        if d is not None:
            diffs.append(d)
        f = phis.get(library_key(rec))
        if rec["status"] == "ok" and f:
            mc = f"{rec['phi_j'] * f['eqn3'] / f['mc']:.3f}"
        m = rec["morphology"]
        det, G = rec.get("details") or {}, manifest["settings"]["n_grains"]
        sub, exp = det.get("subparticles"), det.get("exposed_subparticles")  # per realization: one box's
        per = f"{sub[0] // G} ({exp[0] // G})" if sub and exp else "–"
        pm = {k: (_fmt(p[k]) if p else "–") for k in ("sphericity", "roundness", "roughness")}
        lines.append(
            f"| {rec['grain_type'].replace('regular_', '')} | {rec['d_sp']:g} | {rec['mu']:g} | {theirs} | {ours} | "
            f"{diff} | {mc} | {_fmt(m['sphericity'])} / {pm['sphericity']} | {_fmt(m['roundness'])} / "
            f"{pm['roundness']} | {_fmt(m['roughness'])} / {pm['roughness']} | {per} | {rec['wall_s']:.0f} |"
        )
    lines.append("")
    if diffs:
        lines += [f"Mean of jamjax − paper over the {len(diffs)} rows: {sum(diffs) / len(diffs):+.3f}.", ""]
    if phis:
        lines += ["phi_G of the rough grains (eqn (3), the packing fraction of the subparticle packing, against Monte "
                  "Carlo within D/2 − 1/2), and the factor it would put on phi_J:", ""]  # fmt: skip
        for key, f in sorted(phis.items()):
            lines.append(f"* {key}: eqn (3) {f['eqn3']:.4f}, MC {f['mc']:.4f} ({f['subparticles']} subparticles, "
                         f"radius {f['radius']:.2f}): phi_J x {f['eqn3'] / f['mc']:.4f}")  # fmt: skip
        lines.append("")
    lines += default_wall_section(data, paper)
    lines += lammps_section(data, records)
    lines += factor_sections(data, paper)
    return "\n".join(lines)


def smoke_study(folder: Path) -> Path:
    """A study folder with two synthetic records of the paper's rows (no engine run)."""
    study = folder / "study"
    study.mkdir(parents=True, exist_ok=True)
    jam = dict(phi_init=0.1, rate=1e-5, ke_per_mass=1e-16, p_target=1e-5, dt_frac=0.02, max_steps=1000)
    cases = [dict(grain_type="regular_rough", d_sp=0.2, mu=0.0, realizations=2),
             dict(grain_type="regular_smooth", d_sp=0.2, mu=0.2, realizations=2)]  # fmt: skip
    (study / "study.json").write_text(json.dumps(dict(name="smoke", settings=dict(n_grains=4, jam=jam), cases=cases)))
    morph = dict(sphericity=0.9, roundness=0.8, roughness=0.04)
    recs = [dict(key=f"{c['grain_type']}_{c['d_sp']}_{c['mu']}", **c, status="ok", phi_J=[0.6, 0.61],
                 converged=[True, True], n_jammed=2, phi_j=0.605, phi_j_std=0.007, morphology=morph, details={},
                 wall_s=1.0, finished="2026-01-01T00:00:00") for c in cases]  # fmt: skip
    (study / "cases.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    return study


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--study", type=Path, action="append", default=[],
                    help="a `jamjax study` folder to copy the records from; repeat for more rows at the first's "
                         "protocol (e.g. another d_sp)")  # fmt: skip
    ap.add_argument("--data", type=Path, default=None, help=f"records kept for the report (default {DATA})")
    ap.add_argument("--report", type=Path, default=None, help=f"markdown report (default {REPORT})")
    ap.add_argument("--smoke", action="store_true", help="a synthetic two-case study, temp folder")
    ap.add_argument("--factor", action="append", default=[], metavar="FACTOR/LEVEL=STUDY",
                    help="a study run with one factor changed, e.g. seed/3=out/study_seed3 (repeat)")  # fmt: skip
    ap.add_argument(
        "--lammps",
        type=str,
        action="append",
        default=[],
        metavar="STUDY[=FACTOR/LEVEL]",
        help="jam the study's cases in LAMMPS fix rigid/small too (its libraries/ needed; resumable); "
        "=FACTOR/LEVEL keeps the records with that factor level's (given with --factor)",
    )
    ap.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="GRAIN/D_SP[/MU]",
        help="with --lammps: only these cases, in this order, e.g. rough/0.2 or rough/0.2/0.4 (repeat)",
    )
    ap.add_argument(
        "--bonded",
        action="store_true",
        help="with --lammps: the paper's bonded BPM grains (bpm/rotational) instead of rigid bodies",
    )
    ap.add_argument(
        "--lammps-realizations",
        type=int,
        default=None,
        metavar="R",
        help="with --lammps: the first R realizations of each case (default: all)",
    )
    ap.add_argument(
        "--lammps-from",
        type=int,
        default=0,
        metavar="K",
        help="with --lammps: start at realization K (default 0)",
    )
    a = ap.parse_args(argv)
    if a.lammps_realizations is not None and a.lammps_realizations < 1:
        ap.error(f"--lammps-realizations must be >= 1, got {a.lammps_realizations}")
    if a.lammps_from < 0:
        ap.error(f"--lammps-from must be >= 0, got {a.lammps_from}")
    if (a.only or a.lammps_realizations or a.bonded or a.lammps_from) and not a.lammps:
        ap.error("--only, --bonded, --lammps-realizations and --lammps-from go with --lammps")
    if a.smoke:
        tmp = Path(tempfile.mkdtemp(prefix="paper_tables_smoke_")) if a.data is None else a.data.parent
        a.study, a.data, a.report = [smoke_study(tmp)], a.data or tmp / "data", a.report or tmp / "paper-tables.md"
    a.data, a.report = a.data or DATA, a.report or REPORT
    for k, study in enumerate(a.study):
        if not (study / "study.json").is_file():
            ap.error(f"--study {study} is not a study folder (no study.json)")
        copy_study(study, a.data, more=k > 0)
    merged: set = set()
    for spec in a.factor:
        copy_factor(spec, a.data, merged)
    if a.smoke and not a.factor:  # the factor tables' code path: the smoke study as two levels
        for lv in ("1", "2"):
            copy_factor(f"seed/{lv}={a.study[0]}", a.data)
    if not (a.data / "cases.jsonl").is_file():
        ap.error(f"{a.data} holds no records: give --study FOLDER first")
    only = [_only(s) for s in a.only]
    for spec in a.lammps:
        folder, _, level = str(spec).partition("=")
        study, dest = Path(folder), a.data / "factors" / level if level else a.data
        if not (study / "study.json").is_file():
            ap.error(f"--lammps {study} is not a study folder (no study.json)")
        if level and not (dest / "cases.jsonl").is_file():
            ap.error(f"--lammps {spec}: give the level first (--factor {level}={study})")
        run_lammps(study, dest, only, a.lammps_realizations, bonded=a.bonded, first=a.lammps_from)
    bench.write_text(a.report, report(a.data))
    print(f"wrote {a.report}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
