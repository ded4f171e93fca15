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
    NLopt's LD_MMA and LD_CCSAQ (:class:`fem.optim.nlopt_mma.NloptCCSA`), the globally
    convergent, conservative variants: a rejected trial point costs an extra
    evaluation (an inner iteration). Here one iteration is one evaluation
    after the start, inner ones included.

Every method is an :class:`fem.optim.interface.Optimizer` whose
:meth:`~fem.optim.interface.Optimizer.minimize` runs it; :func:`minimize`
checks the call, builds the optimiser and runs it, and the design loop
(:mod:`fem.optim.optimize`) runs the same classes. The options (``options``
dict) are the optimiser's settings (:meth:`~fem.optim.interface.Optimizer.options`):

- ``"mma"``: ``xtol`` (1e-3) and the :class:`fem.optim.mma.MMA` settings ``move``
  (0.2), ``asyinit`` (0.5), ``asydecr`` (0.7), ``asyincr`` (1.2), ``raa0``
  (1e-5), ``albefa`` (0.1), ``a0`` (1), ``a`` (0), ``c`` (1000), ``d`` (1),
  ``epsimin`` (1e-7).
- ``"nlopt_mma"``, ``"nlopt_ccsaq"``: ``xtol`` (1e-3, absolute, every
  variable), ``xtol_rel`` (0, off), ``ftol_rel`` (0, off), ``ftol_abs`` (0,
  off), ``inner_maxeval`` (0, no cap), ``dual_ftol_rel`` (1e-14; loosen to
  1e-8 or so for large n), ``constraint_tol`` (1e-8), ``restarts`` (2).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from fem.errors import FemError
from fem.optim.interface import (
    STATUSES,
    Callback,
    Evaluate,
    Optimizer,
    OptimizeResult,
    check_int,
    check_vector,
    checked_evaluation,
)
from fem.optim.mma import MMA

__all__ = ["METHODS", "STATUSES", "Callback", "Evaluate", "OptimizeResult", "checked_evaluation", "minimize",
           "optimizer_class"]

METHODS = ("mma", "nlopt_mma", "nlopt_ccsaq")


def optimizer_class(method: str) -> type[Optimizer]:
    """The :class:`fem.optim.interface.Optimizer` behind ``method`` (NLopt is imported only when asked for)."""
    if method not in METHODS:
        raise FemError(f"method must be one of {list(METHODS)}, got {method!r}")
    if method == "mma":
        return MMA
    from fem.optim.nlopt_mma import NloptCCSA

    return NloptCCSA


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
    cls = optimizer_class(method)
    max_iter = check_int("max_iter", max_iter, low=1)
    options = dict(options or {})
    valid = [name for name in cls.options() if name != "algorithm"]  # the method names the algorithm
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise FemError(f"unknown option(s) {unknown} for method {method!r}; valid options: {valid}")
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.ndim != 1 or x0.size == 0:
        raise FemError(f"x0 must be a non-empty 1-D array, got shape {x0.shape}")
    n = x0.shape[0]
    lo, hi = check_vector("xmin", xmin, n), check_vector("xmax", xmax, n)
    if np.any(x0 < lo) or np.any(x0 > hi):
        raise FemError("x0 must lie inside [xmin, xmax]; clip the start point into the box")
    first = checked_evaluation(evaluate, x0)
    if method != "mma":
        options["algorithm"] = method.removeprefix("nlopt_")
    opt = cls(n, first[2].shape[0], lo, hi, **options)
    return opt.minimize(evaluate, x0, max_iter=max_iter, callback=callback, first=first)
