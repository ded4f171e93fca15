"""The approach search: its shortcut (only points the bounding sphere can reach are tested) changes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from fem.grasp.objects import approach_height, clearance_test, make_object, pose_transform

CLEARANCE_MM = 0.5
POSES = [(0, 0, 0, 0), (4, -3, 0, 0), (0, 0, 20, -10), (-6, 2, 10, 30)]


def _fingers(rng: np.random.Generator) -> np.ndarray:
    """Two finger-like slabs beside the axis and a roof: an object rising between them meets one."""
    return np.concatenate([rng.uniform([-30, -20, 0], [-12, 20, 80], (600, 3)),
                           rng.uniform([14, -20, 10], [30, 20, 80], (600, 3)),
                           rng.uniform([-30, -20, 70], [30, 20, 80], (300, 3))])


def _gap(obj, points, offset, rotation, z) -> float:
    """The least signed distance of every point to the object centred at ``(offset_x, offset_y, z)``."""
    return float(obj.signed_distance(points, np.array([offset[0], offset[1], z]), rotation)[0].min())


@pytest.mark.parametrize("name", ["sphere", "cube", "coin"])
def test_the_clearance_test_is_that_of_testing_every_point(name):
    obj = make_object(name)
    fingers = _fingers(np.random.default_rng(4))
    answers = set()
    for pose in POSES:
        offset, rotation, lift = pose_transform(*pose)
        clear = clearance_test(obj, fingers, offset[:2], rotation, CLEARANCE_MM)
        stop = approach_height(obj, fingers, offset[:2], rotation, lift, CLEARANCE_MM, 1.0)
        # a scan through the fingers, and the heights about the stop that the search bisects between
        for z in np.concatenate([np.linspace(-40.0, 100.0, 561), stop + np.array([-1e-6, 0.0, 1e-8, 1e-6])]):
            every_point = _gap(obj, fingers, offset, rotation, z) >= CLEARANCE_MM
            assert clear(z) == every_point, (pose, z)
            answers.add(every_point)
    assert answers == {True, False}  # the scan meets both answers: the comparison is not vacuous


@pytest.mark.parametrize("name", ["sphere", "cube", "coin"])
@pytest.mark.parametrize("cap", [np.inf, 0.0, -20.0])
def test_the_approach_stops_clear_at_the_first_contact(name, cap):
    obj = make_object(name)
    fingers = _fingers(np.random.default_rng(4))
    for pose in POSES:
        offset, rotation, lift = pose_transform(*pose)
        z = approach_height(obj, fingers, offset[:2], rotation, lift, CLEARANCE_MM, 1.0, cap)
        # the table (normal to the lift, through the object's lowest point) keeps the clearance from the
        # lowest finger point along the lift
        low = np.min((fingers - [offset[0], offset[1], 0.0]) @ lift)
        top = min(cap, (low + obj.half_height_mm - CLEARANCE_MM) / lift[2])
        assert z <= top + 1e-12 and _gap(obj, fingers, offset, rotation, z) >= CLEARANCE_MM  # it stops clear
        # at the grasp point, at the table, or where a micrometre higher a finger comes too close
        assert np.isclose(z, top, rtol=0.0, atol=1e-9) or _gap(obj, fingers, offset, rotation, z + 1e-6) < CLEARANCE_MM
