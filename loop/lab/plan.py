"""Test plans: the paper's grasp protocol as a file a rig operator or controller follows.

The 41 poses (Pinskier et al. 2024, section 7; docs/method.md, section 14)
---------------------------------------------------------------------
The paper tests, per gripper and object, "10 grasps from the centre point", then
"for x, y in {0, 2.5, 5, 7.5, 10} mm" a translation of the end-effector, then
"for theta_x, theta_y in {0, 15, 30, 45} deg" a rotation, 10 grasps each, 41
positions in all. The only reading with exactly 41 positions is the two full
grids, each with its own centre:

* poses 0-24: translations ``(dx, dy)`` over the 5 x 5 grid, dx the outer loop
  (``index = 5 * i_x + i_y``). Pose 0 is the centre, the paper's "10 grasps
  from the centre point";
* poses 25-40: rotations ``(tx, ty)`` over the 4 x 4 grid, tx the outer loop
  (``index = 25 + 4 * i_tx + i_ty``), at zero offset. Pose 25 is the centre
  again: the rotation loop starts at 0 deg.

25 + 16 = 41. Translations are of the end-effector relative to the grasp
centre (x across the fingers, y the depth axis), rotations are about the
object's centre with the end-effector re-aimed at it ("align end-effector
with object"). Each pose gets ``repeats`` grasps in a row.

Durability retest
-----------------
"Retest at the centre after 250 cycles": a block of ``repeats`` grasps at the
centre pose (phase ``durability``) placed where the gripper's cycle count
reaches ``durability_cycles``: right after the grasp with cycle
``durability_cycles - 1``, whatever object is then under test (the sphere in
the paper's order: the block falls between its poses 24 and 25). If the plan
has fewer grasps than that, the block comes last with its cycle target still
``durability_cycles``: the operator first runs unmeasured grasps until the
gripper's count reaches it.

Plan files
----------
One row per grasp to do, in order (:data:`PLAN_COLUMNS`): ``plan_id``,
``sequence`` (0-based order of the whole plan), ``design_id``, ``object``,
``pose_index`` (0-40), ``dx_mm, dy_mm, tx_deg, ty_deg``, ``repeat``, ``cycle``
(the gripper's cycle count at this grasp, counting from ``start_cycle``; one
physical gripper per design), ``vacuum_kPa`` (set point) and ``phase``
(``protocol`` | ``durability``). CSV (default) or JSON lines (``.jsonl``).
The plan id is a digest of the plan's content unless given, so the same
request always gives the same plan.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from loop.errors import LoopError
from loop.lab.schema import ID_PATTERN, LIMITS, OBJECTS
from surrogate.schema import check_design_id

__all__ = ["PAPER_POSES", "PLAN_COLUMNS", "ROTATIONS_DEG", "TRANSLATIONS_MM", "Pose", "build_plan",
           "plan_file_name", "read_plan", "select_poses", "write_plan"]

TRANSLATIONS_MM = (0.0, 2.5, 5.0, 7.5, 10.0)
ROTATIONS_DEG = (0.0, 15.0, 30.0, 45.0)
PLAN_COLUMNS = ("plan_id", "sequence", "design_id", "object", "pose_index", "dx_mm", "dy_mm", "tx_deg", "ty_deg",
                "repeat", "cycle", "vacuum_kPa", "phase")
PHASES = ("protocol", "durability")
#: Most grasps per pose a plan asks for (the paper: 10).
MAX_REPEATS = 1000


@dataclass(frozen=True)
class Pose:
    """One grasp pose: end-effector offset (mm) and rotation (deg) relative to the grasp centre."""

    index: int
    dx_mm: float
    dy_mm: float
    tx_deg: float
    ty_deg: float

    @property
    def is_centre(self) -> bool:
        return self.dx_mm == self.dy_mm == self.tx_deg == self.ty_deg == 0.0

    @property
    def is_x_symmetric(self) -> bool:
        """True when the pose keeps the mirror symmetry of the gripper about its mid-plane x = 0."""
        return self.dx_mm == 0.0 and self.ty_deg == 0.0

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.dx_mm, self.dy_mm, self.tx_deg, self.ty_deg)


def _paper_poses() -> tuple[Pose, ...]:
    poses = [Pose(5 * i + j, dx, dy, 0.0, 0.0) for i, dx in enumerate(TRANSLATIONS_MM)
             for j, dy in enumerate(TRANSLATIONS_MM)]
    poses += [Pose(25 + 4 * i + j, 0.0, 0.0, tx, ty) for i, tx in enumerate(ROTATIONS_DEG)
              for j, ty in enumerate(ROTATIONS_DEG)]
    return tuple(poses)


#: The paper's 41 poses in test order.
PAPER_POSES: tuple[Pose, ...] = _paper_poses()


def select_poses(spec: str | Sequence[int] = "all") -> tuple[Pose, ...]:
    """A subset of :data:`PAPER_POSES`, in paper order.

    ``spec`` is ``'all'``, ``'translations'`` (0-24), ``'rotations'`` (25-40),
    ``'centre'`` (pose 0), a comma list of indices (``'0,4,24'``) or a sequence of indices.
    """
    if isinstance(spec, str):
        named = {"all": range(41), "translations": range(25), "rotations": range(25, 41), "centre": (0,)}
        if spec in named:
            indices = list(named[spec])
        else:
            try:
                indices = [int(s) for s in spec.split(",") if s.strip()]
            except ValueError:
                raise LoopError(f"--poses {spec!r}: give all, translations, rotations, centre or pose indices "
                                "0-40 separated by commas") from None
    else:
        indices = [int(i) for i in spec]
    bad = [i for i in indices if not 0 <= i < len(PAPER_POSES)]
    if bad or not indices:
        raise LoopError(f"--poses: indices {bad or indices} are not poses 0-40 (see loop.lab.plan)")
    return tuple(PAPER_POSES[i] for i in sorted(set(indices)))


def _plan_digest(payload: dict) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:12]


def build_plan(design_ids: Sequence[str], objects: Sequence[str] = ("sphere", "cube", "coin"), repeats: int = 10,
               poses: str | Sequence[int] = "all", vacuum_kPa: float = -74.0, durability_cycles: int | None = 250,
               start_cycle: int = 0, plan_id: str | None = None) -> list[dict[str, Any]]:
    """The rows of a test plan, in the order they are to be run.

    Parameters
    ----------
    design_ids : sequence of str
        One physical gripper per design, tested in this order.
    objects : sequence of str
        Test objects, in order (the paper: sphere, cube, coin).
    repeats : int
        Grasps per pose (the paper: 10).
    poses : str or sequence of int
        See :func:`select_poses`.
    vacuum_kPa : float
        Vacuum set point (gauge, negative).
    durability_cycles : int or None
        Cycle count of the durability retest (None: no retest).
    start_cycle : int
        The grippers' cycle count before the plan (0: fresh prints).
    plan_id : str, optional
        Default ``plan-<digest of the request>``.

    Returns
    -------
    list of dict
        One row per grasp with :data:`PLAN_COLUMNS`.
    """
    design_ids = [str(d) for d in design_ids]
    if not design_ids:
        raise LoopError("DESIGNS: give at least one design id")
    for d in design_ids:
        check_design_id(d, "DESIGNS", LoopError)
    if len(set(design_ids)) != len(design_ids):
        raise LoopError(f"DESIGNS: {design_ids} lists a design twice; each design is one gripper")
    objects = [str(o) for o in objects]
    unknown = [o for o in objects if o not in OBJECTS]
    if unknown or not objects or len(set(objects)) != len(objects):
        raise LoopError(f"--objects {','.join(objects)}: choose distinct objects from {sorted(OBJECTS)}")
    if not (isinstance(repeats, int) and 1 <= repeats <= MAX_REPEATS):
        raise LoopError(f"--repeats {repeats}: give a positive integer up to {MAX_REPEATS} (the paper: 10)")
    lo, hi, hint = LIMITS["vacuum_kPa"]
    if not lo <= vacuum_kPa <= hi:
        raise LoopError(f"--vacuum-kPa {vacuum_kPa}: {hint}")
    max_cycle = int(LIMITS["cycle"][1])
    if durability_cycles is not None and not 1 <= durability_cycles <= max_cycle:
        raise LoopError(f"--durability-cycles {durability_cycles}: give a positive cycle count up to {max_cycle}, "
                        "or --no-durability")
    if not 0 <= start_cycle <= max_cycle:
        raise LoopError(f"--start-cycle {start_cycle}: the cycle count lies in [0, {max_cycle}]")
    chosen = select_poses(poses)
    if plan_id is None:
        plan_id = "plan-" + _plan_digest({"designs": design_ids, "objects": objects, "repeats": repeats,
                                          "poses": [p.index for p in chosen], "vacuum_kPa": vacuum_kPa,
                                          "durability_cycles": durability_cycles, "start_cycle": start_cycle})
    elif not ID_PATTERN.fullmatch(plan_id):
        raise LoopError(f"--plan-id {plan_id!r}: use letters, digits and . _ : / -")
    rows: list[dict[str, Any]] = []
    centre = PAPER_POSES[0]

    def add(design: str, obj: str, pose: Pose, repeat: int, cycle: int, phase: str) -> None:
        rows.append({"plan_id": plan_id, "sequence": len(rows), "design_id": design, "object": obj,
                     "pose_index": pose.index, "dx_mm": pose.dx_mm, "dy_mm": pose.dy_mm, "tx_deg": pose.tx_deg,
                     "ty_deg": pose.ty_deg, "repeat": repeat, "cycle": cycle, "vacuum_kPa": float(vacuum_kPa),
                     "phase": phase})

    for design in design_ids:
        cycle = start_cycle
        retest_done = durability_cycles is None or start_cycle >= durability_cycles
        for obj in objects:
            for pose in chosen:
                for r in range(repeats):
                    add(design, obj, pose, r, cycle, "protocol")
                    cycle += 1
                    if not retest_done and cycle == durability_cycles:
                        for rr in range(repeats):
                            add(design, obj, centre, rr, cycle, "durability")
                            cycle += 1
                        retest_done = True
        if not retest_done:
            cycle = max(cycle, durability_cycles)
            for rr in range(repeats):
                add(design, objects[-1], centre, rr, cycle, "durability")
                cycle += 1
    return rows


def plan_file_name(plan_id: str, suffix: str = ".csv") -> str:
    """A file name for a plan: its id with every character but letters, digits and ``. _ -`` as ``_``.

    A plan id may hold the campaign round (``r03/sphere``); the file name is always one name, never a path.
    """
    name = re.sub(r"[^A-Za-z0-9._-]", "_", plan_id).lstrip(".") or "plan"
    return name + suffix


def write_plan(path: str | Path, rows: Sequence[dict[str, Any]]) -> Path:
    """Write a plan atomically: JSON lines for ``.jsonl``, CSV otherwise."""
    from fem.output.io import atomic_write_text

    path = Path(path)
    if path.suffix.lower() in (".jsonl", ".ndjson"):
        text = "".join(json.dumps({c: r[c] for c in PLAN_COLUMNS}) + "\n" for r in rows)
    else:
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(PLAN_COLUMNS)
        for r in rows:
            w.writerow([repr(r[c]) if isinstance(r[c], float) else r[c] for c in PLAN_COLUMNS])
        text = buf.getvalue()
    if not path.parent.is_dir():
        raise LoopError(f"--out {path}: folder {path.parent} does not exist")
    return atomic_write_text(path, text)


_PLAN_KINDS = {"sequence": int, "pose_index": int, "repeat": int, "cycle": int, "dx_mm": float, "dy_mm": float,
               "tx_deg": float, "ty_deg": float, "vacuum_kPa": float}


def read_plan(path: str | Path) -> list[dict[str, Any]]:
    """Read and check a plan file written by :func:`write_plan` (or by hand in the same columns)."""
    path = Path(path)
    if not path.is_file():
        raise LoopError(f"plan {path}: no such file; write one with gripforge lab plan")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise LoopError(f"plan {path}: cannot read it as UTF-8 text ({exc}); give a plan written by "
                        "gripforge lab plan") from None
    if path.suffix.lower() in (".jsonl", ".ndjson"):
        try:
            raw = [json.loads(line) for line in text.splitlines() if line.strip()]
        except json.JSONDecodeError as exc:
            raise LoopError(f"plan {path}: not JSON lines ({exc.msg} at line {exc.lineno})") from None
    else:
        raw = list(csv.DictReader(io.StringIO(text)))
    rows = []
    for n, r in enumerate(raw, start=1):
        if not isinstance(r, dict):
            raise LoopError(f"plan {path} row {n}: not an object of the plan columns {list(PLAN_COLUMNS)}")
        missing = [c for c in PLAN_COLUMNS if c not in r or r[c] is None]
        if missing:
            raise LoopError(f"plan {path} row {n}: missing {missing}; a plan row needs {list(PLAN_COLUMNS)}")
        row: dict[str, Any] = {}
        for c in PLAN_COLUMNS:
            v = r[c]
            try:
                row[c] = _PLAN_KINDS[c](float(v) if _PLAN_KINDS[c] is int else v) if c in _PLAN_KINDS else str(v)
            except (TypeError, ValueError, OverflowError):
                raise LoopError(f"plan {path} row {n}: {c} = {v!r} is not a finite number") from None
            if isinstance(row[c], float) and not math.isfinite(row[c]):
                raise LoopError(f"plan {path} row {n}: {c} = {v!r} is not a finite number")
        check_design_id(row["design_id"], f"plan {path} row {n}: design_id", LoopError)
        if not ID_PATTERN.fullmatch(row["plan_id"]):
            raise LoopError(f"plan {path} row {n}: plan_id {row['plan_id']!r} is not an id; use letters, digits "
                            "and . _ : / -")
        if row["object"] not in OBJECTS:
            raise LoopError(f"plan {path} row {n}: object {row['object']!r} is not one of {sorted(OBJECTS)}")
        if row["phase"] not in PHASES:
            raise LoopError(f"plan {path} row {n}: phase {row['phase']!r} is not one of {list(PHASES)}")
        lo, hi, hint = LIMITS["vacuum_kPa"]
        if not lo <= row["vacuum_kPa"] <= hi:
            raise LoopError(f"plan {path} row {n}: vacuum_kPa = {row['vacuum_kPa']}: {hint}")
        rows.append(row)
    if not rows:
        raise LoopError(f"plan {path}: holds no rows")
    return rows
