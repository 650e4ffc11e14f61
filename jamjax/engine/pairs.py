"""Contact forces over a neighbour list: eqns (1)-(2) summed per contact sphere, and the kernel choice.

:func:`contact_forces` maps the per-pair law of :mod:`jamjax.engine.contact` over the slots of a
``jax_md.partition`` OrderedSparse list; it is the pure ``jax.numpy`` reference, differentiable and
the accelerator path. :func:`jamjax.engine.native.contact_forces_native` computes the same in one C++
XLA FFI call, the fast path on CPU. :func:`pair_function` picks one and binds what is static (the
effects and the displacement), so a body model calls a single function ``pair(...)`` and never the
engine.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp

from .._jaxmd import space
from .config import Effects
from .contact import ContactParams, normal_force, pair_geometry, tangential_force

__all__ = ["contact_forces", "pair_function", "pick_kernel", "PairFunction", "KERNELS"]

KERNELS = ("auto", "native", "jax")

#: ``pair(s, vel, omega, box, idx, hist, radius, body_mass, params, dt, active=None, offset=None)``
#: -> ``(force, torque | None, hist, virial, contacts)``; see :func:`contact_forces`.
PairFunction = Callable[..., tuple]


def contact_forces(
    displacement: Callable,
    s: jnp.ndarray,
    vel: jnp.ndarray,
    omega: jnp.ndarray | None,
    box: jnp.ndarray,
    idx: jnp.ndarray,
    hist: jnp.ndarray | None,
    radius: jnp.ndarray,
    body_mass: jnp.ndarray,
    params: ContactParams,
    dt,
    friction: bool,
    active: jnp.ndarray | None = None,
    offset: jnp.ndarray | None = None,
    damping: bool = True,
):
    """Eqns (1)-(2) summed per contact sphere (one realization).

    Parameters
    ----------
    s: (N, 3) fractional positions of the contact spheres; ``vel``/``omega`` their velocities.
    idx: (2, M) OrderedSparse pairs, padding = N.  hist: (M, 3) spring per slot (``friction`` only).
    radius: (N,) radii; body_mass: (N,) mass of the body each sphere belongs to (sets m_eff).
    params: the contact coefficients (traced); dt: the time step the spring integrates over.
    active: optional (N,) bool; pairs with an inactive sphere (clump padding) exert nothing.
    offset: optional (N, 3) position of each sphere relative to its body's centre (rigid clumps): the
        virial's branch vector is body centre to body centre, ``dr - (offset_i - offset_j)``.
    friction, damping: static structure: without friction no tangential force, torque or history.

    Returns ``(force (N,3), torque (N,3) or None, hist, virial (3,), contacts)``: torque is about each
    sphere's own centre, ``virial`` the per-axis contact virial ``sum f_ij,a branch_ij,a`` and
    ``contacts`` the number of touching pairs.
    """
    n = s.shape[0]
    i, j = idx[0], idx[1]
    valid = i < n
    ic, jc = jnp.where(valid, i, 0), jnp.where(valid, j, 0)
    if active is not None:
        valid = valid & active[ic] & active[jc]
    dr = space.map_bond(partial(displacement, box=box))(s[ic], s[jc])
    geom = pair_geometry(dr, radius[ic], radius[jc], valid)
    mi, mj = body_mass[ic], body_mass[jc]
    m_eff = mi * mj / (mi + mj)
    vr = vel[ic] - vel[jc]
    vn = jnp.sum(vr * geom.n, axis=-1)
    fn = normal_force(geom, vn, m_eff, params, damping)
    f_pair = fn[:, None] * geom.n
    torque = None
    if friction:
        wsum = radius[ic, None] * omega[ic] + radius[jc, None] * omega[jc]
        vtr = vr - vn[:, None] * geom.n - jnp.cross(wsum, geom.n)
        fs, hist = tangential_force(geom, hist, vtr, fn, m_eff, params, dt, damping)
        f_pair = f_pair + fs
        t = jnp.cross(geom.n, fs)
        zeros = jnp.zeros((n + 1, 3), s.dtype)
        torque = (zeros.at[i].add(-radius[ic, None] * t).at[j].add(-radius[jc, None] * t))[:n]
    zeros = jnp.zeros((n + 1, 3), s.dtype)
    force = (zeros.at[i].add(f_pair).at[j].add(-f_pair))[:n]
    branch = dr if offset is None else dr - (offset[ic] - offset[jc])
    virial = jnp.sum(f_pair * branch, axis=0)
    return force, torque, hist, virial, jnp.sum(geom.touching).astype(jnp.int32)


def pick_kernel(kernel: str) -> tuple[str, Callable]:
    """``(name, function)`` of the pair kernel.

    ``"native"``: the C++ XLA FFI call (CPU only; compiled on first use, an error if it cannot be);
    ``"jax"``: :func:`contact_forces`; ``"auto"``: native on CPU where it builds, otherwise jax with a
    warning that says why; jax on a GPU or TPU backend (XLA fuses the law there).
    """
    if kernel == "jax":
        return "jax", contact_forces
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
    from . import native

    backend = jax.default_backend()
    if backend != "cpu":
        if kernel == "native":
            raise ValueError(
                f"kernel='native' runs on CPU only (the default backend here is {backend!r}); "
                "use kernel='jax' or 'auto'"
            )
        return "jax", contact_forces
    if kernel == "native":
        native.load()  # raises NativeBuildError with the reason and the way out
        return "native", native.contact_forces_native
    ok, why = native.available()
    if ok:
        return "native", native.contact_forces_native
    warnings.warn(
        f"jamjax: the native pair kernel is not available, using the pure-JAX law (same results, slower on CPU): {why}",
        RuntimeWarning,
        stacklevel=3,
    )
    return "jax", contact_forces


def pair_function(kernel_fn: Callable, effects: Effects, displacement: Callable) -> PairFunction:
    """The pair kernel with the static structure bound: ``pair(s, vel, omega, box, idx, hist, radius,
    body_mass, params, dt, active=None, offset=None)``."""

    def pair(s, vel, omega, box, idx, hist, radius, body_mass, params, dt, active=None, offset=None):
        return kernel_fn(
            displacement,
            s,
            vel,
            omega,
            box,
            idx,
            hist,
            radius,
            body_mass,
            params,
            dt,
            effects.friction,
            active=active,
            offset=offset,
            damping=effects.damping,
        )

    return pair
