"""Tests of where a study's cases run (jamjax.workflows.executors): the serial runner and Dask.

A Dask run must write the files the serial run writes, survive a worker killed mid-case, and resume.
The case functions are fakes with values known in closed form, defined at module level: a Dask worker
unpickles them by reference (it imports this module). Each Dask test starts at most one small local
cluster (two single-threaded worker processes).
"""

from __future__ import annotations

import json
import os
import pickle
import signal
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from jamjax.engine import Protocol
from jamjax.workflows import executors, study
from jamjax.workflows.executors import DaskExecutor, Executor, LocalExecutor, make_executor
from jamjax.workflows.study import Case, CaseOutcome, StudySettings, StudySpec

MORPH = {"sphericity": 0.9, "roundness": 0.8, "roughness": 0.03}
#: the case of :func:`killing_case` whose first run kills its worker
VICTIM = "regular_rough/d_sp=0.100/mu=0.200"
DASK_TIMEOUT = 60  # a hung cluster fails the test instead of hanging it


def _calls(folder: Path) -> Path:
    """Where a fake logs each start of a case (beside the study folder, not in it)."""
    return folder.parent / f"{folder.name}.calls"


def _log_call(case: Case, folder: Path) -> None:
    with open(_calls(Path(folder)), "a") as f:  # one short append per line: whole lines from every process
        f.write(f"{case.key} {os.getpid()}\n")


def _calls_by_case(folder: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    path = _calls(folder)
    for line in path.read_text().splitlines() if path.exists() else []:
        key, pid = line.split()
        out.setdefault(key, []).append(int(pid))
    return out


def fake_case(case: Case, settings: StudySettings, folder: Path) -> CaseOutcome:
    """phi_J per realization from the case alone (so any process gives the same record); a short sleep
    so that the cases spread over the workers."""
    _log_call(case, folder)
    time.sleep(0.2)
    base = 0.62 - 0.2 * case.mu - 0.1 * case.d_sp
    phis = [base + (0.004 if r % 2 == 0 else -0.004) for r in range(case.realizations)]
    converged = [not (case.mu == 0.4 and r == 0) for r in range(case.realizations)]  # one that did not jam
    return CaseOutcome(phis, converged, dict(MORPH), {"fake": True, "steps": [100 + r for r in range(len(phis))]})


def killing_case(case: Case, settings: StudySettings, folder: Path) -> CaseOutcome:
    """:func:`fake_case`, except that the first run of :data:`VICTIM` kills its own process (SIGKILL)
    mid-case: after a while, so that the case this worker finished before has been fetched."""
    marker = Path(folder).parent / "victim_killed"
    if case.key == VICTIM and not marker.exists():
        _log_call(case, folder)
        marker.write_text(str(os.getpid()))
        time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGKILL)
    return fake_case(case, settings, folder)


def failing_case(case: Case, settings: StudySettings, folder: Path) -> CaseOutcome:
    """:func:`fake_case`, except that :data:`VICTIM` raises."""
    if case.key == VICTIM:
        _log_call(case, folder)
        raise RuntimeError("simulated case failure")
    return fake_case(case, settings, folder)


def small_spec(mus=(0.0, 0.2, 0.4), dsps=(0.2, 0.1), R=2) -> StudySpec:
    cases = [Case("regular_rough", d, m, R) for d in dsps for m in mus]
    return StudySpec("exec", cases, StudySettings(n_grains=4, jam=Protocol(rate=1e-4)))


def _comparable(folder: Path) -> tuple[list[dict], pd.DataFrame]:
    """cases.jsonl records without the timings and the machine (sorted by key) and results.csv rows sorted by case."""
    lines = (folder / "cases.jsonl").read_text().splitlines()
    recs = [json.loads(line) for line in lines]
    for r in recs:
        del r["wall_s"], r["finished"], r["machine"]  # where and when, not what
    df = pd.read_csv(folder / "results.csv").sort_values(["grain_type", "d_sp", "mu"]).reset_index(drop=True)
    return sorted(recs, key=lambda r: r["key"]), df


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes of one thread each (what DaskExecutor starts on a two-core machine)."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        yield c


# ----------------------------------------------------------------------------------------------
# the abstraction and its checks (no cluster)
# ----------------------------------------------------------------------------------------------
def test_local_executor_runs_each_task_when_its_result_is_taken():
    ran = []

    def task(x):
        ran.append(x)
        if x == 2:
            raise KeyError(x)
        return 10 * x

    ex = LocalExecutor()
    futs = [ex.submit(task, i, name=f"t{i}") for i in range(4)]
    assert ran == []  # nothing runs at submit: a runner that stops leaves the rest untouched
    done = ex.as_completed(futs)
    assert next(done).result() == 0 and ran == [0]
    assert next(done).result() == 10 and ran == [0, 1]
    f2 = next(done)
    with pytest.raises(KeyError):
        f2.result()
    with pytest.raises(KeyError):  # the error is kept, the task is not run again
        f2.result()
    assert ran == [0, 1, 2]


def test_bad_executor_arguments():
    with pytest.raises(ValueError, match="unknown executor"):
        make_executor("slurm")
    with pytest.raises(ValueError, match="needs the dask executor"):
        make_executor("local", "tcp://127.0.0.1:8786")
    with pytest.raises(ValueError, match="retries"):
        DaskExecutor(retries=-1)
    with pytest.raises(ValueError, match="n_workers"):
        DaskExecutor(n_workers=0)
    with pytest.raises(ValueError, match="local cluster"):
        DaskExecutor("tcp://127.0.0.1:8786", n_workers=2)
    with pytest.raises(TypeError, match="scheduler must be"):
        DaskExecutor(8786)
    with pytest.raises(TypeError, match="Executor"):
        study.run_study(small_spec(), "unused", fake_case, executor="dask", progress=False)
    assert isinstance(make_executor("dask"), Executor) and isinstance(make_executor(), LocalExecutor)
    assert make_executor("dask")._client is None  # nothing starts before the first task


def test_dask_missing_is_a_clear_error(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from jamjax.cli import app

    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(ImportError, match=r"pip install 'jamjax\[dask\]'"):
        DaskExecutor()
    monkeypatch.setattr(study, "default_case_fn", lambda envelopes=None: fake_case)
    r = CliRunner().invoke(app, ["study", "--out", str(tmp_path / "s"), "--no-plot", "--executor", "dask"])
    assert r.exit_code == 1, r.output
    assert "pip install 'jamjax[dask]'" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "s" / "cases.jsonl").exists()


@pytest.mark.parametrize(
    "args, word",
    [
        (["--executor", "ray"], "ray"),
        (["--scheduler", "tcp://127.0.0.1:8786"], "--executor dask"),
        (["--executor", "dask", "--scheduler", "tcp://head node:8786"], "not a scheduler address"),
    ],
)
def test_cli_bad_executor_options_exit_2(tmp_path, monkeypatch, args, word):
    from typer.testing import CliRunner

    from jamjax.cli import app

    monkeypatch.setattr(study, "default_case_fn", lambda envelopes=None: fake_case)
    r = CliRunner().invoke(app, ["study", "--out", str(tmp_path / "s"), "--no-plot", *args])
    assert r.exit_code == 2, r.output
    assert word in " ".join(r.output.replace("│", " ").split())  # the message, unwrapped from its box
    assert not (tmp_path / "s").exists()


def test_default_case_fn_pickles_without_its_engines(tmp_path):
    fn = study.default_case_fn(tmp_path / "env.npz")
    fn._jam_fns["x"] = object()  # a compiled engine stands in: it must not travel
    copy = pickle.loads(pickle.dumps(fn))
    assert isinstance(copy, study.DefaultCaseFn) and copy.envelopes == tmp_path / "env.npz"
    assert "x" not in copy._jam_fns
    # the copies a worker process unpickles (one per task) share one engine cache
    assert pickle.loads(pickle.dumps(fn))._jam_fns is copy._jam_fns is study._SHARED_JAM_FNS


# ----------------------------------------------------------------------------------------------
# Dask
# ----------------------------------------------------------------------------------------------
def test_cli_dask_gives_the_serial_files(tmp_path, monkeypatch):
    """`jamjax study --executor dask` (a local cluster of two workers) writes the serial run's records and rows."""
    from typer.testing import CliRunner

    from jamjax.cli import app
    from jamjax.engine import parallel

    monkeypatch.setattr(study, "default_case_fn", lambda envelopes=None: fake_case)
    monkeypatch.setattr(parallel, "available_cores", lambda: [0, 1])  # one worker per core: two workers
    common = ["study", "--d-sp", "0.2", "--d-sp", "0.1", "--mu", "0", "--mu", "0.2", "--mu", "0.4", "--no-plot"]
    serial, dask = tmp_path / "serial", tmp_path / "dask"
    r = CliRunner().invoke(app, [*common, "--out", str(serial), "--executor", "local", "--no-progress"])
    assert r.exit_code == 0, r.output
    t0 = time.perf_counter()
    r = CliRunner().invoke(app, [*common, "--out", str(dask), "--executor", "dask"])  # with the bar
    assert r.exit_code == 0, r.output
    assert time.perf_counter() - t0 < DASK_TIMEOUT
    assert f"6/6 cases done (6 jammed) in {dask}" in r.output
    want_recs, want_rows = _comparable(serial)
    got_recs, got_rows = _comparable(dask)
    assert len(want_recs) == 6 and got_recs == want_recs
    pd.testing.assert_frame_equal(got_rows, want_rows)
    assert (dask / "study.json").read_text() == (serial / "study.json").read_text()
    calls = _calls_by_case(dask)
    assert sorted(calls) == sorted(r["key"] for r in want_recs) and all(len(p) == 1 for p in calls.values())
    pids = {p[0] for p in calls.values()}
    assert os.getpid() not in pids and len(pids) == 2  # run by the two workers, merged here
    assert {p[0] for p in _calls_by_case(serial).values()} == {os.getpid()}


def test_worker_killed_mid_case_loses_only_that_case(tmp_path, cluster):
    spec = small_spec()
    folder = tmp_path / "study"
    with DaskExecutor(cluster, retries=0) as ex:  # a dead worker is rescheduled, not retried as an error
        recs = study.run_study(spec, folder, killing_case, progress=False, executor=ex)
    killed_pid = int((tmp_path / "victim_killed").read_text())
    calls = _calls_by_case(folder)
    assert len(calls[VICTIM]) == 2 and calls[VICTIM][0] == killed_pid != calls[VICTIM][1]
    assert all(len(p) == 1 for k, p in calls.items() if k != VICTIM)  # nothing else was run twice
    lines = (folder / "cases.jsonl").read_text().splitlines()
    keys = [json.loads(line)["key"] for line in lines]
    assert sorted(keys) == sorted(c.key for c in spec.cases)  # every case recorded, once
    assert set(recs) == set(keys)
    serial = tmp_path / "serial"
    study.run_study(spec, serial, fake_case, progress=False)
    assert _comparable(folder)[0] == _comparable(serial)[0]
    pd.testing.assert_frame_equal(_comparable(folder)[1], _comparable(serial)[1])


def test_rerun_of_a_finished_study_does_nothing(tmp_path, cluster):
    spec = small_spec(mus=(0.0, 0.2), dsps=(0.2,))
    folder = tmp_path / "study"
    with DaskExecutor(cluster) as ex:
        study.run_study(spec, folder, fake_case, progress=False, executor=ex)
    before = {p.name: p.read_bytes() for p in (folder / "cases.jsonl", folder / "results.csv")}
    n_calls = sum(map(len, _calls_by_case(folder).values()))
    assert n_calls == 2
    logs: list[str] = []
    ex = DaskExecutor(cluster)
    with ex:
        recs = study.run_study(spec, folder, fake_case, progress=False, executor=ex, log=logs.append)
        assert ex._client is None  # nothing to run: no client was even started
    assert set(recs) == {c.key for c in spec.cases}
    assert sum(map(len, _calls_by_case(folder).values())) == n_calls
    assert {p.name: p.read_bytes() for p in (folder / "cases.jsonl", folder / "results.csv")} == before
    assert logs == [f"2 of 2 cases already done in {folder}; 0 to run"]


def test_failing_case_stops_the_study_and_the_rerun_resumes(tmp_path, cluster):
    spec = small_spec()
    folder = tmp_path / "study"
    with DaskExecutor(cluster, retries=1) as ex:
        with pytest.raises(RuntimeError, match="simulated case failure"):
            study.run_study(spec, folder, failing_case, progress=False, executor=ex)
    assert len(_calls_by_case(folder)[VICTIM]) == 2  # run, then retried once
    done = study.read_records(folder)
    assert VICTIM not in done and len(done) < len(spec.cases)
    assert len(pd.read_csv(folder / "results.csv")) == sum(r["status"] == "ok" for r in done.values())
    with DaskExecutor(cluster) as ex:
        recs = study.run_study(spec, folder, fake_case, progress=False, executor=ex)
    assert set(recs) == {c.key for c in spec.cases}
    assert all(len(p) == 1 for k, p in _calls_by_case(folder).items() if k in done)  # finished: not rerun


def test_cli_choices_are_the_executors():
    from jamjax.cli.study import ExecutorKind

    assert [e.value for e in ExecutorKind] == list(executors.EXECUTORS) == ["local", "dask"]


# ----------------------------------------------------------------------------------------------
# engine jobs as executor tasks (ExecutorPool: the sand-to-mu search on a cluster)
# ----------------------------------------------------------------------------------------------
def _sphere_factory():
    from functools import partial

    from scenes import FAST

    from jamjax.engine import Engine, System

    # budget-limited jobs: cheap, still distinct per realization
    return partial(Engine, System(n=64, mu=0.4), FAST.replace(max_steps=3000))


def test_executor_pool_gives_the_in_process_jams_and_compiles_once():
    from scenes import SEED

    from jamjax.engine.engine import jam_function

    factory = _sphere_factory()
    here = jam_function(factory, 2, SEED, workers=1)
    pooled = jam_function(factory, 2, SEED, workers=1,
                          pool_factory=lambda f: executors.ExecutorPool(f, LocalExecutor()))  # fmt: skip
    compiled = []
    for mu in (0.1, 0.4):
        a, b = here(mu), pooled(mu)
        assert b.mu == mu and b.realizations_index == a.realizations_index == [0, 1]
        assert b.steps == a.steps == [3000, 3000]
        assert max(abs(x - y) for x, y in zip(a.phi_J, b.phi_J)) < 1e-9
        assert a.phi_J[0] != a.phi_J[1]  # two insertions, not one run twice
        compiled.append(b.engine["compilations"])
    assert compiled[0] >= 1 and compiled[1] == compiled[0]  # the pool's engine served the second friction as built
    with pytest.raises(TypeError, match="Executor"):
        executors.ExecutorPool(factory, "dask")
    with pytest.raises(ValueError, match="lanes"):
        executors.ExecutorPool(factory, LocalExecutor()).run([(0.1, 0)], lanes=2)


@pytest.mark.slow
def test_executor_pool_on_dask_spreads_realizations_and_keeps_the_engines(cluster):
    from scenes import SEED

    from jamjax.engine.engine import jam_function

    factory = _sphere_factory()
    here = jam_function(factory, 2, SEED, workers=1)
    with DaskExecutor(cluster) as ex:
        f = jam_function(factory, 2, SEED, workers=1, pool_factory=lambda fac: executors.ExecutorPool(fac, ex))
        a, b = f(0.1), f(0.4)
        f.close()
    ref = here(0.4)
    # each worker compiles its engine at its first task and never again: the same count per worker in both calls
    assert 1 <= a.engine["workers"] <= 2 and 1 <= b.engine["workers"] <= 2
    per = [r.engine["compilations"] / r.engine["workers"] for r in (a, b)]
    assert per[0] >= 1 and per[1] == per[0]
    assert a.realizations_index == b.realizations_index == [0, 1]
    assert max(abs(x - y) for x, y in zip(b.phi_J, ref.phi_J)) < 1e-9
