r"""Direct sparse solvers: MKL PARDISO when present, SciPy's SuperLU otherwise.

A direct factor is robust to any stiffness contrast (crisp 0/1 designs with
``E_min = 1e-9 E``) and serves every right-hand side of an analysis: the
forward solve and all adjoint solves cost one factorisation.

Precision (PARDISO only):

* ``'double'``: a float64 factor; the solve is one substitution;
* ``'single'``: a float32 factor (about 2-3x faster, half the memory), then
  conjugate gradients in float64 preconditioned by it (:mod:`fem.solve.refine`)
  to the tolerance, warm-started from the previous solution when given;
* ``'auto'``: single while the refinement needs at most ``max_refine``
  iterations, then double (badly conditioned, crisp iterates), and double at
  once if the float32 factor breaks down or its refinement does not converge;
  after ``retry_single`` matrices in double the float32 factor is tried again,
  since one hard matrix says little about the next (a crisp late design of a
  paper-mesh run refined in 3 float32 iterations: 4.1 s per analysis against
  7.6 s in double, measured under load). A retry that fails costs at most a
  float32 factorisation and its refinement on top of the double one, once per
  ``retry_single`` matrices.

Polishing: a solve whose normwise backward error is still above ``tol`` gets
up to ``polish`` steps of iterative refinement with the same factor,
:math:`x \leftarrow x + \hat A^{-1} (b - A x)` (for a float32 factor the
correction is itself PCG-refined to ``refine_tol``), before it is reported as
failed. A factor that is sound but slightly inexact (PARDISO's pivot
perturbation, a float32 refinement stopped by the relative residual while the
backward error is just above ``tol``) is so corrected for the price of a
product with ``A`` and a substitution; a broken factor still fails. Measured:
a paper-mesh run (CPPN start, iteration 229 of 300) failed with a backward
error of 1.07e-10 against 1e-10 before this step.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem.errors import FemError
from fem.solve import pardiso
from fem.solve.base import LinearSolver, SolveInfo
from fem.solve.refine import block_pcg


def _count(value: object, name: str, what: str) -> int:
    """``value`` as a non-negative integer option, or a :class:`FemError` naming it."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise FemError(f"direct solver {name} must be a non-negative integer ({what}), got {value!r}")
    return value


class DirectSolver(LinearSolver):
    """Sparse Cholesky (PARDISO) or LU (SuperLU) factorisation.

    Parameters
    ----------
    backend : {'auto', 'pardiso', 'superlu'}
        ``'auto'`` takes PARDISO where MKL is installed (x86_64), else SuperLU.
    tol : float
        Normwise backward error a solve must reach to count as converged,
        ``||A x - b|| / (||A||_inf ||x|| + ||b||)`` (checked after every solve).
        A sound factorisation gives ~1e-16 however badly conditioned the
        system (a crisp design with a floating island), where the relative
        residual can exceed 1e-6; a broken factor gives ~1.
    precision : {'double', 'single', 'auto'}
        Factor precision (see the module docstring); SuperLU is always double.
    refine_tol : float
        Residual tolerance of the float64 refinement of a float32 factor.
    max_refine : int
        Refinement iterations above which ``'auto'`` turns to double.
    polish : int
        Iterative-refinement steps a solve may take while its backward error is above ``tol``
        (see the module docstring); 0 reports the first substitution as it is.
    retry_single : int
        ``'auto'``: after this many matrices factorised in double, try the float32 factor again
        (0: double for the rest of the run).
    """

    name = "direct"

    def __init__(self, backend: str = "auto", tol: float = 1e-10, precision: str = "auto",
                 refine_tol: float = 1e-8, max_refine: int = 6, polish: int = 3, retry_single: int = 10) -> None:
        super().__init__(tol)
        self.retry_single = _count(retry_single, "retry_single", "matrices")
        self._double_matrices = 0
        self.polish = _count(polish, "polish", "refinement steps")
        if precision not in ("double", "single", "auto"):
            raise FemError(f"direct solver precision must be 'double', 'single' or 'auto', got {precision!r}")
        if backend not in ("auto", "pardiso", "superlu"):
            raise FemError(f"direct solver backend must be 'auto', 'pardiso' or 'superlu', got {backend!r}")
        if backend == "auto":
            backend = "pardiso" if pardiso.available() else "superlu"
        if backend == "pardiso" and not pardiso.available():
            raise FemError("direct solver backend 'pardiso' needs MKL: pip install pypardiso (x86_64 only)")
        self.backend = backend
        self.precision = precision if backend == "pardiso" else "double"
        self.refine_tol = refine_tol
        self.max_refine = max_refine
        self._single = self.precision in ("single", "auto")
        self._switch_pending = False  # 'auto' turns to double at the next matrix
        self._refine_failure: str | None = None
        self._norm_a: float | None = None
        self._pardiso = pardiso.Pardiso(single=self._single) if backend == "pardiso" else None
        self._lu = None
        self.name = f"direct:{backend}" + (":single" if self._single else "")

    def _accuracy(self, x: np.ndarray, b: np.ndarray, r: np.ndarray) -> tuple[float, str]:
        if self._norm_a is None:  # ||A||_inf, the largest absolute row sum
            A = self.A
            nonempty = np.diff(A.indptr) > 0
            sums = np.add.reduceat(np.abs(A.data), A.indptr[:-1][nonempty]) if A.nnz else np.zeros(1)
            self._norm_a = float(sums.max())
        den = self._norm_a * np.abs(x).max(axis=0) + np.abs(b).max(axis=0)
        den = np.where(den > 0, den, 1.0)
        return float(np.max(np.abs(r).max(axis=0) / den)), "backward error"

    def state_dict(self) -> dict:
        """``precision = 'auto'``'s state: the factor's precision, a pending switch, matrices since the switch."""
        return {"single": self._single, "switch_pending": self._switch_pending,
                "double_matrices": self._double_matrices}

    def load_state_dict(self, state: dict) -> None:
        """Continue with the precision state of :meth:`state_dict` (a factor is built at the next matrix)."""
        if not state:
            return
        if bool(state["single"]) != self._single:
            self._use_precision(bool(state["single"]))
        self._switch_pending = bool(state["switch_pending"])
        self._double_matrices = int(state["double_matrices"])

    def _use_precision(self, single: bool) -> None:
        if self._pardiso is not None:
            self._pardiso.release()
        self._single = single
        self._pardiso = pardiso.Pardiso(single=single)
        self.name = "direct:pardiso" + (":single" if single else "")
        self._double_matrices = 0

    def _use_double(self) -> None:
        self._use_precision(False)

    def _setup(self, A: sp.csr_matrix) -> None:
        self._norm_a = None
        if self._switch_pending:
            self._switch_pending = False
            self._use_double()
        elif (self.precision == "auto" and not self._single and self.retry_single
              and self._double_matrices >= self.retry_single):
            self._use_precision(True)  # a hard matrix passed: try the float32 factor again
        if self._pardiso is not None and not self._single:
            self._double_matrices += 1
        if self._pardiso is None:
            self._lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
            return
        try:
            self._pardiso.factor(A)
        except FemError as exc:
            if self._single and self.precision == "single":
                raise FemError(f"{exc}. The float32 factor broke down on this badly conditioned (but valid) system: "
                               "use solver precision 'auto' (falls back to double) or 'double'") from None
            if not (self._single and self.precision == "auto"):
                raise
            self._use_double()
            self._pardiso.factor(A)

    def _solve(self, b: np.ndarray, x0: np.ndarray | None) -> tuple[np.ndarray, int]:
        return self._substitute(b, x0)

    def _correct(self, r: np.ndarray) -> tuple[np.ndarray, int]:
        return self._substitute(r, None)  # polishing (LinearSolver.solve): the same factor on the residual

    def _substitute(self, b: np.ndarray, x0: np.ndarray | None) -> tuple[np.ndarray, int]:
        """One solve with the factor: a substitution, or PCG refinement of the float32 factor."""
        if self._pardiso is None:
            return self._lu.solve(b), 0
        if not self._single:
            return self._pardiso.solve(b), 0
        cols = b[:, None] if b.ndim == 1 else b
        start = None if x0 is None else (x0[:, None] if x0.ndim == 1 else x0)
        maxiter = max(4 * self.max_refine, 20)
        x, iterations, ok = block_pcg(self.A, cols, self._pardiso.solve, self.refine_tol, maxiter, start)
        if not ok and self.precision == "auto":  # this factor cannot serve this matrix: double from now on
            self._use_double()
            self._pardiso.factor(self.A)
            return self._pardiso.solve(b), iterations
        if not ok:
            self._refine_failure = (f"the float32 factor's refinement missed refine_tol {self.refine_tol:.1e} in "
                                    f"{maxiter} iterations (a badly conditioned system: use precision 'auto' or "
                                    "'double')")
        elif self.precision == "auto" and iterations > self.max_refine:
            self._switch_pending = True  # from the next matrix on: this factor still serves this matrix
        return (x[:, 0] if b.ndim == 1 else x), iterations

    def solve(self, b: np.ndarray, x0: np.ndarray | None = None) -> tuple[np.ndarray, SolveInfo]:
        """:meth:`LinearSolver.solve`; a float32 refinement that missed ``refine_tol`` is reported as not converged
        (the normwise backward error alone can pass a badly conditioned system's inaccurate solution)."""
        self._refine_failure = None
        x, info = super().solve(b, x0)
        if self._refine_failure is not None and info.converged:
            info.converged, info.reason = False, self._refine_failure
        return x, info
