"""VTK ImageData export (fem.output.vtk): the x-fastest convention locked by asymmetric fields."""

from __future__ import annotations

import base64
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from fem.errors import FemError
from fem.mesh.grid import Grid
from fem.output.vtk import read_vti, write_grid_vti, write_vti

SHAPE = (5, 3, 2)
SPACING = (0.5, 1.0, 2.0)
ORIGIN = (1.0, -2.0, 3.0)


def _hot(shape: tuple[int, ...], index: tuple[int, ...], value: float = 7.0) -> np.ndarray:
    a = np.zeros(shape)
    a[index] = value
    return a


def _write_3d(path: Path, compress: bool) -> dict[str, np.ndarray]:
    arrays = {
        "rho": _hot(SHAPE, (3, 1, 0)),
        "material": np.arange(30).reshape(SHAPE, order="F"),
        "solid": _hot(SHAPE, (3, 1, 0)) > 0,
    }
    points = {
        "p": _hot((6, 4, 3), (4, 2, 1), 2.5),
        "u": np.zeros((6, 4, 3, 3)),
    }
    points["u"][1, 2, 0] = [1.0, 2.0, 3.0]
    write_vti(path, SPACING, ORIGIN, arrays, points, compress=compress)
    return arrays | points


@pytest.mark.parametrize("compress", [True, False])
def test_reader_recovers_hot_cell_and_node(tmp_path: Path, compress: bool) -> None:
    path = tmp_path / "design.vti"
    written = _write_3d(path, compress)
    image = read_vti(path)
    assert image.shape == SHAPE and image.dim == 3
    assert [tuple(i) for i in np.argwhere(image.cell_arrays["rho"])] == [(3, 1, 0)]
    assert [tuple(i) for i in np.argwhere(image.point_arrays["p"])] == [(4, 2, 1)]
    np.testing.assert_array_equal(image.point_arrays["u"][1, 2, 0], [1.0, 2.0, 3.0])
    assert image.point_arrays["u"].shape == (6, 4, 3, 3)
    for name in ("rho", "material", "solid", "p", "u"):
        got = image.cell_arrays.get(name, image.point_arrays.get(name))
        np.testing.assert_array_equal(got, written[name])
    assert image.cell_arrays["solid"].dtype == np.uint8
    assert image.cell_arrays["material"].dtype == np.int32


def test_xml_extent_spacing_origin_and_types(tmp_path: Path) -> None:
    path = tmp_path / "design.vti"
    _write_3d(path, compress=True)
    root = ET.parse(path).getroot()
    assert root.get("type") == "ImageData" and root.get("header_type") == "UInt64"
    assert root.get("byte_order") == "LittleEndian"
    image = root.find("ImageData")
    assert image.get("WholeExtent") == "0 5 0 3 0 2"
    assert [float(v) for v in image.get("Spacing").split()] == list(SPACING)
    assert [float(v) for v in image.get("Origin").split()] == list(ORIGIN)
    assert image.find("Piece").get("Extent") == "0 5 0 3 0 2"
    types = {da.get("Name"): da.get("type") for da in root.iter("DataArray")}
    assert types == {"rho": "Float64", "material": "Int32", "solid": "UInt8", "p": "Float64", "u": "Float64"}
    ncomp = {da.get("Name"): da.get("NumberOfComponents") for da in root.iter("DataArray")}
    assert ncomp["u"] == "3" and ncomp["rho"] == "1"


def test_cell_order_is_x_fastest_in_the_file(tmp_path: Path) -> None:
    """The hot cell (3, 1, 0) is VTK cell id 3 + 5 * (1 + 3 * 0) = 8 in the raw stream."""
    path = tmp_path / "d.vti"
    write_vti(path, SPACING, ORIGIN, {"rho": _hot(SHAPE, (3, 1, 0))}, compress=False)
    da = ET.parse(path).getroot().find(".//CellData/DataArray")
    raw = base64.b64decode("".join(da.text.split()))
    assert int(np.frombuffer(raw[:8], "<u8")[0]) == 30 * 8
    flat = np.frombuffer(raw[8:], "<f8")
    assert np.flatnonzero(flat).tolist() == [8]


def test_2d_field_is_flat_image_in_xz_plane(tmp_path: Path) -> None:
    field = _hot((4, 3), (2, 1))  # (nx, nz)
    nodes = np.arange(20.0).reshape((5, 4), order="F")
    path = write_vti(tmp_path / "d2.vti", (0.5, 2.0), (0.0, 1.0), {"rho": field}, {"q": nodes})
    image_xml = ET.parse(path).getroot().find("ImageData")
    assert image_xml.get("WholeExtent") == "0 4 0 0 0 3"
    assert [float(v) for v in image_xml.get("Spacing").split()] == [0.5, 1.0, 2.0]
    assert [float(v) for v in image_xml.get("Origin").split()] == [0.0, 0.0, 1.0]
    image = read_vti(path)
    assert image.dim == 2 and image.shape == (4, 3)
    assert [tuple(i) for i in np.argwhere(image.cell_arrays["rho"])] == [(2, 1)]
    np.testing.assert_array_equal(image.point_arrays["q"], nodes)


def test_large_field_spans_several_compressed_blocks(tmp_path: Path) -> None:
    rho = np.random.default_rng(0).random((40, 30, 20))  # 192 kB: six 32 kB blocks
    path = write_vti(tmp_path / "big.vti", (1.0, 1.0, 1.0), (0.0, 0.0, 0.0), {"rho": rho})
    np.testing.assert_array_equal(read_vti(path).cell_arrays["rho"], rho)


def test_write_grid_vti_uses_grid_spacing_and_origin(tmp_path: Path) -> None:
    grid = Grid((5, 3, 2), SPACING, ORIGIN)
    path = write_grid_vti(tmp_path / "g.vti", grid, {"rho": _hot(SHAPE, (3, 1, 0))})
    image = read_vti(path)
    assert image.spacing_mm == SPACING and image.origin_mm == ORIGIN


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"cell_arrays": {"a": np.zeros(SHAPE), "b": np.zeros((5, 3, 3))}}, "'b' has shape"),
        ({"cell_arrays": {"a": np.zeros(SHAPE)}, "point_arrays": {"p": np.zeros(SHAPE)}}, "'p' has shape"),
        ({"cell_arrays": {"a": np.full(SHAPE, 2**40)}}, "Int32 range"),
        ({"cell_arrays": {"a": np.zeros(SHAPE, dtype=complex)}}, "dtype complex"),
        ({"cell_arrays": {}}, "at least one"),
    ],
)
def test_bad_arrays_are_refused(tmp_path: Path, kwargs: dict, match: str) -> None:
    with pytest.raises(FemError, match=match):
        write_vti(tmp_path / "x.vti", SPACING, ORIGIN, **kwargs)
    assert not (tmp_path / "x.vti").exists()


def test_bad_spacing_refused(tmp_path: Path) -> None:
    with pytest.raises(FemError, match="spacing_mm must be positive"):
        write_vti(tmp_path / "x.vti", (1.0, 0.0, 1.0), ORIGIN, {"a": np.zeros(SHAPE)})
    with pytest.raises(FemError, match="origin_mm needs 3"):
        write_vti(tmp_path / "x.vti", SPACING, (0.0, 0.0), {"a": np.zeros(SHAPE)})


@pytest.mark.parametrize("compress", [True, False])
def test_vtk_library_reads_the_same_cell(tmp_path: Path, compress: bool) -> None:
    """Cross-check with VTK itself when it is installed (it is not a dependency)."""
    vtk = pytest.importorskip("vtk")
    from vtk.util.numpy_support import vtk_to_numpy

    path = tmp_path / "design.vti"
    _write_3d(path, compress)
    reader = vtk.vtkXMLImageDataReader()
    reader.SetFileName(str(path))
    reader.Update()
    image = reader.GetOutput()
    assert image.GetDimensions() == (6, 4, 3)
    assert image.GetSpacing() == SPACING and image.GetOrigin() == ORIGIN
    rho = vtk_to_numpy(image.GetCellData().GetArray("rho"))
    (cell,) = np.flatnonzero(rho)
    assert cell == 8
    bounds = image.GetCell(int(cell)).GetBounds()
    assert bounds == pytest.approx((2.5, 3.0, -1.0, 0.0, 3.0, 5.0))
    u = vtk_to_numpy(image.GetPointData().GetArray("u"))
    np.testing.assert_array_equal(u[1 + 6 * 2], [1.0, 2.0, 3.0])
