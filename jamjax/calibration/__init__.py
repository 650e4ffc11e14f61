"""Section 7: the 71-point dataset, the regressions of eqns (10)-(13) and the effective friction.

:mod:`~jamjax.calibration.dataset` holds the paper's table, :mod:`~jamjax.calibration.regression` its
regressions (statsmodels), :mod:`~jamjax.calibration.eqn13` inverts eqn (13) for mu (optax), and
:mod:`~jamjax.calibration.closed_loop` checks and refines that mu against the engine.
"""
from __future__ import annotations

from jamjax.calibration.dataset import load_dataset, validate_rows, append_rows, append_to_csv, write_dataset_atomic, donev_rows, COLUMNS
from jamjax.calibration.regression import RegressionResult, fit_eqn10, fit_eqn11, fit_eqn12, fit_eqn13, eqn13_predict, term_search, regression_report, r_squared
from jamjax.calibration.eqn13 import RESIDUAL_TOL, MU_GRID, ADAM_STEPS, ADAM_LR, NEWTON_STEPS, MU_SUPPORTED_MAX, DATA_RANGES, UNCERTAINTY_METHODS, BOOT_EXPONENT_GRID, bootstrap_thetas, Eqn13Coefficients, paper_coefficients, refit_coefficients, get_coefficients, phi_eqn13, dphi_dmu, phi_range, solve_mu, Calibration, calibrate, load_morphology_json, resolve_descriptors, calibrate_report, format_report
from jamjax.calibration.closed_loop import JamOutcome, as_outcome, JamFunction, sphere_jam_function, library_jam_function, ClosedLoopResult, closed_loop, verify

__all__ = ["load_dataset", "validate_rows", "append_rows", "append_to_csv", "write_dataset_atomic", "donev_rows", "COLUMNS", "RegressionResult", "fit_eqn10", "fit_eqn11", "fit_eqn12", "fit_eqn13", "eqn13_predict", "term_search", "regression_report", "r_squared", "RESIDUAL_TOL", "MU_GRID", "ADAM_STEPS", "ADAM_LR", "NEWTON_STEPS", "MU_SUPPORTED_MAX", "DATA_RANGES", "UNCERTAINTY_METHODS", "BOOT_EXPONENT_GRID", "bootstrap_thetas", "Eqn13Coefficients", "paper_coefficients", "refit_coefficients", "get_coefficients", "phi_eqn13", "dphi_dmu", "phi_range", "solve_mu", "Calibration", "calibrate", "load_morphology_json", "resolve_descriptors", "calibrate_report", "format_report", "JamOutcome", "as_outcome", "JamFunction", "sphere_jam_function", "library_jam_function", "ClosedLoopResult", "closed_loop", "verify"]
