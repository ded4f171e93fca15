"""Scenes and designs for the lab tests: the paper's gripper domain on a coarse grid, a block, log rows."""

from __future__ import annotations

import copy
import csv
import tomllib
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


@cache
def _gripper_toml() -> dict:
    return tomllib.loads((ROOT / "experiments" / "scenes" / "gripper.toml").read_text())


def coarse_gripper(h: float = 5.0) -> dict:
    """The paper's half gripper (50 x 50 x 100 mm, its BCs and materials) on hexes of ``h`` mm."""
    data = copy.deepcopy(_gripper_toml())
    data["grid"] = {"shape": [round(50 / h), round(50 / h), round(100 / h)], "element_size_mm": h}
    data["filter"] = {"radius_mm": 1.5 * h}
    return data


def block(shape=(2, 3, 6), h: float = 1.0, poisson: float = 0.0, modulus: float = 2.0) -> dict:
    """An elastic block (half model, mirror plane x = 0) clamped on top, no pressure: the contact patch test."""
    return {
        "name": "block", "dimension": 3, "symmetry": ["xmin"],
        "grid": {"shape": list(shape), "element_size_mm": h},
        "elasticity": {"poisson": poisson, "solver": ["direct", {"precision": "double"}]},
        "materials": [{"name": "pad", "youngs_modulus_MPa": modulus, "limit": 1.0}],
        "supports": [{"where": "zmax"}],
        "loads": [{"where": "zmax", "force_N": [0.0, 0.0, 0.0]}],
    }


def good_row(**changes) -> dict:
    """A valid grasp-log row (raw, as a CSV reader gives it)."""
    row = {"design_id": "pinch", "object": "sphere", "dx_mm": "0.0", "dy_mm": "2.5", "tx_deg": "0", "ty_deg": "0",
           "repeat": "3", "cycle": "13", "vacuum_kPa": "-74", "force_N": "1.25", "failed": "false",
           "failure_mode": "", "rig_id": "rig-1", "timestamp": "2024-05-01T12:00:00Z", "plan_id": "plan-a"}
    row.update(changes)
    return row


def write_csv_log(path: Path, rows: list[dict], columns=None) -> Path:
    """A CSV grasp log at ``path``: the header ``columns`` (default: the schema's) and one line per row dict."""
    from loop.lab.schema import COLUMN_NAMES

    columns = COLUMN_NAMES if columns is None else columns
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(columns))
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in columns})
    return path
