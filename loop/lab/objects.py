"""The test objects and grasp poses of the lab: :mod:`fem.geometry.grasp_objects`, under the lab's name."""

from fem.geometry.grasp_objects import GraspObject, approach_height, make_object, pose_transform

__all__ = ["GraspObject", "approach_height", "make_object", "pose_transform"]
