"""The canonical voxel grid of the models, and designs moved onto it.

Designs come from different fidelity levels (grids); the models see one canonical grid,
:data:`CANONICAL_SHAPE`. The conservative averaging that moves a field between two grids spanning the same
box (each output cell the volume average of the input cells it overlaps, so volume fractions are kept exactly)
is :mod:`fem.fidelity.resample`'s; :func:`overlap_weights` and :func:`resample_cells` are re-exported from it.
2D designs (``(nx, nz)``) are extrusions along y: their resampled ``(nx', nz')`` section is repeated along the
canonical y axis (:func:`to_canonical`).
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
