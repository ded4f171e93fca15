"""One contract every linear-solver backend of :mod:`fem.solve` passes, in the manner of ``ModelContract``.

The backends are discovered from the code: the names :func:`fem.solve.make_solver` accepts (read from
its own refusal of an unknown name) and every subclass of :class:`fem.solve.LinearSolver`; a new name
is run through the whole contract with its default options, and a new class that no name builds fails
:func:`test_every_backend_class_is_built_by_a_registered_name`. Variants (SuperLU, PARDISO in each
precision, AMG with a real multilevel hierarchy) run the same contract.

The contract, on an elasticity stiffness from the project's own assembly (clamped, densities with a
contrast of 1e3) and a Poisson (Darcy conductance) matrix:

* a symmetric positive definite system is solved to the backend's stated tolerance (the normwise
  backward error for the direct solver, the relative residual for AMG), checked here independently, and
  the answer agrees with a dense solve to ``cond(A) * tol``;
* every solve reports its diagnostics (method = the backend's name, the true relative residual, seconds,
  the setup seconds once per prepared matrix, iterations) as JSON-ready data;
* the factor / hierarchy of ``prepare`` serves a second right-hand side without another setup, and a
  block of right-hand sides at once, column by column equal to single solves;
* a non-finite right-hand side is reported, not solved;
* a singular or indefinite matrix is refused (:class:`FemError`) or reported as not converged, or
  solved for real: a "converged" answer always satisfies the system.
"""

from __future__ import annotations

import json
import re
from dataclasses import fields

import numpy as np
import pytest
import scipy.sparse as sp

from fem.errors import FemError
from fem.mesh.grid import Grid
from fem.physics.assembly import PatternAssembler
from fem.physics.elements import ElementMatrices
from fem.solve import (
    AMGSolver,
    DirectSolver,
    GridDofs,
    LinearSolver,
    MultigridSolver,
    SolveInfo,
    make_solver,
    pardiso,
    rigid_body_modes,
)
from fem.solve.refine import block_pcg


# --- the registry, as the code states it ------------------------------------------------------------------
def registered_names() -> list[str]:
    """The backend names ``make_solver`` accepts, read from its own message for an unknown name."""
    try:
        make_solver("no-such-backend")
    except FemError as exc:
        message = str(exc)
    else:  # pragma: no cover - the contract below fails on it
        raise AssertionError("make_solver accepted an unknown backend name")
    names = re.findall(r"'([A-Za-z0-9_]+)'", message.partition("choose")[2])
    assert names, f"cannot read the backend names from {message!r}"
    return names


def _subclasses(cls: type) -> set[type]:
    out = set()
    for sub in cls.__subclasses__():
        out |= {sub} | _subclasses(sub)
    return out


def _needs_pardiso() -> None:
    pytest.importorskip("pypardiso")  # MKL PARDISO (x86_64): the third-party package that ships MKL


#: Extra option sets per registered name (the name alone, its defaults, is always run).
VARIANTS: dict[str, list[tuple[str, dict]]] = {
    "direct": [
        ("superlu", {"backend": "superlu"}),
        ("pardiso-double", {"backend": "pardiso", "precision": "double"}),
        ("pardiso-single", {"backend": "pardiso", "precision": "single"}),
        ("pardiso-auto", {"backend": "pardiso", "precision": "auto"}),
    ],
    # a hierarchy of several levels on these small matrices (the default max_coarse makes one level)
    "amg": [("multilevel", {"max_coarse": 30})],
    # three levels on these small grids (the default coarse_max factorises the fine level)
    "mg": [("multilevel", {"coarse_max": 20}), ("reused", {"coarse_max": 20, "reuse": "always"}),
           ("torch", {"coarse_max": 20, "engine": "torch", "device": "cpu"})],
}

BACKENDS = [(name, {}, name) for name in registered_names()]
BACKENDS += [(name, kw, f"{name}-{label}") for name, variants in VARIANTS.items() for label, kw in variants]


def _kind(solver: LinearSolver) -> str:
    """'pardiso', 'superlu', 'amg' or 'mg': what decides the behaviour on a bad matrix."""
    if isinstance(solver, DirectSolver):
        return solver.backend
    return type(solver).name


def _stated_accuracy(solver: LinearSolver, A, x: np.ndarray, b: np.ndarray) -> float:
    """The measure a backend's docstring promises to bring below ``tol``, computed here from scratch."""
    r = A @ x - b
    if isinstance(solver, DirectSolver):  # normwise backward error ||r|| / (||A||_inf ||x|| + ||b||), inf norms
        norm_a = abs(A).sum(axis=1).max()
        return float(np.max(np.abs(r).max(axis=0) / (norm_a * np.abs(x).max(axis=0) + np.abs(b).max(axis=0))))
    if isinstance(solver, (AMGSolver, MultigridSolver)):
        return _relative_residual(A, x, b)
    raise AssertionError(f"{type(solver).__name__}: state here which accuracy measure its tol bounds")


def _relative_residual(A, x: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(A @ x - b, axis=0) / np.linalg.norm(b, axis=0)))


# --- the matrices ------------------------------------------------------------------------------------------
class System:
    """A sparse SPD matrix with its near-nullspace, a dense copy and its condition number."""

    def __init__(self, name: str, A: sp.csr_matrix, near_nullspace: np.ndarray | None, dofs: GridDofs) -> None:
        self.name, self.A, self.B, self.dofs = name, A, near_nullspace, dofs
        self.dense = A.toarray()
        self.cond = float(np.linalg.cond(self.dense))
        self.n = A.shape[0]


def _clamped(grid: Grid, per_node: int) -> np.ndarray:
    """Free-dof mask with the nodes of the face x = 0 fixed."""
    fixed = np.nonzero(grid.node_coords[:, 0] == 0.0)[0]
    free = np.ones(grid.n_nodes * per_node, dtype=bool)
    for c in range(per_node):
        free[per_node * fixed + c] = False
    return free


def elasticity(floating: bool = False) -> tuple[sp.csr_matrix, np.ndarray, GridDofs]:
    """A 6 x 3 x 3 hex stiffness, densities 1e-3 + U^3 (SIMP-like contrast), clamped at x = 0 unless floating."""
    grid = Grid((6, 3, 3), (1.0, 1.0, 1.0))
    ke = ElementMatrices(grid.h, 0.3, "solid").stiffness
    free = np.ones(grid.n_dofs, dtype=bool) if floating else _clamped(grid, 3)
    density = 1e-3 + np.random.default_rng(0).random(grid.n_elements) ** 3
    A = PatternAssembler(grid.element_dofs, grid.n_dofs, free, [ke]).assemble(density)
    return A, rigid_body_modes(grid.node_coords)[free], GridDofs(grid.shape, 3, free)


def poisson() -> tuple[sp.csr_matrix, GridDofs]:
    """The Darcy conductance of a 10 x 8 quad grid (unit conductivity), pressure fixed at x = 0."""
    grid = Grid((10, 8), (1.0, 1.0))
    ke = ElementMatrices(grid.h, 0.3, "plane_stress").conductance
    free = _clamped(grid, 1)
    A = PatternAssembler(grid.element_nodes, grid.n_nodes, free, [ke]).assemble(np.ones(grid.n_elements))
    return A, GridDofs(grid.shape, 1, free)


@pytest.fixture(scope="module", params=["elasticity", "poisson"])
def system(request) -> System:
    if request.param == "elasticity":
        return System("elasticity", *elasticity())
    A, dofs = poisson()
    return System("poisson", A, None, dofs)


@pytest.fixture(params=BACKENDS, ids=[b[2] for b in BACKENDS])
def make(request):
    """``make(near_nullspace, grid_dofs)``: a fresh backend of this parametrisation (for the system on ``grid_dofs``:
    the multigrid coarsens that grid)."""
    name, kwargs, label = request.param
    if "pardiso" in label:
        _needs_pardiso()
    option = (name, dict(kwargs)) if kwargs else name
    return lambda near_nullspace=None, grid_dofs=None: make_solver(option, near_nullspace, grid_dofs=grid_dofs)


def _rhs(n: int, k: int | None = None, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.standard_normal(n) if k is None else rng.standard_normal((n, k))


# --- the contract -------------------------------------------------------------------------------------------
class TestSolverContract:
    def test_solves_an_spd_system_to_its_stated_tolerance(self, make, system):
        solver = make(system.B, system.dofs)
        solver.prepare(system.A)
        b = _rhs(system.n)
        x, info = solver.solve(b)
        assert info.converged and info.reason == "", info
        assert x.shape == b.shape and np.all(np.isfinite(x))
        assert _stated_accuracy(solver, system.A, x, b) <= solver.tol
        exact = np.linalg.solve(system.dense, b)
        error = np.linalg.norm(x - exact) / np.linalg.norm(exact)
        assert error <= 10 * system.cond * solver.tol, (error, system.cond, solver.tol)

    def test_reports_its_diagnostics(self, make, system):
        solver = make(system.B, system.dofs)
        solver.prepare(system.A)
        b = _rhs(system.n)
        x, info = solver.solve(b)
        assert isinstance(info, SolveInfo)
        assert info.method == solver.name and info.method.split(":")[0] == type(solver).name, info.method
        assert info.relative_residual == pytest.approx(_relative_residual(system.A, x, b), rel=1e-6, abs=1e-15)
        assert isinstance(info.iterations, int) and info.iterations >= 0
        assert np.isfinite(info.seconds) and info.seconds > 0.0
        assert np.isfinite(info.setup_seconds) and info.setup_seconds > 0.0  # the factor / hierarchy of prepare
        record = info.as_dict()
        assert set(record) == {f.name for f in fields(SolveInfo)}
        assert json.loads(json.dumps(record)) == record

    def test_a_second_right_hand_side_reuses_the_setup(self, make, system, monkeypatch):
        solver = make(system.B, system.dofs)
        setups = []
        real = solver._setup
        monkeypatch.setattr(solver, "_setup", lambda A: (setups.append(A), real(A)))
        solver.prepare(system.A)
        x1, first = solver.solve(_rhs(system.n, seed=1))
        b2 = _rhs(system.n, seed=2)
        x2, second = solver.solve(b2)
        assert len(setups) == 1  # one factorisation / hierarchy served both
        assert first.setup_seconds > 0.0 and second.setup_seconds == 0.0
        assert second.converged and _stated_accuracy(solver, system.A, x2, b2) <= solver.tol
        assert not np.allclose(x1, x2)
        # a new matrix of the same pattern (as in an optimisation loop): prepared once more, solved again
        solver.prepare((2.0 * system.A).tocsr())
        x3, third = solver.solve(b2)
        assert len(setups) == 2 and third.setup_seconds > 0.0 and third.converged
        np.testing.assert_allclose(x3, x2 / 2.0, rtol=0, atol=20 * system.cond * solver.tol * np.abs(x2).max())

    def test_several_right_hand_sides_at_once(self, make, system):
        solver = make(system.B, system.dofs)
        solver.prepare(system.A)
        B = _rhs(system.n, 3)
        X, info = solver.solve(B)
        assert X.shape == B.shape and info.converged, info
        assert _stated_accuracy(solver, system.A, X, B) <= solver.tol
        residuals = [_relative_residual(system.A, X[:, j], B[:, j]) for j in range(3)]
        assert info.relative_residual == pytest.approx(max(residuals), rel=1e-6, abs=1e-15)
        for j in range(3):
            xj, _ = solver.solve(B[:, j])
            np.testing.assert_allclose(X[:, j], xj, rtol=0, atol=10 * system.cond * solver.tol * np.abs(xj).max())

    def test_a_warm_start_at_the_solution_stays_there(self, make, system):
        solver = make(system.B, system.dofs)
        solver.prepare(system.A)
        b = _rhs(system.n)
        x, _ = solver.solve(b)
        again, info = solver.solve(b, x0=x)
        assert info.converged and _stated_accuracy(solver, system.A, again, b) <= solver.tol
        np.testing.assert_allclose(again, x, rtol=0, atol=10 * system.cond * solver.tol * np.abs(x).max())

    def test_a_non_finite_right_hand_side_is_reported_not_solved(self, make, system):
        solver = make(system.B, system.dofs)
        solver.prepare(system.A)
        b = _rhs(system.n)
        b[3] = np.nan
        x, info = solver.solve(b)
        assert not info.converged and "not finite" in info.reason
        assert np.all(np.isnan(x))

    def test_solve_before_prepare_is_an_error(self, make):
        with pytest.raises(RuntimeError, match=r"prepare\(A\)"):
            make(None, poisson()[1]).solve(np.ones(4))


# --- singular and indefinite matrices ---------------------------------------------------------------------
def _bad_systems() -> dict[str, tuple[sp.csr_matrix, np.ndarray, np.ndarray | None, GridDofs]]:
    """Matrices outside the SPD promise, with a right-hand side, the near-nullspace AMG would get and the grid."""
    rng = np.random.default_rng(3)
    floating, modes, floating_dofs = elasticity(floating=True)
    net = rng.standard_normal(floating.shape[0])  # a net force and moment: no solution exists
    balanced = net - modes @ np.linalg.lstsq(modes, net, rcond=None)[0]  # orthogonal to the rigid modes
    P, dofs = poisson()
    eig = np.linalg.eigvalsh(P.toarray())
    indefinite = (P - 0.5 * (eig[3] + eig[4]) * sp.identity(P.shape[0])).tocsr()  # nonsingular, 4 negative
    b = rng.standard_normal(P.shape[0])
    return {
        "singular-inconsistent": (floating, net, modes, floating_dofs),
        "singular-consistent": (floating, balanced, modes, floating_dofs),
        "indefinite": (indefinite, b, None, dofs),
        "negative-definite": ((-P).tocsr(), b, None, dofs),
    }


BAD = _bad_systems()

#: What each backend does outside the SPD promise (found by running it): 'refused' (FemError), 'reported'
#: (converged=False with a reason) or 'solved' (a converged answer that satisfies the system).
EXPECTED = {
    "pardiso": dict.fromkeys(BAD, "refused"),  # an SPD Cholesky: zero pivot
    "superlu": {"singular-inconsistent": "reported", "singular-consistent": "solved", "indefinite": "solved",
                "negative-definite": "solved"},  # an LU factorisation: exact for nonsingular indefinite A
    "amg": {"singular-inconsistent": "reported", "singular-consistent": "solved", "indefinite": None,
            "negative-definite": "reported"},  # CG: an indefinite system may converge or not (None: either)
    # the coarsest level's Cholesky factor (PARDISO) meets the zero or negative pivot, or the smoother a
    # non-positive diagonal; without MKL the coarse LU factor decides, as for 'superlu' (not run here)
    "mg": dict.fromkeys(BAD, "refused" if pardiso.available() else None),
}


def _outcome(solver: LinearSolver, A, b) -> tuple[str, str]:
    """('refused' | 'reported' | 'solved', detail); a 'converged' answer must satisfy the system."""
    try:
        solver.prepare(A)
        x, info = solver.solve(b)
    except FemError as exc:
        return "refused", str(exc)
    if not info.converged:
        assert info.reason, info
        return "reported", info.reason
    residual = _relative_residual(A, x, b)
    assert residual <= 1e-6, f"converged=True but ||Ax - b|| / ||b|| = {residual:.3g} ({info})"
    return "solved", f"residual {residual:.2g}"


SINGULAR_ACCEPTED = pytest.mark.xfail(
    strict=True, reason="a direct solve of a singular, inconsistent system (a floating body under a net force) "
    "returns |x| ~ 1e17 with ||Ax - b|| / ||b|| ~ 3 as converged=True (SuperLU; PARDISO refuses it at the zero "
    "pivot): the normwise backward error it checks is ~7e-17 because ||A|| ||x|| is huge. A residual bound fixes "
    "this case but also rejects a solve the virtual lab relies on today (a thresholded mechanism factored by "
    "PARDISO with perturbed pivots: relative residual 0.57), so it waits for a change that re-measures the lab")


@pytest.mark.parametrize("case", list(BAD))
def test_a_singular_or_indefinite_matrix_is_refused_reported_or_truly_solved(make, case, request, recwarn):
    # recwarn: pyamg's CG warns "Indefinite matrix detected" (with a filter of its own that 'ignore' cannot beat)
    A, b, modes, dofs = BAD[case]
    solver = make(modes, dofs)
    if case == "singular-inconsistent" and _kind(solver) == "superlu":
        request.applymarker(SINGULAR_ACCEPTED)
    outcome, detail = _outcome(solver, A, b)
    expected = EXPECTED[_kind(solver)][case]
    assert expected is None or outcome == expected, (outcome, detail)
    if outcome == "refused":
        assert "not positive definite" in detail


# --- backend-specific promises ----------------------------------------------------------------------------
def test_every_backend_class_is_built_by_a_registered_name():
    built = set()
    for name, kwargs, label in BACKENDS:
        if "pardiso" in label and not pardiso.available():
            continue
        built.add(type(make_solver((name, kwargs) if kwargs else name, grid_dofs=poisson()[1])))
    classes = {c for c in _subclasses(LinearSolver) if c.__module__.startswith("fem.solve")}
    assert classes and classes <= built, f"backend classes no registered name builds: {classes - built}"
    assert {"direct", "amg", "mg"} <= set(registered_names())


@pytest.mark.parametrize("name", [n for n in registered_names() if n != "auto"])
def test_unknown_options_are_refused_naming_the_valid_ones(name):
    with pytest.raises(FemError, match=r"unknown option\(s\) \['bogus'\]; valid options are \["):
        make_solver((name, {"bogus": 1}))


def test_auto_takes_no_options_and_picks_by_size():
    with pytest.raises(FemError, match="'auto' takes no options"):
        make_solver(("auto", {"tol": 1e-8}))
    A, _, dofs = elasticity()
    assert isinstance(make_solver("auto", grid_dofs=dofs), DirectSolver)  # 162 free dofs
    big = GridDofs((30, 30, 30), 3, np.ones(3 * 31**3, dtype=bool))  # 89,373 dofs
    assert isinstance(make_solver("auto", grid_dofs=big), MultigridSolver)
    assert isinstance(make_solver("auto"), DirectSolver)  # no grid: direct


def test_the_direct_solver_factorises_once_for_every_right_hand_side(monkeypatch):
    import fem.solve.direct as direct

    calls = []
    real_splu = direct.spla.splu
    monkeypatch.setattr(direct.spla, "splu", lambda *a, **k: (calls.append("splu"), real_splu(*a, **k))[1])
    if pardiso.available():
        real_factor = pardiso.Pardiso.factor
        monkeypatch.setattr(pardiso.Pardiso, "factor", lambda self, A: (calls.append("pardiso"), real_factor(self, A)))
    A, _, _ = elasticity()
    backends = ["superlu"] + (["pardiso"] if pardiso.available() else [])
    for backend in backends:
        calls.clear()
        solver = make_solver(("direct", {"backend": backend, "precision": "double"}))
        solver.prepare(A)
        for seed in range(3):
            assert solver.solve(_rhs(A.shape[0], seed=seed))[1].converged
        assert solver.solve(_rhs(A.shape[0], 4))[1].converged
        assert calls == [backend if backend == "pardiso" else "splu"], (backend, calls)


@pytest.mark.parametrize("reuse, rebuilds", [("never", 3), ("always", 1), ("auto", 1)])
def test_amg_keeps_or_rebuilds_its_hierarchy_as_its_reuse_option_says(reuse, rebuilds):
    A, B, _ = elasticity()
    solver = make_solver(("amg", {"reuse": reuse, "max_coarse": 30}), B)
    b = _rhs(A.shape[0])
    hierarchies = []
    for scale in (1.0, 1.1, 1.2):  # the same pattern, slightly new values: as between optimisation steps
        solver.prepare((scale * A).tocsr())
        x, info = solver.solve(b)
        assert info.converged and _relative_residual(scale * A, x, b) <= solver.tol
        hierarchies.append(solver.ml)  # the objects, not their ids: a freed hierarchy's id can be reused
    assert solver.rebuilds == rebuilds and len({id(h) for h in hierarchies}) == rebuilds


def test_amg_builds_its_whole_preconditioner_in_prepare(monkeypatch):
    import pyamg.multilevel

    phase = {"now": "prepare", "pinv": []}
    real = pyamg.multilevel.pinv
    monkeypatch.setattr(pyamg.multilevel, "pinv", lambda *a, **k: (phase["pinv"].append(phase["now"]),
                                                                    real(*a, **k))[1])
    A, B, _ = elasticity()
    solver = make_solver("amg", B)
    solver.prepare(A)
    phase["now"] = "solve"
    _, info = solver.solve(_rhs(A.shape[0]))
    assert info.converged
    assert phase["pinv"] == ["prepare"], phase["pinv"]


# --- the float32 refinement (fem.solve.refine) -----------------------------------------------------------
def test_block_pcg_converges_on_the_true_residual_and_says_when_it_does_not():
    A, _ = poisson()
    inverse_diagonal = 1.0 / A.diagonal()

    def jacobi(r: np.ndarray) -> np.ndarray:
        return inverse_diagonal[:, None] * r

    B = _rhs(A.shape[0], 3)
    x, iterations, ok = block_pcg(A, B, jacobi, 1e-10, 500)
    assert ok and 1 <= iterations < 500
    assert _relative_residual(A, x, B) <= 1e-10
    _, iterations, ok = block_pcg(A, B, jacobi, 1e-10, 2)
    assert not ok and iterations == 2
    again, iterations, ok = block_pcg(A, B, jacobi, 1e-10, 500, x0=x)  # a warm start at the answer: no work
    assert ok and iterations == 0
    np.testing.assert_array_equal(again, x)
