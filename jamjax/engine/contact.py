"""The contact law of eqns (1)-(2): Hertz normal force, viscous damping, tangential history spring
with a Coulomb cap.

jamjax matches LAMMPS ``pair_style gran/hertz/history`` (the law the paper ran, LAMMPS 3 Nov 2022)
term by term, in reduced units (see :mod:`jamjax.engine.units`)::

    F = sqrt(delta R_eff) [ (k_n delta n - m_eff gamma_n v_n) - (k_t ds_t + m_eff gamma_t v_t) ]

* ``k_n = 4G / (3 (1 - nu))``, ``k_t = 4G / (2 - nu)``, ``G = E / (2 (1 + nu))`` (pressure units);
  ``gamma_t = gamma_n / 2`` (the paper's ``m_sp gamma / 2``).
* ``m_eff = m_i m_j / (m_i + m_j)`` where ``m`` is the mass of the *body* a particle belongs to
  (for a rigid clump, the grain mass, as LAMMPS does for ``fix rigid``).
* Tangential spring, LAMMPS classic order ("shear history"): ``ds_t += v_t,rel dt``; project
  ``ds_t`` onto the tangent plane **without** restoring its length; ``fs = -sqrt(delta R_eff)
  (k_t ds_t + m_eff gamma_t v_t,rel)``; Coulomb cap ``|fs| <= mu |F_n|`` with ``F_n`` the full normal
  force (damping included); when capped, ``fs`` is scaled to the cap and the spring reset to match it.
  A pair that stops touching forgets its history. (``pair_style granular ... tangential mindlin``
  rotates and rescales the spring instead; we follow the law the paper used.)
* ``v_t,rel = v_t - (R_i w_i + R_j w_j) x n`` and torques ``tau_i = -R_i n x fs``,
  ``tau_j = -R_j n x fs``.
* As in LAMMPS the damped normal force is not clipped at zero.

Everything here is a pure per-pair function of plain arrays; :mod:`jamjax.engine.pairs` maps it over a
``jax_md.partition`` neighbour list. ``jamjax/csrc/hertz.cc`` (:mod:`jamjax.engine.native`) is the same
law, operation for operation, as one C++ loop over the pair slots: the engine's fast path on CPU.
Hard cases are made finite: coincident centres get a fixed normal, and ``sqrt(delta)`` is guarded so
that the force and its gradient are exactly zero at ``delta = 0``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

__all__ = [
    "ContactParams",
    "PairGeometry",
    "pair_geometry",
    "normal_force",
    "tangential_force",
    "hertz_energy",
    "remap_history",
    "pair_keys",
    "sort_pairs",
]


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ContactParams:
    """Coefficients of eqns (1)-(2) in reduced units (stress in E, length in d, mass in m).

    A pytree: its fields are traced values of the compiled step, not compile-time constants, so one
    compile serves every mu (and stiffness, damping), ``jax.vmap`` can sweep them and ``jax.grad`` can
    differentiate with respect to them. Whether friction and damping terms exist at all is static
    structure (:class:`jamjax.engine.config.Effects`).
    """

    kn: Any  #: Hertz normal stiffness 4G/(3(1-nu))
    kt: Any  #: tangential spring stiffness 4G/(2-nu)
    gamma_n: Any  #: normal damping (LAMMPS gamma_n)
    gamma_t: Any  #: tangential damping
    mu: Any  #: Coulomb friction coefficient

    @classmethod
    def from_material(
        cls, E: float = 1.0, nu: float = 0.3, gamma_n: float = 0.0, mu: float = 0.0, gamma_t: float | None = None
    ) -> ContactParams:
        """Stiffnesses from Young's modulus and Poisson's ratio (LAMMPS conventions, see module doc)."""
        for name, v in (("E", E), ("gamma_n", gamma_n), ("mu", mu)):
            if not math.isfinite(v) or v < 0 or (name == "E" and v == 0):
                raise ValueError(f"{name} must be finite and {'> 0' if name == 'E' else '>= 0'}, got {v}")
        if not (-1.0 < nu < 0.5):
            raise ValueError(f"Poisson's ratio nu must lie in (-1, 0.5), got {nu}")
        G = E / (2.0 * (1.0 + nu))
        return cls(
            kn=4.0 * G / (3.0 * (1.0 - nu)),
            kt=4.0 * G / (2.0 - nu),
            gamma_n=gamma_n,
            gamma_t=gamma_n / 2.0 if gamma_t is None else gamma_t,
            mu=mu,
        )

    def as_array(self, dtype) -> jnp.ndarray:
        """``[kn, kt, gamma_n, gamma_t, mu]`` as one array (the native kernel's parameter buffer)."""
        return jnp.stack([jnp.asarray(x, dtype) for x in (self.kn, self.kt, self.gamma_n, self.gamma_t, self.mu)], -1)

    def replace(self, **changes) -> ContactParams:
        return dataclasses.replace(self, **changes)


class PairGeometry(NamedTuple):
    n: jnp.ndarray  #: unit normal from j to i, (..., 3)
    delta: jnp.ndarray  #: overlap r_i + r_j - |r_ij|, (...)
    r_eff: jnp.ndarray  #: r_i r_j / (r_i + r_j)
    touching: jnp.ndarray  #: delta > 0 (and a real pair)
    poly: jnp.ndarray  #: sqrt(delta r_eff), zero where not touching


def pair_geometry(
    dr: jnp.ndarray, radius_i: jnp.ndarray, radius_j: jnp.ndarray, valid: jnp.ndarray | bool = True
) -> PairGeometry:
    """Normal, overlap and Hertz prefactor for pairs with separation ``dr = r_i - r_j``.

    Coincident centres (``|dr| = 0``) get the normal ``+x`` so that the force stays finite; at
    ``delta <= 0`` everything is exactly zero with zero gradient.
    """
    r2 = jnp.sum(dr * dr, axis=-1)
    nonzero = r2 > 0
    dist = jnp.sqrt(jnp.where(nonzero, r2, 1.0))
    ex = jnp.zeros_like(dr).at[..., 0].set(1.0)
    n = jnp.where(nonzero[..., None], dr / dist[..., None], ex)
    dist = jnp.where(nonzero, dist, 0.0)
    rsum = radius_i + radius_j
    delta = rsum - dist
    touching = (delta > 0) & valid
    r_eff = radius_i * radius_j / rsum
    poly = jnp.where(touching, jnp.sqrt(jnp.where(touching, delta, 1.0) * r_eff), 0.0)
    return PairGeometry(n, jnp.where(touching, delta, 0.0), r_eff, touching, poly)


def normal_force(
    geom: PairGeometry, vn: jnp.ndarray, m_eff: jnp.ndarray, params: ContactParams, damping: bool = True
) -> jnp.ndarray:
    """Signed magnitude of the normal force on i along ``n``: ``poly (k_n delta - m_eff gamma_n v_n)``.

    ``vn = (v_i - v_j) . n``. Zero where the pair does not touch. ``damping=False`` leaves the
    viscous term out of the graph (the same as ``gamma_n = 0``).
    """
    spring = params.kn * geom.delta
    fn = geom.poly * (spring - m_eff * params.gamma_n * vn if damping else spring)
    return jnp.where(geom.touching, fn, 0.0)


def tangential_force(
    geom: PairGeometry,
    shear: jnp.ndarray,
    vtr: jnp.ndarray,
    fn: jnp.ndarray,
    m_eff: jnp.ndarray,
    params: ContactParams,
    dt,
    damping: bool = True,
):
    """Tangential force on i and the updated spring ``ds_t`` (LAMMPS gran/hertz/history order).

    Parameters
    ----------
    shear: (..., 3) spring displacement carried by the contact.
    vtr: (..., 3) tangential relative velocity at the contact point, ``v_t,rel``.
    fn: (...) signed normal force magnitude from :func:`normal_force`.
    damping: False leaves the viscous term out of the graph (the same as ``gamma_t = 0``).

    Returns ``(fs, shear_new)``; both zero for pairs that do not touch (the contact forgets).
    """
    t = geom.touching[..., None]
    shear = shear + vtr * dt
    shear = shear - jnp.sum(shear * geom.n, axis=-1, keepdims=True) * geom.n
    if damping:
        damp = m_eff[..., None] * params.gamma_t * vtr if jnp.ndim(m_eff) else m_eff * params.gamma_t * vtr
        fs = -geom.poly[..., None] * (params.kt * shear + damp)
    else:
        fs = -geom.poly[..., None] * (params.kt * shear)
    fs2 = jnp.sum(fs * fs, axis=-1)
    cap = params.mu * jnp.abs(fn)
    over = fs2 > cap * cap
    fs_mag = jnp.sqrt(jnp.where(over, fs2, 1.0))
    scale = jnp.where(over, cap / fs_mag, 1.0)[..., None]
    # capped: scale the force and reset the spring to the one that gives it (LAMMPS)
    reset = scale * (shear + damp / params.kt) - damp / params.kt if damping else scale * shear
    shear = jnp.where(over[..., None], reset, shear)
    fs = fs * scale
    return jnp.where(t, fs, 0.0), jnp.where(t, shear, 0.0)


def hertz_energy(geom: PairGeometry, params: ContactParams) -> jnp.ndarray:
    """Elastic energy of the Hertz normal spring, ``(2/5) k_n sqrt(R_eff) delta^(5/2)`` per pair."""
    return jnp.where(geom.touching, 0.4 * params.kn * geom.poly * geom.delta * geom.delta, 0.0)


def pair_keys(idx: jnp.ndarray, n: int) -> jnp.ndarray:
    """Key ``i * n + j`` of each neighbour-list slot ``idx = (2, M)``; padding -> the largest key.

    int64 where JAX has it (x64 on); a float32 system without x64 gets int32 keys, which hold every
    pair of up to 46,340 contact spheres (refused beyond).
    """
    kind = jnp.int64 if jax.config.jax_enable_x64 else jnp.int32
    big = jnp.iinfo(kind).max
    if n * n > big:
        raise ValueError(f"{n} contact spheres need 64-bit pair keys: turn on jax_enable_x64 (float64 does)")
    i, j = idx[0].astype(kind), idx[1].astype(kind)
    return jnp.where(idx[0] < n, jnp.minimum(i, j) * n + jnp.maximum(i, j), big)


def sort_pairs(idx: jnp.ndarray, n: int) -> jnp.ndarray:
    """The slots of a neighbour list ``idx = (2, M)`` in ascending :func:`pair_keys` order, padding last.

    A list's slot order otherwise follows the cell grid and capacity it was built with, which depend
    on when the list was last allocated (a lane refilled into a batch's dense lists, a job run alone
    from dilute lists): the pair forces would then be summed in another order and the trajectory
    round differently. Sorted, the order depends only on which pairs the list holds. The sort is on the
    pair ``(min, max)`` itself, not on its key, so that it needs no 64-bit keys for large systems.
    """
    pad = idx[0] >= n
    lo = jnp.where(pad, n, jnp.minimum(idx[0], idx[1]))
    hi = jnp.where(pad, n, jnp.maximum(idx[0], idx[1]))
    _, _, i, j = lax.sort((lo, hi, idx[0], idx[1]), num_keys=2)
    return jnp.stack([i, j])


def remap_history(old_idx: jnp.ndarray, old_hist: jnp.ndarray, new_idx: jnp.ndarray, n: int) -> jnp.ndarray:
    """Carry per-contact history across a neighbour-list rebuild.

    Contacts are keyed by their particle pair; the old keys are sorted once and each new slot looks
    its key up with ``searchsorted`` (O(M log M), vmappable). New pairs start at zero. Capacities of
    the old and new lists may differ.
    """
    old_keys = pair_keys(old_idx, n)
    new_keys = pair_keys(new_idx, n)
    order = jnp.argsort(old_keys)
    sorted_keys = old_keys[order]
    pos = jnp.clip(jnp.searchsorted(sorted_keys, new_keys), 0, sorted_keys.shape[0] - 1)
    found = (sorted_keys[pos] == new_keys) & (new_idx[0] < n)
    return jnp.where(found[:, None], old_hist[order[pos]], 0.0)
