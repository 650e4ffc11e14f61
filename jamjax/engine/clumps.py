"""Rigid clumps of subparticles (BPM grains) in the compression engine.

The grains of the paper are effectively rigid at p/E = 1e-5, so each one is a rigid body made of its
subparticles (:class:`jamjax.grains.Grain`, principal body frame). :class:`ClumpModel` plugs into
:class:`jamjax.engine.engine.Engine` in place of the sphere model:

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
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from jax_md import dataclasses as jdc

from .config import DEFAULT_GRAIN_PROTOCOL, Effects, Scene
from .engine import Engine, JamResult, _wrap, model_dtype, random_insertion

__all__ = [
    "ClumpModel",
    "ClumpDof",
    "jam_library",
    "library_jam_function",
    "select_grains",
    "quat_rotate",
    "quat_multiply",
    "random_quaternions",
]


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


class ClumpModel:
    """Rigid grains selected from a library, one selection (and orientation set) per realization."""

    def __init__(self, scene: Scene, dtype, grains_per_realization: Sequence[Sequence], exposed_only: bool = True):
        sel = [list(gs) for gs in grains_per_realization]
        if not sel or any(len(gs) != len(sel[0]) for gs in sel):
            raise ValueError("every realization needs the same number of grains")
        self.scene = scene
        self.dtype = model_dtype(dtype)
        self.selection = sel
        self.G = len(sel[0])
        self.B = len(sel)
        self.exposed_only = exposed_only
        use = (lambda g: np.asarray(g.exposed, bool)) if exposed_only else (lambda g: np.ones(g.n, bool))
        self.P = int(max(np.count_nonzero(use(g)) for gs in sel for g in gs))
        if self.P == 0:
            raise ValueError("the grains have no exposed subparticles")
        G, P = self.G, self.P
        off = np.zeros((self.B, G * P, 3))
        act = np.zeros((self.B, G * P), bool)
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
        self.total_mass = self._mass.sum(axis=1)  # (B,)
        self.cutoff = 1.0
        self.radius = jnp.full(G * P, 0.5, dtype)
        self.rotation = True
        n_sub = [int(sum(g.n for g in gs)) for gs in sel]
        n_exp = [int(sum(g.n_exposed for g in gs)) for gs in sel]
        self.result_extra = dict(
            grains=G,
            phi_G=[float(np.mean([g.phi_G for g in gs])) for gs in sel],
            subparticles=n_sub,
            exposed_subparticles=n_exp,
            contact_slots=G * P,
            d_sp=float(np.mean([g.d_sp for gs in sel for g in gs])),
            contacts_per_particle_note="subparticle contacts per grain (2 x touching subparticle pairs / grains)",
        )

        def mask(idx):
            body_i = (jnp.arange(idx.shape[0]) // P)[:, None]
            return jnp.where(idx // P == body_i, idx.shape[0], idx)

        self.mask_function = mask

    # engine hooks ---------------------------------------------------------------------------
    def solid_volume(self) -> np.ndarray:
        return self._volume

    def contact_time(self) -> float:
        """Hertz contact time of two mean grains touching through one subparticle pair.

        Effective mass ``0.2 M`` (rotation makes a surface point lighter than the centre of mass),
        contact force ``p* D^2 / 3`` (a grain contact shares the load among a few subparticles).
        """
        M = float(np.mean(self._mass))
        D = float(np.mean(self._volume / self.G * 6 / math.pi) ** (1 / 3))
        law = self.scene.law
        f_ref = self.scene.p_target * D * D / 3.0
        delta = (f_ref / (law.kn * math.sqrt(0.25))) ** (2.0 / 3.0)
        k = 1.5 * law.kn * math.sqrt(0.25 * delta)
        return math.pi * math.sqrt(0.2 * M / k)

    def auto_gain(self) -> float:
        """The sphere rule of :meth:`Scene.auto_gain` with the grain as the unit of length."""
        D = float(np.mean(self._volume / self.G * 6 / math.pi) ** (1 / 3))
        sc = self.scene
        law = sc.law
        delta = (sc.p_target * D * D / 3.0 / (law.kn * 0.5)) ** (2.0 / 3.0)
        stiff = 1.5 * D / delta
        rho = 0.6 * float(np.mean(self._mass)) / (float(np.mean(self._volume)) / self.G)
        c = math.sqrt(sc.p_target * stiff / rho)
        L = (float(np.mean(self._volume)) / 0.6) ** (1 / 3)
        n_cross = (L / c) / (sc.dt_frac * self.contact_time())
        return 0.3 / (stiff * n_cross)

    def insertion(self, b: int):
        sc = self.scene
        rng = np.random.default_rng([sc.seed, b])
        bound_vol = float(np.sum(4 / 3 * np.pi * self._bound[b] ** 3))
        phi_bound = sc.phi_init * bound_vol / self._volume[b]
        if phi_bound > 0.35:
            raise ValueError(
                f"phi_init={sc.phi_init} is too dense to insert these grains at random "
                f"(bounding spheres would fill {phi_bound:.2f}); use phi_init <= "
                f"{0.35 * self._volume[b] / bound_vol:.3f}"
            )
        pos, L = random_insertion(self._bound[b], phi_bound, rng)
        q = random_quaternions(self.G, rng)
        return (pos, q), L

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
        return _wrap(jnp.repeat(dof.s, self.P, axis=0) + r / box), r

    def contact_positions(self, dof: ClumpDof, box):
        return self._placed(dof, box)[0]

    def _omega(self, q, L, inertia):
        return quat_rotate(q, quat_rotate_inverse(q, L) / inertia)

    def kick(self, dof: ClumpDof, force, h: float) -> ClumpDof:
        F, T = force
        return dataclasses.replace(dof, v=dof.v + h * F / dof.mass[:, None], L=dof.L + h * T)

    def drift(self, dof: ClumpDof, dt: float, box) -> ClumpDof:
        w0 = self._omega(dof.q, dof.L, dof.inertia)
        q_half = _normalise(quat_multiply(quat_exp(0.5 * dt * w0), dof.q))
        w_half = self._omega(q_half, dof.L, dof.inertia)
        q = _normalise(quat_multiply(quat_exp(dt * w_half), dof.q))
        return dataclasses.replace(dof, s=_wrap(dof.s + dt * dof.v / box), q=q)

    def forces(self, engine: Engine, dof: ClumpDof, box, idx, hist, tau_drag: float):
        G, P = self.G, self.P
        s_c, r = self._placed(dof, box)
        omega = self._omega(dof.q, dof.L, dof.inertia)
        om_c = jnp.repeat(omega, P, axis=0)
        v_c = jnp.repeat(dof.v, P, axis=0) + jnp.cross(om_c, r)
        m_c = jnp.repeat(dof.mass, P, axis=0)
        f, tq, hist, virial, contacts = engine.pair_forces(
            engine.displacement,
            s_c,
            v_c,
            om_c,
            box,
            idx,
            hist,
            self.radius,
            m_c,
            engine.law,
            engine.dt,
            engine.friction,
            active=dof.active,
            offset=r,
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


# ----------------------------------------------------------------------------------------------
# driver
# ----------------------------------------------------------------------------------------------
def select_grains(library, n_grains: int, realizations: int, seed: int = 0) -> list[list]:
    """Grains for each realization: a single-grain library repeats its grain (orientations differ);
    a many-grain library gives each realization its own random selection (without replacement when
    the library is large enough)."""
    if n_grains < 2:
        raise ValueError(f"n_grains must be >= 2, got {n_grains}")
    if realizations < 1:
        raise ValueError(f"realizations must be >= 1, got {realizations}")
    grains = list(library)
    if len(grains) == 1:
        return [[grains[0]] * n_grains for _ in range(realizations)]
    rng = np.random.default_rng([seed, 7919])
    return [
        [grains[k] for k in rng.choice(len(grains), n_grains, replace=len(grains) < n_grains)]
        for _ in range(realizations)
    ]


def jam_library(
    library,
    n_grains: int = 50,
    mu: float = 0.2,
    realizations: int = 5,
    seed: int = 0,
    rate: float = DEFAULT_GRAIN_PROTOCOL["rate"],
    phi_init: float = DEFAULT_GRAIN_PROTOCOL["phi_init"],
    p_target: float = 1e-5,
    ke_per_mass: float = DEFAULT_GRAIN_PROTOCOL["ke_per_mass"],
    dtype: str = "float64",
    max_steps: int = 2_000_000,
    progress: bool = False,
    exposed_only: bool = True,
    return_state: bool = False,
    kernel: str = "auto",
    **scene_kw,
) -> JamResult:
    """Jam ``realizations`` packings of ``n_grains`` rigid grains from a library (file or object).

    Defaults: :data:`jamjax.engine.config.DEFAULT_GRAIN_PROTOCOL` (what ``jamjax jam --library`` runs).
    ``kernel``: the pair kernel (:class:`jamjax.engine.engine.Engine`).

    Returns the engine's :class:`JamResult`; ``to_dict()`` adds ``phi_G``, ``subparticles``,
    ``exposed_subparticles`` and ``grains``.
    """
    kw = dict(
        n=n_grains,
        mu=mu,
        rate=rate,
        phi_init=phi_init,
        p_target=p_target,
        dtype=dtype,
        max_steps=max_steps,
        seed=seed,
        ke_per_mass=ke_per_mass,
    )
    kw.update(scene_kw)
    _, eng = library_engine(library, Scene(**kw), realizations, exposed_only=exposed_only, kernel=kernel)
    res, st = eng.run(realizations, progress=progress)
    return (res, st, eng) if return_state else res


def library_engine(library, scene: Scene, realizations: int, exposed_only: bool = True, **engine_kw):
    """The :class:`ClumpModel` and :class:`Engine` jamming ``realizations`` selections of ``scene.n``
    grains from ``library`` (a GrainLibrary or its file); grains always rotate. ``engine_kw`` go to
    :class:`Engine` (e.g. ``kernel``)."""
    if isinstance(library, (str, Path)):
        from ..grains import GrainLibrary

        library = GrainLibrary.load(library)
    sel = select_grains(library, scene.n, realizations, scene.seed)
    model = ClumpModel(scene, scene.dtype, sel, exposed_only=exposed_only)
    effects = Effects(friction=scene.mu > 0, rotation=True, damping=scene.gamma_n > 0)
    return model, Engine(scene, model=model, effects=effects, **engine_kw)


def library_jam_function(library, n_grains: int = 50, realizations: int = 5, seed: int = 0, **kw):
    """``f(mu) -> JamResult`` jamming ``library`` at friction mu (the calibration closed loop's hook)."""
    if isinstance(library, (str, Path)):
        from ..grains import GrainLibrary

        library = GrainLibrary.load(library)

    def f(mu: float) -> JamResult:
        return jam_library(library, n_grains=n_grains, mu=float(mu), realizations=realizations, seed=seed, **kw)

    f.description = f"{n_grains} grains from a {len(library)}-grain library, {realizations} realizations"
    return f
