"""Resumable studies: the paper's matrix of grain types x d_sp x mu x realizations (Table 2).

A study is a list of :class:`Case` (one grain type, subparticle diameter ``d_sp`` and friction ``mu``,
jammed in ``realizations`` vmapped packings of ``n_grains`` grains) run under one :class:`StudySettings`.
:func:`run_study` works through the cases in a study folder::

    <out>/study.json     preset, settings and case list (a restart must match it)
    <out>/cases.jsonl    one JSON record per finished case: phi_J per realization, morphology, cost
    <out>/results.csv    the dataset rows (jamjax.calibration.dataset columns): load_dataset(extra=<out>/results.csv)
    <out>/libraries/     the grain library of each (grain type, d_sp) and its morphology (cached)
    <out>/figures/       Fig. 12, 13, 14 and 16 analogues (:func:`plot_study`)

**Resumability.** After each case, ``cases.jsonl`` and then ``results.csv`` are rewritten whole via a
temp file in the same folder and ``os.replace`` (atomic on POSIX), so a kill at any moment (even
``kill -9``) leaves both files valid and loses at most the cases in flight (a case's realizations
are one vmapped batch). ``cases.jsonl`` is authoritative: a restart skips every case recorded there and
regenerates ``results.csv`` from it (the two differ only when the kill fell between the two writes).
Libraries and morphology files are written the same way and reused.

**Where the cases run.** Each case is one task for an executor (:mod:`jamjax.workflows.executors`):
in this process one after the other (the default), or on a Dask cluster, where a case runs its
realizations in the worker that got it. Either way only this process writes the files above, merging
each record as its case finishes.

A case whose realizations all fail to jam is recorded with ``status = "not_jammed"`` (and no dataset
row); a restart skips it unless ``retry_failed=True``. Realizations that did not jam are left out of
``phi_j`` / ``phi_j_std`` (``n_realizations`` counts the ones that jammed).

Presets (:data:`PRESETS`): ``paper`` is Table 2 in full with the paper's protocol (50 grains, 5
realizations for regular grains and 10 for irregular ones, rate 1e-6, KE stop 1e-18 J/kg: long on a
CPU); ``quick`` is regular rough grains at d_sp = 0.2, mu in {0, 0.2}, 12 grains, 2 realizations, rate
1e-4 and KE/mass 1e-16 (quick enough to try on a laptop; docs/reports/studies.md has its timing).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from jamjax._io import TEMP_GLOB, jsonable, read_jsonl, write_atomic
from jamjax.engine.config import Protocol
from jamjax.engine.units import PAPER
from jamjax.grains.carve import WALL_FRACTION
from jamjax.workflows.provenance import machine_info

if TYPE_CHECKING:
    from jamjax.workflows.executors import Executor

__all__ = [
    "GRAIN_TYPES",
    "PRESETS",
    "Case",
    "StudySettings",
    "CaseOutcome",
    "StudySpec",
    "preset",
    "table2_cases",
    "run_study",
    "read_records",
    "results_frame",
    "paper_rows",
    "default_case_fn",
    "DefaultCaseFn",
    "run_case",
    "plot_study",
    "build_case_library",
    "rebuild_case_library",
    "case_morphology",
    "run_and_plot",
    "TABLE2",
]

#: Grain types of Table 2 (dataset ``grain_type`` labels).
GRAIN_TYPES: tuple[str, ...] = ("irregular", "regular_rough", "regular_smooth")
#: ``source`` label of the dataset rows a study writes.
SOURCE = "jamjax"
#: Table 2: d_sp of each grain type and whether it was run at mu in {0, 0.2, 0.4} (True) or {0} only.
TABLE2: dict[str, dict[float, bool]] = {
    "irregular": {0.083: True, 0.100: True},
    "regular_rough": {0.083: True, 0.100: True, 0.125: True, 0.143: True, 0.167: True, 0.200: True},
    "regular_smooth": {0.083: True, 0.100: True, 0.125: False, 0.143: False, 0.167: False, 0.200: True},
}
TABLE2_MUS: tuple[float, ...] = (0.0, 0.2, 0.4)
#: Realizations per case in the paper (Fig. 13/14 captions): 5 for regular grains, 10 for irregular ones.
PAPER_REALIZATIONS: dict[str, int] = {"irregular": 10, "regular_rough": 5, "regular_smooth": 5}
PRESETS: tuple[str, ...] = ("paper", "quick")


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


@dataclasses.dataclass(frozen=True)
class Case:
    """One cell of the study matrix."""

    grain_type: str
    d_sp: float
    mu: float
    realizations: int

    def __post_init__(self) -> None:
        _check(self.grain_type in GRAIN_TYPES, f"grain_type must be one of {GRAIN_TYPES}, got {self.grain_type!r}")
        _check(isinstance(self.d_sp, (int, float)) and 0 < self.d_sp < 1, f"d_sp must lie in (0, 1), got {self.d_sp!r}")
        _check(
            isinstance(self.mu, (int, float)) and math.isfinite(self.mu) and self.mu >= 0,
            f"mu must be a finite number >= 0, got {self.mu!r}",
        )
        _check(
            isinstance(self.realizations, (int, np.integer)) and self.realizations >= 1,
            f"realizations must be an integer >= 1, got {self.realizations!r}",
        )
        object.__setattr__(self, "d_sp", float(self.d_sp))
        object.__setattr__(self, "mu", float(self.mu))
        object.__setattr__(self, "realizations", int(self.realizations))

    @property
    def key(self) -> str:
        """Identity of the case in the study files (d_sp and mu to 1e-3, as in Table 2)."""
        return f"{self.grain_type}/d_sp={self.d_sp:.3f}/mu={self.mu:.3f}"

    @property
    def library_key(self) -> str:
        return f"{self.grain_type}_d{self.d_sp:.3f}"


def _paper_protocol() -> Protocol:
    return Protocol.paper(max_steps=20_000_000)


@dataclasses.dataclass(frozen=True)
class StudySettings:
    """How each case is jammed (the engine :class:`~jamjax.engine.Protocol`, grains per realization,
    seed, dtype) and measured (morphology resolution)."""

    n_grains: int = 50  #: grains per realization (paper: 50)
    jam: Protocol = dataclasses.field(default_factory=_paper_protocol)  #: the compression protocol
    seed: int = 0  #: insertion seed; also the grain-building seed
    dtype: str = "float64"
    px_per_grain: float = 900.0  #: morphology resolution (paper: ~900 px per grain diameter)
    nu: float = PAPER.nu  #: Poisson's ratio of the contact law: sets k_t / k_n (the paper does not state it)
    #: subparticles of the packing a regular grain is carved from (None: ``default_packing_size(d_sp)``)
    packing_n: int | None = None
    packing_p: float | None = None  #: p/E that packing is jammed to (None: the packing protocol's, the paper's)
    #: swing of the smoothing wall for ``regular_smooth`` grains (the other types have no wall), a fraction of
    #: the grain diameter, so that one value serves every d_sp (:data:`jamjax.grains.WALL_FRACTION`)
    wall_fraction: float = WALL_FRACTION
    #: the same swing in subparticle diameters; when set it replaces ``wall_fraction``
    wall_amplitude: float | None = None

    def __post_init__(self) -> None:
        _check(
            isinstance(self.n_grains, (int, np.integer)) and self.n_grains >= 2,
            f"n_grains must be an integer >= 2, got {self.n_grains!r}",
        )
        _check(isinstance(self.jam, Protocol), f"jam must be a jamjax Protocol, got {type(self.jam).__name__}")
        _check(self.dtype in ("float64", "float32"), f"dtype must be float64 or float32, got {self.dtype!r}")
        _check(self.px_per_grain > 0, f"px_per_grain must be > 0, got {self.px_per_grain!r}")
        _check(isinstance(self.nu, (int, float)) and -1.0 < self.nu < 0.5, f"nu must lie in (-1, 0.5), got {self.nu!r}")
        _check(
            self.packing_n is None or (isinstance(self.packing_n, (int, np.integer)) and self.packing_n >= 2),
            f"packing_n must be an integer >= 2, got {self.packing_n!r}",
        )
        _check(
            self.packing_p is None or (isinstance(self.packing_p, (int, float)) and 0 < self.packing_p < 1),
            f"packing_p (p/E) must lie in (0, 1), got {self.packing_p!r}",
        )
        _check(
            self.wall_amplitude is None
            or (
                isinstance(self.wall_amplitude, (int, float))
                and math.isfinite(self.wall_amplitude)
                and self.wall_amplitude >= 0
            ),
            f"wall_amplitude must be a finite number >= 0, got {self.wall_amplitude!r}",
        )
        _check(
            isinstance(self.wall_fraction, (int, float))
            and math.isfinite(self.wall_fraction)
            and 0 <= self.wall_fraction < 0.5,
            f"wall_fraction (of the grain diameter) must lie in [0, 0.5), got {self.wall_fraction!r}",
        )
        self.jam.check_dtype(self.dtype)

    def with_overrides(self, **kw: Any) -> StudySettings:
        """A copy with the given fields replaced; a :class:`Protocol` field (``rate``, ``ke_per_mass``,
        ``phi_init``, ``max_steps``, ...) replaces that field of ``jam``. ``None`` values are ignored."""
        kw = {k: v for k, v in kw.items() if v is not None}
        mine = {f.name for f in dataclasses.fields(self)}
        jam_kw = {k: kw.pop(k) for k in list(kw) if k not in mine}
        unknown = set(jam_kw) - {f.name for f in dataclasses.fields(Protocol)}
        _check(not unknown, f"unknown study settings {sorted(unknown)}")
        return dataclasses.replace(self, jam=self.jam.replace(**jam_kw), **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> StudySettings:
        """The settings :meth:`to_dict` wrote (a manifest's: read it with :func:`recorded_settings`)."""
        unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
        _check(not unknown, f"unknown study settings {sorted(unknown)}")
        kw = dict(d)
        if isinstance(kw.get("jam"), Mapping):
            kw["jam"] = Protocol(**kw["jam"])
        return cls(**kw)


@dataclasses.dataclass
class StudySpec:
    """A named list of cases and the settings they share."""

    name: str
    cases: list[Case]
    settings: StudySettings

    def __post_init__(self) -> None:
        _check(len(self.cases) > 0, "a study needs at least one case")
        keys = [c.key for c in self.cases]
        dup = sorted({k for k in keys if keys.count(k) > 1})
        _check(not dup, f"duplicate cases {dup}")

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "settings": self.settings.to_dict(),
            "cases": [dataclasses.asdict(c) for c in self.cases],
        }


def table2_cases(
    grain_types: Sequence[str] = GRAIN_TYPES, realizations: Mapping[str, int] | int | None = None
) -> list[Case]:
    """Every cell of Table 2 for ``grain_types`` (27 cases for all three)."""
    out = []
    for gt in grain_types:
        _check(gt in TABLE2, f"unknown grain type {gt!r}; choose from {GRAIN_TYPES}")
        R = (
            PAPER_REALIZATIONS[gt]
            if realizations is None
            else realizations
            if isinstance(realizations, int)
            else realizations[gt]
        )
        for d, full in sorted(TABLE2[gt].items()):
            for mu in TABLE2_MUS if full else (0.0,):
                out.append(Case(gt, d, mu, R))
    return out


def preset(
    name: str,
    *,
    grain_types: Sequence[str] | None = None,
    d_sps: Sequence[float] | None = None,
    mus: Sequence[float] | None = None,
    realizations: int | None = None,
    **overrides: Any,
) -> StudySpec:
    """A named study. ``paper``: Table 2 in full, paper protocol. ``quick``: regular rough, d_sp 0.2,
    mu {0, 0.2}, 12 grains, R = 2, rate 1e-4, KE/mass 1e-16, phi_init 0.1.

    ``grain_types``, ``d_sps`` and ``mus`` filter the preset's cases (for ``quick`` they replace its
    values: the full cross product is run); ``realizations`` overrides R; the rest override
    :class:`StudySettings` fields or, for the compression, :class:`~jamjax.engine.Protocol` fields.
    """
    if name == "paper":
        settings = StudySettings()
        cases = table2_cases(tuple(grain_types) if grain_types else GRAIN_TYPES)
        if d_sps:
            cases = [c for c in cases if any(abs(c.d_sp - d) < 5e-4 for d in d_sps)]
        if mus:
            cases = [c for c in cases if any(abs(c.mu - m) < 5e-4 for m in mus)]
        if realizations is not None:
            cases = [dataclasses.replace(c, realizations=int(realizations)) for c in cases]
    elif name == "quick":
        settings = StudySettings(
            n_grains=12, jam=Protocol.default_grains(rate=1e-4, ke_per_mass=1e-16, max_steps=1_000_000)
        )
        R = 2 if realizations is None else int(realizations)
        cases = [
            Case(gt, d, m, R)
            for gt in (grain_types or ("regular_rough",))
            for d in (d_sps or (0.2,))
            for m in (mus or (0.0, 0.2))
        ]
    else:
        raise ValueError(f"unknown preset {name!r}; choose from {PRESETS}")
    _check(len(cases) > 0, f"the filters leave no case of preset {name!r}")
    return StudySpec(name, cases, settings.with_overrides(**overrides))


# ----------------------------------------------------------------------------------------------
# atomic files
# ----------------------------------------------------------------------------------------------
def _clean_stale_temps(folder: Path) -> None:
    for p in folder.glob(TEMP_GLOB):  # left by a kill -9 during a write; never the live files
        try:
            p.unlink()
        except OSError:
            pass


def read_records(path: str | os.PathLike) -> dict[str, dict]:
    """The case records of a ``cases.jsonl`` (key -> record); empty if the file does not exist.

    Raises ValueError naming the line when a line is not a JSON object with ``key`` and ``status``.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "cases.jsonl"
    if not path.exists():
        return {}
    return {rec["key"]: rec for rec in read_jsonl(path, ("key", "status"), "a case record needs 'key' and 'status'")}


def _dataset_row(rec: Mapping) -> dict | None:
    if rec.get("status") != "ok":
        return None
    m = rec["morphology"]
    return {
        "source": SOURCE,
        "grain_type": rec["grain_type"],
        "d_sp": rec["d_sp"],
        "sphericity": m["sphericity"],
        "roundness": m["roundness"],
        "roughness": m["roughness"],
        "mu": rec["mu"],
        "phi_j": rec["phi_j"],
        "phi_j_std": rec["phi_j_std"],
        "n_realizations": rec["n_jammed"],
    }


def results_frame(records: Mapping[str, Mapping] | Iterable[Mapping]):
    """Dataset rows (validated by :func:`jamjax.calibration.dataset.validate_rows`) of the finished cases."""
    import pandas as pd

    from jamjax.calibration.dataset import COLUMNS, validate_rows

    recs = records.values() if isinstance(records, Mapping) else records
    rows = [r for r in (_dataset_row(x) for x in recs) if r is not None]
    if not rows:
        return pd.DataFrame({c: [] for c in COLUMNS})
    return validate_rows(rows)


def _write_outputs(folder: Path, records: Mapping[str, Mapping]) -> None:
    """cases.jsonl (authoritative) then results.csv (derived), each atomically."""
    write_atomic(folder / "cases.jsonl", "".join(json.dumps(jsonable(r)) + "\n" for r in records.values()))
    df = results_frame(records)
    write_atomic(folder / "results.csv", df.to_csv(index=False, float_format="%.6g"))


# ----------------------------------------------------------------------------------------------
# cases
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class CaseOutcome:
    """What a case function returns: phi_J per realization, which jammed, and the grain morphology."""

    phi_J: list[float]
    converged: list[bool]
    morphology: dict  #: at least sphericity, roundness, roughness (library means)
    details: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        self.phi_J = [float(x) for x in np.atleast_1d(self.phi_J)]
        self.converged = [bool(x) for x in np.atleast_1d(self.converged)]
        _check(
            len(self.phi_J) == len(self.converged) and self.phi_J,
            f"phi_J ({len(self.phi_J)}) and converged ({len(self.converged)}) must have one entry per realization",
        )
        for k in ("sphericity", "roundness", "roughness"):
            _check(
                k in self.morphology and math.isfinite(float(self.morphology[k])),
                f"morphology needs a finite {k!r}, got {self.morphology.get(k)!r}",
            )


CaseFn = Callable[[Case, StudySettings, Path], CaseOutcome]


def _library_path(folder: Path, case: Case) -> Path:
    return folder / "libraries" / f"{case.library_key}.npz"


def build_case_library(
    case: Case,
    settings: StudySettings,
    folder: Path,
    envelopes: str | os.PathLike | None = None,
    progress: bool = False,
):
    """The grain library of ``case`` (cached in ``folder/libraries``): one regular grain (rough or
    smooth sphere envelope, carved from the packing ``settings.packing_n`` and ``packing_p`` say, smooth ones
    by a wall of :func:`wall_swing`), or every
    CT envelope of ``envelopes`` carved at ``d_sp`` (irregular)."""
    from jamjax.grains import GrainLibrary, build_library, default_packing_size, packing_protocol, subparticle_packing

    path = _library_path(folder, case)
    if path.is_file():
        return GrainLibrary.load(path)
    packing = None
    if settings.packing_n is not None or settings.packing_p is not None:
        if case.grain_type == "irregular":
            raise ValueError("packing_n and packing_p apply to regular grains (CT envelopes size their own packing)")
        n = settings.packing_n if settings.packing_n is not None else default_packing_size(case.d_sp)
        pr = packing_protocol(**({} if settings.packing_p is None else {"p_target": settings.packing_p}))
        packing = subparticle_packing(n, seed=settings.seed, protocol=pr, progress=progress)
    if case.grain_type == "irregular":
        if envelopes is None:
            raise ValueError(
                "irregular grains need CT envelopes: pass envelopes= (the envelopes_selected.npz "
                "written by `jamjax ct library`)"
            )
        from jamjax.physical.ct import bpm_library, load_envelopes

        lib = bpm_library(load_envelopes(envelopes), case.d_sp, seed=settings.seed, progress=progress)
    else:
        surface = "rough" if case.grain_type == "regular_rough" else "smooth"
        swing = wall_swing(case.d_sp, settings.wall_fraction, settings.wall_amplitude)
        kw = {"smooth_kw": {"amplitude": swing}} if surface == "smooth" else {}
        lib = build_library(
            1, "sphere", d_sp=case.d_sp, surface=surface, seed=settings.seed, packing=packing, progress=progress, **kw
        )
    lib.save(path)  # GrainLibrary.save writes a temp file + os.replace
    return lib


#: what a rebuilt library must reproduce of a case's record to be the grain that case jammed
_GRAIN_IDENTITY = ("sphericity", "roundness", "roughness")


def rebuild_case_library(case: Case, settings: StudySettings, folder: Path, record: Mapping, progress: bool = False):
    """Build the missing library of ``case`` again from ``settings`` and check it is the grain ``record``
    (the case's ``cases.jsonl`` record) jammed: its morphology equal to the record's, number for number,
    and (a single-grain library) as many subparticles per grain. A regular grain is carved from a packing
    the engine jams, and a packing is chaotic in the engine's arithmetic, so a packing built again by
    another engine build or on another machine carves another grain; then the rebuilt library is removed
    (it would otherwise stand in for the study's grain) and :class:`ValueError` says so."""
    folder = Path(folder)
    path = _library_path(folder, case)
    if path.is_file():
        raise ValueError(f"{path} exists: nothing to rebuild")
    lib = build_case_library(case, settings, folder, progress=progress)
    morph = case_morphology(case, settings, folder, lib)
    was = record.get("morphology") or {}
    diff = {k: (was.get(k), morph[k]) for k in _GRAIN_IDENTITY if was.get(k) != morph[k]}
    subs = (record.get("details") or {}).get("subparticles") or []
    if subs and len(lib) == 1 and subs[0] != settings.n_grains * lib[0].n:  # one grain: all of a box's grains
        diff["subparticles per grain"] = (subs[0] / settings.n_grains, lib[0].n)
    if diff:
        path.unlink()
        path.with_suffix(".morph.json").unlink(missing_ok=True)
        said = "; ".join(f"{k} {a!r} recorded, {b!r} rebuilt" for k, (a, b) in diff.items())
        raise ValueError(
            f"{case.library_key}: the library built again is not the grain the study jammed ({said}); the packing "
            "it is carved from was built again differently (another engine build or machine): use the study's "
            "own library files"
        )
    return lib


def wall_swing(d_sp: float, wall_fraction: float, wall_amplitude: float | None) -> float:
    """The smoothing wall's swing, subparticle diameters, for a smooth grain of ``d_sp`` under a study's
    ``wall_fraction`` and ``wall_amplitude`` settings (the amplitude, when set, replaces the fraction)."""
    from jamjax.grains import wall_amplitude as fraction_to_amplitude

    return float(wall_amplitude) if wall_amplitude is not None else fraction_to_amplitude(d_sp, wall_fraction)


def case_morphology(case: Case, settings: StudySettings, folder: Path, library) -> dict:
    """Library-mean morphology (:func:`jamjax.morphology.measure_library`), cached beside the library."""
    path = _library_path(folder, case).with_suffix(".morph.json")
    if path.is_file():
        return json.loads(path.read_text())
    from jamjax.morphology import measure_library

    s = measure_library(library, px_per_grain=settings.px_per_grain).summary()
    m = {
        "sphericity": s["mean"]["sphericity"],
        "roundness": s["mean"]["roundness"],
        "roughness": s["mean"]["roughness"],
        "std": s["std"],
        "n_grains": s["n_grains"],
        "px_per_dsp": s["px_per_dsp"],
        "px_per_grain": settings.px_per_grain,
    }
    write_atomic(path, json.dumps(jsonable(m), indent=1) + "\n")
    return m


#: The jam functions of the default case function in a process that received it pickled (a Dask
#: worker): shared by every copy there, so the next case of the same library reuses the compiled engine.
_SHARED_JAM_FNS: dict = {}
_JAM_LOCK = threading.Lock()


class DefaultCaseFn:
    """The real case function: library (cached) -> morphology (cached) -> jam (:mod:`jamjax.grains.jam`).

    The cases of one library (grain type and d_sp) at different mu share one compiled engine
    (:func:`jamjax.grains.library_jam_function`), and the same insertions; one library's engine is
    kept at a time. It pickles (without its engines) to run on other processes: the copies in one
    process share that process's engine.
    """

    def __init__(self, envelopes: str | os.PathLike | None = None):
        self.envelopes = envelopes
        self._jam_fns: dict = {}

    def __getstate__(self) -> dict:
        return {"envelopes": self.envelopes}

    def __setstate__(self, state: dict) -> None:
        self.envelopes = state["envelopes"]
        # each task unpickles its own copy: a per-copy cache would compile the engine for every case
        self._jam_fns = _SHARED_JAM_FNS

    def __repr__(self) -> str:
        return f"DefaultCaseFn(envelopes={self.envelopes!r})"

    def __call__(self, case: Case, settings: StudySettings, folder: Path) -> CaseOutcome:
        from jamjax.grains import library_jam_function

        folder = Path(folder)
        lib = build_case_library(case, settings, folder, self.envelopes)
        morph = case_morphology(case, settings, folder, lib)
        # the engine depends on the library file, R and the settings (a worker may serve several studies)
        key = (str(_library_path(folder, case).resolve()), case.realizations, json.dumps(jsonable(settings.to_dict())))
        with _JAM_LOCK:  # one engine per process, not safe to share between threads
            if key not in self._jam_fns:
                for old in self._jam_fns.values():
                    old.close()  # its worker processes, if it started any
                self._jam_fns.clear()  # keep one library's engine alive at a time
                self._jam_fns[key] = library_jam_function(
                    lib, n_grains=settings.n_grains, realizations=case.realizations, seed=settings.seed,
                    protocol=settings.jam, dtype=settings.dtype, nu=settings.nu,
                )  # fmt: skip
            res = self._jam_fns[key](case.mu)
        d = res.to_dict()
        details = {
            k: d.get(k)
            for k in (
                "steps",
                "reason",
                "contacts_per_particle",
                "wall_s",
                "rebuilds",
                "reallocations",
                "phi_G",
                "subparticles",
                "exposed_subparticles",
                "us_per_particle_step",
                "stable",
                "certified_fraction",
                "z",
                "z_iso",
                "n_rattlers",
            )
        }
        return CaseOutcome(res.phi_J, res.converged, morph, details)


def default_case_fn(envelopes: str | os.PathLike | None = None) -> CaseFn:
    """The real case function (:class:`DefaultCaseFn`); irregular grains need ``envelopes``."""
    return DefaultCaseFn(envelopes)


def run_case(case_fn: CaseFn, case: Case, settings: StudySettings, folder: Path) -> tuple[CaseOutcome, float]:
    """One task of a study: ``case_fn`` on ``case``, checked, and its wall time (where it ran)."""
    t0 = time.perf_counter()
    out = case_fn(case, settings, folder)
    if not isinstance(out, CaseOutcome):
        raise ValueError(f"case function returned {type(out).__name__}, not a CaseOutcome")
    return out, time.perf_counter() - t0


def _record(case: Case, out: CaseOutcome, wall: float) -> dict:
    phis = np.asarray(out.phi_J)[np.asarray(out.converged)]
    ok = phis.size > 0 and np.all((phis > 0) & (phis < 1))
    rec = {
        "key": case.key,
        **dataclasses.asdict(case),
        "status": "ok" if ok else "not_jammed",
        "phi_J": out.phi_J,
        "converged": out.converged,
        "n_jammed": int(phis.size),
        "phi_j": float(phis.mean()) if ok else None,
        "phi_j_std": (float(phis.std(ddof=1)) if phis.size > 1 else None) if ok else None,
        "morphology": out.morphology,
        "details": out.details,
        "wall_s": wall,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "machine": machine_info(),  # where the wall time was measured
    }
    return jsonable(rec)


# ----------------------------------------------------------------------------------------------
# runner
# ----------------------------------------------------------------------------------------------
#: the smoothing wall's swing, subparticle diameters, of the studies written before ``wall_fraction`` existed
LEGACY_WALL_AMPLITUDE = 0.5


def recorded_settings(manifest: Mapping) -> dict:
    """A study manifest's settings, with the settings added since it was written at their defaults (which
    is what it ran). The one exception: a manifest with smooth grains written before ``wall_fraction``
    existed, and no ``wall_amplitude``, ran the wall of that time, :data:`LEGACY_WALL_AMPLITUDE`."""
    settings = dict(manifest.get("settings", {}))
    smooth = any(c.get("grain_type") == "regular_smooth" for c in manifest.get("cases", []))
    if smooth and "wall_fraction" not in settings and settings.get("wall_amplitude") is None:
        settings["wall_amplitude"] = LEGACY_WALL_AMPLITUDE
    return {**json.loads(json.dumps(jsonable(StudySettings().to_dict()))), **settings}


def _check_manifest(folder: Path, spec: StudySpec) -> None:
    path = folder / "study.json"
    if path.is_file():
        old = json.loads(path.read_text())
        old["settings"] = recorded_settings(old)
        if old.get("settings") != spec.settings.to_dict():
            diff = {
                k: (old.get("settings", {}).get(k), v)
                for k, v in spec.settings.to_dict().items()
                if old.get("settings", {}).get(k) != v
            }
            raise ValueError(
                f"{folder} holds a study run with other settings (old, new: {diff}); use another output folder"
            )
        # cases may be added or filtered between runs; keep the union in the manifest
        known = {json.dumps(c, sort_keys=True) for c in old.get("cases", [])}
        cases = old.get("cases", []) + [
            dataclasses.asdict(c) for c in spec.cases if json.dumps(dataclasses.asdict(c), sort_keys=True) not in known
        ]
        manifest = {**spec.to_dict(), "cases": cases}
    else:
        manifest = spec.to_dict()
    write_atomic(path, json.dumps(manifest, indent=1) + "\n")


def run_study(
    spec: StudySpec,
    out_dir: str | os.PathLike,
    case_fn: CaseFn | None = None,
    *,
    progress: bool = True,
    retry_failed: bool = False,
    max_cases: int | None = None,
    log: Callable[[str], None] | None = None,
    executor: Executor | None = None,
) -> dict[str, dict]:
    """Run the cases of ``spec`` not yet recorded in ``out_dir``; return all records (key -> record).

    ``case_fn(case, settings, folder) -> CaseOutcome`` defaults to :func:`default_case_fn` (regular
    grains only; irregular ones need ``default_case_fn(envelopes=...)``). ``max_cases`` stops after
    that many newly run cases.

    ``executor`` (:mod:`jamjax.workflows.executors`) runs each case as one task: a
    :class:`~jamjax.workflows.executors.LocalExecutor` (the default) in this process, one after the
    other; a :class:`~jamjax.workflows.executors.DaskExecutor` on a cluster, where ``case_fn`` must
    pickle and ``out_dir`` be reachable from the workers if ``case_fn`` uses it (the default one caches
    libraries there). The executor is the caller's to close. Whatever runs the cases, the records are
    merged here, in this process, as each case finishes: the same ``cases.jsonl`` records and
    ``results.csv`` rows, in the order the cases finish.

    An exception from ``case_fn`` propagates after the finished cases are saved (they are saved as
    they finish) and the cases not finished are cancelled, so a restart resumes where it stopped.
    """
    from jamjax.workflows.executors import Executor, LocalExecutor

    if executor is not None and not isinstance(executor, Executor):
        raise TypeError(f"executor must be a jamjax.workflows.executors.Executor, got {type(executor).__name__}")
    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    _clean_stale_temps(folder)
    _check_manifest(folder, spec)
    case_fn = case_fn or default_case_fn()
    records = read_records(folder / "cases.jsonl")
    _write_outputs(folder, records)  # results.csv back in step with cases.jsonl after a kill
    todo = [c for c in spec.cases if c.key not in records or (retry_failed and records[c.key]["status"] != "ok")]
    if max_cases is not None:
        todo = todo[: int(max_cases)]
    say = log or (lambda s: None)
    say(f"{len(spec.cases) - len(todo)} of {len(spec.cases)} cases already done in {folder}; {len(todo)} to run")
    if not todo:
        return records
    executor = executor if executor is not None else LocalExecutor()

    from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from jamjax._progress import progress_bar

    bar = progress_bar(
        TextColumn("[bold]study {task.fields[name]}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[case]}"),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        enabled=progress,
    )
    with bar:
        task = bar.add_task("study", total=len(todo), name=spec.name, case="")
        pending: dict = {}  # future -> case, until its record is saved
        try:
            for case in todo:
                pending[executor.submit(run_case, case_fn, case, spec.settings, folder, name=case.key)] = case
            for fut in executor.as_completed(list(pending)):
                case = pending[fut]
                bar.update(task, case=case.key)  # the case running (local) or just finished (elsewhere)
                out, wall = fut.result()
                records[case.key] = _record(case, out, wall)
                _write_outputs(folder, records)
                del pending[fut]
                r = records[case.key]
                say(
                    f"{case.key}: "
                    + (
                        f"phi_J = {r['phi_j']:.4f} ({r['n_jammed']}/{case.realizations} jammed, {r['wall_s']:.0f} s)"
                        if r["status"] == "ok"
                        else "no realization jammed"
                    )
                )
                bar.advance(task)
        except BaseException:
            executor.cancel(list(pending))  # the finished cases are saved; a restart runs the rest
            raise
    return records


# ----------------------------------------------------------------------------------------------
# plots (Figs. 12, 13, 14, 16 analogues)
# ----------------------------------------------------------------------------------------------
_STYLE = {
    "regular_rough": dict(marker="o", fillstyle="full"),
    "regular_smooth": dict(marker="o", fillstyle="none"),
    "irregular": dict(marker="s", fillstyle="none"),
}
_LABEL = {"regular_rough": "regular (rough)", "regular_smooth": "regular (smooth)", "irregular": "irregular"}


def paper_rows():
    """The paper's own rows of the calibration dataset (Tables 3-5, ``source == "this_work"``)."""
    from jamjax.calibration.dataset import load_dataset

    df = load_dataset()
    return df[df["source"] == "this_work"]


def _errorbar(ax, x, y, e, gt, color, label, paper=False):
    st = dict(_STYLE[gt])
    kw = dict(color=color, alpha=0.35, linestyle=":", markersize=5) if paper else dict(color=color, capsize=3)
    e = None if e is None or np.all(np.isnan(np.asarray(e, float))) else np.nan_to_num(np.asarray(e, float))
    ax.errorbar(x, y, yerr=e, label=label, **st, **kw)


def plot_study(
    results: str | os.PathLike, out_dir: str | os.PathLike | None = None, *, paper: bool = True, dpi: int = 120
) -> dict[str, str]:
    """Figs. 12-14 and 16 analogues from a ``results.csv`` (or a study folder) as PNGs.

    ``paper=True`` overlays the paper's own values (Tables 3-5, faded dotted). Returns
    ``{figure: path or 'skipped: why'}``; a figure is skipped when the results have no case for it.
    """
    import matplotlib.pyplot as plt  # the caller's backend (headless: matplotlib falls back to Agg)
    import pandas as pd

    from jamjax.calibration.dataset import validate_rows

    results = Path(results)
    if results.is_dir():
        results = results / "results.csv"
    if not results.is_file():
        raise ValueError(f"results file {results} does not exist")
    df = pd.read_csv(results, dtype={"source": str, "grain_type": str})
    df = validate_rows(df) if len(df) else df
    out = Path(out_dir) if out_dir is not None else results.parent / "figures"
    out.mkdir(parents=True, exist_ok=True)
    ref = paper_rows() if paper else df.iloc[:0]
    written: dict[str, str] = {}

    def save(fig, name):
        p = out / name
        fig.tight_layout()
        fig.savefig(p, dpi=dpi)
        plt.close(fig)
        return str(p)

    # Fig. 12: phi_J vs d_sp at mu = 0, regular rough (solid) and smooth (open)
    m0 = df[np.isclose(df["mu"], 0.0) & df["grain_type"].isin(["regular_rough", "regular_smooth"])]
    if len(m0):
        fig, ax = plt.subplots(figsize=(5, 4))
        for gt, color in (("regular_rough", "C0"), ("regular_smooth", "C1")):
            g = m0[m0["grain_type"] == gt].sort_values("d_sp")
            if len(g):
                _errorbar(ax, g["d_sp"], g["phi_j"], g["phi_j_std"], gt, color, f"jamjax {_LABEL[gt]}")
            r = ref[np.isclose(ref["mu"], 0.0) & (ref["grain_type"] == gt)].sort_values("d_sp")
            if len(r):
                _errorbar(ax, r["d_sp"], r["phi_j"], r["phi_j_std"], gt, color, f"paper {_LABEL[gt]}", paper=True)
        ax.set(xlabel="$d_{sp}$", ylabel=r"$\phi_J$", title=r"Fig. 12 analogue: $\mu = 0$")
        ax.legend(fontsize=8)
        written["fig12"] = save(fig, "fig12_phiJ_vs_dsp.png")
    else:
        written["fig12"] = "skipped: no regular grain at mu = 0"

    # Fig. 13: phi_J vs mu, (a) rough (b) smooth, one line per d_sp
    reg = df[df["grain_type"].isin(["regular_rough", "regular_smooth"])]
    if len(reg):
        fig, axes = plt.subplots(1, 2, figsize=(9, 4), sharey=True)
        dsps = sorted(set(TABLE2["regular_rough"]) | set(np.round(reg["d_sp"], 3)))
        colors = {d: f"C{i}" for i, d in enumerate(dsps)}
        for ax, gt, tag in zip(axes, ("regular_rough", "regular_smooth"), "ab"):
            for d in dsps:
                g = reg[(reg["grain_type"] == gt) & np.isclose(reg["d_sp"], d)].sort_values("mu")
                if len(g):
                    _errorbar(ax, g["mu"], g["phi_j"], g["phi_j_std"], gt, colors[d], f"jamjax $d_{{sp}}$={d:.3f}")
                r = ref[(ref["grain_type"] == gt) & np.isclose(ref["d_sp"], d)].sort_values("mu")
                if len(r) > 1 and len(g):
                    _errorbar(ax, r["mu"], r["phi_j"], r["phi_j_std"], gt, colors[d], f"paper {d:.3f}", paper=True)
            ax.set(xlabel=r"$\mu$", title=f"({tag}) {_LABEL[gt]}")
            if not (reg["grain_type"] == gt).any():
                ax.text(0.5, 0.5, "no jamjax case", transform=ax.transAxes, ha="center", color="0.5")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        axes[0].set_ylabel(r"$\phi_J$")
        fig.suptitle("Fig. 13 analogue")
        written["fig13"] = save(fig, "fig13_phiJ_vs_mu.png")
    else:
        written["fig13"] = "skipped: no regular grain"

    # Fig. 14: phi_J vs mu, rough (solid) vs irregular (open), lab silica sand line at 0.591. The paper
    # shows d_sp = 0.083 and 0.100; every d_sp of the results is drawn here, the paper's irregular rows faded.
    f14 = df[df["grain_type"].isin(["regular_rough", "irregular"])]
    if len(f14):
        fig, ax = plt.subplots(figsize=(5, 4))
        i = 0
        for gt in ("regular_rough", "irregular"):
            for d in sorted(set(np.round(f14.loc[f14["grain_type"] == gt, "d_sp"], 3))):
                g = f14[(f14["grain_type"] == gt) & np.isclose(f14["d_sp"], d)].sort_values("mu")
                _errorbar(ax, g["mu"], g["phi_j"], g["phi_j_std"], gt, f"C{i}", f"jamjax {_LABEL[gt]} {d:.3f}")
                i += 1
        for d, g in ref[ref["grain_type"] == "irregular"].groupby("d_sp"):
            _errorbar(
                ax, g["mu"], g["phi_j"], g["phi_j_std"], "irregular", f"C{i}", f"paper irregular {d:.3f}", paper=True
            )
            i += 1
        ax.axhline(0.591, color="k", lw=1, label="silica sand (lab)")
        ax.set(xlabel=r"$\mu$", ylabel=r"$\phi_J$", title="Fig. 14 analogue")
        ax.legend(fontsize=7)
        written["fig14"] = save(fig, "fig14_rough_vs_irregular.png")
    else:
        written["fig14"] = "skipped: no regular rough or irregular grain"

    # Fig. 16: normalised phi_tilde (eqn 12) vs mu, needs mu = 0 and mu = 0.4 of a (type, d_sp)
    from jamjax.calibration.regression import PAPER_EQN12, master_curve_data

    try:  # master_curve_data reads this work's rows: label ours as such for the computation only
        mc = master_curve_data(reg.assign(source="this_work"))
    except ValueError as exc:
        written["fig16"] = f"skipped: {exc}"
    else:
        fig, ax = plt.subplots(figsize=(5, 4))
        for gt, color in (("regular_rough", "C0"), ("regular_smooth", "C1")):
            g = mc[mc["grain_type"] == gt]
            if len(g):
                ax.plot(
                    g["mu"], g["phi_tilde"], linestyle="none", color=color, label=f"jamjax {_LABEL[gt]}", **_STYLE[gt]
                )
        mu = np.linspace(0, max(0.5, float(mc["mu"].max())), 200)
        for (lab, p), ls in zip((("Yuan", PAPER_EQN12["yuan"]), ("paper fit", PAPER_EQN12["paper_fit"])), ("-", "--")):
            ax.plot(
                mu,
                1 / (1 + (mu / p["mu_star"]) ** p["alpha"]),
                "k",
                ls=ls,
                label=rf"{lab}: $\mu^*$={p['mu_star']:g}, $\alpha$={p['alpha']:g}",
            )
        ax.set(xlabel=r"$\mu$", ylabel=r"$\tilde\phi_J$ (eqn 12)", title="Fig. 16 analogue")
        ax.legend(fontsize=7)
        written["fig16"] = save(fig, "fig16_master_curve.png")
    return written


# ----------------------------------------------------------------------------------------------
# visual check: extended XYZ with grain ids (OVITO reads it)
# ----------------------------------------------------------------------------------------------
def run_and_plot(
    preset_name: str = "quick",
    out_dir: str | os.PathLike | None = None,
    *,
    grain_types: Sequence[str] | None = None,
    d_sps: Sequence[float] | None = None,
    mus: Sequence[float] | None = None,
    realizations: int | None = None,
    envelopes: str | os.PathLike | None = None,
    retry_failed: bool = False,
    max_cases: int | None = None,
    plot: bool = True,
    run: bool = True,
    progress: bool = True,
    log: Callable[[str], None] | None = print,
    executor: Executor | None = None,
    **overrides: Any,
) -> dict:
    """What ``jamjax study`` and ``scripts/run_study.py`` do: build the preset, run what is left, plot.

    ``executor`` runs the cases (:func:`run_study`; default: in this process). Returns a JSON-ready
    summary: folder, files, counts, the dataset rows and the figures.
    """
    spec = preset(preset_name, grain_types=grain_types, d_sps=d_sps, mus=mus, realizations=realizations, **overrides)
    if envelopes is None and any(c.grain_type == "irregular" for c in spec.cases) and run:
        raise ValueError(
            "the study has irregular cases, which need CT envelopes (--envelopes, the "
            "envelopes_selected.npz of `jamjax ct library`); or leave them out with --types "
            "regular_rough,regular_smooth"
        )
    folder = Path(out_dir) if out_dir is not None else Path("out") / f"study_{preset_name}"
    t0 = time.perf_counter()
    if run:
        records = run_study(
            spec,
            folder,
            default_case_fn(envelopes),
            progress=progress,
            retry_failed=retry_failed,
            max_cases=max_cases,
            log=log,
            executor=executor,
        )
    else:
        records = read_records(folder / "cases.jsonl")
    keys = {c.key for c in spec.cases}
    done = [k for k in keys if k in records]
    df = results_frame(records)
    figs = plot_study(folder / "results.csv") if plot and len(df) else {}
    return jsonable(
        {
            "preset": spec.name,
            "folder": str(folder),
            "results": str(folder / "results.csv"),
            "cases": len(spec.cases),
            "done": len(done),
            "ok": sum(records[k]["status"] == "ok" for k in done),
            "remaining": len(keys) - len(done),
            "wall_s": time.perf_counter() - t0,
            "settings": spec.settings.to_dict(),
            "rows": df.astype(object).where(df.notna(), None).to_dict("records"),
            "figures": figs,
        }
    )
