r"""One function-style interface to the gradient-based optimisers of topology optimisation.

:func:`minimize` solves

.. math::

    \min_x f_0(x) \quad\text{s.t.}\quad f_i(x) \le 0 \;(i = 1..m),\qquad
    x_{\min} \le x \le x_{\max}

with a user function ``evaluate(x) -> (f0, df0dx, fval, dfdx)`` that returns
the objective, its gradient (shape ``(n,)``), the constraint values (shape
``(m,)``) and their gradients (shape ``(m, n)``). Methods:

``"mma"``
    This project's MMA (:class:`fem.optim.mma.MMA`): one evaluation per iteration;
    stops when :math:`\max_j |x^{k+1}_j - x^k_j| <` ``xtol`` or after
    ``max_iter`` iterations.
``"nlopt_mma"``, ``"nlopt_ccsaq"``
    NLopt's LD_MMA and LD_CCSAQ (:mod:`fem.optim.nlopt_mma`), the globally
    convergent, conservative variants: a rejected trial point costs an extra
    evaluation (an inner iteration). Here one iteration is one evaluation
    after the start, inner ones included.

Options (``options`` dict) by method:

- ``"mma"``: ``xtol`` (1e-3) and the :class:`fem.optim.mma.MMA` settings ``move``
  (0.2), ``asyinit`` (0.5), ``asydecr`` (0.7), ``asyincr`` (1.2), ``raa0``
  (1e-5), ``albefa`` (0.1), ``a0`` (1), ``a`` (0), ``c`` (1000), ``d`` (1),
  ``epsimin`` (1e-7).
- ``"nlopt_mma"``, ``"nlopt_ccsaq"``: ``xtol`` (1e-3, absolute, every
  variable), ``xtol_rel`` (0, off), ``ftol_rel`` (0, off), ``ftol_abs`` (0,
  off), ``inner_maxeval`` (0, no cap), ``dual_ftol_rel`` (1e-14; loosen to
  1e-8 or so for large n), ``constraint_tol`` (1e-8).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from fem.errors import FemError
from fem.optim.interface import (
    STATUSES,
    Callback,
    Evaluate,
    OptimizeResult,
    check_int,
    check_real,
    check_vector,
    checked_evaluation,
)
from fem.optim.mma import MMA

__all__ = ["METHODS", "STATUSES", "Callback", "Evaluate", "OptimizeResult", "checked_evaluation", "minimize"]

METHODS = ("mma", "nlopt_mma", "nlopt_ccsaq")
MMA_OPTIONS = (
    "xtol", "move", "asyinit", "asydecr", "asyincr", "raa0", "albefa", "a0", "a", "c", "d", "epsimin",
)
NLOPT_OPTIONS = (
    "xtol", "xtol_rel", "ftol_rel", "ftol_abs", "inner_maxeval", "dual_ftol_rel", "constraint_tol",
)


def minimize(
    evaluate: Evaluate,
    x0: np.ndarray,
    xmin: float | np.ndarray,
    xmax: float | np.ndarray,
    *,
    method: str = "mma",
    max_iter: int,
    options: Mapping[str, object] | None = None,
    callback: Callback | None = None,
) -> OptimizeResult:
    """Minimise ``f0`` subject to ``f_i <= 0`` and box bounds.

    Parameters
    ----------
    evaluate : callable
        ``evaluate(x) -> (f0, df0dx, fval, dfdx)`` with shapes ``()``,
        ``(n,)``, ``(m,)``, ``(m, n)``; ``m`` may be 0.
    x0 : array_like, shape (n,)
        Start point inside ``[xmin, xmax]``.
    xmin, xmax : float or array_like, shape (n,)
        Box bounds.
    method : {"mma", "nlopt_mma", "nlopt_ccsaq"}
        The optimiser (see the module docstring).
    max_iter : int
        The most iterations, >= 1.
    options : dict, optional
        Method options (see the module docstring); unknown names raise.
    callback : callable, optional
        ``callback(iteration, x, f0, fval)`` after every evaluation past the
        start; a true return value stops the run with status ``"stopped"``.

    Returns
    -------
    OptimizeResult
    """
    if method not in METHODS:
        raise FemError(f"method must be one of {list(METHODS)}, got {method!r}")
    max_iter = check_int("max_iter", max_iter, low=1)
    options = dict(options or {})
    valid = MMA_OPTIONS if method == "mma" else NLOPT_OPTIONS
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise FemError(f"unknown option(s) {unknown} for method {method!r}; valid options: {list(valid)}")
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.ndim != 1 or x0.size == 0:
        raise FemError(f"x0 must be a non-empty 1-D array, got shape {x0.shape}")
    n = x0.shape[0]
    lo, hi = check_vector("xmin", xmin, n), check_vector("xmax", xmax, n)
    if np.any(x0 < lo) or np.any(x0 > hi):
        raise FemError("x0 must lie inside [xmin, xmax]; clip the start point into the box")
    first = checked_evaluation(evaluate, x0)
    m = first[2].shape[0]
    if method == "mma":
        return _minimize_mma(evaluate, x0, lo, hi, first, m, max_iter, options, callback)
    from fem.optim.nlopt_mma import NloptCCSA  # NLopt is imported only when used

    opt = NloptCCSA(n, m, lo, hi, algorithm=method.removeprefix("nlopt_"), **options)
    return opt.minimize(evaluate, x0, max_iter=max_iter, callback=callback, first=first)


def _minimize_mma(
    evaluate: Evaluate,
    x: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    first: tuple,
    m: int,
    max_iter: int,
    options: dict,
    callback: Callback | None,
) -> OptimizeResult:
    xtol = check_real("xtol", options.pop("xtol", 1e-3), low=0.0)
    mma = MMA(x.shape[0], m, lo, hi, **options)
    values = first
    status, reason = "max_iter", f"reached max_iter = {max_iter} iterations"
    for it in range(1, max_iter + 1):
        xnew = mma.step(x, *values)
        change = float(np.max(np.abs(xnew - x)))
        x = xnew
        values = checked_evaluation(evaluate, x, m)
        if callback is not None and callback(it, x, values[0], values[2]):
            status, reason = "stopped", f"the callback asked to stop after iteration {it}"
            break
        if change < xtol:
            status, reason = "converged", f"max |x_new - x| = {change:.3g} < xtol = {xtol:g}"
            break
    return OptimizeResult(
        x=x, f0=values[0], fval=values[2], iterations=it, n_evaluations=it + 1,
        status=status, reason=reason, method="mma",
    )
