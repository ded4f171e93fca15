"""Geometric multigrid (fem.solve.multigrid): transfer, V-cycle convergence, contrast, analysis, gradients."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from fem.analysis import Model
from fem.errors import FemError
from fem.mesh.grid import Grid
from fem.physics.assembly import PatternAssembler
from fem.physics.elements import ElementMatrices
from fem.scene import scene_from_dict
from fem.solve import GridDofs, make_solver
from fem.solve.multigrid import Hierarchy
from fem.solve.transfer import axis_prolongation, coarse_positions, grid_prolongation
from tests.fem.scenes import small_gripper
from tests.fem.test_gradients import _check


# --- transfer -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 2, 3, 5, 6, 7, 25])
def test_axis_prolongation_interpolates_linear_functions_exactly(n: int) -> None:
    P = axis_prolongation(n)
    pos = coarse_positions(n)
    assert P.shape == (n + 1, pos.size) and pos[0] == 0 and pos[-1] == n
    assert np.all(np.diff(pos) >= 1) and np.all(np.diff(pos) <= 2)
    fine = np.arange(n + 1, dtype=float)
    np.testing.assert_allclose(P @ pos.astype(float), fine, atol=1e-14)  # the coordinate
    np.testing.assert_allclose(P @ np.ones(pos.size), np.ones(n + 1), atol=1e-14)  # a constant
    assert np.all(P.toarray() >= 0)


def test_grid_prolongation_reproduces_trilinear_fields_on_the_free_dofs() -> None:
    grid = Grid((5, 4, 3), (1.0, 2.0, 0.5))
    free = np.ones(grid.n_dofs, dtype=bool)
    free[: 3 * (grid.shape[0] + 1)] = False  # a row of nodes prescribed
    P, coarse = grid_prolongation(GridDofs(grid.shape, 3, free))
    assert coarse.shape == (3, 2, 2)
    # u = (x y, z, 1 + x) is linear in each coordinate, so interpolated exactly; the coarse nodes sit on fine
    # nodes 0, 2, 4, 5 along x (5 elements): their coordinates come through the positions
    fine_nodes = np.array(np.unravel_index(np.arange(grid.n_nodes), grid.node_shape, order="F")).T
    coarse_nodes = np.array(np.unravel_index(np.arange(int(np.prod([n + 1 for n in coarse.shape]))),
                                             [n + 1 for n in coarse.shape], order="F")).T
    positions = [coarse_positions(n) for n in grid.shape]
    coarse_xyz = np.stack([positions[a][coarse_nodes[:, a]] * grid.h[a] for a in range(3)], axis=1)
    fine_xyz = fine_nodes * np.array(grid.h)

    def values(xyz: np.ndarray) -> np.ndarray:
        x, y, z = xyz.T
        return np.stack([x * y, z, 1 + x], axis=1).ravel()
    np.testing.assert_allclose(P @ values(coarse_xyz)[coarse.free], values(fine_xyz)[free], atol=1e-12)


# --- the V-cycle -------------------------------------------------------------------------------------------
def _poisson(n: int) -> tuple[sp.csr_matrix, GridDofs]:
    grid = Grid((n, n, n), (1.0 / n,) * 3)
    ke = ElementMatrices(grid.h, 0.3, "solid").conductance
    free = grid.node_coords[:, 2] > 0  # pressure fixed on the face z = 0
    return PatternAssembler(grid.element_nodes, grid.n_nodes, free, [ke]).assemble(np.ones(grid.n_elements)), \
        GridDofs(grid.shape, 1, free)


def _elastic(n: int, modulus: np.ndarray | None = None) -> tuple[sp.csr_matrix, GridDofs]:
    grid = Grid((n, n, 2 * n), (1.0 / n,) * 3)
    ke = ElementMatrices(grid.h, 0.3, "solid").stiffness
    fixed = np.repeat(grid.node_coords[:, 2] == 0, 3)  # clamped at z = 0
    E = np.ones(grid.n_elements) if modulus is None else modulus(grid)
    return PatternAssembler(grid.element_dofs, grid.n_dofs, ~fixed, [ke]).assemble(E), GridDofs(grid.shape, 3, ~fixed)


def _vcycle_factor(A: sp.csr_matrix, dofs: GridDofs, coarse_max: int, steps: int = 12) -> float:
    """The asymptotic convergence factor of the stationary iteration x <- x + V(b - A x) on A x = 0."""
    h = Hierarchy(dofs, coarse_max=coarse_max)
    h.build(A)
    e = np.random.default_rng(0).standard_normal(A.shape[0])
    norms = []
    for _ in range(steps):
        e = e - h.vcycle(A @ e)
        norms.append(np.sqrt(e @ (A @ e)))
    return float((norms[-1] / norms[-5]) ** 0.25)  # the mean factor of the last four steps, in the energy norm


@pytest.mark.parametrize("problem", ["poisson", "elasticity"])
def test_the_vcycle_converges_at_a_mesh_independent_rate(problem: str) -> None:
    build = _poisson if problem == "poisson" else _elastic
    factors, depths = [], []
    for n in (4, 8):
        A, dofs = build(n)
        coarse_max = 30 if problem == "poisson" else 100
        factors.append(_vcycle_factor(A, dofs, coarse_max))
        h = Hierarchy(dofs, coarse_max=coarse_max)
        h.build(A)
        depths.append(len(h.levels))
    assert depths[1] == depths[0] + 1  # the finer grid has one more level, same coarsest size class
    assert max(factors) < 0.35, factors
    assert abs(factors[1] - factors[0]) < 0.1, factors


def _crisp(contrast: float):
    def modulus(grid: Grid) -> np.ndarray:
        # a solid frame (two columns and a beam, one element thin) in void of modulus 1/contrast
        i, j, k = np.unravel_index(np.arange(grid.n_elements), grid.shape, order="F")
        solid = (i == 0) | (i == grid.shape[0] - 1) | (k == grid.shape[2] - 1)
        return np.where(solid, 1.0, 1.0 / contrast)
    return modulus


@pytest.mark.parametrize("contrast", [1e6, 1e9])
def test_a_contrast_of_a_billion_converges_and_agrees_with_a_direct_solve(contrast: float) -> None:
    A, dofs = _elastic(6, _crisp(contrast))
    rng = np.random.default_rng(1)
    b = rng.standard_normal(A.shape[0])
    solver = make_solver(("mg", {"coarse_max": 100, "tol": 1e-10}), grid_dofs=dofs)
    solver.prepare(A)
    x, info = solver.solve(b)
    assert info.converged, info
    assert len(solver.hierarchy.levels) >= 3
    exact = spla.spsolve(A.tocsc(), b)
    energy = lambda v: float(v @ (A @ v))  # noqa: E731
    assert energy(x) == pytest.approx(energy(exact), rel=1e-8)
    assert info.iterations < 150


def test_a_solve_that_reaches_maxiter_says_so() -> None:
    A, dofs = _elastic(4, _crisp(1e9))
    solver = make_solver(("mg", {"coarse_max": 50, "maxiter": 2, "tol": 1e-12}), grid_dofs=dofs)
    solver.prepare(A)
    _, info = solver.solve(np.ones(A.shape[0]))
    assert not info.converged
    assert "above tolerance" in info.reason and "maxiter = 2" in info.reason


def test_reuse_keeps_the_coarse_levels_and_rebuilds_them_when_asked() -> None:
    A, dofs = _elastic(4)
    b = np.ones(A.shape[0])
    for reuse, rebuilds in (("never", 3), ("always", 1)):
        solver = make_solver(("mg", {"coarse_max": 50, "reuse": reuse}), grid_dofs=dofs)
        for scale in (1.0, 1.5, 2.0):
            solver.prepare((scale * A).tocsr())
            x, info = solver.solve(b)
            assert info.converged and np.linalg.norm(scale * (A @ x) - b) <= solver.tol * np.linalg.norm(b)
        assert solver.rebuilds == rebuilds


def test_mg_options_are_checked_and_need_the_grid() -> None:
    _, dofs = _poisson(2)
    with pytest.raises(FemError, match="needs the system's structured grid"):
        make_solver("mg")
    for bad, field in (({"tol": 2.0}, "tol"), ({"maxiter": 0}, "maxiter"), ({"reuse": "sometimes"}, "reuse"),
                       ({"degree": 0}, "degree"), ({"levels": -1}, "levels")):
        with pytest.raises(FemError, match=field):
            make_solver(("mg", bad), grid_dofs=dofs)


# --- through the analysis ----------------------------------------------------------------------------------
MG = ("mg", {"coarse_max": 60, "tol": 1e-10})
DOUBLE = ("direct", {"precision": "double"})


def _thresholded(model: Model, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.random((model.m, model.grid.n_elements)) > 0.5).astype(float)


@pytest.mark.parametrize("which", ["uniform", "crisp"])
def test_the_mg_analysis_agrees_with_the_direct_one(which: str) -> None:
    data = small_gripper(3, 3, shape=[6, 4, 10])
    direct = Model(scene_from_dict(data), elastic_solver=DOUBLE, pressure_solver=DOUBLE)
    mg = Model(scene_from_dict(data), elastic_solver=MG, pressure_solver=MG)
    x = direct.scene.uniform_design() if which == "uniform" else _thresholded(direct, 3)
    a, b = direct.evaluate(x), mg.evaluate(x)
    assert b.converged, b.reason
    assert any(s["method"].startswith("mg:") and s["iterations"] > 0 for s in b.solves)
    assert len(mg.elastic_solver.hierarchy.levels) >= 2
    for name in ("strain_energy_mJ", "output_displacement_mm", "energy_loss"):
        assert getattr(b, name) == pytest.approx(getattr(a, name), rel=1e-8), name
    for name, g in a.gradients.items():
        np.testing.assert_allclose(b.gradients[name], g, rtol=1e-6, atol=1e-8 * np.abs(g).max())


def test_gradients_through_the_mg_path_match_finite_differences() -> None:
    data = copy.deepcopy(small_gripper(3, 2, shape=[6, 4, 8]))
    data["elasticity"]["solver"] = ["mg", {"coarse_max": 60, "tol": 1e-12}]
    data["darcy"]["solver"] = ["mg", {"coarse_max": 60, "tol": 1e-12}]
    model = Model(scene_from_dict(data))
    rng = np.random.default_rng(7)
    x = rng.uniform(0.2, 0.9, size=(2, model.grid.n_elements))
    assert model.evaluate(x).solves[0]["method"].startswith("mg:")
    _check(model, x, rng, solve_tol=1e-12)


def test_the_default_tolerance_keeps_values_to_1e_6_and_gradients_to_1e_5() -> None:
    """The default tol (3e-8) is what optimisation runs use: on a random 0/1 design (floating islands, an output
    edge in void: harder than any optimised design) its values agree with the direct solve to 1e-6 and its
    gradients with the tight-tolerance ones (checked against finite differences above) to 1e-5 of their largest
    entry. With the block-Jacobi smoother, tol 1e-7 left this design's D off by 4.0e-6 (3e-8: 2.7e-7)."""
    data = small_gripper(3, 3, shape=[6, 4, 10])
    direct = Model(scene_from_dict(data), elastic_solver=DOUBLE, pressure_solver=DOUBLE)
    tight = Model(scene_from_dict(data), elastic_solver=MG, pressure_solver=MG)
    default = Model(scene_from_dict(data), elastic_solver=("mg", {"coarse_max": 60}),
                    pressure_solver=("mg", {"coarse_max": 60}))
    assert default.elastic_solver.tol == 3e-8
    x = _thresholded(direct, 7)
    a, t, d = direct.evaluate(x), tight.evaluate(x), default.evaluate(x)
    assert d.converged, d.reason
    for name in ("strain_energy_mJ", "output_displacement_mm", "energy_loss"):
        assert getattr(d, name) == pytest.approx(getattr(a, name), rel=1e-6), name
    for name, g in t.gradients.items():
        np.testing.assert_allclose(d.gradients[name], g, rtol=0, atol=1e-5 * np.abs(g).max())


# --- the torch engine --------------------------------------------------------------------------------------
@pytest.mark.parametrize("precision", ["single", "double"])
def test_the_torch_engine_runs_the_same_cg(precision: str) -> None:
    pytest.importorskip("torch")
    A, dofs = _elastic(6, _crisp(1e9))
    b = np.random.default_rng(2).standard_normal((A.shape[0], 2))
    results = {}
    for engine in ("scipy", "torch"):
        solver = make_solver(("mg", {"coarse_max": 100, "tol": 1e-10, "engine": engine, "device": "cpu",
                                     "precision": precision}), grid_dofs=dofs)
        solver.prepare(A)
        x, info = solver.solve(b, x0=0.5 * b)
        assert info.converged and info.relative_residual <= 1e-10, info
        results[engine] = (x, info)
    assert results["torch"][1].method.endswith(":torch-cpu") and not results["scipy"][1].method.endswith("cpu")
    assert abs(results["torch"][1].iterations - results["scipy"][1].iterations) <= 2
    exact = spla.spsolve(A.tocsc(), b)
    np.testing.assert_allclose(results["torch"][0], exact, rtol=0, atol=1e-6 * np.abs(exact).max())


def test_the_engine_is_chosen_by_size_and_a_missing_device_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("torch")
    import torch

    import fem.solve.multigrid as multigrid

    A, dofs = _elastic(2)
    assert make_solver("mg", grid_dofs=dofs)._torch is None  # 'auto' below TORCH_MIN_DOFS: SciPy
    monkeypatch.setattr(multigrid, "TORCH_MIN_DOFS", A.shape[0])
    assert make_solver("mg", grid_dofs=dofs)._torch is not None  # from TORCH_MIN_DOFS on: torch
    if not torch.cuda.is_available():
        with pytest.raises(FemError, match="no CUDA device"):
            make_solver(("mg", {"engine": "torch", "device": "cuda"}), grid_dofs=dofs)
    with pytest.raises(FemError, match="engine"):
        make_solver(("mg", {"engine": "jax"}), grid_dofs=dofs)


def test_the_torch_engine_on_cuda_agrees_with_scipy() -> None:
    torch = pytest.importorskip("torch")
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device here")
    A, dofs = _elastic(6, _crisp(1e9))
    b = np.random.default_rng(3).standard_normal(A.shape[0])
    solver = make_solver(("mg", {"coarse_max": 100, "tol": 1e-10, "engine": "torch", "device": "cuda"}), grid_dofs=dofs)
    solver.prepare(A)
    x, info = solver.solve(b)
    assert info.converged and "dense-cholesky" in info.method and info.method.endswith("torch-cuda")
    exact = spla.spsolve(A.tocsc(), b)
    np.testing.assert_allclose(x, exact, rtol=0, atol=1e-6 * np.abs(exact).max())


def _poisson_1d(n: int = 400):
    return sp.diags([-np.ones(n - 1), 2.0 * np.ones(n) + 1e-3, -np.ones(n - 1)], [-1, 0, 1], format="csr")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flexible_cg_keeps_converging_under_a_changing_preconditioner(seed: int) -> None:
    """Damped Jacobi sweeps whose damping changes at every call: the standard (Fletcher-Reeves) recurrence loses its
    conjugacy and needs over twice the iterations of the flexible (Polak-Ribiere) one (measured 1,050-1,240 against
    446-456 on this system)."""
    from fem.solve.refine import block_pcg

    A = _poisson_1d()
    b = np.random.default_rng(0).standard_normal((A.shape[0], 2))
    counts = {}
    for flexible in (False, True):
        rng = np.random.default_rng(seed)

        def apply_m(R, rng=rng):
            w = rng.uniform(0.2, 1.0)
            X = np.zeros_like(R)
            for _ in range(3):
                X = X + w * (R - A @ X) / 2.0
            return X

        x, counts[flexible], ok = block_pcg(A, b, apply_m, 1e-8, 3000, None, flexible)
        assert ok and np.all(np.linalg.norm(b - A @ x, axis=0) <= 1e-8 * np.linalg.norm(b, axis=0))
    assert counts[True] < 0.5 * counts[False], counts


def test_flexible_and_standard_cg_agree_under_a_fixed_spd_preconditioner() -> None:
    from fem.solve.refine import block_pcg

    A = _poisson_1d()
    b = np.random.default_rng(1).standard_normal((A.shape[0], 2))
    d = A.diagonal()
    runs = {f: block_pcg(A, b, lambda R: R / d[:, None], 1e-10, 3000, None, f) for f in (False, True)}
    assert runs[False][2] and runs[True][2]
    assert abs(runs[True][1] - runs[False][1]) <= 0.05 * runs[False][1]
    np.testing.assert_allclose(runs[True][0], runs[False][0], rtol=1e-7, atol=1e-9 * np.abs(runs[False][0]).max())


def test_mg_cg_option_is_checked() -> None:
    dofs = GridDofs((2, 2, 2), 3, np.ones(3 * 27, dtype=bool))
    with pytest.raises(FemError, match="mg option cg must be 'flexible' or 'standard'"):
        make_solver(("mg", {"cg": "fletcher"}), grid_dofs=dofs)
