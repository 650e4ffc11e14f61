#!/usr/bin/env python
"""What accuracy costs in time: phi_J and wall time against every protocol knob.

Accuracy is how close phi_J comes to its quasi-static limit; here that limit is estimated by the
slowest protocol this machine can afford for each family (the ``reference`` case: the paper's rate
1e-6 from phi = 0.1 for spheres). Time is the wall time of the case on this machine (compile
included, all R realizations of the case in one vmapped call).

Families (each at mu = 0.2 and mu = 0):

* ``spheres``: N monodisperse spheres (``--n``, default 400). Knobs, one at a time from the base
  protocol :data:`BASE` (:func:`jamjax.workflows.bench.quick_protocol`, jamjax's default when the study
  began: phi 0.3 start): fixed strain cap per increment (``rate``), the adaptive schedule
  (``schedule="adaptive"``, inertial bound ``inertial``), KE stop (``ke``), time step as a fraction of
  the Hertz contact time (``dt``), float32, the starting density (``start_0.1``; with KE stop 1e-16 it
  is :meth:`Protocol.default`).
* ``grains``: regular rough BPM grains (one-grain library per d_sp, built and kept under
  ``out/libs/``, all carved from one cached 500-subparticle packing), number of grains 10-20 and
  d_sp 0.2 -> 0.14 -> 0.1 (0.083 and 50 grains in the ``full`` preset).

Cases run in priority order and the JSON (``--out``) is rewritten atomically after each, so a killed
run resumes where it stopped; ``--max-minutes`` stops starting new cases after that long. The Pareto
plot (|phi_J - phi_ref| against wall time and particle-steps, the current default protocol starred,
adaptive squares) goes to ``docs/figures/accuracy_vs_time.png`` and a markdown table is printed.
``--smoke`` runs three tiny cases (the base and reference of 64 spheres, and 10 lattice-carved grains)
for a few hundred increments, into a temp folder. Results: docs/reports/accuracy.md.

    nice -n 10 .venv/bin/python scripts/accuracy_vs_time.py                  # quick preset
    .venv/bin/python scripts/accuracy_vs_time.py --only spheres --mu 0.2 --max-minutes 30
    .venv/bin/python scripts/accuracy_vs_time.py --plot-only
    .venv/bin/python scripts/accuracy_vs_time.py --smoke
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from pathlib import Path

from jamjax.workflows import bench

ROOT = Path(__file__).resolve().parents[1]
GRAIN_PHI_INIT = 0.15  # grains: random insertion of their bounding spheres (<= ~0.19)
SMOKE = dict(n=64, realizations=1, max_steps=200, mu=[0.2], cases=["default", "reference", "g10_d0.2"])


def base_protocol():
    """The protocol every knob is varied from (:func:`jamjax.workflows.bench.quick_protocol`): jamjax's
    default when the study began. The study then moved the sphere default to the phi 0.1 start with KE
    stop 1e-16 (``start_0.1_ke_1e-16``) and gave grains their slow-start reference. It is written into
    the results file, which refuses records made from another base."""
    return bench.quick_protocol("spheres")


def is_default(rec: dict) -> bool:
    """Whether a record ran jamjax's current default protocol (:meth:`Protocol.default` for spheres,
    :meth:`Protocol.default_grains` for grains) in float64, whatever its step budget."""
    from jamjax.engine import Protocol

    want = Protocol.default_grains() if rec["family"] == "grains" else Protocol.default()
    strip = lambda d: {k: v for k, v in d.items() if k != "max_steps"}  # noqa: E731
    return rec.get("dtype", "float64") == "float64" and strip(rec["protocol"]) == strip(dataclasses.asdict(want))


def _case(family: str, key: str, label: str, mu: float, n: int, R: int, base, over: dict, **extra) -> dict:
    over = dict(over)
    dtype = over.pop("dtype", "float64")
    protocol = dataclasses.asdict(base.replace(**over))
    return dict(family=family, key=key, label=label, mu=mu, n=n, R=R, protocol=protocol, dtype=dtype, **extra)


def sphere_cases(mu: float, n: int, R: int) -> list[dict]:
    """Cases in priority order; each case's overrides apply on top of the base protocol (``dtype``: the system's)."""
    cases = [
        ("default", "base: cap 5e-5 from 0.3, dt 0.02", {}),
        ("reference", "paper rate 1e-6 from phi 0.1", dict(phi_init=0.1, rate=1e-6)),
        ("adaptive_1e-2", "adaptive, I <= 1e-2", dict(schedule="adaptive", inertial=1e-2, rate=2e-4)),
        ("adaptive_1e-3", "adaptive, I <= 1e-3", dict(schedule="adaptive", inertial=1e-3, rate=2e-4)),
        ("rate_2e-4", "fixed cap 2e-4", dict(rate=2e-4)),
        ("rate_1e-5", "fixed cap 1e-5", dict(rate=1e-5)),
        ("ke_1e-16", "KE stop 1e-16", dict(ke_per_mass=1e-16)),
        ("ke_1e-24", "KE stop 1e-24", dict(ke_per_mass=1e-24)),
        ("dt_0.05", "dt 0.05 t_c", dict(dt_frac=0.05)),
        ("dt_0.01", "dt 0.01 t_c", dict(dt_frac=0.01)),
        ("float32", "float32 (KE stop 1e-12)", dict(dtype="float32", ke_per_mass=1e-12)),
        ("float64_ke_1e-12", "float64, KE stop 1e-12", dict(ke_per_mass=1e-12)),
        (
            "adaptive_phi0.1",
            "adaptive I <= 1e-2 from phi 0.1",
            dict(schedule="adaptive", inertial=1e-2, rate=2e-4, phi_init=0.1),
        ),
        ("band_0.03", "pressure band 3 %", dict(band=0.03)),
        ("adaptive_3e-4", "adaptive, I <= 3e-4", dict(schedule="adaptive", inertial=3e-4, rate=2e-4)),
        ("start_0.1", "cap 5e-5 from phi 0.1 (the paper's start)", dict(phi_init=0.1)),
        ("start_0.1_ke_1e-16", "cap 5e-5 from phi 0.1, KE stop 1e-16", dict(phi_init=0.1, ke_per_mass=1e-16)),
    ]
    if mu == 0:  # frictionless jams settle longer: the paper's rate from 0.1 is out of reach here
        cases = [c for c in cases if c[0] != "rate_1e-5"]
        cases[1] = ("reference", "fixed cap 1e-5 (slowest affordable)", dict(rate=1e-5))
    base = base_protocol()
    return [_case("spheres", f"spheres_mu{mu:g}_{k}", lab, mu, n, R, base, o, knob=k) for k, lab, o in cases]


def grain_cases(mu: float, R: int, full: bool) -> list[dict]:
    base = base_protocol().replace(phi_init=GRAIN_PHI_INIT)
    d_sps = (0.2, 0.14, 0.1, 0.083) if full else (0.2, 0.14, 0.1)
    cases = [
        ("g10_d0.2", 10, 0.2, {}),
        ("g20_d0.2", 20, 0.2, {}),
        ("g10_d0.2_reference", 10, 0.2, dict(rate=1e-5, phi_init=0.1)),
        ("g10_d0.2_adaptive", 10, 0.2, dict(schedule="adaptive", inertial=1e-2, rate=2e-4)),
        ("g10_d0.2_dt0.02", 10, 0.2, dict(dt_frac=0.02)),
        ("g10_d0.2_dt0.05", 10, 0.2, dict(dt_frac=0.05)),
    ]
    cases += [(f"g10_d{d:g}", 10, d, {}) for d in d_sps[1:]]
    if full:
        cases += [("g50_d0.2", 50, 0.2, {}), ("g50_d0.2_reference", 50, 0.2, dict(rate=1e-5, phi_init=0.1))]
        # the reference with the sphere default's KE stop: does 1e-16 change a grain packing's phi_J?
        cases += [
            (f"g{g}_d0.2_reference_ke_1e-16", g, 0.2, dict(rate=1e-5, phi_init=0.1, ke_per_mass=1e-16))
            for g in (10, 50)
        ]
    return [_case("grains", f"grains_mu{mu:g}_{k}", k, mu, g, R, base, o, d_sp=d, knob=k) for k, g, d, o in cases]


def library(d_sp: float, libdir: Path, smoke: bool):
    if smoke:  # lattice-carved stand-ins, never the study's grains
        return bench.smoke_library(d_sp)

    def packing():
        # every d_sp is carved from the same cached 500-subparticle packing (tiled periodically where the
        # grain is wider than its box): the cost and convergence are what is studied here, and a packing
        # without repetition at d_sp 0.1 would itself take longer than the study
        from jamjax.grains import subparticle_packing

        return subparticle_packing(500, seed=0)

    return bench.rough_library(libdir / f"rough_{d_sp:g}.npz", d_sp, packing=packing)


def run_case(case: dict, progress: bool, libdir: Path, smoke: bool) -> dict:
    from jamjax.engine import Protocol, System, jam
    from jamjax.grains import jam_library

    protocol = Protocol(**case["protocol"])
    t0 = time.perf_counter()
    if case["family"] == "spheres":
        system = System(n=case["n"], mu=case["mu"], dtype=case["dtype"])
        res = jam(system, protocol, realizations=case["R"], progress=progress)
    else:
        lib = library(case["d_sp"], libdir, smoke)
        res = jam_library(lib, n_grains=case["n"], mu=case["mu"], realizations=case["R"], protocol=protocol,
                          dtype=case["dtype"], progress=progress)  # fmt: skip
    rec = bench.jam_record(res)
    return {**rec, "elapsed_s": time.perf_counter() - t0}


def reference_of(rec: dict, by_key: dict) -> dict | None:
    if rec["family"] == "spheres":
        return by_key.get(f"spheres_mu{rec['mu']:g}_reference")
    if rec.get("d_sp") == 0.2 and rec["n"] in (10, 50):
        return by_key.get(f"grains_mu{rec['mu']:g}_g{rec['n']}_d0.2_reference")
    return None


def annotate(doc: dict) -> list[dict]:
    """Each record with its error |phi_J - phi_ref| and the uncertainty of that difference."""
    by_key = {r["key"]: r for r in doc["records"]}
    out = []
    for r in doc["records"]:
        r = dict(r)
        ref = reference_of(r, by_key)
        if ref is not None and all(ref["converged"]) and all(r["converged"]) and ref["key"] != r["key"]:
            r["error"] = abs(r["phi_J_mean"] - ref["phi_J_mean"])
            r["error_sigma"] = math.hypot(
                r["phi_J_std"] / math.sqrt(len(r["phi_J"])), ref["phi_J_std"] / math.sqrt(len(ref["phi_J"]))
            )
            r["ref_phi"] = ref["phi_J_mean"]
            r["ref_std"] = ref["phi_J_std"]
            r["steps_vs_ref"] = max(r["steps"]) / max(ref["steps"])  # kernel-, load- and R-independent
        out.append(r)
    return out


#: Silbert (2010), frictional spheres, slow compression: the quasi-static phi_J the paper's dataset
#: carries (../shared/data/augmented_dataset.csv, source "silbert_2010").
SILBERT = {0.0: 0.639, 0.1: 0.614, 0.2: 0.595, 0.5: 0.574, 1.0: 0.556}


def label_of(rec: dict) -> str:
    """The case's label (older records of the base case carry the label "default protocol")."""
    return "base: cap 5e-5 from 0.3, dt 0.02" if rec["knob"] == "default" else rec["label"]


def table(recs: list[dict]) -> str:
    lines = [
        "| case | family | mu | N | phi_J (mean ± std) | R | converged | certified stable | steps (max) | wall (s) | "
        "load | \\|phi_J − ref\\| (± σ) | steps vs ref | phi_J − Silbert |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in recs:
        err = (
            f"{r['error']:.4f} ± {r['error_sigma']:.4f}"
            if "error" in r
            else ("(ref)" if "reference" in r["key"] else "–")
        )
        sp = f"{r['steps_vs_ref']:.2f}×" if "steps_vs_ref" in r else "–"
        fam = r["family"] + (f" d_sp {r['d_sp']:g}" if r["family"] == "grains" else "")
        silbert = (
            f"{r['phi_J_mean'] - SILBERT[r['mu']]:+.4f}" if r["family"] == "spheres" and r["mu"] in SILBERT else "–"
        )
        label = label_of(r)
        phi = f"{r['phi_J_mean']:.4f} ± {r['phi_J_std']:.4f}"
        if not all(r["converged"]):  # never a phi_J as if it had jammed
            phi, silbert = f"**not jammed** (box at {r['phi_J_mean']:.4f} when the budget ran out)", "–"
        lines.append(
            f"| {label}{' **(default)**' if is_default(r) else ''} | {fam} | {r['mu']:g} | {r['n']} | {phi} "
            f"| {len(r['phi_J'])} | {sum(r['converged'])}/{len(r['converged'])} | {bench.certified(r)} | "
            f"{max(r['steps']):,} | "
            f"{r['wall_s']:.0f} | {r['machine']['load_avg_1min']:.1f} | {err} | {sp} | {silbert} |"
        )
    return "\n".join(lines)


def plot(recs: list[dict], path: Path, machine: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    groups = sorted({(r["family"], r["mu"]) for r in recs if "error" in r})
    if not groups:
        return
    # top row: wall time as measured (other jobs shared the cores, and older rows ran the pure-JAX
    # pair law: see the load in the table); bottom row: particle-steps per realization (max steps x N),
    # the load-, kernel- and R-independent cost (it does not show that a float32 particle-step is
    # cheaper than a float64 one)
    fig, axes = plt.subplots(2, len(groups), figsize=(max(7.5, 5.2 * len(groups)), 8.4), squeeze=False)
    for col, (fam, mu) in enumerate(groups):
        rs = [r for r in recs if r["family"] == fam and r["mu"] == mu and "error" in r]
        ref = next((r for r in recs if r["family"] == fam and r["mu"] == mu and "reference" in r["key"]), None)
        for row, xof, xlabel in (
            (0, lambda r: r["wall_s"], "wall time of the case (s)"),
            (1, lambda r: max(r["steps"]) * r["n"], "particle-steps per realization (max steps x N)"),
        ):
            ax = axes[row][col]
            for r in rs:
                mk, ms, c = "o", 6, "C0"
                if is_default(r):
                    mk, ms, c = "*", 16, "C3"
                elif "adaptive" in r["knob"]:
                    mk, ms, c = "s", 8, "C2"
                ax.errorbar(xof(r), r["error"], yerr=r["error_sigma"], fmt=mk, ms=ms, color=c, capsize=2)
                ax.annotate(label_of(r), (xof(r), r["error"]), fontsize=7, xytext=(3, 3), textcoords="offset points")
            if ref is not None:
                ax.axvline(xof(ref), color="k", ls=":", lw=1)
                ax.axhline(ref["phi_J_std"], color="grey", ls="--", lw=1)
                ax.text(xof(ref), 0.0, " reference", fontsize=7, rotation=90, va="bottom")
            ax.set_ylim(bottom=0.0)
            ax.set(xscale="log", xlabel=xlabel, ylabel="|phi_J - phi_J(reference)|", title=f"{fam}, mu = {mu:g}")
            ax.grid(alpha=0.3, which="both")
            ax.xaxis.set_minor_formatter(NullFormatter())
    fig.suptitle(
        "accuracy vs time: star = default protocol, square = adaptive, dotted = reference's time, "
        "dashed = reference's realization std;\nwall times mix the pure-JAX pair law under load and the "
        "native kernel (see the table); steps depend on neither"
        f"\n{machine}",
        fontsize=8,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    print(f"figure: {path}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=("quick", "full"), default="quick")
    ap.add_argument("--only", choices=("spheres", "grains"), nargs="+", default=["spheres", "grains"])
    ap.add_argument("--mu", type=float, nargs="+", default=None, help="frictions (default 0.2 0)")
    ap.add_argument("--n", type=int, default=None, help="spheres per realization (default 400)")
    ap.add_argument("--realizations", type=int, default=None, help="default 3")
    ap.add_argument("--cases", nargs="+", help="run only these case keys (or suffixes, e.g. default reference)")
    ap.add_argument("--max-steps", type=int, default=None, help="step budget of every case (default 1,500,000)")
    ap.add_argument("--max-minutes", type=float, default=None, help="start no new case after this long")
    ap.add_argument("--out", type=Path, default=None, help="default out/accuracy_vs_time.json")
    ap.add_argument("--figure", type=Path, default=None, help="default docs/figures/accuracy_vs_time.png")
    ap.add_argument("--plot-only", action="store_true")
    ap.add_argument(
        "--also",
        type=Path,
        nargs="+",
        default=[],
        help="more result files of this script (other --n/--realizations) to show in the table and plot",
    )
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--smoke", action="store_true", help="three tiny cases, a few hundred increments (temp --out)")
    args = ap.parse_args(argv)
    libdir = ROOT / "out" / "libs"
    if args.smoke:
        for key, val in SMOKE.items():
            if getattr(args, key) is None:
                setattr(args, key, val)
        tmp = bench.smoke_folder(args.out, "accuracy_vs_time")
        args.out, args.figure = args.out or tmp / "accuracy_vs_time.json", args.figure or tmp / "accuracy.png"
    for key, val in dict(mu=[0.2, 0.0], n=400, realizations=3, max_steps=1_500_000).items():
        if getattr(args, key) is None:
            setattr(args, key, val)
    args.out = args.out or ROOT / "out" / "accuracy_vs_time.json"
    args.figure = args.figure or ROOT / "docs" / "figures" / "accuracy_vs_time.png"
    if args.n < 16 or args.realizations < 1 or args.max_steps < 1:
        ap.error("--n must be >= 16, --realizations and --max-steps >= 1")

    proto = {
        "preset": args.preset,
        "n": args.n,
        "realizations": args.realizations,
        "max_steps": args.max_steps,
        "base": dataclasses.asdict(base_protocol()),
        "smoke": args.smoke,
        "version": 2,
    }
    results = bench.ResultsFile(args.out, proto)
    cases = []
    for mu in args.mu:
        if "spheres" in args.only:
            cases += sphere_cases(mu, args.n, args.realizations)
    for mu in args.mu:
        if "grains" in args.only:
            cases += grain_cases(mu, max(2, args.realizations - 1), args.preset == "full")
    if args.cases:
        cases = [c for c in cases if any(c["key"] == s or c["knob"] == s for s in args.cases)]
    for c in cases:
        c["protocol"]["max_steps"] = args.max_steps
    t_start = time.perf_counter()
    if not args.plot_only:
        todo = [c for c in cases if c["key"] not in results]
        print(f"{len(cases)} cases, {len(cases) - len(todo)} already in {args.out}, {len(todo)} to run", flush=True)
        for i, c in enumerate(todo):
            if args.max_minutes is not None and time.perf_counter() - t_start > 60 * args.max_minutes:
                print(f"--max-minutes {args.max_minutes} reached; {len(todo) - i} cases left (rerun to continue)")
                break
            print(f"[{i + 1}/{len(todo)}] {c['key']}: {c['label']}", flush=True)
            out = run_case(c, args.progress, libdir, args.smoke)
            results.add(c["key"], {**c, **out})
            print(
                f"    phi_J {out['phi_J_mean']:.4f} +- {out['phi_J_std']:.4f}  steps {max(out['steps']):,}  "
                f"wall {out['wall_s']:.0f} s  converged {sum(out['converged'])}/{len(out['converged'])}",
                flush=True,
            )
    import json

    merged = dict(results.doc, records=list(results.records))
    for extra in args.also:
        merged["records"] += [
            r for r in json.loads(extra.read_text())["records"] if r["key"] not in {q["key"] for q in merged["records"]}
        ]
    recs = annotate(merged)
    print(table(recs))
    if recs:
        plot(recs, args.figure, bench.machine_line(recs[-1]["machine"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
