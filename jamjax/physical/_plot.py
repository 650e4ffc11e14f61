"""Figures of the physical-grains stage drawn off-screen (matplotlib's Agg canvas, no pyplot state).

Used by the ``--figure`` pictures of ``jamjax ct segment`` (Section 3.1) and ``jamjax lab --image``
(Section 2): building a ``Figure`` on its own Agg canvas leaves the caller's pyplot backend and open
figures alone, and works without a display.
"""

from __future__ import annotations

from pathlib import Path

#: Resolution (dots per inch) of the written PNGs.
FIGURE_DPI: int = 100
#: Width of the written figures (inches); heights follow the image's aspect ratio.
FIGURE_WIDTH_IN: float = 6.4


def agg_figure(width_in: float, height_in: float):
    """A matplotlib ``Figure`` attached to an Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in))
    FigureCanvasAgg(fig)
    return fig


def figure_height_in(n_rows: int, n_cols: int, extra_in: float = 1.1) -> float:
    """Height (inches) for an image of ``n_rows`` x ``n_cols`` pixels at the standard width, plus room for
    the title and labels; the aspect ratio is clamped to [1/3, 3] so a sliver still gives a readable PNG."""
    aspect = min(max(n_rows / max(n_cols, 1), 1.0 / 3.0), 3.0)
    return FIGURE_WIDTH_IN * aspect + extra_in


def save_png(fig, path: str | Path) -> Path:
    """Write ``fig`` as a PNG (parent folders created); the suffix must be .png."""
    p = Path(path)
    if p.suffix.lower() != ".png":
        raise ValueError(f"figure {p}: the file name must end in .png")
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=FIGURE_DPI, format="png")
    return p
