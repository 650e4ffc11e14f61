"""``jamjax moduli``: pressure, elastic moduli and the stability certificate of a saved jammed state."""

from __future__ import annotations

import enum
from pathlib import Path

import typer

from jamjax.cli._app import app, emit, fail

UNITS = "reduced units: stress in E (the particles' Young's modulus), lengths in (sub)particle diameters"


class Sliding(enum.StrEnum):
    free = "free"
    slip = "slip"
    stuck = "stuck"


class Method(enum.StrEnum):
    auto = "auto"
    dense = "dense"
    sparse = "sparse"


def _fmt(x, spec: str = ".6g") -> str:
    return "n/a" if x is None else format(x, spec)


@app.command("moduli")
def moduli_cmd(
    state: Path = typer.Argument(
        ..., help="State file (.npz: positions, radii, box; optional springs and grain keys; docs/mechanics.md)."
    ),
    sliding: Sliding = typer.Option(
        Sliding.free,
        "--sliding",
        help="Contacts at the Coulomb cap: free (no tangential stiffness), slip (Coulomb consistent tangent), "
        "stuck (elastic springs).",
    ),
    method: Method = typer.Option(Method.auto, "--method", help="Stiffness assembly: dense, sparse, or auto."),
    tensor: bool = typer.Option(False, "--tensor", help="Also print the 6x6 elastic tensor (Voigt)."),
    out: Path | None = typer.Option(None, "--out", help="Also write the JSON report here."),
    json_out: bool = typer.Option(False, "--json", help="Print the JSON report instead of the summary."),
) -> None:
    """Pressure, bulk and shear modulus (affine + non-affine, by autodiff) and rigidity of a jammed state.

    Values are in reduced units: stress (pressure and moduli) in E, the particles' Young's modulus;
    lengths in (sub)particle diameters. Rattlers are removed first; a packing with zero modes is
    reported not stable and has no moduli.
    Exit codes: 0 stable (moduli printed), 2 bad input (file missing or malformed), 1 runtime failure
    (including a packing that is not stable: the report is still printed).
    """
    from jamjax.mechanics.state import StateFileError, load_state

    try:
        packing = load_state(state)
    except StateFileError as exc:
        fail(exc, code=2)
    from jamjax.mechanics.moduli import moduli
    from jamjax.mechanics.stiffness import MechanicsError

    try:
        rep = moduli(packing, sliding=sliding.value, method=method.value)
    except ValueError as exc:  # e.g. a box too small for its spheres: the file describes no usable packing
        fail(exc, code=2)
    except (MechanicsError, RuntimeError, ArithmeticError, MemoryError) as exc:
        fail(exc, code=1)
    rep = {"state": str(state), "units": UNITS, **rep}
    if not tensor:
        rep.pop("elastic_tensor", None)
    lines = [
        f"state            {state}",
        f"pressure         {_fmt(rep['pressure'])}",
        f"bulk_modulus     {_fmt(rep['bulk_modulus'])}",
        f"shear_modulus    {_fmt(rep['shear_modulus'])}",
        f"stable           {rep['stable']}" + ("" if rep["stable"] else f"  ({rep['reason']})"),
        f"zero_modes       {rep['zero_modes']}",
        f"rattlers         {rep['n_rattlers']}" + (f"  {rep['rattlers'][:20]}" if rep["rattlers"] else ""),
        f"z                {_fmt(rep['z'], '.4f')}  (z_iso {_fmt(rep['z_iso'], '.4g')})",
        f"friction         mu = {rep['mu']:g}" + (f", sliding contacts: {rep['sliding']}" if rep["friction"] else ""),
        f"({UNITS})",
    ]
    if tensor and rep.get("elastic_tensor") is not None:
        lines.append("elastic tensor C (Voigt xx yy zz yz xz xy):")
        lines += ["  " + " ".join(f"{v: .5e}" for v in row) for row in rep["elastic_tensor"]]
    emit(rep, None if out is None else str(out), json_out, "\n".join(lines))
    if not rep["stable"]:
        typer.echo(f"Error: the packing is not mechanically stable ({rep['reason']}): no moduli", err=True)
        raise typer.Exit(1)
