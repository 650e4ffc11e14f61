"""CLI of the physical-grains stage: `jamjax ct synth|segment|library` and `jamjax lab`."""

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from jamjax.cli import app

TABLE1 = Path(__file__).resolve().parents[2] / "shared" / "data" / "lab_astm_d7481_table1.csv"
runner = CliRunner()


def test_lab_single_trial_json():
    # Trial 1 of Table 1: height implied by 1.532 g/cm^3 (24.937 mm)
    r = runner.invoke(app, ["lab", "--mass-g", "29.2085", "--diameter-mm", "31.20", "--height-mm", "24.937", "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    assert rep["density_g_cm3"] == pytest.approx(1.532, abs=5e-4)
    assert rep["phi"] == pytest.approx(1.532 / 2.65, abs=5e-4)
    assert rep["density_unc_g_cm3"] > 0


def test_lab_trials_and_errors():
    if TABLE1.is_file():
        r = runner.invoke(app, ["lab", "--trials", str(TABLE1), "--json"])
        assert r.exit_code == 0, r.output
        rep = json.loads(r.output)
        assert round(rep["mean_density_g_cm3"], 3) == 1.567 and round(rep["phi"], 3) == 0.591
    r = runner.invoke(app, ["lab", "--mass-g", "10"])
    assert r.exit_code != 0 and "height" in r.output
    r = runner.invoke(app, ["lab", "--mass-g", "-1", "--height-mm", "10"])
    assert r.exit_code != 0


def test_ct_synth_segment_library(tmp_path):
    stack = tmp_path / "s.tif"
    r = runner.invoke(app, ["ct", "synth", str(stack), "--shape", "48", "48", "48", "--json"])
    assert r.exit_code == 0, r.output
    n_whole = json.loads(r.output)["n_whole"]
    r = runner.invoke(
        app, ["ct", "segment", str(stack), "--min-separation-um", "78", "--out", str(tmp_path / "seg"), "--json"]
    )
    assert r.exit_code == 0, r.output
    rep = json.loads(r.output)
    assert rep["voxel_size_um"] == pytest.approx(13.0)  # read from the TIFF tags
    assert n_whole - 2 <= rep["n_grains"] <= n_whole
    assert len(rep["equivalent_diameter_um"]) == rep["n_grains"]
    assert (tmp_path / "seg" / "envelopes.npz").is_file()
    assert json.loads((tmp_path / "seg" / "segmentation.json").read_text())["n_grains"] == rep["n_grains"]
    r = runner.invoke(
        app,
        [
            "ct",
            "library",
            str(stack),
            "--out",
            str(tmp_path / "lib"),
            "--min-separation-um",
            "78",
            "--ref-lognormal",
            "200",
            "0.2",
            "--basis",
            "number",
            "--json",
        ],
    )
    assert r.exit_code == 0, r.output
    lib = json.loads(r.output)
    assert lib["n_envelopes"] == rep["n_grains"] and 1 <= lib["n_selected"] <= lib["n_envelopes"]
    assert lib["rmse_final_pct"] <= lib["rmse_initial_pct"] + 1e-9
    for f in ("envelopes_selected.npz", "psd.png", "library.json"):
        assert (tmp_path / "lib" / f).is_file()


def test_ct_segment_bad_input(tmp_path):
    r = runner.invoke(app, ["ct", "segment", str(tmp_path / "missing.tif"), "--voxel-um", "13"])
    assert r.exit_code == 2 and "Invalid value" in r.output  # typer.BadParameter, not a traceback
