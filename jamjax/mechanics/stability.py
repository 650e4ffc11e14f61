"""Is a jammed state rigid? The stability certificate and the vibrational spectrum.

A packing that stopped moving (the engine's kinetic-energy stop) is not necessarily rigid: an
unjammed assembly comes to rest too. It is rigid when, once rattlers are removed, its stiffness
matrix (:mod:`jamjax.mechanics.stiffness`) has no zero modes other than the trivial ones: the three
global translations of a periodic box (exact zero modes: momentum conservation), rotations that move
none of a frictionless body's contact spheres (spheres; the axis of a straight chain), which are not in
the basis at all (O'Hern, Silbert, Liu & Nagel, PRE 68, 011306, 2003), and the local mechanism of each
two-contact frictional body (a turn about its chord).

The spectrum is that of the **dynamical matrix** ``D = M^(-1/2) K M^(-1/2)`` (``M`` the masses and
world-frame inertia tensors), so translations and rotations are compared in one unit (frequency
squared, reduced: ``E d / m``) and its eigenvalues are ``omega^2`` (the density of states of
:func:`spectrum`), taken on the orthogonal complement of the (mass-weighted) trivial modes.

* **frictionless** (K symmetric): the eigenvalues of D. A floppy mode costs nothing to first order;
  the compressive pre-stress makes it slightly negative, so *zero modes* count the non-trivial
  eigenvalues at or below ``tol`` times the mean diagonal of D (zero or negative), ``negative_modes``
  the negative ones among them.
* **frictional** (K not symmetric, see the stiffness module): zero modes are the near-zero *singular
  values* of D (directions that cost no force at all); ``lowest_eigenvalue`` is that of the symmetric
  part ``(D + D^T)/2``, the second-order work of Hill's stability criterion (positive for every
  non-trivial displacement: stable). Both are required for ``stable``.

Dense matrices use LAPACK on an exact projection onto that complement; large (sparse) ones
``scipy.sparse.linalg.eigsh`` in shift-invert mode just below zero for the eigenvalues nearest zero (the
lowest, when the symmetric part is positive definite; when it is not, negative ones are found and the
verdict holds, but the most negative may lie farther out), the trivial modes removed by a Rayleigh-Ritz
step. The lowest singular values come from one sparse LU of D bordered by the trivial modes and
``eigsh`` of the inverse of its normal matrix, then a Rayleigh-Ritz step on D itself
(:func:`lowest_singular_values`); ``eigsh`` of the symmetric ``[[0, D], [D^T, 0]]`` (eigenvalues +-s),
much slower, remains the fallback. :func:`certify` takes the sparse path above a few hundred degrees
of freedom, :func:`spectrum` (the whole spectrum) above a few thousand.

The isostatic reference ``z_iso = 2 f / c``: ``f`` non-trivial degrees of freedom per body, ``c`` force
components per contact (1 frictionless, d = 3 frictional), so 2d = 6 for frictionless spheres, d + 1 = 4
for frictional spheres (the mu -> inf limit; Somfai, van Hecke, Ellenbroek & van Saarloos, PRE 75,
020301, 2007) and 12 for frictionless rigid grains; ``z`` counts contact points (subparticle contacts
for grains). With ``n_m`` fully mobilised contacts, whose Coulomb condition ``|f_t| = mu f_n`` is one more
equation on the forces, the *generalised* isostatic count is ``z_iso + 2 n_m / (c N)`` (Shundyak, van
Hecke & van Saarloos, PRE 75, 010301, 2007; Henkes, van Hecke & van Saarloos, EPL 90, 14003, 2010).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .stiffness import DIM, Stiffness, stiffness_matrix

__all__ = [
    "certify", "lane_certificate", "spectrum", "dynamical_matrix", "lowest_singular_values", "Spectrum", "SOLVERS",
    "CERTIFICATE_KEYS",
]  # fmt: skip

SOLVERS = ("auto", "dense", "eigsh")
#: Above this many degrees of freedom :func:`spectrum`'s ``solver="auto"`` uses eigsh (below, the full
#: spectrum, as a density of states wants it).
DENSE_EIG_MAX = 3000
#: Above this many degrees of freedom :func:`certify`'s ``solver="auto"`` uses eigsh: it needs only the
#: lowest modes, and the sparse solves overtake LAPACK's full spectrum near here (certificate cost report).
CERTIFY_DENSE_MAX = 600
#: The diagonal shift (relative to the mean diagonal) that keeps the bordered matrix of the sparse
#: singular-value solve invertible; two orders below the smallest ``tol`` a certificate should use.
BORDER_SHIFT = 1e-10


@dataclasses.dataclass(frozen=True)
class Spectrum:
    """Non-trivial spectrum of the dynamical matrix (ascending): ``eigenvalues`` (symmetric part for a
    frictional K), ``singular_values`` (frictional K only, else None), ``scale`` (mean diagonal of D),
    and whether it is ``complete`` (dense) or the lowest ``k`` (eigsh)."""

    eigenvalues: np.ndarray
    singular_values: np.ndarray | None
    scale: float
    complete: bool
    solver: str


def _mass_inv_sqrt(M: sp.csr_matrix) -> sp.csr_matrix:
    """``M^(-1/2)`` of a block-diagonal mass matrix (blocks found from its sparsity: one per body)."""
    n = M.shape[0]
    if n == 0:
        return sp.csr_matrix((0, 0))
    ncomp, labels = sp.csgraph.connected_components(M != 0, directed=False)
    out = sp.lil_matrix((n, n))
    for c in range(ncomp):
        idx = np.flatnonzero(labels == c)
        blk = M[idx][:, idx].toarray()
        w, v = np.linalg.eigh(blk)
        if np.any(w <= 0):
            raise ValueError("the mass matrix is not positive definite")
        out[np.ix_(idx, idx)] = (v / np.sqrt(w)) @ v.T
    return out.tocsr()


def dynamical_matrix(S: Stiffness) -> tuple:
    """``(D, V)``: ``M^(-1/2) K M^(-1/2)`` (same storage as ``S.K``) and an orthonormal basis (n, t) of the
    trivial modes in mass-weighted coordinates: the global translations and the local mechanisms of
    two-contact frictional bodies (:class:`~jamjax.mechanics.stiffness.Stiffness`)."""
    W = _mass_inv_sqrt(S.mass)
    if sp.issparse(S.K):
        D = (W @ S.K @ W).tocsr()
    else:
        Wd = W.toarray()
        D = Wd @ S.K @ Wd
    X = np.hstack([S.trivial, S.mechanisms])
    V = np.asarray(S.mass @ (W @ X))  # M^(1/2) x = M M^(-1/2) x
    q = np.linalg.qr(V)[0] if V.size else V
    return D, q


def _scale(D) -> float:
    d = D.diagonal() if sp.issparse(D) else np.diag(D)
    return float(np.mean(d)) if d.size else 0.0


def _dense_spectrum(D: np.ndarray, V: np.ndarray, symmetric: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Spectrum of D on the orthogonal complement of the trivial modes V (exact projection)."""
    Q = sla.null_space(V.T) if V.size else np.eye(D.shape[0])
    Dq = Q.T @ D @ Q
    ev = np.sort(sla.eigvalsh(0.5 * (Dq + Dq.T)))
    sv = None if symmetric else np.sort(sla.svdvals(Dq))
    return ev, sv


def _ritz(A, X: np.ndarray, V: np.ndarray, k: int) -> np.ndarray:
    """Eigenvalues of ``A`` on span(X) with span(V) projected out (Rayleigh-Ritz), the lowest ``k``."""
    Y = X - V @ (V.T @ X)
    U, s, _ = np.linalg.svd(Y, full_matrices=False)
    Q = U[:, : min(k, int(np.sum(s > 1e-6)))]
    H = Q.T @ (A @ Q)
    return np.sort(np.linalg.eigvalsh(0.5 * (H + H.T)))


def _splu(A):
    """Sparse LU of a matrix whose pattern is symmetric (the contact network's): a minimum-degree order
    of ``A + A^T`` with diagonal pivots where they are not too small. SuperLU's default (COLAMD, partial
    pivoting) is for unsymmetric patterns and fills more on these matrices."""
    return spla.splu(
        sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.01, options=dict(SymmetricMode=True)
    )


def _eigsh_lowest(A, V: np.ndarray, k: int, scale: float) -> np.ndarray:
    n, t = A.shape[0], V.shape[1]
    kk = min(n - 1, k + t)
    sigma = -1e-6 * scale if scale > 0 else -1e-12
    A = sp.csc_matrix(A)
    lu = _splu(A - sigma * sp.identity(n))
    inv = spla.LinearOperator(A.shape, matvec=lambda x: lu.solve(np.asarray(x).ravel()), dtype=float)
    _, X = spla.eigsh(A, k=kk, sigma=sigma, which="LM", OPinv=inv)
    return _ritz(A, X, V, k)


def _singular_bordered(D: sp.csr_matrix, V: np.ndarray, k: int, scale: float) -> np.ndarray:
    """The lowest ``k`` non-trivial singular values of D, from one sparse LU of the bordered matrix
    ``B = [[D + eps I, c V], [c V^T, 0]]``.

    D V = 0 and V^T D = 0 (the trivial modes are null on both sides; a strut's turn nearly so), so B is D
    on the complement of V plus a block with singular values ``c`` (the scale). The shift ``eps``
    (``BORDER_SHIFT`` times the scale, far below any threshold) keeps B invertible when D has exact zero
    modes (a body held only by sliding contacts); it moves no singular value by more than ``eps``. The
    largest eigenvalues of ``(B^T B)^-1`` (two triangular solves per product) are ``1 / s^2`` of the
    smallest ``s``; a Rayleigh-Ritz step on D itself (the SVD of ``D Q``, never ``D^T D``) gives ``s`` to
    the precision of a product with D. Raises RuntimeError when SuperLU still finds B singular.
    """
    n, t = D.shape[0], V.shape[1]
    c = scale if scale > 0 else 1.0
    Vs = sp.csr_matrix(c * V)
    B = sp.bmat([[D + BORDER_SHIFT * c * sp.identity(n), Vs], [Vs.T, None]], format="csc")
    lu = _splu(B)
    m = n + t
    op = spla.LinearOperator((m, m), matvec=lambda x: lu.solve(lu.solve(np.asarray(x).ravel(), trans="T")), dtype=float)
    kk = min(m - 1, k + t)
    _, X = spla.eigsh(op, k=kk, which="LA")
    # one more product (subspace iteration): the Lanczos vectors of the modes far below the largest
    # 1 / s^2 (an exact zero mode's) carry its rounding; one pass brings them to the precision of the LU
    X = np.linalg.qr(op.matmat(X))[0]
    Y = X[:n] - V @ (V.T @ X[:n])
    U, s, _ = np.linalg.svd(Y, full_matrices=False)
    Q = U[:, s > 1e-6 * max(1.0, float(s.max(initial=0.0)))]
    DQ = np.asarray(D @ Q)
    DQ -= V @ (V.T @ DQ)  # on the complement on both sides, as the dense solve projects
    return np.sort(np.linalg.svd(DQ, compute_uv=False))[:k]


def _singular_doubled(D: sp.csr_matrix, V: np.ndarray, k: int, scale: float) -> np.ndarray:
    """The lowest ``k`` non-trivial singular values of D from ``eigsh`` of ``[[0, D], [D^T, 0]]`` (eigenvalues
    +-s), shift-invert just above zero. Works for a singular D, but its LU is expensive (the zero diagonal
    defeats the fill-reducing order): the fallback when the bordered matrix is exactly singular."""
    n = D.shape[0]
    A = sp.bmat([[None, D], [D.T, None]], format="csc")
    Z = np.zeros_like(V)
    Va = np.vstack([np.hstack([V, Z]), np.hstack([Z, V])])
    kk = min(2 * n - 1, 2 * k + 2 * V.shape[1])
    _, X = spla.eigsh(A, k=kk, sigma=1e-6 * scale if scale > 0 else 1e-12, which="LM")
    vals = _ritz(A, X, Va, 2 * k)
    return np.sort(np.abs(vals))[::2][:k]  # +-s pairs


SINGULAR_METHODS = ("bordered", "doubled")


def lowest_singular_values(D, V: np.ndarray, k: int, scale: float, method: str = "bordered") -> np.ndarray:
    """The lowest ``k`` singular values of the dynamical matrix ``D`` (sparse) on the orthogonal complement
    of its trivial modes ``V`` (orthonormal columns, null on both sides of D); ``scale`` its mean diagonal.

    ``method="bordered"`` (what :func:`spectrum` uses): one sparse LU of D bordered by V, falling back to
    ``"doubled"`` when SuperLU finds that matrix singular; ``"doubled"``: ``eigsh`` of ``[[0, D], [D^T, 0]]``
    (module docstring). Both end in a Rayleigh-Ritz step, so either is as precise as a product with D.
    """
    if method not in SINGULAR_METHODS:
        raise ValueError(f"method must be one of {SINGULAR_METHODS}, got {method!r}")
    D = sp.csr_matrix(D)
    if method == "bordered":
        try:
            return _singular_bordered(D, V, k, scale)
        except RuntimeError:  # SuperLU found the bordered matrix singular after all
            pass
    return _singular_doubled(D, V, k, scale)


def _sparse_spectrum(D: sp.csr_matrix, V: np.ndarray, symmetric: bool, k: int, scale: float, singular: str):
    sym = 0.5 * (D + D.T)
    ev = _eigsh_lowest(sym, V, k, scale)
    sv = None if symmetric else lowest_singular_values(D, V, k, scale, method=singular)
    return ev, sv


def spectrum(
    source,
    state=None,
    lane: int = 0,
    *,
    solver: str = "auto",
    k: int = 12,
    singular: str = "bordered",
    stiffness: Stiffness | None = None,
    **kw,
) -> Spectrum:
    """The non-trivial spectrum of the dynamical matrix (every eigenvalue for ``solver="dense"``, the lowest
    ``k`` for ``"eigsh"``, whose singular values come from :func:`lowest_singular_values` with method
    ``singular``); ``kw`` go to :func:`~jamjax.mechanics.stiffness.stiffness_matrix`."""
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    if singular not in SINGULAR_METHODS:
        raise ValueError(f"singular must be one of {SINGULAR_METHODS}, got {singular!r}")
    S = stiffness if stiffness is not None else stiffness_matrix(source, state, lane, **kw)
    D, V = dynamical_matrix(S)
    n = D.shape[0]
    scale = _scale(D)
    symmetric = not S.friction
    if n <= V.shape[1]:
        return Spectrum(np.zeros(0), None if symmetric else np.zeros(0), scale, True, "dense")
    if solver == "auto":
        solver = "dense" if n <= DENSE_EIG_MAX else "eigsh"
    if solver == "eigsh" and n - V.shape[1] <= k + 1:
        solver = "dense"  # too few modes for a partial solve
    if solver == "dense":
        Dd = D.toarray() if sp.issparse(D) else np.asarray(D)
        ev, sv = _dense_spectrum(Dd, V, symmetric)
        return Spectrum(ev, sv, scale, True, "dense")
    Ds = D if sp.issparse(D) else sp.csr_matrix(D)
    ev, sv = _sparse_spectrum(Ds, V, symmetric, k, scale, singular)
    return Spectrum(ev, sv, scale, False, "eigsh")


def certify(
    source,
    state=None,
    lane: int = 0,
    *,
    sliding: str = "free",
    tol: float = 1e-8,
    solver: str = "auto",
    k: int = 12,
    singular: str = "bordered",
    stiffness: Stiffness | None = None,
    **kw,
) -> dict:
    """Stability certificate of one packing: an engine, its state and a lane, or a :class:`Packing`.

    Returns a dict: ``stable`` (no non-trivial zero mode, and for a frictional K a positive-definite
    symmetric part; a packing whose bodies are all rattlers is not stable), ``rattlers`` (body
    indices), ``z`` (mean contact number of the non-rattlers, contact points), ``z_iso`` (the isostatic
    reference: 2d frictionless spheres, d + 1 frictional, ``2 f / c`` in general), ``z_iso_mobilised``
    (generalised isostaticity with the mobilised contacts), ``zero_modes``, ``negative_modes``,
    ``lowest_eigenvalue`` (lowest non-trivial eigenvalue of the dynamical matrix, or of its symmetric
    part), ``lowest_singular_value`` (frictional), ``trivial_modes``, ``rattler_load`` (the fraction of the
    pressure carried by contacts left out with the rattlers), the sizes, ``reason`` (why not
    stable, or None) and the settings. ``tol`` is relative to the mean diagonal of the dynamical
    matrix. ``solver``, ``k`` and ``singular`` go to :func:`spectrum`; ``kw`` to
    :func:`~jamjax.mechanics.stiffness.stiffness_matrix` (``method``, ``min_contacts``, ``mobilised_tol``, ...).
    """
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
    S = stiffness if stiffness is not None else stiffness_matrix(source, state, lane, sliding=sliding, **kw)
    net, kept = S.network, S.kept
    backbone = int(np.count_nonzero(~S.rattlers))
    contacts = int(np.count_nonzero(kept))
    z = 2.0 * contacts / backbone if backbone else 0.0
    c = DIM if S.friction else 1
    f_nt = (S.n / backbone) if backbone else float(S.dof_per_body)
    z_iso = 2.0 * f_nt / c
    n_mob = int(np.count_nonzero(net.mobilised & kept))
    rep = dict(
        stable=False,
        rattlers=np.flatnonzero(S.rattlers).tolist(),
        n_rattlers=int(np.count_nonzero(S.rattlers)),
        z=z,
        z_iso=z_iso,
        z_iso_mobilised=(z_iso + 2.0 * n_mob / (c * backbone)) if (S.friction and backbone) else None,
        zero_modes=0,
        negative_modes=0,
        lowest_eigenvalue=None,
        lowest_singular_value=None,
        trivial_modes=(DIM if backbone else 0) + S.trivial_rotations + S.mechanisms.shape[1],
        struts=int(S.mechanisms.shape[1]),
        bodies=S.packing.n_bodies,
        backbone=backbone,
        contacts=contacts,
        mobilised=n_mob,
        dof=S.n,
        friction=S.friction,
        sliding=S.sliding if S.friction else None,
        asymmetry=S.asymmetry() if S.n else 0.0,
        pressure=S.pressure,
        rattler_load=S.rattler_load,
        method=S.method,
        solver=None,
        tol=tol,
        reason=None,
    )
    if backbone < 2 or S.n <= DIM:
        rep["reason"] = "no rigid backbone: every body is a rattler (an unjammed, or dilute, packing)"
        # nothing holds any body: every degree of freedom but the global translations is free
        rep["zero_modes"] = max(0, S.packing.n_bodies * S.dof_per_body - DIM)
        return rep
    if solver == "auto":
        solver = "dense" if S.n <= CERTIFY_DENSE_MAX else "eigsh"
    sp_ = spectrum(None, solver=solver, k=k, singular=singular, stiffness=S)
    rep["solver"] = sp_.solver
    thr = tol * sp_.scale
    ev = sp_.eigenvalues
    rep["lowest_eigenvalue"] = float(ev[0]) if ev.size else None
    if S.friction:
        sv = sp_.singular_values
        rep["lowest_singular_value"] = float(sv[0]) if sv.size else None
        rep["zero_modes"] = int(np.count_nonzero(sv <= thr))
        rep["negative_modes"] = int(np.count_nonzero(ev < -thr))
        ok = rep["zero_modes"] == 0 and (ev.size == 0 or ev[0] > thr)
    else:
        rep["zero_modes"] = int(np.count_nonzero(ev <= thr))
        rep["negative_modes"] = int(np.count_nonzero(ev < -thr))
        ok = rep["zero_modes"] == 0
    if not sp_.complete and ok and ev.size and not S.friction and ev[-1] <= thr:
        ok = False  # every mode the partial solve found is zero: there may be more
    rep["stable"] = bool(ok and sp_.scale > 0)
    if not rep["stable"]:
        parts = []
        if rep["zero_modes"]:
            parts.append(f"{rep['zero_modes']} non-trivial zero mode(s)")
        if rep["negative_modes"]:
            parts.append(f"{rep['negative_modes']} of them negative (unstable)")
        if S.friction and ev.size and ev[0] <= thr:
            parts.append("the symmetric part of the stiffness is not positive definite (second-order work)")
        rep["reason"] = "; ".join(parts) or "no stiffness"
    return rep


#: What every jam result carries per realization (:func:`lane_certificate`), in this order.
CERTIFICATE_KEYS = (
    "stable", "reason", "rattlers", "n_rattlers", "z", "z_iso", "z_iso_mobilised", "zero_modes", "negative_modes",
    "lowest_eigenvalue", "lowest_singular_value", "struts", "rattler_load", "contacts", "mobilised", "sliding",
    "solver", "seconds",
)  # fmt: skip


def lane_certificate(engine, state, lane: int = 0, *, sliding: str = "free", tol: float = 1e-8) -> dict:
    """The stability certificate of lane ``lane`` of an engine state, as a jam result carries it.

    :func:`certify` with the per-contact (sparse) assembly, whose compiled blocks serve every packing
    of a similar contact count, and the eigen-solver chosen by size (LAPACK on the full spectrum up to
    :data:`DENSE_EIG_MAX` degrees of freedom, ``eigsh`` above). Returns the keys
    :data:`CERTIFICATE_KEYS` (JSON-ready); ``seconds`` is the time it took. A float32 engine's state
    is certified in float64 (the flag is set for this computation only). A packing the mechanics
    cannot describe (a body model without mechanics, a box narrower than two sphere diameters) gets
    ``stable = None`` and the reason; nothing is raised, so a long study is not lost to one lane.
    """
    import time

    import jax

    from .state import packing_from_state

    t0 = time.perf_counter()
    try:
        with jax.enable_x64(True):
            packing = packing_from_state(engine, state, lane)
            rep = certify(packing, sliding=sliding, tol=tol, method="sparse")
    except (TypeError, ValueError) as exc:
        rep = dict(stable=None, reason=f"no certificate: {exc}")
    out = {k: rep.get(k) for k in CERTIFICATE_KEYS}
    out["seconds"] = time.perf_counter() - t0
    return out
