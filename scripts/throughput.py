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
  ``--lammps-realizations`` jams one after the other), when its python module loads.

One record per row is written atomically to ``--out`` as it finishes; a rerun skips stored rows
(``--fresh`` starts over), and ``--report`` writes the markdown table from the records (machine and
date beside it). ``--smoke`` runs the whole path in a minute (64 spheres, temp folder).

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
PARTS = ("startup", "spheres", "lammps")
SMOKE = dict(n=64, realizations=2, lanes=2, lammps_realizations=1, max_steps=60000)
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
    p.add_argument("--lammps-realizations", type=int, default=None, help="LAMMPS jams (default 2)")
    p.add_argument("--max-steps", type=int, default=None, help="step budget per jam (default: the protocol's)")
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    p.add_argument("--no-lanes", action="store_true", help="skip the one-core row with lanes (the longest)")
    p.add_argument("--no-certify", action="store_true", help="jam without the stability certificate")
    p.add_argument("--out", type=Path, default=None, help="results (default out/throughput.json)")
    p.add_argument("--report", type=Path, default=None, help="markdown table (default docs/reports/throughput.md)")
    p.add_argument("--fresh", action="store_true", help="ignore (and overwrite) records already in --out")
    p.add_argument("--smoke", action="store_true", help="a tiny run of the whole code path (temp folder)")
    a = p.parse_args(argv)
    defaults = SMOKE if a.smoke else dict(n=1000, realizations=8, lanes=4, lammps_realizations=2, max_steps=None)
    for key, val in defaults.items():
        if getattr(a, key) is None:
            setattr(a, key, val)
    if a.smoke:
        tmp = bench.smoke_folder(a.out, "throughput")
        a.out, a.report = a.out or tmp / "throughput.json", a.report or tmp / "throughput.md"
    a.out = a.out or ROOT / "out" / "throughput.json"
    a.report = a.report or ROOT / "docs" / "reports" / "throughput.md"
    for key in ("n", "realizations", "lanes", "lammps_realizations"):
        if getattr(a, key) < 1:
            p.error(f"--{key.replace('_', '-')} must be >= 1")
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
    walls = [timed([*_jamjax(), "--help"])[0] for _ in range(3)]
    rows["startup/help"] = {"what": "jamjax --help", "wall_s": min(walls), "walls_s": walls}
    cmd = [*_jamjax(), "jam", "--n", str(a.n), "--mu", str(a.mu), "-r", "1", "--workers", "1"]
    cmd += ["--max-steps", "100", "--no-certify", "--no-progress", "--json"]
    with tempfile.TemporaryDirectory(prefix="throughput_xla_") as cache:
        for key, setting, what in (
            ("startup/cold", cache, "first run, empty compilation cache"),
            ("startup/warm", cache, "second run, the cache the first left"),
            ("startup/nocache", "off", "compilation cache off"),
        ):
            wall, _ = timed(cmd, env={"JAMJAX_XLA_CACHE": setting}, ok=(3,))  # 3: not jammed (100 steps)
            rows[key] = {"what": f"jam --n {a.n}, 100 increments: {what}", "wall_s": wall, "command": " ".join(cmd)}
    return rows


def jam_row(a, what: str, cmd: list[str]) -> dict:
    with tempfile.TemporaryDirectory(prefix="throughput_") as tmp:
        out = Path(tmp) / "jam.json"
        wall, _ = timed([*cmd, "--out", str(out)])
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
        "command": " ".join(cmd),
    }


def _overrides(a) -> dict:
    """What the rows change of ``Protocol.default()``: the step budget, and the smoke scene's protocol."""
    out = dict(SMOKE_PROTOCOL) if a.smoke else {}
    if a.max_steps:
        out["max_steps"] = a.max_steps
    return out


def sphere_rows(a) -> dict:
    base = [*_jamjax(), "jam", "--n", str(a.n), "--mu", str(a.mu), "-r", str(a.realizations), "--no-progress"]
    if a.no_certify:
        base.append("--no-certify")
    for key, val in _overrides(a).items():
        base += [_CLI_FLAG[key], repr(val)]
    cores = os.cpu_count() or 1
    one_worker = ["--workers", "1", "--lanes"]
    return {
        "spheres/one-core": lambda: jam_row(a, "one core, one lane", _pinned([*base, *one_worker, "1"])),
        "spheres/one-core-lanes": lambda: jam_row(
            a, f"one core, {a.lanes} lanes with refill", _pinned([*base, *one_worker, str(a.lanes)])
        ),
        "spheres/all-cores": lambda: jam_row(a, f"all cores ({cores} workers, the default)", base),
    }


_LAMMPS_CHILD = """
import json, sys, time
from jamjax.engine import Protocol, System
from jamjax.lammps.run import jam_spheres
n, mu, R = int(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
pr = Protocol.default(**json.loads(sys.argv[4]))
rows = []
for r in range(R):
    t0 = time.perf_counter()
    res = jam_spheres(System(n=n, mu=mu), pr, realization=r)
    rows.append({"phi_J": res.phi_J, "steps": res.steps, "wall_s": time.perf_counter() - t0, "converged": res.converged,
                 "lammps_version": res.lammps_version})
print(json.dumps(rows))
"""


def lammps_row(a) -> dict | None:
    from jamjax.lammps.run import lammps_available

    _, why = lammps_available()
    if why is not None:
        print(f"LAMMPS row skipped: {why}", file=sys.stderr)
        return None
    cmd = [sys.executable, "-c", _LAMMPS_CHILD, str(a.n), str(a.mu), str(a.lammps_realizations)]
    cmd.append(json.dumps(_overrides(a)))
    wall, r = timed(_pinned(cmd))
    jams = json.loads(r.stdout.splitlines()[-1])
    return {
        "what": "LAMMPS, one core (1 MPI rank), the same law, protocol and insertions",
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
    if "spheres" in a.parts:
        for key, row in sphere_rows(a).items():
            if key not in done and not (a.no_lanes and key == "spheres/one-core-lanes"):
                store(key, row())
    if "lammps" in a.parts and "lammps/one-core" not in done:
        store("lammps/one-core", lammps_row(a))
    return doc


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
    order = ("spheres/one-core", "spheres/one-core-lanes", "spheres/all-cores", "lammps/one-core")
    rows = [k for k in order if k in rec]
    if rows:
        one = rec.get("spheres/one-core")
        lines += [
            f"## {pr['n']} spheres, mu = {pr['mu']:g}, the default protocol{f' ({changed})' if changed else ''}"
            f"{'' if pr.get('certify', True) else ', without the certificate (--no-certify)'}",
            "",
            "| run | packings | wall (s) | packings / hour | vs one core | mean phi_J | certified |",
            "|---|---|---|---|---|---|---|",
        ]
        for k in rows:
            r = rec[k]
            ratio = f"{one['wall_s'] / r['wall_s'] * r['packings'] / one['packings']:.2f}x" if one else "–"
            mean, _ = bench.mean_std(r["phi_J"])
            cert = bench.certified(r)
            lines.append(
                f"| {r['what']} | {r['packings']} | {r['wall_s']:.0f} | {r['packings_per_hour']:.0f} | {ratio} | "
                f"{mean:.4f} | {cert} |"
            )
        if not pr.get("certify", True):
            lines += ["", "Without the certificate (`--no-certify`): these rows measure the jam alone; what the "
                      "certificate adds, per size and solver: [certificate cost](certificate_cost.md)."]  # fmt: skip
        if one and "spheres/all-cores" in rec:
            allc = rec["spheres/all-cores"]
            x = allc["wall_s"] / one["wall_s"]
            lines += ["", f"All cores took {x:.2f}x the one-core wall for the same {one['packings']} packings "
                      f"(the goal: at most 0.55x on two cores; {'met' if x <= 0.55 else 'not met'})."]  # fmt: skip
        if one and "lammps/one-core" in rec:
            lam = rec["lammps/one-core"]
            x = lam["packings_per_hour"] / one["packings_per_hour"]
            extra = " and the certificate" if pr.get("certify", True) else ""
            lines += ["", f"On one core LAMMPS jams {x:.2f}x as many packings per hour as jamjax (both walls from "
                      f"process start to exit; jamjax's include compilation{extra})."]  # fmt: skip
        lines.append("")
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
