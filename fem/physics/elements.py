"""Element matrices of bilinear quads and trilinear hexes by Gauss quadrature.

Every matrix here belongs to one rectangular (2D) or box-shaped (3D) element
with edge lengths ``h`` (mm) and is computed by tensor Gauss-Legendre
quadrature with two points per direction, which integrates every integrand
below exactly (each is at most quadratic per direction on a box).

Local node order is the VTK order: in 2D (x, z) the corners
(0,0), (1,0), (1,1), (0,1); in 3D (x, y, z) the corners
(0,0,0), (1,0,0), (1,1,0), (0,1,0), (0,0,1), (1,0,1), (1,1,1), (0,1,1).
A local dof is ``dim * a + c`` for node ``a`` and component ``c``.

Matrices (``N`` the nodal shape functions, ``B`` the strain-displacement
matrix, ``C`` the elasticity matrix of a unit Young's modulus):

* stiffness   ``k_e = int B^T C B dV``                (per unit modulus)
* conductance ``k_p = int grad(N)^T grad(N) dV``     (Darcy flow)
* drainage    ``k_d = int N^T N dV``                 (Darcy drainage)
* coupling    ``t_e = int N_u^T grad(N_p) dV``       (pressure to load, ``F = -T p``)

In 2D ``dV = t dx dz`` with thickness ``t`` (mm).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from fem.errors import FemError

_CORNERS_2D = np.array([(0, 0), (1, 0), (1, 1), (0, 1)], dtype=float)
_CORNERS_3D = np.array(
    [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)],
    dtype=float,
)

#: Formulations accepted by :func:`elasticity_matrix`.
FORMULATIONS = ("solid", "plane_stress", "plane_strain")


def corner_offsets(dim: int) -> np.ndarray:
    """Unit-cube corner offsets of the local nodes, shape ``(2**dim, dim)``."""
    if dim == 2:
        return _CORNERS_2D.astype(int)
    if dim == 3:
        return _CORNERS_3D.astype(int)
    raise FemError(f"dimension must be 2 or 3, got {dim}")


def elasticity_matrix(nu: float, formulation: str) -> np.ndarray:
    """Elasticity matrix ``C`` of an isotropic material with unit modulus.

    Voigt order: 2D ``(xx, zz, xz)``, 3D ``(xx, yy, zz, yz, xz, xy)`` with
    engineering shear strains.

    * plane stress: ``C = 1/(1-nu^2) [[1, nu, 0], [nu, 1, 0], [0, 0, (1-nu)/2]]``
    * plane strain and solid: ``lambda = nu/((1+nu)(1-2nu))``,
      ``mu = 1/(2(1+nu))``, ``C = lambda 1 1^T + mu diag(2, .., 1, ..)``.
    """
    if formulation not in FORMULATIONS:
        raise FemError(f"formulation must be one of {FORMULATIONS}, got {formulation!r}")
    if not -1.0 < nu < 0.5:
        raise FemError(
            f"poisson ratio must lie in (-1, 0.5) for displacement elements, got {nu}; "
            "nu = 0.5 locks the element (use 0.45-0.49 for elastomers)"
        )
    if formulation == "plane_stress":
        c = np.array([[1.0, nu, 0.0], [nu, 1.0, 0.0], [0.0, 0.0, (1.0 - nu) / 2.0]])
        return c / (1.0 - nu**2)
    lam = nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    mu = 1.0 / (2.0 * (1.0 + nu))
    n_normal = 2 if formulation == "plane_strain" else 3
    n_shear = 1 if formulation == "plane_strain" else 3
    c = np.zeros((n_normal + n_shear,) * 2)
    c[:n_normal, :n_normal] = lam
    c[np.arange(n_normal), np.arange(n_normal)] += 2.0 * mu
    c[np.arange(n_normal, n_normal + n_shear), np.arange(n_normal, n_normal + n_shear)] = mu
    return c


def gauss_points(dim: int, order: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Tensor Gauss-Legendre points on the unit cube ``[0, 1]^dim`` and weights."""
    xi, w = np.polynomial.legendre.leggauss(order)
    xi = 0.5 * (xi + 1.0)
    w = 0.5 * w
    pts = np.array(list(itertools.product(xi, repeat=dim)))
    wts = np.array([np.prod(c) for c in itertools.product(w, repeat=dim)])
    return pts, wts


def shape_functions(xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Multilinear shape functions and their reference gradients at ``xi``.

    Parameters
    ----------
    xi : array, shape (dim,)
        Point in the unit reference cube.

    Returns
    -------
    n : array, shape (nn,)
        ``N_a(xi) = prod_c (c_a xi_c + (1 - c_a)(1 - xi_c))``.
    dn : array, shape (dim, nn)
        ``dN_a / dxi_c``.
    """
    dim = xi.shape[0]
    corners = _CORNERS_2D if dim == 2 else _CORNERS_3D
    factors = corners * xi + (1.0 - corners) * (1.0 - xi)  # (nn, dim)
    n = np.prod(factors, axis=1)
    dn = np.empty((dim, corners.shape[0]))
    for c in range(dim):
        others = np.prod(np.delete(factors, c, axis=1), axis=1)
        dn[c] = (2.0 * corners[:, c] - 1.0) * others
    return n, dn


def strain_displacement(dn_phys: np.ndarray) -> np.ndarray:
    """Strain-displacement matrix ``B`` from physical shape gradients.

    ``dn_phys`` has shape ``(dim, nn)``; the result has shape
    ``(3, 2 nn)`` in 2D and ``(6, 3 nn)`` in 3D (Voigt order of
    :func:`elasticity_matrix`).
    """
    dim, nn = dn_phys.shape
    if dim == 2:
        b = np.zeros((3, 2 * nn))
        b[0, 0::2] = dn_phys[0]
        b[1, 1::2] = dn_phys[1]
        b[2, 0::2] = dn_phys[1]
        b[2, 1::2] = dn_phys[0]
        return b
    b = np.zeros((6, 3 * nn))
    dx, dy, dz = dn_phys
    b[0, 0::3] = dx
    b[1, 1::3] = dy
    b[2, 2::3] = dz
    b[3, 1::3] = dz
    b[3, 2::3] = dy
    b[4, 0::3] = dz
    b[4, 2::3] = dx
    b[5, 0::3] = dy
    b[5, 1::3] = dx
    return b


@dataclass(frozen=True)
class ElementMatrices:
    """All element matrices of one box element.

    Parameters
    ----------
    h : tuple of float
        Edge lengths in mm, ``(hx, hz)`` in 2D or ``(hx, hy, hz)`` in 3D.
    nu : float
        Poisson ratio.
    formulation : str
        ``"solid"`` in 3D, ``"plane_stress"`` or ``"plane_strain"`` in 2D.
    thickness : float
        Out-of-plane thickness in mm (2D only; ignored in 3D).
    """

    h: tuple[float, ...]
    nu: float
    formulation: str = "solid"
    thickness: float = 1.0

    def __post_init__(self) -> None:
        dim = len(self.h)
        if dim not in (2, 3):
            raise FemError(f"element size must have 2 or 3 entries, got {self.h}")
        if any(not np.isfinite(x) or x <= 0 for x in self.h):
            raise FemError(f"element sizes must be positive, got {self.h}")
        if (dim == 3) != (self.formulation == "solid"):
            raise FemError(
                f"formulation {self.formulation!r} does not fit a {dim}D element: "
                "use 'solid' in 3D and 'plane_stress' or 'plane_strain' in 2D"
            )
        if dim == 2 and not self.thickness > 0:
            raise FemError(f"thickness must be positive, got {self.thickness}")

    @property
    def dim(self) -> int:
        return len(self.h)

    @property
    def n_nodes(self) -> int:
        return 2**self.dim

    @cached_property
    def _quadrature(self) -> list[tuple[float, np.ndarray, np.ndarray]]:
        """Per Gauss point: weight * |J|, N, physical grad N."""
        h = np.asarray(self.h, dtype=float)
        scale = np.prod(h) * (self.thickness if self.dim == 2 else 1.0)
        out = []
        pts, wts = gauss_points(self.dim)
        for xi, w in zip(pts, wts, strict=True):
            n, dn = shape_functions(xi)
            out.append((w * scale, n, dn / h[:, None]))
        return out

    @cached_property
    def stiffness(self) -> np.ndarray:
        """``k_e = int B^T C B dV`` for unit modulus, shape ``(dim nn, dim nn)``."""
        c = elasticity_matrix(self.nu, self.formulation)
        k = sum(w * strain_displacement(g).T @ c @ strain_displacement(g) for w, _, g in self._quadrature)
        return 0.5 * (k + k.T)

    @cached_property
    def conductance(self) -> np.ndarray:
        """``k_p = int grad(N)^T grad(N) dV``, shape ``(nn, nn)``."""
        k = sum(w * g.T @ g for w, _, g in self._quadrature)
        return 0.5 * (k + k.T)

    @cached_property
    def drainage(self) -> np.ndarray:
        """``k_d = int N^T N dV``, shape ``(nn, nn)``."""
        k = sum(w * np.outer(n, n) for w, n, _ in self._quadrature)
        return 0.5 * (k + k.T)

    @cached_property
    def coupling(self) -> np.ndarray:
        """``t_e = int N_u^T grad(N_p) dV``, shape ``(dim nn, nn)``.

        Row ``dim * a + c`` holds ``int N_a dN_b/dx_c dV``; the consistent
        load of a nodal pressure field is ``f_e = -t_e p_e``.
        """
        t = np.zeros((self.dim * self.n_nodes, self.n_nodes))
        for w, n, g in self._quadrature:
            for c in range(self.dim):
                t[c :: self.dim] += w * np.outer(n, g[c])
        return t
