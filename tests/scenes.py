"""Small scenes shared by the tests: fast to compile and to jam, but real jams (not mocks); and the
scripts in ``scripts/`` as modules, for the tests of their analysis functions."""

import contextlib
import importlib.util
import sys
from pathlib import Path

from jamjax.engine import Protocol, System

#: A fast protocol for 64 spheres: a denser start and a controller gain above the (conservative) automatic one.
FAST = Protocol(phi_init=0.3, rate=5e-4, ke_per_mass=1e-14, gain=3e-5, max_steps=60000)
SEED = 1
SMALL = System(n=64, mu=0.2)


@contextlib.contextmanager
def script_module(name: str):
    """``scripts/<name>.py`` imported as a module (registered in ``sys.modules`` while in use, as its
    dataclasses need)."""
    spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)
