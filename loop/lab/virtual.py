"""The virtual lab: answers a test plan with grasp-log rows from a model of the grasp.

Per design (one physical gripper), from its run folder:

1. Mechanics (:mod:`loop.lab.mechanics`): the thresholded multi-material design on its
   scene, mirrored to the full gripper; one Darcy solve for the real vacuum's pressure
   field (linear in the port pressure), one factorisation per symmetry part, the free
   vacuum response ``u_1`` per kPa. The scene's output spring and nodal loads are the
   optimiser's stand-ins for a work piece and are not used: the object is modelled by contact.
2. Vacuum at the gripper: ``P = P_set / (1 + rho / rho_half)`` with the design's leak
   ratio ``rho`` (a leaky design draws flow and loses vacuum, on top of the weaker
   Darcy load it gets).
3. Chamber collapse: surface nodes that the free response at ``|P|`` drives through the
   mounting plate (the top face) are contact candidates against it; the collapsed state
   (one small contact problem and one solve) bounds the stroke and gives the strain field
   for wear. (``collapse_stroke_mm`` offers a cruder load saturation instead.)
4. Grasp point: at the centre pose each object is raised into the undeformed gripper
   until it, or the table it stands on, comes within the clearance of the solid. At any
   other pose the gripper approaches along its axis to that grasp point plus the offset
   and rotation, and stops early where a finger lands on the object or the table (its
   soft fingers give way rather than push through).
5. Contact candidates: exposed solid nodes within the margin of the object at any pose
   and pull-out position of the plan (undeformed or in the collapsed state), merged into
   at most ``max_contact_nodes`` clusters; their compliance ``C`` from 3 solves per node
   and symmetry part with the existing factors.
6. Per (object, pose, vacuum): penalty contact with the object (on a laterally compliant
   mount) and the plate, and the pull-out retention force (:mod:`loop.lab.contact`):
   Coulomb friction on the normal forces plus form closure.
7. Per row: wear and noise. The peak strain ``eps`` (percentile of the max principal
   strain per material, collapsed state at the strongest vacuum) against the elongation
   at break gives ``N_f = N_1 (eps_b / eps)^b`` times a log-normal scatter drawn once per
   gripper; grasps at ``cycle >= N_f`` see a torn gripper (force times
   ``torn_force_factor``, mode ``torn``); before that the force softens by
   ``softening_per_decade * min(1, eps / eps_b)`` per decade of cycles. Repeat noise:
   ``F exp(sigma z - sigma^2 / 2) + floor z'``, clipped at 0, rounded to 0.1 mN (a load
   cell's resolution). A grasp below ``hold_threshold_N`` failed: ``no_contact`` when the
   object was not touched, ``leak`` when the gripper sees less than half the set vacuum,
   ``slip`` otherwise.

Every random draw comes from a generator seeded by ``(seed, design, what)``, so a seed
fixes every row whatever else the plan holds. Time stamps are ``start_timestamp + sequence
* grasp_period_s``: the output is reproducible byte for byte.

What the model leaves out
-------------------------
* Large deformation and hyperelasticity: the structure is linear (large free strokes are
  bounded only by the mounting plate); self-contact inside the structure other than against
  the plate (walls meeting walls, a finger meeting its mirror twin) is not modelled.
* Friction in the contact solution: normal forces come from frictionless contact;
  friction only limits the pull-out (no stick-slip, no tangential compliance).
* The object's own motion: it is rigid and held in place by the load cell (no rolling,
  sliding or tilting under an off-centre grasp), and the table is only an obstacle when the
  grasp point is found, not during the grasp.
* Viscoelastic rate effects, hysteresis between repeats, temperature, wear of the
  surface (friction is constant), and any damage other than a sudden tear at ``N_f``.
* The flow of air through a torn membrane (a torn gripper's vacuum reading is that of
  the sound one) and the dynamics of the lift (50 mm at the robot's speed).
* Contact on nodes outside the candidate clusters (a coarse contact mesh).
* Gravity: the object's weight and the gripper's own weight are ignored.
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

import numpy as np
import pyarrow as pa

from loop.errors import LoopError
from loop.lab.archive import ArchivedDesign, DesignArchive
from loop.lab.contact import Obstacle, contact_forces, plane_obstacle, retention
from loop.lab.objects import GraspObject, approach_height, make_object, pose_transform
from loop.lab.schema import format_timestamp, rows_to_table
from loop.lab.virtual_config import VirtualLabConfig
from surrogate.schema import check_design_id

__all__ = ["DesignReport", "GraspModel", "cluster_nodes", "emulate", "stable_rng"]


def stable_rng(seed: int, *key: Any) -> np.random.Generator:
    """A generator fixed by ``seed`` and a key (stable across runs and platforms)."""
    digest = hashlib.sha256(repr((int(seed), *key)).encode()).digest()
    words = np.frombuffer(digest[:16], dtype="<u4").tolist()
    return np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *words]))


@dataclass
class DesignReport:
    """Diagnostics of one design's emulation (units in the names)."""

    design_id: str
    leak_ratio: float
    vacuum_at_gripper_kPa: dict[str, float]
    effective_vacuum_kPa: dict[str, float]
    stroke_per_kPa_mm: float
    contact_nodes: int
    collapse_nodes: int
    peak_strain_ratio: float
    cycles_to_failure: float
    dropped_elements: int
    grasp_height_mm: dict[str, float]
    pose_force_N: dict[str, list[float]] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)


def cluster_nodes(coords: np.ndarray, score: np.ndarray, area: np.ndarray, cap: int, h: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """Representatives (lowest score per cell) and summed area vectors of a grid clustering with <= ``cap`` cells."""
    if coords.shape[0] <= cap:
        return np.arange(coords.shape[0]), area.copy()
    size = h
    while True:
        _, inv = np.unique(np.floor(coords / size).astype(np.int64), axis=0, return_inverse=True)
        inv = inv.ravel()
        if inv.max() + 1 <= cap:
            break
        size *= 1.25
    order = np.lexsort((score, inv))
    first = order[np.r_[True, inv[order][1:] != inv[order][:-1]]]
    summed = np.stack([np.bincount(inv, weights=area[:, c]) for c in range(area.shape[1])], axis=1)
    return first, summed[inv[first]]


class GraspModel:
    """The grasp model of one design: mechanics, grasp points, contact candidates, compliance.

    Parameters
    ----------
    design : ArchivedDesign
    config : VirtualLabConfig
    placements : dict
        ``object name -> list of pose tuples (dx, dy, tx, ty)`` the plan asks for.
    vacuum_set_kPa : sequence of float
        The plan's vacuum set points for this design.
    objects : dict, optional
        ``name -> GraspObject`` replacing the schema's objects (tests use smaller ones).
    """

    def __init__(self, design: ArchivedDesign, config: VirtualLabConfig, placements: dict[str, list[tuple]],
                 vacuum_set_kPa: Sequence[float], objects: dict[str, GraspObject] | None = None) -> None:
        from loop.lab.mechanics import GripperMechanics

        self.design = design
        self.config = cfg = config
        t0 = time.perf_counter()
        mech = self.mech = GripperMechanics(design.scene, design.material_map, cfg.stiffness_scale)
        g = mech.grid
        self.axis = (0.0 if mech.mirrored else g.origin[0] + 0.5 * g.lengths[0], g.origin[1] + 0.5 * g.lengths[1])
        self.plate_z = g.origin[2] + g.lengths[2]
        self.objects = {name: (objects or {}).get(name) or make_object(name, cfg.coin_thickness_mm)
                        for name in placements}
        self.vacuum_at_gripper = {v: v / (1.0 + mech.leak_ratio / cfg.leak_half_ratio) for v in vacuum_set_kPa}
        self.load = {v: self._saturate(abs(p)) for v, p in self.vacuum_at_gripper.items()}
        self.p_max = max(self.load.values(), default=0.0)
        self.height: dict[str, float] = {}
        self.centres: dict[tuple, float] = {}
        self.n_candidates = self.n_collapse = 0
        self.u_state = np.zeros(g.n_dofs)
        if not mech.empty:
            self.surf = mech.surface()
            self._collapse_state()
            pts = self._full(self.surf.coords)
            step = 0.5 * min(g.h)
            for name, poses in placements.items():
                obj = self.objects[name]
                self.height[name] = approach_height(obj, pts, np.array(self.axis), np.eye(3), np.array([0, 0, 1.0]),
                                                    cfg.approach_clearance_mm, step)
                for pose in poses:
                    offset, Q, lift = pose_transform(*pose)
                    xy = np.array(self.axis) + offset[:2]
                    self.centres[(name, pose)] = approach_height(obj, pts, xy, Q, lift, cfg.approach_clearance_mm,
                                                                 step, cap=self.height[name])
            self._candidates(placements)
        self.timings = {**mech.timings, "grasp_model_s": time.perf_counter() - t0}

    def _full(self, coords: np.ndarray) -> np.ndarray:
        return np.vstack([coords, coords * np.array([-1.0, 1.0, 1.0])]) if self.mech.mirrored else coords

    def _saturate(self, p_kPa: float) -> float:
        s_c = self.config.collapse_stroke_mm
        s1 = self.mech.stroke_per_kPa_mm
        return p_kPa if s_c == 0 or s1 == 0 else p_kPa / (1.0 + p_kPa * s1 / s_c)

    def _sides(self, index: np.ndarray, on_plane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Full-gripper copies (half index, side) of half candidates: both sides unless on the plane."""
        idx, side = [index], [np.ones(index.size)]
        if self.mech.mirrored:
            off = index[~on_plane]
            idx.append(off)
            side.append(-np.ones(off.size))
        return np.concatenate(idx), np.concatenate(side)

    def _collapse_state(self) -> None:
        """Collapse candidates (nodes the free vacuum drives through the mounting plate) and the collapsed state."""
        cfg, mech, surf = self.config, self.mech, self.surf
        self.collapse_half = np.zeros(0, dtype=np.int64)
        self.collapse_area = np.zeros((0, 3))
        self.u_state = self.p_max * mech.u1
        if not cfg.collapse_contact or self.p_max == 0:
            return
        rise = self.p_max * mech.u1.reshape(-1, 3)[surf.nodes, 2]
        gap = self.plate_z - surf.coords[:, 2]
        pick = np.nonzero((rise > gap - cfg.contact_margin_mm) & (gap > 0))[0]
        if not pick.size:
            return
        rep, area = cluster_nodes(surf.coords[pick], (gap - rise)[pick], surf.area_mm2[pick], cfg.max_collapse_nodes,
                             min(mech.grid.h))
        chosen = pick[rep]
        self.collapse_half, self.collapse_area = surf.nodes[chosen], area
        self.n_collapse = int(chosen.size)
        zs, za = mech.half_compliance(self.collapse_half, antisymmetric=False)
        index, side = self._sides(np.arange(chosen.size), surf.on_plane[chosen])
        C = mech.full_compliance(zs, np.zeros_like(zs), index, side)
        X = surf.coords[chosen][index] * np.stack([side, np.ones_like(side), np.ones_like(side)], axis=1)
        u_free = self.p_max * mech.free_displacement(self.collapse_half[index], side)
        mirror = np.stack([side, np.ones_like(side), np.ones_like(side)], axis=1)
        res = contact_forces(C, X, u_free, area[index] * mirror, [plane_obstacle(np.arange(index.size), self.plate_z)],
                             cfg.contact_stiffness_N_per_mm3, cfg.contact_margin_mm, cfg.relinearisations)
        right = side > 0
        forces = res.force_N[right, None] * res.normal[right]
        self.u_state = self.p_max * mech.u1 + mech.symmetric_response(self.collapse_half[index[right]], forces)

    def _candidates(self, placements: dict[str, list[tuple]]) -> None:
        cfg, mech, surf = self.config, self.mech, self.surf
        sides = (1.0, -1.0) if mech.mirrored else (1.0,)
        closest = np.full(surf.nodes.size, np.inf)
        asym = False
        u_state = self.u_state.reshape(-1, 3)[surf.nodes]
        for name, poses in placements.items():
            obj = self.objects[name]
            for pose in poses:
                offset, Q, lift = pose_transform(*pose)
                centre = np.array([self.axis[0] + offset[0], self.axis[1] + offset[1], self.centres[(name, pose)]])
                asym |= not (pose[0] == 0.0 and pose[3] == 0.0)
                for delta in np.linspace(0.0, self._travel(obj), cfg.pullout_steps + 1):
                    for s in sides:
                        X = surf.coords * np.array([s, 1.0, 1.0])
                        u = u_state * np.array([s, 1.0, 1.0])
                        for Y in (X, X + u):
                            closest = np.minimum(closest, obj.signed_distance(Y, centre - delta * lift, Q)[0])
        pick = np.nonzero(closest < cfg.contact_margin_mm)[0]
        rep, area = cluster_nodes(surf.coords[pick], closest[pick], surf.area_mm2[pick], cfg.max_contact_nodes,
                             min(mech.grid.h))
        object_half = surf.nodes[pick[rep]]
        self.n_candidates = int(object_half.size)
        if not object_half.size:
            return
        half = np.unique(np.concatenate([object_half, self.collapse_half]))
        node_area = np.zeros((half.size, 3))
        for nodes, a in ((self.collapse_half, self.collapse_area), (object_half, area)):
            node_area[np.searchsorted(half, nodes)] = a  # a node in both keeps its object cluster's area
        on_plane = mech.plane_nodes[half]
        zs, za = mech.half_compliance(half, antisymmetric=asym)
        index, side = self._sides(np.arange(half.size), on_plane)
        coords = mech.grid.node_coords[half]
        self.X = coords[index] * np.stack([side, np.ones_like(side), np.ones_like(side)], axis=1)
        self.area = node_area[index] * np.stack([side, np.ones_like(side), np.ones_like(side)], axis=1)
        self.u1 = mech.free_displacement(half[index], side)
        self.C = mech.full_compliance(zs, za, index, side)
        self.object_entries = np.nonzero(np.isin(half[index], object_half))[0]
        self.plate_entries = np.nonzero(np.isin(half[index], self.collapse_half))[0]

    def _travel(self, obj: GraspObject) -> float:
        return self.config.pullout_travel_fraction * max(obj.height_mm, 1.0)

    def force(self, name: str, pose: tuple, vacuum_set_kPa: float) -> tuple[float, bool]:
        """Model retention force (N) at a pose and vacuum set point, and whether the object was touched."""
        if self.mech.empty or self.n_candidates == 0:
            return 0.0, False
        cfg, obj = self.config, self.objects[name]
        offset, Q, lift = pose_transform(*pose)
        centre = np.array([self.axis[0] + offset[0], self.axis[1] + offset[1], self.centres[(name, pose)]])
        plate = plane_obstacle(self.plate_entries, self.plate_z)

        def obstacles(shift: np.ndarray) -> list[Obstacle]:
            def distance(points: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
                return obj.signed_distance(points, centre + shift + t, Q)

            return [Obstacle(self.object_entries, distance, True), plate]

        u_free = self.load[vacuum_set_kPa] * self.u1
        return retention(self.C, self.X, u_free, self.area, obstacles, lift, cfg.friction_coefficient,
                         cfg.contact_stiffness_N_per_mm3, cfg.contact_margin_mm, self._travel(obj),
                         cfg.pullout_steps, cfg.relinearisations, cfg.object_lateral_compliance_mm_per_N)

    def wear(self, seed: int) -> tuple[float, float]:
        """Peak strain ratio ``eps / eps_break`` (collapsed state, strongest vacuum) and cycles to failure."""
        cfg, mech = self.config, self.mech
        if mech.empty:
            return 0.0, np.inf
        ratio = 0.0
        for k, eps in mech.peak_strains(cfg.peak_strain_percentile, self.u_state).items():
            elong = mech.scene.materials[k - 1].material.elongation_at_break_percent
            elong = cfg.default_elongation_at_break_percent if elong is None else elong
            ratio = max(ratio, eps / (elong / 100.0))
        z = stable_rng(seed, self.design.design_id, "wear").standard_normal()
        if ratio <= 0:
            return 0.0, np.inf
        n_f = cfg.fatigue_cycles_at_break * ratio ** (-cfg.fatigue_exponent) * np.exp(cfg.fatigue_scatter_ln * z)
        return ratio, float(n_f)


def _pose(row: dict) -> tuple[float, float, float, float]:
    return (float(row["dx_mm"]), float(row["dy_mm"]), float(row["tx_deg"]), float(row["ty_deg"]))


def emulate(plan_rows: Sequence[dict], archive: DesignArchive, config: VirtualLabConfig | None = None,
            seed: int = 0, objects: dict[str, GraspObject] | None = None) -> tuple[pa.Table, list[DesignReport]]:
    """Answer plan rows (:func:`loop.lab.plan.read_plan`) with grasp-log rows.

    Returns
    -------
    table : pyarrow.Table
        One row per plan row, in plan order, in :data:`loop.lab.schema.ARROW_SCHEMA`.
    reports : list of DesignReport
    """
    cfg = config or VirtualLabConfig()
    start = datetime.fromisoformat(cfg.start_timestamp)
    by_design: dict[str, list[dict]] = {}
    for r in plan_rows:
        by_design.setdefault(str(r["design_id"]), []).append(r)
    for d in by_design:
        check_design_id(d, "plan design_id", LoopError)  # a name, never a path out of the archive
    missing = [d for d in by_design if d not in archive]
    if missing:
        raise LoopError(f"plan designs {missing} are not in the archive {archive.root}; pass --designs DIR")
    out: list[dict] = []
    reports = []
    for design_id, rows in by_design.items():
        t0 = time.perf_counter()
        placements: dict[str, list[tuple]] = {}
        for r in rows:
            lst = placements.setdefault(r["object"], [])
            if _pose(r) not in lst:
                lst.append(_pose(r))
        vacua = sorted({float(r["vacuum_kPa"]) for r in rows})
        model = GraspModel(archive.load(design_id), cfg, placements, vacua, objects)
        t1 = time.perf_counter()
        forces = {(name, pose, v): model.force(name, pose, v) for name, poses in placements.items()
                  for pose in poses for v in vacua}
        t2 = time.perf_counter()
        ratio, n_f = model.wear(seed)
        for r in rows:
            f0, touched = forces[(r["object"], _pose(r), float(r["vacuum_kPa"]))]
            out.append(_row(r, f0, touched, ratio, n_f, model, cfg, seed, start))
        t3 = time.perf_counter()
        reports.append(DesignReport(
            design_id, model.mech.leak_ratio, {str(k): v for k, v in model.vacuum_at_gripper.items()},
            {str(k): v for k, v in model.load.items()}, model.mech.stroke_per_kPa_mm, model.n_candidates,
            model.n_collapse, ratio, n_f, model.mech.dropped_elements, model.height,
            {f"{n}|{p}|{v}": [f, float(t)] for (n, p, v), (f, t) in forces.items()},
            {**model.timings, "build_s": t1 - t0, "contact_s": t2 - t1, "rows_s": t3 - t2, "total_s": t3 - t0}))
    return rows_to_table(out), reports


def _row(r: dict, f0: float, touched: bool, ratio: float, n_f: float, model: GraspModel, cfg: VirtualLabConfig,
         seed: int, start: datetime) -> dict:
    cycle = int(r["cycle"])
    torn = cycle >= np.floor(n_f)
    soften = max(0.0, 1.0 - cfg.softening_per_decade * min(1.0, ratio) * np.log10(1.0 + cycle))
    rng = stable_rng(seed, r["design_id"], r["plan_id"], r["object"], _pose(r), int(r["repeat"]), cycle)
    z1, z2 = rng.standard_normal(2)
    f = f0 * soften * (cfg.torn_force_factor if torn else 1.0)
    f = f * np.exp(cfg.noise_cv * z1 - 0.5 * cfg.noise_cv**2) + cfg.noise_floor_N * z2
    f = round(max(0.0, float(f)), 4)
    vacuum = model.vacuum_at_gripper[float(r["vacuum_kPa"])]
    failed = torn or f < cfg.hold_threshold_N
    if torn:
        mode = "torn"
    elif not failed:
        mode = ""
    elif not touched:
        mode = "no_contact"
    elif vacuum > 0.5 * float(r["vacuum_kPa"]):
        mode = "leak"
    else:
        mode = "slip"
    stamp = start + timedelta(seconds=cfg.grasp_period_s * int(r["sequence"]))
    return {"design_id": r["design_id"], "object": r["object"], "dx_mm": float(r["dx_mm"]),
            "dy_mm": float(r["dy_mm"]), "tx_deg": float(r["tx_deg"]), "ty_deg": float(r["ty_deg"]),
            "repeat": int(r["repeat"]), "cycle": cycle, "vacuum_kPa": min(round(float(vacuum), 3), -0.1), "force_N": f,
            "failed": bool(failed), "failure_mode": mode, "rig_id": cfg.rig_id, "timestamp": format_timestamp(stamp),
            "plan_id": r["plan_id"]}
