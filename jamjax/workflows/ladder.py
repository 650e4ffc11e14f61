"""The frictional-sphere ladder: phi_J and the contact number z of Hertz spheres against mu, reached
two ways, so that protocol and model can be told apart.

* ``compress``: the default protocol (Section 5): a dilute insertion compressed to the target pressure
  p*, read at the kinetic-energy stop.
* ``decompress``: a protocol like Silbert's (Soft Matter 6, 2918, 2010): the same insertions jammed at a
  higher pressure, then decompressed in steps toward lower pressure, each step relaxed to the same stop;
  phi_J and z are extrapolated to p -> 0 from the lowest steps by the Hertz scaling
  ``phi - phi_J ~ p^(2/3)`` and ``z - z_J ~ p^(1/3)``.

The decompression ladder passes through p* itself, so the two protocols are also compared at the same
pressure: the difference there is the preparation history, the rest is the extrapolation.

z counts the force-bearing contacts of the non-rattlers: bodies with fewer than ``d + 1 = 4`` contacts
(frictionless) or 2 (frictional: a two-contact strut carries load) are removed until none is left
(O'Hern, Silbert, Liu and Nagel, PRE 68, 011306, 2003).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["with_target_pressure", "contact_numbers", "extrapolate", "decompress"]


def with_target_pressure(engine, state, p_target: float):
    """``state`` (every lane) set to jam again at ``p_target``: each lane gets the traced parameters a jam
    to ``p_target`` would use (time step, drag, controller gain, quasi-static rate; its own mu and
    realization), its stop flags and step count cleared (lane b runs job b), its springs and velocities kept."""
    from jamjax.engine import Engine

    if not np.isfinite(p_target) or p_target <= 0:
        raise ValueError(f"p_target must be a positive pressure p/E, got {p_target!r}")
    stage = Engine(engine.system, engine.protocol.replace(p_target=float(p_target)), engine.model,
                   effects=engine.effects, kernel=engine.kernel)  # fmt: skip
    mus = np.asarray(state.params.contact.mu, np.float64)
    reals = np.asarray(state.realization)
    lanes = [stage.step_params(float(m), int(r)) for m, r in zip(mus, reals)]
    params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *lanes)
    params = jax.tree_util.tree_map(lambda new, old: new.astype(old.dtype), params, state.params)
    B = reals.shape[0]
    return dataclasses.replace(
        state, params=params, done=jnp.zeros(B, bool), hold=jnp.zeros(B, bool),
        steps=jnp.zeros_like(state.steps), strain=jnp.zeros_like(state.strain),
        job=jnp.arange(B, dtype=state.job.dtype),
    )  # fmt: skip


def contact_numbers(positions, radii, box, frictional: bool) -> tuple[float, int]:
    """``(z of the non-rattlers, rattlers)`` of one sphere packing (absolute positions (N, 3), radii (N,),
    box (3,)); contacts are overlapping pairs under the minimum image."""
    from scipy.spatial import cKDTree

    x = np.mod(np.asarray(positions, np.float64), box)
    r = np.asarray(radii, np.float64)
    pairs = cKDTree(x, boxsize=np.asarray(box, np.float64)).query_pairs(2.0 * float(r.max()), output_type="ndarray")
    d = x[pairs[:, 0]] - x[pairs[:, 1]]
    d -= box * np.round(d / box)
    touching = np.linalg.norm(d, axis=1) < r[pairs[:, 0]] + r[pairs[:, 1]]
    pairs = pairs[touching]
    need = 2 if frictional else 4
    alive = np.ones(len(x), bool)
    while True:
        keep = alive[pairs[:, 0]] & alive[pairs[:, 1]]
        count = np.bincount(pairs[keep].ravel(), minlength=len(x))
        drop = alive & (count < need)
        if not drop.any():
            break
        alive &= ~drop
    n = int(alive.sum())
    return (2.0 * int(keep.sum()) / n if n else 0.0), int(len(x) - n)


def lane_contacts(engine, state) -> list[tuple[float, int]]:
    """:func:`contact_numbers` of every lane of a sphere state."""
    s = np.asarray(state.dof.s, np.float64)
    box = np.asarray(state.box, np.float64)
    mus = np.asarray(state.params.contact.mu, np.float64)
    radii = engine.system.radius_array()
    return [contact_numbers(s[b] * box[b], radii, box[b], mus[b] > 0) for b in range(s.shape[0])]


def extrapolate(pressures: Sequence[float], values: Sequence[float], exponent: float) -> tuple[float, float]:
    """``(value at p -> 0, its standard error)`` from a least-squares line of value against p^exponent."""
    p = np.asarray(pressures, np.float64)
    v = np.asarray(values, np.float64)
    if p.size < 2 or not np.all(np.isfinite(v)) or not np.all(p > 0):
        raise ValueError("extrapolate needs at least two finite values at positive pressures")
    X = np.column_stack([np.ones_like(p), p**exponent])
    coef, res, *_ = np.linalg.lstsq(X, v, rcond=None)
    if p.size > 2:
        s2 = float(np.sum((v - X @ coef) ** 2)) / (p.size - 2)
        se = float(np.sqrt(s2 * np.linalg.inv(X.T @ X)[0, 0]))
    else:
        se = float("nan")
    return float(coef[0]), se


def decompress(engine, state, pressures: Sequence[float], progress: bool = False, on_stage=None) -> list[dict]:
    """Relax ``state`` at each pressure of ``pressures`` in turn (each stage starts from the last);
    one record per stage: ``p_target``, per lane ``phi``, ``z``, ``rattlers``, ``steps``, ``converged``.
    ``on_stage(record, state)`` is called after each stage (to save progress)."""
    out = []
    for p in pressures:
        st = with_target_pressure(engine, state, float(p))
        res, state = engine.run(state=st, progress=progress)
        zs = lane_contacts(engine, state)
        rec = {
            "p_target": float(p),
            "phi": [float(x) for x in res.phi_J],
            "z": [z for z, _ in zs],
            "rattlers": [k for _, k in zs],
            "steps": [int(x) for x in res.steps],
            "converged": [bool(x) for x in res.converged],
        }
        out.append(rec)
        if on_stage is not None:
            on_stage(rec, state)
    return out
