"""Jamming a grain library: rigid clumps of the library's grains in the engine (Sections 3.5, 5).

:func:`jam_library` selects ``n_grains`` grains per realization (:func:`select_grains`), builds the
clump body model (:class:`jamjax.engine.clumps.ClumpModel`) and the engine, and jams them under
:meth:`Protocol.default_grains <jamjax.engine.Protocol.default_grains>` unless told otherwise;
:func:`jam_library_sweep` jams the same selections and insertions at several frictions in one
compiled call, and :func:`library_jam_function` gives the calibration's closed loop a ``f(mu)`` that
reuses one compiled engine for every mu.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import partial

import numpy as np

from jamjax.engine import Engine, JamResult, Protocol, System
from jamjax.engine.clumps import ClumpModel
from jamjax.engine.engine import jam_function, run_jobs_on

__all__ = ["select_grains", "default_realizations", "library_engine", "grain_engine", "jam_library",
           "jam_library_sweep", "library_jam_function"]  # fmt: skip


def _load(library):
    if isinstance(library, (str, os.PathLike)):
        from jamjax.grains.library import GrainLibrary

        return GrainLibrary.load(library)
    return library


def select_grains(library, n_grains: int, realizations: int, seed: int = 0) -> list[list]:
    """Grains for each realization: a single-grain library repeats its grain (orientations differ);
    a many-grain library gives each realization its own random selection (without replacement when
    the library is large enough)."""
    if n_grains < 2:
        raise ValueError(f"n_grains must be >= 2, got {n_grains}")
    if realizations < 1:
        raise ValueError(f"realizations must be >= 1, got {realizations}")
    grains = list(library)
    if not grains:
        raise ValueError("the library holds no grains")
    if len(grains) == 1:
        return [[grains[0]] * n_grains for _ in range(realizations)]
    rng = np.random.default_rng([seed, 7919])
    return [
        [grains[k] for k in rng.choice(len(grains), n_grains, replace=len(grains) < n_grains)]
        for _ in range(realizations)
    ]


def default_realizations(library) -> int:
    """Realizations when none are asked for: 5 for a one-grain library (the paper's regular grains),
    10 for a many-grain one (its irregular grains, Figs. 13-14)."""
    return 5 if len(list(_load(library))) == 1 else 10


def library_engine(
    library, system: System, realizations: int, seed: int = 0, protocol: Protocol | None = None,
    exposed_only: bool = True, **engine_kw,
) -> tuple[ClumpModel, Engine]:  # fmt: skip
    """The clump model and engine jamming ``realizations`` selections of ``system.n`` grains from
    ``library`` (a GrainLibrary or its file). ``engine_kw`` go to :class:`~jamjax.engine.Engine`."""
    library = _load(library)
    sel = select_grains(library, system.n, realizations, seed)
    model = ClumpModel(system, sel, exposed_only=exposed_only)
    protocol = Protocol.default_grains() if protocol is None else protocol
    return model, Engine(system, protocol, model=model, **engine_kw)


def grain_engine(library, system: System, realizations: int, seed: int = 0, protocol: Protocol | None = None,
                 exposed_only: bool = True, **engine_kw) -> Engine:  # fmt: skip
    """:func:`library_engine`'s engine alone: the picklable factory that worker processes call."""
    return library_engine(library, system, realizations, seed, protocol, exposed_only, **engine_kw)[1]


def _system(n_grains, mu, dtype, system_kw) -> System:
    return System(n=int(n_grains), mu=float(mu), dtype=dtype, **system_kw)


def jam_library(
    library, n_grains: int = 50, mu: float = 0.2, realizations: int | None = None, seed: int = 0,
    protocol: Protocol | None = None, dtype: str = "float64", progress: bool = False, exposed_only: bool = True,
    return_state: bool = False, kernel: str = "auto", lanes: int | None = None, workers: int | None = None,
    **system_kw,
) -> JamResult:  # fmt: skip
    """Jam ``realizations`` packings of ``n_grains`` rigid grains from a library (file or object).

    Defaults: :meth:`Protocol.default_grains` (what ``jamjax jam --library`` runs) and
    :func:`default_realizations`. ``system_kw`` go to :class:`~jamjax.engine.System` (e.g. ``nu``).
    The realizations spread over ``workers`` processes as in :func:`jamjax.engine.jam`
    (``return_state`` runs them in this process).
    Returns the engine's :class:`JamResult` (``to_dict()`` adds ``phi_G``, ``subparticles``,
    ``exposed_subparticles`` and ``grains``), or ``(result, state, engine)`` with ``return_state``.
    """
    library = _load(library)
    R = default_realizations(library) if realizations is None else realizations
    system = _system(n_grains, mu, dtype, system_kw)
    factory = partial(grain_engine, library, system, R, seed, protocol, exposed_only, kernel=kernel)
    if return_state:
        eng = factory()
        res, st = eng.run(R, seed=seed, progress=progress, lanes=lanes)
        return res, st, eng
    return run_jobs_on(factory, [(None, r) for r in range(R)], seed, lanes, workers, progress)[0]


def jam_library_sweep(
    library, mus: Sequence[float], n_grains: int = 50, realizations: int | None = None, seed: int = 0,
    protocol: Protocol | None = None, dtype: str = "float64", progress: bool = False, kernel: str = "auto",
    lanes: int | None = None, workers: int | None = None, **system_kw,
) -> list[JamResult]:  # fmt: skip
    """The same grain selections and insertions jammed at every mu of ``mus`` (one compile per worker)."""
    library = _load(library)
    mus = [float(m) for m in mus]
    if not mus or len(set(mus)) != len(mus):
        raise ValueError(f"mus must be one or more distinct values, got {mus}")
    R = default_realizations(library) if realizations is None else realizations
    system = _system(n_grains, max(mus), dtype, system_kw)
    factory = partial(grain_engine, library, system, R, seed, protocol, kernel=kernel)
    return run_jobs_on(factory, [(mu, r) for mu in mus for r in range(R)], seed, lanes, workers, progress)


def library_jam_function(
    library, n_grains: int = 50, realizations: int | None = None, seed: int = 0, protocol: Protocol | None = None,
    progress: bool = False, workers: int | None = None, **kw,
):  # fmt: skip
    """``f(mu) -> JamResult`` jamming ``library`` at friction mu: the calibration closed loop's hook.

    Every call jams the same selections and insertions (common random numbers, so differences
    between calls come from mu). One engine, compiled once, serves every mu: in this process, or in
    each of ``workers`` worker processes (default: one per core on CPU) that keep theirs between calls.
    """
    from jamjax.engine.parallel import default_workers

    library = _load(library)
    R = default_realizations(library) if realizations is None else realizations
    factory = partial(grain_engine, library, _system(n_grains, 1.0, kw.pop("dtype", "float64"), kw), R, seed, protocol)
    return jam_function(factory, R, seed, progress, workers if workers is not None else default_workers(R),
                         f"{n_grains} grains from a {len(library)}-grain library, {R} realizations")  # fmt: skip
