"""What the stability certificate costs: seconds per certificate of frictional sphere packings, by solver.

For each ``--sizes`` N: one packing of N spheres at ``--mu`` jammed with the default protocol (seed 0,
without the certificate; its state file is written beside ``--out``), its stiffness matrix (the
per-contact sparse assembly, as ``lane_certificate`` builds it), then, each in a child process with a
time limit (``--timeout``):

* ``dense``: ``certify(solver="dense")``, LAPACK on the whole spectrum;
* ``sparse``: ``certify(solver="eigsh")``, the sparse solves the certificate takes above
  ``CERTIFY_DENSE_MAX`` degrees of freedom (the bordered LU for the singular values);
* ``doubled``: the same, with the singular values from the doubled matrix (the earlier path, now the
  fallback): ``certify(solver="eigsh", singular="doubled")``.

A solve past the limit is recorded as such. Records are resumable (``--fresh`` starts over) and the
markdown table (``--report``) carries the machine and date.

Usage::

    .venv/bin/python scripts/certificate_cost.py                 # N 64 300 1000; out/certificate_cost.json
    .venv/bin/python scripts/certificate_cost.py --smoke
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from jamjax.workflows import bench

ROOT = Path(__file__).resolve().parents[1]
SOLVES = ("dense", "sparse", "doubled")

#: solve -> (certify's solver, its singular-value method)
_SETTINGS = {"dense": ("dense", "bordered"), "sparse": ("eigsh", "bordered"), "doubled": ("eigsh", "doubled")}

_CHILD = """
import json, sys, time
from jamjax.mechanics import certify, load_state, stiffness_matrix
path, solver, singular = sys.argv[1:4]
S = stiffness_matrix(load_state(path), method="sparse")
t0 = time.perf_counter()
c = certify(None, stiffness=S, solver=solver, singular=singular)
rep = {k: c[k] for k in ("stable", "zero_modes", "lowest_singular_value")}
rep["seconds"] = time.perf_counter() - t0
rep["dof"] = S.n
print(json.dumps(rep))
"""


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 300, 1000])
    p.add_argument("--mu", type=float, default=0.2)
    p.add_argument("--solves", nargs="+", choices=SOLVES, default=list(SOLVES))
    p.add_argument("--timeout", type=float, default=120.0, help="seconds allowed to one solve")
    p.add_argument("--out", type=Path, default=None, help="results (default out/certificate_cost.json)")
    p.add_argument("--report", type=Path, default=None, help="default docs/reports/certificate_cost.md")
    p.add_argument("--fresh", action="store_true")
    p.add_argument("--smoke", action="store_true", help="64 spheres, a fast protocol, temp folder")
    a = p.parse_args(argv)
    if a.smoke:
        tmp = bench.smoke_folder(a.out, "certificate_cost")
        a.sizes, a.out, a.report = [64], a.out or tmp / "certificate_cost.json", a.report or tmp / "report.md"
    a.out = a.out or ROOT / "out" / "certificate_cost.json"
    a.report = a.report or ROOT / "docs" / "reports" / "certificate_cost.md"
    if any(n < 8 for n in a.sizes) or a.timeout <= 0 or not a.mu > 0:
        p.error("--sizes must be >= 8, --timeout > 0 and --mu > 0 (the frictional certificate)")
    return a


def packing(a, n: int) -> tuple[Path, dict]:
    """The jammed state file of ``n`` spheres and its jam record (jammed again on a resume: seed 0 gives the
    same packing)."""
    from jamjax.engine import Engine, Protocol, System
    from jamjax.mechanics import save_state

    path = a.out.parent / "certificate_states" / f"n{n}_mu{a.mu:g}{'_smoke' if a.smoke else ''}.npz"
    protocol = bench.fast_protocol() if a.smoke else Protocol.default()
    eng = Engine(System(n=n, mu=a.mu), protocol, certify=False)
    res, st = eng.run(1, seed=0)
    save_state(path, eng, st, 0)
    return path, {"phi_J": res.phi_J[0], "converged": bool(res.converged[0]), "jam_wall_s": res.wall_s}


def solve(a, path: Path, which: str) -> dict:
    cmd = [sys.executable, "-c", _CHILD, str(path), *_SETTINGS[which]]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=a.timeout, cwd=ROOT)
    except subprocess.TimeoutExpired:
        return {"seconds": None, "timed_out": True}
    if r.returncode != 0:
        raise SystemExit(f"{which} on {path} failed:\n{r.stderr[-3000:]}")
    return {**json.loads(r.stdout.splitlines()[-1]), "timed_out": False}


def report(doc: dict) -> str:
    pr = doc["protocol"]
    rec = {r["key"]: r for r in doc["records"]}
    m = doc["records"][0]["machine"] if doc["records"] else {}
    lines = [
        "# Report: the cost of the stability certificate",
        "",
        f"Seconds per certificate of one frictional sphere packing (mu {pr['mu']:g}, the default protocol, seed 0),",
        "by solver, beside the jam that made it. What the certificate is and when each solver runs:",
        "[the mechanics guide](../mechanics.md#the-certificate-on-every-jam-result).",
        "",
        "To regenerate: `.venv/bin/python scripts/certificate_cost.py` (records in `out/certificate_cost.json`;",
        f"each solve in a child process, stopped after {pr['timeout']:g} s).",
        "",
        f"Measured on {bench.machine_line(m)}.",
        "",
        "| spheres | degrees of freedom | jam | dense (LAPACK) | sparse (bordered LU) | doubled matrix | stable | zero modes |",  # noqa: E501
        "|---|---|---|---|---|---|---|---|",
    ]

    def cell(r):
        if r is None:
            return "–"
        return f"> {pr['timeout']:g} s (stopped)" if r["timed_out"] else f"{r['seconds']:.2f} s"

    for n in pr["sizes"]:
        got = {s: rec.get(f"n={n}/{s}") for s in SOLVES}
        done = [r for r in got.values() if r and not r["timed_out"]]
        dof = done[0]["dof"] if done else "?"
        stable = {str(r["stable"]) for r in done}
        zeros = {str(min(r["zero_modes"], 12)) for r in done}
        jam = next((f"{r['jam_wall_s']:.0f} s" for r in got.values() if r), "–")
        lines.append(f"| {n} | {dof} | {jam} | {cell(got['dense'])} | {cell(got['sparse'])} | {cell(got['doubled'])} | "
                     f"{'/'.join(sorted(stable)) or '–'} | {'/'.join(sorted(zeros)) or '–'} |")  # fmt: skip
    lines += ["", "Zero modes are counted among the lowest 12 singular values (the sparse solves' `k`).", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    a = parse_args(argv)
    store = bench.ResultsFile(a.out, {"sizes": a.sizes, "mu": a.mu, "timeout": a.timeout, "smoke": a.smoke}, a.fresh)
    for n in a.sizes:
        todo = [s for s in a.solves if f"n={n}/{s}" not in store]
        if not todo:
            continue
        path, jam = packing(a, n)
        for which in todo:
            rec = store.add(f"n={n}/{which}", {"n": n, **jam, **solve(a, path, which)})
            print(f"n={n} {which}: {rec['seconds']} s", file=sys.stderr, flush=True)
    bench.write_text(a.report, report(store.doc))
    print(f"wrote {a.report}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
