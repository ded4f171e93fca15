"""Contact features: the actuated gripper met with the object of each grasp.

For a grasp of object :math:`O` at pose :math:`(d_x, d_y, t_x, t_y)` and a
design's actuated surface (:class:`surrogate.response.ActuatedSurface`: nodes
:math:`x_i`, collapsed-state displacements :math:`u_i`, areas :math:`A_i`), the
object is placed as the lab places it (:func:`fem.grasp.objects.approach_height`:
raised into the undeformed gripper at the centre pose until within
:data:`CLEARANCE_MM` of the solid, at any other pose approached along the
gripper's axis to that height plus the offset and rotation, stopping early on
a finger). With :math:`\\phi` its signed distance (negative inside), outward
normal :math:`n`, lift direction :math:`d`, margin :math:`m` (:data:`MARGIN_MM`),
:math:`y_i = x_i + u_i` and the penetration :math:`p_i = \\max(0, m - \\phi(y_i))`:

=============================  ===========================================================
``approach_shortfall_mm``      :math:`h_0 - h`, how far short of the centre height the approach stops
``near_nodes``                 :math:`\\#\\{i : \\phi(x_i) < m\\}` (undeformed)
``near_area_mm2``              :math:`\\sum_{\\phi(x_i) < m} A_i`
``actuated_min_gap_mm``        :math:`\\min_i \\phi(y_i)`
``interference_mm3``           :math:`\\sum_i A_i p_i`
``lateral_interference_mm3``   :math:`\\sum_i A_i p_i \\, \\lVert n_i - (n_i \\cdot d) d \\rVert_1`
``top_interference_mm3``      :math:`\\sum_{n_i \\cdot d > 0} A_i p_i`, fingers on the gripper's side of the object
                               (pressing it out of the gripper)
``closing_mm3``                :math:`\\sum_{\\phi(x_i) < m} A_i (\\phi(x_i) - \\phi(y_i))`
``actuated_contact_area_mm2``  :math:`\\sum_{\\phi(y_i) < m} A_i`
``pullout<f>_interference_mm3``  the same sum with the object pulled out by :math:`f` of its travel
                               (:data:`TRAVEL_FRACTION` of its height), for :math:`f` in 25, 50, 100 %
``pullout<f>_blocking_mm3``    ... over nodes whose normal opposes the lift, :math:`n_i \\cdot d < 0`
                               (fingers beyond the object's equator, in the way of the pull-out)
``pullout<f>_nodes``           ... the number of penetrating nodes
``normal_force_N``             :math:`\\sum_i f_i`, :math:`f_i = p_i / (c_i + 1 / (k_n A_i))`: each node a spring
                               of its patch's compliance :math:`c_i` in series with the contact penalty
                               :math:`k_n A_i` (:data:`CONTACT_STIFFNESS`), pressed in by :math:`p_i`
``blocking_force_N``           :math:`\\sum_{n_i \\cdot d < 0} f_i`
``lateral_force_N``            :math:`\\sum_i f_i \\sqrt{1 - (n_i \\cdot d)^2}`
``median_compliance_mm_per_N``  the median :math:`c_i` of the surface (the design's softness)
``pullout<f>_force_N``,        :math:`\\sum f_i` and :math:`\\sum_{n_i \\cdot d < 0} f_i` with the object pulled out
``pullout<f>_blocking_force_N``  by :math:`f` = 25 and 50 % of its travel
=============================  ===========================================================

The spring sums are the normal forces of a contact in which the nodes do not
push each other (no coupling through the structure) and the object does not
move: the lab's contact solve without its coupling, its mount, friction or
pull-out.

Every feature enters the models as :math:`\\operatorname{sign}(v) \\log(1 + |v|)`
(areas, volumes and forces span orders of magnitude). They come from the
simulated, actuated gripper and the known object; the coupled contact, the
object's mount, friction and the pull-out are what the models learn from the logs.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from fem.errors import FemError
from fem.grasp import defaults as grasp_defaults
from fem.grasp.objects import approach_height, make_object, pose_transform
from surrogate.errors import SurrogateError
from surrogate.response import ActuatedSurface

__all__ = ["CLEARANCE_MM", "CONTACT_FEATURES", "CONTACT_STIFFNESS", "FACING_TOL", "MARGIN_MM", "TRAVEL_FRACTION",
           "contact_features", "grasp_contact_features", "grasp_key", "transformed_contact_features"]

#: The lab's defaults (:mod:`fem.grasp.defaults`): approach gap, contact margin, pull-out travel, contact penalty.
CLEARANCE_MM = grasp_defaults.APPROACH_CLEARANCE_MM
MARGIN_MM = grasp_defaults.CONTACT_MARGIN_MM
TRAVEL_FRACTION = grasp_defaults.PULLOUT_TRAVEL_FRACTION
CONTACT_STIFFNESS = grasp_defaults.CONTACT_STIFFNESS_N_PER_MM3
COIN_THICKNESS_MM = grasp_defaults.COIN_THICKNESS_MM
#: :math:`|n \\cdot d|` below which a normal counts as across the lift (a side face: neither blocking nor pressing out).
FACING_TOL = 1e-9
_PULLOUT = (25, 50, 100)
#: Names of the features, in order.
CONTACT_FEATURES: tuple[str, ...] = (
    "approach_shortfall_mm", "near_nodes", "near_area_mm2", "actuated_min_gap_mm", "interference_mm3",
    "lateral_interference_mm3", "top_interference_mm3", "closing_mm3", "actuated_contact_area_mm2",
    *(f"pullout{f}_{what}" for f in _PULLOUT for what in ("interference_mm3", "blocking_mm3", "nodes")),
    "normal_force_N", "blocking_force_N", "lateral_force_N", "median_compliance_mm_per_N",
    *(f"pullout{f}_{what}" for f in _PULLOUT[:2] for what in ("force_N", "blocking_force_N")))


def _within(points: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Mask of ``points`` closer than ``radius`` to ``centre``."""
    d = points - centre
    return np.einsum("ij,ij->i", d, d) < radius**2


def _near_segment(points: np.ndarray, start: np.ndarray, direction: np.ndarray, length: float, radius: float
                  ) -> np.ndarray:
    """Indices of ``points`` closer than ``radius`` to the segment from ``start`` along unit ``direction``."""
    d = points - start
    t = np.clip(d @ direction, 0.0, length)
    gap = d - t[:, None] * direction[None, :]
    return np.nonzero(np.einsum("ij,ij->i", gap, gap) < radius**2)[0]


def _min_distance(obj, points: np.ndarray, centre: np.ndarray, rotation: np.ndarray, chunk: int = 256) -> float:
    """:math:`\\min_i \\phi(y_i)`, exactly, evaluating only the points whose bound :math:`|y - c| - r_b` can beat it."""
    bound = np.linalg.norm(points - centre, axis=1) - obj.bounding_radius_mm
    order = np.argsort(bound)
    best = np.inf
    for start in range(0, order.size, chunk):
        if bound[order[start]] >= best:
            break
        phi, _ = obj.signed_distance(points[order[start:start + chunk]], centre, rotation)
        best = min(best, float(phi.min()))
    return best


def grasp_contact_features(surface: ActuatedSurface, object_name: str, pose: tuple[float, float, float, float]
                           ) -> np.ndarray:
    """Raw contact features (:data:`CONTACT_FEATURES`, before the log transform) of one grasp.

    Only nodes that the object's bounding sphere (:math:`\\phi \\ge |y - c| - r_b`) can bring within the margin
    are evaluated: those near the placed object for the undeformed surface, and for the actuated one those near
    the segment its centre sweeps in the pull-out (every placement's candidates at once). The others add nothing
    to any sum, so the features are those of every node. All placements are evaluated in one call of the
    signed distance, a pulled-out placement :math:`c - s d` as the placed object at the shifted points
    :math:`y + s d`.
    """
    try:
        obj = make_object(object_name, COIN_THICKNESS_MM)
    except FemError as exc:
        raise SurrogateError(str(exc)) from None
    x, a = surface.points, surface.area
    if x.shape[0] == 0:
        return np.zeros(len(CONTACT_FEATURES))
    y = surface.actuated_points
    step = 0.5 * surface.step
    h0 = approach_height(obj, x, surface.axis, np.eye(3), np.array([0.0, 0.0, 1.0]), CLEARANCE_MM, step)
    offset, rotation, lift = pose_transform(*pose)
    xy = surface.axis + offset[:2]
    # at the centre pose the capped search stops at once, at h0
    h = h0 if tuple(pose) == (0.0, 0.0, 0.0, 0.0) else approach_height(obj, x, xy, rotation, lift, CLEARANCE_MM,
                                                                        step, cap=h0)
    centre = np.array([xy[0], xy[1], h])
    reach = obj.bounding_radius_mm + MARGIN_MM
    travel = TRAVEL_FRACTION * max(obj.height_mm, 1.0)
    near = np.nonzero(_within(x, centre, reach))[0]  # a superset of the nodes with phi(x) < m
    candidates = _near_segment(y, centre, -lift, travel, reach)
    shifts = (0.0, *(f / 100.0 * travel for f in _PULLOUT))
    placed = [candidates[_within(y[candidates], centre - s * lift, reach)] for s in shifts]
    phi, normal = obj.signed_distance(np.concatenate([x[near], y[near], *(y[i] + s * lift for i, s in
                                                                            zip(placed, shifts, strict=True))]),
                                      centre, rotation)
    bounds = np.cumsum([near.size, near.size, *(i.size for i in placed)])[:-1]
    phi_x, phi_y_near, *phis = np.split(phi, bounds)
    normals = np.split(normal, bounds)[2:]
    keep = phi_x < MARGIN_MM
    near, phi_x, phi_y_near = near[keep], phi_x[keep], phi_y_near[keep]
    touch, phi_y, n_y = placed[0], phis[0], normals[0]
    # nodes beyond the reach have phi >= m, so a touching node's phi below m is the minimum over all
    min_gap = float(phi_y.min()) if phi_y.size and phi_y.min() < MARGIN_MM else _min_distance(obj, y, centre,
                                                                                                 rotation)
    pen = np.maximum(0.0, MARGIN_MM - phi_y)
    at = a[touch]
    along = n_y @ lift
    lateral = np.abs(n_y - along[:, None] * lift[None, :]).sum(axis=1)
    out = [h0 - h, near.size, a[near].sum(), min_gap, (at * pen).sum(),
           (at * pen * lateral).sum(), (at * pen * (along > FACING_TOL)).sum(), ((phi_x - phi_y_near) * a[near]).sum(),
           at[phi_y < MARGIN_MM].sum()]
    springs = []
    for idx, phi_d, n_d in zip(placed[1:], phis[1:], normals[1:], strict=True):
        pen_d = np.maximum(0.0, MARGIN_MM - phi_d)
        blocking = (n_d @ lift) < -FACING_TOL
        out += [(a[idx] * pen_d).sum(), (a[idx] * pen_d * blocking).sum(), (pen_d > 0).sum()]
        force = pen_d / _series(surface, idx)
        springs += [force.sum(), force[blocking].sum()]
    force = pen / _series(surface, touch)
    out += [force.sum(), force[along < -FACING_TOL].sum(), (force * np.sqrt(np.maximum(0.0, 1.0 - along**2))).sum(),
            surface.median_compliance, *springs[:4]]
    return np.asarray(out, dtype=np.float64)


def _series(surface: ActuatedSurface, idx: np.ndarray) -> np.ndarray:
    """:math:`c_i + 1 / (k_n A_i)` of nodes ``idx`` (mm/N): the patch in series with the contact penalty."""
    return surface.compliance[idx] + 1.0 / (CONTACT_STIFFNESS * np.maximum(surface.area[idx], 1e-12))


def grasp_key(design_id: str, object_name: str, pose: Sequence[float]) -> tuple:
    """The key of a grasp in :func:`contact_features`'s ``known`` mapping: ``(design, object, *pose)``."""
    return (str(design_id), str(object_name), *(float(v) for v in pose))


def transformed_contact_features(surface: ActuatedSurface, object_name: str, pose: Sequence[float]) -> np.ndarray:
    """:func:`grasp_contact_features` as the models see them, :math:`\\operatorname{sign}(v) \\log(1 + |v|)`."""
    raw = grasp_contact_features(surface, object_name, tuple(float(v) for v in pose))
    return np.sign(raw) * np.log1p(np.abs(raw))


def contact_features(columns: Mapping[str, np.ndarray], surfaces: Mapping[str, ActuatedSurface],
                     known: Mapping[tuple, np.ndarray] | None = None) -> np.ndarray:
    """Transformed contact features ``(n, len(CONTACT_FEATURES))`` of grasp rows (one computation per distinct grasp).

    Parameters
    ----------
    columns : mapping
        Row columns ``design_id``, ``object``, ``dx_mm``, ``dy_mm``, ``tx_deg``, ``ty_deg``.
    surfaces : mapping of str to ActuatedSurface
        Per design id (only those of grasps not in ``known`` are needed).
    known : mapping, optional
        Features already computed (:func:`transformed_contact_features`), by :func:`grasp_key`.
    """
    keys = list(zip(np.asarray(columns["design_id"]).tolist(), np.asarray(columns["object"]).tolist(),
                    *(np.asarray(columns[c], dtype=np.float64).tolist() for c in ("dx_mm", "dy_mm", "tx_deg",
                                                                                   "ty_deg")), strict=True))
    cache: dict[tuple, np.ndarray] = dict(known or {})
    out = np.empty((len(keys), len(CONTACT_FEATURES)))
    for i, key in enumerate(keys):
        if key not in cache:
            design, obj, *pose = key
            if design not in surfaces:
                raise SurrogateError(f"design {design} was read without its actuated surface; read it with "
                                     "response=True")
            cache[key] = transformed_contact_features(surfaces[design], obj, pose)
        out[i] = cache[key]
    return out
