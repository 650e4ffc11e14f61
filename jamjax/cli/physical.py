"""``jamjax ct`` and ``jamjax lab``: micro-CT stacks (Section 3.1) and ASTM D7481 bulk density (Section 2).

Exit status: 0 on success; 2 for a bad or missing option (typer's usage error, with the message: also an
unknown or anisotropic voxel size, which an option resolves); 1 for a runtime failure (an unreadable or
malformed file, nothing segmented, no bed found in the image), with its message on stderr and no traceback.
stdout holds only the result (its text or, with ``--json``, its JSON); progress bars and logs go to stderr.
"""

from __future__ import annotations

import contextlib
import math
import sys
from enum import StrEnum
from pathlib import Path
from typing import NoReturn

import typer

from jamjax.cli._app import app, emit

ct_app = typer.Typer(
    no_args_is_help=True, help="Micro-CT stacks: synthetic stacks, segmentation, PSD-matched envelope libraries."
)
app.add_typer(ct_app, name="ct")


class Basis(StrEnum):
    """Basis of a cumulative particle-size distribution."""

    mass = "mass"
    number = "number"


# ------------------------------------------------------------------------------------------------
# Validation (exit 2) and runtime failure (exit 1)
# ------------------------------------------------------------------------------------------------
def _fail(exc: Exception | str) -> NoReturn:
    """A runtime failure: its message on stderr, exit status 1 (no traceback)."""
    typer.echo(f"Error: {exc}", err=True)
    raise typer.Exit(1)


def _positive(value: float | None) -> float | None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise typer.BadParameter(f"must be a positive number, got {value}")
    return value


def _nonnegative(value: float | None) -> float | None:
    if value is not None and not (math.isfinite(value) and value >= 0):
        raise typer.BadParameter(f"must be a finite number >= 0, got {value}")
    return value


def _at_least_one(value: int) -> int:
    if value < 1:
        raise typer.BadParameter(f"must be >= 1, got {value}")
    return value


def _threshold(value: str) -> str | float:
    if value.strip().lower() == "otsu":
        return "otsu"
    try:
        t = float(value)
    except ValueError:
        raise typer.BadParameter(f"must be 'otsu' or a grey value, got {value!r}") from None
    if not math.isfinite(t):
        raise typer.BadParameter(f"must be 'otsu' or a finite grey value, got {value!r}")
    return t


def _png(value: Path | None) -> Path | None:
    if value is not None and value.suffix.lower() != ".png":
        raise typer.BadParameter(f"the figure is a PNG: the file name must end in .png, got {str(value)!r}")
    return value


def _tiff_out(value: Path) -> Path:
    if value.suffix.lower() not in (".tif", ".tiff"):
        raise typer.BadParameter(f"the stack is a TIFF: the file name must end in .tif or .tiff, got {str(value)!r}")
    return value


# ------------------------------------------------------------------------------------------------
# Options shared by `ct segment` and `ct library`
# ------------------------------------------------------------------------------------------------
_STACK = typer.Argument(
    ..., exists=True, readable=True, help="3D TIFF stack (ImageJ, OME or plain) or folder of 2D TIFF slices."
)
_VOXEL = typer.Option(
    None,
    "--voxel-um",
    callback=_positive,
    show_default="from the file's metadata",
    help="Cubic voxel edge (um). Overrides the file's isotropic size or stands in for a missing one; "
    "refused for files whose voxels are not cubic (see --resample-isotropic).",
)
_RESAMPLE = typer.Option(
    False,
    "--resample-isotropic/--no-resample-isotropic",
    help="Resample a stack whose voxels are not cubic (z spacing or x/y resolution differ) to cubic voxels of "
    "the smallest edge, trilinear, with a line on stderr; without it such a stack is refused.",
)
_SEP = typer.Option(
    117.0, "--min-separation-um", callback=_positive, help="Minimum distance between distance peaks (um); paper 117."
)
_THR = typer.Option("otsu", "--threshold", callback=_threshold, help="'otsu' or a grey value (stack units).")
_BRIGHT = typer.Option(
    True, "--bright-grains/--dark-grains", help="Grains brighter than pores (usual CT contrast) or darker."
)
_SMOOTH = typer.Option(
    1.0, "--presmooth-vox", callback=_nonnegative, help="Gaussian sigma (voxels) before thresholding; 0 = none."
)
_MINV = typer.Option(27, "--min-voxels", callback=_at_least_one, help="Drop grains with fewer voxels.")
_JSON = typer.Option(False, "--json", help="Print the JSON report instead of the summary.")


def _read(stack: Path, voxel_um: float | None, resample: bool):
    """The stack, or exit 2 (voxel size: an option resolves it) / exit 1 (the file itself)."""
    from jamjax.physical import ct as _ct

    try:
        return _ct.read_stack(stack, voxel_um, resample_isotropic=resample, progress=True)
    except _ct.VoxelSizeError as exc:
        raise typer.BadParameter(str(exc)) from exc
    except ValueError as exc:
        _fail(exc)


def _segment(st, threshold, bright: bool, presmooth: float, min_separation_um: float, min_voxels: int):
    from jamjax.physical import ct as _ct

    try:
        return _ct.segment_stack(
            st,
            threshold=threshold,
            grains_bright=bright,
            presmooth_sigma_vox=presmooth,
            min_separation_um=min_separation_um,
            min_grain_voxels=min_voxels,
        )
    except ValueError as exc:  # e.g. a threshold that leaves no material: a property of this stack
        _fail(exc)


def _stack_report(st) -> dict:
    return {
        "stack": st.source,
        "file_voxel_zyx_um": list(st.file_voxel_zyx_um),
        "resampled_from_shape": None if st.resampled_from_shape is None else list(st.resampled_from_shape),
        "shape": list(st.data.shape),
    }


def _nothing_segmented(seg) -> str:
    return (
        f"no grains segmented ({seg.n_markers} distance peaks; dropped {seg.n_border} cut by the border, "
        f"{seg.n_small} small): check --threshold, --bright-grains/--dark-grains, --min-separation-um and "
        "--min-voxels"
    )


# ------------------------------------------------------------------------------------------------
# Commands
# ------------------------------------------------------------------------------------------------
@ct_app.command("synth")
def ct_synth_cmd(
    out: Path = typer.Argument(
        ..., callback=_tiff_out, help="Output 3D TIFF (.tif); the ground truth goes to <out>.truth.npz."
    ),
    shape: tuple[int, int, int] = typer.Option((64, 64, 64), "--shape", help="Stack size nz ny nx (voxels)."),
    voxel_um: float = typer.Option(13.0, "--voxel-um", callback=_positive, help="Voxel edge (um)."),
    d50_um: float = typer.Option(
        182.0, "--d50-um", callback=_positive, help="Median sphere-equivalent grain diameter (um)."
    ),
    sigma_ln: float = typer.Option(0.2, "--sigma-ln", callback=_nonnegative, help="Log-normal sigma of diameters."),
    roughness: float = typer.Option(
        0.12,
        "--roughness",
        callback=_nonnegative,
        help="RMS radial perturbation, fraction of the radius (0 = spheres).",
    ),
    noise: float = typer.Option(0.05, "--noise", callback=_nonnegative, help="Noise std, fraction of the grey range."),
    seed: int = typer.Option(0, "--seed", help="Seed of the grain shapes, sizes and positions."),
    json_out: bool = _JSON,
) -> None:
    """Write a synthetic CT stack of poured irregular grains (with ground-truth labels)."""
    import numpy as _np

    from jamjax.physical import ct as _ct
    from jamjax.physical import synthetic as _syn

    try:
        s = _syn.synthetic_stack(
            shape,
            voxel_size_um=voxel_um,
            d50_um=d50_um,
            sigma_ln=sigma_ln,
            roughness=roughness,
            noise_std=noise,
            n_candidates=64,
            seed=seed,
        )
    except ValueError as exc:  # every input is an option
        raise typer.BadParameter(str(exc)) from exc
    try:
        p = _ct.write_stack(out, s.image, voxel_um)
        _np.savez_compressed(str(p) + ".truth.npz", labels=s.labels, diameters_um=s.diameters_um, cut=s.cut)
    except OSError as exc:
        _fail(exc)
    rep = {
        "stack": str(p),
        "truth": str(p) + ".truth.npz",
        "n_grains": int(s.labels.max()),
        "n_whole": int((~s.cut).sum()),
        "packing_fraction": s.packing_fraction,
        "voxel_size_um": voxel_um,
    }
    emit(
        rep,
        None,
        json_out,
        f"wrote {p}: {rep['n_grains']} grains ({rep['n_whole']} whole), phi = {s.packing_fraction:.3f}",
    )


@ct_app.command("segment")
def ct_segment_cmd(
    stack: Path = _STACK,
    voxel_um: float | None = _VOXEL,
    resample: bool = _RESAMPLE,
    out: Path | None = typer.Option(
        None,
        "--out",
        file_okay=False,
        show_default="write no files",
        help="Directory for envelopes.npz and segmentation.json.",
    ),
    figure: Path | None = typer.Option(
        None,
        "--figure",
        callback=_png,
        show_default="no figure",
        help="PNG of the middle z slice with the segmentation overlaid.",
    ),
    min_separation_um: float = _SEP,
    threshold: str = _THR,
    bright: bool = _BRIGHT,
    presmooth_vox: float = _SMOOTH,
    min_voxels: int = _MINV,
    json_out: bool = _JSON,
) -> None:
    """Section 3.1: threshold, distance transform, peaks, watershed -> grain envelopes."""
    from jamjax.physical import ct as _ct

    st = _read(stack, voxel_um, resample)
    seg = _segment(st, threshold, bright, presmooth_vox, min_separation_um, min_voxels)
    rep = seg.summary() | _stack_report(st)
    try:
        if figure is not None:  # drawn even when nothing was kept: it shows why
            rep["figure"] = str(_ct.segmentation_figure(figure, st, seg))
        if not seg.envelopes:
            _fail(_nothing_segmented(seg))
        json_path = None
        if out is not None:
            rep["envelopes_file"] = str(_ct.save_envelopes(out / "envelopes.npz", seg.envelopes))
            json_path = str(out / "segmentation.json")
        d = rep["mean_equivalent_diameter_um"]
        emit(
            rep,
            json_path,
            json_out,
            f"{rep['n_grains']} grains (dropped: {rep['n_dropped_border']} cut by the border, "
            f"{rep['n_dropped_small']} small); mean equivalent diameter {d:.1f} um; voxel {seg.voxel_size_um:g} um",
        )
    except OSError as exc:
        _fail(exc)


@ct_app.command("library")
def ct_library_cmd(
    stack: Path = _STACK,
    out: Path = typer.Option(..., "--out", file_okay=False, help="Output directory."),
    voxel_um: float | None = _VOXEL,
    resample: bool = _RESAMPLE,
    psd_csv: Path | None = typer.Option(
        None,
        "--psd",
        exists=True,
        dir_okay=False,
        show_default="the paper stand-in log-normal, 152-777 um as +-3 sigma",
        help="Reference PSD CSV (size + % finer or frequency).",
    ),
    ref_d50_um: float | None = typer.Option(
        None,
        "--ref-d50-um",
        callback=_positive,
        show_default="none",
        help="Reference log-normal PSD instead of --psd: median diameter (um).",
    ),
    ref_sigma_ln: float | None = typer.Option(
        None,
        "--ref-sigma-ln",
        callback=_positive,
        show_default="0.2 with --ref-d50-um",
        help="Log-normal sigma of the --ref-d50-um reference.",
    ),
    basis: Basis = typer.Option(Basis.mass, "--basis", help="Basis of the cumulative PSDs."),
    target_rmse_pct: float = typer.Option(
        3.0, "--target-rmse-pct", callback=_positive, help="Greedy removal stops below this RMSE (%); paper 3."
    ),
    min_separation_um: float = _SEP,
    threshold: str = _THR,
    bright: bool = _BRIGHT,
    presmooth_vox: float = _SMOOTH,
    min_voxels: int = _MINV,
    seed: int = typer.Option(0, "--seed", help="Seed of the 30-grain sampling check."),
    d_sp: float | None = typer.Option(
        None,
        "--d-sp",
        callback=_positive,
        show_default="not carved",
        help="Also carve the selected envelopes into BPM grains at this d_sp (paper: 0.1, 0.083); "
        "writes DIR/bpm_library.npz.",
    ),
    json_out: bool = _JSON,
) -> None:
    """CT stack -> envelopes -> eqn (4) sizes -> PSD-matched selection (RMSE < 3 %) + PSD plot."""
    from jamjax.physical import ct as _ct
    from jamjax.physical import psd as _psd

    if psd_csv is not None and ref_d50_um is not None:
        raise typer.BadParameter("give --psd or --ref-d50-um, not both")
    if ref_sigma_ln is not None and ref_d50_um is None:
        raise typer.BadParameter("--ref-sigma-ln needs --ref-d50-um")
    if d_sp is not None and d_sp >= 1:
        raise typer.BadParameter(f"--d-sp is the subparticle / grain diameter ratio, below 1; got {d_sp}")
    try:
        if psd_csv is not None:
            ref = _psd.read_psd_csv(psd_csv)
        elif ref_d50_um is not None:
            ref = _psd.lognormal_psd(ref_d50_um, 0.2 if ref_sigma_ln is None else ref_sigma_ln)
        else:
            ref = _psd.paper_standin_psd()
    except ValueError as exc:  # a malformed CSV
        _fail(exc)
    st = _read(stack, voxel_um, resample)
    seg = _segment(st, threshold, bright, presmooth_vox, min_separation_um, min_voxels)
    if not seg.envelopes:
        _fail(_nothing_segmented(seg))
    try:
        rep = _ct.envelope_library(seg, ref, out, basis=basis.value, target_rmse=target_rmse_pct, seed=seed)
        rep.update(_stack_report(st))
        if d_sp is not None:
            sel = [seg.envelopes[i] for i in rep["selected_index"]]
            lib_path = out / "bpm_library.npz"
            # the carving's progress bars write to the default (stdout) console: keep stdout for the result
            with contextlib.redirect_stdout(sys.stderr):
                lib = _ct.bpm_library(sel, d_sp, lib_path, progress=True)
            rep["bpm_library"] = f"{len(lib)} grains at d_sp = {d_sp}: {lib_path}"
    except (ValueError, OSError) as exc:  # e.g. fewer than 2 grains for a PSD
        _fail(exc)
    chk = rep["sampling_check"]
    emit(
        rep,
        None,
        json_out,
        f"{rep['n_envelopes']} envelopes -> {rep['n_selected']} PSD-matched (RMSE "
        f"{rep['rmse_initial_pct']:.2f} -> {rep['rmse_final_pct']:.2f} %); samples of {chk['n']}: "
        f"{100 * chk['fraction_below']:.0f} % below {chk['threshold']:g} %\n"
        f"BPM library: {rep['bpm_library']}\nwrote {out}/library.json, psd.png, envelopes_*.npz",
    )


@app.command("lab")
def lab_cmd(
    mass_g: float | None = typer.Option(
        None, "--mass-g", callback=_positive, show_default="required unless --trials", help="Sample mass (g)."
    ),
    diameter_mm: float = typer.Option(31.20, "--diameter-mm", callback=_positive, help="Cylinder inner diameter (mm)."),
    height_mm: float | None = typer.Option(
        None, "--height-mm", callback=_positive, show_default="from --image", help="Bed height (mm)."
    ),
    image: Path | None = typer.Option(
        None,
        "--image",
        exists=True,
        dir_okay=False,
        show_default="none",
        help="Side image of the cylinder: bed height by Canny edges (instead of --height-mm).",
    ),
    figure: Path | None = typer.Option(
        None,
        "--figure",
        callback=_png,
        show_default="no figure",
        help="PNG of the --image with its edges, the bed top and the container bottom.",
    ),
    px_per_mm: float = typer.Option(64.9, "--px-per-mm", callback=_positive, help="Image calibration (px/mm)."),
    bottom_row_px: float | None = typer.Option(
        None,
        "--bottom-row-px",
        callback=_nonnegative,
        show_default="detected: the lowest edge row across most columns",
        help="Image row (px from the top) of the container bottom.",
    ),
    solid_density_g_cm3: float = typer.Option(
        2.65, "--solid-density-g-cm3", callback=_positive, help="Grain solid density (g/cm^3); silica 2.65."
    ),
    mass_unc_g: float = typer.Option(0.0001, "--mass-unc-g", callback=_nonnegative, help="Mass uncertainty (g)."),
    diameter_unc_mm: float = typer.Option(
        0.2, "--diameter-unc-mm", callback=_nonnegative, help="Diameter uncertainty (mm)."
    ),
    height_unc_mm: float | None = typer.Option(
        None,
        "--height-unc-mm",
        callback=_nonnegative,
        show_default="0, or the surface band of --image",
        help="Height uncertainty (mm).",
    ),
    trials: Path | None = typer.Option(
        None,
        "--trials",
        exists=True,
        dir_okay=False,
        show_default="none",
        help="CSV of trials (mass_g, density_g_cm3[, density_uncertainty_g_cm3]) to average.",
    ),
    json_out: bool = _JSON,
) -> None:
    """ASTM D7481 Method A: bulk density, its uncertainty and phi from mass and cylinder dimensions."""
    from jamjax.physical import lab as _lab

    if trials is not None:
        if mass_g is not None or height_mm is not None or image is not None:
            raise typer.BadParameter("--trials averages a table of trials: drop --mass-g, --height-mm and --image")
        try:
            t = _lab.read_trials_csv(trials)
            s = _lab.combine_trials(
                t["mass_g"],
                t["density_g_cm3"],
                t.get("density_uncertainty_g_cm3"),
                solid_density_g_cm3=solid_density_g_cm3,
            )
        except ValueError as exc:  # the table's content
            _fail(exc)
        text = (
            f"{s.n} trials: density {s.mean_density_g_cm3:.3f} +- {s.mean_unc_g_cm3:.3f} g/cm^3 "
            f"(std {s.std_density_g_cm3:.3f}), phi = {s.phi:.3f}"
        )
        emit(s.to_dict(), None, json_out, text)
        return
    if mass_g is None:
        raise typer.BadParameter("give --mass-g (or --trials CSV)")
    if (height_mm is None) == (image is None):
        raise typer.BadParameter("give exactly one of --height-mm and --image")
    if figure is not None and image is None:
        raise typer.BadParameter("--figure draws the --image: give --image")
    bed = None
    if image is not None:
        try:
            img = _lab.load_grey_image(image)
        except ValueError as exc:
            _fail(exc)
        if bottom_row_px is not None and bottom_row_px >= img.shape[0]:
            raise typer.BadParameter(f"--bottom-row-px {bottom_row_px:g} is below the image ({img.shape[0]} rows)")
        try:
            bed = _lab.bed_height_from_image(img, px_per_mm, bottom_row=bottom_row_px)
        except ValueError as exc:  # no bottom line or no surface edge in this image
            _fail(exc)
        height_mm = bed.height_mm
        if height_unc_mm is None:
            height_unc_mm = bed.height_unc_mm
    try:
        b = _lab.bulk_density(
            mass_g,
            diameter_mm,
            height_mm,
            solid_density_g_cm3=solid_density_g_cm3,
            mass_unc_g=mass_unc_g,
            diameter_unc_mm=diameter_unc_mm,
            height_unc_mm=0.0 if height_unc_mm is None else height_unc_mm,
        )
    except ValueError as exc:  # e.g. a density above the solid density: inconsistent options
        raise typer.BadParameter(str(exc)) from exc
    rep = b.to_dict()
    if bed is not None:
        rep["bed_height"] = bed.to_dict()
        if figure is not None:
            try:
                rep["figure"] = str(_lab.bed_height_figure(figure, img, bed))
            except OSError as exc:
                _fail(exc)
    text = (
        f"density {b.density_g_cm3:.4f} +- {b.density_unc_g_cm3:.4f} g/cm^3, "
        f"phi = {b.phi:.4f} +- {b.phi_unc:.4f} (H = {b.height_mm:.3f} mm)"
    )
    emit(rep, None, json_out, text)
