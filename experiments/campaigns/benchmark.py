"""Closed loop against the open-loop baseline on the virtual lab, with the same lab budget, over seeds.

Usage (from the repository root; resumable: a campaign that finished is read back, one that was killed
resumes)::

    python experiments/campaigns/benchmark.py [--seeds 0,1,2] [--workers 2] [--out runs/campaign-bench]
    python experiments/campaigns/benchmark.py --seeds 3,4,5 --workers 1   # the run of record, benchmark.md

Runs ``bench_closed_closing.toml`` (or ``--closed``) and ``bench_open.toml`` (this folder) once per
seed, as campaigns named ``<name>-s<seed>``, ``--workers`` at a time on the machine's cores (one BLAS
thread each), then writes ``benchmark.json``, ``benchmark.md`` and ``benchmark.png`` to ``--report``
(this folder): per seed the best measured sphere retention force of each loop (the mean of its repeats at
the centre pose, as the campaign's lab round records it), the ratio closed / open, how many tested
designs hold the sphere and their median force, and the best-so-far force after every round.

Target (issue 7): closed loop at least 1.25x the open loop, median over the seeds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))
CONFIGS = {"closed": HERE / "bench_closed_closing.toml", "open": HERE / "bench_open.toml"}
TARGET_RATIO = 1.25
#: A tested design "holds" the sphere when its mean retention force exceeds this (N).
HOLDS_N = 0.05


def seeded(path: Path | str, seed: int, out: Path):
    """The campaign config of ``path`` with its seed, name and output root set for one benchmark run."""
    from loop.campaign.config import load_config

    cfg = load_config(path)
    levels = {f: replace(getattr(cfg, f), settings=replace(getattr(cfg, f).settings, seed=seed))
              for f in ("screening", "full")}
    return replace(cfg, seed=seed, name=f"{cfg.name}-s{seed}", out_root=out, **levels)


def run_one(loop: str, seed: int, out: str, config: str) -> dict:
    """Run (or finish) one campaign and return its measured history."""
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from loop.campaign.report import campaign_status
    from loop.campaign.runner import campaign_folder, run_campaign

    cfg = seeded(config, seed, Path(out))
    t0 = time.perf_counter()
    log_path = Path(out) / f"{cfg.name}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open("a") as log:
        result = run_campaign(cfg, log=lambda line: print(line, file=log, flush=True))
    seconds = time.perf_counter() - t0
    status = campaign_status(campaign_folder(cfg.campaign_dir))
    best_so_far, best = [], None
    for r in status["rounds"]:
        if r["best_measured_N"] is not None:
            best = r["best_measured_N"] if best is None else max(best, r["best_measured_N"])
        best_so_far.append(best)
    forces = [float((t.get("measured") or {}).get("sphere") or 0.0) for t in status["tested"]]
    return {"loop": loop, "seed": seed, "campaign": cfg.name, "rounds_done": result.rounds_done,
            "message": result.message.replace(f"{ROOT}{os.sep}", ""),  # repo-relative in the report
            "seconds_this_call": seconds, "tested": len(status["tested"]),
            "best_sphere_N": best, "best_so_far_by_round": best_so_far, "tested_sphere_N": forces,
            "best_design": status["best"][0]["design_id"] if status["best"] else None}


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), constrained_layout=True)
    for r in runs:
        style = "-o" if r["loop"] == "closed" else "--s"
        ys = [float("nan") if v is None else v for v in r["best_so_far_by_round"]]
        ax.plot(range(1, len(ys) + 1), ys, style, label=f"{r['loop']} loop, seed {r['seed']}")
    ax.set_xlabel("lab round")
    ax.set_ylabel("best measured sphere force so far (N)")
    ax.set_title("closed vs open loop on the virtual lab (same lab budget)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(summary: dict) -> str:
    lines = ["# Closed loop vs open loop (issue 7), measured", "",
             f"Command: `{summary['command']}` at commit `{summary['commit']}`; "
             f"{summary['wall_seconds']:.0f} s wall in this invocation (finished campaigns are read back) on this "
             "2-core machine.", "",
             "| seed | open loop best (N) | closed loop best (N) | ratio closed / open | tested (open, closed) "
             f"| holding the sphere (> {HOLDS_N} N; open, closed) | median tested force (N; open, closed) |",
             "|---|---|---|---|---|---|---|"]
    for s in summary["seeds"]:
        ratio = "-" if s["ratio"] is None else f"{s['ratio']:.2f}"
        lines.append(f"| {s['seed']} | {s['open_N']:.3f} | {s['closed_N']:.3f} | {ratio} | "
                     f"{s['tested_open']}, {s['tested_closed']} | {s['holding_open']}, {s['holding_closed']} | "
                     f"{s['median_open_N']:.2f}, {s['median_closed_N']:.2f} |")
    med = summary["median_ratio"]
    lines += ["", f"Median ratio over seeds: **{'-' if med is None else f'{med:.2f}'}** "
              f"(target >= {TARGET_RATIO}): **{'met' if summary['target_met'] else 'not met'}**.", "",
              "![best so far per round](benchmark.png)", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=str(ROOT / "runs" / "campaign-bench"))
    parser.add_argument("--report", default=str(HERE))
    parser.add_argument("--closed", default=str(CONFIGS["closed"]), help="closed-loop campaign config")
    parser.add_argument("--open", default=str(CONFIGS["open"]), help="open-loop campaign config")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    jobs = [(loop, s) for s in seeds for loop in ("closed", "open")]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        configs = {"closed": args.closed, "open": args.open}
        runs = list(pool.map(run_one, *zip(*jobs, strict=True), [args.out] * len(jobs),
                             [configs[loop] for loop, _ in jobs]))
    by = {(r["loop"], r["seed"]): r for r in runs}
    rows = []
    for s in seeds:
        o, c = by[("open", s)]["best_sphere_N"] or 0.0, by[("closed", s)]["best_sphere_N"] or 0.0
        row = {"seed": s, "open_N": o, "closed_N": c, "ratio": c / o if o > 0 else None,
               "tested_open": by[("open", s)]["tested"], "tested_closed": by[("closed", s)]["tested"]}
        for loop in ("open", "closed"):
            forces = by[(loop, s)]["tested_sphere_N"]
            row[f"holding_{loop}"] = sum(f > HOLDS_N for f in forces)
            row[f"median_{loop}_N"] = statistics.median(forces) if forces else 0.0
        rows.append(row)
    ratios = [r["ratio"] for r in rows if r["ratio"] is not None]
    median = statistics.median(ratios) if ratios else None
    from experiments.bench.machine import cpu_model, git_commit

    commit = git_commit()
    given = sys.argv[1:] if argv is None else argv
    summary = {"command": " ".join(["python experiments/campaigns/benchmark.py", *given]),
               "commit": commit, "cpu": cpu_model(), "wall_seconds": time.perf_counter() - t0,
               "target_ratio": TARGET_RATIO,
               "median_ratio": median, "target_met": median is not None and median >= TARGET_RATIO,
               "seeds": rows, "runs": runs}
    from fem.output.io import atomic_write_json, atomic_write_text

    report = Path(args.report)
    report.mkdir(parents=True, exist_ok=True)
    atomic_write_json(report / "benchmark.json", summary)
    atomic_write_text(report / "benchmark.md", markdown(summary))
    plot(runs, report / "benchmark.png")
    print(json.dumps({k: summary[k] for k in ("median_ratio", "target_met", "seeds")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
