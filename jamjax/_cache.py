"""The one folder where jamjax keeps what it can rebuild: the native kernel and subparticle packings.

``$JAMJAX_CACHE`` when set, otherwise the platform's user cache folder (``platformdirs``; on Linux
``~/.cache/jamjax``). Never the working directory: a notebook run from anywhere finds the same cache.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir"]


def cache_dir(*parts: str) -> Path:
    """``<cache root>/<parts...>`` (not created here: writers create what they write)."""
    root = os.environ.get("JAMJAX_CACHE")
    if root:
        base = Path(root)
    else:
        import platformdirs

        base = Path(platformdirs.user_cache_dir("jamjax", appauthor=False))
    return base.joinpath(*parts)
