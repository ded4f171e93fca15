"""Benchmark: the virtual lab answers one full paper protocol for one design at the paper mesh.

The design is the crisp synthetic lever gripper of :func:`loop.lab.synthetic.pinch_gripper`
(sealed; A-30 membrane, A-85 finger, A-95 mount and walls) on
``experiments/scenes/gripper.toml`` (25 x 25 x 50 hexes of 2 mm, 103,428 dofs).
The plan is the paper's protocol: sphere, cube, coin x 41 poses x 10 repeats plus the
250-cycle durability retest (1240 grasps). Target: at most 120 s for the emulation
(mechanics, contact compliance, 123 pose solves with pull-out, 1240 rows).
Prints one JSON object. Usage::

    python experiments/bench/lab.py [--seed 0] [--scene experiments/scenes/gripper.toml]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from experiments.bench.machine import machine  # noqa: E402


def main() -> None:
    from fem.output.io import read_toml
    from fem.scene import scene_from_dict
    from loop.lab.archive import DesignArchive
    from loop.lab.plan import build_plan
    from loop.lab.synthetic import pinch_gripper, write_design_folder
    from loop.lab.virtual import emulate
    from loop.lab.virtual_config import VirtualLabConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(ROOT / "experiments" / "scenes" / "gripper.toml"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    scene_dict = read_toml(args.scene, "scene file")
    scene = scene_from_dict(scene_dict)
    with tempfile.TemporaryDirectory() as tmp:
        mm = pinch_gripper(scene.grid)
        write_design_folder(Path(tmp) / "pinch", scene_dict, mm, analyse=False)
        plan = build_plan(["pinch"], objects=("sphere", "cube", "coin"), repeats=10)
        cfg = VirtualLabConfig()
        t0 = time.perf_counter()
        table, reports = emulate(plan, DesignArchive(tmp), cfg, seed=args.seed)
        seconds = time.perf_counter() - t0
    rows = table.to_pylist()
    rep = reports[0]

    def centre_mean(obj: str) -> float:
        """Mean force of the object's first centre block (the fresh gripper's pose 0)."""
        f = sorted((r["cycle"], r["force_N"]) for r in rows if r["object"] == obj
                   and r["dx_mm"] == r["dy_mm"] == r["tx_deg"] == r["ty_deg"] == 0.0)[:10]
        return round(float(np.mean([v for _, v in f])), 4)

    out = {
        "benchmark": "virtual lab: one full paper protocol (3 objects x 41 poses x 10 repeats + durability)",
        "scene": Path(args.scene).name, "n_elements": scene.grid.n_elements, "n_dofs": scene.grid.n_dofs,
        "solid_elements": int(np.count_nonzero(mm)), "rows": len(rows), "poses_solved": len(rep.pose_force_N),
        "seconds": round(seconds, 2), "target_seconds": 120.0, "within_target": seconds <= 120.0,
        "timings_s": {k: round(v, 3) for k, v in rep.timings_s.items()},
        "contact_nodes": rep.contact_nodes, "collapse_nodes": rep.collapse_nodes, "leak_ratio": rep.leak_ratio,
        "vacuum_at_gripper_kPa": rep.vacuum_at_gripper_kPa, "effective_vacuum_kPa": rep.effective_vacuum_kPa,
        "stroke_per_kPa_mm": rep.stroke_per_kPa_mm, "grasp_height_mm": rep.grasp_height_mm,
        "peak_strain_ratio": rep.peak_strain_ratio, "cycles_to_failure": rep.cycles_to_failure,
        "centre_force_N": {o: centre_mean(o) for o in ("sphere", "cube", "coin")},
        "best_pose_force_N": {o: round(max(v[0] for k, v in rep.pose_force_N.items() if k.startswith(o)), 4)
                              for o in ("sphere", "cube", "coin")},
        "failed_fraction": round(float(np.mean([r["failed"] for r in rows])), 4),
        "machine": machine(),
        "peak_rss_MB": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "config": cfg.as_dict(),
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
