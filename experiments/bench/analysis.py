"""Benchmark: one gripper analysis with the gradients of SE and D, fast path against the naive way.

On the paper's gripper scene (31,250 hexes, 103,428 dofs, three materials,
Darcy on) at two designs, the uniform start and a crisp, late-iteration-like
design (near 0/1 densities), it times one analysis plus the adjoint
gradients of SE and D after a small design change (as between two
optimisation steps), for

* ``fast``: assembly into the precomputed pattern, one PARDISO factor per
  matrix serving the forward and adjoint right-hand sides, the symbolic
  analysis kept across calls;
* ``naive``: COO assembly converted to CSR and sliced for every matrix, and a
  fresh solver (a new ordering and factorisation) for every solve.

Each mode runs in its own process so that its peak memory (max RSS) is its
own. Prints one JSON object. Usage::

    python experiments/bench/analysis.py [--repeats 3] [--scene experiments/scenes/gripper.toml]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from experiments.bench.machine import machine  # noqa: E402


def crisp_design(scene) -> np.ndarray:
    """A sealed, crisp design in the spirit of late iterates: membrane, outer wall, stiff hinge.

    Values are 0.999 / 0.001 (near 0/1, as MMA leaves them); the filter
    then smooths interfaces over one element as in a real run.
    """
    c = scene.grid.element_centres
    x, z = c[:, 0], c[:, -1]
    membrane = (z > 78) & (z < 86)
    wall = (x > 42) & (z <= 86)
    beams = (np.abs((z - 20) - 0.9 * (x - 10)) < 3) & (x > 10) & (z < 78)
    solid = membrane | wall | beams
    stiff = wall & (z > 60)
    stiffer = wall & (z > 74)
    lo, hi = 0.001, 0.999
    return np.stack([np.where(solid, hi, lo), np.where(stiff | beams, hi, lo), np.where(stiffer, hi, lo)])


def _run(mode: str, scene_path: str, design_kind: str, repeats: int, queue) -> None:
    from fem.analysis import Model
    from fem.scene import load_scene

    scene = load_scene(scene_path)
    t0 = time.perf_counter()
    model = Model(scene, naive=(mode == "naive"))
    setup = time.perf_counter() - t0
    x0 = scene.uniform_design() if design_kind == "uniform" else crisp_design(scene)
    rng = np.random.default_rng(0)
    model.evaluate(x0, gradients=("strain_energy", "output_displacement"))  # the previous iterate
    times, solves = [], None
    for _ in range(repeats):
        x = np.clip(x0 + 0.01 * rng.standard_normal(x0.shape), 0.0, 1.0)  # a small step
        t = time.perf_counter()
        ev = model.evaluate(x, gradients=("strain_energy", "output_displacement"))
        times.append(time.perf_counter() - t)
        solves = ev.solves
        assert ev.converged, ev.reason
    queue.put({
        "mode": mode, "design": design_kind, "model_setup_s": setup, "median_s": statistics.median(times),
        "times_s": times, "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "strain_energy_mJ": ev.strain_energy_mJ, "output_displacement_mm": ev.output_displacement_mm,
        "solves": solves,
    })


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default=str(ROOT / "experiments" / "scenes" / "gripper.toml"))
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    ctx = mp.get_context("spawn")
    results = []
    for design in ("uniform", "crisp"):
        for mode in ("fast", "naive"):
            q = ctx.Queue()
            p = ctx.Process(target=_run, args=(mode, args.scene, design, args.repeats, q))
            p.start()
            results.append(q.get())
            p.join()
    summary = {}
    for design in ("uniform", "crisp"):
        fast = next(r for r in results if r["mode"] == "fast" and r["design"] == design)
        naive = next(r for r in results if r["mode"] == "naive" and r["design"] == design)
        summary[design] = {
            "fast_median_s": round(fast["median_s"], 3), "naive_median_s": round(naive["median_s"], 3),
            "speedup": round(naive["median_s"] / fast["median_s"], 2),
            "fast_peak_rss_MB": round(fast["peak_rss_MB"]), "naive_peak_rss_MB": round(naive["peak_rss_MB"]),
            "same_result_rel": abs(fast["strain_energy_mJ"] / naive["strain_energy_mJ"] - 1),
        }
    out = {
        "benchmark": "analysis with gradients of SE and D after a small design change",
        "scene": Path(args.scene).name, "repeats": args.repeats, "machine": machine(),
        "targets": {"fast_median_s": 3.0, "speedup": 3.0, "peak_rss_MB": 2048},
        "summary": summary, "runs": results,
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
