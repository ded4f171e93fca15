"""Structured quad (2D) and hex (3D) grids.

Axes follow the project convention: 2D grids span ``(x, z)``, 3D grids
``(x, y, z)``; x runs outwards from the symmetry plane, y is the extrusion
axis and z points up. Element fields have shape ``(nx, nz)`` or
``(nx, ny, nz)`` and are flattened x-fastest (``order="F"``), the order of
VTK image data. Node ``(i, j, k)`` has index ``i + (nx+1) * (j + (ny+1) * k)``
and dof ``dim * node + component``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from fem.errors import FemError
from fem.physics.elements import corner_offsets

#: Axis names of 2D and 3D grids, in array order.
AXES = {2: ("x", "z"), 3: ("x", "y", "z")}

#: Bytes per entry of the element-matrix triplets while the stiffness pattern is built
#: (:class:`fem.physics.assembly.PatternAssembler`: rows, cols, keys, the sort and its inverse, element and
#: local indices, the coefficient map's data and indices): measured 1.57 GB peak for the paper mesh
#: (31,250 hexes, 18.0 M triplets), 87 bytes per triplet with the interpreter.
ASSEMBLY_BYTES_PER_TRIPLET = 80

#: Nonzeros of the elastic Cholesky factor (PARDISO, nested dissection) per ``n ** (4/3)`` in 3D and per
#: ``n * log2(n)`` in 2D, ``n`` the free dofs: measured 12 to 19.5 in 3D on 1.8 k to 101 k dofs (growing
#: slowly; 25 bounds it up to about a million dofs), 4.7 to 5.3 in 2D on 15 k to 160 k dofs.
FACTOR_FILL = {3: 25.0, 2: 7.0}

#: The same for the scalar Darcy problem (one dof per node): measured 8.5 to 9.7 in 3D on 4 k to 70 k nodes.
SCALAR_FACTOR_FILL = {3: 12.0, 2: 7.0}

#: What the multigrid holds beside the fine matrix, in fine matrices: the Galerkin product's transient ``A P``
#: (about one), a float32 copy of the values for the cycle (a third), the coarse levels (a sixth).
MULTIGRID_MATRIX_COPIES = 1.5

#: ``'auto'`` picks the multigrid from this many dofs on (:data:`fem.solve.AUTO_MG_DOFS`, repeated here because
#: the grid sits below the solvers; a test holds the two equal).
AUTO_MG_DOFS = 50_000

#: The interpreter with numpy, scipy and torch loaded, before any array of the analysis (measured 0.15-0.3 GB).
BASELINE_BYTES = 0.3e9


@dataclass(frozen=True)
class Grid:
    """A structured grid of equal box elements.

    Parameters
    ----------
    shape : tuple of int
        Elements per axis, ``(nx, nz)`` or ``(nx, ny, nz)``.
    h : tuple of float
        Element edge lengths in mm, one per axis.
    origin : tuple of float, optional
        Coordinates (mm) of node 0; zeros by default.
    """

    shape: tuple[int, ...]
    h: tuple[float, ...]
    origin: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        if len(self.shape) not in (2, 3):
            raise FemError(f"grid.shape must have 2 or 3 entries, got {list(self.shape)}")
        if any(int(n) != n or n < 1 for n in self.shape):
            raise FemError(f"grid.shape entries must be positive integers, got {list(self.shape)}")
        if len(self.h) != len(self.shape):
            raise FemError(f"grid element size needs {len(self.shape)} entries, got {list(self.h)}")
        if any(not np.isfinite(v) or v <= 0 for v in self.h):
            raise FemError(f"grid element size must be positive, got {list(self.h)}")
        object.__setattr__(self, "shape", tuple(int(n) for n in self.shape))
        object.__setattr__(self, "h", tuple(float(v) for v in self.h))
        if self.origin is None:
            object.__setattr__(self, "origin", (0.0,) * self.dim)

    # --- sizes -----------------------------------------------------------------
    @property
    def dim(self) -> int:
        return len(self.shape)

    @property
    def axes(self) -> tuple[str, ...]:
        return AXES[self.dim]

    @property
    def node_shape(self) -> tuple[int, ...]:
        return tuple(n + 1 for n in self.shape)

    @property
    def n_elements(self) -> int:
        return int(np.prod(self.shape))

    @property
    def n_nodes(self) -> int:
        return int(np.prod(self.node_shape))

    @property
    def n_dofs(self) -> int:
        return self.dim * self.n_nodes

    @property
    def lengths(self) -> tuple[float, ...]:
        """Domain size along each axis (mm)."""
        return tuple(n * h for n, h in zip(self.shape, self.h, strict=True))

    @property
    def element_volume(self) -> float:
        """Element area (2D, mm^2) or volume (3D, mm^3)."""
        return float(np.prod(self.h))

    # --- numbering -------------------------------------------------------------
    def node_index(self, *ijk: np.ndarray | int) -> np.ndarray:
        """Node index of integer node coordinates (x-fastest)."""
        return np.ravel_multi_index(tuple(np.asarray(c) for c in ijk), self.node_shape, order="F")

    @cached_property
    def element_nodes(self) -> np.ndarray:
        """Node indices of every element in local VTK order, shape ``(nel, 2**dim)``."""
        grids = np.meshgrid(*[np.arange(n) for n in self.shape], indexing="ij")
        base = [g.ravel(order="F") for g in grids]
        offs = corner_offsets(self.dim)
        cols = [self.node_index(*[base[c] + off[c] for c in range(self.dim)]) for off in offs]
        return np.stack(cols, axis=1).astype(np.int64)

    @cached_property
    def element_dofs(self) -> np.ndarray:
        """Displacement dofs of every element, shape ``(nel, dim * 2**dim)``."""
        en = self.element_nodes
        d = self.dim
        return (d * en[:, :, None] + np.arange(d)[None, None, :]).reshape(en.shape[0], -1)

    @cached_property
    def node_coords(self) -> np.ndarray:
        """Node coordinates in mm, shape ``(n_nodes, dim)``, x-fastest."""
        axes = [o + h * np.arange(n + 1) for o, h, n in zip(self.origin, self.h, self.shape, strict=True)]
        grids = np.meshgrid(*axes, indexing="ij")
        return np.stack([g.ravel(order="F") for g in grids], axis=1)

    @cached_property
    def element_centres(self) -> np.ndarray:
        """Element centre coordinates in mm, shape ``(nel, dim)``, x-fastest."""
        axes = [o + h * (np.arange(n) + 0.5) for o, h, n in zip(self.origin, self.h, self.shape, strict=True)]
        grids = np.meshgrid(*axes, indexing="ij")
        return np.stack([g.ravel(order="F") for g in grids], axis=1)

    # --- fields ----------------------------------------------------------------
    def to_field(self, flat: np.ndarray) -> np.ndarray:
        """Reshape an element vector (x-fastest) to the array shape of the grid."""
        return np.reshape(flat, self.shape, order="F")

    def to_flat(self, field: np.ndarray) -> np.ndarray:
        """Flatten an element field x-fastest."""
        field = np.asarray(field)
        if field.shape != self.shape:
            raise FemError(f"element field has shape {field.shape}, the grid needs {self.shape}")
        return field.ravel(order="F")

    def axis_index(self, name: str) -> int:
        """Array axis of a named axis (``'x'``, ``'y'``, ``'z'``)."""
        if name not in self.axes:
            raise FemError(f"axis {name!r} is not an axis of a {self.dim}D grid; use one of {self.axes}")
        return self.axes.index(name)

    def memory_estimate(self, darcy: bool = True, solver: str = "direct", filter_cells: float = 1.5
                        ) -> dict[str, float]:
        """A rough upper estimate (bytes) of what an analysis on this grid holds at its peak.

        Counts what :class:`fem.analysis.Model` builds: the element connectivity and node
        coordinates, the stiffness matrix (its nonzeros, about ``(3^dim) * dim`` per dof) and its
        assembler (:func:`fem.physics.stencil.grid_assembler`: the coefficient map of every
        element-matrix entry and its transient triplets, :data:`ASSEMBLY_BYTES_PER_TRIPLET`, or for a
        large grid the stencil assembler's padded values), the Darcy problem, and the solver: the
        direct solver's Cholesky factor in float64 (the fill-in bound :data:`FACTOR_FILL`), or for an
        iterative solver (``'mg'``, ``'amg'``, or ``'auto'`` where it picks ``'mg'``) the multigrid's
        levels (:data:`MULTIGRID_MATRIX_COPIES` times the fine matrix, and a coarsest factor of at most
        20,000 dofs); the density filter's matrix and its transpose (the elements within
        ``filter_cells`` element sizes of each other), and :data:`BASELINE_BYTES` for the interpreter and
        its libraries.

        Returns
        -------
        dict
            ``{'connectivity', 'pattern', 'assembly', 'factor', 'darcy', 'filter', 'peak'}`` in bytes; ``peak``
            is the stored arrays plus the larger of the assembly transient and the solver's share.
        """
        from fem.physics.stencil import STENCIL_ABOVE_ENTRIES

        d = self.dim
        nel, nn = float(math.prod(self.shape)), float(math.prod(n + 1 for n in self.shape))
        corners = 2.0 ** d
        nd = d * corners  # dofs per element
        ndof = d * nn
        connectivity = 8.0 * nel * (corners + nd) + 8.0 * nn * d * 2  # element nodes and dofs, coordinates
        triplets = nel * nd * nd
        matrix = ndof * (3.0 ** d) * d * 12.0  # CSR values and column indices
        stencil = triplets > STENCIL_ABOVE_ENTRIES
        if stencil:  # the padded values (8 bytes) and the mask (1 byte) of every neighbour slot
            pattern = matrix + nn * (3.0 ** d) * d * d * 1.0
            assembly = nn * (3.0 ** d) * d * d * 8.0 + matrix
        else:
            pattern = matrix + triplets * 12.0  # and the coefficient map
            assembly = triplets * ASSEMBLY_BYTES_PER_TRIPLET
        iterative = solver in ("mg", "amg") or (solver == "auto" and ndof >= AUTO_MG_DOFS)
        if iterative:
            factor = MULTIGRID_MATRIX_COPIES * matrix + 8.0 * FACTOR_FILL[d] * 20_000.0 ** (4.0 / 3.0)
        else:
            fill = ndof ** (4.0 / 3.0) if d == 3 else ndof * max(math.log2(max(ndof, 2.0)), 1.0)
            factor = 8.0 * FACTOR_FILL[d] * fill
        darcy_bytes = 0.0
        if darcy:
            coupling = nn * d * (3.0 ** d) * 12.0 + nel * nd * corners * 24.0  # T, and its triplets while built
            if iterative:
                scalar = nn * (3.0 ** d) * 12.0 * (1.0 + MULTIGRID_MATRIX_COPIES)
            else:
                scalar_fill = nn ** (4.0 / 3.0) if d == 3 else nn * max(math.log2(max(nn, 2.0)), 1.0)
                scalar = 2 * nel * corners * corners * 12.0 + 8.0 * SCALAR_FACTOR_FILL[d] * scalar_fill
            darcy_bytes = coupling + scalar
        neighbours = min((4.0 / 3.0 if d == 3 else 1.0) * math.pi * max(filter_cells, 1.0) ** d, nel)
        filter_bytes = 2 * nel * neighbours * 12.0
        peak = BASELINE_BYTES + connectivity + pattern + darcy_bytes + filter_bytes + max(assembly, factor)
        return {"connectivity": connectivity, "pattern": pattern, "assembly": assembly, "factor": factor,
                "darcy": darcy_bytes, "filter": filter_bytes, "peak": peak}

    def check_memory(self, darcy: bool = True, available_bytes: float | None = None, where: str = "grid.shape",
                     solver: str = "direct", filter_cells: float = 1.5) -> float:
        """Refuse a grid whose analysis cannot fit in this machine's memory, before anything is allocated.

        Parameters
        ----------
        darcy : bool
            Whether the model has a Darcy pressure problem too.
        available_bytes : float, optional
            The memory to compare with; the machine's physical memory (:func:`psutil.virtual_memory`)
            by default.
        where : str
            The key named in the message.
        solver : str
            The elastic solver's name (``'direct'``, ``'mg'``, ``'amg'`` or ``'auto'``), see :meth:`memory_estimate`.
        filter_cells : float
            The density filter's radius in element sizes.

        Returns
        -------
        float
            The estimate in bytes.

        Raises
        ------
        FemError
            When the estimate (:meth:`memory_estimate`) exceeds the memory, naming both in GB.
        """
        estimate = self.memory_estimate(darcy, solver, filter_cells)["peak"]
        if available_bytes is None:
            import psutil

            available_bytes = float(psutil.virtual_memory().total)
        if estimate > available_bytes:
            raise FemError(
                f"{where} = {list(self.shape)} ({self.n_elements:,} elements, {self.n_dofs:,} dofs) needs about "
                f"{estimate / 1e9:,.1f} GB for one analysis (assembly and the {solver} solver), but this machine has "
                f"{available_bytes / 1e9:,.1f} GB of memory; use a coarser grid (fewer elements per axis)")
        return estimate

    def refine(self, factor: int) -> Grid:
        """A grid of the same domain with ``factor`` times more elements per axis."""
        return Grid(tuple(n * factor for n in self.shape), tuple(h / factor for h in self.h), self.origin)
