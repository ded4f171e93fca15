"""The crisp late design the solver benchmarks continue from: a finished paper-mesh run, committed.

Optimises the paper gripper (``experiments/scenes/gripper.toml``, 2 mm) with the linear energy-loss penalty
(``lin``, n = 1) from the CPPN start of design 0 of the paper's linear set (seed 2024, the baseline's genome
rule) for 150 MMA iterations (the set's cap), and writes its last design to
``experiments/bench/designs/gripper_lin_d00_late.npz`` (``x``: the variables, ``shape``: the grid, ``iteration``,
``cost``, ``solver``, ``status``). The run folder (``runs/bench-late-design``) resumes when interrupted.

Usage::

    python experiments/bench/late_design.py [--solver mg|direct] [--max-iter 150]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
DESIGN = ROOT / "experiments" / "bench" / "designs" / "gripper_lin_d00_late.npz"


def cppn_start(scene, design: int = 0, seed: int = 2024, stride: int = 5) -> np.ndarray:
    """The start of design ``design`` of the paper's sets: ``genome_for_design(stride d, default_rng([seed, d]))``."""
    from loop.design.cppn import genome_for_design, initial_design

    genome = genome_for_design(stride * design, np.random.default_rng([seed, design]))
    fields = initial_design(genome, scene.grid.shape, scene.limits)
    return np.stack([scene.grid.to_flat(f) for f in fields])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solver", default="mg", choices=("mg", "direct"), help="linear solver of the run")
    parser.add_argument("--max-iter", type=int, default=150, help="MMA iterations (default 150)")
    parser.add_argument("--out", default=str(ROOT / "runs" / "bench-late-design"), help="run folder")
    parser.add_argument("--scene", default=str(ROOT / "experiments" / "scenes" / "gripper.toml"), help="scene file")
    parser.add_argument("--design-file", default=str(DESIGN), help="where the last design is written")
    args = parser.parse_args(argv)
    from fem.analysis import Model
    from fem.optim.optimize import Settings, optimize
    from fem.output.io import atomic_save_npz
    from fem.scene import load_scene
    from loop.cli import with_solver

    scene = with_solver(load_scene(args.scene), args.solver)
    x0 = cppn_start(scene)
    settings = Settings(cost="lin", n=1.0, max_iter=args.max_iter, move=0.1)
    design = optimize(scene, x0, settings, out_dir=Path(args.out), model=Model(scene))
    target = Path(args.design_file)
    target.parent.mkdir(parents=True, exist_ok=True)
    atomic_save_npz(target, x=design.x, shape=np.array(scene.grid.shape), iteration=np.array(design.iterations),
                    cost=np.array(design.cost_value), solver=np.array(args.solver), status=np.array(design.status))
    print(f"{design.status} after {design.iterations} iterations, cost {design.cost_value:.6g}: {target}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
