"""The test objects and grasp poses of the lab: :mod:`fem.grasp.objects`, under the lab's name."""

from fem.grasp.objects import GraspObject, approach_height, make_object, pose_transform

__all__ = ["GraspObject", "approach_height", "make_object", "pose_transform"]
