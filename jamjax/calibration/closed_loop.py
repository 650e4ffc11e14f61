"""The closed loop of Section 7: jam at a friction, compare phi_J with the target, refine mu.

A *jam function* ``f(mu)`` returns the simulated phi_J at friction ``mu`` (a float, a
:class:`~jamjax.engine.JamResult` or a :class:`JamOutcome`). :func:`sphere_jam_function` and
:func:`jamjax.grains.library_jam_function` build one from the engine for spheres and for grain libraries
(one compile serves every mu);
:func:`verify` jams at the mu that eqn (13) gave (:func:`jamjax.calibration.calibrate`) and, with
``iterate=True``, :func:`closed_loop` refines it by a safeguarded secant until the simulated phi_J is
within a tolerance of the target.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from jamjax._io import jsonable

if TYPE_CHECKING:
    from jamjax.calibration.eqn13 import Calibration

__all__ = [
    "JamOutcome",
    "as_outcome",
    "JamFunction",
    "sphere_jam_function",
    "ClosedLoopResult",
    "closed_loop",
    "verify",
]


@dataclass
class JamOutcome:
    """phi_J measured by one simulator call at one mu (what :func:`closed_loop` needs from a jam function).

    Attributes
    ----------
    phi : float
        Mean phi_J over the converged realizations.
    phi_std : float or None
        Sample std over those realizations (None for a single one or when the simulator gives no spread).
    n_converged, n_total : int
        Realizations that jammed, and realizations run.
    details : dict
        Whatever the simulator reports (e.g. ``JamResult.to_dict()``), passed through to the report.
    """

    phi: float
    phi_std: float | None = None
    n_converged: int = 1
    n_total: int = 1
    details: dict = field(default_factory=dict)


def as_outcome(x, mu: float = float("nan")) -> JamOutcome:
    """Normalise a jam function's return value to a :class:`JamOutcome`.

    Accepts a :class:`JamOutcome`, a number (phi_J), a mapping with ``phi_J`` (list or number) and optional
    ``converged``, or an object with ``.phi_J`` and ``.converged`` attributes (the engine's ``JamResult``).
    Realizations that did not converge are left out of the mean.

    Raises
    ------
    ValueError
        Non-numeric or non-finite phi_J, or no realization converged.
    """
    if isinstance(x, JamOutcome):
        out = x
    elif isinstance(x, (int, float, np.floating, np.integer)) and not isinstance(x, bool):
        out = JamOutcome(float(x))
    else:
        if isinstance(x, Mapping):
            phis, conv, det = x.get("phi_J"), x.get("converged"), dict(x)
        elif hasattr(x, "phi_J"):
            phis, conv = x.phi_J, getattr(x, "converged", None)
            det = x.to_dict() if hasattr(x, "to_dict") else {}
        else:
            raise ValueError(f"jam function at mu = {mu:g} returned {type(x).__name__}, not phi_J / JamResult")
        try:
            phis = np.atleast_1d(np.asarray(phis, dtype=float))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"jam function at mu = {mu:g} returned a non-numeric phi_J {phis!r}") from exc
        conv = np.ones(phis.shape, bool) if conv is None else np.atleast_1d(np.asarray(conv, dtype=bool))
        if conv.shape != phis.shape:
            raise ValueError(f"phi_J and converged have different shapes {phis.shape}, {conv.shape}")
        good = phis[conv]
        if good.size == 0:
            raise ValueError(f"no realization jammed at mu = {mu:g} ({phis.size} run): cannot measure phi_J")
        out = JamOutcome(
            float(good.mean()),
            float(good.std(ddof=1)) if good.size > 1 else None,
            int(good.size),
            int(phis.size),
            jsonable(det),
        )
    if not math.isfinite(out.phi):
        raise ValueError(f"jam function at mu = {mu:g} returned a non-finite phi_J {out.phi}")
    return out


JamFunction = Callable[[float], object]
"""A jam function maps mu to phi_J: a float, a ``JamResult``-like object or a :class:`JamOutcome`."""


def sphere_jam_function(
    n: int = 200,
    realizations: int = 2,
    seed: int = 0,
    protocol=None,
    progress: bool = False,
    workers: int | None = None,
    **system_kw,
) -> JamFunction:
    """Jam function for monodisperse frictional spheres: ``f(mu) -> JamResult``.

    One engine (``System(n, **system_kw)`` under ``protocol``, default :meth:`Protocol.default
    <jamjax.engine.Protocol.default>`) is compiled once and serves every mu. Every call jams the same
    insertions (seeds ``[seed, r]``: common random numbers), so differences between iterations come
    from mu, not from the start. :func:`as_outcome` averages the converged realizations. The grain
    counterpart is :func:`jamjax.grains.library_jam_function`; :func:`closed_loop` and ``jamjax
    calibrate --verify`` take either, or any callable ``mu -> phi_J``.
    """
    if not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an integer >= 2, got {n!r}")
    if not isinstance(realizations, (int, np.integer)) or realizations < 1:
        raise ValueError(f"realizations must be an integer >= 1, got {realizations!r}")
    from functools import partial

    from jamjax.engine import Engine, System
    from jamjax.engine.engine import jam_function
    from jamjax.engine.parallel import default_workers

    factory = partial(Engine, System(n=int(n), mu=1.0, **system_kw), protocol)  # friction compiled in; mu per call
    w = workers if workers is not None else default_workers(int(realizations))
    return jam_function(factory, int(realizations), int(seed), progress, w,
                         f"monodisperse spheres, n = {n}, {realizations} realizations, seed {seed}")  # fmt: skip


@dataclass
class ClosedLoopResult:
    """Outcome of :func:`closed_loop`.

    Attributes
    ----------
    mu, phi : float
        Best evaluated friction and its simulated phi_J (smallest |phi - target| seen).
    converged : bool
        |phi - target| <= tol.
    target, tol : float
    iterations : list of dict
        Every simulator call: ``iteration``, ``mu``, ``phi``, ``phi_std``, ``n_converged``, ``n_total``,
        ``residual`` (phi - target), ``step`` (how mu was chosen: start, secant, bisection, clipped).
    message : str
        Why the loop stopped.
    warnings : list of str
    """

    mu: float
    phi: float
    converged: bool
    target: float
    tol: float
    iterations: list
    message: str
    warnings: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return jsonable(asdict(self))


def closed_loop(
    simulate_phi: JamFunction,
    target: float,
    mu0: float,
    tol: float = 2e-3,
    mu1: float | None = None,
    max_iter: int = 12,
    mu_max: float = 10.0,
    callback: Callable[[dict], None] | None = None,
) -> ClosedLoopResult:
    """Refine mu against a simulator: safeguarded secant on f(mu) = phi_sim(mu) - target.

    Plain secant steps; once two evaluations bracket the target (opposite signs of f), any step that
    leaves the bracket is replaced by bisection, so for a monotone phi(mu) the loop cannot diverge.
    Iterates are clipped to [0, mu_max]; if the clipped point was already evaluated, the target lies
    beyond that end and the loop stops (unreachable over [0, mu_max]).

    Typical use: ``mu0`` from :func:`calibrate` (eqn 13), ``simulate_phi`` from
    :func:`sphere_jam_function`. Choose ``tol`` at or above the simulator's realization scatter (the paper's
    standard deviations are 0.001-0.018): chasing noise below that does not converge. A warning is added
    when the standard error of a simulated mean exceeds ``tol``.

    Parameters
    ----------
    simulate_phi : callable float -> phi_J (float, JamResult-like or :class:`JamOutcome`)
    target : float in (0, 1)
    mu0 : float in [0, mu_max]
    tol : float > 0
    mu1 : float, optional
        Second point; default ``mu0 + max(0.05, 0.25 mu0)`` (or below mu0 if that exceeds mu_max).
    max_iter : int >= 2
        Maximum number of simulator calls.
    mu_max : float > 0
    callback : callable(dict), optional
        Called with each iteration record as soon as it is measured (for progress output).

    Returns
    -------
    ClosedLoopResult

    Raises
    ------
    ValueError
        Bad arguments, or the simulator returning a non-finite value / no converged realization.
    """
    if not callable(simulate_phi):
        raise ValueError("simulate_phi must be a callable mu -> phi_J")
    for nme, v in (("target", target), ("mu0", mu0), ("tol", tol), ("mu_max", mu_max)):
        if isinstance(v, bool) or not (isinstance(v, (int, float, np.floating)) and math.isfinite(v)):
            raise ValueError(f"{nme} must be a finite number, got {v!r}")
    if not 0 < target < 1:
        raise ValueError(f"target must lie in (0, 1), got {target}")
    if tol <= 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    if mu_max <= 0:
        raise ValueError(f"mu_max must be > 0, got {mu_max}")
    if not 0 <= mu0 <= mu_max:
        raise ValueError(f"mu0 must lie in [0, mu_max = {mu_max}], got {mu0}")
    if int(max_iter) != max_iter or max_iter < 2:
        raise ValueError(f"max_iter must be an integer >= 2, got {max_iter}")
    if mu1 is None:
        mu1 = mu0 + max(0.05, 0.25 * mu0)
        if mu1 > mu_max:
            mu1 = max(mu0 - max(0.05, 0.25 * mu0), 0.0)
    if not (isinstance(mu1, (int, float, np.floating)) and math.isfinite(mu1) and 0 <= mu1 <= mu_max) or mu1 == mu0:
        raise ValueError(f"mu1 must be a finite number in [0, {mu_max}] different from mu0, got {mu1}")

    its: list[dict] = []
    warns: list[str] = []

    def evaluate(mu: float, step: str) -> float:
        o = as_outcome(simulate_phi(float(mu)), float(mu))
        rec = {
            "iteration": len(its),
            "mu": float(mu),
            "phi": o.phi,
            "phi_std": o.phi_std,
            "n_converged": o.n_converged,
            "n_total": o.n_total,
            "residual": o.phi - target,
            "step": step,
        }
        its.append(rec)
        if o.phi_std is not None and o.phi_std / math.sqrt(o.n_converged) > tol and not warns:
            warns.append(
                f"standard error of simulated phi_J ({o.phi_std / math.sqrt(o.n_converged):.2g} at "
                f"mu = {mu:g}) exceeds tol = {tol:g}: use more realizations/particles or a larger tol"
            )
        if callback is not None:
            callback(dict(rec))
        return o.phi - target

    def done(msg: str, conv: bool) -> ClosedLoopResult:
        best = min(its, key=lambda r: abs(r["residual"]))
        return ClosedLoopResult(best["mu"], best["phi"], conv, float(target), float(tol), its, msg, warns)

    f0 = evaluate(mu0, "start")
    if abs(f0) <= tol:
        return done(f"converged at the starting mu (|phi - target| = {abs(f0):.3g} <= {tol:g})", True)
    x0, x1 = float(mu0), float(mu1)
    f1 = evaluate(x1, "start")
    while True:
        if abs(f1) <= tol:
            return done(f"converged after {len(its)} simulations (|phi - target| = {abs(f1):.3g} <= {tol:g})", True)
        if len(its) >= max_iter:
            return done(f"not converged after {max_iter} simulations", False)
        # tightest bracket among all evaluations
        pos = [r["mu"] for r in its if r["residual"] > 0]
        neg = [r["mu"] for r in its if r["residual"] < 0]
        bracket = None
        if pos and neg:
            cands = [(a, b) for a in pos for b in neg]
            a, b = min(cands, key=lambda ab: abs(ab[0] - ab[1]))
            bracket = (min(a, b), max(a, b))
        if f1 == f0:
            if bracket is None:
                return done(f"phi_J did not change between mu = {x0:g} and {x1:g}: the secant is undefined", False)
            x2, step = 0.5 * sum(bracket), "bisection"
        else:
            x2, step = x1 - f1 * (x1 - x0) / (f1 - f0), "secant"
            if bracket is not None and not bracket[0] < x2 < bracket[1]:
                x2, step = 0.5 * sum(bracket), "bisection"
        if not 0 <= x2 <= mu_max:
            x2, step = min(max(x2, 0.0), mu_max), "clipped"
            if any(r["mu"] == x2 for r in its):
                edge = "0" if x2 == 0 else f"mu_max = {mu_max:g}"
                at = next(r for r in its if r["mu"] == x2)
                return done(
                    f"the target lies beyond mu = {edge}: phi_J there is {at['phi']:.4g}, the closest reachable", False
                )
        x0, f0 = x1, f1
        x1 = x2
        f1 = evaluate(x1, step)


def verify(
    calibration: Calibration | Mapping,
    jam_fn: JamFunction,
    tol: float = 5e-3,
    iterate: bool = False,
    max_iter: int = 8,
    mu_max: float = 10.0,
    callback: Callable[[dict], None] | None = None,
) -> dict:
    """Closed loop for one calibration: jam at the calibrated mu, and optionally iterate to the target.

    Parameters
    ----------
    calibration : :class:`Calibration` or its dict (``calibrate_report``)
        Must be reachable (have a mu).
    jam_fn : callable mu -> phi_J / JamResult
        E.g. :func:`sphere_jam_function` or :func:`jamjax.grains.library_jam_function`.
    tol : float
        Tolerance on |phi_sim - target| (used for the ``within_tol`` flag and by the iteration).
    iterate : bool
        False: one simulation at the calibrated mu. True: :func:`closed_loop` from there.

    Returns
    -------
    dict with ``mu_eqn13``, ``phi_sim`` (at the eqn 13 mu), ``phi_sim_std``, ``within_tol``, ``iterations``
    (every simulation) and, when iterating, ``mu_sim`` (the mu found against the simulator), ``converged``,
    ``message``, ``warnings``.
    """
    d = calibration.to_dict() if hasattr(calibration, "to_dict") else dict(calibration)
    if not d.get("reachable") or d.get("mu") is None:
        raise ValueError("cannot verify: the target is not reachable by eqn (13), so there is no mu to simulate")
    target = float(d["target_phi"])
    mu0 = float(d["mu"])
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    if iterate:
        cl = closed_loop(jam_fn, target, min(mu0, mu_max), tol=tol, max_iter=max_iter, mu_max=mu_max, callback=callback)
        first = cl.iterations[0]
        out = {
            "mu_eqn13": mu0,
            "phi_sim": first["phi"],
            "phi_sim_std": first["phi_std"],
            "within_tol": bool(abs(first["residual"]) <= tol),
            "tol": tol,
            "target_phi": target,
            "mu_sim": cl.mu,
            "phi_sim_at_mu_sim": cl.phi,
            "converged": cl.converged,
            "message": cl.message,
            "iterations": cl.iterations,
            "warnings": cl.warnings,
        }
    else:
        o = as_outcome(jam_fn(mu0), mu0)
        rec = {
            "iteration": 0,
            "mu": mu0,
            "phi": o.phi,
            "phi_std": o.phi_std,
            "n_converged": o.n_converged,
            "n_total": o.n_total,
            "residual": o.phi - target,
            "step": "start",
        }
        if callback is not None:
            callback(dict(rec))
        out = {
            "mu_eqn13": mu0,
            "phi_sim": o.phi,
            "phi_sim_std": o.phi_std,
            "within_tol": bool(abs(o.phi - target) <= tol),
            "tol": tol,
            "target_phi": target,
            "iterations": [rec],
            "warnings": [],
        }
    desc = getattr(jam_fn, "description", None)
    if desc:
        out["simulator"] = desc
    dsc = d.get("descriptors", {})
    if (
        desc
        and desc.startswith("monodisperse spheres")
        and dsc
        and (dsc.get("sphericity") != 1.0 or dsc.get("roughness") != 0.0)
    ):
        out["warnings"].append(
            "the simulation used spheres (chi_S = 1, chi_RH = 0), not grains with the given "
            "descriptors: it checks the spheres' phi_J(mu), not this grain type"
        )
    return jsonable(out)
