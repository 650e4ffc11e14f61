"""The pressure controller of the compression (Section 5), one implementation for every driver.

Per axis, the strain per increment is ``clip(g(p) (1 - p/p*), -cap, cap)``, updated at read steps
from that axis's pressure. The gain ``g`` rises as p falls, ``g = gain (p/p*)^(-5/6)`` (a Hertz
packing's stiffness grows as ``p^(1/3)`` and its sound-crossing time falls as ``p^(-1/6)``), so the
controller is fast while dilute and gentle at the target. A hysteresis holds the box still once
every axis is within half the band, until one leaves the band: band-edge chatter would otherwise keep
feeding kinetic energy. A packing has jammed when it is held, every axis is within the band and the
kinetic energy is below the stop.

The functions are written against an array namespace ``xp`` (``numpy`` or ``jax.numpy``), so the
engine's compiled step (batched, traced) and the LAMMPS port's Python loop
(:class:`jamjax.lammps.run.PressureController`) run the same rule, not two copies of it. The paper's
literal rule (a fixed strain step outside the band) is :func:`paper_rule`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["pressure_control", "jammed", "paper_rule"]


def _column(x, xp):
    """A per-lane value (scalar or (B,)) as a column that broadcasts against (B, 3)."""
    return xp.reshape(xp.asarray(x), (-1, 1))


def pressure_control(pr, hold, strain, read, gain, cap, band, xp: Any = np):
    """One controller update for a batch of lanes.

    Parameters
    ----------
    pr: (B, 3) per-axis pressure over the target, p/p*.
    hold: (B,) the box was held still; strain: (B, 3) the current strain per increment.
    read: (B,) whether this increment reads the pressure (elsewhere strain and hold are kept).
    gain, cap, band: (B,) or scalars: the gain at p*, the strain cap, the relative band.

    Returns ``(strain (B, 3), hold (B,))``.
    """
    gain, cap, band = (_column(x, xp) for x in (gain, cap, band))
    err = 1.0 - pr
    aerr = xp.abs(err)
    g = gain * xp.maximum(pr, 1e-3) ** (-5.0 / 6.0)
    inner = aerr <= 0.5 * band
    hold = xp.where(read, xp.where(hold, xp.all(aerr <= band, axis=1), xp.all(inner, axis=1)), hold)
    new_strain = xp.where(inner | hold[:, None], 0.0, xp.clip(g * err, -cap, cap))
    return xp.where(read[:, None], new_strain, strain), hold


def jammed(pr, hold, ke, ke_stop, band, xp: Any = np):
    """``(B,)`` jammed: held, every axis within the band, and kinetic energy at or below ``ke_stop``."""
    return hold & xp.all(xp.abs(1.0 - pr) <= _column(band, xp), axis=1) & (ke <= ke_stop)


def paper_rule(pr, rate, band, xp: Any = np):
    """The paper's literal controller: a fixed strain step ``rate`` toward the target on every axis
    outside the band, none inside. ``pr`` (..., 3); returns the strain per increment (..., 3)."""
    err = 1.0 - pr
    return xp.where(xp.abs(err) <= band, 0.0, xp.sign(err) * rate)
