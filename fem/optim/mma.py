r"""Svanberg's method of moving asymptotes (MMA) as an ask-tell optimiser.

The problem is

.. math::

    \min_x f_0(x) \quad\text{s.t.}\quad f_i(x) \le 0,\; i = 1..m, \qquad
    x_{\min} \le x \le x_{\max},

posed, as in Svanberg (1987) and his 2007 notes "MMA and GCMMA - two methods
for nonlinear optimization", with artificial variables :math:`y \ge 0, z \ge
0` that keep every subproblem feasible:

.. math::

    \min_{x,y,z} f_0(x) + a_0 z + \sum_i \big(c_i y_i + \tfrac12 d_i y_i^2\big)
    \quad\text{s.t.}\quad f_i(x) - a_i z - y_i \le 0.

With :math:`a_0 = 1, a_i = 0` and large :math:`c_i` (1000 here) the
artificial variables vanish at any feasible solution of the original problem.

One outer iteration :math:`k` (one :meth:`MMA.step`) does the following.

*Asymptotes.* For :math:`k \le 2`, :math:`l = x - s_0 (x_{\max} - x_{\min})`
and :math:`u = x + s_0 (x_{\max} - x_{\min})` with :math:`s_0` = ``asyinit``.
Afterwards, per variable, :math:`\gamma` = ``asydecr`` if :math:`(x^k -
x^{k-1})(x^{k-1} - x^{k-2}) < 0` (oscillation), ``asyincr`` if it is
:math:`> 0` and 1 otherwise, and

.. math::

    l^k = x^k - \gamma (x^{k-1} - l^{k-1}),\qquad u^k = x^k + \gamma (u^{k-1} - x^{k-1}),

kept between 0.01 and 10 box widths from :math:`x^k`.

*Bounds.* :math:`\alpha = \max(x_{\min}, l + \texttt{albefa}(x - l), x -
\texttt{move}(x_{\max} - x_{\min}))` and :math:`\beta` symmetrically.

*Approximation.* Every :math:`f_i`, :math:`i = 0..m`, is replaced by

.. math::

    \tilde f_i(x) = \sum_j \Big(\frac{p_{ij}}{u_j - x_j} + \frac{q_{ij}}{x_j - l_j}\Big) + r_i,
    \quad
    p_{ij} = (u_j - x^k_j)^2 \big(1.001\, (\partial_j f_i)^+ + 0.001\, (\partial_j f_i)^-
    + \rho / (x_{\max,j} - x_{\min,j})\big),

:math:`q_{ij}` alike with :math:`(x^k_j - l_j)^2` and the roles of
:math:`(\cdot)^+, (\cdot)^-` swapped, :math:`\rho` = ``raa0``, and :math:`r_i`
such that :math:`\tilde f_i(x^k) = f_i(x^k)`. The approximation matches value
and gradient at :math:`x^k` and is convex and separable; it is solved by
:func:`fem.optim.mma_subproblem.solve_subproblem`, whose Newton steps cost
:math:`O(n)` for few constraints.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from fem.errors import FemError
from fem.optim.interface import (
    Callback,
    Evaluate,
    Optimizer,
    OptimizeResult,
    check_array,
    check_real,
    check_vector,
    checked_evaluation,
)
from fem.optim.mma_subproblem import Subproblem, SubproblemSolution, solve_subproblem

#: The keys of :meth:`MMA.state_dict`.
STATE_KEYS = ("iteration", "xold1", "xold2", "low", "upp")

# Asymptotes stay between these multiples of the box width from x (Svanberg 2007).
_ASYMPTOTE_MIN = 0.01
_ASYMPTOTE_MAX = 10.0


@dataclass(eq=False, repr=False, kw_only=True)
class MMA(Optimizer):
    """The method of moving asymptotes, one outer iteration per :meth:`step`.

    Its problem (``n``, ``m``, ``xmin``, ``xmax``) is :class:`fem.optim.interface.Optimizer`'s; its settings:

    Parameters
    ----------
    xtol : float, optional
        :meth:`minimize` stops (``"converged"``) when a step changes every variable by less than
        this; 0 disables. :meth:`step` does not use it.
    move : float, optional
        Move limit as a fraction of the box width ``xmax - xmin``, in (0, 1].
    asyinit : float, optional
        Initial asymptote distance as a fraction of the box width, in (0, 1].
    asydecr : float, optional
        Factor that narrows the asymptotes of an oscillating variable, in (0, 1).
    asyincr : float, optional
        Factor that widens the asymptotes of a monotone variable, >= 1.
    raa0 : float, optional
        Regularisation :math:`\\rho` of the approximation's curvature, > 0.
    albefa : float, optional
        How close to an asymptote the subproblem bounds may come, in (0, 1).
    a0 : float, optional
        Weight of :math:`z` in the objective, > 0.
    a, c, d : float or array_like, shape (m,), optional
        Coefficients of the artificial variables, all >= 0, ``c + d > 0``.
    epsimin : float, optional
        Final relaxation of the subproblem's KKT conditions, in (0, 0.1).

    Notes
    -----
    :meth:`minimize` iterates one :meth:`step` and one evaluation of the new
    iterate per iteration. It ends ``"converged"`` when a step changes every
    variable by less than ``xtol``, ``"max_iter"`` after ``max_iter``
    iterations and ``"stopped"`` when the callback, called after every
    evaluation of a new iterate, returns true; the result is the last iterate.

    The optimiser keeps only the state of :meth:`state_dict`; a run resumed
    from a saved state (:meth:`load_state_dict`, then :meth:`minimize` from the
    last iterate) reproduces the uninterrupted run bit for bit.

    Svanberg's constants assume well-scaled functions. The curvature term
    ``raa0 / (xmax - xmin)`` is added to every sensitivity: when sensitivities
    are O(1/n), as for functions normalised to O(1) over n ~ 1e5 densities, it
    dominates and shortens the steps (about half, measured at n = 1e5);
    pass ``raa0`` about ``1e-5 / n`` there. The subproblem stops at
    relaxation ``epsimin``, which leaves a variable at an active bound about
    ``epsimin / |df/dx_j|`` inside it. Near an interior optimum (no active
    constraint or bound) the asymptotes shrink to their floor of 0.01 box
    widths and the iterates may end in a 2-cycle of that size; the
    conservative NLopt variants (:mod:`fem.optim.nlopt_mma`) converge there.
    """

    xtol: float = 1e-3
    move: float = 0.2
    asyinit: float = 0.5
    asydecr: float = 0.7
    asyincr: float = 1.2
    raa0: float = 1e-5
    albefa: float = 0.1
    a0: float = 1.0
    a: float | np.ndarray = 0.0
    c: float | np.ndarray = 1000.0
    d: float | np.ndarray = 1.0
    epsimin: float = 1e-7

    def __post_init__(self) -> None:
        super().__post_init__()
        self.xtol = check_real("xtol", self.xtol, low=0.0)
        self.move = check_real("move", self.move, low=0.0, high=1.0, low_open=True)
        self.asyinit = check_real("asyinit", self.asyinit, low=0.0, high=1.0, low_open=True)
        self.asydecr = check_real("asydecr", self.asydecr, low=0.0, high=1.0, low_open=True, high_open=True)
        self.asyincr = check_real("asyincr", self.asyincr, low=1.0)
        self.raa0 = check_real("raa0", self.raa0, low=0.0, low_open=True)
        self.albefa = check_real("albefa", self.albefa, low=0.0, high=1.0, low_open=True, high_open=True)
        self.a0 = check_real("a0", self.a0, low=0.0, low_open=True)
        self.a = check_vector("a", self.a, self.m, low=0.0)
        self.c = check_vector("c", self.c, self.m, low=0.0)
        self.d = check_vector("d", self.d, self.m, low=0.0)
        if np.any(self.c + self.d <= 0.0):
            raise FemError("c + d must be positive for every constraint; raise c (e.g. 1000) or d (e.g. 1)")
        self.epsimin = check_real("epsimin", self.epsimin, low=0.0, high=0.1, low_open=True, high_open=True)
        self.iteration = 0
        nan = np.full(self.n, np.nan)
        self.xold1, self.xold2, self.low, self.upp = nan.copy(), nan.copy(), nan.copy(), nan.copy()
        self.last_solution: SubproblemSolution | None = None

    # --- the iterations ----------------------------------------------------------
    def _iterate(self, evaluate: Evaluate, x: np.ndarray, max_iter: int, callback: Callback | None,
                 first: tuple | None) -> OptimizeResult:
        """:meth:`minimize`: one :meth:`step` and one evaluation of the new iterate per iteration (see the Notes)."""
        values = checked_evaluation(evaluate, x, self.m) if first is None else first
        status, reason = "max_iter", f"reached max_iter = {max_iter} iterations"
        for it in range(1, max_iter + 1):
            xnew = self.step(x, *values)
            change = float(np.max(np.abs(xnew - x)))
            x = xnew
            values = checked_evaluation(evaluate, x, self.m)
            if callback is not None and callback(it, x, values[0], values[2]):
                status, reason = "stopped", f"the callback asked to stop after iteration {it}"
                break
            if change < self.xtol:
                status, reason = "converged", f"max |x_new - x| = {change:.3g} < xtol = {self.xtol:g}"
                break
        return OptimizeResult(
            x=x, f0=values[0], fval=values[2], iterations=it, n_evaluations=it + 1,
            status=status, reason=reason, method="mma",
        )

    # --- one outer iteration -----------------------------------------------------
    def step(
        self, x: np.ndarray, f0: float, df0dx: np.ndarray, fval: np.ndarray, dfdx: np.ndarray
    ) -> np.ndarray:
        """Return the next iterate from the values and gradients at ``x``.

        Parameters
        ----------
        x : ndarray, shape (n,)
            The current iterate, inside ``[xmin, xmax]``.
        f0 : float
            Objective value at ``x`` (checked; MMA itself needs only its gradient).
        df0dx : ndarray, shape (n,)
            Objective gradient.
        fval : ndarray, shape (m,)
            Constraint values :math:`f_i(x)`; feasible means ``fval <= 0``.
        dfdx : ndarray, shape (m, n)
            Constraint gradients, one row per constraint.

        Returns
        -------
        ndarray, shape (n,)
            The minimiser of the MMA subproblem, inside ``[xmin, xmax]`` and
            within ``move * (xmax - xmin)`` of ``x``. The multipliers and
            diagnostics of the subproblem are left in :attr:`last_solution`.
        """
        n, m = self.n, self.m
        x = check_array("x", x, (n,))
        check_real("f0", f0)
        df0dx = check_array("df0dx", df0dx, (n,))
        fval = check_array("fval", fval, (m,))
        dfdx = check_array("dfdx", dfdx, (m, n))
        width = self.xmax - self.xmin
        tol = 1e-12 * width
        if np.any(x < self.xmin - tol) or np.any(x > self.xmax + tol):
            raise FemError("x must lie inside [xmin, xmax]; clip the start point into the box")
        x = np.clip(x, self.xmin, self.xmax)

        low, upp = self._asymptotes(x, width)
        alpha = np.maximum.reduce([self.xmin, low + self.albefa * (x - low), x - self.move * width])
        beta = np.minimum.reduce([self.xmax, upp - self.albefa * (upp - x), x + self.move * width])
        ux2 = (upp - x) ** 2
        xl2 = (x - low) ** 2
        reg = self.raa0 / np.maximum(width, 1e-5)
        p0, q0 = _split_gradient(df0dx, reg)
        P, Q = _split_gradient(dfdx, reg)
        p0 *= ux2
        q0 *= xl2
        P *= ux2
        Q *= xl2
        b = P @ (1.0 / (upp - x)) + Q @ (1.0 / (x - low)) - fval
        sp = Subproblem(low, upp, alpha, beta, p0, q0, P, Q, b, self.a0, self.a, self.c, self.d)
        sol = solve_subproblem(sp, epsimin=self.epsimin)

        self.iteration += 1
        self.xold2 = self.xold1
        self.xold1 = x.copy()
        self.low, self.upp = low, upp
        self.last_solution = sol
        return np.clip(sol.x, alpha, beta)

    def _asymptotes(self, x: np.ndarray, width: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.iteration < 2:
            return x - self.asyinit * width, x + self.asyinit * width
        trend = (x - self.xold1) * (self.xold1 - self.xold2)
        gamma = np.ones(self.n)
        gamma[trend > 0.0] = self.asyincr
        gamma[trend < 0.0] = self.asydecr
        low = x - gamma * (self.xold1 - self.low)
        upp = x + gamma * (self.upp - self.xold1)
        low = np.clip(low, x - _ASYMPTOTE_MAX * width, x - _ASYMPTOTE_MIN * width)
        upp = np.clip(upp, x + _ASYMPTOTE_MIN * width, x + _ASYMPTOTE_MAX * width)
        return low, upp

    # --- checkpointing ---------------------------------------------------------
    def state_dict(self) -> dict[str, int | np.ndarray]:
        """Return the optimiser state as an int and float arrays of shape (n,).

        Keys are ``iteration`` (outer iterations done), ``xold1`` and ``xold2``
        (the two previous iterates) and ``low``, ``upp`` (the last asymptotes);
        arrays not yet defined hold NaN. The dict can be saved with
        :func:`numpy.savez` and passed back to :meth:`load_state_dict`.
        """
        return {
            "iteration": int(self.iteration),
            "xold1": self.xold1.copy(),
            "xold2": self.xold2.copy(),
            "low": self.low.copy(),
            "upp": self.upp.copy(),
        }

    def load_state_dict(self, state: Mapping[str, object]) -> None:
        """Restore a state returned by :meth:`state_dict` (or loaded from ``np.savez``)."""
        keys = set(state)
        if keys != set(STATE_KEYS):
            missing = sorted(set(STATE_KEYS) - keys)
            extra = sorted(keys - set(STATE_KEYS))
            raise FemError(f"MMA state needs exactly the keys {list(STATE_KEYS)}; "
                           f"missing {missing}, unknown {extra}")
        iteration = np.asarray(state["iteration"])
        if iteration.shape != () or not np.issubdtype(iteration.dtype, np.integer) or iteration < 0:
            raise FemError(f"MMA state 'iteration' must be an integer >= 0, got {state['iteration']!r}")
        arrays = {}
        for key in STATE_KEYS[1:]:
            arr = np.array(state[key], dtype=np.float64)
            if arr.shape != (self.n,):
                raise FemError(f"MMA state {key!r} must have shape ({self.n},), got {arr.shape}")
            arrays[key] = arr
        self.iteration = int(iteration)
        self.xold1, self.xold2 = arrays["xold1"], arrays["xold2"]
        self.low, self.upp = arrays["low"], arrays["upp"]
        self.last_solution = None


def _split_gradient(grad: np.ndarray, reg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return ``1.001 g+ + 0.001 g- + reg`` and ``0.001 g+ + 1.001 g- + reg``."""
    plus = np.maximum(grad, 0.0)
    minus = np.maximum(-grad, 0.0)
    common = 0.001 * (plus + minus) + reg
    return plus + common, minus + common


__all__ = ["MMA", "STATE_KEYS"]
