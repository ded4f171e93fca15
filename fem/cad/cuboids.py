"""Greedy cuboid cover of a voxel occupancy (paper section 5, docs/method.md, section 14).

The CAD solid of a material is the union of axis-aligned boxes that together
cover every occupied voxel and no empty one (boxes may overlap). Finding the
fewest boxes is NP-hard; the paper's heuristic, implemented here, grows one
box at a time from a randomly chosen voxel that no box covers yet:

1. start from the voxel ``[i, i+1) x [j, j+1) x [k, k+1)``;
2. advance the face in +x, then -x, +y, -y, +z, -z, each as far as every
   voxel of the advancing face is occupied and inside the grid;
3. record the box; repeat until every occupied voxel is covered.

Faces are checked with run lengths: ``r[i, j, k]`` is the number of occupied
voxels from ``(i, j, k)`` onwards in +x, so a row ``[i0, i1)`` is full iff
``r[i0, j, k] >= i1 - i0`` and a whole growth direction is one vectorised
comparison. Drawing the seeds from one random permutation of the occupied
voxels and skipping covered ones is the same as drawing uniformly among the
uncovered voxels at every step.

Boxes are half-open voxel index ranges ``[i0, j0, k0, i1, j1, k1)`` on the
axes ``(x, y, z)`` of the occupancy array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fem.errors import FemError

__all__ = ["CoverReport", "cover_counts", "cover_report", "cuboid_cover", "mirror_boxes_x"]


def _occupancy(occupancy: np.ndarray) -> np.ndarray:
    occ = np.asarray(occupancy)
    if occ.ndim != 3:
        raise FemError(f"occupancy must be a 3D (nx, ny, nz) array, got shape {occ.shape}")
    if occ.dtype != bool:
        if not np.all((occ == 0) | (occ == 1)):
            raise FemError("occupancy must be boolean (or 0/1); threshold the design first")
        occ = occ.astype(bool)
    return occ


def _runs(occ: np.ndarray, reverse: bool) -> np.ndarray:
    """Occupied-run lengths along x: from each voxel onwards (+x), or backwards (-x)."""
    r = np.zeros(occ.shape, dtype=np.int64)
    order = range(occ.shape[0]) if reverse else range(occ.shape[0] - 1, -1, -1)
    prev = np.zeros(occ.shape[1:], dtype=np.int64)
    for i in order:
        prev = np.where(occ[i], prev + 1, 0)
        r[i] = prev
    return r


def _steps(ok: np.ndarray) -> int:
    """Length of the leading run of True in a 1D array."""
    return int(ok.size if ok.all() else np.argmin(ok))


def cuboid_cover(occupancy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Cover an occupancy grid with axis-aligned boxes by greedy growth.

    Parameters
    ----------
    occupancy : ndarray of bool, shape (nx, ny, nz)
        True where the material is.
    rng : numpy.random.Generator
        Draws the order of the seed voxels.

    Returns
    -------
    ndarray of int64, shape (n_boxes, 6)
        Boxes ``[i0, j0, k0, i1, j1, k1)``; their union is exactly the occupied
        set. An empty occupancy gives shape ``(0, 6)``.
    """
    occ = _occupancy(occupancy)
    if not isinstance(rng, np.random.Generator):
        raise FemError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
    nx, ny, nz = occ.shape
    fwd = _runs(occ, reverse=False)  # run in +x, counting the voxel itself
    bwd = _runs(occ, reverse=True)  # run in -x, counting the voxel itself
    covered = np.zeros(occ.shape, dtype=bool)
    seeds = rng.permutation(np.flatnonzero(occ))
    boxes = []
    for flat in seeds:
        i, j, k = np.unravel_index(flat, occ.shape)
        if covered[i, j, k]:
            continue
        # +x, -x: the face is the single voxel column (j, k)
        i1 = i + int(fwd[i, j, k])
        i0 = i - int(bwd[i, j, k]) + 1
        w = i1 - i0
        # +y, -y: the face is the row [i0, i1) at height k
        j1 = j + 1 + _steps(fwd[i0, j + 1 :, k] >= w)
        j0 = j - _steps(fwd[i0, j - 1 :: -1, k] >= w) if j > 0 else j
        # +z, -z: the face is the rectangle [i0, i1) x [j0, j1)
        k1 = k + 1 + _steps((fwd[i0, j0:j1, k + 1 :] >= w).all(axis=0))
        k0 = k - _steps((fwd[i0, j0:j1, k - 1 :: -1] >= w).all(axis=0)) if k > 0 else k
        covered[i0:i1, j0:j1, k0:k1] = True
        boxes.append((i0, j0, k0, i1, j1, k1))
    return np.asarray(boxes, dtype=np.int64).reshape(-1, 6)


def cover_counts(boxes: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """How many boxes cover each voxel, shape ``shape`` (int64).

    Computed without a loop: ``+-1`` at the eight corners of every box in an
    ``(nx+1, ny+1, nz+1)`` array, then a cumulative sum along each axis.
    """
    boxes = np.asarray(boxes, dtype=np.int64).reshape(-1, 6)
    shape = tuple(int(n) for n in shape)
    lo, hi = boxes[:, :3], boxes[:, 3:]
    if boxes.size and (np.any(lo < 0) or np.any(hi > np.asarray(shape)) or np.any(hi <= lo)):
        raise FemError(f"boxes must satisfy 0 <= lo < hi <= {shape}")
    acc = np.zeros(tuple(n + 1 for n in shape), dtype=np.int64)
    for ci in (0, 1):
        for cj in (0, 1):
            for ck in (0, 1):
                sign = (-1) ** (ci + cj + ck)
                c = (hi[:, 0] if ci else lo[:, 0], hi[:, 1] if cj else lo[:, 1], hi[:, 2] if ck else lo[:, 2])
                np.add.at(acc, c, sign)
    return acc.cumsum(0).cumsum(1).cumsum(2)[:-1, :-1, :-1]


@dataclass(frozen=True)
class CoverReport:
    """Summary of a cuboid cover.

    Attributes
    ----------
    n_boxes : int
        Boxes in the cover.
    n_voxels : int
        Occupied voxels.
    box_voxels : int
        Sum of the box volumes in voxels (``>= n_voxels``; more means overlap).
    exact : bool
        Every occupied voxel is covered and no box covers an empty voxel.
    """

    n_boxes: int
    n_voxels: int
    box_voxels: int
    exact: bool

    @property
    def voxels_per_box(self) -> float:
        return self.n_voxels / self.n_boxes if self.n_boxes else 0.0

    @property
    def overlap(self) -> float:
        """``box_voxels / n_voxels - 1``: the share of voxels counted twice or more."""
        return self.box_voxels / self.n_voxels - 1.0 if self.n_voxels else 0.0


def cover_report(boxes: np.ndarray, occupancy: np.ndarray) -> CoverReport:
    """Check a cover against its occupancy and count boxes and voxels."""
    occ = _occupancy(occupancy)
    boxes = np.asarray(boxes, dtype=np.int64).reshape(-1, 6)
    counts = cover_counts(boxes, occ.shape)
    exact = bool(np.array_equal(counts > 0, occ))
    box_voxels = int(np.prod(boxes[:, 3:] - boxes[:, :3], axis=1).sum())
    return CoverReport(len(boxes), int(occ.sum()), box_voxels, exact)


def mirror_boxes_x(boxes: np.ndarray) -> np.ndarray:
    """The boxes and their mirror images at the plane ``x = 0`` (the face ``i = 0``).

    A box ``[i0, i1)`` along x maps to ``[-i1, -i0)``; y and z ranges stay. The
    result, ``2 n`` boxes with negative x indices for the mirrored half, covers
    the full (two-sided) part of a half model whose grid starts at the symmetry
    plane.
    """
    boxes = np.asarray(boxes, dtype=np.int64).reshape(-1, 6)
    mirrored = boxes.copy()
    mirrored[:, 0], mirrored[:, 3] = -boxes[:, 3], -boxes[:, 0]
    return np.concatenate([boxes, mirrored], axis=0)
