"""Rigid clumps of subparticles (BPM grains) in the compression engine.

The grains of the paper are effectively rigid at p/E = 1e-5, so each one is a rigid body made of its
subparticles (:class:`jamjax.grains.Grain`, principal body frame). :class:`ClumpModel` is the engine's
body model for them (:class:`jamjax.engine.bodies.BodyModel`), in place of the sphere model:

* **contact spheres** are the *exposed* subparticles only (those an outside subparticle can touch);
  interior ones never take part (``tests/test_clumps.py`` shows that dropping them changes no force).
  Grain ``g`` owns contact-sphere slots ``g*P ... g*P+P-1`` (``P`` = the largest exposed count in the
  library); unused slots are inactive padding at the grain centre. Same-grain pairs are masked out
  of the ``jax_md`` neighbour list by ``custom_mask_function`` (``slot // P`` is the grain), so they
  are never computed.
* **forces and torques** on a grain are the sums over its contact spheres (a reshape, no scatter):
  ``F = sum f_k``, ``T = sum (r_k x f_k + tau_k)`` with ``r_k`` the world-frame offset.
* **integration**: velocity-Verlet for the centre of mass; for rotation the space-frame angular
  momentum ``L`` is kicked by the torque and the orientation quaternion (``[w, x, y, z]``) is advanced
  by the exponential map of the angular velocity ``omega = R I^-1 R^T L`` evaluated at the midpoint
  orientation (second order; an implicit midpoint on ``q``). jax-md's ``rigid_body`` module is not
  used: its ``point_union_shape`` computes wrong inertia for overlapping clumps (see the notes) and
  its integrators take no velocity-dependent forces (damping, tangential history).
* **pressure**: the contact virial with branch vectors between grain centres, plus the kinetic term
  of the centre-of-mass motion, per axis.
* **phi_J** by eqn (9): sum of grain envelope volumes ``n_sub V_sp / phi_G`` over the box volume.

Units are those of the engine with the *subparticle* as the unit: length in subparticle diameters,
mass in subparticle masses.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax.numpy as jnp
import numpy as np

from .._jaxmd import dataclasses as jdc
from .bodies import BodyModel, model_dtype, random_insertion, wrap
from .config import Protocol, System
from .contact import ContactParams

__all__ = ["ClumpModel", "ClumpDof", "quat_rotate", "quat_multiply", "quat_exp", "random_quaternions"]


# ----------------------------------------------------------------------------------------------
# quaternions [w, x, y, z], body -> world
# ----------------------------------------------------------------------------------------------
def quat_multiply(a, b):
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_rotate(q, v):
    """Rotate body-frame vectors ``v`` (..., 3) by unit quaternions ``q`` (..., 4)."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * jnp.cross(u, v)
    return v + w * t + jnp.cross(u, t)


def quat_rotate_inverse(q, v):
    return quat_rotate(q * jnp.array([1.0, -1.0, -1.0, -1.0], q.dtype), v)


def quat_exp(phi):
    """Quaternion of the rotation vector ``phi`` (..., 3); exact, finite at phi = 0."""
    a2 = jnp.sum(phi * phi, axis=-1, keepdims=True)
    a = jnp.sqrt(jnp.where(a2 > 0, a2, 1.0))
    half = 0.5 * a
    s = jnp.where(a2 > 1e-24, jnp.sin(half) / a, 0.5 - a2 / 48.0)
    c = jnp.where(a2 > 1e-24, jnp.cos(half), 1.0 - a2 / 8.0)
    return jnp.concatenate([c, s * phi], axis=-1)


def random_quaternions(n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniformly distributed random rotations (Shoemake), ``[w, x, y, z]``."""
    u1, u2, u3 = rng.random((3, n))
    q = np.stack(
        [
            np.sqrt(u1) * np.cos(2 * np.pi * u3),
            np.sqrt(1 - u1) * np.sin(2 * np.pi * u2),
            np.sqrt(1 - u1) * np.cos(2 * np.pi * u2),
            np.sqrt(u1) * np.sin(2 * np.pi * u3),
        ],
        axis=1,
    )
    return q


# ----------------------------------------------------------------------------------------------
# model
# ----------------------------------------------------------------------------------------------
@jdc.dataclass
class ClumpDof:
    s: jnp.ndarray  #: (G, 3) fractional centre-of-mass positions
    v: jnp.ndarray  #: (G, 3) centre-of-mass velocities
    q: jnp.ndarray  #: (G, 4) orientations, body -> world, [w, x, y, z]
    L: jnp.ndarray  #: (G, 3) space-frame angular momenta
    off: jnp.ndarray  #: (G*P, 3) body-frame contact-sphere offsets (constant)
    active: jnp.ndarray  #: (G*P,) real contact sphere (False = padding) (constant)
    mass: jnp.ndarray  #: (G,) grain masses (constant)
    inertia: jnp.ndarray  #: (G, 3) principal moments (constant)


class ClumpModel(BodyModel):
    """Rigid grains selected from a library, one selection (and orientation set) per realization.

    ``grains_per_realization[r]`` lists the grain objects of realization ``r`` (any objects with
    ``offsets``, ``exposed``, ``mass``, ``inertia``, ``volume``, ``n``, ``n_exposed``, ``phi_G`` and
    ``d_sp``, e.g. :class:`jamjax.grains.Grain`); ``system.n`` must equal the grains per realization.
    """

    def __init__(self, system: System, grains_per_realization: Sequence[Sequence], exposed_only: bool = True):
        sel = [list(gs) for gs in grains_per_realization]
        if not sel or any(len(gs) != len(sel[0]) for gs in sel):
            raise ValueError("every realization needs the same number of grains")
        if len(sel[0]) != system.n:
            raise ValueError(f"the system has n={system.n} bodies but each realization lists {len(sel[0])} grains")
        self.system = system
        self.dtype = model_dtype(system.dtype)
        self.selection = sel
        self.G = len(sel[0])
        self.realizations = len(sel)
        self.exposed_only = exposed_only
        use = (lambda g: np.asarray(g.exposed, bool)) if exposed_only else (lambda g: np.ones(g.n, bool))
        self.P = int(max(np.count_nonzero(use(g)) for gs in sel for g in gs))
        if self.P == 0:
            raise ValueError("the grains have no exposed subparticles")
        G, P, R = self.G, self.P, self.realizations
        off = np.zeros((R, G * P, 3))
        act = np.zeros((R, G * P), bool)
        for b, gs in enumerate(sel):
            for k, g in enumerate(gs):
                o = np.asarray(g.offsets)[use(g)]
                off[b, k * P : k * P + len(o)] = o
                act[b, k * P : k * P + len(o)] = True
        self._off, self._act = off, act
        self._mass = np.array([[g.mass for g in gs] for gs in sel], float)
        self._inertia = np.array([[np.asarray(g.inertia, float) for g in gs] for gs in sel])
        self._volume = np.array([sum(g.volume for g in gs) for gs in sel])
        self._bound = np.array([[np.max(np.linalg.norm(g.offsets, axis=1)) + 0.5 for g in gs] for gs in sel])
        self.n_contact = G * P
        self.n_bodies = G
        self.cutoff = 1.0
        self.radius = jnp.full(G * P, 0.5, self.dtype)
        self.rotation = True  # a non-spherical clump turns under normal forces alone

        def mask(idx):
            body_i = (jnp.arange(idx.shape[0]) // P)[:, None]
            return jnp.where(idx // P == body_i, idx.shape[0], idx)

        self.mask_function = mask

    def result_extra(self) -> dict:
        sel = self.selection
        return dict(
            grains=self.G,
            phi_G=[float(np.mean([g.phi_G for g in gs])) for gs in sel],
            subparticles=[int(sum(g.n for g in gs)) for gs in sel],
            exposed_subparticles=[int(sum(g.n_exposed for g in gs)) for gs in sel],
            contact_slots=self.G * self.P,
            d_sp=float(np.mean([g.d_sp for gs in sel for g in gs])),
            contacts_per_particle_note="subparticle contacts per grain (2 x touching subparticle pairs / grains)",
        )

    # per-realization constants ----------------------------------------------------------------
    def solid_volume(self, realization: int = 0) -> float:
        return float(self._volume[realization])

    def total_mass(self, realization: int = 0) -> float:
        return float(self._mass[realization].sum())

    def _grain_diameter(self) -> float:
        return float(np.mean(self._volume / self.G * 6 / math.pi) ** (1 / 3))

    def contact_time(self, params: ContactParams, protocol: Protocol) -> float:
        """Hertz contact time of two mean grains touching through one subparticle pair.

        Effective mass ``0.2 M`` (rotation makes a surface point lighter than the centre of mass),
        contact force ``p* D^2 / 3`` (a grain contact shares the load among a few subparticles).
        """
        M = float(np.mean(self._mass))
        D = self._grain_diameter()
        kn = float(params.kn)
        f_ref = protocol.p_target * D * D / 3.0
        delta = (f_ref / (kn * math.sqrt(0.25))) ** (2.0 / 3.0)
        k = 1.5 * kn * math.sqrt(0.25 * delta)
        return math.pi * math.sqrt(0.2 * M / k)

    def auto_gain(self, params: ContactParams, protocol: Protocol, dt: float) -> float:
        """The sphere rule of :func:`jamjax.engine.config.sphere_gain` with the grain as the unit of length."""
        D = self._grain_diameter()
        kn = float(params.kn)
        delta = (protocol.p_target * D * D / 3.0 / (kn * 0.5)) ** (2.0 / 3.0)
        stiff = 1.5 * D / delta
        rho = 0.6 * float(np.mean(self._mass)) / (float(np.mean(self._volume)) / self.G)
        c = math.sqrt(protocol.p_target * stiff / rho)
        L = (float(np.mean(self._volume)) / 0.6) ** (1 / 3)
        n_cross = (L / c) / dt
        return 0.3 / (stiff * n_cross)

    # placement ----------------------------------------------------------------------------------
    def insert(self, realization: int, seed: int, phi_init: float):
        b = realization
        rng = np.random.default_rng([seed, b])
        bound_vol = float(np.sum(4 / 3 * np.pi * self._bound[b] ** 3))
        phi_bound = phi_init * bound_vol / self._volume[b]
        if phi_bound > 0.35:
            raise ValueError(
                f"phi_init={phi_init} is too dense to insert these grains at random "
                f"(bounding spheres would fill {phi_bound:.2f}); use phi_init <= "
                f"{0.35 * self._volume[b] / bound_vol:.3f}"
            )
        pos, L = random_insertion(self._bound[b], phi_bound, rng)
        q = random_quaternions(self.G, rng)
        return self.init_dof((pos, q), b), L

    def init_dof(self, p, b: int) -> ClumpDof:
        pos, q = p
        z = jnp.zeros((self.G, 3), self.dtype)
        dt = self.dtype
        return ClumpDof(
            s=jnp.asarray(pos, dt),
            v=z,
            q=jnp.asarray(q, dt),
            L=z,
            off=jnp.asarray(self._off[b], dt),
            active=jnp.asarray(self._act[b]),
            mass=jnp.asarray(self._mass[b], dt),
            inertia=jnp.asarray(self._inertia[b], dt),
        )

    def _world_offsets(self, dof: ClumpDof):
        q = jnp.repeat(dof.q, self.P, axis=0)
        return quat_rotate(q, dof.off)

    def _placed(self, dof: ClumpDof, box):
        """Fractional contact-sphere positions and their world-frame offsets from the grain centres."""
        r = self._world_offsets(dof)
        return wrap(jnp.repeat(dof.s, self.P, axis=0) + r / box), r

    def contact_positions(self, dof: ClumpDof, box):
        return self._placed(dof, box)[0]

    def _omega(self, q, L, inertia):
        return quat_rotate(q, quat_rotate_inverse(q, L) / inertia)

    # dynamics -----------------------------------------------------------------------------------
    def kick(self, dof: ClumpDof, force, h) -> ClumpDof:
        F, T = force
        return dataclasses.replace(dof, v=dof.v + h * F / dof.mass[:, None], L=dof.L + h * T)

    def drift(self, dof: ClumpDof, dt, box) -> ClumpDof:
        w0 = self._omega(dof.q, dof.L, dof.inertia)
        q_half = _normalise(quat_multiply(quat_exp(0.5 * dt * w0), dof.q))
        w_half = self._omega(q_half, dof.L, dof.inertia)
        q = _normalise(quat_multiply(quat_exp(dt * w_half), dof.q))
        return dataclasses.replace(dof, s=wrap(dof.s + dt * dof.v / box), q=q)

    def forces(self, dof: ClumpDof, box, idx, hist, pair, params, dt, tau_drag):
        G, P = self.G, self.P
        s_c, r = self._placed(dof, box)
        omega = self._omega(dof.q, dof.L, dof.inertia)
        om_c = jnp.repeat(omega, P, axis=0)
        v_c = jnp.repeat(dof.v, P, axis=0) + jnp.cross(om_c, r)
        m_c = jnp.repeat(dof.mass, P, axis=0)
        f, tq, hist, virial, contacts = pair(
            s_c, v_c, om_c, box, idx, hist, self.radius, m_c, params, dt, active=dof.active, offset=r
        )
        tau = jnp.cross(r, f)
        if tq is not None:
            tau = tau + tq
        F = jnp.sum(f.reshape(G, P, 3), axis=1) - dof.mass[:, None] * dof.v / tau_drag
        T = jnp.sum(tau.reshape(G, P, 3), axis=1) - dof.L / tau_drag
        return (F, T), hist, virial, contacts

    def kinetic(self, dof: ClumpDof):
        kt = 0.5 * jnp.sum(dof.mass[:, None] * dof.v**2, axis=0)
        omega = self._omega(dof.q, dof.L, dof.inertia)
        return jnp.sum(kt) + 0.5 * jnp.sum(omega * dof.L), 2.0 * kt

    def zero_force(self):
        z = jnp.zeros((self.G, 3), self.dtype)
        return (z, z)


def _normalise(q):
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)
