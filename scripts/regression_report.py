"""Section 7 regression report: eqns (10)-(13), diagnostics, term search, and figures like Figs 15-17.

    .venv/bin/python scripts/regression_report.py                    # text to stdout, JSON + PNG under out/
    .venv/bin/python scripts/regression_report.py --figures docs/figures --json out/regression_report.json

Everything is computed from the shipped 71-point dataset (jamjax/data/augmented_dataset.csv); the paper's
stated R^2 values are printed as claims beside what its printed coefficients and the refits give.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import platform
import sys
from pathlib import Path

import numpy as np

from jamjax.calibration import regression as st
from jamjax.calibration.dataset import donev_rows, load_dataset
from jamjax.workflows.bench import write_text
from jamjax.workflows.provenance import save_results

SOURCE_STYLE = {  # marker, colour, label (Fig. 17 groups by source)
    "this_work": ("o", "tab:blue", "this work (BPM grains, silica sand)"),
    "donev_2004": ("s", "tab:orange", "Donev 2004 (ellipsoids)"),
    "farrell_2010": ("^", "tab:green", "Farrell 2010 (experiments)"),
    "silbert_2010": ("D", "tab:red", "Silbert 2010 (frictional spheres)"),
    "clemmer_2024": ("v", "tab:purple", "Clemmer 2024 (BPM spheres)"),
}


def per_source(df, pred_paper, pred_refit) -> list[dict]:
    """Bias (mean pred - obs) and RMSE of the printed and refitted eqn (13) per source."""
    y = df["phi_j"].to_numpy()
    out = []
    for src in df["source"].unique():
        m = (df["source"] == src).to_numpy()
        out.append(
            {
                "source": src,
                "n": int(m.sum()),
                "bias_paper": float(np.mean(pred_paper[m] - y[m])),
                "rmse_paper": float(np.sqrt(np.mean((pred_paper[m] - y[m]) ** 2))),
                "bias_refit": float(np.mean(pred_refit[m] - y[m])),
                "rmse_refit": float(np.sqrt(np.mean((pred_refit[m] - y[m]) ** 2))),
            }
        )
    return out


def printed_eqn13_checks(df) -> dict:
    """How far the printed eqn (13) is from the table: R^2 after removing its mean bias (intercept refit)."""
    y = df["phi_j"].to_numpy()
    p = st.eqn13_predict(df)
    bias = float(np.mean(p - y))
    return {"r2": st.r_squared(y, p), "bias": bias, "r2_bias_removed": st.r_squared(y, p - bias)}


def eqn10_leave_one_out(df) -> dict:
    """R^2 of the printed and refitted eqn (10) on the 21 Donev rows minus each single row; the row whose
    removal helps most is reported (it explains the gap between 0.55 on all 21 rows and the claimed 0.975)."""
    dv = donev_rows(df, "all")
    s, y = dv["sphericity"].to_numpy(), dv["phi_j"].to_numpy()
    pc = st.PAPER_EQN10["coefficients"]
    pred = pc["S^2"] * s**2 + pc["S"] * s + pc["const"]
    r2 = [st.r_squared(np.delete(y, i), np.delete(pred, i)) for i in range(len(y))]
    i = int(np.argmax(r2))
    keep = np.arange(len(y)) != i
    refit = np.polyval(np.polyfit(s[keep], y[keep], 2), s[keep])
    return {
        "dropped_row": {
            "sphericity": float(s[i]),
            "roundness": float(dv["roundness"].iloc[i]),
            "phi_j": float(y[i]),
            "table_position": i + 1,
        },
        "r2_printed": float(r2[i]),
        "r2_refit": st.r_squared(y[keep], refit),
        "n": int(keep.sum()),
    }


def _fmt_p(p):
    return "n/a" if p is None else f"{p:.2g}"


def text_report(rep: dict, extra: dict) -> str:
    L = []
    w = L.append
    w(
        f"Section 7 regressions on the {rep['n_rows']}-point augmented dataset (jamjax {extra['date']}, {extra['machine']})"
    )
    w("")
    w("R^2: the paper's claim | its printed coefficients on the rows | OLS refit of the same terms")
    for key, label in (("eqn10", "eqn (10) quadratic in chi_S"), ("eqn11", "eqn (11) quartic in chi_RD")):
        for sub in ("paper", "all"):
            r = rep[key][sub]
            w(f"  {label:32s} [{r['rows']}]")
            w(
                f"      claimed {r['paper']['r2_claimed']:.3f} | printed {r['paper']['r2_on_rows']:.3f} | "
                f"refit {r['rsquared']:.3f} (n = {r['n']})"
            )
    lo = extra["eqn10_loo"]
    w(
        f"      eqn (10) on all 21 minus the single row chi_S = {lo['dropped_row']['sphericity']:g}, "
        f"phi_J = {lo['dropped_row']['phi_j']:g} (Donev row {lo['dropped_row']['table_position']}): "
        f"printed {lo['r2_printed']:.3f} | refit {lo['r2_refit']:.3f} (n = {lo['n']})"
    )
    e13f, e13p = rep["eqn13_fixed"], rep["eqn13_profile"]
    w(f"  {'eqn (13), 8 terms':32s} [{e13f['rows']}]")
    w(
        f"      claimed {e13f['paper']['r2_claimed']:.3f} (P = {e13f['paper']['p_claimed']:.3g}) | printed "
        f"{e13f['paper']['r2_on_rows']:.3f} (bias {e13f['paper']['bias']:+.4f}; {extra['printed13']['r2_bias_removed']:.3f} "
        f"with the bias removed) | refit c = 3.025: {e13f['rsquared']:.4f} (F-test P = {e13f['f_pvalue']:.3g}); "
        f"c profiled: {e13p['rsquared']:.4f} at c = {e13p['extra']['exponent']:.4g} "
        f"(SE {e13p['extra']['exponent_se']:.2g}, profile 95 % CI [{e13p['extra']['exponent_ci95_profile'][0]:.3g}, "
        f"{e13p['extra']['exponent_ci95_profile'][1]:.3g}])"
    )
    w("")
    w("eqn (13) coefficients: printed | refit (c profiled) +- OLS SE given c, p-value (SE of c: nonlinear LS)")
    for t in st.EQN13_TERMS:
        w(
            f"  {t:14s} {e13f['paper']['coefficients'][t]:10.3f} | {e13p['params'][t]:10.3f} +- {e13p['bse'][t]:7.3f}  "
            f"p = {e13p['pvalues'][t]:.2g}"
        )
    w(f"  {'c':14s} {3.025:10.3f} | {e13p['extra']['exponent']:10.3f} +- {e13p['extra']['exponent_se']:7.3f}")
    w("")
    w("eqn (13) per source: bias / RMSE of printed | refit")
    for r in extra["per_source"]:
        w(
            f"  {r['source']:14s} n = {r['n']:2d}  printed {r['bias_paper']:+.4f} / {r['rmse_paper']:.4f}  |  "
            f"refit {r['bias_refit']:+.4f} / {r['rmse_refit']:.4f}"
        )
    w("")
    d = e13p["diagnostics"]
    w("eqn (13) refit diagnostics (H0 in brackets; small p rejects it)")
    w(
        f"  linearity        Harvey-Collier t = {d['linearity']['harvey_collier'].get('statistic', float('nan')):.3g}, "
        f"p = {_fmt_p(d['linearity']['harvey_collier'].get('pvalue'))}; rainbow p = {_fmt_p(d['linearity']['rainbow'].get('pvalue'))}"
        "  [linear specification adequate]"
    )
    vif = d["multicollinearity"]["vif"]
    w(
        "  multicollinearity VIF of the terms: "
        + ", ".join(f"{k} {v:.3g}" for k, v in vif.items())
        + f"; condition number {d['multicollinearity']['condition_number']:.3g}"
    )
    dc = e13p["extra"]["descriptor_collinearity"]
    w(
        "                   VIF of the raw descriptors: "
        + ", ".join(f"{k} {v:.2f}" for k, v in dc["vif"].items())
        + f"; corr(S, RD) = {dc['correlation']['S']['RD']:.2f}"
    )
    w(
        f"  normality        Jarque-Bera p = {_fmt_p(d['normality']['jarque_bera'].get('pvalue'))} (skew "
        f"{d['normality']['jarque_bera'].get('skew', float('nan')):.2f}, kurtosis {d['normality']['jarque_bera'].get('kurtosis', float('nan')):.2f}); "
        f"Shapiro-Wilk p = {_fmt_p(d['normality']['shapiro_wilk'].get('pvalue'))}  [normal residuals]"
    )
    w(f"  autocorrelation  Durbin-Watson = {d['autocorrelation']['durbin_watson']:.3f} (table order; 2 = none)")
    w(
        f"  homoscedasticity Breusch-Pagan p = {_fmt_p(d['homoscedasticity']['breusch_pagan'].get('pvalue'))}  [constant variance]"
    )
    w("")
    e12 = rep["eqn12"]
    w(
        f"eqn (12) master curve on this work's regular rough + smooth BPM rows ({e12['nonlinear']['n']} rows; "
        "phi_J(mu = inf) from Yuan's mu* = 0.1635, alpha = 1.07 at mu = 0.4)"
    )
    w(
        f"  nonlinear fit: mu* = {e12['nonlinear']['mu_star']:.4g} +- {e12['nonlinear']['mu_star_se']:.2g}, "
        f"alpha = {e12['nonlinear']['alpha']:.3g} +- {e12['nonlinear']['alpha_se']:.2g}, R^2 = {e12['nonlinear']['r2']:.3f}"
    )
    w(
        f"  paper's fit mu* = 3.7, alpha = 1: R^2 = {e12['paper']['r2_paper_fit_curve']:.3f} on the same phi_tilde; "
        f"Yuan's curve: R^2 = {e12['paper']['r2_yuan_curve']:.3f}"
    )
    w(
        "  (by construction phi_tilde = 1 at mu = 0 and = Yuan's value at mu = 0.4: only the mu = 0.2 rows inform a refit)"
    )
    w("")
    ts = rep["term_search"]
    g, ex = ts["greedy"], ts["exhaustive"]
    w(
        f"term search ({len(ts['candidates'])} candidate terms, start {ts['start']} + const, target R^2 >= {ts['target_r2']})"
    )
    for p in g["path"]:
        w(f"  greedy step {p['step']}: + {str(p['added']):12s} -> {p['n_terms']} terms, R^2 = {p['r2']:.4f}")
    w(
        f"  exhaustive: fewest terms reaching the target = {ex['fewest_terms']} ({ex['n_reaching']} combinations of that "
        f"size reach it; {ex['fits']} fits); best: {ex['best'][-1]['terms']} R^2 = {ex['best'][-1]['r2']:.4f}"
    )
    w(
        f"  the paper's eqn (13) has 8 terms (intercept included), R^2 on this table {e13f['rsquared']:.3f} after refitting"
    )
    return "\n".join(L)


def figures(rep: dict, df, fig_dir: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = []

    # Fig. 15: Donev polynomials, predicted vs observed (printed and refit), inset phi vs descriptor
    fig, axes = plt.subplots(2, 2, figsize=(10, 8), gridspec_kw={"height_ratios": [3, 2]})
    for ax, ins, key, _col, _var, lab in (
        (axes[0, 0], axes[1, 0], "eqn10", "sphericity", "S", r"$\chi_S$"),
        (axes[0, 1], axes[1, 1], "eqn11", "roundness", "RD", r"$\chi_{RD}$"),
    ):
        allr, sub = rep[key]["all"], rep[key]["paper"]
        x = np.array(allr["extra"]["x"])
        y = np.array(df.loc[df["source"] == "donev_2004", "phi_j"])
        pc = allr["paper"]["coefficients"]
        names = allr["terms"]
        Xp = np.vander(x, len(names))
        pred_paper = Xp @ np.array([pc[n] for n in names])
        pred_all = Xp @ np.array([allr["params"][n] for n in names])
        insub = np.zeros(len(x), bool)
        insub[len(x) - sub["n"] :] = True
        ax.plot([0.62, 0.74], [0.62, 0.74], "k-", lw=0.8)
        ax.scatter(
            y[insub],
            pred_paper[insub],
            c="tab:red",
            label=f"printed, last {sub['n']} rows (R$^2$ {sub['paper']['r2_on_rows']:.3f})",
        )
        ax.scatter(
            y[~insub],
            pred_paper[~insub],
            facecolors="none",
            edgecolors="tab:red",
            label=f"printed, first {len(x) - sub['n']} rows (all 21: R$^2$ {allr['paper']['r2_on_rows']:.3f})",
        )
        ax.scatter(y, pred_all, marker="x", c="k", label=f"refit on all 21 (R$^2$ {allr['rsquared']:.3f})")
        ax.set_xlabel(r"$\phi_J$ (Donev 2004)")
        ax.set_ylabel(r"$\phi_{J,pred}$")
        ax.set_title(
            f"{'(a) eqn (10)' if key == 'eqn10' else '(b) eqn (11)'}: claimed R$^2$ {allr['paper']['r2_claimed']}"
        )
        ax.legend(fontsize=7, loc="lower right")
        ins.scatter(x[insub], y[insub], s=14, c="tab:red", label=f"last {sub['n']} rows")
        ins.scatter(x[~insub], y[~insub], s=14, facecolors="none", edgecolors="tab:red", label="first 6 rows")
        xx = np.linspace(x.min(), x.max(), 200)
        ins.plot(xx, np.vander(xx, len(names)) @ np.array([pc[n] for n in names]), "r-", lw=1)
        ins.plot(xx, np.vander(xx, len(names)) @ np.array([allr["params"][n] for n in names]), "k--", lw=0.8)
        ins.set_xlabel(lab)
        ins.set_ylabel(r"$\phi_J$")
        ins.legend(fontsize=7, title="red: printed, dashed: refit (all 21)", title_fontsize=7)
    fig.tight_layout()
    p = fig_dir / "fig15_donev_polynomials.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(str(p))

    # Fig. 16: normalised master curve
    e12 = rep["eqn12"]
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    for gt, mk in (("regular_rough", "o"), ("regular_smooth", "o")):
        pts = [r for r in e12["data"] if r["grain_type"] == gt]
        ax.scatter(
            [r["mu"] for r in pts],
            [r["phi_tilde"] for r in pts],
            marker=mk,
            facecolors="tab:blue" if gt == "regular_rough" else "none",
            edgecolors="tab:blue",
            label=gt.replace("_", " ") + " BPM",
        )
    mm = np.linspace(0, 0.45, 200)
    nl = e12["nonlinear"]
    for (ms, al), sty, lab in (
        ((0.1635, 1.07), "k-", "Yuan: $\\mu^*$ 0.1635, $\\alpha$ 1.07"),
        ((3.7, 1.0), "r--", f"paper's fit: $\\mu^*$ 3.7, $\\alpha$ 1 (R$^2$ {e12['paper']['r2_paper_fit_curve']:.2f})"),
        (
            (nl["mu_star"], nl["alpha"]),
            "g:",
            f"refit: $\\mu^*$ {nl['mu_star']:.3f}, $\\alpha$ {nl['alpha']:.2f} (R$^2$ {nl['r2']:.2f})",
        ),
    ):
        ax.plot(mm, 1 / (1 + (mm / ms) ** al), sty, label=lab)
    ax.set_xlabel(r"$\mu$")
    ax.set_ylabel(r"$\tilde\phi_J$ (eqn 12)")
    ax.set_title("Fig. 16 analogue")
    ax.legend(fontsize=7)
    fig.tight_layout()
    p = fig_dir / "fig16_master_curve.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(str(p))

    # Fig. 17: eqn (13) predicted vs observed by source, printed and refit
    y = df["phi_j"].to_numpy()
    pred_paper = st.eqn13_predict(df)
    e13 = rep["eqn13_profile"]
    pred_refit = st.eqn13_predict(df, e13["params"], e13["extra"]["exponent"])
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.8), sharex=True, sharey=True)
    for ax, pred, title in (
        (
            axes[0],
            pred_paper,
            f"printed eqn (13): R$^2$ {st.r_squared(y, pred_paper):.3f} (claimed {st.PAPER_EQN13['r2_claimed']})",
        ),
        (axes[1], pred_refit, f"refit (same 8 terms): R$^2$ {st.r_squared(y, pred_refit):.3f}"),
    ):
        for src, (mk, colr, lab) in SOURCE_STYLE.items():
            m = (df["source"] == src).to_numpy()
            sand = m & (df["grain_type"] == "silica_sand_experiment").to_numpy()
            ax.scatter(y[m & ~sand], pred[m & ~sand], marker=mk, c=colr, s=22, label=lab)
            if sand.any():
                ax.scatter(
                    y[sand],
                    pred[sand],
                    marker="o",
                    facecolors="none",
                    edgecolors="red",
                    s=70,
                    label="silica sand (lab)",
                )
        ax.plot([0.40, 0.74], [0.40, 0.74], "k-", lw=0.8)
        ax.set_xlabel(r"$\phi_J$ observed")
        ax.set_title(title, fontsize=9)
    axes[0].set_ylabel(r"$\phi_{J,pred}$")
    axes[0].legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    p = fig_dir / "fig17_eqn13_by_source.png"
    fig.savefig(p, dpi=120)
    plt.close(fig)
    paths.append(str(p))
    return paths


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", default="out/regression_report.json", help="JSON report path")
    ap.add_argument("--text", default="out/regression_report.txt", help="text report path")
    ap.add_argument("--figures", default="out/figures", help="folder for the PNG figures")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--extra", nargs="*", default=None, help="extra dataset CSVs to append (jamjax studies)")
    a = ap.parse_args(argv)
    df = load_dataset(extra=a.extra)
    rep = st.regression_report(df)
    e13 = rep["eqn13_profile"]
    pred_refit = st.eqn13_predict(df, e13["params"], e13["extra"]["exponent"])
    extra = {
        "date": _dt.date.today().isoformat(),
        "machine": f"{platform.machine()} {platform.system()}, python {platform.python_version()}",
        "per_source": per_source(df, st.eqn13_predict(df), pred_refit),
        "printed13": printed_eqn13_checks(df),
        "eqn10_loo": eqn10_leave_one_out(df),
    }
    txt = text_report(rep, extra)
    print(txt)
    rep["report_extra"] = extra
    if not a.no_figures:
        rep["figures"] = figures(rep, df, Path(a.figures))
        print("\nfigures: " + ", ".join(rep["figures"]))
    save_results(a.json, rep)
    write_text(a.text, txt + "\n")
    print(f"wrote {a.json}, {a.text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
