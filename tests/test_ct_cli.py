"""CLI of the physical-grains stage: `jamjax ct synth|segment|library` and `jamjax lab`.

Exit status: 0 success, 2 a bad option (typer usage error), 1 a runtime failure (message, no traceback);
stdout holds only the result.
"""

import json
import re
import struct
from pathlib import Path

import numpy as np
import pytest
import tifffile
from typer.testing import CliRunner

from jamjax.cli import app
from jamjax.physical import ct, lab

TABLE1 = Path(__file__).resolve().parents[2] / "shared" / "data" / "lab_astm_d7481_table1.csv"
runner = CliRunner()


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk; fails unless the file starts with the PNG signature."""
    head = Path(path).read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


def invoke(args):
    """Run the CLI; an exception escaping the command (a traceback for the user) fails the test."""
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    return r


def flat(text: str) -> str:
    """Text with rich's panel borders removed and line wrapping undone (words joined by single spaces)."""
    return " ".join(re.sub("[│╭╮╰╯─]", " ", text).split())


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """A 48^3 synthetic stack written by `jamjax ct synth --json` (stdout must be the JSON alone)."""
    stack = tmp_path_factory.mktemp("ct") / "s.tif"
    r = invoke(["ct", "synth", stack, "--shape", "48", "48", "48", "--json"])
    assert r.exit_code == 0, r.output
    return stack, json.loads(r.stdout)


def test_ct_synth_json_stdout_parses(synth):
    stack, rep = synth
    assert rep["stack"] == str(stack) and stack.is_file()
    assert Path(rep["truth"]).is_file()
    assert 0 < rep["n_whole"] <= rep["n_grains"]
    assert rep["voxel_size_um"] == 13.0


def test_ct_segment_and_library(synth, tmp_path):
    stack, truth = synth
    n_whole = truth["n_whole"]
    r = invoke(["ct", "segment", stack, "--min-separation-um", "78", "--out", tmp_path / "seg", "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["voxel_size_um"] == pytest.approx(13.0)  # read from the TIFF tags
    assert rep["file_voxel_zyx_um"] == pytest.approx([13.0, 13.0, 13.0]) and rep["resampled_from_shape"] is None
    assert n_whole - 2 <= rep["n_grains"] <= n_whole
    assert len(rep["equivalent_diameter_um"]) == rep["n_grains"]
    assert (tmp_path / "seg" / "envelopes.npz").is_file()
    assert json.loads((tmp_path / "seg" / "segmentation.json").read_text())["n_grains"] == rep["n_grains"]
    r = invoke(
        [
            "ct",
            "library",
            stack,
            "--out",
            tmp_path / "lib",
            "--min-separation-um",
            "78",
            "--ref-d50-um",
            "200",
            "--ref-sigma-ln",
            "0.2",
            "--basis",
            "number",
            "--json",
        ]
    )
    assert r.exit_code == 0, r.output
    lib = json.loads(r.stdout)
    assert lib["basis"] == "number" and lib["reference"].startswith("log-normal")
    assert lib["n_envelopes"] == rep["n_grains"] and 1 <= lib["n_selected"] <= lib["n_envelopes"]
    assert lib["rmse_final_pct"] <= lib["rmse_initial_pct"] + 1e-9
    for f in ("envelopes_selected.npz", "psd.png", "library.json"):
        assert (tmp_path / "lib" / f).is_file()


def test_ct_segment_figure_draws_the_middle_slice(synth, tmp_path, monkeypatch):
    stack, _ = synth
    seen = {}
    real = ct.slice_overlay

    def spy(grey, labels, kept_labels=None, **kw):
        seen.update(grey=np.array(grey), labels=np.array(labels), kept=sorted(kept_labels))
        return real(grey, labels, kept_labels, **kw)

    monkeypatch.setattr(ct, "slice_overlay", spy)
    fig = tmp_path / "figs" / "seg.png"
    r = invoke(["ct", "segment", stack, "--min-separation-um", "78", "--figure", fig, "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["figure"] == str(fig)
    w, h = png_size(fig)
    assert 400 <= w <= 1500 and 400 <= h <= 1500
    # the slice drawn is the stack's middle z slice, with that slice of the same segmentation's labels
    data = tifffile.imread(stack)
    np.testing.assert_array_equal(seen["grey"], data[data.shape[0] // 2])
    seg = ct.segment_stack(ct.read_stack(stack), min_separation_um=78.0)
    np.testing.assert_array_equal(seen["labels"], seg.labels[data.shape[0] // 2])
    assert seen["kept"] == sorted(e.label for e in seg.envelopes) and len(seen["kept"]) == rep["n_grains"]


def test_ct_anisotropic_stack_through_the_cli(synth, tmp_path):
    stack, _ = synth
    data = tifffile.imread(stack)[::2]  # every other slice: z spacing 26 um
    aniso = tmp_path / "aniso.tif"
    tifffile.imwrite(
        aniso, data, imagej=True, resolution=(1 / 13.0, 1 / 13.0), metadata={"spacing": 26.0, "unit": "um"}
    )
    r = invoke(["ct", "segment", aniso])
    assert r.exit_code == 2
    assert "--resample-isotropic" in flat(r.stderr) and "26, 13, 13" in flat(r.stderr)
    r = invoke(["ct", "segment", aniso, "--voxel-um", "13"])
    assert r.exit_code == 2 and "cannot override" in flat(r.stderr)
    r = invoke(["ct", "segment", aniso, "--resample-isotropic", "--min-separation-um", "78", "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)  # the resampling note went to stderr
    assert "resampled" in flat(r.stderr)
    assert rep["voxel_size_um"] == pytest.approx(13.0)
    assert rep["resampled_from_shape"] == [24, 48, 48] and rep["shape"] == [47, 48, 48]
    assert rep["n_grains"] >= 1


@pytest.mark.parametrize(
    "args,words",
    [
        (["library", "{stack}", "--out", "{tmp}", "--basis", "volume"], ["volume"]),
        (["segment", "{stack}", "--threshold", "bright"], ["otsu"]),
        (["segment", "{stack}", "--presmooth-vox", "-1"], ["presmooth"]),
        (["segment", "{stack}", "--voxel-um", "0"], ["positive"]),
        (["segment", "{stack}", "--figure", "{tmp}/seg.jpg"], [".png"]),
        (["segment", "{tmp}/missing.tif", "--voxel-um", "13"], ["does not exist"]),
        (["segment", "{stack}", "--presmooth", "1"], ["presmooth"]),  # old flag name
        (["segment", "{stack}", "--dark-grain"], ["dark-grain"]),
        (["library", "{stack}", "--out", "{tmp}", "--ref-sigma-ln", "0.3"], ["--ref-d50-um"]),
    ],
)
def test_ct_bad_options_exit_2(synth, tmp_path, args, words):
    stack, _ = synth
    args = ["ct"] + [a.format(stack=stack, tmp=tmp_path) for a in args]
    r = invoke(args)
    assert r.exit_code == 2, r.output
    for w in words:
        assert w in flat(r.stderr), r.stderr


def test_ct_runtime_failures_exit_1(synth, tmp_path):
    stack, _ = synth
    bad = tmp_path / "bad.tif"
    bad.write_bytes(b"not a tiff at all")
    r = invoke(["ct", "segment", bad, "--voxel-um", "13"])
    assert r.exit_code == 1 and "cannot read TIFF" in flat(r.stderr) and r.stdout == ""
    # every grain below the size floor: nothing segmented
    fig = tmp_path / "empty.png"
    r = invoke(["ct", "segment", stack, "--min-voxels", "100000000", "--figure", fig, "--json"])
    assert r.exit_code == 1 and "no grains segmented" in flat(r.stderr) and r.stdout == ""
    assert fig.is_file()  # the picture of what was found is still drawn
    r = invoke(["ct", "library", stack, "--out", tmp_path / "lib", "--threshold", "255"])
    assert r.exit_code == 1 and "no material" in flat(r.stderr)


def test_help_lists_choices_and_defaults():
    r = invoke(["ct", "library", "--help"])
    out = flat(r.stdout)
    assert r.exit_code == 0 and "mass|number" in out and "--bright-grains" in out and "--dark-grains" in out
    assert "--presmooth-vox" in out and "[default: 117.0]" in out and "from the file's metadata" in out
    r = invoke(["lab", "--help"])
    out = flat(r.stdout)
    assert "--bottom-row-px" in out and "--solid-density-g-cm3" in out and "[default: 31.2]" in out


def test_lab_single_trial_json():
    # Trial 1 of Table 1: height implied by 1.532 g/cm^3 (24.937 mm)
    r = invoke(["lab", "--mass-g", "29.2085", "--diameter-mm", "31.20", "--height-mm", "24.937", "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["density_g_cm3"] == pytest.approx(1.532, abs=5e-4)
    assert rep["phi"] == pytest.approx(1.532 / 2.65, abs=5e-4)
    assert rep["density_unc_g_cm3"] > 0


def test_lab_trials_and_errors(tmp_path):
    if TABLE1.is_file():
        r = invoke(["lab", "--trials", TABLE1, "--json"])
        assert r.exit_code == 0, r.output
        rep = json.loads(r.stdout)
        assert round(rep["mean_density_g_cm3"], 3) == 1.567 and round(rep["phi"], 3) == 0.591
        r = invoke(["lab", "--trials", TABLE1, "--mass-g", "3"])
        assert r.exit_code == 2 and "--trials" in flat(r.stderr)
    r = invoke(["lab", "--mass-g", "10"])
    assert r.exit_code == 2 and "--height-mm" in flat(r.stderr)
    r = invoke(["lab", "--mass-g", "-1", "--height-mm", "10"])
    assert r.exit_code == 2 and "positive" in flat(r.stderr)
    r = invoke(["lab", "--mass-g", "10", "--height-mm", "10", "--figure", tmp_path / "f.png"])
    assert r.exit_code == 2 and "--image" in flat(r.stderr)
    csv = tmp_path / "t.csv"
    csv.write_text("mass,rho\n1,2\n")
    r = invoke(["lab", "--trials", csv])
    assert r.exit_code == 1 and "mass_g" in flat(r.stderr)


def test_lab_image_figure(tmp_path):
    import cv2

    img, truth = lab.synthetic_side_image()
    side = tmp_path / "side.png"
    assert cv2.imwrite(str(side), img)
    fig = tmp_path / "out" / "bed.png"
    r = invoke(["lab", "--mass-g", "5", "--image", side, "--px-per-mm", "64.9", "--figure", fig, "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    h_true = (truth["bottom_row"] - 0.5 * (truth["upper_row"] + truth["lower_row"])) / 64.9
    assert rep["height_mm"] == pytest.approx(h_true, abs=2 / 64.9)
    assert rep["bed_height"]["bottom_row"] == pytest.approx(truth["bottom_row"], abs=1.5)
    assert rep["figure"] == str(fig)
    w, h = png_size(fig)
    assert 400 <= w <= 1500 and 400 <= h <= 1500
    # a row below the image is an option error; an image without a bed a runtime failure
    r = invoke(["lab", "--mass-g", "5", "--image", side, "--bottom-row-px", "1000"])
    assert r.exit_code == 2 and "below the image" in flat(r.stderr)
    bare = np.full((100, 80), 200, np.uint8)
    bare[90:] = 20
    cv2.imwrite(str(tmp_path / "flat.png"), bare)
    r = invoke(["lab", "--mass-g", "5", "--image", tmp_path / "flat.png"])
    assert r.exit_code == 1 and "no edge" in flat(r.stderr) and r.stdout == ""
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"no image here")
    r = invoke(["lab", "--mass-g", "5", "--image", junk])
    assert r.exit_code == 1 and "cannot read image" in flat(r.stderr)


def test_ct_library_carving_progress_stays_off_stdout(synth, tmp_path, monkeypatch):
    """The carving step's progress output goes to stderr: stdout is still the JSON report alone."""
    stack, _ = synth
    carved = {}

    def fake_bpm_library(envelopes, d_sp, out, **kw):
        print("building grains ━━━━━━━━ 3/3")  # what a rich progress bar on the default console writes
        carved.update(n=len(envelopes), d_sp=d_sp, out=out)
        return list(envelopes)

    monkeypatch.setattr(ct, "bpm_library", fake_bpm_library)
    r = invoke(["ct", "library", stack, "--out", tmp_path, "--min-separation-um", "78", "--d-sp", "0.25", "--json"])
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert "building grains" in r.stderr
    assert carved["n"] == rep["n_selected"] and carved["d_sp"] == 0.25
    assert rep["bpm_library"].startswith(f"{rep['n_selected']} grains at d_sp = 0.25")
    r = invoke(["ct", "library", stack, "--out", tmp_path, "--d-sp", "1.5"])
    assert r.exit_code == 2 and "below 1" in flat(r.stderr)
