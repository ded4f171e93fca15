r"""NLopt's conservative MMA (LD_MMA) and CCSAQ (LD_CCSAQ) behind :func:`fem.optim.optimizers.minimize`.

Both are Svanberg's globally convergent "conservative convex separable
approximation" methods (Svanberg 2002): a trial point whose approximations
underestimate the true objective or constraints is rejected, the
approximation is made more conservative and the subproblem solved again (an
*inner iteration*, one more evaluation). LD_MMA uses MMA's moving-asymptote
approximation; LD_CCSAQ a separable quadratic one. NLopt solves the
subproblem's dual with its own optimiser, whose relative tolerance is
``dual_ftol_rel``.

NLopt calls the objective and the constraints separately at the same point;
:class:`_Evaluations` caches the last evaluation so that both cost one call
of ``evaluate``, and keeps the best point seen, which is what a run
interrupted by the callback returns.
"""

from __future__ import annotations

from dataclasses import dataclass

import nlopt
import numpy as np

from fem.errors import FemError
from fem.optim.interface import Callback, Evaluate, Optimizer, OptimizeResult, check_int, check_real, checked_evaluation

#: NLopt algorithm per name.
ALGORITHMS = {"mma": nlopt.LD_MMA, "ccsaq": nlopt.LD_CCSAQ}

_CONVERGED = {
    nlopt.SUCCESS: "NLopt reported success",
    nlopt.STOPVAL_REACHED: "NLopt reached the stop value",
    nlopt.FTOL_REACHED: "the objective changed less than ftol_rel / ftol_abs",
    nlopt.XTOL_REACHED: "x changed less than xtol / xtol_rel",
}


class _Evaluations:
    """``evaluate`` with a one-point cache, a call count and the best point seen.

    The best point is the feasible one (every ``fval <= constraint_tol``)
    with the lowest objective, or, while none is feasible, the one with the
    smallest largest constraint value.
    """

    def __init__(self, evaluate: Evaluate, m: int, constraint_tol: float, callback: Callback | None) -> None:
        self.evaluate, self.m, self.tol, self.callback = evaluate, m, constraint_tol, callback
        self.count = 0
        self.last_key: bytes | None = None
        self.last: tuple | None = None
        self.best_key: bytes | None = None
        self.best: tuple | None = None
        self.best_x: np.ndarray | None = None
        self.error: BaseException | None = None
        self.stopped = False

    def seed(self, x: np.ndarray, values: tuple) -> None:
        self.count += 1
        self._record(x, values)

    def __call__(self, x: np.ndarray) -> tuple:
        key = x.tobytes()
        if key == self.last_key:
            return self.last
        x = np.array(x, dtype=np.float64)
        try:  # an exception must not pass through NLopt, which would report it as its own failure
            values = self.lookup(x)
            stop = self.callback is not None and self.callback(self.count - 1, x, values[0], values[2])
        except Exception as exc:
            self.error = exc
            raise nlopt.ForcedStop from exc
        if stop:
            self.stopped = True
            raise nlopt.ForcedStop
        return values

    def lookup(self, x: np.ndarray) -> tuple:
        """Evaluate at ``x`` (no callback), count it and record it."""
        values = checked_evaluation(self.evaluate, x, self.m)
        self.count += 1
        self._record(x, values)
        return values

    def _record(self, x: np.ndarray, values: tuple) -> None:
        self.last_key, self.last = x.tobytes(), values
        if self.best is None or self._rank(values) < self._rank(self.best):
            self.best_key, self.best, self.best_x = self.last_key, values, x.copy()

    def _rank(self, values: tuple) -> tuple[int, float]:
        worst = float(np.max(values[2], initial=-np.inf))
        return (0, values[0]) if worst <= self.tol else (1, worst)

    # The two functions NLopt calls.
    def objective(self, x: np.ndarray, grad: np.ndarray) -> float:
        f0, df0dx, _, _ = self(x)
        if grad.size:
            grad[:] = df0dx
        return f0

    def constraints(self, result: np.ndarray, x: np.ndarray, grad: np.ndarray) -> None:
        _, _, fval, dfdx = self(x)
        result[:] = fval
        if grad.size:
            grad[:, :] = dfdx


@dataclass(eq=False, repr=False, kw_only=True)
class NloptCCSA(Optimizer):
    """NLopt's LD_MMA or LD_CCSAQ with this project's settings and result type.

    Its problem (``n``, ``m``, ``xmin``, ``xmax``) is :class:`fem.optim.interface.Optimizer`'s; its settings:

    Parameters
    ----------
    algorithm : {"mma", "ccsaq"}
        NLopt's LD_MMA or LD_CCSAQ.
    xtol : float
        Stop when every variable changes by less than this (NLopt's
        ``xtol_abs``); 0 disables.
    xtol_rel, ftol_rel, ftol_abs : float
        NLopt's relative-x, relative-f and absolute-f tolerances; 0 disables.
    inner_maxeval : int
        Cap on inner iterations per outer iteration (``set_param``); 0 = no cap.
    dual_ftol_rel : float
        Relative tolerance of NLopt's dual subproblem solve, in (0, 1).
    constraint_tol : float
        Tolerance of ``f_i(x) <= 0`` for feasibility, >= 0.
    restarts : int
        When NLopt reports convergence at a point better than the one it started from, start it again from its best
        point, at most this many times (while the evaluation budget lasts); it stops for good when a run ends where
        it began. LD_MMA started outside the feasible set can stop on ``xtol`` a few steps after reaching it, far
        from the optimum (a convex quadratic with one linear constraint: f = 2.49 against 0.743), while started from
        that point it converges; a restart costs the evaluations of one confirming run when the point is optimal.
    """

    algorithm: str = "mma"
    xtol: float = 1e-3
    xtol_rel: float = 0.0
    ftol_rel: float = 0.0
    ftol_abs: float = 0.0
    inner_maxeval: int = 0
    dual_ftol_rel: float = 1e-14
    constraint_tol: float = 1e-8
    restarts: int = 2

    def __post_init__(self) -> None:
        if self.algorithm not in ALGORITHMS:
            raise FemError(f"algorithm must be one of {list(ALGORITHMS)}, got {self.algorithm!r}")
        super().__post_init__()
        self.xtol = check_real("xtol", self.xtol, low=0.0)
        self.xtol_rel = check_real("xtol_rel", self.xtol_rel, low=0.0)
        self.ftol_rel = check_real("ftol_rel", self.ftol_rel, low=0.0)
        self.ftol_abs = check_real("ftol_abs", self.ftol_abs, low=0.0)
        self.inner_maxeval = check_int("inner_maxeval", self.inner_maxeval, low=0)
        self.dual_ftol_rel = check_real("dual_ftol_rel", self.dual_ftol_rel, low=0.0, high=1.0,
                                        low_open=True, high_open=True)
        self.constraint_tol = check_real("constraint_tol", self.constraint_tol, low=0.0)
        self.restarts = check_int("restarts", self.restarts, low=0)

    def _build(self, evals: _Evaluations, max_iter: int) -> nlopt.opt:
        opt = nlopt.opt(ALGORITHMS[self.algorithm], self.n)
        opt.set_lower_bounds(self.xmin)
        opt.set_upper_bounds(self.xmax)
        opt.set_min_objective(evals.objective)
        if self.m:
            opt.add_inequality_mconstraint(evals.constraints, np.full(self.m, self.constraint_tol))
        opt.set_maxeval(max_iter + 1)  # NLopt counts the start point
        if self.xtol:
            opt.set_xtol_abs(self.xtol)
        opt.set_xtol_rel(self.xtol_rel)
        opt.set_ftol_rel(self.ftol_rel)
        opt.set_ftol_abs(self.ftol_abs)
        opt.set_param("inner_maxeval", self.inner_maxeval)
        opt.set_param("dual_ftol_rel", self.dual_ftol_rel)
        return opt

    def _iterate(self, evaluate: Evaluate, x0: np.ndarray, max_iter: int, callback: Callback | None,
                 first: tuple | None) -> OptimizeResult:
        """:meth:`minimize`: NLopt from ``x0`` for at most ``max_iter`` evaluations past the start.

        ``callback(iteration, x, f0, fval)`` runs after every new evaluation (the start's too, as
        iteration 0, unless ``first`` is given); a true return value stops the run with the best point
        so far.
        """
        evals = _Evaluations(evaluate, self.m, self.constraint_tol, callback)
        if first is not None:
            evals.seed(x0, first)
        xopt, start, restarts = None, x0, 0
        try:
            while True:
                start_key = evals.best_key
                opt = self._build(evals, max_iter - max(evals.count - 1, 0))
                xopt = opt.optimize(start)
                code = opt.last_optimize_result()
                budget_left = evals.count - 1 < max_iter
                if not (code in _CONVERGED and restarts < self.restarts and budget_left
                        and evals.best_key != start_key):
                    break
                restarts += 1  # converged somewhere better than its start: confirm from there
                start = evals.best_x.copy()
                evals.last_key, evals.last = evals.best_key, evals.best  # the restart's first call is cached
            if code in _CONVERGED:
                status, reason = "converged", _CONVERGED[code]
            elif code == nlopt.MAXEVAL_REACHED:
                status, reason = "max_iter", f"reached max_iter = {max_iter} evaluations past the start"
            else:
                status, reason = "failed", f"NLopt returned code {code}"
        except nlopt.ForcedStop:
            if evals.error is not None:
                raise evals.error from None
            status, reason = "stopped", f"the callback asked to stop after iteration {evals.count - 1}"
        except nlopt.RoundoffLimited:
            status, reason = "failed", "NLopt: roundoff errors limited progress; the best point is returned"
        except (RuntimeError, ValueError) as exc:  # NLopt's generic failure or invalid arguments
            status, reason = "failed", f"NLopt failed: {exc}"
        iterations = max(evals.count - 1, 0)
        x, values = self._returned_point(evals, xopt)
        return OptimizeResult(
            x=x, f0=values[0], fval=values[2], iterations=iterations, n_evaluations=evals.count,
            status=status, reason=reason, method=f"nlopt_{self.algorithm}",
        )

    @staticmethod
    def _returned_point(evals: _Evaluations, xopt: np.ndarray | None) -> tuple[np.ndarray, tuple]:
        """NLopt's answer (or, after an interruption, the best point) and its values."""
        if xopt is None:
            return evals.best_x, evals.best
        key = np.asarray(xopt, dtype=np.float64).tobytes()
        if key == evals.best_key:
            return evals.best_x, evals.best
        if key == evals.last_key:
            return np.array(xopt, dtype=np.float64), evals.last
        x = np.array(xopt, dtype=np.float64)
        return x, evals.lookup(x)
