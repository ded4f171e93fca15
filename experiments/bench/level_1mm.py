"""Benchmark: the 1 mm gripper level (250,000 hexes, 788,103 dofs) optimised from a crisp design.

Builds the ``1mm`` fidelity level of ``experiments/scenes/gripper.toml`` (its solver 'auto': the multigrid CG
for the elastic and the Darcy system; the stencil assembler), starts from the committed crisp late design of
the paper mesh (``experiments/bench/designs/gripper_lin_d00_late.npz``) refined to 1 mm by cell averaging
(piecewise constant, so still crisp), and runs ``--iterations`` MMA iterations of ``lin``, n = 1. Prints JSON
(and writes ``--json`` when given) with ``s_per_iteration`` (the median), ``model_build_s``, ``peak_rss_MB``
(the process's peak resident memory, start-up and model build included), the last iteration's solves and the
machine. Targets (issue 20): at most 30 s per iteration and 4 GB.

Usage::

    python experiments/bench/level_1mm.py [--iterations 5] [--json experiments/bench/level_1mm.json]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from experiments.bench.machine import emit, machine, repo_relative  # noqa: E402

SCENE = ROOT / "experiments" / "scenes" / "gripper.toml"
LATE_DESIGN = ROOT / "experiments" / "bench" / "designs" / "gripper_lin_d00_late.npz"
TARGETS = {"s_per_iteration": 30.0, "peak_rss_MB": 4096.0}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=5, help="MMA iterations (default 5)")
    parser.add_argument("--json", help="also write the result to this file")
    parser.add_argument("--base", default=str(SCENE), help="the base 3D scene of the level (default: the gripper)")
    parser.add_argument("--level", default="1mm", help="the fidelity level (default 1mm)")
    parser.add_argument("--start", default=str(LATE_DESIGN),
                        help="design.npz of the base scene ('x', and its grid 'shape') to start from")
    args = parser.parse_args(argv)
    from fem.analysis import Model
    from fem.fidelity.levels import level
    from fem.fidelity.resample import resample_design
    from fem.optim.optimize import Settings, optimize

    t0 = time.perf_counter()
    setup = level(args.level, args.base)
    scene = setup.scene
    model = Model(scene)
    build = time.perf_counter() - t0
    start = np.load(args.start)
    x0 = resample_design(start["x"], tuple(int(n) for n in start["shape"]), scene.grid)
    settings = Settings(cost="lin", n=1.0, max_iter=args.iterations, move=0.1, change_tol=1e-9)
    design = optimize(scene, x0, settings, progress=True, model=model)
    per_iteration = [h["seconds"] for h in design.history]
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result = {
        "benchmark": "the 1 mm gripper level optimised from a crisp design: seconds per iteration, peak memory",
        "scene": repo_relative(args.base), "level": args.level, "start": repo_relative(args.start),
        "n_elements": scene.grid.n_elements, "n_dofs": scene.grid.n_dofs, "machine": machine(),
        "iterations": len(per_iteration), "status": design.status, "reason": design.reason,
        "s_per_iteration": round(statistics.median(per_iteration), 2),
        "per_iteration_s": [round(t, 2) for t in per_iteration], "model_build_s": round(build, 1),
        "peak_rss_MB": round(peak), "targets": TARGETS,
        "targets_met": {"s_per_iteration": statistics.median(per_iteration) <= TARGETS["s_per_iteration"],
                        "peak_rss_MB": peak <= TARGETS["peak_rss_MB"]},
        "costs": [h["cost"] for h in design.history], "last_solves": design.evaluation.solves,
        "command": " ".join(["python experiments/bench/level_1mm.py", *(sys.argv[1:] if argv is None else argv)]),
    }
    emit(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
