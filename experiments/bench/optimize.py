"""Benchmark: seconds per optimisation iteration on the paper's gripper, multigrid CG against the direct solver.

Runs ``fem.optim.optimize`` on the paper scene (``experiments/scenes/gripper.toml``: 31,250 hexes, 101,634 free
elastic dofs, three materials, Darcy on, ``lin``, n = 1) in two phases, each solver in its own process, one
after the other (never beside each other):

* **uniform**: ``--iterations`` (25) iterations from the scene's uniform start, the grey phase of a run;
* **crisp**: ``--crisp-iterations`` (10) iterations continued from the crisp late design of a finished run
  (``experiments/bench/designs/gripper_lin_d00_late.npz``, made by ``late_design.py``), the phase where the
  stiffness contrast is highest.

The arms are decided here: ``mg`` is the scene with ``solver = 'mg'`` (default options) for the elastic and the
Darcy system, ``direct`` with ``solver = 'direct'`` (PARDISO, precision 'auto'; the scene itself says 'auto');
``--modes`` adds ``naive`` (COO assembly and a fresh direct solver per solve, the reference of the earlier
benchmark). The same MMA settings, start and
iteration counts for every arm. Prints JSON (and writes ``--json`` when given) with, in ``summary``:

* ``<mode>_median_s_per_iteration``: the median over both phases' iterations;
* ``speedup_over_direct``: the direct arm's total time of both phases over the mg arm's;
* ``crisp_speedup_over_direct``: the same for the crisp phase alone;
* ``final_cost_relative_difference``: per phase, ``|cost_mg - cost_direct| / |cost_direct|`` after the last
  iteration, and ``final_design_max_abs_difference``: per phase, the largest difference of a design variable;
* ``<mode>_peak_rss_MB`` and the machine (CPU model, cores).

Targets (issue 20): speed-up >= 2 over both phases, crisp speed-up >= 1, mg median <= 2.5 s per iteration on
an idle 2-core machine, final costs within 1 %.

Usage::

    python experiments/bench/optimize.py [--iterations 25] [--crisp-iterations 10] [--modes mg,direct]
        [--json experiments/bench/optimize.json]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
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
MODES = ("mg", "direct", "naive")
TARGETS = {"speedup_over_direct": 2.0, "crisp_speedup_over_direct": 1.0, "mg_median_s_per_iteration": 2.5,
           "final_cost_relative_difference": 0.01}


def _run(mode: str, phase: str, iterations: int, scene_path: str, late_design: str, queue) -> None:
    from fem.analysis import Model
    from fem.optim.optimize import Settings, optimize
    from fem.scene import load_scene
    from loop.cli import with_solver

    scene = with_solver(load_scene(scene_path), "mg" if mode == "mg" else "direct")
    model = Model(scene, naive=(mode == "naive"))
    x0 = scene.uniform_design() if phase == "uniform" else np.load(late_design)["x"]
    settings = Settings(cost="lin", n=1.0, max_iter=iterations, move=0.1, change_tol=1e-9)
    t0 = time.perf_counter()
    design = optimize(scene, x0, settings, progress=False, model=model)
    wall = time.perf_counter() - t0
    per_iteration = [h["seconds"] for h in design.history]
    queue.put({
        "mode": mode, "phase": phase, "iterations": len(per_iteration), "status": design.status,
        "total_s": float(sum(per_iteration)), "wall_s": wall,
        "median_s_per_iteration": statistics.median(per_iteration),
        "per_iteration_s": [round(t, 3) for t in per_iteration],
        "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "costs": [h["cost"] for h in design.history], "final_cost": design.cost_value,
        "last_solves": design.evaluation.solves, "x": design.x,
    })


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=25, help="iterations from the uniform start (25)")
    parser.add_argument("--crisp-iterations", type=int, default=10,
                        help="iterations continued from the committed late design (10)")
    parser.add_argument("--modes", default="mg,direct", help="arms, comma-separated: mg, direct, naive")
    parser.add_argument("--json", help="also write the result to this file")
    parser.add_argument("--scene", default=str(SCENE), help="scene file (default: the paper gripper)")
    parser.add_argument("--late-design", default=str(LATE_DESIGN),
                        help="design.npz ('x') of the scene that the crisp phase continues from")
    args = parser.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    unknown = sorted(set(modes) - set(MODES))
    if unknown:
        parser.error(f"--modes: unknown {unknown}; choose from {', '.join(MODES)}")
    ctx = mp.get_context("spawn")
    runs = []
    for phase, iterations in (("uniform", args.iterations), ("crisp", args.crisp_iterations)):
        for mode in modes:
            q = ctx.Queue()
            p = ctx.Process(target=_run, args=(mode, phase, iterations, args.scene, args.late_design, q))
            p.start()
            runs.append(q.get())
            p.join()
            print(f"{mode} {phase}: {runs[-1]['iterations']} iterations, median "
                  f"{runs[-1]['median_s_per_iteration']:.2f} s", file=sys.stderr, flush=True)
    designs = {(r["mode"], r["phase"]): r.pop("x") for r in runs}  # compared below, not written
    by = {(r["mode"], r["phase"]): r for r in runs}
    summary: dict = {}
    for mode in modes:
        times = by[(mode, "uniform")]["per_iteration_s"] + by[(mode, "crisp")]["per_iteration_s"]
        summary[f"{mode}_median_s_per_iteration"] = round(statistics.median(times), 3)
        summary[f"{mode}_peak_rss_MB"] = round(max(by[(mode, p)]["peak_rss_MB"] for p in ("uniform", "crisp")))
    if {"mg", "direct"} <= set(modes):
        total = {m: sum(by[(m, p)]["total_s"] for p in ("uniform", "crisp")) for m in ("mg", "direct")}
        summary["speedup_over_direct"] = round(total["direct"] / total["mg"], 3)
        crisp = {m: by[(m, "crisp")]["total_s"] for m in ("mg", "direct")}
        summary["crisp_speedup_over_direct"] = round(crisp["direct"] / crisp["mg"], 3)
        summary["final_cost_relative_difference"] = {
            p: abs(by[("mg", p)]["final_cost"] - by[("direct", p)]["final_cost"]) / abs(by[("direct", p)]["final_cost"])
            for p in ("uniform", "crisp")}
        summary["final_design_max_abs_difference"] = {
            p: float(np.abs(designs[("mg", p)] - designs[("direct", p)]).max()) for p in ("uniform", "crisp")}
        summary["targets_met"] = {
            "speedup_over_direct": summary["speedup_over_direct"] >= TARGETS["speedup_over_direct"],
            "crisp_speedup_over_direct": summary["crisp_speedup_over_direct"] >= TARGETS["crisp_speedup_over_direct"],
            "mg_median_s_per_iteration": summary["mg_median_s_per_iteration"] <= TARGETS["mg_median_s_per_iteration"],
            "final_cost_relative_difference": max(summary["final_cost_relative_difference"].values())
            <= TARGETS["final_cost_relative_difference"]}
    result = {
        "benchmark": "seconds per optimisation iteration, paper gripper, three materials, lin: mg against direct",
        "scene": repo_relative(args.scene), "late_design": repo_relative(args.late_design),
        "machine": machine(), "targets": TARGETS, "summary": summary, "runs": runs,
        "command": " ".join(["python experiments/bench/optimize.py", *(sys.argv[1:] if argv is None else argv)]),
    }
    emit(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
