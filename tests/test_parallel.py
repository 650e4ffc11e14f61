"""Jobs spread over worker processes (jamjax.engine.parallel): every job runs once, on any worker, and
gives what it gives in one process; the workers rule and its override."""

from __future__ import annotations

import pytest
from scenes import FAST, SEED, SMALL

from jamjax.engine import System, jam
from jamjax.engine.parallel import available_cores, default_workers, helper_enabled
from jamjax.workflows.bench import queue_makespan


def test_default_workers_rule(monkeypatch):
    monkeypatch.delenv("JAMJAX_WORKERS", raising=False)
    assert default_workers(1) == 1
    assert default_workers(100) == len(available_cores())  # CPU: one per core
    monkeypatch.setenv("JAMJAX_WORKERS", "3")
    assert default_workers(2) == 2 and default_workers(10) == 3
    for bad in ("0", "two"):
        monkeypatch.setenv("JAMJAX_WORKERS", bad)
        with pytest.raises(ValueError, match="JAMJAX_WORKERS"):
            default_workers(4)


def test_helper_switch(monkeypatch):
    monkeypatch.delenv("JAMJAX_HELPER", raising=False)
    assert helper_enabled()
    for on, values in ((True, ("1", "on", "TRUE", " yes ")), (False, ("0", "off", "false", "No"))):
        for v in values:
            monkeypatch.setenv("JAMJAX_HELPER", v)
            assert helper_enabled() is on, v
    monkeypatch.setenv("JAMJAX_HELPER", "sometimes")
    with pytest.raises(ValueError, match="JAMJAX_HELPER"):
        helper_enabled()


def test_queue_makespan():
    """The shared queue's end time: each worker takes the next job when its last one ends."""
    assert queue_makespan([3, 1, 1, 1], 2) == 3  # the long job first: the others run beside it
    assert queue_makespan([1, 1, 1, 3], 2) == 4  # the long job last: it runs alone at the end
    assert queue_makespan([2, 2, 2, 2], 2) == 4 and queue_makespan([5], 3) == 5
    assert queue_makespan([1, 2, 3], 1) == 6 and queue_makespan([], 2) == 0
    with pytest.raises(ValueError, match="workers"):
        queue_makespan([1], 0)


@pytest.mark.slow
def test_two_workers_give_the_one_process_results():
    """Three realizations on two worker processes (one lane each, one shared queue) equal the same
    three run one after another on one lane in this process: same steps, phi_J to rounding (a worker
    is pinned to one core, and XLA splits some loops by the cores it sees: the sums round differently)."""
    sy, pr = System(n=64, mu=0.2), FAST.replace(max_steps=3000)  # budget-limited jobs: cheap, still distinct
    here = jam(sy, pr, realizations=3, seed=SEED, workers=1, lanes=1)
    spread = jam(sy, pr, realizations=3, seed=SEED, workers=2)
    assert spread.engine["workers"] == 2 and spread.engine["lanes"] == 2
    assert spread.realizations_index == [0, 1, 2]
    assert spread.steps == here.steps == [3000] * 3
    assert max(abs(a - b) for a, b in zip(spread.phi_J, here.phi_J)) < 1e-9
    # each worker certifies its own jobs; the certificates come back with the records
    assert spread.certificate is not None and len(spread.certificate) == 3
    assert [c["n_rattlers"] for c in spread.certificate] == [c["n_rattlers"] for c in here.certificate]
    assert spread.stable == here.stable


@pytest.mark.slow
def test_a_jam_function_on_workers_compiles_once_per_worker():
    """A closed loop's jam function on a worker pool: the workers keep their engines between calls,
    so two frictions cost one compile per worker, and each call jams the same insertions."""
    from jamjax.calibration import sphere_jam_function

    f = sphere_jam_function(n=64, realizations=2, seed=SEED, protocol=FAST.replace(max_steps=300), workers=2)
    try:
        a, b = f(0.1), f(0.4)
    finally:
        f.close()
    assert (a.mu, b.mu) == (0.1, 0.4) and a.engine["workers"] == b.engine["workers"] == 2
    assert b.engine["compilations"] == 2  # one per worker, over both calls
    assert a.realizations_index == b.realizations_index == [0, 1]


@pytest.mark.slow
def test_workers_report_their_running_lanes_to_the_progress():
    """On worker processes the progress hears each finished job and, between, the mean phi and p/p* of the
    lanes still running (what the bar shows), not only a count."""
    from functools import partial

    from jamjax.engine import Engine
    from jamjax.engine.parallel import run_parallel

    # jobs long enough that the parent, which reads the workers' reports every half second, hears some
    # while lanes run (on a fast machine 5000 increments of 64 spheres end within one read)
    sy, pr = System(n=64, mu=0.2), FAST.replace(max_steps=40000)
    calls = []
    records, info, _ = run_parallel(
        partial(Engine, sy, pr, chunk=500, certify=False), [(0.2, r) for r in range(3)], SEED, 2,
        progress=lambda n, means: calls.append((n, means)),
    )  # fmt: skip
    assert sorted(records) == [0, 1, 2] and info["workers"] == 2
    assert [n for n, _ in calls] == sorted(n for n, _ in calls) and calls[-1][0] == 3
    reported = [m for _, m in calls if m is not None]
    assert reported, calls
    assert all(0.05 < phi < 0.75 and 0.0 <= p < 1e3 for phi, p in reported)


@pytest.mark.slow
@pytest.mark.skipif(len(available_cores()) < 2, reason="needs two cores")
def test_a_worker_lends_its_core_and_another_borrows_it(monkeypatch):
    """The two halves of lending, each in this process so that no race decides the outcome: a worker that
    finds the queue empty puts its core into the run's pool of freed cores; a worker with a job that finds
    a freed core runs half of each force call there (the native kernel's helper thread), counts the chunks
    it helped, gives both cores back when done, and gives bit for bit what the same job gives alone."""
    import queue
    from functools import partial

    from jamjax.engine import Engine
    from jamjax.engine import parallel as par

    factory = partial(Engine, SMALL, FAST.replace(max_steps=3000), chunk=200, certify=False)
    if factory().kernel != "native":
        pytest.skip("the helper belongs to the native kernel")
    mine, spare = available_cores()[:2]
    monkeypatch.setattr(par, "_CORE", [mine])

    def share(jobs_left, freed):
        todo, events = queue.Queue(), queue.Queue()
        for j in jobs_left:
            todo.put(j)
        return par._worker("t", factory, [(0.2, 0)], SEED, 1, todo, events, False, freed)

    freed = queue.Queue()
    assert share([], freed) == ({}, None) and freed.get_nowait() == mine  # no job: its core is freed
    alone, info0 = share([0], None)  # no pool of freed cores: nothing to borrow
    freed.put(spare)
    helped, info = share([0], freed)
    assert info0["helped_chunks"] == 0 and info["helped_chunks"] > 0
    assert sorted([freed.get_nowait(), freed.get_nowait()]) == sorted([mine, spare])  # both given back
    assert helped[0]["steps"] == alone[0]["steps"] == 3000
    assert helped[0]["phi"] == alone[0]["phi"] and helped[0]["pressure"] == alone[0]["pressure"]
    monkeypatch.setenv("JAMJAX_HELPER", "0")
    freed.put(spare)
    _, off = share([0], freed)
    assert off["helped_chunks"] == 0


_ORPHAN_PARENT = """
import os, sys
from functools import partial
from jamjax.engine.parallel import WorkerPool

if __name__ == "__main__":
    pool = WorkerPool(partial(int), 1, pin=False)  # the factory is never called: no engine is built
    print(pool._pool.submit(os.getpid).result(), pool._manager._process.pid, flush=True)
    os.kill(os.getpid(), 9)  # the parent dies without closing its pool
"""


def _running(pid: int) -> bool:
    import os

    try:
        os.kill(pid, 0)
        with open(f"/proc/{pid}/stat") as fh:  # a zombie has exited (its reaper has not read it yet)
            return fh.read().split()[2] != "Z"
    except (ProcessLookupError, FileNotFoundError):
        return False


@pytest.mark.skipif(not __import__("os").path.isdir("/proc"), reason="reads /proc")
def test_workers_exit_when_the_parent_is_killed(tmp_path):
    """A pool's worker and its queue manager, whose parent is gone (killed, not closed), exit by themselves
    instead of running on for nobody."""
    import os
    import subprocess
    import sys
    import time

    script, out = tmp_path / "parent.py", tmp_path / "out.txt"
    script.write_text(_ORPHAN_PARENT)
    err = tmp_path / "err.txt"
    with open(out, "w") as fo, open(err, "w") as fe:  # files, not pipes: a child left running would hold a pipe
        r = subprocess.run([sys.executable, str(script)], stdout=fo, stderr=fe, timeout=120)
    assert r.returncode == -9, err.read_text()[-2000:]
    pids = [int(x) for x in out.read_text().split()]
    deadline = time.monotonic() + 15
    while any(_running(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.2)
    left = [p for p in pids if _running(p)]
    for p in left:
        os.kill(p, 9)
    assert not left, f"processes {left} still running 15 s after their parent was killed"
