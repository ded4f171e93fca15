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
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from surrogate.errors import SurrogateError

__all__ = ["CANONICAL_SHAPE", "overlap_weights", "resample_cells", "to_canonical"]

#: Canonical voxel grid ``(nx, ny, nz)`` of the models: the paper's 1 : 1 : 2 domain at 1/3 of its 25 x 25 x 50 grid.
CANONICAL_SHAPE: tuple[int, int, int] = (16, 16, 32)


def overlap_weights(n_in: int, n_out: int) -> np.ndarray:
    """Overlap matrix :math:`W` (``(n_out, n_in)``) of two uniform partitions of [0, 1]."""
    if n_in < 1 or n_out < 1:
        raise SurrogateError(f"resampling needs at least one cell per axis, got {n_in} -> {n_out}")
    # edges in integer units of 1 / (n_in * n_out): the overlaps are exact integers
    e_in = np.arange(n_in + 1, dtype=np.int64) * n_out
    e_out = np.arange(n_out + 1, dtype=np.int64) * n_in
    lo = np.maximum(e_out[:-1, None], e_in[None, :-1])
    hi = np.minimum(e_out[1:, None], e_in[None, 1:])
    return np.clip(hi - lo, 0, None) / n_in


def resample_cells(field: np.ndarray, shape: Sequence[int]) -> np.ndarray:
    """Volume-average ``field`` (any number of leading channel axes) onto a grid of ``shape``.

    Parameters
    ----------
    field : ndarray
        Shape ``(..., n_1, ..., n_d)``; the last ``len(shape)`` axes are the grid.
    shape : sequence of int
        Target cells per grid axis.

    Returns
    -------
    ndarray of float64
        Shape ``(..., *shape)``.
    """
    shape = tuple(int(s) for s in shape)
    out = np.asarray(field, dtype=np.float64)
    d = len(shape)
    if out.ndim < d:
        raise SurrogateError(f"a field of shape {out.shape} has fewer than {d} grid axes")
    lead = out.ndim - d
    for ax, n_out in enumerate(shape):
        axis = lead + ax
        n_in = out.shape[axis]
        if n_in == n_out:
            continue
        W = overlap_weights(n_in, n_out)
        out = np.moveaxis(np.tensordot(out, W, axes=([axis], [1])), -1, axis)
    return out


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
