"""Body models: what the engine integrates (Sections 3.2-3.5).

A body model owns the degrees of freedom of one realization and everything that depends on the shape
of its bodies: where the contact spheres are, how forces on them become generalised forces, how the
bodies move and what their kinetic energy is. The engine owns everything else (neighbour lists, the
pair kernel, the protocol, batching). :class:`BodyModel` is the contract, with two implementations:
:class:`SphereModel` here and :class:`jamjax.engine.clumps.ClumpModel` for rigid grains.

The engine calls the model's methods inside ``vmap`` over realizations (one realization's arrays at a
time) and passes it a *pair function* (:data:`jamjax.engine.pairs.PairFunction`) with the static
structure bound: the model never calls back into the engine.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable
from typing import Any

import jax.numpy as jnp
import numpy as np

from .._jaxmd import dataclasses as jdc
from .._x64 import require_x64
from .config import Protocol, System, contact_time, sphere_gain
from .contact import ContactParams
from .pairs import PairFunction

__all__ = ["BodyModel", "SphereModel", "SphereDof", "model_dtype", "wrap", "random_insertion"]


def model_dtype(dtype):
    """The JAX dtype of a system's arrays (``"float64"``/``"float32"`` or a dtype); float64 turns on x64."""
    dt = np.dtype(dtype)
    if dt == np.float64:
        require_x64()
        return jnp.float64
    if dt == np.float32:
        return jnp.float32
    raise ValueError(f"dtype must be float64 or float32, got {dtype!r}")


def wrap(s):
    """Fractional coordinates wrapped into [0, 1) (exactly: 1.0 itself maps to 0)."""
    s = s - jnp.floor(s)
    return jnp.where(s >= 1.0, 0.0, s)


class BodyModel(abc.ABC):
    """The contract between the engine and what it integrates (one realization per call).

    Attributes every model sets: ``system`` (:class:`~jamjax.engine.config.System`), ``dtype``,
    ``n_bodies``, ``n_contact`` (contact spheres per realization), ``cutoff`` (largest contact-sphere
    diameter), ``rotation`` (whether angular degrees of freedom exist) and ``realizations`` (how many
    distinct realizations the model can place, ``None`` = any number).
    """

    system: System
    dtype: Any
    n_bodies: int
    n_contact: int
    cutoff: float
    rotation: bool
    realizations: int | None = None

    #: neighbour-list mask (``jax_md`` ``custom_mask_function``) or None: e.g. same-body pairs of a clump
    mask_function: Callable | None = None

    # --- placement -----------------------------------------------------------------------------
    @abc.abstractmethod
    def insert(self, realization: int, seed: int, phi_init: float) -> tuple[Any, np.ndarray]:
        """A random dilute start of one realization: ``(dof, box (3,))``, positions fractional."""

    @abc.abstractmethod
    def contact_positions(self, dof, box) -> jnp.ndarray:
        """Fractional positions ``(n_contact, 3)`` of the contact spheres."""

    # --- dynamics ------------------------------------------------------------------------------
    @abc.abstractmethod
    def forces(self, dof, box, idx, hist, pair: PairFunction, params: ContactParams, dt, tau_drag):
        """``(generalised force, hist, virial (3,), contacts)``: contact forces through ``pair`` plus the
        background drag ``-m v / tau_drag`` (and ``-I w / tau_drag``)."""

    @abc.abstractmethod
    def kick(self, dof, force, h):
        """Velocities (momenta) advanced by ``h`` under ``force``."""

    @abc.abstractmethod
    def drift(self, dof, dt, box):
        """Positions (orientations) advanced by ``dt`` at the current velocities."""

    @abc.abstractmethod
    def kinetic(self, dof) -> tuple[jnp.ndarray, jnp.ndarray]:
        """``(kinetic energy, per-axis 2 x translational KE (3,))``: the latter is the kinetic pressure term."""

    @abc.abstractmethod
    def zero_force(self):
        """A generalised force of zeros (the pytree :meth:`forces` returns)."""

    # --- per-realization constants (numpy) -----------------------------------------------------
    @abc.abstractmethod
    def solid_volume(self, realization: int = 0) -> float:
        """Sum of body volumes (eqn 9's numerator)."""

    @abc.abstractmethod
    def total_mass(self, realization: int = 0) -> float:
        """Sum of body masses (the KE stop is per unit mass)."""

    # --- time scales and the controller gain ---------------------------------------------------
    @abc.abstractmethod
    def contact_time(self, params: ContactParams, protocol: Protocol) -> float:
        """Hertz contact duration of two typical bodies at the target pressure (sets dt and the drag)."""

    @abc.abstractmethod
    def auto_gain(self, params: ContactParams, protocol: Protocol, dt: float) -> float:
        """Controller gain near the target (strain per increment per unit relative pressure error)."""

    def body_diameter(self) -> float:
        """Volume-equivalent body diameter (for the inertial number of the adaptive cap)."""
        return float((6.0 * self.solid_volume(0) / self.n_bodies / np.pi) ** (1.0 / 3.0))

    def result_extra(self) -> dict:
        """Model-specific keys merged into a result's ``to_dict()``."""
        return {}


@jdc.dataclass
class SphereDof:
    s: jnp.ndarray  #: (N, 3) fractional
    v: jnp.ndarray  #: (N, 3)
    w: jnp.ndarray | None  #: (N, 3) angular velocity; None without rotation


class SphereModel(BodyModel):
    """Frictional spheres: translation always, rotation only when the effects call for it."""

    def __init__(self, system: System, rotation: bool | None = None):
        self.system = system
        self.dtype = model_dtype(system.dtype)
        radii = system.radius_array()
        self.radius = jnp.asarray(radii, self.dtype)
        self.mass = jnp.asarray(system.mass_array(), self.dtype)
        self.inertia = 0.4 * self.mass * self.radius**2
        self.rotation = system.effects.rotation if rotation is None else bool(rotation)
        self.n_contact = self.n_bodies = system.n
        self.cutoff = 2.0 * float(np.max(radii))
        self._radii = radii

    def insert(self, realization, seed, phi_init):
        s, box = random_insertion(self._radii, phi_init, np.random.default_rng([seed, realization]))
        return self.init_dof(s), box

    def init_dof(self, s) -> SphereDof:
        z = jnp.zeros((self.n_bodies, 3), self.dtype)
        return SphereDof(jnp.asarray(s, self.dtype), z, z if self.rotation else None)

    def contact_positions(self, dof, box=None):
        return dof.s

    def forces(self, dof, box, idx, hist, pair, params, dt, tau_drag):
        f, tq, hist, virial, contacts = pair(dof.s, dof.v, dof.w, box, idx, hist, self.radius, self.mass, params, dt)
        f = f - self.mass[:, None] * dof.v / tau_drag
        if self.rotation:
            tq = tq - self.inertia[:, None] * dof.w / tau_drag
        return (f, tq), hist, virial, contacts

    def kick(self, dof, force, h):
        v = dof.v + h * force[0] / self.mass[:, None]
        w = dof.w + h * force[1] / self.inertia[:, None] if self.rotation else None
        return dataclasses.replace(dof, v=v, w=w)

    def drift(self, dof, dt, box):
        return dataclasses.replace(dof, s=wrap(dof.s + dt * dof.v / box))

    def kinetic(self, dof):
        kt = 0.5 * jnp.sum(self.mass[:, None] * dof.v**2, axis=0)  # (3,) per axis
        ke = jnp.sum(kt)
        if self.rotation:
            ke = ke + 0.5 * jnp.sum(self.inertia[:, None] * dof.w**2)
        return ke, 2.0 * kt

    def zero_force(self):
        z = jnp.zeros((self.n_bodies, 3), self.dtype)
        return (z, z if self.rotation else None)

    def solid_volume(self, realization=0):
        return self.system.solid_volume

    def total_mass(self, realization=0):
        return float(np.sum(self.system.mass_array()))

    def contact_time(self, params, protocol):
        return contact_time(float(params.kn), protocol.p_target, float(np.mean(self._radii)))

    def auto_gain(self, params, protocol, dt):
        return sphere_gain(
            float(params.kn), protocol.p_target, 2.0 * float(np.mean(self._radii)), self.solid_volume(), dt
        )


def random_insertion(radii: np.ndarray, phi: float, rng: np.random.Generator, max_tries: int = 2000):
    """Random sequential insertion of non-overlapping spheres in a cubic periodic box at packing fraction phi.

    Returns fractional positions (N, 3) and the box (3,). Raises ``ValueError`` when ``phi`` is too
    dense to insert (random sequential addition saturates near 0.38).
    """
    radii = np.asarray(radii, float)
    if not 0 < phi <= 0.35:
        raise ValueError(f"random insertion needs 0 < phi_init <= 0.35, got {phi}")
    L = (np.sum(4 / 3 * np.pi * radii**3) / phi) ** (1 / 3)
    order = np.argsort(-radii)
    pos = np.zeros((len(radii), 3))
    placed = []
    for i in order:
        for _ in range(max_tries):
            x = rng.random(3)
            if placed:
                d = pos[placed] - x
                d -= np.round(d)
                if np.any(np.sum((d * L) ** 2, axis=1) < (radii[placed] + radii[i]) ** 2):
                    continue
            pos[i] = x
            placed.append(i)
            break
        else:
            # the last spheres of a dense insertion can need far more tries: go on in vectorised batches
            # (after the scalar tries, so every insertion that succeeded with those is unchanged)
            x = _insert_batched(pos[placed], radii[placed], radii[i], L, rng)
            if x is None:
                raise ValueError(f"could not insert sphere {len(placed) + 1} of {len(radii)} at phi={phi}")
            pos[i] = x
            placed.append(i)
    return pos, np.full(3, L)


def _insert_batched(placed: np.ndarray, r_placed: np.ndarray, r: float, L: float, rng: np.random.Generator,
                    batch: int = 1024, batches: int = 256):  # fmt: skip
    """A random fractional position that overlaps none of ``placed``, or None after ``batch * batches`` tries."""
    for _ in range(batches):
        x = rng.random((batch, 3))
        d = placed[None, :, :] - x[:, None, :]
        d -= np.round(d)
        free = ~np.any(np.sum((d * L) ** 2, axis=2) < (r_placed[None, :] + r) ** 2, axis=1)
        if free.any():
            return x[int(np.argmax(free))]
    return None
