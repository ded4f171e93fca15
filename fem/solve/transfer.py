r"""Grid transfer for geometric multigrid on structured quad and hex grids.

Coarsening halves the element count along every axis. Along an axis of
:math:`n` elements the coarse nodes sit on the fine nodes
:math:`0, 2, 4, \dots` and, when :math:`n` is odd, also on the last node
:math:`n`: the coarse grid has :math:`\lceil n/2 \rceil` cells, the last of
them one fine cell wide when :math:`n` is odd. So every count works, not only
powers of two (the paper mesh has 25 x 25 x 50 elements).

Prolongation is linear interpolation along each axis between the two coarse
nodes that bracket a fine node,

.. math::

    (P_1)_{ic} = \begin{cases} 1 & i = s_c \\
        1 - t & c \text{ the left bracket of } i,\ t = (i - s_c)/(s_{c+1} - s_c) \\
        t & c \text{ the right bracket}\end{cases}

(:math:`s_c` the fine index of coarse node :math:`c`); the grid operator is
the Kronecker product of the axes' operators in the node order of
:mod:`fem.mesh.grid` (x fastest), :math:`P = P_z \otimes P_y \otimes P_x`,
and for vector fields each component is interpolated on its own,
:math:`P \otimes I_d`. It reproduces every field that is linear in each
coordinate (constants and rigid translations exactly).

Boundary conditions: the system lives on the free dofs only, so the rows of
prescribed fine dofs are dropped; a coarse dof left with no free fine dof in
its support is dropped too. The kept coarse basis functions are the
interpolated hats with their prescribed fine values cut off, so the
Galerkin operator :math:`P^T A P` is exactly the fine operator restricted to
the coarse space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from fem.errors import FemError


@dataclass(frozen=True)
class GridDofs:
    """Where a linear system lives: the element grid, dofs per node and the free dofs.

    Parameters
    ----------
    shape : tuple of int
        Elements per axis, ``(nx, nz)`` or ``(nx, ny, nz)``.
    components : int
        Dofs per node (the dimension for elasticity, 1 for the Darcy pressure); dof
        ``components * node + c``.
    free : array of bool, shape (components * n_nodes,)
        The dofs of the system (the others are prescribed).
    """

    shape: tuple[int, ...]
    components: int
    free: np.ndarray

    def __post_init__(self) -> None:
        nodes = int(np.prod([n + 1 for n in self.shape]))
        if np.shape(self.free) != (self.components * nodes,):
            raise FemError(f"multigrid: the free-dof mask has shape {np.shape(self.free)}, the grid "
                           f"{list(self.shape)} with {self.components} dof(s) per node needs "
                           f"({self.components * nodes},)")


def coarse_positions(n: int) -> np.ndarray:
    """Fine node indices of the coarse nodes along an axis of ``n`` elements: 0, 2, ..., and ``n``."""
    pos = np.arange(0, n + 1, 2)
    return pos if pos[-1] == n else np.append(pos, n)


def axis_prolongation(n: int) -> sp.csr_matrix:
    """Linear interpolation from the coarse nodes of an axis of ``n`` elements to its ``n + 1`` fine nodes."""
    pos = coarse_positions(n)
    rows, cols, vals = [pos], [np.arange(pos.size)], [np.ones(pos.size)]
    for c in range(pos.size - 1):
        inner = np.arange(pos[c] + 1, pos[c + 1])
        t = (inner - pos[c]) / (pos[c + 1] - pos[c])
        rows += [inner, inner]
        cols += [np.full(inner.size, c), np.full(inner.size, c + 1)]
        vals += [1.0 - t, t]
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(n + 1, pos.size))


def coarse_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    """Elements per axis of the next coarser grid, ``ceil(n / 2)``."""
    return tuple((n + 1) // 2 for n in shape)


def grid_prolongation(dofs: GridDofs) -> tuple[sp.csr_matrix, GridDofs]:
    """Prolongation from the next coarser grid to the free dofs of ``dofs``.

    Returns
    -------
    P : csr_matrix, shape (free fine dofs, kept coarse dofs)
    coarse : GridDofs
        The coarse grid and its kept dofs, for the next coarsening.
    """
    P = None
    for n in dofs.shape:  # x first: P = P_z (x) P_y (x) P_x
        p1 = axis_prolongation(n)
        P = p1 if P is None else sp.kron(p1, P, format="csr")
    if dofs.components > 1:
        P = sp.kron(P, sp.identity(dofs.components, format="csr"), format="csr")
    P = P.tocsr()[np.asarray(dofs.free, dtype=bool)]
    keep = np.diff(P.tocsc().indptr) > 0
    P = P[:, keep].tocsr()
    P.sort_indices()
    return P, GridDofs(coarse_shape(dofs.shape), dofs.components, keep)
