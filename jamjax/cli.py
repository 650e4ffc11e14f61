"""Command-line interface: ``jamjax <command>``.

Each command imports its stage lazily so that ``jamjax --help`` stays fast (``import jax_md`` ~10 s).
Commands print human-readable text and write/print JSON with ``--out`` / ``--json``.
"""
from __future__ import annotations

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="jamjax: jam granular packings, measure grain morphology, calibrate friction.")

# --- engine: jam (owner: engine) -------------------------------------------------------------
# --- end engine ---------------------------------------------------------------------------------

# --- morphology: morph (owner: morphology) -------------------------------------------------------
# --- end morphology -----------------------------------------------------------------------------

# --- calibration: calibrate (owner: calibration) -------------------------------------------------
@app.command("calibrate")
def calibrate_cmd(
    target_phi: float = typer.Option(..., "--target-phi", help="Desired jamming fraction phi_J, in (0, 1)."),
    sphericity: float | None = typer.Option(None, "--sphericity", help="chi_S in (0, 1]."),
    roundness: float | None = typer.Option(None, "--roundness", help="chi_RD in (0, 1.05]."),
    roughness: float | None = typer.Option(None, "--roughness", help="chi_RH >= 0."),
    morphology: str | None = typer.Option(
        None, "--morphology", help="Morphology JSON with sphericity/roundness/roughness (flat or under 'mean')."),
    coefficients: str = typer.Option("refit", "--coefficients", help="eqn (13) coefficients: paper | refit."),
    uncertainty: str = typer.Option("delta", "--uncertainty", help="delta | sample | bootstrap | none."),
    samples: int = typer.Option(1000, "--samples", help="Draws for --uncertainty sample / bootstrap."),
    seed: int = typer.Option(0, "--seed", help="Seed for --uncertainty sample / bootstrap."),
    target_std: float = typer.Option(0.0, "--target-std", help="1-sigma uncertainty of the target phi_J."),
    verify: bool = typer.Option(False, "--verify", help="Jam at the calibrated mu and report the phi_J reached."),
    iterate: bool = typer.Option(False, "--iterate", help="With --verify: secant on mu until |phi_sim - target| <= --tol."),
    tol: float = typer.Option(5e-3, "--tol", help="Tolerance on the simulated phi_J (--verify / --iterate)."),
    max_iter: int = typer.Option(8, "--max-iter", help="Most simulations for --iterate."),
    n_particles: int = typer.Option(200, "--n", help="Spheres per realization for --verify."),
    realizations: int = typer.Option(2, "--realizations", help="Realizations per simulation for --verify."),
    jam_seed: int = typer.Option(0, "--jam-seed", help="Seed of the jamming runs (same at every mu)."),
    library: str | None = typer.Option(None, "--library", help="Grain library to jam with --verify (not yet supported)."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
    out: str | None = typer.Option(None, "--out", help="Also write the JSON report to this file."),
) -> None:
    """Effective friction mu for given grain descriptors and target phi_J, from eqn (13) (Section 7)."""
    import json as _json

    from jamjax import calibrate as _cal

    if iterate and not verify:
        raise typer.BadParameter("--iterate needs --verify")
    try:
        d = _cal.resolve_descriptors(sphericity, roundness, roughness, morphology)
        jam_fn = None
        if verify:  # build the simulator first so that a bad --library fails before any output
            jam_fn = (_cal.library_jam_function(library) if library is not None else
                      _cal.sphere_jam_function(n_particles, realizations, jam_seed))
        rep = _cal.calibrate_report(d["sphericity"], d["roundness"], d["roughness"], target_phi,
                                    coefficients=coefficients, uncertainty=uncertainty, n_samples=samples,
                                    seed=seed, target_std=target_std)
        rep["descriptor_source"] = d["source"]
        if not json_out:
            typer.echo(_cal.format_report(rep))
        if verify:
            if not rep["reachable"]:
                raise ValueError("--verify: the target is not reachable by eqn (13); nothing to simulate")

            def show(r):
                if not json_out:
                    std = "" if r["phi_std"] is None else f" +- {r['phi_std']:.4f}"
                    typer.echo(f"  sim {r['iteration']}: mu = {r['mu']:.4g} ({r['step']}) -> phi_J = {r['phi']:.4f}"
                               f"{std} ({r['n_converged']}/{r['n_total']} jammed), phi - target = {r['residual']:+.4f}")

            if not json_out:
                typer.echo(f"verify: {jam_fn.description if hasattr(jam_fn, 'description') else 'simulator'}")
            rep["verify"] = _cal.verify(rep, jam_fn, tol=tol, iterate=iterate, max_iter=max_iter, callback=show)
            if not json_out:
                v = rep["verify"]
                typer.echo(f"verify: phi_J at the eqn (13) mu = {v['phi_sim']:.4f} (target {v['target_phi']:g}, "
                           f"{'within' if v['within_tol'] else 'outside'} tol {tol:g})")
                if iterate:
                    typer.echo(f"iterate: {v['message']}; best mu = {v['mu_sim']:.4g} -> phi_J = {v['phi_sim_at_mu_sim']:.4f}")
                for w in v["warnings"]:
                    typer.echo(f"warning: {w}")
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    text = _json.dumps(rep, indent=2)
    if out is not None:
        from pathlib import Path as _Path

        _Path(out).parent.mkdir(parents=True, exist_ok=True)
        _Path(out).write_text(text + "\n")
    if json_out:
        typer.echo(text)
# --- end calibration ----------------------------------------------------------------------------

# --- physical grains: ct, lab (owner: physical grains) -------------------------------------------
ct_app = typer.Typer(no_args_is_help=True, help="Micro-CT stacks: synthetic stacks, segmentation, PSD-matched envelope libraries.")
app.add_typer(ct_app, name="ct")


def _pg_write_json(rep: dict, out: str | None, json_out: bool, text: str) -> None:
    import json as _json
    from pathlib import Path as _Path

    s = _json.dumps(rep, indent=2, default=float)
    if out is not None:
        _Path(out).parent.mkdir(parents=True, exist_ok=True)
        _Path(out).write_text(s + "\n")
    typer.echo(s if json_out else text)


def _pg_segment(stack: str, voxel_um: float | None, min_separation_um: float, threshold: str, dark_grains: bool,
                presmooth: float, min_voxels: int):
    from jamjax import ct as _ct

    st = _ct.read_stack(stack, voxel_um, progress=True)
    thr: str | float = threshold if threshold.lower() == "otsu" else float(threshold)
    return _ct.segment_stack(st, threshold=thr, grains_bright=not dark_grains, presmooth_sigma_vox=presmooth,
                             min_separation_um=min_separation_um, min_grain_voxels=min_voxels)


def _pg_reference(psd_csv: str | None, lognormal: tuple[float, float] | None):
    from jamjax import psd as _psd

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

    from jamjax import ct as _ct
    from jamjax import synthetic as _syn

    try:
        s = _syn.synthetic_stack(shape, voxel_size_um=voxel_um, d50_um=d50_um, sigma_ln=sigma_ln,
                                 roughness=roughness, noise_std=noise, n_candidates=64, seed=seed)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    p = _ct.write_stack(out, s.image, voxel_um)
    _np.savez_compressed(str(p) + ".truth.npz", labels=s.labels, diameters_um=s.diameters_um, cut=s.cut)
    rep = {"stack": str(p), "truth": str(p) + ".truth.npz", "n_grains": int(s.labels.max()),
           "n_whole": int((~s.cut).sum()), "packing_fraction": s.packing_fraction, "voxel_size_um": voxel_um}
    _pg_write_json(rep, None, json_out, f"wrote {p}: {rep['n_grains']} grains ({rep['n_whole']} whole), "
                   f"phi = {s.packing_fraction:.3f}")


@ct_app.command("segment")
def ct_segment_cmd(
    stack: str = typer.Argument(..., help="3D TIFF stack or folder of 2D TIFF slices."),
    voxel_um: float | None = typer.Option(None, "--voxel-um", help="Voxel size (um); default from TIFF tags."),
    out: str | None = typer.Option(None, "--out", help="Directory for envelopes.npz and segmentation.json."),
    min_separation_um: float = _PG_SEP, threshold: str = _PG_THR, dark_grains: bool = _PG_DARK,
    presmooth: float = _PG_SMOOTH, min_voxels: int = _PG_MINV,
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """Section 3.1: threshold, distance transform, peaks, watershed -> grain envelopes."""
    from pathlib import Path as _Path

    from jamjax import ct as _ct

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
    _pg_write_json(rep, json_path, json_out,
                   f"{rep['n_grains']} grains (dropped: {rep['n_dropped_border']} cut by the border, "
                   f"{rep['n_dropped_small']} small); mean equivalent diameter "
                   f"{'-' if d is None else f'{d:.1f}'} um")


@ct_app.command("library")
def ct_library_cmd(
    stack: str = typer.Argument(..., help="3D TIFF stack or folder of 2D TIFF slices."),
    out: str = typer.Option(..., "--out", help="Output directory."),
    voxel_um: float | None = typer.Option(None, "--voxel-um", help="Voxel size (um); default from TIFF tags."),
    psd_csv: str | None = typer.Option(None, "--psd", help="Reference PSD CSV (size + % finer or frequency)."),
    ref_lognormal: tuple[float, float] | None = typer.Option(
        None, "--ref-lognormal", help="Reference log-normal PSD: D50_UM SIGMA_LN (instead of --psd)."),
    basis: str = typer.Option("mass", "--basis", help="PSD basis: mass | number."),
    target_rmse: float = typer.Option(3.0, "--target-rmse", help="Greedy removal stops below this RMSE (%)."),
    min_separation_um: float = _PG_SEP, threshold: str = _PG_THR, dark_grains: bool = _PG_DARK,
    presmooth: float = _PG_SMOOTH, min_voxels: int = _PG_MINV,
    seed: int = typer.Option(0, "--seed", help="Seed of the 30-grain sampling check."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """CT stack -> envelopes -> eqn (4) sizes -> PSD-matched selection (RMSE < 3 %) + PSD plot."""
    from jamjax import ct as _ct

    try:
        ref = _pg_reference(psd_csv, ref_lognormal)
        seg = _pg_segment(stack, voxel_um, min_separation_um, threshold, dark_grains, presmooth, min_voxels)
        rep = _ct.envelope_library(seg, ref, out, basis=basis, target_rmse=target_rmse, seed=seed)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    chk = rep["sampling_check"]
    _pg_write_json(rep, None, json_out,
                   f"{rep['n_envelopes']} envelopes -> {rep['n_selected']} PSD-matched (RMSE "
                   f"{rep['rmse_initial_pct']:.2f} -> {rep['rmse_final_pct']:.2f} %); samples of {chk['n']}: "
                   f"{100 * chk['fraction_below']:.0f} % below {chk['threshold']:g} %\n"
                   f"BPM library: {rep['bpm_library']}\nwrote {out}/library.json, psd.png, envelopes_*.npz")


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
    height_unc_mm: float | None = typer.Option(None, "--height-unc-mm",
                                               help="Height uncertainty (mm); default 0, or from the image."),
    trials: str | None = typer.Option(None, "--trials", help="CSV of trials (mass_g, density_g_cm3[, ...]) to average."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """ASTM D7481 Method A: bulk density, its uncertainty and phi from mass and cylinder dimensions."""
    from jamjax import lab as _lab

    try:
        if trials is not None:
            t = _lab.read_trials_csv(trials)
            s = _lab.combine_trials(t["mass_g"], t["density_g_cm3"], t.get("density_uncertainty_g_cm3"),
                                    solid_density_g_cm3=solid_density)
            rep = s.to_dict()
            text = (f"{s.n} trials: density {s.mean_density_g_cm3:.3f} +- {s.mean_unc_g_cm3:.3f} g/cm^3 "
                    f"(std {s.std_density_g_cm3:.3f}), phi = {s.phi:.3f}")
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
            b = _lab.bulk_density(mass_g, diameter_mm, height_mm, solid_density_g_cm3=solid_density,
                                  mass_unc_g=mass_unc_g, diameter_unc_mm=diameter_unc_mm,
                                  height_unc_mm=0.0 if height_unc_mm is None else height_unc_mm)
            rep = b.to_dict()
            if bed is not None:
                rep["bed_height"] = bed.to_dict()
            text = (f"density {b.density_g_cm3:.4f} +- {b.density_unc_g_cm3:.4f} g/cm^3, "
                    f"phi = {b.phi:.4f} +- {b.phi_unc:.4f} (H = {b.height_mm:.3f} mm)")
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    _pg_write_json(rep, None, json_out, text)
# --- end physical grains ------------------------------------------------------------------------


def main() -> None:  # console-script entry point
    app()


if __name__ == "__main__":
    main()
