"""MKL PARDISO through ctypes: a supernodal sparse Cholesky with reuse.

The library is located by the ``pypardiso`` package (which ships MKL as a
dependency); the calls here are our own so that the matrix is passed with
zero-based indices and without copies, the symbolic analysis (fill-reducing
ordering) is kept while the sparsity pattern stays the same, and only the
numeric factorisation is redone when the values change.
"""

from __future__ import annotations

import ctypes

import numpy as np
import scipy.sparse as sp

from fem.errors import FemError

_MTYPE_SPD = 2


def available() -> bool:
    """Whether MKL PARDISO can be loaded here."""
    try:
        _library()
    except (ImportError, OSError):
        return False
    return True


_LIB = None


def _library():
    global _LIB
    if _LIB is None:
        import pypardiso  # noqa: F401  (imports mkl and finds mkl_rt)
        from pypardiso.pardiso_wrapper import PyPardisoSolver

        lib = PyPardisoSolver().libmkl
        fn = lib.pardiso
        i32 = ctypes.POINTER(ctypes.c_int32)
        fn.argtypes = [ctypes.POINTER(ctypes.c_int64), i32, i32, i32, i32, i32, ctypes.c_void_p,
                       i32, i32, i32, i32, i32, i32, ctypes.c_void_p, ctypes.c_void_p, i32]
        fn.restype = None
        _LIB = fn
    return _LIB


_ERRORS = {
    -1: "input inconsistent", -2: "not enough memory", -3: "reordering problem",
    -4: "zero pivot (the matrix is singular or not positive definite)",
    -5: "unclassified internal error", -6: "reordering failed", -7: "diagonal matrix is singular",
    -8: "32-bit integer overflow", -9: "not enough memory for out-of-core",
}


class Pardiso:
    """A symmetric positive definite PARDISO handle for one sparsity pattern.

    Parameters
    ----------
    single : bool
        Factorise and substitute in float32 (half the memory traffic of the
        factor); the caller refines in float64 (see :mod:`fem.solve.direct`).
    """

    def __init__(self, single: bool = False) -> None:
        self.dtype = np.float32 if single else np.float64
        self._fn = _library()
        self._pt = np.zeros(64, dtype=np.int64)
        self._iparm = np.zeros(64, dtype=np.int32)
        self._iparm[0] = 1  # user-supplied iparm
        self._iparm[1] = 2  # nested dissection (METIS) ordering
        # No iterative refinement inside PARDISO: the caller refines (PCG on a float32 factor, polishing of a
        # solve above its tolerance: fem.solve.direct). PARDISO's own steps cost a substitution each on every
        # solve; on the paper mesh the elastic solve took 0.46-0.57 s without them, 0.85-1.05 s with 2, in the
        # same number of PCG iterations and with results equal to 1e-12.
        self._iparm[7] = 0
        self._iparm[9] = 8  # pivot perturbation 1e-8
        self._iparm[27] = 1 if single else 0  # single-precision factor
        self._iparm[34] = 1  # zero-based indices
        self._pattern: tuple | None = None
        self._pattern_arrays: tuple | None = None
        self._indptr = self._indices = None
        self._upper_mask: np.ndarray | None = None
        self._data: np.ndarray | None = None
        self.n = 0

    def _call(self, phase: int, b: np.ndarray | None = None) -> np.ndarray | None:
        err = ctypes.c_int32(0)
        nrhs = 1 if b is None or b.ndim == 1 else b.shape[1]
        x = None if b is None else np.zeros_like(b, order="F")
        bb = None if b is None else np.asfortranarray(b)
        i32 = ctypes.c_int32
        dummy = np.zeros(1, dtype=self.dtype)
        self._fn(
            self._pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
            ctypes.byref(i32(1)), ctypes.byref(i32(1)), ctypes.byref(i32(_MTYPE_SPD)),
            ctypes.byref(i32(phase)), ctypes.byref(i32(self.n)),
            self._data.ctypes.data if self._data is not None else dummy.ctypes.data,
            self._indptr.ctypes.data_as(ctypes.POINTER(i32)) if self._indptr is not None else None,
            self._indices.ctypes.data_as(ctypes.POINTER(i32)) if self._indices is not None else None,
            None, ctypes.byref(i32(nrhs)), self._iparm.ctypes.data_as(ctypes.POINTER(i32)),
            ctypes.byref(i32(0)),
            bb.ctypes.data if bb is not None else dummy.ctypes.data,
            x.ctypes.data if x is not None else dummy.ctypes.data,
            ctypes.byref(err),
        )
        if err.value != 0:
            raise FemError(f"PARDISO phase {phase} failed: {_ERRORS.get(err.value, err.value)}")
        return x

    def factor(self, A: sp.csr_matrix) -> None:
        """Factorise ``A`` (full symmetric CSR); the analysis is redone only for a new pattern."""
        # The pattern is identified by the memory of its index arrays; holding a
        # reference to them (``_pattern_arrays``) keeps that memory from being
        # recycled by another pattern while this analysis is in use.
        key = (A.indices.__array_interface__["data"][0], A.indptr.__array_interface__["data"][0], A.shape, A.nnz)
        if key != self._pattern:
            if self._pattern is not None:
                self.release()
            A.sort_indices()
            rows = np.repeat(np.arange(A.shape[0], dtype=np.int64), np.diff(A.indptr))
            self._upper_mask = A.indices >= rows
            counts = np.bincount(rows[self._upper_mask], minlength=A.shape[0])
            self._indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
            self._indices = A.indices[self._upper_mask].astype(np.int32)
            self.n = A.shape[0]
            self._data = np.ascontiguousarray(A.data[self._upper_mask], dtype=self.dtype)
            self._call(11)
            self._pattern = key
            self._pattern_arrays = (A.indices, A.indptr)
        else:
            self._data = np.ascontiguousarray(A.data[self._upper_mask], dtype=self.dtype)
        self._call(22)

    @property
    def factor_nonzeros(self) -> int:
        """Nonzeros of the Cholesky factor (after the last factorisation)."""
        return int(self._iparm[17])

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Forward and back substitution for one or several right-hand sides."""
        x = self._call(33, np.asarray(b, dtype=self.dtype))
        return x if self.dtype == np.float64 else x.astype(np.float64)

    def release(self) -> None:
        """Free MKL's memory for this handle."""
        if self._pattern is not None:
            self._call(-1)
            self._pattern = None
            self._pattern_arrays = None

    def __del__(self) -> None:
        try:
            self.release()
        except Exception:  # noqa: BLE001 - never raise from a finaliser
            pass
