"""Voxels to CAD: cuboid cover, watertight meshes, axis convention, STL / 3MF / STEP files."""

from __future__ import annotations

import sys
import xml.etree.ElementTree as ET
import zipfile

import manifold3d
import numpy as np
import pytest
import trimesh

from fem.cad import (
    StepUnavailableError,
    boxes_to_mesh,
    cover_counts,
    cover_report,
    cuboid_cover,
    export_meshes,
    material_occupancy,
    mirror_boxes_x,
    occupancy_mesh,
    write_3mf,
    write_step,
    write_stl,
)
from fem.cad.meshes import check_placement
from fem.errors import FemError

NS = {"m": "http://schemas.microsoft.com/3dmanufacturing/core/2015/02"}


def l_shape(shape=(7, 8, 9)) -> np.ndarray:
    """An L in the (x, z) plane, off-centre, with distinct extents per axis.

    Foot: x in [1, 5), y in [2, 5), z in [3, 5); leg: x in [1, 3), y in [2, 5), z in [5, 8).
    """
    occ = np.zeros(shape, dtype=bool)
    occ[1:5, 2:5, 3:5] = True
    occ[1:3, 2:5, 5:8] = True
    return occ


def hollow_box(n=6) -> np.ndarray:
    occ = np.ones((n, n, n), dtype=bool)
    occ[1:-1, 1:-1, 1:-1] = False
    return occ


def painted(boxes: np.ndarray, shape) -> np.ndarray:
    """Union of boxes by direct painting (independent of cover_counts)."""
    out = np.zeros(shape, dtype=bool)
    for i0, j0, k0, i1, j1, k1 in boxes:
        out[i0:i1, j0:j1, k0:k1] = True
    return out


def assert_exact_cover(boxes: np.ndarray, occ: np.ndarray) -> None:
    assert boxes.dtype == np.int64 and boxes.shape[1] == 6
    for i0, j0, k0, i1, j1, k1 in boxes:
        assert occ[i0:i1, j0:j1, k0:k1].all(), "a box covers an empty voxel"
    assert np.array_equal(painted(boxes, occ.shape), occ), "a voxel is left uncovered"


def to_manifold(mesh: trimesh.Trimesh) -> manifold3d.Manifold:
    return manifold3d.Manifold(
        manifold3d.Mesh(
            vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
            tri_verts=np.asarray(mesh.faces, dtype=np.uint32),
        )
    )


# --- cover -------------------------------------------------------------------------
@pytest.mark.parametrize("density", [0.05, 0.2, 0.5, 0.9])
def test_cover_of_random_grids_is_exact(density):
    rng = np.random.default_rng(int(density * 100))
    for _ in range(5):
        shape = tuple(int(n) for n in rng.integers(1, 12, size=3))
        occ = rng.random(shape) < density
        boxes = cuboid_cover(occ, rng)
        assert_exact_cover(boxes, occ)
        report = cover_report(boxes, occ)
        assert report.exact
        assert report.n_voxels == occ.sum() and report.n_boxes == len(boxes)
        assert report.box_voxels >= report.n_voxels
        assert 1 <= report.n_boxes <= report.n_voxels or report.n_voxels == 0


def test_cover_of_l_shape_hollow_box_and_full_block():
    rng = np.random.default_rng(0)
    occ = l_shape()
    boxes = cuboid_cover(occ, rng)
    assert_exact_cover(boxes, occ)
    assert 2 <= len(boxes) <= 3  # an L is two boxes; a greedy seed in the corner can cost a third

    shell = hollow_box(6)
    boxes = cuboid_cover(shell, rng)
    assert_exact_cover(boxes, shell)
    report = cover_report(boxes, shell)
    assert report.n_voxels == 6**3 - 4**3 and 6 <= report.n_boxes <= 20

    block = np.ones((4, 3, 5), dtype=bool)
    assert cuboid_cover(block, rng).tolist() == [[0, 0, 0, 4, 3, 5]]
    assert cuboid_cover(np.zeros((3, 3, 3), dtype=bool), rng).shape == (0, 6)


def test_cover_is_deterministic_for_a_seed():
    occ = np.random.default_rng(3).random((10, 9, 8)) < 0.4
    a = cuboid_cover(occ, np.random.default_rng(11))
    b = cuboid_cover(occ, np.random.default_rng(11))
    assert np.array_equal(a, b)


def test_cover_counts_and_report_detect_bad_covers():
    occ = l_shape()
    boxes = cuboid_cover(occ, np.random.default_rng(1))
    counts = cover_counts(boxes, occ.shape)
    assert counts.sum() == cover_report(boxes, occ).box_voxels
    assert np.array_equal(counts > 0, occ)
    assert not cover_report(boxes[1:], occ).exact  # a voxel left out
    assert not cover_report(np.vstack([boxes, [[0, 0, 0, 1, 1, 1]]]), occ).exact  # an empty voxel covered
    with pytest.raises(FemError, match="3D"):
        cuboid_cover(np.ones((3, 3), dtype=bool), np.random.default_rng(0))
    with pytest.raises(FemError, match="boolean"):
        cuboid_cover(np.full((2, 2, 2), 0.7), np.random.default_rng(0))


def test_cover_is_exact_on_a_paper_sized_scattered_grid():
    rng = np.random.default_rng(0)
    occ = rng.random((25, 25, 50)) < 0.2  # 31,250 voxels, a worst case of scattered voxels
    boxes = cuboid_cover(occ, rng)
    assert cover_report(boxes, occ).exact


# --- occupancy from cascaded variables ---------------------------------------------
def test_material_occupancy_follows_the_cascade():
    r1 = np.array([0.9, 0.9, 0.9, 0.2])
    r2 = np.array([0.1, 0.8, 0.8, 0.9])
    r3 = np.array([0.7, 0.3, 0.6, 0.9])
    m1, m2, m3 = material_occupancy([r1, r2, r3])
    assert m1.tolist() == [True, False, False, False]
    assert m2.tolist() == [False, True, False, False]
    assert m3.tolist() == [False, False, True, False]
    (only,) = material_occupancy([r1])
    assert only.tolist() == [True, True, True, False]


# --- meshes ------------------------------------------------------------------------
@pytest.mark.parametrize("h", [1.0, 0.5, (0.5, 0.8, 1.2)])
def test_mesh_is_watertight_with_exact_volume(h):
    rng = np.random.default_rng(2)
    cell = float(np.prod(np.broadcast_to(np.asarray(h, dtype=float), 3)))
    for occ in (l_shape(), hollow_box(5), rng.random((8, 7, 6)) < 0.3):
        mesh = occupancy_mesh(occ, h, rng)
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0  # outward normals
        assert abs(mesh.volume - occ.sum() * cell) < 1e-6 * max(1.0, occ.sum() * cell)


def test_hollow_box_mesh_has_a_cavity():
    mesh = occupancy_mesh(hollow_box(5), 1.0, np.random.default_rng(0))
    assert mesh.euler_number == 4  # two closed surfaces (outer and cavity), each of Euler number 2
    assert abs(mesh.volume - (125 - 27)) < 1e-9


def test_axis_convention_is_locked_by_an_asymmetric_part():
    occ = l_shape((7, 8, 9))
    h = (0.5, 0.8, 1.2)
    origin = (0.0, -3.0, 10.0)
    mesh = occupancy_mesh(occ, h, np.random.default_rng(0), origin=origin)
    hx, hy, hz = h
    expected = np.array([[1 * hx, 2 * hy, 3 * hz], [5 * hx, 5 * hy, 8 * hz]]) + np.asarray(origin)
    np.testing.assert_allclose(mesh.bounds, expected, atol=1e-12)
    # the centroid of the voxel centres, in mm
    idx = np.argwhere(occ) + 0.5
    np.testing.assert_allclose(mesh.center_mass, np.asarray(origin) + idx.mean(axis=0) * h, atol=1e-9)
    # the leg (z above the foot) stays at small x: the array's axis 0 is x, axis 2 is z
    upper = mesh.vertices[mesh.vertices[:, 2] > origin[2] + 5 * hz + 1e-9]
    assert upper[:, 0].max() == pytest.approx(3 * hx)


def test_mirrored_mesh_doubles_volume_and_is_symmetric():
    rng = np.random.default_rng(4)
    occ = l_shape()
    occ[0, 2:5, 3:5] = True  # the part touches the symmetry plane x = 0
    half = occupancy_mesh(occ, 0.5, rng)
    full = occupancy_mesh(occ, 0.5, rng, mirror_x=True)
    assert full.is_watertight
    assert abs(full.volume - 2 * half.volume) < 1e-9
    np.testing.assert_allclose(full.bounds[:, 0], [-half.bounds[1, 0], half.bounds[1, 0]])
    m = to_manifold(full)
    mirrored = m.mirror((1.0, 0.0, 0.0))
    assert abs((m ^ mirrored).volume() - m.volume()) < 1e-9  # intersection with its mirror image is itself
    assert abs((m + mirrored).volume() - m.volume()) < 1e-9
    assert len(m.decompose()) == 1  # the two halves fuse across the plane
    apart = occupancy_mesh(l_shape(), 0.5, rng, mirror_x=True)  # starts at i = 1: two bodies
    assert len(to_manifold(apart).decompose()) == 2
    with pytest.raises(FemError, match="symmetry plane"):
        occupancy_mesh(occ, 0.5, rng, origin=(1.0, 0.0, 0.0), mirror_x=True)


def test_the_placement_check_of_meshes_and_step_files():
    h, origin = check_placement(0.5, (0.0, 1.0, 2.0), mirror_x=True)
    np.testing.assert_array_equal(h, [0.5, 0.5, 0.5])
    np.testing.assert_array_equal(origin, [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(check_placement((1, 2, 3), (1.0, 0.0, 0.0), mirror_x=False)[0], [1.0, 2.0, 3.0])
    with pytest.raises(FemError, match="origin x is 1.0, set it to 0"):
        check_placement(1.0, (1.0, 0.0, 0.0), mirror_x=True)
    with pytest.raises(FemError, match="element size h"):
        check_placement(0.0, (0.0, 0.0, 0.0), mirror_x=False)
    with pytest.raises(FemError, match="origin must be three finite coordinates"):
        check_placement(1.0, (0.0, np.nan, 0.0), mirror_x=False)


def test_mirror_boxes_x():
    boxes = np.array([[1, 0, 0, 3, 2, 2]])
    assert mirror_boxes_x(boxes).tolist() == [[1, 0, 0, 3, 2, 2], [-3, 0, 0, -1, 2, 2]]


def test_mesh_of_a_paper_sized_scattered_grid_is_watertight():
    rng = np.random.default_rng(0)
    occ = rng.random((25, 25, 50)) < 0.2
    mesh = occupancy_mesh(occ, 1.0, rng)
    assert mesh.is_watertight and abs(mesh.volume - occ.sum()) < 1e-6 * occ.sum()


# --- files -------------------------------------------------------------------------
def test_stl_round_trip(tmp_path):
    mesh = occupancy_mesh(l_shape(), 0.5, np.random.default_rng(0))
    path = write_stl(mesh, tmp_path / "part.stl")
    back = trimesh.load(path, file_type="stl")
    assert back.is_watertight and len(back.faces) == len(mesh.faces)
    assert abs(back.volume - mesh.volume) < 1e-6 * mesh.volume
    np.testing.assert_allclose(back.bounds, mesh.bounds, atol=1e-6)
    assert [p.name for p in tmp_path.iterdir()] == ["part.stl"]  # no temporary file left


def test_3mf_has_one_named_object_per_material(tmp_path):
    rng = np.random.default_rng(0)
    soft = l_shape()
    hard = np.zeros_like(soft)
    hard[5:7, 0:2, 0:3] = True
    meshes = {"Agilus30": occupancy_mesh(soft, 0.5, rng), "Agilus95": occupancy_mesh(hard, 0.5, rng)}
    path = write_3mf(meshes, tmp_path / "gripper.3mf")
    with zipfile.ZipFile(path) as z:
        assert {"[Content_Types].xml", "_rels/.rels", "3D/3dmodel.model"} <= set(z.namelist())
        root = ET.fromstring(z.read("3D/3dmodel.model"))
    assert root.get("unit") == "millimeter"
    bases = [b.get("name") for b in root.findall("m:resources/m:basematerials/m:base", NS)]
    objects = root.findall("m:resources/m:object", NS)
    assert bases == ["Agilus30", "Agilus95"]
    assert [o.get("name") for o in objects] == ["Agilus30", "Agilus95"]
    assert [o.get("pindex") for o in objects] == ["0", "1"]
    assert len(root.findall("m:build/m:item", NS)) == 2
    for obj, (name, mesh) in zip(objects, meshes.items(), strict=True):
        v = np.array(
            [[float(e.get(c)) for c in "xyz"] for e in obj.findall("m:mesh/m:vertices/m:vertex", NS)]
        )
        f = np.array(
            [
                [int(e.get(c)) for c in ("v1", "v2", "v3")]
                for e in obj.findall("m:mesh/m:triangles/m:triangle", NS)
            ]
        )
        back = trimesh.Trimesh(v, f, process=False)
        assert np.array_equal(back.vertices, mesh.vertices), name  # float64 exact
        assert back.is_watertight and abs(back.volume - mesh.volume) < 1e-12


def test_export_meshes_writes_stl_per_material_and_one_3mf(tmp_path):
    rng = np.random.default_rng(0)
    empty = np.zeros((4, 4, 4), dtype=bool)
    occ = np.zeros((4, 4, 4), dtype=bool)
    occ[0:2, 0:4, 0:3] = True
    meshes = {"A30": occupancy_mesh(occ, 1.0, rng, mirror_x=True), "A85": occupancy_mesh(empty, 1.0, rng)}
    paths = export_meshes(meshes, tmp_path / "run" / "meshes")
    assert sorted(paths) == ["3mf", "A30"]
    assert sorted(p.name for p in paths.values()) == ["gripper.3mf", "gripper_A30.stl"]
    assert all(p.stat().st_size > 0 for p in paths.values())
    with pytest.raises(FemError, match="empty"):
        write_stl(meshes["A85"], tmp_path / "x.stl")
    with pytest.raises(FemError, match="material name"):
        write_3mf({"bad name": meshes["A30"]}, tmp_path / "x.3mf")


def test_boxes_to_mesh_of_nothing_is_empty():
    mesh = boxes_to_mesh(np.zeros((0, 6), dtype=np.int64))
    assert len(mesh.faces) == 0


# --- STEP --------------------------------------------------------------------------
def test_step_without_opencascade_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "OCP", None)  # makes `import OCP` fail even where it is installed
    boxes = cuboid_cover(l_shape(), np.random.default_rng(0))
    with pytest.raises(StepUnavailableError, match=r"pip install 'gripforge\[step\]'") as info:
        write_step({"Agilus30": boxes}, tmp_path / "g.step", 1.0)
    assert isinstance(info.value, FemError) and isinstance(info.value, ImportError)
    assert not any(tmp_path.iterdir())


def test_step_writes_named_bodies_with_exact_volume(tmp_path):
    pytest.importorskip("OCP")
    from OCP.BRepGProp import BRepGProp
    from OCP.GProp import GProp_GProps
    from OCP.STEPControl import STEPControl_Reader
    from OCP.TopAbs import TopAbs_SOLID
    from OCP.TopExp import TopExp_Explorer

    rng = np.random.default_rng(0)
    soft = l_shape()
    soft[0, 2:5, 3:5] = True  # touches x = 0: the mirrored halves fuse into one solid
    hard = np.zeros_like(soft)
    hard[5:7, 0:2, 0:3] = True  # off the plane: two solids after mirroring
    h = (0.5, 0.8, 1.2)
    path = write_step(
        {"Agilus30": cuboid_cover(soft, rng), "Agilus95": cuboid_cover(hard, rng)},
        tmp_path / "gripper.step",
        h,
        mirror_x=True,
    )
    reader = STEPControl_Reader()
    reader.ReadFile(str(path))
    reader.TransferRoots()
    shape = reader.OneShape()
    props = GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, props)
    assert props.Mass() == pytest.approx(2 * (soft.sum() + hard.sum()) * np.prod(h), rel=1e-9)
    explorer, n_solids = TopExp_Explorer(shape, TopAbs_SOLID), 0
    while explorer.More():
        n_solids += 1
        explorer.Next()
    assert n_solids == 3
    text = path.read_text()
    assert "Agilus30" in text and "Agilus95" in text
    assert [p.name for p in tmp_path.iterdir()] == ["gripper.step"]
