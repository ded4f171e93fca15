"""The density filter and its transpose.

Filtered variables are weighted means of the design variables over a cone
of radius ``r_min`` (mm) around each element centre:

.. math::

    \\tilde x_i = \\frac{\\sum_j w_{ij} x_j}{\\sum_j w_{ij}}, \\qquad
    w_{ij} = \\max(0, r_{min} - \\lVert c_i - c_j \\rVert)

with zero padding outside the domain (elements near a face average over
fewer neighbours). As a matrix, ``x~ = H x`` with ``H = diag(1/s) W``; the
chain rule for a function of ``x~`` is ``df/dx = H^T df/dx~``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from fem.errors import FemError
from fem.mesh.grid import Grid


@dataclass
class DensityFilter:
    """Cone density filter on a structured grid.

    Parameters
    ----------
    grid : Grid
        The grid whose element centres are filtered.
    radius_mm : float
        Cone radius ``r_min``; a radius at or below the smallest element
        size is the identity (no neighbour gets a positive weight).
    """

    grid: Grid
    radius_mm: float
    matrix: sp.csr_matrix = field(init=False, repr=False)
    matrix_t: sp.csr_matrix = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.radius_mm) and self.radius_mm > 0):
            raise FemError(f"filter.radius_mm must be positive, got {self.radius_mm}")
        self.matrix = self._build()
        self.matrix_t = self.matrix.T.tocsr()

    def _build(self) -> sp.csr_matrix:
        g = self.grid
        reach = [int(np.ceil(self.radius_mm / h)) for h in g.h]
        idx = np.meshgrid(*[np.arange(n) for n in g.shape], indexing="ij")
        idx = [a.ravel(order="F") for a in idx]
        rows, cols, vals = [], [], []
        for off in itertools.product(*[range(-r, r + 1) for r in reach]):
            dist = float(np.sqrt(sum((o * h) ** 2 for o, h in zip(off, g.h, strict=True))))
            w = self.radius_mm - dist
            if w <= 0:
                continue
            nb = [a + o for a, o in zip(idx, off, strict=True)]
            ok = np.ones(g.n_elements, dtype=bool)
            for a, n in zip(nb, g.shape, strict=True):
                ok &= (a >= 0) & (a < n)
            src = np.nonzero(ok)[0]
            dst = np.ravel_multi_index(tuple(a[ok] for a in nb), g.shape, order="F")
            rows.append(src)
            cols.append(dst)
            vals.append(np.full(src.size, w))
        w_mat = sp.csr_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(g.n_elements, g.n_elements),
        )
        s = np.asarray(w_mat.sum(axis=1)).ravel()
        return sp.diags(1.0 / s) @ w_mat

    def apply(self, x: np.ndarray) -> np.ndarray:
        """Filter variables; ``x`` has shape ``(nel,)`` or ``(m, nel)``."""
        x = np.asarray(x, dtype=float)
        return (self.matrix @ x.T).T

    def apply_transpose(self, g: np.ndarray) -> np.ndarray:
        """Chain rule through the filter: ``H^T g`` for ``g`` of shape ``(nel,)`` or ``(m, nel)``."""
        g = np.asarray(g, dtype=float)
        return (self.matrix_t @ g.T).T
