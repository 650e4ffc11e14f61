"""Regressions of Martin & Cooper (2025), Section 7: eqns (10)-(13), diagnostics and the term search.

Every fit is ordinary least squares with statsmodels (as in the paper), except the two genuinely
nonlinear parameters, which are handled explicitly:

* eqn (12), the normalised master curve of Yuan et al., fitted with ``scipy.optimize.least_squares`` on
  (mu*, alpha) (a log-linearised OLS with diagnostics is reported beside it);
* the exponent 3.025 inside ``chi_S^2 / (1 + 3.025 mu)`` of eqn (13), profiled: for each trial exponent the
  other 8 coefficients are OLS, and the exponent minimising the residual sum of squares is found by a
  log-spaced grid plus bounded scalar minimisation. Its standard error comes from the full nonlinear
  least-squares Jacobian (all 9 parameters), and a profile-likelihood 95 % interval is reported too.

Each fit is reported side by side with the paper's printed coefficients *evaluated on the same rows*:
the paper's stated R^2 values are quoted as claims, never used as results (what the printed coefficients
give on the shipped table: docs/reports/calibration.md, from ``scripts/regression_report.py``).

Symbols: S = chi_S (sphericity), RD = chi_RD (roundness), RH = chi_RH (roughness), mu = friction.
"""

from __future__ import annotations

import itertools
import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd

from jamjax._io import jsonable
from jamjax.calibration.dataset import donev_rows, load_dataset

__all__ = [
    "PAPER_EQN10",
    "PAPER_EQN11",
    "PAPER_EQN12",
    "PAPER_EQN13",
    "EQN13_TERMS",
    "EQN13_PAPER_EXPONENT",
    "EXPONENT_BOUNDS",
    "R2_TARGET",
    "RegressionResult",
    "r_squared",
    "eqn13_design",
    "eqn13_predict",
    "diagnostics",
    "descriptor_collinearity",
    "fit_polynomial",
    "fit_eqn10",
    "fit_eqn11",
    "master_curve_data",
    "fit_eqn12",
    "fit_eqn13",
    "candidate_terms",
    "term_search",
    "regression_report",
]

# ---------------------------------------------------------------------------------------------------
# The paper's printed equations (coefficients as printed, highest power first for polynomials)
# ---------------------------------------------------------------------------------------------------
#: eqn (10): phi = -0.542 S^2 + 0.684 S + 0.498, stated R^2 = 0.975 (Donev rows).
PAPER_EQN10: dict = {"coefficients": {"S^2": -0.542, "S": 0.684, "const": 0.498}, "r2_claimed": 0.975}
#: eqn (11): quartic in RD, stated R^2 = 0.752 (Donev rows).
PAPER_EQN11: dict = {
    "coefficients": {"RD^4": -11.614, "RD^3": 24.704, "RD^2": -17.668, "RD": 4.994, "const": 0.225},
    "r2_claimed": 0.752,
}
#: eqn (12): Yuan et al.'s master curve parameters (used to get phi_J(mu=inf)) and the paper's refit.
PAPER_EQN12: dict = {
    "yuan": {"mu_star": 0.1635, "alpha": 1.07},
    "paper_fit": {"mu_star": 3.7, "alpha": 1.0},
    "mu_ref": 0.4,
}
#: Names of the 8 terms of eqn (13), in the printed order; ``c`` is the nonlinear exponent.
EQN13_TERMS: tuple[str, ...] = ("S^2", "S^2/(1+RH)", "1/(1+RH)", "S^2/(1+c*mu)", "S*RD*RH*mu", "S", "RH", "const")
#: The exponent printed in eqn (13).
EQN13_PAPER_EXPONENT: float = 3.025
#: eqn (13) as printed: 7.250 S^2 - (7.936 S^2 - 73.273)/(1+RH) + 0.103 S^2/(1+3.025 mu)
#: - 3.552 S RD RH mu + 0.762 S + 62.274 RH - 72.785; stated R^2 = 0.943, P = 9.04e-37.
PAPER_EQN13: dict = {
    "coefficients": dict(zip(EQN13_TERMS, (7.250, -7.936, 73.273, 0.103, -3.552, 0.762, 62.274, -72.785))),
    "exponent": EQN13_PAPER_EXPONENT,
    "r2_claimed": 0.943,
    "p_claimed": 9.04e-37,
}
#: Search interval for the eqn (13) exponent c (the profile is flat at the ends; c -> 0 or inf makes the
#: term collinear with S^2 or with the S^2 indicator of mu = 0).
EXPONENT_BOUNDS: tuple[float, float] = (1e-3, 1e3)
#: The paper's stopping rule for the term search.
R2_TARGET: float = 0.90


# ---------------------------------------------------------------------------------------------------
# Result container
# ---------------------------------------------------------------------------------------------------
@dataclass
class RegressionResult:
    """One regression, its diagnostics and the paper's printed version on the same rows.

    Attributes
    ----------
    name, description : str
        Short id (``"eqn10"``, ...) and what was fitted.
    rows : str
        Which dataset rows were used (e.g. ``"donev_2004, last 15 rows (from chi_S = 0.952)"``).
    n : int
        Number of rows.
    terms : list of str
        Regressor names (``"const"`` for the intercept).
    params, bse, pvalues : dict
        Coefficient, standard error and two-sided p-value per term.
    rsquared, rsquared_adj, fvalue, f_pvalue, resid_std : float
        Goodness of fit (F-test of all non-constant terms; residual std with n - p dof).
    diagnostics : dict
        Output of :func:`diagnostics`.
    paper : dict
        The paper's printed coefficients, its claimed R^2, and ``r2_on_rows`` / ``bias`` / ``rmse`` of the
        printed equation evaluated on the same rows (``bias`` = mean(pred - observed)).
    extra : dict
        Fit-specific information (profiled exponent, alternative subsets, ...).
    y, fitted, paper_pred : ndarray
        Observed values, refit predictions and printed-equation predictions, shape (n,) (not in to_dict).
    """

    name: str
    description: str
    rows: str
    n: int
    terms: list
    params: dict
    bse: dict
    pvalues: dict
    rsquared: float
    rsquared_adj: float
    fvalue: float
    f_pvalue: float
    resid_std: float
    diagnostics: dict = field(default_factory=dict)
    paper: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)
    y: np.ndarray | None = None
    fitted: np.ndarray | None = None
    paper_pred: np.ndarray | None = None
    sources: list | None = None

    def to_dict(self) -> dict:
        """JSON-ready dict (arrays omitted, NaN/inf replaced by None)."""
        d = asdict(self)
        for k in ("y", "fitted", "paper_pred", "sources"):
            d.pop(k)
        return jsonable(d)


# ---------------------------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------------------------
def r_squared(y: np.ndarray, pred: np.ndarray) -> float:
    """Coefficient of determination 1 - SS_res / SS_tot (SS_tot about the mean of ``y``).

    Parameters
    ----------
    y, pred : array, shape (n,)
    """
    y = np.asarray(y, float)
    pred = np.asarray(pred, float)
    if y.shape != pred.shape or y.size < 2:
        raise ValueError(f"y and pred must have the same shape with >= 2 entries, got {y.shape}, {pred.shape}")
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    if ss_tot == 0:
        raise ValueError("y is constant: R^2 is undefined")
    return 1.0 - float(np.sum((y - pred) ** 2)) / ss_tot


def _descriptors(df: pd.DataFrame):
    return tuple(df[c].to_numpy(float) for c in ("sphericity", "roundness", "roughness", "mu"))


def eqn13_design(S, RD, RH, mu, exponent: float = EQN13_PAPER_EXPONENT) -> np.ndarray:
    """Design matrix of eqn (13), columns in :data:`EQN13_TERMS` order.

    Parameters
    ----------
    S, RD, RH, mu : array, shape (n,)
        Sphericity, roundness, roughness, friction.
    exponent : float
        The ``c`` of ``S^2 / (1 + c mu)`` (paper: 3.025).

    Returns
    -------
    ndarray, shape (n, 8)
    """
    S, RD, RH, mu = (np.asarray(v, float) for v in (S, RD, RH, mu))
    return np.column_stack(
        [S**2, S**2 / (1 + RH), 1 / (1 + RH), S**2 / (1 + exponent * mu), S * RD * RH * mu, S, RH, np.ones_like(S)]
    )


def eqn13_predict(
    df: pd.DataFrame, coefficients: Mapping[str, float] | Sequence[float] | None = None, exponent: float | None = None
) -> np.ndarray:
    """Evaluate eqn (13) on dataset rows (numpy; the differentiable version is in :mod:`jamjax.calibration`).

    Parameters
    ----------
    df : DataFrame
        Rows with sphericity, roundness, roughness, mu.
    coefficients : mapping term -> value or sequence of 8, optional
        Default: the paper's printed coefficients.
    exponent : float, optional
        Default: the paper's 3.025.

    Returns
    -------
    ndarray, shape (n,)
        Predicted phi_J.
    """
    if coefficients is None:
        coefficients = PAPER_EQN13["coefficients"]
    b = np.array([coefficients[t] for t in EQN13_TERMS] if isinstance(coefficients, Mapping) else coefficients, float)
    if b.shape != (8,):
        raise ValueError(f"eqn (13) needs 8 coefficients, got shape {b.shape}")
    c = EQN13_PAPER_EXPONENT if exponent is None else float(exponent)
    return eqn13_design(*_descriptors(df), exponent=c) @ b


def _vif(X: np.ndarray, names: Sequence[str]) -> dict:
    """VIF_j = 1 / (1 - R^2_j), R^2_j from regressing column j on the other non-constant columns + intercept."""
    keep = [i for i, nme in enumerate(names) if nme != "const"]
    out = {}
    for j in keep:
        others = [i for i in keep if i != j]
        A = np.column_stack([np.ones(len(X))] + [X[:, i] for i in others])
        coef, *_ = np.linalg.lstsq(A, X[:, j], rcond=None)
        resid = X[:, j] - A @ coef
        ss_tot = float(np.sum((X[:, j] - X[:, j].mean()) ** 2))
        ss_res = float(np.sum(resid**2))
        out[names[j]] = float("inf") if ss_res <= 1e-14 * max(ss_tot, 1e-300) else ss_tot / ss_res
    return out


def _safe(fn: Callable[[], dict]) -> dict:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return fn()
    except Exception as exc:  # a test that cannot run on these data is reported, not hidden
        return {"error": f"{type(exc).__name__}: {exc}"}


def diagnostics(res, names: Sequence[str]) -> dict:
    """The regression diagnostics the paper lists, for a fitted statsmodels OLS result.

    Parameters
    ----------
    res : statsmodels RegressionResults
        OLS fit whose exog contains a constant column named ``"const"`` in ``names``.
    names : sequence of str
        Column names of ``res.model.exog``.

    Returns
    -------
    dict
        ``linearity``: Harvey-Collier t test and rainbow F test (H0: linear specification adequate);
        ``multicollinearity``: VIF per non-constant term and the condition number;
        ``normality``: Jarque-Bera and Shapiro-Wilk on residuals (H0: normal);
        ``autocorrelation``: Durbin-Watson statistic (in table order; ~2 means none);
        ``homoscedasticity``: Breusch-Pagan (Koenker) LM test (H0: constant variance).
        A test that cannot be computed on these rows is reported as ``{"error": ...}``.
    """
    from scipy import stats as sps
    from statsmodels.stats import diagnostic as smd
    from statsmodels.stats.stattools import durbin_watson, jarque_bera

    resid = np.asarray(res.resid)
    X = np.asarray(res.model.exog)
    out: dict = {"linearity": {}, "normality": {}}

    # Harvey-Collier uses recursive residuals with rows ordered by fitted value (curvature along the fit);
    # the first ``skip`` rows must have full rank, and the dataset repeats descriptor rows, so skip is the
    # smallest count >= p that does.
    order = np.argsort(np.asarray(res.fittedvalues), kind="stable")
    p = X.shape[1]
    skip = next((k for k in range(p, len(X) - 1) if np.linalg.matrix_rank(X[order[:k]]) == p), None)

    def hc():
        if skip is None:
            raise ValueError("no initial block of rows has full rank")
        # statsmodels' linear_harvey_collier slices the recursive residuals at [3:] whatever ``skip`` is
        # (0.15), so the t test on the n - skip recursive residuals is done here.
        rr = smd.recursive_olsresiduals(res, skip=skip, order_by=order)[3][skip:]
        r = sps.ttest_1samp(rr, 0.0)
        return {
            "statistic": float(r.statistic),
            "pvalue": float(r.pvalue),
            "order": "fitted value",
            "skip": int(skip),
            "n_recursive": int(len(rr)),
        }

    def rainbow():
        f, pv = smd.linear_rainbow(res)
        return {"statistic": float(f), "pvalue": float(pv), "order": "table order (middle 50 % of rows)"}

    def jb():
        s, p, skew, kurt = jarque_bera(resid)
        return {"statistic": float(s), "pvalue": float(p), "skew": float(skew), "kurtosis": float(kurt)}

    def shapiro():
        s, p = sps.shapiro(resid)
        return {"statistic": float(s), "pvalue": float(p)}

    def bp():
        lm, lmp, f, fp = smd.het_breuschpagan(resid, X)
        return {"lm": float(lm), "pvalue": float(lmp), "f": float(f), "f_pvalue": float(fp)}

    out["linearity"]["harvey_collier"] = _safe(hc)
    out["linearity"]["rainbow"] = _safe(rainbow)
    out["multicollinearity"] = {
        "vif": _safe(lambda: _vif(X, list(names))),
        "condition_number": float(np.linalg.cond(X)),
    }
    out["normality"]["jarque_bera"] = _safe(jb)
    out["normality"]["shapiro_wilk"] = _safe(shapiro)
    out["autocorrelation"] = {"durbin_watson": float(durbin_watson(resid)), "order": "table order"}
    out["homoscedasticity"] = {"breusch_pagan": _safe(bp)}
    return out


def descriptor_collinearity(df: pd.DataFrame | None = None) -> dict:
    """Correlation matrix and VIFs of the four raw predictors (S, RD, RH, mu) on the given rows.

    This is the check the paper's text describes ("chi_S and chi_RD moderately correlated").

    Returns
    -------
    dict with ``vif`` (per descriptor) and ``correlation`` (nested dict, Pearson r).
    """
    df = load_dataset() if df is None else df
    names = ["S", "RD", "RH", "mu"]
    X = np.column_stack(_descriptors(df))
    corr = np.corrcoef(X, rowvar=False)
    return {
        "vif": _vif(X, names),
        "correlation": {a: {b: float(corr[i, j]) for j, b in enumerate(names)} for i, a in enumerate(names)},
    }


def _ols(y: np.ndarray, X: np.ndarray, names: Sequence[str]):
    import statsmodels.api as sm

    if np.linalg.matrix_rank(X) < X.shape[1]:
        raise ValueError(f"design matrix with terms {list(names)} is rank deficient on these rows")
    return sm.OLS(y, X).fit()


def _result_from_ols(
    name, description, rows, res, names, y, paper_coefs=None, paper_pred=None, r2_claimed=None, sources=None, **extra
) -> RegressionResult:
    names = list(names)
    paper = {}
    if paper_pred is not None:
        paper = {
            "coefficients": dict(paper_coefs),
            "r2_claimed": r2_claimed,
            "r2_on_rows": r_squared(y, paper_pred),
            "bias": float(np.mean(paper_pred - y)),
            "rmse": float(np.sqrt(np.mean((paper_pred - y) ** 2))),
        }
    has_const = "const" in names
    return RegressionResult(
        name=name,
        description=description,
        rows=rows,
        n=int(len(y)),
        terms=names,
        params=dict(zip(names, map(float, res.params))),
        bse=dict(zip(names, map(float, res.bse))),
        pvalues=dict(zip(names, map(float, res.pvalues))),
        rsquared=float(res.rsquared),
        rsquared_adj=float(res.rsquared_adj),
        fvalue=float(res.fvalue) if has_const else float("nan"),
        f_pvalue=float(res.f_pvalue) if has_const else float("nan"),
        resid_std=float(np.sqrt(res.scale)),
        diagnostics=diagnostics(res, names),
        paper=paper,
        extra=dict(extra),
        y=np.asarray(y, float),
        fitted=np.asarray(res.fittedvalues, float),
        paper_pred=None if paper_pred is None else np.asarray(paper_pred, float),
        sources=sources,
    )


# ---------------------------------------------------------------------------------------------------
# eqns (10), (11): polynomials on the Donev ellipsoids
# ---------------------------------------------------------------------------------------------------
def fit_polynomial(x: np.ndarray, y: np.ndarray, degree: int, var: str = "x"):
    """OLS polynomial fit of ``y`` on ``x`` (statsmodels).

    Parameters
    ----------
    x, y : array, shape (n,)
    degree : int, >= 1 and < n - 1
    var : str
        Variable name used for the term labels (``"S^2"``, ``"S"``, ``"const"``).

    Returns
    -------
    (results, names, X)
        statsmodels result, term names (highest power first) and the (n, degree + 1) design.
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if int(degree) != degree or degree < 1 or degree >= len(x) - 1:
        raise ValueError(f"degree must be an integer in [1, n - 2] = [1, {len(x) - 2}], got {degree}")
    X = np.vander(x, degree + 1)
    names = [f"{var}^{k}" if k > 1 else var for k in range(degree, 0, -1)] + ["const"]
    return _ols(y, X, names), names, X


def _fit_donev_poly(name, var, col, degree, paper_spec, df, subset) -> RegressionResult:
    rows = donev_rows(df, subset)
    x = rows[col].to_numpy(float)
    y = rows["phi_j"].to_numpy(float)
    res, names, X = fit_polynomial(x, y, degree, var)
    pc = paper_spec["coefficients"]
    paper_pred = X @ np.array([pc[n] for n in names])
    desc = {
        "all": "all 21 Donev 2004 rows (smooth frictionless ellipsoids)",
        "paper": f"last {len(rows)} Donev 2004 rows, from the one with chi_S = 0.952 on (table order)",
    }[subset]
    return _result_from_ols(
        name,
        f"phi_J = polynomial of degree {degree} in {var} ({col})",
        desc,
        res,
        names,
        y,
        pc,
        paper_pred,
        paper_spec["r2_claimed"],
        sources=list(rows["source"]),
        subset=subset,
        x=x.tolist(),
    )


def fit_eqn10(df: pd.DataFrame | None = None, subset: str = "paper") -> RegressionResult:
    """eqn (10): quadratic in chi_S on the Donev rows.

    Parameters
    ----------
    df : DataFrame, optional
        Dataset (default shipped).
    subset : {"paper", "all"}
        ``"paper"``: the last 15 Donev rows (from chi_S = 0.952), the subset the printed coefficients
        fit; ``"all"``: all 21 rows (docs/reports/calibration.md compares the two).
    """
    return _fit_donev_poly("eqn10", "S", "sphericity", 2, PAPER_EQN10, load_dataset() if df is None else df, subset)


def fit_eqn11(df: pd.DataFrame | None = None, subset: str = "all") -> RegressionResult:
    """eqn (11): quartic in chi_RD on the Donev rows (``subset`` as in :func:`fit_eqn10`).

    Neither subset reproduces the paper's stated R^2 = 0.752 with the printed coefficients
    (they give ~0.52 on all 21 rows and ~0.61 on the last 15).
    """
    return _fit_donev_poly("eqn11", "RD", "roundness", 4, PAPER_EQN11, load_dataset() if df is None else df, subset)


# ---------------------------------------------------------------------------------------------------
# eqn (12): normalised master curve
# ---------------------------------------------------------------------------------------------------
def _master(mu, mu_star, alpha):
    return 1.0 / (1.0 + (np.asarray(mu, float) / mu_star) ** alpha)


def master_curve_data(
    df: pd.DataFrame | None = None,
    grain_types: Sequence[str] = ("regular_rough", "regular_smooth"),
    mu_star: float = PAPER_EQN12["yuan"]["mu_star"],
    alpha: float = PAPER_EQN12["yuan"]["alpha"],
    mu_ref: float = PAPER_EQN12["mu_ref"],
) -> pd.DataFrame:
    """Normalised jamming fraction of eqn (12) for this work's BPM grain types.

    For each (grain_type, d_sp) with rows at mu = 0 and mu = ``mu_ref``, phi_J(mu = inf) is obtained by
    inverting eqn (12) at ``mu_ref`` with Yuan's (mu*, alpha):
    ``phi_inf = (phi(mu_ref) - f phi(0)) / (1 - f)``, ``f = 1 / (1 + (mu_ref/mu*)^alpha)``, then
    ``phi_tilde = (phi - phi_inf) / (phi(0) - phi_inf)`` for every mu of that grain type. Grain types
    without both rows are skipped (regular rough d_sp = 0.167 has no mu = 0.4 row; several smooth ones
    only mu = 0). Note the construction: phi_tilde = 1 at mu = 0 and = f at mu = mu_ref *by definition*,
    so only the intermediate mu (0.2) carry information for a refit.

    Parameters
    ----------
    df : DataFrame, optional
    grain_types : sequence of str
        ``this_work`` grain types to use (the paper's Fig. 16: regular rough and smooth).
    mu_star, alpha, mu_ref : float
        Yuan et al.'s parameters and the reference friction (paper: 0.1635, 1.07, 0.4).

    Returns
    -------
    DataFrame with grain_type, d_sp, mu, phi_j, phi0, phi_inf, phi_tilde.
    """
    df = load_dataset() if df is None else df
    if mu_star <= 0 or alpha <= 0 or mu_ref <= 0:
        raise ValueError("mu_star, alpha and mu_ref must be > 0")
    f = float(_master(mu_ref, mu_star, alpha))
    tw = df[(df["source"] == "this_work") & df["grain_type"].isin(list(grain_types))]
    out = []
    for (gt, dsp), g in tw.groupby(["grain_type", "d_sp"], sort=False):
        g0 = g[np.isclose(g["mu"], 0.0)]
        gr = g[np.isclose(g["mu"], mu_ref)]
        if len(g0) != 1 or len(gr) != 1:
            continue
        phi0 = float(g0["phi_j"].iloc[0])
        phi_inf = (float(gr["phi_j"].iloc[0]) - f * phi0) / (1 - f)
        for _, r in g.iterrows():
            out.append(
                {
                    "grain_type": gt,
                    "d_sp": dsp,
                    "mu": r["mu"],
                    "phi_j": r["phi_j"],
                    "phi0": phi0,
                    "phi_inf": phi_inf,
                    "phi_tilde": (r["phi_j"] - phi_inf) / (phi0 - phi_inf),
                }
            )
    if not out:
        raise ValueError(f"no grain type in {list(grain_types)} has rows at both mu = 0 and mu = {mu_ref}")
    return pd.DataFrame(out)


def fit_eqn12(df: pd.DataFrame | None = None, grain_types: Sequence[str] = ("regular_rough", "regular_smooth")) -> dict:
    """eqn (12): fit phi_tilde = 1 / (1 + (mu/mu*)^alpha) to this work's BPM data (Fig. 16).

    Two fits of (mu*, alpha) on :func:`master_curve_data`:

    * ``nonlinear``: ``scipy.optimize.least_squares`` on all rows (mu = 0 rows have zero residual by
      construction), standard errors from the Jacobian;
    * ``linearised``: statsmodels OLS of log(1/phi_tilde - 1) on log(mu) over mu > 0 rows
      (slope = alpha, intercept = -alpha log mu*), with the diagnostics.

    Returns
    -------
    dict with ``data`` (records), ``phi_inf`` per grain type, ``nonlinear``, ``linearised``
    (a :class:`RegressionResult` as dict), ``paper`` (Yuan's and the paper's stated parameters, and the
    R^2 of both curves on these phi_tilde).
    """
    from scipy.optimize import least_squares

    data = master_curve_data(df, grain_types)
    mu = data["mu"].to_numpy(float)
    pt = data["phi_tilde"].to_numpy(float)

    def resid(p):
        return _master(mu, np.exp(p[0]), p[1]) - pt

    sol = least_squares(
        resid,
        x0=[np.log(PAPER_EQN12["yuan"]["mu_star"]), PAPER_EQN12["yuan"]["alpha"]],
        bounds=([np.log(1e-4), 0.05], [np.log(1e3), 10.0]),
    )
    n, p = len(pt), 2
    s2 = float(np.sum(sol.fun**2)) / max(n - p, 1)
    cov_log = s2 * np.linalg.pinv(sol.jac.T @ sol.jac)
    ms, al = float(np.exp(sol.x[0])), float(sol.x[1])
    nonlinear = {
        "mu_star": ms,
        "mu_star_se": ms * float(np.sqrt(cov_log[0, 0])),
        "alpha": al,
        "alpha_se": float(np.sqrt(cov_log[1, 1])),
        "r2": r_squared(pt, _master(mu, ms, al)),
        "n": n,
        "converged": bool(sol.success),
    }
    pos = (mu > 0) & (pt > 0) & (pt < 1)
    if pos.sum() < 4:
        raise ValueError("too few rows with mu > 0 and 0 < phi_tilde < 1 for the linearised fit")
    yl = np.log(1 / pt[pos] - 1)
    res, names, X = fit_polynomial(np.log(mu[pos]), yl, 1, "log_mu")
    lin = _result_from_ols(
        "eqn12_linearised",
        "log(1/phi_tilde - 1) = alpha log(mu) - alpha log(mu*)",
        f"this_work {list(grain_types)} rows with mu > 0",
        res,
        names,
        yl,
    )
    a_lin = lin.params["log_mu"]
    lin_d = lin.to_dict()
    lin_d["mu_star"] = float(np.exp(-lin.params["const"] / a_lin))
    lin_d["alpha"] = float(a_lin)
    yuan, pf = PAPER_EQN12["yuan"], PAPER_EQN12["paper_fit"]
    paper = {
        "yuan": dict(yuan),
        "paper_fit": dict(pf),
        "r2_yuan_curve": r_squared(pt, _master(mu, yuan["mu_star"], yuan["alpha"])),
        "r2_paper_fit_curve": r_squared(pt, _master(mu, pf["mu_star"], pf["alpha"])),
    }
    phi_inf = data.groupby(["grain_type", "d_sp"], sort=False)["phi_inf"].first()
    return jsonable(
        {
            "grain_types": list(grain_types),
            "data": data.to_dict("records"),
            "phi_inf": [{"grain_type": k[0], "d_sp": k[1], "phi_inf": v} for k, v in phi_inf.items()],
            "nonlinear": nonlinear,
            "linearised": lin_d,
            "paper": paper,
        }
    )


# ---------------------------------------------------------------------------------------------------
# eqn (13)
# ---------------------------------------------------------------------------------------------------
def _rss_at(y, S, RD, RH, mu, c):
    X = eqn13_design(S, RD, RH, mu, c)
    b, *_ = np.linalg.lstsq(X, y, rcond=None)
    r = y - X @ b
    return float(r @ r)


def fit_eqn13(
    df: pd.DataFrame | None = None, exponent: float | str = "profile", grid_points: int = 81
) -> RegressionResult:
    """eqn (13): the paper's 8 terms refitted by OLS, with the exponent c fixed or profiled.

    Parameters
    ----------
    df : DataFrame, optional
        Dataset (default: the shipped 71 rows; extra rows may be appended).
    exponent : float or "profile"
        A positive float fixes c (the paper prints 3.025). ``"profile"`` fits it: RSS(c) with the other
        coefficients OLS, minimised over :data:`EXPONENT_BOUNDS` by a ``grid_points`` log grid followed by
        bounded Brent minimisation (in log c) around the best grid point.
    grid_points : int
        Size of the log grid for the profile (>= 5).

    Returns
    -------
    RegressionResult
        ``params``/``bse``/``pvalues`` are the OLS ones at the chosen c (conditional on c). ``extra`` holds
        ``exponent``; for the profile also ``exponent_se`` and ``cov_full`` (9x9 covariance of the 8
        coefficients + c from the nonlinear least-squares Jacobian, dof n - 9), ``bse_full``, ``pvalues_full``,
        ``exponent_ci95_profile`` (F-based profile interval) and ``profile`` (grid of c and R^2).
    """
    from scipy import stats as sps
    from scipy.optimize import brentq, minimize_scalar

    df = load_dataset() if df is None else df
    S, RD, RH, mu = _descriptors(df)
    y = df["phi_j"].to_numpy(float)
    n = len(y)
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    extra: dict = {}
    if isinstance(exponent, str):
        if exponent != "profile":
            raise ValueError(f"exponent must be a positive number or 'profile', got {exponent!r}")
        if grid_points < 5:
            raise ValueError("grid_points must be >= 5")
        lo, hi = np.log(EXPONENT_BOUNDS[0]), np.log(EXPONENT_BOUNDS[1])
        grid = np.linspace(lo, hi, int(grid_points))
        rss = np.array([_rss_at(y, S, RD, RH, mu, np.exp(g)) for g in grid])
        k = int(np.argmin(rss))
        a, b = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        opt = minimize_scalar(
            lambda g: _rss_at(y, S, RD, RH, mu, np.exp(g)), bounds=(a, b), method="bounded", options={"xatol": 1e-10}
        )
        c = float(np.exp(opt.x))
        if k in (0, len(grid) - 1):
            extra["warning"] = f"exponent at the edge of the search interval {EXPONENT_BOUNDS}"
        rss_min = float(opt.fun)
        # full nonlinear LS covariance (8 coefficients + c)
        X = eqn13_design(S, RD, RH, mu, c)
        beta, *_ = np.linalg.lstsq(X, y, rcond=None)
        dcol = -beta[3] * S**2 * mu / (1 + c * mu) ** 2
        J = np.column_stack([X, dcol])
        dof = n - 9
        s2 = rss_min / dof
        cov = s2 * np.linalg.inv(J.T @ J)
        se = np.sqrt(np.diag(cov))
        theta = np.append(beta, c)
        tvals = theta / se
        pfull = 2 * sps.t.sf(np.abs(tvals), dof)
        # profile-likelihood interval: RSS(c) <= RSS_min (1 + F_{0.95}(1, dof) / dof)
        thr = rss_min * (1 + sps.f.ppf(0.95, 1, dof) / dof)
        prof = lambda g: _rss_at(y, S, RD, RH, mu, np.exp(g)) - thr  # noqa: E731
        g_opt = float(opt.x)
        ends = []
        for g_end in (lo, hi):  # profile is unimodal on the grid around the optimum: bracket each side
            side = grid[grid < g_opt] if g_end == lo else grid[grid > g_opt]
            side = side[::-1] if g_end == lo else side
            out_pts = [g for g in side if prof(g) > 0]
            ends.append(brentq(prof, g_opt, out_pts[0], xtol=1e-10) if out_pts else g_end)
        ci = [float(np.exp(ends[0])), float(np.exp(ends[1]))]
        names9 = list(EQN13_TERMS) + ["c"]
        extra.update(
            {
                "exponent": c,
                "exponent_fitted": True,
                "exponent_se": float(se[-1]),
                "cov_full": cov.tolist(),
                "cov_full_terms": names9,
                "bse_full": dict(zip(names9, map(float, se))),
                "pvalues_full": dict(zip(names9, map(float, pfull))),
                "exponent_ci95_profile": ci,
                "exponent_ci95_profile_open": [bool(ends[0] == lo), bool(ends[1] == hi)],
                "profile": {"c": np.exp(grid).tolist(), "r2": (1 - rss / ss_tot).tolist()},
                "dof_full": dof,
            }
        )
        desc = "eqn (13): 8 terms OLS with the exponent c profiled (fitted)"
    else:
        c = float(exponent)
        if not (math.isfinite(c) and c > 0):
            raise ValueError(f"exponent must be a finite positive number, got {exponent!r}")
        extra.update({"exponent": c, "exponent_fitted": False})
        desc = f"eqn (13): 8 terms OLS with the exponent fixed at c = {c:g}"
    X = eqn13_design(S, RD, RH, mu, c)
    res = _ols(y, X, EQN13_TERMS)
    extra["cov"] = np.asarray(res.cov_params()).tolist()
    extra["descriptor_collinearity"] = descriptor_collinearity(df)
    pc = PAPER_EQN13["coefficients"]
    paper_pred = eqn13_predict(df)
    out = _result_from_ols(
        "eqn13",
        desc,
        f"all {n} rows of the augmented dataset",
        res,
        EQN13_TERMS,
        y,
        pc,
        paper_pred,
        PAPER_EQN13["r2_claimed"],
        sources=list(df["source"]),
        **extra,
    )
    out.paper["exponent"] = PAPER_EQN13["exponent"]
    out.paper["p_claimed"] = PAPER_EQN13["p_claimed"]
    return out


# ---------------------------------------------------------------------------------------------------
# Term search
# ---------------------------------------------------------------------------------------------------
#: Yuan's master curve as a candidate term (mu* = 0.1635, alpha = 1.07).
def _yuan(mu):
    return 1 / (1 + (mu / 0.1635) ** 1.07)


def candidate_terms() -> dict[str, Callable[[pd.DataFrame], np.ndarray]]:
    """The documented candidate set of the term search (31 terms).

    * atoms (7): S, S^2, RD, RH, mu, 1/(1+mu), 1/(1+RH) — the paper's eqn (10) terms and the terms it says it
      "incorporated" (1/(1+mu), 1/(1+RH), first order mu and RH);
    * further single-variable terms (5): RD^2, RH^2, mu^2, exp(-mu), Yuan's 1/(1+(mu/0.1635)^1.07);
    * pairwise products of atoms of different variables (18), e.g. S^2/(1+RH), S^2/(1+mu), RH*mu;
    * the four-way product S*RD*RH*mu (1).

    With c = 1 the paper's eqn (13) is a subset of these terms. Order is fixed (ties in the search go
    to the earlier term), so the search is deterministic.

    Returns
    -------
    dict name -> function(DataFrame) -> ndarray of shape (n,)
    """
    col = {"S": "sphericity", "RD": "roundness", "RH": "roughness", "mu": "mu"}
    g = lambda k: lambda d: d[col[k]].to_numpy(float)  # noqa: E731
    atoms = {
        "S": ("S", g("S")),
        "S^2": ("S", lambda d: g("S")(d) ** 2),
        "RD": ("RD", g("RD")),
        "RH": ("RH", g("RH")),
        "mu": ("mu", g("mu")),
        "1/(1+mu)": ("mu", lambda d: 1 / (1 + g("mu")(d))),
        "1/(1+RH)": ("RH", lambda d: 1 / (1 + g("RH")(d))),
    }
    terms: dict = {k: f for k, (_, f) in atoms.items()}
    terms.update(
        {
            "RD^2": lambda d: g("RD")(d) ** 2,
            "RH^2": lambda d: g("RH")(d) ** 2,
            "mu^2": lambda d: g("mu")(d) ** 2,
            "exp(-mu)": lambda d: np.exp(-g("mu")(d)),
            "yuan(mu)": lambda d: _yuan(g("mu")(d)),
        }
    )
    keys = list(atoms)
    for i, a in enumerate(keys):
        for b in keys[i + 1 :]:
            (va, fa), (vb, fb) = atoms[a], atoms[b]
            if va == vb:
                continue
            name = f"{a}*{b}"
            if b.startswith("1/"):
                name = f"{a}/{b[2:]}"
            terms[name] = (lambda fa, fb: lambda d: fa(d) * fb(d))(fa, fb)  # noqa: B023  (bound by the outer lambda)
    terms["S*RD*RH*mu"] = lambda d: g("S")(d) * g("RD")(d) * g("RH")(d) * g("mu")(d)
    return terms


def _batched_r2(y: np.ndarray, Xs: np.ndarray) -> np.ndarray:
    """R^2 of OLS of y on each design in Xs (m, n, p) via batched QR; rank-deficient designs -> -inf."""
    Q, R = np.linalg.qr(Xs)
    d = np.abs(np.diagonal(R, axis1=1, axis2=2))
    scale = np.max(np.abs(Xs), axis=(1, 2))[:, None]
    ok = np.all(d > 1e-10 * scale * np.sqrt(Xs.shape[1]), axis=1)
    qty = np.einsum("mnp,n->mp", Q, y)
    resid = y[None, :] - np.einsum("mnp,mp->mn", Q, qty)
    ss_tot = np.sum((y - y.mean()) ** 2)
    r2 = 1 - np.sum(resid**2, axis=1) / ss_tot
    return np.where(ok, r2, -np.inf)


def term_search(
    df: pd.DataFrame | None = None,
    candidates: Mapping[str, Callable] | None = None,
    start: Sequence[str] = ("S", "S^2"),
    target_r2: float = R2_TARGET,
    max_terms: int = 12,
    exhaustive_max_fits: int = 250_000,
    chunk: int = 20_000,
) -> dict:
    """Reproducible version of the paper's "add and combine terms until R^2 >= 0.90" procedure.

    1. Greedy forward selection: start from ``start`` + intercept (the paper starts from eqn (10)'s
       quadratic in chi_S); at each step add the candidate giving the largest R^2 (ties: first in
       candidate order; rank-deficient designs skipped) until R^2 >= ``target_r2`` or ``max_terms``.
    2. Exhaustive check of "fewest terms": for k = 1, 2, ... added candidates, fit *every* combination
       (batched QR) and stop at the first k where any reaches the target, as long as the number of fits
       stays within ``exhaustive_max_fits``.

    Term counts include the intercept, as the paper's "8-term" eqn (13) does.

    Parameters
    ----------
    df : DataFrame, optional
    candidates : mapping name -> f(DataFrame) -> (n,), optional
        Default :func:`candidate_terms`.
    start : sequence of str
        Terms always included (must be keys of ``candidates``).
    target_r2 : float in (0, 1)
    max_terms : int
        Greedy stops at this many terms (intercept included).
    exhaustive_max_fits : int
        Budget of the exhaustive check.
    chunk : int
        Designs per batched QR.

    Returns
    -------
    dict with ``greedy`` (path of steps: term, n_terms, r2, r2_adj; ``terms``, ``reached``), ``exhaustive``
    (``k_checked``, ``fewest_terms`` or None, ``best`` per k with its R^2, ``n_reaching`` at the final k),
    ``final_fit`` (the greedy model's OLS RegressionResult as dict), ``candidates`` (names), settings.
    """
    from math import comb

    df = load_dataset() if df is None else df
    cands = dict(candidate_terms() if candidates is None else candidates)
    if not 0 < target_r2 < 1:
        raise ValueError(f"target_r2 must lie in (0, 1), got {target_r2}")
    missing = [s for s in start if s not in cands]
    if missing:
        raise ValueError(f"start terms {missing} are not in the candidate set")
    y = df["phi_j"].to_numpy(float)
    n = len(y)
    cols = {k: np.asarray(f(df), float) for k, f in cands.items()}
    bad = [k for k, v in cols.items() if v.shape != (n,) or not np.all(np.isfinite(v))]
    if bad:
        raise ValueError(f"candidate terms {bad} are not finite arrays of shape ({n},) on these rows")
    names = list(cands)
    pool = [k for k in names if k not in start]
    base = [np.ones(n)] + [cols[s] for s in start]

    def r2_adj(r2, p):
        return 1 - (1 - r2) * (n - 1) / (n - p)

    # 1. greedy
    chosen = list(start)
    r2_now = float(_batched_r2(y, np.stack([np.column_stack(base)]))[0])
    path = [
        {
            "step": 0,
            "added": None,
            "terms": ["const"] + chosen,
            "n_terms": len(chosen) + 1,
            "r2": r2_now,
            "r2_adj": r2_adj(r2_now, len(chosen) + 1),
        }
    ]
    while r2_now < target_r2 and len(chosen) + 1 < max_terms:
        rest = [k for k in pool if k not in chosen]
        if not rest:
            break
        cur = [np.ones(n)] + [cols[s] for s in chosen]
        Xs = np.stack([np.column_stack(cur + [cols[k]]) for k in rest])
        r2s = _batched_r2(y, Xs)
        j = int(np.argmax(r2s))  # argmax returns the first maximum: ties go to candidate order
        if not np.isfinite(r2s[j]):
            break
        chosen.append(rest[j])
        r2_now = float(r2s[j])
        path.append(
            {
                "step": len(path),
                "added": rest[j],
                "terms": ["const"] + chosen,
                "n_terms": len(chosen) + 1,
                "r2": r2_now,
                "r2_adj": r2_adj(r2_now, len(chosen) + 1),
            }
        )
    greedy = {
        "path": path,
        "terms": ["const"] + chosen,
        "n_terms": len(chosen) + 1,
        "r2": r2_now,
        "reached": bool(r2_now >= target_r2),
    }

    # 2. exhaustive
    ex = {"k_checked": 0, "fewest_terms": None, "best": [], "n_reaching": 0, "budget": exhaustive_max_fits}
    fits = 0
    k_max = len(chosen) - len(start) if greedy["reached"] else max_terms - 1 - len(start)
    for k in range(1, k_max + 1):
        m = comb(len(pool), k)
        if fits + m > exhaustive_max_fits:
            ex["stopped"] = f"k = {k} needs {m} fits, over the remaining budget"
            break
        fits += m
        best_r2, best_combo, n_reach = -np.inf, None, 0
        combos = itertools.combinations(range(len(pool)), k)
        while True:
            block = list(itertools.islice(combos, chunk))
            if not block:
                break
            Xs = np.empty((len(block), n, len(base) + k))
            Xs[:, :, : len(base)] = np.column_stack(base)[None]
            P = np.stack([cols[k_] for k_ in pool], axis=1)  # (n, len(pool))
            idx = np.array(block)
            Xs[:, :, len(base) :] = np.transpose(P[:, idx], (1, 0, 2))
            r2s = _batched_r2(y, Xs)
            n_reach += int(np.sum(r2s >= target_r2))
            j = int(np.argmax(r2s))
            if r2s[j] > best_r2:
                best_r2, best_combo = float(r2s[j]), [pool[i] for i in block[j]]
        ex["k_checked"] = k
        ex["best"].append({"n_terms": len(base) + k, "terms": ["const"] + list(start) + best_combo, "r2": best_r2})
        if best_r2 >= target_r2:
            ex["fewest_terms"] = len(base) + k
            ex["n_reaching"] = n_reach
            break
    ex["fits"] = fits

    X = np.column_stack([np.ones(n)] + [cols[s] for s in chosen])
    res = _ols(y, X, ["const"] + chosen)
    final = _result_from_ols(
        "term_search", "greedy forward selection result", f"all {n} rows", res, ["const"] + chosen, y
    ).to_dict()
    return jsonable(
        {
            "candidates": names,
            "start": list(start),
            "target_r2": target_r2,
            "greedy": greedy,
            "exhaustive": ex,
            "final_fit": final,
        }
    )


# ---------------------------------------------------------------------------------------------------
# Whole report
# ---------------------------------------------------------------------------------------------------
def regression_report(df: pd.DataFrame | None = None, term_search_budget: int = 250_000) -> dict:
    """All Section 7 regressions on ``df`` (default shipped data) as one JSON-ready dict.

    Returns
    -------
    dict with ``eqn10`` / ``eqn11`` (each {"paper": ..., "all": ...} for both Donev subsets), ``eqn12``,
    ``eqn13_fixed`` (c = 3.025), ``eqn13_profile`` (c fitted), ``term_search``, ``n_rows``.
    """
    df = load_dataset() if df is None else df
    return {
        "n_rows": int(len(df)),
        "eqn10": {s: fit_eqn10(df, s).to_dict() for s in ("paper", "all")},
        "eqn11": {s: fit_eqn11(df, s).to_dict() for s in ("paper", "all")},
        "eqn12": fit_eqn12(df),
        "eqn13_fixed": fit_eqn13(df, EQN13_PAPER_EXPONENT).to_dict(),
        "eqn13_profile": fit_eqn13(df, "profile").to_dict(),
        "term_search": term_search(df, exhaustive_max_fits=term_search_budget),
    }
