"""Isostatic compression to jamming: random dilute insertion, pressure-guided box compression,
kinetic-energy stop, many realizations batched with ``jax.vmap``.

Structure (each piece a pure function chosen when the step is built, before ``jit``):

* a **body model** (:class:`SphereModel` here, :class:`jamjax.engine.clumps.ClumpModel` for rigid grains)
  knows the degrees of freedom, how to place contact spheres, integrate and measure kinetic energy;
* :func:`contact_forces` evaluates eqns (1)-(2) over a ``jax_md.partition`` OrderedSparse neighbour
  list; the friction term and the history array exist only when ``mu > 0``. It is the pure-JAX
  reference; the engine runs :func:`jamjax.engine.native.contact_forces_native` (the same law in one C++ XLA
  FFI call, ``Engine(kernel=...)``) where it builds;
* the **protocol** (this module) is shared: velocity-Verlet with half-step velocities in the
  velocity-dependent forces (as LAMMPS), a weak background drag so that rattlers come to rest, per-axis
  strain increments from the per-axis contact-virial pressures read every ``read_every`` increments,
  a batch-wide neighbour-list rebuild decision (one ``lax.cond`` outside the ``vmap``), and overflow
  recovery in Python (reallocate at the batch maximum, replay the chunk).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax_md import dataclasses as jdc
from jax_md import partition, space

from .._x64 import require_x64
from .config import Effects, Scene
from .contact import ContactLaw, normal_force, pair_geometry, remap_history, tangential_force

__all__ = ["JamState", "JamResult", "SphereModel", "Engine", "jam", "random_insertion", "contact_forces"]

# jax-md 0.2.29's sparse pruning scatters int64 indices into an int32 array under x64 (a FutureWarning
# from jax 0.10.1 on every allocation, harmless with the pinned versions; pyproject pins both).
warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)

_OVERFLOW_BITS = int(
    partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW
    | partition.PartitionErrorCode.CELL_LIST_OVERFLOW
    | partition.PartitionErrorCode.CELL_SIZE_TOO_SMALL
)


# ----------------------------------------------------------------------------------------------
# contact forces over a neighbour list (one realization)
# ----------------------------------------------------------------------------------------------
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
    law: ContactLaw,
    dt: float,
    friction: bool,
    active: jnp.ndarray | None = None,
    offset: jnp.ndarray | None = None,
):
    """Eqns (1)-(2) summed per contact sphere: the pure ``jax.numpy`` reference of the pair kernel.

    :func:`jamjax.engine.native.contact_forces_native` computes the same in one C++ call (the default on
    CPU, ``Engine(kernel=...)``); ``tests/test_native.py`` holds the two to rounding.

    Parameters
    ----------
    s: (N, 3) fractional positions of the contact spheres; ``vel``/``omega`` their velocities.
    idx: (2, M) OrderedSparse pairs, padding = N.  hist: (M, 3) spring per slot (``friction`` only).
    radius: (N,) radii; body_mass: (N,) mass of the body each sphere belongs to (sets m_eff).
    active: optional (N,) bool; pairs with an inactive sphere (clump padding) exert nothing.
    offset: optional (N, 3) position of each sphere relative to its body's centre (rigid clumps): the
        virial's branch vector is body centre to body centre, ``dr - (offset_i - offset_j)``.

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
    fn = normal_force(geom, vn, m_eff, law)
    f_pair = fn[:, None] * geom.n
    torque = None
    if friction:
        wsum = radius[ic, None] * omega[ic] + radius[jc, None] * omega[jc]
        vtr = vr - vn[:, None] * geom.n - jnp.cross(wsum, geom.n)
        fs, hist = tangential_force(geom, hist, vtr, fn, m_eff, law, dt)
        f_pair = f_pair + fs
        t = jnp.cross(geom.n, fs)
        zeros = jnp.zeros((n + 1, 3), s.dtype)
        torque = (zeros.at[i].add(-radius[ic, None] * t).at[j].add(-radius[jc, None] * t))[:n]
    zeros = jnp.zeros((n + 1, 3), s.dtype)
    force = (zeros.at[i].add(f_pair).at[j].add(-f_pair))[:n]
    branch = dr if offset is None else dr - (offset[ic] - offset[jc])
    virial = jnp.sum(f_pair * branch, axis=0)
    return force, torque, hist, virial, jnp.sum(geom.touching).astype(jnp.int32)


def _pick_kernel(kernel: str):
    """``(name, function)`` of the pair kernel; see :class:`Engine`."""
    if kernel == "jax":
        return "jax", contact_forces
    if kernel not in ("native", "auto"):
        raise ValueError(f"kernel must be 'auto', 'native' or 'jax', got {kernel!r}")
    from . import native

    backend = jax.default_backend()
    if backend != "cpu":  # the native kernel is a CPU custom call; XLA's fused law suits accelerators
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
        f"jamjax: the native pair kernel is not available, using the pure-JAX law "
        f"(same results, 2.5-11x slower per step on CPU): {why}",
        RuntimeWarning,
        stacklevel=3,
    )
    return "jax", contact_forces


# ----------------------------------------------------------------------------------------------
# state
# ----------------------------------------------------------------------------------------------
@jdc.dataclass
class JamState:
    """Batched state of B realizations (leading axis B on every array)."""

    dof: Any  #: model degrees of freedom (pytree)
    force: Any  #: generalised forces at the current positions (pytree like the model's momenta)
    hist: jnp.ndarray | None  #: (B, M, 3) tangential springs; None without friction
    nbrs: partition.NeighborList  #: batched neighbour lists of the contact spheres
    box: jnp.ndarray  #: (B, 3) box side lengths
    s_ref: jnp.ndarray  #: (B, Nc, 3) contact-sphere positions at the last rebuild
    box_ref: jnp.ndarray  #: (B, 3) box at the last rebuild
    strain: jnp.ndarray  #: (B, 3) strain per increment set by the controller (>0 compresses)
    pressure: jnp.ndarray  #: (B, 3) per-axis pressure / E (contact virial + kinetic)
    ke: jnp.ndarray  #: (B,) kinetic energy
    contacts: jnp.ndarray  #: (B,) number of touching pairs
    steps: jnp.ndarray  #: (B,) increments taken until jammed
    done: jnp.ndarray  #: (B,) jammed (pressure in band and KE below threshold)
    hold: jnp.ndarray  #: (B,) box held fixed: all axes reached the inner band, none has left the band
    overflow: jnp.ndarray  #: () a rebuild overflowed: the chunk must be replayed
    rebuilds: jnp.ndarray  #: () batch-wide rebuild count


def model_dtype(dtype):
    """The JAX dtype of a system's arrays (``"float64"``/``"float32"`` or a dtype); float64 turns on x64."""
    dt = np.dtype(dtype)
    if dt == np.float64:
        require_x64()
        return jnp.float64
    if dt == np.float32:
        return jnp.float32
    raise ValueError(f"dtype must be float64 or float32, got {dtype!r}")


def _wrap(s):
    s = s - jnp.floor(s)
    return jnp.where(s >= 1.0, 0.0, s)


# ----------------------------------------------------------------------------------------------
# sphere model
# ----------------------------------------------------------------------------------------------
@jdc.dataclass
class SphereDof:
    s: jnp.ndarray  #: (N, 3) fractional
    v: jnp.ndarray  #: (N, 3)
    w: jnp.ndarray | None  #: (N, 3) angular velocity; None without rotation


class SphereModel:
    """Frictional spheres: translation always, rotation only when the scene has friction."""

    def __init__(self, scene: Scene, dtype, rotation: bool | None = None):
        self.scene = scene
        self.dtype = model_dtype(dtype)
        self.radius = jnp.asarray(scene.radius_array(), dtype)
        self.mass = jnp.asarray(scene.mass_array(), dtype)
        self.inertia = 0.4 * self.mass * self.radius**2
        self.rotation = scene.effects.rotation if rotation is None else rotation
        self.n_contact = scene.n
        self.total_mass = float(np.sum(scene.mass_array()))
        self.cutoff = 2.0 * float(np.max(scene.radius_array()))
        self.body_mass = self.mass

    def init_dof(self, s: np.ndarray) -> SphereDof:
        z = jnp.zeros((self.scene.n, 3), self.dtype)
        return SphereDof(jnp.asarray(s, self.dtype), z, z if self.rotation else None)

    def contact_positions(self, dof: SphereDof, box=None):
        return dof.s

    def kick(self, dof: SphereDof, force, h: float) -> SphereDof:
        v = dof.v + h * force[0] / self.mass[:, None]
        w = dof.w + h * force[1] / self.inertia[:, None] if self.rotation else None
        return dataclasses.replace(dof, v=v, w=w)

    def drift(self, dof: SphereDof, dt: float, box) -> SphereDof:
        return dataclasses.replace(dof, s=_wrap(dof.s + dt * dof.v / box))

    def forces(self, engine: Engine, dof: SphereDof, box, idx, hist, tau_drag: float):
        f, tq, hist, virial, contacts = engine.pair_forces(
            engine.displacement,
            dof.s,
            dof.v,
            dof.w,
            box,
            idx,
            hist,
            self.radius,
            self.body_mass,
            engine.law,
            engine.dt,
            engine.friction,
        )
        f = f - self.mass[:, None] * dof.v / tau_drag
        if self.rotation:
            tq = tq - self.inertia[:, None] * dof.w / tau_drag
        return (f, tq), hist, virial, contacts

    def kinetic(self, dof: SphereDof):
        kt = 0.5 * jnp.sum(self.mass[:, None] * dof.v**2, axis=0)  # (3,) per axis
        ke = jnp.sum(kt)
        if self.rotation:
            ke = ke + 0.5 * jnp.sum(self.inertia[:, None] * dof.w**2)
        return ke, 2.0 * kt

    def zero_force(self):
        z = jnp.zeros((self.scene.n, 3), self.dtype)
        return (z, z if self.rotation else None)

    def solid_volume(self) -> float:
        return self.scene.solid_volume


# ----------------------------------------------------------------------------------------------
# results
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass
class JamResult:
    """Outcome of :func:`jam` (one entry per realization where a list)."""

    phi_J: list  #: packing fraction at the stop (eqn 9; spheres: solid volume / box volume)
    pressure_over_E: list  #: per-axis p/E at the stop
    ke_per_mass: list  #: kinetic energy / total mass at the stop
    steps: list  #: increments taken
    contacts_per_particle: list  #: mean contact number z (2 contacts / bodies)
    converged: list  #: jammed before the step budget ran out
    reason: list  #: "jammed" or why not
    wall_s: float
    rebuilds: int
    reallocations: int
    scene: dict
    extra: dict = dataclasses.field(default_factory=dict)  #: model-specific keys merged into to_dict()

    @property
    def phi_J_mean(self) -> float:
        return float(np.mean(self.phi_J))

    @property
    def phi_J_std(self) -> float:
        return float(np.std(self.phi_J, ddof=1)) if len(self.phi_J) > 1 else 0.0

    def summary(self) -> str:
        """Human-readable lines: phi_J mean +- std, per-realization outcome, cost."""
        sc = self.scene
        about = (
            f"({len(self.phi_J)} realizations, n={sc.get('n')}, mu={sc.get('mu')}, p/E target {sc.get('p_target'):.1e})"
        )
        if all(self.converged):
            lines = [f"phi_J = {self.phi_J_mean:.4f} +- {self.phi_J_std:.4f}  {about}"]
        else:  # never a phi_J headline for a packing that did not jam
            lines = [
                f"NOT JAMMED: {sum(self.converged)} of {len(self.converged)} realizations jammed {about}; "
                f"phi below is where each one stopped"
            ]
        for b, (phi, st, z, why) in enumerate(zip(self.phi_J, self.steps, self.contacts_per_particle, self.reason)):
            lines.append(
                f"  realization {b}: {'phi_J' if why == 'jammed' else 'phi'} {phi:.4f}  steps {st:,}  z {z:.2f}  {why}"
            )
        d = self.to_dict()
        lines.append(
            f"wall {self.wall_s:.1f} s (incl. compile), {d['us_per_particle_step']:.3f} us/particle-step, "
            f"{self.rebuilds} rebuilds, {self.reallocations} reallocations"
        )
        return "\n".join(lines)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.update(d.pop("extra"))
        d["phi_J_mean"] = self.phi_J_mean
        d["phi_J_std"] = self.phi_J_std
        d["realizations"] = len(self.phi_J)
        total_steps = int(np.max(self.steps)) * len(self.steps)
        d["steps_per_s"] = float(np.max(self.steps)) / self.wall_s if self.wall_s > 0 else None
        d["us_per_particle_step"] = (
            1e6 * self.wall_s / (total_steps * self.scene.get("n_contact", 1)) if total_steps else None
        )
        return d


# ----------------------------------------------------------------------------------------------
# engine
# ----------------------------------------------------------------------------------------------
class Engine:
    """Compiled compression of one scene for a batch of realizations.

    Built once per (scene, model, batch size); :meth:`run` drives it in chunks from Python.
    """

    def __init__(
        self,
        scene: Scene,
        model=None,
        chunk: int = 2000,
        capacity_multiplier: float = 1.3,
        phi_alloc: float = 0.72,
        effects: Effects | None = None,
        devices=None,
        kernel: str = "auto",
    ):
        """``effects`` overrides ``scene.effects`` (e.g. the general frictional path at mu = 0, for tests).

        ``kernel`` picks the pair-force implementation (the same law, :mod:`jamjax.engine.native`): ``"native"``
        (one C++ XLA FFI call, 2.5-11x faster per step on CPU; compiled on first use), ``"jax"`` (pure
        ``jax.numpy``, :func:`contact_forces`; differentiable) or ``"auto"``: native on CPU where it
        builds (otherwise jax with a warning saying why), jax on a GPU/TPU backend.
        ``Engine.kernel`` and every result (``scene["kernel"]``) record which one ran.

        ``devices`` spreads the realizations over devices (:mod:`jamjax.engine.devices`): ``None`` (auto) uses
        the largest number of local devices that divides the batch (one device: nothing changes), an
        ``int`` or a list of devices is used as given and refuses a batch it does not divide.
        """
        from .devices import BatchPlacement

        self.placement = BatchPlacement(devices)
        self.scene = scene
        self.kernel, self.pair_forces = _pick_kernel(kernel)
        self.effects = scene.effects if effects is None else effects
        self.dtype = model_dtype(scene.dtype)
        self.model = model if model is not None else SphereModel(scene, self.dtype, rotation=self.effects.rotation)
        self.law = scene.law
        self.friction = self.effects.friction
        self.dt = float(self.model_dt())
        self.tau_drag = scene.damping_time * self.contact_time()
        if scene.gain is not None:
            self.gain = scene.gain
        elif hasattr(self.model, "auto_gain"):
            self.gain = self.model.auto_gain()
        else:
            self.gain = scene.auto_gain(float(np.mean(self.model.solid_volume())), self.contact_time())
        self.rate_q = self.quasistatic_rate()
        self.chunk = int(chunk)
        self.capacity_multiplier = capacity_multiplier
        self.phi_alloc = phi_alloc
        self.r_cut = self.model.cutoff + scene.skin
        self.displacement, _ = space.periodic_general(jnp.ones(3), fractional_coordinates=True)
        self.neighbor_fn = self._neighbor_fn(capacity_multiplier)
        self._chunk_fn = jax.jit(self._run_chunk)

    # time scales ---------------------------------------------------------------------------
    def contact_time(self) -> float:
        fn = getattr(self.model, "contact_time", None)
        return fn() if fn is not None else self.scene.contact_time

    def model_dt(self) -> float:
        return self.scene.dt_frac * self.contact_time()

    def quasistatic_rate(self) -> float:
        """Strain per increment at which the inertial number at p* equals ``scene.inertial``.

        ``I = (strain rate) D sqrt(rho / p)`` with ``D`` the body diameter (volume-equivalent) and
        ``rho`` the solid density; per increment the strain is ``I dt sqrt(p*/rho) / D``.
        """
        vol = float(np.mean(self.model.solid_volume()))
        n_bodies = getattr(self.model, "n_bodies", self.scene.n)
        D = (6.0 * vol / n_bodies / math.pi) ** (1.0 / 3.0)
        rho = float(np.mean(self.model.total_mass)) / vol
        return self.scene.inertial * self.dt * math.sqrt(self.scene.p_target / rho) / D

    # neighbour lists -----------------------------------------------------------------------
    def _neighbor_fn(self, capacity_multiplier: float):
        """jax-md OrderedSparse list on fractional coordinates; the model's mask drops same-body pairs."""
        return partition.neighbor_list(
            self.displacement,
            jnp.ones(3),
            self.r_cut,
            dr_threshold=0.0,
            capacity_multiplier=capacity_multiplier,
            fractional_coordinates=True,
            format=partition.NeighborListFormat.OrderedSparse,
            custom_mask_function=getattr(self.model, "mask_function", None),
        )

    def allocate(self, s_batch, box_batch, hist=None, old_idx=None, capacity_multiplier=None, dof_batch=None):
        """Allocate batched neighbour lists sized for the dense state (Python, not jittable).

        Capacity comes from the positions affinely compressed to ``phi_alloc``; cells are sized for
        the smallest box that compression reaches, so shrinking the box does not invalidate them.
        With ``dof_batch`` the model places its contact spheres in that box itself (rigid clumps keep
        their size while their centres move affinely). The history is remapped onto the new slots.
        """
        s_batch, box_batch = np.asarray(s_batch), np.asarray(box_batch)
        phi_now = self.model.solid_volume() / np.prod(box_batch, axis=1)
        shrink = np.minimum(1.0, (phi_now / max(self.phi_alloc, float(phi_now.max()) * 1.02)) ** (1 / 3))
        box_alloc = float(np.min(box_batch * shrink[:, None]))
        if box_alloc < 2 * self.r_cut:
            raise ValueError(
                f"the box would shrink to {box_alloc:.2f} diameters, less than twice the neighbour cutoff "
                f"({self.r_cut:.2f}): use more particles (n={self.scene.n} is too few for a periodic box)"
            )
        nf = self.neighbor_fn if capacity_multiplier is None else self._neighbor_fn(capacity_multiplier)
        b_alloc = jnp.full(3, box_alloc, self.dtype)
        s_alloc = (
            s_batch
            if dof_batch is None
            else np.asarray(jax.vmap(lambda d: self.model.contact_positions(d, b_alloc))(dof_batch))
        )
        lists = [nf.allocate(jnp.asarray(s), box=b_alloc) for s in s_alloc]
        best = max(lists, key=lambda nb: nb.idx.shape[1])
        cell_lists = lists if dof_batch is None else lists + [nf.allocate(jnp.asarray(s), box=b_alloc) for s in s_batch]
        caps = [nb.cell_list_capacity for nb in cell_lists if nb.cell_list_capacity is not None]
        if caps:
            best = dataclasses.replace(best, cell_list_capacity=max(caps))
        template = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (len(lists),) + x.shape), best)
        nbrs = jax.vmap(lambda s, b, nb: nb.update(s, box=b))(
            jnp.asarray(s_batch, self.dtype), jnp.asarray(box_batch, self.dtype), template
        )
        if bool(np.any(np.asarray(nbrs.error.code) & _OVERFLOW_BITS)):
            raise RuntimeError("neighbour list overflowed right after allocation (increase capacity_multiplier)")
        if hist is not None:
            hist = jax.vmap(partial(remap_history, n=self.model.n_contact))(old_idx, hist, nbrs.idx)
        elif self.friction:
            hist = jnp.zeros((nbrs.idx.shape[0], nbrs.idx.shape[2], 3), self.dtype)
        return nbrs, hist

    # initial state --------------------------------------------------------------------------
    def init(self, realizations: int, dof_batch=None, box_batch=None) -> JamState:
        sc = self.scene
        self.placement.count(realizations if box_batch is None else len(box_batch))  # refuse early
        if dof_batch is None:
            pos, box = [], []
            for b in range(realizations):
                p, L = (
                    self.model.insertion(b)
                    if hasattr(self.model, "insertion")
                    else random_insertion(sc.radius_array(), sc.phi_init, np.random.default_rng([sc.seed, b]))
                )
                pos.append(p)
                box.append(L)
            dofs = [
                self.model.init_dof(p, b) if hasattr(self.model, "insertion") else self.model.init_dof(p)
                for b, p in enumerate(pos)
            ]
            dof_batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *dofs)
            box_batch = np.stack(box)
        box_batch = jnp.asarray(box_batch, self.dtype)
        s_c = jax.vmap(self.model.contact_positions)(dof_batch, box_batch)
        nbrs, hist = self.allocate(s_c, box_batch, dof_batch=dof_batch)
        B = box_batch.shape[0]
        force = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (B,) + x.shape), self.model.zero_force())
        st = JamState(
            dof=dof_batch,
            force=force,
            hist=hist,
            nbrs=nbrs,
            box=box_batch,
            s_ref=s_c,
            box_ref=box_batch,
            strain=jnp.full((B, 3), sc.rate, self.dtype),
            pressure=jnp.zeros((B, 3), self.dtype),
            ke=jnp.zeros(B, self.dtype),
            contacts=jnp.zeros(B, jnp.int32),
            steps=jnp.zeros(B, jnp.int32),
            done=jnp.zeros(B, bool),
            hold=jnp.zeros(B, bool),
            overflow=jnp.zeros((), bool),
            rebuilds=jnp.zeros((), jnp.int32),
        )
        return self.placement.put(jax.jit(self._refresh)(st), B)  # realizations spread over the devices

    # one realization's measurements ----------------------------------------------------------
    def _measure(self, dof, box, idx, hist):
        gforce, hist, virial, contacts = self.model.forces(self, dof, box, idx, hist, self.tau_drag)
        ke, kin = self.model.kinetic(dof)
        vol = jnp.prod(box)
        pressure = (virial + kin) / vol
        return gforce, hist, pressure, ke, contacts

    def _refresh(self, st: JamState) -> JamState:
        """Recompute forces and measurements at the current positions (no integration)."""
        f, hist, p, ke, c = jax.vmap(self._measure)(st.dof, st.box, st.nbrs.idx, st.hist)
        return dataclasses.replace(st, force=f, pressure=p, ke=ke, contacts=c)

    # the step --------------------------------------------------------------------------------
    def _rebuild_needed(self, s_c, s_ref, box, box_ref):
        ds = s_c - s_ref
        ds = ds - jnp.round(ds)
        u = jnp.sqrt(jnp.max(jnp.sum((ds * box) ** 2, axis=-1)))
        strain = jnp.max(jnp.abs(box / box_ref - 1.0))
        return 2.0 * u + strain * self.r_cut > self.scene.skin

    def _step(self, k, st: JamState) -> JamState:
        sc, dt = self.scene, self.dt
        m = self.model
        dof = jax.vmap(lambda d, f: m.kick(d, f, 0.5 * dt))(st.dof, st.force)
        box = st.box * (1.0 - st.strain)
        dof = jax.vmap(lambda d, b: m.drift(d, dt, b))(dof, box)
        s_c = jax.vmap(m.contact_positions)(dof, box)
        need = jnp.any(jax.vmap(self._rebuild_needed)(s_c, st.s_ref, box, st.box_ref))

        def rebuild(args):
            nbrs, hist, s_ref, box_ref = args
            new = jax.vmap(lambda s, b, nb: nb.update(s, box=b))(s_c, box, nbrs)
            if hist is not None:
                hist = jax.vmap(partial(remap_history, n=m.n_contact))(nbrs.idx, hist, new.idx)
            return new, hist, s_c, box

        nbrs, hist, s_ref, box_ref = lax.cond(need, rebuild, lambda a: a, (st.nbrs, st.hist, st.s_ref, st.box_ref))
        overflow = st.overflow | jnp.any((nbrs.error.code & _OVERFLOW_BITS) != 0)
        f, hist, p, ke, c = jax.vmap(self._measure)(dof, box, nbrs.idx, hist)
        dof = jax.vmap(lambda d, ff: m.kick(d, ff, 0.5 * dt))(dof, f)
        ke, _ = jax.vmap(m.kinetic)(dof)
        # pressure-guided strain, read every `read_every` increments (per axis, per realization)
        # gain rises as p falls (Hertz: stiffness ~ p^(1/3), sound crossing ~ p^(-1/6)), capped by `rate`.
        # Hysteresis: once every axis is within band/2 the box is held still (no chatter at the band
        # edge that would keep feeding kinetic energy) until an axis leaves the band.
        pr = p / sc.p_target
        err = 1.0 - pr
        aerr = jnp.abs(err)
        read = (k % sc.read_every) == 0
        g = self.gain * jnp.maximum(pr, 1e-3) ** (-5.0 / 6.0)
        hold = jnp.where(
            read, jnp.where(st.hold, jnp.all(aerr <= sc.band, axis=1), jnp.all(aerr <= 0.5 * sc.band, axis=1)), st.hold
        )
        if sc.protocol == "adaptive":  # fast while dilute; near p* the inertial number stays <= inertial * p*/p
            cap = jnp.minimum(sc.rate, self.rate_q * jnp.sqrt(1.0 / jnp.maximum(jnp.mean(pr, axis=1), 1e-12)))[:, None]
        else:
            cap = sc.rate
        new_strain = jnp.where((aerr <= 0.5 * sc.band) | hold[:, None], 0.0, jnp.clip(g * err, -cap, cap))
        strain = jnp.where(read, new_strain, st.strain)
        jammed = hold & jnp.all(aerr <= sc.band, axis=1) & (ke <= sc.ke_per_mass * m.total_mass)
        new = JamState(
            dof=dof,
            force=f,
            hist=hist,
            nbrs=nbrs,
            box=box,
            s_ref=s_ref,
            box_ref=box_ref,
            strain=strain.astype(st.strain.dtype),
            pressure=p,
            ke=ke,
            contacts=c,
            steps=st.steps + 1,
            done=jammed,
            hold=hold,
            overflow=overflow,
            rebuilds=st.rebuilds + need.astype(jnp.int32),
        )
        # realizations that were already jammed stay frozen (one realization: the loop simply stops)
        if st.done.shape[0] == 1:
            return new
        keep = st.done

        def sel(a, b):
            if a is None:
                return None
            shape = (-1,) + (1,) * (a.ndim - 1)
            return jnp.where(keep.reshape(shape), b, a)

        # the neighbour list of a frozen realization is rebuilt from frozen positions: no need to select it
        batched = (
            "dof",
            "force",
            "hist",
            "box",
            "s_ref",
            "box_ref",
            "strain",
            "pressure",
            "ke",
            "contacts",
            "steps",
            "done",
            "hold",
        )
        out = {name: jax.tree_util.tree_map(sel, getattr(new, name), getattr(st, name)) for name in batched}
        return JamState(**out, nbrs=new.nbrs, overflow=overflow, rebuilds=new.rebuilds)

    def _run_chunk(self, st: JamState, k0, n_steps):
        def cond(c):
            k, s = c
            return (k < k0 + n_steps) & ~jnp.all(s.done) & ~s.overflow

        def body(c):
            k, s = c
            return k + 1, self._step(k, s)

        k, st = lax.while_loop(cond, body, (k0, st))
        return st, k

    # driver ----------------------------------------------------------------------------------
    def run(
        self,
        realizations: int = 1,
        progress: bool = False,
        state: JamState | None = None,
        callback: Callable | None = None,
    ) -> tuple[JamResult, JamState]:
        sc = self.scene
        t0 = time.perf_counter()
        st = state if state is not None else self.init(realizations)
        k = 0
        reallocs = 0
        mult = self.capacity_multiplier
        bar = _Progress(sc.max_steps, enabled=progress)
        with bar:
            while k < sc.max_steps and not bool(jnp.all(st.done)):
                n = min(self.chunk, sc.max_steps - k)
                new, k_new = self._chunk_fn(st, jnp.asarray(k, jnp.int32), jnp.asarray(n, jnp.int32))
                if bool(new.overflow):
                    # never continue with a truncated list: grow, remap the history and replay
                    reallocs += 1
                    mult *= 1.5
                    s_c = jax.vmap(self.model.contact_positions)(st.dof, st.box)
                    nbrs, hist = self.allocate(
                        s_c, st.box, hist=st.hist, old_idx=st.nbrs.idx, capacity_multiplier=mult, dof_batch=st.dof
                    )
                    st = self.placement.put(
                        dataclasses.replace(st, nbrs=nbrs, hist=hist, s_ref=s_c, box_ref=st.box), st.box.shape[0]
                    )
                    if reallocs > 20:
                        raise RuntimeError("neighbour list keeps overflowing after 20 reallocations")
                    continue
                st, k = new, int(k_new)
                phi = self.model.solid_volume() / np.prod(np.asarray(st.box), axis=1)
                bar.update(
                    k,
                    float(np.mean(phi)),
                    float(np.mean(np.asarray(st.pressure))) / sc.p_target,
                    int(np.sum(np.asarray(st.done))),
                    len(phi),
                )
                if callback is not None:
                    callback(k, st)
        wall = time.perf_counter() - t0
        return self.result(st, wall, reallocs), st

    def result(self, st: JamState, wall: float, reallocs: int = 0) -> JamResult:
        sc = self.scene
        box = np.asarray(st.box)
        phi = self.model.solid_volume() / np.prod(box, axis=1)  # eqn (9): sum of grain volumes / box
        done = np.asarray(st.done)
        pressure = np.asarray(st.pressure)
        ke = np.asarray(st.ke) / self.model.total_mass
        reasons = []
        for b in range(len(done)):
            if done[b]:
                reasons.append("jammed")
            else:
                pr = np.abs(pressure[b] / sc.p_target - 1).max()
                why = []
                if pr > sc.band:
                    why.append(f"pressure off target by {100 * pr:.1f}%")
                if ke[b] > sc.ke_per_mass:
                    why.append(f"KE/mass {ke[b]:.2e} above stop {sc.ke_per_mass:.2e}")
                reasons.append(f"not jammed: step budget {sc.max_steps} exhausted ({'; '.join(why)})")
        n_bodies = getattr(self.model, "n_bodies", sc.n)
        scene_d = dataclasses.asdict(sc)
        scene_d["n_contact"] = self.model.n_contact
        scene_d["dt"] = self.dt
        scene_d["contact_time"] = self.contact_time()
        scene_d["kernel"] = self.kernel
        return JamResult(
            extra=dict(getattr(self.model, "result_extra", {})),
            phi_J=[float(x) for x in phi],
            pressure_over_E=pressure.tolist(),
            ke_per_mass=ke.tolist(),
            steps=[int(x) for x in np.asarray(st.steps)],
            contacts_per_particle=[2.0 * int(c) / n_bodies for c in np.asarray(st.contacts)],
            converged=[bool(x) for x in done],
            reason=reasons,
            wall_s=wall,
            rebuilds=int(st.rebuilds),
            reallocations=reallocs,
            scene=scene_d,
        )


class _Progress:
    """A rich progress bar showing steps, packing fraction and p / p_target (no-op when disabled)."""

    def __init__(self, total: int, enabled: bool):
        self.enabled = enabled
        self.total = total
        if enabled:
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self.p = Progress(
                TextColumn("[bold]jamming"),
                BarColumn(),
                TextColumn("step {task.completed:,}"),
                TextColumn("phi {task.fields[phi]:.4f}"),
                TextColumn("p/p* {task.fields[pr]:.3f}"),
                TextColumn("jammed {task.fields[done]}"),
                TimeElapsedColumn(),
                transient=False,
            )
            self.task = None

    def __enter__(self):
        if self.enabled:
            self.p.__enter__()
            self.task = self.p.add_task("jam", total=self.total, phi=0.0, pr=0.0, done="0")
        return self

    def update(self, k, phi, pr, ndone, nb):
        if self.enabled:
            self.p.update(self.task, completed=k, phi=phi, pr=pr, done=f"{ndone}/{nb}")

    def __exit__(self, *a):
        if self.enabled:
            self.p.__exit__(*a)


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
            raise ValueError(f"could not insert sphere {len(placed) + 1} of {len(radii)} at phi={phi}")
    return pos, np.full(3, L)


def jam(scene: Scene, realizations: int = 1, progress: bool = False, **engine_kw) -> JamResult:
    """Compress ``realizations`` random dilute packings of ``scene`` to jamming (one compiled call)."""
    if realizations < 1:
        raise ValueError(f"realizations must be >= 1, got {realizations}")
    result, _ = Engine(scene, **engine_kw).run(realizations, progress=progress)
    return result
