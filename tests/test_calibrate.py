"""Tests for the eqn (13) mu solver, its uncertainty, the closed loop and the `jamjax calibrate` CLI."""

from __future__ import annotations

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from typer.testing import CliRunner

from jamjax import calibration as cal
from jamjax.calibration import regression as st
from jamjax.cli import app


@pytest.fixture(scope="module")
def refit():
    return cal.get_coefficients("refit")


@pytest.fixture(scope="module")
def paper():
    return cal.get_coefficients("paper")


# ------------------------------------------------------------------ coefficients
def test_refit_r2_is_computed_and_pinned(refit, paper):
    # pinned: checked by hand with numpy lstsq on the transcribed table (0.92730 at c = 3.025; the profile
    # optimum c = 3.0255 changes R^2 by < 1e-9). The paper claims 0.943; the printed coefficients give 0.7285.
    assert refit.r2 == pytest.approx(0.92730, abs=2e-4)
    assert paper.r2 == pytest.approx(0.7285, abs=2e-3)
    assert refit.theta[8] == pytest.approx(3.025, abs=0.05)  # profiled exponent lands on the printed one
    np.testing.assert_allclose(paper.theta, [7.250, -7.936, 73.273, 0.103, -3.552, 0.762, 62.274, -72.785, 3.025])
    assert refit.cov.shape == (9, 9) and np.all(np.linalg.eigvalsh(refit.cov) > -1e-12)


def test_jax_equation_matches_numpy_design(refit):
    from jamjax.calibration.dataset import load_dataset

    df = load_dataset()
    S, RD, RH, mu = (df[k].to_numpy() for k in ("sphericity", "roundness", "roughness", "mu"))
    ref = st.eqn13_design(S, RD, RH, mu, refit.theta[8]) @ refit.theta[:8]
    np.testing.assert_allclose(cal.phi_eqn13(jnp.asarray(refit.theta), S, RD, RH, mu), ref, rtol=1e-12)


def test_gradient_in_mu_matches_finite_differences(refit, paper):
    for co in (refit, paper):
        th = jnp.asarray(co.theta)
        for s, rd, rh, mu in [(0.9, 0.8, 0.03, 0.2), (0.7, 0.64, 0.069, 0.0), (1.0, 1.0, 0.0, 1.5)]:
            h = 1e-6
            fd = (cal.phi_eqn13(th, s, rd, rh, mu + h) - cal.phi_eqn13(th, s, rd, rh, mu - h)) / (2 * h)
            g = cal.dphi_dmu(th, s, rd, rh, mu)
            assert float(g) == pytest.approx(float(fd), rel=1e-6, abs=1e-9)
            # and the analytic derivative of B/(1 + c mu) + D mu
            b, c = co.theta[:8], co.theta[8]
            exact = -b[3] * s * s * c / (1 + c * mu) ** 2 + b[4] * s * rd * rh
            assert float(g) == pytest.approx(exact, rel=1e-10, abs=1e-12)


def test_phi_range_matches_dense_evaluation():
    # a hand-made theta with an interior maximum: phi = 0.5 - 0.1/(1 + 2 mu) + 0.0 ... choose B < 0, D < 0
    th = jnp.array([0.0, 0.0, 0.0, -0.1, -0.05, 0.0, 0.0, 0.6, 2.0])  # A = 0.6, B = -0.1 S^2, D = -0.05 S RD RH
    s, rd, rh = 1.0, 1.0, 1.0
    lo, hi = cal.phi_range(th, s, rd, rh)
    mus = np.linspace(0, 50, 200001)
    vals = np.asarray(cal.phi_eqn13(th, s, rd, rh, mus))
    # B c / D = 4 > 1: maximum at mu_c = (2 - 1)/2 = 0.5, phi = 0.6 - 0.1/2 - 0.025 = 0.525
    assert float(hi) == pytest.approx(0.525, abs=1e-12) and float(hi) == pytest.approx(vals.max(), abs=1e-9)
    assert float(lo) == -np.inf
    # D = 0 (no roughness): monotone, range [phi(0), A) for B < 0
    lo0, hi0 = cal.phi_range(th, s, rd, 0.0)
    assert float(lo0) == pytest.approx(0.5) and float(hi0) == pytest.approx(0.6)


# ------------------------------------------------------------------ solver
def test_solved_mu_reproduces_target_vmapped(refit, paper):
    rng = np.random.default_rng(0)
    n = 64
    s = rng.uniform(0.7, 1.0, n)
    rd = rng.uniform(0.6, 1.0, n)
    rh = rng.uniform(0.0, 0.07, n)
    for co in (refit, paper):
        th = jnp.asarray(co.theta)
        phi0 = np.asarray(cal.phi_eqn13(th, s, rd, rh, 0.0))
        phi1 = np.asarray(cal.phi_eqn13(th, s, rd, rh, 1.0))
        target = phi1 + rng.uniform(0.05, 0.95, n) * (phi0 - phi1)  # strictly inside (phi(1), phi(0))
        sol = cal.solve_mu(s, rd, rh, target, co)
        assert sol["mu"].shape == (n,)
        assert np.all(sol["reachable"]) and np.all(sol["converged"])
        assert np.all((sol["mu"] >= 0) & (sol["mu"] <= 1.0 + 1e-9))
        back = np.asarray(cal.phi_eqn13(th, s, rd, rh, sol["mu"]))
        np.testing.assert_allclose(back, target, atol=1e-6)


def test_target_at_mu0_gives_mu_zero(refit):
    th = jnp.asarray(refit.theta)
    t = float(cal.phi_eqn13(th, 0.9, 0.8, 0.03, 0.0))
    r = cal.calibrate(0.9, 0.8, 0.03, t, refit)[0]
    assert r.reachable and r.mu == pytest.approx(0.0, abs=1e-6)


def test_unreachable_target_reports_range(refit):
    r = cal.calibrate(0.9, 0.8, 0.03, 0.70, refit)[0]
    th = jnp.asarray(refit.theta)
    phi0 = float(cal.phi_eqn13(th, 0.9, 0.8, 0.03, 0.0))
    assert not r.reachable and r.mu is None and r.mu_std is None
    # phi decreases with mu here (B > 0, D < 0), so the supremum is phi(0) and the infimum -inf (None)
    assert r.phi_range[1] == pytest.approx(phi0, abs=1e-12) and r.phi_range[0] is None
    assert any("no mu >= 0" in w for w in r.warnings)
    rep = cal.calibrate_report(0.9, 0.8, 0.03, 0.70)
    assert rep["reachable"] is False and rep["phi_range"][1] == pytest.approx(phi0)
    assert "none" in cal.format_report(rep)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"sphericity": -0.1}, "sphericity"),
        ({"sphericity": float("nan")}, "finite"),
        ({"roundness": 0.0}, "roundness"),
        ({"roughness": -0.01}, "roughness"),
        ({"roughness": float("inf")}, "finite"),
        ({"target_phi": 1.2}, "target_phi"),
        ({"target_phi": float("nan")}, "finite"),
    ],
)
def test_bad_inputs_raise(kw, match):
    args = {"sphericity": 0.9, "roundness": 0.8, "roughness": 0.03, "target_phi": 0.55}
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        cal.calibrate(**args)


def test_bad_options_raise():
    with pytest.raises(ValueError, match="coefficients"):
        cal.calibrate(0.9, 0.8, 0.03, 0.55, "printed")
    with pytest.raises(ValueError, match="uncertainty"):
        cal.calibrate(0.9, 0.8, 0.03, 0.55, uncertainty="jackknife")
    with pytest.raises(ValueError, match="target_std"):
        cal.calibrate(0.9, 0.8, 0.03, 0.55, target_std=-1)


# ------------------------------------------------------------------ uncertainty
def test_delta_method_agrees_with_sampling_for_small_covariance(refit):
    # with the covariance scaled down the map theta -> mu is linear over the spread: both must agree
    small = cal.Eqn13Coefficients("refit", refit.theta, refit.cov * 1e-4, refit.r2, "scaled")
    d = cal.calibrate(0.9, 0.8, 0.03, 0.55, small, "delta")[0]
    s = cal.calibrate(0.9, 0.8, 0.03, 0.55, small, "sample", n_samples=400, seed=1)[0]
    assert d.mu == pytest.approx(s.mu)
    assert s.mu_std == pytest.approx(d.mu_std, rel=0.15)
    # target_std adds in quadrature: var += (target_std / |dphi/dmu|)^2
    g = abs(float(cal.dphi_dmu(jnp.asarray(refit.theta), 0.9, 0.8, 0.03, d.mu)))
    d2 = cal.calibrate(0.9, 0.8, 0.03, 0.55, small, "delta", target_std=0.01)[0]
    assert d2.mu_std == pytest.approx(math.hypot(d.mu_std, 0.01 / g), rel=1e-9)


def test_bootstrap_resamples_are_refits():
    b = cal.bootstrap_thetas(20, seed=3)
    assert b.shape[1] == 9 and 10 <= len(b) <= 20
    assert np.all(b[:, 8] > 0)
    assert np.all(np.isin(b[:, 8], cal.BOOT_EXPONENT_GRID))
    r = cal.calibrate(0.9, 0.8, 0.03, 0.55, "refit", "bootstrap", n_samples=20, seed=3)[0]
    assert r.samples["method"] == "bootstrap" and 0 < r.mu_std < 1
    with pytest.raises(ValueError, match="n_boot"):
        cal.bootstrap_thetas(3)


# ------------------------------------------------------------------ closed loop (fake simulator)
def fake_phi(mu):
    """Monotone decreasing phi(mu), like frictional spheres: 0.64 at mu = 0 -> 0.54 as mu -> inf."""
    return 0.54 + 0.10 / (1 + mu / 0.15)


def test_closed_loop_converges_on_monotone_fake():
    target = 0.58  # exact root: 0.10 / (1 + mu/0.15) = 0.04 -> mu = 0.225
    calls = []
    r = cal.closed_loop(lambda m: calls.append(m) or fake_phi(m), target, mu0=0.05, tol=1e-4, callback=None)
    assert r.converged and abs(r.phi - target) <= 1e-4
    assert r.mu == pytest.approx(0.225, rel=5e-3)
    assert len(r.iterations) == len(calls) <= 12
    assert [it["mu"] for it in r.iterations] == calls
    assert all(it["residual"] == pytest.approx(it["phi"] - target) for it in r.iterations)


def test_closed_loop_target_above_mu0_range_stops_at_zero():
    seen = []
    r = cal.closed_loop(fake_phi, 0.66, mu0=0.2, tol=1e-3, callback=seen.append)
    assert not r.converged and "beyond mu = 0" in r.message
    assert r.mu == 0.0 and r.phi == pytest.approx(0.64)
    assert len(seen) == len(r.iterations)


def test_closed_loop_bisects_when_secant_overshoots():
    # a steep step function: the secant jumps out of the bracket, bisection must keep it inside
    f = lambda m: 0.62 if m < 0.3 else 0.52  # noqa: E731
    r = cal.closed_loop(f, 0.57, mu0=0.0, mu1=1.0, tol=1e-3, max_iter=10)
    assert not r.converged  # no mu gives 0.57 exactly ...
    brk = [it["mu"] for it in r.iterations[2:]]
    assert all(0.0 <= m <= 1.0 for m in brk)  # ... but every iterate stays in the first bracket
    assert any(it["step"] == "bisection" for it in r.iterations)
    assert abs(sorted(brk)[len(brk) // 2] - 0.3) < 0.3


def test_closed_loop_bad_arguments():
    with pytest.raises(ValueError, match="target"):
        cal.closed_loop(fake_phi, 1.5, 0.1)
    with pytest.raises(ValueError, match="mu0"):
        cal.closed_loop(fake_phi, 0.6, -0.1)
    with pytest.raises(ValueError, match="non-finite"):
        cal.closed_loop(lambda m: float("nan"), 0.6, 0.1)
    with pytest.raises(ValueError, match="tol"):
        cal.closed_loop(fake_phi, 0.6, 0.1, tol=0)


class FakeJamResult:
    """Stands in for jamjax.engine.engine.JamResult: per-realization phi_J and converged flags."""

    def __init__(self, phi, converged):
        self.phi_J, self.converged = list(phi), list(converged)

    def to_dict(self):
        return {"phi_J": self.phi_J, "converged": self.converged}


def test_as_outcome_uses_converged_realizations_only():
    o = cal.as_outcome(FakeJamResult([0.60, 0.62, 0.10], [True, True, False]), 0.2)
    assert o.phi == pytest.approx(0.61) and o.phi_std == pytest.approx(np.std([0.6, 0.62], ddof=1))
    assert (o.n_converged, o.n_total) == (2, 3)
    assert cal.as_outcome(0.6).phi == 0.6 and cal.as_outcome({"phi_J": [0.5, 0.7]}).phi == pytest.approx(0.6)
    with pytest.raises(ValueError, match="no realization jammed"):
        cal.as_outcome(FakeJamResult([0.6], [False]), 0.3)
    with pytest.raises(ValueError, match="not phi_J"):
        cal.as_outcome("0.6")


def test_verify_with_a_jam_function():
    """verify() jams at the eqn (13) mu, or iterates on it, through any callable mu -> JamResult."""
    calls = []

    def f(mu):
        calls.append(mu)
        p = fake_phi(mu)
        return FakeJamResult([p - 0.001, p + 0.001], [True, True])

    rep = cal.calibrate_report(1.0, 1.0, 0.0, 0.58)
    v = cal.verify(rep, f, tol=1e-4, iterate=False)
    assert calls == [rep["mu"]]
    assert v["phi_sim"] == pytest.approx(fake_phi(rep["mu"])) and len(v["iterations"]) == 1
    v2 = cal.verify(rep, f, tol=1e-4, iterate=True)
    assert v2["converged"] and v2["mu_sim"] == pytest.approx(0.225, rel=5e-3)
    with pytest.raises(ValueError, match="not reachable"):
        cal.verify(cal.calibrate_report(1.0, 1.0, 0.0, 0.9), f)


def test_sphere_jam_function_compiles_once_and_pairs_insertions():
    """The engine's jam function serves every mu of a closed loop with one compile, from the same
    insertions (common random numbers)."""
    from scenes import FAST

    f = cal.sphere_jam_function(n=64, realizations=1, seed=7, protocol=FAST.replace(max_steps=300))
    runs = [f(mu) for mu in (0.1, 0.25, 0.6)]
    assert [r.mu for r in runs] == [0.1, 0.25, 0.6] and all(r.seed == 7 for r in runs)
    assert f.engine.compilations == 1
    assert "n = 64" in f.description
    with pytest.raises(ValueError, match="n must"):
        cal.sphere_jam_function(n=1)
    from jamjax.grains import library_jam_function

    with pytest.raises(ValueError, match="not found"):  # the clump engine reads the library up front
        library_jam_function("lib.json")


# ------------------------------------------------------------------ CLI
runner = CliRunner()
ARGS = ["calibrate", "--sphericity", "0.9", "--roundness", "0.8", "--roughness", "0.03", "--target-phi", "0.55"]


def test_cli_done_when_command_prints_mu_with_uncertainty():
    r = runner.invoke(app, ARGS)
    assert r.exit_code == 0, r.output
    assert "effective mu = " in r.output and "+-" in r.output


def test_cli_json_keys_and_paper_coefficients(tmp_path):
    out = tmp_path / "cal.json"
    r = runner.invoke(app, ARGS + ["--coefficients", "paper", "--json", "--out", str(out)])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert {"mu", "mu_std", "coefficients", "phi_pred", "reachable", "phi_range"} <= set(d)
    assert d["coefficients"]["name"] == "paper" and d["phi_pred"] == pytest.approx(0.55, abs=1e-6)
    assert json.loads(out.read_text()) == d


def test_cli_morphology_json(tmp_path):
    p = tmp_path / "m.json"
    p.write_text(json.dumps({"mean": {"sphericity": 0.9, "roundness": 0.8, "roughness": 0.03}}))
    r = runner.invoke(app, ["calibrate", "--morphology", str(p), "--target-phi", "0.55", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["mu"] == pytest.approx(json.loads(runner.invoke(app, ARGS + ["--json"]).output)["mu"])


@pytest.mark.parametrize(
    "extra",
    [
        ["--sphericity", "-1"],
        ["--roughness", "nan"],
        ["--coefficients", "x"],
        ["--iterate"],
        ["--verify", "--library", "lib.json"],
    ],
)
def test_cli_bad_input_is_a_bad_parameter(extra):
    args = list(ARGS)
    if extra[0] in args:
        i = args.index(extra[0])
        args[i + 1] = extra[1]
        extra = []
    r = runner.invoke(app, args + extra)
    assert r.exit_code == 2 and "Invalid value" in r.output


def test_cli_verify_iterate_with_fake_engine(monkeypatch):
    def fake_factory(n, realizations, seed, progress=False):
        f = lambda mu: FakeJamResult([fake_phi(mu)] * realizations, [True] * realizations)  # noqa: E731
        f.description = "fake"
        return f

    monkeypatch.setattr(cal, "sphere_jam_function", fake_factory)
    r = runner.invoke(
        app,
        [
            "calibrate",
            "--sphericity",
            "1",
            "--roundness",
            "1",
            "--roughness",
            "0",
            "--target-phi",
            "0.58",
            "--verify",
            "--iterate",
            "--tol",
            "1e-4",
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    v = json.loads(r.output)["verify"]
    assert v["converged"] and abs(v["phi_sim_at_mu_sim"] - 0.58) <= 1e-4
    assert v["iterations"][0]["mu"] == pytest.approx(json.loads(r.output)["mu"])
    r = runner.invoke(
        app,
        ["calibrate", "--sphericity", "1", "--roundness", "1", "--roughness", "0", "--target-phi", "0.58", "--verify"],
    )
    assert r.exit_code == 0 and "sim 0: mu = " in r.output and "verify: phi_J at the eqn (13) mu" in r.output


# ------------------------------------------------------------------ scripts
def _load_script(name):
    import importlib.util
    from pathlib import Path

    p = Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, p)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_regression_report_script_reports_computed_values(tmp_path, capsys):
    mod = _load_script("regression_report")
    j, t = tmp_path / "r.json", tmp_path / "r.txt"
    assert mod.main(["--json", str(j), "--text", str(t), "--no-figures"]) == 0
    rep = json.loads(j.read_text())
    txt = t.read_text()
    assert rep["eqn13_fixed"]["rsquared"] == pytest.approx(0.92730, abs=2e-4)  # hand-checked, see above
    assert "claimed 0.943" in txt and f"printed {rep['eqn13_fixed']['paper']['r2_on_rows']:.3f}" in txt
    loo = rep["report_extra"]["eqn10_loo"]
    assert loo["dropped_row"]["sphericity"] == 0.667 and loo["r2_printed"] > 0.95 and loo["n"] == 20
    assert {r["source"] for r in rep["report_extra"]["per_source"]} == {
        "this_work",
        "donev_2004",
        "farrell_2010",
        "silbert_2010",
        "clemmer_2024",
    }


def test_calibrate_mu_table_script(tmp_path):
    mod = _load_script("calibrate_mu")
    csv = tmp_path / "g.csv"
    csv.write_text("name,sphericity,roundness,roughness,target_phi\na,0.9,0.8,0.03,0.55\nb,0.9,0.8,0.03,0.7\n")
    out = tmp_path / "o.json"
    assert mod.main(["table", str(csv), "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["name"] for r in rows] == ["a", "b"]
    assert rows[0]["reachable"] and rows[0]["phi_pred"] == pytest.approx(0.55, abs=1e-6)
    assert not rows[1]["reachable"] and rows[1]["mu"] is None
    bad = tmp_path / "bad.csv"
    bad.write_text("sphericity,roundness\n0.9,0.8\n")
    with pytest.raises(SystemExit):
        mod.main(["table", str(bad)])
