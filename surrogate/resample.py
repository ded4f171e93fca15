"""Conservative resampling of element fields between structured grids.

Designs come from different fidelity levels (grids), the models see one
canonical voxel grid. Both grids span the same normalised box
:math:`[0, 1]^d`; an output cell's value is the volume average of the input
cells it overlaps,

.. math::

    y_{abc} = \\sum_{ijk} W^x_{ai} W^y_{bj} W^z_{ck} \\, x_{ijk}, \\qquad
    W_{ai} = n_\\text{out} \\, \\bigl| [a/n_\\text{out}, (a+1)/n_\\text{out}] \\cap
             [i/n_\\text{in}, (i+1)/n_\\text{in}] \\bigr| ,

one overlap matrix per axis. Every row of :math:`W` sums to 1 (averages of
constants are constants) and every column to :math:`n_\\text{out}/n_\\text{in}`,
so the mean of the field, a material's volume fraction, is preserved exactly
(up to rounding) for any pair of resolutions, refinement or coarsening.
2D designs (``(nx, nz)``) are extrusions along y: their resampled
``(nx', nz')`` section is repeated along the canonical y axis.

The averaging itself lives in :mod:`fem.fidelity.resample` (the fidelity levels of
:mod:`fem.fidelity.levels` move designs with it too); this module fixes the canonical
grid (:func:`overlap_weights` and :func:`resample_cells` are the fem layer's, re-exported).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fem.fidelity.resample import overlap_weights, resample_cells
from surrogate.errors import SurrogateError

__all__ = ["CANONICAL_SHAPE", "overlap_weights", "resample_cells", "to_canonical"]

#: Canonical voxel grid ``(nx, ny, nz)`` of the models: the paper's 1 : 1 : 2 domain at 1/3 of its 25 x 25 x 50 grid.
CANONICAL_SHAPE: tuple[int, int, int] = (16, 16, 32)


def to_canonical(fields: np.ndarray, shape: Sequence[int] = CANONICAL_SHAPE) -> np.ndarray:
    """Channels of a 2D ``(m, nx, nz)`` or 3D ``(m, nx, ny, nz)`` design on the canonical 3D grid.

    2D fields are resampled in ``(x, z)`` and extruded along y.
    """
    fields = np.asarray(fields, dtype=np.float64)
    shape = tuple(int(s) for s in shape)
    if len(shape) != 3:
        raise SurrogateError(f"the canonical grid has 3 axes (x, y, z), got {list(shape)}")
    if fields.ndim == 3:  # (m, nx, nz): extrusion along y
        sec = resample_cells(fields, (shape[0], shape[2]))
        return np.repeat(sec[:, :, None, :], shape[1], axis=2)
    if fields.ndim == 4:
        return resample_cells(fields, shape)
    raise SurrogateError(f"design fields must have shape (m, nx, nz) or (m, nx, ny, nz), got {fields.shape}")
