"""Does the solid of a thresholded design seal the vacuum port from the atmosphere?

A vacuum gripper only works if air cannot flow from the atmosphere to the
port through the void (non-solid) voxels. This module flood-fills the void
voxels of a boolean occupancy and checks that no connected void component
touches both a face held at vacuum and a face open to the atmosphere.

Faces are named ``xmin, xmax, ymin, ymax, zmin, zmax`` in 3D (array axes
x, y, z) and ``xmin, xmax, zmin, zmax`` in 2D (array axes x, z). A face that
is neither vacuum nor atmosphere is a closed wall (a symmetry plane, or any
other no-flux boundary): void that reaches it leaks nowhere. A mirror
symmetry plane does *not* close a gap that reaches it from both sides
inside the domain, since the mirrored half has the same gap; only void that
stops at the plane is harmless.

Connectivity
------------
By default two void voxels are connected only when they share a face
(6-connectivity in 3D, 4-connectivity in 2D, ``connectivity="face"``). Two
void voxels that touch only along an edge or at a corner, their other
neighbours being solid, therefore do not leak: the two solid voxels meet
along that edge and close it, which is also what a voxel-exact print of the
design does. This is the optimistic reading. The nodal (Q1) Darcy model
couples elements through shared nodes, so an edge or corner contact does
carry some flow there; ``connectivity="full"`` (26 / 8 neighbours) gives the
conservative check that treats such contacts as leaks.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from fem.errors import FemError

__all__ = ["SealingReport", "check_sealing", "face_names"]

_AXES = {2: ("x", "z"), 3: ("x", "y", "z")}


def face_names(dim: int) -> tuple[str, ...]:
    """Names of the grid faces of a ``dim``-dimensional domain, in axis order."""
    if dim not in _AXES:
        raise FemError(f"sealing checks need a 2D or 3D occupancy, got {dim} axes")
    return tuple(f"{a}{side}" for a in _AXES[dim] for side in ("min", "max"))


@dataclass(frozen=True)
class SealingReport:
    """Result of :func:`check_sealing`.

    Attributes
    ----------
    sealed : bool
        True when no void component connects a vacuum face to an atmosphere face.
    leak_paths : int
        Number of void components touching both a vacuum and an atmosphere face.
    largest_leak_voxels : int
        Voxel count of the largest such component (0 when sealed).
    void_components : int
        Number of connected void components in the whole domain.
    leak_mask : ndarray of bool
        The voxels of all leaking components, shape of the occupancy.
    """

    sealed: bool
    leak_paths: int
    largest_leak_voxels: int
    void_components: int
    leak_mask: np.ndarray = field(repr=False, compare=False)


def _faces(names: str | Iterable[str], dim: int, what: str) -> list[str]:
    if isinstance(names, str):
        names = [names]
    names = list(names)
    valid = face_names(dim)
    bad = [n for n in names if n not in valid]
    if bad:
        raise FemError(f"sealing {what} faces {bad} are not faces of a {dim}D grid; use {list(valid)}")
    return names


def _face_slice(name: str, dim: int) -> tuple[slice | int, ...]:
    axis = _AXES[dim].index(name[0])
    index: list[slice | int] = [slice(None)] * dim
    index[axis] = 0 if name.endswith("min") else -1
    return tuple(index)


def check_sealing(
    solid: np.ndarray,
    vacuum_faces: str | Iterable[str] = "zmax",
    atmosphere_faces: str | Iterable[str] = ("xmax", "ymin", "ymax", "zmin"),
    wall_faces: str | Iterable[str] = (),
    *,
    connectivity: str = "face",
) -> SealingReport:
    """Check that solid voxels separate every vacuum face from every atmosphere face.

    Parameters
    ----------
    solid : ndarray of bool
        Thresholded occupancy, shape ``(nx, nz)`` or ``(nx, ny, nz)``; True
        is solid. Integer arrays of 0 and 1 are accepted; threshold
        densities first (``solid = rho > 0.5``).
    vacuum_faces : str or iterable of str
        Faces held at vacuum (default the port ``'zmax'``).
    atmosphere_faces : str or iterable of str
        Faces open to the atmosphere. The default suits a 3D half model with
        symmetry at ``xmin``; in 2D pass e.g. ``('xmax', 'zmin')``.
    wall_faces : str or iterable of str, optional
        Closed faces (symmetry planes, no-flux walls). Listing them is
        optional, as every face not named as vacuum or atmosphere is closed,
        but a face may appear in only one of the three lists.
    connectivity : {'face', 'full'}
        ``'face'``: void voxels connect through shared faces only (6 / 4
        neighbours). ``'full'``: also through edges and corners (26 / 8),
        the conservative check; see the module notes.

    Returns
    -------
    SealingReport
        ``sealed``, ``leak_paths``, ``largest_leak_voxels`` and more.

    Raises
    ------
    FemError
        On a non-boolean occupancy, an unknown face name or a face listed twice.
    """
    occ = np.asarray(solid)
    if occ.ndim not in (2, 3) or occ.size == 0:
        raise FemError(f"sealing check needs a non-empty 2D or 3D occupancy, got shape {occ.shape}")
    if occ.dtype != bool:
        if occ.dtype.kind not in "iu" or not np.isin(occ, (0, 1)).all():
            raise FemError(
                f"sealing check needs a boolean solid occupancy, got dtype {occ.dtype}; "
                "threshold the design first, e.g. solid = rho > 0.5"
            )
        occ = occ.astype(bool)
    dim = occ.ndim
    vac = _faces(vacuum_faces, dim, "vacuum")
    atm = _faces(atmosphere_faces, dim, "atmosphere")
    walls = _faces(wall_faces, dim, "wall")
    if not vac or not atm:
        raise FemError("sealing check needs at least one vacuum face and one atmosphere face")
    seen: dict[str, str] = {}
    for kind, names in (("vacuum", vac), ("atmosphere", atm), ("wall", walls)):
        for name in names:
            if seen.get(name, kind) != kind:
                raise FemError(f"face {name!r} is listed as both {seen[name]} and {kind}; choose one")
            seen[name] = kind
    if connectivity not in ("face", "full"):
        raise FemError(f"sealing connectivity must be 'face' or 'full', got {connectivity!r}")

    structure = ndimage.generate_binary_structure(dim, 1 if connectivity == "face" else dim)
    labels, n_components = ndimage.label(~occ, structure=structure)

    def touching(names: list[str]) -> set[int]:
        found: set[int] = set()
        for name in names:
            found.update(np.unique(labels[_face_slice(name, dim)]).tolist())
        found.discard(0)
        return found

    leaking = sorted(touching(vac) & touching(atm))
    sizes = np.bincount(labels.ravel(), minlength=n_components + 1)
    mask = np.isin(labels, leaking) if leaking else np.zeros(occ.shape, dtype=bool)
    return SealingReport(
        sealed=not leaking,
        leak_paths=len(leaking),
        largest_leak_voxels=int(sizes[leaking].max()) if leaking else 0,
        void_components=int(n_components),
        leak_mask=mask,
    )
