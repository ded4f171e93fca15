"""Watertight meshes of material occupancies, and STL / 3MF export.

One material's solid is the union of the boxes of its cuboid cover
(:mod:`fem.cad.cuboids`): the covered voxels, in voxel index units, where
every corner is an integer lattice point (exact in floating point). Its
surface is the voxels' boundary (:func:`fem.cad.sheets.voxel_surface`,
two triangles per voxel face), checked to enclose exactly the covered voxels
and to be watertight. Vertices are then mapped to mm::

    X = origin + h * (i, j, k)

so the volume of the mesh is ``n_voxels * hx * hy * hz`` up to rounding.

A half model (grid starting at the symmetry plane x = 0) becomes the full
gripper with its mirror image ``i -> -i`` (exact in index units); material
touching the plane then fuses across it.

Parts that touch only along an edge or at a corner are taken apart there
(:func:`fem.cad.sheets.separate_sheets`): every sheet of the surface gets
its own vertex positions, moved 1e-3 voxels into its own part, and the volume
is given back exactly through the neighbouring triangles. No two vertices
share a position, so the mesh stays watertight and 2-manifold (every edge in
two triangles, every vertex one fan) in formats without topology (STL) and in
readers that merge coincident vertices (trimesh, slicers); STL and 3MF carry
the same mesh. Away from such contacts every vertex is a lattice point.
"""

from __future__ import annotations

import os
import re
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import trimesh

from fem.cad.cuboids import cover_counts, cuboid_cover, mirror_boxes_x
from fem.cad.sheets import separate_sheets, voxel_surface
from fem.errors import FemError
from fem.output.io import atomic_write_bytes

__all__ = [
    "boxes_to_mesh",
    "export_meshes",
    "material_meshes",
    "occupancy_mesh",
    "write_3mf",
    "write_stl",
]

#: Display colours of materials in order (paper Fig. 2: grey, light blue, dark blue), RGBA hex.
PALETTE = ("#A0A0A0FF", "#8CC8F0FF", "#1E50A0FF", "#E0A040FF", "#60B060FF", "#C05050FF")
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def spacing(h: float | Sequence[float]) -> np.ndarray:
    """Element edge lengths ``(hx, hy, hz)`` in mm from one number or three."""
    arr = np.atleast_1d(np.asarray(h, dtype=float))
    if arr.size == 1:
        arr = np.repeat(arr, 3)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise FemError(f"element size h must be one positive number or three (mm), got {h!r}")
    return arr


def check_origin(origin: Sequence[float]) -> np.ndarray:
    """``origin`` (mm) as a float array of shape (3,), or a :class:`FemError` naming it."""
    arr = np.asarray(origin, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise FemError(f"origin must be three finite coordinates (mm), got {origin!r}")
    return arr


def check_placement(h: float | Sequence[float], origin: Sequence[float], mirror_x: bool
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The element edges and origin (mm) of an export, checked, or a :class:`FemError` naming the fix.

    Parameters
    ----------
    h : float or sequence of 3 floats
        Element edge lengths (mm).
    origin : sequence of 3 floats
        Coordinates (mm) of voxel corner ``(0, 0, 0)``.
    mirror_x : bool
        Whether the mirror image at ``x = 0`` is added, which needs ``origin[0] == 0``.

    Returns
    -------
    h, origin : ndarray, shape (3,)
    """
    hh, org = spacing(h), check_origin(origin)
    if mirror_x and org[0] != 0.0:
        raise FemError(
            f"mirroring at x = 0 needs the grid to start at the symmetry plane; "
            f"origin x is {org[0]}, set it to 0"
        )
    return hh, org


def boxes_to_mesh(
    boxes: np.ndarray,
    h: float | Sequence[float] = 1.0,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    mirror_x: bool = False,
) -> trimesh.Trimesh:
    """Union of voxel-index boxes as one watertight, 2-manifold mesh in mm.

    Parameters
    ----------
    boxes : ndarray of int, shape (n, 6)
        ``[i0, j0, k0, i1, j1, k1)`` voxel ranges.
    h : float or sequence of 3 floats
        Element edge lengths (mm).
    origin : sequence of 3 floats
        Coordinates (mm) of voxel corner ``(0, 0, 0)``.
    mirror_x : bool
        Add the mirror image at ``x = 0`` (needs ``origin[0] == 0``).

    Returns
    -------
    trimesh.Trimesh
        Watertight and 2-manifold with no two vertices at one position,
        consistently wound, outward normals, volume ``n_voxels * hx * hy * hz``;
        empty when there are no boxes.
    """
    boxes = np.asarray(boxes, dtype=np.int64).reshape(-1, 6)
    hh, org = check_placement(h, origin, mirror_x)
    if np.any(boxes[:, 3:] <= boxes[:, :3]):
        raise FemError("every box needs lo < hi on each axis")
    if len(boxes) == 0:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    if mirror_x:  # the half and its mirror image i -> -i, exact in index units
        boxes = mirror_boxes_x(boxes)
    lo = boxes[:, :3].min(axis=0)
    shifted = boxes - np.concatenate([lo, lo])
    occupied = cover_counts(shifted, tuple(shifted[:, 3:].max(axis=0))) > 0
    n_voxels = int(np.count_nonzero(occupied))
    v, f = voxel_surface(occupied)
    v += lo
    v, f = separate_sheets(v, f)
    index_mesh = trimesh.Trimesh(v, f, process=False)
    if not np.isclose(index_mesh.volume, n_voxels, rtol=1e-9, atol=0.0):
        raise RuntimeError(f"separated union has volume {index_mesh.volume} voxels, expected {n_voxels}")
    mesh = trimesh.Trimesh(org + v * hh, f, process=False)
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        raise RuntimeError("cuboid union is not watertight; please report this occupancy")
    return mesh


def occupancy_mesh(
    occupancy: np.ndarray,
    h: float | Sequence[float],
    rng: np.random.Generator,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    mirror_x: bool = False,
) -> trimesh.Trimesh:
    """Cover ``occupancy`` (nx, ny, nz) with cuboids and mesh their union (see :func:`boxes_to_mesh`)."""
    return boxes_to_mesh(cuboid_cover(occupancy, rng), h, origin, mirror_x)


def material_meshes(
    occupancies: Mapping[str, np.ndarray],
    h: float | Sequence[float],
    rng: np.random.Generator,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
    mirror_x: bool = False,
) -> dict[str, trimesh.Trimesh]:
    """One mesh per named material occupancy, in the mapping's order."""
    return {
        check_material_name(name): occupancy_mesh(occ, h, rng, origin, mirror_x) for name, occ in occupancies.items()
    }


def check_material_name(name: str) -> str:
    """``name`` when it can name a part file (letters, digits, ``_ - .``), else a :class:`FemError`."""
    if not isinstance(name, str) or not _NAME.match(name):
        raise FemError(f"material name {name!r} must be letters, digits, '_', '-' or '.', starting alnum")
    return name


# --- writers -----------------------------------------------------------------------
def write_stl(mesh: trimesh.Trimesh, path: str | os.PathLike[str]) -> Path:
    """Write a binary STL (float32 vertices, mm) atomically."""
    if len(mesh.faces) == 0:
        raise FemError(f"mesh for {os.fspath(path)!r} is empty; there is nothing to write")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(path, trimesh.exchange.stl.export_stl(mesh))


def _model_xml(meshes: Mapping[str, trimesh.Trimesh], colors: Sequence[str]) -> str:
    bases = "".join(
        f'<base name="{name}" displaycolor="{colors[m % len(colors)]}"/>' for m, name in enumerate(meshes)
    )
    objects, items = [], []
    for m, (name, mesh) in enumerate(meshes.items()):
        oid = m + 2
        verts = "".join(f'<vertex x="{x!r}" y="{y!r}" z="{z!r}"/>' for x, y, z in mesh.vertices.tolist())
        tris = "".join(f'<triangle v1="{a}" v2="{b}" v3="{c}"/>' for a, b, c in mesh.faces.tolist())
        objects.append(
            f'<object id="{oid}" type="model" name="{name}" pid="1" pindex="{m}"><mesh>'
            f"<vertices>{verts}</vertices><triangles>{tris}</triangles></mesh></object>"
        )
        items.append(f'<item objectid="{oid}"/>')
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        '<model unit="millimeter" xml:lang="en-US" '
        'xmlns="http://schemas.microsoft.com/3dmanufacturing/core/2015/02">'
        f'<resources><basematerials id="1">{bases}</basematerials>{"".join(objects)}</resources>'
        f"<build>{''.join(items)}</build></model>"
    )


_CONTENT_TYPES = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<Types xmlns="http://schemas.openxmlformats.org/package/2006/content-types">'
    '<Default Extension="rels" ContentType="application/vnd.openxmlformats-package.relationships+xml"/>'
    '<Default Extension="model" ContentType="application/vnd.ms-package.3dmanufacturing-3dmodel+xml"/>'
    "</Types>"
)
_RELS = (
    '<?xml version="1.0" encoding="UTF-8"?>\n'
    '<Relationships xmlns="http://schemas.openxmlformats.org/package/2006/relationships">'
    '<Relationship Target="/3D/3dmodel.model" Id="rel0" '
    'Type="http://schemas.microsoft.com/3dmanufacturing/2013/01/3dmodel"/>'
    "</Relationships>"
)


def write_3mf(
    meshes: Mapping[str, trimesh.Trimesh], path: str | os.PathLike[str], colors: Sequence[str] = PALETTE
) -> Path:
    """Write one multi-material 3MF: one named object per material, in mm.

    Each object refers to its own entry of one ``basematerials`` group (name and
    display colour), so slicers list the bodies by material. Coordinates are
    written with Python's shortest round-trip ``repr`` (float64 exact). The
    writer uses only the standard library (trimesh's 3MF exporter needs lxml).
    """
    if not meshes:
        raise FemError("no meshes to write to 3MF; give at least one material")
    for name, mesh in meshes.items():
        check_material_name(name)
        if len(mesh.faces) == 0:
            raise FemError(f"mesh of material {name!r} is empty; leave it out of the 3MF")
    payload = _model_xml(meshes, colors).encode("utf-8")
    buf = _zip(
        {
            "[Content_Types].xml": _CONTENT_TYPES.encode(),
            "_rels/.rels": _RELS.encode(),
            "3D/3dmodel.model": payload,
        }
    )
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(path, buf)


def _zip(files: Mapping[str, bytes]) -> bytes:
    import io

    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as z:
        for name, data in files.items():
            info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))  # reproducible bytes
            info.compress_type = zipfile.ZIP_DEFLATED
            z.writestr(info, data)
    return out.getvalue()


def export_meshes(
    meshes: Mapping[str, trimesh.Trimesh], folder: str | os.PathLike[str], stem: str = "gripper"
) -> dict[str, Path]:
    """Write ``{stem}_{material}.stl`` per non-empty material and one ``{stem}.3mf``.

    Returns the written paths keyed by material name, plus ``"3mf"``.
    Empty materials are skipped (no file).
    """
    folder = Path(folder)
    check_material_name(stem)
    full = {name: m for name, m in meshes.items() if len(m.faces)}
    paths = {name: write_stl(m, folder / f"{stem}_{check_material_name(name)}.stl") for name, m in full.items()}
    if full:
        paths["3mf"] = write_3mf(full, folder / f"{stem}.3mf")
    return paths
