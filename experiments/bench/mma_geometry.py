"""Benchmark: one MMA step at the paper's size, and the voxel-to-geometry pipeline on a paper-sized grid.

Prints JSON: the seconds of one MMA step for n = 25,000 and 100,000
variables with three volume constraints (and its Newton steps), and the
seconds of the greedy cuboid cover and the watertight union mesh of a
25 x 25 x 50 occupancy (scattered 20 % voxels, the worst case, and a
CPPN-like pattern). Usage: ``python experiments/bench/mma_geometry.py``.
"""

from __future__ import annotations

import json
import time

import numpy as np

from fem.cad.cuboids import cover_report, cuboid_cover
from fem.cad.meshes import occupancy_mesh
from fem.optim.mma import MMA
from fem.optim.problems import compliance_like


def mma_step(n: int, repeats: int = 3) -> dict:
    """One MMA step on :func:`fem.optim.problems.compliance_like` (the problem its tests solve), timed."""
    x, values = compliance_like(n)
    times = []
    for _ in range(repeats):
        mma = MMA(n, 3, 0.0, 1.0)
        t = time.perf_counter()
        mma.step(x, *values)
        times.append(time.perf_counter() - t)
    return {"n": n, "best_s": min(times), "median_s": float(np.median(times)),
            "newton_steps": int(mma.last_solution.newton_iterations)}


def geometry(occ: np.ndarray, label: str) -> dict:
    rng = np.random.default_rng(0)
    t = time.perf_counter()
    boxes = cuboid_cover(occ, rng)
    t_cover = time.perf_counter() - t
    t = time.perf_counter()
    mesh = occupancy_mesh(occ, 2.0, rng)
    t_mesh = time.perf_counter() - t
    rep = cover_report(boxes, occ)
    return {"case": label, "voxels": rep.n_voxels, "boxes": rep.n_boxes, "exact": rep.exact,
            "cover_s": t_cover, "mesh_s": t_mesh, "watertight": bool(mesh.is_watertight)}


def main() -> None:
    rng = np.random.default_rng(0)
    scattered = rng.random((25, 25, 50)) < 0.2
    i, k = np.meshgrid(np.arange(25), np.arange(50), indexing="ij")
    slab = (np.sin(i / 4.0) * np.cos(k / 6.0) > 0.3)[:, None, :] & np.ones((25, 25, 50), dtype=bool)
    print(json.dumps({
        "benchmark": "MMA step and voxel geometry",
        "mma": [mma_step(25_000), mma_step(100_000)],
        "geometry": [geometry(scattered, "scattered 20 %"), geometry(slab, "extruded pattern")],
    }, indent=2))


if __name__ == "__main__":
    main()
