"""Shared test set-up: x64, one compilation cache per session, and jams that several test modules read
(each computed once per session).

The tests compare float64 arithmetic directly (jnp arrays built in the tests themselves), so they turn
on JAX's x64 before any test runs; that jamjax turns it on by itself where it needs it is checked in
``test_architecture.py`` in a fresh process.
"""

import os
import shutil
import tempfile

import jax
import pytest

from jamjax._cache import compilation_cache_off

jax.config.update("jax_enable_x64", True)
# jams run in the test process (one compile per module, no worker start-up); test_parallel.py spreads
# jobs over worker processes on purpose
os.environ.setdefault("JAMJAX_WORKERS", "1")
# one compilation cache for this session, its subprocesses (CLI, notebooks, scripts, workers) included:
# engines of one scene built by several tests compile it once. It starts empty, so a run of the suite
# never leans on executables that an earlier run (or an older jamjax) left in the user's cache
# (JAMJAX_XLA_CACHE=off before pytest runs the suite without one). Under pytest-xdist the controller
# makes the folder and removes it; its workers inherit it through the environment
_XLA_OWNER = "PYTEST_XDIST_WORKER" not in os.environ
if _XLA_OWNER and not compilation_cache_off():
    os.environ["JAMJAX_XLA_CACHE"] = tempfile.mkdtemp(prefix="jamjax-test-xla-")
else:
    _XLA_OWNER = False


def pytest_sessionfinish(session, exitstatus):
    if _XLA_OWNER:
        shutil.rmtree(os.environ["JAMJAX_XLA_CACHE"], ignore_errors=True)


@pytest.fixture(scope="session")
def jammed64():
    """``(engine, result, state)``: 64 frictional spheres (mu 0.2), two realizations, jammed with FAST."""
    from scenes import FAST, SEED, SMALL

    from jamjax.engine import Engine

    eng = Engine(SMALL, FAST, chunk=1000)
    res, st = eng.run(2, seed=SEED)
    return eng, res, st


#: the modules that run longest, started first: under pytest-xdist (``make test``) a module runs on one
#: worker, and a long one started last would leave the other workers idle at the end
_LONG_FIRST = ("test_notebooks.py", "test_scripts.py", "test_sand_to_mu.py", "test_mechanics_grains.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(_LONG_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name if hasattr(item, "path") else item.fspath.basename, len(rank)))
