"""Benchmark: seconds per optimisation iteration on the paper's gripper, fast path against the naive way.

Runs ``fem.optim.optimize`` on the paper scene (31,250 hexes, three materials,
Darcy on, phi_lin, n = 1) from a CPPN-patterned start for ``--iterations``
iterations with the fast path (pattern assembly, PARDISO with reuse and the
auto precision policy), then the same start for ``--naive-iterations`` with
the naive way (COO assembly and a fresh solver for every solve), each in its
own process, and prints JSON with the median seconds per iteration, the
speed-up, peak memory, and a profile of the fast path (the functions that
take the time, and the share of the linear solves).

Usage::

    python experiments/bench/optimize.py [--iterations 30] [--naive-iterations 6]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import multiprocessing as mp
import pstats
import resource
import statistics
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]


def _start_design(scene) -> np.ndarray:
    from loop.design.cppn import genome_for_design, initial_design

    genome = genome_for_design(12, np.random.default_rng(2024))
    fields = initial_design(genome, scene.grid.shape, scene.limits)
    return np.stack([scene.grid.to_flat(f) for f in fields])


def _run(mode: str, scene_path: str, iterations: int, profile: bool, queue) -> None:
    from fem.analysis import Model
    from fem.optim.optimize import Settings, optimize
    from fem.scene import load_scene

    scene = load_scene(scene_path)
    model = Model(scene, naive=(mode == "naive"))
    x0 = _start_design(scene)
    settings = Settings(cost="lin", n=1.0, max_iter=iterations, move=0.1, change_tol=1e-9)
    prof = cProfile.Profile() if profile else None
    t0 = time.perf_counter()
    if prof:
        prof.enable()
    design = optimize(scene, x0, settings, progress=False, model=model)
    if prof:
        prof.disable()
    wall = time.perf_counter() - t0
    per_iteration = [h["seconds"] for h in design.history]
    out = {
        "mode": mode, "iterations": len(per_iteration), "median_s_per_iteration": statistics.median(per_iteration),
        "per_iteration_s": [round(t, 3) for t in per_iteration], "wall_s": wall,
        "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "final_cost": design.cost_value, "status": design.status,
        "last_solves": design.evaluation.solves,
    }
    if prof:
        s = io.StringIO()
        stats = pstats.Stats(prof, stream=s)
        total = stats.total_tt
        rows = []
        for (file, line, func), (_, _, tt, ct, _) in stats.stats.items():
            rows.append({"function": f"{Path(file).name}:{line}({func})", "self_s": tt, "cumulative_s": ct})
        rows.sort(key=lambda r: -r["self_s"])
        out["profile_total_s"] = total
        out["profile_top_self"] = [{**r, "self_share": round(r["self_s"] / total, 3)} for r in rows[:12]]
    queue.put(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(ROOT / "experiments" / "scenes" / "gripper.toml"))
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--naive-iterations", type=int, default=6)
    args = parser.parse_args()
    ctx = mp.get_context("spawn")
    results = []
    for mode, iters in (("fast", args.iterations), ("naive", args.naive_iterations)):
        q = ctx.Queue()
        p = ctx.Process(target=_run, args=(mode, args.scene, iters, mode == "fast", q))
        p.start()
        results.append(q.get())
        p.join()
    fast, naive = results
    # the same iterations for both: the naive run repeats the first iterations of the fast run
    k = naive["iterations"]
    fast_same = statistics.median([t for t in fast["per_iteration_s"][:k]])
    print(json.dumps({
        "benchmark": "seconds per optimisation iteration, paper gripper, three materials, phi_lin",
        "scene": Path(args.scene).name, "cpus": mp.cpu_count(),
        "targets": {"median_s_per_iteration": 3.0, "speedup": 3.0},
        "summary": {
            "fast_median_s_per_iteration": round(fast["median_s_per_iteration"], 3),
            "fast_median_first_iterations_s": round(fast_same, 3),
            "naive_median_s_per_iteration": round(naive["median_s_per_iteration"], 3),
            "speedup_same_iterations": round(naive["median_s_per_iteration"] / fast_same, 2),
            "fast_peak_rss_MB": round(fast["peak_rss_MB"]), "naive_peak_rss_MB": round(naive["peak_rss_MB"]),
        },
        "runs": results,
    }, indent=2))


if __name__ == "__main__":
    main()
