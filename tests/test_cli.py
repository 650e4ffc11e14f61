"""The conventions of ``jamjax grains``, ``jamjax calibrate`` and ``jamjax study``.

Choices and defaults in ``--help``; exit codes (0 ok, 2 bad parameters, 1 runtime failure with
"Error: ..." and no traceback, 3 not jammed / work remaining); stdout holding only the result while
progress bars and logs go to stderr (checked in subprocesses, with rich forced to draw its bars);
and ``calibrate --figure``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import typing
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from jamjax import calibration as cal
from jamjax.calibration import plot_calibration
from jamjax.cli import app
from jamjax.workflows import study

ROOT = Path(__file__).resolve().parents[1]
runner = CliRunner()
SPHERE = ["--sphericity", "1", "--roundness", "1", "--roughness", "0"]
GRAIN = ["--sphericity", "0.9", "--roundness", "0.8", "--roughness", "0.03"]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _invoke(args, **kw):
    return runner.invoke(app, [str(a) for a in args], **kw)


def _failed_cleanly(r, code: int) -> None:
    """Exit ``code`` with an "Error: ..." line on stderr and no traceback anywhere."""
    assert r.exit_code == code, r.output
    assert "Error: " in r.stderr and "Error: " not in r.stdout and "Traceback" not in r.output, r.output
    assert not isinstance(r.exception, Exception) or isinstance(r.exception, SystemExit), r.exception


def _garbage(path: Path) -> Path:
    path.write_bytes(b"this is not an npz archive\n")
    return path


# --------------------------------------------------------------------------------------- --help
def _command(*names):
    cmd = typer.main.get_command(app)
    for n in names:
        cmd = cmd.commands[n]
    return cmd


@pytest.mark.parametrize(
    ("names", "expected"),
    [
        (("grains", "build"), ["rough|smooth", "[default: rough]", "[default: sphere]", "at least 500", "--n-grains"]),
        (("grains", "info"), ["--json", "library"]),
        (
            ("calibrate",),
            [
                "paper|refit",
                "delta|sample|bootstrap|none",
                "[default: refit]",
                "[default: delta]",
                "(from --morphology)",
                "(no figure)",
                "--realizations",
                "-r",
                "--grains",
                "--seed",
                "[default: 200]",
                "--figure",
            ],
        ),
        (
            ("study",),
            [
                "quick|paper",
                "regular_rough|regular_smooth|irregular",
                "[default: quick]",
                "(out/study_<preset>)",
                "(quick 12; paper 50)",
                "--realizations",
                "-r",
                "--seed",
            ],
        ),
    ],
)
def test_help_lists_choices_and_defaults(monkeypatch, names, expected):
    import typer.rich_utils

    monkeypatch.setattr(typer.rich_utils, "MAX_WIDTH", 400)  # one line per option: nothing wraps
    r = _invoke([*names, "--help"])
    assert r.exit_code == 0, r.output
    for s in expected:
        assert s in r.stdout, f"{s!r} not in jamjax {' '.join(names)} --help"
    assert "--jam-seed" not in r.stdout and "[default: None]" not in r.stdout


@pytest.mark.parametrize("names", [("grains", "build"), ("grains", "info"), ("calibrate",), ("study",)])
def test_every_none_default_says_what_it_means(names):
    """An option whose default is None shows what None stands for; choices are enums; files are Paths."""
    for p in _command(*names).params:
        if p.param_type_name != "option" or p.required or p.is_flag or p.name == "help":
            continue
        if p.default is None or p.default == []:
            assert isinstance(p.show_default, str) and p.show_default, f"--{p.name} hides what its default means"


def test_no_choice_or_path_option_is_a_plain_string():
    """The only string options left are --envelope (sphere | FILE) and the --types list (repeat or commas)."""
    from jamjax.cli import calibrate, grains, study

    for fn in (grains.grains_build_cmd, grains.grains_info_cmd, calibrate.calibrate_cmd, study.study_cmd):
        for name, ann in typing.get_type_hints(fn).items():
            if name in ("envelope", "types", "return"):
                continue
            assert ann is not str and str not in typing.get_args(ann), f"{fn.__name__} {name} is a plain string"


# --------------------------------------------------------------------------------------- exit 2
@pytest.mark.parametrize(
    "args",
    [
        ["grains", "build", "--out", "{tmp}/l.npz", "--surface", "bumpy"],
        ["grains", "build", "--out", "{tmp}/l.npz", "--d-sp", "1.5"],
        ["grains", "build", "--out", "{tmp}/l.txt"],
        ["grains", "build", "--out", "{tmp}/l.npz", "--n-grains", "0"],
        ["grains", "build", "--out", "{tmp}/l.npz", "--envelope", "{tmp}/missing.npz"],
        ["grains", "info", "{tmp}/missing.npz"],
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--coefficients", "printed"],
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--uncertainty", "jackknife"],
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--samples", "5"],
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--tol", "0"],
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--target-std", "-0.1"],
        ["calibrate", "--target-phi", "1.5", *GRAIN],
        ["calibrate", "--target-phi", "0.55", "--sphericity", "0.9"],
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--figure", "{tmp}/cal.jpg"],
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--iterate"],
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--library", "{tmp}/garbage.npz"],
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--verify", "--library", "{tmp}/missing.npz"],
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--verify", "-r", "0"],
        ["calibrate", "--target-phi", "0.70", *GRAIN, "--verify"],  # unreachable: nothing to simulate
        ["calibrate", "--target-phi", "0.55", *GRAIN, "--jam-seed", "1"],  # gone: --seed seeds everything
        ["study", "--out", "{tmp}/s", "--preset", "nope"],
        ["study", "--out", "{tmp}/s", "--types", "regular_rough,bogus"],
        ["study", "--out", "{tmp}/s", "--max-cases", "0"],
        ["study", "--out", "{tmp}/s", "--rate", "-1"],
        ["study", "--out", "{tmp}/s", "--damping-time", "0"],
        ["study", "--out", "{tmp}/s", "--nu", "0.5"],
        ["study", "--out", "{tmp}/s", "--packing-n", "1"],
        ["study", "--out", "{tmp}/s", "--packing-p", "0"],
        ["jam", "--n", "8", "--damping-time", "-1"],
        ["study", "--out", "{tmp}/s", "--grains", "1"],
        ["study", "--out", "{tmp}/s", "--d-sp", "1.5"],
        ["study", "--out", "{tmp}/s", "--preset", "paper"],  # irregular cases without --envelopes
        ["study", "--out", "{tmp}/s", "--envelopes", "{tmp}/missing.npz"],
    ],
)
def test_bad_parameters_exit_2(tmp_path, args):
    _garbage(tmp_path / "garbage.npz")
    r = _invoke([a.format(tmp=tmp_path) for a in args])
    assert r.exit_code == 2, r.output
    assert "Invalid value" in r.output or "No such option" in r.output or "Missing" in r.output, r.output
    assert "Traceback" not in r.output
    assert not (tmp_path / "l.npz").exists() and not (tmp_path / "s" / "cases.jsonl").exists()


def test_study_folder_with_other_settings_is_a_bad_out(tmp_path):
    study.run_study(study.preset("quick"), tmp_path, _fake_case, progress=False)
    r = _invoke(["study", "--out", tmp_path, "--grains", "20", "--no-plot"])
    assert r.exit_code == 2 and "other settings" in r.output and "--out" in r.output, r.output


# --------------------------------------------------------------------------------------- exit 1
def test_unreadable_library_exits_1(tmp_path):
    lib = _garbage(tmp_path / "lib.npz")
    _failed_cleanly(_invoke(["grains", "info", lib]), 1)
    _failed_cleanly(_invoke(["jam", "--library", lib, "--grains", "4"]), 1)
    _failed_cleanly(_invoke(["calibrate", "--target-phi", "0.55", *GRAIN, "--verify", "--library", lib]), 1)


def test_unreadable_envelope_and_morphology_files_exit_1(tmp_path):
    env = _garbage(tmp_path / "e.npz")
    _failed_cleanly(_invoke(["grains", "build", "--envelope", env, "--out", tmp_path / "l.npz"]), 1)
    assert not (tmp_path / "l.npz").exists()
    m = tmp_path / "m.json"
    m.write_text("{not json")
    _failed_cleanly(_invoke(["calibrate", "--target-phi", "0.55", "--morphology", m]), 1)
    m.write_text(json.dumps({"sphericity": 0.9}))
    _failed_cleanly(_invoke(["calibrate", "--target-phi", "0.55", "--morphology", m]), 1)


def test_unwritable_output_exits_1(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    _failed_cleanly(_invoke(["calibrate", "--target-phi", "0.55", *GRAIN, "--out", blocker / "cal.json"]), 1)
    _failed_cleanly(_invoke(["calibrate", "--target-phi", "0.55", *GRAIN, "--figure", blocker / "cal.png"]), 1)


def test_corrupt_study_folder_exits_1(tmp_path, monkeypatch):
    monkeypatch.setattr(study, "default_case_fn", lambda envelopes=None: _fake_case)
    (tmp_path / "cases.jsonl").write_text("garbage\n")
    _failed_cleanly(_invoke(["study", "--out", tmp_path, "--no-plot", "--no-progress"]), 1)
    (tmp_path / "cases.jsonl").unlink()
    (tmp_path / "study.json").write_text("{garbage")
    _failed_cleanly(_invoke(["study", "--out", tmp_path, "--no-plot", "--no-progress"]), 1)


# --------------------------------------------------------------------------------------- exit 3
class _FakeResult:
    def __init__(self, phi, converged):
        self.phi_J, self.converged = list(phi), list(converged)

    def to_dict(self):
        return {"phi_J": self.phi_J, "converged": self.converged}


def _fake_spheres(jams_below: float = 10.0):
    """A ``sphere_jam_function`` stand-in: phi = 0.54 + 0.10 / (1 + mu / 0.15), jammed only below a mu."""

    def factory(n, realizations, seed, progress=False):
        def f(mu):
            phi = 0.54 + 0.10 / (1 + mu / 0.15)
            return _FakeResult([phi - 0.001, phi + 0.001][:realizations], [mu < jams_below] * realizations)

        f.description = "fake spheres"
        return f

    return factory


def _fake_case(case, settings, folder):
    phis = [0.6 - 0.1 * case.mu] * case.realizations
    return study.CaseOutcome(phis, [True] * len(phis), {"sphericity": 0.9, "roundness": 0.8, "roughness": 0.03})


def test_calibrate_verify_where_nothing_jams_exits_3_with_the_report(tmp_path, monkeypatch):
    monkeypatch.setattr(cal, "sphere_jam_function", _fake_spheres(jams_below=0.0))
    out = tmp_path / "cal.json"
    r = _invoke(["calibrate", "--target-phi", "0.58", *SPHERE, "--verify", "--json", "--out", out])
    assert r.exit_code == 3, r.output
    rep = json.loads(r.stdout)  # stdout still holds the JSON, and only it
    assert rep["mu"] > 0 and "no realization jammed" in rep["verify"]["error"]
    assert json.loads(out.read_text()) == rep and "not jammed" in r.stderr


def test_study_with_cases_remaining_exits_3_with_json_on_stdout_and_logs_on_stderr(tmp_path, monkeypatch):
    monkeypatch.setattr(study, "default_case_fn", lambda envelopes=None: _fake_case)
    r = _invoke(["study", "--out", tmp_path, "--max-cases", "1", "--no-plot", "--json"])  # progress bar on
    assert r.exit_code == 3, r.output
    rep = json.loads(r.stdout)
    assert (rep["done"], rep["remaining"]) == (1, 1)
    assert "1 to run" in r.stderr and "phi_J = " in r.stderr
    r = _invoke(["study", "--out", tmp_path, "--no-plot"])
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith("2/2 cases done") and "to run" not in r.stdout and "to run" in r.stderr


def _settings_seen(monkeypatch) -> list:
    """The StudySettings each case of a `jamjax study` run gets (the cases faked)."""
    seen = []

    def case_fn(case, settings, folder):
        seen.append(settings)
        return _fake_case(case, settings, folder)

    monkeypatch.setattr(study, "default_case_fn", lambda envelopes=None: case_fn)
    return seen


def test_study_damping_time_reaches_the_protocol_and_the_manifest(tmp_path, monkeypatch):
    seen = _settings_seen(monkeypatch)
    r = _invoke(["study", "--out", tmp_path, "--max-cases", "1", "--damping-time", "250", "--no-plot", "--no-progress"])
    assert r.exit_code == 3, r.output
    assert [st.jam.damping_time for st in seen] == [250.0]
    assert json.loads((tmp_path / "study.json").read_text())["settings"]["jam"]["damping_time"] == 250.0


def test_study_contact_law_and_packing_options_reach_the_settings(tmp_path, monkeypatch):
    seen = _settings_seen(monkeypatch)
    args = ["--nu", "0.1", "--packing-n", "900", "--packing-p", "1e-4", "--max-cases", "1"]
    r = _invoke(["study", "--out", tmp_path, *args, "--no-plot", "--no-progress"])
    assert r.exit_code == 3, r.output
    assert [(st.nu, st.packing_n, st.packing_p) for st in seen] == [(0.1, 900, 1e-4)]
    got = json.loads((tmp_path / "study.json").read_text())["settings"]
    assert (got["nu"], got["packing_n"], got["packing_p"]) == (0.1, 900, 1e-4)
    r = _invoke(["study", "--out", tmp_path, "--nu", "0.2", "--no-plot", "--no-progress"])
    assert r.exit_code == 2 and "other settings" in r.output  # a resumed folder keeps its settings


def test_study_wall_amplitude_reaches_the_settings_of_smooth_grains_only(tmp_path, monkeypatch):
    seen = _settings_seen(monkeypatch)
    args = ["--types", "regular_smooth", "--wall-amplitude", "2", "--max-cases", "1", "--no-plot", "--no-progress"]
    r = _invoke(["study", "--out", tmp_path / "s", *args])
    assert r.exit_code == 3, r.output
    assert [st.wall_amplitude for st in seen] == [2.0]
    r = _invoke(["study", "--out", tmp_path / "r", "--wall-amplitude", "2", "--no-plot", "--no-progress"])
    assert r.exit_code == 2 and "regular_smooth" in r.output  # the quick preset's rough grains have no wall
    r = _invoke(["study", "--out", tmp_path / "n", "--types", "regular_smooth", "--wall-amplitude", "-1"])
    assert r.exit_code == 2
    r = _invoke(["study", "--out", tmp_path / "f", *args[:2], "--wall-fraction", "0.3", *args[4:]])
    assert r.exit_code == 3, r.output
    assert [(st.wall_fraction, st.wall_amplitude) for st in seen[1:]] == [(0.3, None)]
    for bad in (["--wall-fraction", "0.5"], ["--wall-fraction", "0.3", "--wall-amplitude", "2"]):
        r = _invoke(["study", "--out", tmp_path / "b", "--types", "regular_smooth", *bad, "--no-plot"])
        assert r.exit_code == 2, r.output


def test_a_study_from_before_the_wall_fraction_resumes_only_with_its_wall(tmp_path, monkeypatch):
    """Its manifest says no amplitude, which meant half a subparticle diameter then: resumed as it was written,
    the folder is refused (the default wall is another grain); with that amplitude it resumes."""
    seen = _settings_seen(monkeypatch)
    args = ["study", "--out", tmp_path, "--types", "regular_smooth", "--max-cases", "1", "--no-plot", "--no-progress"]
    assert _invoke(args).exit_code == 3
    path = tmp_path / "study.json"
    old = json.loads(path.read_text())
    del old["settings"]["wall_fraction"]
    path.write_text(json.dumps(old))
    r = _invoke(args)
    assert r.exit_code == 2 and "other settings" in r.output, r.output
    r = _invoke([*args, "--wall-amplitude", "0.5"])
    assert r.exit_code == 0, r.output  # the second (last) case ran
    assert seen[-1].wall_amplitude == 0.5


# --------------------------------------------------------------------------------------- --figure
def _png(p) -> bool:
    p = Path(p)
    return p.is_file() and p.read_bytes()[:8] == PNG_MAGIC


def test_calibrate_figure_reachable_and_unreachable(tmp_path):
    for target, reachable in (("0.55", True), ("0.70", False)):
        fig = tmp_path / f"cal_{target}.png"
        r = _invoke(["calibrate", "--target-phi", target, *GRAIN, "--target-std", "0.005", "--figure", fig, "--json"])
        assert r.exit_code == 0, r.output
        rep = json.loads(r.stdout)
        assert rep["reachable"] is reachable and rep["figure"] == str(fig) and _png(fig)
    r = _invoke(["calibrate", "--target-phi", "0.55", *GRAIN, "--figure", tmp_path / "sub" / "text.png"])
    assert r.exit_code == 0 and f"figure written to {tmp_path / 'sub' / 'text.png'}" in r.stdout
    assert _png(tmp_path / "sub" / "text.png")


def test_calibrate_figure_with_verify_points(tmp_path, monkeypatch):
    monkeypatch.setattr(cal, "sphere_jam_function", _fake_spheres())
    fig = tmp_path / "verify.png"
    r = _invoke(["calibrate", "--target-phi", "0.58", *SPHERE, "--verify", "--iterate", "--tol", "1e-3",
                 "--figure", fig, "--json"])  # fmt: skip
    assert r.exit_code == 0, r.output
    assert len(json.loads(r.stdout)["verify"]["iterations"]) >= 2 and _png(fig)


def test_plot_calibration_refuses_a_bad_suffix_and_a_non_report(tmp_path):
    rep = cal.calibrate_report(0.9, 0.8, 0.03, 0.55)
    for bad in ("cal.jpg", "cal.pdf", "cal"):
        with pytest.raises(ValueError, match=r"\.png"):
            plot_calibration(rep, tmp_path / bad)
        assert not (tmp_path / bad).exists()
    with pytest.raises(ValueError, match="not a calibration report"):
        plot_calibration({"mu": 0.1}, tmp_path / "x.png")
    assert plot_calibration(rep, tmp_path / "ok.png") == tmp_path / "ok.png" and _png(tmp_path / "ok.png")
    assert not list(tmp_path.glob(".*.tmp"))  # written through atomic_open


def test_plot_calibration_unreachable_draws_no_mu(tmp_path):
    rep = cal.calibrate_report(0.9, 0.8, 0.03, 0.70)
    assert not rep["reachable"] and rep["mu"] is None
    assert _png(plot_calibration(rep, tmp_path / "u.png"))


# --------------------------------------------------------------------------------------- stderr only
def _run(args, tmp_path, **env):
    """``jamjax ARGS`` in a fresh interpreter, rich told it draws on an interactive terminal."""
    e = dict(os.environ, JAX_PLATFORMS="cpu", TTY_COMPATIBLE="1", TTY_INTERACTIVE="1", COLUMNS="120", **env)
    e["PYTHONPATH"] = os.pathsep.join([str(ROOT), e.get("PYTHONPATH", "")])
    code = "from jamjax.cli import main; main()"
    return subprocess.run(
        [sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, cwd=tmp_path, env=e, timeout=600
    )


def test_grains_build_progress_goes_to_stderr(tmp_path, monkeypatch):
    from jamjax.grains import lattice_packing, packing_cache_path

    cache = tmp_path / "cache"
    monkeypatch.setenv("JAMJAX_CACHE", str(cache))  # a pre-seeded packing cache: no engine run
    pk = lattice_packing(5, "fcc", jitter=0.05, seed=0)
    pk.save(packing_cache_path(pk.n, seed=0))
    out = tmp_path / "lib.npz"
    args = ["grains", "build", "--d-sp", "0.25", "--packing-n", pk.n, "--out", out, "--progress"]
    r = _run(args, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "packing 1/1" in r.stderr and "building rough grains" in r.stderr
    lines = r.stdout.splitlines()
    assert lines[-1] == f"library written to {out}" and len(lines) == 3  # header, one grain, the file
    assert "packing" not in r.stdout and "building" not in r.stdout and "\x1b" not in r.stdout
    r = _run(["grains", "info", out, "--json"], tmp_path)
    assert r.returncode == 0 and len(json.loads(r.stdout)) == 1


@pytest.mark.slow
def test_calibrate_json_with_verify_progress_is_valid_json(tmp_path):
    """A real --verify run (32 spheres, one realization), progress bar on: stdout parses as the report."""
    args = ["calibrate", "--target-phi", "0.6", *SPHERE, "--verify", "--n", "32", "-r", "1", "--json", "--progress"]
    r = _run(args, tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads(r.stdout)
    assert rep["reachable"] and rep["verify"]["iterations"][0]["mu"] == pytest.approx(rep["mu"])
    assert "jamming" in r.stderr and "\x1b" not in r.stdout


def test_a_second_jam_loads_the_per_processor_cache_and_logs_no_xla_lines(tmp_path):
    """The compilation cache lives in ``<cache>/xla/<processor>``; a second ``jamjax jam`` loads from it,
    and XLA's C++ log (which on some CPUs calls every loaded executable a machine mismatch) stays off stderr."""
    import re

    from jamjax._cache import host_tag

    args = ["jam", "--n", "32", "-r", "1", "--kernel", "jax", "--max-steps", "300", "--no-progress"]
    env = {"JAMJAX_CACHE": str(tmp_path / "cache"), "JAMJAX_XLA_CACHE": ""}
    runs = [_run(args, tmp_path, **env) for _ in range(2)]
    folder = tmp_path / "cache" / "xla" / host_tag()
    assert folder.is_dir() and len(list(folder.iterdir())) > 10
    xla_log = re.compile(r"^[IWEF]\d{4} \d\d:\d\d:\d\d\.\d+ +\d+ \S+\.cc:\d+\]", re.M)  # absl's line prefix
    for r in runs:
        assert r.returncode == 3, r.stderr[-3000:]  # a budget of 300 steps does not jam: exit 3, not a crash
        assert not xla_log.search(r.stderr), r.stderr[:2000]
