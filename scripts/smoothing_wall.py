"""How strongly the paper's smoothing wall must squeeze, inferred from its own Table 4 morphology.

    nice -n 10 .venv/bin/python scripts/smoothing_wall.py                 # resumable; then writes the report
    .venv/bin/python scripts/smoothing_wall.py --report-only              # the report from the records so far
    .venv/bin/python scripts/smoothing_wall.py --smoke --out DIR          # one tiny grain, two amplitudes

Section 3.3 smooths the regular grains by "the damped oscillation of a spherical wall" and gives no
schedule; jamjax's (:func:`jamjax.grains.smooth_with_wall`) oscillates the wall by ``amplitude``
subparticle diameters about the envelope plus one subparticle radius. This script builds the
regular smooth grain of each d_sp of Table 4 at several amplitudes (the same carved subparticles
each time: the packing is cached by ``jamjax.grains``), measures chi_S, chi_RD and chi_RH as the
study does (:func:`jamjax.morphology.measure_library`), and puts them beside the paper's values,
with the grain's phi_G by Monte Carlo and the spread of its outer-surface support function
``h(u) = max_i x_i.u + 1/2`` (lower is smoother). The rough grain carved from the same packing is
the row without a wall.

Score per amplitude: each chi_RD and chi_RH residual (computed - published) divided by the spread
(population std) of that descriptor's published smooth values at these d_sp, RMS over both and the
d_sp. chi_S is reported but left out of the score: jamjax's rough grains, which no wall touches, also
lie below Table 3's chi_S, so that offset is the morphology pipeline's, not the wall's. Records go
to ``--out`` after each grain, so a rerun continues; the report is regenerated from them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from jamjax._io import write_atomic
from jamjax.workflows import bench
from jamjax.workflows.provenance import load_results, machine_info, save_results

ROOT = Path(__file__).resolve().parents[1]

D_SPS = (0.2, 0.167, 0.143, 0.125, 0.1)
AMPLITUDES = (0.5, 1.0, 1.5, 2.0)
DESCRIPTORS = ("sphericity", "roundness", "roughness")
SCORED = ("roundness", "roughness")  #: chi_S is off for wall-less rough grains too (module docstring)
SYMBOL = {"sphericity": "chi_S", "roundness": "chi_RD", "roughness": "chi_RH"}
REPORT = ROOT / "docs" / "reports" / "smoothing-wall.md"
DATA = ROOT / "docs" / "reports" / "data" / "smoothing_wall.json"


def published() -> dict[float, dict[str, float]]:
    """d_sp -> the paper's Table 4 morphology of its regular smooth grain."""
    from jamjax.workflows.study import paper_rows

    df = paper_rows()
    df = df[df.grain_type == "regular_smooth"]
    return {round(float(r.d_sp), 3): {k: float(getattr(r, k)) for k in DESCRIPTORS} for r in df.itertuples()}


def support_spread(offsets: np.ndarray) -> float:
    u = np.random.default_rng(0).normal(size=(4000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return float(np.std((np.asarray(offsets) @ u.T).max(0) + 0.5))


def record_key(d_sp: float, amplitude: float | None) -> str:
    return f"d_sp {d_sp:g}/" + ("rough" if amplitude is None else f"amplitude {amplitude:g}")


def measure(d_sp: float, amplitude: float | None, smoke: bool) -> dict:
    """One grain: the rough carving (``amplitude`` None) or the smooth one at ``amplitude``."""
    from jamjax.grains import GrainLibrary, build_grain, lattice_packing
    from jamjax.morphology import measure_library

    t0 = time.perf_counter()
    packing = lattice_packing(5, "fcc", jitter=0.08, seed=3) if smoke else None
    kw = {} if amplitude is None else dict(smooth_kw={"amplitude": amplitude})
    g = build_grain("sphere", d_sp=d_sp, surface="rough" if amplitude is None else "smooth", packing=packing,
                    mc_points=100_000 if smoke else 1_000_000, **kw)  # fmt: skip
    m = measure_library(GrainLibrary([g]), px_per_grain=300.0 if smoke else 900.0).summary()["mean"]
    shape = {k: float(m[k]) for k in DESCRIPTORS}
    return dict(key=record_key(d_sp, amplitude), d_sp=d_sp, amplitude=amplitude, n=int(g.n), phi_G=float(g.phi_G),
                h_std=support_spread(g.offsets), **shape, seconds=time.perf_counter() - t0,
                machine=machine_info())  # fmt: skip


def scores(records: list[dict], paper: dict) -> dict[float, dict]:
    """amplitude -> {score, d_sps, rms per descriptor} over the d_sp the paper and the records share."""
    smooth = [r for r in records if r["amplitude"] is not None and round(r["d_sp"], 3) in paper]
    d_sps = sorted({round(r["d_sp"], 3) for r in smooth})
    spread = {k: float(np.std([paper[d][k] for d in d_sps])) or 1.0 for k in DESCRIPTORS}
    out = {}
    for a in sorted({r["amplitude"] for r in smooth}):
        rs = [r for r in smooth if r["amplitude"] == a]
        if {round(r["d_sp"], 3) for r in rs} != set(d_sps):
            continue  # not every grain measured yet: not comparable
        res = {k: np.array([r[k] - paper[round(r["d_sp"], 3)][k] for r in rs]) for k in DESCRIPTORS}
        scaled = np.concatenate([res[k] / spread[k] for k in SCORED])
        out[a] = dict(
            score=float(np.sqrt(np.mean(scaled**2))), rms={k: float(np.sqrt(np.mean(res[k] ** 2))) for k in DESCRIPTORS}
        )
    return out


def report(doc: dict, paper: dict, command: str) -> str:
    recs = doc["records"]
    machines = bench.machines_line([r["machine"] for r in recs])
    lines = [
        "# Report: the smoothing wall's strength, inferred from Table 4",
        "",
        "Generated by `scripts/smoothing_wall.py`; do not edit by hand. The regular smooth grain of each d_sp, "
        "smoothed by jamjax's spherical wall (`jamjax.grains.smooth_with_wall`) at several oscillation "
        "amplitudes (subparticle diameters; 0.5 was jamjax's default at every d_sp, the default is now a fifth of "
        "the grain diameter, `jamjax.grains.WALL_FRACTION`), beside the paper's Table 4 morphology. The "
        "paper gives no wall schedule. Why and what follows: [grains](../grains.md#smooth-grains-the-spherical-wall), "
        "[validation](../validation.md#the-papers-tables-3-4).",
        "",
        f"Measured on {machines or 'unknown'}. To rerun (resumable):",
        "",
        "```bash",
        command,
        "```",
        "",
        "Columns: *amplitude* of the wall (– is the rough grain carved from the same packing, no wall); *n* "
        "subparticles; *phi_G* by Monte Carlo (eqn (3) for the rough row); *h std* the spread of the outer "
        "surface's support function, subparticle diameters (lower is smoother); then each descriptor as "
        "jamjax / the paper's smooth grain (Table 4; the rough rows too, for the wall's change).",
        "",
        "| d_sp | amplitude | n | phi_G | h std | "
        + " | ".join(f"{SYMBOL[k]} jamjax / Table 4" for k in DESCRIPTORS)
        + " |",
        "|---|---|---|---|---|---|---|---|",
    ]
    key = lambda r: (-r["d_sp"], -1.0 if r["amplitude"] is None else r["amplitude"])  # noqa: E731
    for r in sorted(recs, key=key):
        p = paper.get(round(r["d_sp"], 3), {})
        cells = [f"{r[k]:.3f} / {p[k]:.3f}" if k in p else f"{r[k]:.3f} / –" for k in DESCRIPTORS]
        a = "–" if r["amplitude"] is None else f"{r['amplitude']:g}"
        lines.append(
            f"| {r['d_sp']:g} | {a} | {r['n']} | {r['phi_G']:.4f} | {r['h_std']:.4f} | " + " | ".join(cells) + " |"
        )
    sc = scores(recs, paper)
    if sc:
        best = min(sc, key=lambda a: sc[a]["score"])
        lines += [
            "",
            "Score per amplitude (RMS over chi_RD, chi_RH and the d_sp of the residuals, each divided by the "
            "spread of that descriptor's published values; lower is closer to Table 4), and each descriptor's "
            "RMS residual. chi_S is not scored: jamjax's rough grains, which no wall touches, also lie below "
            "Table 3's chi_S, an offset of the morphology pipeline ([morphology choices](morphology-choices.md)).",
            "",
            "| amplitude | score | " + " | ".join(f"{SYMBOL[k]} RMS" for k in DESCRIPTORS) + " |",
            "|---|---|" + "---|" * len(DESCRIPTORS),
        ]
        for a, s in sc.items():
            mark = " **(closest)**" if a == best else ""
            lines.append(
                f"| {a:g}{mark} | {s['score']:.2f} | " + " | ".join(f"{s['rms'][k]:.3f}" for k in DESCRIPTORS) + " |"
            )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--d-sp", type=float, action="append", default=None, help=f"(default {D_SPS})")
    ap.add_argument("--amplitude", type=float, action="append", default=None, help=f"(default {AMPLITUDES})")
    ap.add_argument("--out", type=Path, default=DATA)
    ap.add_argument("--report", type=Path, default=REPORT)
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--fresh", action="store_true", help="start the records anew")
    ap.add_argument("--smoke", action="store_true", help="a lattice packing at d_sp 0.2, coarse images (seconds)")
    a = ap.parse_args(argv)
    d_sps = tuple(a.d_sp or ((0.2,) if a.smoke else D_SPS))
    amps = tuple(a.amplitude or ((0.5, 2.0) if a.smoke else AMPLITUDES))
    if any(not (0.0 < d < 1.0) for d in d_sps) or any(not (x >= 0.0) for x in amps):
        ap.error("d_sp must lie in (0, 1) and amplitudes be >= 0")
    if a.smoke and a.out == DATA:
        ap.error("--smoke writes elsewhere: give --out (and --report)")
    paper = published()
    doc = load_results(a.out, {"smoke": bool(a.smoke)}, a.fresh)
    done = {r["key"] for r in doc["records"]}
    if not a.report_only:
        for d in d_sps:
            for amp in (None, *amps):
                if record_key(d, amp) in done:
                    continue
                rec = measure(d, amp, a.smoke)
                doc["records"].append(rec)
                save_results(a.out, doc)
                shape = " ".join(f"{SYMBOL[k]} {rec[k]:.3f}" for k in DESCRIPTORS)
                print(f"{rec['key']}: n {rec['n']} {shape} ({rec['seconds']:.0f} s)", file=sys.stderr, flush=True)
    command = "nice -n 10 .venv/bin/python scripts/smoothing_wall.py"
    a.report.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(a.report, report(doc, paper, command))
    print(a.report)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
