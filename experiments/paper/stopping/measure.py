"""Which design-change rule ends a run at a good design? Measured on long runs with every rule switched off.

Usage::

    python experiments/paper/stopping/measure.py [--config experiments/paper/lin.toml] [--level 4mm]
        [--designs 0-3] [--iterations 300] [--out experiments/paper/stopping]

Each design of the set runs ``--iterations`` MMA iterations with the stopping rules switched off (tolerances
no run can meet), so that its whole history is known. Its history goes to ``histories/<set>_<level>_dDD.json``
(resumed: a design whose history is there is not run again). Then every candidate rule is applied to the
histories after the fact, exactly as :func:`fem.optim.optimize._stopping_rule` would have applied it while the
run went on.

Decided before the runs (arms, designs, metric, judgement):

* candidates: the former rule ``max |dx| < 0.01``; ``mean |dx| < t`` for ``t`` in 5e-3, 2e-3, 1e-3; the
  settled-cost rule alone (the last 10 costs within 1e-3 of the last). ``mean |dx| < 1e-4`` was added after the
  runs, when none of these met the judgement, and is labelled so;
* designs: the set's first four (0-3), none chosen after a result;
* metric, per rule and design: the iteration at which it fires (or "never"), the cost gap there
  ``(cost_fire - cost_end) / |cost_end|`` against the cost at the last iteration, and the share of elements
  whose thresholded material (0.5 threshold, the cascade) differs from the last iteration's;
* judgement: the rule adopted is the one that fires on every design with a cost gap of at most 1 % and the
  fewest iterations in total.

Writes ``stopping.json`` (the table, the CPU, the commit) and ``stopping.png`` (max and mean change and the cost
per iteration) to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[2]
sys.path.insert(0, str(ROOT))

from experiments.bench.machine import emit, machine, repo_relative  # noqa: E402

#: candidate rules: name -> (history key, tolerance); the settled-cost rule is 'cost settled'
CHANGE_RULES = {"max |dx| < 0.01 (former)": ("change", 0.01),
                "mean |dx| < 5e-3": ("mean_change", 5e-3),
                "mean |dx| < 2e-3": ("mean_change", 2e-3),
                "mean |dx| < 1e-3": ("mean_change", 1e-3),
                # added after the first four runs, when no candidate met the judgement (docs/method.md): the
                # tolerance adopted as the default, reported apart as a choice made after seeing the data
                "mean |dx| < 1e-4 (added after the runs)": ("mean_change", 1e-4)}
COST_WINDOW, COST_TOL = 10, 1e-3
GAP_LIMIT = 0.01


def material_map(x: np.ndarray) -> np.ndarray:
    """The thresholded material of each element: 0 void, k the k-th material of the cascade (0.5 thresholds)."""
    from fem.cad.voxels import material_occupancy

    out = np.zeros(x.shape[1:], dtype=int)
    for k, occupied in enumerate(material_occupancy(list(x), 0.5), start=1):
        out[occupied] = k
    return out


def run_history(cfg, d: int, iterations: int, path: Path) -> dict:
    """Run design ``d`` with every rule off: its history (JSON at ``path``) and the thresholded material of every
    design it analysed (``<path stem>_materials.npz``, one row per history row)."""
    from fem.analysis import Model
    from fem.optim.optimize import optimize
    from fem.output.io import atomic_save_npz, atomic_write_text
    from loop.baseline.run import initial_variables, set_scene

    scene = set_scene(cfg.scene_path)
    x0, _, _ = initial_variables(cfg, scene, d)
    x0 = x0.reshape(x0.shape[0], -1)
    settings = replace(cfg.settings, max_iter=iterations, change_tol=1e-12, mean_change_tol=0.0, cost_tol=1e-15,
                       stall_window=iterations + 1, diverge_window=iterations + 1, checkpoint_every=iterations)
    model = Model(scene)
    maps: list[np.ndarray] = []
    original = model.evaluate

    def evaluate(x, *args, **kwargs):  # the loop's analyses are those with gradients (the start's have none)
        if kwargs.get("gradients"):
            maps.append(material_map(np.asarray(x).reshape(x0.shape)).astype(np.uint8))
        return original(x, *args, **kwargs)

    model.evaluate = evaluate
    t0 = time.perf_counter()
    design = optimize(scene, x0, settings, progress=False, model=model)
    record = {"set": cfg.name, "level": cfg.level, "design": d, "iterations": design.iterations,
              "seconds": time.perf_counter() - t0, "status": design.status, "history": design.history}
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_save_npz(materials_path(path), materials=np.stack(maps[:len(design.history)]))
    atomic_write_text(path, json.dumps(record) + "\n")
    return record


def materials_path(path: Path) -> Path:
    return path.with_name(path.stem + "_materials.npz")


def fire(history: list[dict], rule: str) -> int | None:
    """The iteration (0-based row) after which ``rule`` ends the run, or None if it never fires."""
    for i, row in enumerate(history):
        if row["max_constraint"] > 1e-3:
            continue
        if rule in CHANGE_RULES:
            key, tol = CHANGE_RULES[rule]
            if row[key] < tol:
                return i
        elif i + 1 >= COST_WINDOW:
            window = np.array([h["cost"] for h in history[i + 1 - COST_WINDOW:i + 1]])
            if np.abs(window - window[-1]).max() <= COST_TOL * abs(window[-1]):
                return i
    return None


def judge(records: list[dict]) -> dict:
    """Apply every rule to every history; the table and the adopted rule (module docstring)."""
    rules = [*CHANGE_RULES, "cost settled"]
    table = {}
    for rule in rules:
        rows = []
        for rec in records:
            h = rec["history"]
            end_cost = h[-1]["cost"]
            maps = rec["materials"]
            i = fire(h, rule)
            if i is None:
                rows.append({"design": rec["design"], "fires_at": None})
                continue
            rows.append({"design": rec["design"], "fires_at": i + 1,
                         "cost_gap": (h[i]["cost"] - end_cost) / abs(end_cost),
                         "material_change": float(np.mean(maps[i] != maps[-1]))})
        ok = all(r["fires_at"] is not None and r["cost_gap"] <= GAP_LIMIT for r in rows)
        table[rule] = {"designs": rows, "meets_judgement": ok,
                       "total_iterations": sum(r["fires_at"] or len(rec["history"]) for r, rec in
                                              zip(rows, records, strict=True))}
    passing = [r for r in rules if table[r]["meets_judgement"]]
    adopted = min(passing, key=lambda r: table[r]["total_iterations"]) if passing else None
    return {"rules": table, "adopted": adopted}


def plot(records: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for rec in records:
        h = rec["history"]
        it = np.arange(1, len(h) + 1)
        line, = axes[0].semilogy(it, [r["change"] for r in h], lw=1, label=f"design {rec['design']}: max")
        axes[0].semilogy(it, [r["mean_change"] for r in h], lw=1, ls="--", color=line.get_color(), label="mean")
        axes[1].plot(it, [r["cost"] for r in h], lw=1, color=line.get_color(), label=f"design {rec['design']}")
    for _, tol in CHANGE_RULES.values():
        axes[0].axhline(tol, color="0.7", lw=0.6)
    axes[0].set(xlabel="iteration", ylabel="|x_{k+1} - x_k|", title="design change: max (solid), mean (dashed)")
    axes[1].set(xlabel="iteration", ylabel="cost", title="cost")
    axes[0].legend(fontsize=7, ncol=2)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from loop.baseline.run import load_config, parse_designs

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default=str(ROOT / "experiments" / "paper" / "lin.toml"))
    parser.add_argument("--level", default="4mm")
    parser.add_argument("--designs", default="0-3")
    parser.add_argument("--iterations", type=int, default=300)
    parser.add_argument("--out", default=str(HERE))
    args = parser.parse_args(argv)
    cfg = load_config(args.config, level=args.level)
    out = Path(args.out)
    records = []
    for d in parse_designs(args.designs, cfg.designs):
        path = out / "histories" / f"{cfg.name}_{cfg.level}_d{d:02d}.json"
        record = json.loads(path.read_text()) if path.is_file() else run_history(cfg, d, args.iterations, path)
        print(f"design {d}: {record['iterations']} iterations in {record['seconds']:.0f} s", file=sys.stderr,
              flush=True)
        records.append({**record, "materials": np.load(materials_path(path))["materials"]})
    result = {"command": " ".join(["python", repo_relative(Path(__file__))] + (argv or sys.argv[1:])),
              "config": repo_relative(Path(args.config)), "level": args.level, "iterations": args.iterations,
              "judgement": f"fires on every design with a cost gap <= {GAP_LIMIT:g}, fewest iterations in total",
              **judge(records), "machine": machine()}
    plot(records, out / "stopping.png")
    emit(result, out / "stopping.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
