"""A figure like the paper's Fig. 10 (Section 4): fitted surface, circles and corners of one grain."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jamjax.morphology.descriptors import Morphology


def plot_morphology(m: Morphology, path: str | Path | None = None, *, dpi: int = 120):
    """Draw a figure like Fig. 10: (a) surface and fitted surface with the centroid, (b) minimum
    circumscribing and maximum inscribed circles, (c) key points (convex red, concave gray) and
    corner circles (dashed) on the corner surface.

    Parameters
    ----------
    m
        A :class:`Morphology`.
    path
        PNG file to write (optional).
    dpi
        Resolution of the saved file.

    Returns
    -------
    matplotlib.figure.Figure
    """
    import matplotlib.pyplot as plt  # the caller's backend (headless: matplotlib falls back to Agg)
    from matplotlib.patches import Circle as CirclePatch

    fig, axs = plt.subplots(1, 3, figsize=(13, 4.9))
    h, w = m.mask.shape
    x0, y0 = m.mask_origin
    cc, ic = m.circumscribed, m.inscribed
    half = max(cc.r * 1.08, 10.0)
    for ax in axs:
        ax.imshow(
            m.mask,
            cmap="Greys",
            vmin=0,
            vmax=2.5,
            origin="upper",
            extent=(x0 - 0.5, x0 + w - 0.5, y0 + h - 0.5, y0 - 0.5),
        )
        ax.set_xlim(cc.x - half, cc.x + half)
        ax.set_ylim(cc.y + half, cc.y - half)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])

    def close(p: np.ndarray) -> np.ndarray:
        return np.vstack([p, p[:1]])

    c, f, cs = close(m.contour), close(m.fitted), close(m.corner_surface)
    axs[0].plot(c[:, 0], c[:, 1], "-", color="tab:green", lw=1.0, label="surface $s$")
    axs[0].plot(f[:, 0], f[:, 1], "-", color="tab:blue", lw=1.0, label="fitted surface $f$")
    axs[0].plot(*m.centroid, "o", color="tab:blue", ms=4)
    axs[0].legend(loc="lower right", fontsize=8)
    axs[0].set_title(f"(a) roughness $\\chi_{{RH}}$ = {m.roughness:.4f}", fontsize=10)
    axs[1].plot(c[:, 0], c[:, 1], "-", color="k", lw=0.8)
    axs[1].add_patch(CirclePatch((cc.x, cc.y), cc.r, fill=False, color="tab:red", lw=1.5))
    axs[1].add_patch(CirclePatch((ic.x, ic.y), ic.r, fill=False, color="tab:green", lw=1.5))
    axs[1].set_title(f"(b) sphericity $\\chi_S$ = {m.sphericity:.3f}", fontsize=10)
    axs[2].plot(cs[:, 0], cs[:, 1], "-", color="tab:blue", lw=0.8)
    kp = m.corner_surface[m.keypoints]
    axs[2].plot(kp[m.convex, 0], kp[m.convex, 1], ".", color="tab:red", ms=4)
    axs[2].plot(kp[~m.convex, 0], kp[~m.convex, 1], ".", color="tab:gray", ms=4)
    for cr in m.corners:
        axs[2].add_patch(CirclePatch((cr.x, cr.y), cr.r, fill=False, color="k", ls="--", lw=1.0))
    axs[2].add_patch(CirclePatch((ic.x, ic.y), ic.r, fill=False, color="tab:green", lw=1.0))
    extra = "" if m.roundness_status == "ok" else " (no corner circle)"
    axs[2].set_title(f"(c) roundness $\\chi_{{RD}}$ = {m.roundness:.3f}, {len(m.corners)} corners{extra}", fontsize=10)
    res = f"$D_{{2D}}$ = {m.d2d_px:.0f} px"
    if m.px_per_dsp is not None:
        res += f", {m.px_per_dsp:.1f} px/$d_{{sp}}$"
    if m.pixel_size_um is not None:
        res += f", {m.d2d_um:.1f} um"
    fig.suptitle((str(m.name) + ": " if m.name else "") + res, fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    if path is not None:
        fig.savefig(str(path), dpi=dpi)
    return fig
