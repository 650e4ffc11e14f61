"""The figure of one calibration (``jamjax calibrate --figure``): eqn (13) phi_J(mu) and where mu lies on it.

:func:`plot_calibration` draws, for the descriptors of a :func:`~jamjax.calibration.calibrate_report`:

* the eqn (13) curve phi_J(mu) from mu = 0 to a maximum that shows the solution, its band and every
  simulated point (at least 1; past mu = 20 the x axis is symmetric-log: linear up to 1, log beyond);
* the target phi_J as a horizontal line, with its +- ``target_std`` band when that is > 0;
* the solution mu as a vertical line with its +- ``mu_std`` band, when the target is reachable;
  otherwise no mu at all: the reachable range of phi_J over mu >= 0 is shaded and the figure says
  "unreachable";
* with ``--verify``, each simulation's phi_J +- its std at its mu (numbered as the report numbers them);
* mu above :data:`~jamjax.calibration.MU_SUPPORTED_MAX` (70 of the 71 fitted rows lie below) greyed as
  extrapolation.

The figure is drawn on an Agg canvas (no pyplot, no global backend switch) and written through
:func:`jamjax._io.atomic_open`, so a kill never leaves half a PNG.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

__all__ = ["FIGURE_SUFFIXES", "check_figure_path", "plot_calibration"]

#: Largest mu the x axis reaches before it turns symmetric-log (linear up to 1, logarithmic beyond).
_LOG_X_ABOVE: float = 20.0
#: File name endings :func:`plot_calibration` writes (the figure is a PNG).
FIGURE_SUFFIXES: tuple[str, ...] = (".png",)


def check_figure_path(path: str | os.PathLike) -> Path:
    """``path`` as a Path, or ValueError when its name does not end in ``.png`` (checked before any work)."""
    p = Path(path)
    if p.suffix.lower() not in FIGURE_SUFFIXES:
        raise ValueError(f"the calibration figure is a PNG: the file name must end in .png, got {str(p)!r}")
    return p


def _theta(rep: Mapping) -> np.ndarray:
    from jamjax.calibration.regression import EQN13_TERMS

    vals = rep["coefficients"]["values"]
    return np.array([float(vals[t]) for t in EQN13_TERMS] + [float(vals["c"])])


def _mu_max(rep: Mapping, points: list[Mapping]) -> float:
    hi = 1.0
    if rep.get("reachable") and rep.get("mu") is not None:
        mu, sd = float(rep["mu"]), rep.get("mu_std")
        hi = max(hi, 1.5 * mu, mu + 1.5 * float(sd) if sd is not None and math.isfinite(float(sd)) else 0.0)
    if points:
        hi = max(hi, 1.2 * max(float(p["mu"]) for p in points))
    return hi


def plot_calibration(report: Mapping, path: str | os.PathLike, *, dpi: int = 120) -> Path:
    """Draw a calibration report as a PNG at ``path`` (see the module docstring); returns the path.

    Parameters
    ----------
    report : mapping
        A :func:`~jamjax.calibration.calibrate_report` dict (``jamjax calibrate --json``), optionally with
        the ``verify`` entry of :func:`~jamjax.calibration.verify` (its ``iterations`` are drawn).
    path : path ending in ``.png``
        Parent folders are created; the file is replaced atomically.

    Raises
    ------
    ValueError
        ``path`` does not end in ``.png``, or ``report`` lacks what the figure needs.
    """
    path = check_figure_path(path)
    missing = [k for k in ("descriptors", "coefficients", "target_phi", "reachable", "phi_range") if k not in report]
    if missing:
        raise ValueError(f"not a calibration report: it lacks {missing}")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from jamjax._io import atomic_open
    from jamjax.calibration.eqn13 import MU_GRID, MU_SUPPORTED_MAX, phi_eqn13

    theta = _theta(report)
    dsc = report["descriptors"]
    S, RD, RH = (float(dsc[k]) for k in ("sphericity", "roundness", "roughness"))
    target = float(report["target_phi"])
    t_std = float(report.get("target_std") or 0.0)
    reachable = bool(report["reachable"]) and report.get("mu") is not None
    verify = report.get("verify") or {}
    points = [p for p in verify.get("iterations", []) if p.get("mu") is not None and p.get("phi") is not None]

    hi = _mu_max(report, points)
    log_x = hi > _LOG_X_ABOVE
    mu_grid = np.linspace(0.0, hi, 400)
    if log_x:
        mu_grid = np.concatenate([np.linspace(0.0, 1.0, 200), np.logspace(0.0, math.log10(hi), 300)[1:]])
    phi = np.asarray(phi_eqn13(theta, S, RD, RH, mu_grid), dtype=float)

    fig = Figure(figsize=(6.4, 4.6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(mu_grid, phi, color="C0", lw=1.8, label=f"eqn (13), {report['coefficients'].get('name', '?')} coefficients")
    ax.axhline(target, color="C3", lw=1.2, ls="--", label=f"target $\\phi_J$ = {target:g}")
    if t_std > 0:
        ax.axhspan(target - t_std, target + t_std, color="C3", alpha=0.15, lw=0, label=f"target $\\pm$ {t_std:g}")
    if hi > MU_SUPPORTED_MAX:
        extra = f"$\\mu$ > {MU_SUPPORTED_MAX:g}: extrapolation"
        ax.axvspan(MU_SUPPORTED_MAX, hi, color="0.9", zorder=0, lw=0, label=extra)

    lo_r, hi_r = report["phi_range"]
    if reachable:
        mu = float(report["mu"])
        sd = report.get("mu_std")
        if sd is not None and math.isfinite(float(sd)) and float(sd) > 0:
            sd = float(sd)
            ax.axvspan(max(mu - sd, 0.0), mu + sd, color="C2", alpha=0.2, lw=0, label=f"$\\mu \\pm$ {sd:.3g} (1 sd)")
        ax.axvline(mu, color="C2", lw=1.4)
        note = ""
        if sd is None:
            note = " (no uncertainty)" if report.get("uncertainty") == "none" else " (sd unbounded)"
        ax.plot([mu], [float(report.get("phi_pred") or target)], "o", color="C2", label=f"$\\mu$ = {mu:.4g}{note}")
    else:
        y0, y1 = float(np.nanmin(phi)), float(np.nanmax(phi))
        band_lo = y0 if lo_r is None else float(lo_r)
        band_hi = y1 if hi_r is None else float(hi_r)
        ax.axhspan(band_lo, band_hi, color="C0", alpha=0.08, lw=0, label="reachable $\\phi_J$ over $\\mu \\geq 0$")
        rng = f"[{'-inf' if lo_r is None else f'{lo_r:.4f}'}, {'inf' if hi_r is None else f'{hi_r:.4f}'}]"
        inside = (lo_r is None or lo_r <= target) and (hi_r is None or target <= hi_r)
        why = (  # inside the range but not solved: the root lies beyond the bracketing grid
            f"the root lies beyond $\\mu$ = {MU_GRID[-1]:g}"
            if inside
            else f"no $\\mu \\geq 0$ gives $\\phi_J$ = {target:g}"
        )
        ax.text(
            0.5,
            0.5,
            f"unreachable: {why}\neqn (13) reaches {rng}",
            transform=ax.transAxes,
            ha="center",
            va="center",
            color="C3",
            fontsize=10,
            bbox=dict(boxstyle="round", fc="white", ec="C3", alpha=0.9),
        )

    if points:
        xs = [float(p["mu"]) for p in points]
        ys = [float(p["phi"]) for p in points]
        es = [float(p["phi_std"]) if p.get("phi_std") is not None else 0.0 for p in points]
        ax.errorbar(xs, ys, yerr=es, fmt="s", color="k", ms=5, capsize=3, label="simulated $\\phi_J \\pm$ sd")
        for p, x, y in zip(points, xs, ys):
            ax.annotate(str(p.get("iteration", "")), (x, y), textcoords="offset points", xytext=(5, 4), fontsize=7)
        if verify.get("mu_sim") is not None and len(points) > 1:
            ax.plot(
                [float(verify["mu_sim"])],
                [float(verify["phi_sim_at_mu_sim"])],
                "*",
                color="gold",
                mec="k",
                ms=12,
                label=f"best simulated $\\mu$ = {float(verify['mu_sim']):.4g}",
            )

    ys = [float(np.nanmin(phi)), float(np.nanmax(phi)), target - t_std, target + t_std]
    ys += [float(p["phi"]) + s * float(p.get("phi_std") or 0.0) for p in points for s in (-1, 1)]
    pad = 0.08 * max(max(ys) - min(ys), 1e-3)
    ax.set_ylim(max(min(ys) - pad, 0.0), min(max(ys) + pad, 1.0))  # phi_J lies in (0, 1); eqn (13) may not
    if log_x:
        ax.set_xscale("symlog", linthresh=1.0)  # linear over the fitted mu <= 1, logarithmic beyond
    ax.set_xlim(0.0, hi)
    ax.set_xlabel("friction coefficient $\\mu$")
    ax.set_ylabel("$\\phi_J$")
    title = f"$\\chi_S$ = {S:g}, $\\chi_{{RD}}$ = {RD:g}, $\\chi_{{RH}}$ = {RH:g}"
    ax.set_title(title + ("" if reachable else "  (unreachable)"), fontsize=10)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi)
    return path
