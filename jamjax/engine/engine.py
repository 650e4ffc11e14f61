"""Isostatic compression to jamming (Sections 3.2, 5): random dilute insertion, pressure-guided box
compression, kinetic-energy stop, many realizations (and frictions) batched with ``jax.vmap``.

Structure, each piece a pure function chosen when the step is built, before ``jit``:

* a **body model** (:class:`jamjax.engine.bodies.BodyModel`: spheres, or rigid clumps) owns the
  degrees of freedom, places the contact spheres, integrates and measures kinetic energy;
* the **pair kernel** (:mod:`jamjax.engine.pairs`) evaluates eqns (1)-(2) over a ``jax_md.partition``
  OrderedSparse neighbour list; the friction term and the history array exist only when the
  :class:`~jamjax.engine.config.Effects` call for them;
* the **protocol**, shared by every model: velocity-Verlet with half-step velocities in the
  velocity-dependent forces (as LAMMPS), a weak background drag so that rattlers come to rest, the
  per-axis pressure controller (:mod:`jamjax.engine.controller`), a batch-wide neighbour-list
  rebuild decision (one ``lax.cond`` outside the ``vmap``) and overflow recovery in Python
  (reallocate larger, replay the chunk).

What is *static* (compiled in) is the structure: the model, the effects, the dtype, the strain
schedule. What is *traced* is every value: :class:`StepParams` (the contact coefficients, time step,
drag, gain, strain cap, band, target and KE stop) is part of the state, one set per batch member
(*lane*), so one compile serves every mu, ``vmap`` sweeps them (:func:`jam_sweep`) and ``jax.grad``
sees them.

The public stepping API: :meth:`Engine.init` (or :meth:`Engine.state_from_arrays`),
:meth:`Engine.advance`, :meth:`Engine.phi`, :meth:`Engine.results`; :meth:`Engine.run` and
:func:`jam` put them together.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax_md import dataclasses as jdc
from jax_md import partition, space

from .bodies import BodyModel, SphereModel, model_dtype
from .config import Effects, Protocol, System
from .contact import ContactParams, remap_history
from .controller import jammed as _jammed
from .controller import pressure_control
from .pairs import pair_function, pick_kernel
from .result import JamResult

__all__ = ["JamState", "StepParams", "Engine", "jam", "jam_sweep"]

_HISTORY_MAX = 400  #: rows kept in a result's history; older rows are thinned by two when it fills

_OVERFLOW_BITS = int(
    partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW
    | partition.PartitionErrorCode.CELL_LIST_OVERFLOW
    | partition.PartitionErrorCode.CELL_SIZE_TOO_SMALL
)


@contextmanager
def _quiet_jax_md():
    """jax-md 0.2.29 scatters int64 indices into an int32 array under x64: jax 0.10.1 warns (a
    FutureWarning) at every list allocation and trace, harmlessly with the pinned versions."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="scatter inputs have incompatible types", category=FutureWarning)
        yield


# ----------------------------------------------------------------------------------------------
# state
# ----------------------------------------------------------------------------------------------
@jdc.dataclass
class StepParams:
    """The traced values of one lane's step (each leaf has a leading batch axis in :class:`JamState`)."""

    contact: ContactParams  #: eqns (1)-(2) coefficients
    dt: Any  #: time step
    tau_drag: Any  #: background drag time constant
    gain: Any  #: controller gain at p*
    rate: Any  #: strain cap per increment
    rate_q: Any  #: adaptive schedule: the cap at which the inertial number at p* is the bound
    band: Any  #: relative pressure band
    p_target: Any  #: target p/E
    ke_stop: Any  #: absolute kinetic-energy stop (KE/mass stop x total mass)
    skin: Any  #: neighbour-list skin
    read_every: Any  #: increments between pressure reads (int)


@jdc.dataclass
class JamState:
    """Batched state of B lanes (leading axis B on every array but ``overflow`` and ``rebuilds``)."""

    dof: Any  #: model degrees of freedom (pytree)
    force: Any  #: generalised forces at the current positions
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
    done: jnp.ndarray  #: (B,) jammed (pressure in band and KE below the stop)
    hold: jnp.ndarray  #: (B,) box held fixed: all axes reached the inner band, none has left the band
    params: StepParams  #: (B,) traced values
    realization: jnp.ndarray  #: (B,) which insertion (and grain selection) each lane holds
    volume: jnp.ndarray  #: (B,) solid volume of the lane's bodies (eqn 9's numerator)
    overflow: jnp.ndarray  #: () a rebuild overflowed: the chunk must be replayed
    rebuilds: jnp.ndarray  #: () batch-wide rebuild count


def _lanes(tree, B: int):
    """Broadcast every leaf of ``tree`` to a leading axis of B."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(jnp.asarray(x), (B,) + jnp.shape(x)), tree)


# ----------------------------------------------------------------------------------------------
# engine
# ----------------------------------------------------------------------------------------------
class Engine:
    """Compiled compression of one system under one protocol, for batches of lanes.

    Parameters
    ----------
    system, protocol:
        What is jammed and how (:mod:`jamjax.engine.config`); ``protocol`` defaults to
        :meth:`Protocol.default`.
    model:
        The body model (default: :class:`~jamjax.engine.bodies.SphereModel` of ``system``).
    effects:
        Overrides the compiled structure (e.g. the general frictional path at mu = 0, for tests).
        By default friction is compiled when ``system.mu > 0`` (or any mu of a sweep, :meth:`run_sweep`
        builds its own engine structure), rotation when the model rotates.
    kernel:
        The pair kernel: ``"native"`` (one C++ XLA FFI call, CPU), ``"jax"`` (pure ``jax.numpy``) or
        ``"auto"`` (native on CPU where it builds, else jax with a warning; jax on accelerators).
        ``Engine.kernel`` and every result record which one ran.
    devices:
        Spreads the lanes over devices (:mod:`jamjax.engine.devices`): ``None`` uses the largest number
        of local devices that divides the batch, an ``int`` or a list of devices is used as given.
    chunk:
        Increments per compiled call between the driver's checks (progress, overflow).
    """

    def __init__(
        self,
        system: System,
        protocol: Protocol | None = None,
        model: BodyModel | None = None,
        *,
        effects: Effects | None = None,
        kernel: str = "auto",
        devices=None,
        chunk: int = 2000,
        capacity_multiplier: float = 1.3,
        phi_alloc: float = 0.72,
    ):
        from .devices import BatchPlacement

        protocol = Protocol.default() if protocol is None else protocol
        if not isinstance(system, System):
            raise TypeError(f"system must be a jamjax System, got {type(system).__name__}")
        if not isinstance(protocol, Protocol):
            raise TypeError(f"protocol must be a jamjax Protocol, got {type(protocol).__name__}")
        protocol.check_dtype(system.dtype)
        self.system, self.protocol = system, protocol
        self.dtype = model_dtype(system.dtype)
        if model is None:
            self.effects = system.effects if effects is None else effects
            model = SphereModel(system, rotation=self.effects.rotation)
        else:
            self.effects = dataclasses.replace(system.effects, rotation=model.rotation) if effects is None else effects
        if model.rotation != self.effects.rotation:
            raise ValueError(f"the model's rotation ({model.rotation}) disagrees with the effects {self.effects}")
        self.model = model
        self.placement = BatchPlacement(devices)
        self.kernel, kernel_fn = pick_kernel(kernel)
        self.displacement, _ = space.periodic_general(jnp.ones(3), fractional_coordinates=True)
        self.pair = pair_function(kernel_fn, self.effects, self.displacement)
        # time scales and the controller gain, from the system's nominal coefficients (mu does not enter)
        nominal = system.contact_params()
        self.contact_time = float(model.contact_time(nominal, protocol))
        self.dt = float(protocol.dt_frac * self.contact_time)
        self.tau_drag = protocol.damping_time * self.contact_time
        self.gain = float(protocol.gain if protocol.gain is not None else model.auto_gain(nominal, protocol, self.dt))
        self.rate_q = self._quasistatic_rate()
        self.chunk = int(chunk)
        self.capacity_multiplier = capacity_multiplier
        self.phi_alloc = phi_alloc
        self.r_cut = model.cutoff + protocol.skin
        self.neighbor_fn = self._neighbor_fn(capacity_multiplier)
        self._cell_list_fns: dict = {}
        self.compilations = 0  #: times the chunk was traced (compiled); one serves every mu
        self._chunk_fn = jax.jit(self._run_chunk)
        self._refresh_fn = jax.jit(self._refresh)

    # time scales ---------------------------------------------------------------------------
    def _quasistatic_rate(self) -> float:
        """Strain per increment at which the inertial number at p* equals ``protocol.inertial``.

        ``I = (strain rate) D sqrt(rho / p)`` with ``D`` the body diameter (volume-equivalent) and
        ``rho`` the solid density; per increment the strain is ``I dt sqrt(p*/rho) / D``.
        """
        R = self.model.realizations or 1
        vol = float(np.mean([self.model.solid_volume(r) for r in range(R)]))
        mass = float(np.mean([self.model.total_mass(r) for r in range(R)]))
        D = (6.0 * vol / self.model.n_bodies / math.pi) ** (1.0 / 3.0)
        rho = mass / vol
        return self.protocol.inertial * self.dt * math.sqrt(self.protocol.p_target / rho) / D

    def step_params(self, mu: float | None = None, realization: int = 0) -> StepParams:
        """The traced values of one lane: this engine's protocol and system, at friction ``mu``."""
        if mu is not None and (not math.isfinite(mu) or mu < 0):
            raise ValueError(f"mu must be a finite number >= 0, got {mu!r}")
        if mu is not None and mu > 0 and not self.effects.friction:
            raise ValueError(f"mu = {mu} needs friction, but this engine was compiled without it (mu = 0 system)")
        pr, dt = self.protocol, self.dtype
        c = self.system.contact_params(mu)
        f = lambda x: jnp.asarray(x, dt)  # noqa: E731
        return StepParams(
            contact=jax.tree_util.tree_map(f, c),
            dt=f(self.dt),
            tau_drag=f(self.tau_drag),
            gain=f(self.gain),
            rate=f(pr.rate),
            rate_q=f(self.rate_q),
            band=f(pr.band),
            p_target=f(pr.p_target),
            ke_stop=f(pr.ke_per_mass * self.model.total_mass(realization)),
            skin=f(pr.skin),
            read_every=jnp.asarray(pr.read_every, jnp.int32),
        )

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
            custom_mask_function=self.model.mask_function,
        )

    def allocate(self, s_batch, box_batch, volume, hist=None, old_idx=None, capacity_multiplier=None, dof_batch=None):
        """Allocate batched neighbour lists sized for the dense state (Python, not jittable).

        Capacity comes from the positions affinely compressed to ``phi_alloc``; cells are sized for
        the smallest box that compression reaches, so shrinking the box does not invalidate them.
        With ``dof_batch`` the model places its contact spheres in that box itself (rigid clumps keep
        their size while their centres move affinely). The history is remapped onto the new slots.
        """
        s_batch, box_batch = np.asarray(s_batch), np.asarray(box_batch)
        phi_now = np.asarray(volume) / np.prod(box_batch, axis=1)
        shrink = np.minimum(1.0, (phi_now / max(self.phi_alloc, float(phi_now.max()) * 1.02)) ** (1 / 3))
        box_alloc = float(np.min(box_batch * shrink[:, None]))
        if box_alloc < 2 * self.r_cut:
            raise ValueError(
                f"the box would shrink to {box_alloc:.2f} diameters, less than twice the neighbour cutoff "
                f"({self.r_cut:.2f}): use more particles (n={self.system.n} is too few for a periodic box)"
            )
        nf = self.neighbor_fn if capacity_multiplier is None else self._neighbor_fn(capacity_multiplier)
        b_alloc = jnp.full(3, box_alloc, self.dtype)
        with _quiet_jax_md():
            s_alloc = (
                s_batch
                if dof_batch is None
                else np.asarray(jax.vmap(lambda d: self.model.contact_positions(d, b_alloc))(dof_batch))
            )
            lists = [nf.allocate(jnp.asarray(s), box=b_alloc) for s in s_alloc]
            best = max(lists, key=lambda nb: nb.idx.shape[1])
            cell_lists = (
                lists if dof_batch is None else lists + [nf.allocate(jnp.asarray(s), box=b_alloc) for s in s_batch]
            )
            caps = [nb.cell_list_capacity for nb in cell_lists if nb.cell_list_capacity is not None]
            if caps:
                best = dataclasses.replace(best, cell_list_capacity=max(caps))
            template = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (len(lists),) + x.shape), best)
            nbrs = jax.vmap(lambda s, b, nb: nb.update(s, box=b))(
                jnp.asarray(s_batch, self.dtype), jnp.asarray(box_batch, self.dtype), template
            )
        if bool(np.any(np.asarray(nbrs.error.code) & _OVERFLOW_BITS)):
            raise RuntimeError("neighbour list overflowed right after allocation (increase capacity_multiplier)")
        # jax-md makes new cell-list functions at every allocation; they are static pytree data, so a
        # new object would retrace the compiled chunk. Lists of the same static layout share one.
        key = (float(nbrs.cell_size), nbrs.cell_list_capacity, nbrs.max_occupancy, box_alloc, nf is self.neighbor_fn)
        nbrs = dataclasses.replace(nbrs, cell_list_fn=self._cell_list_fns.setdefault(key, nbrs.cell_list_fn))
        if hist is not None:
            hist = jax.vmap(partial(remap_history, n=self.model.n_contact))(old_idx, hist, nbrs.idx)
        elif self.effects.friction:
            hist = jnp.zeros((nbrs.idx.shape[0], nbrs.idx.shape[2], 3), self.dtype)
        return nbrs, hist

    # initial state --------------------------------------------------------------------------
    def init(self, realizations: int = 1, seed: int = 0, mus: Sequence[float] | None = None) -> JamState:
        """Random dilute insertions of ``realizations`` realizations (seeds ``[seed, r]``), one lane each;
        with ``mus``, every realization once per friction (lane ``i * realizations + r`` holds
        realization ``r`` at ``mus[i]``: paired insertions across the sweep)."""
        if not isinstance(realizations, (int, np.integer)) or realizations < 1:
            raise ValueError(f"realizations must be an integer >= 1, got {realizations!r}")
        cap = self.model.realizations
        if cap is not None and realizations > cap:
            raise ValueError(f"the model holds {cap} realizations (grain selections), {realizations} were asked for")
        mu_list = [self.system.mu] if mus is None else [float(m) for m in mus]
        if not mu_list:
            raise ValueError("mus: give at least one friction value")
        B = len(mu_list) * realizations
        self.placement.count(B)  # refuse an uneven device split before any work
        dofs, boxes = zip(*(self.model.insert(r, seed, self.protocol.phi_init) for r in range(realizations)))
        reals = [r for _ in mu_list for r in range(realizations)]
        dof_batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[dofs[r] for r in reals])
        box_batch = np.stack([boxes[r] for r in reals])
        params = [self.step_params(mu, r) for mu in mu_list for r in range(realizations)]
        return self._make_state(dof_batch, box_batch, params, reals)

    def state_from_arrays(
        self, positions, box, mu: float | None = None, velocities=None, angular_velocities=None
    ) -> JamState:
        """A state of spheres at given absolute positions ``(N, 3)`` or ``(B, N, 3)`` (lengths in sphere
        diameters) in boxes ``(3,)`` or ``(B, 3)``, at rest unless velocities are given: for packings
        made elsewhere, or to restart from a saved state. Forces and pressures are computed at once."""
        if not isinstance(self.model, SphereModel):
            raise ValueError("state_from_arrays builds sphere states; for grains use the grain state format")
        x = np.asarray(positions, dtype=np.float64)
        if x.ndim == 2:
            x = x[None]
        L = np.asarray(box, dtype=np.float64)
        L = np.broadcast_to(L if L.ndim == 2 else L[None], (x.shape[0], 3)).copy()
        n = self.model.n_bodies
        if x.ndim != 3 or x.shape[1:] != (n, 3):
            raise ValueError(f"positions must be (N, 3) or (B, N, 3) with N = {n}, got {np.shape(positions)}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(L))):
            raise ValueError("positions and box must be finite (NaN or inf found)")
        if np.any(L <= 0):
            raise ValueError(f"box side lengths must be positive, got {L.tolist()}")
        s = x / L[:, None, :]
        B = x.shape[0]
        dofs = []
        for b in range(B):
            d = self.model.init_dof(s[b] - np.floor(s[b]))
            if velocities is not None:
                d = dataclasses.replace(d, v=jnp.asarray(np.broadcast_to(velocities, x.shape)[b], self.dtype))
            if angular_velocities is not None and self.model.rotation:
                d = dataclasses.replace(d, w=jnp.asarray(np.broadcast_to(angular_velocities, x.shape)[b], self.dtype))
            dofs.append(d)
        dof_batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *dofs)
        return self._make_state(dof_batch, L, [self.step_params(mu)] * B, [0] * B)

    def _make_state(self, dof_batch, box_batch, params: list[StepParams], reals: list[int]) -> JamState:
        B = len(params)
        box_batch = jnp.asarray(box_batch, self.dtype)
        volume = np.array([self.model.solid_volume(r) for r in reals])
        s_c = jax.vmap(self.model.contact_positions)(dof_batch, box_batch)
        nbrs, hist = self.allocate(s_c, box_batch, volume, dof_batch=dof_batch)
        force = _lanes(self.model.zero_force(), B)
        pb = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *params)
        st = JamState(
            dof=dof_batch, force=force, hist=hist, nbrs=nbrs, box=box_batch, s_ref=s_c, box_ref=box_batch,
            strain=jnp.broadcast_to(pb.rate[:, None], (B, 3)).astype(self.dtype),
            pressure=jnp.zeros((B, 3), self.dtype), ke=jnp.zeros(B, self.dtype),
            contacts=jnp.zeros(B, jnp.int32), steps=jnp.zeros(B, jnp.int32), done=jnp.zeros(B, bool),
            hold=jnp.zeros(B, bool), params=pb, realization=jnp.asarray(reals, jnp.int32),
            volume=jnp.asarray(volume, self.dtype), overflow=jnp.zeros((), bool), rebuilds=jnp.zeros((), jnp.int32),
        )  # fmt: skip
        with _quiet_jax_md():
            return self.placement.put(self._refresh_fn(st), B)  # lanes spread over the devices

    # one lane's forces and measurements ------------------------------------------------------
    def forces(self, dof, box, idx, hist=None, params: StepParams | None = None, drag: bool = True):
        """Generalised forces on one lane (arrays without the batch axis): ``(force, hist, virial, contacts)``.

        ``params`` default to :meth:`step_params` at the system's mu; ``drag=False`` leaves the
        background drag out (the contact forces alone).
        """
        P = self.step_params() if params is None else params
        tau = P.tau_drag if drag else jnp.inf
        return self.model.forces(dof, box, idx, hist, self.pair, P.contact, P.dt, tau)

    def _measure(self, dof, box, idx, hist, P: StepParams):
        gforce, hist, virial, contacts = self.model.forces(dof, box, idx, hist, self.pair, P.contact, P.dt, P.tau_drag)
        ke, kin = self.model.kinetic(dof)
        pressure = (virial + kin) / jnp.prod(box)
        return gforce, hist, pressure, ke, contacts

    def _measure_lanes(self, dof, box, idx, hist, P):
        """:meth:`_measure` over the lanes. When the lanes are spread over devices and the native kernel
        runs, the call is wrapped in ``shard_map`` so that each device runs its own lanes: an FFI call
        is opaque to the SPMD partitioner, which would otherwise gather the whole batch onto every device."""
        fn = jax.vmap(self._measure)
        mesh = self.placement.mesh(box.shape[0]) if self.kernel == "native" else None
        if mesh is not None:
            from jax.sharding import PartitionSpec

            from .devices import BATCH_AXIS

            lanes = PartitionSpec(BATCH_AXIS)
            fn = jax.shard_map(fn, mesh=mesh, in_specs=lanes, out_specs=lanes, check_vma=False)
        return fn(dof, box, idx, hist, P)

    def _refresh(self, st: JamState) -> JamState:
        """Forces and measurements at the current positions (no integration)."""
        f, hist, p, ke, c = self._measure_lanes(st.dof, st.box, st.nbrs.idx, st.hist, st.params)
        return dataclasses.replace(st, force=f, pressure=p, ke=ke, contacts=c)

    # the step --------------------------------------------------------------------------------
    def _rebuild_needed(self, s_c, s_ref, box, box_ref, skin):
        ds = s_c - s_ref
        ds = ds - jnp.round(ds)
        u = jnp.sqrt(jnp.max(jnp.sum((ds * box) ** 2, axis=-1)))
        strain = jnp.max(jnp.abs(box / box_ref - 1.0))
        return 2.0 * u + strain * self.r_cut > skin

    def _step(self, st: JamState) -> JamState:
        m, P = self.model, st.params
        dof = jax.vmap(lambda d, f, dt: m.kick(d, f, 0.5 * dt))(st.dof, st.force, P.dt)
        box = st.box * (1.0 - st.strain)
        dof = jax.vmap(m.drift)(dof, P.dt, box)
        s_c = jax.vmap(m.contact_positions)(dof, box)
        need = jnp.any(jax.vmap(self._rebuild_needed)(s_c, st.s_ref, box, st.box_ref, P.skin))

        def rebuild(args):
            nbrs, hist, s_ref, box_ref = args
            new = jax.vmap(lambda s, b, nb: nb.update(s, box=b))(s_c, box, nbrs)
            if hist is not None:
                hist = jax.vmap(partial(remap_history, n=m.n_contact))(nbrs.idx, hist, new.idx)
            return new, hist, s_c, box

        nbrs, hist, s_ref, box_ref = lax.cond(need, rebuild, lambda a: a, (st.nbrs, st.hist, st.s_ref, st.box_ref))
        overflow = st.overflow | jnp.any((nbrs.error.code & _OVERFLOW_BITS) != 0)
        f, hist, p, ke, c = self._measure_lanes(dof, box, nbrs.idx, hist, P)
        dof = jax.vmap(lambda d, ff, dt: m.kick(d, ff, 0.5 * dt))(dof, f, P.dt)
        ke, _ = jax.vmap(m.kinetic)(dof)
        pr = p / P.p_target[:, None]
        read = (st.steps % P.read_every) == 0
        if self.protocol.schedule == "adaptive":  # fast while dilute; near p* the inertial number stays bounded
            cap = jnp.minimum(P.rate, P.rate_q * jnp.sqrt(1.0 / jnp.maximum(jnp.mean(pr, axis=1), 1e-12)))
        else:
            cap = P.rate
        strain, hold = pressure_control(pr, st.hold, st.strain, read, P.gain, cap, P.band, xp=jnp)
        done = _jammed(pr, hold, ke, P.ke_stop, P.band, xp=jnp)
        new = dataclasses.replace(
            st, dof=dof, force=f, hist=hist, nbrs=nbrs, box=box, s_ref=s_ref, box_ref=box_ref,
            strain=strain.astype(st.strain.dtype), pressure=p, ke=ke, contacts=c, steps=st.steps + 1, done=done,
            hold=hold, overflow=overflow, rebuilds=st.rebuilds + need.astype(jnp.int32),
        )  # fmt: skip
        if st.done.shape[0] == 1:  # one lane: the loop simply stops when it jams
            return new
        keep = st.done  # lanes that had already jammed stay frozen

        def sel(a, b):
            if a is None:
                return None
            return jnp.where(keep.reshape((-1,) + (1,) * (a.ndim - 1)), b, a)

        # a frozen lane's neighbour list is rebuilt from frozen positions: no need to select it
        frozen = ("dof", "force", "hist", "box", "s_ref", "box_ref", "strain", "pressure", "ke", "contacts", "steps",
                  "done", "hold")  # fmt: skip
        return dataclasses.replace(
            new, **{k: jax.tree_util.tree_map(sel, getattr(new, k), getattr(st, k)) for k in frozen}
        )

    def _run_chunk(self, st: JamState, n_steps):
        self.compilations += 1  # runs when jit traces, i.e. once per compile

        def cond(c):
            i, s = c
            return (i < n_steps) & ~jnp.all(s.done) & ~s.overflow

        def body(c):
            i, s = c
            return i + 1, self._step(s)

        i, st = lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), st))
        return st, i

    # driver ----------------------------------------------------------------------------------
    def advance(
        self,
        st: JamState,
        increments: int,
        progress: bool = False,
        callback: Callable | None = None,
        history: dict | None = None,
    ) -> tuple[JamState, int, int]:
        """Run up to ``increments`` increments, or until every lane has jammed.

        A neighbour-list overflow is never continued: the list is reallocated larger, the history
        remapped and the chunk replayed. ``callback(k, state)`` is called after each chunk;
        ``history`` (a dict) collects a thinned record of phi, p/p* and KE per lane.
        Returns ``(state, increments run, reallocations)``.
        """
        if not isinstance(increments, (int, np.integer)) or increments < 0:
            raise ValueError(f"increments must be an integer >= 0, got {increments!r}")
        k, reallocs, mult = 0, 0, self.capacity_multiplier
        bar = _Progress(int(increments), enabled=progress)
        with bar, _quiet_jax_md():
            while k < increments and not bool(jnp.all(st.done)):
                n = min(self.chunk, increments - k)
                new, ran = self._chunk_fn(st, jnp.asarray(n, jnp.int32))
                if bool(new.overflow):
                    reallocs += 1
                    if reallocs > 20:
                        raise RuntimeError("neighbour list keeps overflowing after 20 reallocations")
                    mult *= 1.5
                    s_c = jax.vmap(self.model.contact_positions)(st.dof, st.box)
                    nbrs, hist = self.allocate(
                        s_c,
                        st.box,
                        st.volume,
                        hist=st.hist,
                        old_idx=st.nbrs.idx,
                        capacity_multiplier=mult,
                        dof_batch=st.dof,
                    )
                    st = self.placement.put(
                        dataclasses.replace(st, nbrs=nbrs, hist=hist, s_ref=s_c, box_ref=st.box), st.box.shape[0]
                    )
                    continue
                st, k = new, k + int(ran)
                phi = self.phi(st)
                pr = np.asarray(st.pressure) / np.asarray(st.params.p_target)[:, None]
                bar.update(k, float(np.mean(phi)), float(np.mean(pr)), int(np.sum(np.asarray(st.done))), len(phi))
                if history is not None:
                    self._record(history, st, phi, pr)
                if callback is not None:
                    callback(k, st)
        return st, k, reallocs

    def _lane_mass(self, st: JamState) -> np.ndarray:
        return np.array([self.model.total_mass(int(r)) for r in np.asarray(st.realization)])

    def _record(self, history: dict, st: JamState, phi: np.ndarray, pr: np.ndarray) -> None:
        """Append one thinned history row (every chunk; halved when it exceeds ``_HISTORY_MAX`` rows)."""
        ke = np.asarray(st.ke, np.float64) / self._lane_mass(st)
        row = {"steps": int(np.max(np.asarray(st.steps))), "phi": phi.tolist(), "p_over_target": pr.tolist(),
               "ke_per_mass": ke.tolist()}  # fmt: skip
        for key, val in row.items():
            history.setdefault(key, []).append(val)
        if len(history["steps"]) > _HISTORY_MAX:
            for key in history:
                history[key] = history[key][::2]

    def lower(self, st: JamState, increments: int = 1):
        """The compiled chunk for ``st`` as a ``jax.stages.Lowered`` (``.compile().as_text()`` is its HLO):
        for inspecting what runs, e.g. how a batch is split over devices."""
        with _quiet_jax_md():
            return self._chunk_fn.lower(st, jnp.asarray(increments, jnp.int32))

    def phi(self, st: JamState) -> np.ndarray:
        """Packing fraction of each lane (eqn 9: solid volume over box volume)."""
        return np.asarray(st.volume, np.float64) / np.prod(np.asarray(st.box, np.float64), axis=1)

    def run(
        self,
        realizations: int = 1,
        seed: int = 0,
        progress: bool = False,
        state: JamState | None = None,
        callback: Callable | None = None,
    ) -> tuple[JamResult, JamState]:
        """Jam ``realizations`` insertions at the system's mu (one compiled call); ``(result, state)``."""
        results, st = self._drive(state, realizations, seed, None, progress, callback)
        if len(results) != 1:
            raise ValueError("this state holds several frictions: use run_sweep / results")
        return results[0], st

    def run_sweep(
        self,
        mus: Sequence[float],
        realizations: int = 1,
        seed: int = 0,
        progress: bool = False,
        callback: Callable | None = None,
    ) -> tuple[list[JamResult], JamState]:
        """Jam ``realizations`` insertions at every friction of ``mus`` in one batch; one result per mu."""
        return self._drive(None, realizations, seed, mus, progress, callback)

    def _drive(self, state, realizations, seed, mus, progress, callback):
        t0 = time.perf_counter()
        st = state if state is not None else self.init(realizations, seed, mus)
        history: dict = {}
        st, _, reallocs = self.advance(st, self.protocol.max_steps, progress, callback, history)
        wall = time.perf_counter() - t0
        return self.results(st, wall, reallocs, history=history, seed=seed), st

    def results(self, st: JamState, wall: float = 0.0, reallocs: int = 0, history: dict | None = None,
                seed: int | None = None) -> list[JamResult]:  # fmt: skip
        """One :class:`JamResult` per friction held by ``st`` (in lane order)."""
        mus = np.asarray(st.params.contact.mu, np.float64)
        groups: dict[float, list[int]] = {}
        for b, mu in enumerate(mus.tolist()):
            groups.setdefault(mu, []).append(b)
        pr = self.protocol
        phi = self.phi(st)
        pressure = np.asarray(st.pressure, np.float64)
        ke = np.asarray(st.ke, np.float64) / self._lane_mass(st)  # per unit mass
        done, steps = np.asarray(st.done), np.asarray(st.steps)
        contacts = np.asarray(st.contacts)
        engine = dict(
            kernel=self.kernel, dt=self.dt, contact_time=self.contact_time, gain=self.gain,
            n_contact=self.model.n_contact, n_bodies=self.model.n_bodies, effects=dataclasses.asdict(self.effects),
            devices=self.placement.describe(len(phi)), lanes=len(phi), batch_steps=int(steps.max(initial=0)),
        )  # fmt: skip
        out = []
        for mu, lanes in groups.items():
            reasons = []
            for b in lanes:
                if done[b]:
                    reasons.append("jammed")
                    continue
                off = np.abs(pressure[b] / pr.p_target - 1).max()
                why = []
                if off > pr.band:
                    why.append(f"pressure off target by {100 * off:.1f}%")
                if ke[b] > pr.ke_per_mass:
                    why.append(f"KE/mass {ke[b]:.2e} above stop {pr.ke_per_mass:.2e}")
                reasons.append(
                    f"not jammed: step budget {pr.max_steps} exhausted ({'; '.join(why) or 'stopped early'})"
                )
            hist_mu = None
            if history:
                hist_mu = {"steps": list(history["steps"])}
                for key in ("phi", "p_over_target", "ke_per_mass"):
                    hist_mu[key] = [[row[b] for b in lanes] for row in history[key]]
            out.append(JamResult(
                phi_J=[float(phi[b]) for b in lanes], pressure_over_E=[pressure[b].tolist() for b in lanes],
                ke_per_mass=[float(ke[b]) for b in lanes], steps=[int(steps[b]) for b in lanes],
                contacts_per_particle=[2.0 * int(contacts[b]) / self.model.n_bodies for b in lanes],
                converged=[bool(done[b]) for b in lanes], reason=reasons, wall_s=wall, rebuilds=int(st.rebuilds),
                reallocations=reallocs, mu=float(mu), seed=seed,
                realizations_index=[int(np.asarray(st.realization)[b]) for b in lanes],
                system=dataclasses.asdict(dataclasses.replace(self.system, mu=float(mu))),
                protocol=dataclasses.asdict(pr), engine=engine, extra=self.model.result_extra(), history=hist_mu,
            ))  # fmt: skip
        return out

    # gradients -------------------------------------------------------------------------------
    def increment(self, dof, force, box, idx, hist, params: StepParams, strain=0.0):
        """One velocity-Verlet increment of one lane (arrays without the batch axis) at an imposed strain.

        The arithmetic of an increment of :meth:`advance`, without what makes a jam: no pressure
        controller (``strain`` is imposed: per axis (3,) or one value for all, > 0 compresses, 0 holds
        the box), no neighbour-list rebuild (``idx`` is used as given: the caller keeps the motion
        within the skin) and no jam test. Half kick with ``force``, box scaled by ``1 - strain``,
        drift, forces at the new positions (half-step velocities in the velocity-dependent terms, as
        LAMMPS), half kick. Returns ``(dof, force, hist, box, pressure (3,), ke, contacts)``.

        Pure and traceable: ``jit``, ``vmap``, ``lax.scan`` and ``jax.grad`` apply, with either kernel
        (:mod:`jamjax.engine.sensitivity` differentiates a horizon of these increments). The forces
        use :func:`jamjax.engine.native.minimum_image`, so derivatives in the fractional positions
        are the plain ones that chain through the trajectory.
        """
        from .native import minimum_image
        from .pairs import pick_kernel

        # the engine's kernel on a minimum image with the plain derivative: jax-md's displacement
        # (self.pair) passes fractional tangents through unscaled, which a trajectory cannot chain
        pair = pair_function(pick_kernel(self.kernel)[1], self.effects, minimum_image)
        m, P = self.model, params
        dof = m.kick(dof, force, 0.5 * P.dt)
        box = box * (1.0 - jnp.asarray(strain, box.dtype))
        dof = m.drift(dof, P.dt, box)
        f, hist, virial, c = m.forces(dof, box, idx, hist, pair, P.contact, P.dt, P.tau_drag)
        _, kin = m.kinetic(dof)
        p = (virial + kin) / jnp.prod(box)  # measured at half-step velocities, as in the engine's step
        dof = m.kick(dof, f, 0.5 * P.dt)
        ke, _ = m.kinetic(dof)
        return dof, f, hist, box, p, ke, c


class _Progress:
    """A rich progress bar on stderr showing steps, packing fraction and p / p* (no-op when disabled)."""

    def __init__(self, total: int, enabled: bool):
        self.enabled = enabled
        if enabled:
            from rich.console import Console
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self.p = Progress(
                TextColumn("[bold]jamming"), BarColumn(), TextColumn("step {task.completed:,}"),
                TextColumn("phi {task.fields[phi]:.4f}"), TextColumn("p/p* {task.fields[pr]:.3f}"),
                TextColumn("jammed {task.fields[done]}"), TimeElapsedColumn(),
                console=Console(file=sys.stderr), transient=False,
            )  # fmt: skip
            self.total = total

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


def jam(
    system: System | None = None, protocol: Protocol | None = None, realizations: int = 2, seed: int = 0,
    progress: bool = False, **engine_kw,
) -> JamResult:  # fmt: skip
    """Compress ``realizations`` random dilute packings of ``system`` to jamming (one compiled call).

    ``jam()`` with no arguments is ``jamjax jam``: :class:`System` and :meth:`Protocol.default`.
    """
    result, _ = Engine(System() if system is None else system, protocol, **engine_kw).run(
        realizations, seed=seed, progress=progress
    )
    return result


def jam_sweep(
    system: System | None = None, mus: Sequence[float] = (0.0, 0.2), protocol: Protocol | None = None,
    realizations: int = 2, seed: int = 0, progress: bool = False, **engine_kw,
) -> list[JamResult]:  # fmt: skip
    """Jam the same ``realizations`` insertions at every friction of ``mus``, as one vmapped, compiled call
    (lanes = frictions x realizations); one :class:`JamResult` per mu, in the order given.

    Friction is compiled in when any mu > 0; a mu = 0 lane then runs the frictional path at mu = 0,
    which gives the frictionless result to rounding.
    """
    mus = [float(m) for m in mus]
    if not mus:
        raise ValueError("mus: give at least one friction value")
    if len(set(mus)) != len(mus):
        raise ValueError(f"mus must be distinct, got {mus}")
    base = System() if system is None else system
    structure = base.replace(mu=max(mus))  # compiles friction if any lane needs it
    eng = Engine(structure, protocol, **engine_kw)
    results, _ = eng.run_sweep(mus, realizations, seed=seed, progress=progress)
    return results
