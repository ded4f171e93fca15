r"""Chebyshev smoothing with a diagonal (Jacobi) preconditioner, for multigrid.

For an SPD matrix :math:`A` with diagonal :math:`D`, the smoother of degree
:math:`k` applies the Chebyshev polynomial that is smallest on the interval
:math:`[\lambda_{lo}, \lambda_{hi}]` of the spectrum of :math:`D^{-1}A`: with
:math:`\theta = (\lambda_{hi} + \lambda_{lo})/2`,
:math:`\delta = (\lambda_{hi} - \lambda_{lo})/2`, :math:`\sigma = \theta/\delta`
and :math:`\rho_0 = 1/\sigma`,

.. math::

    d_0 = \frac{1}{\theta} D^{-1} r_0, \qquad
    x_{j+1} = x_j + d_j, \qquad r_{j+1} = r_j - A d_j, \\
    \rho_{j+1} = \frac{1}{2\sigma - \rho_j}, \qquad
    d_{j+1} = \rho_{j+1}\rho_j\, d_j + \frac{2\rho_{j+1}}{\delta} D^{-1} r_{j+1}

(Saad, *Iterative Methods for Sparse Linear Systems*, algorithm 12.1). The
error is multiplied by a fixed polynomial in :math:`D^{-1}A`, the same before
and after the coarse correction, so a V-cycle built on it is a symmetric
positive definite preconditioner. The interval is
:math:`[\lambda_{hi}/\text{ratio}, \lambda_{hi}]`: the smoother damps the upper
part of the spectrum and leaves the lower part to the coarse grid. Because
:math:`D^{-1}A` is invariant to a scaling of the coefficients, a contrast of
1e9 between solid and void leaves the smoother's interval where it is.

:math:`\lambda_{hi}` is a power-iteration estimate of the largest eigenvalue of
:math:`D^{-1}A` (an estimate from below) times a safety factor. The iteration
starts from the same seeded vector for every matrix, so the smoother is a
function of the matrix alone (a resumed optimisation solves as the
uninterrupted one did).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from fem.errors import FemError


class ChebyshevSmoother:
    """Jacobi-preconditioned Chebyshev smoothing of one level.

    Parameters
    ----------
    degree : int
        Matrix products per application (1 is damped Jacobi with weight ``1/theta``).
    ratio : float
        ``lambda_hi / lambda_lo`` of the smoothed interval.
    safety : float
        Factor on the power-iteration estimate of ``lambda_max(D^-1 A)``.
    power_steps : int
        Power iterations per new matrix.
    """

    def __init__(self, degree: int = 2, ratio: float = 10.0, safety: float = 1.1, power_steps: int = 10) -> None:
        if not isinstance(degree, int) or degree < 1:
            raise FemError(f"multigrid option degree must be a positive integer, got {degree!r}")
        if not ratio > 1:
            raise FemError(f"multigrid option smoothing_ratio must be above 1, got {ratio!r}")
        self.degree = degree
        self.ratio = float(ratio)
        self.safety = float(safety)
        self.power_steps = int(power_steps)
        self.A = None
        self.dinv: np.ndarray | None = None
        self.hi = self.lo = 0.0

    def prepare(self, A: sp.csr_matrix, product=None) -> None:
        """Take a new matrix: its inverse diagonal and spectral interval.

        ``product``: what computes ``A @ x`` (e.g. :class:`fem.solve.parallel.RowBlocks`), ``A`` itself by default.
        """
        diag = A.diagonal()
        if not np.all(diag > 0):
            raise FemError("multigrid: a level's matrix has a diagonal entry that is not positive (the matrix is not "
                           "positive definite, or a dof has no stiffness at all)")
        self.A = A if product is None else product
        dtype = getattr(getattr(product, "A", A), "dtype", A.dtype)
        self.dinv = (1.0 / diag).astype(dtype)
        self.hi = self.safety * self._largest_eigenvalue(A)
        self.lo = self.hi / self.ratio

    def _largest_eigenvalue(self, A: sp.csr_matrix) -> float:
        """Power-iteration estimate of ``lambda_max(D^-1 A)`` (from below: the safety factor covers the rest)."""
        x = np.random.default_rng(0).standard_normal(A.shape[0]).astype(self.dinv.dtype)
        lam = 0.0
        for _ in range(self.power_steps):
            y = self.dinv * (self.A @ x)
            norm = np.linalg.norm(y)
            if norm == 0:
                break
            lam = float(norm / np.linalg.norm(x))
            x = y / norm
        return lam if lam > 0 else 1.0  # D^-1 A x = 0 only for a singular A, which the coarse factor refuses

    def apply(self, b: np.ndarray, x: np.ndarray | None = None) -> np.ndarray:
        """Smooth ``A x = b`` from ``x`` (zero when None) with ``degree`` Chebyshev steps."""
        return chebyshev(self.A, self.dinv, b, x, self.lo, self.hi, self.degree)


def chebyshev(A, dinv, b, x, lo: float, hi: float, degree: int):
    """``degree`` Jacobi-preconditioned Chebyshev steps on ``A x = b`` over ``[lo, hi]``, from ``x`` (None: zero).

    Written with ``@``, ``*``, ``+``, ``-`` and in-place updates only, so the same steps serve NumPy arrays with
    SciPy matrices and torch tensors with torch sparse matrices (:mod:`fem.solve.torch_cycle`); ``dinv`` broadcasts
    against ``b``.
    """
    theta, delta = 0.5 * (hi + lo), 0.5 * (hi - lo)
    sigma = theta / delta
    rho = 1.0 / sigma
    if x is None:
        r = b + 0  # a copy, of b's kind
        x = b * 0
    else:
        r = b - A @ x
        x = x + 0
    d = dinv * r / theta
    for step in range(degree):
        x += d
        if step == degree - 1:
            break
        r -= A @ d
        rho_next = 1.0 / (2.0 * sigma - rho)
        d = rho_next * rho * d + (2.0 * rho_next / delta) * (dinv * r)
        rho = rho_next
    return x
