#!/usr/bin/env python
"""What accuracy costs in time, resolved to 0.001 in phi_J by paired realizations.

Every protocol of a system jams the same insertions (seed 0, realization r: the same positions, and
for grains the same orientations), so the difference phi_J(protocol, r) - phi_J(reference, r) is
paired and its standard error is that of the mean of the per-realization differences. What the
reference is: the paper's compression rate (a strain cap of 1e-6 per increment) from the paper's
start (phi 0.1), the rest as jamjax's default for that family. Each protocol is then described by

* its **bias**: the mean paired difference from the reference (± its standard error);
* its **spread**: the standard deviation of phi_J over its realizations (what a user sees from
  realization to realization, and what averaging removes);
* its **cost**: steps per realization (mean), particle-steps (steps x bodies) and core-seconds per
  realization on the stated machine (the wall of the block times its workers, over its jams).

Systems: 1000 spheres at mu = 0.2 and mu = 0, and 50 regular rough grains (d_sp 0.2, mu = 0.2, the
throughput report's recipe; the carving is docs/reports/data/accuracy_grain.npz, built there when
missing, and each grain block records its fingerprint). Work runs in blocks of ``--block``
realizations of one protocol on all cores (lane refill over worker processes), round by round (every
protocol's first block, then the second ...); after ``--rounds`` blocks, a protocol whose paired bias
still has a standard error above ``--target-se`` gets more blocks, up to ``--max-rounds``, the
reference's block of the same insertions first. The JSON (``--out``) is rewritten atomically after
each block, so a killed run resumes where it stopped and a later run with larger limits extends it;
``--max-minutes`` starts no new block after that long.

``--plot-only`` prints the table and the recommended protocol per target accuracy, and draws the
figure (``--figure``): one panel per system, |bias| against particle-steps per realization (each
label gives the signed bias and the core-seconds), error bars of 2 standard errors, the Pareto front,
the default starred. ``--report FILE`` also rewrites the generated block of that report
(docs/reports/accuracy.md). ``--smoke``: tiny systems and three protocols, a few hundred steps,
beside ``--out`` or in a temp folder.

    .venv/bin/python scripts/accuracy_vs_time.py                # 16 realizations, more until s.e. <= 0.001
    .venv/bin/python scripts/accuracy_vs_time.py --systems spheres_mu0.2 --max-rounds 8
    .venv/bin/python scripts/accuracy_vs_time.py --plot-only
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

from jamjax.workflows import bench

ROOT = Path(__file__).resolve().parents[1]
# the throughput report's recipe, kept beside the records: a rebuild elsewhere would be another carving
LIBRARY = ROOT / "docs" / "reports" / "data" / "accuracy_grain.npz"
REFERENCE_RATE = 1e-6  # the paper's strain cap per increment (Section 3.2)

#: systems in priority order: key -> (family, bodies, mu)
SYSTEMS = {
    "spheres_mu0.2": ("spheres", 1000, 0.2),
    "grains_mu0.2": ("grains", 50, 0.2),
    "spheres_mu0": ("spheres", 1000, 0.0),
}
SMOKE_SYSTEMS = {"spheres_mu0.2": ("spheres", 64, 0.2), "grains_mu0.2": ("grains", 6, 0.2)}
SMOKE_PROTOCOLS = ("reference", "default", "dt_0.05")

BOTH = ("spheres", "grains")
#: protocols in priority order: key -> (label, overrides of the family's default, families)
PROTOCOLS = {
    "reference": ("paper's cap 1e-6", dict(rate=REFERENCE_RATE), BOTH),
    "default": ("jamjax default", {}, BOTH),
    "rate_2e-4": ("cap 2e-4", dict(rate=2e-4), ("spheres",)),
    "rate_5e-5": ("cap 5e-5", dict(rate=5e-5), ("grains",)),
    "rate_1e-5": ("cap 1e-5", dict(rate=1e-5), ("spheres",)),
    "rate_2e-6": ("cap 2e-6", dict(rate=2e-6), ("grains",)),
    "dt_0.05": ("dt 0.05 t_c", dict(dt_frac=0.05), BOTH),
    "adaptive_1e-2": ("adaptive, I <= 1e-2", dict(schedule="adaptive", inertial=1e-2, rate=2e-4), BOTH),
    "ke_1e-12": ("KE stop 1e-12", dict(ke_per_mass=1e-12), BOTH),
    "dt_0.01": ("dt 0.01 t_c", dict(dt_frac=0.01), ("spheres",)),
}


def protocol_of(family: str, key: str, max_steps: int):
    from jamjax.engine import Protocol

    base = Protocol.default_grains() if family == "grains" else Protocol.default()
    return base.replace(**PROTOCOLS[key][1], max_steps=max_steps)


def factory_of(system_key: str, systems: dict, protocol, R_max: int, smoke: bool):
    """The engine factory of a system (picklable: worker processes call it)."""
    from jamjax.engine import Engine, System

    family, n, mu = systems[system_key]
    system = System(n=n, mu=mu)
    if family == "spheres":
        return partial(Engine, system, protocol, certify=False)
    from jamjax.grains import grain_engine

    lib = _grain_library(smoke)
    # the engine draws selections for R_max realizations in order, so realization r gets the same grains
    # whatever R_max (and a one-grain library repeats its grain)
    return partial(grain_engine, lib, system, R_max, 0, protocol, certify=False)


def _block(sk: str, pk: str, k: int, block: int) -> dict:
    return dict(key=f"{sk}/{pk}/{k}", system=sk, protocol=pk, round=k,
                realizations=list(range(k * block, (k + 1) * block)))  # fmt: skip


def blocks(systems: dict, rounds: int, block: int) -> list[dict]:
    """The first ``rounds`` blocks of every protocol, round by round, in priority order."""
    out = []
    for k in range(rounds):
        for sk, (family, _, _) in systems.items():
            out += [_block(sk, pk, k, block) for pk, (_, _, fams) in PROTOCOLS.items() if family in fams]
    return out


def next_blocks(records: list[dict], systems: dict, rounds: int, block: int, target_se: float | None,
                max_rounds: int, protocols: list[str] | None = None) -> list[dict]:  # fmt: skip
    """What to run next: the first ``rounds`` blocks not yet stored; once they are, one more block for
    every protocol whose paired bias has a standard error above ``target_se`` (at most ``max_rounds``
    blocks each), preceded by the reference's block of the same insertions when it is missing. The
    protocols with the fewest blocks come first, so a run stopped at any point leaves them all within
    a block of each other."""
    done = {r["key"] for r in records}
    keep = lambda pk: protocols is None or pk in protocols or pk == "reference"  # noqa: E731
    todo = [b for b in blocks(systems, rounds, block) if b["key"] not in done and keep(b["protocol"])]
    if todo or target_se is None:
        return todo
    ext: list[tuple[int, dict]] = []
    for row in summarize(records, systems):
        if row["protocol"] == "reference" or not keep(row["protocol"]):
            continue
        k = sum(1 for key in done if key.startswith(f"{row['system']}/{row['protocol']}/"))
        if k < max_rounds and "bias_se" in row and row["bias_se"] > target_se:
            ext.append((k, row))
    out: list[dict] = []
    for k, row in sorted(ext, key=lambda e: e[0]):  # stable: priority order within a round
        ref = _block(row["system"], "reference", k, block)
        if ref["key"] not in done and ref["key"] not in {b["key"] for b in out}:
            out.append(ref)
        out.append(_block(row["system"], row["protocol"], k, block))
    return out


def run_block(b: dict, systems: dict, max_steps: int, R_max: int, workers: int | None, smoke: bool, progress: bool):
    from jamjax.engine.engine import run_jobs_on
    from jamjax.engine.parallel import default_workers

    family, n, mu = systems[b["system"]]
    protocol = protocol_of(family, b["protocol"], max_steps)
    factory = factory_of(b["system"], systems, protocol, R_max, smoke)
    jobs = [(None, r) for r in b["realizations"]]
    w = default_workers(len(jobs)) if workers is None else workers
    t0 = time.perf_counter()
    res = run_jobs_on(factory, jobs, seed=0, lanes=1, workers=w, progress=progress)[0]
    wall = time.perf_counter() - t0
    return dict(
        family=family, n=n, mu=mu, protocol_key=b["protocol"], protocol=dataclasses.asdict(protocol),
        realizations=[int(r) for r in res.realizations_index], phi_J=[float(x) for x in res.phi_J],
        z=[float(x) for x in res.contacts_per_particle], steps=[int(s) for s in res.steps],
        converged=[bool(c) for c in res.converged], reason=list(res.reason), wall_s=wall, workers=w,
        core_s_per_jam=wall * w / len(jobs), **_library_field(family, smoke),
    )  # fmt: skip


def _grain_library(smoke: bool):
    return bench.smoke_library(0.2) if smoke else bench.rough_library(LIBRARY, 0.2)  # loaded, or built once


def _library_field(family: str, smoke: bool) -> dict:
    """The grain library's fingerprint: a library rebuilt on another machine is another grain (its
    packing jam is chaotic), and pairs are only formed within one."""
    return {"library": _grain_library(smoke).fingerprint} if family == "grains" else {}


# --- analysis ----------------------------------------------------------------------------------


def per_realization(records: list[dict], system: str, protocol: str) -> dict[int, dict]:
    """realization -> {phi_J, z, steps, converged, core_s} over every block of (system, protocol)."""
    out = {}
    for rec in records:
        if rec["key"].split("/")[:2] != [system, protocol]:
            continue
        for i, r in enumerate(rec["realizations"]):
            out[r] = dict(phi=rec["phi_J"][i], z=rec["z"][i], steps=rec["steps"][i], ok=rec["converged"][i],
                          core_s=rec["core_s_per_jam"], load=rec["machine"].get("load_avg_1min"),
                          library=rec.get("library"))  # fmt: skip
    return out


def summarize(records: list[dict], systems: dict) -> list[dict]:
    """One row per (system, protocol): bias against the reference (paired), spread, cost."""
    rows = []
    for sk, (family, n, mu) in systems.items():
        ref = per_realization(records, sk, "reference")
        for pk, (label, _, fams) in PROTOCOLS.items():
            if family not in fams:
                continue
            mine = per_realization(records, sk, pk)
            if not mine:
                continue
            ok = [r for r, v in mine.items() if v["ok"]]
            row = dict(system=sk, family=family, n=n, mu=mu, protocol=pk, label=label, R=len(mine),
                       jammed=len(ok), default=pk == "default")  # fmt: skip
            if ok:
                row["phi_mean"], row["phi_std"] = bench.mean_std([mine[r]["phi"] for r in ok])
                row["z_mean"] = float(np.mean([mine[r]["z"] for r in ok]))
            row["steps_mean"] = float(np.mean([v["steps"] for v in mine.values()]))
            row["particle_steps"] = row["steps_mean"] * n
            row["core_s"] = float(np.mean([v["core_s"] for v in mine.values()]))
            row["load"] = float(np.mean([v["load"] for v in mine.values() if v["load"] is not None] or [float("nan")]))
            pairs = [r for r in ok if r in ref and ref[r]["ok"] and ref[r]["library"] == mine[r]["library"]]
            if pk != "reference" and len(pairs) >= 2:
                d = np.array([mine[r]["phi"] - ref[r]["phi"] for r in pairs])
                row.update(pairs=len(pairs), bias=float(d.mean()), bias_se=float(d.std(ddof=1) / math.sqrt(len(d))),
                           diff_std=float(d.std(ddof=1)))  # fmt: skip
                # what pairing buys: the s.e. the same two means would have had from independent insertions
                a = np.array([mine[r]["phi"] for r in pairs])
                b = np.array([ref[r]["phi"] for r in pairs])
                row["unpaired_se"] = float(math.sqrt((a.var(ddof=1) + b.var(ddof=1)) / len(d)))
            rows.append(row)
    return rows


def recommend(rows: list[dict], targets=(0.002, 0.005, 0.01)) -> list[str]:
    """Per system and target accuracy: the cheapest protocol whose |bias| + 2 s.e. is within the target."""
    lines = []
    for sk in dict.fromkeys(r["system"] for r in rows):
        rs = [r for r in rows if r["system"] == sk]
        ref = next((r for r in rs if r["protocol"] == "reference"), None)
        for t in targets:
            ok = [r for r in rs if "bias" in r and abs(r["bias"]) + 2 * r["bias_se"] <= t and r["jammed"] == r["R"]]
            if ref is not None:
                ok.append(ref)
            if ok:
                best = min(ok, key=lambda r: r["steps_mean"])
                lines.append(f"{sk}: phi_J within {t:g} of the paper's rate: **{best['label']}**, "
                             f"{best['steps_mean']:,.0f} steps per realization")  # fmt: skip
    return lines


def table(rows: list[dict]) -> str:
    head = (
        "| system | protocol | R (jammed) | phi_J mean ± std | z | bias vs reference ± s.e. (paired) | "
        "s.e. if unpaired | steps / realization | particle-steps | core-s / realization | load |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        phi = f"{r['phi_mean']:.4f} ± {r['phi_std']:.4f}" if "phi_mean" in r else "–"
        z = f"{r['z_mean']:.3f}" if "z_mean" in r else "–"
        bias = f"{r['bias']:+.4f} ± {r['bias_se']:.4f}" if "bias" in r else "–"
        bias = "(reference)" if r["protocol"] == "reference" else bias
        unp = f"{r['unpaired_se']:.4f}" if "unpaired_se" in r else "–"
        label = r["label"] + (" **(default)**" if r["default"] else "")
        lines.append(
            f"| {r['system']} | {label} | {r['R']} ({r['jammed']}) | {phi} | {z} | {bias} | {unp} | "
            f"{r['steps_mean']:,.0f} | {r['particle_steps']:.2e} | {r['core_s']:.1f} | {r['load']:.1f} |"
        )
    return "\n".join(lines)


BEGIN, END = "<!-- accuracy_vs_time.py: begin -->", "<!-- accuracy_vs_time.py: end -->"


def needed_realizations(rows: list[dict], target_se: float) -> dict[str, int]:
    """Per system: the paired realizations that would bring the largest s.e. of a bias to ``target_se``
    (from the scatter of the paired differences measured so far)."""
    out = {}
    for sk in dict.fromkeys(r["system"] for r in rows):
        sd = [r["diff_std"] for r in rows if r["system"] == sk and "diff_std" in r]
        if sd:
            out[sk] = math.ceil((max(sd) / target_se) ** 2)
    return out


def report_block(rows: list[dict], records: list[dict], command: str, figure: str, target_se: float) -> str:
    """The generated part of docs/reports/accuracy.md: settings, machines, command, table, findings."""
    lines = [
        BEGIN,
        "",
        f"Records: {len(records)} blocks of paired realizations, measured on "
        f"{bench.machines_line([r['machine'] for r in records])}.",
        "",
        "To regenerate (resumable; a rerun skips the stored blocks):",
        "",
        "```bash",
        command,
        ".venv/bin/python scripts/accuracy_vs_time.py --plot-only --report docs/reports/accuracy.md",
        "```",
        "",
        table(rows),
        "",
        "Recommended protocol per target accuracy (the cheapest whose |bias| + 2 s.e. lies within the target; "
        "all its realizations jammed):",
        "",
        *[f"* {line}" for line in recommend(rows)],
        "",
    ]
    pair = [r for r in rows if "bias_se" in r]
    if pair:
        gain = {}
        for r in pair:
            if r["bias_se"] > 0:
                gain.setdefault(r["system"], []).append(r["unpaired_se"] / r["bias_se"])
        worst = {}
        for r in pair:
            worst.setdefault(r["system"], []).append(r["bias_se"])
        need = needed_realizations(rows, target_se)
        lines += [
            "What pairing buys (median over protocols of the unpaired over the paired standard error): "
            + "; ".join(f"{sk}: {np.median(v):.2f}" for sk, v in gain.items())
            + ".",
            "",
            f"Resolution reached (largest s.e. of a bias) and paired realizations needed for s.e. <= {target_se:g} "
            "(from the scatter of the paired differences): "
            + "; ".join(f"{sk}: {max(v):.4f}, about {need.get(sk, '?')}" for sk, v in worst.items())
            + ".",
            "",
        ]
    lines += library_split(records)
    lines += [f"![accuracy vs cost, paired]({figure})", "", END]
    return "\n".join(lines)


def library_split(records: list[dict]) -> list[str]:
    """Where a system's blocks ran on more than one grain library: the reference's phi_J and each
    protocol's paired bias on each library alone, so that pooling them can be judged (the bias is a
    property of the protocol only if they agree)."""
    out = []
    for sk, (family, n, mu) in SYSTEMS.items():
        mine = [r for r in records if r["key"].split("/")[0] == sk]
        libs = list(dict.fromkeys(r.get("library") for r in mine))
        if family != "grains" or len(libs) < 2:
            continue
        parts = {lib: summarize([r for r in mine if r.get("library") == lib], {sk: (family, n, mu)}) for lib in libs}
        names = {lib: f"library {lib}" if lib else "library not recorded" for lib in libs}
        out += [f"{sk} on each grain library alone (paired bias ± s.e. (pairs)); the library not recorded is "
                "that of the blocks stored before fingerprints were recorded (one cached file, not checked):", "",
                "| protocol | " + " | ".join(names[lib] for lib in libs) + " |",
                "|---|" + "---|" * len(libs)]  # fmt: skip
        refs = [next((r for r in parts[lib] if r["protocol"] == "reference" and "phi_mean" in r), None) for lib in libs]
        out.append(f"| {PROTOCOLS['reference'][0]}: phi_J mean ± std (R) | "
                   + " | ".join(f"{r['phi_mean']:.4f} ± {r['phi_std']:.4f} ({r['jammed']})" if r else "–" for r in refs)
                   + " |")  # fmt: skip
        for pk, (label, _, fams) in PROTOCOLS.items():
            if pk == "reference" or family not in fams:
                continue
            cells = []
            for lib in libs:
                row = next((r for r in parts[lib] if r["protocol"] == pk and "bias" in r), None)
                cells.append(f"{row['bias']:+.4f} ± {row['bias_se']:.4f} ({row['pairs']})" if row else "–")
            out.append(f"| {label} | " + " | ".join(cells) + " |")
        out.append("")
    return out


def write_report(path: Path, block: str) -> None:
    """Replace the generated block of ``path`` (create the file with it when it does not exist)."""
    text = (
        path.read_text()
        if path.is_file()
        else f"# Report: accuracy vs time of the jamming protocol\n\n{BEGIN}\n{END}\n"
    )
    if BEGIN not in text or END not in text:
        raise SystemExit(f"{path} has no generated block ({BEGIN} ... {END}) to replace")
    head, rest = text.split(BEGIN, 1)
    tail = rest.split(END, 1)[1]
    bench.write_text(path, head + block + tail)
    print(f"wrote {path}", file=sys.stderr)


def pareto(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats in both cost and error (cost ascending)."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front, best = [], math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def plot(rows: list[dict], path: Path, machine: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    systems = list(dict.fromkeys(r["system"] for r in rows))
    fig, axes = plt.subplots(1, len(systems), figsize=(5.6 * len(systems), 4.8), squeeze=False)
    for ax, sk in zip(axes[0], systems):
        rs = [r for r in rows if r["system"] == sk and ("bias" in r or r["protocol"] == "reference")]
        if not rs:
            ax.set_axis_off()
            continue
        pts = [(r["particle_steps"], abs(r.get("bias", 0.0))) for r in rs]
        bars = [2 * r.get("bias_se", 0.0) for r in rs]
        for r, (x, y), e in zip(rs, pts, bars):
            star, ref = r["default"], r["protocol"] == "reference"
            ax.errorbar(x, y, yerr=e, fmt="*" if star else ("s" if ref else "o"), ms=14 if star else 6,
                        color="C3" if star else ("k" if ref else "C0"), capsize=2)  # fmt: skip
        front = pareto(pts)
        ax.plot([pts[i][0] for i in front], [pts[i][1] for i in front], "-", color="C1", lw=1, zorder=0,
                label="Pareto front")  # fmt: skip
        # labels stacked in a column right of the points, each joined to its point: they cannot overlap
        order = sorted(range(len(rs)), key=lambda i: pts[i][1])
        x_lo, x_hi = min(p[0] for p in pts), max(p[0] for p in pts)
        x_lab = x_hi * 2.5
        y_top = max(max(p[1] + e for p, e in zip(pts, bars)), 0.002) * 1.1
        for j, i in enumerate(order):
            r = rs[i]
            what = " (reference)" if r["protocol"] == "reference" else f": {r['bias']:+.4f}"
            text = f"{r['label']}{what}, {r['core_s']:.0f} core-s"
            ax.annotate(text, pts[i], xytext=(x_lab, y_top * (j + 0.5) / len(order)), textcoords="data",
                        fontsize=7, va="center", arrowprops=dict(arrowstyle="-", color="0.6", lw=0.5))  # fmt: skip
        family, n, mu = SYSTEMS.get(sk) or SMOKE_SYSTEMS[sk]
        ax.set(xscale="log", ylim=(0, y_top), xlim=(x_lo / 1.6, x_hi * 40),
               xlabel="particle-steps per realization (mean steps x bodies)",
               ylabel="|phi_J - phi_J(paper's rate)|, paired mean", title=f"{n} {family}, mu = {mu:g}")  # fmt: skip
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("accuracy vs cost on paired insertions (bars: 2 s.e. of the paired mean; star: jamjax's default; "
                 f"core-s: per realization)\n{machine}", fontsize=8)  # fmt: skip
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"figure: {path}", file=sys.stderr)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2, help="blocks every protocol runs (default 2)")
    ap.add_argument(
        "--target-se",
        type=float,
        default=0.001,
        help="then extend protocols whose paired bias has a larger s.e. (default 0.001; 0: never)",
    )
    ap.add_argument("--max-rounds", type=int, default=6, help="blocks per protocol at most (default 6)")
    ap.add_argument("--block", type=int, default=8, help="realizations per block (default 8)")
    ap.add_argument("--systems", nargs="+", default=None, help=f"subset of {list(SYSTEMS)}")
    ap.add_argument("--protocols", nargs="+", default=None, help=f"subset of {list(PROTOCOLS)}")
    ap.add_argument("--workers", type=int, default=None, help="worker processes (default: every core)")
    ap.add_argument("--max-steps", type=int, default=4_000_000, help="step budget per realization")
    ap.add_argument("--max-minutes", type=float, default=None, help="start no new block after this long")
    ap.add_argument("--out", type=Path, default=None, help="default docs/reports/data/accuracy_vs_time.json")
    ap.add_argument("--figure", type=Path, default=ROOT / "docs" / "figures" / "accuracy_vs_time.png")
    ap.add_argument("--plot-only", action="store_true")
    ap.add_argument("--report", type=Path, default=None, help="rewrite the generated block of this markdown report")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--smoke", action="store_true", help="tiny systems, a few hundred steps, temp folder")
    a = ap.parse_args(argv)
    if a.rounds < 1 or a.block < 2 or a.max_steps < 1 or a.max_rounds < a.rounds or not a.target_se >= 0:
        ap.error("--rounds must be >= 1, --block >= 2, --max-steps >= 1, --max-rounds >= --rounds, --target-se >= 0")
    a.target_se = a.target_se or None
    systems = SMOKE_SYSTEMS if a.smoke else SYSTEMS
    if a.systems:
        unknown = set(a.systems) - set(systems)
        if unknown:
            ap.error(f"unknown systems {sorted(unknown)}; choose from {list(systems)}")
        systems = {k: v for k, v in systems.items() if k in a.systems}
    if a.protocols and set(a.protocols) - set(PROTOCOLS):
        ap.error(f"unknown protocols {sorted(set(a.protocols) - set(PROTOCOLS))}; choose from {list(PROTOCOLS)}")
    if a.smoke:
        tmp = bench.smoke_folder(a.out, "accuracy_vs_time")
        a.out, a.figure = a.out or tmp / "accuracy_vs_time.json", tmp / "accuracy.png"
        a.max_steps = min(a.max_steps, 300)
        a.protocols = a.protocols or list(SMOKE_PROTOCOLS)
        a.target_se = None
    a.out = a.out or ROOT / "docs" / "reports" / "data" / "accuracy_vs_time.json"
    R_max = a.max_rounds * a.block  # every realization a block of this run can ask for
    spec = {"block": a.block, "max_steps": a.max_steps, "seed": 0, "smoke": a.smoke, "version": 1}
    results = bench.ResultsFile(a.out, spec)
    t0 = time.perf_counter()
    ran = 0
    while not a.plot_only:
        todo = next_blocks(results.records, systems, a.rounds, a.block, a.target_se, a.max_rounds, a.protocols)
        if not todo:
            break
        if a.max_minutes is not None and time.perf_counter() - t0 > 60 * a.max_minutes:
            print(f"--max-minutes reached; {len(todo)}+ blocks left (rerun to continue)", file=sys.stderr)
            break
        b = todo[0]
        ran += 1
        print(f"[{ran}, {len(todo) - 1}+ to go] {b['key']} realizations {b['realizations'][0]}-{b['realizations'][-1]}",
              file=sys.stderr, flush=True)  # fmt: skip
        rec = run_block(b, systems, a.max_steps, R_max, a.workers, a.smoke, a.progress)
        results.add(b["key"], {**b, **rec})
        done = f"{sum(rec['converged'])}/{len(rec['converged'])}"
        print(f"    phi_J {np.mean(rec['phi_J']):.4f}  steps {np.mean(rec['steps']):,.0f}  "
              f"wall {rec['wall_s']:.0f} s  jammed {done}", file=sys.stderr, flush=True)  # fmt: skip
    rows = summarize(results.records, systems)
    print(table(rows))
    print()
    print("\n".join(f"* {line}" for line in recommend(rows)))
    if rows and results.records:
        plot(rows, a.figure, bench.machine_line(results.records[-1]["machine"]))
        if a.report is not None:
            cmd = ".venv/bin/python scripts/accuracy_vs_time.py" + (" --smoke" if a.smoke else "")
            fig = os.path.relpath(a.figure, a.report.parent)
            write_report(a.report, report_block(rows, results.records, cmd, fig, a.target_se or 0.001))
    return 0


if __name__ == "__main__":
    sys.exit(main())
