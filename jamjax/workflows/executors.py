"""Where the cases of a study run: in this process, or as tasks on a Dask cluster.

:func:`jamjax.workflows.study.run_study` hands each case to an :class:`Executor` as one task (the
case function applied to the case, its realizations included) and merges what comes back, in the
order the tasks finish, into the study folder's files; only the submitting process writes them.

* :class:`LocalExecutor` (the default) runs each case in this process when the runner asks for its
  result, one after the other: the serial runner.
* :class:`DaskExecutor` submits the cases to a ``distributed`` cluster: a :class:`distributed.LocalCluster`
  of one single-threaded worker process per core when no scheduler is given, else the cluster at a
  scheduler address (``tcp://host:8786``), an existing :class:`distributed.Client`, or a cluster object
  such as a ``dask_jobqueue.SLURMCluster``. A worker that dies mid-task loses that task only: the
  scheduler runs it again on another worker.

A new executor is a subclass of :class:`Executor` with ``submit`` and ``as_completed``; the futures
it returns need only ``result()``. Anything sent to another process must pickle: the case function
(:func:`~jamjax.workflows.study.default_case_fn` does; a test's fake must be defined at module level).
"""

from __future__ import annotations

import abc
import os
import queue
import threading
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol, TypeVar

__all__ = ["Executor", "LocalExecutor", "DaskExecutor", "EXECUTORS", "make_executor", "DASK_MISSING"]

T = TypeVar("T")
F = TypeVar("F", bound="FutureLike")

#: Names of the executors :func:`make_executor` builds (``jamjax study --executor``).
EXECUTORS: tuple[str, ...] = ("local", "dask")
#: What to do when Dask is not installed.
DASK_MISSING = "the dask executor needs Dask distributed: pip install 'jamjax[dask]'"


class FutureLike(Protocol):
    """What :meth:`Executor.submit` returns: ``result()`` gives the task's value or raises its exception."""

    def result(self) -> Any: ...


class Executor(abc.ABC):
    """Runs tasks (one study case each) somewhere and hands back their futures as they finish.

    Use as a context manager (or call :meth:`close`) so that what the executor started is stopped.
    """

    @abc.abstractmethod
    def submit(self, fn: Callable[..., T], /, *args: Any, name: str) -> FutureLike:
        """Schedule ``fn(*args)``; ``name`` labels the task (a case key). Returns a future-like."""

    @abc.abstractmethod
    def as_completed(self, futures: Sequence[F]) -> Iterator[F]:
        """Each of ``futures`` once, in the order they finish; ``result()`` of a yielded one does not wait
        for the others."""

    def cancel(self, futures: Sequence[FutureLike]) -> None:  # noqa: B027 (optional hook)
        """Drop tasks that are no longer wanted (the study stopped on an error or an interrupt)."""

    def close(self) -> None:  # noqa: B027 (optional hook)
        """Stop what this executor started."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Deferred:
    """A :class:`LocalExecutor` future: the call runs, once, when its result is first asked for."""

    __slots__ = ("_fn", "_args", "_done", "_value", "_error")

    def __init__(self, fn: Callable, args: tuple):
        self._fn, self._args, self._done, self._value, self._error = fn, args, False, None, None

    def result(self) -> Any:
        if not self._done:
            try:
                self._value = self._fn(*self._args)
            except Exception as exc:
                self._error = exc
            self._done = True
            self._fn = self._args = None  # the arguments are not needed any more
        if self._error is not None:
            raise self._error
        return self._value


class LocalExecutor(Executor):
    """Every case in this process, in submission order, each run when the runner takes its result.

    Nothing runs at :meth:`submit`, so a runner that stops (``max_cases``, an error, an interrupt)
    leaves the cases after it untouched, and the case function may keep state between cases (the
    default one keeps one compiled engine for the cases of one library).
    """

    def submit(self, fn: Callable[..., T], /, *args: Any, name: str) -> _Deferred:
        return _Deferred(fn, args)

    def as_completed(self, futures: Sequence[F]) -> Iterator[F]:
        # the order of submission is the order of completion: each one runs when its result is taken
        yield from futures

    def __repr__(self) -> str:
        return "LocalExecutor()"


def _in_worker(fn: Callable[..., T], *args: Any) -> T:
    """A task as a Dask worker runs it."""
    # A Dask worker process is daemonic (it may not start child processes) and owns one core, so
    # a case's realizations run in the worker itself, unless its environment says otherwise
    os.environ.setdefault("JAMJAX_WORKERS", "1")
    return fn(*args)


class _DaskTask:
    """A :class:`DaskExecutor` future: the outcome of a Dask future, fetched the moment the task finishes.

    The Dask future is released then, so the cluster forgets the result: while a client holds a
    future, the scheduler reruns its task when the worker holding the result is lost, even though
    the case is done and recorded.
    """

    __slots__ = ("name", "future", "_lock", "_done", "_outcome", "_sinks")

    def __init__(self, name: str, future: Any):
        self.name, self.future = name, future
        self._lock = threading.Lock()
        self._done = threading.Event()
        self._outcome: tuple[bool, Any] = (False, None)
        self._sinks: list[queue.SimpleQueue] = []

    def _fetch(self, future: Any) -> None:
        """Done-callback (Dask runs it in a thread of its own, where blocking on the result is allowed)."""
        try:
            outcome = (True, future.result())
        except BaseException as exc:  # the task's exception, a cancellation, a lost connection
            outcome = (False, exc)
        future.release()
        with self._lock:
            self._outcome, self.future = outcome, None
            self._done.set()
            sinks, self._sinks = self._sinks, []
        for q in sinks:
            q.put(self)

    def _notify(self, q: queue.SimpleQueue) -> None:
        """Put this task on ``q`` when it finishes (now, if it has)."""
        with self._lock:
            if not self._done.is_set():
                self._sinks.append(q)
                return
        q.put(self)

    def done(self) -> bool:
        return self._done.is_set()

    def result(self) -> Any:
        self._done.wait()
        ok, value = self._outcome
        if not ok:
            raise value
        return value

    def __repr__(self) -> str:
        return f"<case task {self.name}: {'done' if self.done() else 'pending'}>"


class DaskExecutor(Executor):
    """Cases as tasks on a Dask ``distributed`` cluster.

    ``scheduler``:

    * ``None``: a :class:`distributed.LocalCluster` on this machine, ``n_workers`` worker processes
      (default: one per core this process may use) of one thread each; ``cluster_kw`` go to it
      (e.g. ``memory_limit``, ``dashboard_address``);
    * an address (``"tcp://host:8786"``): the scheduler of a running cluster (``dask scheduler`` plus
      ``dask worker`` processes, e.g. in batch jobs);
    * a :class:`distributed.Client`: used as it is, and left open by :meth:`close`;
    * a cluster object (``LocalCluster``, ``dask_jobqueue.SLURMCluster``, ...): a client of it, closed
      by :meth:`close` (the cluster is the caller's).

    ``retries``: how many more times a case whose function raised is run (on any worker) before the
    error reaches the runner. A worker that dies mid-case (killed, out of memory) is not an error of
    the case: the scheduler reruns that task on another worker, up to Dask's
    ``distributed.scheduler.allowed-failures`` times, and only then fails it with ``KilledWorker``.

    The cluster (or the connection) starts at the first :meth:`submit`, so a study with nothing left
    to run starts none. Dask must be installed (``pip install 'jamjax[dask]'``): checked here.
    """

    def __init__(
        self, scheduler: Any = None, *, n_workers: int | None = None, retries: int = 1, **cluster_kw: Any
    ) -> None:
        try:
            import distributed
        except ImportError as exc:
            raise ImportError(DASK_MISSING) from exc
        if not (isinstance(retries, int) and retries >= 0):
            raise ValueError(f"retries must be an integer >= 0, got {retries!r}")
        if n_workers is not None and not (isinstance(n_workers, int) and n_workers >= 1):
            raise ValueError(f"n_workers must be an integer >= 1, got {n_workers!r}")
        if scheduler is not None and (n_workers is not None or cluster_kw):
            raise ValueError("n_workers and cluster options are for the local cluster: leave them out with a scheduler")
        if isinstance(scheduler, str):
            if not scheduler.strip():
                raise ValueError("the scheduler address is empty")
        elif not (
            scheduler is None or isinstance(scheduler, distributed.Client) or hasattr(scheduler, "scheduler_address")
        ):
            raise TypeError(
                "scheduler must be None (a local cluster), an address, a distributed.Client or a cluster object, "
                f"got {type(scheduler).__name__}"
            )
        self.scheduler, self.n_workers, self.retries, self.cluster_kw = scheduler, n_workers, retries, cluster_kw
        self._client = None
        self._cluster = None  # the local cluster this executor started, if any
        self._own_client = not isinstance(scheduler, distributed.Client)

    @property
    def client(self):
        """The :class:`distributed.Client` (the cluster or connection starts on first use)."""
        if self._client is None:
            from distributed import Client, LocalCluster

            if self.scheduler is None:
                from jamjax.engine.parallel import available_cores

                n = self.n_workers or len(available_cores())
                self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, **self.cluster_kw)
                self._client = Client(self._cluster)
            elif isinstance(self.scheduler, Client):
                self._client = self.scheduler
            else:
                self._client = Client(self.scheduler)
        return self._client

    def submit(self, fn: Callable[..., T], /, *args: Any, name: str):
        # a unique key: a key the scheduler still holds (an earlier run of the same case) would hand back
        # that old result instead of running the case again
        key = f"{name}-{uuid.uuid4().hex}"
        future = self.client.submit(_in_worker, fn, *args, key=key, pure=False, retries=self.retries)
        task = _DaskTask(name, future)
        future.add_done_callback(task._fetch)
        return task

    def as_completed(self, futures: Sequence[F]) -> Iterator[F]:
        done: queue.SimpleQueue = queue.SimpleQueue()
        tasks = list(futures)
        for t in tasks:
            if not isinstance(t, _DaskTask):
                raise TypeError(f"not a task of this executor: {t!r}")
            t._notify(done)
        for _ in tasks:
            yield done.get()

    def cancel(self, futures: Sequence[FutureLike]) -> None:
        pending = [f for f in (getattr(t, "future", None) for t in futures) if f is not None]
        if self._client is not None and pending:
            self._client.cancel(pending)

    def close(self) -> None:
        client, cluster, self._client, self._cluster = self._client, self._cluster, None, None
        if client is not None and self._own_client:
            client.close()
        if cluster is not None:
            cluster.close()

    def __repr__(self) -> str:
        where = "a local cluster" if self.scheduler is None else repr(self.scheduler)
        return f"DaskExecutor({where}, retries={self.retries})"


def make_executor(kind: str = "local", scheduler: str | None = None, **kw: Any) -> Executor:
    """The executor named ``kind`` (:data:`EXECUTORS`); ``scheduler`` (an address) is for ``dask`` only."""
    if kind == "local":
        if scheduler is not None:
            raise ValueError("a scheduler address needs the dask executor")
        return LocalExecutor(**kw)
    if kind == "dask":
        return DaskExecutor(scheduler, **kw)
    raise ValueError(f"unknown executor {kind!r}; choose from {EXECUTORS}")
