"""Voxel surfaces that stay 2-manifold in files: parts touching along an edge or at a corner taken apart.

:func:`voxel_surface` gives the boundary of a voxel solid, two triangles per
face between a solid and an empty voxel, outward-wound. Where two voxels touch
only along an edge (two empty voxels beside them) four of its triangles meet
at that edge; where they touch only at a corner, two cones share a vertex.
Formats without topology (STL) and readers that merge coincident vertices
(trimesh, slicers) see such an edge in four triangles or such a vertex
pinched. :func:`separate_sheets` gives every sheet of the surface its own
positions, by one rule for every contact (diagonal contacts are apart, as with
6-connected voxels):

1. vertices are merged by position; at an edge in four triangles each
   triangle is paired with the one that bounds the same voxel, and every fan
   of triangles around a point becomes one vertex (a touching edge whose ends
   stay one vertex becomes two edges, each with its own midpoint);
2. every vertex sharing its position with another moves ``gap`` voxels along
   its outward normal (the volume gradient): into its own voxels where voxels
   touch (a retreat), out of its hole where two holes touch at a corner. The
   triangles of the copies of one point are checked not to meet (separating
   axes), other ways out are tried where they would;
3. the volume those moves took (or gave) is given back exactly through a new
   vertex at the centroid of each triangle around a moved vertex, pushed along
   the triangle's normal by one common distance per body. The volume is affine
   in each new vertex and no two of them share a triangle, so each body keeps
   its voxels' volume up to rounding.

The result is watertight with every edge in exactly two triangles, every
vertex one fan, consistent outward winding, the voxels' volume, and the Euler
characteristic ``2 * chi`` of the voxel solid with diagonal contacts apart.
Vertices move by at most a few ``gap`` (1e-3 voxels by default: far below
print resolution, far above float32 rounding of coordinates in mm), and only
in the triangles at a contact; elsewhere every vertex is a lattice point.
Positions are in voxel index units.
"""

from __future__ import annotations

import itertools

import numpy as np

__all__ = ["SHEET_GAP", "separate_sheets", "triangles_intersect", "voxel_surface"]

#: How far (voxel edge lengths) a vertex copy moves off a shared edge or corner.
SHEET_GAP = 1e-3
#: Positions are compared to 2**-30 voxels (lattice points are exact).
_SCALE = float(2**30)
#: Triangle pairs per batch of the separating-axis test (memory ~ 400 bytes a pair).
_BATCH = 50_000


def separate_sheets(
    vertices: np.ndarray, faces: np.ndarray, gap: float = SHEET_GAP
) -> tuple[np.ndarray, np.ndarray]:
    """Give every sheet of a closed voxel surface its own vertex positions, keeping the volume.

    Parameters
    ----------
    vertices : ndarray, shape (n, 3)
        Positions in voxel index units, as :func:`voxel_surface` gives them.
    faces : ndarray of int, shape (m, 3)
        Outward-wound triangles of a closed surface made of voxel faces, meeting
        edge to edge (no vertex inside another triangle's edge).
    gap : float
        Move of each coincident vertex copy, in voxel edge lengths.

    Returns
    -------
    vertices, faces : ndarray
        The same solid with no two vertices at one position (see the module
        docstring).

    Raises
    ------
    RuntimeError
        If the input is not a closed, consistently wound voxel surface, or the
        separated sheets would meet (a bug: please report the occupancy).
    """
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0:
        return v, f
    v, f, first, second = _split_fans(v, f)
    v, f = _split_parallel_edges(v, f, first, second)
    _, position, counts = np.unique(_key(v), axis=0, return_inverse=True, return_counts=True)
    position = position.ravel()
    shared = np.flatnonzero(counts[position] > 1)
    if len(shared) == 0:
        return v, f
    grad = _gradients(v, f)[shared]
    norm = np.linalg.norm(grad, axis=1)
    if np.any(norm < 1e-9):
        raise RuntimeError("a vertex shared by two sheets has no outward direction; please report this occupancy")
    outward = grad / norm[:, None]
    # out of its hole where the sheet's triangles lie ahead (two holes touching at a corner), else into its voxels;
    # along a touching edge the sheets are two voxels' (step 2), so those retreat
    sign = np.where(_faces_ahead(v, f, grad, shared) > 0, 1.0, -1.0)
    sign[_on_touching_edge(f, position)[shared]] = -1.0
    moved = v.copy()
    moved[shared] += gap * sign[:, None] * outward
    group = position[shared]
    for _ in range(2):
        out_v, out_f = _restore_volume(v, moved, f, shared)
        bad = _groups_meeting(out_v, out_f, shared, group)
        if len(bad) == 0:
            break
        for g in bad:  # rare: try the other ways out for the copies of that point
            members = np.flatnonzero(group == g)
            for signs in itertools.product((1.0, -1.0), repeat=len(members)):
                moved[shared[members]] = v[shared[members]] + gap * np.asarray(signs)[:, None] * outward[members]
                if len(_groups_meeting(moved, f, shared[members], group[members])) == 0:
                    break
            else:
                raise RuntimeError("sheets of the surface touching at one point could not be separated; "
                                   "please report this occupancy")
    else:
        raise RuntimeError("separated sheets of the surface meet; please report this occupancy")
    if len(np.unique(out_v[shared], axis=0)) != len(shared):
        raise RuntimeError("two sheets of the surface kept one vertex position; please report this occupancy")
    return out_v, out_f


def voxel_surface(occupied: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The boundary of a voxel solid: two triangles per face between a solid and an empty voxel.

    Parameters
    ----------
    occupied : ndarray of bool, shape (nx, ny, nz)
        Solid voxels; voxel ``(i, j, k)`` is ``[i, i+1) x [j, j+1) x [k, k+1)``.

    Returns
    -------
    vertices : ndarray, shape (n, 3)
        Lattice points (voxel index units), each once.
    faces : ndarray of int, shape (m, 3)
        Outward-wound triangles. Where voxels touch only along an edge or at a
        corner several triangles meet there; :func:`separate_sheets` takes
        them apart.
    """
    occ = np.pad(np.asarray(occupied, dtype=bool), 1)
    quads = []
    for a in range(3):
        b, c = (a + 1) % 3, (a + 2) % 3  # e_b x e_c = e_a
        for step in (1, -1):
            there = np.roll(occ, -step, axis=a)
            cells = np.argwhere(occ & ~there)
            if len(cells) == 0:
                continue
            base = cells.copy()
            if step == 1:
                base[:, a] += 1
            ring = [np.zeros(3, dtype=np.int64) for _ in range(4)]
            ring[1][b] = ring[2][b] = ring[2][c] = ring[3][c] = 1
            corners = np.stack([base + r for r in (ring if step == 1 else ring[::-1])], axis=1)
            quads.append(corners)
    corners = np.concatenate(quads) - 1  # undo the padding
    points, index = np.unique(corners.reshape(-1, 3), axis=0, return_inverse=True)
    q = index.reshape(-1, 4)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return points.astype(float), faces


def triangles_intersect(t1: np.ndarray, t2: np.ndarray, tol: float = 1e-12) -> np.ndarray:
    """Whether triangles ``t1[i]`` and ``t2[i]`` (shape (n, 3, 3)) meet, by separating axes.

    Two triangles are disjoint if and only if their projections onto one of the
    candidate axes are: both normals, the nine cross products of their edges
    and, for coplanar pairs, the six in-plane edge normals. Touching counts as
    meeting.
    """
    t1, t2 = np.asarray(t1, dtype=float), np.asarray(t2, dtype=float)
    e1 = np.roll(t1, -1, axis=1) - t1
    e2 = np.roll(t2, -1, axis=1) - t2
    n1 = np.cross(e1[:, 0], e1[:, 1])
    n2 = np.cross(e2[:, 0], e2[:, 1])
    meet = np.ones(len(t1), dtype=bool)
    stages = (  # cheap axes first: most pairs are apart along a normal
        lambda k: np.stack([n1[k], n2[k]], axis=1),
        lambda k: np.cross(e1[k][:, :, None], e2[k][:, None, :]).reshape(-1, 9, 3),
        lambda k: np.concatenate([np.cross(n1[k][:, None], e1[k]), np.cross(n1[k][:, None], e2[k])], axis=1),
    )
    for axes_of in stages:
        k = np.flatnonzero(meet)
        if len(k) == 0:
            break
        axes = axes_of(k)
        p1 = axes @ t1[k].transpose(0, 2, 1)
        p2 = axes @ t2[k].transpose(0, 2, 1)
        margin = tol * (1.0 + np.linalg.norm(axes, axis=2))
        apart = (p1.max(axis=2) < p2.min(axis=2) - margin) | (p2.max(axis=2) < p1.min(axis=2) - margin)
        meet[k[apart.any(axis=1)]] = False
    return meet


# --- topology ----------------------------------------------------------------------
def _key(v: np.ndarray) -> np.ndarray:
    return np.round(v * _SCALE).astype(np.int64)


def _fan_from_centroids(v: np.ndarray, f: np.ndarray, inserts: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Replace each triangle with points inserted on its edges (``3 * face + corner -> vertices``) by a fan."""
    split = sorted({slot // 3 for slot in inserts})
    new_faces = []
    for n, face in enumerate(split):
        ring: list[int] = []
        for c in range(3):
            ring.append(int(f[face, c]))
            ring += [int(i) for i in inserts.get(3 * face + c, ())]
        centre = len(v) + n
        new_faces += [(ring[i], ring[(i + 1) % len(ring)], centre) for i in range(len(ring))]
    centres = v[f[split]].mean(axis=1)
    kept = np.delete(f, split, axis=0)
    return np.concatenate([v, centres]), np.concatenate([kept, np.asarray(new_faces, dtype=np.int64)])


def _split_fans(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Merge vertices by position, pair the triangles at each edge, one vertex per fan around a point.

    Returns the vertices and faces, and the paired edge slots (``3 * face +
    corner`` of the edge from that corner to the next): ``first[k]`` and
    ``second[k]`` are the two triangles of one edge.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    point, rep = _points(v)
    pos = v[rep]  # one position per merged point
    f = point[f]
    nf = len(f)
    start, end = f.ravel(), np.roll(f, -1, axis=1).ravel()
    opposite = np.roll(f, -2, axis=1).ravel()
    key = np.sort(np.stack([start, end], axis=1), axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    ks = key[order]
    bounds = np.concatenate([[0], np.flatnonzero(np.any(ks[1:] != ks[:-1], axis=1)) + 1, [len(order)]])
    size = np.diff(bounds)
    if np.any((size != 2) & (size != 4)):
        raise RuntimeError("surface has an edge in an odd number of triangles; please report this occupancy")
    two = bounds[:-1][size == 2]
    first, second = [order[two]], [order[two + 1]]
    four = bounds[:-1][size == 4]
    if len(four):  # the triangles of one voxel lie on the same side of the edge in both planes
        e = order[four[:, None] + np.arange(4)]
        axis = np.argmax(np.abs(pos[end[e[:, 0]]] - pos[start[e[:, 0]]]), axis=1)
        third = pos[opposite[e]] - pos[start[e]]
        tri = f[e // 3]
        normal = np.cross(pos[tri[..., 1]] - pos[tri[..., 0]], pos[tri[..., 2]] - pos[tri[..., 0]])
        side = np.sign(np.sign(third) - np.sign(normal)).astype(np.int64)
        side[np.arange(len(e)), :, axis] = 0
        code = side @ np.array([1, 3, 9])
        match = code[:, :, None] == code[:, None, :]
        match[:, np.arange(4), np.arange(4)] = False
        if np.any(match.sum(axis=2) != 1):
            raise RuntimeError("triangles at a touching edge bound no common voxel; please report this occupancy")
        mate = np.argmax(match, axis=2)
        lead = np.arange(4)[None, :] < mate
        first.append(e[lead])
        second.append(np.take_along_axis(e, mate, axis=1)[lead])
    first, second = np.concatenate(first), np.concatenate(second)
    if np.any(start[first] != end[second]) or np.any(end[first] != start[second]):
        raise RuntimeError("surface is not consistently wound; please report this occupancy")
    # the corner of a point in one triangle of an edge is the same fan as its corner in the other triangle
    corner_of_start, corner_of_end = np.arange(3 * nf), np.roll(np.arange(3 * nf).reshape(nf, 3), -1, axis=1).ravel()
    rows = np.concatenate([corner_of_start[first], corner_of_end[first]])
    cols = np.concatenate([corner_of_end[second], corner_of_start[second]])
    graph = coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(3 * nf, 3 * nf))
    _, fan = connected_components(graph, directed=False)
    fans, vertex = np.unique(fan, return_inverse=True)
    vertex = vertex.ravel()
    owner = np.empty(len(fans), dtype=np.int64)
    owner[vertex] = f.ravel()
    return pos[owner], vertex.reshape(nf, 3), first, second


def _points(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merged point of each vertex, and one vertex of each point."""
    _, rep, point = np.unique(_key(v), axis=0, return_index=True, return_inverse=True)
    return point.ravel(), rep


def _split_parallel_edges(
    v: np.ndarray, f: np.ndarray, first: np.ndarray, second: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Give two edges between the same two vertices (a touching edge whose ends are one fan each) a midpoint each."""
    start, end = f.ravel(), np.roll(f, -1, axis=1).ravel()
    key = np.sort(np.stack([start[first], end[first]], axis=1), axis=1)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    parallel = np.flatnonzero(counts[inv.ravel()] > 1)
    if len(parallel) == 0:
        return v, f
    mid = len(v) + np.arange(len(parallel))
    v = np.concatenate([v, (v[start[first[parallel]]] + v[end[first[parallel]]]) / 2.0])
    inserts: dict[int, np.ndarray] = {}
    for m, k in zip(mid, parallel, strict=True):
        inserts[int(first[k])] = inserts[int(second[k])] = np.array([m])
    return _fan_from_centroids(v, f, inserts)


# --- geometry ----------------------------------------------------------------------
def _corners(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per face corner: the vertex, its position and the next two positions in winding order."""
    vert = f.ravel()
    p = v[vert]
    b = v[np.roll(f, -1, axis=1).ravel()]
    c = v[np.roll(f, -2, axis=1).ravel()]
    return vert, p, b, c


def _gradients(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Gradient of the enclosed volume with respect to each vertex (exact: the volume is affine in one vertex)."""
    vert, p, b, c = _corners(v, f)
    grad = np.zeros_like(v)
    np.add.at(grad, vert, np.cross(b - p, c - p) / 6.0)
    return grad


def _faces_ahead(v: np.ndarray, f: np.ndarray, grad: np.ndarray, which: np.ndarray) -> np.ndarray:
    """Per vertex in ``which``: area-weighted offset of its triangles' centroids along its outward ``grad``."""
    vert, p, b, c = _corners(v, f)
    index = np.full(len(v), -1)
    index[which] = np.arange(len(which))
    keep = index[vert] >= 0
    area = np.linalg.norm(np.cross(b - p, c - p), axis=1)[keep]
    offset = np.einsum("ij,ij->i", (p + b + c)[keep] / 3.0 - p[keep], grad[index[vert[keep]]])
    return np.bincount(index[vert[keep]], area * offset, minlength=len(which))


def _on_touching_edge(f: np.ndarray, position: np.ndarray) -> np.ndarray:
    """Per vertex: whether one of its edges lies where another edge lies (voxels touching along it)."""
    start, end = f.ravel(), np.roll(f, -1, axis=1).ravel()
    edges = np.unique(np.stack([np.minimum(start, end), np.maximum(start, end)], axis=1), axis=0)
    _, inv, counts = np.unique(np.sort(position[edges], axis=1), axis=0, return_inverse=True, return_counts=True)
    out = np.zeros(len(position), dtype=bool)
    out[edges[counts[inv.ravel()] > 1].ravel()] = True
    return out


def _groups_meeting(v: np.ndarray, f: np.ndarray, copies: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Groups (``group[i]`` of vertex ``copies[i]``) in which triangles of two copies meet.

    Pairs of triangles sharing a vertex are left out (they meet there by
    construction).
    """
    label = np.full(len(v), -1)
    label[copies] = group
    vert = f.ravel()
    rows = np.flatnonzero(label[vert] >= 0)
    owner, face, grp = vert[rows], rows // 3, label[vert[rows]]
    order = np.argsort(grp, kind="stable")
    owner, face, grp = owner[order], face[order], grp[order]
    end = np.searchsorted(grp, grp, "right")
    counts = end - np.arange(len(grp)) - 1
    i = np.repeat(np.arange(len(grp)), counts)
    j = i + 1 + np.arange(len(i)) - np.repeat(np.cumsum(counts) - counts, counts)
    keep = owner[i] != owner[j]
    i, j = i[keep], j[keep]
    fa, fb = f[face[i]], f[face[j]]
    keep = ~(fa[:, :, None] == fb[:, None, :]).any(axis=(1, 2))
    i, j = i[keep], j[keep]
    tri = v[f]
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    keep = np.all((lo[face[i]] <= hi[face[j]]) & (lo[face[j]] <= hi[face[i]]), axis=1)  # boxes overlap
    i, j = i[keep], j[keep]
    hit = np.zeros(len(i), dtype=bool)
    for s in range(0, len(i), _BATCH):
        sl = slice(s, s + _BATCH)
        hit[sl] = triangles_intersect(v[f[face[i[sl]]]], v[f[face[j[sl]]]])
    return np.unique(grp[i[hit]])


def _restore_volume(
    start: np.ndarray, moved: np.ndarray, f: np.ndarray, shared: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Give each body back its volume through new vertices at the centroids of the triangles at moved vertices."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(start)
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    graph = coo_matrix((np.ones(len(edges), dtype=np.int8), (edges[:, 0], edges[:, 1])), shape=(n, n))
    _, body = connected_components(graph, directed=False)

    def volumes(v: np.ndarray) -> np.ndarray:
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        return np.bincount(body[f[:, 0]], np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0, minlength=body.max() + 1)

    error = volumes(moved) - volumes(start)
    is_shared = np.zeros(n, dtype=bool)
    is_shared[shared] = True
    tri = np.flatnonzero(is_shared[f].any(axis=1))
    corners = moved[f[tri]]
    area_vec = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]) / 2.0
    area = np.linalg.norm(area_vec, axis=1)
    keep = area > 1e-9
    tri, corners, area_vec, area = tri[keep], corners[keep], area_vec[keep], area[keep]
    tri_body = body[f[tri, 0]]
    total = np.bincount(tri_body, area, minlength=len(error))
    push = -3.0 * error[tri_body] / total[tri_body]  # gain of one centroid: push * area / 3
    centre = corners.mean(axis=1) + push[:, None] * area_vec / area[:, None]
    new = n + np.arange(len(tri))
    a, b, c = f[tri, 0], f[tri, 1], f[tri, 2]
    faces = np.concatenate([np.delete(f, tri, axis=0),
                            np.stack([a, b, new], 1), np.stack([b, c, new], 1), np.stack([c, a, new], 1)])
    return np.concatenate([moved, centre]), faces
