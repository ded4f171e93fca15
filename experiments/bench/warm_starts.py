"""How good are the multigrid CG's starting guesses on a crisp run, and would recycling old solutions help?

Continues the paper-mesh optimisation (``lin``, n = 1, mg) from the committed crisp late design for
``--iterations`` MMA iterations, twice, each arm in its own process:

* ``warm``: the solver as shipped, each elastic solve (forward and output adjoint, one block) starting from the
  last solution of its column;
* ``projected``: the start of each column replaced by the Galerkin projection of its right-hand side onto the
  span of the last ``--keep`` solution columns (of both systems) and the warm start,
  ``x0 = V (V^T K V)^+ V^T b`` (Fischer's projection for sequences of systems; ``2 keep + 2`` products with ``K``
  per solve).

Each arm runs with each CG coefficient of ``--cg`` (the mg option ``cg``: ``standard``, Fletcher-Reeves, and
``flexible``, Polak-Ribiere). For every elastic solve it records the CG iterations and the relative residual
``||K x0 - b|| / ||b||`` of each column's start. Decided before the run: the arms, the 10 iterations, the metric
(the CG iterations of all solves but the first, summed). Prints JSON (and writes it with ``--json``): per arm the
iterations per solve, the start residuals, the sum, the final cost, the run's status, and per CG ``saving`` =
1 - projected / warm (None unless both arms ran every iteration: a solve that misses its tolerance ends a run as
failed).

Usage::

    python experiments/bench/warm_starts.py [--iterations 10] [--keep 4] [--json experiments/bench/warm_starts.json]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from experiments.bench.machine import emit, machine, repo_relative  # noqa: E402

SCENE = ROOT / "experiments" / "scenes" / "gripper.toml"
LATE_DESIGN = ROOT / "experiments" / "bench" / "designs" / "gripper_lin_d00_late.npz"


def galerkin_start(A, V: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``V (V^T A V)^+ V^T b``: the start in ``span(V)`` of least A-norm error, per column of ``b``."""
    AV = np.column_stack([A @ V[:, j] for j in range(V.shape[1])])
    G = V.T @ AV
    w, Q = np.linalg.eigh(0.5 * (G + G.T))
    keep = w > 1e-12 * w.max()
    return V @ ((Q[:, keep] / w[keep]) @ (Q[:, keep].T @ (V.T @ b)))


def _arm(arm: str, cg: str, iterations: int, keep: int, scene_path: str, late_design: str, queue) -> None:
    from fem.analysis import Model
    from fem.optim.optimize import Settings, optimize
    from fem.scene import load_scene

    scene = load_scene(scene_path)
    scene = replace(scene, elastic_solver=("mg", {"cg": cg}), pressure_solver=("mg", {"cg": cg}))
    model = Model(scene)
    solver = model.elastic_solver
    shipped = solver.solve
    history: list[np.ndarray] = []
    log: list[dict] = []

    def solve(b, x0=None):
        block = b.ndim == 2
        if block and arm == "projected" and history:
            x0 = galerkin_start(solver.A, np.column_stack(history + ([] if x0 is None else list(x0.T))), b)
        start = None if x0 is None else (np.linalg.norm(solver.A @ x0 - b, axis=0) / np.linalg.norm(b, axis=0))
        x, info = shipped(b, x0)
        if block:  # the loop's analyses (forward and adjoint); the start's reference analyses have one column
            log.append({"iterations": info.iterations,
                        "start_residuals": None if start is None else [float(r) for r in np.atleast_1d(start)]})
            history.extend(x[:, j].copy() for j in range(x.shape[1]))
            del history[:-2 * keep]
        return x, info

    solver.solve = solve
    settings = Settings(cost="lin", n=1.0, max_iter=iterations, move=0.1, change_tol=1e-9)
    design = optimize(scene, np.load(late_design)["x"], settings, progress=False, model=model)
    queue.put({"arm": arm, "cg": cg, "status": design.status, "reason": design.reason,
               "mma_iterations": design.iterations, "solves": log,
               "iterations_after_first": sum(s["iterations"] for s in log[1:]),
               "final_cost": design.cost_value, "solver": design.evaluation.solves[-1]["method"]})


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=10, help="MMA iterations from the late design (10)")
    parser.add_argument("--keep", type=int, default=4, help="solves whose solution columns span the projection (4)")
    parser.add_argument("--scene", default=str(SCENE))
    parser.add_argument("--late-design", default=str(LATE_DESIGN))
    parser.add_argument("--cg", default="standard,flexible", help="the CG coefficients to run each arm with")
    parser.add_argument("--json", help="also write the result to this file")
    args = parser.parse_args(argv)
    ctx = mp.get_context("spawn")
    arms = {}
    for cg in args.cg.split(","):
        for arm in ("warm", "projected"):
            queue = ctx.Queue()
            proc = ctx.Process(target=_arm, args=(arm, cg, args.iterations, args.keep, args.scene, args.late_design,
                                                  queue))
            proc.start()
            arms[f"{arm}/{cg}"] = queue.get()
            proc.join()
            print(f"{arm}/{cg}: {arms[f'{arm}/{cg}']['iterations_after_first']} CG iterations after the first solve",
                  file=sys.stderr, flush=True)

    def saving(cg: str) -> float | None:
        """1 - projected / warm for one CG, when both arms ran every iteration (a failed solve ends a run)."""
        warm, projected = arms[f"warm/{cg}"], arms[f"projected/{cg}"]
        if len(warm["solves"]) != len(projected["solves"]) or "failed" in (warm["status"], projected["status"]):
            return None
        return 1.0 - projected["iterations_after_first"] / warm["iterations_after_first"]

    result = {"command": " ".join(["python", repo_relative(Path(__file__))] + (argv if argv is not None
                                                                                else sys.argv[1:])),
              "scene": repo_relative(args.scene), "late_design": repo_relative(args.late_design),
              "iterations": args.iterations, "keep": args.keep, "arms": arms,
              "saving": {cg: saving(cg) for cg in args.cg.split(",")}, "machine": machine()}
    emit(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
