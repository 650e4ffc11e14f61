"""Command-line interface: ``jamjax <command>``.

Each command imports its stage lazily so that ``jamjax --help`` stays fast (``import jax_md`` ~10 s).
Commands print human-readable text and write/print JSON with ``--out`` / ``--json``.
"""
from __future__ import annotations

import typer

# light (numpy only; jax is already imported by the package): the jam help states the real defaults
from jamjax.scene import DEFAULT_GRAIN_PROTOCOL as _DG, DEFAULT_SCENE as _DS


def _report_json(rep: dict, out: str | None) -> str:
    """The report as indented JSON, also written to ``out`` (parent folders created) when given."""
    import json
    from pathlib import Path

    text = json.dumps(rep, indent=2)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text + "\n")
    return text


app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="jamjax: jam granular packings, measure grain morphology, calibrate friction.")

# --- engine: jam (owner: engine) -------------------------------------------------------------
@app.command("jam")
def jam_cmd(
    n: int | None = typer.Option(None, "--n", help=f"Number of spheres (default scene: {_DS['n']})."),
    mu: float | None = typer.Option(None, "--mu", help=f"Friction coefficient (default scene: {_DS['mu']:g})."),
    realizations: int | None = typer.Option(None, "--realizations", "-r", help=f"Realizations, vmapped (default {_DS['realizations']})."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random insertions."),
    rate: float | None = typer.Option(None, "--rate", help=f"Max strain per increment (paper 1e-6; default {_DS['rate']:g}, grains {_DG['rate']:g})."),
    phi_init: float | None = typer.Option(None, "--phi-init", help=f"Packing fraction of the dilute start (paper 0.1; default {_DS['phi_init']:g}, grains {_DG['phi_init']:g})."),
    p_target: float = typer.Option(1e-5, "--p-target", help="Target isostatic pressure p/E."),
    ke_stop: float | None = typer.Option(None, "--ke-stop", help=f"KE/mass stop, reduced (paper 5.2e-29; default {_DS['ke_per_mass']:g}, grains {_DG['ke_per_mass']:g})."),
    dtype: str = typer.Option("float64", "--dtype", help="float64 | float32."),
    dt_frac: float | None = typer.Option(None, "--dt-frac",
                                         help="Time step / Hertz contact time at p* (default 0.02, as --paper)."),
    max_steps: int = typer.Option(2_000_000, "--max-steps", help="Step budget; exhausted -> 'not jammed'."),
    paper: bool = typer.Option(False, "--paper", help="The paper's protocol: phi_init 0.1, rate 1e-6 (slow)."),
    library: str | None = typer.Option(None, "--library", help="Grain library (.npz) to jam as rigid clumps."),
    grains: int = typer.Option(50, "--grains", help="Grains per realization with --library."),
    out: str | None = typer.Option(None, "--out", help="Write the result JSON here."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    json_out: bool = typer.Option(False, "--json", help="Print the JSON instead of the summary."),
    kernel: str = typer.Option("auto", "--kernel",
                               help="Pair kernel: native (C++ XLA FFI, fast) | jax (pure jax.numpy) | auto "
                                    "(native where it builds, else jax with a warning)."),
) -> None:
    """Compress dilute random packings isostatically to p/E and print phi_J (eqn 9)."""
    d = dict(_DS)
    if library is not None:  # grains: DEFAULT_GRAIN_PROTOCOL (dilute start); 5 realizations (10 for many-grain libraries)
        from jamjax.grains import GrainLibrary

        try:
            lib_obj = GrainLibrary.load(library)
        except ValueError as exc:
            raise typer.BadParameter(str(exc)) from exc
        d.update(_DG, realizations=5 if len(lib_obj) == 1 else 10)
        library = lib_obj
    if paper:
        from jamjax.units import ReducedUnits

        d.update(n=1000, phi_init=0.1, rate=1e-6, realizations=3, ke_per_mass=ReducedUnits().paper_ke_per_mass(),
                 dt_frac=0.02)
    for key, val in (("n", n), ("mu", mu), ("realizations", realizations), ("rate", rate), ("phi_init", phi_init),
                     ("ke_per_mass", ke_stop), ("dt_frac", dt_frac)):
        if val is not None:
            d[key] = val
    R = int(d.pop("realizations"))
    try:
        if library is not None:
            from jamjax.clumps import jam_library

            res = jam_library(library, n_grains=grains, mu=d["mu"], realizations=R, seed=seed, rate=d["rate"],
                              phi_init=d["phi_init"], p_target=p_target, ke_per_mass=d["ke_per_mass"],
                              dtype=dtype, max_steps=max_steps, dt_frac=float(d["dt_frac"]),
                              progress=progress, kernel=kernel)
        else:
            from jamjax.compress import jam
            from jamjax.scene import Scene

            scene = Scene(n=int(d["n"]), mu=float(d["mu"]), rate=float(d["rate"]), phi_init=float(d["phi_init"]),
                          p_target=p_target, ke_per_mass=float(d["ke_per_mass"]), seed=seed, dtype=dtype,
                          max_steps=max_steps, dt_frac=float(d["dt_frac"]))
            res = jam(scene, realizations=R, progress=progress, kernel=kernel)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    rec = res.to_dict()
    text = _report_json(rec, out)
    if json_out:
        typer.echo(text)
    else:
        typer.echo(res.summary())
        if out is not None:
            typer.echo(f"result written to {out}")
    if not all(rec["converged"]):
        raise typer.Exit(code=3)  # not jammed (2 is a usage error)
# --- end engine ---------------------------------------------------------------------------------

# --- clumps: grains (owner: grains) ------------------------------------------------------------
grains_app = typer.Typer(no_args_is_help=True, help="Build and inspect BPM grain libraries (Section 3).")
app.add_typer(grains_app, name="grains")


@grains_app.command("build")
def grains_build_cmd(
    envelope: str = typer.Option("sphere", "--envelope", help="sphere | path to a jamjax.ct envelope .npz."),
    d_sp: float = typer.Option(0.2, "--d-sp", help="Subparticle diameter / grain diameter, in (0, 1)."),
    surface: str = typer.Option("rough", "--surface", help="rough | smooth (wall smoothing, sphere only)."),
    n_grains: int = typer.Option(1, "--n-grains", help="Grains in the library (one packing seed each)."),
    seed: int = typer.Option(0, "--seed", help="Packing seed of the first grain."),
    packing_n: int | None = typer.Option(None, "--packing-n", help="Subparticles per packing (default: box >= D+1)."),
    out: str = typer.Option(..., "--out", help="Library file to write (.npz)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show progress bars."),
) -> None:
    """Pack subparticles (cached), carve envelopes, optionally smooth, save a GrainLibrary."""
    from pathlib import Path as _Path

    from jamjax import grains as _g

    if not out.endswith(".npz"):
        raise typer.BadParameter(f"--out must end in .npz, got {out!r}")
    try:
        _g._check_dsp(d_sp)
        if surface not in ("rough", "smooth"):
            raise ValueError(f"--surface must be rough or smooth, got {surface!r}")
        if n_grains < 1:
            raise ValueError(f"--n-grains must be >= 1, got {n_grains}")
        if envelope == "sphere":
            envs = [_g.SphereEnvelope()] * n_grains
        else:
            if not _Path(envelope).is_file():
                raise ValueError(f"--envelope must be 'sphere' or an existing envelope file, got {envelope!r}")
            from jamjax.ct import load_envelopes, voxel_envelopes

            envs = voxel_envelopes(load_envelopes(envelope))[:n_grains]
            if len(envs) < n_grains:
                raise ValueError(f"{envelope} holds {len(envs)} envelopes, fewer than --n-grains {n_grains}")
        n_pack = packing_n if packing_n is not None else _g.default_packing_size(d_sp)
        packings = []
        for k in range(n_grains):  # engine runs first (each shows its own jamming bar), cached
            if progress:
                typer.echo(f"packing {k + 1}/{n_grains}: n={n_pack} seed={seed + k}")
            packings.append(_g.subparticle_packing(n_pack, seed=seed + k, progress=progress))
        from rich.progress import track

        grains = [_g.build_grain(envs[k], d_sp, surface, seed=seed + k, packing=packings[k], name=f"grain_{k}")
                  for k in track(range(n_grains), description=f"building {surface} grains",
                                 disable=not progress)]
        lib = _g.GrainLibrary(grains)
        lib.save(out)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    typer.echo(lib.summary().to_string(index=False))
    typer.echo(f"library written to {out}")


@grains_app.command("info")
def grains_info_cmd(
    library: str = typer.Argument(..., help="Grain library (.npz)."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON records instead of a table."),
) -> None:
    """Print one row per grain of a library (subparticles, exposed, inertia, phi_G, volume)."""
    from jamjax.grains import GrainLibrary

    try:
        lib = GrainLibrary.load(library)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    df = lib.summary()
    typer.echo(df.to_json(orient="records", indent=2) if json_out else df.to_string(index=False))
# --- end clumps ---------------------------------------------------------------------------------

# --- morphology: morph (owner: morphology) -------------------------------------------------------
@app.command("morph")
def morph_cmd(
    image: str | None = typer.Argument(None, help="Grain image (PNG/TIFF/JPG, grayscale or binary)."),
    library: str | None = typer.Option(None, "--library", help="Grain library file (GrainLibrary.load)."),
    pixel_size: float | None = typer.Option(None, "--pixel-size", help="Image pixel size in um (reports D_2D in um)."),
    preset: str = typer.Option("paper", "--preset", help="paper | wadell (see docs/morphology.md)."),
    select: str = typer.Option("single", "--select", help="single | largest | k (k-th largest grain) in an image."),
    foreground: str = typer.Option("auto", "--foreground", help="auto | dark | bright grain phase in an image."),
    threshold: float | None = typer.Option(None, "--threshold", help="Gray threshold (default: Otsu)."),
    px_per_grain: float = typer.Option(900.0, "--px-per-grain", help="Library: px per grain D_2D (paper: ~900)."),
    px_per_dsp: float | None = typer.Option(None, "--px-per-dsp", help="Library: px per subparticle diameter instead."),
    orientation: str = typer.Option("pca", "--orientation", help="Library: pca | max_area projection plane."),
    figure: str | None = typer.Option(None, "--figure", help="Write a Fig. 10-style overlay PNG here."),
    grain: int = typer.Option(0, "--grain", help="Library: which grain --figure draws."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
    out: str | None = typer.Option(None, "--out", help="Also write the JSON to this file."),
) -> None:
    """Sphericity, roundness and roughness (Section 4) of a grain image or of every grain of a library."""

    from jamjax import morphology as _m

    if (image is None) == (library is None):
        raise typer.BadParameter("give exactly one of IMAGE or --library")
    try:
        params = _m.MorphologyParams.preset(preset)
        if library is None:
            sel: str | int = int(select) if select.lstrip("-").isdigit() else select
            if isinstance(sel, int) and sel < 0:
                raise ValueError(f"--select must be single, largest or a rank >= 0, got {select}")
            res = _m.measure_image(image, pixel_size_um=pixel_size, threshold=threshold,
                                   foreground=foreground, select=sel, params=params)  # type: ignore[arg-type]
            rep = res.to_dict()
            drawn = res
        else:
            if pixel_size is not None:
                raise ValueError("--pixel-size applies to an IMAGE, not to --library")
            if orientation not in ("pca", "max_area"):
                raise ValueError(f"--orientation must be pca or max_area, got {orientation!r}")
            lib = _m.measure_library(_m.load_library(library), px_per_grain=px_per_grain,
                                     px_per_dsp=px_per_dsp, orientation=orientation,  # type: ignore[arg-type]
                                     params=params, progress=not json_out)
            if not (0 <= grain < len(lib.grains)):
                raise ValueError(f"--grain {grain} is out of range: the library has {len(lib.grains)} grains")
            rep = lib.to_dict()
            rep["library"] = library
            drawn = lib.grains[grain]
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    if figure is not None:
        from pathlib import Path as _Path

        _Path(figure).parent.mkdir(parents=True, exist_ok=True)
        _m.plot_morphology(drawn, figure)
        rep["figure"] = figure
    text = _report_json(rep, out)
    if json_out:
        typer.echo(text)
    elif library is None:
        typer.echo(f"{image}: sphericity {rep['sphericity']:.4f}  roundness {rep['roundness']:.4f}  "
                   f"roughness {rep['roughness']:.4f}  D_2D {rep['d2d_px']:.1f} px"
                   + (f" = {rep['d2d_um']:.1f} um" if rep["d2d_um"] is not None else "")
                   + ("" if rep["roundness_status"] == "ok" else "  (no corner circle fitted: roundness 0)"))
    else:
        mu, sd = rep["mean"], rep["std"]
        typer.echo(f"{library}: {rep['n_grains']} grains at {rep['px_per_dsp']['mean']:.1f} px/d_sp")
        for k in ("sphericity", "roundness", "roughness", "d2d_px"):
            typer.echo(f"  {k:10s} {mu[k]:.4f} +- {sd[k]:.4f}")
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
    library: str | None = typer.Option(None, "--library", help="Grain library (.npz) to jam with --verify (rigid clumps) instead of spheres."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON instead of text."),
    out: str | None = typer.Option(None, "--out", help="Also write the JSON report to this file."),
) -> None:
    """Effective friction mu for given grain descriptors and target phi_J, from eqn (13) (Section 7)."""

    from jamjax import calibrate as _cal

    if iterate and not verify:
        raise typer.BadParameter("--iterate needs --verify")
    try:
        d = _cal.resolve_descriptors(sphericity, roundness, roughness, morphology)
        jam_fn = None
        if verify:  # build the simulator first so that a bad --library fails before any output
            jam_fn = (_cal.library_jam_function(library, realizations=realizations, seed=jam_seed)
                      if library is not None else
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
    text = _report_json(rep, out)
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
    d_sp: float | None = typer.Option(None, "--d-sp", help="Also carve the selected envelopes into BPM grains "
                                      "at this d_sp (paper: 0.1, 0.083); writes DIR/bpm_library.npz."),
    json_out: bool = typer.Option(False, "--json", help="Print JSON."),
) -> None:
    """CT stack -> envelopes -> eqn (4) sizes -> PSD-matched selection (RMSE < 3 %) + PSD plot."""
    from jamjax import ct as _ct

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

# --- studies: study (owner: studies) -------------------------------------------------------------
@app.command("study")
def study_cmd(
    preset: str = typer.Option("quick", "--preset", help="quick (minutes) | paper (Table 2 in full, paper protocol)."),
    out: str | None = typer.Option(None, "--out", help="Study folder (default out/study_<preset>); rerun to resume."),
    types: str | None = typer.Option(None, "--types", help="Comma list: regular_rough,regular_smooth,irregular."),
    d_sp: list[float] | None = typer.Option(None, "--d-sp", help="Subparticle diameters (repeat the option)."),
    mu: list[float] | None = typer.Option(None, "--mu", help="Friction coefficients (repeat the option)."),
    realizations: int | None = typer.Option(None, "--realizations", "-r", help="Realizations per case."),
    grains: int | None = typer.Option(None, "--grains", help="Grains per realization (paper 50, quick 12)."),
    rate: float | None = typer.Option(None, "--rate", help="Max strain per increment."),
    ke_stop: float | None = typer.Option(None, "--ke-stop", help="KE/mass stop, reduced."),
    phi_init: float | None = typer.Option(None, "--phi-init", help="Packing fraction of the dilute start."),
    max_steps: int | None = typer.Option(None, "--max-steps", help="Step budget per case."),
    seed: int | None = typer.Option(None, "--seed", help="Insertion and grain-building seed."),
    envelopes: str | None = typer.Option(None, "--envelopes", help="CT envelopes (.npz) for irregular grains."),
    retry_failed: bool = typer.Option(False, "--retry-failed", help="Rerun recorded cases that did not jam."),
    max_cases: int | None = typer.Option(None, "--max-cases", help="Run at most this many new cases."),
    plot_only: bool = typer.Option(False, "--plot-only", help="Only (re)draw the figures from the results."),
    plot: bool = typer.Option(True, "--plot/--no-plot", help="Draw Figs. 12-14, 16 analogues."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
    json_out: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Run a resumable study (grain type x d_sp x mu x realizations); results.csv loads with the dataset."""
    import json as _json

    from jamjax import study as _study

    try:
        tl = [t.strip() for t in types.split(",") if t.strip()] if types else None
        if max_cases is not None and max_cases < 1:
            raise ValueError(f"--max-cases must be >= 1, got {max_cases}")
        rep = _study.run_and_plot(preset, out, grain_types=tl, d_sps=d_sp or None, mus=mu or None,
                                  realizations=realizations, envelopes=envelopes, retry_failed=retry_failed,
                                  max_cases=max_cases, plot=plot, run=not plot_only, progress=progress,
                                  log=None if json_out else typer.echo, n_grains=grains, rate=rate,
                                  ke_per_mass=ke_stop, phi_init=phi_init, max_steps=max_steps, seed=seed)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from exc
    except KeyboardInterrupt:
        typer.echo("interrupted: finished cases are saved; rerun the same command to resume", err=True)
        raise typer.Exit(130)
    if json_out:
        typer.echo(_json.dumps(rep, indent=2))
    else:
        typer.echo(f"{rep['done']}/{rep['cases']} cases done ({rep['ok']} jammed) in {rep['folder']}; "
                   f"results: {rep['results']}")
        for r in rep["rows"]:
            typer.echo(f"  {r['grain_type']:15s} d_sp {r['d_sp']:.3f} mu {r['mu']:.2f}: phi_J {r['phi_j']:.4f}"
                       + (f" +- {r['phi_j_std']:.4f}" if r["phi_j_std"] is not None else "")
                       + f"  (S {r['sphericity']:.3f}, RD {r['roundness']:.3f}, RH {r['roughness']:.3f})")
        for k, v in rep["figures"].items():
            typer.echo(f"  {k}: {v}")
    if rep["remaining"]:
        raise typer.Exit(3)
# --- end studies ---------------------------------------------------------------------------------


def main() -> None:  # console-script entry point
    app()


if __name__ == "__main__":
    main()
