"""The paper's silica-sand case through ``jamjax calibrate-grains``, as far as this machine allows.

    nice -n 10 .venv/bin/python scripts/sand_to_mu_silica.py [--out out/sand_silica] [--d-sp 0.2 --d-sp 0.1]
    nice -n 10 .venv/bin/python scripts/sand_to_mu_silica.py --report-only     # the report from what is there

The target is Table 1's (the ASTM D7481 trials of Section 2, ``--lab-trials``). The paper's micro-CT
scan is not public, so a synthetic stack of irregular grains (``jamjax ct synth``) stands in for it: 13 um
voxels, sphere-equivalent sizes log-normal with the number median and sigma that give the paper's
mass-basis PSD stand-in (152-777 um, Section 2). Each d_sp is one ``jamjax calibrate-grains`` run in its
own folder, with fewer grains, realizations and a faster compression than the paper (Section 5) so that
it fits here; the command line of each is in the report.

Resumable: the stack is written once; each case's folder keeps its library, morphology and every jam,
so rerunning the script continues an interrupted case (a kill loses at most the jam in flight). The
report ``docs/reports/sand-to-mu.md`` is rewritten after every case and with ``--report-only``, from the
folders: for a case that did not finish it lists the jams recorded so far. Each case's figure is copied
to ``docs/figures/sand_to_mu_dsp<d_sp>.png``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = ROOT.parent / "shared" / "data" / "lab_astm_d7481_table1.csv"
#: Table 1 of the paper (five as-poured silica sand trials), written when the shared copy is absent
TABLE1_CSV = (
    "trial,mass_g,density_g_cm3,density_uncertainty_g_cm3\n1,29.2085,1.532,0.032\n2,30.2597,1.577,0.053\n"
    "3,29.4492,1.586,0.033\n4,25.9499,1.588,0.030\n5,27.8265,1.551,0.019\n"
)
#: The synthetic stack: 13 um voxels as the paper's scan; number-median 275 um and sigma 0.272 give the
#: mass-basis stand-in PSD of Section 2 (median 343.7 um = 275 exp(3 sigma^2), +-3 sigma = 152-777 um).
STACK = {"shape": (128, 128, 128), "voxel_um": 13.0, "d50_um": 275.0, "sigma_ln": 0.272, "seed": 0}
#: What each case jams: grains per box, realizations, compression, search budget, and whether the
#: grains are carved from ``--quick``'s small fast subparticle packing (its other sizes given explicitly)
#: instead of one sized for d_sp, whose jam takes long here. At d_sp 0.1 a grain has about five times the
#: exposed subparticles of d_sp 0.2, so its boxes hold fewer grains and its search has fewer jams.
CASES = {
    0.2: {"grains": 20, "realizations": 2, "protocol": "fast", "max_jams": 4, "quick_packing": False},
    0.1: {"grains": 10, "realizations": 2, "protocol": "fast", "max_jams": 2, "quick_packing": True},
}
DEFAULT_CASE = CASES[0.1]


def _jamjax() -> list[str]:
    exe = Path(sys.executable).with_name("jamjax")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "jamjax.cli"]


def stack_command(out: Path) -> list[str]:
    s = STACK
    return [*_jamjax(), "ct", "synth", str(out / "stack.tif"), "--shape", *map(str, s["shape"]),
            "--voxel-um", f"{s['voxel_um']:g}", "--d50-um", f"{s['d50_um']:g}", "--sigma-ln", f"{s['sigma_ln']:g}",
            "--seed", str(s["seed"]), "--json"]  # fmt: skip


def case_command(out: Path, d_sp: float, table: Path) -> list[str]:
    c = CASES.get(d_sp, DEFAULT_CASE)
    return [*_jamjax(), "calibrate-grains", str(out / "stack.tif"), "--d-sp", f"{d_sp:g}",
            "--lab-trials", str(table), *(["--quick"] if c["quick_packing"] else []),
            "--grains", str(c["grains"]), "--realizations", str(c["realizations"]),
            "--protocol", c["protocol"], "--max-jams", str(c["max_jams"]),
            "--out", str(out / f"dsp{d_sp:g}"), "--json"]  # fmt: skip


def _show(cmd: list[str]) -> str:
    """A command as a reader would type it: paths relative to the repository, the CLI as ``jamjax``."""
    parts = ["jamjax", *cmd[1:]] if cmd[0].endswith("jamjax") else ["jamjax", *cmd[3:]]
    return shlex.join(os.path.relpath(p, ROOT) if p.startswith(str(ROOT)) else p for p in parts)


def machine() -> dict:
    import jax

    from jamjax import __version__
    from jamjax.workflows.provenance import machine_info

    info = machine_info()
    try:
        lscpu = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        keep = ("Model name", "CPU(s)", "Thread(s) per core", "Core(s) per socket", "Socket(s)")
        info["lscpu"] = {k.strip(): v.strip() for k, v in (ln.split(":", 1) for ln in lscpu.splitlines() if ":" in ln)
                         if k.strip() in keep}  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        info["lscpu"] = {}
    info.update(python=platform.python_version(), jax=jax.__version__, jamjax=__version__,
                jax_backend=jax.default_backend())  # fmt: skip
    return info


def run_case(out: Path, d_sp: float, table: Path, log) -> dict:
    folder = out / f"dsp{d_sp:g}"
    cmd = case_command(out, d_sp, table)
    t0 = time.perf_counter()
    with open(out / f"dsp{d_sp:g}.log", "a") as err:
        err.write(f"\n# {datetime.now(UTC).isoformat(timespec='seconds')} {_show(cmd)}\n")
        err.flush()
        p = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=err, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    runs = json.loads((folder / "runs.json").read_text()) if (folder / "runs.json").is_file() else []
    runs.append({"exit": p.returncode, "wall_s": wall, "ended": datetime.now(UTC).isoformat(timespec="seconds")})
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "runs.json").write_text(json.dumps(runs, indent=1))
    log(f"d_sp {d_sp:g}: exit {p.returncode} after {wall:.0f} s")
    return {"exit": p.returncode}


# ------------------------------------------------------------------------------------------------
# The report
# ------------------------------------------------------------------------------------------------
def _f(x, fmt=".4f") -> str:
    return "—" if x is None else format(x, fmt)


def _case_section(out: Path, d_sp: float, table: Path) -> list[str]:
    from jamjax.workflows.sand_to_mu import read_jams

    folder = out / f"dsp{d_sp:g}"
    lines = [f"## d_sp = {d_sp:g}", "", "```bash", _show(case_command(out, d_sp, table)), "```", ""]
    runs = json.loads((folder / "runs.json").read_text()) if (folder / "runs.json").is_file() else []
    rep_path = folder / "report.json"
    rep = json.loads(rep_path.read_text()) if rep_path.is_file() else None
    if not folder.is_dir():
        return [*lines, "Not run: the machine's time went to the cases above.", ""]
    lib_path, morph_path = folder / "bpm_library.json", folder / "morphology.json"
    if lib_path.is_file():
        lib = json.loads(lib_path.read_text())
        pm, sp = lib["psd_match"], lib["subparticles_per_grain"]
        lines.append(
            f"Library: {lib['segmentation'].get('n_envelopes', pm['n_envelopes'])} envelopes segmented, "
            f"{pm['n_selected']} kept by the PSD match (RMSE {pm['rmse_initial_pct']:.2f} -> "
            f"{pm['rmse_final_pct']:.2f} %), carved from a {lib['packing']['n']}-subparticle packing: "
            f"{sp['mean']:.0f} subparticles per grain ({sp['min']}-{sp['max']}), "
            f"{lib['exposed_per_grain_mean']:.0f} exposed, phi_G {lib['phi_G_mean']:.3f}; "
            f"built in {lib['wall_s'] / 60:.1f} min."
        )
    if morph_path.is_file():
        m = json.loads(morph_path.read_text())
        mean, std = m["mean"], m["std"]
        lines.append(
            f"Morphology ({m['n_grains']} grains, mean +- std): sphericity {mean['sphericity']:.3f} +- "
            f"{std['sphericity']:.3f}, roundness {mean['roundness']:.3f} +- {std['roundness']:.3f}, roughness "
            f"{mean['roughness']:.4f} +- {std['roughness']:.4f}."
        )
    lines.append("")
    if rep is not None:
        for c in ("refit", "paper"):
            e = rep["eqn13"][c]
            if e["reachable"] and e["mu"] is not None:
                lines.append(f"* eqn (13), {c} coefficients: mu = {e['mu']:.4g} +- {_f(e['mu_std'], '.3g')}")
            else:
                lines.append(f"* eqn (13), {c} coefficients: no mu >= 0 (phi_J at mu = 0: {_f(e['phi_at_mu0'])})")
        lines.append(f"* the search started at mu = {rep['eqn13']['mu_start']:g} ({rep['eqn13']['start']})")
        lines.append("")
    jams = sorted(read_jams(folder).values(), key=lambda r: r.get("order", 0)) if folder.is_dir() else []
    if runs:
        lines.append(
            f"Jams: {len(jams)}, {sum(r['wall_s'] for r in jams) / 60:.1f} min in all; exit status of the "
            "script's runs of the command (a rerun resumes): " + ", ".join(str(r["exit"]) for r in runs) + "."
        )
        lines.append("")
    if jams:
        lines += ["| order | mu | phi_J mean +- sd | per realization | jammed | steps (max) | wall (min) |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in jams:
            per = ", ".join(f"{p:.4f}" for p in r["phi_J"])
            lines.append(
                f"| {r['order']} | {r['mu']:g} | {_f(r['phi'])} +- {_f(r['phi_std'])} | {per} | "
                f"{r['n_converged']}/{r['n_total']} | {max(r['steps']):,} | {r['wall_s'] / 60:.1f} |"
            )
        lines.append("")
    if rep is None:
        lines.append(f"**Not finished**: {len(jams)} jam(s) recorded; rerunning the script continues the search.")
        return [*lines, ""]
    st = rep["status"]
    if st == "converged":
        lines.append(
            f"**Outcome: mu = {rep['mu']:g} +- {_f(rep['mu_std'], '.3g')}** (simulated phi_J {rep['phi']:.4f} "
            f"+- {_f(rep['phi_std'])}, within {abs(rep['phi'] - rep['target_phi']):.4f} of the target; paired "
            f"d phi_J / d mu = {_f(rep['slope']['dphi_dmu'], '.3g')})."
        )
    else:
        lines.append(f"**Outcome: {st.replace('_', ' ')}.** {rep['message']}")
    if st == "unreachable":
        r = rep["phi_range"]
        lines.append("")
        lines.append(
            f"Reachable range at this d_sp: phi_J({r['mu_max']:g}) = {r['phi_at_mu_max']:.4f} +- "
            f"{_f(r['phi_at_mu_max_std'])} .. phi_J(0) = {r['phi_at_mu0']:.4f} +- {_f(r['phi_at_mu0_std'])}."
        )
    for w in rep.get("warnings", []):
        lines.append(f"\nWarning: {w}")
    fig = ROOT / "docs" / "figures" / f"sand_to_mu_dsp{d_sp:g}.png"
    if (folder / "sand_to_mu.png").is_file():
        shutil.copyfile(folder / "sand_to_mu.png", fig)
    if fig.is_file():
        lines += ["", f"![phi_J vs mu at d_sp {d_sp:g}](../figures/{fig.name})"]
    return [*lines, ""]


def write_report(out: Path, d_sps: list[float], table: Path, info: dict, path: Path) -> None:
    from jamjax.workflows.sand_to_mu import Target, protocol_preset

    t = Target.from_lab_trials(table)
    s = STACK
    cpu = info.get("lscpu", {})
    lines = [
        "# The paper's silica sand through `jamjax calibrate-grains`",
        "",
        "Generated by `scripts/sand_to_mu_silica.py` (rerun it to regenerate; `--report-only` rewrites this "
        "page from the output folders). The method is in the [guide](../sand-to-mu.md).",
        "",
        f"Written {datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}; machine: "
        f"{cpu.get('Model name', info.get('cpu_model'))}, {cpu.get('CPU(s)', info.get('cores'))} CPU(s) "
        f"(shared with other jobs; load {_f(info.get('load_avg_1min'), '.2f')} when the report was written), "
        f"{info['platform']}; Python {info['python']}, jax {info['jax']} ({info['jax_backend']}), jamjax "
        f"{info['jamjax']}, commit {info.get('engine_commit') or os.environ.get('JAMJAX_SOURCE_COMMIT', '?')}.",
        "",
        "## Setup",
        "",
        f"* Target: Table 1 (`{os.path.relpath(table, ROOT)}`), phi_J = {t.phi:.4f} +- {t.std:.4f} (mean "
        f"bulk density {t.details['mean_density_g_cm3']:.4f} g/cm^3 over 2.65); the tolerance of the search "
        "is that std.",
        f"* Stack (standing in for the paper's scan, which is not public): {'x'.join(map(str, s['shape']))} "
        f"voxels of {s['voxel_um']:g} um, irregular grains with log-normal sphere-equivalent diameters, "
        f"number median {s['d50_um']:g} um and sigma {s['sigma_ln']:g}, seed {s['seed']}; matched to the "
        "paper's PSD stand-in (152-777 um, mass basis).",
        "",
        "```bash",
        _show(stack_command(out)),
        "```",
        "",
    ]
    for d in d_sps:
        c = CASES.get(d, DEFAULT_CASE)
        proto = protocol_preset(c["protocol"])
        lines.append(
            f"* Jams at d_sp {d:g}: {c['grains']} grains per periodic box and {c['realizations']} realizations "
            f"per mu (the paper: 50 and 10), the `{c['protocol']}` compression (strain rate {proto.rate:g} per "
            f"increment, KE stop {proto.ke_per_mass:g}, at most {proto.max_steps:,} steps; the paper's is "
            f"slower, Section 5), at most {c['max_jams']} search jams, mu in [0, 1]"
            + (
                "; the grains carved from `--quick`'s subparticle packing (300 subparticles from the fast packing "
                "protocol, every other size given: smaller than a grain at this d_sp, so it is tiled periodically "
                "inside each grain, which repeats its structure)"
                if c["quick_packing"]
                else ""
            )  # fmt: skip
            + ". The same insertions at every mu (paired realizations)."
        )
    lines.append("")
    for d in d_sps:
        lines += _case_section(out, d, table)
    lines += [
        "## Reading it",
        "",
        "* A mu found here belongs to these settings: few grains, two realizations and a compression much "
        "faster than the paper's, which jams looser. It shows the path, not the paper's friction.",
        "* The cases differ in more than d_sp: the d_sp 0.1 boxes hold half the grains and its grains are carved "
        "from a small packing tiled inside each grain, so a difference between their phi_J is not the effect of "
        "d_sp alone.",
        "* Section 7: mu is limited to positive values, so when the frictionless grains jam below the target no "
        "friction helps. The paper's remedy is a small d_sp, whose grains are closer in morphology to the real "
        "ones; a slower compression also jams denser. Whether either reaches the target for these grains only "
        "a run can tell: larger boxes, more realizations, the `default` or `paper` compression.",
        "",
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "sand_silica")
    ap.add_argument("--d-sp", type=float, action="append", dest="d_sps", help="repeat; default 0.2 and 0.1")
    ap.add_argument("--report", type=Path, default=ROOT / "docs" / "reports" / "sand-to-mu.md")
    ap.add_argument("--report-only", action="store_true", help="only rewrite the report from the folders")
    a = ap.parse_args()
    d_sps = a.d_sps or [0.2, 0.1]
    out = a.out.resolve()
    out.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(f"[{datetime.now(UTC).strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)

    table = TABLE1
    if not table.is_file():
        table = out / "table1.csv"
        table.write_text(TABLE1_CSV)
    info = machine()
    if not a.report_only:
        if not (out / "stack.tif").is_file():
            log("writing the synthetic stack")
            subprocess.run(stack_command(out), check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
        for d in d_sps:
            run_case(out, d, table, log)
            write_report(out, d_sps, table, machine(), a.report)
    write_report(out, d_sps, table, info if a.report_only else machine(), a.report)
    log(f"report: {a.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
