"""Work made of many jams: resumable studies, the executors that run their cases, and the provenance
of every measured number."""

from __future__ import annotations

from jamjax.workflows.executors import DaskExecutor, Executor, LocalExecutor
from jamjax.workflows.provenance import load_results, machine_info, save_results
from jamjax.workflows.study import (
    Case,
    CaseOutcome,
    StudySettings,
    StudySpec,
    plot_study,
    preset,
    read_records,
    results_frame,
    run_and_plot,
    run_study,
)

__all__ = [
    "Case",
    "StudySettings",
    "StudySpec",
    "CaseOutcome",
    "preset",
    "run_study",
    "run_and_plot",
    "Executor",
    "LocalExecutor",
    "DaskExecutor",
    "read_records",
    "results_frame",
    "plot_study",
    "machine_info",
    "load_results",
    "save_results",
]
