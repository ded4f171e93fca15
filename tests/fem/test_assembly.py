"""Pattern assembly (fem.physics.assembly): equal to the naive COO assembly, and the pattern is reused."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from fem.mesh.grid import Grid
from fem.physics.assembly import PatternAssembler, assemble_coo
from fem.physics.elements import ElementMatrices
from fem.solve import pardiso

CASES = {
    "2d": (Grid((5, 3), (1.0, 0.5)), "plane_stress"),
    "3d": (Grid((3, 2, 4), (1.0, 1.5, 0.5)), "solid"),
}


def _setup(name: str, field: str) -> tuple[np.ndarray, int, np.ndarray, list[np.ndarray]]:
    """Dofs, size, free mask (some fixed, scattered) and two element matrices for one field."""
    grid, formulation = CASES[name]
    a = ElementMatrices(grid.h, 0.3, formulation)
    b = ElementMatrices(grid.h, 0.45, formulation)
    rng = np.random.default_rng(5)
    if field == "displacement":
        dofs, n, mats = grid.element_dofs, grid.n_dofs, [a.stiffness, b.stiffness]
    else:  # Darcy pressure: conductance and drainage on the nodes
        dofs, n, mats = grid.element_nodes, grid.n_nodes, [a.conductance, a.drainage]
    free = np.ones(n, dtype=bool)
    free[np.arange(0, n, 7)] = False  # a regular scatter ...
    free[rng.choice(n, size=n // 10, replace=False)] = False  # ... and random ones
    return dofs, n, free, mats


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("field", ["displacement", "pressure"])
def test_pattern_assembly_equals_coo_assembly(name: str, field: str) -> None:
    dofs, n, free, mats = _setup(name, field)
    asm = PatternAssembler(dofs, n, free, mats)
    rng = np.random.default_rng(11)
    nel = dofs.shape[0]
    for _ in range(2):
        c1, c2 = rng.random(nel) + 1e-3, rng.random(nel) * 1e-2
        got = asm.assemble(c1, c2)
        ref = assemble_coo(dofs, n, free, mats[0], c1) + assemble_coo(dofs, n, free, mats[1], c2)
        assert got.shape == ref.shape == (free.sum(), free.sum()) == (asm.n_free,) * 2
        assert abs(got - ref).max() <= 1e-12 * abs(ref).max()
        np.testing.assert_allclose(got.toarray(), ref.toarray(), rtol=0, atol=1e-12 * abs(ref).max())
        # the pattern holds exactly the structural nonzeros, in canonical CSR form
        assert got.nnz == asm.nnz == ref.nnz
        assert got.has_canonical_format
        np.testing.assert_array_equal(asm.free_dofs, np.nonzero(free)[0])


@pytest.mark.parametrize("name", list(CASES))
def test_single_term_and_full_free_set(name: str) -> None:
    grid, formulation = CASES[name]
    ke = ElementMatrices(grid.h, 0.3, formulation).stiffness
    free = np.ones(grid.n_dofs, dtype=bool)
    c = np.random.default_rng(2).random(grid.n_elements)
    got = PatternAssembler(grid.element_dofs, grid.n_dofs, free, [ke]).assemble(c)
    ref = assemble_coo(grid.element_dofs, grid.n_dofs, free, ke, c)
    assert abs(got - ref).max() <= 1e-12 * abs(ref).max()
    # with nothing fixed the global stiffness keeps the rigid-body kernel: translations give no force
    for comp in range(grid.dim):
        t = np.zeros(grid.n_dofs)
        t[comp :: grid.dim] = 1.0
        assert np.abs(got @ t).max() <= 1e-12 * abs(got).max()


def test_successive_assemblies_share_the_pattern_but_not_the_values() -> None:
    dofs, n, free, mats = _setup("3d", "displacement")
    asm = PatternAssembler(dofs, n, free, mats)
    nel = dofs.shape[0]
    first = asm.assemble(np.ones(nel), np.zeros(nel))
    kept = first.data.copy()
    second = asm.assemble(2 * np.ones(nel), np.ones(nel))
    # the documented promise: one pattern in memory, shared by every assembled matrix
    for a in (first, second):
        assert np.shares_memory(a.indices, asm.indices) and a.indices.size == asm.indices.size
        assert np.shares_memory(a.indptr, asm.indptr) and a.indptr.size == asm.indptr.size
    assert not np.shares_memory(first.data, second.data)
    np.testing.assert_array_equal(first.data, kept)  # the second call did not overwrite the first
    ref = 2 * assemble_coo(dofs, n, free, mats[0], np.ones(nel)) + assemble_coo(dofs, n, free, mats[1], np.ones(nel))
    assert abs(second - ref).max() <= 1e-12 * abs(ref).max()
    assert isinstance(second, sp.csr_matrix)


def test_assembly_is_linear_in_the_coefficients() -> None:
    dofs, n, free, mats = _setup("2d", "pressure")
    asm = PatternAssembler(dofs, n, free, mats)
    rng = np.random.default_rng(9)
    nel = dofs.shape[0]
    a1, a2, b1, b2 = (rng.random(nel) for _ in range(4))
    lhs = asm.assemble(3 * a1 + a2, 3 * b1 + b2)
    rhs = 3 * asm.assemble(a1, b1) + asm.assemble(a2, b2)
    assert abs(lhs - rhs).max() <= 1e-13 * abs(lhs).max()
    # an element with zero coefficients contributes nothing: compare against assembly without it
    c = np.ones(nel)
    c[0] = 0.0
    no_first = assemble_coo(dofs[1:], n, free, mats[0], np.ones(nel - 1))
    assert abs(asm.assemble(c, np.zeros(nel)) - no_first).max() <= 1e-14


def test_successive_assemblies_share_the_same_indices_object() -> None:
    dofs, n, free, mats = _setup("2d", "displacement")
    asm = PatternAssembler(dofs, n, free, mats)
    nel = dofs.shape[0]
    first, second = asm.assemble(np.ones(nel), np.ones(nel)), asm.assemble(np.ones(nel), 2 * np.ones(nel))
    assert first.indices is second.indices


@pytest.mark.skipif(not pardiso.available(), reason="MKL PARDISO is not installed")
def test_pardiso_keeps_its_symbolic_analysis_across_assemblies_of_one_pattern() -> None:
    grid = Grid((4, 3, 3), (1.0, 1.0, 1.0))
    ke = ElementMatrices(grid.h, 0.3, "solid").stiffness
    free = np.ones(grid.n_dofs, dtype=bool)
    free[: grid.dim * 5 * 4] = False  # the nodes of the face z = 0
    asm = PatternAssembler(grid.element_dofs, grid.n_dofs, free, [ke])
    solver = pardiso.Pardiso()
    phases: list[int] = []
    call = solver._call

    def spy(phase: int, *args: object) -> np.ndarray | None:
        phases.append(phase)
        return call(phase, *args)

    solver._call = spy
    kept = []  # as in fem.solve.base, the previous matrix is alive when the next one arrives
    for scale in (1.0, 2.0, 3.0):
        kept.append(asm.assemble(np.full(grid.n_elements, scale)))
        solver.factor(kept[-1])
    solver.release()
    assert phases.count(11) == 1, phases  # observed: [11, 22, -1, 11, 22, -1, 11, 22, -1]


# --- the stencil assembler (fem.physics.stencil) ---------------------------------------------------------------
@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("field", ["displacement", "pressure"])
def test_stencil_assembly_equals_coo_assembly(name: str, field: str) -> None:
    from fem.physics.stencil import StencilAssembler

    grid = CASES[name][0]
    dofs, n, free, mats = _setup(name, field)
    asm = StencilAssembler(grid.shape, grid.dim if field == "displacement" else 1, free, mats)
    rng = np.random.default_rng(12)
    first = None
    for _ in range(2):
        c1, c2 = rng.random(dofs.shape[0]) + 1e-3, rng.random(dofs.shape[0]) * 1e-2
        got = asm.assemble(c1, c2)
        ref = assemble_coo(dofs, n, free, mats[0], c1) + assemble_coo(dofs, n, free, mats[1], c2)
        assert got.shape == ref.shape == (asm.n_free,) * 2
        np.testing.assert_allclose(got.toarray(), ref.toarray(), rtol=0, atol=1e-12 * abs(ref).max())
        assert got.nnz == asm.nnz == ref.nnz and got.has_canonical_format
        if first is None:
            first = got
        assert got.indices is first.indices and got.indptr is first.indptr  # one pattern, shared


def test_the_assembler_is_chosen_by_the_size_of_its_map(monkeypatch: pytest.MonkeyPatch) -> None:
    import fem.physics.stencil as stencil

    grid = CASES["3d"][0]
    dofs, n, free, mats = _setup("3d", "displacement")
    assert isinstance(stencil.grid_assembler(grid.shape, 3, dofs, n, free, mats), PatternAssembler)
    monkeypatch.setattr(stencil, "STENCIL_ABOVE_ENTRIES", dofs.shape[0] * dofs.shape[1] ** 2)
    chosen = stencil.grid_assembler(grid.shape, 3, dofs, n, free, mats)  # two terms: above the threshold
    assert isinstance(chosen, stencil.StencilAssembler)
