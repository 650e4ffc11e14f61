"""The resumable results files of the benchmark scripts (:class:`jamjax.workflows.bench.ResultsFile`):
several processes filling one file keep each other's records."""

import json
import multiprocessing as mp

import pytest

from jamjax.workflows.bench import ResultsFile, machines_line

PROTO = {"n": 10, "mu": [0.1, 0.2]}


def _keys(path):
    return sorted(r["key"] for r in json.loads(path.read_text())["records"])


def test_two_writers_keep_each_others_records(tmp_path):
    path = tmp_path / "r.json"
    a, b = ResultsFile(path, PROTO), ResultsFile(path, PROTO)
    a.add("x", {"v": 1})
    b.add("y", {"v": 2})
    assert _keys(path) == ["x", "y"]
    a.add("z", {"v": 3})
    assert _keys(path) == ["x", "y", "z"]
    b.add("x", {"v": 4})  # a shared key: the last writer's own record
    assert {r["key"]: r["v"] for r in json.loads(path.read_text())["records"]} == {"x": 4, "y": 2, "z": 3}
    assert "z" in ResultsFile(path, PROTO)  # a rerun skips what either stored
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json"]  # no lock or temp files left


def test_partial_progress_goes_once_its_record_is_stored(tmp_path):
    path = tmp_path / "r.json"
    a, b = ResultsFile(path, PROTO), ResultsFile(path, PROTO)
    a.doc.setdefault("partial", {})["x"] = [1, 2]
    a.save()
    b.doc.setdefault("partial", {})["y"] = [3]
    b.save()
    assert json.loads(path.read_text())["partial"] == {"x": [1, 2], "y": [3]}
    a.add("x", {})
    b.add("w", {})  # b's copy of x's progress is gone too
    assert json.loads(path.read_text())["partial"] == {"y": [3]}


def test_a_discarded_record_stays_discarded(tmp_path):
    path = tmp_path / "r.json"
    a = ResultsFile(path, PROTO)
    a.add("x", {})
    a.add("y", {})
    b = ResultsFile(path, PROTO)  # reads x and y
    a.discard(lambda r: r["key"] != "x")
    a.add("z", {})
    assert _keys(path) == ["y", "z"]
    b.add("w", {})  # b never added x: it does not bring it back
    assert _keys(path) == ["w", "y", "z"]


def test_fresh_starts_over_and_another_protocol_is_refused(tmp_path):
    path = tmp_path / "r.json"
    ResultsFile(path, PROTO).add("old", {})
    ResultsFile(path, PROTO, fresh=True).add("new", {})
    assert _keys(path) == ["new"]
    with pytest.raises(SystemExit, match="another protocol"):
        ResultsFile(path, {"n": 11})


def _writer(path, prefix, n):
    f = ResultsFile(path, PROTO)
    for i in range(n):
        f.add(f"{prefix}{i}", {"i": i})


def test_concurrent_processes_lose_nothing(tmp_path):
    path = tmp_path / "r.json"
    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_writer, args=(path, p, 20)) for p in ("a", "b")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    assert _keys(path) == sorted([f"a{i}" for i in range(20)] + [f"b{i}" for i in range(20)])


def test_machines_line_names_each_machine_once_with_the_load_range_and_commits():
    m = dict(date="2026-01-02T03:04:05", cpu_model="CPU X", cores=2, jax_version="0.1", jax_backend="cpu")
    line = machines_line([dict(m, load_avg_1min=1.5, engine_commit="b"), dict(m, load_avg_1min=3.0, engine_commit="a"),
                          dict(m, cpu_model="CPU Y", load_avg_1min=None, engine_commit="a")])  # fmt: skip
    assert line.count("CPU X") == 1 and line.count("CPU Y") == 1
    assert "load 1.5-3.0" in line and line.endswith("jamjax commits a, b")
    assert machines_line([]) == ""
