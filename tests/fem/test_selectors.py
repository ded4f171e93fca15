"""Grid numbering (fem.mesh.grid) and named selectors (fem.mesh.selectors): counts, grammar, errors, conventions."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from fem.errors import FemError
from fem.mesh.grid import Grid
from fem.mesh.selectors import Box, Everywhere, Face, Plane, Predicate, parse_selector

# 4 x 3 x 2 elements of unequal sizes: lengths (4, 6, 1) mm
G3 = Grid((4, 3, 2), (1.0, 2.0, 0.5))
G2 = Grid((4, 3), (1.0, 0.5))


def _nodes(expr: str, grid: Grid = G3) -> set[int]:
    return set(parse_selector(expr).nodes(grid).tolist())


# --- faces, edges, corners --------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("face", "count"),
    [("xmin", 12), ("xmax", 12), ("ymin", 15), ("ymax", 15), ("zmin", 20), ("zmax", 20)],
)
def test_face_node_counts_3d(face: str, count: int) -> None:
    nodes = Face(face).nodes(G3)
    assert nodes.size == count
    ax = "xyz".index(face[0])
    value = 0.0 if face.endswith("min") else G3.lengths[ax]
    np.testing.assert_allclose(G3.node_coords[nodes, ax], value)
    assert Face(face).elements(G3).size == 0  # no element centre lies on a face


@pytest.mark.parametrize(
    ("expr", "count", "free_axis"),
    [("zmin & xmax", 4, 1), ("xmin & ymin", 3, 2), ("ymax & zmax", 5, 0), ("zmax & xmin", 4, 1)],
)
def test_edge_node_counts_3d(expr: str, count: int, free_axis: int) -> None:
    nodes = parse_selector(expr).nodes(G3)
    assert nodes.size == count
    xyz = G3.node_coords[nodes]
    fixed = [a for a in range(3) if a != free_axis]
    assert np.all(np.ptp(xyz[:, fixed], axis=0) == 0)  # a straight line along free_axis
    np.testing.assert_allclose(np.sort(xyz[:, free_axis]), np.arange(count) * G3.h[free_axis])


def test_corners_are_single_nodes_at_the_right_index() -> None:
    nx, ny, nz = G3.shape
    for sx, sy, sz in itertools.product(("min", "max"), repeat=3):
        nodes = parse_selector(f"x{sx} & y{sy} & z{sz}").nodes(G3)
        i, j, k = (0 if s == "min" else n for s, n in zip((sx, sy, sz), G3.shape, strict=True))
        assert nodes.tolist() == [i + (nx + 1) * (j + (ny + 1) * k)]


def test_boundary_and_interior_partition_the_nodes() -> None:
    every_face = "xmin | xmax | ymin | ymax | zmin | zmax"
    boundary, interior = _nodes(every_face), _nodes(f"~({every_face})")
    assert len(interior) == 3 * 2 * 1
    assert boundary.isdisjoint(interior) and len(boundary | interior) == G3.n_nodes
    assert _nodes("all") == set(range(G3.n_nodes))
    assert parse_selector("all").elements(G3).tolist() == list(range(G3.n_elements))


def test_faces_2d() -> None:
    assert Face("xmin").nodes(G2).size == 4
    assert Face("zmax").nodes(G2).size == 5
    assert _nodes("zmin & xmax", G2) == {4}
    assert _nodes("zmax & xmin", G2) == {3 * 5}


# --- planes, boxes, predicates ------------------------------------------------------------------------


def test_plane_and_box_selection() -> None:
    assert Plane("x", 2.0).nodes(G3).size == 4 * 3
    assert Plane("z", 0.5).nodes(G3).size == 5 * 4  # the mid plane (nz = 2, hz = 0.5)
    assert Plane("x", 2.4).nodes(G3).size == 0  # between node planes
    assert _nodes("plane(x=2)") == set(Plane("x", 2.0).nodes(G3).tolist())
    assert _nodes("plane(z=1) ") == _nodes("zmax")
    # box on element centres: x centres 0.5, 1.5 | all y | z centre 0.25
    elems = parse_selector("box(0:2, 0:6, 0:0.5)").elements(G3)
    assert elems.tolist() == sorted(i + 4 * j for i in (0, 1) for j in (0, 1, 2))
    # bounds are inclusive (within round-off) and may be written in either order
    assert _nodes("box(2:0, 0:6, 0:1)") == _nodes("box(0:2, 0:6, 0:1)")
    assert len(_nodes("box(0:2, 0:6, 0:1)")) == 3 * 4 * 3
    assert Box((0.0, 0.0, 0.0), (2.0 - 1e-9, 6.0, 1.0)).nodes(G3).size == 3 * 4 * 3


def test_predicate_and_operators_compose() -> None:
    right = Predicate(lambda p: p[:, 0] > 2.5, "right")
    sel = right & Face("zmin")
    assert str(sel) == "(right & zmin)"
    assert sel.nodes(G3).size == 2 * 4  # x in {3, 4}, 4 y-positions
    assert (~right | Everywhere()).nodes(G3).size == G3.n_nodes
    assert (~Everywhere()).nodes(G3).size == 0


# --- grammar ------------------------------------------------------------------------------------------


def test_and_binds_tighter_than_or() -> None:
    expr = parse_selector("xmin | ymin & zmin")
    assert str(expr) == "(xmin | (ymin & zmin))"
    explicit = Face("xmin") | (Face("ymin") & Face("zmin"))
    assert set(expr.nodes(G3)) == set(explicit.nodes(G3))
    assert len(_nodes("xmin | ymin & zmin")) == 12 + 5 - 1
    assert _nodes("ymin & zmin | xmin") == _nodes("xmin | ymin & zmin")
    assert len(_nodes("(xmin | ymin) & zmin")) == 4 + 5 - 1


def test_not_binds_tightest_and_parentheses_group() -> None:
    assert str(parse_selector("~xmin & zmin")) == "(~xmin & zmin)"
    assert len(_nodes("~xmin & zmin")) == 20 - 4
    assert len(_nodes("~(xmin & zmin)")) == G3.n_nodes - 4
    assert _nodes("~~xmin") == _nodes("xmin")
    assert _nodes("((xmin))") == _nodes("xmin")
    assert _nodes("xmin&zmin|xmax&zmin") == _nodes("(xmin | xmax) & zmin")  # whitespace is optional
    assert str(parse_selector("  all  ")) == "all"


def test_left_associativity() -> None:
    assert str(parse_selector("xmin | xmax | zmin")) == "((xmin | xmax) | zmin)"
    assert str(parse_selector("xmin & xmax & zmin")) == "((xmin & xmax) & zmin)"


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("", r"must be a selector expression"),
        ("   ", r"must be a selector expression"),
        (None, r"must be a selector expression"),
        ("foo", r"cannot read 'foo'"),
        ("xmin & wmax", r"cannot read ' ?wmax'"),
        ("xmin &", r"ends too early"),
        ("~", r"ends too early"),
        ("(xmin | zmin", r"missing '\)'"),
        ("xmin zmin", r"unexpected 'zmin'"),
        ("xmin )", r"unexpected '\)'"),
        ("& xmin", r"unexpected '&'"),
        ("plane(x)", r"write a plane as plane\(x=12.5\)"),
        ("plane(q=1)", r"write a plane"),
        ("box(0:1, a:b, 0:1)", r"write a box as box\(x0:x1, y0:y1, z0:z1\)"),
        ("box(0:1:2, 0:1, 0:1)", r"write a box"),
        ("box(0:1, 0:1", r"cannot read"),
    ],
)
def test_bad_expressions_raise_fem_error_naming_the_field(text: str, pattern: str) -> None:
    with pytest.raises(FemError, match=pattern) as info:
        parse_selector(text, field="loads[0].where")
    assert str(info.value).startswith("loads[0].where")


@pytest.mark.parametrize("text", ["plane(x=1e)", "plane(x=1.2.3)", "plane(x=--)"])
def test_malformed_plane_value_raises_fem_error(text: str) -> None:
    with pytest.raises(FemError, match=r"loads\[0\].where.*plane"):
        parse_selector(text, field="loads[0].where")


def test_wrong_dimension_box_and_unknown_2d_faces() -> None:
    with pytest.raises(FemError, match=r"needs 3 ranges for a 3D grid"):
        parse_selector("box(0:1, 0:1)").nodes(G3)
    for face in ("ymin", "ymax"):
        with pytest.raises(FemError, match=rf"unknown face '{face}' for a 2D grid; faces are \['xmin', 'xmax'"):
            parse_selector(face).nodes(G2)
        with pytest.raises(FemError, match="zmax"):  # the message lists the valid faces
            Face(face).elements(G2)
    with pytest.raises(FemError, match=r"unknown face 'top'"):
        Face("top").nodes(G3)
    with pytest.raises(FemError, match=r"axis 'y' is not an axis of a 2D grid"):
        Plane("y", 1.0).nodes(G2)


# --- the numbering convention, locked on asymmetric grids -----------------------------------------------


def test_numbering_convention_3d() -> None:
    nx, ny, nz = 3, 2, 4
    h = (0.5, 1.25, 2.0)
    origin = (1.0, -2.0, 3.0)
    g = Grid((nx, ny, nz), h, origin)
    g0 = Grid((nx, ny, nz), h)
    assert g.n_nodes == 4 * 3 * 5 and g.n_dofs == 3 * g.n_nodes and g.lengths == (1.5, 2.5, 8.0)
    for i, j, k in itertools.product(range(nx + 1), range(ny + 1), range(nz + 1)):
        n = i + (nx + 1) * (j + (ny + 1) * k)
        assert int(g.node_index(i, j, k)) == n
        np.testing.assert_allclose(g0.node_coords[n], (i * h[0], j * h[1], k * h[2]), rtol=0, atol=1e-15)
        np.testing.assert_allclose(g.node_coords[n], np.add(origin, (i * h[0], j * h[1], k * h[2])), atol=1e-15)
    for i, j, k in itertools.product(range(nx), range(ny), range(nz)):
        e = i + nx * (j + ny * k)
        centre = ((i + 0.5) * h[0], (j + 0.5) * h[1], (k + 0.5) * h[2])
        np.testing.assert_allclose(g0.element_centres[e], centre, rtol=0, atol=1e-15)
        np.testing.assert_allclose(g.element_centres[e], np.add(origin, centre), rtol=0, atol=1e-15)
        corner = [(i, j, k), (i + 1, j, k), (i + 1, j + 1, k), (i, j + 1, k),
                  (i, j, k + 1), (i + 1, j, k + 1), (i + 1, j + 1, k + 1), (i, j + 1, k + 1)]
        nodes = [a + (nx + 1) * (b + (ny + 1) * c) for a, b, c in corner]
        assert g.element_nodes[e].tolist() == nodes
        assert g.element_dofs[e].tolist() == [3 * n + c for n in nodes for c in range(3)]
    # element fields: x-fastest, shape (nx, ny, nz)
    field = np.zeros((nx, ny, nz))
    field[2, 1, 3] = 7.0
    flat = g.to_flat(field)
    assert np.nonzero(flat)[0].tolist() == [2 + nx * (1 + ny * 3)]
    np.testing.assert_array_equal(g.to_field(flat), field)
    # a selector agrees with the numbering: the box around the centre of element (2, 1, 3)
    c = g.element_centres[2 + nx * (1 + ny * 3)]
    assert Box(tuple(c - 0.1), tuple(c + 0.1)).elements(g).tolist() == [2 + nx * (1 + ny * 3)]
    assert Face("xmax").nodes(g).tolist() == sorted(nx + (nx + 1) * (j + (ny + 1) * k)
                                                     for j in range(ny + 1) for k in range(nz + 1))
    with pytest.raises(FemError, match="element field has shape"):
        g.to_flat(np.zeros((nz, ny, nx)))


def test_numbering_convention_2d() -> None:
    nx, nz = 3, 2
    h = (0.5, 2.0)
    g = Grid((nx, nz), h)
    assert g.axes == ("x", "z") and g.n_dofs == 2 * 4 * 3
    for i, k in itertools.product(range(nx + 1), range(nz + 1)):
        n = i + (nx + 1) * k
        assert int(g.node_index(i, k)) == n
        np.testing.assert_allclose(g.node_coords[n], (i * h[0], k * h[1]))
    for i, k in itertools.product(range(nx), range(nz)):
        e = i + nx * k
        np.testing.assert_allclose(g.element_centres[e], ((i + 0.5) * h[0], (k + 0.5) * h[1]))
        nodes = [i + (nx + 1) * k, i + 1 + (nx + 1) * k, i + 1 + (nx + 1) * (k + 1), i + (nx + 1) * (k + 1)]
        assert g.element_nodes[e].tolist() == nodes
        assert g.element_dofs[e].tolist() == [2 * n + c for n in nodes for c in range(2)]
    assert Face("zmax").nodes(g).tolist() == [(nx + 1) * nz + i for i in range(nx + 1)]
