"""Rigid test objects as signed distance functions, grasp poses as rigid transforms, the approach.

The geometry of a grasp that the virtual lab (:mod:`loop.lab.virtual`) and the
surrogate's contact features (:mod:`surrogate.contact`) share; it lives here,
below both, so that neither imports the other.

Objects (docs/method.md, section 14): a sphere of radius 18.5 mm, a cube of side
18.5 mm (faces along the world axes) and a coin of radius 28.65 mm lying flat
(its thickness is not in the paper: :attr:`VirtualLabConfig.coin_thickness_mm`).
``plate`` (a half-space below a flat face) serves the contact patch test.

For a point ``p`` of the gripper frame and an object placed with centre ``c``
and orientation ``Q`` (object axes in the gripper frame), with local
coordinates ``q = Q^T (p - c)``:

* sphere: ``phi = |q| - R``;
* box with half sides ``b``: ``d = |q| - b``, ``phi = |max(d, 0)| + min(max_i d_i, 0)``;
* coin (capped cylinder, axis local z): the box formula in ``(sqrt(qx^2 + qy^2), qz)``
  with half sizes ``(R, t/2)``;
* plate: ``phi = q_z``.

``grad phi`` is the unit outward normal of the nearest surface point (the
contact normal, from the object to the finger).

Poses: the plan's ``(dx, dy)`` move the end-effector, so in the gripper frame
the object moves by ``(-dx, -dy)``. A rotation ``R = R_x(tx) R_y(ty)`` of the
end-effector about the object's centre leaves the centre in place, turns the
object by ``R^T`` and the world's vertical into ``d = R^T e_z`` (the lift
direction in the gripper frame).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from fem.errors import FemError

__all__ = ["OBJECT_DIMENSIONS", "GraspObject", "approach_height", "clearance_test", "make_object", "pose_transform"]

#: The paper's test objects (docs/method.md, section 14), sizes in mm.
OBJECT_DIMENSIONS: dict[str, dict[str, float]] = {
    "sphere": {"radius_mm": 18.5},
    "cube": {"side_mm": 18.5},
    "coin": {"radius_mm": 28.65},
}

_KINDS = ("sphere", "cube", "coin", "plate")


@dataclass(frozen=True)
class GraspObject:
    """A rigid object. Sizes in mm; unused sizes are 0."""

    kind: str
    radius_mm: float = 0.0
    side_mm: float = 0.0
    thickness_mm: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise FemError(f"object kind {self.kind!r}: choose one of {_KINDS}")
        need = {"sphere": ("radius_mm",), "cube": ("side_mm",), "coin": ("radius_mm", "thickness_mm"),
                "plate": ()}[self.kind]
        for name in need:
            if not getattr(self, name) > 0:
                raise FemError(f"{self.kind}.{name} must be positive, got {getattr(self, name)}")

    @property
    def half_height_mm(self) -> float:
        """Half its extent along its local z (from its centre down to the table)."""
        return {"sphere": self.radius_mm, "cube": 0.5 * self.side_mm, "coin": 0.5 * self.thickness_mm,
                "plate": 0.0}[self.kind]

    @property
    def height_mm(self) -> float:
        return 2.0 * self.half_height_mm

    @property
    def bounding_radius_mm(self) -> float:
        return {"sphere": self.radius_mm, "cube": 0.5 * np.sqrt(3.0) * self.side_mm,
                "coin": float(np.hypot(self.radius_mm, 0.5 * self.thickness_mm)), "plate": np.inf}[self.kind]

    def signed_distance(self, points: np.ndarray, centre: np.ndarray,
                        rotation: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``phi`` (mm, negative inside) and the unit outward normal at ``points`` ``(n, 3)``."""
        Q = np.eye(3) if rotation is None else np.asarray(rotation, dtype=float)
        q = (np.asarray(points, dtype=float) - np.asarray(centre, dtype=float)) @ Q
        if self.kind == "sphere":
            r = np.linalg.norm(q, axis=1)
            safe = np.where(r > 1e-12, r, 1.0)
            n = np.where(r[:, None] > 1e-12, q / safe[:, None], np.array([0.0, 0.0, 1.0]))
            phi = r - self.radius_mm
        elif self.kind == "plate":
            phi = q[:, 2].copy()
            n = np.tile([0.0, 0.0, 1.0], (q.shape[0], 1))
        elif self.kind == "cube":
            phi, n = _box(q, np.full(3, 0.5 * self.side_mm))
        else:
            rad = np.hypot(q[:, 0], q[:, 1])
            phi, n2 = _box(np.stack([rad, q[:, 2]], axis=1), np.array([self.radius_mm, 0.5 * self.thickness_mm]))
            safe = np.where(rad > 1e-12, rad, 1.0)
            ex = np.where(rad > 1e-12, q[:, 0] / safe, 1.0)
            ey = np.where(rad > 1e-12, q[:, 1] / safe, 0.0)
            n = np.stack([n2[:, 0] * ex, n2[:, 0] * ey, n2[:, 1]], axis=1)
        return phi, n @ Q.T


def _box(q: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance and outward normal of an axis-aligned box centred at 0 (any dimension)."""
    a = np.abs(q)
    sgn = np.where(q >= 0, 1.0, -1.0)
    d = a - half
    outside = np.maximum(d, 0.0)
    out_norm = np.linalg.norm(outside, axis=1)
    inside = np.minimum(d.max(axis=1), 0.0)
    phi = out_norm + inside
    n_out = outside / np.where(out_norm > 0, out_norm, 1.0)[:, None]
    n_in = np.zeros_like(q)
    n_in[np.arange(q.shape[0]), np.argmax(d, axis=1)] = 1.0
    n = np.where((out_norm > 0)[:, None], n_out, n_in) * sgn
    return phi, n


def make_object(name: str, coin_thickness_mm: float = 3.0) -> GraspObject:
    """One of the test objects (:data:`OBJECT_DIMENSIONS`) with its dimensions."""
    if name not in OBJECT_DIMENSIONS:
        raise FemError(f"object {name!r}: choose one of {sorted(OBJECT_DIMENSIONS)}")
    dims = OBJECT_DIMENSIONS[name]
    if name == "sphere":
        return GraspObject("sphere", radius_mm=dims["radius_mm"])
    if name == "cube":
        return GraspObject("cube", side_mm=dims["side_mm"])
    return GraspObject("coin", radius_mm=dims["radius_mm"], thickness_mm=coin_thickness_mm)


def _rot(axis: int, deg: float) -> np.ndarray:
    t = np.deg2rad(deg)
    c, s = np.cos(t), np.sin(t)
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


def pose_transform(dx_mm: float, dy_mm: float, tx_deg: float, ty_deg: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Object offset ``(3,)``, object orientation ``Q`` and lift direction ``d`` in the gripper frame."""
    R = _rot(0, tx_deg) @ _rot(1, ty_deg)
    return np.array([-dx_mm, -dy_mm, 0.0]), R.T, R.T @ np.array([0.0, 0.0, 1.0])


def clearance_test(obj: GraspObject, points: np.ndarray, centre_xy: np.ndarray, rotation: np.ndarray,
                   clearance: float) -> Callable[[float], bool]:
    """The test of the approach search: whether the object at height ``z`` keeps clear of every point.

    Parameters
    ----------
    obj : GraspObject
    points : ndarray, shape (n, 3)
        Solid points (mm, gripper frame).
    centre_xy : ndarray, shape (2,)
        The object's centre ``(x, y)`` (mm).
    rotation : ndarray, shape (3, 3)
        The object's orientation ``Q``.
    clearance : float
        The distance (mm) the object keeps from every point.

    Returns
    -------
    callable
        ``clear(z)``: ``min_p phi(p) >= clearance`` with the centre at ``(x, y, z)``. Only the points
        within ``r_b + clearance`` of the centre are evaluated (``r_b`` the bounding radius): every
        object has ``phi(p) >= |q| - r_b``, so no point further away can fail, and the answer is that
        of evaluating every point.
    """
    cx, cy = float(centre_xy[0]), float(centre_xy[1])
    reach2 = (obj.bounding_radius_mm + clearance) ** 2

    def clear(z: float) -> bool:
        centre = np.array([cx, cy, z])
        close = points[np.sum((points - centre) ** 2, axis=1) < reach2]
        if close.shape[0] == 0:
            return True
        phi, _ = obj.signed_distance(close, centre, rotation)
        return bool(phi.min() >= clearance)

    return clear


def approach_height(obj: GraspObject, points: np.ndarray, centre_xy: np.ndarray, rotation: np.ndarray,
                    lift: np.ndarray, clearance: float, step: float, cap: float = np.inf) -> float:
    """Height (mm, gripper z) of the object's centre when the gripper's approach stops.

    The object (centre ``(x, y)`` fixed, orientation ``rotation``, standing on a table normal to
    ``lift`` through its lowest point) rises along the gripper's axis until its surface, or the table,
    comes within ``clearance`` of a solid point, or until it reaches ``cap`` (the grasp point).
    """
    cx, cy = float(centre_xy[0]), float(centre_xy[1])
    h = obj.half_height_mm
    # table: (p - c) . d + h >= clearance for every solid point p, with c = (cx, cy, s)
    table = float(np.min(points @ lift - cx * lift[0] - cy * lift[1] + h - clearance) / lift[2])
    top = min(cap, table)
    horiz = np.hypot(points[:, 0] - cx, points[:, 1] - cy)
    near = points[horiz <= obj.bounding_radius_mm + clearance]
    if near.shape[0] == 0:
        return top
    clear = clearance_test(obj, near, centre_xy, rotation, clearance)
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
