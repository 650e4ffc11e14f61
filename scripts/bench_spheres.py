"""Validation benchmark (issue 2, item 9): phi_J of N monodisperse Hertz spheres vs friction mu.

For each mu, R realizations are jammed in one vmapped call of :func:`jamjax.engine.engine.jam`. One JSON
record per mu (phi_J per realization, mean/std, steps, wall time, cost per particle-step, machine
info) is appended to ``--out`` right after that mu finishes, so an interrupted run loses nothing:
a rerun skips the mu values already there (same preset and overrides; ``--fresh`` starts over).
At the end a markdown table is printed and phi_J vs mu is plotted with error bars.

Physical expectation: frictionless about 0.64 (random close packing), decreasing with mu toward
about 0.55 (random loose packing) at mu ~ 1.

Presets:

* ``paper``: the paper's protocol (phi_init 0.1, 1e-6 strain per increment, KE stop 1e-18 J/kg,
  i.e. ``ReducedUnits().paper_ke_per_mass()``), 3 realizations. About 640,000 steps per jam
  (LAMMPS, mu = 0.2): hours per mu on 2 cores, see docs/benchmarks.md for the estimate.
* ``quick``: phi_init 0.3, 5e-5 strain per increment, KE stop 1e-20, 2 realizations (the
  protocol of ``make jam``): minutes per mu here.

Usage::

    nice -n 10 .venv/bin/python scripts/bench_spheres.py --preset quick
    .venv/bin/python scripts/bench_spheres.py --preset paper --mu 0 0.2 --realizations 3
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MUS = (0.0, 0.1, 0.2, 0.5, 1.0)


from jamjax.workflows.provenance import load_results as load
from jamjax.workflows.provenance import machine_info
from jamjax.workflows.provenance import save_results as save


def presets() -> dict:
    from jamjax.engine.units import ReducedUnits

    return {
        "paper": dict(phi_init=0.1, rate=1e-6, ke_per_mass=ReducedUnits().paper_ke_per_mass(), realizations=3),
        "quick": dict(phi_init=0.3, rate=5e-5, ke_per_mass=1e-20, realizations=2),
    }


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=("paper", "quick"), default="quick")
    p.add_argument("--n", type=int, default=1000, help="spheres per packing (default 1000)")
    p.add_argument("--mu", type=float, nargs="+", default=list(MUS), help="friction values (default 0 0.1 0.2 0.5 1)")
    p.add_argument("--realizations", "-R", type=int, default=None, help="realizations per mu (preset default)")
    p.add_argument("--phi-init", type=float, default=None, help="override the preset's starting packing fraction")
    p.add_argument("--rate", type=float, default=None, help="override the preset's strain per increment")
    p.add_argument("--ke-per-mass", type=float, default=None, help="override the preset's KE stop (reduced)")
    p.add_argument("--max-steps", type=int, default=None, help="step budget per jam (Scene default 2,000,000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dtype", choices=("float64", "float32"), default="float64")
    p.add_argument("--out", type=Path, default=ROOT / "out" / "bench_spheres.json")
    p.add_argument("--figure", type=Path, default=ROOT / "docs" / "figures" / "bench_spheres.png")
    p.add_argument("--fresh", action="store_true", help="ignore (and overwrite) records already in --out")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.n < 2:
        p.error(f"--n must be >= 2, got {a.n}")
    if any(not math.isfinite(m) or m < 0 for m in a.mu):
        p.error(f"--mu values must be finite and >= 0, got {a.mu}")
    if a.realizations is not None and a.realizations < 1:
        p.error(f"--realizations must be >= 1, got {a.realizations}")
    if a.max_steps is not None and a.max_steps < 1:
        p.error(f"--max-steps must be >= 1, got {a.max_steps}")
    return a


def protocol(a: argparse.Namespace) -> dict:
    """The scene parameters shared by every mu (the preset with CLI overrides)."""
    pr = dict(presets()[a.preset])
    R = pr.pop("realizations")
    for key in ("phi_init", "rate", "ke_per_mass", "max_steps"):
        v = getattr(a, key)
        if v is not None:
            pr[key] = v
    pr.update(n=a.n, seed=a.seed, dtype=a.dtype)
    return {"scene": pr, "realizations": a.realizations if a.realizations is not None else R}


def run_one(mu: float, proto: dict, progress: bool) -> dict:
    from jamjax.engine.config import Scene
    from jamjax.engine.engine import jam

    scene = Scene(mu=mu, **proto["scene"])
    res = jam(scene, realizations=proto["realizations"], progress=progress).to_dict()
    keep = (
        "phi_J",
        "phi_J_mean",
        "phi_J_std",
        "steps",
        "wall_s",
        "converged",
        "reason",
        "contacts_per_particle",
        "pressure_over_E",
        "ke_per_mass",
        "rebuilds",
        "reallocations",
        "us_per_particle_step",
        "steps_per_s",
        "realizations",
    )
    rec = {"mu": mu, **{k: res[k] for k in keep if k in res}}
    rec["dt"] = res["scene"].get("dt")
    rec["time_to_jam_s"] = res["wall_s"]  # all realizations at once, compile included
    rec["machine"] = machine_info()
    return rec


def table(records: list) -> str:
    rows = [
        "| mu | phi_J (mean ± std) | R | converged | steps (max) | z | wall (s) | steps/s | µs/particle-step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(records, key=lambda r: r["mu"]):
        z = sum(r["contacts_per_particle"]) / len(r["contacts_per_particle"])
        rows.append(
            f"| {r['mu']:g} | {r['phi_J_mean']:.4f} ± {r['phi_J_std']:.4f} | {r['realizations']} | "
            f"{sum(r['converged'])}/{len(r['converged'])} | {max(r['steps']):,} | {z:.2f} | "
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
    proto = protocol(a)
    doc = load(a.out, proto, a.fresh)
    done = {r["mu"] for r in doc["records"]}
    for mu in a.mu:
        if mu in done:
            print(f"mu = {mu:g}: already in {a.out}, skipped")
            continue
        print(f"mu = {mu:g}: jamming {proto['realizations']} x n={a.n} ({a.preset} preset)", flush=True)
        rec = run_one(mu, proto, progress=not a.no_progress)
        doc["records"] = [r for r in doc["records"] if r["mu"] != mu] + [rec]
        save(a.out, doc)
        print(
            f"mu = {mu:g}: phi_J = {rec['phi_J_mean']:.4f} +- {rec['phi_J_std']:.4f}, "
            f"{rec['wall_s']:.0f} s, {rec['us_per_particle_step']:.3f} us/particle-step",
            flush=True,
        )
    recs = sorted(doc["records"], key=lambda r: r["mu"])  # table and figure show every stored mu
    if not recs:
        return 0
    m = recs[-1]["machine"]
    sc = proto["scene"]
    print(
        f"\n{a.preset} preset: n={sc['n']}, phi_init={sc['phi_init']}, rate={sc['rate']:g}, "
        f"KE stop {sc['ke_per_mass']:.2g}, {proto['realizations']} realizations, {sc['dtype']}; "
        f"{m['date'][:10]}, {m['cpu_model']}, {m['cores']} cores, jax {m['jax_version']}\n"
    )
    print(table(recs))
    plot(
        recs,
        a.figure,
        f"n={sc['n']} Hertz spheres, {a.preset} preset (φ0={sc['phi_init']}, "
        f"rate {sc['rate']:g}), R={proto['realizations']}",
    )
    print(f"\nwrote {a.out} and {a.figure}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
