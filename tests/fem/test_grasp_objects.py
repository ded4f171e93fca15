"""The approach search: its shortcut (only points the bounding sphere can reach are tested) changes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from fem.grasp.objects import approach_height, make_object, pose_transform


def _reference(obj, points, centre_xy, rotation, lift, clearance, step, cap=np.inf) -> float:
    """The search as first written: every point near the axis is tested at every height."""
    cx, cy = float(centre_xy[0]), float(centre_xy[1])
    table = float(np.min(points @ lift - cx * lift[0] - cy * lift[1] + obj.half_height_mm - clearance) / lift[2])
    top = min(cap, table)
    near = points[np.hypot(points[:, 0] - cx, points[:, 1] - cy) <= obj.bounding_radius_mm + clearance]
    if near.shape[0] == 0:
        return top

    def clear(z):
        return bool(obj.signed_distance(near, np.array([cx, cy, z]), rotation)[0].min() >= clearance)

    if clear(top):
        return top
    lo = float(near[:, 2].min()) - obj.bounding_radius_mm - clearance - step
    while lo + step < top and clear(lo + step):
        lo += step
    hi = min(lo + step, top)
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if clear(mid) else (lo, mid)
    return lo


@pytest.mark.parametrize("name", ["sphere", "cube", "coin"])
def test_the_approach_is_that_of_testing_every_point(name):
    rng = np.random.default_rng(4)
    obj = make_object(name)
    # two finger-like slabs beside the axis and a roof: the object rises between them until it meets one
    fingers = np.concatenate([rng.uniform([-30, -20, 0], [-12, 20, 80], (600, 3)),
                              rng.uniform([14, -20, 10], [30, 20, 80], (600, 3)),
                              rng.uniform([-30, -20, 70], [30, 20, 80], (300, 3))])
    for pose in [(0, 0, 0, 0), (4, -3, 0, 0), (0, 0, 20, -10), (-6, 2, 10, 30)]:
        offset, rotation, lift = pose_transform(*pose)
        for cap in (np.inf, 20.0):
            args = (obj, fingers, offset[:2], rotation, lift, 0.5, 1.0, cap)
            assert approach_height(*args) == _reference(*args)
    centred = approach_height(obj, fingers, np.zeros(2), np.eye(3), np.array([0, 0, 1.0]), 0.5, 1.0)
    assert obj.signed_distance(fingers, np.array([0.0, 0.0, centred]))[0].min() >= 0.5  # it stops clear
