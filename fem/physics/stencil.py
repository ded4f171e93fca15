r"""Assembly on a structured grid by node stencils, without element triplets.

On a structured grid a node couples with the :math:`3^d` nodes of its
neighbourhood (itself included), each pair through a :math:`c \times c` block
(:math:`c` dofs per node). So every matrix of the analysis fits one padded
array ``data[n, a, s, b]`` (node ``n``, its component ``a``, the ``s``-th
neighbour offset, the neighbour's component ``b``), and an element adds its
matrix block by block: for the local node pair :math:`(p, q)` of an element with
global nodes :math:`n_p, n_q`, the block :math:`c_{t,e}\, k_t[p, q]` goes to
``data[n_p, :, s(q - p), :]``. For a fixed pair, the nodes :math:`n_p` of all
elements form a box of the node grid shifted by corner :math:`p`, so each of the
:math:`(2^d)^2` pairs is one strided slice update of the padded array (no
gather, no scatter, no two writes to the same place).

The system lives on the free dofs; the entries of prescribed rows or columns
and of neighbours outside the grid are dropped by one boolean mask, computed
once, which also gives the CSR pattern (sorted columns: the offsets are
ordered so that neighbour indices increase). Memory: the padded array (8 bytes
per slot, :math:`3^d c^2` slots per node) while a matrix is assembled and the
mask; no per-triplet arrays. :class:`fem.physics.assembly.PatternAssembler`
keeps a sparse map from element coefficients to values instead (12 bytes per
element-matrix entry, and about 80 per entry while it is built): faster per
assembly, but 11.5 GB to build on the 1 mm gripper grid, where this assembler
needs the padded array (0.5 GB) and the mask (64 MB).
"""

from __future__ import annotations

import itertools

import numpy as np
import scipy.sparse as sp

from fem.physics.elements import corner_offsets


class StencilAssembler:
    """Assembles ``sum_t c_t k_t`` on the free dofs of a structured grid, block by block.

    Parameters
    ----------
    shape : tuple of int
        Elements per axis, ``(nx, nz)`` or ``(nx, ny, nz)`` (nodes and elements numbered x fastest).
    components : int
        Dofs per node (``dim`` for elasticity, 1 for a scalar field).
    free : array of bool, shape (components * n_nodes,)
    element_matrices : sequence of arrays, shape (components * 2**dim, components * 2**dim)
        In the local (VTK) node order of :func:`fem.physics.elements.corner_offsets`.
    """

    def __init__(self, shape: tuple[int, ...], components: int, free: np.ndarray,
                 element_matrices: list[np.ndarray]) -> None:
        self.shape = tuple(int(n) for n in shape)
        dim = len(self.shape)
        node_shape = tuple(n + 1 for n in self.shape)
        c = self.components = int(components)
        n_nodes = int(np.prod(node_shape))
        self.mats = [np.asarray(k, dtype=float) for k in element_matrices]
        # neighbour offsets (x, y, z), slowest axis first, so that neighbour indices increase along a row
        offsets = np.array([o[::-1] for o in itertools.product((-1, 0, 1), repeat=dim)])
        index = {tuple(o): s for s, o in enumerate(offsets)}
        corners = corner_offsets(dim)
        self._corners = corners
        self._pairs = [(p, q, index[tuple(corners[q] - corners[p])]) for p in range(2 ** dim) for q in range(2 ** dim)]
        # neighbour node of every (node, offset), -1 outside the grid
        ijk = np.array(np.unravel_index(np.arange(n_nodes), node_shape, order="F")).T  # (n, dim)
        strides = np.cumprod((1, *node_shape[:-1]))
        neighbour = np.full((n_nodes, offsets.shape[0]), -1, dtype=np.int64)
        for s, o in enumerate(offsets):
            target = ijk + o
            inside = np.all((target >= 0) & (target < np.array(node_shape)), axis=1)
            neighbour[inside, s] = target[inside] @ strides
        free = np.asarray(free, dtype=bool)
        self.free = free
        self.free_dofs = np.nonzero(free)[0]
        self.n_free = int(self.free_dofs.size)
        reduced = np.full(c * n_nodes, -1, dtype=np.int64)
        reduced[self.free_dofs] = np.arange(self.n_free)
        # slot (n, a, s, b): row dof c n + a, column dof c neighbour(n, s) + b
        col_dof = c * neighbour[:, None, :, None] + np.arange(c)[None, None, None, :]  # (n, 1, S, c)
        col_red = np.where(neighbour[:, None, :, None] >= 0, reduced[np.maximum(col_dof, 0)], -1)
        del col_dof, neighbour
        row_red = reduced.reshape(n_nodes, c)[:, :, None, None]  # (n, c, 1, 1)
        slots = (n_nodes, c, offsets.shape[0], c)
        keep = np.broadcast_to((row_red >= 0) & (col_red >= 0), slots)
        self._keep = np.ascontiguousarray(keep).ravel()
        self.indices = np.broadcast_to(col_red, slots).ravel()[self._keep].astype(np.int32)
        counts = self._keep.reshape(n_nodes * c, -1).sum(axis=1)[self.free_dofs]
        self.indptr = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)
        self.nnz = int(self.indices.size)
        # the padded values as a node grid, slowest axis first: data[k, j, i, a, s, b]
        self._grid_slots = (*node_shape[::-1], c, offsets.shape[0], c)

    def assemble(self, *coefficients: np.ndarray) -> sp.csr_matrix:
        """``sum_t c_t k_t`` on the free dofs, for element coefficients ``c_t`` of shape ``(nel,)``."""
        c = self.components
        data = np.zeros(self._grid_slots)
        cells = self.shape[::-1]
        for k, coef in zip(self.mats, coefficients, strict=True):
            grid = np.asarray(coef, dtype=float).reshape(cells)[..., None, None]  # (.., z, y, x): x fastest
            for p, q, s in self._pairs:
                block = k[c * p:c * p + c, c * q:c * q + c]
                box = tuple(slice(o, o + n) for o, n in zip(self._corners[p][::-1], cells, strict=True))
                data[(*box, slice(None), s, slice(None))] += grid * block
        values = data.ravel()[self._keep]
        mat = sp.csr_matrix((values, self.indices, self.indptr), shape=(self.n_free, self.n_free), copy=False)
        mat.indices, mat.indptr = self.indices, self.indptr  # the very same objects: solvers may key on them
        return mat


#: Element-matrix entries (times terms) above which :func:`grid_assembler` assembles by stencils: the sparse
#: map of :class:`fem.physics.assembly.PatternAssembler` would hold more than 12 bytes times this (250 MB), and
#: about 80 bytes times the entries while it is built. The paper mesh's elastic system (18 M entries) keeps the
#: map, which assembles in 40 ms against 0.4 s by stencils; the 1 mm grid (144 M) is assembled by stencils.
STENCIL_ABOVE_ENTRIES = 21_000_000


def grid_assembler(shape: tuple[int, ...], components: int, element_dofs: np.ndarray, n_dofs: int, free: np.ndarray,
                   element_matrices: list[np.ndarray]):
    """The assembler for a system on a structured grid: a :class:`PatternAssembler` (the fastest) unless its map
    would exceed :data:`STENCIL_ABOVE_ENTRIES` entries, then a :class:`StencilAssembler`."""
    from fem.physics.assembly import PatternAssembler

    entries = element_dofs.shape[0] * element_dofs.shape[1] ** 2 * len(element_matrices)
    if entries > STENCIL_ABOVE_ENTRIES:
        return StencilAssembler(shape, components, free, element_matrices)
    return PatternAssembler(element_dofs, n_dofs, free, element_matrices)
