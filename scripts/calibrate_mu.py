"""Effective friction mu from grain morphology and a target phi_J, by inverting eqn (13).

Three modes:

    # one grain type (same options as `jamjax calibrate`, incl. --morphology, --verify, --iterate, --json)
    .venv/bin/python scripts/calibrate_mu.py one --sphericity 0.9 --roundness 0.8 --roughness 0.03 --target-phi 0.55

    # many grain types at once (vmapped solve): CSV with sphericity, roundness, roughness, target_phi[, name]
    .venv/bin/python scripts/calibrate_mu.py table grains.csv --coefficients refit --json out/mu_table.json

    # consistency check on the dataset itself: solve each row's mu from its descriptors and phi_J,
    # compare with the mu the row was simulated/measured with
    .venv/bin/python scripts/calibrate_mu.py dataset-check --json out/mu_dataset_check.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd


def _table(path: str, coefficients: str, uncertainty: str, samples: int, seed: int) -> list[dict]:
    from jamjax import calibration as cal

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"table {str(p)!r} does not exist")
    df = pd.read_csv(p)
    need = ["sphericity", "roundness", "roughness", "target_phi"]
    miss = [c for c in need if c not in df.columns]
    if miss:
        raise ValueError(f"table {str(p)!r} lacks column(s) {miss}; needs {need} (+ optional 'name')")
    res = cal.calibrate(
        *(df[c].to_numpy(float) for c in need),
        coefficients=coefficients,
        uncertainty=uncertainty,
        n_samples=samples,
        seed=seed,
    )
    names = df["name"].astype(str).tolist() if "name" in df.columns else [f"row {i}" for i in range(len(df))]
    return [{"name": n, **r.to_dict()} for n, r in zip(names, res)]


def _dataset_check(coefficients: str) -> dict:
    from jamjax import calibration as cal
    from jamjax.calibration.dataset import load_dataset

    df = load_dataset()
    res = cal.calibrate(
        df["sphericity"].to_numpy(),
        df["roundness"].to_numpy(),
        df["roughness"].to_numpy(),
        df["phi_j"].to_numpy(),
        coefficients=coefficients,
        uncertainty="delta",
    )
    rows = []
    for (_, r), c in zip(df.iterrows(), res):
        rows.append(
            {
                "source": r["source"],
                "grain_type": r["grain_type"],
                "d_sp": r["d_sp"],
                "mu_true": r["mu"],
                "phi_j": r["phi_j"],
                "reachable": c.reachable,
                "mu_cal": c.mu,
                "mu_std": c.mu_std,
                "phi_range": c.phi_range,
            }
        )
    t = pd.DataFrame(rows)
    ok = t["reachable"].to_numpy(bool)
    err = (t.loc[ok, "mu_cal"] - t.loc[ok, "mu_true"]).to_numpy(float)
    summ = {
        "coefficients": coefficients,
        "n_rows": int(len(t)),
        "n_reachable": int(ok.sum()),
        "median_abs_error_mu": float(np.median(np.abs(err))) if err.size else None,
        "by_source": {},
    }
    for src, g in t.groupby("source", sort=False):
        gk = g[g["reachable"]]
        e = (gk["mu_cal"] - gk["mu_true"]).to_numpy(float)
        summ["by_source"][src] = {
            "n": int(len(g)),
            "n_reachable": int(len(gk)),
            "median_abs_error_mu": float(np.median(np.abs(e))) if e.size else None,
        }
    return {"summary": summ, "rows": json.loads(t.to_json(orient="records"))}


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "one":
        from jamjax.cli import app

        app(["calibrate", *argv[1:]], standalone_mode=True)
        return 0
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="mode", required=True)
    sub.add_parser("one", help="one grain type; options as `jamjax calibrate --help`")
    t = sub.add_parser("table", help="many grain types from a CSV (vmapped)")
    t.add_argument("csv")
    t.add_argument("--uncertainty", default="delta", choices=["delta", "sample", "bootstrap", "none"])
    t.add_argument("--samples", type=int, default=500)
    t.add_argument("--seed", type=int, default=0)
    d = sub.add_parser("dataset-check", help="recover each dataset row's mu from its phi_J")
    for s in (t, d):
        s.add_argument("--coefficients", default="refit", choices=["paper", "refit"])
        s.add_argument("--json", default=None, help="write the full result here")
    a = ap.parse_args(argv)
    try:
        if a.mode == "table":
            out = _table(a.csv, a.coefficients, a.uncertainty, a.samples, a.seed)
            for r in out:
                mu = (
                    "unreachable"
                    if r["mu"] is None
                    else f"{r['mu']:.4g} +- {r['mu_std']:.2g}"
                    if r["mu_std"] is not None
                    else f"{r['mu']:.4g}"
                )
                hi = r["phi_range"][1]
                print(
                    f"{r['name']:>16s}: target {r['target_phi']:.4f} -> mu = {mu}"
                    f"  (phi_J reachable up to {'inf' if hi is None else f'{hi:.4f}'})"
                )
        else:
            out = _dataset_check(a.coefficients)
            s = out["summary"]
            print(
                f"eqn (13) {s['coefficients']}: {s['n_reachable']}/{s['n_rows']} dataset rows have a mu >= 0 that "
                f"reproduces their phi_J; median |mu_cal - mu| = {s['median_abs_error_mu']:.3g}"
            )
            for src, v in s["by_source"].items():
                e = v["median_abs_error_mu"]
                print(
                    f"  {src:14s} {v['n_reachable']:2d}/{v['n']:2d} reachable, median |error| "
                    f"{'n/a' if e is None else f'{e:.3g}'}"
                )
    except ValueError as exc:
        ap.error(str(exc))
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(out, indent=1) + "\n")
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
