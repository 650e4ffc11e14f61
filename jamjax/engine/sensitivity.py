"""Short-horizon sensitivities: gradients through K increments of the engine.

The paper's observables (phi_J at the KE stop, Section 5) come out of a compression that ends with a
discrete decision, so they are not differentiable functions of the contact coefficients for one
realization (docs/engine.md, "Gradients"). What is differentiable is a *horizon*: K increments of the
engine's velocity-Verlet step (eqns (1)-(2) through the pair kernel) from a given state, at an
imposed strain per increment instead of the pressure controller, with the neighbour list held fixed.
:func:`horizon_sensitivity` returns an observable at the end of the horizon (by default the per-axis pressure,
Section 5's virial plus kinetic term) and its derivatives with respect to the contact coefficients
(``kn``, ``kt``, ``gamma_n``, ``gamma_t``, ``mu``) and the strain; :func:`rollout` runs the same
horizon without derivatives (for finite differences and inspection).

How: the increments are :meth:`jamjax.engine.engine.Engine.increment` in a ``lax.scan`` whose body is
wrapped in ``jax.checkpoint``, so reverse mode keeps one carry per increment and recomputes each
increment's interior on the way back (memory linear in K, a few lane states each). Either pair kernel
differentiates: the native kernel's derivative is the pure-JAX law's (:mod:`jamjax.engine.native`).

Limits, checked or stated:

* The list is fixed, so the motion over the horizon must stay within the neighbour-list skin (the
  engine's own rebuild criterion, twice the largest displacement since the list was built plus the
  strain times the cutoff). It is tracked at every increment and the call refuses, after the run,
  when it was exceeded.
* The first half kick uses the state's stored force (computed by the engine before the call), so the
  coefficients act from the first force evaluation of the horizon on: the derivative is that of the
  engine's own continuation of the state.
* A frictional trajectory is chaotic and piecewise smooth (contacts open and close, springs hit the
  Coulomb cap): the derivative is exact for the trajectory taken, but it predicts finite changes only
  over horizons short enough that no such event happens between the perturbed trajectories.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._jaxmd import dataclasses as jdc
from .contact import ContactParams

__all__ = ["LaneState", "Sensitivity", "horizon_sensitivity", "rollout", "with_fresh_list", "WRT"]

#: What :func:`horizon_sensitivity` differentiates with respect to: the contact coefficients and the strain.
WRT = ("kn", "kt", "gamma_n", "gamma_t", "mu", "strain")


@jdc.dataclass
class LaneState:
    """One lane at the end of a horizon (no batch axis); what an ``observable`` receives."""

    dof: Any  #: the model's degrees of freedom (spheres: ``s`` fractional, ``v``, ``w``)
    force: Any  #: generalised forces at the final positions
    hist: jnp.ndarray | None  #: (M, 3) tangential springs (None without friction)
    box: jnp.ndarray  #: (3,) box side lengths
    pressure: jnp.ndarray  #: (3,) per-axis pressure / E (contact virial + kinetic)
    ke: jnp.ndarray  #: kinetic energy
    contacts: jnp.ndarray  #: touching pairs


@dataclasses.dataclass(frozen=True)
class Sensitivity:
    """An observable at the end of a horizon and its derivatives (numpy arrays).

    ``grad[name]`` has the shape ``value.shape + shape(name)``: for the default per-axis pressure and
    a scalar strain, ``grad["mu"][a]`` is ``d p_a / d mu`` and ``grad["strain"][a]`` is
    ``d p_a / d strain``; a per-axis strain (3,) gives ``grad["strain"][a, b] = d p_a / d strain_b``.
    """

    value: np.ndarray  #: the observable at the end of the horizon
    grad: dict[str, np.ndarray]  #: derivatives with respect to each name of :data:`WRT`
    increments: int  #: K
    motion: float  #: largest (2 x displacement since the list was built + strain x cutoff) seen
    skin: float  #: the neighbour-list skin ``motion`` is held to
    contacts: tuple[int, int]  #: touching pairs at the start and at the end
    final: LaneState  #: the state at the end of the horizon


def _lane(state, lane: int):
    """One lane of a batched :class:`~jamjax.engine.engine.JamState`: the pieces a horizon needs, and its
    number of touching pairs."""
    B = int(np.shape(state.box)[0])
    if not isinstance(lane, (int, np.integer)) or not 0 <= lane < B:
        raise ValueError(f"lane must be an integer in [0, {B}), got {lane!r}")
    if bool(state.overflow):
        raise ValueError("the state's neighbour list overflowed: advance it (Engine.advance reallocates) first")
    take = lambda x: None if x is None else x[lane]  # noqa: E731
    pick = partial(jax.tree_util.tree_map, take)
    return dict(
        dof=pick(state.dof),
        force=pick(state.force),
        hist=take(state.hist),
        box=state.box[lane],
        idx=state.nbrs.idx[lane],
        s_ref=state.s_ref[lane],
        box_ref=state.box_ref[lane],
        params=pick(state.params),
    ), int(state.contacts[lane])


def _check(engine, state, increments, strain):
    from .engine import Engine

    if not isinstance(engine, Engine):
        raise TypeError(f"engine must be a jamjax Engine, got {type(engine).__name__}")
    if not isinstance(increments, (int, np.integer)) or isinstance(increments, bool) or increments < 1:
        raise ValueError(f"increments must be an integer >= 1, got {increments!r}")
    n = engine.model.n_contact
    s_c = jax.vmap(engine.model.contact_positions)(state.dof, state.box)
    if s_c.shape[1:] != (n, 3):
        raise ValueError(f"the state holds {s_c.shape[1]} contact spheres, this engine's model {n}: another engine?")
    e = np.asarray(strain, np.float64)
    if e.shape not in ((), (3,)) or not np.all(np.isfinite(e)):
        raise ValueError(f"strain must be one finite number or three (per axis), got {strain!r}")
    if np.any(np.abs(e) >= 0.1):
        raise ValueError(f"strain is per increment and must be small (|strain| < 0.1), got {strain!r}")


def _horizon(engine, start, contact: ContactParams, strain, increments: int, checkpoint: bool = True):
    """``(LaneState, motion)`` after ``increments`` increments: traceable in ``contact`` and ``strain``."""
    model, r_cut = engine.model, engine.r_cut
    P = dataclasses.replace(start["params"], contact=contact)
    idx, s_ref, box_ref = start["idx"], start["s_ref"], start["box_ref"]

    def motion(dof, box):
        # the engine's rebuild criterion, measured and never differentiated
        dof, box = lax.stop_gradient((dof, box))
        ds = model.contact_positions(dof, box) - s_ref
        ds = ds - jnp.round(ds)
        u = jnp.sqrt(jnp.max(jnp.sum((ds * box) ** 2, axis=-1)))
        return 2.0 * u + jnp.max(jnp.abs(box / box_ref - 1.0)) * r_cut

    def step(carry, _):
        dof, force, hist, box, _p, _ke, _c, worst = carry
        dof, force, hist, box, p, ke, c = engine.increment(dof, force, box, idx, hist, P, strain)
        return (dof, force, hist, box, p, ke, c, jnp.maximum(worst, motion(dof, box))), None

    body = jax.checkpoint(step) if checkpoint else step
    dtype = start["box"].dtype
    zero = jnp.zeros((), dtype)
    carry = (start["dof"], start["force"], start["hist"], start["box"], jnp.zeros(3, dtype), zero,
             jnp.zeros((), jnp.int32), motion(start["dof"], start["box"]))  # fmt: skip
    (dof, force, hist, box, p, ke, c, worst), _ = lax.scan(body, carry, None, length=increments)
    return LaneState(dof=dof, force=force, hist=hist, box=box, pressure=p, ke=ke, contacts=c), worst


def _pressure(final: LaneState):
    return final.pressure


@partial(jax.jit, static_argnames=("engine", "increments", "observable", "mode"))
def _value_and_grad(engine, start, theta, increments, observable, mode):
    def f(theta):
        contact = ContactParams(**{k: theta[k] for k in WRT if k != "strain"})
        final, worst = _horizon(engine, start, contact, theta["strain"], increments)
        value = jnp.asarray(observable(final))
        return value, (value, final, worst)

    jac = jax.jacrev if mode == "reverse" else jax.jacfwd
    grad, (value, final, worst) = jac(f, has_aux=True)(theta)
    return value, grad, final, worst


@partial(jax.jit, static_argnames=("engine", "increments"))
def _run(engine, start, contact, strain, increments):
    return _horizon(engine, start, contact, strain, increments, checkpoint=False)


def _refuse_if_stale(engine, worst, skin, increments, strain):
    worst, skin = float(worst), float(skin)
    if not math.isfinite(worst) or worst > skin:
        raise ValueError(
            f"over {increments} increments at strain {np.asarray(strain).tolist()} the motion since the neighbour "
            f"list was built (2 x largest displacement + strain x cutoff = {worst:.4g}) exceeded the skin "
            f"({skin:.4g}): the fixed list may miss contacts, so the result would be wrong. Use fewer increments "
            "or a smaller strain, or start from a state whose list was just rebuilt (Engine.advance)"
        )


def _contact_point(start, contact: ContactParams | None, dtype) -> ContactParams:
    c = start["params"].contact if contact is None else contact
    if not isinstance(c, ContactParams):
        raise TypeError(f"contact must be a ContactParams, got {type(c).__name__}")
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), c)


def rollout(
    engine, state, increments: int, strain=0.0, *, lane: int = 0, contact: ContactParams | None = None
) -> tuple[LaneState, float]:
    """Run the horizon of :func:`horizon_sensitivity` without derivatives: ``(final LaneState, motion)``.

    The same increments, list and start as :func:`horizon_sensitivity` (so finite differences of an observable
    of ``rollout`` check its gradients on the same trajectory); ``contact`` replaces the lane's
    coefficients. Refuses, like :func:`horizon_sensitivity`, when the motion exceeded the skin.
    """
    _check(engine, state, increments, strain)
    start, _ = _lane(state, lane)
    dtype = start["box"].dtype
    final, worst = _run(engine, start, _contact_point(start, contact, dtype), jnp.asarray(strain, dtype),
                        int(increments))  # fmt: skip
    _refuse_if_stale(engine, worst, start["params"].skin, increments, strain)
    return final, float(worst)


def horizon_sensitivity(
    engine,
    state,
    increments: int,
    strain=0.0,
    *,
    lane: int = 0,
    contact: ContactParams | None = None,
    observable: Callable[[LaneState], Any] | None = None,
    mode: str = "reverse",
) -> Sensitivity:
    """An observable after ``increments`` engine increments from ``state`` and its derivatives.

    Parameters
    ----------
    engine, state:
        The :class:`~jamjax.engine.engine.Engine` and a :class:`~jamjax.engine.engine.JamState` it made
        (e.g. a jammed packing from :meth:`~jamjax.engine.engine.Engine.run`); ``lane`` picks the lane.
    increments:
        K, the horizon (compiled in: each K compiles once per engine and observable).
    strain:
        Imposed strain per increment, one value or three (per axis); > 0 compresses, 0 holds the box.
        It replaces the pressure controller for the horizon and is differentiated.
    contact:
        The contact coefficients at which to differentiate (default: the lane's own).
    observable:
        ``observable(final: LaneState) -> array``, traceable with ``jax.numpy``; default the final
        per-axis pressure / E.
    mode:
        ``"reverse"`` (``jax.jacrev``: one backward pass per output component, memory bounded by the
        checkpointed scan) or ``"forward"`` (``jax.jacfwd``: one tangent per input, no stored carries).

    Returns a :class:`Sensitivity`: the value, ``grad`` with respect to ``kn``, ``kt``, ``gamma_n``,
    ``gamma_t``, ``mu`` and ``strain``, and the motion against the skin. Raises ``ValueError`` when the
    motion over the horizon exceeded the skin (the fixed list may have missed contacts).
    Meaningful over short horizons only: see the module docstring and docs/engine.md ("Gradients").
    """
    if mode not in ("reverse", "forward"):
        raise ValueError(f"mode must be 'reverse' or 'forward', got {mode!r}")
    if observable is not None and not callable(observable):
        raise TypeError(f"observable must be a function of the final LaneState, got {type(observable).__name__}")
    _check(engine, state, increments, strain)
    start, contacts = _lane(state, lane)
    dtype = start["box"].dtype
    point = _contact_point(start, contact, dtype)
    theta = {k: getattr(point, k) for k in WRT if k != "strain"}
    theta["strain"] = jnp.asarray(strain, dtype)
    value, grad, final, worst = _value_and_grad(
        engine, start, theta, int(increments), _pressure if observable is None else observable, mode
    )
    _refuse_if_stale(engine, worst, start["params"].skin, increments, strain)
    return Sensitivity(
        value=np.asarray(value),
        grad={k: np.asarray(grad[k]) for k in WRT},
        increments=int(increments),
        motion=float(worst),
        skin=float(start["params"].skin),
        contacts=(contacts, int(final.contacts)),
        final=final,
    )


def with_fresh_list(engine, state):
    """``state`` with every lane's neighbour list rebuilt at its current positions (and the springs
    carried over), so that a horizon starts with the whole skin: a packing's list was built whenever
    the engine last needed it, and part of the skin may already be used up."""
    s_c = jax.vmap(engine.model.contact_positions)(state.dof, state.box)
    nbrs, hist = engine.allocate(s_c, state.box, state.volume, hist=state.hist, old_idx=state.nbrs.idx,
                                 dof_batch=state.dof)  # fmt: skip
    return dataclasses.replace(state, nbrs=nbrs, hist=hist, s_ref=s_c, box_ref=state.box)
