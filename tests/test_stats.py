"""The dataset loader and the Section 7 regressions (jamjax.calibration.dataset and .regression)."""

from __future__ import annotations

import os

import numpy as np
import pandas as pd
import pytest

from jamjax.calibration import dataset as ds
from jamjax.calibration import regression as st


@pytest.fixture(scope="module")
def df():
    return ds.load_dataset()


# ------------------------------------------------------------------ dataset
def test_loader_has_71_rows_and_the_documented_columns(df):
    assert len(df) == 71
    assert tuple(df.columns) == ds.COLUMNS
    counts = df["source"].value_counts().to_dict()
    assert counts == {"this_work": 36, "donev_2004": 21, "silbert_2010": 7, "clemmer_2024": 5, "farrell_2010": 2}
    assert str(df["n_realizations"].dtype) == "Int64"
    assert df["d_sp"].isna().sum() == 71 - 35 - 2  # 35 BPM rows of this work + 2 Clemmer BPM spheres
    sand = df[df["grain_type"] == "silica_sand_experiment"].iloc[0]
    assert (sand["mu"], sand["phi_j"]) == (0.138, 0.591)


def test_donev_subsets(df):
    assert len(ds.donev_rows(df, "all")) == 21
    sub = ds.donev_rows(df, "paper")
    assert len(sub) == 15 and sub["sphericity"].iloc[0] == 0.952
    with pytest.raises(ValueError, match="subset"):
        ds.donev_rows(df, "first")


def _row(**kw):
    r = {
        "source": "jamjax",
        "grain_type": "test",
        "sphericity": 0.9,
        "roundness": 0.8,
        "roughness": 0.03,
        "mu": 0.2,
        "phi_j": 0.55,
    }
    r.update(kw)
    return r


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"mu": -0.1}, "mu"),
        ({"sphericity": 1.2}, "sphericity"),
        ({"phi_j": float("nan")}, "phi_j"),
        ({"roughness": -1e-3}, "roughness"),
        ({"phi_j": "abc"}, "not a number"),
        ({"source": " "}, "empty label"),
        ({"n_realizations": 2.5}, "n_realizations"),
        ({"d_sp": 0.0}, "d_sp"),
        ({"mu": float("inf")}, "mu"),
    ],
)
def test_validate_rejects_bad_rows(bad, match):
    with pytest.raises(ValueError, match=match):
        ds.validate_rows(_row(**bad))


def test_validate_rejects_missing_and_unknown_columns():
    r = _row()
    del r["mu"]
    with pytest.raises(ValueError, match="missing required"):
        ds.validate_rows(r)
    with pytest.raises(ValueError, match="unknown column"):
        ds.validate_rows(_row(friction=0.3))


def test_append_rows_in_memory(df):
    out = ds.append_rows([_row(), _row(mu=0.4, phi_j=0.52, n_realizations=3)], base=df)
    assert len(out) == 73 and len(df) == 71
    assert out["n_realizations"].iloc[-1] == 3 and pd.isna(out["n_realizations"].iloc[-2])
    pd.testing.assert_frame_equal(out.iloc[:71], df)


def test_append_to_csv_round_trip_and_atomicity(tmp_path, monkeypatch):
    p = tmp_path / "extra.csv"
    ds.append_to_csv(_row(), p)
    ds.append_to_csv([_row(mu=0.4, phi_j=0.5, d_sp=0.1, phi_j_std=0.01)], p)
    full = ds.load_dataset(extra=p)
    assert len(full) == 73
    assert full["mu"].iloc[-2:].tolist() == [0.2, 0.4] and full["d_sp"].iloc[-1] == 0.1
    assert [f.name for f in tmp_path.iterdir()] == ["extra.csv"]  # no temp file left over
    before = p.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        ds.append_to_csv(_row(), p)
    assert p.read_bytes() == before  # failed append leaves the old file intact
    assert [f.name for f in tmp_path.iterdir()] == ["extra.csv"]
    with pytest.raises(ValueError, match="does not exist"):
        ds.load_dataset(extra=tmp_path / "nope.csv")


# ------------------------------------------------------------------ helpers
def test_r_squared_analytic():
    y = np.array([1.0, 2.0, 4.0])
    assert st.r_squared(y, y) == 1.0
    assert st.r_squared(y, np.full(3, y.mean())) == pytest.approx(0.0)
    with pytest.raises(ValueError, match="constant"):
        st.r_squared(np.ones(3), np.ones(3))


def test_vif_orthogonal_and_collinear():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 2))
    x -= x.mean(0)
    q, _ = np.linalg.qr(x)
    X = np.column_stack([np.ones(200), q])
    vif = st._vif(X, ["const", "a", "b"])
    assert vif["a"] == pytest.approx(1.0) and vif["b"] == pytest.approx(1.0)
    X2 = np.column_stack([np.ones(200), x[:, 0], x[:, 0] + 1e-3 * x[:, 1]])
    assert min(st._vif(X2, ["const", "a", "b"]).values()) > 1e4


# ------------------------------------------------------------------ eqns (10), (11)
def test_eqn10_subsets_and_refit_match_numpy(df):
    paper = st.fit_eqn10(df, "paper")
    allr = st.fit_eqn10(df, "all")
    # data README: printed eqn (10) gives ~0.978 on the last 15 Donev rows, ~0.55 on all 21
    assert paper.paper["r2_on_rows"] == pytest.approx(0.978, abs=2e-3)
    assert allr.paper["r2_on_rows"] == pytest.approx(0.55, abs=5e-3)
    sub = ds.donev_rows(df, "paper")
    ref = np.polyfit(sub["sphericity"], sub["phi_j"], 2)
    np.testing.assert_allclose([paper.params[k] for k in ("S^2", "S", "const")], ref, rtol=1e-9)
    assert paper.rsquared >= paper.paper["r2_on_rows"]  # OLS can't do worse than any other coefficients
    d = paper.diagnostics
    assert set(d) == {"linearity", "multicollinearity", "normality", "autocorrelation", "homoscedasticity"}
    assert 0 <= d["linearity"]["harvey_collier"]["pvalue"] <= 1
    assert 0 < d["autocorrelation"]["durbin_watson"] < 4


def test_harvey_collier_matches_statsmodels_when_skip_is_3(df):
    # statsmodels slices at [3:], so for skip = 3 (quadratic, 3 params) both must agree
    import statsmodels.api as sm
    from statsmodels.stats.diagnostic import linear_harvey_collier

    r = st.fit_eqn10(df, "paper")
    x = np.array(r.extra["x"])
    res = sm.OLS(r.y, np.vander(x, 3)).fit()
    ref = linear_harvey_collier(res, order_by=np.argsort(res.fittedvalues, kind="stable"), skip=3)
    assert r.diagnostics["linearity"]["harvey_collier"]["skip"] == 3
    assert r.diagnostics["linearity"]["harvey_collier"]["statistic"] == pytest.approx(float(ref.statistic))


def test_eqn11_quartic(df):
    r = st.fit_eqn11(df, "all")
    assert r.terms == ["RD^4", "RD^3", "RD^2", "RD", "const"] and r.n == 21
    dv = ds.donev_rows(df)
    np.testing.assert_allclose([r.params[t] for t in r.terms], np.polyfit(dv["roundness"], dv["phi_j"], 4), rtol=1e-8)
    assert r.paper["r2_claimed"] == 0.752 and r.paper["r2_on_rows"] < 0.7


# ------------------------------------------------------------------ eqn (12)
def test_master_curve_construction(df):
    data = st.master_curve_data(df)
    f = 1 / (1 + (0.4 / 0.1635) ** 1.07)
    np.testing.assert_allclose(data.loc[data["mu"] == 0, "phi_tilde"], 1.0)
    np.testing.assert_allclose(data.loc[np.isclose(data["mu"], 0.4), "phi_tilde"], f)
    # regular rough d_sp = 0.167 has no mu = 0.4 row, so it is skipped
    assert not ((data["grain_type"] == "regular_rough") & (data["d_sp"] == 0.167)).any()


def test_eqn12_fit_recovers_exact_master_curve(df):
    # build rows whose phi follows eqn (12) exactly with mu* = 0.1635, alpha = 1.07: the fit must return them
    rows = []
    f = lambda m: 1 / (1 + (m / 0.1635) ** 1.07)  # noqa: E731
    for i, (p0, pinf) in enumerate([(0.62, 0.47), (0.60, 0.50), (0.58, 0.45)]):
        for m in (0.0, 0.2, 0.4):
            rows.append(
                {
                    "source": "this_work",
                    "grain_type": "regular_rough",
                    "d_sp": 0.1 + 0.01 * i,
                    "sphericity": 0.9,
                    "roundness": 0.8,
                    "roughness": 0.03,
                    "mu": m,
                    "phi_j": pinf + (p0 - pinf) * f(m),
                }
            )
    fake = ds.validate_rows(rows)
    r = st.fit_eqn12(fake)
    assert r["nonlinear"]["mu_star"] == pytest.approx(0.1635, rel=1e-4)
    assert r["nonlinear"]["alpha"] == pytest.approx(1.07, rel=1e-4)
    assert r["nonlinear"]["r2"] == pytest.approx(1.0, abs=1e-9)


# ------------------------------------------------------------------ eqn (13)
def test_eqn13_fixed_exponent_pinned_and_independent(df):
    r = st.fit_eqn13(df, exponent=3.025)
    # pinned: verified by hand (numpy lstsq on the transcribed table) = 0.92730; data README: ~0.927
    assert r.rsquared == pytest.approx(0.92730, abs=2e-4)
    X = st.eqn13_design(df["sphericity"], df["roundness"], df["roughness"], df["mu"], 3.025)
    beta, *_ = np.linalg.lstsq(X, df["phi_j"].to_numpy(), rcond=None)
    np.testing.assert_allclose([r.params[t] for t in st.EQN13_TERMS], beta, rtol=1e-7)
    # the printed coefficients on the same rows: R^2 ~ 0.73 with a +0.03 bias (data README), not 0.943
    assert r.paper["r2_on_rows"] == pytest.approx(0.7285, abs=2e-3)
    assert r.paper["bias"] == pytest.approx(0.032, abs=2e-3)
    assert r.paper["r2_claimed"] == 0.943
    vif = r.diagnostics["multicollinearity"]["vif"]
    assert set(vif) == set(st.EQN13_TERMS) - {"const"}


def test_eqn13_profile_is_a_minimum(df):
    r = st.fit_eqn13(df, "profile")
    c = r.extra["exponent"]
    y = df["phi_j"].to_numpy()
    S, RD, RH, mu = (df[k].to_numpy() for k in ("sphericity", "roundness", "roughness", "mu"))
    rss = lambda cc: st._rss_at(y, S, RD, RH, mu, cc)  # noqa: E731
    assert rss(c) <= min(rss(c * 1.01), rss(c / 1.01), rss(3.025))
    assert r.rsquared >= st.fit_eqn13(df, 3.025).rsquared - 1e-12  # fitting c can only help
    lo, hi = r.extra["exponent_ci95_profile"]
    assert lo < c < hi and 0 < r.extra["exponent_se"] < np.inf
    assert np.array(r.extra["cov_full"]).shape == (9, 9)


def test_eqn13_profile_recovers_a_known_exponent(df):
    # synthetic phi from eqn (13) with c = 1.5 and the refit coefficients, tiny noise: profiling must find 1.5
    rng = np.random.default_rng(1)
    S, RD, RH, mu = (df[k].to_numpy() for k in ("sphericity", "roundness", "roughness", "mu"))
    beta = np.array([6.9, -7.6, 61.3, 0.3, -3.7, 0.65, 51.2, -60.8])
    fake = df.copy()
    fake["phi_j"] = st.eqn13_design(S, RD, RH, mu, 1.5) @ beta + rng.normal(0, 1e-5, len(df))
    r = st.fit_eqn13(fake, "profile")
    assert r.extra["exponent"] == pytest.approx(1.5, rel=1e-2)
    assert abs(r.extra["exponent"] - 1.5) < 4 * r.extra["exponent_se"]


def test_eqn13_bad_exponent(df):
    for bad in (0.0, -1.0, float("nan"), "grid"):
        with pytest.raises(ValueError, match="exponent"):
            st.fit_eqn13(df, bad)


# ------------------------------------------------------------------ term search
def test_term_search_finds_planted_terms(df):
    cands = st.candidate_terms()
    y = 0.5 + 0.1 * cands["S"](df) - 0.05 * cands["S^2"](df) + 0.2 * cands["RH*mu"](df) - 0.03 * cands["1/(1+mu)"](df)
    fake = df.copy()
    fake["phi_j"] = y
    r = st.term_search(fake, target_r2=0.999999)
    # the exhaustive check finds exactly the planted model; greedy reaches the target too (maybe with more terms)
    assert r["exhaustive"]["fewest_terms"] == 5
    assert set(r["exhaustive"]["best"][-1]["terms"]) == {"const", "S", "S^2", "RH*mu", "1/(1+mu)"}
    assert r["exhaustive"]["best"][-1]["r2"] == pytest.approx(1.0, abs=1e-12)
    assert r["greedy"]["reached"] and r["greedy"]["n_terms"] >= 5


def test_term_search_on_data_is_deterministic_and_reaches_target(df):
    a = st.term_search(df)
    b = st.term_search(df)
    assert a["greedy"]["terms"] == b["greedy"]["terms"]
    assert a["greedy"]["reached"] and a["greedy"]["r2"] >= 0.90
    r2s = [p["r2"] for p in a["greedy"]["path"]]
    assert all(np.diff(r2s) > 0)
    assert a["exhaustive"]["fewest_terms"] <= a["greedy"]["n_terms"]
    assert len(a["candidates"]) == 31
