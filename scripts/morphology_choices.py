"""Which of the morphology pipeline's unstated choices reproduce the paper's Tables 3-4.

    nice -n 10 .venv/bin/python scripts/morphology_choices.py            # resumable; then writes the report
    .venv/bin/python scripts/morphology_choices.py --report-only         # the report from the records so far
    .venv/bin/python scripts/morphology_choices.py --smoke --out DIR     # one tiny grain, two choices (seconds)

The paper gives chi_S, chi_RD and chi_RH of one regular rough and one regular smooth grain at each d_sp
(Tables 3-4: 24 values at d_sp 0.2, 0.143, 0.1 and 0.083).  This script builds those grains (or loads
them from ``--grains``; the subparticle packings are cached by ``jamjax.grains``), projects and
measures each under a grid of the choices the paper leaves open, and ranks the combinations by their
residuals against the 24 published values:

* roughness normaliser: D_2D/2, D_2D, the circumscribed or inscribed radius, or the subparticle
  diameter (applied to the RMS residual in px, so it costs nothing to compare);
* LOWESS averaging window (arc length, fraction of D_2D) and robustifying iterations;
* corner surface: the fitted surface, or a lighter LOWESS of its own;
* projection plane: least principal axis (``pca``) or a scan for the maximum projected area;
* resolution (px per grain diameter).

Grid: a factorial in window x iterations x projection at 900 px per grain with corners on the fitted
surface, one factor at a time around the current ``paper`` preset for the rest (corner surface,
resolution, more windows), then a targeted search (finer windows, other resolutions and corner
surfaces around the best combination of the first two).  Each combination's measurements are
recorded atomically in ``--out`` (``results.json``) as soon as they are done, so a rerun continues.

Score: each residual (computed - published) is divided by the spread (population std) of that
descriptor's 8 published values, so chi_RH (values ~0.01-0.05) counts as much as chi_RD (~0.6-1); the
overall score is the RMS of the 24 scaled residuals.  Plain RMS residuals per descriptor are reported
beside it.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from jamjax import morphology as M
from jamjax._io import write_atomic
from jamjax.workflows.provenance import load_results, machine_info, save_results

ROOT = Path(__file__).resolve().parents[1]

#: Tables 3 (rough) and 4 (smooth) of the paper: (chi_S, chi_RD, chi_RH) per (surface, d_sp).
PUBLISHED: dict[tuple[str, float], tuple[float, float, float]] = {
    ("rough", 0.2): (0.878, 0.617, 0.055),
    ("rough", 0.143): (0.913, 0.799, 0.043),
    ("rough", 0.1): (0.966, 0.923, 0.030),
    ("rough", 0.083): (0.979, 1.000, 0.020),
    ("smooth", 0.2): (0.968, 0.829, 0.036),
    ("smooth", 0.143): (0.982, 1.000, 0.028),
    ("smooth", 0.1): (0.993, 1.000, 0.016),
    ("smooth", 0.083): (0.991, 1.000, 0.013),
}
DESCRIPTORS = ("sphericity", "roundness", "roughness")
SYMBOL = {"sphericity": "chi_S", "roundness": "chi_RD", "roughness": "chi_RH"}
#: Roughness normalisers: the length the RMS radial residual (px) is divided by.
NORMALISERS = {
    "r2d": "D_2D/2",
    "d2d": "D_2D",
    "rcirc": "D_2D,c/2 (circumscribed radius)",
    "rins": "D_2D,i/2 (inscribed radius)",
    "dsp": "the subparticle diameter in px",
}


@dataclasses.dataclass(frozen=True)
class Choice:
    """One combination of the pipeline's open choices (the roughness normaliser is applied afterwards)."""

    window: float = M.LOWESS_WINDOW_D2D  # LOWESS window, fraction of D_2D
    it: int = M.LOWESS_IT  # LOWESS robustifying iterations (fitted surface)
    corner: float | None = M.CORNER_WINDOW_D2D  # None: corners on the fitted surface; else its own window
    orientation: str = "pca"  # projection plane
    px_per_grain: float = M.PX_PER_GRAIN  # resolution

    @property
    def key(self) -> str:
        c = "fit" if self.corner is None else f"{self.corner:g}"
        return f"w{self.window:g}_it{self.it}_c{c}_{self.orientation}_px{self.px_per_grain:g}"

    def params(self) -> M.MorphologyParams:
        return M.MorphologyParams(lowess_window_d2d=self.window, lowess_it=self.it, corner_window_d2d=self.corner)

    def label(self) -> str:
        c = "fitted" if self.corner is None else f"LOWESS {self.corner:g} D_2D"
        return (
            f"window {self.window:g} D_2D, it {self.it}, corners on {c}, {self.orientation}, "
            f"{self.px_per_grain:g} px/D_2D"
        )


DEFAULT = Choice()


def measure_choice(grain: Any, choice: Choice, masks: dict | None = None) -> dict[str, Any]:
    """Measure one grain under one choice: the three descriptors and what the normalisers need.

    ``masks`` caches the projections by (grain id, orientation, resolution) across choices.
    Returns sphericity, roundness (clipped), roundness_raw, roundness_status, roughness_px, d2d_px, the
    circumscribed and inscribed radii (px), px_per_dsp and n_corners.
    """
    ck = (id(grain), choice.orientation, choice.px_per_grain)
    proj = None if masks is None else masks.get(ck)
    if proj is None:
        proj = M.project_grain(grain, px_per_grain=choice.px_per_grain, orientation=choice.orientation)
        if masks is not None:
            masks[ck] = proj
    m = M.measure_mask(proj.mask, params=choice.params(), px_per_dsp=proj.px_per_dsp)
    return {
        "sphericity": float(m.sphericity),
        "roundness": float(m.roundness),
        "roundness_raw": float(m.roundness_raw),
        "roundness_status": m.roundness_status,
        "roughness_px": float(m.roughness_px),
        "d2d_px": float(m.d2d_px),
        "rcirc_px": float(m.circumscribed.r),
        "rins_px": float(m.inscribed.r),
        "px_per_dsp": float(proj.px_per_dsp),
        "n_corners": len(m.corners),
    }


def roughness(rec: dict[str, Any], norm: str) -> float:
    """chi_RH of one measurement under a normaliser (see NORMALISERS)."""
    den = {
        "r2d": 0.5 * rec["d2d_px"],
        "d2d": rec["d2d_px"],
        "rcirc": rec["rcirc_px"],
        "rins": rec["rins_px"],
        "dsp": rec["px_per_dsp"],
    }[norm]
    return rec["roughness_px"] / den


def computed(rec: dict[str, Any], norm: str) -> tuple[float, float, float]:
    return rec["sphericity"], rec["roundness"], roughness(rec, norm)


SCALE = {
    d: float(np.std([v[i] for v in PUBLISHED.values()])) for i, d in enumerate(DESCRIPTORS)
}  # spread of each descriptor's published values


def score(grains: dict[str, dict], norm: str, published: dict | None = None) -> dict[str, float]:
    """RMS residual per descriptor, plain RMS over all values and the scaled overall score."""
    published = published or PUBLISHED
    res: dict[str, list[float]] = {d: [] for d in DESCRIPTORS}
    for gk, rec in grains.items():
        pub = published[_parse_grain_key(gk)]
        for d, c, p in zip(DESCRIPTORS, computed(rec, norm), pub, strict=True):
            res[d].append(c - p)
    out = {f"rms_{d}": float(np.sqrt(np.mean(np.square(v)))) for d, v in res.items()}
    allr = [x for v in res.values() for x in v]
    out["rms_all"] = float(np.sqrt(np.mean(np.square(allr))))
    out["score"] = float(np.sqrt(np.mean([(x / SCALE[d]) ** 2 for d, v in res.items() for x in v])))
    out["score_rd_rh"] = float(
        np.sqrt(np.mean([(x / SCALE[d]) ** 2 for d, v in res.items() if d != "sphericity" for x in v]))
    )
    return out


def _grain_key(surface: str, d_sp: float) -> str:
    return f"{surface}_{d_sp:g}"


def _parse_grain_key(k: str) -> tuple[str, float]:
    s, d = k.split("_")
    return s, float(d)


# ------------------------------------------------------------------------------------------------
# grains
# ------------------------------------------------------------------------------------------------
def load_or_build(folder: Path, surface: str, d_sp: float, seed: int, progress: bool, n: int | None = None):
    """The regular grain (sphere envelope, one grain, packing seed ``seed``) from ``folder`` or built.

    The packing is ``jamjax.grains``' default (size and protocol); when random insertion cannot reach
    that protocol's starting packing fraction, it starts from ``FALLBACK_PHI_INIT`` instead (the
    grain's provenance records the protocol).  ``n`` overrides the packing size (a smaller packing is
    tiled by the carving, see ``docs/grains.md``).
    """
    from jamjax.grains import (
        GrainLibrary,
        build_grain,
        default_packing_size,
        packing_cache_path,
        packing_protocol,
        subparticle_packing,
    )

    path = folder / f"{surface}_{d_sp:g}.npz"
    if path.is_file():
        return GrainLibrary.load(path)[0]
    n = default_packing_size(d_sp) if n is None else int(n)
    fallback = packing_protocol(phi_init=FALLBACK_PHI_INIT)
    if not packing_cache_path(n, seed).is_file() and packing_cache_path(n, seed, fallback).is_file():
        pack = subparticle_packing(n, seed=seed, progress=progress, protocol=fallback)  # made by an earlier run
    else:
        try:
            pack = subparticle_packing(n, seed=seed, progress=progress)
        except ValueError as exc:
            if "could not insert" not in str(exc):
                raise
            print(f"  {exc}; starting the packing from phi {FALLBACK_PHI_INIT}", file=sys.stderr)
            pack = subparticle_packing(n, seed=seed, progress=progress, protocol=fallback)
    grain = build_grain("sphere", d_sp=d_sp, surface=surface, seed=seed, packing=pack, name=f"{surface}_{d_sp:g}")
    GrainLibrary([grain]).save(path)
    return grain


#: Starting packing fraction of a subparticle packing when the default start cannot be inserted.
FALLBACK_PHI_INIT = 0.25


def grain_summary(grain: Any) -> dict[str, Any]:
    """What the report says about a grain: its size and the packing it was carved from."""
    pk = grain.provenance.get("packing", {})
    return {
        "n": grain.n,
        "packing_n": pk.get("n"),
        "seed": pk.get("seed"),
        "box": float(np.mean(pk.get("box", [float("nan")]))),
        "D": 1.0 / grain.d_sp,
        "phi_init": (pk.get("protocol") or {}).get("phi_init"),
    }


def tiny_grain():
    """A small sphere grain carved from a jittered lattice (no engine run), for --smoke."""
    from jamjax.grains import build_grain, lattice_packing

    return build_grain("sphere", d_sp=0.25, surface="rough", packing=lattice_packing(cells=5, jitter=0.05))


# ------------------------------------------------------------------------------------------------
# the grid
# ------------------------------------------------------------------------------------------------
FACTORIAL = {
    "window": (0.25, 0.375, 0.5, 0.625, 0.75, 1.0),
    "it": (0, 3),
    "orientation": ("pca", "max_area"),
}
ONE_AT_A_TIME = {
    "window": (0.1, 0.175, 1.5),
    "corner": (0.1, 0.25),
    "px_per_grain": (450.0, 1350.0),
}


def factorial_grid() -> list[Choice]:
    out = [
        Choice(window=w, it=i, orientation=o)
        for o in FACTORIAL["orientation"]
        for i in FACTORIAL["it"]
        for w in FACTORIAL["window"]
    ]
    out += [dataclasses.replace(DEFAULT, **{k: v}) for k, vs in ONE_AT_A_TIME.items() for v in vs]
    return list(dict.fromkeys(out))


def targeted_grid(best: Choice) -> list[Choice]:
    """Finer windows and other resolutions around the best combination of the factorial."""
    ws = sorted({round(best.window + dw, 4) for dw in (-0.1, -0.05, 0.05, 0.1)} - {best.window})
    out = [dataclasses.replace(best, window=w) for w in ws if 0.0 < w <= 2.0]
    out += [dataclasses.replace(best, px_per_grain=p) for p in (600.0, 1350.0)]
    out += [dataclasses.replace(best, corner=c) for c in (None, 0.05, 0.1, 0.25) if c != best.corner]
    return list(dict.fromkeys(out))


def combinations(doc: dict, grain_keys: set[str], keys: set[str] | None = None) -> list[dict]:
    """Per choice, ``{"key", "choice", "grains": {grain key: measurement}}`` for the choices measured
    on every grain of ``grain_keys`` (and, if given, whose key is in ``keys``), in record order."""
    by: dict[str, dict] = {}
    for r in doc["records"]:
        ck = r["key"].split("/")[0]
        if keys is not None and ck not in keys:
            continue
        by.setdefault(ck, {"key": ck, "choice": r["choice"], "grains": {}})["grains"][r["grain"]] = r
    return [
        {**c, "grains": {g: c["grains"][g] for g in sorted(grain_keys)}}
        for c in by.values()
        if grain_keys <= set(c["grains"])
    ]


def choice_from_key(key: str) -> Choice:
    """The :class:`Choice` whose ``key`` this is (e.g. ``w0.5_it0_cfit_pca_px900``)."""
    try:
        w, it, c, *o, px = key.split("_")
        ch = Choice(
            window=float(w[1:]),
            it=int(it[2:]),
            corner=None if c == "cfit" else float(c[1:]),
            orientation="_".join(o),
            px_per_grain=float(px[2:]),
        )
    except (ValueError, IndexError) as exc:
        raise SystemExit(f"not a choice key: {key!r} ({exc})") from exc
    if ch.key != key:
        raise SystemExit(f"not a choice key: {key!r} (reads back as {ch.key!r})")
    return ch


def choice_of(rec: dict) -> Choice:
    return Choice(**rec["choice"])


def best_of(records: list[dict]) -> tuple[dict, str, dict]:
    """(record, normaliser, score) with the lowest overall score over records x normalisers."""
    best = None
    for r in records:
        for n in NORMALISERS:
            s = score(r["grains"], n)
            if best is None or s["score"] < best[2]["score"]:
                best = (r, n, s)
    assert best is not None
    return best


# ------------------------------------------------------------------------------------------------
# the report
# ------------------------------------------------------------------------------------------------
def _versions() -> dict[str, str]:
    import jax
    import skimage
    import statsmodels

    return {
        "python": platform.python_version(),
        "jax": jax.__version__,
        "numpy": np.__version__,
        "scikit-image": skimage.__version__,
        "statsmodels": statsmodels.__version__,
    }


def _lscpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name"):
                return line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return platform.processor() or platform.machine()


def _residual_rows(grains: dict[str, dict], norm: str) -> list[str]:
    rows = [
        "| grain | d_sp | px/d_sp | chi_S | paper | res | chi_RD | paper | res | chi_RH | paper | res |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for gk in sorted(grains, key=lambda k: (_parse_grain_key(k)[0], -_parse_grain_key(k)[1])):
        s, d = _parse_grain_key(gk)
        c, p = computed(grains[gk], norm), PUBLISHED[(s, d)]
        cells = " | ".join(f"{ci:.3f} | {pi:.3f} | {ci - pi:+.3f}" for ci, pi in zip(c, p, strict=True))
        flag = "" if grains[gk]["roundness_status"] == "ok" else " (no corner circle)"
        rows.append(f"| {s}{flag} | {d:g} | {grains[gk]['px_per_dsp']:.0f} | {cells} |")
    return rows


def _score_cells(s: dict) -> str:
    return (
        f"{s['rms_sphericity']:.3f} | {s['rms_roundness']:.3f} | {s['rms_roughness']:.4f} | "
        f"{s['rms_all']:.3f} | {s['score']:.2f} | {s['score_rd_rh']:.2f}"
    )


def spread_rows(recs: list[dict], other: list[dict], other_seed: int, norm_of: dict[str, str]) -> list[str]:
    """How much the descriptors move when the grains come from another packing seed (same choice)."""
    theirs = {r["key"]: r for r in other}
    rows = [
        f"## Grain-to-grain spread: the same choices on grains from packing seed {other_seed}",
        "",
        "The paper measured one grain per d_sp; another grain built the same way gives other values. "
        "Differences (seed "
        f"{other_seed} - this run's seed) on the grains both runs measured, and each choice's score on the other "
        "grains (same normaliser; both scores over the grains both runs measured):",
        "",
        "| combination | normaliser | grain | d chi_S | d chi_RD | d chi_RH | score here | score there |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in recs:
        o = theirs.get(r["key"])
        if o is None:
            continue
        n = norm_of.get(r["key"], M.ROUGHNESS_NORM)
        common = sorted(set(r["grains"]) & set(o["grains"]))
        if not common:
            continue
        here = score({g: r["grains"][g] for g in common}, n)["score"]
        there = score({g: o["grains"][g] for g in common}, n)["score"]
        for i, g in enumerate(common):
            d = [a - b for a, b in zip(computed(o["grains"][g], n), computed(r["grains"][g], n), strict=True)]
            tail = f"{here:.2f} | {there:.2f}" if i == 0 else " | "
            rows.append(
                f"| {choice_of(r).label() if i == 0 else ''} | `{n}` | {g} | {d[0]:+.3f} | {d[1]:+.3f} | "
                f"{d[2]:+.4f} | {tail} |"
            )
    rows += ["", "Measured by: " + "; ".join(f"`{c}`" for c in _commands(other))]
    return rows + [""]


def _commands(recs: list[dict]) -> list[str]:
    """The distinct command lines that made the records, in order of first use."""
    seen = [g.get("machine", {}).get("command") for r in recs for g in r["grains"].values()]
    return list(dict.fromkeys(c for c in seen if c))


def write_report(
    recs: list[dict],
    m: dict,
    path: Path,
    command: str,
    elapsed_s: float | None,
    spread: tuple[list[dict], int] | None = None,
    grain_info: dict[str, Any] | None = None,
) -> None:
    by_key = {r["key"]: r for r in recs}
    best_rec, best_norm, best_s = best_of(recs)
    cur = by_key.get(DEFAULT.key)
    cur_s = score(cur["grains"], M.ROUGHNESS_NORM) if cur else None
    ver = _versions()
    gks = sorted(best_rec["grains"], key=lambda k: (_parse_grain_key(k)[0], -_parse_grain_key(k)[1]))
    dsps = sorted({_parse_grain_key(k)[1] for k in gks}, reverse=True)
    L = [
        "# Report: the morphology choices that reproduce Tables 3-4",
        "",
        "Generated by `scripts/morphology_choices.py`; do not edit by hand. What was measured: chi_S, chi_RD and",
        "chi_RH of jamjax's regular rough and smooth grains (sphere envelope, one grain each, packing seed "
        f"{m['seed']}) at d_sp {', '.join(f'{d:g}' for d in dsps)}, under each combination of the choices",
        "the paper leaves open, against the 24 values of the paper's Tables 3-4. The method and every parameter:",
        "[the morphology guide](../morphology.md).",
        "",
        f"* Machine: {_lscpu_model()}, {machine_info()['cores']} cores (shared with other jobs)",
        "* Versions: " + ", ".join(f"{k} {v}" for k, v in ver.items()),
        f"* Date: {datetime.date.today().isoformat()}"
        + f"; the measurements took {sum(g['seconds'] for r in recs for g in r['grains'].values()) / 60:.1f} min "
        "of wall time in all (nice, shared cores; the grain builds are not counted)"
        + ("" if elapsed_s is None or elapsed_s < 60 else f"; this invocation {elapsed_s / 60:.1f} min"),
        f"* Command: `{command}`",
        "* The records were measured by: "
        + "; ".join(f"`{c}`" for c in _commands(recs))
        + " (the same settings give the same record whichever run made it)",
        f"* Records: {len(recs)} combinations x {len(gks)} grains, each x {len(NORMALISERS)} roughness normalisers",
        "",
        "**Score.** Residual = computed - published. Each residual is divided by the spread (population std) "
        "of that descriptor's 8 published values ("
        + ", ".join(f"{SYMBOL[d]} {SCALE[d]:.3f}" for d in DESCRIPTORS)
        + "), and the score is the RMS of the 24 scaled residuals (0 = the table exactly; 1 = errors as large "
        "as the table's own variation). `score RD+RH` is the same over the 16 chi_RD and chi_RH values only: "
        "chi_S depends on the grain, the projection plane and the resolution, not on the smoothing, so "
        "it ranks the smoothing choices without the grains' chi_S mismatch. `RMS all` is the plain RMS of "
        "the 24 unscaled residuals (dominated by chi_RD).",
        "",
        "Normalisers: " + "; ".join(f"`{k}` = {v}" for k, v in NORMALISERS.items()) + ".",
        "",
        "## Best combination vs the current `paper` preset",
        "",
        "| combination | normaliser | RMS chi_S | RMS chi_RD | RMS chi_RH | RMS all | score | score RD+RH |",
        "|---|---|---|---|---|---|---|---|",
    ]
    if cur_s is not None:
        L.append(f"| current `paper` preset: {DEFAULT.label()} | `{M.ROUGHNESS_NORM}` | {_score_cells(cur_s)} |")
    L.append(f"| **best**: {choice_of(best_rec).label()} | `{best_norm}` | {_score_cells(best_s)} |")
    if grain_info:
        L += [
            "",
            "## The grains",
            "",
            "| grain | subparticles | packing n (seed) | packing box side | grain D | tiled | packing phi_init |",
            "|---|---|---|---|---|---|---|",
        ]
        for gk in gks:
            gi = grain_info.get(gk)
            if gi is not None:
                L.append(
                    f"| {gk} | {gi['n']} | {gi['packing_n']} ({gi['seed']}) | {gi['box']:.2f} | {gi['D']:.2f} | "
                    f"{'yes' if gi['D'] + 1.0 > gi['box'] else 'no'} | {gi['phi_init']} |"
                )
        L += [
            "",
            "A grain wider than its packing's box less one subparticle (`tiled`) is carved from tiled "
            "periodic images of the packing, so its structure repeats (docs/grains.md); `--packing-n` sets "
            "that on purpose where a packing of the default size was not affordable. A packing starts from "
            "phi_init 0.25 where random insertion could not reach the default start.",
        ]
    L += ["", f"### Best: {choice_of(best_rec).label()}, roughness / {NORMALISERS[best_norm]}", ""]
    L += _residual_rows(best_rec["grains"], best_norm)
    if cur is not None:
        L += ["", f"### Current `paper` preset: {DEFAULT.label()}, roughness / D_2D/2", ""]
        L += _residual_rows(cur["grains"], M.ROUGHNESS_NORM)
    L += ["", "### The roughness normalisers", ""]
    L += ["| pipeline | normaliser | RMS chi_RH | score |", "|---|---|---|---|"]
    for name, r in (("current", cur), ("best", best_rec)):
        if r is None:
            continue
        for n in NORMALISERS:
            s = score(r["grains"], n)
            L.append(f"| {name} | `{n}` ({NORMALISERS[n]}) | {s['rms_roughness']:.4f} | {s['score']:.2f} |")
    if spread is not None:
        L += [""] + spread_rows(recs, spread[0], spread[1], {best_rec["key"]: best_norm})
    # one factor at a time around the current preset
    L += ["", "## One factor at a time around the current preset (roughness / D_2D/2)", ""]
    L += [
        "| factor | value | RMS chi_S | RMS chi_RD | RMS chi_RH | RMS all | score | score RD+RH |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for f in ("window", "it", "corner", "orientation", "px_per_grain"):
        rows = [r for r in recs if _differs_only_in(choice_of(r), f)]
        for r in sorted(rows, key=lambda r: str(getattr(choice_of(r), f))):
            v = getattr(choice_of(r), f)
            mark = " (current)" if choice_of(r) == DEFAULT else ""
            L.append(f"| {f} | {v}{mark} | {_score_cells(score(r['grains'], 'r2d'))} |")
    # ranking of every combination
    L += [
        "",
        "## Every combination, best first (each with its best normaliser)",
        "",
        "| rank | combination | normaliser | RMS chi_S | RMS chi_RD | RMS chi_RH | RMS all | score | score RD+RH |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    ranked = sorted(
        ((r, min(NORMALISERS, key=lambda n, r=r: score(r["grains"], n)["score"])) for r in recs),
        key=lambda rn: score(rn[0]["grains"], rn[1])["score"],
    )
    for i, (r, n) in enumerate(ranked, 1):
        L.append(f"| {i} | {choice_of(r).label()} | `{n}` | {_score_cells(score(r['grains'], n))} |")
    # the 24 residuals of every combination
    head = " | ".join(f"{SYMBOL[d]} {k}" for d in DESCRIPTORS for k in gks)
    L += [
        "",
        "## The 24 residuals of every combination",
        "",
        "Computed - published, each combination with its best normaliser, in the ranking's order.",
        "",
        "<details><summary>table</summary>",
        "",
        f"| rank | key | normaliser | {head} |",
        "|" + "---|" * (3 + len(DESCRIPTORS) * len(gks)),
    ]
    for i, (r, n) in enumerate(ranked, 1):
        cells = []
        for j in range(len(DESCRIPTORS)):
            for k in gks:
                rec = r["grains"][k]
                cells.append(f"{computed(rec, n)[j] - PUBLISHED[_parse_grain_key(k)][j]:+.3f}")
        L.append(f"| {i} | `{r['key']}` | `{n}` | " + " | ".join(cells) + " |")
    L += ["", "</details>", ""]
    write_atomic(path, "\n".join(L) + "\n")


def _differs_only_in(c: Choice, field: str) -> bool:
    return all(getattr(c, f.name) == getattr(DEFAULT, f.name) for f in dataclasses.fields(Choice) if f.name != field)


# ------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/morph_choices", help="folder of results.json and the grain files")
    ap.add_argument("--grains", default=None, help="folder of the grain libraries (default: OUT/grains)")
    ap.add_argument("--d-sp", type=float, nargs="+", default=[0.2, 0.143, 0.1, 0.083])
    ap.add_argument("--seed", type=int, default=0, help="packing seed of every grain")
    ap.add_argument(
        "--packing-n",
        nargs="+",
        default=[],
        metavar="D_SP=N",
        help="packing size for these d_sp instead of the default (e.g. 0.083=1627: carved from tiled images)",
    )
    ap.add_argument("--report", default=str(ROOT / "docs" / "reports" / "morphology-choices.md"))
    ap.add_argument("--report-only", action="store_true", help="write the report from the records so far")
    ap.add_argument("--build-only", action="store_true", help="only build (or check) the grain files")
    ap.add_argument("--no-targeted", action="store_true", help="skip the targeted search after the factorial")
    ap.add_argument("--smoke", "--tiny", action="store_true", help="one tiny grain, two choices (a few seconds)")
    ap.add_argument("--only", nargs="+", metavar="KEY", help="measure only these choice keys (no targeted search)")
    ap.add_argument("--spread", metavar="DIR", help="OUT folder of a run on grains of another packing seed")
    ap.add_argument("--fresh", action="store_true", help="discard the records in OUT/results.json")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True)
    a = ap.parse_args(argv)
    out = Path(a.out)
    command = " ".join([Path(sys.executable).name, *sys.argv])
    t0 = time.perf_counter()
    if a.smoke:
        grains = {"rough_0.25": tiny_grain()}
        choices = [Choice(px_per_grain=200.0), Choice(window=1.0, it=3, px_per_grain=200.0)]
        PUBLISHED[("rough", 0.25)] = (0.9, 0.8, 0.03)  # stand-in target: the smoke run measures nothing
        proto = {"smoke": True, "seed": 0}
        report = out / "morphology-choices.md"
    else:
        gdir = Path(a.grains) if a.grains else out / "grains"
        proto = {"seed": a.seed}
        report = Path(a.report)
        grains = {}
        try:
            sizes = {float(k): int(v) for k, v in (x.split("=") for x in a.packing_n)}
        except ValueError:
            ap.error(f"--packing-n takes D_SP=N pairs, got {a.packing_n}")
        if not a.report_only:
            for s in ("rough", "smooth"):
                for d in a.d_sp:
                    print(f"grain {s} d_sp={d:g}", file=sys.stderr)
                    grains[_grain_key(s, d)] = load_or_build(gdir, s, d, a.seed, a.progress, sizes.get(d))
        if a.build_only:
            return 0
        choices = factorial_grid()
        if a.only:
            known = {c.key: c for c in choices + targeted_grid(DEFAULT)}
            choices = [known[k] if k in known else choice_from_key(k) for k in a.only]
    rpath = out / "results.json"
    doc = load_results(rpath, proto, a.fresh)
    if not a.report_only:
        masks: dict = {}
        done = {r["key"] for r in doc["records"]}

        def run(todo: list[Choice]) -> None:
            from jamjax._progress import progress_bar

            jobs = [(c, gk) for c in todo for gk in grains if f"{c.key}/{gk}" not in done]
            with progress_bar(enabled=a.progress) as bar:
                task = bar.add_task("morphology choices", total=len(jobs))
                for c, gk in jobs:
                    t = time.perf_counter()
                    meas = measure_choice(grains[gk], c, masks)
                    key = f"{c.key}/{gk}"
                    doc["records"].append(
                        {
                            "key": key,
                            "choice": dataclasses.asdict(c),
                            "grain": gk,
                            **meas,
                            "seconds": time.perf_counter() - t,
                            "machine": machine_info(),
                        }
                    )
                    save_results(rpath, doc)
                    done.add(key)
                    bar.advance(task)

        run(choices)
        if not a.smoke and not a.no_targeted and not a.only:
            factorial_keys = {c.key for c in choices}
            best, _, _ = best_of(combinations(doc, set(grains), factorial_keys))
            run(targeted_grid(choice_of(best)))
    want = set(grains) or {r["grain"] for r in doc["records"]}
    combos = combinations(doc, want)
    if not combos:
        print("no combination has been measured on every grain yet", file=sys.stderr)
        return 1
    spread = None
    if a.spread:
        sdoc = json.loads((Path(a.spread) / "results.json").read_text())
        spread = (combinations(sdoc, {r["grain"] for r in sdoc["records"]}), sdoc["protocol"]["seed"])
    if not grains and not a.smoke:
        from jamjax.grains import GrainLibrary

        gdir = Path(a.grains) if a.grains else out / "grains"
        grains = {f.stem: GrainLibrary.load(f)[0] for f in sorted(gdir.glob("*.npz")) if f.stem in want}
    info = {gk: grain_summary(g) for gk, g in grains.items()}
    elapsed = None if a.report_only else time.perf_counter() - t0
    write_report(combos, proto, report, command, elapsed, spread, info)
    best_rec, best_norm, best_s = best_of(combos)
    print(f"best: {best_rec['key']} / {best_norm}: score {best_s['score']:.3f} (rms all {best_s['rms_all']:.4f})")
    print(f"wrote {rpath} and {report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
