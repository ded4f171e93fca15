"""The cone density filter (fem.physics.filters) against a brute-force O(n^2) construction."""

from __future__ import annotations

import numpy as np
import pytest

from fem.errors import FemError
from fem.mesh.grid import Grid
from fem.physics.filters import DensityFilter

GRIDS = {
    "2d": Grid((6, 4), (1.0, 1.0)),
    "2d-aniso": Grid((5, 4), (1.0, 0.75), origin=(2.0, -1.0)),
    "3d": Grid((4, 3, 3), (1.0, 1.0, 1.0)),
    "3d-aniso": Grid((4, 3, 2), (0.8, 1.0, 1.3)),
}


def _brute_force(grid: Grid, radius: float) -> np.ndarray:
    c = grid.element_centres
    dist = np.sqrt(((c[:, None, :] - c[None, :, :]) ** 2).sum(axis=2))
    w = np.maximum(0.0, radius - dist)
    return w / w.sum(axis=1, keepdims=True)


@pytest.mark.parametrize("name", list(GRIDS))
@pytest.mark.parametrize("radius", [1.5, 2.4])
def test_weights_equal_brute_force(name: str, radius: float) -> None:
    grid = GRIDS[name]
    flt = DensityFilter(grid, radius)
    ref = _brute_force(grid, radius)
    np.testing.assert_allclose(flt.matrix.toarray(), ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(flt.matrix_t.toarray(), ref.T, rtol=0, atol=1e-15)
    # zero padding: a corner element averages over fewer neighbours than an interior one
    counts = np.diff(flt.matrix.indptr)
    assert counts[0] < counts.max()


@pytest.mark.parametrize("name", list(GRIDS))
def test_constant_fields_are_preserved(name: str) -> None:
    grid = GRIDS[name]
    flt = DensityFilter(grid, 2.4)
    np.testing.assert_allclose(flt.apply(np.full(grid.n_elements, 0.37)), 0.37, rtol=1e-14)
    two = np.stack([np.full(grid.n_elements, 0.2), np.full(grid.n_elements, 0.9)])
    out = flt.apply(two)
    assert out.shape == two.shape
    np.testing.assert_allclose(out, two, rtol=1e-14)


@pytest.mark.parametrize("name", list(GRIDS))
@pytest.mark.parametrize("radius", [1.5, 2.4])
def test_transpose_identity(name: str, radius: float) -> None:
    grid = GRIDS[name]
    flt = DensityFilter(grid, radius)
    rng = np.random.default_rng(7)
    x, y = rng.random(grid.n_elements), rng.standard_normal(grid.n_elements)
    assert flt.apply(x) @ y == pytest.approx(x @ flt.apply_transpose(y), rel=1e-13)
    # and row by row for stacked (m, nel) inputs
    xs, ys = rng.random((3, grid.n_elements)), rng.standard_normal((3, grid.n_elements))
    lhs = np.einsum("ij,ij->i", flt.apply(xs), ys)
    rhs = np.einsum("ij,ij->i", xs, flt.apply_transpose(ys))
    np.testing.assert_allclose(lhs, rhs, rtol=1e-13)
    # the filter is not symmetric near faces, so the transpose is not the filter itself
    assert not np.allclose(flt.apply(y), flt.apply_transpose(y))


@pytest.mark.parametrize("name", list(GRIDS))
@pytest.mark.parametrize("fraction", [0.3, 0.99, 1.0])
def test_radius_at_or_below_the_element_size_is_the_identity(name: str, fraction: float) -> None:
    grid = GRIDS[name]
    flt = DensityFilter(grid, fraction * min(grid.h))
    np.testing.assert_array_equal(flt.matrix.toarray(), np.eye(grid.n_elements))
    x = np.random.default_rng(3).random(grid.n_elements)
    np.testing.assert_array_equal(flt.apply(x), x)
    np.testing.assert_array_equal(flt.apply_transpose(x), x)


def test_filter_smooths_a_spike_locally() -> None:
    grid = GRIDS["2d"]
    flt = DensityFilter(grid, 1.5)
    x = np.zeros(grid.n_elements)
    e = 2 + 6 * 2  # element (2, 2), x-fastest
    x[e] = 1.0
    out = grid.to_field(flt.apply(x))
    # the spike spreads to its 8 neighbours (distances 1 and sqrt 2 < 1.5) and nowhere else
    support = np.argwhere(out > 0)
    assert {tuple(s) for s in support} == {(i, j) for i in (1, 2, 3) for j in (1, 2, 3)}
    assert out[2, 2] == out.max()
    assert out[1, 2] == pytest.approx(out[2, 1]) and out[1, 2] > out[1, 1]


@pytest.mark.parametrize("radius", [0.0, -1.0, np.nan, np.inf])
def test_bad_radius_raises_fem_error(radius: float) -> None:
    with pytest.raises(FemError, match="filter.radius_mm must be positive"):
        DensityFilter(GRIDS["2d"], radius)
