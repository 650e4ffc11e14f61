"""The rich progress bars, switched on (the other tests run with progress off): each bar builds and
advances with the installed rich, so the minimum-versions job (``make test-min``) checks the rich floor."""

from __future__ import annotations

import numpy as np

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
