"""The outcome of a jam: phi_J (eqn 9) per realization, the stop's state, its cost and provenance.

:class:`JamResult` holds one friction's realizations; a sweep (:func:`jamjax.engine.jam_sweep`)
gives one per mu. ``to_dict()`` is the result JSON of ``jamjax jam``, with the stable keys ``phi_J``
(one value per realization), ``phi_J_mean``, ``phi_J_std``, ``pressure_over_E`` (per axis), ``steps``,
``wall_s``, ``converged``, ``reason``, ``mu`` and ``kernel``.

The kinetic-energy stop says a packing came to rest at the target pressure, not that it is rigid.
Each realization therefore also carries its stability certificate (:mod:`jamjax.mechanics.stability`,
``docs/mechanics.md``): ``stable`` (no zero modes beyond the trivial ones once rattlers are removed),
``rattlers``, ``z`` (mean contact number of the non-rattlers), the isostatic reference ``z_iso`` it
compares with and the ``lowest_eigenvalue`` of the dynamical matrix; ``certified_fraction`` is the
fraction of realizations found stable.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["JamResult"]


@dataclasses.dataclass
class JamResult:
    """Outcome of one friction's realizations (one entry per realization where a list)."""

    phi_J: list  #: packing fraction at the stop (eqn 9: solid volume / box volume)
    pressure_over_E: list  #: per-axis p/E at the stop
    ke_per_mass: list  #: kinetic energy / total mass at the stop
    steps: list  #: increments taken
    contacts_per_particle: list  #: mean contact number z (2 contacts / bodies)
    converged: list  #: jammed before the step budget ran out
    reason: list  #: "jammed" or why not
    wall_s: float  #: wall time of the whole batch (compile included)
    rebuilds: int  #: batch-wide neighbour-list rebuilds
    reallocations: int  #: neighbour-list reallocations after an overflow
    mu: float  #: the friction of these realizations
    system: dict  #: the System (at this mu)
    protocol: dict  #: the Protocol
    engine: dict  #: kernel, dt, contact time, gain, effects, devices, lanes
    seed: int | None = None  #: insertion seed
    realizations_index: list = dataclasses.field(default_factory=list)  #: insertion index of each entry
    extra: dict = dataclasses.field(default_factory=dict)  #: model-specific keys merged into to_dict()
    #: thinned per-chunk record, ``{"realizations": [{steps, phi, p_over_target, ke_per_mass} per realization]}``
    history: dict | None = None
    #: stability certificate of each realization (:data:`jamjax.mechanics.CERTIFICATE_KEYS`); None if skipped
    certificate: list | None = None

    def _cert(self, key: str) -> list | None:
        return None if self.certificate is None else [c.get(key) for c in self.certificate]

    @property
    def stable(self) -> list | None:
        """Per realization: rigid (True), not (False), not decidable (None); None if not certified."""
        return self._cert("stable")

    @property
    def certified_fraction(self) -> float | None:
        """Fraction of the realizations whose packing is certified stable (None if not certified)."""
        st = self.stable
        return None if not st else sum(1 for s in st if s is True) / len(st)

    @property
    def phi_J_mean(self) -> float:
        return float(np.mean(self.phi_J))

    @property
    def phi_J_std(self) -> float:
        return float(np.std(self.phi_J, ddof=1)) if len(self.phi_J) > 1 else 0.0

    @property
    def kernel(self) -> str:
        return self.engine.get("kernel", "?")

    def us_per_particle_step(self) -> float | None:
        """Wall time per contact sphere and increment over the whole batch (every lane ran the slowest's steps)."""
        e = self.engine
        steps, lanes = e.get("batch_steps") or max(self.steps, default=0), e.get("lanes") or len(self.steps)
        total = steps * lanes * e.get("n_contact", 1)
        return 1e6 * self.wall_s / total if total else None

    def summary(self) -> str:
        """Human-readable lines: phi_J mean +- std, per-realization outcome, cost, kernel."""
        sy, pr = self.system, self.protocol
        about = (
            f"({len(self.phi_J)} realizations, n={sy.get('n')}, mu={self.mu:g}, p/E target {pr.get('p_target'):.1e})"
        )
        if all(self.converged):
            lines = [f"phi_J = {self.phi_J_mean:.4f} +- {self.phi_J_std:.4f}  {about}"]
        else:  # never a phi_J headline for a packing that did not jam
            lines = [
                f"NOT JAMMED: {sum(self.converged)} of {len(self.converged)} realizations jammed {about}; "
                f"phi below is where each one stopped"
            ]
        certs = self.certificate or [None] * len(self.phi_J)
        for b, (phi, st, z, why, c) in enumerate(
            zip(self.phi_J, self.steps, self.contacts_per_particle, self.reason, certs)
        ):
            lines.append(
                f"  realization {b}: {'phi_J' if why == 'jammed' else 'phi'} {phi:.4f}  steps {st:,}  z {z:.2f}  {why}"
                + ("" if c is None else f"; {_certificate_line(c)}")
            )
        if self.certificate is not None:
            ok = sum(1 for s in self.stable if s is True)
            lines.append(f"certified stable: {ok} of {len(self.certificate)} realizations")
        cost = self.us_per_particle_step()
        lines.append(
            f"wall {self.wall_s:.1f} s (incl. compile), "
            + (f"{cost:.3f} us/particle-step, " if cost is not None else "")
            + f"{self.rebuilds} rebuilds, {self.reallocations} reallocations, {self.kernel} kernel"
        )
        return "\n".join(lines)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.update(d.pop("extra"))
        d["phi_J_mean"] = self.phi_J_mean
        d["phi_J_std"] = self.phi_J_std
        d["realizations"] = len(self.phi_J)
        d["kernel"] = self.kernel
        d["steps_per_s"] = float(np.max(self.steps)) / self.wall_s if self.wall_s > 0 and self.steps else None
        d["us_per_particle_step"] = self.us_per_particle_step()
        for key in ("stable", "rattlers", "n_rattlers", "z", "z_iso", "zero_modes", "lowest_eigenvalue"):
            d[key] = self._cert(key)
        d["certified_fraction"] = self.certified_fraction
        return d


def _certificate_line(c: dict) -> str:
    """One realization's certificate in a few words."""
    if c.get("stable") is None:
        return str(c.get("reason"))
    z = c.get("z")
    about = f"{c.get('n_rattlers')} rattlers, z {z:.2f} (z_iso {c.get('z_iso'):g})" if z is not None else ""
    if c["stable"]:
        return f"stable: {about}"
    return f"NOT STABLE ({c.get('reason')}): {about}"
