"""From a micro-CT stack of sand to the friction its BPM grains must use (Martin & Cooper 2025).

The question jamjax exists to answer, end to end in one call: which intergranular friction mu must a
simulation use so that the BPM grains built from *these* grains jam at the packing fraction the real
ones reach? The paper's path, each step the one its section describes:

1. **Stack to envelopes** (Section 3.1): read the stack, threshold, distance transform, peaks,
   watershed (:func:`jamjax.physical.ct.segment_stack`).
2. **PSD-matched library** (Section 3.5): eqn (4) sizes, greedy removal until the cumulative curve is
   within RMSE 3 % of the reference PSD (:func:`jamjax.physical.ct.envelope_library`), and the kept
   envelopes carved into rigid BPM grains at ``d_sp`` (:func:`jamjax.physical.ct.bpm_library`).
3. **Morphology** (Section 4): sphericity, roundness and roughness of every carved grain, averaged
   over the library as for the paper's irregular grains (:func:`jamjax.morphology.measure_library`).
4. **First guess** (Section 7): eqn (13) solved for mu at the target phi_J with the library's
   descriptors, with the refit coefficients (the start) and the paper's printed ones (reported).
5. **Closed loop** (Sections 5, 7): the library itself jammed at that mu, then at the next mu a
   safeguarded secant / regula-falsi search picks, until the simulated phi_J lies within the target's
   uncertainty. Every mu jams the *same* grain selections and insertions (paired realizations), so
   differences between mus come from mu; one compiled engine serves every mu
   (:func:`jamjax.grains.library_jam_function`, worker processes over the cores, or tasks on a Dask
   cluster through :class:`jamjax.workflows.executors.ExecutorPool`).
6. **Answer**: the simulated mu whose phi_J is within the band, with ``mu_std`` from the target's std
   and the standard error of the simulated mean propagated through the local, paired slope
   d phi_J / d mu. When no mu in ``[0, mu_max]`` gets there, the answer is *unreachable* with the
   simulated range phi_J(mu_max)..phi_J(0) and what would change it; never a clamped mu.

The target comes from the command line or from the laboratory trials of Section 2 (ASTM D7481,
:meth:`Target.from_lab_trials`: :func:`jamjax.physical.lab.combine_trials`).

Folder (``out_dir``), every file written atomically (:mod:`jamjax._io`)::

    manifest.json      format, jamjax version, the stack's sha256 and every setting that determines the
                       library and the jams; a rerun must match it (:class:`FolderMismatch` otherwise)
    library/           the envelope library's files (library.json, envelopes_*.npz, psd.png)
    bpm_library.json   what the library stage found: segmentation, PSD match, packing, grain sizes
    bpm_library.npz    the carved library (written last: its presence means the library stage is done)
    morphology.json    the library's morphology (means, stds, per grain)
    jams.jsonl         one JSON line per jammed mu (phi_J and outcome per realization, cost), rewritten
                       whole after every jam: a kill loses at most the jam in flight
    report.json        the last report (:meth:`SandToMu.calibrate`)
    sand_to_mu.png     its figure (:func:`plot_sand_to_mu`)

A rerun with the same settings reuses the library, the morphology and every recorded jam, and the
search, a deterministic function of the jams it has seen, replays them and continues. The target, the
tolerance and the jam budget are not part of the manifest: a new target reuses the jams already made.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from jamjax._io import TEMP_GLOB, jsonable, read_jsonl, write_atomic, write_json
from jamjax.engine.config import Protocol

__all__ = [
    "FORMAT",
    "DEFAULT_TOL",
    "STATUS_EXIT",
    "Target",
    "SandSettings",
    "FolderMismatch",
    "NotJammed",
    "protocol_preset",
    "reference_psd",
    "stack_fingerprint",
    "read_jams",
    "search_mu",
    "SandToMu",
    "calibrate_grains",
    "format_sand_report",
    "plot_sand_to_mu",
]

FORMAT: str = "jamjax-sand-to-mu-v1"
#: Tolerance on |phi_sim - target| when the target carries no uncertainty of its own.
DEFAULT_TOL: float = 0.005
#: Smallest and largest change of mu from one search jam to the next (outside a bracket).
MIN_STEP: float = 0.02
MAX_STEP: float = 0.5
#: A bracket narrower than this in mu, with neither end within the tolerance, means the realization
#: noise exceeds the tolerance: the search stops instead of splitting hairs.
MU_RESOLUTION: float = 1e-3
#: mu is jammed at this many decimals, so that a rerun finds the same jams under the same keys.
MU_DECIMALS: int = 6
#: Step to the neighbour that gives the local slope when the first point is already within the band.
SLOPE_STEP: float = 0.05
#: Exit codes of ``jamjax calibrate-grains`` by report status.
STATUS_EXIT: dict[str, int] = {"converged": 0, "not_jammed": 3, "unreachable": 4, "not_converged": 5}

_QUICK = {"n_grains": 6, "realizations": 2, "packing_n": 300, "protocol": "quick"}


class FolderMismatch(ValueError):
    """The output folder holds a calibration made with other settings (or another stack)."""


class NotJammed(RuntimeError):
    """No realization jammed at some mu: phi_J cannot be measured there."""


# ------------------------------------------------------------------------------------------------
# Target and settings
# ------------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Target:
    """The phi_J the simulated grains must reach, its 1-sigma uncertainty and where it comes from."""

    phi: float
    std: float = 0.0
    source: str = "given"
    details: dict | None = None

    def __post_init__(self) -> None:
        if not (isinstance(self.phi, (int, float)) and math.isfinite(self.phi) and 0 < self.phi < 1):
            raise ValueError(f"the target phi_J must lie in (0, 1), got {self.phi!r}")
        if not (isinstance(self.std, (int, float)) and math.isfinite(self.std) and self.std >= 0):
            raise ValueError(f"the target's std must be a finite number >= 0, got {self.std!r}")

    @classmethod
    def from_lab_trials(cls, path: str | os.PathLike, solid_density_g_cm3: float | None = None) -> Target:
        """The ASTM D7481 reduction of Section 2: mean bulk density of the trials over the solid density,
        with the mean per-trial uncertainty (Table 1's convention) as the std."""
        from jamjax.physical import lab

        t = lab.read_trials_csv(path)
        kw = {} if solid_density_g_cm3 is None else {"solid_density_g_cm3": float(solid_density_g_cm3)}
        s = lab.combine_trials(t["mass_g"], t["density_g_cm3"], t.get("density_uncertainty_g_cm3"), **kw)
        return cls(float(s.phi), float(s.phi_unc), f"lab trials {Path(path).name}", {"file": str(path), **s.to_dict()})

    def to_dict(self) -> dict:
        return jsonable(dataclasses.asdict(self))


def protocol_preset(name: str) -> Protocol:
    """The compression of the jams: ``default`` (:meth:`Protocol.default_grains`), ``fast`` (the quick
    study's: 10x the default's strain cap), ``quick`` (a few seconds a jam on small systems: checks the
    machinery, its phi_J is its own) or ``paper`` (Section 5's, very long on a CPU)."""
    if name == "default":
        return Protocol.default_grains()
    if name == "fast":
        return Protocol.default_grains(rate=1e-4, ke_per_mass=1e-16, max_steps=1_000_000)
    if name == "quick":
        return Protocol.default_grains(rate=5e-4, ke_per_mass=1e-14, band=0.05, dt_frac=0.05, max_steps=300_000)
    if name == "paper":
        return Protocol.paper(max_steps=20_000_000)
    raise ValueError(f"unknown protocol {name!r}; choose default, fast, quick or paper")


def _packing_protocol(quick: bool) -> Protocol:
    from jamjax.grains import packing_protocol

    # quick: the small fast packing the notebooks' quick mode builds (one cache entry serves both)
    return packing_protocol(rate=2e-3, ke_per_mass=1e-12, band=0.03, dt_frac=0.05) if quick else packing_protocol()


def reference_psd(psd_csv: str | os.PathLike | None = None, d50_um: float | None = None, sigma_ln: float | None = None):
    """The reference PSD of the match: a CSV (:func:`jamjax.physical.psd.read_psd_csv`), a log-normal
    (``d50_um``, ``sigma_ln`` default 0.2), or the paper's stand-in (152-777 um) when neither is given."""
    from jamjax.physical import psd

    if psd_csv is not None and d50_um is not None:
        raise ValueError("give a PSD file or a log-normal d50, not both")
    if sigma_ln is not None and d50_um is None:
        raise ValueError("a log-normal sigma needs its d50")
    if psd_csv is not None:
        return psd.read_psd_csv(psd_csv)
    if d50_um is not None:
        s = 0.2 if sigma_ln is None else float(sigma_ln)
        return psd.lognormal_psd(float(d50_um), s, name=f"log-normal D50 = {float(d50_um):g} um, sigma {s:g}")
    return psd.paper_standin_psd()


@dataclasses.dataclass(frozen=True)
class SandSettings:
    """Everything that determines the library and the jams (the manifest of a folder).

    Segmentation (Section 3.1): ``voxel_um`` (None: the file's), ``resample_isotropic``,
    ``min_separation_um``, ``threshold``, ``grains_bright``, ``presmooth_sigma_vox``, ``min_grain_voxels``.
    Library (Section 3.5): ``d_sp``, the reference PSD (``psd_name``, ``psd_size_um``,
    ``psd_percent_finer``: its values, so an edited file is noticed), ``basis``, ``target_rmse_pct``,
    ``packing_n`` (None: :func:`jamjax.grains.default_packing_size`), ``quick_packing``.
    Morphology (Section 4): ``px_per_grain``, ``orientation``.
    Jams (Section 5): ``n_grains``, ``realizations``, ``seed``, ``protocol`` (a :func:`protocol_preset`
    name), ``mu_max`` (the largest friction tried), ``dtype``.
    """

    d_sp: float
    voxel_um: float | None = None
    resample_isotropic: bool = False
    min_separation_um: float = 117.0
    threshold: str | float = "otsu"
    grains_bright: bool = True
    presmooth_sigma_vox: float = 1.0
    min_grain_voxels: int = 27
    psd_name: str = ""
    psd_size_um: tuple = ()
    psd_percent_finer: tuple = ()
    basis: str = "mass"
    target_rmse_pct: float = 3.0
    packing_n: int | None = None
    quick_packing: bool = False
    px_per_grain: float = 900.0
    orientation: str = "pca"
    n_grains: int = 50
    realizations: int = 10
    seed: int = 0
    protocol: str = "default"
    mu_max: float = 1.0
    dtype: str = "float64"

    def __post_init__(self) -> None:
        from jamjax.grains import check_dsp

        check_dsp(self.d_sp)
        protocol_preset(self.protocol)  # an unknown name fails here, before any work
        if not self.psd_size_um:
            ref = reference_psd()
            object.__setattr__(self, "psd_name", ref.name)
            object.__setattr__(self, "psd_size_um", tuple(float(x) for x in ref.size_um))
            object.__setattr__(self, "psd_percent_finer", tuple(float(x) for x in ref.percent_finer))
        for name, ok in (
            ("n_grains", isinstance(self.n_grains, int) and self.n_grains >= 2),
            ("realizations", isinstance(self.realizations, int) and self.realizations >= 1),
            ("mu_max", math.isfinite(self.mu_max) and self.mu_max > 0),
            ("px_per_grain", math.isfinite(self.px_per_grain) and self.px_per_grain > 0),
            ("packing_n", self.packing_n is None or (isinstance(self.packing_n, int) and self.packing_n >= 2)),
        ):
            if not ok:
                raise ValueError(f"{name} out of range: {getattr(self, name)!r}")

    @classmethod
    def make(cls, d_sp: float, *, quick: bool = False, psd_csv=None, ref_d50_um=None, ref_sigma_ln=None, **kw):
        """Settings with the reference PSD resolved (:func:`reference_psd`); ``quick=True`` fills what is
        not given with the quick mode's small sizes: 6 grains, 2 realizations, the ``quick`` protocol and
        a 300-subparticle fast packing. Keywords left as None take the defaults."""
        ref = reference_psd(psd_csv, ref_d50_um, ref_sigma_ln)
        kw = {k: v for k, v in kw.items() if v is not None}
        if quick:
            kw = {**_QUICK, "quick_packing": True, **kw}
        return cls(
            d_sp=float(d_sp),
            psd_name=ref.name,
            psd_size_um=tuple(float(x) for x in ref.size_um),
            psd_percent_finer=tuple(float(x) for x in ref.percent_finer),
            **kw,
        )

    @property
    def jam_protocol(self) -> Protocol:
        return protocol_preset(self.protocol)

    def reference(self):
        from jamjax.physical.psd import ExperimentalPSD

        return ExperimentalPSD(np.array(self.psd_size_um), np.array(self.psd_percent_finer), self.psd_name)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["psd_size_um"], d["psd_percent_finer"] = list(self.psd_size_um), list(self.psd_percent_finer)
        d["jam_protocol"] = dataclasses.asdict(self.jam_protocol)
        return jsonable(d)


def stack_fingerprint(stack: str | os.PathLike) -> dict:
    """sha256 and size of a stack file, or of a folder's TIFF slices (names and contents, in order)."""
    p = Path(stack)
    h = hashlib.sha256()
    files = sorted(q for q in p.iterdir() if q.suffix.lower() in (".tif", ".tiff")) if p.is_dir() else [p]
    size = 0
    for f in files:
        if p.is_dir():
            h.update(f.name.encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
                size += len(block)
    return {"name": p.name, "sha256": h.hexdigest(), "bytes": size, "files": len(files)}


# ------------------------------------------------------------------------------------------------
# Jam records
# ------------------------------------------------------------------------------------------------
def _mu_key(mu: float) -> float:
    return round(float(mu), MU_DECIMALS)


def read_jams(folder: str | os.PathLike) -> dict[float, dict]:
    """The jams recorded in ``folder/jams.jsonl`` (mu -> record); empty when there are none.

    Raises ValueError naming the line when a line is not a jam record."""
    path = Path(folder) / "jams.jsonl"
    if not path.is_file():
        return {}
    need = "a jam record needs 'mu', 'phi_J' and 'converged'"
    return {_mu_key(rec["mu"]): rec for rec in read_jsonl(path, ("mu", "phi_J", "converged"), need)}


def _write_jams(folder: Path, records: Mapping[float, dict]) -> None:
    recs = sorted(records.values(), key=lambda r: r.get("order", 0))
    write_atomic(folder / "jams.jsonl", "".join(json.dumps(jsonable(r)) + "\n" for r in recs))


def _jam_record(res, mu: float, order: int, wall_s: float) -> dict:
    """One mu's realizations as a record: per-realization phi_J and outcome, and their statistics over
    the realizations that jammed (mean, sample std, standard error of the mean)."""
    phis = [float(x) for x in res.phi_J]
    conv = [bool(c) for c in res.converged]
    good = np.array([p for p, c in zip(phis, conv) if c])
    n = int(good.size)
    std = float(good.std(ddof=1)) if n > 1 else None
    return {
        "mu": mu,
        "order": order,
        "phi_J": phis,
        "converged": conv,
        "reason": list(res.reason),
        "steps": [int(s) for s in res.steps],
        "contacts_per_particle": [float(z) for z in res.contacts_per_particle],
        "realizations_index": list(res.realizations_index),
        "n_converged": n,
        "n_total": len(phis),
        "phi": float(good.mean()) if n else None,
        "phi_std": std,
        "phi_se": std / math.sqrt(n) if std is not None else None,
        "wall_s": wall_s,
        "seed": res.seed,
        "kernel": res.kernel,
        "workers": res.engine.get("workers"),
        "compilations": res.engine.get("compilations"),
        "reallocations": int(res.reallocations),
    }


def _paired_slope(a: Mapping, b: Mapping) -> tuple[float | None, float | None, int]:
    """d phi_J / d mu between two jams from the realizations that jammed at both (the same insertions):
    the mean of the per-realization differences over the mu step, its standard error, and how many pairs."""
    pairs = [
        (pb - pa)
        for pa, ca, pb, cb in zip(a["phi_J"], a["converged"], b["phi_J"], b["converged"])
        if ca and cb
    ]  # fmt: skip
    dmu = float(b["mu"]) - float(a["mu"])
    if not pairs or dmu == 0:
        return None, None, 0
    d = np.asarray(pairs)
    se = float(d.std(ddof=1)) / math.sqrt(d.size) / abs(dmu) if d.size > 1 else None
    return float(d.mean()) / dmu, se, int(d.size)


# ------------------------------------------------------------------------------------------------
# The search on mu
# ------------------------------------------------------------------------------------------------
def search_mu(
    jam: Callable[[float], Mapping],
    target: float,
    tol: float,
    mu_start: float,
    *,
    mu_max: float = 1.0,
    max_jams: int = 8,
    target_std: float = 0.0,
    slope_hint: Callable[[float], float] | None = None,
    on_jam: Callable[[dict], None] | None = None,
) -> dict:
    """Find a mu in ``[0, mu_max]`` whose simulated phi_J is within ``tol`` of ``target``.

    ``jam(mu)`` returns a jam record (:func:`_jam_record`: ``phi``, ``phi_se``, ``phi_J``,
    ``converged``...); phi_J is taken to fall with mu (friction loosens a packing). From ``mu_start``
    the search steps by the secant of the last two points (the first step by ``slope_hint(mu)``, e.g.
    eqn (13)'s slope, when negative), each step between :data:`MIN_STEP` and :data:`MAX_STEP`, and once
    two points bracket the target by regula falsi kept inside the middle 80 % of the bracket. It stops:

    * ``converged``: a point is within ``tol``. ``mu`` is that point, ``mu_std`` =
      sqrt(target_std^2 + se^2) / |slope| with se the standard error of its mean and slope the paired
      d phi_J / d mu to the nearest other point (one more jam, :data:`SLOPE_STEP` away, when there is
      none); ``mu_linear`` is the root of the local line, for information;
    * ``unreachable``: every point is above the target and mu_max is among them, or below it and 0 is:
      both ends are then jammed and reported (``phi_range``), and ``mu`` is None;
    * ``not_converged``: ``max_jams`` search jams, or a bracket narrower than :data:`MU_RESOLUTION`,
      without a point in the band (``bracket`` says where the root lies);
    * ``not_jammed``: no realization jammed at some mu.

    The search is a deterministic function of the jam records, so replaying it over recorded jams
    reaches the same point. ``on_jam`` receives each point as it is measured.
    """
    for nme, v in (("target", target), ("tol", tol), ("mu_start", mu_start), ("mu_max", mu_max)):
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            raise ValueError(f"{nme} must be a finite number, got {v!r}")
    if not 0 < target < 1:
        raise ValueError(f"target must lie in (0, 1), got {target}")
    if tol <= 0 or mu_max <= 0:
        raise ValueError(f"tol and mu_max must be > 0, got {tol}, {mu_max}")
    if int(max_jams) != max_jams or max_jams < 1:
        raise ValueError(f"max_jams must be an integer >= 1, got {max_jams}")
    mu_max = _mu_key(mu_max)
    seen: dict[float, dict] = {}
    searched = 0

    def ev(mu: float, step: str, counts: bool = True) -> dict:
        nonlocal searched
        mu = _mu_key(min(max(float(mu), 0.0), mu_max))
        if mu in seen:
            return seen[mu]
        rec = dict(jam(mu))
        if not rec.get("n_converged"):
            raise NotJammed(f"no realization jammed at mu = {mu:g} ({rec.get('n_total')} run)")
        rec.update(iteration=len(seen), step=step, residual=float(rec["phi"]) - target)
        seen[mu] = rec
        searched += counts
        if on_jam is not None:
            on_jam(dict(rec))
        return rec

    def result(status: str, message: str, **kw) -> dict:
        out = {"status": status, "message": message, "target_phi": target, "target_std": target_std,
               "tol": tol, "mu_max": mu_max, "mu": None, "mu_std": None,
               "jams": sorted(seen.values(), key=lambda r: r["iteration"]), "warnings": []}  # fmt: skip
        out.update(kw)
        return out

    def step_from(pts: list[dict], up: bool) -> tuple[float, str]:
        """Next mu beyond the extreme point of ``pts`` (all on one side of the target)."""
        pts = sorted(pts, key=lambda r: r["mu"])
        p1 = pts[-1] if up else pts[0]
        slope, how = None, "step"
        if len(pts) >= 2:
            p0 = pts[-2] if up else pts[1]
            s = (p1["phi"] - p0["phi"]) / (p1["mu"] - p0["mu"])
            if s < 0:
                slope, how = s, "secant"
        if slope is None and slope_hint is not None:
            s = float(slope_hint(p1["mu"]))
            if math.isfinite(s) and s < 0:
                slope, how = s, "eqn (13) slope"
        dmu = abs(p1["residual"] / slope) if slope is not None else 2 * MIN_STEP
        dmu = min(max(dmu, MIN_STEP), MAX_STEP)
        nxt = p1["mu"] + dmu if up else p1["mu"] - dmu
        if up and nxt >= mu_max:
            return mu_max, f"{how}, clipped to mu_max"
        if not up and nxt <= 0:
            return 0.0, f"{how}, clipped to 0"
        return nxt, how

    try:
        ev(mu_start, "start")
        while True:
            within = [r for r in seen.values() if abs(r["residual"]) <= tol]
            if within:
                return _converged(min(within, key=lambda r: (abs(r["residual"]), r["mu"])), seen, ev, result,
                                  target, target_std, mu_max)  # fmt: skip
            above = [r for r in seen.values() if r["residual"] > 0]  # too dense: more friction
            below = [r for r in seen.values() if r["residual"] < 0]  # too loose: less friction
            if above and not below and mu_max in seen:
                return _unreachable("high", seen, ev, result, target, tol, mu_max)
            if below and not above and 0.0 in seen:
                return _unreachable("low", seen, ev, result, target, tol, mu_max)
            if searched >= max_jams:
                return result("not_converged", f"no simulated phi_J within {tol:g} of {target:g} after {searched} "
                              "search jams: rerun with a larger --max-jams (the jams so far are kept)",
                              bracket=_bracket(above, below))  # fmt: skip
            if above and below:
                a, b = _tightest(above, below)
                if abs(b["mu"] - a["mu"]) < MU_RESOLUTION:
                    return result(
                        "not_converged",
                        f"the target lies between mu = {a['mu']:g} and {b['mu']:g} but neither jams within "
                        f"{tol:g} of it: the realizations' scatter exceeds the tolerance (more grains or "
                        "realizations, or a larger tolerance)",
                        bracket=_bracket(above, below),
                    )
                frac = min(max(a["residual"] / (a["residual"] - b["residual"]), 0.1), 0.9)
                ev(a["mu"] + frac * (b["mu"] - a["mu"]), "regula falsi")
            else:
                ev(*step_from(above or below, up=bool(above)))
    except NotJammed as exc:
        return result("not_jammed", str(exc))


def _tightest(above: list[dict], below: list[dict]) -> tuple[dict, dict]:
    return min(((a, b) for a in above for b in below), key=lambda ab: (abs(ab[0]["mu"] - ab[1]["mu"]), ab[0]["mu"]))


def _bracket(above: list[dict], below: list[dict]) -> list[float] | None:
    if not (above and below):
        return None
    a, b = _tightest(above, below)
    return sorted([a["mu"], b["mu"]])


def _converged(best, seen, ev, result, target, target_std, mu_max) -> dict:
    others = [r for r in seen.values() if r is not best and abs(r["mu"] - best["mu"]) >= MIN_STEP / 2]
    warnings = []
    if not others:
        h = max(SLOPE_STEP, 0.25 * best["mu"])
        up = best["residual"] > 0 or best["mu"] - h < 0
        m = best["mu"] + h if up else best["mu"] - h
        if m > mu_max:
            m = best["mu"] - h if best["mu"] - h >= 0 else mu_max
        others = [ev(m, "slope", counts=False)]
    nb = min(others, key=lambda r: (abs(r["mu"] - best["mu"]), r["mu"]))
    a, b = sorted([best, nb], key=lambda r: r["mu"])
    slope, slope_se, n_pairs = _paired_slope(a, b)
    se = best.get("phi_se") or 0.0
    if best.get("phi_se") is None:
        warnings.append("one realization jammed at the answer: its phi_J has no standard error (mu_std omits it)")
    mu_std = mu_linear = None
    if slope is not None and slope < 0:
        mu_std = math.sqrt(target_std**2 + se**2) / abs(slope)
        mu_linear = best["mu"] - best["residual"] / slope
    else:
        warnings.append(
            f"phi_J does not fall with mu between mu = {a['mu']:g} and {b['mu']:g} (paired slope "
            f"{'undefined' if slope is None else f'{slope:+.3g}'}): mu_std is unbounded; more realizations or grains"
        )
    return result(
        "converged",
        f"simulated phi_J = {best['phi']:.4f} at mu = {best['mu']:g}, within {abs(best['residual']):.3g} of the "
        f"target {target:g}",
        mu=best["mu"],
        mu_std=mu_std,
        mu_linear=mu_linear,
        phi=best["phi"],
        phi_std=best.get("phi_std"),
        phi_se=best.get("phi_se"),
        slope={"dphi_dmu": slope, "se": slope_se, "between": [a["mu"], b["mu"]], "pairs": n_pairs},
        warnings=warnings,
    )


def _unreachable(side: str, seen, ev, result, target, tol, mu_max) -> dict:
    lo, hi = ev(mu_max, "range: mu_max", counts=False), ev(0.0, "range: mu = 0", counts=False)
    rng = {"mu_max": mu_max, "phi_at_mu_max": lo["phi"], "phi_at_mu_max_std": lo.get("phi_std"),
           "phi_at_mu0": hi["phi"], "phi_at_mu0_std": hi.get("phi_std")}  # fmt: skip
    span = f"phi_J({mu_max:g}) = {lo['phi']:.4f} .. phi_J(0) = {hi['phi']:.4f}"
    if side == "low":
        msg = (
            f"no mu >= 0 reaches phi_J = {target:.4f} (tolerance {tol:.4g}): frictionless, these grains jam at "
            f"{hi['phi']:.4f}; simulated range {span}. Grains that jam denser are needed: a finer d_sp (smoother "
            "BPM grains, Section 7: 'use small values of d_sp when simulating real materials with low mu'), or "
            "a slower compression (the protocol)"
        )
    else:
        msg = (
            f"no mu <= {mu_max:g} loosens these grains to phi_J = {target:.4f} (tolerance {tol:.4g}): simulated range "
            f"{span}. A larger mu_max (70 of eqn (13)'s 71 rows have mu <= 1), or rougher grains (a coarser d_sp)"
        )
    return result("unreachable", msg, side=side, phi_range=rng)


# ------------------------------------------------------------------------------------------------
# The workflow
# ------------------------------------------------------------------------------------------------
def _log_default(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class SandToMu:
    """One stack, one set of :class:`SandSettings`, one folder: the library, its morphology and its jams.

    :meth:`prepare` builds (or reloads) the library and its morphology; :meth:`jam` jams the library at
    one mu (recorded, and reused when recorded); :meth:`sweep` jams several; :meth:`calibrate` runs the
    search for a :class:`Target`. The jam function is built on the first jam that is not recorded and
    serves every later mu and target (one compile per worker process); :meth:`close` stops its workers.
    The realizations of each mu run on ``workers`` worker processes of this machine, or, with an
    ``executor`` (:mod:`jamjax.workflows.executors`, e.g. a ``DaskExecutor``), as one task each on its
    workers (:class:`~jamjax.workflows.executors.ExecutorPool`); the executor is the caller's to close.
    """

    def __init__(
        self,
        stack: str | os.PathLike,
        settings: SandSettings,
        out_dir: str | os.PathLike,
        *,
        workers: int | None = None,
        executor=None,
        progress: bool = False,
        log: Callable[[str], None] | None = _log_default,
    ):
        from jamjax.workflows.executors import Executor

        if executor is not None and not isinstance(executor, Executor):
            raise TypeError(f"executor must be a jamjax Executor (or None), got {type(executor).__name__}")
        self.stack = Path(stack)
        if not self.stack.exists():
            raise ValueError(f"stack {self.stack} does not exist")
        self.settings = settings
        self.folder = Path(out_dir)
        self.workers = workers
        self.executor = executor
        self.progress = progress
        self._say = log or (lambda s: None)
        self.library = None
        self.library_report: dict | None = None
        self.morphology: dict | None = None
        self.records: dict[float, dict] = {}
        self.new_jams = 0
        self._jam_fn = None
        self._check_folder()

    # -- folder ----------------------------------------------------------------------------------
    def _check_folder(self) -> None:
        from jamjax import __version__

        self.folder.mkdir(parents=True, exist_ok=True)
        for p in self.folder.glob(TEMP_GLOB):  # left by a kill during a write; never the live files
            with contextlib.suppress(OSError):
                p.unlink()
        manifest = {"format": FORMAT, "jamjax": __version__, "stack": stack_fingerprint(self.stack),
                    "settings": self.settings.to_dict()}  # fmt: skip
        path = self.folder / "manifest.json"
        if path.is_file():
            old = json.loads(path.read_text())
            diff = {}
            for k in ("format", "jamjax"):
                if old.get(k) != manifest[k]:
                    diff[k] = (old.get(k), manifest[k])
            if old.get("stack", {}).get("sha256") != manifest["stack"]["sha256"]:
                diff["stack"] = (old.get("stack", {}).get("name"), manifest["stack"]["name"] + " (other content)")
            o, n = old.get("settings", {}), manifest["settings"]
            diff.update({k: (o.get(k), n[k]) for k in n if o.get(k) != n[k]})
            if diff:
                show = {k: v for k, v in diff.items() if not k.startswith("psd_") or k == "psd_name"}
                if any(k.startswith("psd_") for k in diff):
                    show.setdefault("reference PSD", "values differ")
                raise FolderMismatch(
                    f"{self.folder} holds a calibration made with other arguments (old, new: {show}); "
                    "use another output folder, or delete this one"
                )
        else:
            write_json(path, manifest)
        self.records = read_jams(self.folder)

    # -- library and morphology ------------------------------------------------------------------
    def prepare(self) -> SandToMu:
        """The PSD-matched BPM library and its morphology: built once, then reloaded from the folder."""
        if self.library is None:
            self._library()
        if self.morphology is None:
            self._morphology()
        return self

    def _library(self) -> None:
        from jamjax.grains import GrainLibrary, default_packing_size, subparticle_packing
        from jamjax.physical import ct

        s, lib_path, rep_path = self.settings, self.folder / "bpm_library.npz", self.folder / "bpm_library.json"
        if lib_path.is_file() and rep_path.is_file():
            self.library = GrainLibrary.load(lib_path)
            self.library_report = json.loads(rep_path.read_text())
            self._say(f"library: {len(self.library)} grains at d_sp = {s.d_sp:g}, reused from {lib_path}")
            return
        t0 = time.perf_counter()
        st = ct.read_stack(self.stack, s.voxel_um, resample_isotropic=s.resample_isotropic, progress=self.progress)
        seg = ct.segment_stack(
            st,
            threshold=s.threshold,
            grains_bright=s.grains_bright,
            presmooth_sigma_vox=s.presmooth_sigma_vox,
            min_separation_um=s.min_separation_um,
            min_grain_voxels=s.min_grain_voxels,
            progress=self.progress,
        )
        if len(seg.envelopes) < 2:
            raise ValueError(
                f"{len(seg.envelopes)} grain(s) segmented ({seg.n_markers} distance peaks; dropped {seg.n_border} "
                f"cut by the border, {seg.n_small} small): a PSD needs 2 or more; check the threshold, "
                "--bright-grains/--dark-grains, --min-separation-um and --min-voxels"
            )
        self._say(f"segmented {len(seg.envelopes)} grains ({seg.n_border} cut by the border, {seg.n_small} small)")
        rep = ct.envelope_library(
            seg, s.reference(), self.folder / "library", basis=s.basis, target_rmse=s.target_rmse_pct, seed=s.seed
        )
        self._say(
            f"PSD match: {rep['n_envelopes']} envelopes -> {rep['n_selected']} grains, RMSE "
            f"{rep['rmse_initial_pct']:.2f} -> {rep['rmse_final_pct']:.2f} % (target {s.target_rmse_pct:g} %)"
        )
        quick = s.quick_packing
        n_pack = s.packing_n if s.packing_n is not None else default_packing_size(s.d_sp)
        # the carving's progress bars write to the default (stdout) console: keep stdout for results
        with contextlib.redirect_stdout(sys.stderr):
            pk_protocol = _packing_protocol(quick)
            packing = subparticle_packing(n_pack, seed=s.seed, protocol=pk_protocol, progress=self.progress)
            selected = [seg.envelopes[i] for i in rep["selected_index"]]
            lib = ct.bpm_library(selected, s.d_sp, packing=packing, seed=s.seed, progress=self.progress)
        n_sp = np.array([g.n for g in lib])
        report = {
            "stack": str(self.stack),
            "stack_shape": list(st.data.shape),
            "voxel_um": st.voxel_size_um,
            "segmentation": {k: v for k, v in seg.summary().items() if k != "equivalent_diameter_um"},
            "psd_match": {
                k: rep[k]
                for k in (
                    "n_envelopes",
                    "n_selected",
                    "rmse_initial_pct",
                    "rmse_final_pct",
                    "target_rmse_pct",
                    "converged",
                    "sampling_check",
                    "reference",
                    "basis",
                )
            },  # fmt: skip
            "files": rep["files"],
            "packing": {"n": packing.n, "phi": packing.phi, "quick": quick},
            "d_sp": s.d_sp,
            "n_grains": len(lib),
            "subparticles_per_grain": {"mean": float(n_sp.mean()), "min": int(n_sp.min()), "max": int(n_sp.max())},
            "exposed_per_grain_mean": float(np.mean([g.n_exposed for g in lib])),
            "phi_G_mean": float(np.mean([g.phi_G for g in lib])),
            "wall_s": time.perf_counter() - t0,
        }
        write_json(rep_path, report)
        lib.save(self.folder / "bpm_library.npz")  # last: its presence means the stage is complete
        self.library, self.library_report = lib, report
        self._say(f"library: {len(lib)} BPM grains at d_sp = {s.d_sp:g}, {n_sp.mean():.0f} subparticles per grain")

    def _morphology(self) -> None:
        from jamjax.morphology import measure_library

        path = self.folder / "morphology.json"
        if path.is_file():
            self.morphology = json.loads(path.read_text())
            return
        t0 = time.perf_counter()
        m = measure_library(
            self.library, px_per_grain=self.settings.px_per_grain, orientation=self.settings.orientation,
            progress=self.progress,
        ).to_dict()  # fmt: skip
        m["wall_s"] = time.perf_counter() - t0
        write_json(path, m)
        self.morphology = jsonable(m)
        mean = m["mean"]
        self._say(
            f"morphology ({m['n_grains']} grains): sphericity {mean['sphericity']:.3f}, roundness "
            f"{mean['roundness']:.3f}, roughness {mean['roughness']:.4f}"
        )

    @property
    def descriptors(self) -> tuple[float, float, float]:
        m = self.prepare().morphology["mean"]
        return float(m["sphericity"]), float(m["roundness"]), float(m["roughness"])

    # -- jams --------------------------------------------------------------------------------------
    def _jam_function(self):
        if self._jam_fn is None:
            from jamjax.grains import library_jam_function
            from jamjax.workflows.executors import ExecutorPool

            s, ex = self.settings, self.executor
            pool_factory = None if ex is None else (lambda factory: ExecutorPool(factory, ex))
            self._jam_fn = library_jam_function(
                self.prepare().library, n_grains=s.n_grains, realizations=s.realizations, seed=s.seed,
                protocol=s.jam_protocol, progress=self.progress, workers=self.workers, dtype=s.dtype,
                pool_factory=pool_factory,
            )  # fmt: skip
        return self._jam_fn

    def jam(self, mu: float) -> dict:
        """The library jammed at friction ``mu`` (``realizations`` packings of ``n_grains`` grains, the
        same insertions at every mu): the recorded jam if there is one, else a new one, recorded."""
        mu = _mu_key(mu)
        if not (math.isfinite(mu) and mu >= 0):
            raise ValueError(f"mu must be a finite number >= 0, got {mu}")
        if mu in self.records:
            return self.records[mu]
        f = self._jam_function()
        t0 = time.perf_counter()
        res = f(mu)
        rec = _jam_record(res, mu, order=len(self.records), wall_s=time.perf_counter() - t0)
        self.records[mu] = rec
        self.new_jams += 1
        _write_jams(self.folder, self.records)
        return rec

    def sweep(self, mus) -> list[dict]:
        """:meth:`jam` at each mu of ``mus`` (recorded ones reused)."""
        return [self.jam(m) for m in mus]

    def close(self) -> None:
        if self._jam_fn is not None:
            self._jam_fn.close()
            self._jam_fn = None

    def __enter__(self) -> SandToMu:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- calibration ------------------------------------------------------------------------------
    def eqn13(self, target: Target) -> dict:
        """eqn (13) solved at the target for the library's descriptors: ``refit`` and ``paper`` reports
        (:func:`jamjax.calibration.calibrate_report`) and the mu the search starts from."""
        from jamjax.calibration import calibrate_report

        S, RD, RH = self.descriptors
        reps = {c: calibrate_report(S, RD, RH, target.phi, coefficients=c, target_std=target.std)
                for c in ("refit", "paper")}  # fmt: skip
        mu_max = self.settings.mu_max
        for c in ("refit", "paper"):
            if reps[c]["reachable"] and reps[c]["mu"] is not None:
                mu0, why = float(reps[c]["mu"]), f"eqn (13) {c}"
                if mu0 > mu_max:
                    mu0, why = mu_max, f"eqn (13) {c} gives mu = {reps[c]['mu']:.4g} > mu_max: start at mu_max"
                break
        else:
            # neither eqn (13) reaches the target: start at the end of [0, mu_max] it points to
            denser = target.phi >= reps["refit"]["phi_at_mu0"]
            mu0 = 0.0 if denser else mu_max
            why = f"eqn (13) cannot reach the target: start at mu = {mu0:g}"
        return {"refit": reps["refit"], "paper": reps["paper"], "mu_start": mu0, "start": why}

    def calibrate(
        self,
        target: Target,
        *,
        tol: float | None = None,
        max_jams: int = 8,
        figure: str | os.PathLike | None = None,
    ) -> dict:
        """The friction that makes this library jam at ``target`` (:func:`search_mu` over :meth:`jam`).

        ``tol`` defaults to the target's std, or :data:`DEFAULT_TOL` when it has none. Returns the
        report (also written to ``report.json``, and drawn to ``sand_to_mu.png`` and ``figure``):
        ``status`` (``converged``, ``unreachable``, ``not_converged``, ``not_jammed``), ``mu``,
        ``mu_std``, ``message``, every jam of the search, the eqn (13) first guesses, the library and
        its morphology, the settings, and ``new_jams`` (jams made by this call, the others recorded).
        """
        from jamjax.calibration import dphi_dmu, get_coefficients

        self.prepare()
        t0 = time.perf_counter()
        tol = float(tol) if tol is not None else (target.std if target.std > 0 else DEFAULT_TOL)
        first = self.eqn13(target)
        S, RD, RH = self.descriptors
        theta = get_coefficients("refit").theta
        new_before = self.new_jams
        timer = {"start": time.perf_counter(), "walls": [], "calls": 0}
        self._say(
            f"target phi_J = {target.phi:.4f} +- {target.std:.4f} ({target.source}); tolerance {tol:.4g}; "
            f"start mu = {first['mu_start']:.4g} ({first['start']}); at most {max_jams} search jams + 2"
        )

        def jam(mu: float) -> dict:
            # the estimate: at most max_jams search jams + 2 (slope, range) in all, each as long as the jams
            # timed so far in this call, or as the recorded ones (a resumed run) when there are none yet
            known = _mu_key(mu) in self.records
            left = max_jams + 2 - timer["calls"]
            timer["calls"] += 1
            if not known:
                walls = timer["walls"] or [r["wall_s"] for r in self.records.values() if r.get("wall_s")]
                per = float(np.mean(walls)) if walls else None
                eta = f", remaining <= {_hms(per * left)} ({_hms(per)} per jam)" if per is not None else ""
                self._say(f"jam at mu = {_mu_key(mu):g}: elapsed {_hms(time.perf_counter() - timer['start'])}{eta}")
            t = time.perf_counter()
            rec = self.jam(mu)
            if not known:
                timer["walls"].append(time.perf_counter() - t)
            return rec

        def show(r: dict) -> None:
            sd = "" if r["phi_std"] is None else f" +- {r['phi_std']:.4f}"
            self._say(
                f"  jam {r['iteration']} ({r['step']}): mu = {r['mu']:g} -> phi_J = {r['phi']:.4f}{sd} "
                f"({r['n_converged']}/{r['n_total']} jammed), phi - target = {r['residual']:+.4f}"
            )

        out = search_mu(
            jam, target.phi, tol, first["mu_start"], mu_max=self.settings.mu_max, max_jams=max_jams,
            target_std=target.std, slope_hint=lambda m: float(dphi_dmu(theta, S, RD, RH, m)), on_jam=show,
        )  # fmt: skip
        rep = {
            **out,
            "target": target.to_dict(),
            "eqn13": first,
            "library": self.library_report,
            "morphology": {k: self.morphology[k] for k in ("n_grains", "mean", "std", "px_per_dsp")},
            "settings": self.settings.to_dict(),
            "simulator": getattr(self._jam_fn, "description", None),
            "new_jams": self.new_jams - new_before,
            "recorded_jams": len(self.records),
            "folder": str(self.folder),
            "wall_s": time.perf_counter() - t0,
        }
        rep["figure"] = str(plot_sand_to_mu(rep, self.folder / "sand_to_mu.png"))
        if figure is not None:
            rep["figure"] = str(plot_sand_to_mu(rep, figure))
        rep = jsonable(rep)
        write_json(self.folder / "report.json", rep)
        return rep


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def calibrate_grains(
    stack: str | os.PathLike,
    target: Target,
    settings: SandSettings,
    out_dir: str | os.PathLike,
    *,
    tol: float | None = None,
    max_jams: int = 8,
    workers: int | None = None,
    executor=None,
    progress: bool = False,
    figure: str | os.PathLike | None = None,
    log: Callable[[str], None] | None = _log_default,
) -> dict:
    """The whole path in one call: :class:`SandToMu` on ``stack`` with ``settings`` in ``out_dir``,
    prepared, calibrated to ``target`` (:meth:`SandToMu.calibrate`), its workers closed."""
    with SandToMu(stack, settings, out_dir, workers=workers, executor=executor, progress=progress, log=log) as run:
        return run.calibrate(target, tol=tol, max_jams=max_jams, figure=figure)


# ------------------------------------------------------------------------------------------------
# Text and figure
# ------------------------------------------------------------------------------------------------
def format_sand_report(rep: Mapping[str, Any]) -> str:
    """Human-readable lines for a :meth:`SandToMu.calibrate` report."""
    lib, m, t = rep["library"], rep["morphology"]["mean"], rep["target"]
    pm = lib["psd_match"]
    lines = [
        f"stack {Path(lib['stack']).name}: {pm['n_envelopes']} grains segmented, {pm['n_selected']} PSD-matched "
        f"(RMSE {pm['rmse_final_pct']:.2f} %); {lib['n_grains']} BPM grains at d_sp = {lib['d_sp']:g} "
        f"({lib['subparticles_per_grain']['mean']:.0f} subparticles each)",
        f"morphology: sphericity {m['sphericity']:.3f}, roundness {m['roundness']:.3f}, roughness {m['roughness']:.4f}",
        f"target phi_J = {t['phi']:.4f} +- {t['std']:.4f} ({t['source']}); tolerance {rep['tol']:.4g}",
    ]
    for c in ("refit", "paper"):
        e = rep["eqn13"][c]
        if e["reachable"] and e["mu"] is not None:
            sd = "" if e["mu_std"] is None else f" +- {e['mu_std']:.3g}"
            lines.append(f"eqn (13) {c}: mu = {e['mu']:.4g}{sd}")
        else:
            lo, hi = ("-inf" if e["phi_range"][0] is None else f"{e['phi_range'][0]:.4f}",
                      "inf" if e["phi_range"][1] is None else f"{e['phi_range'][1]:.4f}")  # fmt: skip
            lines.append(f"eqn (13) {c}: no mu >= 0 gives the target (phi_J over mu >= 0: [{lo}, {hi}])")
    for r in rep["jams"]:
        sd = "" if r["phi_std"] is None else f" +- {r['phi_std']:.4f}"
        lines.append(
            f"  jam {r['iteration']} ({r['step']}): mu = {r['mu']:g} -> phi_J = {r['phi']:.4f}{sd} "
            f"({r['n_converged']}/{r['n_total']} jammed)"
        )
    st = rep["status"]
    if st == "converged":
        sd = "unbounded" if rep["mu_std"] is None else f"{rep['mu_std']:.3g}"
        slope = rep["slope"]["dphi_dmu"]
        slope = "undefined" if slope is None else f"{slope:.3g}"
        lines.append(f"mu = {rep['mu']:g} +- {sd} (simulated phi_J {rep['phi']:.4f}, d phi_J / d mu = {slope})")
    else:
        lines.append(f"{st.replace('_', ' ')}: {rep['message']}")
    lines += [f"warning: {w}" for w in rep.get("warnings", [])]
    lines.append(f"{rep['new_jams']} new jams, {rep['recorded_jams']} recorded in {rep['folder']}")
    return "\n".join(lines)


def plot_sand_to_mu(report: Mapping[str, Any], path: str | os.PathLike, *, dpi: int = 120) -> Path:
    """Simulated phi_J vs mu (mean +- std over the realizations, numbered in search order), the target
    and its band, eqn (13)'s curves (refit and paper) for the library's morphology, and the answer (mu
    +- mu_std) or, when unreachable, the simulated range. A PNG written atomically; returns its path."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from jamjax._io import atomic_open
    from jamjax.calibration import get_coefficients, phi_eqn13

    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"the figure is a PNG: the file name must end in .png, got {str(path)!r}")
    m = report["morphology"]["mean"]
    S, RD, RH = (float(m[k]) for k in ("sphericity", "roundness", "roughness"))
    t = report["target"]
    jams = report["jams"]
    hi = max([float(report["mu_max"])] + [float(r["mu"]) for r in jams]) * 1.05
    mus = np.linspace(0.0, hi, 300)

    fig = Figure(figsize=(6.6, 4.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for c, ls in (("refit", "-"), ("paper", "--")):
        phi = np.asarray(phi_eqn13(get_coefficients(c).theta, S, RD, RH, mus), dtype=float)
        ax.plot(mus, phi, ls, color="C0", lw=1.4, alpha=0.8, label=f"eqn (13), {c} coefficients")
    ax.axhline(t["phi"], color="C3", lw=1.2, label=f"target $\\phi_J$ = {t['phi']:.4f}")
    if t["std"] > 0:
        ax.axhspan(t["phi"] - t["std"], t["phi"] + t["std"], color="C3", alpha=0.15, lw=0, label="target $\\pm$ std")
    if abs(float(report["tol"]) - t["std"]) > 1e-12:
        for s in (-1, 1):
            tol_label = f"tolerance $\\pm$ {float(report['tol']):.3g}" if s > 0 else None
            ax.axhline(t["phi"] + s * float(report["tol"]), color="C3", lw=0.8, ls=":", label=tol_label)
    if jams:
        xs, ys = [r["mu"] for r in jams], [r["phi"] for r in jams]
        es = [r["phi_std"] or 0.0 for r in jams]
        R = max(r["n_total"] for r in jams)
        ax.errorbar(xs, ys, yerr=es, fmt="s", color="k", ms=5, capsize=3,
                    label=f"simulated $\\phi_J \\pm$ sd ({R} realizations)")  # fmt: skip
        for r in jams:
            ax.annotate(str(r["iteration"]), (r["mu"], r["phi"]), textcoords="offset points", xytext=(5, 4), fontsize=7)
    if report["status"] == "converged":
        mu, sd = float(report["mu"]), report.get("mu_std")
        if sd is not None:
            ax.axvspan(max(mu - sd, 0.0), mu + sd, color="C2", alpha=0.2, lw=0, label=f"$\\mu \\pm$ {sd:.3g}")
        ax.plot([mu], [report["phi"]], "*", color="gold", mec="k", ms=14, label=f"$\\mu$ = {mu:.4g}")
    elif report["status"] == "unreachable":
        rng = report["phi_range"]
        ax.axhspan(rng["phi_at_mu_max"], rng["phi_at_mu0"], color="0.5", alpha=0.12, lw=0,
                   label=f"simulated range, $\\mu \\in$ [0, {rng['mu_max']:g}]")  # fmt: skip
        ax.text(0.5, 0.5, "unreachable", transform=ax.transAxes, ha="center", va="center", color="C3",
                fontsize=12, bbox=dict(boxstyle="round", fc="white", ec="C3", alpha=0.9))  # fmt: skip
    ax.set_xlim(-0.02 * hi, hi)
    ax.set_xlabel("friction coefficient $\\mu$")
    ax.set_ylabel("$\\phi_J$")
    lib = report["library"]
    ax.set_title(
        f"{lib['n_grains']} irregular BPM grains, d_sp = {lib['d_sp']:g}: $\\chi_S$ {S:.3f}, $\\chi_{{RD}}$ {RD:.3f}, "
        f"$\\chi_{{RH}}$ {RH:.4f} ({report['status'].replace('_', ' ')})",
        fontsize=9,
    )
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi)
    return path
