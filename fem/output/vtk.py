"""VTK XML ImageData (``.vti``) export of element and node fields, for ParaView.

No VTK installation is needed: the file is written with numpy, ``base64`` and
``zlib`` from the standard library, as the VTK XML format 1.0 describes it
(``header_type="UInt64"``, every array inline as base64 ``format="binary"``,
optionally zlib-compressed as ``vtkZLibDataCompressor`` blocks).

Layout
------
A 3D field of shape ``(nx, ny, nz)`` becomes an image with
``WholeExtent="0 nx 0 ny 0 nz"`` (extents count nodes), the project axes
being VTK's axes. Cell arrays are flattened x-fastest (``order="F"``), which
is VTK's cell order, so the cell ``(i, j, k)`` has VTK cell id
``i + nx * (j + ny * k)``; point arrays of shape ``(nx+1, ny+1, nz+1)`` are
flattened the same way, node ``(i, j, k)`` having point id
``i + (nx+1) * (j + (ny+1) * k)``.

A 2D field of shape ``(nx, nz)`` (axes x and z) becomes a flat image in the
VTK x-z plane: ``WholeExtent="0 nx 0 0 0 nz"``, a single layer of nodes in y
at ``y = 0`` with spacing 1 (unused), so ParaView shows the pixels with z up.
A 2D field ``(nx, nz)`` flattened x-fastest is exactly that image's order.
:func:`read_vti` recognises the flat y extent and returns 2D arrays again.

A trailing axis of an array beyond the grid's axes is a component axis
(``NumberOfComponents``), e.g. a node displacement of shape
``(nx+1, ny+1, nz+1, 3)``; components of one point are stored together.

Types: float arrays are written as ``Float64``, bool and uint8 as ``UInt8``,
other integers as ``Int32`` (values outside its range are refused).
"""

from __future__ import annotations

import base64
import os
import xml.etree.ElementTree as ET
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

import numpy as np

from fem.errors import FemError
from fem.output.io import atomic_write_bytes

__all__ = ["VtiImage", "read_vti", "write_grid_vti", "write_vti"]

#: Block size (bytes) of zlib-compressed arrays, VTK's default.
BLOCK_SIZE = 32768

_VTK_TYPES = {
    "Float64": np.dtype("<f8"),
    "Float32": np.dtype("<f4"),
    "Int64": np.dtype("<i8"),
    "Int32": np.dtype("<i4"),
    "Int16": np.dtype("<i2"),
    "Int8": np.dtype("i1"),
    "UInt64": np.dtype("<u8"),
    "UInt32": np.dtype("<u4"),
    "UInt16": np.dtype("<u2"),
    "UInt8": np.dtype("u1"),
}


@dataclass(frozen=True)
class VtiImage:
    """The content of a ``.vti`` file, arrays back in the project's shapes.

    Attributes
    ----------
    whole_extent : tuple of int
        ``(x0, x1, y0, y1, z0, z1)`` in node indices.
    spacing_mm, origin_mm : tuple of float
        Three entries each, VTK's x, y, z.
    cell_arrays, point_arrays : dict of str to ndarray
        Shape ``(nx, ny, nz)`` / ``(nx+1, ny+1, nz+1)`` (2D: ``(nx, nz)`` /
        ``(nx+1, nz+1)``), plus a trailing component axis when
        ``NumberOfComponents > 1``.
    """

    whole_extent: tuple[int, ...]
    spacing_mm: tuple[float, ...]
    origin_mm: tuple[float, ...]
    cell_arrays: dict[str, np.ndarray] = field(default_factory=dict)
    point_arrays: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def dim(self) -> int:
        """2 for a flat image in the x-z plane (y extent 0), else 3."""
        e = self.whole_extent
        return 2 if e[3] == e[2] else 3

    @property
    def shape(self) -> tuple[int, ...]:
        """Cells per axis, ``(nx, nz)`` or ``(nx, ny, nz)``."""
        e = self.whole_extent
        n = tuple(max(e[2 * a + 1] - e[2 * a], 1) for a in range(3))
        return (n[0], n[2]) if self.dim == 2 else n


def _vtk_array(name: str, value: np.ndarray, dim: int) -> tuple[str, np.ndarray, int]:
    """VTK type name, data in write order, and number of components."""
    arr = np.asarray(value)
    kind = arr.dtype.kind
    if kind == "f":
        vtype, dtype = "Float64", np.dtype("<f8")
    elif kind == "b" or arr.dtype == np.uint8:
        vtype, dtype = "UInt8", np.dtype("u1")
    elif kind in "iu":
        info = np.iinfo(np.int32)
        if arr.size and (arr.min() < info.min or arr.max() > info.max):
            raise FemError(f"VTK array {name!r} has values outside the Int32 range; store them as floats")
        vtype, dtype = "Int32", np.dtype("<i4")
    else:
        raise FemError(f"VTK array {name!r} has dtype {arr.dtype}; use float, int or bool values")
    ncomp = 1 if arr.ndim == dim else arr.shape[-1]
    npts = int(np.prod(arr.shape[:dim]))
    flat = arr.reshape((npts, ncomp), order="F")  # x-fastest over points, then component
    return vtype, np.ascontiguousarray(flat, dtype=dtype), ncomp


def _encode(data: np.ndarray, compress: bool) -> str:
    raw = data.tobytes()
    if not compress:
        header = np.array([len(raw)], dtype="<u8").tobytes()
        return base64.b64encode(header + raw).decode("ascii")
    blocks = [zlib.compress(raw[i : i + BLOCK_SIZE]) for i in range(0, len(raw), BLOCK_SIZE)]
    header = np.array(
        [len(blocks), BLOCK_SIZE, len(raw) % BLOCK_SIZE] + [len(b) for b in blocks], dtype="<u8"
    ).tobytes()
    return base64.b64encode(header).decode("ascii") + base64.b64encode(b"".join(blocks)).decode("ascii")


def _fmt(values: Sequence[float]) -> str:
    return " ".join(repr(float(v)) for v in values)


def _check_arrays(
    arrays: Mapping[str, np.ndarray], shape: tuple[int, ...], dim: int, what: str
) -> dict[str, np.ndarray]:
    out = {}
    for name, value in arrays.items():
        if not isinstance(name, str) or not name:
            raise FemError(f"VTK {what} array names must be non-empty str, got {name!r}")
        arr = np.asarray(value)
        if arr.shape[:dim] != shape or arr.ndim not in (dim, dim + 1):
            raise FemError(
                f"VTK {what} array {name!r} has shape {arr.shape}; it needs {shape} "
                f"(optionally plus one component axis)"
            )
        out[name] = arr
    return out


def write_vti(
    path: str | os.PathLike[str],
    spacing_mm: Sequence[float],
    origin_mm: Sequence[float],
    cell_arrays: Mapping[str, np.ndarray],
    point_arrays: Mapping[str, np.ndarray] | None = None,
    *,
    compress: bool = True,
) -> Path:
    """Write element (cell) and node (point) fields as a VTK ``.vti`` image, atomically.

    2D fields lie in the VTK x-z plane (y extent 0) and every array is written x-fastest; the module docstring
    gives the axis mapping.

    Parameters
    ----------
    path : str or os.PathLike
        Destination, conventionally ending in ``.vti``.
    spacing_mm : sequence of float
        Element edge lengths, ``(hx, hz)`` in 2D or ``(hx, hy, hz)`` in 3D.
        Its length fixes the dimension of the fields.
    origin_mm : sequence of float
        Coordinates of node ``(0, 0[, 0])``, same length as ``spacing_mm``.
    cell_arrays : mapping of str to ndarray
        Element fields of shape ``(nx, nz)`` / ``(nx, ny, nz)``, all the
        same, each optionally with a trailing component axis.
    point_arrays : mapping of str to ndarray, optional
        Node fields of shape ``(nx+1, nz+1)`` / ``(nx+1, ny+1, nz+1)``.
    compress : bool, optional
        zlib-compress each array (``vtkZLibDataCompressor``); default True.

    Returns
    -------
    pathlib.Path
        The path written.
    """
    dim = len(spacing_mm)
    if dim not in (2, 3):
        raise FemError(f"VTK spacing_mm needs 2 (x, z) or 3 (x, y, z) entries, got {list(spacing_mm)}")
    if len(origin_mm) != dim:
        raise FemError(f"VTK origin_mm needs {dim} entries like spacing_mm, got {list(origin_mm)}")
    if any(not np.isfinite(h) or h <= 0 for h in spacing_mm):
        raise FemError(f"VTK spacing_mm must be positive, got {list(spacing_mm)}")
    if any(not np.isfinite(o) for o in origin_mm):
        raise FemError(f"VTK origin_mm must be finite, got {list(origin_mm)}")
    point_arrays = point_arrays or {}
    if cell_arrays:
        shape = tuple(np.shape(next(iter(cell_arrays.values())))[:dim])
    elif point_arrays:
        shape = tuple(n - 1 for n in np.shape(next(iter(point_arrays.values())))[:dim])
    else:
        raise FemError("write_vti needs at least one cell or point array")
    if len(shape) != dim or any(n < 1 for n in shape):
        raise FemError(f"VTK fields must have {dim} axes of at least one cell, got shape {shape}")
    cells = _check_arrays(cell_arrays, shape, dim, "cell")
    points = _check_arrays(point_arrays, tuple(n + 1 for n in shape), dim, "point")

    if dim == 2:
        n3 = (shape[0], 0, shape[1])
        spacing = (spacing_mm[0], 1.0, spacing_mm[1])
        origin = (origin_mm[0], 0.0, origin_mm[1])
    else:
        n3 = shape
        spacing, origin = tuple(spacing_mm), tuple(origin_mm)
    extent = " ".join(f"0 {n}" for n in n3)

    lines = [
        '<?xml version="1.0"?>',
        '<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian" header_type="UInt64"'
        + (' compressor="vtkZLibDataCompressor"' if compress else "")
        + ">",
        f'  <ImageData WholeExtent="{extent}" Origin="{_fmt(origin)}" Spacing="{_fmt(spacing)}">',
        f'    <Piece Extent="{extent}">',
    ]
    for tag, arrays in (("PointData", points), ("CellData", cells)):
        if not arrays:
            lines.append(f"      <{tag}/>")
            continue
        lines.append(f"      <{tag} Scalars={quoteattr(next(iter(arrays)))}>")
        for name, arr in arrays.items():
            vtype, data, ncomp = _vtk_array(name, arr, dim)
            lines.append(
                f'        <DataArray type="{vtype}" Name={quoteattr(name)} '
                f'NumberOfComponents="{ncomp}" format="binary">'
            )
            lines.append("          " + escape(_encode(data, compress)))
            lines.append("        </DataArray>")
        lines.append(f"      </{tag}>")
    lines += ["    </Piece>", "  </ImageData>", "</VTKFile>", ""]
    return atomic_write_bytes(path, "\n".join(lines).encode("ascii"))


def write_grid_vti(
    path: str | os.PathLike[str],
    grid: object,
    cell_arrays: Mapping[str, np.ndarray],
    point_arrays: Mapping[str, np.ndarray] | None = None,
    *,
    compress: bool = True,
) -> Path:
    """:func:`write_vti` with spacing and origin taken from a :class:`fem.mesh.grid.Grid`."""
    return write_vti(path, grid.h, grid.origin, cell_arrays, point_arrays, compress=compress)  # type: ignore[attr-defined]


# --- reading ---------------------------------------------------------------------


def _decode(text: str, dtype: np.dtype, header: np.dtype, compressed: bool, where: str) -> np.ndarray:
    text = "".join(text.split())
    hsize = header.itemsize
    if compressed:
        first = base64.b64decode(text[: 4 * -(-hsize // 3)])
        nblocks = int(np.frombuffer(first[:hsize], dtype=header)[0])
        hlen = 4 * -(-(hsize * (3 + nblocks)) // 3)
        words = np.frombuffer(base64.b64decode(text[:hlen])[: hsize * (3 + nblocks)], dtype=header)
        comp = base64.b64decode(text[hlen:])
        out, pos = [], 0
        for size in words[3:]:
            out.append(zlib.decompress(comp[pos : pos + int(size)]))
            pos += int(size)
        raw = b"".join(out)
    else:
        hlen = 4 * -(-hsize // 3)
        if text[hlen - 1] == "=":  # header encoded on its own
            nbytes = int(np.frombuffer(base64.b64decode(text[:hlen])[:hsize], dtype=header)[0])
            raw = base64.b64decode(text[hlen:])[:nbytes]
        else:
            both = base64.b64decode(text)
            nbytes = int(np.frombuffer(both[:hsize], dtype=header)[0])
            raw = both[hsize : hsize + nbytes]
    if len(raw) % dtype.itemsize:
        raise FemError(f"{where}: {len(raw)} bytes is not a whole number of values")
    return np.frombuffer(raw, dtype=dtype)


def read_vti(path: str | os.PathLike[str]) -> VtiImage:
    """Read a ``.vti`` file with inline ``binary`` or ``ascii`` arrays.

    Written for :func:`write_vti`'s files (and tests); appended data is not
    supported. Arrays are reshaped back x-fastest to ``(nx, ny, nz)``, or to
    ``(nx, nz)`` when the image is flat in y, with a trailing component axis
    when an array has more than one component.
    """
    path = Path(path)
    if not path.is_file():
        raise FemError(f"VTK file {path} does not exist")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise FemError(f"{path} is not valid XML: {exc}") from None
    image = root.find("ImageData")
    if root.tag != "VTKFile" or root.get("type") != "ImageData" or image is None:
        raise FemError(f"{path} is not a VTK ImageData file")
    big = root.get("byte_order", "LittleEndian") == "BigEndian"
    header_type = root.get("header_type", "UInt32")
    if header_type not in ("UInt32", "UInt64"):
        raise FemError(f"{path}: unsupported header_type {header_type!r}")
    header = np.dtype(f"{'>' if big else '<'}u{4 if header_type == 'UInt32' else 8}")
    compressor = root.get("compressor")
    if compressor not in (None, "", "vtkZLibDataCompressor"):
        raise FemError(f"{path}: unsupported compressor {compressor!r}; only zlib is read")

    extent = tuple(int(v) for v in image.get("WholeExtent", "").split())
    if len(extent) != 6:
        raise FemError(f"{path}: WholeExtent must have 6 integers")
    spacing = tuple(float(v) for v in image.get("Spacing", "1 1 1").split())
    origin = tuple(float(v) for v in image.get("Origin", "0 0 0").split())
    npoint = tuple(extent[2 * a + 1] - extent[2 * a] + 1 for a in range(3))
    ncell = tuple(max(n - 1, 1) for n in npoint)
    flat_y = npoint[1] == 1

    def shaped(arr: np.ndarray, dims: tuple[int, ...], ncomp: int) -> np.ndarray:
        if flat_y:
            dims = (dims[0], dims[2])
        out = arr.reshape((int(np.prod(dims)), ncomp)).reshape(dims + (ncomp,), order="F")
        return out[..., 0] if ncomp == 1 else out

    result: dict[str, dict[str, np.ndarray]] = {"PointData": {}, "CellData": {}}
    for tag, dims in (("PointData", npoint), ("CellData", ncell)):
        for piece in image.findall("Piece"):
            node = piece.find(tag)
            if node is None:
                continue
            for da in node.findall("DataArray"):
                name = da.get("Name", "")
                where = f"{path} {tag} array {name!r}"
                vtype = da.get("type", "")
                if vtype not in _VTK_TYPES:
                    raise FemError(f"{where}: unsupported type {vtype!r}")
                dtype = _VTK_TYPES[vtype].newbyteorder(">" if big else "<")
                ncomp = int(da.get("NumberOfComponents", "1"))
                fmt = da.get("format", "ascii")
                if fmt == "binary":
                    data = _decode(da.text or "", dtype, header, bool(compressor), where)
                elif fmt == "ascii":
                    data = np.array((da.text or "").split(), dtype=dtype)
                else:
                    raise FemError(f"{where}: format {fmt!r} is not supported (only inline binary or ascii)")
                expected = int(np.prod(dims)) * ncomp
                if data.size != expected:
                    raise FemError(f"{where}: {data.size} values, the extent needs {expected}")
                result[tag][name] = shaped(data.astype(dtype.newbyteorder("=")), dims, ncomp)
    return VtiImage(
        whole_extent=extent,
        spacing_mm=spacing,
        origin_mm=origin,
        cell_arrays=result["CellData"],
        point_arrays=result["PointData"],
    )
