"""Issue 17: exported meshes are 2-manifold as files, where voxels touch only along an edge or at a corner.

Every mesh is checked the way a user checks a file: written as STL / 3MF and
loaded by trimesh with its defaults (coincident vertices merged). Watertight
(every edge in two triangles), every vertex one fan, consistent winding, the
voxels' volume, and the Euler characteristic of the voxel solid with diagonal
contacts taken apart, computed here independently from the voxels.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh
from scipy.ndimage import label

from fem.cad import boxes_to_mesh, cuboid_cover, material_meshes, occupancy_mesh, write_3mf, write_stl
from fem.cad.sheets import separate_sheets, triangles_intersect

H = (0.5, 0.75, 1.25)  # distinct per axis
ORIGIN = (-3.0, 1.0, 7.5)


def voxel_euler(occ: np.ndarray) -> int:
    """Euler characteristic of the solid with diagonal contacts apart (6-connected voxels).

    Cells of the cubical complex, each counted once per face-connected group of
    solid voxels around it: a vertex per group in its 2x2x2 block, an edge
    twice where two voxels touch only along it, faces and cubes once.
    """
    o = np.pad(np.asarray(occ, dtype=bool), 1)
    cubes = int(o.sum())
    faces = sum(int(np.count_nonzero(np.moveaxis(o, a, 0)[1:] | np.moveaxis(o, a, 0)[:-1])) for a in range(3))
    edges = 0
    for a in range(3):
        m = np.moveaxis(o, a, 0)
        c00, c10, c01, c11 = m[:, :-1, :-1], m[:, 1:, :-1], m[:, :-1, 1:], m[:, 1:, 1:]
        diagonal = (c00 & c11 & ~c10 & ~c01) | (c10 & c01 & ~c00 & ~c11)
        edges += int(np.count_nonzero(c00 | c10 | c01 | c11)) + int(np.count_nonzero(diagonal))
    vertices = 0
    for i, j, k in itertools.product(*(range(n - 1) for n in o.shape)):
        block = o[i:i + 2, j:j + 2, k:k + 2]
        if block.any():
            vertices += label(block)[1]  # scipy's default structure: face neighbours
    return vertices - edges + faces - cubes


def vertices_are_single_fans(mesh: trimesh.Trimesh) -> bool:
    """Whether the triangles around every vertex form one closed fan (no pinched vertex)."""
    link: dict[int, dict[int, int]] = {}
    for a, b, c in mesh.faces.tolist():
        for p, q, r in ((a, b, c), (b, c, a), (c, a, b)):
            nxt = link.setdefault(p, {})
            if q in nxt:
                return False
            nxt[q] = r
    for nxt in link.values():
        start = cur = next(iter(nxt))
        for _ in range(len(nxt)):
            cur = nxt.get(cur)
            if cur is None:
                return False
            if cur == start:
                break
        if cur != start or len(nxt) != len(set(nxt.values())):
            return False
        steps, cur = 1, nxt[start]
        while cur != start:
            cur, steps = nxt[cur], steps + 1
        if steps != len(nxt):
            return False
    return True


def as_files(tmp_path, mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The mesh back from an STL and a 3MF, loaded by trimesh as a user would."""
    stl = trimesh.load(write_stl(mesh, tmp_path / "part.stl"))
    scene = trimesh.load(write_3mf({"part": mesh}, tmp_path / "part.3mf"))
    (from_3mf,) = scene.geometry.values()
    return stl, from_3mf


def assert_manifold_solid(tmp_path, occ: np.ndarray, mesh: trimesh.Trimesh, rel_stl: float = 1e-6) -> None:
    volume = int(occ.sum()) * float(np.prod(H))
    assert mesh.volume == pytest.approx(volume, rel=1e-9)
    assert len(np.unique(np.round(mesh.vertices, 9), axis=0)) == len(mesh.vertices)  # one vertex per position
    stl, from_3mf = as_files(tmp_path, mesh)
    for back, rel in ((stl, rel_stl), (from_3mf, 1e-9)):
        assert back.is_watertight and back.is_winding_consistent
        assert vertices_are_single_fans(back)
        assert len(back.vertices) == len(mesh.vertices) and len(back.faces) == len(mesh.faces)
        assert back.volume == pytest.approx(volume, rel=rel)
        assert back.euler_number == 2 * voxel_euler(occ)


def two_voxels(second) -> np.ndarray:
    occ = np.zeros((2, 2, 2), dtype=bool)
    occ[0, 0, 0] = occ[second] = True
    return occ


@pytest.mark.parametrize("second, contact", [((1, 1, 0), "edge along z"), ((0, 1, 1), "edge along x"),
                                             ((1, 0, 1), "edge along y"), ((1, 1, 1), "corner")])
def test_two_voxels_touching_along_an_edge_or_at_a_corner_are_two_closed_bodies(tmp_path, second, contact):
    occ = two_voxels(second)
    mesh = occupancy_mesh(occ, H, np.random.default_rng(0), ORIGIN)
    assert_manifold_solid(tmp_path, occ, mesh)
    stl = trimesh.load(tmp_path / "part.stl")
    assert stl.body_count == 2 and stl.euler_number == 4, contact
    for body in stl.split(only_watertight=False):  # each a closed cube of one voxel's volume
        assert body.is_watertight and body.volume == pytest.approx(float(np.prod(H)), rel=1e-6)


def test_a_pinched_hole_and_a_cavity_stay_closed(tmp_path):
    occ = np.ones((2, 2, 2), dtype=bool)
    occ[0, 0, 0] = occ[1, 1, 1] = False  # two empty corners touching at the centre
    assert_manifold_solid(tmp_path, occ, occupancy_mesh(occ, H, np.random.default_rng(0), ORIGIN))
    shell = np.ones((4, 4, 4), dtype=bool)
    shell[1:3, 1:3, 1:3] = False
    shell[1, 1, 1] = shell[2, 2, 2] = True  # inside the cavity, touching each other at a corner only
    assert_manifold_solid(tmp_path, shell, occupancy_mesh(shell, H, np.random.default_rng(0), ORIGIN))


def test_checkerboard_is_one_closed_cube_per_voxel(tmp_path):
    i, j, k = np.indices((3, 4, 3))
    occ = (i + j + k) % 2 == 0
    mesh = occupancy_mesh(occ, H, np.random.default_rng(0), ORIGIN)
    assert_manifold_solid(tmp_path, occ, mesh)
    assert trimesh.load(tmp_path / "part.stl").body_count == int(occ.sum())


def corner_block(code: int) -> np.ndarray:
    return np.array([(code >> n) & 1 for n in range(8)], dtype=bool).reshape(2, 2, 2)


#: 2x2x2 blocks with a contact at their centre: solid or empty voxels in two or more face-connected groups
CONTACTS = [c for c in range(1, 255) if label(corner_block(c))[1] > 1 or label(~corner_block(c))[1] > 1]


@pytest.mark.parametrize("code", CONTACTS[::2])
def test_every_kind_of_corner_contact_is_manifold(tmp_path, code):
    occ = corner_block(code)
    assert_manifold_solid(tmp_path, occ, occupancy_mesh(occ, H, np.random.default_rng(0), ORIGIN))


@pytest.mark.parametrize("seed", range(6))
def test_random_fields_are_manifold_with_their_voxel_volume_and_topology(tmp_path, seed):
    rng = np.random.default_rng(seed)
    occ = rng.random(tuple(rng.integers(3, 7, size=3))) < rng.uniform(0.3, 0.7)
    mesh = occupancy_mesh(occ, H, rng, ORIGIN)
    assert_manifold_solid(tmp_path, occ, mesh)


def test_mirrored_half_model_is_manifold(tmp_path):
    rng = np.random.default_rng(4)
    occ = rng.random((3, 4, 4)) < 0.5
    mesh = boxes_to_mesh(cuboid_cover(occ, rng), H, (0.0, *ORIGIN[1:]), mirror_x=True)
    full = np.concatenate([occ[::-1], occ], axis=0)
    assert_manifold_solid(tmp_path, full, mesh)


def test_every_material_of_a_two_material_checkerboard_is_manifold(tmp_path):
    i, j, k = np.indices((4, 3, 3))
    even = (i + j + k) % 2 == 0
    meshes = material_meshes({"soft": even, "hard": ~even}, H, np.random.default_rng(0), ORIGIN)
    scene = trimesh.load(write_3mf(meshes, tmp_path / "both.3mf"))
    assert sorted(scene.geometry) == ["hard", "soft"]
    for name, occ in (("soft", even), ("hard", ~even)):
        back = scene.geometry[name]
        assert back.is_watertight and back.is_winding_consistent and vertices_are_single_fans(back)
        assert back.volume == pytest.approx(int(occ.sum()) * float(np.prod(H)), rel=1e-9)
        assert back.euler_number == 2 * voxel_euler(occ)
        (tmp_path / name).mkdir()
        assert_manifold_solid(tmp_path / name, occ, meshes[name])


def test_the_3mf_loads_in_trimesh_with_its_named_watertight_objects(tmp_path):
    occ = np.zeros((3, 3, 2), dtype=bool)
    occ[0:2, 0:2, :] = True
    occ[2, 2, 1] = True  # touches the block along an edge
    mesh = occupancy_mesh(occ, H, np.random.default_rng(0), ORIGIN)
    scene = trimesh.load(write_3mf({"A-30": mesh}, tmp_path / "design.3mf"))  # needs lxml
    assert list(scene.geometry) == ["A-30"]
    back = scene.geometry["A-30"]
    assert back.is_watertight and back.volume == pytest.approx(9 * float(np.prod(H)), rel=1e-9)
    back.merge_vertices()  # as a slicer does: the edge contact must not become an edge in four triangles
    assert back.is_watertight and vertices_are_single_fans(back) and len(back.vertices) == len(mesh.vertices)


def test_moves_stay_small_and_faces_away_from_contacts_stay_on_the_lattice(tmp_path):
    occ = np.zeros((3, 3, 3), dtype=bool)
    occ[0, :, :] = True
    occ[1, 1, 1] = True  # face-attached: no contact anywhere
    occ[2, 2, 2] = True  # touches (1, 1, 1) at a corner
    mesh = occupancy_mesh(occ, 1.0, np.random.default_rng(0))
    assert vertices_are_single_fans(trimesh.load(write_stl(mesh, tmp_path / "part.stl")))
    v = mesh.vertices
    off_plane = np.abs(v * 2 - np.round(v * 2)).min(axis=1) / 2  # distance to the nearest lattice plane
    assert off_plane.max() < 0.01  # a few gaps of 1e-3 voxels at most
    on_lattice = np.abs(v * 2 - np.round(v * 2)).max(axis=1) == 0
    far = np.linalg.norm(v - 2.0, axis=1) > 1.5  # beyond the triangles at the corner contact
    assert far.sum() >= 8 and np.all(on_lattice[far])


def test_triangle_test_tells_crossing_touching_and_apart():
    t = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], dtype=float)
    crossing = np.array([[[0.2, 0.2, -1], [0.2, 0.2, 1], [1, 1, 1]]], dtype=float)
    touching = np.array([[[1, 0, 0], [2, 0, 0], [1, 1, 0]]], dtype=float)  # coplanar, one shared corner
    above = t + [0, 0, 1e-3]
    beside = t + [1.01, 0, 0]  # coplanar, apart
    got = [bool(triangles_intersect(t, other)[0]) for other in (crossing, touching, above, beside)]
    assert got == [True, True, False, False]


def test_separate_sheets_leaves_a_plain_closed_surface_alone():
    box = trimesh.creation.box(extents=(2, 2, 2))
    box.apply_translation((1, 1, 1))
    v, f = separate_sheets(box.vertices, box.faces)
    def triangles(vertices, faces):
        return sorted(map(tuple, np.round(np.asarray(vertices)[faces], 12).reshape(-1, 9).tolist()))

    assert len(v) == 8 and triangles(v, f) == triangles(box.vertices, box.faces)
