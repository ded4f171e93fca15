"""Sealing check (fem.physics.sealing): does solid separate the vacuum port from the atmosphere?"""

from __future__ import annotations

import numpy as np
import pytest

from fem.errors import FemError
from fem.physics.sealing import check_sealing, face_names

NX, NY, NZ = 6, 4, 5
ATM_3D = ("xmax", "ymin", "ymax", "zmin")  # xmin is the symmetry plane
ATM_2D = ("xmax", "zmin")


def _lid(nx: int = NX, ny: int = NY, nz: int = NZ) -> np.ndarray:
    """A membrane at k = nz-2 plus a rim round the top layer on the atmosphere faces.

    The void pocket above the membrane touches the vacuum face and the
    symmetry face xmin, nothing else.
    """
    solid = np.zeros((nx, ny, nz), dtype=bool)
    solid[:, :, nz - 2] = True
    solid[-1, :, nz - 1] = True  # xmax rim
    solid[:, 0, nz - 1] = True  # ymin rim
    solid[:, -1, nz - 1] = True  # ymax rim
    return solid


def test_face_names() -> None:
    assert face_names(3) == ("xmin", "xmax", "ymin", "ymax", "zmin", "zmax")
    assert face_names(2) == ("xmin", "xmax", "zmin", "zmax")


def test_all_solid_is_sealed() -> None:
    report = check_sealing(np.ones((NX, NY, NZ), dtype=bool), "zmax", ATM_3D)
    assert report.sealed and report.leak_paths == 0 and report.largest_leak_voxels == 0
    assert report.void_components == 0 and not report.leak_mask.any()


def test_all_void_leaks_everywhere() -> None:
    report = check_sealing(np.zeros((NX, NY, NZ), dtype=bool), "zmax", ATM_3D)
    assert not report.sealed
    assert report.leak_paths == 1 and report.largest_leak_voxels == NX * NY * NZ
    assert report.leak_mask.all()


def test_top_layer_membrane_is_sealed_and_one_hole_leaks() -> None:
    solid = np.zeros((NX, NY, NZ), dtype=bool)
    solid[:, :, -1] = True
    assert check_sealing(solid, "zmax", ATM_3D).sealed
    solid[2, 1, -1] = False
    report = check_sealing(solid, "zmax", ATM_3D)
    assert not report.sealed and report.leak_paths == 1
    assert report.largest_leak_voxels == NX * NY * (NZ - 1) + 1
    assert report.leak_mask[2, 1, -1] and not report.leak_mask[2, 2, -1]


def test_membrane_below_vacuum_face_with_rim_is_sealed() -> None:
    report = check_sealing(_lid(), "zmax", ATM_3D, wall_faces="xmin")
    assert report.sealed
    assert report.void_components == 2  # the pocket under the port and the space below


def test_one_hole_in_the_membrane_leaks() -> None:
    solid = _lid()
    solid[2, 2, NZ - 2] = False
    report = check_sealing(solid, "zmax", ATM_3D)
    assert not report.sealed and report.leak_paths == 1
    pocket = (NX - 1) * (NY - 2)
    assert report.largest_leak_voxels == pocket + 1 + NX * NY * (NZ - 2)


def test_gap_only_at_symmetry_face_depends_on_that_face() -> None:
    """The lid has no rim at xmin: a wall there seals, an open face leaks."""
    solid = _lid()
    assert not solid[0, 1:-1, NZ - 1].any()  # the pocket reaches the xmin face
    assert check_sealing(solid, "zmax", ATM_3D, wall_faces=["xmin"]).sealed
    open_x = check_sealing(solid, "zmax", (*ATM_3D, "xmin"))
    assert not open_x.sealed and open_x.leak_paths == 1
    assert open_x.largest_leak_voxels == (NX - 1) * (NY - 2)


def test_gap_through_membrane_at_symmetry_plane_still_leaks() -> None:
    """A mirror plane does not close a gap that runs along it down to the atmosphere."""
    solid = _lid()
    solid[0, 2, NZ - 2] = False
    assert not check_sealing(solid, "zmax", ATM_3D, wall_faces="xmin").sealed


def test_two_separate_leaks_are_counted() -> None:
    solid = np.ones((NX, NY, NZ), dtype=bool)
    solid[1, 1, :] = False  # straight channel, NZ voxels
    solid[4, 2, 1:] = False  # channel from the port ...
    solid[4:, 2, 1] = False  # ... turning out through xmax: NZ - 1 + 1 voxels
    report = check_sealing(solid, "zmax", ATM_3D)
    assert report.leak_paths == 2 and report.void_components == 2
    assert report.largest_leak_voxels == NZ
    assert report.leak_mask.sum() == NZ + NZ


def test_enclosed_void_and_port_pocket_do_not_leak() -> None:
    solid = np.ones((NX, NY, NZ), dtype=bool)
    solid[2:4, 1:3, 1:3] = False  # sealed internal cavity
    solid[2, 2, 4] = False  # blind hole from the port, k = 3 solid below it
    report = check_sealing(solid, "zmax", ATM_3D)
    assert report.sealed and report.void_components == 2


def test_edge_contact_does_not_leak_with_face_connectivity() -> None:
    """Void voxels sharing only an edge are not connected (6-connectivity)."""
    solid = np.ones((NX, NY, NZ), dtype=bool)
    solid[2, 1, NZ - 1] = False  # open to the port
    solid[3, 1, : NZ - 1] = False  # column to zmin, meets the first only along an edge
    assert check_sealing(solid, "zmax", ATM_3D).sealed
    full = check_sealing(solid, "zmax", ATM_3D, connectivity="full")
    assert not full.sealed and full.largest_leak_voxels == NZ


def test_2d_membrane_hole_and_corner_contact() -> None:
    nx, nz = 8, 6
    solid = np.zeros((nx, nz), dtype=bool)
    solid[:, nz - 2] = True
    solid[-1, nz - 1] = True  # rim on xmax; xmin is the symmetry plane
    assert check_sealing(solid, "zmax", ATM_2D, wall_faces="xmin").sealed
    assert not check_sealing(solid, "zmax", ("xmin", "xmax", "zmin")).sealed
    holed = solid.copy()
    holed[3, nz - 2] = False
    report = check_sealing(holed, "zmax", ATM_2D)
    assert not report.sealed and report.largest_leak_voxels == (nx - 1) + 1 + nx * (nz - 2)
    corner = np.ones((nx, nz), dtype=bool)
    corner[3, nz - 1] = False
    corner[4, : nz - 1] = False  # touches the port voxel only at a corner
    assert check_sealing(corner, "zmax", ATM_2D).sealed
    assert not check_sealing(corner, "zmax", ATM_2D, connectivity="full").sealed


def test_integer_occupancy_accepted() -> None:
    assert check_sealing(np.ones((3, 3), dtype=np.int8), "zmax", ATM_2D).sealed


@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        ((np.full((3, 3), 0.7), "zmax", ATM_2D), {}, "threshold the design"),
        ((np.ones((3, 3), bool), "zmax", ("ymin",)), {}, r"\['ymin'\] are not faces of a 2D grid"),
        ((np.ones((3, 3, 3), bool), "zmax", ("zmax",)), {}, "both vacuum and atmosphere"),
        ((np.ones((3, 3, 3), bool), "zmax", ATM_3D), {"wall_faces": "zmin"}, "both atmosphere and wall"),
        ((np.ones((3, 3, 3), bool), (), ATM_3D), {}, "at least one vacuum face"),
        ((np.ones((3, 3, 3), bool), "zmax", ATM_3D), {"connectivity": "edge"}, "'face' or 'full'"),
        ((np.ones(3, bool), "zmax", ATM_2D), {}, "2D or 3D occupancy"),
    ],
)
def test_bad_input_is_refused(args: tuple, kwargs: dict, match: str) -> None:
    with pytest.raises(FemError, match=match):
        check_sealing(*args, **kwargs)
