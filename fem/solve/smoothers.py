r"""Chebyshev smoothing with a Jacobi or block-Jacobi preconditioner, for multigrid.

For an SPD matrix :math:`A` and a preconditioner :math:`D` (its diagonal, or
its node-block diagonal below), the smoother of degree :math:`k` applies the
Chebyshev polynomial that is smallest on the interval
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

Block Jacobi. For elasticity the dofs of a node are coupled through the
Poisson effect (the elastomers have :math:`\nu = 0.45`), and a point diagonal
ignores that coupling. :math:`D` may instead be the block diagonal
:math:`D = \operatorname{blockdiag}(A_{nn})` of the :math:`3\times 3`
(:math:`2\times 2` in 2D) blocks that couple the free dofs of one node
(smaller where a component is prescribed). Each block is a principal
submatrix of an SPD matrix, hence SPD, and :math:`D^{-1}` is again a
symmetric block-diagonal matrix (:class:`NodeBlocks`), so the polynomial is
symmetric in the :math:`D`-inner product and the V-cycle stays SPD. Its
application costs one sparse product with three entries a row, against the
stiffness's 81.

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


def apply_jacobi(dinv, r):
    """``D^-1 r``: ``dinv`` is a vector (point Jacobi, broadcast against ``r``) or a sparse block-diagonal matrix
    (SciPy, or a torch sparse CSR tensor)."""
    if sp.issparse(dinv) or getattr(dinv, "is_sparse_csr", False):
        return dinv @ r
    return dinv * r


#: Matrix entries examined at a time when the node blocks of a new sparsity pattern are located.
LOCATE_CHUNK_ENTRIES = 4_000_000


class NodeBlocks:
    """The inverse of the node-block diagonal of matrices that share one sparsity pattern.

    Parameters
    ----------
    nodes : array of int, shape (n,)
        The node of each row (dof ``c * node + component`` on the free dofs, in increasing order, so the rows of a
        node are consecutive).

    Notes
    -----
    For the block :math:`B_n = A[I_n, I_n]` of node :math:`n` (its free dofs :math:`I_n`, one to three), the result
    holds :math:`B_n^{-1}` on the same entries. The entries of :math:`A` that fall in the blocks are found once per
    sparsity pattern (the assembly and the Galerkin products keep theirs between designs); a new matrix of the same
    pattern costs a gather, a batched inverse of the ``3 x 3`` blocks and a scatter.
    """

    def __init__(self, nodes: np.ndarray) -> None:
        nodes = np.asarray(nodes)
        if nodes.ndim != 1 or (nodes.size > 1 and np.any(np.diff(nodes) < 0)):
            raise FemError("multigrid: block Jacobi needs the node of each row in increasing order")
        self.nodes = nodes
        first = np.r_[0, np.flatnonzero(np.diff(nodes)) + 1]
        self.block = np.repeat(np.arange(first.size, dtype=np.int32), np.diff(np.r_[first, nodes.size]))  # per row
        self.local = (np.arange(nodes.size) - first[self.block]).astype(np.int8)  # the row's place in its block
        self.size = int(self.local.max()) + 1 if nodes.size else 1
        self._pattern: tuple | None = None

    def _locate(self, A: sp.csr_matrix) -> None:
        """Which entries of ``A``'s pattern lie in a node block, and the pattern of the inverse (compact integer
        types, found by row chunks: at 1 mm the pattern has 60 M entries)."""
        n, step = A.shape[0], max(1, LOCATE_CHUNK_ENTRIES // max(1, A.nnz // max(1, A.shape[0])))
        inside = []
        for lo in range(0, n, step):
            hi = min(n, lo + step)
            start, stop = int(A.indptr[lo]), int(A.indptr[hi])
            rows = np.repeat(np.arange(lo, hi, dtype=np.int32), np.diff(A.indptr[lo:hi + 1]))
            inside.append(start + np.flatnonzero(self.nodes[rows] == self.nodes[A.indices[start:stop]]))
        where = np.concatenate(inside) if inside else np.zeros(0, dtype=np.int64)
        r = (np.searchsorted(A.indptr, where, side="right") - 1).astype(np.int32)  # ``where`` is in row order
        c = A.indices[where].astype(np.int32, copy=False)
        indptr = np.r_[0, np.cumsum(np.bincount(r, minlength=n))].astype(np.int64)
        index = where.astype(np.int32) if A.nnz < 2**31 else where
        self._pattern = (A.indptr, A.indices, index, self.block[r], self.local[r], self.local[c], c, indptr)

    def _same(self, A: sp.csr_matrix) -> bool:
        if self._pattern is None:
            return False
        indptr, indices = self._pattern[:2]
        if A.indptr is indptr and A.indices is indices:
            return True
        return (A.indptr.shape == indptr.shape and A.indices.shape == indices.shape
                and np.array_equal(A.indptr, indptr) and np.array_equal(A.indices, indices))

    def inverse(self, A: sp.csr_matrix) -> sp.csr_matrix:
        """``blockdiag(A)^-1`` as a CSR matrix (float64)."""
        if A.shape[0] != self.nodes.size:
            raise FemError(f"multigrid: block Jacobi was set up for {self.nodes.size} rows, the matrix has "
                           f"{A.shape[0]}")
        if not self._same(A):
            self._locate(A)
        _, _, inside, block, row_local, col_local, cols, indptr = self._pattern
        k = self.size
        M = np.zeros((int(self.block[-1]) + 1 if self.block.size else 0, k, k))
        M[:, np.arange(k), np.arange(k)] = 1.0  # the slots of prescribed components stay identity rows
        M[block, row_local, col_local] = A.data[inside]
        try:
            M = np.linalg.inv(M)
        except np.linalg.LinAlgError:
            raise FemError("multigrid: a node block of the matrix is singular (the matrix is not positive "
                           "definite)") from None
        return sp.csr_matrix((M[block, row_local, col_local], cols, indptr), shape=A.shape)


class ChebyshevSmoother:
    """Jacobi- or block-Jacobi-preconditioned Chebyshev smoothing of one level.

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

    def prepare(self, A: sp.csr_matrix, product=None, blocks: NodeBlocks | None = None) -> None:
        """Take a new matrix: its inverse (block) diagonal and spectral interval.

        ``product``: what computes ``A @ x`` (e.g. :class:`fem.solve.parallel.RowBlocks`), ``A`` itself by default.
        ``blocks``: the rows' nodes, for block Jacobi; point Jacobi when None.
        """
        diag = A.diagonal()
        if not np.all(diag > 0):
            raise FemError("multigrid: a level's matrix has a diagonal entry that is not positive (the matrix is not "
                           "positive definite, or a dof has no stiffness at all)")
        self.A = A if product is None else product
        dtype = getattr(getattr(product, "A", A), "dtype", A.dtype)
        self.dinv = (1.0 / diag).astype(dtype) if blocks is None else blocks.inverse(A).astype(dtype)
        self.hi = self.safety * self._largest_eigenvalue(A)
        self.lo = self.hi / self.ratio

    def _largest_eigenvalue(self, A: sp.csr_matrix) -> float:
        """Power-iteration estimate of ``lambda_max(D^-1 A)`` (from below: the safety factor covers the rest)."""
        x = np.random.default_rng(0).standard_normal(A.shape[0]).astype(self.dinv.dtype)
        lam = 0.0
        for _ in range(self.power_steps):
            y = apply_jacobi(self.dinv, self.A @ x)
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
    against ``b`` or is a sparse block-diagonal matrix (:func:`apply_jacobi`).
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
    d = apply_jacobi(dinv, r) / theta
    for step in range(degree):
        x += d
        if step == degree - 1:
            break
        r -= A @ d
        rho_next = 1.0 / (2.0 * sigma - rho)
        d = rho_next * rho * d + (2.0 * rho_next / delta) * apply_jacobi(dinv, r)
        rho = rho_next
    return x
