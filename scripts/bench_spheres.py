"""Validation benchmark: phi_J of N monodisperse Hertz spheres against the friction mu.

For each mu, R realizations are jammed in one vmapped call of :func:`jamjax.engine.jam`. One JSON
record per mu (phi_J per realization, mean/std, steps, wall time, cost per particle-step, machine
info) is written to ``--out`` right after that mu finishes, so an interrupted run loses nothing: a
rerun skips the mu values already there (same system, protocol and realizations; ``--fresh`` starts
over). At the end a markdown table is printed and phi_J vs mu is plotted with error bars.

Physical expectation: frictionless about 0.64 (random close packing), decreasing with mu toward
about 0.55 (random loose packing) at mu ~ 1.

Presets (``--preset``; ``--phi-init``, ``--rate``, ``--ke-per-mass`` and ``--max-steps`` override them):

* ``paper``: :meth:`Protocol.paper <jamjax.engine.Protocol.paper>`, 3 realizations (hours per mu on a
  small CPU);
* ``quick``: :func:`jamjax.workflows.bench.quick_protocol` for spheres, 2 realizations.

``--smoke`` runs the whole code path in seconds (64 spheres, one mu, one realization, a few hundred
increments, results and figure in a temp folder). Results: docs/reports/benchmarks.md.

Usage::

    nice -n 10 .venv/bin/python scripts/bench_spheres.py --preset quick
    .venv/bin/python scripts/bench_spheres.py --preset paper --mu 0 0.2 --realizations 3
    .venv/bin/python scripts/bench_spheres.py --smoke
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

from jamjax.workflows import bench

ROOT = Path(__file__).resolve().parents[1]
MUS = (0.0, 0.1, 0.2, 0.5, 1.0)
REALIZATIONS = {"paper": 3, "quick": 2}
SMOKE = dict(n=64, mu=[0.2], realizations=1, max_steps=300)


def preset_protocol(name: str):
    from jamjax.engine import Protocol

    return Protocol.paper() if name == "paper" else bench.quick_protocol("spheres")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=tuple(REALIZATIONS), default="quick")
    p.add_argument("--n", type=int, default=None, help="spheres per packing (default 1000)")
    p.add_argument("--mu", type=float, nargs="+", default=None, help="friction values (default 0 0.1 0.2 0.5 1)")
    p.add_argument("--realizations", "-R", type=int, default=None, help="realizations per mu (preset default)")
    p.add_argument("--phi-init", type=float, default=None, help="override the preset's starting packing fraction")
    p.add_argument("--rate", type=float, default=None, help="override the preset's strain per increment")
    p.add_argument("--ke-per-mass", type=float, default=None, help="override the preset's KE stop (reduced)")
    p.add_argument("--max-steps", type=int, default=None, help="override the preset's step budget per jam")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--out", type=Path, default=None, help="results (default out/bench_spheres.json)")
    p.add_argument("--figure", type=Path, default=None, help="default docs/figures/bench_spheres.png")
    p.add_argument("--fresh", action="store_true", help="ignore (and overwrite) records already in --out")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--smoke", action="store_true", help="a tiny run of the whole code path (temp --out)")
    a = p.parse_args(argv)
    if a.smoke:
        for key, val in SMOKE.items():
            if getattr(a, key) is None:
                setattr(a, key, val)
        tmp = bench.smoke_folder(a.out, "bench_spheres")
        a.out, a.figure = a.out or tmp / "bench_spheres.json", a.figure or tmp / "bench_spheres.png"
    a.n = 1000 if a.n is None else a.n
    a.mu = list(MUS) if a.mu is None else a.mu
    a.out = a.out or ROOT / "out" / "bench_spheres.json"
    a.figure = a.figure or ROOT / "docs" / "figures" / "bench_spheres.png"
    if a.n < 2:
        p.error(f"--n must be >= 2, got {a.n}")
    if any(not math.isfinite(m) or m < 0 for m in a.mu):
        p.error(f"--mu values must be finite and >= 0, got {a.mu}")
    if a.realizations is not None and a.realizations < 1:
        p.error(f"--realizations must be >= 1, got {a.realizations}")
    if a.max_steps is not None and a.max_steps < 1:
        p.error(f"--max-steps must be >= 1, got {a.max_steps}")
    return a


def settings(a: argparse.Namespace) -> tuple:
    """``(system at mu = 0, protocol, realizations)``: the preset with the command line's overrides."""
    from jamjax.engine import System

    over = {k: getattr(a, k) for k in ("phi_init", "rate", "ke_per_mass", "max_steps") if getattr(a, k) is not None}
    R = a.realizations if a.realizations is not None else REALIZATIONS[a.preset]
    return System(n=a.n, mu=0.0, dtype=a.dtype), preset_protocol(a.preset).replace(**over), R


def results_protocol(a: argparse.Namespace) -> dict:
    """What every record of a results file shares (a file of other settings is refused)."""
    system, protocol, R = settings(a)
    sy = {k: v for k, v in dataclasses.asdict(system).items() if k != "mu"}
    return {"system": sy, "protocol": dataclasses.asdict(protocol), "realizations": R, "seed": a.seed}


def run_one(a: argparse.Namespace, mu: float) -> dict:
    from jamjax.engine import jam

    system, protocol, R = settings(a)
    res = jam(system.replace(mu=mu), protocol, realizations=R, seed=a.seed, progress=not a.no_progress)
    rec = {"mu": mu, **bench.jam_record(res)}
    rec["time_to_jam_s"] = res.wall_s  # all realizations at once, compile included
    return rec


def table(records: list) -> str:
    rows = [
        "| mu | phi_J (mean ± std) | R | converged | certified stable | steps (max) | z | wall (s) | steps/s | "
        "µs/particle-step |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(records, key=lambda r: r["mu"]):
        z = sum(r["contacts_per_particle"]) / len(r["contacts_per_particle"])
        rows.append(
            f"| {r['mu']:g} | {r['phi_J_mean']:.4f} ± {r['phi_J_std']:.4f} | {r['realizations']} | "
            f"{sum(r['converged'])}/{len(r['converged'])} | {bench.certified(r)} | {max(r['steps']):,} | {z:.2f} | "
            f"{r['wall_s']:.0f} | {r['steps_per_s']:.0f} | {r['us_per_particle_step']:.3f} |"
        )
    return "\n".join(rows)


def plot(records: list, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rs = sorted(records, key=lambda r: r["mu"])
    mu = np.array([r["mu"] for r in rs])
    m = np.array([r["phi_J_mean"] for r in rs])
    s = np.array([r["phi_J_std"] for r in rs])
    fig, ax = plt.subplots(figsize=(5.2, 3.8), dpi=130)
    ax.axhspan(0.634, 0.645, color="0.85", label="random close packing (≈0.64)")
    ax.axhline(0.55, color="0.6", ls="--", lw=1, label="random loose packing (≈0.55)")
    ax.errorbar(mu, m, yerr=s, fmt="o-", capsize=4, color="C0", label="jamjax (mean ± std)")
    for r in rs:
        ax.plot([r["mu"]] * len(r["phi_J"]), r["phi_J"], ".", color="C0", alpha=0.4)
    bad = [r["mu"] for r in rs if not all(r["converged"])]
    if bad:
        ax.plot(bad, [m[list(mu).index(b)] for b in bad], "x", color="C3", ms=10, label="not all converged")
    ax.set_xlabel("friction coefficient μ")
    ax.set_ylabel("jamming packing fraction φ_J")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> int:
    a = parse_args(argv)
    _, protocol, R = settings(a)
    results = bench.ResultsFile(a.out, results_protocol(a), a.fresh)
    for mu in a.mu:
        key = f"mu={mu!r}"
        if key in results:
            print(f"mu = {mu:g}: already in {a.out}, skipped")
            continue
        print(f"mu = {mu:g}: jamming {R} x n={a.n} ({a.preset} preset)", flush=True)
        rec = results.add(key, run_one(a, mu))
        print(
            f"mu = {mu:g}: phi_J = {rec['phi_J_mean']:.4f} +- {rec['phi_J_std']:.4f}, "
            f"{rec['wall_s']:.0f} s, {rec['us_per_particle_step']:.3f} us/particle-step",
            flush=True,
        )
    recs = sorted(results.records, key=lambda r: r["mu"])  # table and figure show every stored mu
    if not recs:
        return 0
    pr = protocol
    print(
        f"\n{a.preset} preset: n={a.n}, phi_init={pr.phi_init}, rate={pr.rate:g}, KE stop {pr.ke_per_mass:.2g}, "
        f"{R} realizations, {a.dtype}; {bench.machine_line(recs[-1]['machine'])}\n"
    )
    print(table(recs))
    plot(
        recs,
        a.figure,
        f"n={a.n} Hertz spheres, {a.preset} preset (φ0={pr.phi_init}, rate {pr.rate:g}), R={R}",
    )
    print(f"\nwrote {a.out} and {a.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
