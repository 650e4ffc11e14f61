#!/usr/bin/env python
"""Elastic moduli of jammed sphere packings against pressure: G/B beside the scaling of the literature,
and the vibrational density of states of one packing.

For every pressure p/E (1e-6 ... 1e-4 by default) the engine jams ``--realizations`` random insertions
of ``--n`` spheres at each friction of ``--mu`` (one compiled sweep per pressure: friction is compiled
in and the mu = 0 lanes run the frictional path at mu = 0); each packing gets its stability certificate
and its elastic tensor (:mod:`jamjax.mechanics`: affine plus non-affine response by autodiff, rattlers
removed, fully mobilised contacts sliding as ``--sliding``). The figure shows

* G/B against p with the frictionless Hertz scaling G/B ~ p^(1/3) (O'Hern, Silbert, Liu & Nagel,
  PRE 68, 011306, 2003: B ~ p^(1/3), G ~ p^(2/3));
* G/B against z - z_iso (z_iso = 6 frictionless, 4 frictional) with the linear law G/B ~ z - z_iso;
* the density of states D(omega) of the dynamical matrix of the packing at the middle pressure.

Results go to ``OUT/results.json`` (machine and date of every record from
:func:`jamjax.workflows.provenance.machine_info`; rewritten after each pressure, so a killed run
resumes where it stopped) and the figure to ``OUT/moduli.png``; ``--report FILE`` also writes the
markdown report (machine, date, command, the table of moduli and certified fractions, the fitted
exponent of G/B against p) and copies the figure beside it under ``figures/``. Progress goes to
stderr::

    nice -n 10 .venv/bin/python scripts/moduli_figure.py               # 64 spheres, 5 pressures, 4 realizations
    .venv/bin/python scripts/moduli_figure.py --tiny --out out/moduli_tiny   # a check that it runs
    .venv/bin/python scripts/moduli_figure.py --plot-only --report docs/reports/mechanics.md
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PRESSURES = (1e-6, 3e-6, 1e-5, 3e-5, 1e-4)


def protocol_for(p: float, max_steps: int):
    """A fast jamming protocol at target p/E: the dense start of the tests, the controller gain scaled as
    the automatic one scales with pressure (~ p^(2/3)) and the KE stop with the elastic energy (~ p^(5/3))."""
    from jamjax.engine import Protocol

    r = p / 1e-5
    return Protocol(phi_init=0.3, rate=5e-4, p_target=p, gain=3e-5 * r ** (2 / 3), ke_per_mass=1e-14 * r ** (5 / 3),
                    max_steps=max_steps)  # fmt: skip


def run_pressure(p: float, args, machine: dict) -> list[dict]:
    from jamjax.engine import Engine, System
    from jamjax.mechanics import certify, elastic_tensor, packing_from_state, spectrum, stiffness_matrix

    mus = [float(m) for m in args.mu]
    eng = Engine(System(n=args.n, mu=max(mus)), protocol_for(p, args.max_steps), kernel=args.kernel)
    t0 = time.perf_counter()
    results, st = eng.run_sweep(mus, args.realizations, seed=args.seed)
    wall = time.perf_counter() - t0
    records = []
    for k, res in enumerate(results):
        for r in range(args.realizations):
            lane = k * args.realizations + r
            rec = dict(p_target=p, mu=mus[k], realization=r, seed=args.seed, n=args.n, sliding=args.sliding,
                       converged=bool(res.converged[r]), phi_J=res.phi_J[r], steps=res.steps[r], jam_wall_s=wall,
                       machine=machine)  # fmt: skip
            if not res.converged[r]:
                records.append(dict(rec, stable=False, reason=res.reason[r]))
                continue
            pk = packing_from_state(eng, st, lane)
            S = stiffness_matrix(pk, sliding=args.sliding)
            c = certify(None, stiffness=S)
            rec.update({key: c[key] for key in ("stable", "z", "z_iso", "zero_modes", "n_rattlers", "mobilised",
                                                 "lowest_eigenvalue", "pressure", "reason")})  # fmt: skip
            if c["stable"]:
                m = elastic_tensor(None, stiffness=S, check=False)
                rec.update(B=m.bulk_modulus, G=m.shear_modulus, G_over_B=m.shear_modulus / m.bulk_modulus,
                           B_affine=m.bulk_modulus_affine, G_affine=m.shear_modulus_affine)  # fmt: skip
                if r == 0:
                    rec["spectrum"] = spectrum(None, stiffness=S, solver="dense").eigenvalues.tolist()
            records.append(rec)
    return records


def plot(doc: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [r for r in doc["records"] if r.get("G_over_B") is not None]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.4))
    mus = sorted({r["mu"] for r in recs})
    colours = plt.cm.viridis(np.linspace(0, 0.85, max(1, len(mus))))
    for mu, col in zip(mus, colours):
        rs = [r for r in recs if r["mu"] == mu]
        ps = np.array([r["pressure"] for r in rs])
        gb = np.array([r["G_over_B"] for r in rs])
        dz = np.array([r["z"] - r["z_iso"] for r in rs])
        label = "frictionless" if mu == 0 else f"mu = {mu:g}"
        ax[0].loglog(ps, gb, "o", color=col, label=label, alpha=0.8)
        ok = dz > 0
        ax[1].loglog(dz[ok], gb[ok], "o", color=col, label=label, alpha=0.8)
        if mu == 0 and len(ps):
            pp = np.geomspace(ps.min(), ps.max(), 20)
            amp = np.exp(np.mean(np.log(gb) - np.log(ps) / 3))
            ax[0].loglog(pp, amp * pp ** (1 / 3), "k--", lw=1, label="p^(1/3) (O'Hern et al. 2003)")
            if ok.any():
                zz = np.geomspace(dz[ok].min(), dz[ok].max(), 20)
                amp = np.exp(np.mean(np.log(gb[ok]) - np.log(dz[ok])))
                ax[1].loglog(zz, amp * zz, "k--", lw=1, label="z - z_iso")
    ax[0].set(xlabel="p / E", ylabel="G / B", title="shear over bulk modulus")
    ax[1].set(xlabel="z - z_iso (6 frictionless, 4 frictional)", ylabel="G / B", title="against the contact excess")
    for a in ax[:2]:
        a.legend(fontsize=8)
    with_spec = [r for r in doc["records"] if r.get("spectrum")]
    if with_spec:
        ps = sorted({r["p_target"] for r in with_spec})
        mid = ps[len(ps) // 2]
        for r, col in zip([r for r in with_spec if r["p_target"] == mid], colours):
            w = np.sqrt(np.clip(np.asarray(r["spectrum"]), 0, None))
            label = "frictionless" if r["mu"] == 0 else f"mu = {r['mu']:g}"
            ax[2].hist(w, bins=30, density=True, histtype="step", color=col, lw=1.5, label=label)
        ax[2].set(xlabel="omega (reduced)", ylabel="D(omega)", title=f"density of states, p/E = {mid:g}")
        ax[2].legend(fontsize=8)
    m = doc["records"][0]["machine"] if doc["records"] else {}
    fig.suptitle(f"{doc['protocol']['n']} spheres; {m.get('cpu_model', '')}, {m.get('date', '')}", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _mean_std(v) -> str:
    v = np.asarray(v, float)
    if v.size == 0:
        return "–"
    return f"{v.mean():.4g} ± {v.std(ddof=1):.2g}" if v.size > 1 else f"{v.mean():.4g}"


def report(doc: dict, figure: Path, path: Path) -> Path:
    """The markdown report of ``doc``: machine, date, command, one row per (p, mu), the fitted exponent."""
    import shutil

    from jamjax.workflows.bench import write_text

    recs = doc["records"]
    machines = {(r["machine"].get("cpu_model"), r["machine"].get("python"), r["machine"].get("jax_version"),
                 r["machine"].get("engine_commit")) for r in recs}  # fmt: skip
    dates = sorted(r["machine"].get("date", "?") for r in recs)
    commands = sorted({r["machine"].get("command", "?") for r in recs})
    loads = [r["machine"].get("load_avg_1min") for r in recs if r["machine"].get("load_avg_1min") is not None]
    pr = doc["protocol"]
    fig_dst = path.parent.parent / "figures" / "moduli.png"
    fig_dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(figure, fig_dst)
    lines = [
        "# Report: elastic moduli of jammed sphere packings",
        "",
        "What was measured: the bulk modulus B and shear modulus G (affine plus non-affine response by autodiff,",
        "rattlers removed, fully mobilised contacts sliding as `" + pr["sliding"] + "`) of jammed packings of",
        f"{pr['n']} spheres at several target pressures and frictions, each packing's stability certificate,",
        "and the density of vibrational states of one packing. Method and meaning: the guide",
        "[Mechanics of jammed states](../mechanics.md).",
        "",
        "Generated by `scripts/moduli_figure.py --report` from its results file (each record holds its",
        "machine, date, jax version, engine commit and command).",
        "",
        "Machine: " + "; ".join(f"{c} (Python {py}, jax {jx} on CPU, engine commit {g})" for c, py, jx, g in machines),
        f"with {recs[0]['machine'].get('cores', '?')} cores shared with other jobs (1-minute load "
        + (f"{min(loads):.1f}-{max(loads):.1f}" if loads else "?")
        + ").",
        f"Date: {dates[0][:16]} to {dates[-1][:16]}.",
        "",
        "Commands (the run, resumed with more pressures where there are several lines; then the report):",
        "",
        "```bash",
        *[f"PYTHONPATH=$PWD JAMJAX_WORKERS=1 nice -n 10 {c}" for c in commands],
        "python " + " ".join(["scripts/moduli_figure.py", *sys.argv[1:]]),
        "```",
        "",
        "![G/B against p and against z - z_iso; density of states](../figures/moduli.png)",
        "",
        f"{pr['realizations']} realizations per (p, mu), seed {pr['seed']}, step budget {pr['max_steps']:,}.",
        "Stress in E (the particles' Young's modulus). `certified` counts the packings whose certificate says",
        "stable out of those that jammed; moduli are averaged over the certified ones.",
        "",
        "| p/E target | mu | jammed | certified | phi_J | z - z_iso | rattlers | B / E | G / E | G / B |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in sorted({r["p_target"] for r in recs}):
        for mu in sorted({r["mu"] for r in recs}):
            rs = [r for r in recs if r["p_target"] == p and r["mu"] == mu]
            if not rs:
                continue
            jam = [r for r in rs if r["converged"]]
            ok = [r for r in jam if r.get("stable")]
            lines.append(
                f"| {p:g} | {mu:g} | {len(jam)}/{len(rs)} | {len(ok)}/{len(jam)} | "
                f"{_mean_std([r['phi_J'] for r in jam])} | {_mean_std([r['z'] - r['z_iso'] for r in ok])} | "
                f"{_mean_std([r['n_rattlers'] for r in ok])} | {_mean_std([r['B'] for r in ok])} | "
                f"{_mean_std([r['G'] for r in ok])} | {_mean_std([r['G_over_B'] for r in ok])} |"
            )
    lines += ["", "Least-squares slope of log(G/B) against log(p) over the certified packings (the frictionless",
              "Hertz prediction near jamming is 1/3, O'Hern et al. 2003):", ""]  # fmt: skip
    for mu in sorted({r["mu"] for r in recs}):
        ok = [r for r in recs if r["mu"] == mu and r.get("G_over_B")]
        if len({r["p_target"] for r in ok}) >= 2:
            slope = np.polyfit(np.log([r["pressure"] for r in ok]), np.log([r["G_over_B"] for r in ok]), 1)[0]
            lines.append(f"* mu = {mu:g}: {slope:.3f} ({len(ok)} packings)")
        else:
            lines.append(f"* mu = {mu:g}: too few certified pressures to fit")
    not_ok = [r for r in recs if r["converged"] and not r.get("stable")]
    lines += ["", f"Jammed but not certified: {len(not_ok)}."]
    lines += [f"* p/E {r['p_target']:g}, mu {r['mu']:g}, realization {r['realization']}: {r.get('reason')}"
              for r in not_ok]  # fmt: skip
    return write_text(path, "\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=64, help="spheres per packing")
    ap.add_argument("--mu", type=float, nargs="+", default=[0.0, 0.3], help="frictions (one sweep per pressure)")
    ap.add_argument("--pressures", type=float, nargs="+", default=list(PRESSURES), help="target p/E values")
    ap.add_argument("--realizations", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sliding", default="free", choices=["free", "slip", "stuck"])
    ap.add_argument("--kernel", default="auto", choices=["auto", "native", "jax"])
    ap.add_argument("--max-steps", type=int, default=400_000)
    ap.add_argument("--tiny", action="store_true", help="32 spheres, 2 pressures, 1 realization: a check")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "moduli")
    ap.add_argument("--fresh", action="store_true", help="ignore earlier results in --out")
    ap.add_argument("--plot-only", action="store_true")
    ap.add_argument("--report", type=Path, default=None, help="also write the markdown report here")
    args = ap.parse_args(argv)
    if args.tiny:
        args.n, args.pressures, args.realizations = 32, [1e-5, 1e-4], 1
    from jamjax.workflows.provenance import load_results, machine_info, save_results

    proto = dict(n=args.n, mu=sorted(args.mu), realizations=args.realizations, seed=args.seed, sliding=args.sliding,
                 max_steps=args.max_steps)  # fmt: skip
    path = args.out / "results.json"
    doc = load_results(path, proto, args.fresh)
    if not args.plot_only:
        done = {r["p_target"] for r in doc["records"]}
        for p in args.pressures:
            if p in done:
                print(f"p/E = {p:g}: done earlier, kept", file=sys.stderr)
                continue
            t0 = time.perf_counter()
            recs = run_pressure(p, args, machine_info())
            doc["records"].extend(recs)
            save_results(path, doc)
            for r in recs:
                gb = r.get("G_over_B")
                print(f"p/E = {p:g} mu = {r['mu']:g} r{r['realization']}: stable {r.get('stable')}  "
                      f"z {r.get('z', float('nan')):.3f}  G/B {'n/a' if gb is None else f'{gb:.4f}'}  "
                      f"({time.perf_counter() - t0:.0f} s)", file=sys.stderr)  # fmt: skip
    if not doc["records"]:
        print("no results to plot", file=sys.stderr)
        return 1
    fig = plot(doc, args.out / "moduli.png")
    print("figure:", fig)
    print("results:", path)
    if args.report is not None:
        print("report:", report(doc, fig, args.report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
