"""Smoothed-aggregation AMG preconditioned conjugate gradients (pyamg).

For elasticity the near-nullspace is the rigid-body modes (3 in 2D, 6 in
3D), restricted to the free dofs; for a scalar (Darcy) problem it is the
constant. The hierarchy can be reused across calls:

* ``reuse='never'``: a new hierarchy for every matrix;
* ``reuse='always'``: the first hierarchy serves every later matrix, with
  its finest level swapped for the new matrix (a stale but symmetric
  preconditioner, so CG stays correct and only convergence can suffer);
* ``reuse='auto'``: as 'always', but rebuilt when a solve needs more than
  ``rebuild_factor`` times the iterations of the solve right after the last
  rebuild, or misses its tolerance.

Solves start from ``x0`` when given (warm start).
"""

from __future__ import annotations

import numpy as np
import pyamg
import scipy.sparse as sp

from fem.errors import FemError
from fem.solve.base import LinearSolver


def rigid_body_modes(coords: np.ndarray) -> np.ndarray:
    """Rigid-body modes of nodal displacements, shape ``(dim * n_nodes, 3 or 6)``.

    Translations along each axis and infinitesimal rotations
    ``u = omega x (X - X_c)`` about the centroid.
    """
    n, dim = coords.shape
    x = coords - coords.mean(axis=0)
    if dim == 2:
        modes = np.zeros((2 * n, 3))
        modes[0::2, 0] = 1.0
        modes[1::2, 1] = 1.0
        modes[0::2, 2] = -x[:, 1]
        modes[1::2, 2] = x[:, 0]
        return modes
    modes = np.zeros((3 * n, 6))
    for c in range(3):
        modes[c::3, c] = 1.0
    for col, (a, b) in enumerate(((0, 1), (1, 2), (2, 0)), start=3):
        modes[a::3, col] = -x[:, b]
        modes[b::3, col] = x[:, a]
    return modes


class AMGSolver(LinearSolver):
    """pyamg smoothed aggregation as a CG preconditioner.

    Parameters
    ----------
    near_nullspace : array, shape (n, k) or None
        Near-nullspace candidates on the solver's dofs (None: constant).
    tol : float
        Relative residual tolerance of CG.
    maxiter : int
        CG iteration cap; a solve that reaches it is reported not converged.
    strength : str or tuple
        pyamg strength-of-connection option, e.g. ``('symmetric', {'theta': 0.1})``.
    reuse : {'never', 'always', 'auto'}
        Hierarchy reuse policy (see the module docstring).
    rebuild_factor : float
        Growth of the iteration count that triggers a rebuild under 'auto'.
    max_coarse : int
        Size of the coarsest level (solved directly).
    """

    name = "amg"

    def __init__(
        self,
        near_nullspace: np.ndarray | None = None,
        tol: float = 1e-8,
        maxiter: int = 500,
        strength: str | tuple = ("symmetric", {"theta": 0.0}),
        reuse: str = "auto",
        rebuild_factor: float = 1.5,
        max_coarse: int = 1000,
    ) -> None:
        super().__init__(tol)
        if reuse not in ("never", "always", "auto"):
            raise FemError(f"amg option reuse must be 'never', 'always' or 'auto', got {reuse!r}")
        if not (0 < tol < 1):
            raise FemError(f"amg option tol must be in (0, 1), got {tol}")
        self.B = near_nullspace
        self.maxiter = int(maxiter)
        self.strength = tuple(strength) if isinstance(strength, list) else strength
        self.reuse = reuse
        self.rebuild_factor = rebuild_factor
        self.max_coarse = max_coarse
        self.ml = None
        self._baseline_iterations: int | None = None
        self._stale = True
        self.rebuilds = 0

    def _setup(self, A: sp.csr_matrix) -> None:
        if self.ml is None or self.reuse == "never" or self._stale:
            self.ml = pyamg.smoothed_aggregation_solver(
                A, B=self.B, strength=self.strength, max_coarse=self.max_coarse
            )
            coarsest = self.ml.levels[-1].A
            self.ml.coarse_solver(coarsest, np.zeros(coarsest.shape[0]))  # pyamg builds its pseudo-inverse lazily:
            # build it here, so that the setup is billed to setup_seconds and not to the first solve
            self._baseline_iterations = None
            self._stale = False
            self.rebuilds += 1
        else:
            self.ml.levels[0].A = A

    def _solve(self, b: np.ndarray, x0: np.ndarray | None) -> tuple[np.ndarray, int]:
        cols = b[:, None] if b.ndim == 1 else b
        starts = None if x0 is None else (x0[:, None] if x0.ndim == 1 else x0)
        xs, worst = [], 0
        for j in range(cols.shape[1]):
            res: list[float] = []
            x = self.ml.solve(
                cols[:, j], x0=None if starts is None else starts[:, j], tol=self.tol,
                maxiter=self.maxiter, accel="cg", residuals=res,
            )
            xs.append(x)
            worst = max(worst, len(res) - 1)
        self._update_policy(worst)
        x = np.stack(xs, axis=1)
        return (x[:, 0] if b.ndim == 1 else x), worst

    def _update_policy(self, iterations: int) -> None:
        if self.reuse != "auto":
            return
        if self._baseline_iterations is None:
            self._baseline_iterations = max(iterations, 1)
        elif iterations > self.rebuild_factor * self._baseline_iterations or iterations >= self.maxiter:
            self._stale = True
