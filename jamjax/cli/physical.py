"""``jamjax ct`` and ``jamjax lab``: micro-CT stacks and ASTM bulk density."""

from __future__ import annotations

import typer

from jamjax.cli._app import app, emit

ct_app = typer.Typer(
    no_args_is_help=True, help="Micro-CT stacks: synthetic stacks, segmentation, PSD-matched envelope libraries."
)
app.add_typer(ct_app, name="ct")


def _pg_segment(
    stack: str,
    voxel_um: float | None,
    min_separation_um: float,
    threshold: str,
    dark_grains: bool,
    presmooth: float,
    min_voxels: int,
):
    from jamjax.physical import ct as _ct

    st = _ct.read_stack(stack, voxel_um, progress=True)
    thr: str | float = threshold if threshold.lower() == "otsu" else float(threshold)
    return _ct.segment_stack(
        st,
        threshold=thr,
        grains_bright=not dark_grains,
        presmooth_sigma_vox=presmooth,
        min_separation_um=min_separation_um,
        min_grain_voxels=min_voxels,
    )


def _pg_reference(psd_csv: str | None, lognormal: tuple[float, float] | None):
    from jamjax.physical import psd as _psd

    if psd_csv is not None and lognormal is not None:
        raise ValueError("give --psd or --ref-lognormal, not both")
    if psd_csv is not None:
        return _psd.read_psd_csv(psd_csv)
    if lognormal is not None:
        return _psd.lognormal_psd(lognormal[0], lognormal[1])
    return _psd.paper_standin_psd()


_PG_SEP = typer.Option(117.0, "--min-separation-um", help="Minimum distance between peaks (um); paper 117.")
_PG_THR = typer.Option("otsu", "--threshold", help="'otsu' or a grey value.")
_PG_DARK = typer.Option(False, "--dark-grains", help="Material darker than pores.")
_PG_SMOOTH = typer.Option(1.0, "--presmooth", help="Gaussian sigma (voxels) before thresholding; 0 = none.")
_PG_MINV = typer.Option(27, "--min-voxels", help="Drop grains with fewer voxels.")


@ct_app.command("synth")
def ct_synth_cmd(
    out: str = typer.Argument(..., help="Output 3D TIFF (the ground truth goes to <out>.truth.npz)."),
    shape: tuple[int, int, int] = typer.Option((64, 64, 64), "--shape", help="nz ny nx voxels."),
    voxel_um: float = typer.Option(13.0, "--voxel-um", help="Voxel size (um)."),
    d50_um: float = typer.Option(182.0, "--d50-um", help="Median sphere-equivalent grain diameter (um)."),
    sigma_ln: float = typer.Option(0.2, "--sigma-ln", help="Log-normal sigma of the diameters."),
    roughness: float = typer.Option(0.12, "--roughness", help="RMS radial perturbation (0 = spheres)."),
    noise: float = typer.Option(0.05, "--noise", help="Noise std (fraction of full scale)."),
    seed: int = typer.Option(0, "--seed"),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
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
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    p = _ct.write_stack(out, s.image, voxel_um)
    _np.savez_compressed(str(p) + ".truth.npz", labels=s.labels, diameters_um=s.diameters_um, cut=s.cut)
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
    stack: str = typer.Argument(..., help="3D TIFF stack or folder of 2D TIFF slices."),
    voxel_um: float | None = typer.Option(None, "--voxel-um", help="Voxel size (um); default from TIFF tags."),
    out: str | None = typer.Option(None, "--out", help="Directory for envelopes.npz and segmentation.json."),
    min_separation_um: float = _PG_SEP,
    threshold: str = _PG_THR,
    dark_grains: bool = _PG_DARK,
    presmooth: float = _PG_SMOOTH,
    min_voxels: int = _PG_MINV,
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Section 3.1: threshold, distance transform, peaks, watershed -> grain envelopes."""
    from pathlib import Path as _Path

    from jamjax.physical import ct as _ct

    try:
        seg = _pg_segment(stack, voxel_um, min_separation_um, threshold, dark_grains, presmooth, min_voxels)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    rep = seg.summary()
    rep["stack"] = stack
    json_path = None
    if out is not None:
        if seg.envelopes:
            rep["envelopes_file"] = str(_ct.save_envelopes(_Path(out) / "envelopes.npz", seg.envelopes))
        json_path = str(_Path(out) / "segmentation.json")
    d = rep["mean_equivalent_diameter_um"]
    emit(
        rep,
        json_path,
        json_out,
        f"{rep['n_grains']} grains (dropped: {rep['n_dropped_border']} cut by the border, "
        f"{rep['n_dropped_small']} small); mean equivalent diameter "
        f"{'-' if d is None else f'{d:.1f}'} um",
    )


@ct_app.command("library")
def ct_library_cmd(
    stack: str = typer.Argument(..., help="3D TIFF stack or folder of 2D TIFF slices."),
    out: str = typer.Option(..., "--out", help="Output directory."),
    voxel_um: float | None = typer.Option(None, "--voxel-um", help="Voxel size (um); default from TIFF tags."),
    psd_csv: str | None = typer.Option(None, "--psd", help="Reference PSD CSV (size + % finer or frequency)."),
    ref_lognormal: tuple[float, float] | None = typer.Option(
        None, "--ref-lognormal", help="Reference log-normal PSD: D50_UM SIGMA_LN (instead of --psd)."
    ),
    basis: str = typer.Option("mass", "--basis", help="PSD basis: mass | number."),
    target_rmse: float = typer.Option(3.0, "--target-rmse", help="Greedy removal stops below this RMSE (%)."),
    min_separation_um: float = _PG_SEP,
    threshold: str = _PG_THR,
    dark_grains: bool = _PG_DARK,
    presmooth: float = _PG_SMOOTH,
    min_voxels: int = _PG_MINV,
    seed: int = typer.Option(0, "--seed", help="Seed of the 30-grain sampling check."),
    d_sp: float | None = typer.Option(
        None,
        "--d-sp",
        help="Also carve the selected envelopes into BPM grains "
        "at this d_sp (paper: 0.1, 0.083); writes DIR/bpm_library.npz.",
    ),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """CT stack -> envelopes -> eqn (4) sizes -> PSD-matched selection (RMSE < 3 %) + PSD plot."""
    from jamjax.physical import ct as _ct

    try:
        ref = _pg_reference(psd_csv, ref_lognormal)
        seg = _pg_segment(stack, voxel_um, min_separation_um, threshold, dark_grains, presmooth, min_voxels)
        rep = _ct.envelope_library(seg, ref, out, basis=basis, target_rmse=target_rmse, seed=seed)
        if d_sp is not None:
            from pathlib import Path as _Path

            sel = [seg.envelopes[i] for i in rep["selected_index"]]
            lib_path = _Path(out) / "bpm_library.npz"
            lib = _ct.bpm_library(sel, d_sp, lib_path, progress=not json_out)
            rep["bpm_library"] = f"{len(lib)} grains at d_sp = {d_sp}: {lib_path}"
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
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
    mass_g: float | None = typer.Option(None, "--mass-g", help="Sample mass (g)."),
    diameter_mm: float = typer.Option(31.20, "--diameter-mm", help="Cylinder inner diameter (mm)."),
    height_mm: float | None = typer.Option(None, "--height-mm", help="Bed height (mm)."),
    image: str | None = typer.Option(None, "--image", help="Side image: bed height by Canny edges."),
    px_per_mm: float = typer.Option(64.9, "--px-per-mm", help="Image calibration (px/mm)."),
    bottom_row: float | None = typer.Option(None, "--bottom-row", help="Image row of the container bottom."),
    solid_density: float = typer.Option(2.65, "--solid-density", help="Solid density (g/cm^3)."),
    mass_unc_g: float = typer.Option(0.0001, "--mass-unc-g", help="Mass uncertainty (g)."),
    diameter_unc_mm: float = typer.Option(0.2, "--diameter-unc-mm", help="Diameter uncertainty (mm)."),
    height_unc_mm: float | None = typer.Option(
        None, "--height-unc-mm", help="Height uncertainty (mm); default 0, or from the image."
    ),
    trials: str | None = typer.Option(
        None, "--trials", help="CSV of trials (mass_g, density_g_cm3[, ...]) to average."
    ),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """ASTM D7481 Method A: bulk density, its uncertainty and phi from mass and cylinder dimensions."""
    from jamjax.physical import lab as _lab

    try:
        if trials is not None:
            t = _lab.read_trials_csv(trials)
            s = _lab.combine_trials(
                t["mass_g"], t["density_g_cm3"], t.get("density_uncertainty_g_cm3"), solid_density_g_cm3=solid_density
            )
            rep = s.to_dict()
            text = (
                f"{s.n} trials: density {s.mean_density_g_cm3:.3f} +- {s.mean_unc_g_cm3:.3f} g/cm^3 "
                f"(std {s.std_density_g_cm3:.3f}), phi = {s.phi:.3f}"
            )
        else:
            if mass_g is None:
                raise ValueError("give --mass-g (or --trials CSV)")
            bed = None
            if image is not None:
                if height_mm is not None:
                    raise ValueError("give --height-mm or --image, not both")
                bed = _lab.bed_height_from_image(image, px_per_mm, bottom_row=bottom_row)
                height_mm = bed.height_mm
                if height_unc_mm is None:
                    height_unc_mm = bed.height_unc_mm
            if height_mm is None:
                raise ValueError("give --height-mm or --image")
            b = _lab.bulk_density(
                mass_g,
                diameter_mm,
                height_mm,
                solid_density_g_cm3=solid_density,
                mass_unc_g=mass_unc_g,
                diameter_unc_mm=diameter_unc_mm,
                height_unc_mm=0.0 if height_unc_mm is None else height_unc_mm,
            )
            rep = b.to_dict()
            if bed is not None:
                rep["bed_height"] = bed.to_dict()
            text = (
                f"density {b.density_g_cm3:.4f} +- {b.density_unc_g_cm3:.4f} g/cm^3, "
                f"phi = {b.phi:.4f} +- {b.phi_unc:.4f} (H = {b.height_mm:.3f} mm)"
            )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    emit(rep, None, json_out, text)
