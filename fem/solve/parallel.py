"""Sparse matrix-vector products on several cores, by blocks of rows.

SciPy's CSR product runs on one core (and releases the interpreter lock while
it runs). Splitting the rows into ``t`` blocks of equal nonzeros, each a view
of the matrix's own arrays (no copy), and multiplying them in ``t`` threads
gives every core a share of the memory traffic that bounds the product:
measured on the paper mesh's stiffness (101,634 rows, 7.7 M nonzeros, an idle
2-core AMD EPYC), 5.8 ms on one thread and 3.1 ms on two.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp

from fem.errors import FemError

#: Matrices with fewer nonzeros than this are multiplied on one thread (a thread hand-off costs ~20 us).
MIN_PARALLEL_NNZ = 200_000

_POOLS: dict[int, ThreadPoolExecutor] = {}


def thread_count(requested: int = 0) -> int:
    """Threads for the products: ``requested`` when positive, else ``OMP_NUM_THREADS`` when set (a worker of a
    parallel set is given its share that way), else the cores this process may run on."""
    if not isinstance(requested, int) or isinstance(requested, bool) or requested < 0:
        raise FemError(f"threads must be a non-negative integer (0: automatic), got {requested!r}")
    if requested:
        return requested
    env = os.environ.get("OMP_NUM_THREADS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _pool(threads: int) -> ThreadPoolExecutor:
    if threads not in _POOLS:
        _POOLS[threads] = ThreadPoolExecutor(threads, thread_name_prefix="gripforge-spmv")
    return _POOLS[threads]


class RowBlocks:
    """``A @ x`` for a CSR matrix, its row blocks multiplied in threads.

    Parameters
    ----------
    A : csr_matrix
    threads : int
        Blocks (and threads); 1, or a matrix below :data:`MIN_PARALLEL_NNZ`, multiplies in the caller.
    """

    def __init__(self, A: sp.csr_matrix, threads: int) -> None:
        self.A = A
        self.shape = A.shape
        if threads <= 1 or A.nnz < MIN_PARALLEL_NNZ:
            self.blocks: list[tuple[int, int, sp.csr_matrix]] = []
            return
        cuts = np.searchsorted(A.indptr, np.linspace(0, A.nnz, threads + 1)[1:-1])
        edges = [0, *sorted(set(int(c) for c in cuts)), A.shape[0]]
        self.blocks = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            if hi > lo:
                start, stop = A.indptr[lo], A.indptr[hi]
                view = sp.csr_matrix((A.data[start:stop], A.indices[start:stop], A.indptr[lo:hi + 1] - start),
                                     shape=(hi - lo, A.shape[1]))
                self.blocks.append((lo, hi, view))
        self._pool = _pool(len(self.blocks))

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        if not self.blocks or x.ndim != 1:
            return self.A @ x
        out = np.empty(self.shape[0], dtype=np.result_type(self.A.dtype, x.dtype))

        def part(block: tuple[int, int, sp.csr_matrix]) -> None:
            lo, hi, view = block
            out[lo:hi] = view @ x

        futures = [self._pool.submit(part, b) for b in self.blocks[1:]]
        part(self.blocks[0])
        for f in futures:
            f.result()
        return out
