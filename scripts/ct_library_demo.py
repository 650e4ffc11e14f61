"""CT-to-library demo on a synthetic stack: segmentation recovery vs ground truth, PSD match, timings, memory.

    .venv/bin/python scripts/ct_library_demo.py [--size 96] [--seed 0] [--out out/ct_demo]

Writes ``<out>/stack.tif``, ``<out>/library/`` (``jamjax.physical.ct.envelope_library`` outputs: envelopes, psd.png,
library.json) and ``<out>/demo.json`` (recovery, timings, peak RSS, date, machine).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from datetime import date
from pathlib import Path

import numpy as np

from jamjax.physical import ct, psd, synthetic


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-separation-um", type=float, default=78.0)
    ap.add_argument("--out", default="out/ct_demo")
    a = ap.parse_args()
    out = Path(a.out)
    t0 = time.perf_counter()
    s = synthetic.synthetic_stack((a.size,) * 3, seed=a.seed, n_candidates=64)
    t_synth = time.perf_counter() - t0
    ct.write_stack(out / "stack.tif", s.image, s.voxel_size_um)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    seg = ct.segment_stack(ct.read_stack(out / "stack.tif"), min_separation_um=a.min_separation_um)
    t_seg = time.perf_counter() - t0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # recovery: each envelope matched to the ground-truth grain it overlaps most
    sizes = np.bincount(s.labels.ravel())
    ious, rel = [], []
    for e in seg.envelopes:
        sl = tuple(slice(o, o + n) for o, n in zip(e.origin, e.mask.shape))
        tl = s.labels[sl][e.mask]
        lab = int(np.bincount(tl).argmax())
        inter = int(np.count_nonzero(tl == lab))
        ious.append(inter / (e.n_voxels + sizes[lab] - inter))
        rel.append(e.equivalent_diameter_um / s.diameters_um[lab - 1] - 1)
    ref = psd.lognormal_psd(200.0, 0.2, name="log-normal D50 = 200 um, sigma = 0.2 (number)")
    t0 = time.perf_counter()
    rep = ct.envelope_library(
        seg,
        ref,
        out / "library",
        basis="number",
        seed=a.seed,
        extra_curves={"ground truth (whole grains, d_eq)": s.interior_diameters_um},
    )
    t_lib = time.perf_counter() - t0
    demo = {
        "command": f"scripts/ct_library_demo.py --size {a.size} --seed {a.seed} --min-separation-um "
        f"{a.min_separation_um}",
        "date": date.today().isoformat(),
        "machine": f"{platform.machine()} {platform.processor()} {platform.system()}, {os.cpu_count()} cores",
        "stack_shape": list(s.image.shape),
        "voxel_size_um": s.voxel_size_um,
        "packing_fraction": s.packing_fraction,
        "n_true_whole": int((~s.cut).sum()),
        "n_segmented": len(seg.envelopes),
        "n_dropped_border": seg.n_border,
        "iou_median": float(np.median(ious)),
        "iou_min": float(np.min(ious)),
        "d_eq_rel_error_median": float(np.median(rel)),
        "d_eq_rel_error_max_abs": float(np.max(np.abs(rel))),
        "seconds": {"synthetic": t_synth, "segment": t_seg, "library": t_lib},
        "peak_rss_increase_bytes_per_voxel": (rss1 - rss0) * 1024 / s.image.size,
        "library": {
            k: rep[k]
            for k in (
                "n_envelopes",
                "n_selected",
                "rmse_initial_pct",
                "rmse_final_pct",
                "converged",
                "sampling_check",
                "bpm_library",
            )
        },
    }
    (out / "demo.json").write_text(json.dumps(demo, indent=2) + "\n")
    print(json.dumps(demo, indent=2))


if __name__ == "__main__":
    main()
