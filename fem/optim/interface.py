"""What every optimiser behind :func:`fem.optim.optimizers.minimize` shares: the call and result types, and checks.

``evaluate(x) -> (f0, df0dx, fval, dfdx)`` is the problem, ``callback`` the
observer, :class:`OptimizeResult` the outcome and :class:`Optimizer` the base
of every optimiser (its size, its box and the one call
:meth:`Optimizer.minimize`); the checks validate settings and arrays, each
raising :class:`fem.errors.FemError` with a message that names the setting,
the accepted range and the value received. The optimiser modules
(:mod:`fem.optim.mma`, :mod:`fem.optim.nlopt_mma`), the dispatcher
(:mod:`fem.optim.optimizers`) and the design loop (:mod:`fem.optim.optimize`)
all import from here, so no optimiser module imports another.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass, fields

import numpy as np

from fem.errors import FemError


def check_int(name: str, value: object, *, low: int) -> int:
    """Return ``value`` as an int, requiring an integer ``>= low``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        raise FemError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def check_real(
    name: str,
    value: object,
    *,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """Return ``value`` as a float, requiring a finite number in the given interval."""
    interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        v = float(value)
        ok = (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    if not ok:
        raise FemError(f"{name} must be a finite number in {interval}, got {value!r}")
    return v


def check_vector(name: str, value: object, n: int, *, low: float = -math.inf) -> np.ndarray:
    """Return a scalar or length-``n`` sequence as a float64 array of shape ``(n,)``.

    Every entry must be finite and ``>= low``.
    """
    try:
        arr = np.array(np.broadcast_to(np.asarray(value, dtype=np.float64), (n,)))
    except (TypeError, ValueError):
        raise FemError(
            f"{name} must be a number or a sequence of {n} numbers, got shape {np.shape(value)}"
        ) from None
    if not np.all(np.isfinite(arr)) or np.any(arr < low):
        bound = "" if low == -math.inf else f" and >= {low:g}"
        raise FemError(f"{name} entries must be finite{bound}, got {value!r}")
    return arr


def check_array(name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
    """Return ``value`` as a finite float64 array of exactly ``shape``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise FemError(f"{name} must be a numeric array of shape {shape}, got {type(value).__name__}") from None
    if arr.shape != shape:
        raise FemError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise FemError(f"{name} must be finite; it holds NaN or inf")
    return arr


#: ``evaluate(x) -> (f0, df0dx, fval, dfdx)``.
Evaluate = Callable[[np.ndarray], tuple]
#: ``callback(iteration, x, f0, fval) -> bool | None``; returning True stops the run.
Callback = Callable[[int, np.ndarray, float, np.ndarray], "bool | None"]

#: Final states of a run.
STATUSES = ("converged", "max_iter", "stopped", "failed")


@dataclass(frozen=True)
class OptimizeResult:
    """The outcome of :func:`fem.optim.optimizers.minimize`.

    Attributes
    ----------
    x : ndarray, shape (n,)
        The returned design: the last iterate (``"mma"``) or the best
        point NLopt found.
    f0 : float
        Objective value at ``x``.
    fval : ndarray, shape (m,)
        Constraint values at ``x`` (feasible where ``<= 0``).
    iterations : int
        Optimiser iterations done (see the module docstring per method).
    n_evaluations : int
        Calls of ``evaluate``, the start included.
    status : str
        One of ``"converged"``, ``"max_iter"``, ``"stopped"`` (by the
        callback) and ``"failed"``.
    reason : str
        Why the run ended, in words.
    method : str
        The method that ran.
    """

    x: np.ndarray
    f0: float
    fval: np.ndarray
    iterations: int
    n_evaluations: int
    status: str
    reason: str
    method: str

    @property
    def max_constraint(self) -> float:
        """The largest constraint value, ``-inf`` without constraints."""
        return float(np.max(self.fval, initial=-np.inf))


def checked_evaluation(evaluate: Evaluate, x: np.ndarray, m: int | None = None) -> tuple:
    """Call ``evaluate(x)`` and check its four outputs' shapes and finiteness.

    ``m`` is the number of constraints when known; with ``None`` it is taken
    from ``fval``. Returns ``(f0, df0dx, fval, dfdx)`` as float and float64
    arrays.
    """
    out = evaluate(x)
    if not isinstance(out, tuple) or len(out) != 4:
        raise FemError("evaluate(x) must return a tuple (f0, df0dx, fval, dfdx)")
    n = x.shape[0]
    f0 = check_real("evaluate f0", np.asarray(out[0]).item() if np.size(out[0]) == 1 else out[0])
    df0dx = check_array("evaluate df0dx", out[1], (n,))
    if m is None:
        m = np.shape(out[2])[0] if np.ndim(out[2]) == 1 else None
        if m is None:
            raise FemError(f"evaluate fval must have shape (m,), got {np.shape(out[2])}")
    fval = check_array("evaluate fval", out[2], (m,))
    dfdx = out[3] if m or np.size(out[3]) else np.zeros((0, n))
    dfdx = check_array("evaluate dfdx", dfdx, (m, n))
    return f0, df0dx, fval, dfdx


@dataclass(eq=False, repr=False)
class Optimizer:
    """The problem every optimiser is built for, and the call that solves it.

    Parameters
    ----------
    n : int
        Number of design variables, >= 1.
    m : int
        Number of inequality constraints :math:`f_i(x) \\le 0`, >= 0.
    xmin, xmax : float or array_like, shape (n,)
        Box bounds, ``xmin < xmax`` everywhere (stored as float64 arrays of shape ``(n,)``).

    Notes
    -----
    An optimiser is a dataclass that adds its settings as keyword-only fields
    (:meth:`options` lists them), checks them in ``__post_init__`` after this
    class's checks, and implements ``_iterate(evaluate, x0, max_iter, callback,
    first)``, the iterations of :meth:`minimize` after its checks.
    """

    n: int
    m: int
    xmin: float | np.ndarray
    xmax: float | np.ndarray

    def __post_init__(self) -> None:
        self.n = check_int("n", self.n, low=1)
        self.m = check_int("m", self.m, low=0)
        self.xmin = check_vector("xmin", self.xmin, self.n)
        self.xmax = check_vector("xmax", self.xmax, self.n)
        if np.any(self.xmax <= self.xmin):
            j = int(np.argmax(self.xmax <= self.xmin))
            raise FemError(f"xmax must exceed xmin everywhere; at index {j}: xmin={self.xmin[j]}, "
                           f"xmax={self.xmax[j]}")

    @classmethod
    def options(cls) -> tuple[str, ...]:
        """The names of the optimiser's settings (its keyword-only parameters), in their order."""
        return tuple(f.name for f in fields(cls) if f.init and f.kw_only)

    def minimize(
        self,
        evaluate: Evaluate,
        x0: np.ndarray,
        *,
        max_iter: int,
        callback: Callback | None = None,
        first: tuple | None = None,
    ) -> OptimizeResult:
        """Minimise from ``x0`` for at most ``max_iter`` iterations.

        Parameters
        ----------
        evaluate : callable
            ``evaluate(x) -> (f0, df0dx, fval, dfdx)``; an exception it raises ends the run and
            propagates unchanged.
        x0 : array_like, shape (n,)
            Start point inside ``[xmin, xmax]``.
        max_iter : int
            The most iterations, >= 1 (what an iteration is, each optimiser says).
        callback : callable, optional
            ``callback(iteration, x, f0, fval)`` after every new evaluation; a true return value
            stops the run with status ``"stopped"``.
        first : tuple, optional
            The already checked evaluation at ``x0``, which saves one call.

        Returns
        -------
        OptimizeResult
        """
        max_iter = check_int("max_iter", max_iter, low=1)
        x0 = np.array(x0, dtype=np.float64)
        if x0.shape != (self.n,) or np.any(x0 < self.xmin) or np.any(x0 > self.xmax):
            raise FemError(f"x0 must have shape ({self.n},) and lie inside [xmin, xmax]; "
                           "clip the start point into the box")
        return self._iterate(evaluate, x0, max_iter, callback, first)

    def _iterate(self, evaluate: Evaluate, x0: np.ndarray, max_iter: int, callback: Callback | None,
                 first: tuple | None) -> OptimizeResult:
        """The iterations of :meth:`minimize`, from a checked copy of ``x0``."""
        raise NotImplementedError
