"""Morphology table (like Tables 3-5) and a Fig. 10-style overlay.

    .venv/bin/python scripts/morph_figure.py                      # synthetic sphere grains, d_sp 0.2..0.083
    .venv/bin/python scripts/morph_figure.py --library lib.npz    # every grain of a library
    .venv/bin/python scripts/morph_figure.py --image grain.png --pixel-um 1.2

Writes out/morph/table.json, out/morph/table.md and out/morph/fig10.png (the first grain, or --grain).
The synthetic grains are random-sequential-addition packings of unit spheres in a sphere of diameter
1/d_sp, shell first (a stand-in for the paper's wall-smoothed regular grains until a BPM library exists).
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
from pathlib import Path

import numpy as np

from jamjax import morphology as M


def rsa_sphere(d_sp: float, seed: int = 0, n_try: int = 30000) -> np.ndarray:
    R = 0.5 / d_sp - 0.5
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n_try // 3, 3))
    c = rng.uniform(-R, R, (n_try, 3))
    acc = np.empty((0, 3))
    for p in np.vstack([R * v / np.linalg.norm(v, axis=1)[:, None], c[np.linalg.norm(c, axis=1) <= R]]):
        if len(acc) == 0 or np.min(np.sum((acc - p) ** 2, axis=1)) >= 1.0:
            acc = np.vstack([acc, p])
    return acc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--library")
    ap.add_argument("--image")
    ap.add_argument("--pixel-um", type=float, help="image pixel size in um per px")
    ap.add_argument("--preset", default="paper", choices=M.PRESETS)
    ap.add_argument("--px-per-grain", type=float, default=M.PX_PER_GRAIN)
    ap.add_argument("--dsp", type=float, nargs="+", default=[0.2, 0.167, 0.143, 0.125, 0.1, 0.083])
    ap.add_argument("--grain", type=int, default=0)
    ap.add_argument("--out", default="out/morph")
    a = ap.parse_args()
    params = M.MorphologyParams.preset(a.preset)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {
        "date": datetime.date.today().isoformat(),
        "machine": f"{platform.machine()} {platform.processor()}",
        "preset": a.preset,
        "px_per_grain": a.px_per_grain,
    }
    rows = []
    if a.image:
        m = M.measure_image(a.image, pixel_size_um=a.pixel_um, params=params)
        grains, rows = [m], [{"source": a.image, **m.to_dict(geometry=False)}]
    elif a.library:
        lib = M.measure_library(M.load_library(a.library), px_per_grain=a.px_per_grain, params=params, progress=True)
        grains, rows = lib.grains, [{"source": a.library, **lib.summary()}]
    else:
        grains = []
        for d in a.dsp:
            m = M.measure_grain(rsa_sphere(d), px_per_grain=a.px_per_grain, params=params, name=f"sphere d_sp={d}")
            grains.append(m)
            rows.append({"d_sp": d, **m.to_dict(geometry=False)})
    (out / "table.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    lines = ["| grain | px/d_sp | chi_S | chi_RD | chi_RH |", "|---|---|---|---|---|"]
    for r in rows:
        if "mean" in r:
            mu, sd = r["mean"], r["std"]
            lines.append(
                f"| {r['source']} ({r['n_grains']} grains) | {r['px_per_dsp']['mean']:.1f} | "
                + " | ".join(f"{mu[k]:.3f} +- {sd[k]:.3f}" for k in ("sphericity", "roundness", "roughness"))
                + " |"
            )
        else:
            pxd = "" if r["px_per_dsp"] is None else f"{r['px_per_dsp']:.1f}"
            lines.append(
                f"| {r['name']} | {pxd} | {r['sphericity']:.3f} | {r['roundness']:.3f} | {r['roughness']:.3f} |"
            )
    (out / "table.md").write_text("\n".join(lines) + f"\n\n{meta}\n")
    print("\n".join(lines))
    M.plot_morphology(grains[min(a.grain, len(grains) - 1)], out / "fig10.png")
    print(f"wrote {out}/table.json, table.md, fig10.png")


if __name__ == "__main__":
    main()
