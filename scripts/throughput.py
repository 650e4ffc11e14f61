"""Throughput as a user meets it: jammed packings per hour of ``jamjax jam`` on this machine, how much of
that the cores and the lanes give, LAMMPS beside it, and the time a run spends before its first step.

Every jamjax row runs the CLI in a subprocess, as a user would, so imports, compilation and the
stability certificate count; its wall time is the subprocess's. Rows (``--parts``):

* ``startup``: ``jamjax --help``; and ``jamjax jam --n N --max-steps 100 --no-certify`` (imports,
  compilation, insertion and 100 increments: an upper bound on the time to the first step) with an
  empty compilation cache, again with the cache it left (a second run), and with the cache off;
* ``spheres``: N spheres at ``--mu``, the default protocol, ``--realizations`` R jams: on one core
  (``taskset -c 0``, one worker, one lane, one job after the other), on one core with ``--lanes L``
  (a batch whose finished lanes take the next job), and on every core (the default: one worker per
  core). The last over the first is the all-cores speed-up;
* ``lammps``: the same scene, protocol and insertions in LAMMPS on one core (``jamjax.lammps.run``,
  ``--lammps-realizations`` jams one after the other), when its python module loads;
* ``grains``: the three rows of ``spheres`` for ``--grains`` G rigid grains of a one-grain library
  (``jamjax jam --library``, the default grain protocol, ``--grain-realizations`` jams). The library is
  ``--library``, by default the regular rough sphere grain at d_sp 0.2 (built once into the results'
  folder by ``jamjax grains build`` when missing);
* ``lammps-grains``: the same grains, protocol and insertions in LAMMPS ``fix rigid/small`` on one core
  (``--lammps-realizations`` jams).

One record per row is written atomically to ``--out`` as it finishes; a rerun skips stored rows
(``--fresh`` starts over), and ``--report`` writes the markdown table from the records (machine and
date beside it). ``--smoke`` runs the whole path on tiny scenes (64 spheres, 4 lattice-carved grains
with a 300-increment budget, temp folder), each kind of row once: no lanes rows, no all-cores grain row,
one ``--help`` and no cache-off start-up run.

Usage::

    .venv/bin/python scripts/throughput.py                       # N 1000, R 8; out/throughput.json
    .venv/bin/python scripts/throughput.py --no-certify --no-lanes   # the rows of docs/reports/throughput.md
    .venv/bin/python scripts/throughput.py --parts startup       # one part
    .venv/bin/python scripts/throughput.py --smoke
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from jamjax.workflows import bench
from jamjax.workflows.provenance import load_results, machine_info, save_results

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("startup", "spheres", "lammps", "grains", "lammps-grains")
SMOKE = dict(n=64, realizations=2, lanes=2, lammps_realizations=1, max_steps=60000, grains=4, grain_realizations=2,
             grain_max_steps=300, rounds=1)  # fmt: skip
#: the rows (by the name after the part, so LAMMPS's sphere row "lammps/one-core" too) that run in every round;
#: the others run once: the all-cores and LAMMPS ratios are taken round by round between them
ROUNDS = ("one-core", "all-cores", "all-cores-no-helper")
#: how the default library is built (the grain of the paper's Table 3 at d_sp 0.2)
LIBRARY_BUILD = ["grains", "build", "--envelope", "sphere", "--d-sp", "0.2", "--surface", "rough", "--n-grains", "1",
                 "--seed", "0"]  # fmt: skip
#: a protocol that jams 64 spheres in seconds (the tests' FAST scene), for --smoke only
SMOKE_PROTOCOL = {"phi_init": 0.3, "rate": 5e-4, "gain": 3e-5, "ke_per_mass": 1e-14}
_CLI_FLAG = {"phi_init": "--phi-init", "rate": "--rate", "gain": "--gain", "ke_per_mass": "--ke-stop",
             "max_steps": "--max-steps"}  # fmt: skip


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--n", type=int, default=None, help="spheres per packing (default 1000)")
    p.add_argument("--mu", type=float, default=0.2)
    p.add_argument("--realizations", "-R", type=int, default=None, help="jams per jamjax row (default 8)")
    p.add_argument("--lanes", type=int, default=None, help="lanes of the one-core batch row (default 4)")
    p.add_argument(
        "--lammps-realizations",
        type=int,
        default=None,
        help="LAMMPS jams, the first of the jamjax rows' insertions (default 8: all of them)",
    )
    p.add_argument("--max-steps", type=int, default=None, help="step budget per jam (default: the protocol's)")
    p.add_argument("--grains", type=int, default=None, help="grains per packing in the grain rows (default 50)")
    p.add_argument("--grain-realizations", type=int, default=None, help="jams per jamjax grain row (default 8)")
    p.add_argument("--grain-max-steps", type=int, default=None, help="step budget per grain jam")
    p.add_argument(
        "--library",
        type=Path,
        default=None,
        help="one-grain library of the grain rows (default: the rough d_sp 0.2 grain, built when missing)",
    )
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    p.add_argument("--no-lanes", action="store_true", help="skip the one-core row with lanes (the longest)")
    p.add_argument("--no-certify", action="store_true", help="jam without the stability certificate")
    p.add_argument("--out", type=Path, default=None, help="results (default out/throughput.json)")
    p.add_argument("--report", type=Path, default=None, help="markdown table (default docs/reports/throughput.md)")
    p.add_argument(
        "--rounds",
        type=int,
        default=None,
        help="rounds of the one-core and all-cores rows, in turn within each round (default 3; 1 with --smoke): "
        "the speed of a shared machine drifts between minutes, so their ratios are taken round by round",
    )
    p.add_argument("--fresh", action="store_true", help="ignore (and overwrite) records already in --out")
    p.add_argument("--smoke", action="store_true", help="a tiny run of the whole code path (temp folder)")
    a = p.parse_args(argv)
    defaults = SMOKE if a.smoke else dict(n=1000, realizations=8, lanes=4, lammps_realizations=8, max_steps=None,
                                          grains=50, grain_realizations=8, grain_max_steps=None, rounds=3)  # fmt: skip
    for key, val in defaults.items():
        if getattr(a, key) is None:
            setattr(a, key, val)
    if a.smoke:
        tmp = bench.smoke_folder(a.out, "throughput")
        a.out, a.report = a.out or tmp / "throughput.json", a.report or tmp / "throughput.md"
    a.out = a.out or ROOT / "out" / "throughput.json"
    a.report = a.report or ROOT / "docs" / "reports" / "throughput.md"
    for key in ("n", "realizations", "lanes", "lammps_realizations", "grains", "grain_realizations", "rounds"):
        if getattr(a, key) < 1:
            p.error(f"--{key.replace('_', '-')} must be >= 1")
    for key in ("max_steps", "grain_max_steps"):
        if getattr(a, key) is not None and getattr(a, key) < 1:
            p.error(f"--{key.replace('_', '-')} must be >= 1")
    if a.library is not None and not a.library.is_file():
        p.error(f"--library {a.library} does not exist")
    return a


def _jamjax() -> list[str]:
    exe = Path(sys.executable).with_name("jamjax")
    return [str(exe)] if exe.exists() else [sys.executable, "-c", "from jamjax.cli import main; main()"]


def _pinned(cmd: list[str]) -> list[str]:
    """``cmd`` on core 0 only (taskset; the worker count is then 1 by construction)."""
    if shutil.which("taskset") is None:
        raise SystemExit("taskset (util-linux) is needed for the one-core rows")
    return ["taskset", "-c", "0", *cmd]


def timed(cmd: list[str], env: dict | None = None, ok=(0,)) -> tuple[float, subprocess.CompletedProcess]:
    """Wall time of ``cmd`` from start to exit, and its result (stderr shown on an unexpected exit code)."""
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})}, cwd=ROOT)
    wall = time.perf_counter() - t0
    if r.returncode not in ok:
        raise SystemExit(f"{' '.join(cmd)} exited {r.returncode}:\n{r.stderr[-3000:]}")
    return wall, r


def startup_rows(a) -> dict:
    rows = {}
    walls = [timed([*_jamjax(), "--help"])[0] for _ in range(1 if a.smoke else 3)]
    rows["startup/help"] = {"what": "jamjax --help", "wall_s": min(walls), "walls_s": walls}
    cmd = [*_jamjax(), "jam", "--n", str(a.n), "--mu", str(a.mu), "-r", "1", "--workers", "1"]
    cmd += ["--max-steps", "100", "--no-certify", "--no-progress", "--json"]
    runs = [
        ("startup/cold", "first run, empty compilation cache"),
        ("startup/warm", "second run, the cache the first left"),
    ]
    if not a.smoke:  # the same command again, with another setting: nothing for the smoke run to check
        runs.append(("startup/nocache", "compilation cache off"))
    with tempfile.TemporaryDirectory(prefix="throughput_xla_") as cache:
        for key, what in runs:
            setting = "off" if key == "startup/nocache" else cache
            wall, _ = timed(cmd, env={"JAMJAX_XLA_CACHE": setting}, ok=(3,))  # 3: not jammed (100 steps)
            rows[key] = {"what": f"jam --n {a.n}, 100 increments: {what}", "wall_s": wall, "command": " ".join(cmd)}
    return rows


def jam_row(a, what: str, cmd: list[str], ok=(0,), env: dict | None = None) -> dict:
    with tempfile.TemporaryDirectory(prefix="throughput_") as tmp:
        out = Path(tmp) / "jam.json"
        wall, _ = timed([*cmd, "--out", str(out)], env=env, ok=ok)
        d = json.loads(out.read_text())
    phis = d["phi_J"] if isinstance(d["phi_J"], list) else [d["phi_J"]]
    return {
        "what": what,
        "wall_s": wall,
        "packings": len(phis),
        "packings_per_hour": 3600.0 * len(phis) / wall,
        "phi_J": phis,
        "steps": d.get("steps"),
        "stable": d.get("stable"),
        "command": " ".join([*(f"{k}={v}" for k, v in (env or {}).items()), *cmd]),
    }


def _overrides(a) -> dict:
    """What the rows change of ``Protocol.default()``: the step budget, and the smoke scene's protocol."""
    out = dict(SMOKE_PROTOCOL) if a.smoke else {}
    if a.max_steps:
        out["max_steps"] = a.max_steps
    return out


def _grain_overrides(a) -> dict:
    """What the grain rows change of ``Protocol.default_grains()``: the step budget."""
    return {"max_steps": a.grain_max_steps} if a.grain_max_steps else {}


def batch_rows(a, part: str, base: list[str], ok=(0,)) -> dict:
    """The one-core, one-core-with-lanes and all-cores rows of the jam command ``base``."""
    if a.no_certify:
        base = [*base, "--no-certify"]
    cores = os.cpu_count() or 1
    one_worker = ["--workers", "1", "--lanes"]
    rows = {
        f"{part}/one-core": lambda: jam_row(a, "one core, one lane", _pinned([*base, *one_worker, "1"]), ok),
        f"{part}/one-core-lanes": lambda: jam_row(
            a, f"one core, {a.lanes} lanes with refill", _pinned([*base, *one_worker, str(a.lanes)]), ok
        ),
        f"{part}/all-cores": lambda: jam_row(a, f"all cores ({cores} workers, the default)", base, ok),
        f"{part}/all-cores-no-helper": lambda: jam_row(
            a, f"all cores ({cores} workers), no helper thread (JAMJAX_HELPER=0)", base, ok, env={"JAMJAX_HELPER": "0"}
        ),
    }
    if a.smoke:  # lanes with refill and JAMJAX_HELPER=0 run the other rows' code paths (the engine tests cover them)
        del rows[f"{part}/one-core-lanes"], rows[f"{part}/all-cores-no-helper"]
    return rows


def sphere_rows(a) -> dict:
    base = [*_jamjax(), "jam", "--n", str(a.n), "--mu", str(a.mu), "-r", str(a.realizations), "--no-progress"]
    for key, val in _overrides(a).items():
        base += [_CLI_FLAG[key], repr(val)]
    return batch_rows(a, "spheres", base)


def library(a) -> Path:
    """The grain rows' library: ``--library``, else the default one in the results' folder (built if missing)."""
    if a.library is not None:
        return a.library
    path = a.out.parent / "lib_rough_0.2.npz"
    if not path.is_file():
        path.parent.mkdir(parents=True, exist_ok=True)
        if a.smoke:  # a lattice-carved stand-in: the smoke run checks the code path, not the grain
            bench.smoke_library(0.2).save(path)
        else:
            print(f"building the grain library {path} (once)", file=sys.stderr, flush=True)
            timed([*_jamjax(), *LIBRARY_BUILD, "--out", str(path)])
    return path


def grain_settings(a) -> dict:
    """What a grain row was measured with (kept in each grain record: a rerun with other settings redoes it)."""
    lib = library(a)
    return {"grains": a.grains, "mu": a.mu, "realizations": a.grain_realizations, "lanes": a.lanes,
            "lammps_realizations": a.lammps_realizations, "protocol_overrides": _grain_overrides(a),
            "library": str(lib.relative_to(ROOT) if lib.is_relative_to(ROOT) else lib),
            "library_build": None if a.library or a.smoke else " ".join(["jamjax", *LIBRARY_BUILD])}  # fmt: skip


def grain_rows(a) -> dict:
    base = [*_jamjax(), "jam", "--library", str(library(a)), "--grains", str(a.grains), "--mu", str(a.mu)]
    base += ["-r", str(a.grain_realizations), "--no-progress"]
    if a.grain_max_steps:
        base += ["--max-steps", str(a.grain_max_steps)]
    # a smoke run's budget is too short to jam: the CLI then exits 3 and still writes its JSON
    return batch_rows(a, "grains", base, ok=(0, 3) if a.smoke else (0,))


_LAMMPS_CHILD = """
import json, sys, time
from functools import partial
from jamjax.engine import Protocol, System
from jamjax.lammps.run import jam_grains, jam_spheres
spec = json.loads(sys.argv[1])
system = System(n=spec["n"], mu=spec["mu"])
if spec["library"] is None:  # spheres
    pr, jam = Protocol.default(**spec["overrides"]), jam_spheres
else:
    from jamjax.grains import GrainLibrary
    pr, jam = Protocol.default_grains(**spec["overrides"]), partial(jam_grains, GrainLibrary.load(spec["library"]))
rows = []
for r in range(spec["realizations"]):
    t0 = time.perf_counter()
    res = jam(system, pr, realization=r)
    rows.append({"phi_J": res.phi_J, "steps": res.steps, "wall_s": time.perf_counter() - t0, "converged": res.converged,
                 "lammps_version": res.lammps_version})
print(json.dumps(rows))
"""


def lammps_row(a, grains: bool = False) -> dict | None:
    from jamjax.lammps.run import lammps_available

    _, why = lammps_available()
    if why is not None:
        print(f"LAMMPS row skipped: {why}", file=sys.stderr)
        return None
    spec = {"n": a.grains if grains else a.n, "mu": a.mu, "realizations": a.lammps_realizations,
            "overrides": _grain_overrides(a) if grains else _overrides(a),
            "library": str(library(a)) if grains else None}  # fmt: skip
    wall, r = timed(_pinned([sys.executable, "-c", _LAMMPS_CHILD, json.dumps(spec)]))
    jams = json.loads(r.stdout.splitlines()[-1])
    return {
        "what": f"LAMMPS, one core (1 MPI rank{', fix rigid/small' if grains else ''}), the same law, protocol and "
        "insertions",
        "wall_s": wall,
        "packings": len(jams),
        "packings_per_hour": 3600.0 * len(jams) / wall,
        "phi_J": [j["phi_J"] for j in jams],
        "steps": [j["steps"] for j in jams],
        "jam_walls_s": [j["wall_s"] for j in jams],
        "lammps_version": jams[0]["lammps_version"],
    }


def run(a) -> dict:
    proto = {"n": a.n, "mu": a.mu, "realizations": a.realizations, "lanes": a.lanes,
             "lammps_realizations": a.lammps_realizations, "protocol_overrides": _overrides(a),
             "certify": not a.no_certify}  # fmt: skip
    doc = load_results(a.out, proto, a.fresh)
    done = {rec["key"] for rec in doc["records"]}

    def store(key: str, rec: dict | None):
        if rec is None:
            return
        doc["records"].append({"key": key, **rec, "machine": machine_info()})
        save_results(a.out, doc)
        print(f"{key}: {rec['wall_s']:.1f} s", file=sys.stderr, flush=True)

    if "startup" in a.parts and not {"startup/help", "startup/cold"} <= done:
        for key, rec in startup_rows(a).items():
            store(key, rec)

    def rows_in_rounds(rows: dict, extra: dict | None = None):
        """The rows once each (round 0), then the rows of ROUNDS again in rounds 1.. (key ``KEY@ROUND``)."""
        for rnd in range(a.rounds):
            for key, row in rows.items():
                if rnd and key.split("/", 1)[1] not in ROUNDS:
                    continue
                k = key if rnd == 0 else f"{key}@{rnd}"
                if k not in done and not (a.no_lanes and key.endswith("/one-core-lanes")):
                    rec = row()
                    store(k, None if rec is None else {**rec, "round": rnd, **(extra or {})})

    if {"spheres", "lammps"} & set(a.parts):  # LAMMPS's sphere row runs in the rounds too (its grain row once)
        rows = sphere_rows(a) if "spheres" in a.parts else {}
        if "lammps" in a.parts:
            rows["lammps/one-core"] = lambda: lammps_row(a)
        rows_in_rounds(rows)
    if {"grains", "lammps-grains"} & set(a.parts):
        settings = grain_settings(a)
        stale = {r["key"] for r in doc["records"] if r["key"].startswith("grains/") and r.get("settings") != settings}
        doc["records"] = [r for r in doc["records"] if r["key"] not in stale]
        done -= stale
        rows = grain_rows(a) if "grains" in a.parts else {}
        if "lammps-grains" in a.parts:
            rows["grains/lammps-one-core"] = lambda: lammps_row(a, grains=True)
        if a.smoke:  # the grains' batch rows run the spheres' code: one row of each kind is enough here
            rows.pop("grains/all-cores", None)
        rows_in_rounds(rows, {"settings": settings})
    return doc


def batch_table(
    rec: dict, part: str, lammps_key: str, certify: bool, title: str, note: str = "", goal: float | None = None
) -> list[str]:
    """The markdown table of one part's rows (one core, lanes, all cores, LAMMPS) and what it shows."""
    keys = [f"{part}/one-core", f"{part}/one-core-lanes", f"{part}/all-cores", f"{part}/all-cores-no-helper",
            lammps_key]  # fmt: skip
    rec = merge_rounds(rec)
    rows = [k for k in keys if k in rec]
    if not rows:
        return []
    one = rec.get(f"{part}/one-core")
    lines = [
        f"{title}{'' if certify else ', without the certificate (--no-certify)'}",
        "",
        *([note, ""] if note else []),
        "| run | packings | wall (s) | packings / hour | vs one core | mean phi_J | certified |",
        "|---|---|---|---|---|---|---|",
    ]
    for k in rows:
        r = rec[k]
        ratio = f"{1 / vs_one(one, r):.2f}x" if one else "–"
        mean, _ = bench.mean_std(r["phi_J"])
        lines.append(
            f"| {r['what']} | {r['packings']} | {r['wall_s']:.0f} | {r['packings_per_hour']:.0f} | {ratio} | "
            f"{mean:.4f} | {bench.certified(r)} |"
        )
    if not certify:
        lines += ["", "Without the certificate (`--no-certify`): these rows measure the jam alone; what the "
                  "certificate adds, per size and solver: [certificate cost](certificate_cost.md)."]  # fmt: skip
    if one and f"{part}/all-cores" in rec:
        allc = rec[f"{part}/all-cores"]
        x = vs_one(one, allc)
        steps = [sum(r["steps"]) if isinstance(r.get("steps"), list) else None for r in (one, allc)]
        work = (f" The all-cores run stepped {steps[1] / steps[0]:.2f}x the increments of the one-core run (the "
                "same realizations, jammed along other paths)." if None not in steps and steps[0] != steps[1]
                else "")  # fmt: skip
        aim = f" (the goal: at most {goal:g}x on two cores; {'met' if x <= goal else 'not met'})" if goal else ""
        lines += ["", f"All cores took {x:.2f}x the one-core wall{spread(one, allc)} for the same {one['packings']} "
                  f"packings{aim}.{work}"]  # fmt: skip
        lines += queue_bound(allc, one)
        alone = rec.get(f"{part}/all-cores-no-helper")
        if alone:
            same = "the same" if alone.get("steps") == allc.get("steps") else "other"
            y = vs_one(one, alone)
            lines += ["", f"Without the helper thread (`JAMJAX_HELPER=0`) all cores took {y:.2f}x the one-core "
                      f"wall{spread(one, alone)} (median {alone['wall_s']:.0f} s against {allc['wall_s']:.0f} s with "
                      f"it; {same} increments per job)."]  # fmt: skip
    if one and lammps_key in rec:
        lam = rec[lammps_key]
        x = 1 / vs_one(one, lam)
        extra = " and the certificate" if certify else ""
        by_round = spread(one, lam, invert=True)
        lines += ["", f"On one core LAMMPS jams {x:.2f}x as many packings per hour as jamjax{by_round} (both walls "
                  f"from process start to exit; jamjax's include compilation{extra})."]  # fmt: skip
    lines.append("")
    return lines


def merge_rounds(rec: dict) -> dict:
    """Records by key with the rounds of a row (``KEY``, ``KEY@1``, ...) merged: ``wall_s`` the median over
    the rounds, ``walls_by_round`` {round: wall}; other fields from round 0."""
    import numpy as np

    rounds: dict = {}
    for k, r in rec.items():
        base, _, rnd = k.partition("@")
        rounds.setdefault(base, {})[int(rnd or 0)] = r
    merged = {}
    for base, by_round in rounds.items():
        if 0 not in by_round:
            continue
        first = dict(by_round[0])
        first["walls_by_round"] = {n: r["wall_s"] for n, r in sorted(by_round.items())}
        first["wall_s"] = float(np.median(list(first["walls_by_round"].values())))
        if "packings" in first:
            first["packings_per_hour"] = 3600.0 * first["packings"] / first["wall_s"]
        merged[base] = first
    return merged


def round_ratios(one: dict, r: dict) -> list[float]:
    """``r``'s wall over the one-core row's, per packing, in each round both ran in (walls minutes apart)."""
    a, b = one.get("walls_by_round", {}), r.get("walls_by_round", {})
    scale = one["packings"] / r["packings"]
    return [b[n] / a[n] * scale for n in sorted(set(a) & set(b))]


def vs_one(one: dict, r: dict) -> float:
    """The median of :func:`round_ratios`, else (no common round) the ratio of the rows' medians."""
    import numpy as np

    xs = round_ratios(one, r)
    return float(np.median(xs)) if xs else r["wall_s"] / one["wall_s"] * one["packings"] / r["packings"]


def spread(one: dict, r: dict, invert: bool = False) -> str:
    """`` (median of n rounds: x, y, z)``, each of :func:`round_ratios` (or its inverse: packings per hour
    against the one-core row's), when ``r`` and the one-core row ran in more than one round together."""
    xs = round_ratios(one, r)
    if len(xs) < 2:
        return ""
    return f" (median of {len(xs)} rounds: " + ", ".join(f"{1 / x if invert else x:.2f}x" for x in xs) + ")"


def queue_bound(allc: dict, one: dict) -> list[str]:
    """What the shared queue alone allows the all-cores row with one core per job: its jobs' increments, in
    queue order, on its workers, each worker taking the next job as its last one ends, at the one-core row's
    cost per increment and nothing else (no start-up, no compilation, no load, no helper thread)."""
    steps = allc.get("steps")
    if not isinstance(steps, list) or not steps or not isinstance(one.get("steps"), list):
        return []
    workers = min(int(allc["machine"].get("cores") or 1), len(steps))
    if workers < 2:
        return []
    bound = bench.queue_makespan(steps, workers) / sum(one["steps"])
    even = sum(steps) / workers / sum(one["steps"])
    x = vs_one(one, allc)
    return ["", f"The queue alone sets a floor for one core per job: these {len(steps)} jobs' increments (from "
            f"{min(steps):,} to {max(steps):,}), taken in queue order by {workers} workers that each start the next "
            f"job when their last one ends, end at {bound:.2f}x the one-core run's increments ({even:.2f}x if they "
            f"evened out). Measured {x:.2f}x ({x - bound:+.2f}x): below the floor is what the last jobs gain from the "
            "kernel's helper thread on the cores that finished workers free, above it the workers' start-up, "
            "compilation and the load."]  # fmt: skip


def report(doc: dict, path: Path) -> str:
    rec = {r["key"]: r for r in doc["records"]}
    pr = doc["protocol"]
    lines = [
        "# Report: throughput",
        "",
        "Jammed packings per hour of `jamjax jam` as a user runs it (a subprocess: imports and compilation",
        "included), what the cores and lanes give, LAMMPS beside it, and the time before the first step. How",
        "the engine batches and spreads work: [the batches guide](../batch.md).",
        "",
        "To regenerate (rows already in `out/throughput.json` are kept; `--fresh` starts over):",
        "",
        "```bash",
        f".venv/bin/python scripts/throughput.py{' --no-certify' if not pr.get('certify', True) else ''}"
        f"{'' if 'spheres/one-core-lanes' in rec else ' --no-lanes'}",
        "```",
        "",
    ]
    m = dict(doc["records"][0]["machine"], load_avg_1min=None) if doc["records"] else {}
    loads = [r["machine"].get("load_avg_1min") for r in doc["records"]]
    loads = [x for x in loads if isinstance(x, (int, float))]
    load = f" (1-min load {min(loads):.1f}-{max(loads):.1f} at the rows' ends)" if loads else ""
    changed = ", ".join(f"{k} {v:g}" for k, v in pr.get("protocol_overrides", {}).items())
    commits = list(dict.fromkeys(str(r["machine"].get("engine_commit")) for r in doc["records"]))
    where = bench.machine_line(m).replace(f"engine {m.get('engine_commit')}", "engine " + ", ".join(commits))
    lines += [f"Measured on {where}{load}, one row after the other.", ""]
    certify = pr.get("certify", True)
    lines += batch_table(
        rec, "spheres", "lammps/one-core", certify,
        f"## {pr['n']} spheres, mu = {pr['mu']:g}, the default protocol{f' ({changed})' if changed else ''}",
        goal=0.55,
    )  # fmt: skip
    gs = next((r["settings"] for k, r in rec.items() if k.startswith("grains/")), None)
    if gs:
        gchanged = ", ".join(f"{k} {v:g}" for k, v in gs["protocol_overrides"].items())
        built = f" (built by `{gs['library_build']}`)" if gs.get("library_build") else ""
        lines += batch_table(
            rec, "grains", "grains/lammps-one-core", certify,
            f"## {gs['grains']} rigid grains, mu = {gs['mu']:g}, the default grain protocol"
            f"{f' ({gchanged})' if gchanged else ''}",
            f"One grain shape, `{gs['library']}`{built}, jammed by `jamjax jam --library` with "
            f"`--grains {gs['grains']}`.",
        )  # fmt: skip
    st = [k for k in ("startup/help", "startup/cold", "startup/warm", "startup/nocache") if k in rec]
    if st:
        lines += ["## Before the first step", "", "| what | wall (s) |", "|---|---|"]
        lines += [f"| {rec[k]['what']} | {rec[k]['wall_s']:.1f} |" for k in st]
        if "startup/warm" in rec:
            w = rec["startup/warm"]["wall_s"]
            lines += ["", f"A second run reaches its 100th increment {w:.1f} s after it starts (the goal: at most 5 s; "
                      f"{'met' if w <= 5 else 'not met'})."]  # fmt: skip
        lines.append("")
    text = "\n".join(lines)
    bench.write_text(path, text)
    return text


def main(argv=None) -> int:
    a = parse_args(argv)
    doc = run(a)
    print(report(doc, a.report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
