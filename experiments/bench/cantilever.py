"""The top3d cantilever optimised with our MMA at full size, against the recorded optimum.

Liu & Tovar's top3d (60 x 20 x 4, volume 0.3, rmin 1.5, penalty 3) reaches a
compliance of 2417.7487 with its optimality-criteria loop (move 0.2, stop at
change < 0.01; recorded by SimpleTopOpt.jl). This script runs our MMA on the
same problem (experiments/scenes/top3d_cantilever.toml) and prints JSON with
the final compliance, its relative difference to 2417.7487 (target: within
3 %), the grey-level indicator ``M_nd = 4 mean(r (1 - r))`` (0 for a crisp
0/1 design, 1 for all-0.5) and the share of elements in (0.1, 0.9).

Usage::

    python experiments/bench/cantilever.py [--move 0.2] [--max-iter 300]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from fem.optim.optimize import Settings, optimize
from fem.scene import load_scene

ROOT = Path(__file__).resolve().parents[2]
RECORDED = 2417.7487


def grey_indicator(r: np.ndarray) -> float:
    """``M_nd = 4 mean(r (1 - r))``: 0 for a 0/1 design, 1 for a uniform 0.5."""
    return float(4.0 * np.mean(r * (1.0 - r)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--move", type=float, default=0.2)
    parser.add_argument("--change-tol", type=float, default=0.01)
    parser.add_argument("--max-iter", type=int, default=300)
    args = parser.parse_args()
    scene = load_scene(ROOT / "experiments" / "scenes" / "top3d_cantilever.toml")
    t0 = time.perf_counter()
    design = optimize(scene, scene.uniform_design(),
                      Settings(cost="compliance", max_iter=args.max_iter, move=args.move, change_tol=args.change_tol),
                      progress=False)
    r = design.evaluation.r[0]
    print(json.dumps({
        "benchmark": "top3d cantilever 60x20x4, MMA, compliance",
        "recorded_top3d_oc": RECORDED, "compliance": design.cost_value,
        "relative_to_recorded": design.cost_value / RECORDED - 1.0, "target_within": 0.03,
        "status": design.status, "reason": design.reason, "iterations": design.iterations,
        "volume_fraction": float(r.mean()), "grey_indicator_Mnd": grey_indicator(r),
        "grey_share_0.1_0.9": float(np.mean((r > 0.1) & (r < 0.9))),
        "seconds": time.perf_counter() - t0, "settings": {"move": args.move, "change_tol": args.change_tol},
    }, indent=2))


if __name__ == "__main__":
    main()
