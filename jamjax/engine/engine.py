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

from .._jaxmd import dataclasses as jdc
from .._jaxmd import partition, space
from .bodies import BodyModel, SphereModel, model_dtype
from .config import Effects, Protocol, System
from .contact import ContactParams, remap_history, sort_pairs
from .controller import jammed as _jammed
from .controller import pressure_control
from .native import minimum_image
from .pairs import pair_function, pick_kernel
from .result import JamResult

__all__ = ["JamState", "StepParams", "Engine", "Snapshot", "jam", "jam_sweep", "run_jobs_on", "jam_function",
           "lane_state", "snapshot"]  # fmt: skip

_HISTORY_MAX = 400  #: rows kept in a result's history; older rows are thinned by two when it fills

_OVERFLOW_BITS = int(
    partition.PartitionErrorCode.NEIGHBOR_LIST_OVERFLOW
    | partition.PartitionErrorCode.CELL_LIST_OVERFLOW
    | partition.PartitionErrorCode.CELL_SIZE_TOO_SMALL
)
_CELL_OVERFLOW = int(partition.PartitionErrorCode.CELL_LIST_OVERFLOW)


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
    max_steps: Any  #: the lane's step budget (int)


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
    job: jnp.ndarray  #: (B,) index of the job a lane runs (:meth:`Engine.run_jobs`); -1 when it holds none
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
    certify:
        Give every finished job its stability certificate (:func:`jamjax.mechanics.lane_certificate`:
        rattlers, ``z`` of the rest against the isostatic count, zero modes, lowest non-trivial
        eigenvalue), carried by the results as ``JamResult.certificate``. On by default; ``False``
        skips it (the results then say ``stable = None``), for jams whose packings are not used.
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
        certify: bool = True,
    ):
        from .._cache import enable_compilation_cache
        from .devices import BatchPlacement

        enable_compilation_cache()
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
        # the pairs' geometry with the plain derivative (jax-md's displacement scales fractional tangents
        # for grad-of-energy forces, which is wrong through a trajectory); the neighbour list keeps jax-md's
        self.pair = pair_function(kernel_fn, self.effects, minimum_image)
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
        if not isinstance(certify, bool):
            raise TypeError(f"certify must be True or False, got {certify!r}")
        self.certify = certify
        self.r_cut = model.cutoff + protocol.skin
        self._neighbor_fns: dict = {}
        self._cell_list_fns: dict = {}
        self.neighbor_fn = self._neighbor_fn(capacity_multiplier)
        self._capacity_seen: dict = {}  # the largest list capacities allocated so far, per static layout
        self.compilations = 0  #: times the chunk was traced (compiled); one serves every mu
        self._chunk_fn = jax.jit(self._run_chunk)
        self._refresh_fn = jax.jit(self._refresh)
        self._measure_one = jax.jit(self._measure)
        self._lane_update = jax.jit(self._update)
        self._lanes_update = jax.jit(jax.vmap(self._update))
        self._mask = None if model.mask_function is None else jax.jit(model.mask_function)
        # allocation's array work, compiled (jax-md and eager vmap would run it op by op)
        self._contact_positions_in = jax.jit(jax.vmap(model.contact_positions, in_axes=(0, None)))
        self._remap_history = jax.jit(jax.vmap(partial(remap_history, n=model.n_contact)))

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
            max_steps=jnp.asarray(pr.max_steps, jnp.int32),
        )

    # neighbour lists -----------------------------------------------------------------------
    def _neighbor_fn(self, capacity_multiplier: float):
        """jax-md OrderedSparse list on fractional coordinates; the model's mask drops same-body pairs.
        One per multiplier: the list's update function is static data of the compiled chunk."""
        key = float(capacity_multiplier)
        if key not in self._neighbor_fns:
            self._neighbor_fns[key] = partition.neighbor_list(
                self.displacement,
                jnp.ones(3),
                self.r_cut,
                dr_threshold=0.0,
                capacity_multiplier=capacity_multiplier,
                fractional_coordinates=True,
                format=partition.NeighborListFormat.OrderedSparse,
                custom_mask_function=self.model.mask_function,
            )
        return self._neighbor_fns[key]

    def _update(self, nb: partition.NeighborList, s, box) -> partition.NeighborList:
        """jax-md's update of one lane's list, its slots in pair order (:func:`~jamjax.engine.contact.sort_pairs`):
        a job's trajectory then does not depend on the grid or capacity of the list it inherited."""
        new = nb.update(s, box=box)
        return dataclasses.replace(new, idx=sort_pairs(new.idx, self.model.n_contact))

    def _template(self, mult: float, position, cell, cell_cap, occupancy) -> partition.NeighborList:
        """A list of the given static layout whose next ``update`` rebuilds it from scratch: its reference
        positions are offset from ``position`` (the list's rebuild threshold is zero)."""
        n = position.shape[-2]
        key = (float(cell), float(mult))
        if cell_cap is not None and key not in self._cell_list_fns:
            # the cell-list function is static data of the compiled chunk: lists of one layout share
            # one object (a new one would retrace the chunk)
            self._cell_list_fns[key] = partition.cell_list(1.0, cell, mult)
        return partition.NeighborList(
            jnp.full(position.shape[:-2] + (2, occupancy), n, jnp.int32),
            jnp.asarray(np.mod(np.asarray(position) + 0.25, 1.0), self.dtype),
            partition.PartitionError(jnp.zeros(position.shape[:-2], jnp.uint8)),
            cell_cap,
            occupancy,
            partition.NeighborListFormat.OrderedSparse,
            cell,
            self._cell_list_fns.get(key) if cell_cap is not None else None,
            self._neighbor_fn(mult).update,
        )

    def _list_sizes(self, mult: float, position: np.ndarray, box: float) -> tuple:
        """``(cell size, cell capacity, pair capacity)`` that jax-md's ``allocate`` gives the fractional
        ``position`` in a cubic box of side ``box``, by its rules (capacities = counts x multiplier).
        jax-md allocates op by op, each op compiled anew for every shape; here the cells and pairs are
        counted in numpy (:func:`_close_pairs`)."""
        n = position.shape[0]
        dt = np.dtype(self.dtype).type
        cell = dt(self.r_cut) / dt(box)  # the cell side in fractional units, in the engine's dtype
        frac = np.mod(np.asarray(position, np.float64), 1.0)
        frac[frac >= 1.0] = 0.0  # -1e-17 wraps to 1.0 in floating point
        per_side = int(np.floor(dt(1.0) / cell)) if cell < 1.0 / 3.0 else 0  # 0: no cell list (a small box)
        i, j, filling = _close_pairs(frac, box, self.r_cut, per_side)
        if per_side:
            cell_cap = int(filling * mult)
            candidates = n * 27 * cell_cap
        else:
            cell_cap, candidates = None, n * n  # no cell list: every pair is a candidate
        if self._mask is not None and len(i):
            # the model's own mask, on jax-md's dense layout: row i lists its neighbours, n marks a gap
            rows, nbr = np.concatenate([i, j]), np.concatenate([j, i])
            order = np.argsort(rows, kind="stable")
            rows, nbr = rows[order], nbr[order]
            slot = np.arange(len(rows)) - np.searchsorted(rows, rows)
            dense = np.full((n, -(-(int(slot.max()) + 1) // 16) * 16), n, np.int32)  # few shapes to compile
            dense[rows, slot] = nbr
            n_pairs = int(np.sum(np.asarray(self._mask(jnp.asarray(dense))) < n)) // 2
        else:
            n_pairs = len(i)
        return cell, cell_cap, min(int(n_pairs * mult), candidates, n * (n - 1) // 2)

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
        mult = self.capacity_multiplier if capacity_multiplier is None else float(capacity_multiplier)
        b_alloc = jnp.full(3, box_alloc, self.dtype)
        with _quiet_jax_md():
            s_alloc = s_batch if dof_batch is None else np.asarray(self._contact_positions_in(dof_batch, b_alloc))

            def lists_from(sizes):
                # the capacities are static shapes of the compiled chunk: they are rounded up to a coarse
                # size and never shrink, so that another insertion (another realization, a refilled lane,
                # a worker's next job) fits the lists already compiled instead of compiling new ones
                cell = sizes[0][0]
                layout = (float(cell), box_alloc, mult)
                seen_occ, seen_cap = self._capacity_seen.get(layout, (0, 0))
                occ = max(_round_up(max(s[2] for s in sizes)), seen_occ)
                caps = [s[1] for s in sizes if s[1] is not None]
                cap = max([-(-c // 4) * 4 for c in caps] + [seen_cap]) if caps else None  # per-cell slots
                s, b = jnp.asarray(s_batch, self.dtype), jnp.asarray(box_batch, self.dtype)
                nbrs = self._lanes_update(self._template(mult, s_batch, cell, cap, occ), s, b)
                while cap is not None and np.any(np.asarray(nbrs.error.code) & _CELL_OVERFLOW):
                    cap += 4  # a sphere on a cell face, binned otherwise by jax-md's float rounding
                    nbrs = self._lanes_update(self._template(mult, s_batch, cell, cap, occ), s, b)
                self._capacity_seen[layout] = (occ, cap or 0)
                return nbrs

            # size the lists from the first lane, and size them from every lane only when another lane
            # does not fit them
            sizes = [self._list_sizes(mult, s_alloc[0], box_alloc)]
            if dof_batch is not None:
                sizes.append(self._list_sizes(mult, s_batch[0], box_alloc))
            nbrs = lists_from(sizes)
            if len(s_alloc) > 1 and bool(np.any(np.asarray(nbrs.error.code) & _OVERFLOW_BITS)):
                sizes += [self._list_sizes(mult, s, box_alloc) for s in s_alloc[1:]]
                if dof_batch is not None:
                    sizes += [self._list_sizes(mult, s, box_alloc) for s in s_batch[1:]]
                nbrs = lists_from(sizes)
        if bool(np.any(np.asarray(nbrs.error.code) & _OVERFLOW_BITS)):
            raise RuntimeError("neighbour list overflowed right after allocation (increase capacity_multiplier)")
        if hist is not None:
            hist = self._remap_history(old_idx, hist, nbrs.idx)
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
        return self._make_state(dof_batch, box_batch, params, reals, apart=True)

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

    def _make_state(
        self, dof_batch, box_batch, params: list[StepParams], reals: list[int], apart: bool = False
    ) -> JamState:
        """A state of these lanes; forces and pressures computed at once unless ``apart`` (a random
        insertion at rest with no body touching another: every force and pressure is exactly zero)."""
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
            volume=jnp.asarray(volume, self.dtype), job=jnp.arange(B, dtype=jnp.int32), overflow=jnp.zeros((), bool),
            rebuilds=jnp.zeros((), jnp.int32),
        )  # fmt: skip
        if apart:
            return self.placement.put(st, B)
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
        need_lane = jax.vmap(self._rebuild_needed)(s_c, st.s_ref, box, st.box_ref, P.skin)
        need = jnp.any(need_lane)

        def rebuild(args):
            # Under vmap a per-lane cond would become a select that rebuilds every lane at every step, so
            # the decision to run the update is batch-wide; but each lane keeps its own list until it needs
            # a new one, so no lane's trajectory depends on the others'.
            nbrs, hist, s_ref, box_ref = args
            new = jax.vmap(self._update)(nbrs, s_c, box)
            pick = partial(_lane_where, need_lane)
            if hist is not None:
                hist = pick(jax.vmap(partial(remap_history, n=m.n_contact))(nbrs.idx, hist, new.idx), hist)
            new = dataclasses.replace(
                new, idx=pick(new.idx, nbrs.idx),
                reference_position=pick(new.reference_position, nbrs.reference_position),
                error=jax.tree_util.tree_map(pick, new.error, nbrs.error),
            )  # fmt: skip
            return new, hist, pick(s_c, s_ref), pick(box, box_ref)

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
        keep = _finished(st)  # lanes that have jammed, run out of budget, or hold no job stay frozen
        if st.done.shape[0] == 1:
            return new  # one lane: the loop stops when it finishes

        def sel(a, b):
            return None if a is None else _lane_where(keep, b, a)

        # a frozen lane's neighbour list is rebuilt from frozen positions: no need to select it
        frozen = ("dof", "force", "hist", "box", "s_ref", "box_ref", "strain", "pressure", "ke", "contacts", "steps",
                  "done", "hold")  # fmt: skip
        return dataclasses.replace(
            new, **{k: jax.tree_util.tree_map(sel, getattr(new, k), getattr(st, k)) for k in frozen}
        )

    def _run_chunk(self, st: JamState, n_steps, stop_on_finish):
        self.compilations += 1  # runs when jit traces, i.e. once per compile
        fin0 = _finished(st)

        def cond(c):
            i, s = c
            fin = _finished(s)
            return (i < n_steps) & ~jnp.all(fin) & ~s.overflow & ~(stop_on_finish & jnp.any(fin & ~fin0))

        def body(c):
            i, s = c
            return i + 1, self._step(s)

        i, st = lax.while_loop(cond, body, (jnp.zeros((), jnp.int32), st))
        return st, i

    # driver ----------------------------------------------------------------------------------
    def _chunk(self, st: JamState, n: int, stop_on_finish: bool, mult: float):
        """One compiled chunk; an overflowing list is never continued: reallocate larger, remap, replay.
        Returns ``(state, increments run, capacity multiplier, reallocated)``."""
        new, ran = self._chunk_fn(st, jnp.asarray(n, jnp.int32), jnp.asarray(stop_on_finish))
        if not bool(new.overflow):
            return new, int(ran), mult, False
        mult *= 1.5
        s_c = jax.vmap(self.model.contact_positions)(st.dof, st.box)
        nbrs, hist = self.allocate(
            s_c, st.box, st.volume, hist=st.hist, old_idx=st.nbrs.idx, capacity_multiplier=mult, dof_batch=st.dof
        )
        st = self.placement.put(
            dataclasses.replace(st, nbrs=nbrs, hist=hist, s_ref=s_c, box_ref=st.box), st.box.shape[0]
        )
        return st, 0, mult, True

    def advance(
        self, st: JamState, increments: int, progress: bool = False, callback: Callable | None = None,
        history: dict | None = None,
    ) -> tuple[JamState, int, int]:  # fmt: skip
        """Run up to ``increments`` increments, or until every lane has jammed or spent its budget
        (``Protocol.max_steps`` increments per lane).

        A neighbour-list overflow is never continued: the list is reallocated larger, the history
        remapped and the chunk replayed. ``callback(k, state)`` is called after each chunk;
        ``history`` (a dict) collects a thinned record of phi, p/p* and KE/mass per lane.
        Returns ``(state, increments run, reallocations)``.
        """
        if not isinstance(increments, (int, np.integer)) or increments < 0:
            raise ValueError(f"increments must be an integer >= 0, got {increments!r}")
        k, reallocs, mult = 0, 0, self.capacity_multiplier
        with _Progress(int(increments), enabled=progress) as bar, _quiet_jax_md():
            while k < increments and not bool(jnp.all(_finished(st))):
                st, ran, mult, again = self._chunk(st, min(self.chunk, increments - k), False, mult)
                if again:
                    reallocs += 1
                    if reallocs > 20:
                        raise RuntimeError("neighbour list keeps overflowing after 20 reallocations")
                    continue
                k += ran
                rows = self._observe(st, history, range(st.box.shape[0]))
                bar.update(k, rows, int(np.sum(np.asarray(_finished(st)))), st.box.shape[0])
                if callback is not None:
                    callback(k, st)
        return st, k, reallocs

    def _observe(self, st: JamState, history: dict | None, lanes) -> tuple[float, float]:
        """Mean phi and p/p* of ``lanes`` (for the progress bar); appends a history row per lane's job."""
        phi = self.phi(st)
        pr = np.asarray(st.pressure, np.float64) / np.asarray(st.params.p_target, np.float64)[:, None]
        if history is not None:
            ke = np.asarray(st.ke, np.float64) / self._lane_mass(st)
            steps, jobs = np.asarray(st.steps), np.asarray(st.job)
            for b in lanes:
                h = history.setdefault(int(jobs[b]), {"steps": [], "phi": [], "p_over_target": [], "ke_per_mass": []})
                if h["steps"] and h["steps"][-1] == int(steps[b]):
                    continue  # frozen since the last row
                for key, val in (("steps", int(steps[b])), ("phi", float(phi[b])), ("p_over_target", pr[b].tolist()),
                                 ("ke_per_mass", float(ke[b]))):  # fmt: skip
                    h[key].append(val)
                if len(h["steps"]) > _HISTORY_MAX:
                    for key in h:
                        h[key] = h[key][::2]
        active = [b for b in lanes if np.asarray(st.job)[b] >= 0] or list(lanes)
        return float(np.mean(phi[active])), float(np.mean(pr[active]))

    def _lane_mass(self, st: JamState) -> np.ndarray:
        return np.array([self.model.total_mass(int(r)) for r in np.asarray(st.realization)])

    def lower(self, st: JamState, increments: int = 1):
        """The compiled chunk for ``st`` as a ``jax.stages.Lowered`` (``.compile().as_text()`` is its HLO):
        for inspecting what runs, e.g. how a batch is split over devices."""
        with _quiet_jax_md():
            return self._chunk_fn.lower(st, jnp.asarray(increments, jnp.int32), jnp.asarray(False))

    def phi(self, st: JamState) -> np.ndarray:
        """Packing fraction of each lane (eqn 9: solid volume over box volume)."""
        return np.asarray(st.volume, np.float64) / np.prod(np.asarray(st.box, np.float64), axis=1)

    def run(
        self, realizations: int = 1, seed: int = 0, progress: bool = False, state: JamState | None = None,
        callback: Callable | None = None, lanes: int | None = None,
    ) -> tuple[JamResult, JamState]:  # fmt: skip
        """Jam ``realizations`` insertions at the system's mu; ``(result, state)``.

        ``lanes`` (default: one per realization) is the batch size: with fewer lanes than realizations a
        lane that has finished takes the next pending realization (lane refill), so the batch stays full.
        ``state`` continues a state made by :meth:`init` or :meth:`state_from_arrays` instead.
        """
        if state is not None:
            t0 = time.perf_counter()
            history: dict = {}
            st, _, reallocs = self.advance(state, self.protocol.max_steps, progress, callback, history)
            results = self.results(st, time.perf_counter() - t0, reallocs, history=history, seed=seed)
        else:
            results, st = self.run_jobs([(None, r) for r in range(realizations)], seed, lanes, progress, callback)
        if len(results) != 1:
            raise ValueError("this state holds several frictions: use run_sweep / results")
        return results[0], st

    def run_sweep(
        self, mus: Sequence[float], realizations: int = 1, seed: int = 0, progress: bool = False,
        callback: Callable | None = None, lanes: int | None = None,
    ) -> tuple[list[JamResult], JamState]:  # fmt: skip
        """Jam ``realizations`` insertions at every friction of ``mus``; one result per mu, in order.

        Every mu starts from the same insertions (paired). ``lanes`` as in :meth:`run`.
        """
        mus = [float(m) for m in mus]
        if not mus:
            raise ValueError("mus: give at least one friction value")
        return self.run_jobs([(mu, r) for mu in mus for r in range(realizations)], seed, lanes, progress, callback)

    def run_jobs(
        self, jobs: Sequence[tuple[float | None, int]], seed: int = 0, lanes: int | None = None,
        progress: bool = False, callback: Callable | None = None, on_finish: Callable | None = None,
    ) -> tuple[list[JamResult], JamState]:  # fmt: skip
        """Jam every job ``(mu, realization)`` (``mu`` None: the system's) on ``lanes`` lanes with refill.

        A lane whose job has jammed or spent its budget (``Protocol.max_steps`` increments) takes the
        next pending job (a fresh insertion, its own parameters), so the cost is about the sum of the
        jobs' increments over the lanes, not the lanes times the slowest job. Each lane decides its
        own neighbour-list rebuilds and a refilled lane starts from exactly the state :meth:`init`
        makes, so a job's trajectory does not depend on which lane ran it, or when.
        ``on_finish(job_index, lane_state)`` receives each job's final state as a one-lane
        :class:`JamState` before its lane is refilled (to save packings a refill would overwrite).
        Returns one :class:`JamResult` per friction (in order of first appearance) and the final state.
        """
        jobs = self.check_jobs(jobs)
        B = len(jobs) if lanes is None else int(lanes)
        if not 1 <= B <= len(jobs):
            raise ValueError(f"lanes must be between 1 and the number of jobs ({len(jobs)}), got {lanes!r}")
        pending = list(range(B, len(jobs)))
        t0 = time.perf_counter()
        with _Progress(len(jobs), enabled=progress, unit="jobs") as bar:
            done = []

            def report(j, means=None):
                if j is not None:
                    done.append(j)
                bar.update(len(done), means, len(done), len(jobs))

            records, info, st = self.run_records(jobs, list(range(B)), lambda: pending.pop(0) if pending else None,
                                                 seed, report, callback, on_finish)  # fmt: skip
        wall = time.perf_counter() - t0
        return self._results_from_records([records[j] for j in range(len(jobs))], wall, seed, info), st

    def check_jobs(self, jobs: Sequence[tuple[float | None, int]]) -> list[tuple[float, int]]:
        """Jobs as ``(mu, realization)`` with mu filled in; refuses what this engine cannot run."""
        jobs = [(self.system.mu if mu is None else float(mu), int(r)) for mu, r in jobs]
        if not jobs:
            raise ValueError("no jobs to run")
        for mu, r in jobs:
            if r < 0 or (self.model.realizations is not None and r >= self.model.realizations):
                raise ValueError(f"realization {r} is out of range for this model")
            if not math.isfinite(mu) or mu < 0:
                raise ValueError(f"mu must be a finite number >= 0, got {mu!r}")
        return jobs

    def run_records(
        self, jobs: list[tuple[float, int]], first: list[int], next_job: Callable[[], int | None], seed: int = 0,
        report: Callable | None = None, callback: Callable | None = None, on_finish: Callable | None = None,
        keep: bool = False,
    ) -> tuple[dict[int, dict], dict, JamState]:  # fmt: skip
        """The refill loop behind :meth:`run_jobs`, with the job source open: lanes start with the job ids
        ``first`` and a finished lane asks ``next_job()`` for another (``None``: nothing left). This is
        how worker processes share one queue of jobs. ``report(job id)`` is called as each job finishes and
        ``report(None, (mean phi, mean p/p*))`` after each chunk; with ``keep`` each record holds the job's
        final :class:`Snapshot` under ``"snapshot"``. Returns ``({job id: record}, info, state)``."""
        B = len(first)
        st = self._jobs_state([jobs[j] for j in first], list(first), seed)
        records: dict[int, dict] = {}
        history: dict = {}
        k, reallocs, mult, running = 0, 0, self.capacity_multiplier, B
        more = True
        with _quiet_jax_md():
            while True:
                fin = np.asarray(_finished(st))
                jobs_now = np.asarray(st.job)
                for b in np.flatnonzero(fin & (jobs_now >= 0)):
                    j = int(jobs_now[b])
                    records[j] = self._lane_record(st, int(b))
                    records[j]["history"] = history.get(j)
                    if keep:
                        records[j]["snapshot"] = snapshot(st, int(b))
                    if on_finish is not None:
                        on_finish(j, lane_state(st, int(b)))
                    if report is not None:
                        report(j)
                    nxt = next_job() if more else None
                    if nxt is not None:
                        st, mult = self._refill(st, int(b), nxt, jobs[nxt], seed, mult)
                    else:
                        more = False
                        running -= 1
                        st = dataclasses.replace(st, job=st.job.at[int(b)].set(-1))
                if running == 0:
                    break
                st, ran, mult, again = self._chunk(st, self.chunk, more, mult)
                if again:
                    reallocs += 1
                    if reallocs > 20:
                        raise RuntimeError("neighbour list keeps overflowing after 20 reallocations")
                    continue
                k += ran
                means = self._observe(st, history, [b for b in range(B) if int(np.asarray(st.job)[b]) >= 0])
                if report is not None:
                    report(None, means)
                if callback is not None:
                    callback(k, st)
        info = dict(lanes=B, batch_steps=k, rebuilds=int(st.rebuilds), reallocations=reallocs,
                    compilations=self.compilations)  # fmt: skip
        return records, info, st

    def _jobs_state(self, jobs: list[tuple[float, int]], ids: list[int], seed: int) -> JamState:
        mus, reals = [mu for mu, _ in jobs], [r for _, r in jobs]
        if any(mu > 0 for mu in mus) and not self.effects.friction:
            raise ValueError(f"mu = {max(mus)} needs friction, but this engine was compiled without it (mu = 0 system)")
        self.placement.count(len(jobs))
        made = {r: self.model.insert(r, seed, self.protocol.phi_init) for r in sorted(set(reals))}
        dof_batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[made[r][0] for r in reals])
        box_batch = np.stack([made[r][1] for r in reals])
        params = [self.step_params(mu, r) for mu, r in jobs]
        st = self._make_state(dof_batch, box_batch, params, reals, apart=True)
        return dataclasses.replace(st, job=jnp.asarray(ids, jnp.int32))

    def _refill(self, st: JamState, b: int, job_id: int, job: tuple[float, int], seed: int, mult: float):
        """Lane ``b`` starts job ``job_id`` from the state :meth:`init` gives it, in the batch's list layout.

        When the fresh insertion does not fit the batch's lists (a cell fuller than any so far) every
        lane's list is reallocated larger, as after an overflow in a chunk. Returns ``(state, mult)``.
        """
        mu, r = job
        dof, box = self.model.insert(r, seed, self.protocol.phi_init)
        box = jnp.asarray(box, self.dtype)
        params = self.step_params(mu, r)
        s_c = self.model.contact_positions(dof, box)
        put = lambda a, v: a.at[b].set(v)  # noqa: E731
        lane = lambda a, v: jax.tree_util.tree_map(put, a, v)  # noqa: E731
        hist = None if st.hist is None else jnp.zeros_like(st.hist[b])
        st = dataclasses.replace(
            st, dof=lane(st.dof, dof), hist=None if hist is None else put(st.hist, hist), box=put(st.box, box),
            s_ref=put(st.s_ref, s_c), box_ref=put(st.box_ref, box),
            strain=put(st.strain, jnp.full(3, params.rate, self.dtype)), steps=put(st.steps, 0),
            done=put(st.done, False), hold=put(st.hold, False), params=lane(st.params, params),
            realization=put(st.realization, r), volume=put(st.volume, self.model.solid_volume(r)),
            job=put(st.job, job_id),
        )  # fmt: skip
        with _quiet_jax_md():
            nb = self._lane_update(jax.tree_util.tree_map(lambda x: x[b], st.nbrs), s_c, box)
            if int(nb.error.code) & _OVERFLOW_BITS:
                mult *= 1.5
                s_all = jax.vmap(self.model.contact_positions)(st.dof, st.box)
                nbrs, hist_all = self.allocate(
                    s_all, st.box, st.volume, hist=st.hist, old_idx=st.nbrs.idx, capacity_multiplier=mult,
                    dof_batch=st.dof,
                )  # fmt: skip
                st = dataclasses.replace(st, nbrs=nbrs, hist=hist_all, s_ref=s_all, box_ref=st.box)
                nb = jax.tree_util.tree_map(lambda x: x[b], nbrs)
            else:
                ref = put(st.nbrs.reference_position, nb.reference_position)
                nbrs = dataclasses.replace(st.nbrs, idx=put(st.nbrs.idx, nb.idx), reference_position=ref,
                                           error=lane(st.nbrs.error, nb.error))  # fmt: skip
                st = dataclasses.replace(st, nbrs=nbrs)
        hist = None if st.hist is None else st.hist[b]  # zeros, in the (possibly reallocated) list's layout
        f, _, p, ke, c = self._measure_one(dof, box, nb.idx, hist, params)
        st = dataclasses.replace(
            st, force=lane(st.force, f), pressure=put(st.pressure, p), ke=put(st.ke, ke), contacts=put(st.contacts, c)
        )
        return self.placement.put(st, st.box.shape[0]), mult

    def _lane_record(self, st: JamState, b: int) -> dict:
        """What a finished lane reports about its job (numpy, JSON-ready)."""
        pr = self.protocol
        r = int(np.asarray(st.realization)[b])
        phi = float(self.phi(st)[b])
        pressure = np.asarray(st.pressure[b], np.float64)
        ke = float(np.asarray(st.ke[b], np.float64)) / self.model.total_mass(r)
        done = bool(np.asarray(st.done)[b])
        if done:
            reason = "jammed"
        else:
            off = float(np.abs(pressure / pr.p_target - 1).max())
            why = []
            if off > pr.band:
                why.append(f"pressure off target by {100 * off:.1f}%")
            if ke > pr.ke_per_mass:
                why.append(f"KE/mass {ke:.2e} above stop {pr.ke_per_mass:.2e}")
            reason = f"not jammed: step budget {pr.max_steps} exhausted ({'; '.join(why) or 'stopped early'})"
        return dict(mu=float(np.asarray(st.params.contact.mu)[b]), realization=r, phi=phi, pressure=pressure.tolist(),
                    ke=ke, steps=int(np.asarray(st.steps)[b]), contacts=int(np.asarray(st.contacts)[b]),
                    converged=done, reason=reason, history=None, certificate=self.lane_certificate(st, b))  # fmt: skip

    def lane_certificate(self, st: JamState, b: int) -> dict | None:
        """The stability certificate of lane ``b`` (:func:`jamjax.mechanics.lane_certificate`), or None
        when this engine was built with ``certify=False``."""
        if not self.certify:
            return None
        from jamjax.mechanics.stability import lane_certificate

        return lane_certificate(self, st, b)

    def results(self, st: JamState, wall: float = 0.0, reallocs: int = 0, history: dict | None = None,
                seed: int | None = None) -> list[JamResult]:  # fmt: skip
        """One :class:`JamResult` per friction held by the lanes of ``st`` (as they stand)."""
        recs = [self._lane_record(st, b) for b in range(st.box.shape[0])]
        if history:
            for b, rec in enumerate(recs):
                rec["history"] = history.get(int(np.asarray(st.job)[b]))
        info = dict(lanes=len(recs), batch_steps=int(np.asarray(st.steps).max(initial=0)), rebuilds=int(st.rebuilds),
                    reallocations=reallocs)  # fmt: skip
        return self._results_from_records(recs, wall, seed, info)

    def _results_from_records(self, recs: list[dict], wall: float, seed, info: dict) -> list[JamResult]:
        engine = dict(
            kernel=self.kernel, dt=self.dt, contact_time=self.contact_time, gain=self.gain,
            n_contact=self.model.n_contact, n_bodies=self.model.n_bodies, effects=dataclasses.asdict(self.effects),
            devices=self.placement.describe(info["lanes"]), lanes=info["lanes"], batch_steps=info["batch_steps"],
            workers=info.get("workers", 1), compilations=info.get("compilations", self.compilations),
        )  # fmt: skip
        groups: dict[float, list[dict]] = {}
        for rec in recs:
            groups.setdefault(rec["mu"], []).append(rec)
        out = []
        for mu, rs in groups.items():
            hist = [r["history"] for r in rs]
            out.append(JamResult(
                phi_J=[r["phi"] for r in rs], pressure_over_E=[r["pressure"] for r in rs],
                ke_per_mass=[r["ke"] for r in rs], steps=[r["steps"] for r in rs],
                contacts_per_particle=[2.0 * r["contacts"] / self.model.n_bodies for r in rs],
                converged=[r["converged"] for r in rs], reason=[r["reason"] for r in rs], wall_s=wall,
                certificate=None if any(r.get("certificate") is None for r in rs) else [r["certificate"] for r in rs],
                rebuilds=info["rebuilds"], reallocations=info["reallocations"], mu=float(mu), seed=seed,
                realizations_index=[r["realization"] for r in rs],
                system=dataclasses.asdict(dataclasses.replace(self.system, mu=float(mu))),
                protocol=dataclasses.asdict(self.protocol), engine=engine, extra=self.model.result_extra(),
                history=None if all(h is None for h in hist) else {"realizations": hist},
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
        pair = self.pair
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


@dataclasses.dataclass
class Snapshot:
    """What a finished job leaves (numpy, picklable): its degrees of freedom, box and parameters, as
    one-lane arrays; enough to draw, export or restart the packing (``jamjax jam --xyz/--export-lammps``)
    and, with its tangential springs (``hist``, keyed by the neighbour-list slots ``idx``) and solid
    ``volume``, to save its mechanical state (:func:`jamjax.mechanics.packing_from_state`,
    ``jamjax jam --save-state``)."""

    dof: Any
    box: np.ndarray
    params: Any
    realization: np.ndarray
    job: np.ndarray
    hist: np.ndarray | None = None
    idx: np.ndarray | None = None
    volume: np.ndarray | None = None


def snapshot(st: JamState, b: int) -> Snapshot:
    """Lane ``b`` of ``st`` as a :class:`Snapshot`."""
    one = lambda x: np.asarray(x[b : b + 1])  # noqa: E731
    tree = partial(jax.tree_util.tree_map, one)
    return Snapshot(dof=tree(st.dof), box=one(st.box), params=tree(st.params), realization=one(st.realization),
                    job=one(st.job), hist=None if st.hist is None else one(st.hist), idx=one(st.nbrs.idx),
                    volume=one(st.volume))  # fmt: skip


def lane_state(st: JamState, b: int) -> JamState:
    """Lane ``b`` of ``st`` as a one-lane state (batch axis kept, length 1)."""
    one = jax.tree_util.tree_map(lambda x: x[b : b + 1], dataclasses.replace(st, overflow=None, rebuilds=None))
    return dataclasses.replace(one, overflow=st.overflow, rebuilds=st.rebuilds)


def _close_pairs(frac: np.ndarray, box: float, r_cut: float, per_side: int) -> tuple:
    """The pairs ``i < j`` of fractional positions ``frac`` closer than ``r_cut`` in a periodic cubic
    ``box``, and the fullest cell's count, on a grid of ``per_side`` cells a side (0: all pairs).

    A cell list in numpy, as jax-md's: scipy's k-d tree would do it, but importing ``scipy.spatial`` is
    a large part of the start-up of a process that jams.
    """
    n = len(frac)
    if per_side == 0:
        i, j = np.triu_indices(n, 1)
        filling = 0
    else:
        ijk = np.minimum((frac * per_side).astype(np.int64), per_side - 1)
        weights = np.array([1, per_side, per_side**2])
        h = ijk @ weights
        counts = np.bincount(h, minlength=per_side**3)
        filling = int(counts.max())
        order = np.argsort(h, kind="stable")
        slot = np.arange(n) - (np.cumsum(counts) - counts)[h[order]]
        table = np.full((per_side**3, filling), -1, np.int64)
        table[h[order], slot] = order  # the particles of each cell, -1 pads
        cells = np.stack(np.unravel_index(np.arange(per_side**3), (per_side,) * 3, order="F"), axis=1)
        found_i, found_j = [], []
        for shift in np.ndindex(3, 3, 3):
            other = table[np.mod(cells + np.asarray(shift) - 1, per_side) @ weights]
            a, b = np.broadcast_arrays(table[:, :, None], other[:, None, :])
            keep = (a >= 0) & (a < b)  # b > a >= 0: a real pair, each once
            found_i.append(a[keep])
            found_j.append(b[keep])
        i, j = np.concatenate(found_i), np.concatenate(found_j)
    d = frac[i] - frac[j]
    d -= np.round(d)
    close = np.einsum("ij,ij->i", d, d) * box**2 < r_cut**2
    return i[close], j[close], filling


def _round_up(n: int) -> int:
    """``n`` rounded up to a multiple of a sixteenth of the power of two below it (at most 12.5 % more)."""
    step = max(1, 2 ** (int(n).bit_length() - 1) // 16)
    return -(-int(n) // step) * step


def _lane_where(mask, a, b):
    """``a`` on the lanes where ``mask`` (B,) holds, ``b`` elsewhere (any trailing shape)."""
    return jnp.where(mask.reshape((-1,) + (1,) * (jnp.ndim(a) - 1)), a, b)


def _finished(st: JamState):
    """(B,) lanes that are done for now: jammed, out of budget, or holding no job."""
    return st.done | (st.steps >= st.params.max_steps) | (st.job < 0)


class _Progress:
    """A rich progress bar on stderr (a no-op when disabled): increments (``unit="steps"``) or finished
    jobs (``unit="jobs"``, with the time remaining), and the mean phi and p/p* of the running lanes."""

    def __init__(self, total: int, enabled: bool, unit: str = "steps"):
        self.enabled = enabled
        if enabled:
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            from jamjax._progress import progress_bar

            count = MofNCompleteColumn() if unit == "jobs" else TextColumn("step {task.completed:,}")
            cols = [TextColumn("[bold]jamming"), BarColumn(), count, TextColumn("phi {task.fields[phi]}"),
                    TextColumn("p/p* {task.fields[pr]}"), TextColumn("jammed {task.fields[done]}"),
                    TimeElapsedColumn()]  # fmt: skip
            if unit == "jobs":
                cols.append(TimeRemainingColumn())
            self.p = progress_bar(*cols, transient=False)
            self.total = total

    def __enter__(self):
        if self.enabled:
            self.p.__enter__()
            self.task = self.p.add_task("jam", total=self.total, phi="–", pr="–", done="0")  # – until reported
        return self

    def update(self, completed, means, ndone, nb):
        if self.enabled:
            fields = {} if means is None else {"phi": f"{means[0]:.4f}", "pr": f"{means[1]:.3f}"}
            self.p.update(self.task, completed=completed, done=f"{ndone}/{nb}", **fields)

    def __exit__(self, *a):
        if self.enabled:
            self.p.__exit__(*a)


def run_jobs_on(
    factory: Callable[[], Engine], jobs: Sequence[tuple[float | None, int]], seed: int = 0, lanes: int | None = None,
    workers: int | None = None, progress: bool = False, engine: Engine | None = None, snapshots: list | None = None,
    pool=None,
) -> list[JamResult]:  # fmt: skip
    """Jobs ``(mu, realization)`` on ``workers`` processes (default :func:`~jamjax.engine.parallel.default_workers`:
    every core on CPU), each building its engine with ``factory()`` and running ``lanes`` lanes with
    refill (default: all its jobs at once with one worker, one lane per worker otherwise). One
    :class:`JamResult` per mu. ``engine`` (default ``factory()``) describes the results; a list given as
    ``snapshots`` receives each job's final :class:`Snapshot`, in job order. A
    :class:`~jamjax.engine.parallel.WorkerPool` given as ``pool`` runs them (its workers keep their
    compiled engines from one call to the next: a closed loop over mu compiles once per worker)."""
    from .parallel import default_workers, run_parallel

    engine = factory() if engine is None else engine
    jobs = engine.check_jobs(jobs)
    workers = (pool.workers if pool is not None else default_workers(len(jobs))) if workers is None else int(workers)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    keep = snapshots is not None
    if pool is None and (workers == 1 or len(jobs) == 1):
        snaps: dict = {}
        collect = (lambda j, one: snaps.__setitem__(j, snapshot(one, 0))) if keep else None
        results, _ = engine.run_jobs(jobs, seed, lanes, progress, on_finish=collect)
        if keep:
            snapshots.extend(snaps[j] for j in range(len(jobs)))
        return results
    per = 1 if lanes is None else int(lanes)
    with _Progress(len(jobs), enabled=progress, unit="jobs") as bar:
        tick = lambda n, means=None: bar.update(n, means, n, len(jobs))  # noqa: E731
        if pool is not None:
            records, info, wall = pool.run(jobs, seed, per, tick, keep)
        else:
            records, info, wall = run_parallel(factory, jobs, seed, min(workers, len(jobs)), per, tick, keep=keep)
    if keep:
        snapshots.extend(records[j].pop("snapshot") for j in range(len(jobs)))
    return engine._results_from_records([records[j] for j in range(len(jobs))], wall, seed, info)


def jam_function(factory: Callable[[], Engine], R: int, seed: int = 0, progress: bool = False, workers: int = 1,
                 description: str = "", pool_factory: Callable | None = None):  # fmt: skip
    """``f(mu) -> JamResult``: ``R`` realizations (the same insertions every call) at friction ``mu`` on
    ``factory``'s engine, compiled once: here, or on a worker pool started at the first call whose
    workers keep their engines (``f.close()`` stops it). ``f.engine`` is this process's engine.
    ``pool_factory(factory)`` builds that pool instead of a
    :class:`~jamjax.engine.parallel.WorkerPool` of ``workers`` processes (e.g.
    :class:`jamjax.workflows.executors.ExecutorPool`, the jobs as tasks of a Dask cluster)."""
    eng = factory()
    pool = None

    def f(mu: float) -> JamResult:
        nonlocal pool
        jobs = [(float(mu), r) for r in range(R)]
        if pool is None and pool_factory is not None:
            pool = pool_factory(factory)
        elif workers > 1 and pool is None:
            from .parallel import WorkerPool

            pool = WorkerPool(factory, min(workers, R))
        n = pool.workers if pool is not None else workers
        return run_jobs_on(factory, jobs, seed, workers=n, progress=progress, engine=eng, pool=pool)[0]

    def close() -> None:
        if pool is not None:
            pool.close()

    f.engine, f.close, f.description = eng, close, description  # type: ignore[attr-defined]
    return f


def jam(
    system: System | None = None, protocol: Protocol | None = None, realizations: int = 2, seed: int = 0,
    progress: bool = False, lanes: int | None = None, workers: int | None = None, **engine_kw,
) -> JamResult:  # fmt: skip
    """Compress ``realizations`` random dilute packings of ``system`` to jamming.

    ``jam()`` with no arguments is ``jamjax jam``: :class:`System` and :meth:`Protocol.default`. The
    realizations run on ``workers`` processes (default: every core on CPU) with ``lanes`` lanes each
    and lane refill (:func:`run_jobs_on`); ``workers=1`` runs them in this process, as one vmapped,
    compiled call unless ``lanes`` is smaller.
    """
    factory = partial(Engine, System() if system is None else system, protocol, **engine_kw)
    return run_jobs_on(factory, [(None, r) for r in range(realizations)], seed, lanes, workers, progress)[0]


def jam_sweep(
    system: System | None = None, mus: Sequence[float] = (0.0, 0.2), protocol: Protocol | None = None,
    realizations: int = 2, seed: int = 0, progress: bool = False, lanes: int | None = None,
    workers: int | None = None, **engine_kw,
) -> list[JamResult]:  # fmt: skip
    """Jam the same ``realizations`` insertions at every friction of ``mus``; one :class:`JamResult` per mu,
    in the order given. With ``workers=1`` the jobs (frictions x realizations) run as one vmapped,
    compiled call (or on ``lanes`` lanes with refill); otherwise they spread over worker processes
    as in :func:`jam`.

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
    factory = partial(Engine, structure, protocol, **engine_kw)
    return run_jobs_on(factory, [(mu, r) for mu in mus for r in range(realizations)], seed, lanes, workers, progress)
