"""Every core busy: the jobs of a jam spread over worker processes, one per core by default.

On CPU one process runs its lanes on one core (the native kernel loops over the batch on one thread),
so :func:`run_parallel` starts ``workers`` processes (spawned, as JAX is not fork-safe; each pinned to
its own core where the platform allows), each building its own engine from a picklable ``factory``
and running the refill loop (:meth:`jamjax.engine.Engine.run_records`) on its lanes. The jobs sit in
one shared queue: a worker's lane that finishes takes the next job anyone has not started, so the
load balances itself. A job's result does not depend on which worker ran it beyond rounding: a
worker pinned to one core compiles loops XLA would split over several cores as one, so its sums can
round differently from a run in the parent process.

:func:`default_workers` is the rule used when ``workers`` is not given: as many as cores (and jobs)
on a CPU backend, one on an accelerator (its batch is the parallelism), and ``$JAMJAX_WORKERS``
overrides both.
"""

from __future__ import annotations

import os
import queue
import time
from collections.abc import Callable, Sequence

__all__ = ["default_workers", "available_cores", "run_parallel"]


def available_cores() -> list[int]:
    """The cores this process may run on (its affinity mask where the platform has one)."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def default_workers(n_jobs: int) -> int:
    """Worker processes for ``n_jobs`` jobs: ``$JAMJAX_WORKERS`` if set, else one per core on CPU (at most
    one per job), else 1 (an accelerator's parallelism is its batch)."""
    env = os.environ.get("JAMJAX_WORKERS")
    if env:
        try:
            n = int(env)
        except ValueError:
            raise ValueError(f"JAMJAX_WORKERS must be an integer >= 1, got {env!r}") from None
        if n < 1:
            raise ValueError(f"JAMJAX_WORKERS must be an integer >= 1, got {env!r}")
        return max(1, min(n, n_jobs))
    import jax

    if jax.default_backend() != "cpu":
        return 1
    return max(1, min(len(available_cores()), n_jobs))


def _worker(factory: Callable, jobs: Sequence, seed: int, lanes: int, todo, events, core: int | None, keep: bool):
    """One worker process: pin, build the engine, pull jobs from ``todo`` until it is empty."""
    if core is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {core})
        except OSError:  # a core taken away since: run unpinned rather than fail
            pass
    engine = factory()

    def next_job():
        try:
            return todo.get_nowait()
        except queue.Empty:
            return None

    first = [j for j in (next_job() for _ in range(lanes)) if j is not None]
    if not first:
        return {}, None
    records, info, _ = engine.run_records(list(jobs), first, next_job, seed, keep=keep,
                                          report=lambda j, means=None: j is not None and events.put(j))  # fmt: skip
    return records, info


def run_parallel(
    factory: Callable, jobs: Sequence[tuple[float, int]], seed: int, workers: int, lanes: int = 1,
    progress: Callable | None = None, pin: bool = True, keep: bool = False,
) -> tuple[dict[int, dict], dict, float]:  # fmt: skip
    """Run ``jobs`` on ``workers`` processes of ``lanes`` lanes each; ``({job id: record}, info, wall)``.

    ``factory()`` builds the engine in each worker (it must be picklable: e.g. ``functools.partial`` of
    :class:`~jamjax.engine.Engine` with its arguments). ``progress(n_done)`` is called in this process
    as jobs finish; ``keep`` brings each job's final snapshot back in its record. An exception in a worker
    is raised here; Ctrl-C stops every worker.
    """
    import multiprocessing as mp
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait

    if workers < 1 or lanes < 1:
        raise ValueError(f"workers and lanes must be >= 1, got {workers} and {lanes}")
    ctx = mp.get_context("spawn")
    cores = available_cores() if pin else [None]
    t0 = time.perf_counter()
    with ctx.Manager() as manager:
        todo, events = manager.Queue(), manager.Queue()
        for j in range(len(jobs)):
            todo.put(j)
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
        try:
            futures = [pool.submit(_worker, factory, list(jobs), seed, lanes, todo, events,
                                   cores[w % len(cores)] if len(cores) >= workers else None, keep)
                       for w in range(workers)]  # fmt: skip
            n_done = 0
            while True:
                finished, running = wait(futures, timeout=0.5, return_when=FIRST_EXCEPTION)
                while True:
                    try:
                        events.get_nowait()
                    except queue.Empty:
                        break
                    n_done += 1
                    if progress is not None:
                        progress(n_done)
                for f in finished:
                    if f.exception() is not None:
                        raise f.exception()
                if not running:
                    break
            outs = [f.result() for f in futures]
        except BaseException:  # a failed worker or Ctrl-C (which the workers receive too): stop queued work
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
    records: dict[int, dict] = {}
    infos = []
    for recs, info in outs:
        records.update(recs)
        if info is not None:
            infos.append(info)
    missing = sorted(set(range(len(jobs))) - set(records))
    if missing:
        raise RuntimeError(f"jobs {missing} were not run by any worker")
    info = dict(
        lanes=sum(i["lanes"] for i in infos), batch_steps=max(i["batch_steps"] for i in infos),
        rebuilds=sum(i["rebuilds"] for i in infos), reallocations=sum(i["reallocations"] for i in infos),
        workers=len(infos),
    )  # fmt: skip
    return records, info, time.perf_counter() - t0
