"""The 71-point augmented dataset of Martin & Cooper (2025), Section 7, and ways to extend it.

The shipped table (``jamjax/data/augmented_dataset.csv``) is the paper's Tables 3-5 (this work: regular
rough, regular smooth and irregular BPM grains, and the silica sand experiment) plus Table 6 (Donev
2004 ellipsoids, Farrell 2010 experiments, Silbert 2010 frictional spheres, Clemmer 2024), transcribed
row by row in the paper's order.

Columns (one row per grain type and friction coefficient):

============== ======= ==========================================================================
column         dtype   meaning
============== ======= ==========================================================================
source         str     study the row comes from (``this_work``, ``donev_2004``, ``farrell_2010``,
                       ``silbert_2010``, ``clemmer_2024``, or a label of your own for appended rows)
grain_type     str     grain family within the source (``regular_rough``, ``ellipsoid``, ...)
d_sp           float   subparticle diameter / grain diameter (dimensionless); NaN when the grain is
                       not a bonded-particle (BPM) grain
sphericity     float   chi_S in (0, 1]
roundness      float   chi_RD (Wadell) in (0, ROUNDNESS_MAX]; Clemmer's BPM spheres are 1.007
roughness      float   chi_RH >= 0 (RMS deviation from the fitted surface / (D_2D / 2))
mu             float   intergranular (subparticle) friction coefficient, >= 0
phi_j          float   jamming packing fraction in (0, 1)
phi_j_std      float   one standard deviation of phi_j over realizations; NaN when not reported
n_realizations Int64   number of realizations; <NA> when not reported
============== ======= ==========================================================================

Rows produced by jamjax's own studies can be added with :func:`append_rows` (in memory) or
:func:`append_to_csv` (to a CSV of your own, written atomically), and read back with
``load_dataset(extra=path)``.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from importlib import resources
from pathlib import Path

import numpy as np
import pandas as pd

from jamjax._io import atomic_open

__all__ = [
    "COLUMNS",
    "DESCRIPTOR_COLUMNS",
    "N_PAPER_ROWS",
    "ROUNDNESS_MAX",
    "DONEV_PAPER_FIRST_SPHERICITY",
    "load_dataset",
    "validate_rows",
    "append_rows",
    "append_to_csv",
    "write_dataset_atomic",
    "donev_rows",
]

#: Column names of the dataset, in file order.
COLUMNS: tuple[str, ...] = (
    "source",
    "grain_type",
    "d_sp",
    "sphericity",
    "roundness",
    "roughness",
    "mu",
    "phi_j",
    "phi_j_std",
    "n_realizations",
)
#: The four predictors of eqn (13): chi_S, chi_RD, chi_RH, mu.
DESCRIPTOR_COLUMNS: tuple[str, ...] = ("sphericity", "roundness", "roughness", "mu")
#: Number of rows in the paper's augmented dataset.
N_PAPER_ROWS: int = 71
#: Largest accepted roundness. Wadell roundness is <= 1 in the continuum, but the paper's Table 6 lists
#: 1.007 and 1.001 for Clemmer's BPM spheres (pixel/discretisation effects); we accept up to 1.05.
ROUNDNESS_MAX: float = 1.05
#: The paper's eqn (10) evidently used the Donev rows from the one with chi_S = 0.952 on (the last 15 of
#: 21, in table order): the printed coefficients fit those far better than all 21 (docs/reports/calibration.md).
DONEV_PAPER_FIRST_SPHERICITY: float = 0.952

_DATA_FILE = "augmented_dataset.csv"
_FLOAT_COLUMNS = ("d_sp", "sphericity", "roundness", "roughness", "mu", "phi_j", "phi_j_std")
_REQUIRED = ("source", "grain_type", "sphericity", "roundness", "roughness", "mu", "phi_j")


def _read_csv(path_or_buffer) -> pd.DataFrame:
    return pd.read_csv(path_or_buffer, dtype={"source": str, "grain_type": str})


def load_dataset(extra: str | os.PathLike | Sequence[str | os.PathLike] | None = None) -> pd.DataFrame:
    """Load the shipped 71-point augmented dataset, optionally with extra rows from CSV files.

    Parameters
    ----------
    extra : path or sequence of paths, optional
        CSV file(s) with the same columns (see module docstring; ``d_sp``, ``phi_j_std`` and
        ``n_realizations`` may be left blank or omitted). Their rows are validated and appended after
        the paper's rows, in the order given.

    Returns
    -------
    pandas.DataFrame
        Shape (71 + n_extra, 10), columns :data:`COLUMNS`, a fresh ``RangeIndex``.

    Raises
    ------
    ValueError
        If an extra file is missing, lacks a required column, or has out-of-range values.
    """
    with resources.files("jamjax.calibration").joinpath("data", _DATA_FILE).open("r") as fh:
        df = validate_rows(_read_csv(fh))
    if len(df) != N_PAPER_ROWS:  # guards against a damaged install
        raise ValueError(f"shipped dataset has {len(df)} rows, expected {N_PAPER_ROWS}; reinstall jamjax")
    if extra is None:
        return df
    paths = [extra] if isinstance(extra, (str, os.PathLike)) else list(extra)
    for p in paths:
        p = Path(p)
        if not p.is_file():
            raise ValueError(f"extra dataset file {str(p)!r} does not exist")
        try:
            rows = _read_csv(p)
        except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
            raise ValueError(f"extra dataset file {str(p)!r} is not a readable CSV: {exc}") from exc
        df = append_rows(rows, base=df)
    return df


def validate_rows(rows: pd.DataFrame | Mapping | Iterable[Mapping]) -> pd.DataFrame:
    """Check rows against the dataset schema and return them as a normalised DataFrame.

    Parameters
    ----------
    rows : DataFrame, dict (one row), or iterable of dicts
        Must provide ``source``, ``grain_type``, ``sphericity``, ``roundness``, ``roughness``, ``mu`` and
        ``phi_j``; ``d_sp``, ``phi_j_std`` and ``n_realizations`` are optional (missing -> NaN / <NA>).
        Unknown columns are an error (they would be silently dropped otherwise).

    Returns
    -------
    pandas.DataFrame
        Columns :data:`COLUMNS` in order, floats as float64, ``n_realizations`` as Int64.

    Raises
    ------
    ValueError
        Naming the offending column and row(s): missing/unknown columns, empty labels, non-numeric or
        non-finite values, sphericity outside (0, 1], roundness outside (0, ROUNDNESS_MAX],
        roughness < 0, mu < 0, phi_j outside (0, 1), d_sp <= 0, phi_j_std < 0, n_realizations < 1.
    """
    if isinstance(rows, pd.DataFrame):
        df = rows.copy()
    elif isinstance(rows, Mapping):
        df = pd.DataFrame([dict(rows)])
    else:
        df = pd.DataFrame([dict(r) for r in rows])
    if len(df) == 0:
        raise ValueError("no rows given")
    unknown = [c for c in df.columns if c not in COLUMNS]
    if unknown:
        raise ValueError(f"unknown column(s) {unknown}; allowed columns are {list(COLUMNS)}")
    missing = [c for c in _REQUIRED if c not in df.columns]
    if missing:
        raise ValueError(f"missing required column(s) {missing}; required are {list(_REQUIRED)}")
    for c in COLUMNS:
        if c not in df.columns:
            df[c] = np.nan
    df = df[list(COLUMNS)].reset_index(drop=True)

    def bad(mask, col, what):
        idx = list(np.flatnonzero(np.asarray(mask)))
        if idx:
            raise ValueError(f"column {col!r}: {what} in row(s) {idx[:10]} (values {df[col].iloc[idx[:5]].tolist()})")

    for c in ("source", "grain_type"):
        s = df[c]
        bad(s.isna() | (s.astype(str).str.strip() == ""), c, "empty label")
        df[c] = s.astype(str).str.strip()
    for c in _FLOAT_COLUMNS:
        num = pd.to_numeric(df[c], errors="coerce")
        bad(num.isna() & df[c].notna() & (df[c].astype(str).str.strip() != ""), c, "not a number")
        df[c] = num.astype("float64")
    for c in _REQUIRED[2:]:
        v = df[c].to_numpy()
        bad(~np.isfinite(v), c, "missing or non-finite value")
    for c in ("d_sp", "phi_j_std"):
        v = df[c].to_numpy()
        bad(np.isinf(v), c, "infinite value (leave blank when unknown)")
    s, rd, rh, mu, phi = (df[c].to_numpy() for c in ("sphericity", "roundness", "roughness", "mu", "phi_j"))
    bad((s <= 0) | (s > 1), "sphericity", "must lie in (0, 1]")
    bad((rd <= 0) | (rd > ROUNDNESS_MAX), "roundness", f"must lie in (0, {ROUNDNESS_MAX}]")
    bad(rh < 0, "roughness", "must be >= 0")
    bad(mu < 0, "mu", "must be >= 0")
    bad((phi <= 0) | (phi >= 1), "phi_j", "must lie in (0, 1)")
    bad(df["d_sp"].to_numpy() <= 0, "d_sp", "must be > 0 (blank for non-BPM grains)")
    bad(df["phi_j_std"].to_numpy() < 0, "phi_j_std", "must be >= 0")
    n = pd.to_numeric(df["n_realizations"], errors="coerce")
    bad(n.isna() & df["n_realizations"].notna(), "n_realizations", "not a number")
    nv = n.to_numpy(dtype="float64", na_value=np.nan)
    bad(np.isfinite(nv) & ((nv < 1) | (nv != np.round(nv))), "n_realizations", "must be a positive integer")
    df["n_realizations"] = n.astype("Int64")
    return df


def append_rows(
    rows: pd.DataFrame | Mapping | Iterable[Mapping],
    base: pd.DataFrame | None = None,
    out_path: str | os.PathLike | None = None,
) -> pd.DataFrame:
    """Append validated rows (e.g. from a jamjax study) to a dataset frame.

    Parameters
    ----------
    rows : DataFrame, dict, or iterable of dicts
        New rows with the dataset's columns (see :func:`validate_rows`).
    base : DataFrame, optional
        Frame to extend; default the shipped dataset (:func:`load_dataset`).
    out_path : path, optional
        If given, the augmented frame is also written there as CSV, atomically
        (:func:`write_dataset_atomic`).

    Returns
    -------
    pandas.DataFrame
        ``base`` followed by ``rows``; shape (len(base) + len(rows), 10). ``base`` is not modified.
    """
    new = validate_rows(rows)
    base = load_dataset() if base is None else validate_rows(base)
    out = pd.concat([base, new], ignore_index=True)
    if out_path is not None:
        write_dataset_atomic(out, out_path)
    return out


def append_to_csv(rows: pd.DataFrame | Mapping | Iterable[Mapping], path: str | os.PathLike) -> pd.DataFrame:
    """Append validated rows to a CSV of extra rows (created if absent), atomically.

    The file holds only your rows, not the paper's; use it with ``load_dataset(extra=path)``.

    Parameters
    ----------
    rows : DataFrame, dict, or iterable of dicts
        New rows (see :func:`validate_rows`).
    path : path
        CSV file; read and validated if it exists, then rewritten via temp file + ``os.replace`` so a
        crash never leaves a half-written file.

    Returns
    -------
    pandas.DataFrame
        The full contents of ``path`` after appending.
    """
    path = Path(path)
    new = validate_rows(rows)
    if path.exists():
        old = validate_rows(_read_csv(path))
        out = pd.concat([old, new], ignore_index=True)
    else:
        out = new
    write_dataset_atomic(out, path)
    return out


def write_dataset_atomic(df: pd.DataFrame, path: str | os.PathLike) -> None:
    """Validate ``df`` and write it as CSV to ``path`` via a temp file in the same folder + ``os.replace``.

    Parameters
    ----------
    df : DataFrame
        Rows with the dataset's columns.
    path : path
        Destination; its parent folder must exist.
    """
    df = validate_rows(df)
    path = Path(path)
    if not path.parent.is_dir():
        raise ValueError(f"folder {str(path.parent)!r} does not exist; create it first")
    with atomic_open(path, "w", newline="") as fh:
        df.to_csv(fh, index=False, float_format="%.6g")


def donev_rows(df: pd.DataFrame | None = None, subset: str = "all") -> pd.DataFrame:
    """The Donev 2004 ellipsoid rows (smooth, frictionless) used by eqns (10) and (11).

    Parameters
    ----------
    df : DataFrame, optional
        Dataset (default: shipped one). Rows are taken in table order.
    subset : {"all", "paper"}
        ``"all"``: the 21 Donev rows. ``"paper"``: the rows from the first one with
        chi_S = :data:`DONEV_PAPER_FIRST_SPHERICITY` on (the last 15), the subset the paper's eqn (10)
        evidently used (see ``/work/shared/data/README.md`` and docs/calibration.md).

    Returns
    -------
    pandas.DataFrame
        The selected rows with their original index.
    """
    df = load_dataset() if df is None else df
    dv = df[df["source"] == "donev_2004"]
    if len(dv) == 0:
        raise ValueError("the frame has no rows with source == 'donev_2004'")
    if subset == "all":
        return dv
    if subset == "paper":
        hits = np.flatnonzero(np.isclose(dv["sphericity"].to_numpy(), DONEV_PAPER_FIRST_SPHERICITY))
        if len(hits) == 0:
            raise ValueError(f"no Donev row with sphericity {DONEV_PAPER_FIRST_SPHERICITY}")
        return dv.iloc[hits[0] :]
    raise ValueError(f"subset must be 'all' or 'paper', got {subset!r}")
