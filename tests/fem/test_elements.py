"""Element matrices (fem.physics.elements) against closed forms, quadrature, patch tests and beam theory.

Every reference here is computed independently of the 2x2(x2) Gauss rule the
module uses: the classic 88-line code's unit-square stiffness, 1D
stiffness/mass tensor products for boxes, a hand-rolled order-4 Gauss rule,
exact linear fields (patch test) and Euler-Bernoulli/Timoshenko beams.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from fem.errors import FemError
from fem.mesh.grid import Grid
from fem.physics.assembly import PatternAssembler, assemble_coo
from fem.physics.elements import (
    ElementMatrices,
    corner_offsets,
    elasticity_matrix,
    gauss_points,
    shape_functions,
    strain_displacement,
)

BOXES = [(1.0, 1.0), (2.0, 0.5), (0.3, 1.7), (1.0, 1.0, 1.0), (2.0, 0.5, 1.25), (0.4, 1.1, 0.7)]


def _em(h: tuple[float, ...], nu: float = 0.3, thickness: float = 1.0) -> ElementMatrices:
    return ElementMatrices(h, nu, "plane_stress" if len(h) == 2 else "solid", thickness)


# --- closed forms --------------------------------------------------------------------------------


def _ke88(nu: float) -> np.ndarray:
    """Stiffness of the unit square (plane stress, E = 1) from the 88-line code (Andreassen et al. 2011).

    Dofs (u1, v1, u2, v2, ...) for the nodes lower-left, lower-right, upper-right, upper-left.
    """
    A11 = np.array([[12, 3, -6, -3], [3, 12, 3, 0], [-6, 3, 12, -3], [-3, 0, -3, 12]])
    A12 = np.array([[-6, -3, 0, 3], [-3, -6, -3, -6], [0, -3, -6, 3], [3, -6, 3, -6]])
    B11 = np.array([[-4, 3, -2, 9], [3, -4, -9, 4], [-2, -9, -4, -3], [9, 4, -3, -4]])
    B12 = np.array([[2, -3, 4, -9], [-3, 2, 9, -2], [4, 9, 2, 3], [-9, -2, 3, 2]])
    return (np.block([[A11, A12], [A12.T, A11]]) + nu * np.block([[B11, B12], [B12.T, B11]])) / (24 * (1 - nu**2))


def _dof_permutation_88_to_ours() -> np.ndarray:
    """``perm[i]`` = the 88-code dof that is our local dof ``i`` (matched by corner coordinates)."""
    corners_88 = [(0, 0), (1, 0), (1, 1), (0, 1)]  # (x, y) with y up: LL, LR, UR, UL
    node = [corners_88.index(tuple(c)) for c in corner_offsets(2)]  # our x, z <-> 88's x, y
    return np.array([2 * node[a] + c for a in range(4) for c in range(2)])


def _tensor_form(h: tuple[float, ...], factors: Callable[[np.ndarray, np.ndarray], float]) -> np.ndarray:
    """``M[a, b] = sum_terms prod_axes f(axis, a_axis, b_axis)`` over the VTK corners."""
    corners = corner_offsets(len(h))
    nn = corners.shape[0]
    out = np.zeros((nn, nn))
    for a, b in itertools.product(range(nn), repeat=2):
        out[a, b] = factors(corners[a], corners[b])
    return out


def _k1(h: float, i: int, j: int) -> float:  # int_0^h N_i' N_j' dx
    return (1.0 if i == j else -1.0) / h


def _m1(h: float, i: int, j: int) -> float:  # int_0^h N_i N_j dx
    return h / 3.0 if i == j else h / 6.0


def _g1(h: float, i: int, j: int) -> float:  # int_0^h N_i N_j' dx
    return 0.5 if j == 1 else -0.5


def _conductance_exact(h: tuple[float, ...]) -> np.ndarray:
    dim = len(h)

    def f(a: np.ndarray, b: np.ndarray) -> float:
        return sum(
            np.prod([(_k1 if c == d else _m1)(h[c], a[c], b[c]) for c in range(dim)]) for d in range(dim)
        )

    return _tensor_form(h, f)


def _drainage_exact(h: tuple[float, ...]) -> np.ndarray:
    return _tensor_form(h, lambda a, b: np.prod([_m1(h[c], a[c], b[c]) for c in range(len(h))]))


def _coupling_exact(h: tuple[float, ...]) -> np.ndarray:
    dim = len(h)
    corners = corner_offsets(dim)
    nn = corners.shape[0]
    t = np.zeros((dim * nn, nn))
    for a, b, d in itertools.product(range(nn), range(nn), range(dim)):
        t[dim * a + d, b] = np.prod(
            [(_g1 if c == d else _m1)(h[c], corners[a][c], corners[b][c]) for c in range(dim)]
        )
    return t


def _stiffness_by_gauss(h: tuple[float, ...], nu: float, formulation: str, thickness: float = 1.0,
                        order: int = 4) -> np.ndarray:
    """``int B^T C B dV`` with a hand-built ``B`` and an order-``order`` tensor Gauss rule."""
    dim = len(h)
    hh = np.asarray(h, dtype=float)
    c = elasticity_matrix(nu, formulation)
    nn = 2**dim
    k = np.zeros((dim * nn, dim * nn))
    pts, wts = gauss_points(dim, order)
    jac = np.prod(hh) * (thickness if dim == 2 else 1.0)
    for xi, w in zip(pts, wts, strict=True):
        _, dn = shape_functions(xi)
        g = dn / hh[:, None]
        b = np.zeros((c.shape[0], dim * nn))
        for a in range(nn):
            if dim == 2:
                gx, gz = g[:, a]
                b[:, 2 * a : 2 * a + 2] = [[gx, 0], [0, gz], [gz, gx]]
            else:
                gx, gy, gz = g[:, a]
                b[:, 3 * a : 3 * a + 3] = [[gx, 0, 0], [0, gy, 0], [0, 0, gz], [0, gz, gy], [gz, 0, gx], [gy, gx, 0]]
        k += w * jac * b.T @ c @ b
    return k


def _rigid_modes(h: tuple[float, ...]) -> np.ndarray:
    """Rigid-body modes of one element, columns, shape ``(dim nn, dim (dim+1)/2)``."""
    dim = len(h)
    x = corner_offsets(dim) * np.asarray(h)
    nn = x.shape[0]
    modes = []
    for c in range(dim):
        m = np.zeros((nn, dim))
        m[:, c] = 1.0
        modes.append(m)
    for a, b in itertools.combinations(range(dim), 2):  # rotation in the (a, b) plane
        m = np.zeros((nn, dim))
        m[:, a] = -x[:, b]
        m[:, b] = x[:, a]
        modes.append(m)
    return np.stack([m.ravel() for m in modes], axis=1)


# --- elasticity matrix and shape functions ------------------------------------------------------


@pytest.mark.parametrize("nu", [0.0, 0.3, 0.45])
def test_elasticity_matrix_inverts_to_the_isotropic_compliance(nu: float) -> None:
    s3 = np.zeros((6, 6))
    s3[:3, :3] = -nu
    s3[np.arange(3), np.arange(3)] = 1.0
    s3[np.arange(3, 6), np.arange(3, 6)] = 2 * (1 + nu)
    np.testing.assert_allclose(np.linalg.inv(elasticity_matrix(nu, "solid")), s3, atol=1e-13)
    stress = np.array([[1, -nu, 0], [-nu, 1, 0], [0, 0, 2 * (1 + nu)]])
    np.testing.assert_allclose(np.linalg.inv(elasticity_matrix(nu, "plane_stress")), stress, atol=1e-13)
    strain = np.array([[1 - nu**2, -nu * (1 + nu), 0], [-nu * (1 + nu), 1 - nu**2, 0], [0, 0, 2 * (1 + nu)]])
    np.testing.assert_allclose(np.linalg.inv(elasticity_matrix(nu, "plane_strain")), strain, atol=1e-13)


@pytest.mark.parametrize("dim", [2, 3])
def test_shape_functions_interpolate_corners_and_have_consistent_gradients(dim: int) -> None:
    corners = corner_offsets(dim).astype(float)
    for a, xa in enumerate(corners):
        n, _ = shape_functions(xa)
        np.testing.assert_allclose(n, np.eye(2**dim)[a], atol=1e-15)
    rng = np.random.default_rng(0)
    for xi in rng.random((5, dim)):
        n, dn = shape_functions(xi)
        assert n.sum() == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(dn.sum(axis=1), 0.0, atol=1e-15)
        np.testing.assert_allclose(corners.T @ n, xi, atol=1e-15)  # reproduces linear fields
        for c in range(dim):
            e = np.eye(dim)[c] * 1e-6
            fd = (shape_functions(xi + e)[0] - shape_functions(xi - e)[0]) / 2e-6
            np.testing.assert_allclose(dn[c], fd, atol=1e-9)


def test_gauss_points_integrate_polynomials_exactly_on_the_unit_cube() -> None:
    pts, wts = gauss_points(3, 4)
    assert pts.shape == (64, 3) and wts.sum() == pytest.approx(1.0, abs=1e-14)
    # x^7 y^6 z^2 is within the reach of 4 points per direction (degree <= 7)
    assert wts @ (pts[:, 0] ** 7 * pts[:, 1] ** 6 * pts[:, 2] ** 2) == pytest.approx(1 / 8 / 7 / 3, rel=1e-13)
    pts2, wts2 = gauss_points(2)
    assert wts2 @ (pts2[:, 0] ** 3 * pts2[:, 1] ** 2) == pytest.approx(1 / 12, rel=1e-13)
    assert wts2 @ pts2[:, 0] ** 4 != pytest.approx(1 / 5, rel=1e-6)  # 2 points stop at degree 3


# --- stiffness ------------------------------------------------------------------------------------


@pytest.mark.parametrize("nu", [0.0, 0.3, 0.45])
def test_unit_square_stiffness_equals_the_88_line_code(nu: float) -> None:
    perm = _dof_permutation_88_to_ours()
    np.testing.assert_array_equal(perm, np.arange(8))  # the 88 order (LL, LR, UR, UL) is the VTK order
    expected = _ke88(nu)[np.ix_(perm, perm)]
    np.testing.assert_allclose(_em((1.0, 1.0), nu).stiffness, expected, rtol=0, atol=1e-14)


def test_stiffness_of_a_scaled_square_is_scale_free_in_2d_and_linear_in_3d() -> None:
    # 2D: k ~ h^(d-2) = h^0 for a square; 3D: k ~ h for a cube
    np.testing.assert_allclose(_em((2.5, 2.5)).stiffness, _em((1.0, 1.0)).stiffness, atol=1e-13)
    np.testing.assert_allclose(_em((2.5,) * 3).stiffness, 2.5 * _em((1.0,) * 3).stiffness, atol=1e-13)


@pytest.mark.parametrize("h", BOXES, ids=str)
@pytest.mark.parametrize("nu", [0.2, 0.45])
def test_stiffness_matches_an_order_4_gauss_rule(h: tuple[float, ...], nu: float) -> None:
    formulations = ["plane_stress", "plane_strain"] if len(h) == 2 else ["solid"]
    for formulation in formulations:
        k = ElementMatrices(h, nu, formulation, 1.7).stiffness
        ref = _stiffness_by_gauss(h, nu, formulation, 1.7 if len(h) == 2 else 1.0)
        np.testing.assert_allclose(k, ref, rtol=0, atol=1e-13 * np.abs(ref).max())


@pytest.mark.parametrize("h", BOXES, ids=str)
def test_stiffness_is_symmetric_psd_with_exactly_the_rigid_body_kernel(h: tuple[float, ...]) -> None:
    dim = len(h)
    k = _em(h, 0.45).stiffness
    np.testing.assert_array_equal(k, k.T)
    modes = _rigid_modes(h)
    assert modes.shape[1] == dim * (dim + 1) // 2
    assert np.linalg.norm(k @ modes) <= 1e-12 * np.linalg.norm(k) * np.linalg.norm(modes)
    lam = np.linalg.eigvalsh(k)
    assert lam.min() >= -1e-12 * lam.max()
    zero = np.abs(lam) <= 1e-10 * lam.max()
    assert zero.sum() == dim * (dim + 1) // 2
    assert np.sort(lam)[zero.sum()] > 1e-4 * lam.max()  # the softest deformation mode is clearly positive


@pytest.mark.parametrize("h", [(1.0, 1.0), (2.0, 0.5)], ids=str)
@pytest.mark.parametrize("nu", [0.0, 0.2, 0.33])  # nu' = nu / (1 - nu) must stay below 0.5
def test_plane_strain_equals_plane_stress_with_effective_constants(h: tuple[float, float], nu: float) -> None:
    # plane strain (E, nu) == plane stress (E' = E / (1 - nu^2), nu' = nu / (1 - nu))
    strain = ElementMatrices(h, nu, "plane_strain").stiffness
    stress = ElementMatrices(h, nu / (1 - nu), "plane_stress").stiffness / (1 - nu**2)
    np.testing.assert_allclose(strain, stress, rtol=0, atol=1e-13 * np.abs(stress).max())
    if nu > 0:
        assert not np.allclose(strain, ElementMatrices(h, nu, "plane_stress").stiffness)


@pytest.mark.parametrize("formulation", ["plane_stress", "plane_strain"])
def test_every_2d_matrix_scales_linearly_with_thickness(formulation: str) -> None:
    one = ElementMatrices((1.5, 0.5), 0.3, formulation, 1.0)
    thick = ElementMatrices((1.5, 0.5), 0.3, formulation, 2.75)
    for name in ("stiffness", "conductance", "drainage", "coupling"):
        np.testing.assert_allclose(getattr(thick, name), 2.75 * getattr(one, name), rtol=1e-14, atol=1e-15)


def test_thickness_is_ignored_in_3d() -> None:
    a = ElementMatrices((1.0, 2.0, 0.5), 0.3, "solid", 1.0)
    b = ElementMatrices((1.0, 2.0, 0.5), 0.3, "solid", 3.0)
    for name in ("stiffness", "conductance", "drainage", "coupling"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_strain_displacement_gives_the_strain_of_a_linear_field() -> None:
    rng = np.random.default_rng(1)
    for dim in (2, 3):
        grad = rng.standard_normal((dim, dim))  # grad[i, j] = du_i/dx_j
        x = corner_offsets(dim) * 1.3
        u = (x @ grad.T).ravel()
        _, dn = shape_functions(rng.random(dim))
        eps = strain_displacement(dn / 1.3) @ u
        if dim == 2:
            expected = [grad[0, 0], grad[1, 1], grad[0, 1] + grad[1, 0]]
        else:
            expected = [grad[0, 0], grad[1, 1], grad[2, 2], grad[1, 2] + grad[2, 1], grad[0, 2] + grad[2, 0],
                        grad[0, 1] + grad[1, 0]]
        np.testing.assert_allclose(eps, expected, atol=1e-13)


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [
        ({"h": (1.0, 1.0), "nu": 0.5, "formulation": "plane_stress"}, "poisson"),
        ({"h": (1.0, 1.0), "nu": -1.0, "formulation": "plane_stress"}, "poisson"),
        ({"h": (1.0, 1.0), "nu": 0.3, "formulation": "solid"}, "formulation"),
        ({"h": (1.0, 1.0, 1.0), "nu": 0.3, "formulation": "plane_stress"}, "formulation"),
        ({"h": (1.0, 0.0), "nu": 0.3, "formulation": "plane_stress"}, "positive"),
        ({"h": (1.0,), "nu": 0.3, "formulation": "plane_stress"}, "2 or 3"),
        ({"h": (1.0, 1.0), "nu": 0.3, "formulation": "plane_stress", "thickness": 0.0}, "thickness"),
        ({"h": (1.0, 1.0), "nu": 0.3, "formulation": "membrane"}, "formulation"),
    ],
)
def test_bad_element_parameters_raise_fem_error(kwargs: dict, fragment: str) -> None:
    with pytest.raises(FemError, match=fragment):
        ElementMatrices(**kwargs).stiffness  # noqa: B018


# --- Darcy conductance and drainage ------------------------------------------------------------


def test_unit_square_conductance_and_drainage_closed_forms() -> None:
    em = _em((1.0, 1.0))
    kp = np.array([[4, -1, -2, -1], [-1, 4, -1, -2], [-2, -1, 4, -1], [-1, -2, -1, 4]]) / 6
    kd = np.array([[4, 2, 1, 2], [2, 4, 2, 1], [1, 2, 4, 2], [2, 1, 2, 4]]) / 36
    np.testing.assert_allclose(em.conductance, kp, rtol=0, atol=1e-15)
    np.testing.assert_allclose(em.drainage, kd, rtol=0, atol=1e-15)


def test_unit_cube_conductance_and_drainage_closed_forms() -> None:
    em = _em((1.0, 1.0, 1.0))
    np.testing.assert_allclose(np.diag(em.conductance), 1 / 3, rtol=1e-14)
    np.testing.assert_allclose(np.diag(em.drainage), 1 / 27, rtol=1e-14)
    np.testing.assert_allclose(em.conductance.sum(axis=1), 0.0, atol=1e-15)
    assert em.drainage.sum() == pytest.approx(1.0, rel=1e-14)
    # by Hamming distance d between corners: conductance 1/3, 0, -1/12, -1/12; drainage (1/27) / 2^d
    corners = corner_offsets(3)
    dist = np.abs(corners[:, None, :] - corners[None, :, :]).sum(axis=2)
    np.testing.assert_allclose(em.conductance, np.array([1 / 3, 0, -1 / 12, -1 / 12])[dist], atol=1e-15)
    np.testing.assert_allclose(em.drainage, (1 / 27) * 0.5**dist, atol=1e-15)


@pytest.mark.parametrize("h", BOXES, ids=str)
def test_conductance_drainage_coupling_equal_tensor_product_closed_forms(h: tuple[float, ...]) -> None:
    em = _em(h)
    np.testing.assert_allclose(em.conductance, _conductance_exact(h), rtol=0, atol=1e-14 * max(h) / min(h))
    np.testing.assert_allclose(em.drainage, _drainage_exact(h), rtol=0, atol=1e-15)
    np.testing.assert_allclose(em.coupling, _coupling_exact(h), rtol=0, atol=1e-15)
    # and structure: symmetric, conductance kills constants, drainage integrates to the volume
    vol = float(np.prod(h))
    np.testing.assert_array_equal(em.conductance, em.conductance.T)
    np.testing.assert_allclose(em.conductance @ np.ones(2 ** len(h)), 0.0, atol=1e-14 * max(h) / min(h))
    assert em.drainage.sum() == pytest.approx(vol, rel=1e-14)
    assert np.linalg.eigvalsh(em.drainage).min() > 0
    lam = np.linalg.eigvalsh(em.conductance)
    assert (np.abs(lam) < 1e-12 * lam.max()).sum() == 1  # only the constant in the kernel


@pytest.mark.parametrize("h", BOXES, ids=str)
def test_conductance_energy_of_a_linear_pressure(h: tuple[float, ...]) -> None:
    # p = g . x has int |grad p|^2 dV = |g|^2 V and int p^2 dV is exact for the drainage
    dim = len(h)
    x = corner_offsets(dim) * np.asarray(h)
    g = np.arange(1.0, dim + 1.0)
    p = x @ g
    em = _em(h)
    vol = float(np.prod(h))
    assert p @ em.conductance @ p == pytest.approx(g @ g * vol, rel=1e-13)
    # int (g.x)^2 = sum_c g_c^2 h_c^2/3 V + sum_{c != d} g_c g_d h_c h_d / 4 V
    hh = np.asarray(h) * g
    exact = vol * (np.sum(hh**2) / 3 + (np.sum(hh) ** 2 - np.sum(hh**2)) / 4)
    assert p @ em.drainage @ p == pytest.approx(exact, rel=1e-13)


# --- coupling -------------------------------------------------------------------------------------


@pytest.mark.parametrize("h", BOXES, ids=str)
def test_coupling_sums(h: tuple[float, ...]) -> None:
    dim = len(h)
    nn = 2**dim
    t = _em(h).coupling
    assert t.shape == (dim * nn, nn)
    # sum_b N_b = 1 => sum_b dN_b/dx_c = 0: every row sums to zero
    np.testing.assert_allclose(t.sum(axis=1), 0.0, atol=1e-15)
    # sum_a N_a = 1 => sum_a t[dim a + c, b] = int dN_b/dx_c dV = +-(volume / h_c) / 2^(dim-1)
    corners = corner_offsets(dim)
    vol = float(np.prod(h))
    for c in range(dim):
        expected = (2 * corners[:, c] - 1) * vol / h[c] / 2 ** (dim - 1)
        np.testing.assert_allclose(t[c::dim].sum(axis=0), expected, atol=1e-15)
    # the total: sum over a and b of int N_a dN_b/dx_c dV = 0
    np.testing.assert_allclose(t.sum(), 0.0, atol=1e-14)


@pytest.mark.parametrize("h", BOXES, ids=str)
def test_coupling_of_a_linear_pressure_is_the_consistent_body_force(h: tuple[float, ...]) -> None:
    # p = p0 + g.x  =>  f = -grad p = -g, and its consistent nodal load is -g int N_a dV = -g V / nn
    dim = len(h)
    nn = 2**dim
    x = corner_offsets(dim) * np.asarray(h)
    g = np.array([0.7, -1.9, 2.3])[:dim]
    p = 5.0 + x @ g
    t = _em(h).coupling
    force = (-t @ p).reshape(nn, dim)
    vol = float(np.prod(h))
    np.testing.assert_allclose(force, np.tile(-g * vol / nn, (nn, 1)), rtol=0, atol=1e-14)
    # a constant pressure gives no load at all
    np.testing.assert_allclose(t @ np.full(nn, 3.0), 0.0, atol=1e-14)


def test_coupling_of_a_bilinear_pressure_matches_an_order_4_gauss_rule() -> None:
    # a non-linear field tests the entries, not only the sums: p = x z (2D), p = x y z (3D)
    for h in ((1.5, 0.6), (1.5, 0.6, 0.9)):
        dim = len(h)
        x = corner_offsets(dim) * np.asarray(h)
        p = np.prod(x, axis=1)
        pts, wts = gauss_points(dim, 4)
        ref = np.zeros(dim * 2**dim)
        for xi, w in zip(pts, wts, strict=True):
            n, _ = shape_functions(xi)
            X = xi * np.asarray(h)
            grad = np.array([np.prod(np.delete(X, c)) for c in range(dim)])
            ref += w * np.prod(h) * np.kron(n, grad)
        np.testing.assert_allclose(_em(h).coupling @ p, ref, rtol=0, atol=1e-14)


# --- assembled problems ---------------------------------------------------------------------------


def _solve_with_prescribed(grid: Grid, ke: np.ndarray, fixed: np.ndarray, values: np.ndarray,
                           f: np.ndarray | None = None) -> np.ndarray:
    """Solve ``K u = f`` with ``u[fixed] = values`` (homogeneous unit modulus)."""
    n = grid.n_dofs
    free = np.ones(n, dtype=bool)
    free[fixed] = False
    ones = np.ones(grid.n_elements)
    k_ff = PatternAssembler(grid.element_dofs, n, free, [ke]).assemble(ones)
    k_full = assemble_coo(grid.element_dofs, n, np.ones(n, dtype=bool), ke, ones)
    u = np.zeros(n)
    u[fixed] = values
    rhs = (np.zeros(n) if f is None else f)[free] - k_full[free][:, fixed] @ values
    u[free] = spla.spsolve(k_ff.tocsc(), rhs)
    return u


@pytest.mark.parametrize(
    ("shape", "h", "nu"),
    [((4, 3), (1.3, 0.7), 0.3), ((5, 5), (1.0, 1.0), 0.45), ((3, 3, 3), (1.0, 0.8, 1.2), 0.3),
     ((4, 3, 3), (0.5, 1.0, 2.0), 0.45)],
    ids=["2d", "2d-square", "3d", "3d-box"],
)
def test_constant_strain_patch_test(shape: tuple[int, ...], h: tuple[float, ...], nu: float) -> None:
    grid = Grid(shape, h, origin=tuple(0.5 * (c + 1) for c in range(len(shape))))
    dim = grid.dim
    rng = np.random.default_rng(42)
    u0, grad = rng.standard_normal(dim), rng.standard_normal((dim, dim))  # general: strain plus rotation
    xyz = grid.node_coords
    exact = (u0 + (xyz - np.asarray(grid.origin)) @ grad.T).ravel()  # dof = dim * node + component
    lo, hi = np.asarray(grid.origin), np.asarray(grid.origin) + np.asarray(grid.lengths)
    boundary = np.any(np.isclose(xyz, lo) | np.isclose(xyz, hi), axis=1)
    assert 0 < (~boundary).sum() < grid.n_nodes
    fixed = (dim * np.nonzero(boundary)[0][:, None] + np.arange(dim)).ravel()
    ke = ElementMatrices(grid.h, nu, "plane_stress" if dim == 2 else "solid").stiffness
    u = _solve_with_prescribed(grid, ke, fixed, exact[fixed])
    np.testing.assert_allclose(u, exact, rtol=0, atol=1e-10 * np.abs(exact).max())


def _cantilever_tip_deflection(nz: int, nu: float, slenderness: int = 10) -> float:
    """Mid-height tip deflection of a plane-stress cantilever, H = 1 mm, t = 1 mm, E = 1 MPa, P = 1 N."""
    height, length = 1.0, float(slenderness)
    grid = Grid((slenderness * nz, nz), (length / (slenderness * nz), height / nz))
    xyz = grid.node_coords
    root = np.nonzero(np.isclose(xyz[:, 0], 0.0))[0]
    tip = np.nonzero(np.isclose(xyz[:, 0], length))[0]
    fixed = np.concatenate([2 * root, 2 * root + 1])
    f = np.zeros(grid.n_dofs)
    edge = np.isclose(xyz[tip, 1], 0.0) | np.isclose(xyz[tip, 1], height)
    f[2 * tip + 1] = -np.where(edge, 0.5, 1.0) / nz  # uniform shear traction, total -1 N
    assert f.sum() == pytest.approx(-1.0)
    ke = ElementMatrices(grid.h, nu, "plane_stress").stiffness
    u = _solve_with_prescribed(grid, ke, fixed, np.zeros(fixed.size), f)
    mid = tip[np.isclose(xyz[tip, 1], height / 2)]
    return -float(u[2 * mid[0] + 1])


def test_cantilever_tip_deflection_converges_to_beam_theory_at_second_order() -> None:
    nu, slenderness = 0.3, 10
    euler = slenderness**3 / (3 * (1 / 12))  # P L^3 / (3 E I), I = t H^3 / 12
    timoshenko = euler + slenderness / ((5 / 6) / (2 * (1 + nu)))  # + P L / (kappa G A)
    d = np.array([_cantilever_tip_deflection(nz, nu, slenderness) for nz in (2, 4, 8, 16)])
    # bilinear quads are too stiff (shear locking in bending) and approach from below
    assert np.all(np.diff(d) > 0) and d[-1] < timoshenko
    err = timoshenko - d
    assert np.all(err[1:] < err[:-1])
    rates = np.log2((d[1:-1] - d[:-2]) / (d[2:] - d[1:-1]))  # Richardson: observed order from 3 levels
    assert np.all((rates > 1.5) & (rates < 2.5)), rates
    assert rates[-1] > rates[0]  # approaching the asymptotic order 2
    limit = d[-1] + (d[-1] - d[-2]) / (2 ** rates[-1] - 1)
    assert limit == pytest.approx(timoshenko, rel=0.005)
    assert limit == pytest.approx(euler, rel=0.02)
    # against Timoshenko itself (whose 0.1 % modelling gap to the 2D solid shows only on the finest mesh)
    rates_vs_theory = np.log2(err[:2] / err[1:3])
    assert np.all((rates_vs_theory > 1.5) & (rates_vs_theory < 2.5)), rates_vs_theory
