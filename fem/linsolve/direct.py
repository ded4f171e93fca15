"""Direct sparse solvers: MKL PARDISO when present, SciPy's SuperLU otherwise.

A direct factor is robust to any stiffness contrast (crisp 0/1 designs with
``E_min = 1e-9 E``) and serves every right-hand side of an analysis: the
forward solve and all adjoint solves cost one factorisation.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem.errors import FemError
from fem.linsolve import pardiso
from fem.linsolve.base import LinearSolver


class DirectSolver(LinearSolver):
    """Sparse Cholesky (PARDISO) or LU (SuperLU) factorisation.

    Parameters
    ----------
    backend : {'auto', 'pardiso', 'superlu'}
        ``'auto'`` takes PARDISO where MKL is installed (x86_64), else SuperLU.
    tol : float
        Relative residual a solve must reach to count as converged (checked
        after every solve; a singular or badly conditioned system fails it).
    """

    name = "direct"

    def __init__(self, backend: str = "auto", tol: float = 1e-6) -> None:
        super().__init__(tol)
        if backend not in ("auto", "pardiso", "superlu"):
            raise FemError(f"direct solver backend must be 'auto', 'pardiso' or 'superlu', got {backend!r}")
        if backend == "auto":
            backend = "pardiso" if pardiso.available() else "superlu"
        if backend == "pardiso" and not pardiso.available():
            raise FemError("direct solver backend 'pardiso' needs MKL: pip install pypardiso (x86_64 only)")
        self.backend = backend
        self.name = f"direct:{backend}"
        self._pardiso = pardiso.Pardiso() if backend == "pardiso" else None
        self._lu = None

    def _setup(self, A: sp.csr_matrix) -> None:
        if self._pardiso is not None:
            self._pardiso.factor(A)
        else:
            self._lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})

    def _solve(self, b: np.ndarray, x0: np.ndarray | None) -> tuple[np.ndarray, int]:
        if self._pardiso is not None:
            return self._pardiso.solve(b), 0
        return self._lu.solve(b), 0
