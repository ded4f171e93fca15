r"""Geometric multigrid-preconditioned conjugate gradients on structured grids.

The hierarchy
-------------
Level 0 is the system on the free dofs. Level :math:`l+1` lives on the grid
with half the elements per axis (:mod:`fem.solve.transfer`, any counts) and
its operator is the Galerkin product

.. math::  A_{l+1} = P_l^T A_l P_l ,

so every coarse operator carries the design's stiffness (solid and void
alike) exactly as seen through linear interpolation; no coarse rediscretisation
of the design is made. Coarsening stops at the first level with at most
``coarse_max`` dofs, which is factorised (PARDISO, float32 where it holds;
SuperLU without MKL): the factor is of a grid :math:`8^{L-1}` times smaller
than the fine one, so memory grows linearly with the fine grid.

The preconditioner is one V-cycle: ``degree`` Chebyshev steps
(:mod:`fem.solve.smoothers`), preconditioned by the inverse of the node
blocks of each level's matrix (``jacobi = 'block'``, elasticity) or its
diagonal, before and after each coarse correction; it is a fixed SPD
operator, so CG applies. Several right-hand sides (the
forward solve and an adjoint) run as independent CG iterations that share
each preconditioner call and stop one by one.

Why few levels and a large coarse level: on crisp 0/1 designs the solid walls
are one to three fine cells thin, and each coarsening sees them only as a
smeared stiffness; the iteration count on such designs grows quickly with
every level below the first, while a coarsest level of ~15k dofs factorises
in a fraction of the fine factor's time and memory. ``coarse_max`` sets the
trade; ``docs/method.md`` (linear solvers) gives the measurements behind the
default.

Recycling
---------
``reuse`` decides what a new matrix (the next design) rebuilds:

* ``'never'``: every level (Galerkin products, smoother intervals, the coarse
  factor);
* ``'always'``: only the finest level's smoother; the coarse levels stay those
  of the last rebuild (a stale but SPD preconditioner: CG stays exact, only its
  iteration count can grow);
* ``'auto'``: as ``'always'``, and everything is rebuilt when a solve needs more
  than ``rebuild_factor`` times the iterations of the first solve after the last
  rebuild, or misses its tolerance.

The default is ``'never'``: an optimiser step changes the void's modulus by
orders of magnitude, and coarse levels of an earlier design then slow CG more
than their rebuild costs (``docs/method.md``). Solves start from ``x0`` when
given (the previous design's displacement and output adjoint).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem.errors import FemError
from fem.solve import pardiso
from fem.solve.base import LinearSolver
from fem.solve.parallel import RowBlocks, thread_count
from fem.solve.refine import block_pcg
from fem.solve.smoothers import ChebyshevSmoother, NodeBlocks
from fem.solve.transfer import GridDofs, grid_prolongation

#: ``engine = 'auto'`` runs CG in torch from this many dofs on (the paper mesh: 101,634 elastic, 29,400 Darcy dofs).
TORCH_MIN_DOFS = 50_000


def _has_torch() -> bool:
    import importlib.util

    return importlib.util.find_spec("torch") is not None


#: Levels at most, whatever ``coarse_max`` (a 2**9 coarsening of any grid this project meshes is one cell).
MAX_LEVELS = 10


class CoarseFactor:
    """The direct solve of the coarsest level: PARDISO (float32, else float64) or SuperLU.

    The factor keeps its symbolic analysis while the coarse matrix keeps its sparsity pattern.
    """

    def __init__(self) -> None:
        self._pardiso: pardiso.Pardiso | None = None
        self._single = True
        self._lu = None
        self.method = ""

    def factor(self, A: sp.csr_matrix) -> None:
        if not pardiso.available():
            self._lu = spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
            self.method = "superlu"
            return
        if self._pardiso is None:
            self._pardiso = pardiso.Pardiso(single=self._single)
        try:
            self._pardiso.factor(A)
        except FemError:
            if not self._single:
                raise
            self._pardiso.release()  # a float32 factor broke down on a badly conditioned coarse matrix
            self._single = False
            self._pardiso = pardiso.Pardiso(single=False)
            self._pardiso.factor(A)
        self.method = "pardiso:single" if self._single else "pardiso"

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self._lu.solve(b) if self._pardiso is None else self._pardiso.solve(b)


def _cast(A: sp.csr_matrix, dtype: type) -> sp.csr_matrix:
    """``A`` with values of ``dtype``, sharing its index arrays (no copy when it has that type already)."""
    if A.dtype == dtype:
        return A
    return sp.csr_matrix((A.data.astype(dtype), A.indices, A.indptr), shape=A.shape)


class _Level:
    """One level: its operator (float64, what the next level is built from), the V-cycle's product with it (in
    the cycle's precision), its smoother, and the transfer to the next coarser level."""

    def __init__(self, A: sp.csr_matrix, dofs: GridDofs, smoother: ChebyshevSmoother, threads: int,
                 dtype: type) -> None:
        self.A = A
        self.product = RowBlocks(_cast(A, dtype), threads)
        self.dofs = dofs
        self.smoother = smoother
        self.P: sp.csr_matrix | None = None
        self.R: sp.csr_matrix | None = None
        self.P_cycle: sp.csr_matrix | None = None
        self.R_cycle: sp.csr_matrix | None = None


class Hierarchy:
    """The multigrid levels of one system and its V-cycle.

    Parameters
    ----------
    dofs : GridDofs
        The finest grid and its free dofs.
    coarse_max : int
        Coarsen until a level has at most this many dofs (then factorise it).
    levels : int
        Number of levels; 0 chooses it by ``coarse_max``.
    degree, smoothing_ratio : int, float
        Chebyshev smoother settings (:class:`fem.solve.smoothers.ChebyshevSmoother`).
    jacobi : {'block', 'point'}
        The smoother's preconditioner: the inverse of the matrix's node blocks (the dofs of one node,
        :class:`fem.solve.smoothers.NodeBlocks`) or of its diagonal; systems of one dof per node use the diagonal
        either way.
    threads : int
        Threads of the large matrix products (:mod:`fem.solve.parallel`; 0: automatic).
    precision : {'single', 'double'}
        Arithmetic of the V-cycle (the Galerkin products are always formed in float64).
    """

    def __init__(self, dofs: GridDofs, coarse_max: int = 20_000, levels: int = 0, degree: int = 2,
                 smoothing_ratio: float = 10.0, threads: int = 0, precision: str = "single",
                 jacobi: str = "block") -> None:
        if precision not in ("single", "double"):
            raise FemError(f"mg option precision must be 'single' or 'double', got {precision!r}")
        if jacobi not in ("block", "point"):
            raise FemError(f"mg option jacobi must be 'block' or 'point', got {jacobi!r}")
        self.jacobi = jacobi
        self._blocks: dict[int, NodeBlocks] = {}  # per depth: they depend on the grid only
        self.fine = dofs
        self.threads = thread_count(threads)
        self.dtype = np.float32 if precision == "single" else np.float64
        self.coarse_max = coarse_max
        self.n_levels = levels
        self.degree = degree
        self.smoothing_ratio = smoothing_ratio
        self.levels: list[_Level] = []
        self.coarse = CoarseFactor()
        self._transfers: list[tuple[sp.csr_matrix, sp.csr_matrix, GridDofs]] = []
        self._patterns: list[tuple[np.ndarray, np.ndarray, tuple]] = []
        self._smoothers = [self._smoother()]

    def _smoother(self) -> ChebyshevSmoother:
        return ChebyshevSmoother(self.degree, self.smoothing_ratio)

    def _node_blocks(self, depth: int, dofs: GridDofs) -> NodeBlocks | None:
        """The node blocks of level ``depth`` for block Jacobi (None: point Jacobi)."""
        if self.jacobi == "point" or dofs.components == 1:
            return None
        if depth not in self._blocks:
            self._blocks[depth] = NodeBlocks(np.flatnonzero(dofs.free) // dofs.components)
        return self._blocks[depth]

    def _coarser(self, level: _Level) -> bool:
        """Whether ``level`` gets a coarser level below it."""
        depth = len(self.levels)
        if self.n_levels:
            return depth < self.n_levels
        return (level.A.shape[0] > self.coarse_max and depth < MAX_LEVELS
                and any(n > 1 for n in level.dofs.shape))

    def _transfer(self, depth: int, dofs: GridDofs) -> tuple[sp.csr_matrix, sp.csr_matrix, GridDofs]:
        """Prolongation, restriction and coarse dofs below level ``depth`` (built once: they depend on the grid)."""
        if depth == len(self._transfers):
            P, coarse = grid_prolongation(dofs)
            self._transfers.append((P, P.T.tocsr(), coarse))
        return self._transfers[depth]

    def build(self, A: sp.csr_matrix) -> None:
        """Every level for the matrix ``A`` (on the free dofs of the finest grid)."""
        if A.shape[0] != int(np.count_nonzero(self.fine.free)):
            raise FemError(f"multigrid: the matrix has {A.shape[0]} rows, the grid has "
                           f"{int(np.count_nonzero(self.fine.free))} free dofs")
        self.release()  # two hierarchies never share the memory; the coarse patterns stay (_same_pattern)
        old = self._patterns
        level = _Level(A, self.fine, self._smoothers[0], self.threads, self.dtype)
        self._set_fine_product(level)
        while True:
            self.levels.append(level)
            if not self._coarser(level):
                break
            depth = len(self.levels)
            level.P, level.R, dofs = self._transfer(depth - 1, level.dofs)
            level.P_cycle, level.R_cycle = _cast(level.P, self.dtype), _cast(level.R, self.dtype)
            coarse_A = _same_pattern(level.R @ (level.A @ level.P), old[depth] if depth < len(old) else None)
            if depth == len(self._smoothers):
                self._smoothers.append(self._smoother())
            level = _Level(coarse_A, dofs, self._smoothers[depth], self.threads, self.dtype)
        for depth, lv in enumerate(self.levels[:-1]):
            lv.smoother.prepare(lv.A, lv.product, self._node_blocks(depth, lv.dofs))
        self.coarse.factor(self.levels[-1].A)
        self._patterns = [(lv.A.indices, lv.A.indptr, lv.A.shape) for lv in self.levels]

    def release(self) -> None:
        """Drop the levels' matrices and products (the coarse patterns stay, for the next :meth:`build`)."""
        if self.levels:
            self._patterns = [(lv.A.indices, lv.A.indptr, lv.A.shape) for lv in self.levels]
        self.levels = []
        self.fine_product = None
        for smoother in self._smoothers:
            smoother.A = None

    def _set_fine_product(self, level: _Level) -> None:
        """``fine_product``: ``A @ x`` with the finest matrix in float64, for the outer CG."""
        self.fine_product = level.product if self.dtype == np.float64 else RowBlocks(level.A, self.threads)

    def replace_finest(self, A: sp.csr_matrix) -> None:
        """Swap in a new finest matrix, keeping the coarse levels (and re-fitting the finest smoother)."""
        self.levels[0].A = A
        self.levels[0].product = RowBlocks(_cast(A, self.dtype), self.threads)
        self._set_fine_product(self.levels[0])
        if len(self.levels) > 1:
            self.levels[0].smoother.prepare(A, self.levels[0].product, self._node_blocks(0, self.levels[0].dofs))
        else:
            self.coarse.factor(A)

    def vcycle(self, b: np.ndarray, depth: int = 0) -> np.ndarray:
        """One V-cycle on ``A_depth x = b`` from ``x = 0`` (a single right-hand side)."""
        level = self.levels[depth]
        if depth == len(self.levels) - 1:
            return self.coarse.solve(b).astype(self.dtype, copy=False)
        x = level.smoother.apply(b)
        r = b - level.product @ x
        x += level.P_cycle @ self.vcycle(level.R_cycle @ r, depth + 1)
        return level.smoother.apply(b, x)

    def apply(self, R: np.ndarray) -> np.ndarray:
        """The preconditioner on each column of ``R`` (shape ``(n, k)``), in float64."""
        out = np.empty(R.shape)
        for j in range(R.shape[1]):
            out[:, j] = self.vcycle(np.ascontiguousarray(R[:, j], dtype=self.dtype))
        return out

    def describe(self) -> list[int]:
        """Dofs per level, finest first."""
        return [lv.A.shape[0] for lv in self.levels]


def _same_pattern(C: sp.csr_matrix, old: tuple[np.ndarray, np.ndarray, tuple] | None) -> sp.csr_matrix:
    """``C`` (sorted), written into the arrays of the old pattern ``(indices, indptr, shape)`` when the two agree,
    so that a factor of the coarsest level keeps its symbolic analysis (PARDISO identifies a pattern by its index
    arrays)."""
    C = C.tocsr()
    C.sort_indices()
    if old is not None:
        indices, indptr, shape = old
        if (shape == C.shape and indices.size == C.nnz and np.array_equal(indptr, C.indptr)
                and np.array_equal(indices, C.indices)):
            return sp.csr_matrix((C.data, indices, indptr), shape=C.shape)
    return C


class _Columns:
    """``A @ X`` one column at a time (SciPy's sparse product with a block is several times slower)."""

    def __init__(self, A) -> None:
        self.A = A

    def __matmul__(self, X: np.ndarray) -> np.ndarray:
        if X.ndim == 1:
            return self.A @ X
        return np.stack([self.A @ X[:, j] for j in range(X.shape[1])], axis=1)


class MultigridSolver(LinearSolver):
    """Conjugate gradients preconditioned by a geometric multigrid V-cycle.

    Parameters
    ----------
    dofs : GridDofs
        The structured grid and free dofs the matrices live on.
    tol : float
        Relative residual ``||b - A x|| / ||b||`` every column must reach.
    maxiter : int
        CG iterations at most; a solve that needs more is reported as not converged.
    coarse_max : int
        Dofs of the coarsest level at most (it is factorised).
    levels : int
        Number of levels (0: as many as ``coarse_max`` asks for).
    degree : int
        Chebyshev smoothing steps before and after each coarse correction.
    smoothing_ratio : float
        ``lambda_hi / lambda_lo`` of the interval the smoother damps.
    jacobi : {'block', 'point'}
        The smoother's preconditioner for elasticity: the inverse of each node's block of the matrix (``'block'``)
        or of its diagonal (``'point'``). Measured on the paper mesh (docs/method.md, 11.1): block Jacobi took 26
        CG iterations where point Jacobi took 40 on a crisp late design, 12 against 14 on the uniform start.
    reuse : {'never', 'always', 'auto'}
        What a new matrix rebuilds (see the module docstring).
    rebuild_factor : float
        ``'auto'``: rebuild when a solve needs more than this times the iterations after the last rebuild.
    threads : int
        Threads of the large sparse products (0: ``OMP_NUM_THREADS`` when set, else the cores).
    precision : {'single', 'double'}
        Arithmetic of the V-cycle; CG, its residuals and the tolerance are always float64.
    engine : {'auto', 'scipy', 'torch'}
        Where CG and the V-cycle run: SciPy on the CPU, or torch (:mod:`fem.solve.torch_cycle`) on ``device``; the
        hierarchy is built by SciPy either way. ``'auto'``: torch for systems of at least
        :data:`TORCH_MIN_DOFS` dofs (its block products read a matrix once for all right-hand sides and use every
        core), SciPy below (where copying the levels to torch costs more than it saves).
    device : {'auto', 'cpu', 'cuda'}
        ``engine = 'torch'``: the torch device (``'auto'``: CUDA when present, else the CPU).
    cg : {'flexible', 'standard'}
        The CG coefficient: ``'flexible'`` (Polak-Ribiere, :func:`fem.solve.refine.block_pcg`), robust to the
        float32 V-cycle's slight asymmetry, or ``'standard'`` (Fletcher-Reeves). Measured on ten crisp paper-mesh
        iterations (``experiments/bench/warm_starts.py``): from projected starts the standard one stagnated at a
        relative residual of 3.4e-4 and hit ``maxiter``, the flexible one converged in every solve (26-32
        iterations); from the shipped warm starts the flexible one took 1.9 % more iterations (docs/results.md).
    """

    name = "mg"

    def __init__(self, dofs: GridDofs, tol: float = 3e-8, maxiter: int = 300, coarse_max: int = 20_000,
                 levels: int = 0, degree: int = 2, smoothing_ratio: float = 10.0, reuse: str = "never",
                 rebuild_factor: float = 1.5, threads: int = 0, precision: str = "single", engine: str = "auto",
                 device: str = "auto", cg: str = "flexible", jacobi: str = "block") -> None:
        super().__init__(tol)
        if cg not in ("flexible", "standard"):
            raise FemError(f"mg option cg must be 'flexible' or 'standard', got {cg!r}")
        self.flexible = cg == "flexible"
        if engine not in ("auto", "scipy", "torch"):
            raise FemError(f"mg option engine must be 'auto', 'scipy' or 'torch', got {engine!r}")
        if engine == "auto":
            engine = "torch" if int(np.count_nonzero(dofs.free)) >= TORCH_MIN_DOFS and _has_torch() else "scipy"
        if device not in ("auto", "cpu", "cuda"):
            raise FemError(f"mg option device must be 'auto', 'cpu' or 'cuda', got {device!r}")
        self._torch = None
        if engine == "torch":
            from fem.solve.torch_cycle import TorchCycle, resolve_device

            self._torch = TorchCycle(resolve_device(device), single=(precision == "single"))
        if not 0 < tol < 1:
            raise FemError(f"mg option tol must be in (0, 1), got {tol!r}")
        for key, value, low in (("maxiter", maxiter, 1), ("coarse_max", coarse_max, 1), ("levels", levels, 0)):
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise FemError(f"mg option {key} must be an integer >= {low}, got {value!r}")
        if reuse not in ("never", "always", "auto"):
            raise FemError(f"mg option reuse must be 'never', 'always' or 'auto', got {reuse!r}")
        if not rebuild_factor >= 1:
            raise FemError(f"mg option rebuild_factor must be at least 1, got {rebuild_factor!r}")
        self.maxiter = maxiter
        self.reuse = reuse
        self.rebuild_factor = float(rebuild_factor)
        # with the torch engine the SciPy side only builds the levels (and estimates the smoothers' intervals): in
        # float64, with no float32 copies of its matrices; the torch copies are in the cycle's precision
        scipy_precision = "double" if self._torch is not None else precision
        self.hierarchy = Hierarchy(dofs, coarse_max, levels, degree, smoothing_ratio, threads, scipy_precision, jacobi)
        self._baseline: int | None = None
        self._stale = True
        self.rebuilds = 0
        self._failure = ""

    def release(self) -> None:
        """:meth:`LinearSolver.release`; with ``reuse = 'never'`` the whole hierarchy goes (not its coarse patterns)."""
        super().release()
        if self.reuse == "never":
            self.hierarchy.release()
            if self._torch is not None:
                self._torch.release()

    def _setup(self, A: sp.csr_matrix) -> None:
        if self._stale or self.reuse == "never" or not self.hierarchy.levels:
            if self._torch is not None:
                self._torch.release()
            self.hierarchy.build(A)
            self.rebuilds += 1
            self._stale = False
            self._baseline = None
        else:
            self.hierarchy.replace_finest(A)
        if self._torch is not None:
            self._torch.load(self.hierarchy)

    def _solve(self, b: np.ndarray, x0: np.ndarray | None) -> tuple[np.ndarray, int]:
        cols = b[:, None] if b.ndim == 1 else b
        start = None if x0 is None else (x0[:, None] if x0.ndim == 1 else x0)
        if self._torch is not None:
            x, iterations, ok = self._torch.pcg(cols, start, self.tol, self.maxiter, self.flexible)
        else:
            product = _Columns(self.hierarchy.fine_product)
            x, iterations, ok = block_pcg(product, cols, self.hierarchy.apply, self.tol, self.maxiter, start,
                                          self.flexible)
        self._failure = "" if ok else f"CG reached maxiter = {self.maxiter}"
        if self.reuse == "auto":
            if self._baseline is None:
                self._baseline = max(iterations, 1)
            elif not ok or iterations > self.rebuild_factor * self._baseline:
                self._stale = True
        return (x[:, 0] if b.ndim == 1 else x), iterations

    def solve(self, b: np.ndarray, x0: np.ndarray | None = None):
        """:meth:`LinearSolver.solve`, naming the levels in the method and the iteration cap in a failure."""
        engine = "" if self._torch is None else f":torch-{self._torch.device}"
        coarse = "dense-cholesky" if self._torch is not None and self._torch.device != "cpu" else \
            self.hierarchy.coarse.method
        self.name = "mg:" + "/".join(str(n) for n in self.hierarchy.describe()) + f":{coarse}{engine}"
        x, info = super().solve(b, x0)
        if not info.converged and self._failure:
            info.reason = f"{info.reason} ({self._failure})"
        return x, info
