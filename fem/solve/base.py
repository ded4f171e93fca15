"""What every linear-solver backend shares: options, diagnostics, the contract.

Options follow pyamg's convention: a backend is named by a string or by a
pair ``("name", {kwargs})``. Every solve returns a :class:`SolveInfo`; a
solve that misses its tolerance says so (``converged=False`` and a reason)
and is never passed off as converged.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp

from fem.errors import FemError

SolverOption = str | tuple[str, dict]


@dataclass
class SolveInfo:
    """Diagnostics of one (possibly multi right-hand side) solve.

    Attributes
    ----------
    method : str
        Backend name.
    iterations : int
        Krylov iterations (0 for a direct solve).
    relative_residual : float
        ``max_j ||A x_j - b_j|| / ||b_j||`` over the right-hand sides.
    seconds : float
        Wall time of the solve, excluding setup.
    setup_seconds : float
        Wall time spent factorising or building a preconditioner for this
        solve (0 when a previous setup was reused).
    converged : bool
        Whether the tolerance was met.
    reason : str
        Empty when converged, otherwise why not.
    """

    method: str
    iterations: int
    relative_residual: float
    seconds: float
    setup_seconds: float
    converged: bool
    reason: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


def parse_option(option: SolverOption, field: str) -> tuple[str, dict]:
    """Split ``'name'`` or ``('name', {kwargs})`` into name and kwargs."""
    if isinstance(option, str):
        return option, {}
    if isinstance(option, (tuple, list)) and len(option) == 2 and isinstance(option[0], str):
        if not isinstance(option[1], dict):
            raise FemError(f"{field}: the options of {option[0]!r} must be a table, got {option[1]!r}")
        return option[0], dict(option[1])
    raise FemError(f"{field} must be 'name' or ['name', {{options}}], got {option!r}")


def check_kwargs(kwargs: dict, allowed: dict, field: str) -> dict:
    """Merge ``kwargs`` into the defaults ``allowed``; unknown keys are an error."""
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise FemError(f"{field}: unknown option(s) {unknown}; valid options are {sorted(allowed)}")
    out = dict(allowed)
    out.update(kwargs)
    return out


def relative_residual(A: sp.spmatrix, x: np.ndarray, b: np.ndarray, r: np.ndarray | None = None) -> float:
    """``max_j ||A x_j - b_j|| / ||b_j||`` (a zero right-hand side counts its absolute residual)."""
    r = A @ x - b if r is None else r
    nb = np.linalg.norm(b, axis=0)
    nr = np.linalg.norm(r, axis=0)
    rel = np.where(nb > 0, nr / np.where(nb > 0, nb, 1.0), nr)
    return float(np.max(rel))


class LinearSolver(ABC):
    """A backend for symmetric positive definite systems.

    ``prepare(A)`` hands the solver a new matrix (with the same sparsity
    pattern as before, as an optimisation loop does); ``solve(b, x0)``
    solves for one right-hand side ``(n,)`` or several ``(n, k)``, reusing
    whatever ``prepare`` built (a factor, a hierarchy) for every one.
    """

    name: str = "base"

    def __init__(self, tol: float) -> None:
        self.tol = tol
        self.A: sp.csr_matrix | None = None
        self._pending_setup = 0.0

    def prepare(self, A: sp.csr_matrix) -> None:
        t0 = time.perf_counter()
        self.A = A
        self._setup(A)
        self._pending_setup += time.perf_counter() - t0

    def release(self) -> None:
        """Drop the matrix and what was built from it that the next :meth:`prepare` rebuilds anyway (what it can
        reuse, such as a symbolic analysis or a warm start, is kept); a solve before the next ``prepare`` is an
        error."""
        self.A = None

    @abstractmethod
    def _setup(self, A: sp.csr_matrix) -> None: ...

    @abstractmethod
    def _solve(self, b: np.ndarray, x0: np.ndarray | None) -> tuple[np.ndarray, int]: ...

    #: Refinement steps :meth:`solve` may take with :meth:`_correct` while the accuracy check fails.
    polish: int = 0

    def state_dict(self) -> dict:
        """The adaptive state that decides how the next matrix is treated (JSON-able), for checkpoints.

        A resumed optimisation loads it (:meth:`load_state_dict`) so that its next solves take the same path as
        the uninterrupted run's; a backend without such state returns ``{}``.
        """
        return {}

    def load_state_dict(self, state: dict) -> None:
        """Restore what :meth:`state_dict` returned (before the next :meth:`prepare`)."""
        if state:
            raise FemError(f"solver {self.name}: a checkpoint holds solver state {sorted(state)} it does not have")

    def _correct(self, r: np.ndarray) -> tuple[np.ndarray, int]:
        """An approximate solution of ``A d = r`` and its iterations (backends with ``polish > 0``)."""
        raise NotImplementedError

    def _accuracy(self, x: np.ndarray, b: np.ndarray, r: np.ndarray) -> tuple[float, str]:
        """The measure compared with ``tol`` and its name (``r = A x - b``): here the relative residual."""
        return relative_residual(self.A, x, b, r), "relative residual"

    def solve(self, b: np.ndarray, x0: np.ndarray | None = None) -> tuple[np.ndarray, SolveInfo]:
        if self.A is None:
            raise RuntimeError("prepare(A) must be called before solve(b)")
        t0 = time.perf_counter()
        b = np.asarray(b, dtype=float)
        if not np.all(np.isfinite(b)):
            return np.full_like(b, np.nan), self._info(0, np.inf, 0.0, False, "right-hand side is not finite")
        x, iterations = self._solve(b, x0)
        if not np.all(np.isfinite(x)):
            return x, self._info(iterations, np.inf, time.perf_counter() - t0, False, "solution is not finite")
        r = self.A @ x - b
        measure, what = self._accuracy(x, b, r)
        for _ in range(self.polish):  # iterative refinement while the check fails (backends that can)
            if measure <= self.tol:
                break
            dx, steps = self._correct(-r)
            x = x + dx
            iterations += max(steps, 1)
            r = self.A @ x - b
            measure, what = self._accuracy(x, b, r)
        seconds = time.perf_counter() - t0
        res = relative_residual(self.A, x, b, r)
        ok = measure <= self.tol
        reason = "" if ok else f"{what} {measure:.3e} above tolerance {self.tol:.1e}"
        return x, self._info(iterations, res, seconds, ok, reason)

    def _info(self, iterations: int, res: float, seconds: float, ok: bool, reason: str) -> SolveInfo:
        setup, self._pending_setup = self._pending_setup, 0.0
        return SolveInfo(self.name, iterations, res, seconds, setup, ok, reason)
