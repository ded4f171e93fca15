r"""MMA's convex separable subproblem and its primal-dual interior-point solver.

At an outer iterate MMA (:mod:`fem.optim.mma`) replaces the problem by

.. math::

    \min_{x, y, z}\; \sum_j \Big(\frac{p_{0j}}{u_j - x_j} + \frac{q_{0j}}{x_j - l_j}\Big)
        + a_0 z + \sum_i \big(c_i y_i + \tfrac12 d_i y_i^2\big)

    \text{s.t.}\; g_i(x) - a_i z - y_i \le b_i,\quad
    g_i(x) = \sum_j \Big(\frac{P_{ij}}{u_j - x_j} + \frac{Q_{ij}}{x_j - l_j}\Big),\quad
    \alpha \le x \le \beta,\; y \ge 0,\; z \ge 0,

with :math:`l < \alpha < \beta < u` and non-negative :math:`p_0, q_0, P, Q`, so
the problem is strictly convex in :math:`x` and separable. Following
Svanberg's 2007 notes ("MMA and GCMMA", section 5), it is solved through its
KKT conditions relaxed by :math:`\varepsilon`:

.. math::

    \psi'(x) - \xi + \eta = 0,\quad c + d y - \mu - \lambda = 0,\quad
    a_0 - \zeta - a^T\lambda = 0,\quad g(x) - a z - y + s - b = 0,

    \xi_j (x_j - \alpha_j) = \varepsilon,\; \eta_j (\beta_j - x_j) = \varepsilon,\;
    \mu_i y_i = \varepsilon,\; \zeta z = \varepsilon,\; \lambda_i s_i = \varepsilon,

where :math:`\psi(x) = \sum_j (p_{0j} + \lambda^T P_{:j})/(u_j - x_j) + (q_{0j} +
\lambda^T Q_{:j})/(x_j - l_j)`. Newton's method is applied for
:math:`\varepsilon = 1, 0.1, \dots` down to ``epsimin``. Eliminating
:math:`\xi, \eta, \mu, \zeta, s` and :math:`y` leaves, with :math:`G =
\partial g / \partial x` (``m x n``), :math:`D_x = \psi''(x) + \xi/(x-\alpha)
+ \eta/(\beta-x)` and :math:`D_{\lambda y} = s/\lambda + 1/(d + \mu/y)`,

.. math::

    \begin{pmatrix} D_{\lambda y} + G D_x^{-1} G^T & a \\ a^T & -\zeta/z \end{pmatrix}
    \begin{pmatrix} \Delta\lambda \\ \Delta z \end{pmatrix}
    = \begin{pmatrix} \delta_\lambda + \delta_y/D_y - G D_x^{-1}\delta_x \\ \delta_z \end{pmatrix},

an ``(m+1) x (m+1)`` system whose assembly costs :math:`O(m^2 n)`; when
:math:`n < m` the symmetric ``(n+1) x (n+1)`` system in :math:`(\Delta x,
\Delta z)` is solved instead. Each Newton step is cut back to keep every
positive variable positive (by the factor 1.01) and then halved until the
residual's 2-norm decreases.
"""

from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class Subproblem:
    """The data of one MMA subproblem (see the module docstring).

    Parameters
    ----------
    low, upp : ndarray, shape (n,)
        Lower and upper asymptotes :math:`l, u`.
    alpha, beta : ndarray, shape (n,)
        Bounds of :math:`x` in this subproblem, :math:`l < \\alpha < \\beta < u`.
    p0, q0 : ndarray, shape (n,)
        Objective approximation coefficients, non-negative.
    P, Q : ndarray, shape (m, n)
        Constraint approximation coefficients, non-negative.
    b : ndarray, shape (m,)
        Right-hand sides of the approximated constraints.
    a0 : float
        Weight of the artificial variable :math:`z` in the objective, > 0.
    a, c, d : ndarray, shape (m,)
        Coefficients of :math:`z` and :math:`y` (``c + d > 0``, all >= 0).
    """

    low: np.ndarray
    upp: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    p0: np.ndarray
    q0: np.ndarray
    P: np.ndarray
    Q: np.ndarray
    b: np.ndarray
    a0: float
    a: np.ndarray
    c: np.ndarray
    d: np.ndarray


class SubproblemSolution(NamedTuple):
    """The primal-dual solution of a :class:`Subproblem`.

    ``x, xsi, eta`` have shape (n,); ``y, lam, mu, s`` shape (m,); ``z`` and
    ``zet`` are floats. ``lam`` estimates the Lagrange multipliers of the
    constraints. ``newton_iterations`` counts the Newton steps over all
    :math:`\\varepsilon` levels; ``residual_max`` is the max-norm of the relaxed
    KKT residual at the last level.
    """

    x: np.ndarray
    y: np.ndarray
    z: float
    lam: np.ndarray
    xsi: np.ndarray
    eta: np.ndarray
    mu: np.ndarray
    zet: float
    s: np.ndarray
    newton_iterations: int
    residual_max: float


class _Point:
    """A primal-dual point and the residual terms evaluated at it.

    The arrays are allocated once per solve and overwritten in place: at
    ``n ~ 1e5`` fresh temporaries would cost as much as the arithmetic.
    """

    def __init__(self, n: int, m: int) -> None:
        self.x, self.xsi, self.eta = np.empty(n), np.empty(n), np.empty(n)
        self.y, self.lam, self.mu, self.s = np.ones(m), np.ones(m), np.ones(m), np.ones(m)
        self.z = self.zet = 1.0
        # Terms at the point: 1/(u-x), 1/(x-l), their squares, A = (p0 + P^T lam)/(u-x)^2,
        # B = (q0 + Q^T lam)/(x-l)^2, psi'(x) = A - B, x - alpha, beta - x, g(x).
        self.uxinv, self.xlinv, self.ux2, self.xl2 = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        self.A, self.B, self.dpsidx = np.empty(n), np.empty(n), np.empty(n)
        self.xa, self.bx = np.empty(n), np.empty(n)
        self.gvec = np.zeros(m)
        # Residuals of the relaxed KKT conditions and their squared 2-norm.
        self.rex, self.rexsi, self.reeta = np.empty(n), np.empty(n), np.empty(n)
        self.rsmall = np.empty(0)
        self.norm2 = np.inf


class _InteriorPoint:
    """Svanberg's primal-dual Newton iteration on one subproblem, in preallocated buffers."""

    def __init__(self, sp: Subproblem) -> None:
        self.sp = sp
        self.m, self.n = m, n = sp.P.shape
        self.cur, self.trial = _Point(n, m), _Point(n, m)
        self.dx, self.dxsi, self.deta = np.empty(n), np.empty(n), np.empty(n)
        self.xainv, self.bxinv, self.diagx, self.delx = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
        self.tmp = np.empty(n)
        self.GG, self.GQ = np.empty((m, n)), np.empty((m, n))
        self.small = (np.zeros(m), 0.0, np.zeros(m), np.zeros(m), 0.0, np.zeros(m))  # dy dz dlam dmu dzet ds

    # --- residual ----------------------------------------------------------------
    def start(self) -> None:
        """Svanberg's starting point: x mid-box, multipliers 1 or bounded below by 1."""
        sp, pt = self.sp, self.cur
        np.add(sp.alpha, sp.beta, out=pt.x)
        pt.x *= 0.5
        np.subtract(pt.x, sp.alpha, out=pt.xsi)
        np.divide(1.0, pt.xsi, out=pt.xsi)
        np.maximum(pt.xsi, 1.0, out=pt.xsi)
        np.subtract(sp.beta, pt.x, out=pt.eta)
        np.divide(1.0, pt.eta, out=pt.eta)
        np.maximum(pt.eta, 1.0, out=pt.eta)
        pt.mu = np.maximum(1.0, 0.5 * sp.c)

    def evaluate(self, pt: _Point, eps: float) -> None:
        """Compute the terms and the relaxed KKT residual at ``pt``."""
        sp = self.sp
        np.subtract(sp.upp, pt.x, out=pt.uxinv)
        np.divide(1.0, pt.uxinv, out=pt.uxinv)
        np.subtract(pt.x, sp.low, out=pt.xlinv)
        np.divide(1.0, pt.xlinv, out=pt.xlinv)
        np.multiply(pt.uxinv, pt.uxinv, out=pt.ux2)
        np.multiply(pt.xlinv, pt.xlinv, out=pt.xl2)
        np.dot(pt.lam, sp.P, out=pt.A)
        pt.A += sp.p0
        pt.A *= pt.ux2
        np.dot(pt.lam, sp.Q, out=pt.B)
        pt.B += sp.q0
        pt.B *= pt.xl2
        np.subtract(pt.A, pt.B, out=pt.dpsidx)
        np.subtract(pt.x, sp.alpha, out=pt.xa)
        np.subtract(sp.beta, pt.x, out=pt.bx)
        np.subtract(pt.dpsidx, pt.xsi, out=pt.rex)
        pt.rex += pt.eta
        np.multiply(pt.xsi, pt.xa, out=pt.rexsi)
        pt.rexsi -= eps
        np.multiply(pt.eta, pt.bx, out=pt.reeta)
        pt.reeta -= eps
        pt.gvec = sp.P @ pt.uxinv + sp.Q @ pt.xlinv
        self._finish_residual(pt, eps, pt.rex @ pt.rex)

    def relax(self, pt: _Point, eps_old: float, eps: float) -> None:
        """Re-evaluate the residual at ``pt`` for a new relaxation ``eps``."""
        pt.rexsi += eps_old - eps
        pt.reeta += eps_old - eps
        self._finish_residual(pt, eps, pt.rex @ pt.rex)

    def _finish_residual(self, pt: _Point, eps: float, rex2: float) -> None:
        sp = self.sp
        pt.rsmall = np.concatenate(
            (
                sp.c + sp.d * pt.y - pt.mu - pt.lam,
                [sp.a0 - pt.zet - sp.a @ pt.lam, pt.zet * pt.z - eps],
                pt.gvec - sp.a * pt.z - pt.y + pt.s - sp.b,
                pt.mu * pt.y - eps,
                pt.lam * pt.s - eps,
            )
        )
        pt.norm2 = float(rex2 + pt.rexsi @ pt.rexsi + pt.reeta @ pt.reeta + pt.rsmall @ pt.rsmall)

    @staticmethod
    def residual_max(pt: _Point) -> float:
        return max(
            max(float(r.max(initial=-np.inf)), -float(r.min(initial=np.inf)))
            for r in (pt.rex, pt.rexsi, pt.reeta, pt.rsmall)
        )

    # --- Newton step -------------------------------------------------------------
    def direction(self, eps: float) -> float:
        """Solve the reduced Newton system at the current point; return the longest safe step."""
        sp, pt, m, n = self.sp, self.cur, self.m, self.n
        xainv, bxinv, diagx, delx, tmp = self.xainv, self.bxinv, self.diagx, self.delx, self.tmp
        GG, dx, dxsi, deta = self.GG, self.dx, self.dxsi, self.deta
        np.divide(1.0, pt.xa, out=xainv)
        np.divide(1.0, pt.bx, out=bxinv)
        # D_x = psi''(x) + xsi / (x - alpha) + eta / (beta - x), psi'' = 2 (A / (u-x) + B / (x-l))
        np.multiply(pt.A, pt.uxinv, out=diagx)
        np.multiply(pt.B, pt.xlinv, out=tmp)
        diagx += tmp
        diagx *= 2.0
        np.multiply(pt.xsi, xainv, out=tmp)
        diagx += tmp
        np.multiply(pt.eta, bxinv, out=tmp)
        diagx += tmp
        # delta_x = psi'(x) - eps / (x - alpha) + eps / (beta - x)
        np.subtract(bxinv, xainv, out=delx)
        delx *= eps
        delx += pt.dpsidx
        # G = dg/dx = P / (u-x)^2 - Q / (x-l)^2
        np.multiply(sp.P, pt.ux2, out=GG)
        np.multiply(sp.Q, pt.xl2, out=self.GQ)
        GG -= self.GQ
        y, z, lam, mu, zet, s = pt.y, pt.z, pt.lam, pt.mu, pt.zet, pt.s
        diagy = sp.d + mu / y
        dely = sp.c + sp.d * y - lam - eps / y
        delz = sp.a0 - sp.a @ lam - eps / z
        dellamyi = pt.gvec - sp.a * z - y - sp.b + eps / lam + dely / diagy
        diaglamyi = s / lam + 1.0 / diagy
        if m < n:
            dxinv = np.divide(1.0, diagx, out=diagx)
            K = np.empty((m + 1, m + 1))
            for i in range(m):  # G D_x^-1 G^T by rows: cheaper than a (m, n) temporary and a GEMM
                np.multiply(GG[i], dxinv, out=tmp)
                for k in range(i, m):
                    K[i, k] = K[k, i] = tmp @ GG[k]
            K[np.arange(m), np.arange(m)] += diaglamyi
            K[:m, m] = K[m, :m] = sp.a
            K[m, m] = -zet / z
            np.multiply(delx, dxinv, out=delx)  # delx / D_x from here on
            sol = np.linalg.solve(K, np.append(dellamyi - GG @ delx, delz))
            dlam, dz = sol[:m], float(sol[m])
            np.dot(-dlam, GG, out=dx)
            dx *= dxinv
            dx -= delx
        else:
            dlyinv = 1.0 / diaglamyi
            K = np.empty((n + 1, n + 1))
            K[:n, :n] = GG.T @ (GG * dlyinv[:, None])
            K[np.arange(n), np.arange(n)] += diagx
            K[:n, n] = K[n, :n] = -GG.T @ (sp.a * dlyinv)
            K[n, n] = zet / z + sp.a @ (sp.a * dlyinv)
            rhs = np.append(-delx - GG.T @ (dellamyi * dlyinv), -delz + sp.a @ (dellamyi * dlyinv))
            sol = np.linalg.solve(K, rhs)
            dx[:], dz = sol[:n], float(sol[n])
            dlam = (GG @ dx - sp.a * dz + dellamyi) * dlyinv
        # Back-substitution for the eliminated variables.
        dy = (dlam - dely) / diagy
        np.multiply(pt.xsi, dx, out=dxsi)
        np.subtract(eps, dxsi, out=dxsi)
        dxsi *= xainv
        dxsi -= pt.xsi
        np.multiply(pt.eta, dx, out=deta)
        deta += eps
        deta *= bxinv
        deta -= pt.eta
        dmu = (eps - mu * dy) / y - mu
        dzet = (eps - zet * dz) / z - zet
        ds = (eps - s * dlam) / lam - s
        self.small = (dy, dz, dlam, dmu, dzet, ds)
        # The longest step, cut by 1.01, that keeps every positive variable positive.
        worst = [1.0, -1.01 * dz / z, -1.01 * dzet / zet]
        for num, den, sign in ((dx, xainv, -1.0), (dx, bxinv, 1.0)):
            np.multiply(num, den, out=tmp)
            worst.append(1.01 * (-tmp.min() if sign < 0 else tmp.max()))
        for num, den in ((dxsi, pt.xsi), (deta, pt.eta)):
            np.divide(num, den, out=tmp)
            worst.append(-1.01 * tmp.min())
        small = np.concatenate((dy / y, dlam / lam, dmu / mu, ds / s))
        worst.append(-1.01 * float(small.min(initial=0.0)))
        return 1.0 / max(worst)

    def try_step(self, t: float, eps: float) -> None:
        """Set the trial point to the current one plus ``t`` times the direction; evaluate it."""
        cur, trial = self.cur, self.trial
        for v, dv, out in ((cur.x, self.dx, trial.x), (cur.xsi, self.dxsi, trial.xsi),
                           (cur.eta, self.deta, trial.eta)):
            np.multiply(dv, t, out=out)
            out += v
        dy, dz, dlam, dmu, dzet, ds = self.small
        trial.y, trial.z, trial.lam = cur.y + t * dy, cur.z + t * dz, cur.lam + t * dlam
        trial.mu, trial.zet, trial.s = cur.mu + t * dmu, cur.zet + t * dzet, cur.s + t * ds
        self.evaluate(trial, eps)

    def accept(self) -> None:
        self.cur, self.trial = self.trial, self.cur

    def solution(self, iterations: int, resmax: float) -> SubproblemSolution:
        pt = self.cur
        return SubproblemSolution(pt.x, pt.y, pt.z, pt.lam, pt.xsi, pt.eta, pt.mu, pt.zet, pt.s,
                                  iterations, resmax)


@functools.cache
def _blas_controller() -> object | None:
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # an optional speed-up: threadpoolctl comes with scikit-learn
        return None
    return ThreadpoolController()


def _one_blas_thread() -> contextlib.AbstractContextManager:
    """Run BLAS single-threaded: its threads only slow down these ``(m, n)`` products.

    Measured at n = 1e5, m = 3 on two cores: the same step time on an idle
    machine, and 2 to 12 times faster when another process keeps the cores busy.
    """
    controller = _blas_controller()
    return contextlib.nullcontext() if controller is None else controller.limit(limits=1, user_api="blas")


def solve_subproblem(
    sp: Subproblem, *, epsimin: float = 1e-7, max_newton: int = 200, max_halvings: int = 50
) -> SubproblemSolution:
    """Solve an MMA subproblem by the primal-dual interior-point method.

    Parameters
    ----------
    sp : Subproblem
        The subproblem data.
    epsimin : float, optional
        The last relaxation level :math:`\\varepsilon`; levels run
        ``1, 0.1, ...`` while above ``epsimin``.
    max_newton : int, optional
        Newton steps allowed per level; a level ends earlier once the
        residual's max-norm is at most ``0.9 * eps``.
    max_halvings : int, optional
        Step halvings allowed in the line search of one Newton step; the
        last trial is taken even if the residual did not decrease.

    Returns
    -------
    SubproblemSolution
        The primal-dual point of the last level. When :math:`m < n` each
        Newton step costs :math:`O(m^2 n)` arithmetic and no allocation of
        size ``n``.
    """
    with _one_blas_thread():
        return _solve(sp, epsimin, max_newton, max_halvings)


def _solve(sp: Subproblem, epsimin: float, max_newton: int, max_halvings: int) -> SubproblemSolution:
    ip = _InteriorPoint(sp)
    ip.start()
    eps = 1.0
    ip.evaluate(ip.cur, eps)
    iterations = 0
    while True:
        resmax = ip.residual_max(ip.cur)
        steps = 0
        while resmax > 0.9 * eps and steps < max_newton:
            steps += 1
            t = ip.direction(eps)
            for _ in range(max_halvings):
                ip.try_step(t, eps)
                if ip.trial.norm2 <= ip.cur.norm2:
                    break
                t *= 0.5
            ip.accept()
            resmax = ip.residual_max(ip.cur)
        iterations += steps
        if 0.1 * eps <= epsimin:
            break
        ip.relax(ip.cur, eps, 0.1 * eps)
        eps *= 0.1
    return ip.solution(iterations, resmax)
