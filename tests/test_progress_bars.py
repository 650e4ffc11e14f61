"""The rich progress bars, switched on (the other tests run with progress off): each bar builds and
advances with the installed rich, so the minimum-versions job (``make test-min``) checks the rich floor."""

from __future__ import annotations

import io

import numpy as np
from rich.console import Console
from rich.progress import TextColumn

import jamjax._progress
from jamjax._progress import LOG_WIDTH, progress_bar, track
from jamjax.engine.engine import _Progress
from jamjax.morphology import measure_library
from jamjax.physical.ct import _progress
from jamjax.workflows.study import Case, CaseOutcome, StudySettings, StudySpec, run_study


def test_engine_bar():
    with _Progress(10, enabled=True) as bar:
        bar.update(5, (0.6, 1.0), 1, 2)


def test_ct_bar():
    with _progress(True) as prog:
        task = prog.add_task("reading slices", total=2)
        prog.advance(task)


def test_morphology_track():
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    lib = measure_library([cube], px_per_dsp=20, progress=True)
    assert len(lib.grains) == 1


def test_study_bar(tmp_path):
    def fake(case, settings, folder):
        return CaseOutcome([0.6, 0.61], [True, True], {"sphericity": 0.9, "roundness": 0.8, "roughness": 0.03})

    spec = StudySpec("bars", [Case("regular_rough", 0.2, 0.0, 2)], StudySettings(n_grains=4))
    recs = run_study(spec, tmp_path, fake, progress=True)
    assert len(recs) == 1


def test_engine_jobs_bar_with_time_remaining():
    with _Progress(3, enabled=True, unit="jobs") as bar:
        bar.update(1, None, 1, 3)
        bar.update(2, (0.6, 0.99), 2, 3)


def test_a_bar_writes_its_rows_to_a_log_at_its_interval():
    # a console on a file, as stderr is in a batch job: no live display
    log = io.StringIO()
    often = progress_bar(TextColumn("jamming"), TextColumn("phi {task.fields[phi]}"), every=0,
                         console=Console(file=log, width=LOG_WIDTH))  # fmt: skip
    with often:
        task = often.add_task("jam", total=10, phi="–")
        for k in range(4):
            often.update(task, completed=k, phi=f"0.{k}")
    rows = log.getvalue().splitlines()
    assert [r.split()[-1] for r in rows] == ["0.0", "0.1", "0.2", "0.3", "0.3"]  # every update, then rich's end

    log = io.StringIO()
    seldom = progress_bar(TextColumn("phi {task.fields[phi]}"), every=3600, console=Console(file=log, width=LOG_WIDTH))
    with seldom:
        task = seldom.add_task("jam", total=10, phi="–")
        for k in range(4):
            seldom.update(task, completed=k, phi=f"0.{k}")
    assert log.getvalue().splitlines() == ["phi 0.3"]  # only the end


def test_a_bar_on_a_log_is_not_cut_to_80_columns(capsys):
    bar = progress_bar(TextColumn("x" * 120))  # pytest's stderr is not a terminal
    assert bar.console.width == LOG_WIDTH
    with bar:
        bar.add_task("t", total=1)
    assert "x" * 120 in capsys.readouterr().err


def test_a_live_bar_writes_no_rows():
    term = io.StringIO()
    bar = progress_bar(TextColumn("row {task.completed}"), every=0, console=Console(file=term, force_terminal=True))
    with bar:
        task = bar.add_task("t", total=10)
        for k in range(5):
            bar.update(task, completed=k)
    assert term.getvalue().count("\n") <= 1  # the live bar redraws one line in place


def test_the_engine_bar_and_track_write_rows_to_a_log(monkeypatch, capsys):
    monkeypatch.setattr(jamjax._progress, "LOG_EVERY_S", 0.0)
    with _Progress(10, enabled=True) as bar:
        bar.update(5, (0.6123, 1.0), 1, 2)
    assert "phi 0.6123" in capsys.readouterr().err
    assert list(track(range(3), "building grains")) == [0, 1, 2]
    rows = [r for r in capsys.readouterr().err.splitlines() if r.startswith("building grains")]
    assert len(rows) >= 2 and rows[-1].split()[-2] == "3/3", rows
