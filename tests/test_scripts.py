"""Smoke runs of the benchmark scripts in ``scripts/``: each one's ``--smoke`` mode, run as a subprocess.

Every case runs a script with ``PYTHONPATH`` set to the repository root and its output files in the
test's temp folder, and checks that it exits 0 and that each output file is valid JSON with the
expected top-level keys (the resumable results files: at least one record, each with its key and
machine). The smoke modes exercise each script's whole code path on tiny scenes for a few
increments; they measure nothing.

The LAMMPS halves of ``bench_vs_lammps.py`` run only where the ``lammps`` module is usable (skipped
otherwise). The subprocesses share the session's JAX compilation cache (``tests/conftest.py``): most
of a tiny run is the compile of the same small programs (the engine's neighbour lists and chunk).
When the first test of this module needs a run, the first case starts
alone and fills the cache; then the others run, at most ``JAMJAX_SMOKE_WORKERS`` (default 2) at a
time.
``--durations`` therefore shows waits, not each script's own time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = ROOT / "scripts"
pytestmark = pytest.mark.slow

RESULTS = {"protocol", "records"}  # the resumable files (jamjax.workflows.bench.ResultsFile)
STEPS = {"machine", "n", "mu", "rate", "steps", "warmup", "dense_phi", "states", "lammps_error", "rows"}
FLOOR = {"machine", "protocol", "system", "seed", "chunk", "rows"}


def _lammps_usable() -> str | None:
    """None when LAMMPS can run here, else why not."""
    import importlib.util

    if importlib.util.find_spec("lammps") is None:
        return "LAMMPS python module not installed (optional extra: pip install lammps mpich)"
    from jamjax.lammps.run import lammps_available

    return lammps_available()[1]


LAMMPS_WHY = _lammps_usable()


def _case(name: str, script: str, args: list[str], outputs: dict):
    """``args`` follow ``--smoke``; ``{dir}`` in them is the case's temp folder; ``outputs``: {file: keys}.
    A case whose name ends in ``_lammps`` runs LAMMPS and is skipped where it cannot."""
    marks = [pytest.mark.skipif(LAMMPS_WHY is not None, reason=str(LAMMPS_WHY))] if name.endswith("_lammps") else []
    return pytest.param(name, script, args, outputs, id=name, marks=marks)


CASES = [
    _case("bench_spheres", "bench_spheres.py", ["--no-progress", "--out", "{dir}/r.json"], {"r.json": RESULTS}),
    _case("bench_grains", "bench_grains.py", ["--no-progress", "--out", "{dir}/r.json"], {"r.json": RESULTS}),
    _case("accuracy_vs_time", "accuracy_vs_time.py", ["--no-progress", "--out", "{dir}/r.json"], {"r.json": RESULTS}),
    _case("batch_efficiency", "batch_efficiency.py", ["--out", "{dir}/r.json"], {"r.json": RESULTS}),
    _case("sphere_ladder", "sphere_ladder.py", ["--no-progress", "--out", "{dir}/r.json"], {"r.json": RESULTS}),
    _case("bench_gpu", "bench_gpu.py", ["--out", "{dir}/r.json"], {"r.json": RESULTS}),
    _case("throughput", "throughput.py", ["--out", "{dir}/r.json"], {"r.json": RESULTS}),
    _case("certificate_cost", "certificate_cost.py", ["--out", "{dir}/r.json"], {"r.json": RESULTS}),
    _case("float32_floor", "float32_floor.py", ["--out", "{dir}/r.json"], {"r.json": FLOOR}),
    _case("paper_tables", "paper_tables.py", ["--data", "{dir}/data"], {"data/study.json": {"settings", "cases"}}),
    _case("profile_tests", "profile_tests.py", ["--out", "{dir}/p.json"], {"p.json": {"run", "machine", "summary"}}),
    _case(
        "smoothing_wall", "smoothing_wall.py", ["--out", "{dir}/r.json", "--report", "{dir}/r.md"], {"r.json": RESULTS}
    ),
    _case(
        "morphology_choices", "morphology_choices.py", ["--no-progress", "--out", "{dir}"], {"results.json": RESULTS}
    ),
    _case(
        "bench_vs_lammps",
        "bench_vs_lammps.py",
        ["--lammps", "off", "--no-progress", "--out", "{dir}/steps.json", "--jam-out", "{dir}/jam.json"],
        {"steps.json": STEPS, "jam.json": RESULTS},
    ),
    _case(
        "bench_vs_lammps_lammps",
        "bench_vs_lammps.py",
        [
            "--lammps",
            "on",
            "--codes",
            "lammps",
            "--states",
            "dense",
            "--cases",
            "spheres",
            "grains",
            "--no-progress",
            "--out",
            "{dir}/steps.json",
            "--jam-out",
            "{dir}/jam.json",
        ],
        {"steps.json": STEPS, "jam.json": RESULTS},
    ),  # fmt: skip
]


def _run(script: str, args: list[str], folder: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env["MPLBACKEND"] = "Agg"
    folder.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(SCRIPTS / script), "--smoke", *(x.replace("{dir}", str(folder)) for x in args)]
    return subprocess.run(cmd, cwd=folder, env=env, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def smoke_runs(request, tmp_path_factory):
    """``{id: Future(CompletedProcess)}`` for this module's selected cases that are not skipped."""
    mine = [item.callspec.params for item in request.session.items if item.module is request.module]
    todo = [p for p in mine if LAMMPS_WHY is None or not p["name"].endswith("_lammps")]
    root = tmp_path_factory.mktemp("smoke")
    pool = ThreadPoolExecutor(max_workers=max(1, int(os.environ.get("JAMJAX_SMOKE_WORKERS", "2"))))
    runs: dict = {}
    for p in todo:  # the first alone fills the compilation cache; the others wait for it, then share it
        first = next(iter(runs.values()), None)

        def job(p=p, first=first):
            if first is not None:
                first.exception()  # waits; a failure there fails only its own test
            return _run(p["script"], p["args"], root / p["name"])

        runs[p["name"]] = pool.submit(job)
    yield {name: (fut, root / name) for name, fut in runs.items()}
    pool.shutdown(wait=True, cancel_futures=True)


@pytest.mark.parametrize("name, script, args, outputs", CASES)
def test_smoke(name, script, args, outputs, smoke_runs):
    fut, folder = smoke_runs[name]
    proc = fut.result()
    assert proc.returncode == 0, f"{script} --smoke failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    for file, keys in outputs.items():
        doc = json.loads((folder / file).read_text())
        assert keys <= set(doc), f"{file} lacks {sorted(keys - set(doc))}"
        if keys == RESULTS:
            assert doc["records"] and all("key" in r and "machine" in r for r in doc["records"])
            if name == "throughput":  # every part ran (the grain rows included)
                stored = {r["key"] for r in doc["records"]}
                assert {"startup/warm", "spheres/one-core", "spheres/all-cores", "grains/one-core"} <= stored
            if name == "smoothing_wall":  # the rough grain and two walls beside Table 4's smooth grain at d_sp 0.2
                text = (folder / "r.md").read_text()
                assert sum(ln.startswith("| 0.2 |") and "/ 0.968" in ln for ln in text.splitlines()) == 3
                assert "**(closest)**" in text
        elif name == "profile_tests":  # every test timed, and the compile events of the one that compiles
            tests = doc["summary"]["tests"]
            assert len(tests) > 1 and all(t["outcome"] == "passed" for t in tests.values())
            assert max(t["compile_s"] for t in tests.values()) > 0 and doc["summary"]["functions"]
        elif name == "paper_tables":  # a row per synthetic case, beside the paper's value for it
            text = (folder / "paper-tables.md").read_text()
            assert "| rough | 0.2 | 0 | 0.624" in text and "| smooth | 0.2 | 0.2 | 0.550" in text
        else:
            assert doc["rows"]
