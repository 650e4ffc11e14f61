"""Work made of many jams: resumable studies and the provenance of every measured number.
"""
from __future__ import annotations

from jamjax.workflows.study import Case, Protocol, StudySpec, CaseOutcome, preset, run_study, run_and_plot, read_records, results_frame, plot_study
from jamjax.workflows.provenance import machine_info, load_results, save_results

__all__ = ["Case", "Protocol", "StudySpec", "CaseOutcome", "preset", "run_study", "run_and_plot", "read_records", "results_frame", "plot_study", "machine_info", "load_results", "save_results"]
