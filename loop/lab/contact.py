"""Frictional contact of the gripper's candidate nodes with obstacles, and retention by pull-out.

Contact (penalty, sequential linear complementarity). Candidate nodes with
undeformed positions ``X_p``, free vacuum displacement ``u^0_p`` and the
compliance ``C`` between their dofs (:mod:`loop.lab.mechanics`) carry normal
forces ``lambda_e >= 0`` at contact entries ``e`` (a node against an
obstacle: the rigid object, or the mounting plate a collapsing chamber meets),
along the obstacle's outward normal ``n_e``: ``u = u^0 + C N lambda``.
Linearising the obstacle's signed distance at ``y_p = X_p + v_p`` (``v = 0``
first, then the last solution),

.. math::

    g_e = \\phi(y_p) + n_e\\cdot(u_p - v_p) + \\frac{\\lambda_e}{k_n A_p} \\ge 0,\\quad
    \\lambda_e \\ge 0,\\quad \\lambda_e g_e = 0

is the LCP ``w = W lambda + q`` with ``W = N^T C N + diag(1 / (k_n A_p))`` (SPD),
``q_e = phi(y_p) + n_e . (u^0_p - v_p)``, solved exactly by block principal
pivoting with a fall-back to the equivalent bound-constrained least squares
``min ||L^T lambda + L^{-1} q||, lambda >= 0`` (``W = L L^T``, NNLS).
``k_n A_p`` is the penalty spring of a node whose tributary area vector ``a_p``
faces the obstacle with ``A_p = -a_p . n_e`` (a flat face pressed flat gets its
face area; the consistent load of a uniform contact pressure).
Friction does not enter the normal problem (frictionless sliding).

Object mount. The object sits on the load cell's mount, which holds it along
the lift direction ``d`` and gives way across it with a compliance ``c``
(mm/N; 0 holds it rigidly): it shifts by ``t = -c P N_o^T lambda_o``,
``P = I - d d^T`` (object entries only), which adds ``c (N_o P)(N_o P)^T`` to
``W`` (still SPD). An unbalanced push (a single finger, a tilted shelf) moves
the object away instead of loading one finger without limit.

Retention. The gripper lifts along ``d`` (the world's vertical in the gripper
frame); the object, held by the load cell, moves by ``-delta d`` relative to
it. At each step the force the gripper resists along ``d`` is the object
contacts' normal component plus each one's Coulomb limit on its tangent plane:

.. math::

    R(\\delta) = \\sum_{e \\in object} \\lambda_e(\\delta)\\left(-n_e\\cdot d
                 + \\mu\\sqrt{1 - (n_e\\cdot d)^2}\\right)

Contacts below the object's widest section (``n . d < 0``) add form closure,
and their normal forces grow as the object is pulled into them; contacts above
it push the object out. The retention force is ``max(0, max_delta R)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
from scipy.optimize import nnls

__all__ = ["ContactResult", "Obstacle", "contact_forces", "plane_obstacle", "resisting_force", "retention",
           "solve_lcp"]

#: ``(points (n, 3), shift (3,)) -> (phi (n,), outward normal (n, 3))``
DistanceFunction = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def solve_lcp(W: np.ndarray, q: np.ndarray, max_pivots: int = 40) -> np.ndarray:
    """``lambda >= 0`` with ``w = W lambda + q >= 0`` and ``lambda . w = 0`` for SPD ``W``."""
    n = q.size
    if n == 0:
        return np.zeros(0)
    tol = 1e-12 * (1.0 + np.abs(q).max())
    active = q < 0
    for _ in range(max_pivots):
        lam = np.zeros(n)
        idx = np.nonzero(active)[0]
        if idx.size:
            try:
                lam[idx] = sla.cho_solve(sla.cho_factor(W[np.ix_(idx, idx)]), -q[idx])
            except np.linalg.LinAlgError:
                break
        w = W @ lam + q
        bad_l = active & (lam < -tol)
        bad_w = ~active & (w < -tol)
        if not (bad_l.any() or bad_w.any()):
            return np.maximum(lam, 0.0)
        active = (active & ~bad_l) | bad_w
    L = _psd_cholesky(W)
    lam, _ = nnls(L.T, -sla.solve_triangular(L, q, lower=True), maxiter=50 * n)
    return lam


def _psd_cholesky(W: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of ``W + delta I`` with the smallest ``delta`` in ``{0, 1e-12, 1e-10, ...} max diag W``
    that factors: a compliance matrix of contact candidates is only semi-definite when two candidates couple
    identically (coincident or mirrored nodes), and round-off can then make it slightly indefinite. When no
    such shift up to ``1e-4 max diag W`` helps, the nearest semi-definite matrix is factored instead."""
    scale = float(np.abs(np.diag(W)).max()) if W.size else 1.0
    for delta in (0.0, 1e-12, 1e-10, 1e-8, 1e-6, 1e-4):
        try:
            return np.linalg.cholesky(W + delta * scale * np.eye(W.shape[0]))
        except np.linalg.LinAlgError:
            continue
    # far from semi-definite: compliance columns of near-void regions carry solver error; use the nearest
    # semi-definite matrix (negative eigenvalues clipped to a floor)
    s, V = np.linalg.eigh(0.5 * (W + W.T))
    s = np.maximum(s, 1e-10 * max(float(s.max()), scale))
    return np.linalg.cholesky((V * s) @ V.T)


@dataclass(frozen=True)
class Obstacle:
    """Contact entries of the candidates ``nodes`` against one rigid obstacle.

    ``movable`` obstacles (the object) shift across the lift direction on their mount.
    """

    nodes: np.ndarray
    distance: DistanceFunction
    movable: bool = False


def plane_obstacle(nodes: np.ndarray, height_mm: float) -> Obstacle:
    """A fixed plate above the gripper's nodes at ``z = height_mm`` (the mounting plate)."""

    def distance(points: np.ndarray, shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return height_mm - points[:, 2], np.tile([0.0, 0.0, -1.0], (points.shape[0], 1))

    return Obstacle(np.asarray(nodes), distance, False)


@dataclass
class ContactResult:
    """Per entry: normal force (N), normal, whether it is an object contact; per node: displacement; object shift."""

    force_N: np.ndarray
    normal: np.ndarray
    on_object: np.ndarray
    u: np.ndarray
    shift: np.ndarray

    @property
    def object_force_N(self) -> float:
        return float(self.force_N[self.on_object].sum())

    @property
    def in_contact(self) -> bool:
        """Whether the object is touched."""
        return bool(np.any(self.force_N[self.on_object] > 0))


def contact_forces(C: np.ndarray, X: np.ndarray, u_free: np.ndarray, area_mm2: np.ndarray,
                   obstacles: list[Obstacle], k_n: float, margin_mm: float, relinearisations: int = 1,
                   lift: np.ndarray | None = None, lateral_compliance: float = 0.0,
                   start: ContactResult | None = None) -> ContactResult:
    """Contact state of candidates ``X`` ``(n, 3)`` against rigid obstacles.

    Parameters
    ----------
    C : ndarray, shape (3n, 3n)
        Compliance between the candidates' dofs (mm/N).
    X, u_free : ndarray, shape (n, 3)
        Undeformed positions and the free (vacuum) displacement.
    area_mm2 : ndarray, shape (n, 3) or (n,)
        Tributary area vectors (outward): an entry with normal ``n`` has the penalty spring
        ``k_n A`` with ``A = max(-a . n, 1e-3 |a|)`` (a back-facing node gets a very soft spring);
        plain areas ``(n,)`` act whatever the normal.
    obstacles : list of Obstacle
        At most one movable (the object).
    k_n : float
        Contact stiffness, N/mm^2 per mm.
    margin_mm : float
        Entries whose linearised gap is below this enter the complementarity problem.
    relinearisations : int
        Linearisations of the gap after the first (at ``start``, default the undeformed shape).
    lift : ndarray, shape (3,), optional
        The lift direction ``d`` (for the object's mount).
    lateral_compliance : float
        The mount's compliance ``c`` (mm/N) across ``d``.
    start : ContactResult, optional
        A previous state to linearise at first (continuation along the pull-out).

    Notes
    -----
    With ``G = C N`` (``3n x m``, three columns of ``C`` per entry) the Delassus matrix is
    ``N^T G`` and the displacement ``u = u^0 + G lambda``: no ``(3m)^2`` block of ``C`` is formed.
    """
    n = X.shape[0]
    nodes = np.concatenate([o.nodes for o in obstacles]).astype(np.int64)
    owner = np.concatenate([np.full(o.nodes.size, i) for i, o in enumerate(obstacles)])
    on_object = np.array([obstacles[i].movable for i in owner], dtype=bool)
    m = nodes.size
    v = np.zeros_like(X) if start is None else start.u
    t = np.zeros(3) if start is None else start.shift
    use_mount = lift is not None and lateral_compliance > 0
    P = np.eye(3) - np.outer(lift, lift) if use_mount else np.zeros((3, 3))
    vector_area = np.ndim(area_mm2) == 2
    u, lam, normal = u_free.copy(), np.zeros(m), np.zeros((m, 3))
    cols = [C[:, 3 * nodes + a] for a in range(3)]
    for it in range(relinearisations + 1):
        phi = np.empty(m)
        for i, o in enumerate(obstacles):
            rows = owner == i
            phi[rows], normal[rows] = o.distance(X[o.nodes] + v[o.nodes], t if o.movable else np.zeros(3))
        q = phi + np.einsum("ij,ij->i", normal, u_free[nodes] - v[nodes]) + np.where(on_object, normal @ t, 0.0)
        sel = np.nonzero(q < margin_mm)[0]
        lam = np.zeros(m)
        u = u_free.copy()
        t_new = np.zeros(3)
        if sel.size:
            Ns = normal[sel]
            G = sum(cols[a][:, sel] * Ns[:, a] for a in range(3))  # (3n, s)
            Gr = G.reshape(n, 3, sel.size)[nodes[sel]]  # (s, 3, s)
            W = np.einsum("pa,paq->pq", Ns, Gr)
            if vector_area:
                a = area_mm2[nodes[sel]]
                eff = np.maximum(-np.einsum("ij,ij->i", a, Ns), 1e-3 * np.linalg.norm(a, axis=1) + 1e-12)
            else:
                eff = area_mm2[nodes[sel]]
            W = 0.5 * (W + W.T) + np.diag(1.0 / (k_n * eff))
            if use_mount:
                NP = (Ns * on_object[sel, None]) @ P
                W += lateral_compliance * (NP @ NP.T)
            lam[sel] = solve_lcp(W, q[sel])
            u = u_free + (G @ lam[sel]).reshape(n, 3)
            if use_mount:
                t_new = -lateral_compliance * (P @ ((Ns * on_object[sel, None]).T @ lam[sel]))
        if it == relinearisations:
            t = t_new
            break
        v, t = u, t_new
    return ContactResult(lam, normal, on_object, u, t)


def resisting_force(res: ContactResult, lift: np.ndarray, mu: float) -> float:
    """``sum_e lambda_e (-n_e . d + mu sqrt(1 - (n_e . d)^2))`` over the object entries (N)."""
    lam, n = res.force_N[res.on_object], res.normal[res.on_object]
    nd = n @ lift
    return float(np.sum(lam * (-nd + mu * np.sqrt(np.clip(1.0 - nd**2, 0.0, 1.0)))))


def retention(C: np.ndarray, X: np.ndarray, u_free: np.ndarray, area_mm2: np.ndarray,
              make_obstacles: Callable[[np.ndarray], list[Obstacle]], lift: np.ndarray, mu: float, k_n: float,
              margin_mm: float, travel_mm: float, steps: int, relinearisations: int = 1,
              lateral_compliance: float = 0.0) -> tuple[float, bool]:
    """Retention force (N) by pull-out, and whether the object touched the gripper at the grasp.

    ``make_obstacles(offset)`` gives the obstacles with the object moved by ``offset``; the
    object moves by ``-delta d`` for ``delta`` in ``[0, travel_mm]`` (``steps`` steps), each
    contact state continuing from the last. The result is ``max(0, max_delta R(delta))``; the
    pull-out stops early once the object has come free (no object contact after a contact).
    """
    state = None
    best = 0.0
    touched = False
    held = False
    for k, delta in enumerate(np.linspace(0.0, travel_mm, steps + 1)):
        state = contact_forces(C, X, u_free, area_mm2, make_obstacles(-delta * lift), k_n, margin_mm,
                               relinearisations, lift, lateral_compliance, start=state)
        if k == 0:
            touched = state.in_contact
        best = max(best, resisting_force(state, lift, mu))
        if held and not state.in_contact:
            break
        held |= state.in_contact
    return best, touched
