"""Assembly of scaled element matrices into a precomputed sparsity pattern.

Every global matrix of the analysis has the form
``M = sum_e sum_t c_{t,e} k_t`` (one element matrix ``k_t`` per term, the
same for every element of a structured grid, scaled per element), restricted
to the free dofs. The pattern, and a sparse map ``S_t`` from element
coefficients to the CSR value array, are built once, so each assembly is

.. math::  \\mathrm{data} = \\sum_t S_t c_t

a sparse matrix-vector product, with no COO-to-CSR conversion per call.
The returned matrices share their ``indices``/``indptr`` arrays, which lets
a solver keep its symbolic analysis between calls.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


class PatternAssembler:
    """Assembles ``sum_t c_t k_t`` on the free dofs of a structured grid.

    Parameters
    ----------
    element_dofs : array, shape (nel, nd)
        Global dofs of every element.
    n_dofs : int
        Number of global dofs.
    free : array of bool, shape (n_dofs,)
        Dofs kept in the system (the others are prescribed).
    element_matrices : sequence of arrays, shape (nd, nd)
        The element matrix of each term.
    """

    def __init__(
        self,
        element_dofs: np.ndarray,
        n_dofs: int,
        free: np.ndarray,
        element_matrices: list[np.ndarray],
    ) -> None:
        nel, nd = element_dofs.shape
        self.free = np.asarray(free, dtype=bool)
        self.free_dofs = np.nonzero(self.free)[0]
        self.n_free = int(self.free_dofs.size)
        reduced = np.full(n_dofs, -1, dtype=np.int64)
        reduced[self.free_dofs] = np.arange(self.n_free)
        red = reduced[element_dofs]  # (nel, nd)
        rows = np.repeat(red, nd, axis=1).ravel()
        cols = np.tile(red, (1, nd)).ravel()
        keep = (rows >= 0) & (cols >= 0)
        key = rows[keep] * self.n_free + cols[keep]
        uniq, slot = np.unique(key, return_inverse=True)
        self.nnz = int(uniq.size)
        self.indices = (uniq % self.n_free).astype(np.int32)
        self.indptr = np.searchsorted(uniq // self.n_free, np.arange(self.n_free + 1)).astype(np.int32)
        elem = np.repeat(np.arange(nel), nd * nd)[keep]
        local = np.tile(np.arange(nd * nd), nel)[keep]
        self._maps = [
            sp.csr_matrix((np.asarray(k, dtype=float).ravel()[local], (slot, elem)), shape=(self.nnz, nel))
            for k in element_matrices
        ]

    def assemble(self, *coefficients: np.ndarray) -> sp.csr_matrix:
        """``sum_t c_t k_t`` on the free dofs, for element coefficients ``c_t`` of shape ``(nel,)``."""
        data = self._maps[0] @ coefficients[0]
        for s, c in zip(self._maps[1:], coefficients[1:], strict=True):
            data += s @ c
        mat = sp.csr_matrix((data, self.indices, self.indptr), shape=(self.n_free, self.n_free), copy=False)
        mat.indices, mat.indptr = self.indices, self.indptr  # the very same objects: solvers may key on them
        return mat


def assemble_coo(
    element_dofs: np.ndarray, n_dofs: int, free: np.ndarray, element_matrix: np.ndarray, coefficients: np.ndarray
) -> sp.csr_matrix:
    """The naive way: COO triplets converted to CSR, then sliced to the free dofs.

    Kept as the reference that tests and benchmarks compare
    :class:`PatternAssembler` against.
    """
    nd = element_dofs.shape[1]
    rows = np.repeat(element_dofs, nd, axis=1).ravel()
    cols = np.tile(element_dofs, (1, nd)).ravel()
    vals = (coefficients[:, None] * element_matrix.ravel()[None, :]).ravel()
    full = sp.coo_matrix((vals, (rows, cols)), shape=(n_dofs, n_dofs)).tocsr()
    idx = np.nonzero(free)[0]
    return full[idx][:, idx].tocsr()
