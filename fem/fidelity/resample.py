"""Moving element fields between structured grids of one domain.

Conservative cell averaging
---------------------------
Two grids of the same box, normalised to :math:`[0, 1]^d`: an output cell's
value is the volume average of the input cells it overlaps,

.. math::

    y_{abc} = \\sum_{ijk} W^x_{ai} W^y_{bj} W^z_{ck} \\, x_{ijk}, \\qquad
    W_{ai} = n_\\text{out} \\, \\bigl| [a/n_\\text{out}, (a+1)/n_\\text{out}] \\cap
             [i/n_\\text{in}, (i+1)/n_\\text{in}] \\bigr| ,

one overlap matrix per axis. Every row of :math:`W` sums to 1 (averages of
constants are constants) and every column to :math:`n_\\text{out}/n_\\text{in}`,
so the mean of the field, a material's volume fraction, is preserved exactly
(up to rounding) for any pair of resolutions, refinement or coarsening, and
values stay in the range of the input (a convex combination).

Why averaging, not trilinear or nearest-centre interpolation: a design moved
between fidelity levels must keep its volume fractions, or it starts the new
level off the volume constraints (nearest and trilinear sampling of a 0/1
design change its volume by up to a cell layer per interface), and a coarse
cell must stand for everything it covers (nearest sampling of a thin wall on a
coarser grid keeps it or drops it by chance). The price is that refinement
gives piecewise-constant fields; the density filter of the finer level smooths
them in its first analysis.

2D and 3D
---------
2D designs are sections ``(nx, nz)`` of a 3D design extruded along y (the
CPPN patterns are). :func:`resample_design` therefore moves

* 2D -> 3D by resampling the section in (x, z), then repeating it along y;
* 3D -> 2D by averaging along y (``section='mean'``, conservative) or by the
  cells at mid-depth (``section='mid'``), then resampling in (x, z);

so a 2D -> 3D -> 2D round trip is the identity, and so is 3D -> 2D of an
extruded 3D field.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fem.errors import FemError
from fem.mesh.grid import Grid

__all__ = ["SECTIONS", "grid_shape", "overlap_weights", "resample_cells", "resample_design"]

#: How a 3D field becomes a 2D section: the y-mean (conservative) or the mid-depth cells.
SECTIONS = ("mean", "mid")


def overlap_weights(n_in: int, n_out: int) -> np.ndarray:
    """Overlap matrix :math:`W` (``(n_out, n_in)``) of two uniform partitions of [0, 1]."""
    if n_in < 1 or n_out < 1:
        raise FemError(f"resampling needs at least one cell per axis, got {n_in} -> {n_out}")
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
        raise FemError(f"a field of shape {out.shape} has fewer than {d} grid axes")
    lead = out.ndim - d
    for ax, n_out in enumerate(shape):
        axis = lead + ax
        n_in = out.shape[axis]
        if n_in == n_out:
            continue
        W = overlap_weights(n_in, n_out)
        out = np.moveaxis(np.tensordot(out, W, axes=([axis], [1])), -1, axis)
    return out


def grid_shape(grid: Grid | Sequence[int], name: str = "grid") -> tuple[int, ...]:
    """The element shape of a :class:`~fem.mesh.grid.Grid` or of a shape tuple (2 or 3 positive integers)."""
    shape = tuple(grid.shape) if isinstance(grid, Grid) else tuple(int(n) for n in grid)
    if len(shape) not in (2, 3) or min(shape) < 1:
        raise FemError(f"{name} must be a Grid or a shape of 2 or 3 positive integers, got {shape}")
    return shape


def _check_domains(from_grid: Grid | Sequence[int], to_grid: Grid | Sequence[int]) -> None:
    """Grids given as :class:`~fem.mesh.grid.Grid` must span the same domain along their shared axes."""
    if not (isinstance(from_grid, Grid) and isinstance(to_grid, Grid)):
        return
    a = dict(zip(from_grid.axes, from_grid.lengths, strict=True))
    b = dict(zip(to_grid.axes, to_grid.lengths, strict=True))
    for axis in set(a) & set(b):
        if not np.isclose(a[axis], b[axis], rtol=1e-9, atol=1e-9):
            raise FemError(f"resample_design: the grids span {a[axis]:g} mm and {b[axis]:g} mm along {axis}; "
                           "resampling maps one domain onto itself, so give grids of the same domain")


def _fields(x: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Design ``x`` as grid-shaped fields ``(m, *shape)``, from ``(m, nel)`` (x-fastest) or ``(m, *shape)``."""
    x = np.asarray(x, dtype=np.float64)
    n = int(np.prod(shape))
    if x.ndim == 2 and x.shape[1] == n:
        return np.stack([np.reshape(v, shape, order="F") for v in x])
    if x.shape[1:] == shape:
        return x
    raise FemError(f"design has shape {x.shape}; from_grid {shape} needs (m, {n}) (x-fastest) or (m, *{shape})")


def resample_design(x: np.ndarray, from_grid: Grid | Sequence[int], to_grid: Grid | Sequence[int],
                    section: str = "mean", flat: bool = True) -> np.ndarray:
    """Move design variables (or filtered fields) from one grid of a domain to another.

    Parameters
    ----------
    x : ndarray
        ``(m, nel_from)`` flattened x-fastest, or grid-shaped ``(m, *from_shape)``.
    from_grid, to_grid : Grid or tuple of int
        The grids (a shape ``(nx, nz)`` or ``(nx, ny, nz)`` stands for a grid of the same domain).
    section : {'mean', 'mid'}
        3D -> 2D: average along y (conservative: keeps the volume fractions) or take the cells at
        mid-depth (``ny // 2``).
    flat : bool
        Return ``(m, nel_to)`` flattened x-fastest (default), else ``(m, *to_shape)``.

    Returns
    -------
    ndarray of float64
        The resampled fields: cell averages (module docstring), in the range of ``x``.
    """
    if section not in SECTIONS:
        raise FemError(f"resample_design: section must be one of {SECTIONS}, got {section!r}")
    src, dst = grid_shape(from_grid, "from_grid"), grid_shape(to_grid, "to_grid")
    _check_domains(from_grid, to_grid)
    fields = _fields(x, src)
    if len(src) == len(dst):
        out = resample_cells(fields, dst)
    elif len(src) == 2:  # (m, nx, nz) -> extrusion along y
        sec = resample_cells(fields, (dst[0], dst[2]))
        out = np.repeat(sec[:, :, None, :], dst[1], axis=2)
    else:  # (m, nx, ny, nz) -> a section in (x, z)
        sec = fields.mean(axis=2) if section == "mean" else fields[:, :, src[1] // 2, :]
        out = resample_cells(sec, dst)
    if not flat:
        return out
    return np.stack([v.ravel(order="F") for v in out])
