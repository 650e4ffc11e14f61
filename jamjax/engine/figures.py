"""Figures of a jam: how phi, the pressure per axis and the kinetic energy evolved (Section 5)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .result import JamResult

__all__ = ["plot_history"]


def plot_history(results: JamResult | Sequence[JamResult], path: str | os.PathLike) -> Path:
    """phi, p/p* per axis and KE/mass against the increment, one line per realization (PNG).

    Uses each result's thinned ``history`` (one record per realization, a row per chunk of the run, in
    the realization's own increments); the target band and the KE stop are drawn so that the stop can
    be read off the figure.
    """
    from matplotlib.figure import Figure

    from jamjax._io import atomic_open

    results = [results] if isinstance(results, JamResult) else list(results)
    if not results or any(not r.history for r in results):
        raise ValueError("no history to plot: the result was not produced by Engine.run / run_sweep")
    fig = Figure(figsize=(7, 8))  # no pyplot: no global backend switch, nothing left open
    axes = fig.subplots(3, 1, sharex=True)
    colors = [f"C{i}" for i in range(10)]
    k = 0
    for r in results:
        for j, h in enumerate(r.history["realizations"]):
            if not h:
                continue
            steps = np.asarray(h["steps"])
            phi, pr, ke = (np.asarray(h[key], float) for key in ("phi", "p_over_target", "ke_per_mass"))
            c = colors[k % len(colors)]
            label = f"mu {r.mu:g}, r{r.realizations_index[j]}" if len(results) > 1 else f"realization {j}"
            axes[0].plot(steps, phi, color=c, label=label)
            for a, ls in zip(range(3), ("-", "--", ":")):
                axes[1].plot(steps, np.maximum(pr[:, a], 1e-6), color=c, ls=ls, lw=0.8)
            axes[2].plot(steps, np.maximum(ke, 1e-300), color=c)
            k += 1
    band, stop = results[0].protocol["band"], results[0].protocol["ke_per_mass"]
    axes[1].axhspan(1 - band, 1 + band, color="0.85", zorder=0, label="target band")
    axes[1].set_yscale("log")
    axes[2].axhline(stop, color="k", ls="--", lw=0.8, label="KE stop")
    axes[2].set_yscale("log")
    axes[0].set_ylabel("phi")
    axes[1].set_ylabel("p / p*  (x -, y --, z :)")
    axes[2].set_ylabel("KE / mass")
    axes[2].set_xlabel("increment")
    axes[0].legend(fontsize=7, ncol=2)
    axes[1].legend(fontsize=7)
    axes[2].legend(fontsize=7)
    axes[0].set_title(f"jamjax jam: {results[0].system.get('n')} bodies, {results[0].kernel} kernel")
    fig.tight_layout()
    path = Path(path)
    with atomic_open(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=110)
    return path
