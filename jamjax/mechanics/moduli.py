"""Elastic moduli of jammed states by automatic differentiation: the affine response plus the
non-affine relaxation through the stiffness matrix, and a finite-strain probe run in the engine.

Strain the periodic box by a small Voigt strain ``e`` (``e_xx, e_yy, e_zz, g_yz, g_xz, g_xy``,
engineering shears) with every body centre carried affinely. The contact forces then no longer
balance; the bodies relax by ``x = K^-1 Xi e`` (``K`` the stiffness matrix and ``Xi`` the force
change per unit strain, :mod:`jamjax.mechanics.stiffness`). The stress ``s = (1/V) sum sym(f (x) b)``
(compression positive; ``b`` centre-to-centre branch vectors) changes by::

    V ds/de = Se + Sx K^-1 Xi - V s (x) tr,    tr = [1, 1, 1, 0, 0, 0]

``Se`` the affine derivative of the virial, ``Sx K^-1 Xi`` the non-affine relaxation (for a
frictionless packing ``Sx = Xi^T``, so it is ``-Xi^T K^-1 Xi``, which can only soften) and the last
term the change of volume. The elastic tensor is ``C = -ds/de`` (Cauchy sign: ``d sigma = C e``), the
stress-strain coefficients of the pre-stressed packing: what a small strain of the box measures,
including the terms in the pressure that the second strain derivative of the energy lacks. The
construction is that of jax-md's ``elasticity`` module (affine Born term minus the non-affine
correction, by autodiff), written on the force map so that it covers the non-symmetric frictional
K too, and it is implicit differentiation at a force-balanced state (Zu & Goodrich 2024): no
relaxation is run. Rattlers are removed first, and the solve pins one body's translation (the
trivial zero modes).

Bulk and shear moduli are the isotropic (Voigt) averages of C: ``B = sum_{i,j<=3} C_ij / 9`` (for
any C exactly ``-V dp/dV``) and ``G = [C11 + C22 + C33 - (C12 + C13 + C23) + 3 (C44 + C55 + C66)] / 15``
(off-diagonal pairs symmetrised). Near jamming, Hertz packings have ``B ~ p^(1/3)`` and
``G / B ~ (z - z_iso) ~ p^(1/3)`` (O'Hern, Silbert, Liu & Nagel, PRE 68, 011306, 2003).

:func:`strain_probe` checks this against the engine itself: it strains copies of a jammed lane's box
by small diagonal strains (the engine's box is orthorhombic), holds the box (no controller), lets the
engine relax the packing and reads the stress; ``docs/mechanics.md`` shows how it compares.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .stability import certify
from .stiffness import MechanicsError, Stiffness, as_packing, stiffness_matrix

__all__ = ["ElasticModuli", "elastic_tensor", "isotropic_moduli", "moduli", "strain_probe", "VOIGT"]

#: Voigt order of strains and stresses.
VOIGT = ("xx", "yy", "zz", "yz", "xz", "xy")
_TR = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])


def isotropic_moduli(C: np.ndarray) -> tuple[float, float]:
    """``(B, G)``: the isotropic (Voigt) averages of a 6x6 Voigt tensor (module docstring)."""
    C = np.asarray(C, float)
    if C.shape != (6, 6) or not np.all(np.isfinite(C)):
        raise ValueError(f"C must be a finite 6x6 Voigt tensor, got shape {C.shape}")
    S = 0.5 * (C + C.T)
    B = float(np.sum(S[:3, :3]) / 9.0)
    off = S[0, 1] + S[0, 2] + S[1, 2]
    G = float((np.trace(S[:3, :3]) - off + 3.0 * np.trace(S[3:, 3:])) / 15.0)
    return B, G


@dataclasses.dataclass(frozen=True)
class ElasticModuli:
    """Elastic tensor of one packing (Voigt, stress in E): ``C`` relaxed, ``C_affine`` without the
    non-affine relaxation; ``stress`` (compression positive), ``pressure``; isotropic averages."""

    C: np.ndarray
    C_affine: np.ndarray
    stress: np.ndarray
    pressure: float
    bulk_modulus: float
    shear_modulus: float
    bulk_modulus_affine: float
    shear_modulus_affine: float
    friction: bool
    sliding: str | None
    certificate: dict | None = None

    @property
    def pure_shear_xy(self) -> float:
        """The pure-shear modulus in the xy plane, ``(C11 + C22 - C12 - C21) / 4`` (strain ``(g, -g, 0)``)."""
        C = self.C
        return float((C[0, 0] + C[1, 1] - C[0, 1] - C[1, 0]) / 4.0)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.items()}


def _solve(S: Stiffness) -> np.ndarray:
    """``x = K^-1 Xi`` (n, 6) with one backbone body's translations pinned (the trivial null space) and the
    local mechanisms of two-contact frictional bodies held (Lagrange multipliers)."""
    n = S.n
    keep = np.setdiff1d(np.arange(n), S.reference)
    X = np.zeros((n, 6))
    if keep.size == 0:
        return X
    Z = S.mechanisms[keep]
    k = Z.shape[1]
    rhs = np.vstack([S.Xi[keep], np.zeros((k, 6))])
    try:
        if sp.issparse(S.K):
            A = sp.bmat([[S.K[keep][:, keep], sp.csr_matrix(Z)], [sp.csr_matrix(Z.T), None]], format="csc")
            sol = spla.splu(A).solve(rhs)
        else:
            A = np.block([[S.K[np.ix_(keep, keep)], Z], [Z.T, np.zeros((k, k))]])
            sol = sla.solve(A, rhs, check_finite=True)
    except (RuntimeError, np.linalg.LinAlgError, sla.LinAlgError, ValueError) as exc:
        raise MechanicsError(f"the stiffness matrix is singular: the packing has zero modes ({exc})") from exc
    resid = A @ sol - rhs
    scale = float(np.max(np.abs(rhs))) if rhs.size else 0.0
    if not np.all(np.isfinite(sol)) or (scale > 0 and float(np.max(np.abs(resid))) > 1e-6 * scale):
        raise MechanicsError("the stiffness matrix is singular (to working precision): the packing has zero modes")
    X[keep] = sol[: keep.size]
    return X


def elastic_tensor(
    source,
    state=None,
    lane: int = 0,
    *,
    sliding: str = "free",
    method: str = "auto",
    check: bool = True,
    stiffness: Stiffness | None = None,
    **kw,
) -> ElasticModuli:
    """The 6x6 elastic tensor of a packing (an engine with its state and lane, or a :class:`Packing`).

    ``check`` runs :func:`~jamjax.mechanics.stability.certify` first and refuses (with
    :class:`~jamjax.mechanics.stiffness.MechanicsError`) a packing that is not stable: its moduli are
    not defined. ``kw`` go to :func:`~jamjax.mechanics.stiffness.stiffness_matrix`.
    """
    S = stiffness if stiffness is not None else stiffness_matrix(source, state, lane, sliding=sliding, method=method,
                                                                 **kw)  # fmt: skip
    cert = None
    if check:
        cert = certify(None, stiffness=S)
        if not cert["stable"]:
            raise MechanicsError(f"the packing is not mechanically stable ({cert['reason']}): its elastic moduli "
                                 "are not defined")  # fmt: skip
    if S.n <= 3:
        raise MechanicsError("the packing has no rigid backbone: its elastic moduli are not defined")
    V = S.volume
    x = _solve(S)  # the backbone's own virial below: its linear response about its own stress
    affine = S.Se - np.outer(S.virial, _TR)
    relaxed = affine + S.Sx @ x
    C, Ca = -relaxed / V, -affine / V
    B, G = isotropic_moduli(C)
    Ba, Ga = isotropic_moduli(Ca)
    return ElasticModuli(
        C=C, C_affine=Ca, stress=S.stress, pressure=S.pressure, bulk_modulus=B, shear_modulus=G,
        bulk_modulus_affine=Ba, shear_modulus_affine=Ga, friction=S.friction,
        sliding=S.sliding if S.friction else None, certificate=cert,
    )  # fmt: skip


def moduli(source, state=None, lane: int = 0, *, sliding: str = "free", method: str = "auto", **kw) -> dict:
    """Pressure, bulk and shear modulus and the stability certificate of one packing, as one dict (what
    ``jamjax moduli`` prints). An unstable packing gives ``None`` moduli (and ``stable: False``)."""
    p = as_packing(source, state, lane)
    S = stiffness_matrix(p, sliding=sliding, method=method, **kw)
    cert = certify(None, stiffness=S)
    out = dict(pressure=S.pressure, bulk_modulus=None, shear_modulus=None, elastic_tensor=None)
    if cert["stable"]:
        m = elastic_tensor(None, stiffness=S, check=False)
        out.update(bulk_modulus=m.bulk_modulus, shear_modulus=m.shear_modulus, elastic_tensor=m.C.tolist(),
                   bulk_modulus_affine=m.bulk_modulus_affine, shear_modulus_affine=m.shear_modulus_affine)  # fmt: skip
        if m.bulk_modulus > 0:
            out["G_over_B"] = m.shear_modulus / m.bulk_modulus
    keys = ("stable", "zero_modes", "negative_modes", "rattlers", "n_rattlers", "z", "z_iso", "z_iso_mobilised",
            "lowest_eigenvalue", "lowest_singular_value", "contacts", "mobilised", "bodies", "friction", "sliding",
            "rattler_load", "reason")  # fmt: skip
    out.update({k: cert[k] for k in keys})
    out.update(phi=p.phi, grains=p.grains, mu=p.mu, nu=p.nu)
    return out


# ----------------------------------------------------------------------------------------------
# the engine's own answer
# ----------------------------------------------------------------------------------------------
def _lane_copies(state, lane: int, copies: int):
    """A state of ``copies`` lanes, each a copy of lane ``lane`` (the scalar fields kept)."""
    import jax
    import jax.numpy as jnp

    core = dataclasses.replace(state, overflow=None, rebuilds=None)
    core = jax.tree_util.tree_map(lambda a: jnp.repeat(a[lane : lane + 1], copies, axis=0), core)
    return dataclasses.replace(core, overflow=jnp.zeros((), bool), rebuilds=state.rebuilds)


def _affine_springs(engine, st, strains: np.ndarray) -> np.ndarray:
    """The springs of every lane advanced by the tangential part of the affine displacement of each
    touching pair (the engine's box move carries positions, not the springs' increments). Body centres
    move affinely; a grain's contact spheres move with its centre."""
    hist = np.array(st.hist, float)
    idx = np.asarray(st.nbrs.idx)
    model = engine.model
    n = model.n_contact
    per = n // model.n_bodies
    for b, e in enumerate(strains):
        box = np.asarray(st.box[b], float) / (1.0 + e)  # the unstrained box
        dof = _lane(st.dof, b)
        s = np.asarray(model.contact_positions(dof, jnp_array(box)), float)
        centre = np.repeat(np.asarray(dof.s, float), per, axis=0)
        off = (s - centre + 0.5) % 1.0 - 0.5  # contact sphere from its body's centre (fractional)
        i, j = idx[b, 0], idx[b, 1]
        ok = (i < n) & (j < n)
        ic, jc = np.where(ok, i, 0), np.where(ok, j, 0)
        ds = s[ic] - s[jc]
        ds -= np.round(ds)
        r = ds * box
        branch = r - (off[ic] - off[jc]) * box
        nrm = r / np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-300)
        du = branch * e  # affine: (F - 1) (centre_i - centre_j) for a diagonal strain
        dt_ = du - np.sum(du * nrm, axis=1, keepdims=True) * nrm
        radius = np.asarray(model.radius, float)
        touching = ok & (np.linalg.norm(r, axis=1) < radius[ic] + radius[jc])
        hist[b][touching] += dt_[touching]
    return hist


def jnp_array(x):
    import jax.numpy as jnp

    return jnp.asarray(x)


def _lane(tree, b):
    import jax

    return jax.tree_util.tree_map(lambda a: a[b], tree)


def strain_probe(
    engine,
    state,
    lane: int = 0,
    strains=((1e-6, 1e-6, 1e-6), (-1e-6, -1e-6, -1e-6)),
    increments: int = 20000,
    mu: float | None = None,
    tau_drag: float | None = None,
) -> dict:
    """Strain copies of one jammed lane by small diagonal strains, relax them in the engine with the box
    held, and return the stresses: ``{"strains": (k, 3), "stress": (k, 3) per-axis stress (compression
    positive, stress in E), "reference": (3,) the unstrained copy relaxed alike, "ke": (k + 1,)}``.

    The copies (and the unstrained reference) run as one batch for ``increments`` increments: the
    controller holds the box (its band is widened) and the kinetic-energy stop is disabled, so every
    copy relaxes for the same time. Frictional springs take the tangential part of the affine
    displacement of each contact (the engine's box move carries positions only). ``mu`` overrides
    the friction of the copies (a large mu keeps every contact stuck: the linear response of the
    stuck branch); ``tau_drag`` the background drag time (reduced time units).
    """
    import jax.numpy as jnp

    strains = np.atleast_2d(np.asarray(strains, float))
    if strains.ndim != 2 or strains.shape[1] != 3 or not np.all(np.isfinite(strains)):
        raise ValueError("strains must be a list of finite (e_xx, e_yy, e_zz) diagonal strains")
    if np.max(np.abs(strains)) > 1e-2:
        raise ValueError("strain_probe is a linear-response probe: keep |strain| <= 1e-2")
    B = int(np.asarray(state.box).shape[0])
    if not (isinstance(lane, (int, np.integer)) and 0 <= lane < B):
        raise ValueError(f"lane must be an integer in 0..{B - 1}, got {lane!r}")
    k = strains.shape[0]
    all_e = np.vstack([np.zeros(3), strains])
    st = _lane_copies(state, lane, k + 1)
    st = engine.placement.put(st, k + 1) if hasattr(engine, "placement") else st
    box = np.asarray(st.box, float) * (1.0 + all_e)
    P = st.params
    contact = P.contact if mu is None else P.contact.replace(mu=jnp.full_like(P.contact.mu, float(mu)))
    P = dataclasses.replace(
        P, contact=contact, ke_stop=jnp.full_like(P.ke_stop, -1.0), band=jnp.full_like(P.band, 0.49),
        tau_drag=P.tau_drag if tau_drag is None else jnp.full_like(P.tau_drag, float(tau_drag)),
        max_steps=jnp.maximum(P.max_steps, int(increments)),
    )  # fmt: skip
    # every copy is a running job (a finished run leaves its lanes without one) with a fresh step count
    st = dataclasses.replace(
        st, box=jnp.asarray(box, st.box.dtype), params=P, hold=jnp.ones_like(st.hold), done=jnp.zeros_like(st.done),
        strain=jnp.zeros_like(st.strain), steps=jnp.zeros_like(st.steps), job=jnp.arange(k + 1, dtype=st.job.dtype),
    )  # fmt: skip
    if st.hist is not None:
        st = dataclasses.replace(st, hist=jnp.asarray(_affine_springs(engine, st, all_e), st.hist.dtype))
    st, ran, _ = engine.advance(st, int(increments))
    if ran < increments:
        raise MechanicsError(f"the probe stopped after {ran} of {increments} increments")
    pr = np.asarray(st.pressure, float)
    if np.any(np.abs(pr / np.asarray(P.p_target)[:, None] - 1.0) > 0.49):
        raise MechanicsError("a probe left the pressure band: use a smaller strain")
    return dict(strains=strains, stress=pr[1:], reference=pr[0], ke=np.asarray(st.ke, float))
