"""Every core busy: the jobs of a jam spread over worker processes, one per core by default.

On CPU one process runs its lanes on one core (the native kernel loops over the batch on one thread),
so :func:`run_parallel` starts ``workers`` processes (spawned, as JAX is not fork-safe; each pinned to
its own core where the platform allows), each building its own engine from a picklable ``factory``
and running the refill loop (:meth:`jamjax.engine.Engine.run_records`) on its lanes. The jobs sit in
one shared queue: a worker's lane that finishes takes the next job anyone has not started, so the
load balances itself. A job's result does not depend on which worker ran it beyond rounding: a
worker pinned to one core compiles loops XLA would split over several cores as one, so its sums can
round differently from a run in the parent process.

The last jobs of a run leave cores idle: a worker whose queue has run dry hands its core to the run's
pool of freed cores, and a worker still running takes one for the native kernel's helper thread
(:func:`jamjax.engine.native.set_helper`), which computes half of each force call there. The kernel
sums the same two halves with or without it, so this changes the wall time, not the results.
``$JAMJAX_HELPER=0`` turns this off. A worker (and the pool's queue manager) exits by itself when the
process that started the pool is gone, so a killed run leaves nothing computing behind it.

:func:`default_workers` is the rule used when ``workers`` is not given: as many as cores (and jobs)
on a CPU backend, one on an accelerator (its batch is the parallelism), and ``$JAMJAX_WORKERS``
overrides both.
"""

from __future__ import annotations

import os
import queue
import time
from collections.abc import Callable, Sequence

__all__ = ["default_workers", "available_cores", "helper_enabled", "WorkerPool", "run_parallel"]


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


def helper_enabled() -> bool:
    """Whether workers lend freed cores to the kernel's helper thread: yes unless ``$JAMJAX_HELPER`` is
    ``0`` (e.g. on a node shared with other jobs, where a spinning thread on an idle core is unwelcome)."""
    env = os.environ.get("JAMJAX_HELPER", "").strip().lower()
    if env in ("", "1", "on", "true", "yes"):
        return True
    if env in ("0", "off", "false", "no"):
        return False
    raise ValueError(f"JAMJAX_HELPER must be 0 or 1 (or on/off), got {env!r}")


_ENGINES: dict = {}  #: a worker process's engines, by pool: built once, reused by every run of its pool
_CORE: list = [None]  #: the core this worker process is pinned to (None: not pinned)


def _orphan_watch(parent: int) -> None:
    """Worker initializer's watchdog: exit when the process that started the pool is gone (killed, say),
    so that no worker goes on computing, and holding its core, for nobody."""
    import threading

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="jamjax-orphan-watch", daemon=True).start()


def _pin(cores, parent: int) -> None:
    """Worker initializer: watch for the parent's end, take the next core from the shared list (one core per
    worker)."""
    _orphan_watch(parent)
    try:
        core = cores.get_nowait()
    except queue.Empty:
        return
    if core is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {core})
            _CORE[0] = core
        except OSError:  # a core taken away since: run unpinned rather than fail
            pass


class _Helper:
    """A worker's use of freed cores: after each chunk, take one for the kernel's helper thread if none is
    held; at the end of the worker's share, give back its own core and the one it held."""

    def __init__(self, engine, freed):
        self.freed = freed
        self.core = None
        self.chunks = 0  #: chunks run with the helper on
        self.usable = (freed is not None and _CORE[0] is not None and getattr(engine, "kernel", None) == "native"
                       and helper_enabled())  # fmt: skip

    def poll(self) -> None:
        if not self.usable:
            return
        if self.core is not None:
            self.chunks += 1
            return
        try:
            core = self.freed.get_nowait()
        except queue.Empty:
            return
        from .native import set_helper

        try:
            set_helper(core)
            self.core = core
        except OSError:  # that core is gone: pass it over, go on alone
            pass

    def release(self) -> None:
        if self.core is not None:
            from .native import set_helper

            set_helper(None)
            self.freed.put(self.core)
            self.core = None
        if self.freed is not None and _CORE[0] is not None:
            self.freed.put(_CORE[0])


def _worker(key: str, factory: Callable, jobs: Sequence, seed: int, lanes: int, todo, events, keep: bool,
            freed=None):  # fmt: skip
    """One worker's share of a run: its pool's engine (built on first use), jobs from ``todo`` until empty;
    ``freed``: the run's queue of idle cores (see :class:`_Helper`)."""
    if key not in _ENGINES:
        _ENGINES[key] = factory()
    engine = _ENGINES[key]
    helper = _Helper(engine, freed)
    try:
        return _share(engine, jobs, seed, lanes, todo, events, keep, helper)
    finally:
        helper.release()


def _share(engine, jobs, seed, lanes, todo, events, keep, helper):

    def next_job():
        try:
            return todo.get_nowait()
        except queue.Empty:
            return None

    first = [j for j in (next_job() for _ in range(lanes)) if j is not None]
    if not first:
        return {}, None
    me = os.getpid()

    def report(j, means=None):  # a finished job, or after each chunk the mean phi and p/p* of the running lanes
        events.put(("done", j) if j is not None else ("means", me, means))
        if j is None:
            helper.poll()

    records, info, _ = engine.run_records(list(jobs), first, next_job, seed, keep=keep, report=report)
    events.put(("means", me, None))
    return records, dict(info, helped_chunks=helper.chunks)


class WorkerPool:
    """``workers`` processes that keep their engines between runs (one compile per worker, not per run).

    ``factory()`` builds the engine in each worker (it must be picklable: e.g. ``functools.partial`` of
    :class:`~jamjax.engine.Engine` with its arguments). Workers are spawned (JAX is not fork-safe) and
    pinned one per core where there are enough cores. Use as a context manager, or :meth:`close`.
    """

    def __init__(self, factory: Callable, workers: int, pin: bool = True):
        import multiprocessing as mp
        import uuid
        from concurrent.futures import ProcessPoolExecutor

        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        helper_enabled()  # a bad $JAMJAX_HELPER is refused here, not in every worker
        self.factory, self.workers = factory, int(workers)
        self._key = uuid.uuid4().hex
        ctx = mp.get_context("spawn")
        from multiprocessing.managers import SyncManager

        self._manager = SyncManager(ctx=ctx)
        self._manager.start(_orphan_watch, (os.getpid(),))  # its server process, too, ends with this one
        cores = available_cores()
        pins = self._manager.Queue()
        for w in range(self.workers):
            pins.put(cores[w] if pin and len(cores) >= self.workers else None)
        self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx, initializer=_pin,
                                         initargs=(pins, os.getpid()))  # fmt: skip

    def run(
        self, jobs: Sequence[tuple[float, int]], seed: int = 0, lanes: int = 1, progress: Callable | None = None,
        keep: bool = False,
    ) -> tuple[dict[int, dict], dict, float]:  # fmt: skip
        """Run ``jobs`` on the workers, ``lanes`` lanes each, from one shared queue;
        ``({job id: record}, info, wall)``. ``progress(n_done, means)`` is called here as the workers report:
        ``means`` is the mean phi and p/p* of the lanes running in the workers (their latest reports), or
        ``None`` before any; ``keep`` brings each job's final snapshot back in its record. A worker's
        exception is raised here."""
        from concurrent.futures import FIRST_EXCEPTION, wait

        if lanes < 1:
            raise ValueError(f"lanes must be >= 1, got {lanes}")
        t0 = time.perf_counter()
        todo, events, freed = self._manager.Queue(), self._manager.Queue(), self._manager.Queue()
        for j in range(len(jobs)):
            todo.put(j)
        # one task per worker even when jobs are fewer: a worker without a job frees its core at once
        futures = [self._pool.submit(_worker, self._key, self.factory, list(jobs), seed, lanes, todo, events, keep,
                                     freed)
                   for _ in range(self.workers)]  # fmt: skip
        n_done, latest = 0, {}  # latest: each worker's last (mean phi, mean p/p*)
        try:
            while True:
                finished, running = wait(futures, timeout=0.5, return_when=FIRST_EXCEPTION)
                heard = False
                while True:
                    try:
                        kind, *ev = events.get_nowait()
                    except queue.Empty:
                        break
                    heard = True
                    if kind == "done":
                        n_done += 1
                    elif ev[1] is None:  # that worker has no lane running any more
                        latest.pop(ev[0], None)
                    else:
                        latest[ev[0]] = ev[1]
                if heard and progress is not None:
                    ms = list(latest.values())
                    progress(n_done, tuple(sum(m[i] for m in ms) / len(ms) for i in (0, 1)) if ms else None)
                for f in finished:
                    if f.exception() is not None:
                        raise f.exception()
                if not running:
                    break
        except BaseException:  # a failed worker or Ctrl-C (which the workers receive too): stop queued work
            self.close(wait=False)
            raise
        records: dict[int, dict] = {}
        infos = []
        for recs, info in (f.result() for f in futures):
            records.update(recs)
            if info is not None:
                infos.append(info)
        missing = sorted(set(range(len(jobs))) - set(records))
        if missing:
            raise RuntimeError(f"jobs {missing} were not run by any worker")
        info = dict(
            lanes=sum(i["lanes"] for i in infos), batch_steps=max(i["batch_steps"] for i in infos),
            rebuilds=sum(i["rebuilds"] for i in infos), reallocations=sum(i["reallocations"] for i in infos),
            workers=len(infos), compilations=sum(i["compilations"] for i in infos),
            helped_chunks=sum(i.get("helped_chunks", 0) for i in infos),
        )  # fmt: skip
        return records, info, time.perf_counter() - t0

    def close(self, wait: bool = True) -> None:
        self._pool.shutdown(wait=wait, cancel_futures=True)
        self._manager.shutdown()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def run_parallel(
    factory: Callable, jobs: Sequence[tuple[float, int]], seed: int, workers: int, lanes: int = 1,
    progress: Callable | None = None, pin: bool = True, keep: bool = False,
) -> tuple[dict[int, dict], dict, float]:  # fmt: skip
    """Run ``jobs`` once on a fresh :class:`WorkerPool` of ``workers`` processes; ``({job id: record}, info, wall)``."""
    with WorkerPool(factory, workers, pin) as pool:
        return pool.run(jobs, seed, lanes, progress, keep)
