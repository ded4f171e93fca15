"""Linear-solver backends, chosen by option in pyamg's ``('name', {kwargs})`` style.

Backends
--------
``'direct'``
    Sparse factorisation (MKL PARDISO Cholesky, or SciPy SuperLU where MKL is
    absent). Options: ``backend`` ('auto' | 'pardiso' | 'superlu'), ``tol``
    (normwise backward error check, default 1e-10), ``precision`` ('auto' (default), 'double', 'single'
    : a float32 factor refined by CG in float64), ``refine_tol`` (1e-8),
    ``max_refine`` (6), ``polish`` (3: refinement steps while the backward error is above ``tol``),
    ``retry_single`` (10: matrices in double after which 'auto' tries the float32 factor again).
``'amg'``
    pyamg smoothed-aggregation preconditioned CG with the rigid-body modes as
    near-nullspace. Options: ``tol`` (1e-8), ``maxiter`` (500), ``strength``
    (('symmetric', {'theta': 0.0})), ``reuse`` ('never' | 'always' | 'auto'),
    ``rebuild_factor`` (1.5), ``max_coarse`` (1000).
``'mg'``
    Geometric multigrid-preconditioned CG on the scene's structured grid
    (:mod:`fem.solve.multigrid`): Galerkin coarse levels by linear interpolation,
    Chebyshev smoothing preconditioned by the matrix's node blocks, a factorised coarsest level. Options: ``tol``
    (3e-8, relative residual), ``maxiter`` (300), ``coarse_max`` (20000 dofs on the
    coarsest level), ``levels`` (0: by ``coarse_max``), ``degree`` (2 smoothing
    steps), ``smoothing_ratio`` (10), ``reuse`` ('never' | 'always' | 'auto'),
    ``rebuild_factor`` (1.5), ``threads`` (0: ``OMP_NUM_THREADS`` or the cores), ``precision``
    ('single' | 'double': the V-cycle's arithmetic; CG is float64), ``engine`` ('auto' | 'scipy' | 'torch': where CG
    and the cycle run; 'auto' is torch from 50,000 dofs on), ``device`` ('auto' | 'cpu' | 'cuda', for the torch engine),
    ``cg`` ('flexible' | 'standard': the Polak-Ribiere or Fletcher-Reeves coefficient; flexible is robust to the
    float32 cycle's slight asymmetry), ``jacobi`` ('block' | 'point': the smoother's preconditioner, the inverse of
    each node's block of the matrix or of its diagonal).
``'auto'``
    ``'mg'`` for systems of at least :data:`AUTO_MG_DOFS` free dofs, ``'direct'`` below, each with its
    defaults (no options): measured on the paper mesh (101,634 elastic dofs), a run's grey phase took 1.8x
    and its crisp phase 1.7x less time with ``'mg'`` than with ``'direct'``, to the same cost
    (``experiments/bench/optimize.json``, the fourth of four runs, 1.8-2.0x over both phases; the others in
    docs/results.md); at 4 mm (13,182 dofs) ``'mg'`` would be its coarsest level alone, a factor and CG.
"""

from __future__ import annotations

import numpy as np

from fem.errors import FemError
from fem.solve.amg import AMGSolver, rigid_body_modes
from fem.solve.base import LinearSolver, SolveInfo, SolverOption, check_kwargs, parse_option
from fem.solve.direct import DirectSolver
from fem.solve.multigrid import MultigridSolver
from fem.solve.transfer import GridDofs

__all__ = ["AMGSolver", "DirectSolver", "GridDofs", "LinearSolver", "MultigridSolver", "SolveInfo", "SolverOption",
           "make_solver", "rigid_body_modes"]

#: ``'auto'`` chooses ``'mg'`` from this many free dofs on.
AUTO_MG_DOFS = 50_000

_DIRECT_DEFAULTS = {"backend": "auto", "tol": 1e-10, "precision": "auto", "refine_tol": 1e-8, "max_refine": 6,
                    "polish": 3, "retry_single": 10}
_AMG_DEFAULTS = {"tol": 1e-8, "maxiter": 500, "strength": ("symmetric", {"theta": 0.0}), "reuse": "auto",
                 "rebuild_factor": 1.5, "max_coarse": 1000}
_MG_DEFAULTS = {"tol": 3e-8, "maxiter": 300, "coarse_max": 20_000, "levels": 0, "degree": 2, "smoothing_ratio": 10.0,
                "reuse": "never", "rebuild_factor": 1.5, "threads": 0, "precision": "single",
                "engine": "auto", "device": "auto", "cg": "flexible", "jacobi": "block"}


def make_solver(option: SolverOption, near_nullspace: np.ndarray | None = None,
                field: str = "solver", grid_dofs: GridDofs | None = None) -> LinearSolver:
    """Build a backend from ``'name'`` or ``('name', {kwargs})``.

    ``grid_dofs`` (the structured grid and free dofs of the system) is what ``'mg'`` coarsens.
    """
    name, kwargs = parse_option(option, field)
    if name == "auto":
        if kwargs:
            raise FemError(f"{field}: 'auto' takes no options (it picks 'direct' or 'mg' with their defaults); name "
                           "the solver to give options, e.g. ['mg', {{tol = 1e-8}}]")
        large = grid_dofs is not None and int(np.count_nonzero(grid_dofs.free)) >= AUTO_MG_DOFS
        name = "mg" if large else "direct"
    if name == "direct":
        return DirectSolver(**check_kwargs(kwargs, _DIRECT_DEFAULTS, f"{field} 'direct'"))
    if name == "amg":
        return AMGSolver(near_nullspace=near_nullspace, **check_kwargs(kwargs, _AMG_DEFAULTS, f"{field} 'amg'"))
    if name == "mg":
        options = check_kwargs(kwargs, _MG_DEFAULTS, f"{field} 'mg'")
        if grid_dofs is None:
            raise FemError(f"{field}: the 'mg' solver needs the system's structured grid; use 'direct' or 'amg' here")
        return MultigridSolver(grid_dofs, **options)
    raise FemError(f"{field}: unknown solver {name!r}; choose 'direct', 'mg', 'amg' or 'auto'")
