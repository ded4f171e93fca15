"""Block-Jacobi Chebyshev smoothing of the multigrid (fem.solve.smoothers.NodeBlocks, the mg option jacobi)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from fem.analysis import Model
from fem.errors import FemError
from fem.scene import scene_from_dict
from fem.solve import make_solver
from fem.solve.multigrid import Hierarchy
from fem.solve.smoothers import NodeBlocks
from tests.fem.scenes import small_gripper
from tests.fem.test_multigrid import _crisp, _elastic, _thresholded


def _dense_block_inverse(A: sp.csr_matrix, nodes: np.ndarray) -> np.ndarray:
    """The inverse of the node-block diagonal, block by block with dense algebra."""
    dense = A.toarray()
    out = np.zeros_like(dense)
    for n in np.unique(nodes):
        rows = np.flatnonzero(nodes == n)
        out[np.ix_(rows, rows)] = np.linalg.inv(dense[np.ix_(rows, rows)])
    return out


def test_node_blocks_invert_every_block_of_one_to_three_free_dofs() -> None:
    A, dofs = _elastic(2, _crisp(1e9))
    free = dofs.free.copy()
    free[3 * 12] = free[3 * 13 + 1] = free[3 * 13 + 2] = False  # nodes with two and with one free component
    keep = np.flatnonzero(free[dofs.free])
    A = A[keep][:, keep].tocsr()
    nodes = np.flatnonzero(free) // 3
    assert {1, 2, 3} <= set(np.bincount(nodes)[np.unique(nodes)].tolist())
    blocks = NodeBlocks(nodes)
    inverse = blocks.inverse(A)
    np.testing.assert_allclose(inverse.toarray(), _dense_block_inverse(A, nodes), rtol=1e-10,
                               atol=1e-12 * np.abs(inverse.toarray()).max())
    # a new matrix on the same pattern (the located entries are reused) and on a copy of it (compared by value)
    for B in (sp.csr_matrix((2.0 * A.data, A.indices, A.indptr), shape=A.shape), (3.0 * A).tocsr()):
        np.testing.assert_allclose(blocks.inverse(B).toarray(), _dense_block_inverse(B, nodes), rtol=1e-10,
                                   atol=1e-12 * np.abs(inverse.toarray()).max())


def test_node_blocks_refuse_unordered_nodes_and_a_wrong_size() -> None:
    with pytest.raises(FemError, match="increasing order"):
        NodeBlocks(np.array([0, 0, 1, 0]))
    A, _ = _elastic(2)
    with pytest.raises(FemError, match="set up for 6 rows"):
        NodeBlocks(np.arange(6) // 3).inverse(A)


def test_the_block_jacobi_vcycle_is_symmetric_positive_definite() -> None:
    """CG needs an SPD preconditioner: ``u^T V v = v^T V u`` and ``v^T V v > 0`` for the double-precision cycle."""
    A, dofs = _elastic(4, _crisp(1e6))
    h = Hierarchy(dofs, coarse_max=100, precision="double", jacobi="block")
    h.build(A)
    assert len(h.levels) >= 2 and sp.issparse(h.levels[0].smoother.dinv)
    rng = np.random.default_rng(3)
    u, v = rng.standard_normal((2, A.shape[0]))
    Vu, Vv = h.vcycle(u), h.vcycle(v)
    assert v @ Vu == pytest.approx(u @ Vv, rel=1e-9)
    assert v @ Vv > 0 and u @ Vu > 0


def test_block_jacobi_needs_fewer_cg_iterations_than_point_jacobi_on_a_crisp_design() -> None:
    """On a random 0/1 design of a small gripper (nu = 0.45): measured 20 against 26 iterations at tol 1e-7."""
    data = small_gripper(3, 3, shape=[6, 4, 10])
    iterations = {}
    for jacobi in ("point", "block"):
        model = Model(scene_from_dict(data), elastic_solver=("mg", {"coarse_max": 60, "jacobi": jacobi}),
                      pressure_solver="direct")
        evaluation = model.evaluate(_thresholded(model, 7))
        assert evaluation.converged, evaluation.reason
        iterations[jacobi] = next(s["iterations"] for s in evaluation.solves if s["method"].startswith("mg:"))
    assert iterations["block"] < 0.9 * iterations["point"], iterations


def test_the_jacobi_option_is_checked_and_scalar_systems_use_the_diagonal() -> None:
    A, dofs = _elastic(2)
    with pytest.raises(FemError, match="jacobi must be 'block' or 'point'"):
        make_solver(("mg", {"jacobi": "nodal"}), grid_dofs=dofs)
    from tests.fem.test_multigrid import _poisson

    P, pdofs = _poisson(4)
    h = Hierarchy(pdofs, coarse_max=30, jacobi="block")
    h.build(P)
    assert not sp.issparse(h.levels[0].smoother.dinv)
