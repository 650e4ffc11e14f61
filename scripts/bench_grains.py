"""Grain benchmark: time to jam G regular rough BPM grains (rigid clumps), and their phi_J.

For every case (d_sp, mu) R realizations of G grains from a single-grain regular rough library are
jammed in one vmapped call of :func:`jamjax.grains.jam_library`. One JSON record per case (steps, wall
time, cost per step per exposed subparticle, phi_J per realization and mean/std, the engine's reason
strings, machine, date, command) is written to ``--out`` right after that case, so an interrupted run
loses nothing; a rerun with the same settings skips the cases already there (``--fresh`` starts over).
A markdown table with the paper's Table 3 values beside ours is printed and phi_J vs mu is plotted.

A case whose jam did not converge inside its step budget is reported with the engine's reason,
never as a phi_J.

Cost gate: before a case runs, its time is estimated from the cases already measured in this file
(per-step cost per exposed subparticle, compile included, and steps of the measured case with the same
mu, times the case's exposed subparticles and R, plus ``--compile-s``). A case estimated above
``--max-estimate-min`` is recorded as ``skipped`` with its estimate and not run; rerun with a larger
limit to run it. The gate applies to the first case of a d_sp only (once one case of a d_sp ran, its
other mu values run too).

Presets (``--phi-init``, ``--rate``, ``--ke-per-mass``, ``--max-steps``, ``--grains`` and
``--realizations`` override them):

* ``paper``: :meth:`Protocol.paper <jamjax.engine.Protocol.paper>`, G = 50, R = 5;
* ``quick``: :func:`jamjax.workflows.bench.quick_protocol` for grains, G = 50, R = 2.

Libraries (``--library D_SP=PATH``, default ``out/lib_rough_<d_sp>.npz``), built by::

    jamjax grains build --envelope sphere --d-sp 0.2 --surface rough --n-grains 1 --seed 0 --out out/lib_rough_0.2.npz
    jamjax grains build --envelope sphere --d-sp 0.1 --surface rough --n-grains 1 --seed 0 --out out/lib_rough_0.1.npz

When a library is missing, the cost estimate falls back to ``out/lib_rough_<d_sp>_tiled.npz`` (the
same sphere carved from a smaller, periodically tiled packing: nearly the same exposed count); the
case itself needs the real library.

``--smoke`` runs the whole code path in seconds: grains carved from a lattice
(:func:`jamjax.workflows.bench.smoke_library`, kept in a temp folder with the results and figure), 8
grains, one realization, a few hundred increments, and a second d_sp that the cost gate skips.
Results: docs/reports/grains.md.

Usage::

    nice -n 10 .venv/bin/python scripts/bench_grains.py --preset quick
    .venv/bin/python scripts/bench_grains.py --preset paper --d-sp 0.2 --mu 0.2
    .venv/bin/python scripts/bench_grains.py --smoke
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import sys
from pathlib import Path

from jamjax.workflows import bench

ROOT = Path(__file__).resolve().parents[1]
PAPER_CSV = ROOT.parent / "shared" / "data" / "augmented_dataset.csv"
D_SPS = (0.2, 0.1)
MUS = (0.0, 0.2)
PRESETS = {"paper": dict(grains=50, realizations=5), "quick": dict(grains=50, realizations=2)}
SMOKE = dict(d_sp=[0.2, 0.25], mu=[0.2], grains=8, realizations=1, max_steps=200, max_estimate_min=1e-6)


def preset_protocol(name: str):
    from jamjax.engine import Protocol

    return Protocol.paper() if name == "paper" else bench.quick_protocol("grains")


def paper_values(path: Path = PAPER_CSV) -> dict:
    """``{(d_sp, mu): (phi_j, phi_j_std, n_realizations)}`` of the paper's regular rough grains (Table 3)."""
    if not path.is_file():
        return {}
    out = {}
    with path.open() as f:
        for row in csv.DictReader(f):
            if row["source"] == "this_work" and row["grain_type"] == "regular_rough":
                std = float(row["phi_j_std"]) if row["phi_j_std"] else None
                out[(round(float(row["d_sp"]), 3), round(float(row["mu"]), 3))] = (
                    float(row["phi_j"]),
                    std,
                    int(row["n_realizations"]),
                )
    return out


def _library_arg(text: str) -> tuple[float, Path]:
    try:
        d, p = text.split("=", 1)
        return float(d), Path(p)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--library wants D_SP=PATH, got {text!r}") from None


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=tuple(PRESETS), default="quick")
    p.add_argument("--d-sp", type=float, nargs="+", default=None, help="subparticle sizes (default 0.2 0.1)")
    p.add_argument("--mu", type=float, nargs="+", default=None, help="friction values (default 0 0.2)")
    p.add_argument(
        "--library",
        type=_library_arg,
        action="append",
        default=[],
        help="D_SP=PATH, a library for that d_sp (default out/lib_rough_<d_sp>.npz)",
    )
    p.add_argument("--grains", "-G", type=int, default=None, help="grains per packing (preset: 50)")
    p.add_argument("--realizations", "-R", type=int, default=None, help="realizations per case (preset default)")
    p.add_argument("--phi-init", type=float, default=None)
    p.add_argument("--rate", type=float, default=None, help="strain per increment")
    p.add_argument("--ke-per-mass", type=float, default=None, help="KE stop (reduced)")
    p.add_argument("--max-steps", type=int, default=None, help="step budget per jam")
    p.add_argument(
        "--max-estimate-min",
        type=float,
        default=None,
        help="skip a case whose estimated time exceeds this many minutes (default 12; inf = never)",
    )
    p.add_argument("--compile-s", type=float, default=30.0, help="compile and set-up allowance of an estimate (s)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--out", type=Path, default=None, help="results (default out/bench_grains.json)")
    p.add_argument("--figure", type=Path, default=None, help="default docs/figures/bench_grains.png")
    p.add_argument("--fresh", action="store_true", help="ignore (and overwrite) records already in --out")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--smoke", action="store_true", help="a tiny run of the whole code path (temp --out)")
    a = p.parse_args(argv)
    a.libdir = ROOT / "out"
    if a.smoke:
        for key, val in SMOKE.items():
            if getattr(a, key) is None:
                setattr(a, key, val)
        a.libdir = bench.smoke_folder(a.out, "bench_grains")
        a.out, a.figure = a.out or a.libdir / "bench_grains.json", a.figure or a.libdir / "bench_grains.png"
    a.d_sp = list(D_SPS) if a.d_sp is None else a.d_sp
    a.mu = list(MUS) if a.mu is None else a.mu
    a.max_estimate_min = 12.0 if a.max_estimate_min is None else a.max_estimate_min
    a.out = a.out or ROOT / "out" / "bench_grains.json"
    a.figure = a.figure or ROOT / "docs" / "figures" / "bench_grains.png"
    if any(not (0 < d < 1) for d in a.d_sp):
        p.error(f"--d-sp values must lie in (0, 1), got {a.d_sp}")
    if any(not math.isfinite(m) or m < 0 for m in a.mu):
        p.error(f"--mu values must be finite and >= 0, got {a.mu}")
    for name in ("grains", "realizations", "max_steps"):
        v = getattr(a, name)
        if v is not None and v < (2 if name == "grains" else 1):
            p.error(f"--{name.replace('_', '-')} is too small: {v}")
    for name in ("rate", "ke_per_mass", "phi_init"):
        v = getattr(a, name)
        if v is not None and not (math.isfinite(v) and v > 0):
            p.error(f"--{name.replace('_', '-')} must be finite and > 0, got {v}")
    if not a.max_estimate_min > 0:
        p.error("--max-estimate-min must be > 0")
    if not (math.isfinite(a.compile_s) and a.compile_s >= 0):
        p.error("--compile-s must be finite and >= 0")
    return a


def settings(a: argparse.Namespace) -> dict:
    """The jam settings shared by every case: the preset with the command line's overrides."""
    over = {k: getattr(a, k) for k in ("phi_init", "rate", "ke_per_mass", "max_steps") if getattr(a, k) is not None}
    pre = PRESETS[a.preset]
    return dict(
        n_grains=a.grains if a.grains is not None else pre["grains"],
        realizations=a.realizations if a.realizations is not None else pre["realizations"],
        protocol=preset_protocol(a.preset).replace(**over),
        seed=a.seed,
        dtype=a.dtype,
    )


def results_protocol(proto: dict) -> dict:
    return dict(proto, protocol=dataclasses.asdict(proto["protocol"]))


def library_path(a: argparse.Namespace, d_sp: float) -> Path:
    for d, path in a.library:
        if abs(d - d_sp) < 1e-9:
            return path
    return a.libdir / f"lib_rough_{d_sp:g}.npz"


def case_key(d_sp: float, mu: float) -> str:
    return f"d_sp={round(d_sp, 4)!r}/mu={round(mu, 4)!r}"


def _rel(path: Path) -> str:
    return str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)


def exposed_count(path: Path) -> tuple[int, int, str]:
    """(subparticles, exposed) of the library's first grain and which file gave them."""
    from jamjax.grains import GrainLibrary

    g = list(GrainLibrary.load(path))[0]
    return int(g.n), int(g.n_exposed), _rel(path)


def estimate(mu: float, lib: Path, proto: dict, done: list, compile_s: float) -> dict | None:
    """Time estimate of a case from the measured ones (None when nothing is measured yet)."""
    meas = [r for r in done if r.get("status") == "done"]
    if not meas:
        return None
    src = lib
    if not src.is_file():
        tiled = src.with_name(src.stem + "_tiled.npz")
        if not tiled.is_file():
            return None
        src = tiled
    n, n_exp, used = exposed_count(src)
    same_mu = [r for r in meas if abs(r["mu"] - mu) < 1e-9] or meas  # friction costs more per step
    cost = min(r["us_per_exposed_step"] for r in same_mu)  # the cheapest: an optimistic estimate
    steps = max(max(r["steps"]) for r in same_mu)
    R, G = proto["realizations"], proto["n_grains"]
    return {
        "estimate_s": compile_s + cost * 1e-6 * steps * R * G * n_exp,
        "us_per_exposed_step": cost,
        "steps": steps,
        "exposed_per_grain": n_exp,
        "subparticles_per_grain": n,
        "library_for_estimate": used,
    }


def run_one(d_sp: float, mu: float, lib: Path, proto: dict, progress: bool) -> dict:
    from jamjax.grains import jam_library

    res = jam_library(
        str(lib), n_grains=proto["n_grains"], mu=mu, realizations=proto["realizations"], seed=proto["seed"],
        protocol=proto["protocol"], dtype=proto["dtype"], progress=progress,
    )  # fmt: skip
    rec = {"d_sp": d_sp, "mu": mu, "status": "done", "library": _rel(lib), **bench.jam_record(res)}
    # every realization advances until the last one stops (vmapped), so the work is max(steps) x R
    work = max(rec["steps"]) * sum(int(e) for e in rec["exposed_subparticles"])
    rec["us_per_exposed_step"] = 1e6 * rec["wall_s"] / work  # compile included
    return rec


def _fmt_phi(r: dict) -> str:
    ok = [p for p, c in zip(r["phi_J"], r["converged"]) if c]
    if len(ok) == len(r["phi_J"]):
        return f"{r['phi_J_mean']:.3f} ± {r['phi_J_std']:.3f}"
    if not ok:
        return "not jammed"
    import numpy as np

    return f"{np.mean(ok):.3f} (only {len(ok)} jammed)"


def table(records: list, paper: dict) -> str:
    rows = [
        "| d_sp | mu | subparticles (exposed) per grain | R | jammed | certified stable | steps (max) | wall (s) | "
        "µs / step / exposed sp | phi_J jamjax | phi_J paper (Table 3, R=5) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(records, key=lambda r: (-r["d_sp"], r["mu"])):
        ref = paper.get((round(r["d_sp"], 3), round(r["mu"], 3)))
        ref_s = f"{ref[0]:.3f} ± {ref[1]:.3f}" if ref and ref[1] is not None else (f"{ref[0]:.3f}" if ref else "—")
        if r["status"] == "skipped":
            e = r["estimate"]
            rows.append(
                f"| {r['d_sp']:g} | {r['mu']:g} | {e['subparticles_per_grain']} ({e['exposed_per_grain']}) | "
                f"— | not run | — | ≈{e['steps']:,} (est.) | ≈{e['estimate_s']:.0f} (est.) | "
                f"≈{e['us_per_exposed_step']:.2f} (est.) | skipped: estimate > limit | {ref_s} |"
            )
            continue
        G = r["grains"]
        rows.append(
            f"| {r['d_sp']:g} | {r['mu']:g} | {r['subparticles'][0] // G} ({r['exposed_subparticles'][0] // G}) | "
            f"{r['realizations']} | {sum(r['converged'])}/{len(r['converged'])} | {bench.certified(r)} | "
            f"{max(r['steps']):,} | {r['wall_s']:.0f} | {r['us_per_exposed_step']:.3f} | {_fmt_phi(r)} | {ref_s} |"
        )
    return "\n".join(rows)


def reasons(records: list) -> list[str]:
    out = []
    for r in records:
        for b, (c, why) in enumerate(zip(r.get("converged", []), r.get("reason", []))):
            if not c:
                out.append(f"d_sp={r['d_sp']:g}, mu={r['mu']:g}, realization {b}: {why}")
    return out


def plot(records: list, paper: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9.0, 3.8), dpi=130)
    d_sps = sorted({r["d_sp"] for r in records}, reverse=True)
    for k, d in enumerate(d_sps):
        col = f"C{k}"
        pm = sorted((mu, v) for (dd, mu), v in paper.items() if abs(dd - d) < 1e-6)
        if pm:
            ax.errorbar(
                [m for m, _ in pm],
                [v[0] for _, v in pm],
                yerr=[v[1] or 0 for _, v in pm],
                fmt="s--",
                mfc="none",
                color=col,
                capsize=3,
                alpha=0.7,
                label=f"paper, d_sp={d:g}",
            )
        rs = sorted((r for r in records if r["d_sp"] == d and r["status"] == "done"), key=lambda r: r["mu"])
        ok = [r for r in rs if all(r["converged"])]
        if ok:
            ax.errorbar(
                [r["mu"] + 0.005 for r in ok],
                [r["phi_J_mean"] for r in ok],
                yerr=[r["phi_J_std"] for r in ok],
                fmt="o-",
                color=col,
                capsize=4,
                label=f"jamjax, d_sp={d:g}",
            )
        for r in rs:
            if not all(r["converged"]):
                ax.annotate(
                    "not jammed",
                    (r["mu"], 0.05 + 0.07 * k),
                    xycoords=("data", "axes fraction"),
                    color=col,
                    fontsize=7,
                    ha="center",
                )
        if rs:
            bx.bar(
                [r["mu"] + 0.03 * (k - 0.5) for r in rs],
                [r["wall_s"] / 60 for r in rs],
                width=0.03,
                color=col,
                label=f"d_sp={d:g}",
            )
            for r in rs:
                bx.annotate(
                    f"{max(r['steps']) / 1000:.3g}k steps",
                    (r["mu"] + 0.03 * (k - 0.5), r["wall_s"] / 60),
                    fontsize=6,
                    ha="center",
                    va="bottom",
                )
        for r in (r for r in records if r["d_sp"] == d and r["status"] == "skipped"):
            x, e = r["mu"] + 0.03 * (k - 0.5), r["estimate"]["estimate_s"] / 60
            bx.bar(
                [x],
                [e],
                width=0.03,
                facecolor="none",
                edgecolor=col,
                hatch="//",
                label=f"d_sp={d:g}, estimate (not run)"
                if r["mu"] == min(q["mu"] for q in records if q["d_sp"] == d and q["status"] == "skipped")
                else None,
            )
    ax.set_xlabel("friction coefficient μ")
    ax.set_ylabel("φ_J (eqn 9)")
    ax.set_xlim(-0.05, 0.45)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=8)
    bx.set_xlabel("friction coefficient μ")
    bx.set_ylabel("time to jam, all realizations (min)")
    bx.set_xlim(-0.1, 0.3)
    bx.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    a = parse_args(argv)
    proto = settings(a)
    pr = proto["protocol"]
    results = bench.ResultsFile(a.out, results_protocol(proto), a.fresh)
    if a.smoke:  # lattice-carved stand-ins, so that the library files exist
        for d_sp in a.d_sp:
            if not library_path(a, d_sp).is_file():
                bench.smoke_library(d_sp).save(library_path(a, d_sp))
    paper = paper_values()
    limit_s = 60.0 * a.max_estimate_min
    for d_sp in a.d_sp:
        lib = library_path(a, d_sp)
        for mu in a.mu:
            key = case_key(d_sp, mu)
            old = results.get(key)
            if old and old["status"] == "done":
                print(f"d_sp = {d_sp:g}, mu = {mu:g}: already in {a.out}, skipped", flush=True)
                continue
            est = estimate(mu, lib, proto, results.records, a.compile_s)
            # the gate is for a new d_sp only: once one case of a d_sp ran, its other mu values run too
            gated = not any(r["status"] == "done" and abs(r["d_sp"] - d_sp) < 1e-9 for r in results.records)
            if est is not None and gated and est["estimate_s"] > limit_s:
                print(
                    f"d_sp = {d_sp:g}, mu = {mu:g}: estimated {est['estimate_s'] / 60:.0f} min "
                    f"({est['us_per_exposed_step']:.2f} us x {est['steps']:,} steps x {proto['realizations']} x "
                    f"{proto['n_grains']} x {est['exposed_per_grain']} exposed) > {a.max_estimate_min:g} min: "
                    "not run",
                    flush=True,
                )
                rec = {"d_sp": d_sp, "mu": mu, "status": "skipped", "estimate": est}
            else:
                if not lib.is_file():
                    raise SystemExit(
                        f"no library {lib}: build it with\n  jamjax grains build --envelope sphere "
                        f"--d-sp {d_sp:g} --surface rough --n-grains 1 --seed 0 --out {lib}"
                    )
                if est is not None:
                    print(f"d_sp = {d_sp:g}, mu = {mu:g}: estimated {est['estimate_s'] / 60:.1f} min", flush=True)
                print(
                    f"d_sp = {d_sp:g}, mu = {mu:g}: jamming {proto['realizations']} x {proto['n_grains']} grains "
                    f"of {lib.name} ({a.preset} preset)",
                    flush=True,
                )
                rec = run_one(d_sp, mu, lib, proto, progress=not a.no_progress)
                print(
                    f"d_sp = {d_sp:g}, mu = {mu:g}: {sum(rec['converged'])}/{len(rec['converged'])} jammed, "
                    f"phi_J {_fmt_phi(rec)}, {max(rec['steps']):,} steps, {rec['wall_s']:.0f} s, "
                    f"{rec['us_per_exposed_step']:.3f} us/step/exposed subparticle",
                    flush=True,
                )
            results.add(key, rec)
    want = {case_key(d, m) for d in a.d_sp for m in a.mu}
    recs = [r for r in results.records if r["key"] in want]
    if not recs:
        return 0
    print(
        f"\n{a.preset} preset: G={proto['n_grains']}, phi_init={pr.phi_init}, rate={pr.rate:g}, "
        f"KE stop {pr.ke_per_mass:.2g}, R={proto['realizations']}, max_steps={pr.max_steps:,}, "
        f"{proto['dtype']}; {bench.machine_line(recs[-1]['machine'])}"
    )
    for c in dict.fromkeys(r["machine"]["command"] for r in recs):
        print(f"command: {c}")
    print()
    print(table(recs, paper))
    for line in reasons(recs):
        print("  " + line)
    plot(
        recs,
        paper,
        a.figure,
        f"G={proto['n_grains']} regular rough grains, {a.preset} preset "
        f"(φ0={pr.phi_init}, rate {pr.rate:g}, R={proto['realizations']})",
    )
    print(f"\nwrote {a.out} and {a.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
