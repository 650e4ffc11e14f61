"""jax-md's ``space``, ``partition`` and ``dataclasses``, without importing the rest of jax-md.

``import jax_md`` runs the package's ``__init__``, which imports every submodule, and with them its
neural-network stack (flax, e3nn-jax, ...) and ``rigid_body``: seconds at the start of every process
(a CLI run, a worker, a notebook kernel), for the three small modules the engine uses. So when
jax-md is not imported yet, the package is registered without running its ``__init__``; any other
submodule is imported on first use (a module ``__getattr__``), so ``import jax_md; jax_md.energy`` still
works in the same process. When jax-md was imported in full before, it is used as it is.
"""

from __future__ import annotations

import importlib
import importlib.util
import sys

__all__ = ["dataclasses", "partition", "space"]


def _register_package() -> None:
    if "jax_md" in sys.modules:
        return
    spec = importlib.util.find_spec("jax_md")
    if spec is None:
        raise ImportError("jamjax needs jax-md (pip install jax-md)")
    pkg = importlib.util.module_from_spec(spec)  # the package object, its __init__ not run

    def __getattr__(name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        try:
            return importlib.import_module(f"jax_md.{name}")
        except ModuleNotFoundError as e:
            raise AttributeError(f"module 'jax_md' has no attribute {name!r}") from e

    pkg.__getattr__ = __getattr__
    sys.modules["jax_md"] = pkg


_register_package()

from jax_md import dataclasses, partition, space  # noqa: E402
